/*
 * The FMI call-sequence core shared by every FMU binary of this project: the
 * FMI 2.0 functions of the native FMUs (fmi2Functions.c), their FMI 3.0
 * functions (fmi3Functions.c) and the pythonfmu shim
 * (fmu_src/pythonfmu/shim/fmi2_shim.c). It holds, once:
 *  - the states of the FMI 2.0 and 3.0 call sequences (bit flags) and their
 *    names, and the states in which each function may be called (MASK_*);
 *  - the entry check of every call (interface type, state);
 *  - logging: messages of any length, '%' escaped for FMI 2.0's printf-style
 *    logger, categories switched by loggingOn and fmi2/3SetDebugLogging;
 *  - the error policy: a *rejected* call (fmi_reject: error status, logged
 *    message, instance untouched) and a *failure* (fmi_fail: the same and the
 *    instance enters the error state, left by Reset or SetFMUstate);
 *  - the experiment's time line: start/stop time checks, the doStep
 *    communication-point and stopTime checks, the time after a step (a
 *    Discard keeps the last successful time and allows a retry from it or
 *    going on from the end of the discarded step).
 * Nothing here knows a model; an instance embeds an FmiCore as its first
 * member. No mutable globals.
 */
#ifndef FMI_CORE_H
#define FMI_CORE_H

#include "fmu_platform.h" /* first: FMU_PRINTF_FORMAT, and its feature-test macro precedes every system header */

#include <stdarg.h>
#include <stddef.h>

/* A unity build (all.c: every C file of an FMU in one translation unit,
 * FMU_UNITY_BUILD defined) keeps the internal functions static, so the
 * sources/ of several FMUs link into one importer without clashing names. */
#if defined(FMU_UNITY_BUILD) && defined(__GNUC__)
#define FMU_LINKAGE static __attribute__((unused)) /* a model need not use every helper */
#elif defined(FMU_UNITY_BUILD)
#define FMU_LINKAGE static
#else
#define FMU_LINKAGE
#endif

/* Statuses: the values of fmi2Status and fmi3Status (OK .. Fatal). */
typedef enum { FMI_OK = 0, FMI_WARNING = 1, FMI_DISCARD = 2, FMI_ERROR = 3, FMI_FATAL = 4 } FmiStatus;

/* Interface types (fmi2Type's values; FMI 3.0 has one instantiate function per type). */
typedef enum { FMI_MODEL_EXCHANGE = 0, FMI_CO_SIMULATION = 1, FMI_ANY_TYPE = -1 } FmiType;

/* ---------------------------------------------------------------------------
 * states of the call sequence (FMI 2.0 figures 3.2/4.2, FMI 3.0 figures
 * 4.1/4.2) as bit flags, so a set of states is an OR
 * ------------------------------------------------------------------------ */
typedef enum {
    FMI_INSTANTIATED = 1u << 0,
    FMI_INITIALIZATION_MODE = 1u << 1,
    FMI_EVENT_MODE = 1u << 2,           /* ME */
    FMI_CONTINUOUS_TIME_MODE = 1u << 3, /* ME */
    FMI_STEP_MODE = 1u << 4,            /* CS: FMI 2.0's Step Complete, FMI 3.0's Step Mode */
    FMI_TERMINATED = 1u << 5,
    FMI_ERROR_STATE = 1u << 6,
    FMI_CONFIGURATION_MODE = 1u << 7    /* FMI 3.0 only */
} FmiState;

#define FMI_ANY_STATE 0xFFu
#define FMI_RUNNING (FMI_EVENT_MODE | FMI_CONTINUOUS_TIME_MODE | FMI_STEP_MODE)
#define FMI_BEFORE_RUNNING (FMI_INSTANTIATED | FMI_INITIALIZATION_MODE)
#define FMI_READABLE (FMI_INITIALIZATION_MODE | FMI_RUNNING | FMI_TERMINATED | FMI_ERROR_STATE)
#define FMI_SETTABLE (FMI_INSTANTIATED | FMI_INITIALIZATION_MODE | FMI_RUNNING)

/* FMI 2.0 (tables of sections 3.2.3 and 4.2.4) */
#define MASK_fmi2SetDebugLogging FMI_ANY_STATE
#define MASK_fmi2FreeInstance FMI_ANY_STATE
#define MASK_fmi2SetupExperiment FMI_INSTANTIATED
#define MASK_fmi2EnterInitializationMode FMI_INSTANTIATED
#define MASK_fmi2ExitInitializationMode FMI_INITIALIZATION_MODE
#define MASK_fmi2Terminate FMI_RUNNING
#define MASK_fmi2Reset FMI_ANY_STATE
#define MASK_fmi2GetReal FMI_READABLE
#define MASK_fmi2GetInteger FMI_READABLE
#define MASK_fmi2GetBoolean FMI_READABLE
#define MASK_fmi2GetString FMI_READABLE
#define MASK_fmi2SetReal FMI_SETTABLE
#define MASK_fmi2SetInteger FMI_SETTABLE
#define MASK_fmi2SetBoolean FMI_SETTABLE
#define MASK_fmi2SetString FMI_SETTABLE
#define MASK_fmi2GetFMUstate (FMI_ANY_STATE & ~FMI_ERROR_STATE)
#define MASK_fmi2SetFMUstate FMI_ANY_STATE
#define MASK_fmi2FreeFMUstate FMI_ANY_STATE
#define MASK_fmi2SerializedFMUstateSize FMI_ANY_STATE
#define MASK_fmi2SerializeFMUstate FMI_ANY_STATE
#define MASK_fmi2DeSerializeFMUstate FMI_ANY_STATE
#define MASK_fmi2GetDirectionalDerivative (FMI_READABLE & ~FMI_ERROR_STATE)
#define MASK_fmi2EnterEventMode FMI_CONTINUOUS_TIME_MODE
#define MASK_fmi2NewDiscreteStates FMI_EVENT_MODE
#define MASK_fmi2EnterContinuousTimeMode FMI_EVENT_MODE
#define MASK_fmi2CompletedIntegratorStep FMI_CONTINUOUS_TIME_MODE
#define MASK_fmi2SetTime (FMI_EVENT_MODE | FMI_CONTINUOUS_TIME_MODE)
#define MASK_fmi2SetContinuousStates FMI_CONTINUOUS_TIME_MODE
#define MASK_fmi2GetDerivatives FMI_READABLE
#define MASK_fmi2GetEventIndicators FMI_READABLE
#define MASK_fmi2GetContinuousStates FMI_READABLE
#define MASK_fmi2GetNominalsOfContinuousStates FMI_ANY_STATE
#define MASK_fmi2SetRealInputDerivatives FMI_ANY_STATE /* always refused: canInterpolateInputs = false */
#define MASK_fmi2GetRealOutputDerivatives FMI_ANY_STATE
#define MASK_fmi2DoStep FMI_STEP_MODE
#define MASK_fmi2CancelStep FMI_ANY_STATE
#define MASK_fmi2GetStatus FMI_ANY_STATE
#define MASK_fmi2GetRealStatus FMI_ANY_STATE
#define MASK_fmi2GetIntegerStatus FMI_ANY_STATE
#define MASK_fmi2GetBooleanStatus FMI_ANY_STATE
#define MASK_fmi2GetStringStatus FMI_ANY_STATE

/* FMI 3.0 (section 4.3 and the state machines of sections 3.2 and 4.2; no
 * clocks, no structural parameters, no early return) */
#define MASK_fmi3SetDebugLogging FMI_ANY_STATE
#define MASK_fmi3FreeInstance FMI_ANY_STATE
#define MASK_fmi3EnterInitializationMode FMI_INSTANTIATED
#define MASK_fmi3ExitInitializationMode FMI_INITIALIZATION_MODE
#define MASK_fmi3EnterEventMode (FMI_CONTINUOUS_TIME_MODE | FMI_STEP_MODE)
#define MASK_fmi3Terminate FMI_RUNNING
#define MASK_fmi3Reset FMI_ANY_STATE
#define MASK_fmi3GetFloat64 FMI_READABLE
#define MASK_fmi3GetInt32 FMI_READABLE
#define MASK_fmi3SetFloat64 FMI_SETTABLE
#define MASK_fmi3SetInt32 FMI_SETTABLE
#define MASK_fmi3GetOtherType FMI_READABLE /* the types the models have no variables of */
#define MASK_fmi3SetOtherType FMI_SETTABLE
#define MASK_fmi3GetNumberOfVariableDependencies FMI_ANY_STATE
#define MASK_fmi3GetVariableDependencies FMI_ANY_STATE
#define MASK_fmi3GetFMUState (FMI_ANY_STATE & ~FMI_ERROR_STATE)
#define MASK_fmi3SetFMUState FMI_ANY_STATE
#define MASK_fmi3FreeFMUState FMI_ANY_STATE
#define MASK_fmi3SerializedFMUStateSize FMI_ANY_STATE
#define MASK_fmi3SerializeFMUState FMI_ANY_STATE
#define MASK_fmi3DeserializeFMUState FMI_ANY_STATE
#define MASK_fmi3GetDirectionalDerivative (FMI_READABLE & ~FMI_ERROR_STATE)
#define MASK_fmi3GetAdjointDerivative (FMI_READABLE & ~FMI_ERROR_STATE)
#define MASK_fmi3EnterConfigurationMode (FMI_INSTANTIATED | FMI_STEP_MODE)
#define MASK_fmi3ExitConfigurationMode FMI_CONFIGURATION_MODE
#define MASK_fmi3Clocks FMI_ANY_STATE /* always refused: the FMUs have no clocks */
#define MASK_fmi3EvaluateDiscreteStates FMI_ANY_STATE
#define MASK_fmi3UpdateDiscreteStates FMI_EVENT_MODE
#define MASK_fmi3EnterContinuousTimeMode FMI_EVENT_MODE
#define MASK_fmi3CompletedIntegratorStep FMI_CONTINUOUS_TIME_MODE
#define MASK_fmi3SetTime (FMI_EVENT_MODE | FMI_CONTINUOUS_TIME_MODE)
#define MASK_fmi3SetContinuousStates FMI_CONTINUOUS_TIME_MODE
#define MASK_fmi3GetContinuousStateDerivatives FMI_READABLE
#define MASK_fmi3GetEventIndicators FMI_READABLE
#define MASK_fmi3GetContinuousStates FMI_READABLE
#define MASK_fmi3GetNominalsOfContinuousStates FMI_ANY_STATE
#define MASK_fmi3GetNumberOfEventIndicators FMI_ANY_STATE
#define MASK_fmi3GetNumberOfContinuousStates FMI_ANY_STATE
#define MASK_fmi3EnterStepMode FMI_EVENT_MODE
#define MASK_fmi3GetOutputDerivatives FMI_ANY_STATE /* always refused: maxOutputDerivativeOrder = 0 */
#define MASK_fmi3DoStep FMI_STEP_MODE
#define MASK_fmi3ActivateModelPartition FMI_ANY_STATE /* always refused: no Scheduled Execution */

/* Name of a state in messages ("not allowed in state Step Complete"). */
FMU_LINKAGE const char *fmi_state_name(int fmi_version, unsigned state);
/* Exactly one known state bit (checks a state read back from bytes). */
FMU_LINKAGE int fmi_is_valid_state(unsigned state);
FMU_LINKAGE const char *fmi_type_name(FmiType type);

/* ---------------------------------------------------------------------------
 * the core of one instance
 * ------------------------------------------------------------------------ */
/* The importer's logger as FMI 2.0 and FMI 3.0 declare it (statuses as int). */
typedef void (*FmiLogger2)(void *environment, const char *instance_name, int status, const char *category,
                           const char *message, ...);
typedef void (*FmiLogger3)(void *environment, int status, const char *category, const char *message);

#define FMI_MAX_LOG_CATEGORIES 16

typedef struct {
    int fmi_version; /* 2 or 3 */
    FmiType type;
    unsigned state;
    const char *name; /* instance name, owned by the instance */

    /* logging */
    FmiLogger2 logger2; /* FMI 2.0: the message goes in as the format with every '%' doubled */
    FmiLogger3 logger3; /* FMI 3.0: plain text */
    void *logger_environment;
    size_t n_categories;
    const char *const *category_names;
    int category_enabled[FMI_MAX_LOG_CATEGORIES];
    int log_calls; /* index of the category that traces every call, -1: none */
    /* memory for long messages (calloc/free semantics) */
    void *(*allocate)(size_t count, size_t size);
    void (*release)(void *pointer);

    /* time line */
    double time;       /* the communication point the next doStep must start at (CS), the model time (ME) */
    double start_time;
    int stop_time_defined;
    double stop_time;
    int discard_pending; /* after a Discard of [time, discarded_end] */
    double discarded_end;
} FmiCore;

/* Everything set up for a fresh instance in FMI_INSTANTIATED; logging on for every category iff logging_on. */
FMU_LINKAGE void fmi_core_init(FmiCore *core, int fmi_version, FmiType type, const char *name, size_t n_categories,
                               const char *const *category_names, int log_calls, int logging_on,
                               void *(*allocate)(size_t, size_t), void (*release)(void *));

/* Message through the importer's logger, printf-style, any length. Errors
 * and discards (status >= FMI_DISCARD) always pass; the others when their
 * category is enabled (category < 0: when any category is). */
FMU_LINKAGE void fmi_log(const FmiCore *core, FmiStatus status, int category, const char *format, ...)
    FMU_PRINTF_FORMAT(4, 5);
FMU_LINKAGE void fmi_log_va(const FmiCore *core, FmiStatus status, int category, const char *format, va_list args);
/* Finished text under a category given by name (messages forwarded from another layer). */
FMU_LINKAGE void fmi_log_text(const FmiCore *core, FmiStatus status, const char *category, const char *text);
/* Before an instance exists (instantiation refused): straight to the given logger. */
FMU_LINKAGE void fmi_log_without_instance(int fmi_version, FmiLogger2 logger2, FmiLogger3 logger3,
                                          void *environment, const char *name, const char *format, ...)
    FMU_PRINTF_FORMAT(6, 7);

FMU_LINKAGE int fmi_category_index(const FmiCore *core, const char *name);
/* index of the category errors are logged under (the error category of the table, else -1) */
FMU_LINKAGE int fmi_error_category(const FmiCore *core);

/* Rejected call: log, leave the instance untouched; returns FMI_ERROR. */
FMU_LINKAGE FmiStatus fmi_reject(FmiCore *core, const char *format, ...) FMU_PRINTF_FORMAT(2, 3);
/* Failure while computing: log, enter the error state; returns FMI_ERROR. */
FMU_LINKAGE FmiStatus fmi_fail(FmiCore *core, const char *format, ...) FMU_PRINTF_FORMAT(2, 3);

/* Entry check of an instance function: right interface (FMI_ANY_TYPE: any)
 * and a state in `allowed_states`; otherwise rejected with a message. */
FMU_LINKAGE int fmi_call_allowed(FmiCore *core, const char *function, FmiType required_type, unsigned allowed_states);

/* fmi2/3SetDebugLogging: per the version's rules, unknown categories rejected. */
FMU_LINKAGE FmiStatus fmi_set_debug_logging(FmiCore *core, const char *function, int logging_on, size_t n,
                                            const char *const categories[]);

/* ---------------------------------------------------------------------------
 * time line
 * ------------------------------------------------------------------------ */
/* start time finite, stop time (if defined) not before it; sets the time line */
FMU_LINKAGE FmiStatus fmi_setup_experiment(FmiCore *core, const char *function, double start_time,
                                           int stop_time_defined, double stop_time);
/* doStep(t, h) acceptable: h > 0 finite, t the current communication point (or
 * the end of a discarded step), t + h not past stopTime */
FMU_LINKAGE FmiStatus fmi_check_step(FmiCore *core, const char *function, double t, double h);
/* after doStep(t, h) answered `status` (<= FMI_DISCARD) */
FMU_LINKAGE void fmi_step_done(FmiCore *core, double t, double h, FmiStatus status);
/* the importer's clock and ours agree up to rounding of t + h sums */
FMU_LINKAGE int fmi_same_time(double a, double b);

#endif /* FMI_CORE_H */
