/*
 * The interface a model implements to plug into the project's generic FMI
 * layers, FMI 2.0 (fmi2Functions.c) and FMI 3.0 (fmi3Functions.c), both over
 * one generic instance (fmu_instance.c) and the call-sequence core
 * (fmi_core.c): the pattern of the Modelica Reference-FMUs, one model file
 * per FMU and the same model file for both FMI versions.
 *
 * The generic layer owns everything FMI: the call sequence, logging, value
 * access by value reference and type, FMU state snapshots and their
 * serialisation, directional and adjoint derivatives, and the fixed-step RK4
 * integrator of doStep for models with continuous states. A model (e.g.
 * SnakePassiveJoint/model.c, RollingController/model.c) only describes its
 * variables and computes; it provides exactly one `MODEL_INFO` (see
 * FMU_LINKAGE in fmi_core.h) and its build writes `model_config.h`.
 *
 * Conventions the generic layer relies on:
 *  - value references are 0 .. n_variables-1 and every value, Real or
 *    Integer, is stored as a double in one array indexed by value reference
 *    (Integers are exact in a double up to 2^53);
 *  - state i has value reference first_state + i, its derivative
 *    first_derivative + i (only if n_states > 0);
 *  - the model's memory between calls is `state` (state_bytes, plain data:
 *    copied whole into FMU state snapshots and their serialised bytes);
 *    `work` (workspace_bytes) is per-instance scratch and derived data.
 */
#ifndef FMU_MODEL_H
#define FMU_MODEL_H

#include "fmu_platform.h"

#include <stddef.h>

#include "fmi_core.h"

typedef unsigned int FmuValueReference; /* fmi2ValueReference and fmi3ValueReference */

typedef enum {
    VAR_STATE,           /* continuous state, output, start value settable (initial = exact) */
    VAR_DERIVATIVE,      /* der(state), computed */
    VAR_INPUT,           /* input */
    VAR_OUTPUT,          /* continuous output, a function of the current values (initial = calculated) */
    VAR_DISCRETE_OUTPUT, /* discrete output: set only by do_step and exit_initialization; before that
                            by initial_outputs from the values set so far (initial = calculated) */
    VAR_PARAMETER,       /* fixed parameter, settable before ExitInitializationMode */
    VAR_TIME             /* the independent variable (FMI 3.0 lists it): reads the instance's time */
} VariableKind;

typedef enum { TYPE_REAL, TYPE_INTEGER } VariableType;

typedef struct {
    const char *name;
    VariableKind kind;
    VariableType type; /* Get/SetReal (Float64) and Get/SetInteger (Int32) accept only their own type */
    double start;
} ModelVariable;

/* interface bits */
#define INTERFACE_MODEL_EXCHANGE 1u
#define INTERFACE_CO_SIMULATION 2u

/* Log categories, listed in modelDescription.xml in this order (fmu_src/fmi/build.py). */
typedef enum { LOG_EVENTS, LOG_STATUS_WARNING, LOG_STATUS_ERROR, LOG_CALLS, N_LOG_CATEGORIES } LogCategory;

/* Default bound on the RK4 substeps of one doStep (ModelInfo.max_substeps = 0). */
#define FMU_DEFAULT_MAX_SUBSTEPS 1000000u

/* The instance is opaque to the model; it is passed so the model can log and allocate. */
typedef struct Instance Instance;

/* Message through the importer's logger, printf-style, any length. Errors
 * and discards (status >= FMI_DISCARD) are always passed on; the others when
 * their category is enabled. */
FMU_LINKAGE void fmu_log(Instance *instance, FmiStatus status, LogCategory category, const char *format, ...)
    FMU_PRINTF_FORMAT(4, 5);

/* fmu_log(instance, FMI_ERROR, LOG_STATUS_ERROR, ...) */
FMU_LINKAGE void fmu_log_error(Instance *instance, const char *format, ...) FMU_PRINTF_FORMAT(2, 3);

/* Memory from the importer's allocator (zero-initialised); for model data
 * whose size is known only at initialisation. */
FMU_LINKAGE void *fmu_allocate(Instance *instance, size_t count, size_t size);
FMU_LINKAGE void fmu_release(Instance *instance, void *pointer);
/* The instance's allocator (calloc/free semantics), e.g. to hand it to a library:
 * the importer's under FMI 2.0, the C library's under FMI 3.0. */
FMU_LINKAGE void *(*fmu_allocator(const Instance *instance))(size_t count, size_t size);
FMU_LINKAGE void (*fmu_deallocator(const Instance *instance))(void *pointer);

/* The FMU's resources folder as a file-system path ending in '/' (from the
 * importer's resource location at instantiation), or NULL if none was given. */
FMU_LINKAGE const char *fmu_resource_path(const Instance *instance);

/* All int-returning model callbacks return 0 on success; on failure they log
 * why (fmu_log_error) and return non-zero. NULL marks an optional one absent. */
typedef struct {
    /* identity */
    const char *guid;
    char serial_magic[8];   /* first bytes of a serialised FMU state (model name and format version) */
    unsigned interfaces;    /* INTERFACE_* bits; instantiation refuses the others */

    /* variables */
    size_t n_variables;
    const ModelVariable *variables; /* indexed by value reference */
    int non_finite_inputs_allowed;  /* non-zero: SetReal stores NaN/inf inputs, do_step handles them */

    /* continuous part (n_states = 0: none; then the five below are unused) */
    size_t n_states;
    FmuValueReference first_state;
    FmuValueReference first_derivative;
    FmuValueReference cs_max_step; /* parameter: largest internal RK4 step of doStep */
    size_t max_substeps;            /* RK4 substeps allowed per doStep (0: FMU_DEFAULT_MAX_SUBSTEPS) */
    const double *state_nominals;   /* n_states values, NULL: all 1 */

    /* memory */
    size_t workspace_bytes;
    size_t state_bytes;

    /* derivatives of `values` from its states, inputs and parameters (required with states) */
    int (*compute_derivatives)(Instance *instance, double *values, void *work);
    /* VAR_OUTPUT values from the other values (NULL if there are none) */
    int (*compute_outputs)(Instance *instance, double *values, void *work);
    /* Forward sensitivities: given a seed on states, inputs and parameters
     * (zeros elsewhere), write the directional derivatives of all derivatives
     * and outputs into `sensitivity` (same indexing as values). NULL: the FMU
     * provides no directional derivatives. */
    int (*compute_sensitivities)(Instance *instance, const double *values, const double *seed,
                                 double *sensitivity, void *work);
    /* Reverse mode: given weights on derivatives and outputs (zeros
     * elsewhere), write the weighted sum of their gradients with respect to
     * states, inputs and parameters into `adjoint` (same indexing as values).
     * NULL: the FMU provides no adjoint derivatives. */
    int (*compute_adjoints)(Instance *instance, const double *values, const double *weight, double *adjoint,
                            void *work);
    /* Largest RK4 step that integrates the model stably at these values
     * (from its stiffness; HUGE_VAL: no limit) and the parameter that sets
     * it, for the message when a doStep would need more substeps than
     * allowed. NULL: cs_max_step alone sets the substeps. */
    double (*stable_step)(Instance *instance, const double *values, void *work, FmuValueReference *limiting_parameter);
    /* Model-specific check of a new value (finite unless an allowed input)
     * before it is stored; parameters_fixed is non-zero after initialization. */
    int (*check_value)(Instance *instance, const double *values, FmuValueReference vr, double value,
                       int parameters_fixed, void *work);
    /* Checks of the complete initial values at ExitInitializationMode. */
    int (*check_initialization)(Instance *instance, const double *values, void *work);
    /* VAR_DISCRETE_OUTPUT values in Instantiated and Initialization Mode, from the values set so far. */
    int (*initial_outputs)(Instance *instance, double time, double *values, void *state, void *work);
    /* At ExitInitializationMode after the checks: derived data (e.g. a Riccati solution),
     * the model state and the discrete outputs at the start time. */
    int (*exit_initialization)(Instance *instance, double time, double *values, void *state, void *work);
    /* Put `state` into its initial form (instantiation, Reset); NULL: zero bytes. */
    int (*reset)(Instance *instance, double time, double *values, void *state, void *work);
    /* After SetFMUstate: bring derived data in `work` in line with the restored values and
     * state (`initialized` is zero if the restored state is before initialization). */
    int (*state_restored)(Instance *instance, double time, double *values, void *state, void *work,
                          int initialized);
    /* Check deserialised state bytes before they are accepted. */
    int (*check_state)(Instance *instance, const void *state);
    /* doStep from t over h: updates `values` (discrete outputs) and `state`. Returns FMI_OK,
     * FMI_WARNING, FMI_DISCARD (the model held its outputs and kept its state, message logged:
     * the last successful time stays t, the importer may retry from t or go on from t + h) or
     * FMI_ERROR (failure: the instance enters the error state). NULL: RK4 on the continuous
     * states. */
    FmiStatus (*do_step)(Instance *instance, double t, double h, double *values, void *state, void *work);
    /* Release what the model allocated with fmu_allocate (FreeInstance). */
    void (*free_model)(Instance *instance, void *state, void *work);
} ModelInfo;

#ifdef FMU_UNITY_BUILD
static const ModelInfo MODEL_INFO;
#else
extern const ModelInfo MODEL_INFO;
#endif

#endif /* FMU_MODEL_H */
