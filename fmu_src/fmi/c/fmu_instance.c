/* The generic instance of a native FMU: see fmu_instance.h (and fmu_model.h
 * for what a model provides). No mutable globals: everything lives in the
 * heap-allocated Instance. */
#include <float.h>
#include <math.h>
#include <stdint.h>
#include <string.h>

#include "fmu_instance.h"

static const char *const LOG_CATEGORY_NAMES[N_LOG_CATEGORIES] = {"logEvents", "logStatusWarning",
                                                                 "logStatusError", "logCalls"};

#define REJECT(...) fmi_reject(&inst->core, __VA_ARGS__)
#define FAIL(...) fmi_fail(&inst->core, __VA_ARGS__)

static const char *state_name(const Instance *inst, unsigned state) {
    return fmi_state_name(inst->core.fmi_version, state);
}

static void log_event(Instance *inst, const char *format, ...) FMU_PRINTF_FORMAT(2, 3);
static void log_event(Instance *inst, const char *format, ...) {
    va_list args;
    va_start(args, format);
    fmi_log_va(&inst->core, FMI_OK, LOG_EVENTS, format, args);
    va_end(args);
}

/* ---------------------------------------------------------------------------
 * what a model may call (fmu_model.h)
 * ------------------------------------------------------------------------ */
FMU_LINKAGE void fmu_log(Instance *inst, FmiStatus status, LogCategory category, const char *format, ...) {
    va_list args;
    if (inst == NULL || (unsigned)category >= N_LOG_CATEGORIES) return;
    va_start(args, format);
    fmi_log_va(&inst->core, status, (int)category, format, args);
    va_end(args);
}

FMU_LINKAGE void fmu_log_error(Instance *inst, const char *format, ...) {
    va_list args;
    va_start(args, format);
    fmi_log_va(&inst->core, FMI_ERROR, LOG_STATUS_ERROR, format, args);
    va_end(args);
}

static void *allocate(const Instance *inst, size_t count, size_t size) {
    return inst->core.allocate(count ? count : 1, size ? size : 1); /* zero-initialised (calloc semantics) */
}

static void release(const Instance *inst, void *pointer) {
    if (pointer != NULL) inst->core.release(pointer);
}

FMU_LINKAGE void *fmu_allocate(Instance *inst, size_t count, size_t size) { return allocate(inst, count, size); }

FMU_LINKAGE void fmu_release(Instance *inst, void *pointer) { release(inst, pointer); }

FMU_LINKAGE void *(*fmu_allocator(const Instance *inst))(size_t count, size_t size) { return inst->core.allocate; }

FMU_LINKAGE void (*fmu_deallocator(const Instance *inst))(void *pointer) { return inst->core.release; }

FMU_LINKAGE const char *fmu_resource_path(const Instance *inst) { return inst->resources; }

static int hex_digit(char c) {
    return c >= '0' && c <= '9' ? c - '0' : c >= 'a' && c <= 'f' ? c - 'a' + 10 : c >= 'A' && c <= 'F' ? c - 'A' + 10 : -1;
}

FMU_LINKAGE void fmu_set_resource_location(Instance *inst, const char *location) {
    const char *p = location;
    char *out;
    size_t n = 0;
    int uri = 0;
    if (inst == NULL || location == NULL || location[0] == 0) return;
    if (strncmp(p, "file:", 5) == 0) { /* file:///path, file:/path, file://localhost/path */
        p += 5;
        if (strncmp(p, "//localhost/", 12) == 0) p += 11;
        else if (strncmp(p, "///", 3) == 0) p += 2;
        /* file:///C:/x -> C:/x (a Windows drive) */
        if (p[0] == '/' && p[1] != 0 && p[2] == ':') ++p;
        uri = 1;
    } else if (strstr(p, "://") != NULL) {
        return; /* another scheme: no file-system path */
    }
    out = (char *)inst->core.allocate(strlen(p) + 2, 1);
    if (out == NULL) return;
    for (; *p; ++p) { /* percent-decoding (a URI's %20 ...); a path has none to decode */
        if (uri && p[0] == '%' && hex_digit(p[1]) >= 0 && hex_digit(p[2]) >= 0) {
            out[n++] = (char)(16 * hex_digit(p[1]) + hex_digit(p[2]));
            p += 2;
        } else {
            out[n++] = *p;
        }
    }
    if (n == 0 || (out[n - 1] != '/' && out[n - 1] != '\\')) out[n++] = '/';
    out[n] = 0;
    inst->resources = out;
}

/* ---------------------------------------------------------------------------
 * variables
 * ------------------------------------------------------------------------ */
static const char *variable_name(FmuValueReference vr) {
    return vr < MODEL_INFO.n_variables ? MODEL_INFO.variables[vr].name : "?";
}

static VariableKind variable_kind(FmuValueReference vr) { return MODEL_INFO.variables[vr].kind; }

FMU_LINKAGE VariableType fmu_variable_type(FmuValueReference vr) { return MODEL_INFO.variables[vr].type; }

static void mark_stale(Instance *inst) {
    inst->derivatives_stale = 1;
    inst->outputs_stale = 1;
    if (inst->core.state & FMI_BEFORE_RUNNING) inst->initial_outputs_stale = 1;
}

/* Start values and the model's initial state (instantiation, Reset). */
static int set_start_values(Instance *inst) {
    for (size_t vr = 0; vr < MODEL_INFO.n_variables; vr++) inst->values[vr] = MODEL_INFO.variables[vr].start;
    inst->derivatives_stale = 1;
    inst->outputs_stale = 1;
    inst->initial_outputs_stale = 1;
    memset(inst->model_state, 0, MODEL_INFO.state_bytes ? MODEL_INFO.state_bytes : 1);
    if (MODEL_INFO.reset != NULL)
        return MODEL_INFO.reset(inst, inst->core.time, inst->values, inst->model_state, inst->model_work);
    return 0;
}

static FmiStatus refresh_derivatives(Instance *inst, const char *function) {
    if (!inst->derivatives_stale || MODEL_INFO.n_states == 0) return FMI_OK;
    if (MODEL_INFO.compute_derivatives(inst, inst->values, inst->model_work) != 0)
        return FAIL("%s: the model failed to compute the derivatives", function);
    for (size_t i = 0; i < MODEL_INFO.n_states; i++) {
        const FmuValueReference vr = MODEL_INFO.first_derivative + (FmuValueReference)i;
        if (!isfinite(inst->values[vr]))
            return FAIL("%s: %s = %g at t = %.17g (states or inputs outside the model's domain)", function,
                        variable_name(vr), inst->values[vr], inst->core.time);
    }
    inst->derivatives_stale = 0;
    return FMI_OK;
}

/* Every value of `kind` finite, else fail naming the first that is not. */
static FmiStatus check_finite(Instance *inst, const char *function, VariableKind kind) {
    for (FmuValueReference vr = 0; vr < MODEL_INFO.n_variables; vr++) {
        if (variable_kind(vr) == kind && !isfinite(inst->values[vr]))
            return FAIL("%s: output %s = %g at t = %.17g", function, variable_name(vr), inst->values[vr],
                        inst->core.time);
    }
    return FMI_OK;
}

static FmiStatus refresh_outputs(Instance *inst, const char *function) {
    if (!inst->outputs_stale || MODEL_INFO.compute_outputs == NULL) return FMI_OK;
    if (MODEL_INFO.compute_outputs(inst, inst->values, inst->model_work) != 0)
        return FAIL("%s: the model failed to compute the outputs", function);
    if (check_finite(inst, function, VAR_OUTPUT) != FMI_OK) return FMI_ERROR;
    inst->outputs_stale = 0;
    return FMI_OK;
}

/* Discrete outputs read before initialization is complete: from the values set so far. */
static FmiStatus refresh_initial_outputs(Instance *inst, const char *function) {
    if (!(inst->core.state & FMI_BEFORE_RUNNING) || !inst->initial_outputs_stale || MODEL_INFO.initial_outputs == NULL)
        return FMI_OK;
    if (MODEL_INFO.initial_outputs(inst, inst->core.time, inst->values, inst->model_state, inst->model_work) != 0)
        return FAIL("%s: the model failed to compute its outputs from the values set so far", function);
    if (check_finite(inst, function, VAR_DISCRETE_OUTPUT) != FMI_OK) return FMI_ERROR;
    inst->initial_outputs_stale = 0;
    return FMI_OK;
}

static FmiStatus refresh_for_reading(Instance *inst, const char *function, FmuValueReference vr) {
    switch (variable_kind(vr)) {
    case VAR_DERIVATIVE: return refresh_derivatives(inst, function);
    case VAR_OUTPUT: return refresh_outputs(inst, function);
    case VAR_DISCRETE_OUTPUT: return refresh_initial_outputs(inst, function);
    case VAR_TIME: inst->values[vr] = inst->core.time; return FMI_OK;
    default: return FMI_OK;
    }
}

/* Why a variable of this kind cannot be set now (NULL if it can). */
static const char *not_settable_reason(const Instance *inst, VariableKind kind) {
    const unsigned state = inst->core.state;
    switch (kind) {
    case VAR_PARAMETER:
        return (state & FMI_BEFORE_RUNNING) ? NULL : "parameters are fixed after initialization";
    case VAR_STATE:
        if (state & FMI_BEFORE_RUNNING) return NULL;
        if (inst->core.type != FMI_MODEL_EXCHANGE) return "states are outputs of the Co-Simulation FMU";
        return inst->core.fmi_version >= 3
                   ? "states are set with fmi3SetContinuousStates in Continuous-Time Mode"
                   : "states are set with fmi2SetContinuousStates in Continuous-Time Mode";
    case VAR_INPUT:
        return (state & FMI_SETTABLE) ? NULL : "inputs cannot be set in this state";
    case VAR_DERIVATIVE:
    case VAR_OUTPUT:
    case VAR_DISCRETE_OUTPUT:
        return "computed variables cannot be set";
    case VAR_TIME:
        return "the independent variable follows the importer's calls (start time, steps, SetTime)";
    }
    return "unknown variable kind";
}

/* ---------------------------------------------------------------------------
 * creation and destruction
 * ------------------------------------------------------------------------ */
FMU_LINKAGE void fmu_free_instance(Instance *inst) {
    if (inst == NULL) return;
    if (MODEL_INFO.free_model != NULL && inst->model_state != NULL && inst->model_work != NULL)
        MODEL_INFO.free_model(inst, inst->model_state, inst->model_work);
    release(inst, inst->name);
    release(inst, inst->resources);
    release(inst, inst->values);
    release(inst, inst->model_state);
    release(inst, inst->model_work);
    release(inst, inst->stage_values);
    release(inst, inst->seed);
    release(inst, inst->sensitivity);
    release(inst, inst->rk_start);
    release(inst, inst->rk_sum);
    release(inst, inst);
}

FMU_LINKAGE Instance *fmu_instantiate(int fmi_version, FmiType type, const char *function, const char *name,
                                      const char *token, FmiLogger2 logger2, FmiLogger3 logger3,
                                      void *logger_environment, void *(*allocate_memory)(size_t, size_t),
                                      void (*free_memory)(void *), int logging_on) {
    Instance *inst;
    const size_t n = MODEL_INFO.n_variables;
    const size_t nx = MODEL_INFO.n_states;
    const char *token_name = fmi_version >= 3 ? "instantiationToken" : "GUID";
#define REFUSE(...)                                                                                          \
    do {                                                                                                     \
        fmi_log_without_instance(fmi_version, logger2, logger3, logger_environment, name, __VA_ARGS__);     \
        return NULL;                                                                                         \
    } while (0)
    if (allocate_memory == NULL || free_memory == NULL)
        REFUSE("%s: allocateMemory and freeMemory are required", function);
    if (name == NULL || name[0] == '\0') {
        name = "?";
        REFUSE("%s: instanceName must be a non-empty string", function);
    }
    if (!(MODEL_INFO.interfaces & (type == FMI_MODEL_EXCHANGE ? INTERFACE_MODEL_EXCHANGE : INTERFACE_CO_SIMULATION)))
        REFUSE("%s: this FMU does not implement %s (fmuType %d)", function, fmi_type_name(type), (int)type);
    if (token == NULL || strcmp(token, MODEL_INFO.guid) != 0)
        REFUSE("%s: %s \"%s\" does not match the binary's \"%s\" (modelDescription.xml and binary from different "
               "builds?)",
               function, token_name, token ? token : "(null)", MODEL_INFO.guid);
    inst = allocate_memory(1, sizeof *inst);
    if (inst == NULL) REFUSE("%s: out of memory", function);
    fmi_core_init(&inst->core, fmi_version, type, NULL, N_LOG_CATEGORIES, LOG_CATEGORY_NAMES, LOG_CALLS, logging_on,
                  allocate_memory, free_memory);
    inst->core.logger2 = logger2;
    inst->core.logger3 = logger3;
    inst->core.logger_environment = logger_environment;
    inst->name = allocate(inst, strlen(name) + 1, 1);
    inst->values = allocate(inst, n, sizeof(double));
    inst->model_state = allocate(inst, MODEL_INFO.state_bytes, 1);
    inst->model_work = allocate(inst, MODEL_INFO.workspace_bytes, 1);
    inst->stage_values = allocate(inst, n, sizeof(double));
    inst->seed = allocate(inst, n, sizeof(double));
    inst->sensitivity = allocate(inst, n, sizeof(double));
    inst->rk_start = allocate(inst, nx, sizeof(double));
    inst->rk_sum = allocate(inst, nx, sizeof(double));
    if (!inst->name || !inst->values || !inst->model_state || !inst->model_work || !inst->stage_values ||
        !inst->seed || !inst->sensitivity || !inst->rk_start || !inst->rk_sum) {
        fmu_free_instance(inst);
        REFUSE("%s: out of memory", function);
    }
    memcpy(inst->name, name, strlen(name) + 1);
    inst->core.name = inst->name;
    if (set_start_values(inst) != 0) {
        fmu_free_instance(inst);
        REFUSE("%s: the model could not be initialised", function);
    }
#undef REFUSE
    log_event(inst, "instantiated as %s (FMI %d.0)", fmi_type_name(type), fmi_version);
    return inst;
}

/* ---------------------------------------------------------------------------
 * initialization, termination, reset
 * ------------------------------------------------------------------------ */
FMU_LINKAGE void fmu_time_changed(Instance *inst) { inst->initial_outputs_stale = 1; }

FMU_LINKAGE FmiStatus fmu_enter_initialization(Instance *inst) {
    inst->core.state = FMI_INITIALIZATION_MODE;
    log_event(inst, "entered Initialization Mode at t = %g", inst->core.time);
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_exit_initialization(Instance *inst, const char *function) {
    FmiStatus status;
    if (MODEL_INFO.n_states > 0) {
        const double max_step = inst->values[MODEL_INFO.cs_max_step];
        if (!(max_step > 0.0))
            return FAIL("%s: %s = %g must be > 0", function, variable_name(MODEL_INFO.cs_max_step), max_step);
    }
    if (MODEL_INFO.check_initialization && MODEL_INFO.check_initialization(inst, inst->values, inst->model_work) != 0)
        return FAIL("%s: invalid start values or parameters (see the messages above)", function);
    if (MODEL_INFO.exit_initialization &&
        MODEL_INFO.exit_initialization(inst, inst->core.time, inst->values, inst->model_state, inst->model_work) != 0)
        return FAIL("%s: the model could not be initialised (see the messages above)", function);
    inst->initial_outputs_stale = 0;
    status = check_finite(inst, function, VAR_DISCRETE_OUTPUT);
    if (status == FMI_OK) status = refresh_derivatives(inst, function);
    if (status == FMI_OK) status = refresh_outputs(inst, function);
    if (status != FMI_OK) return status;
    inst->core.state = inst->core.type == FMI_MODEL_EXCHANGE ? FMI_EVENT_MODE : FMI_STEP_MODE;
    log_event(inst, "initialization done, now in %s", state_name(inst, inst->core.state));
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_terminate(Instance *inst) {
    inst->core.state = FMI_TERMINATED;
    log_event(inst, "terminated at t = %g", inst->core.time);
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_reset(Instance *inst, const char *function) {
    inst->core.time = inst->core.start_time = 0.0;
    inst->core.discard_pending = 0;
    inst->core.stop_time_defined = 0;
    inst->core.stop_time = 0.0;
    inst->core.state = FMI_INSTANTIATED;
    if (set_start_values(inst) != 0) return FAIL("%s: the model could not be reset", function);
    log_event(inst, "reset to the start values");
    return FMI_OK;
}

/* ---------------------------------------------------------------------------
 * getting and setting variable values
 * ------------------------------------------------------------------------ */
static FmiStatus check_value_references(Instance *inst, const char *function, const FmuValueReference vr[], size_t nvr) {
    for (size_t i = 0; i < nvr; i++) {
        if (vr[i] >= MODEL_INFO.n_variables) return REJECT("%s: unknown value reference %u", function, (unsigned)vr[i]);
    }
    return FMI_OK;
}

static const char *type_name(const Instance *inst, VariableType type) {
    if (inst->core.fmi_version >= 3) return type == TYPE_INTEGER ? "Int32" : "Float64";
    return type == TYPE_INTEGER ? "Integer" : "Real";
}

FMU_LINKAGE FmiStatus fmu_check_types(Instance *inst, const char *function, const FmuValueReference vr[], size_t nvr,
                                      VariableType type) {
    if (check_value_references(inst, function, vr, nvr) != FMI_OK) return FMI_ERROR;
    for (size_t i = 0; i < nvr; i++) {
        if (fmu_variable_type(vr[i]) != type)
            return REJECT("%s: %s (value reference %u) is a variable of type %s, not %s", function,
                          variable_name(vr[i]), (unsigned)vr[i], type_name(inst, fmu_variable_type(vr[i])),
                          type_name(inst, type));
    }
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_get_values(Instance *inst, const char *function, const FmuValueReference vr[], size_t nvr,
                                     VariableType type, double *real_value, int *integer_value) {
    if (fmu_check_types(inst, function, vr, nvr, type) != FMI_OK) return FMI_ERROR;
    for (size_t i = 0; i < nvr; i++) {
        if (refresh_for_reading(inst, function, vr[i]) != FMI_OK) return FMI_ERROR;
        if (real_value != NULL) real_value[i] = inst->values[vr[i]];
        else integer_value[i] = (int)inst->values[vr[i]];
    }
    return FMI_OK;
}

/* All or nothing: every value is validated before any is stored. */
FMU_LINKAGE FmiStatus fmu_set_values(Instance *inst, const char *function, const FmuValueReference vr[], size_t nvr,
                                     VariableType type, const double *real_value, const int *integer_value) {
    const int parameters_fixed = !(inst->core.state & FMI_BEFORE_RUNNING);
    if (fmu_check_types(inst, function, vr, nvr, type) != FMI_OK) return FMI_ERROR;
    for (size_t i = 0; i < nvr; i++) {
        const VariableKind kind = variable_kind(vr[i]);
        const double value = real_value != NULL ? real_value[i] : (double)integer_value[i];
        const char *reason = not_settable_reason(inst, kind);
        if (reason != NULL)
            return REJECT("%s: %s (value reference %u) cannot be set in %s: %s", function, variable_name(vr[i]),
                          (unsigned)vr[i], state_name(inst, inst->core.state), reason);
        if (!isfinite(value) && !(kind == VAR_INPUT && MODEL_INFO.non_finite_inputs_allowed))
            return REJECT("%s: %s = %g rejected (values must be finite)", function, variable_name(vr[i]), value);
        if (MODEL_INFO.check_value &&
            MODEL_INFO.check_value(inst, inst->values, vr[i], value, parameters_fixed, inst->model_work) != 0)
            return REJECT("%s: %s = %.17g rejected", function, variable_name(vr[i]), value);
    }
    for (size_t i = 0; i < nvr; i++) inst->values[vr[i]] = real_value != NULL ? real_value[i] : (double)integer_value[i];
    mark_stale(inst);
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_no_variables_of_type(Instance *inst, const char *function, const FmuValueReference vr[],
                                               size_t nvr) {
    if (nvr == 0) return FMI_OK;
    FMU_REQUIRE_POINTER(function, vr);
    return REJECT("%s: unknown value reference %u (the model has no variables of this type)", function,
                  (unsigned)vr[0]);
}

/* ---------------------------------------------------------------------------
 * FMU state: snapshots and their serialisation
 * ------------------------------------------------------------------------ */
#define SNAPSHOT_MAGIC 0x46574d5553544132ull /* "FWMUSTA2" */
/* Version of the generic part of the serialised layout (the model's part is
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
    snapshot->type = (uint32_t)inst->core.type;
    snapshot->state = (uint32_t)inst->core.state;
    snapshot->time = inst->core.time;
    snapshot->stop_time_defined = (uint32_t)inst->core.stop_time_defined;
    snapshot->stop_time = inst->core.stop_time;
    snapshot->derivatives_stale = (uint32_t)inst->derivatives_stale;
    snapshot->outputs_stale = (uint32_t)inst->outputs_stale;
    snapshot->initial_outputs_stale = (uint32_t)inst->initial_outputs_stale;
    memcpy(snapshot->values, inst->values, MODEL_INFO.n_variables * sizeof(double));
    memcpy(snapshot_model_state(snapshot), inst->model_state, MODEL_INFO.state_bytes);
}

static FmiStatus check_snapshot(Instance *inst, const char *function, const Snapshot *snapshot) {
    if (snapshot->magic != SNAPSHOT_MAGIC)
        return REJECT("%s: not an FMU state of this model (or already freed)", function);
    if (snapshot->type != (uint32_t)inst->core.type)
        return REJECT("%s: FMU state of a %s instance cannot be set in a %s instance", function,
                      fmi_type_name((FmiType)snapshot->type), fmi_type_name(inst->core.type));
    if (!fmi_is_valid_state(snapshot->state)) return REJECT("%s: corrupt FMU state", function);
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_get_fmu_state(Instance *inst, const char *function, void **state) {
    Snapshot *snapshot;
    FMU_REQUIRE_POINTER(function, state);
    snapshot = (Snapshot *)*state;
    if (snapshot != NULL) { /* overwrite a state obtained earlier */
        if (snapshot->magic != SNAPSHOT_MAGIC)
            return REJECT("%s: *FMUstate is neither NULL nor an FMU state of this model", function);
    } else {
        snapshot = allocate(inst, 1, snapshot_bytes());
        if (snapshot == NULL) return REJECT("%s: out of memory", function);
    }
    take_snapshot(inst, snapshot);
    *state = snapshot;
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_set_fmu_state(Instance *inst, const char *function, const void *state) {
    const Snapshot *snapshot = (const Snapshot *)state;
    FMU_REQUIRE_POINTER(function, state);
    if (check_snapshot(inst, function, snapshot) != FMI_OK) return FMI_ERROR;
    inst->core.state = snapshot->state;
    inst->core.time = snapshot->time;
    inst->core.discard_pending = 0;
    inst->core.stop_time_defined = snapshot->stop_time_defined ? 1 : 0;
    inst->core.stop_time = snapshot->stop_time;
    inst->derivatives_stale = (int)snapshot->derivatives_stale;
    inst->outputs_stale = (int)snapshot->outputs_stale;
    inst->initial_outputs_stale = (int)snapshot->initial_outputs_stale;
    memcpy(inst->values, snapshot->values, MODEL_INFO.n_variables * sizeof(double));
    memcpy(inst->model_state, snapshot_model_state(snapshot), MODEL_INFO.state_bytes);
    if (MODEL_INFO.state_restored &&
        MODEL_INFO.state_restored(inst, inst->core.time, inst->values, inst->model_state, inst->model_work,
                                  !(inst->core.state & FMI_BEFORE_RUNNING)) != 0)
        return FAIL("%s: the model could not restore its derived data", function);
    log_event(inst, "FMU state restored (t = %g, %s)", inst->core.time, state_name(inst, inst->core.state));
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_free_fmu_state(Instance *inst, const char *function, void **state) {
    Snapshot *snapshot;
    FMU_REQUIRE_POINTER(function, state);
    snapshot = (Snapshot *)*state;
    if (snapshot == NULL) return FMI_OK;
    if (snapshot->magic != SNAPSHOT_MAGIC) return REJECT("%s: not an FMU state of this model", function);
    snapshot->magic = 0; /* catches a second free or use of the freed state, best effort */
    release(inst, snapshot);
    *state = NULL;
    return FMI_OK;
}

/* Serialised layout (host byte order): the model's serial magic, the generic
 * format version, token length and bytes, the snapshot's fields in
 * declaration order, the values, the size of the model state and its bytes.
 * The GUID / instantiation token binds the bytes to one build of the model. */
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

FMU_LINKAGE FmiStatus fmu_serialized_size(Instance *inst, const char *function, const void *state, size_t *size) {
    FMU_REQUIRE_POINTER(function, state);
    FMU_REQUIRE_POINTER(function, size);
    if (check_snapshot(inst, function, (const Snapshot *)state) != FMI_OK) return FMI_ERROR;
    *size = serialized_bytes();
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_serialize(Instance *inst, const char *function, const void *state, unsigned char *bytes,
                                    size_t size) {
    const Snapshot *snapshot = (const Snapshot *)state;
    const uint32_t version = SERIAL_FORMAT_VERSION;
    ByteCursor cursor;
    uint32_t guid_length;
    uint64_t n_variables = MODEL_INFO.n_variables, state_bytes = MODEL_INFO.state_bytes;
    FMU_REQUIRE_POINTER(function, state);
    FMU_REQUIRE_POINTER(function, bytes);
    if (check_snapshot(inst, function, snapshot) != FMI_OK) return FMI_ERROR;
    if (size < serialized_bytes())
        return REJECT("%s: buffer of %zu bytes, %zu needed", function, size, serialized_bytes());
    cursor.data = bytes;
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
    if (cursor.overflow) return REJECT("%s: internal error, serialised size mismatch", function);
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_deserialize(Instance *inst, const char *function, const unsigned char *bytes, size_t size,
                                      void **state) {
    ByteCursor cursor;
    char magic[sizeof MODEL_INFO.serial_magic];
    uint32_t version = 0, guid_length = 0;
    uint64_t n_variables = 0, state_bytes = 0;
    Snapshot *snapshot, *previous;
    int finite;
    FMU_REQUIRE_POINTER(function, bytes);
    FMU_REQUIRE_POINTER(function, state);
    previous = (Snapshot *)*state; /* a state obtained earlier is overwritten, as in GetFMUState */
    if (previous != NULL && previous->magic != SNAPSHOT_MAGIC)
        return REJECT("%s: *FMUstate is neither NULL nor an FMU state of this model", function);
    if (size != serialized_bytes())
        return REJECT("%s: %zu bytes given, a serialised state of this model has %zu", function, size,
                      serialized_bytes());
    cursor.data = (unsigned char *)bytes; /* only read */
    cursor.size = size;
    cursor.position = 0;
    cursor.overflow = 0;
    get_bytes(&cursor, magic, sizeof magic);
    get_bytes(&cursor, &version, sizeof version);
    get_bytes(&cursor, &guid_length, sizeof guid_length);
    if (memcmp(magic, MODEL_INFO.serial_magic, sizeof magic) != 0 || version != SERIAL_FORMAT_VERSION ||
        guid_length != strlen(MODEL_INFO.guid) || cursor.position + guid_length > size ||
        memcmp(cursor.data + cursor.position, MODEL_INFO.guid, guid_length) != 0)
        return REJECT("%s: the bytes are not a serialised state of this model build", function);
    cursor.position += guid_length;
    /* decode into new memory first, so a corrupt buffer leaves *FMUstate intact */
    snapshot = allocate(inst, 1, snapshot_bytes());
    if (snapshot == NULL) return REJECT("%s: out of memory", function);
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
        const int may_be_non_finite =
            variable_kind((FmuValueReference)i) == VAR_INPUT && MODEL_INFO.non_finite_inputs_allowed;
        finite = finite && (may_be_non_finite || isfinite(snapshot->values[i]));
    }
    if (cursor.overflow || n_variables != MODEL_INFO.n_variables || state_bytes != MODEL_INFO.state_bytes ||
        !finite || check_snapshot(inst, function, snapshot) != FMI_OK ||
        (MODEL_INFO.check_state != NULL && MODEL_INFO.check_state(inst, snapshot_model_state(snapshot)) != 0)) {
        snapshot->magic = 0;
        release(inst, snapshot);
        return REJECT("%s: corrupt serialised state", function);
    }
    if (previous != NULL) {
        memcpy(previous, snapshot, snapshot_bytes());
        release(inst, snapshot);
        snapshot = previous;
    }
    *state = snapshot;
    return FMI_OK;
}

/* ---------------------------------------------------------------------------
 * directional and adjoint derivatives
 * ------------------------------------------------------------------------ */
static int is_known(VariableKind kind) { return kind == VAR_STATE || kind == VAR_INPUT || kind == VAR_PARAMETER; }
static int is_unknown(VariableKind kind) { return kind == VAR_DERIVATIVE || kind == VAR_OUTPUT || kind == VAR_STATE; }

/* Value references of both lists checked: Real, knowns are states, inputs or parameters, unknowns are
 * derivatives or outputs (a state output is its own known). */
static FmiStatus check_derivative_arguments(Instance *inst, const char *function, const FmuValueReference unknowns[],
                                            size_t n_unknowns, const FmuValueReference knowns[], size_t n_knowns) {
    if (fmu_check_types(inst, function, unknowns, n_unknowns, TYPE_REAL) != FMI_OK ||
        fmu_check_types(inst, function, knowns, n_knowns, TYPE_REAL) != FMI_OK)
        return FMI_ERROR;
    for (size_t j = 0; j < n_knowns; j++) {
        if (!is_known(variable_kind(knowns[j])))
            return REJECT("%s: %s cannot be a known (only states, inputs and parameters)", function,
                          variable_name(knowns[j]));
    }
    for (size_t i = 0; i < n_unknowns; i++) {
        if (!is_unknown(variable_kind(unknowns[i])))
            return REJECT("%s: %s cannot be an unknown (only derivatives and outputs)", function,
                          variable_name(unknowns[i]));
    }
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_directional_derivative(Instance *inst, const char *function, const FmuValueReference unknowns[],
                                                 size_t n_unknowns, const FmuValueReference knowns[], size_t n_knowns,
                                                 const double seed[], double sensitivity[]) {
    const size_t n = MODEL_INFO.n_variables;
    if (MODEL_INFO.compute_sensitivities == NULL)
        return REJECT("%s: not supported (providesDirectionalDerivative = false)", function);
    if (n_unknowns == 0) return FMI_OK;
    FMU_REQUIRE_POINTER(function, unknowns);
    FMU_REQUIRE_POINTER(function, sensitivity);
    if (n_knowns > 0) {
        FMU_REQUIRE_POINTER(function, knowns);
        FMU_REQUIRE_POINTER(function, seed);
    }
    if (check_derivative_arguments(inst, function, unknowns, n_unknowns, knowns, n_knowns) != FMI_OK) return FMI_ERROR;
    memset(inst->seed, 0, n * sizeof(double));
    for (size_t j = 0; j < n_knowns; j++) {
        if (!isfinite(seed[j]))
            return REJECT("%s: seed for %s = %g is not finite", function, variable_name(knowns[j]), seed[j]);
        inst->seed[knowns[j]] += seed[j]; /* linear in the seed: repeated knowns add up */
    }
    memset(inst->sensitivity, 0, n * sizeof(double));
    if (MODEL_INFO.compute_sensitivities(inst, inst->values, inst->seed, inst->sensitivity, inst->model_work) != 0)
        return FAIL("%s: the model failed to compute the sensitivities", function);
    for (size_t i = 0; i < n_unknowns; i++) {
        const FmuValueReference vr = unknowns[i];
        /* a state output is its own known: d x / d x = seed */
        sensitivity[i] = variable_kind(vr) == VAR_STATE ? inst->seed[vr] : inst->sensitivity[vr];
        if (!isfinite(sensitivity[i])) return FAIL("%s: derivative of %s is not finite", function, variable_name(vr));
    }
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_adjoint_derivative(Instance *inst, const char *function, const FmuValueReference unknowns[],
                                             size_t n_unknowns, const FmuValueReference knowns[], size_t n_knowns,
                                             const double weight[], double adjoint[]) {
    const size_t n = MODEL_INFO.n_variables;
    if (MODEL_INFO.compute_adjoints == NULL)
        return REJECT("%s: not supported (providesAdjointDerivatives = false)", function);
    if (n_knowns == 0) return FMI_OK;
    FMU_REQUIRE_POINTER(function, knowns);
    FMU_REQUIRE_POINTER(function, adjoint);
    if (n_unknowns > 0) {
        FMU_REQUIRE_POINTER(function, unknowns);
        FMU_REQUIRE_POINTER(function, weight);
    }
    if (check_derivative_arguments(inst, function, unknowns, n_unknowns, knowns, n_knowns) != FMI_OK) return FMI_ERROR;
    /* inst->seed holds the weights on derivatives and outputs; a state output passes its weight on to itself */
    memset(inst->seed, 0, n * sizeof(double));
    memset(inst->sensitivity, 0, n * sizeof(double));
    for (size_t i = 0; i < n_unknowns; i++) {
        if (!isfinite(weight[i]))
            return REJECT("%s: seed for %s = %g is not finite", function, variable_name(unknowns[i]), weight[i]);
        if (variable_kind(unknowns[i]) == VAR_STATE) inst->sensitivity[unknowns[i]] += weight[i];
        else inst->seed[unknowns[i]] += weight[i];
    }
    memset(inst->stage_values, 0, n * sizeof(double));
    if (MODEL_INFO.compute_adjoints(inst, inst->values, inst->seed, inst->stage_values, inst->model_work) != 0)
        return FAIL("%s: the model failed to compute the adjoint derivatives", function);
    for (size_t j = 0; j < n_knowns; j++) {
        const FmuValueReference vr = knowns[j];
        adjoint[j] = inst->stage_values[vr] + inst->sensitivity[vr];
        if (!isfinite(adjoint[j])) return FAIL("%s: adjoint derivative for %s is not finite", function, variable_name(vr));
    }
    return FMI_OK;
}

/* ---------------------------------------------------------------------------
 * Model Exchange
 * ------------------------------------------------------------------------ */
FMU_LINKAGE FmiStatus fmu_set_time(Instance *inst, const char *function, double time) {
    if (!isfinite(time)) return REJECT("%s: time = %g is not finite", function, time);
    inst->core.time = time; /* the models are autonomous apart from their inputs: no recomputation needed */
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_check_state_count(Instance *inst, const char *function, size_t nx) {
    if (nx != MODEL_INFO.n_states)
        return REJECT("%s: nx = %zu, the model has %zu states", function, nx, MODEL_INFO.n_states);
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_set_continuous_states(Instance *inst, const char *function, const double x[], size_t nx) {
    if (fmu_check_state_count(inst, function, nx) != FMI_OK) return FMI_ERROR;
    FMU_REQUIRE_POINTER(function, x);
    for (size_t i = 0; i < nx; i++) {
        if (!isfinite(x[i]))
            return REJECT("%s: %s = %g rejected (states must be finite)", function,
                          variable_name(MODEL_INFO.first_state + (FmuValueReference)i), x[i]);
    }
    memcpy(inst->values + MODEL_INFO.first_state, x, nx * sizeof(double));
    inst->derivatives_stale = 1;
    inst->outputs_stale = 1;
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_get_derivatives(Instance *inst, const char *function, double dx[], size_t nx) {
    if (fmu_check_state_count(inst, function, nx) != FMI_OK) return FMI_ERROR;
    FMU_REQUIRE_POINTER(function, dx);
    if (refresh_derivatives(inst, function) != FMI_OK) return FMI_ERROR;
    memcpy(dx, inst->values + MODEL_INFO.first_derivative, nx * sizeof(double));
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_get_continuous_states(Instance *inst, const char *function, double x[], size_t nx) {
    if (fmu_check_state_count(inst, function, nx) != FMI_OK) return FMI_ERROR;
    FMU_REQUIRE_POINTER(function, x);
    memcpy(x, inst->values + MODEL_INFO.first_state, nx * sizeof(double));
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_get_nominals(Instance *inst, const char *function, double x_nominal[], size_t nx) {
    if (fmu_check_state_count(inst, function, nx) != FMI_OK) return FMI_ERROR;
    FMU_REQUIRE_POINTER(function, x_nominal);
    for (size_t i = 0; i < nx; i++) x_nominal[i] = MODEL_INFO.state_nominals ? MODEL_INFO.state_nominals[i] : 1.0;
    return FMI_OK;
}

/* ---------------------------------------------------------------------------
 * Co-Simulation
 * ------------------------------------------------------------------------ */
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

/* The RK4 part of doStep (models without a do_step callback): at most
 * max_substeps equal substeps, no longer than cs_max_step nor than the
 * model's stable step, so one call does bounded work and never reports a
 * diverged state as OK. */
static FmiStatus integrate_states(Instance *inst, const char *function, double t, double h) {
    const double max_step = inst->values[MODEL_INFO.cs_max_step];
    const size_t limit = MODEL_INFO.max_substeps ? MODEL_INFO.max_substeps : FMU_DEFAULT_MAX_SUBSTEPS;
    FmuValueReference stiff_parameter = 0;
    const double stable_step = MODEL_INFO.stable_step != NULL
                                   ? MODEL_INFO.stable_step(inst, inst->values, inst->model_work, &stiff_parameter)
                                   : HUGE_VAL;
    const int stiff = stable_step < max_step;
    const double step = stiff ? stable_step : max_step;
    /* fewest equal substeps no longer than step; the small slack keeps
     * h = N * step at N steps despite rounding */
    const double substeps_real = ceil(h / step * (1.0 - 1e-12));
    size_t substeps;
    double dt;
    if (!(substeps_real <= (double)limit)) {
        if (stiff)
            return REJECT("%s: communicationStepSize = %g would need %.3g RK4 substeps of at most %.3g s for a stable "
                          "integration (the stiffness set by %s = %g), more than the limit of %zu per call "
                          "(make smaller communication steps, lower %s, or use Model Exchange with a stiff solver)",
                          function, h, substeps_real, stable_step, variable_name(stiff_parameter),
                          inst->values[stiff_parameter], limit, variable_name(stiff_parameter));
        return REJECT("%s: communicationStepSize = %g would need %.3g RK4 substeps of %s = %g s, more than the "
                      "limit of %zu per call (make smaller communication steps or raise %s)",
                      function, h, substeps_real, variable_name(MODEL_INFO.cs_max_step), max_step, limit,
                      variable_name(MODEL_INFO.cs_max_step));
    }
    substeps = substeps_real < 1.0 ? 1 : (size_t)substeps_real;
    dt = h / (double)substeps;
    memcpy(inst->stage_values, inst->values, MODEL_INFO.n_variables * sizeof(double));
    for (size_t k = 0; k < substeps; k++) {
        if (rk4_step(inst, dt) != 0)
            return FAIL("%s: the states became non-finite between t = %.17g and %.17g", function,
                        t + (double)k * dt, t + (double)(k + 1) * dt);
    }
    memcpy(inst->values + MODEL_INFO.first_state, inst->stage_values + MODEL_INFO.first_state,
           MODEL_INFO.n_states * sizeof(double));
    return FMI_OK;
}

FMU_LINKAGE FmiStatus fmu_do_step(Instance *inst, const char *function, double t, double h) {
    FmiStatus status = FMI_OK;
    if (fmi_check_step(&inst->core, function, t, h) != FMI_OK) return FMI_ERROR;
    if (MODEL_INFO.do_step != NULL) {
        status = MODEL_INFO.do_step(inst, t, h, inst->values, inst->model_state, inst->model_work);
        if (status >= FMI_ERROR)
            return FAIL("%s: the model failed in the step from t = %.17g (see the messages above)", function, t);
        /* a non-finite result never reaches an output with OK */
        if (check_finite(inst, function, VAR_DISCRETE_OUTPUT) != FMI_OK) return FMI_ERROR;
    } else {
        status = integrate_states(inst, function, t, h);
        if (status != FMI_OK) return status;
    }
    inst->derivatives_stale = 1;
    inst->outputs_stale = 1;
    fmi_step_done(&inst->core, t, h, status);
    return status;
}

#undef REJECT
#undef FAIL
