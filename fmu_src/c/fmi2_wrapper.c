/*
 * Generic, strict FMI 2.0 layer: see fmi2_wrapper.h for what a model provides.
 *
 * Error policy
 *  - A call that is out of sequence or has bad arguments (unknown value
 *    reference, wrong variable type, NaN/inf value, value the model rejects,
 *    bad step) is *rejected*: fmi2Error plus a logged message, and the
 *    instance is left exactly as it was.
 *  - A failure while computing (invalid parameters found at
 *    fmi2ExitInitializationMode, non-finite derivatives or outputs, a
 *    diverging step) puts the instance into the error state, where only
 *    fmi2Get*, fmi2SetFMUstate, the serialisation functions, fmi2Reset and
 *    fmi2FreeInstance are accepted (FMI 2.0, section 2.1.3).
 * Errors are always passed to the logger; other categories when enabled
 * (loggingOn of fmi2Instantiate sets all, fmi2SetDebugLogging all or the
 * listed ones).
 *
 * Bounded work: one fmi2DoStep of a model with states runs at most
 * MODEL_INFO.max_substeps RK4 substeps (FMU_DEFAULT_MAX_SUBSTEPS if 0); a
 * longer step is rejected with the limit in the message.
 *
 * No mutable globals: everything lives in the heap-allocated Instance.
 */
#include "fmu_platform.h" /* first: its feature-test macro precedes every system header */

#include <float.h>
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#include "fmi2_wrapper.h"

/* ---------------------------------------------------------------------------
 * states of the FMI 2.0 call sequence (bit flags, so a set is an OR) and the
 * states in which each function may be called (FMI 2.0 tables 2.2 and 4.2)
 * ------------------------------------------------------------------------ */
typedef enum {
    Instantiated = 1u << 0,
    InitializationMode = 1u << 1,
    EventMode = 1u << 2,          /* ME */
    ContinuousTimeMode = 1u << 3, /* ME */
    StepComplete = 1u << 4,       /* CS */
    Terminated = 1u << 5,
    ErrorState = 1u << 6
} ModelState;

#define ANY_STATE 0x7Fu
#define RUNNING (EventMode | ContinuousTimeMode | StepComplete)
#define BEFORE_RUNNING (Instantiated | InitializationMode)
#define READABLE (InitializationMode | RUNNING | Terminated | ErrorState)
#define SETTABLE (Instantiated | InitializationMode | RUNNING)

#define MASK_fmi2SetDebugLogging ANY_STATE
#define MASK_fmi2FreeInstance ANY_STATE
#define MASK_fmi2SetupExperiment Instantiated
#define MASK_fmi2EnterInitializationMode Instantiated
#define MASK_fmi2ExitInitializationMode InitializationMode
#define MASK_fmi2Terminate RUNNING
#define MASK_fmi2Reset ANY_STATE
#define MASK_fmi2GetReal READABLE
#define MASK_fmi2GetInteger READABLE
#define MASK_fmi2GetBoolean READABLE
#define MASK_fmi2GetString READABLE
#define MASK_fmi2SetReal SETTABLE
#define MASK_fmi2SetInteger SETTABLE
#define MASK_fmi2SetBoolean SETTABLE
#define MASK_fmi2SetString SETTABLE
#define MASK_fmi2GetFMUstate (ANY_STATE & ~ErrorState)
#define MASK_fmi2SetFMUstate ANY_STATE
#define MASK_fmi2FreeFMUstate ANY_STATE
#define MASK_fmi2SerializedFMUstateSize ANY_STATE
#define MASK_fmi2SerializeFMUstate ANY_STATE
#define MASK_fmi2DeSerializeFMUstate ANY_STATE
#define MASK_fmi2GetDirectionalDerivative (READABLE & ~ErrorState)
/* Model Exchange */
#define MASK_fmi2EnterEventMode ContinuousTimeMode
#define MASK_fmi2NewDiscreteStates EventMode
#define MASK_fmi2EnterContinuousTimeMode EventMode
#define MASK_fmi2CompletedIntegratorStep ContinuousTimeMode
#define MASK_fmi2SetTime (EventMode | ContinuousTimeMode)
#define MASK_fmi2SetContinuousStates ContinuousTimeMode
#define MASK_fmi2GetDerivatives READABLE
#define MASK_fmi2GetEventIndicators READABLE
#define MASK_fmi2GetContinuousStates READABLE
#define MASK_fmi2GetNominalsOfContinuousStates ANY_STATE
/* Co-Simulation */
#define MASK_fmi2SetRealInputDerivatives ANY_STATE /* always refused: canInterpolateInputs = false */
#define MASK_fmi2GetRealOutputDerivatives ANY_STATE
#define MASK_fmi2DoStep StepComplete
#define MASK_fmi2CancelStep ANY_STATE
#define MASK_fmi2GetStatus ANY_STATE
#define MASK_fmi2GetRealStatus ANY_STATE
#define MASK_fmi2GetIntegerStatus ANY_STATE
#define MASK_fmi2GetBooleanStatus ANY_STATE
#define MASK_fmi2GetStringStatus ANY_STATE

static const char *state_name(ModelState state) {
    switch (state) {
    case Instantiated: return "Instantiated";
    case InitializationMode: return "Initialization Mode";
    case EventMode: return "Event Mode";
    case ContinuousTimeMode: return "Continuous-Time Mode";
    case StepComplete: return "Step Complete";
    case Terminated: return "Terminated";
    case ErrorState: return "Error";
    }
    return "?";
}

static int is_valid_state(uint32_t state) {
    return state != 0 && (state & (state - 1)) == 0 && (state & ANY_STATE) == state;
}

static const char *const LOG_CATEGORY_NAMES[N_LOG_CATEGORIES] = {"logEvents", "logStatusWarning",
                                                                 "logStatusError", "logCalls"};

struct Instance {
    fmi2CallbackFunctions callbacks;
    char *name;
    fmi2Type type;
    ModelState state;
    int category_enabled[N_LOG_CATEGORIES]; /* set by loggingOn and fmi2SetDebugLogging */

    double time;
    /* after fmi2Discard of the step [time, discarded_end] the importer may retry it from time or go on
     * from discarded_end (a fixed-step master that ignores the status does that) */
    int discard_pending;
    double discarded_end;
    fmi2Boolean stop_time_defined;
    double stop_time;
    double *values; /* indexed by value reference */
    int derivatives_stale;
    int outputs_stale;          /* VAR_OUTPUT */
    int initial_outputs_stale;  /* VAR_DISCRETE_OUTPUT before initialization */

    void *model_state; /* MODEL_INFO.state_bytes, part of FMU states */
    void *model_work;  /* MODEL_INFO.workspace_bytes, scratch and derived data */
    /* scratch of fmi2DoStep and fmi2GetDirectionalDerivative */
    double *stage_values;
    double *seed;
    double *sensitivity;
    double *rk_start;
    double *rk_sum;
};

/* ---------------------------------------------------------------------------
 * logging
 * ------------------------------------------------------------------------ */
/* The logger is printf-like and some importers hand the message on without
 * formatting it: so the text goes in as the format with every '%' doubled,
 * and prints verbatim either way. The text is sized by a first vsnprintf
 * pass, so long messages are not cut (a stack buffer serves the common case). */
static void log_va(const fmi2CallbackFunctions *callbacks, const char *instance_name, fmi2Status status,
                   LogCategory category, const char *format, va_list args) {
    char buffer[1024];
    char escaped_buffer[2 * sizeof buffer];
    char *text = buffer, *escaped = escaped_buffer;
    size_t j = 0;
    int length;
    va_list copy;
    if (callbacks == NULL || callbacks->logger == NULL) return;
    va_copy(copy, args);
    length = vsnprintf(buffer, sizeof buffer, format, copy);
    va_end(copy);
    if (length < 0) return;
    if ((size_t)length >= sizeof buffer && callbacks->allocateMemory != NULL && callbacks->freeMemory != NULL) {
        text = callbacks->allocateMemory((size_t)length + 1, 1);
        escaped = callbacks->allocateMemory(2 * (size_t)length + 1, 1);
        if (text == NULL || escaped == NULL) { /* out of memory: the message is cut */
            if (text != NULL) callbacks->freeMemory(text);
            if (escaped != NULL) callbacks->freeMemory(escaped);
            text = buffer;
            escaped = escaped_buffer;
        } else {
            vsnprintf(text, (size_t)length + 1, format, args);
        }
    }
    for (size_t i = 0; text[i] != '\0'; i++) {
        if (text[i] == '%') escaped[j++] = '%';
        escaped[j++] = text[i];
    }
    escaped[j] = '\0';
    callbacks->logger(callbacks->componentEnvironment, instance_name ? instance_name : "?", status,
                      LOG_CATEGORY_NAMES[category], escaped);
    if (text != buffer) callbacks->freeMemory(text);
    if (escaped != escaped_buffer) callbacks->freeMemory(escaped);
}

static int category_active(const Instance *inst, LogCategory category) {
    return inst->category_enabled[category];
}

static void log_event(Instance *inst, const char *format, ...)
    FMU_PRINTF_FORMAT(2, 3)
    ;
static void log_event(Instance *inst, const char *format, ...) {
    va_list args;
    if (!category_active(inst, LOG_EVENTS)) return;
    va_start(args, format);
    log_va(&inst->callbacks, inst->name, fmi2OK, LOG_EVENTS, format, args);
    va_end(args);
}

FMU_LINKAGE void fmu_log(Instance *inst, fmi2Status status, LogCategory category, const char *format, ...) {
    va_list args;
    if (inst == NULL || (unsigned)category >= N_LOG_CATEGORIES) return;
    if (status < fmi2Discard && !category_active(inst, category)) return;
    va_start(args, format);
    log_va(&inst->callbacks, inst->name, status, category, format, args);
    va_end(args);
}

FMU_LINKAGE void fmu_log_error(Instance *inst, const char *format, ...) {
    va_list args;
    va_start(args, format);
    log_va(&inst->callbacks, inst->name, fmi2Error, LOG_STATUS_ERROR, format, args);
    va_end(args);
}

static fmi2Status reject(Instance *inst, const char *format, ...)
    FMU_PRINTF_FORMAT(2, 3)
    ;
static fmi2Status fail(Instance *inst, const char *format, ...)
    FMU_PRINTF_FORMAT(2, 3)
    ;

/* Rejected call: log, leave the instance untouched. */
static fmi2Status reject(Instance *inst, const char *format, ...) {
    va_list args;
    va_start(args, format);
    log_va(&inst->callbacks, inst->name, fmi2Error, LOG_STATUS_ERROR, format, args);
    va_end(args);
    return fmi2Error;
}

/* Failure while computing: log and enter the error state. */
static fmi2Status fail(Instance *inst, const char *format, ...) {
    va_list args;
    va_start(args, format);
    log_va(&inst->callbacks, inst->name, fmi2Error, LOG_STATUS_ERROR, format, args);
    va_end(args);
    inst->state = ErrorState;
    return fmi2Error;
}

/* Trace of every FMI call (category logCalls, off unless enabled). */
static void log_call(Instance *inst, const char *function) {
    const fmi2CallbackFunctions *callbacks = &inst->callbacks;
    if (!category_active(inst, LOG_CALLS) || callbacks->logger == NULL) return;
    callbacks->logger(callbacks->componentEnvironment, inst->name, fmi2OK, LOG_CATEGORY_NAMES[LOG_CALLS],
                      function); /* function names contain no '%' */
}

/* Entry check of every instance function: known instance, right interface
 * (ANY_TYPE, fmi2ModelExchange or fmi2CoSimulation), allowed state. */
#define ANY_TYPE (-1)

static int call_allowed(Instance *inst, const char *function, int required_type, unsigned allowed_states) {
    if (inst == NULL) return 0; /* nobody to log to */
    log_call(inst, function);
    if (required_type != ANY_TYPE && (int)inst->type != required_type) {
        reject(inst, "%s: only available for %s", function,
               required_type == fmi2ModelExchange ? "Model Exchange" : "Co-Simulation");
        return 0;
    }
    if (!(inst->state & allowed_states)) {
        reject(inst, "%s: not allowed in state %s", function, state_name(inst->state));
        return 0;
    }
    return 1;
}

/* BEGIN(fmi2X, type): `inst` from `c`, checked against MASK_fmi2X. */
#define BEGIN(F, required_type)                                                \
    Instance *inst = (Instance *)c;                                            \
    if (!call_allowed(inst, #F, (required_type), MASK_##F)) return fmi2Error

#define REQUIRE_POINTER(function, pointer)                                     \
    if ((pointer) == NULL) return reject(inst, "%s: argument %s is NULL", function, #pointer)

/* ---------------------------------------------------------------------------
 * memory
 * ------------------------------------------------------------------------ */
static void *allocate(const fmi2CallbackFunctions *callbacks, size_t count, size_t size) {
    return callbacks->allocateMemory(count, size); /* zero-initialised (calloc semantics) */
}

static void release(const fmi2CallbackFunctions *callbacks, void *pointer) {
    if (pointer != NULL) callbacks->freeMemory(pointer);
}

FMU_LINKAGE void *fmu_allocate(Instance *inst, size_t count, size_t size) {
    return allocate(&inst->callbacks, count ? count : 1, size ? size : 1);
}

FMU_LINKAGE void fmu_release(Instance *inst, void *pointer) { release(&inst->callbacks, pointer); }

FMU_LINKAGE const fmi2CallbackFunctions *fmu_callbacks(const Instance *inst) { return &inst->callbacks; }

static void free_instance(Instance *inst) {
    const fmi2CallbackFunctions callbacks = inst->callbacks;
    if (MODEL_INFO.free_model != NULL && inst->model_state != NULL && inst->model_work != NULL)
        MODEL_INFO.free_model(inst, inst->model_state, inst->model_work);
    release(&callbacks, inst->name);
    release(&callbacks, inst->values);
    release(&callbacks, inst->model_state);
    release(&callbacks, inst->model_work);
    release(&callbacks, inst->stage_values);
    release(&callbacks, inst->seed);
    release(&callbacks, inst->sensitivity);
    release(&callbacks, inst->rk_start);
    release(&callbacks, inst->rk_sum);
    release(&callbacks, inst);
}

/* ---------------------------------------------------------------------------
 * variables
 * ------------------------------------------------------------------------ */
static const char *variable_name(fmi2ValueReference vr) {
    return vr < MODEL_INFO.n_variables ? MODEL_INFO.variables[vr].name : "?";
}

static VariableKind variable_kind(fmi2ValueReference vr) { return MODEL_INFO.variables[vr].kind; }

static VariableType variable_type(fmi2ValueReference vr) { return MODEL_INFO.variables[vr].type; }

static void mark_stale(Instance *inst) {
    inst->derivatives_stale = 1;
    inst->outputs_stale = 1;
    if (inst->state & BEFORE_RUNNING) inst->initial_outputs_stale = 1;
}

/* Start values and the model's initial state (fmi2Instantiate, fmi2Reset). */
static int set_start_values(Instance *inst) {
    for (size_t vr = 0; vr < MODEL_INFO.n_variables; vr++) inst->values[vr] = MODEL_INFO.variables[vr].start;
    inst->derivatives_stale = 1;
    inst->outputs_stale = 1;
    inst->initial_outputs_stale = 1;
    memset(inst->model_state, 0, MODEL_INFO.state_bytes ? MODEL_INFO.state_bytes : 1);
    if (MODEL_INFO.reset != NULL)
        return MODEL_INFO.reset(inst, inst->time, inst->values, inst->model_state, inst->model_work);
    return 0;
}

static fmi2Status refresh_derivatives(Instance *inst, const char *function) {
    if (!inst->derivatives_stale || MODEL_INFO.n_states == 0) return fmi2OK;
    if (MODEL_INFO.compute_derivatives(inst, inst->values, inst->model_work) != 0)
        return fail(inst, "%s: the model failed to compute the derivatives", function);
    for (size_t i = 0; i < MODEL_INFO.n_states; i++) {
        const fmi2ValueReference vr = MODEL_INFO.first_derivative + (fmi2ValueReference)i;
        if (!isfinite(inst->values[vr]))
            return fail(inst, "%s: %s = %g at t = %.17g (states or inputs outside the model's domain)",
                        function, variable_name(vr), inst->values[vr], inst->time);
    }
    inst->derivatives_stale = 0;
    return fmi2OK;
}

/* Every value of `kind` finite, else fail naming the first that is not. */
static fmi2Status check_finite(Instance *inst, const char *function, VariableKind kind) {
    for (fmi2ValueReference vr = 0; vr < MODEL_INFO.n_variables; vr++) {
        if (variable_kind(vr) == kind && !isfinite(inst->values[vr]))
            return fail(inst, "%s: output %s = %g at t = %.17g", function, variable_name(vr), inst->values[vr],
                        inst->time);
    }
    return fmi2OK;
}

static fmi2Status refresh_outputs(Instance *inst, const char *function) {
    if (!inst->outputs_stale || MODEL_INFO.compute_outputs == NULL) return fmi2OK;
    if (MODEL_INFO.compute_outputs(inst, inst->values, inst->model_work) != 0)
        return fail(inst, "%s: the model failed to compute the outputs", function);
    if (check_finite(inst, function, VAR_OUTPUT) != fmi2OK) return fmi2Error;
    inst->outputs_stale = 0;
    return fmi2OK;
}

/* Discrete outputs read before initialization is complete: from the values set so far. */
static fmi2Status refresh_initial_outputs(Instance *inst, const char *function) {
    if (!(inst->state & BEFORE_RUNNING) || !inst->initial_outputs_stale || MODEL_INFO.initial_outputs == NULL)
        return fmi2OK;
    if (MODEL_INFO.initial_outputs(inst, inst->time, inst->values, inst->model_state, inst->model_work) != 0)
        return fail(inst, "%s: the model failed to compute its outputs from the values set so far", function);
    if (check_finite(inst, function, VAR_DISCRETE_OUTPUT) != fmi2OK) return fmi2Error;
    inst->initial_outputs_stale = 0;
    return fmi2OK;
}

static fmi2Status refresh_for_reading(Instance *inst, const char *function, fmi2ValueReference vr) {
    switch (variable_kind(vr)) {
    case VAR_DERIVATIVE: return refresh_derivatives(inst, function);
    case VAR_OUTPUT: return refresh_outputs(inst, function);
    case VAR_DISCRETE_OUTPUT: return refresh_initial_outputs(inst, function);
    default: return fmi2OK;
    }
}

/* Why a variable of this kind cannot be set now (NULL if it can). */
static const char *not_settable_reason(const Instance *inst, VariableKind kind) {
    switch (kind) {
    case VAR_PARAMETER:
        return (inst->state & BEFORE_RUNNING) ? NULL : "parameters are fixed after initialization";
    case VAR_STATE:
        if (inst->state & BEFORE_RUNNING) return NULL;
        return inst->type == fmi2ModelExchange ? "states are set with fmi2SetContinuousStates in Continuous-Time Mode"
                                               : "states are outputs of the Co-Simulation FMU";
    case VAR_INPUT:
        return (inst->state & SETTABLE) ? NULL : "inputs cannot be set in this state";
    case VAR_DERIVATIVE:
    case VAR_OUTPUT:
    case VAR_DISCRETE_OUTPUT:
        return "computed variables cannot be set";
    }
    return "unknown variable kind";
}

/* ---------------------------------------------------------------------------
 * inquire platform and version, logging
 * ------------------------------------------------------------------------ */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    int enabled[N_LOG_CATEGORIES];
    BEGIN(fmi2SetDebugLogging, ANY_TYPE);
    memcpy(enabled, inst->category_enabled, sizeof enabled);
    if (nCategories == 0) {
        for (int i = 0; i < N_LOG_CATEGORIES; i++) enabled[i] = loggingOn ? 1 : 0;
    } else {
        REQUIRE_POINTER("fmi2SetDebugLogging", categories);
    }
    for (size_t j = 0; j < nCategories; j++) {
        int found = 0;
        if (categories[j] == NULL) return reject(inst, "fmi2SetDebugLogging: category %zu is NULL", j);
        if (strcmp(categories[j], "logAll") == 0) {
            for (int i = 0; i < N_LOG_CATEGORIES; i++) enabled[i] = loggingOn ? 1 : 0;
            continue;
        }
        for (int i = 0; i < N_LOG_CATEGORIES; i++) {
            if (strcmp(categories[j], LOG_CATEGORY_NAMES[i]) == 0) {
                enabled[i] = loggingOn ? 1 : 0;
                found = 1;
            }
        }
        if (!found) return reject(inst, "fmi2SetDebugLogging: unknown log category \"%s\"", categories[j]);
    }
    memcpy(inst->category_enabled, enabled, sizeof enabled);
    return fmi2OK;
}

/* ---------------------------------------------------------------------------
 * creation and destruction
 * ------------------------------------------------------------------------ */
static void log_without_instance(const fmi2CallbackFunctions *callbacks, const char *name, const char *format, ...)
    FMU_PRINTF_FORMAT(3, 4)
    ;
static void log_without_instance(const fmi2CallbackFunctions *callbacks, const char *name, const char *format, ...) {
    va_list args;
    va_start(args, format);
    log_va(callbacks, name, fmi2Error, LOG_STATUS_ERROR, format, args);
    va_end(args);
}

static const char *interface_name(fmi2Type type) {
    return type == fmi2ModelExchange ? "Model Exchange" : "Co-Simulation";
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    Instance *inst;
    const size_t n = MODEL_INFO.n_variables;
    const size_t nx = MODEL_INFO.n_states;
    (void)fmuResourceLocation; /* no model uses resources */
    (void)visible;             /* no user interface */
    if (functions == NULL) return NULL;
    if (functions->allocateMemory == NULL || functions->freeMemory == NULL) {
        log_without_instance(functions, instanceName, "fmi2Instantiate: allocateMemory and freeMemory are required");
        return NULL;
    }
    if (instanceName == NULL || instanceName[0] == '\0') {
        log_without_instance(functions, "?", "fmi2Instantiate: instanceName must be a non-empty string");
        return NULL;
    }
    if (fmuType != fmi2ModelExchange && fmuType != fmi2CoSimulation) {
        log_without_instance(functions, instanceName, "fmi2Instantiate: unknown fmuType %d", (int)fmuType);
        return NULL;
    }
    if (!(MODEL_INFO.interfaces &
          (fmuType == fmi2ModelExchange ? INTERFACE_MODEL_EXCHANGE : INTERFACE_CO_SIMULATION))) {
        log_without_instance(functions, instanceName, "fmi2Instantiate: this FMU does not implement %s (fmuType %d)",
                             interface_name(fmuType), (int)fmuType);
        return NULL;
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, MODEL_INFO.guid) != 0) {
        log_without_instance(functions, instanceName,
                             "fmi2Instantiate: GUID \"%s\" does not match the binary's \"%s\" "
                             "(modelDescription.xml and binary from different builds?)",
                             fmuGUID ? fmuGUID : "(null)", MODEL_INFO.guid);
        return NULL;
    }
    inst = allocate(functions, 1, sizeof *inst);
    if (inst == NULL) {
        log_without_instance(functions, instanceName, "fmi2Instantiate: out of memory");
        return NULL;
    }
    inst->callbacks = *functions;
    inst->name = allocate(functions, strlen(instanceName) + 1, 1);
    inst->values = allocate(functions, n ? n : 1, sizeof(double));
    inst->model_state = allocate(functions, MODEL_INFO.state_bytes ? MODEL_INFO.state_bytes : 1, 1);
    inst->model_work = allocate(functions, MODEL_INFO.workspace_bytes ? MODEL_INFO.workspace_bytes : 1, 1);
    inst->stage_values = allocate(functions, n ? n : 1, sizeof(double));
    inst->seed = allocate(functions, n ? n : 1, sizeof(double));
    inst->sensitivity = allocate(functions, n ? n : 1, sizeof(double));
    inst->rk_start = allocate(functions, nx ? nx : 1, sizeof(double));
    inst->rk_sum = allocate(functions, nx ? nx : 1, sizeof(double));
    if (!inst->name || !inst->values || !inst->model_state || !inst->model_work || !inst->stage_values ||
        !inst->seed || !inst->sensitivity || !inst->rk_start || !inst->rk_sum) {
        log_without_instance(functions, instanceName, "fmi2Instantiate: out of memory");
        free_instance(inst);
        return NULL;
    }
    memcpy(inst->name, instanceName, strlen(instanceName) + 1);
    inst->type = fmuType;
    inst->state = Instantiated;
    for (int i = 0; i < N_LOG_CATEGORIES; i++) inst->category_enabled[i] = loggingOn ? 1 : 0;
    if (set_start_values(inst) != 0) {
        log_without_instance(functions, instanceName, "fmi2Instantiate: the model could not be initialised");
        free_instance(inst);
        return NULL;
    }
    log_event(inst, "instantiated as %s", interface_name(fmuType));
    return inst;
}

void fmi2FreeInstance(fmi2Component c) {
    Instance *inst = (Instance *)c;
    if (inst == NULL) return;
    (void)call_allowed(inst, "fmi2FreeInstance", ANY_TYPE, MASK_fmi2FreeInstance);
    free_instance(inst);
}

/* ---------------------------------------------------------------------------
 * initialization, termination, reset
 * ------------------------------------------------------------------------ */
fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    BEGIN(fmi2SetupExperiment, ANY_TYPE);
    (void)toleranceDefined; /* no internal error control */
    (void)tolerance;
    if (!isfinite(startTime)) return reject(inst, "fmi2SetupExperiment: startTime = %g is not finite", startTime);
    if (stopTimeDefined && !(stopTime >= startTime))
        return reject(inst, "fmi2SetupExperiment: stopTime = %g is before startTime = %g", stopTime, startTime);
    inst->time = startTime;
    inst->discard_pending = 0;
    inst->stop_time_defined = stopTimeDefined ? fmi2True : fmi2False;
    inst->stop_time = stopTimeDefined ? stopTime : 0.0;
    inst->initial_outputs_stale = 1; /* they may depend on the time */
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    BEGIN(fmi2EnterInitializationMode, ANY_TYPE);
    inst->state = InitializationMode;
    log_event(inst, "entered Initialization Mode at t = %g", inst->time);
    return fmi2OK;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    const char *function = "fmi2ExitInitializationMode";
    fmi2Status status;
    BEGIN(fmi2ExitInitializationMode, ANY_TYPE);
    if (MODEL_INFO.n_states > 0) {
        const double max_step = inst->values[MODEL_INFO.cs_max_step];
        if (!(max_step > 0.0))
            return fail(inst, "%s: %s = %g must be > 0", function, variable_name(MODEL_INFO.cs_max_step), max_step);
    }
    if (MODEL_INFO.check_initialization && MODEL_INFO.check_initialization(inst, inst->values, inst->model_work) != 0)
        return fail(inst, "%s: invalid start values or parameters (see the messages above)", function);
    if (MODEL_INFO.exit_initialization &&
        MODEL_INFO.exit_initialization(inst, inst->time, inst->values, inst->model_state, inst->model_work) != 0)
        return fail(inst, "%s: the model could not be initialised (see the messages above)", function);
    inst->initial_outputs_stale = 0;
    status = check_finite(inst, function, VAR_DISCRETE_OUTPUT);
    if (status == fmi2OK) status = refresh_derivatives(inst, function);
    if (status == fmi2OK) status = refresh_outputs(inst, function);
    if (status != fmi2OK) return status;
    inst->state = inst->type == fmi2ModelExchange ? EventMode : StepComplete;
    log_event(inst, "initialization done, now in %s", state_name(inst->state));
    return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    BEGIN(fmi2Terminate, ANY_TYPE);
    inst->state = Terminated;
    log_event(inst, "terminated at t = %g", inst->time);
    return fmi2OK;
}

fmi2Status fmi2Reset(fmi2Component c) {
    BEGIN(fmi2Reset, ANY_TYPE);
    inst->time = 0.0;
    inst->discard_pending = 0;
    inst->stop_time_defined = fmi2False;
    inst->stop_time = 0.0;
    inst->state = Instantiated;
    if (set_start_values(inst) != 0) return fail(inst, "fmi2Reset: the model could not be reset");
    log_event(inst, "reset to the start values");
    return fmi2OK;
}

/* ---------------------------------------------------------------------------
 * getting and setting variable values
 * ------------------------------------------------------------------------ */
static fmi2Status check_value_references(Instance *inst, const char *function, const fmi2ValueReference vr[],
                                         size_t nvr) {
    for (size_t i = 0; i < nvr; i++) {
        if (vr[i] >= MODEL_INFO.n_variables)
            return reject(inst, "%s: unknown value reference %u", function, (unsigned)vr[i]);
    }
    return fmi2OK;
}

static const char *type_name(VariableType type) { return type == TYPE_INTEGER ? "Integer" : "Real"; }

static fmi2Status check_types(Instance *inst, const char *function, const fmi2ValueReference vr[], size_t nvr,
                              VariableType type) {
    if (check_value_references(inst, function, vr, nvr) != fmi2OK) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) {
        if (variable_type(vr[i]) != type)
            return reject(inst, "%s: %s (value reference %u) is a variable of type %s, not %s", function,
                          variable_name(vr[i]), (unsigned)vr[i], type_name(variable_type(vr[i])), type_name(type));
    }
    return fmi2OK;
}

/* Values of vr[] into value[] (as doubles), refreshing computed ones first. */
static fmi2Status get_values(Instance *inst, const char *function, const fmi2ValueReference vr[], size_t nvr,
                             VariableType type, double *real_value, fmi2Integer *integer_value) {
    if (check_types(inst, function, vr, nvr, type) != fmi2OK) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) {
        if (refresh_for_reading(inst, function, vr[i]) != fmi2OK) return fmi2Error;
        if (real_value != NULL) real_value[i] = inst->values[vr[i]];
        else integer_value[i] = (fmi2Integer)inst->values[vr[i]];
    }
    return fmi2OK;
}

/* All or nothing: every value is validated before any is stored. */
static fmi2Status set_values(Instance *inst, const char *function, const fmi2ValueReference vr[], size_t nvr,
                             VariableType type, const double *real_value, const fmi2Integer *integer_value) {
    const int parameters_fixed = !(inst->state & BEFORE_RUNNING);
    if (check_types(inst, function, vr, nvr, type) != fmi2OK) return fmi2Error;
    for (size_t i = 0; i < nvr; i++) {
        const VariableKind kind = variable_kind(vr[i]);
        const double value = real_value != NULL ? real_value[i] : (double)integer_value[i];
        const char *reason = not_settable_reason(inst, kind);
        if (reason != NULL)
            return reject(inst, "%s: %s (value reference %u) cannot be set in %s: %s", function,
                          variable_name(vr[i]), (unsigned)vr[i], state_name(inst->state), reason);
        if (!isfinite(value) && !(kind == VAR_INPUT && MODEL_INFO.non_finite_inputs_allowed))
            return reject(inst, "%s: %s = %g rejected (values must be finite)", function, variable_name(vr[i]),
                          value);
        if (MODEL_INFO.check_value &&
            MODEL_INFO.check_value(inst, inst->values, vr[i], value, parameters_fixed, inst->model_work) != 0)
            return reject(inst, "%s: %s = %.17g rejected", function, variable_name(vr[i]), value);
    }
    for (size_t i = 0; i < nvr; i++)
        inst->values[vr[i]] = real_value != NULL ? real_value[i] : (double)integer_value[i];
    mark_stale(inst);
    return fmi2OK;
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    BEGIN(fmi2GetReal, ANY_TYPE);
    if (nvr == 0) return fmi2OK;
    REQUIRE_POINTER("fmi2GetReal", vr);
    REQUIRE_POINTER("fmi2GetReal", value);
    return get_values(inst, "fmi2GetReal", vr, nvr, TYPE_REAL, value, NULL);
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    BEGIN(fmi2GetInteger, ANY_TYPE);
    if (nvr == 0) return fmi2OK;
    REQUIRE_POINTER("fmi2GetInteger", vr);
    REQUIRE_POINTER("fmi2GetInteger", value);
    return get_values(inst, "fmi2GetInteger", vr, nvr, TYPE_INTEGER, NULL, value);
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    BEGIN(fmi2SetReal, ANY_TYPE);
    if (nvr == 0) return fmi2OK;
    REQUIRE_POINTER("fmi2SetReal", vr);
    REQUIRE_POINTER("fmi2SetReal", value);
    return set_values(inst, "fmi2SetReal", vr, nvr, TYPE_REAL, value, NULL);
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    BEGIN(fmi2SetInteger, ANY_TYPE);
    if (nvr == 0) return fmi2OK;
    REQUIRE_POINTER("fmi2SetInteger", vr);
    REQUIRE_POINTER("fmi2SetInteger", value);
    return set_values(inst, "fmi2SetInteger", vr, nvr, TYPE_INTEGER, NULL, value);
}

/* No model has Boolean or String variables: any value reference is unknown. */
static fmi2Status no_variables_of_type(Instance *inst, const char *function, size_t nvr,
                                       const fmi2ValueReference vr[]) {
    if (nvr == 0) return fmi2OK;
    REQUIRE_POINTER(function, vr);
    return reject(inst, "%s: unknown value reference %u (the model has no variables of this type)", function,
                  (unsigned)vr[0]);
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    BEGIN(fmi2GetBoolean, ANY_TYPE);
    (void)value;
    return no_variables_of_type(inst, "fmi2GetBoolean", nvr, vr);
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    BEGIN(fmi2GetString, ANY_TYPE);
    (void)value;
    return no_variables_of_type(inst, "fmi2GetString", nvr, vr);
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    BEGIN(fmi2SetBoolean, ANY_TYPE);
    (void)value;
    return no_variables_of_type(inst, "fmi2SetBoolean", nvr, vr);
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    BEGIN(fmi2SetString, ANY_TYPE);
    (void)value;
    return no_variables_of_type(inst, "fmi2SetString", nvr, vr);
}

/* ---------------------------------------------------------------------------
 * FMU state: snapshots and their serialisation
 * ------------------------------------------------------------------------ */
#define SNAPSHOT_MAGIC 0x46574d5553544132ull /* "FWMUSTA2" */
/* Version of the wrapper's part of the serialised layout (the model's part is
 * versioned by its serial_magic). */
#define SERIAL_FORMAT_VERSION 2u

typedef struct {
    uint64_t magic;
    uint32_t type;
    uint32_t state;
    double time;
    uint32_t stop_time_defined;
    double stop_time;
    uint32_t derivatives_stale;
    uint32_t outputs_stale;
    uint32_t initial_outputs_stale;
    double values[]; /* n_variables doubles, then state_bytes bytes of model state */
} Snapshot;

static size_t snapshot_bytes(void) {
    return sizeof(Snapshot) + MODEL_INFO.n_variables * sizeof(double) + MODEL_INFO.state_bytes;
}

static unsigned char *snapshot_model_state(const Snapshot *snapshot) {
    return (unsigned char *)(snapshot->values + MODEL_INFO.n_variables);
}

static void take_snapshot(const Instance *inst, Snapshot *snapshot) {
    snapshot->magic = SNAPSHOT_MAGIC;
    snapshot->type = (uint32_t)inst->type;
    snapshot->state = (uint32_t)inst->state;
    snapshot->time = inst->time;
    snapshot->stop_time_defined = (uint32_t)inst->stop_time_defined;
    snapshot->stop_time = inst->stop_time;
    snapshot->derivatives_stale = (uint32_t)inst->derivatives_stale;
    snapshot->outputs_stale = (uint32_t)inst->outputs_stale;
    snapshot->initial_outputs_stale = (uint32_t)inst->initial_outputs_stale;
    memcpy(snapshot->values, inst->values, MODEL_INFO.n_variables * sizeof(double));
    memcpy(snapshot_model_state(snapshot), inst->model_state, MODEL_INFO.state_bytes);
}

static fmi2Status check_snapshot(Instance *inst, const char *function, const Snapshot *snapshot) {
    if (snapshot->magic != SNAPSHOT_MAGIC)
        return reject(inst, "%s: not an FMU state of this model (or already freed)", function);
    if (snapshot->type != (uint32_t)inst->type)
        return reject(inst, "%s: FMU state of a %s instance cannot be set in a %s instance", function,
                      interface_name((fmi2Type)snapshot->type), interface_name(inst->type));
    if (!is_valid_state(snapshot->state)) return reject(inst, "%s: corrupt FMU state", function);
    return fmi2OK;
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    const char *function = "fmi2GetFMUstate";
    Snapshot *snapshot;
    BEGIN(fmi2GetFMUstate, ANY_TYPE);
    REQUIRE_POINTER(function, FMUstate);
    snapshot = (Snapshot *)*FMUstate;
    if (snapshot != NULL) { /* overwrite a state obtained earlier */
        if (snapshot->magic != SNAPSHOT_MAGIC)
            return reject(inst, "%s: *FMUstate is neither NULL nor an FMU state of this model", function);
    } else {
        snapshot = allocate(&inst->callbacks, 1, snapshot_bytes());
        if (snapshot == NULL) return reject(inst, "%s: out of memory", function);
    }
    take_snapshot(inst, snapshot);
    *FMUstate = snapshot;
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    const char *function = "fmi2SetFMUstate";
    const Snapshot *snapshot = (const Snapshot *)FMUstate;
    BEGIN(fmi2SetFMUstate, ANY_TYPE);
    REQUIRE_POINTER(function, FMUstate);
    if (check_snapshot(inst, function, snapshot) != fmi2OK) return fmi2Error;
    inst->state = (ModelState)snapshot->state;
    inst->time = snapshot->time;
    inst->discard_pending = 0;
    inst->stop_time_defined = snapshot->stop_time_defined ? fmi2True : fmi2False;
    inst->stop_time = snapshot->stop_time;
    inst->derivatives_stale = (int)snapshot->derivatives_stale;
    inst->outputs_stale = (int)snapshot->outputs_stale;
    inst->initial_outputs_stale = (int)snapshot->initial_outputs_stale;
    memcpy(inst->values, snapshot->values, MODEL_INFO.n_variables * sizeof(double));
    memcpy(inst->model_state, snapshot_model_state(snapshot), MODEL_INFO.state_bytes);
    if (MODEL_INFO.state_restored &&
        MODEL_INFO.state_restored(inst, inst->time, inst->values, inst->model_state, inst->model_work,
                                  !(inst->state & BEFORE_RUNNING)) != 0)
        return fail(inst, "%s: the model could not restore its derived data", function);
    log_event(inst, "FMU state restored (t = %g, %s)", inst->time, state_name(inst->state));
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    const char *function = "fmi2FreeFMUstate";
    Snapshot *snapshot;
    BEGIN(fmi2FreeFMUstate, ANY_TYPE);
    REQUIRE_POINTER(function, FMUstate);
    snapshot = (Snapshot *)*FMUstate;
    if (snapshot == NULL) return fmi2OK;
    if (snapshot->magic != SNAPSHOT_MAGIC) return reject(inst, "%s: not an FMU state of this model", function);
    snapshot->magic = 0; /* catches a second free or use of the freed state, best effort */
    release(&inst->callbacks, snapshot);
    *FMUstate = NULL;
    return fmi2OK;
}

/* Serialised layout (host byte order): the model's serial magic, the wrapper's
 * format version, GUID length and bytes, the snapshot's fields in declaration
 * order, the values, the size of the model state and its bytes. The GUID
 * binds the bytes to one build of the model. */
static size_t serialized_bytes(void) {
    const size_t guid_length = strlen(MODEL_INFO.guid);
    return sizeof MODEL_INFO.serial_magic + 2 * sizeof(uint32_t) + guid_length + 5 * sizeof(uint32_t) +
           sizeof(uint64_t) + 2 * sizeof(double) + sizeof(uint32_t) + MODEL_INFO.n_variables * sizeof(double) +
           sizeof(uint64_t) + MODEL_INFO.state_bytes;
}

typedef struct {
    unsigned char *data;
    size_t size;
    size_t position;
    int overflow;
} ByteCursor;

static void put_bytes(ByteCursor *cursor, const void *source, size_t n) {
    if (cursor->position + n > cursor->size) {
        cursor->overflow = 1;
        return;
    }
    if (n > 0) memcpy(cursor->data + cursor->position, source, n);
    cursor->position += n;
}

static void get_bytes(ByteCursor *cursor, void *target, size_t n) {
    if (cursor->position + n > cursor->size) {
        cursor->overflow = 1;
        memset(target, 0, n);
        return;
    }
    if (n > 0) memcpy(target, cursor->data + cursor->position, n);
    cursor->position += n;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    const char *function = "fmi2SerializedFMUstateSize";
    BEGIN(fmi2SerializedFMUstateSize, ANY_TYPE);
    REQUIRE_POINTER(function, FMUstate);
    REQUIRE_POINTER(function, size);
    if (check_snapshot(inst, function, (const Snapshot *)FMUstate) != fmi2OK) return fmi2Error;
    *size = serialized_bytes();
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    const char *function = "fmi2SerializeFMUstate";
    const Snapshot *snapshot = (const Snapshot *)FMUstate;
    const uint32_t version = SERIAL_FORMAT_VERSION;
    ByteCursor cursor;
    uint32_t guid_length;
    uint64_t n_variables = MODEL_INFO.n_variables, state_bytes = MODEL_INFO.state_bytes;
    BEGIN(fmi2SerializeFMUstate, ANY_TYPE);
    REQUIRE_POINTER(function, FMUstate);
    REQUIRE_POINTER(function, serializedState);
    if (check_snapshot(inst, function, snapshot) != fmi2OK) return fmi2Error;
    if (size < serialized_bytes())
        return reject(inst, "%s: buffer of %zu bytes, %zu needed", function, size, serialized_bytes());
    cursor.data = (unsigned char *)serializedState;
    cursor.size = size;
    cursor.position = 0;
    cursor.overflow = 0;
    guid_length = (uint32_t)strlen(MODEL_INFO.guid);
    put_bytes(&cursor, MODEL_INFO.serial_magic, sizeof MODEL_INFO.serial_magic);
    put_bytes(&cursor, &version, sizeof version);
    put_bytes(&cursor, &guid_length, sizeof guid_length);
    put_bytes(&cursor, MODEL_INFO.guid, guid_length);
    put_bytes(&cursor, &snapshot->type, sizeof snapshot->type);
    put_bytes(&cursor, &snapshot->state, sizeof snapshot->state);
    put_bytes(&cursor, &snapshot->derivatives_stale, sizeof snapshot->derivatives_stale);
    put_bytes(&cursor, &snapshot->outputs_stale, sizeof snapshot->outputs_stale);
    put_bytes(&cursor, &snapshot->initial_outputs_stale, sizeof snapshot->initial_outputs_stale);
    put_bytes(&cursor, &n_variables, sizeof n_variables);
    put_bytes(&cursor, &snapshot->time, sizeof snapshot->time);
    put_bytes(&cursor, &snapshot->stop_time, sizeof snapshot->stop_time);
    put_bytes(&cursor, &snapshot->stop_time_defined, sizeof snapshot->stop_time_defined);
    put_bytes(&cursor, snapshot->values, MODEL_INFO.n_variables * sizeof(double));
    put_bytes(&cursor, &state_bytes, sizeof state_bytes);
    put_bytes(&cursor, snapshot_model_state(snapshot), MODEL_INFO.state_bytes);
    if (cursor.overflow) return reject(inst, "%s: internal error, serialised size mismatch", function);
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    const char *function = "fmi2DeSerializeFMUstate";
    ByteCursor cursor;
    char magic[sizeof MODEL_INFO.serial_magic];
    uint32_t version = 0, guid_length = 0;
    uint64_t n_variables = 0, state_bytes = 0;
    Snapshot *snapshot, *previous;
    int finite;
    BEGIN(fmi2DeSerializeFMUstate, ANY_TYPE);
    REQUIRE_POINTER(function, serializedState);
    REQUIRE_POINTER(function, FMUstate);
    previous = (Snapshot *)*FMUstate; /* a state obtained earlier is overwritten, as in fmi2GetFMUstate */
    if (previous != NULL && previous->magic != SNAPSHOT_MAGIC)
        return reject(inst, "%s: *FMUstate is neither NULL nor an FMU state of this model", function);
    if (size != serialized_bytes())
        return reject(inst, "%s: %zu bytes given, a serialised state of this model has %zu", function, size,
                      serialized_bytes());
    cursor.data = (unsigned char *)serializedState; /* only read */
    cursor.size = size;
    cursor.position = 0;
    cursor.overflow = 0;
    get_bytes(&cursor, magic, sizeof magic);
    get_bytes(&cursor, &version, sizeof version);
    get_bytes(&cursor, &guid_length, sizeof guid_length);
    if (memcmp(magic, MODEL_INFO.serial_magic, sizeof magic) != 0 || version != SERIAL_FORMAT_VERSION ||
        guid_length != strlen(MODEL_INFO.guid) || cursor.position + guid_length > size ||
        memcmp(cursor.data + cursor.position, MODEL_INFO.guid, guid_length) != 0)
        return reject(inst, "%s: the bytes are not a serialised state of this model build", function);
    cursor.position += guid_length;
    /* decode into new memory first, so a corrupt buffer leaves *FMUstate intact */
    snapshot = allocate(&inst->callbacks, 1, snapshot_bytes());
    if (snapshot == NULL) return reject(inst, "%s: out of memory", function);
    snapshot->magic = SNAPSHOT_MAGIC;
    get_bytes(&cursor, &snapshot->type, sizeof snapshot->type);
    get_bytes(&cursor, &snapshot->state, sizeof snapshot->state);
    get_bytes(&cursor, &snapshot->derivatives_stale, sizeof snapshot->derivatives_stale);
    get_bytes(&cursor, &snapshot->outputs_stale, sizeof snapshot->outputs_stale);
    get_bytes(&cursor, &snapshot->initial_outputs_stale, sizeof snapshot->initial_outputs_stale);
    get_bytes(&cursor, &n_variables, sizeof n_variables);
    get_bytes(&cursor, &snapshot->time, sizeof snapshot->time);
    get_bytes(&cursor, &snapshot->stop_time, sizeof snapshot->stop_time);
    get_bytes(&cursor, &snapshot->stop_time_defined, sizeof snapshot->stop_time_defined);
    get_bytes(&cursor, snapshot->values, MODEL_INFO.n_variables * sizeof(double));
    get_bytes(&cursor, &state_bytes, sizeof state_bytes);
    get_bytes(&cursor, snapshot_model_state(snapshot), MODEL_INFO.state_bytes);
    finite = isfinite(snapshot->time) && isfinite(snapshot->stop_time);
    for (size_t i = 0; i < MODEL_INFO.n_variables; i++) {
        /* inputs the model accepts non-finite may be stored that way */
        const int may_be_non_finite = variable_kind((fmi2ValueReference)i) == VAR_INPUT &&
                                      MODEL_INFO.non_finite_inputs_allowed;
        finite = finite && (may_be_non_finite || isfinite(snapshot->values[i]));
    }
    if (cursor.overflow || n_variables != MODEL_INFO.n_variables || state_bytes != MODEL_INFO.state_bytes ||
        !finite || check_snapshot(inst, function, snapshot) != fmi2OK ||
        (MODEL_INFO.check_state != NULL && MODEL_INFO.check_state(inst, snapshot_model_state(snapshot)) != 0)) {
        snapshot->magic = 0;
        release(&inst->callbacks, snapshot);
        return reject(inst, "%s: corrupt serialised state", function);
    }
    if (previous != NULL) {
        memcpy(previous, snapshot, snapshot_bytes());
        release(&inst->callbacks, snapshot);
        snapshot = previous;
    }
    *FMUstate = snapshot;
    return fmi2OK;
}

/* ---------------------------------------------------------------------------
 * directional derivatives
 * ------------------------------------------------------------------------ */
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    const char *function = "fmi2GetDirectionalDerivative";
    const size_t n = MODEL_INFO.n_variables;
    BEGIN(fmi2GetDirectionalDerivative, ANY_TYPE);
    if (MODEL_INFO.compute_sensitivities == NULL)
        return reject(inst, "%s: not supported (providesDirectionalDerivative = false)", function);
    if (nUnknown == 0) return fmi2OK;
    REQUIRE_POINTER(function, vUnknown_ref);
    REQUIRE_POINTER(function, dvUnknown);
    if (nKnown > 0) {
        REQUIRE_POINTER(function, vKnown_ref);
        REQUIRE_POINTER(function, dvKnown);
    }
    if (check_types(inst, function, vUnknown_ref, nUnknown, TYPE_REAL) != fmi2OK ||
        check_types(inst, function, vKnown_ref, nKnown, TYPE_REAL) != fmi2OK)
        return fmi2Error;
    memset(inst->seed, 0, n * sizeof(double));
    for (size_t j = 0; j < nKnown; j++) {
        const VariableKind kind = variable_kind(vKnown_ref[j]);
        if (kind != VAR_STATE && kind != VAR_INPUT && kind != VAR_PARAMETER)
            return reject(inst, "%s: %s cannot be a known (only states, inputs and parameters)", function,
                          variable_name(vKnown_ref[j]));
        if (!isfinite(dvKnown[j]))
            return reject(inst, "%s: seed for %s = %g is not finite", function, variable_name(vKnown_ref[j]),
                          dvKnown[j]);
        inst->seed[vKnown_ref[j]] += dvKnown[j]; /* linear in the seed: repeated knowns add up */
    }
    for (size_t i = 0; i < nUnknown; i++) {
        const VariableKind kind = variable_kind(vUnknown_ref[i]);
        if (kind != VAR_DERIVATIVE && kind != VAR_OUTPUT && kind != VAR_STATE)
            return reject(inst, "%s: %s cannot be an unknown (only derivatives and outputs)", function,
                          variable_name(vUnknown_ref[i]));
    }
    memset(inst->sensitivity, 0, n * sizeof(double));
    if (MODEL_INFO.compute_sensitivities(inst, inst->values, inst->seed, inst->sensitivity, inst->model_work) != 0)
        return fail(inst, "%s: the model failed to compute the sensitivities", function);
    for (size_t i = 0; i < nUnknown; i++) {
        const fmi2ValueReference vr = vUnknown_ref[i];
        /* a state output is its own known: d x / d x = seed */
        dvUnknown[i] = variable_kind(vr) == VAR_STATE ? inst->seed[vr] : inst->sensitivity[vr];
        if (!isfinite(dvUnknown[i]))
            return fail(inst, "%s: derivative of %s is not finite", function, variable_name(vr));
    }
    return fmi2OK;
}
/* ---------------------------------------------------------------------------
 * Model Exchange
 * ------------------------------------------------------------------------ */
fmi2Status fmi2EnterEventMode(fmi2Component c) {
    BEGIN(fmi2EnterEventMode, fmi2ModelExchange);
    inst->state = EventMode;
    log_event(inst, "entered Event Mode at t = %g", inst->time);
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo) {
    BEGIN(fmi2NewDiscreteStates, fmi2ModelExchange);
    REQUIRE_POINTER("fmi2NewDiscreteStates", eventInfo);
    /* no discrete states, no time events */
    eventInfo->newDiscreteStatesNeeded = fmi2False;
    eventInfo->terminateSimulation = fmi2False;
    eventInfo->nominalsOfContinuousStatesChanged = fmi2False;
    eventInfo->valuesOfContinuousStatesChanged = fmi2False;
    eventInfo->nextEventTimeDefined = fmi2False;
    eventInfo->nextEventTime = 0.0;
    return fmi2OK;
}

fmi2Status fmi2EnterContinuousTimeMode(fmi2Component c) {
    BEGIN(fmi2EnterContinuousTimeMode, fmi2ModelExchange);
    inst->state = ContinuousTimeMode;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    BEGIN(fmi2CompletedIntegratorStep, fmi2ModelExchange);
    REQUIRE_POINTER("fmi2CompletedIntegratorStep", enterEventMode);
    REQUIRE_POINTER("fmi2CompletedIntegratorStep", terminateSimulation);
    (void)noSetFMUStatePriorToCurrentPoint;
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    BEGIN(fmi2SetTime, fmi2ModelExchange);
    if (!isfinite(time)) return reject(inst, "fmi2SetTime: time = %g is not finite", time);
    inst->time = time; /* ME models are autonomous apart from their inputs: no recomputation needed */
    return fmi2OK;
}

static fmi2Status check_state_count(Instance *inst, const char *function, size_t nx) {
    if (nx != MODEL_INFO.n_states)
        return reject(inst, "%s: nx = %zu, the model has %zu states", function, nx, MODEL_INFO.n_states);
    return fmi2OK;
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    const char *function = "fmi2SetContinuousStates";
    BEGIN(fmi2SetContinuousStates, fmi2ModelExchange);
    if (check_state_count(inst, function, nx) != fmi2OK) return fmi2Error;
    REQUIRE_POINTER(function, x);
    for (size_t i = 0; i < nx; i++) {
        if (!isfinite(x[i]))
            return reject(inst, "%s: %s = %g rejected (states must be finite)", function,
                          variable_name(MODEL_INFO.first_state + (fmi2ValueReference)i), x[i]);
    }
    memcpy(inst->values + MODEL_INFO.first_state, x, nx * sizeof(double));
    inst->derivatives_stale = 1;
    inst->outputs_stale = 1;
    return fmi2OK;
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    const char *function = "fmi2GetDerivatives";
    BEGIN(fmi2GetDerivatives, fmi2ModelExchange);
    if (check_state_count(inst, function, nx) != fmi2OK) return fmi2Error;
    REQUIRE_POINTER(function, derivatives);
    if (refresh_derivatives(inst, function) != fmi2OK) return fmi2Error;
    memcpy(derivatives, inst->values + MODEL_INFO.first_derivative, nx * sizeof(double));
    return fmi2OK;
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    BEGIN(fmi2GetEventIndicators, fmi2ModelExchange);
    (void)eventIndicators;
    if (ni != 0) return reject(inst, "fmi2GetEventIndicators: ni = %zu, the model has no event indicators", ni);
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    const char *function = "fmi2GetContinuousStates";
    BEGIN(fmi2GetContinuousStates, fmi2ModelExchange);
    if (check_state_count(inst, function, nx) != fmi2OK) return fmi2Error;
    REQUIRE_POINTER(function, x);
    memcpy(x, inst->values + MODEL_INFO.first_state, nx * sizeof(double));
    return fmi2OK;
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    const char *function = "fmi2GetNominalsOfContinuousStates";
    BEGIN(fmi2GetNominalsOfContinuousStates, fmi2ModelExchange);
    if (check_state_count(inst, function, nx) != fmi2OK) return fmi2Error;
    REQUIRE_POINTER(function, x_nominal);
    for (size_t i = 0; i < nx; i++) x_nominal[i] = MODEL_INFO.state_nominals ? MODEL_INFO.state_nominals[i] : 1.0;
    return fmi2OK;
}

/* ---------------------------------------------------------------------------
 * Co-Simulation
 * ------------------------------------------------------------------------ */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    BEGIN(fmi2SetRealInputDerivatives, ANY_TYPE);
    (void)vr; (void)nvr; (void)order; (void)value;
    return reject(inst, "fmi2SetRealInputDerivatives: not supported (canInterpolateInputs = false)");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    BEGIN(fmi2GetRealOutputDerivatives, ANY_TYPE);
    (void)vr; (void)nvr; (void)order; (void)value;
    return reject(inst, "fmi2GetRealOutputDerivatives: not supported (maxOutputDerivativeOrder = 0)");
}

/* One RK4 step of length dt on the states of inst->stage_values. */
static int rk4_step(Instance *inst, double dt) {
    const size_t nx = MODEL_INFO.n_states;
    double *x = inst->stage_values + MODEL_INFO.first_state;
    const double *dx = inst->stage_values + MODEL_INFO.first_derivative;
    /* stage weights and the fraction of dt at which the next stage is evaluated */
    static const double weight[4] = {1.0, 2.0, 2.0, 1.0};
    static const double next_stage[3] = {0.5, 0.5, 1.0};
    memcpy(inst->rk_start, x, nx * sizeof(double));
    for (int stage = 0; stage < 4; stage++) {
        if (MODEL_INFO.compute_derivatives(inst, inst->stage_values, inst->model_work) != 0) return -1;
        for (size_t i = 0; i < nx; i++) {
            inst->rk_sum[i] = (stage == 0 ? 0.0 : inst->rk_sum[i]) + weight[stage] * dx[i];
            x[i] = stage < 3 ? inst->rk_start[i] + next_stage[stage] * dt * dx[i]
                             : inst->rk_start[i] + dt / 6.0 * inst->rk_sum[i];
        }
    }
    for (size_t i = 0; i < nx; i++) {
        if (!isfinite(x[i])) return -1;
    }
    return 0;
}

/* The RK4 part of fmi2DoStep (models without a do_step callback): at most
 * max_substeps equal substeps no longer than cs_max_step, so one call does
 * bounded work. */
static fmi2Status integrate_states(Instance *inst, const char *function, double t, double h) {
    const double max_step = inst->values[MODEL_INFO.cs_max_step];
    const size_t limit = MODEL_INFO.max_substeps ? MODEL_INFO.max_substeps : FMU_DEFAULT_MAX_SUBSTEPS;
    /* fewest equal substeps no longer than max_step; the small slack keeps
     * h = N * max_step at N steps despite rounding */
    const double substeps_real = ceil(h / max_step * (1.0 - 1e-12));
    size_t substeps;
    double dt;
    if (!(substeps_real <= (double)limit))
        return reject(inst,
                      "%s: communicationStepSize = %g would need %.3g RK4 substeps of %s = %g s, more than the "
                      "limit of %zu per call (make smaller communication steps or raise %s)",
                      function, h, substeps_real, variable_name(MODEL_INFO.cs_max_step), max_step, limit,
                      variable_name(MODEL_INFO.cs_max_step));
    substeps = substeps_real < 1.0 ? 1 : (size_t)substeps_real;
    dt = h / (double)substeps;
    memcpy(inst->stage_values, inst->values, MODEL_INFO.n_variables * sizeof(double));
    for (size_t step = 0; step < substeps; step++) {
        if (rk4_step(inst, dt) != 0)
            return fail(inst, "%s: the states became non-finite between t = %.17g and %.17g", function,
                        t + (double)step * dt, t + (double)(step + 1) * dt);
    }
    memcpy(inst->values + MODEL_INFO.first_state, inst->stage_values + MODEL_INFO.first_state,
           MODEL_INFO.n_states * sizeof(double));
    return fmi2OK;
}

static int same_time(double a, double b) { return fabs(a - b) <= 1e-9 * fmax(1.0, fabs(b)); }

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    const char *function = "fmi2DoStep";
    const double t = currentCommunicationPoint;
    const double h = communicationStepSize;
    fmi2Status status = fmi2OK;
    BEGIN(fmi2DoStep, fmi2CoSimulation);
    (void)noSetFMUStatePriorToCurrentPoint;
    if (!isfinite(h) || !(h > 0.0))
        return reject(inst, "%s: communicationStepSize = %g must be > 0", function, h);
    /* the importer's clock and ours agree up to rounding of t + h sums */
    if (!isfinite(t) || !(same_time(t, inst->time) || (inst->discard_pending && same_time(t, inst->discarded_end))))
        return reject(inst, "%s: currentCommunicationPoint = %.17g but the FMU is at t = %.17g", function, t,
                      inst->time);
    if (inst->stop_time_defined && t + h > inst->stop_time + 1e-9 * fmax(1.0, fabs(inst->stop_time)))
        return reject(inst, "%s: step to t = %.17g goes past stopTime = %.17g", function, t + h, inst->stop_time);
    if (MODEL_INFO.do_step != NULL) {
        status = MODEL_INFO.do_step(inst, t, h, inst->values, inst->model_state, inst->model_work);
        if (status == fmi2Error || status == fmi2Fatal || status == fmi2Pending)
            return fail(inst, "%s: the model failed in the step from t = %.17g (see the messages above)", function,
                        t);
        /* a non-finite result never reaches an output with fmi2OK */
        if (check_finite(inst, function, VAR_DISCRETE_OUTPUT) != fmi2OK) return fmi2Error;
    } else {
        status = integrate_states(inst, function, t, h);
        if (status != fmi2OK) return status;
    }
    inst->derivatives_stale = 1;
    inst->outputs_stale = 1;
    /* fmi2Discard: the model held its outputs and kept its state; the last successful time stays t */
    inst->discard_pending = status == fmi2Discard;
    inst->discarded_end = t + h;
    inst->time = status == fmi2Discard ? t : t + h;
    return status;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    BEGIN(fmi2CancelStep, ANY_TYPE);
    return reject(inst, "fmi2CancelStep: fmi2DoStep never runs asynchronously");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    BEGIN(fmi2GetStatus, fmi2CoSimulation);
    (void)s;
    (void)value;
    return fmi2Discard; /* fmi2DoStep never returns fmi2Pending */
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    BEGIN(fmi2GetRealStatus, fmi2CoSimulation);
    REQUIRE_POINTER("fmi2GetRealStatus", value);
    if (s != fmi2LastSuccessfulTime) return fmi2Discard;
    *value = inst->time;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    BEGIN(fmi2GetIntegerStatus, fmi2CoSimulation);
    (void)s;
    (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    BEGIN(fmi2GetBooleanStatus, fmi2CoSimulation);
    REQUIRE_POINTER("fmi2GetBooleanStatus", value);
    if (s != fmi2Terminated) return fmi2Discard;
    *value = fmi2False; /* the FMU never asks to stop */
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    BEGIN(fmi2GetStringStatus, fmi2CoSimulation);
    (void)s;
    (void)value;
    return fmi2Discard;
}
