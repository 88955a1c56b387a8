/*
 * Strict FMI 2.0 Co-Simulation front of the project's pythonfmu FMUs
 * (RollingController.fmu, SnakeMultibodyPlant.fmu).  One source for both:
 * each build compiles it with its own generated shim_config.h
 * (fmu_src/pythonfmu/build.py: install_shim).
 *
 * pythonfmu 0.7's exported binary runs the Python slave but leaves the FMI
 * rules to it, and some it cannot meet from Python: an exception in the
 * slave becomes fmi2Fatal, fmi2ExitInitializationMode and the setters have no
 * failure status, doStep can only say OK or Discard, the GUID and fmuType
 * are not checked, fmi2FreeFMUstate keeps the caller's pointer and a second
 * free releases whatever Python object lives there now, and in a C host the
 * interpreter is finalised at exit by pythonfmu's worker thread after
 * libcasadi's static destructors ran (a segfault, measured with the controller).
 *
 * This file is the FMU's binary (binaries/<platform>/<modelIdentifier>.so);
 * pythonfmu's binary sits beside it under another name and is called for
 * the work.  This layer owns, before anything reaches Python:
 *  - the call-sequence state machine: the project's one core
 *    (fmu_src/fmi/c/fmi_core.{h,c}, compiled into this translation unit: the
 *    states, the MASK_ table, messages, the doStep time line and stopTime
 *    check, as in the native FMUs; a call out of sequence or with bad
 *    arguments is *rejected*: fmi2Error, a logged message, the instance
 *    unchanged; a failure while computing puts the instance in the error
 *    state, left by fmi2Reset or fmi2SetFMUstate);
 *  - GUID, fmuType, value references, types, causality rules of the setters
 *    (an output with initial = "exact" takes a start value before
 *    initialisation, as FMI 2.0's table allows, and never after),
 *    finite parameter values, the doStep time line;
 *  - FMU states: one registry of the live states of every instance of this
 *    FMU in the process, under a lock; the importer holds handles, so a
 *    freed, foreign or garbage pointer is never dereferenced, and a state of
 *    one instance restores into another instance of the same FMU (the state
 *    carries the parameters); serialised states carry a header with the
 *    GUID, the length and a checksum, checked before Python parses them;
 *  - statuses: the slave reports a failure by logging it (fmi2Error or
 *    fmi2Discard); the layer intercepts pythonfmu's logger, forwards the
 *    messages and returns the worst status logged.  pythonfmu's fmi2Fatal
 *    for an exception is turned into fmi2Error plus the error state (the
 *    slave keeps its reference counts exact, so the instance stays usable
 *    after fmi2Reset);
 *  - the interpreter: in a host without Python running (a C host that
 *    preloads libpython) it initialises Python itself, so pythonfmu never
 *    finalises it; the interpreter lives until the process ends and no
 *    CasADi destructor runs during exit; pythonfmu's own state is released
 *    before its static destructors run (release_pythonfmu_state_at_exit).
 * Logging: discards and errors always reach the host's logger; other messages when
 * loggingOn (fmi2Instantiate) or fmi2SetDebugLogging enables their category.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <math.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "shim_config.h"

/* The call-sequence core, in this translation unit: the shim's build
 * compiles this one file, and the core's functions stay internal. */
#define FMU_UNITY_BUILD
#include "../../fmi/c/fmi_core.c" /* generated: SHIM_GUID, SHIM_INNER_LIBRARY, SHIM_PYTHON_NEEDS, SHIM_VARIABLES, SHIM_CATEGORIES */

/* ---------------------------------------------------------------------------
 * pythonfmu's binary, loaded once per process (a process-wide library
 * handle; the registry of FMU states is the only other state instances share)
 * ------------------------------------------------------------------------ */
typedef struct {
    fmi2InstantiateTYPE *Instantiate;
    fmi2FreeInstanceTYPE *FreeInstance;
    fmi2SetupExperimentTYPE *SetupExperiment;
    fmi2EnterInitializationModeTYPE *EnterInitializationMode;
    fmi2ExitInitializationModeTYPE *ExitInitializationMode;
    fmi2TerminateTYPE *Terminate;
    fmi2ResetTYPE *Reset;
    fmi2GetRealTYPE *GetReal;
    fmi2GetIntegerTYPE *GetInteger;
    fmi2SetRealTYPE *SetReal;
    fmi2SetIntegerTYPE *SetInteger;
    fmi2GetFMUstateTYPE *GetFMUstate;
    fmi2SetFMUstateTYPE *SetFMUstate;
    fmi2FreeFMUstateTYPE *FreeFMUstate;
    fmi2SerializedFMUstateSizeTYPE *SerializedFMUstateSize;
    fmi2SerializeFMUstateTYPE *SerializeFMUstate;
    fmi2DeSerializeFMUstateTYPE *DeSerializeFMUstate;
    fmi2DoStepTYPE *DoStep;
} Inner;

static Inner INNER;
static char INNER_ERROR[1024];
static pthread_once_t INNER_ONCE = PTHREAD_ONCE_INIT;

typedef int (*PyIsInitializedTYPE)(void);
typedef void (*PyInitializeExTYPE)(int);
typedef void *(*PyEvalSaveThreadTYPE)(void);

/* A C host that preloads libpython has not started the interpreter:
 * start it here (no signal handlers) and release the GIL, so that
 * pythonfmu's worker thread sees it running and never finalises it. */
static void start_python_if_needed(void) {
    PyIsInitializedTYPE is_initialized = (PyIsInitializedTYPE)dlsym(RTLD_DEFAULT, "Py_IsInitialized");
    PyInitializeExTYPE initialize = (PyInitializeExTYPE)dlsym(RTLD_DEFAULT, "Py_InitializeEx");
    PyEvalSaveThreadTYPE save_thread = (PyEvalSaveThreadTYPE)dlsym(RTLD_DEFAULT, "PyEval_SaveThread");
    if (is_initialized == NULL || initialize == NULL || save_thread == NULL) return; /* reported by dlopen */
    if (is_initialized()) return;
    initialize(0);
    (void)save_thread();
}

/* pythonfmu keeps its interpreter state in a static std::shared_ptr that a
 * library destructor resets after the C++ static destructors already freed
 * it: heap corruption at exit ("free(): corrupted unsorted chunks" measured
 * in the C host test).  Its finalizePythonInterpreter() resets it early;
 * registered after pythonfmu's binary is loaded, this runs before those
 * destructors (atexit order is reverse registration).  The interpreter was
 * not started by pythonfmu (see start_python_if_needed), so nothing is
 * finalised and no CasADi destructor runs. */
static void (*INNER_FINALIZE)(void);

static void release_pythonfmu_state_at_exit(void) {
    if (INNER_FINALIZE != NULL) INNER_FINALIZE();
}

static void load_inner(void) {
    Dl_info info;
    char path[4096];
    const char *slash;
    void *handle;
    if (dladdr((void *)&load_inner, &info) == 0 || info.dli_fname == NULL) {
        snprintf(INNER_ERROR, sizeof INNER_ERROR, "cannot locate this FMU's binary");
        return;
    }
    slash = strrchr(info.dli_fname, '/');
    snprintf(path, sizeof path, "%.*s/%s", slash ? (int)(slash - info.dli_fname) : 1,
             slash ? info.dli_fname : ".", SHIM_INNER_LIBRARY);
    if (dlsym(RTLD_DEFAULT, "Py_IsInitialized") == NULL) {
        snprintf(INNER_ERROR, sizeof INNER_ERROR,
                 "libpython is not loaded in this process: a C host must preload it "
                 "(LD_PRELOAD=libpython3.X.so, PYTHONHOME/PYTHONPATH naming an interpreter with " SHIM_PYTHON_NEEDS ")");
        return;
    }
    start_python_if_needed();
    /* never unloaded: Python objects keep pointers into it */
    handle = dlopen(path, RTLD_NOW | RTLD_LOCAL | RTLD_NODELETE);
    if (handle == NULL) {
        snprintf(INNER_ERROR, sizeof INNER_ERROR, "cannot load %s: %s", path, dlerror());
        return;
    }
#define BIND(name)                                                                           \
    INNER.name = (fmi2##name##TYPE *)dlsym(handle, "fmi2" #name);                            \
    if (INNER.name == NULL) {                                                                \
        snprintf(INNER_ERROR, sizeof INNER_ERROR, "%s has no fmi2" #name, path);             \
        INNER.Instantiate = NULL;                                                            \
        return;                                                                              \
    }
    BIND(FreeInstance) BIND(SetupExperiment) BIND(EnterInitializationMode) BIND(ExitInitializationMode)
    BIND(Terminate) BIND(Reset) BIND(GetReal) BIND(GetInteger) BIND(SetReal) BIND(SetInteger)
    BIND(GetFMUstate) BIND(SetFMUstate) BIND(FreeFMUstate) BIND(SerializedFMUstateSize)
    BIND(SerializeFMUstate) BIND(DeSerializeFMUstate) BIND(DoStep)
    BIND(Instantiate) /* last: non-NULL means every symbol is bound */
#undef BIND
    *(void **)&INNER_FINALIZE = dlsym(handle, "finalizePythonInterpreter");
    if (INNER_FINALIZE != NULL) atexit(release_pythonfmu_state_at_exit);
}

/* ---------------------------------------------------------------------------
 * variables
 * ------------------------------------------------------------------------ */
typedef enum { TYPE_REAL, TYPE_INTEGER } VariableType;
/* CAUSALITY_OUTPUT_START: an output with initial = "exact" (a state's start value) */
typedef enum { CAUSALITY_INPUT, CAUSALITY_OUTPUT, CAUSALITY_OUTPUT_START, CAUSALITY_PARAMETER } Causality;
typedef struct {
    const char *name;
    VariableType type;
    Causality causality;
} Variable;

static const Variable VARIABLES[] = {SHIM_VARIABLES};
#define N_VARIABLES (sizeof VARIABLES / sizeof VARIABLES[0])
static const char *const CATEGORIES[] = {SHIM_CATEGORIES};
#define N_CATEGORIES (sizeof CATEGORIES / sizeof CATEGORIES[0])

/* ---------------------------------------------------------------------------
 * instance
 * ------------------------------------------------------------------------ */
typedef struct {
    FmiCore core; /* states, logging, time line */
    fmi2Component inner;
    fmi2CallbackFunctions inner_callbacks; /* ours, given to pythonfmu */
    char *name;
    fmi2Status worst_logged; /* worst status pythonfmu logged during the current call */
} Shim;

/* An FMU state: what this layer restores, and pythonfmu's state (a Python
 * object, made by the owner's slave and released through it). */
typedef struct {
    Shim *owner; /* the instance that wrote it last; its fmi2FreeInstance frees it */
    uint32_t state;
    double time;
    double start_time;
    fmi2FMUstate inner;
} Snapshot;

/* ---------------------------------------------------------------------------
 * logging
 * ------------------------------------------------------------------------ */
#define reject(shim, ...) ((fmi2Status)fmi_reject(&(shim)->core, __VA_ARGS__))

/* pythonfmu's logger: forward, remember the worst status.  A fatal message
 * is an exception in the slave: reported as an error (see the header). */
static void inner_logger(fmi2ComponentEnvironment environment, fmi2String instance_name, fmi2Status status,
                         fmi2String category, fmi2String message, ...) {
    Shim *shim = (Shim *)environment;
    /* pythonfmu passes finished text (it is not a format: no arguments follow) */
    const char *text = message ? message : "";
    (void)instance_name;
    if (shim == NULL) return;
    if (status == fmi2Fatal) {
        status = fmi2Error;
        category = "logStatusError";
    }
    if (status > shim->worst_logged && status <= fmi2Error) shim->worst_logged = status;
    fmi_log_text(&shim->core, (FmiStatus)status, category, text);
}

/* Entry check of every instance function: the state against the core's MASK_fmi2<F>. */
#define ENTER(F)                                                                                 \
    const char *function = #F;                                                                   \
    Shim *shim = (Shim *)c;                                                                      \
    if (!fmi_call_allowed(shim ? &shim->core : NULL, function, FMI_ANY_TYPE, MASK_##F)) return fmi2Error

#define REQUIRE_POINTER(function, pointer)                                     \
    if ((pointer) == NULL) return reject(shim, "%s: argument %s is NULL", function, #pointer)

/* Status of a call into pythonfmu: the worse of what it returned and what
 * the slave logged; fmi2Fatal (an exception) and a logged error put the
 * instance in the error state when `failure_enters_error` is set. */
static fmi2Status finish(Shim *shim, const char *function, fmi2Status returned, int failure_enters_error) {
    fmi2Status status = returned;
    if (status == fmi2Fatal || status == fmi2Pending) {
        if (shim->worst_logged < fmi2Error)
            reject(shim, "%s: the Python slave failed (pythonfmu status %d)", function, (int)returned);
        status = fmi2Error;
    }
    if (shim->worst_logged > status) status = shim->worst_logged;
    if (status == fmi2Error && failure_enters_error) shim->core.state = FMI_ERROR_STATE;
    return status;
}

#define INNER_CALL(function, failure_enters_error, call)                       \
    (shim->worst_logged = fmi2OK, finish(shim, function, (call), failure_enters_error))

/* ---------------------------------------------------------------------------
 * inquiry, instantiation
 * ------------------------------------------------------------------------ */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char *fmi2GetVersion(void) { return fmi2Version; }

#define host_log(functions, name, ...)                                                                          \
    fmi_log_without_instance(2, (FmiLogger2)(functions)->logger, NULL, (functions)->componentEnvironment, name,   \
                             __VA_ARGS__)

static void release_states_of(const Shim *owner);

static void free_shim(Shim *shim) {
    release_states_of(shim);
    if (shim->inner != NULL) INNER.FreeInstance(shim->inner);
    free(shim->name);
    free(shim);
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    Shim *shim;
    if (functions == NULL || functions->logger == NULL) return NULL;
    if (instanceName == NULL || instanceName[0] == '\0') {
        host_log(functions, instanceName, "fmi2Instantiate: instanceName is empty");
        return NULL;
    }
    if (fmuType != fmi2CoSimulation) {
        host_log(functions, instanceName, "fmi2Instantiate: this FMU supports Co-Simulation only (fmuType = %d)",
                 (int)fmuType);
        return NULL;
    }
    if (fmuGUID == NULL || strcmp(fmuGUID, SHIM_GUID) != 0) {
        host_log(functions, instanceName, "fmi2Instantiate: GUID %s does not match this FMU's %s",
                 fmuGUID ? fmuGUID : "(null)", SHIM_GUID);
        return NULL;
    }
    if (fmuResourceLocation == NULL) {
        host_log(functions, instanceName, "fmi2Instantiate: fmuResourceLocation is NULL");
        return NULL;
    }
    pthread_once(&INNER_ONCE, load_inner);
    if (INNER.Instantiate == NULL) {
        host_log(functions, instanceName, "fmi2Instantiate: %s", INNER_ERROR);
        return NULL;
    }
    shim = calloc(1, sizeof *shim);
    if (shim == NULL) return NULL;
    shim->name = strdup(instanceName);
    if (shim->name == NULL) {
        free(shim);
        return NULL;
    }
    fmi_core_init(&shim->core, 2, FMI_CO_SIMULATION, shim->name, N_CATEGORIES, CATEGORIES, -1, loggingOn, calloc,
                  free);
    shim->core.logger2 = (FmiLogger2)functions->logger;
    shim->core.logger_environment = functions->componentEnvironment;
    shim->inner_callbacks = *functions;
    shim->inner_callbacks.logger = inner_logger;
    shim->inner_callbacks.componentEnvironment = shim;
    shim->worst_logged = fmi2OK;
    /* pythonfmu always logs; this layer filters */
    shim->inner = INNER.Instantiate(instanceName, fmuType, fmuGUID, fmuResourceLocation, &shim->inner_callbacks,
                                    visible, fmi2True);
    if (shim->inner == NULL || shim->worst_logged >= fmi2Error) {
        host_log(functions, instanceName, "fmi2Instantiate: the Python slave could not be created (see above)");
        free_shim(shim);
        return NULL;
    }
    return shim;
}

void fmi2FreeInstance(fmi2Component c) {
    if (c != NULL) free_shim((Shim *)c);
}

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    ENTER(fmi2SetDebugLogging);
    return (fmi2Status)fmi_set_debug_logging(&shim->core, function, loggingOn, nCategories, categories);
}

/* ---------------------------------------------------------------------------
 * initialisation, termination, reset
 * ------------------------------------------------------------------------ */
fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    fmi2Status status;
    FmiCore before;
    ENTER(fmi2SetupExperiment);
    before = shim->core;
    if (fmi_setup_experiment(&shim->core, function, startTime, stopTimeDefined, stopTime) != FMI_OK) return fmi2Error;
    status = INNER_CALL(function, 0,
                        INNER.SetupExperiment(shim->inner, toleranceDefined, tolerance, startTime, stopTimeDefined,
                                              stopTime));
    if (status > fmi2Warning) shim->core = before; /* the slave refused: the time line as it was */
    return status;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    fmi2Status status;
    ENTER(fmi2EnterInitializationMode);
    status = INNER_CALL(function, 0, INNER.EnterInitializationMode(shim->inner));
    if (status <= fmi2Warning) shim->core.state = FMI_INITIALIZATION_MODE;
    return status;
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    fmi2Status status;
    ENTER(fmi2ExitInitializationMode);
    /* the slave validates the parameters here and logs an error naming the bad one */
    status = INNER_CALL(function, 1, INNER.ExitInitializationMode(shim->inner));
    if (status <= fmi2Warning) {
        shim->core.state = FMI_STEP_MODE;
        shim->core.time = shim->core.start_time;
        shim->core.discard_pending = 0;
    }
    return status;
}

fmi2Status fmi2Terminate(fmi2Component c) {
    fmi2Status status;
    ENTER(fmi2Terminate);
    status = INNER_CALL(function, 1, INNER.Terminate(shim->inner));
    if (status <= fmi2Warning) shim->core.state = FMI_TERMINATED;
    return status;
}

fmi2Status fmi2Reset(fmi2Component c) {
    fmi2Status status;
    ENTER(fmi2Reset);
    status = INNER_CALL(function, 1, INNER.Reset(shim->inner));
    if (status <= fmi2Warning) {
        shim->core.state = FMI_INSTANTIATED;
        shim->core.time = shim->core.start_time = 0.0;
        shim->core.stop_time_defined = 0;
        shim->core.discard_pending = 0;
    }
    return status;
}

/* ---------------------------------------------------------------------------
 * values
 * ------------------------------------------------------------------------ */
static const char *type_name(VariableType type) { return type == TYPE_REAL ? "Real" : "Integer"; }

static fmi2Status check_references(Shim *shim, const char *function, const fmi2ValueReference vr[], size_t nvr,
                                   VariableType type, int setting) {
    for (size_t i = 0; i < nvr; i++) {
        const Variable *var;
        if (vr[i] >= N_VARIABLES) return reject(shim, "%s: unknown value reference %u", function, (unsigned)vr[i]);
        var = &VARIABLES[vr[i]];
        if (var->type != type)
            return reject(shim, "%s: %s (value reference %u) is a %s variable", function, var->name,
                          (unsigned)vr[i], type_name(var->type));
        if (!setting) continue;
        if (var->causality == CAUSALITY_OUTPUT)
            return reject(shim, "%s: %s (value reference %u) is an output and cannot be set", function, var->name,
                          (unsigned)vr[i]);
        if (var->causality == CAUSALITY_OUTPUT_START && !(shim->core.state & FMI_BEFORE_RUNNING))
            return reject(shim, "%s: %s (value reference %u) is an output; its start value cannot be set in %s",
                          function, var->name, (unsigned)vr[i], fmi_state_name(2, shim->core.state));
        if (var->causality == CAUSALITY_PARAMETER && !(shim->core.state & FMI_BEFORE_RUNNING))
            return reject(shim, "%s: %s is a fixed parameter; it cannot be set in %s", function, var->name,
                          fmi_state_name(2, shim->core.state));
    }
    return fmi2OK;
}

/* No Boolean or String variables: any value reference is unknown. */
#define NO_VARIABLES_OF_TYPE(F)                                                                       \
    ENTER(F);                                                                                         \
    (void)value;                                                                                      \
    return no_variables_of_type(shim, function, nvr, vr)

static fmi2Status no_variables_of_type(Shim *shim, const char *function, size_t nvr, const fmi2ValueReference vr[]) {
    if (nvr == 0) return fmi2OK;
    REQUIRE_POINTER(function, vr);
    return reject(shim, "%s: unknown value reference %u (this FMU has no variable of that type)", function,
                  (unsigned)vr[0]);
}

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    ENTER(fmi2GetReal);
    if (nvr == 0) return fmi2OK;
    REQUIRE_POINTER(function, vr);
    REQUIRE_POINTER(function, value);
    if (check_references(shim, function, vr, nvr, TYPE_REAL, 0) != fmi2OK) return fmi2Error;
    return INNER_CALL(function, 0, INNER.GetReal(shim->inner, vr, nvr, value));
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    ENTER(fmi2GetInteger);
    if (nvr == 0) return fmi2OK;
    REQUIRE_POINTER(function, vr);
    REQUIRE_POINTER(function, value);
    if (check_references(shim, function, vr, nvr, TYPE_INTEGER, 0) != fmi2OK) return fmi2Error;
    return INNER_CALL(function, 0, INNER.GetInteger(shim->inner, vr, nvr, value));
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    ENTER(fmi2SetReal);
    if (nvr == 0) return fmi2OK;
    REQUIRE_POINTER(function, vr);
    REQUIRE_POINTER(function, value);
    if (check_references(shim, function, vr, nvr, TYPE_REAL, 1) != fmi2OK) return fmi2Error;
    /* a non-finite input (a lost measurement) is reported by doStep; a parameter or start value must be a number */
    for (size_t i = 0; i < nvr; i++)
        if ((VARIABLES[vr[i]].causality == CAUSALITY_PARAMETER || VARIABLES[vr[i]].causality == CAUSALITY_OUTPUT_START) &&
            !isfinite(value[i]))
            return reject(shim, "%s: %s = %g is not finite", function, VARIABLES[vr[i]].name, value[i]);
    return INNER_CALL(function, 0, INNER.SetReal(shim->inner, vr, nvr, value));
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    ENTER(fmi2SetInteger);
    if (nvr == 0) return fmi2OK;
    REQUIRE_POINTER(function, vr);
    REQUIRE_POINTER(function, value);
    if (check_references(shim, function, vr, nvr, TYPE_INTEGER, 1) != fmi2OK) return fmi2Error;
    return INNER_CALL(function, 0, INNER.SetInteger(shim->inner, vr, nvr, value));
}

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    NO_VARIABLES_OF_TYPE(fmi2GetBoolean);
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    NO_VARIABLES_OF_TYPE(fmi2GetString);
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    NO_VARIABLES_OF_TYPE(fmi2SetBoolean);
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    NO_VARIABLES_OF_TYPE(fmi2SetString);
}

/* ---------------------------------------------------------------------------
 * FMU states
 * ------------------------------------------------------------------------ */
/* One registry for every instance of this FMU in the process (this binary):
 * a state may be set, serialised, overwritten or freed through any instance of
 * the same FMU loaded from the same folder, as in the native FMUs (it carries
 * the parameters, so the instance continues as the one that saved it).
 *
 * The importer holds a handle, never one of our addresses: handles are
 * addresses inside STATE_HANDLES (reserved, never read or written), handed out
 * in turn, so a pointer is recognised by a lookup, never by reading what it
 * points to.  A freed, foreign (another FMU's, or this FMU's loaded from
 * another folder: another binary, another registry) or garbage pointer is not
 * in the registry and gets fmi2Error with a message; a freed handle is not
 * handed out again before 2^24 further states have been made.
 *
 * The lock is held through each state function, pythonfmu's call included,
 * so no thread frees a state another one is using.  It is error-checking: a
 * state function called back from the logger during another one in the same
 * thread is refused instead of deadlocking. */
#define STATE_HANDLE_SPACE ((size_t)1 << 24)
static unsigned char STATE_HANDLES[STATE_HANDLE_SPACE]; /* address space only (.bss, never touched) */

typedef struct {
    const void *handle;
    Snapshot *snapshot;
} LiveState;

static pthread_mutex_t STATES_LOCK = PTHREAD_ERRORCHECK_MUTEX_INITIALIZER_NP;
static LiveState *LIVE_STATES;
static size_t N_LIVE_STATES, LIVE_STATES_CAPACITY;
static size_t NEXT_HANDLE; /* index into STATE_HANDLES of the next handle to try */

/* Callers hold STATES_LOCK from here to the end of the section. */
static ptrdiff_t live_index(const void *handle) {
    for (size_t i = 0; i < N_LIVE_STATES; i++)
        if (LIVE_STATES[i].handle == handle) return (ptrdiff_t)i;
    return -1;
}

static int lock_states(Shim *shim, const char *function) {
    if (pthread_mutex_lock(&STATES_LOCK) == 0) return 1;
    reject(shim, "%s: called during another FMU-state call of this FMU in the same thread", function);
    return 0;
}

static Snapshot *registered(Shim *shim, const char *function, fmi2FMUstate state) {
    ptrdiff_t index;
    if (state == NULL) {
        reject(shim, "%s: FMUstate is NULL", function);
        return NULL;
    }
    index = live_index(state);
    if (index < 0) {
        reject(shim, "%s: not a live FMU state of this FMU (freed, garbage, another FMU's, or of this FMU "
                     "loaded from another folder: serialise it to move it there)", function);
        return NULL;
    }
    return LIVE_STATES[index].snapshot;
}

/* A new handle for `snapshot`, NULL when out of memory or handles. */
static fmi2FMUstate register_state(Snapshot *snapshot) {
    const void *handle = NULL;
    if (N_LIVE_STATES >= STATE_HANDLE_SPACE) return NULL;
    if (N_LIVE_STATES == LIVE_STATES_CAPACITY) {
        size_t capacity = LIVE_STATES_CAPACITY ? 2 * LIVE_STATES_CAPACITY : 16;
        LiveState *grown = realloc(LIVE_STATES, capacity * sizeof *grown);
        if (grown == NULL) return NULL;
        LIVE_STATES = grown;
        LIVE_STATES_CAPACITY = capacity;
    }
    do { /* the next handle not in use (after a wrap-around some may still be live) */
        handle = STATE_HANDLES + NEXT_HANDLE;
        NEXT_HANDLE = (NEXT_HANDLE + 1) % STATE_HANDLE_SPACE;
    } while (live_index(handle) >= 0);
    LIVE_STATES[N_LIVE_STATES].handle = handle;
    LIVE_STATES[N_LIVE_STATES].snapshot = snapshot;
    N_LIVE_STATES++;
    return (fmi2FMUstate)handle;
}

static void release_inner(Snapshot *snapshot) {
    if (snapshot->inner != NULL) INNER.FreeFMUstate(snapshot->owner->inner, &snapshot->inner);
    snapshot->inner = NULL;
}

static void drop_state(size_t index) {
    release_inner(LIVE_STATES[index].snapshot);
    free(LIVE_STATES[index].snapshot);
    LIVE_STATES[index] = LIVE_STATES[--N_LIVE_STATES];
}

/* fmi2FreeInstance: the states the instance owns go with it (FMI 2.0: it
 * frees everything its functions allocated); their handles become invalid. */
static void release_states_of(const Shim *owner) {
    /* locked unless called back during a state call of this thread (which then holds the lock) */
    const int locked = pthread_mutex_lock(&STATES_LOCK) == 0;
    for (size_t i = N_LIVE_STATES; i-- > 0;)
        if (LIVE_STATES[i].snapshot->owner == owner) drop_state(i);
    if (locked) pthread_mutex_unlock(&STATES_LOCK);
}

/* `inner` (made by shim's slave) with this layer's fields, as the state *FMUstate:
 * a new one if *FMUstate is NULL, else the registered state it names (the
 * caller checked it under the lock), overwritten and then owned by shim. */
static fmi2Status keep_state(Shim *shim, const char *function, fmi2FMUstate *FMUstate, fmi2FMUstate inner,
                             uint32_t state, double time, double start_time, fmi2Status status) {
    fmi2FMUstate handle = *FMUstate;
    Snapshot *snapshot;
    if (handle != NULL) {
        /* looked up again: a logger called back during the slave's call may have freed its owner */
        if ((snapshot = registered(shim, function, handle)) == NULL) {
            INNER.FreeFMUstate(shim->inner, &inner);
            return fmi2Error;
        }
        release_inner(snapshot);
    } else if ((snapshot = calloc(1, sizeof *snapshot)) == NULL || (handle = register_state(snapshot)) == NULL) {
        free(snapshot);
        INNER.FreeFMUstate(shim->inner, &inner);
        return reject(shim, "%s: out of memory", function);
    }
    snapshot->owner = shim;
    snapshot->inner = inner;
    snapshot->state = state;
    snapshot->time = time;
    snapshot->start_time = start_time;
    *FMUstate = handle;
    return status;
}

static fmi2Status get_state(Shim *shim, const char *function, fmi2FMUstate *FMUstate) {
    fmi2FMUstate inner = NULL;
    fmi2Status status;
    if (*FMUstate != NULL && registered(shim, function, *FMUstate) == NULL) return fmi2Error;
    status = INNER_CALL(function, 0, INNER.GetFMUstate(shim->inner, &inner));
    if (status > fmi2Warning || inner == NULL) {
        if (inner != NULL) INNER.FreeFMUstate(shim->inner, &inner);
        return status > fmi2Warning ? status : reject(shim, "%s: the slave returned no state", function);
    }
    return keep_state(shim, function, FMUstate, inner, shim->core.state, shim->core.time, shim->core.start_time,
                      status);
}

static fmi2Status set_state(Shim *shim, const char *function, fmi2FMUstate FMUstate) {
    const Snapshot *snapshot = registered(shim, function, FMUstate);
    Snapshot saved;
    fmi2Status status;
    if (snapshot == NULL) return fmi2Error;
    saved = *snapshot; /* this layer's fields, whatever a logger called back during the slave's call frees */
    /* the slave checks the state and rebuilds its controller if the state's parameters differ */
    status = INNER_CALL(function, 0, INNER.SetFMUstate(shim->inner, saved.inner));
    if (status > fmi2Warning) return status;
    shim->core.state = saved.state;
    shim->core.time = saved.time;
    shim->core.discard_pending = 0;
    shim->core.start_time = saved.start_time;
    return status;
}

static fmi2Status free_state(Shim *shim, const char *function, fmi2FMUstate *FMUstate) {
    if (registered(shim, function, *FMUstate) == NULL) return fmi2Error;
    drop_state((size_t)live_index(*FMUstate));
    *FMUstate = NULL;
    return fmi2OK;
}

/* The public state functions: the entry check, then `body` under STATES_LOCK. */
#define WITH_STATES_LOCKED(body)                                                                  \
    do {                                                                                          \
        fmi2Status locked_status;                                                                 \
        if (!lock_states(shim, function)) return fmi2Error;                                       \
        locked_status = (body);                                                                   \
        pthread_mutex_unlock(&STATES_LOCK);                                                       \
        return locked_status;                                                                     \
    } while (0)

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    ENTER(fmi2GetFMUstate);
    REQUIRE_POINTER(function, FMUstate);
    WITH_STATES_LOCKED(get_state(shim, function, FMUstate));
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    ENTER(fmi2SetFMUstate);
    WITH_STATES_LOCKED(set_state(shim, function, FMUstate));
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    ENTER(fmi2FreeFMUstate);
    REQUIRE_POINTER(function, FMUstate);
    if (*FMUstate == NULL) return fmi2OK; /* nothing to free, e.g. a second free */
    WITH_STATES_LOCKED(free_state(shim, function, FMUstate));
}

/* Serialised layout (host byte order): magic, GUID length and bytes, this
 * layer's fields, length and FNV-1a checksum of pythonfmu's bytes, the bytes. */
static const char SERIAL_MAGIC[8] = {'R', 'C', 'S', 'H', 'I', 'M', 'S', '1'};

static size_t header_bytes(void) {
    return sizeof SERIAL_MAGIC + sizeof(uint32_t) + strlen(SHIM_GUID) + sizeof(uint32_t) + 2 * sizeof(double) +
           2 * sizeof(uint64_t);
}

static uint64_t fnv1a(const unsigned char *data, size_t n) {
    uint64_t hash = 0xcbf29ce484222325ull;
    for (size_t i = 0; i < n; i++) {
        hash ^= data[i];
        hash *= 0x100000001b3ull;
    }
    return hash;
}

typedef struct {
    unsigned char *data;
    size_t size, position;
    int overflow;
} Cursor;

static void put(Cursor *cursor, const void *source, size_t n) {
    if (cursor->position + n > cursor->size) {
        cursor->overflow = 1;
        return;
    }
    memcpy(cursor->data + cursor->position, source, n);
    cursor->position += n;
}

static void take(Cursor *cursor, void *target, size_t n) {
    if (cursor->position + n > cursor->size) {
        cursor->overflow = 1;
        memset(target, 0, n);
        return;
    }
    memcpy(target, cursor->data + cursor->position, n);
    cursor->position += n;
}

static fmi2Status state_size(Shim *shim, const char *function, fmi2FMUstate FMUstate, size_t *size) {
    Snapshot *snapshot;
    size_t inner_size = 0;
    fmi2Status status;
    if ((snapshot = registered(shim, function, FMUstate)) == NULL) return fmi2Error;
    status = INNER_CALL(function, 0, INNER.SerializedFMUstateSize(shim->inner, snapshot->inner, &inner_size));
    if (status > fmi2Warning) return status;
    *size = header_bytes() + inner_size;
    return status;
}

static fmi2Status serialize_state(Shim *shim, const char *function, fmi2FMUstate FMUstate,
                                  fmi2Byte serializedState[], size_t size) {
    Snapshot *snapshot;
    size_t inner_size = 0;
    uint32_t guid_length = (uint32_t)strlen(SHIM_GUID);
    uint64_t length, checksum;
    Cursor cursor = {(unsigned char *)serializedState, size, 0, 0};
    fmi2Status status;
    if ((snapshot = registered(shim, function, FMUstate)) == NULL) return fmi2Error;
    status = INNER_CALL(function, 0, INNER.SerializedFMUstateSize(shim->inner, snapshot->inner, &inner_size));
    if (status > fmi2Warning) return status;
    if (size < header_bytes() + inner_size)
        return reject(shim, "%s: buffer of %zu bytes, %zu needed", function, size, header_bytes() + inner_size);
    status = INNER_CALL(function, 0,
                        INNER.SerializeFMUstate(shim->inner, snapshot->inner,
                                                serializedState + header_bytes(), inner_size));
    if (status > fmi2Warning) return status;
    length = inner_size;
    checksum = fnv1a((const unsigned char *)serializedState + header_bytes(), inner_size);
    put(&cursor, SERIAL_MAGIC, sizeof SERIAL_MAGIC);
    put(&cursor, &guid_length, sizeof guid_length);
    put(&cursor, SHIM_GUID, guid_length);
    put(&cursor, &snapshot->state, sizeof snapshot->state);
    put(&cursor, &snapshot->time, sizeof snapshot->time);
    put(&cursor, &snapshot->start_time, sizeof snapshot->start_time);
    put(&cursor, &length, sizeof length);
    put(&cursor, &checksum, sizeof checksum);
    if (cursor.overflow || cursor.position != header_bytes())
        return reject(shim, "%s: internal error, header size mismatch", function);
    return status;
}

static fmi2Status deserialize_state(Shim *shim, const char *function, const fmi2Byte serializedState[],
                                    size_t size, fmi2FMUstate *FMUstate) {
    char magic[sizeof SERIAL_MAGIC];
    char guid[256];
    uint32_t guid_length = 0, state = 0;
    double time = 0.0, start_time = 0.0;
    uint64_t length = 0, checksum = 0;
    Cursor cursor = {(unsigned char *)serializedState, size, 0, 0};
    fmi2FMUstate inner = NULL;
    fmi2Status status;
    if (*FMUstate != NULL && registered(shim, function, *FMUstate) == NULL) return fmi2Error;
    take(&cursor, magic, sizeof magic);
    if (cursor.overflow || memcmp(magic, SERIAL_MAGIC, sizeof magic) != 0)
        return reject(shim, "%s: not a serialised state of this FMU (%zu bytes)", function, size);
    take(&cursor, &guid_length, sizeof guid_length);
    if (cursor.overflow || guid_length >= sizeof guid) return reject(shim, "%s: corrupt serialised state", function);
    take(&cursor, guid, guid_length);
    guid[guid_length] = '\0';
    if (cursor.overflow || strcmp(guid, SHIM_GUID) != 0)
        return reject(shim, "%s: serialised state of another FMU build (GUID %s, this FMU %s)", function,
                      cursor.overflow ? "?" : guid, SHIM_GUID);
    take(&cursor, &state, sizeof state);
    take(&cursor, &time, sizeof time);
    take(&cursor, &start_time, sizeof start_time);
    take(&cursor, &length, sizeof length);
    take(&cursor, &checksum, sizeof checksum);
    if (cursor.overflow || length != size - cursor.position)
        return reject(shim, "%s: truncated or padded serialised state (%zu bytes)", function, size);
    if (!fmi_is_valid_state(state) || !isfinite(time) || !isfinite(start_time) ||
        fnv1a(cursor.data + cursor.position, (size_t)length) != checksum)
        return reject(shim, "%s: corrupt serialised state (checksum or fields)", function);
    status = INNER_CALL(function, 0,
                        INNER.DeSerializeFMUstate(shim->inner, serializedState + cursor.position, (size_t)length,
                                                  &inner));
    if (status > fmi2Warning || inner == NULL) {
        if (inner != NULL) INNER.FreeFMUstate(shim->inner, &inner);
        return status > fmi2Warning ? status : reject(shim, "%s: the slave returned no state", function);
    }
    return keep_state(shim, function, FMUstate, inner, state, time, start_time, status);
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    ENTER(fmi2SerializedFMUstateSize);
    REQUIRE_POINTER(function, size);
    WITH_STATES_LOCKED(state_size(shim, function, FMUstate, size));
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    ENTER(fmi2SerializeFMUstate);
    REQUIRE_POINTER(function, serializedState);
    WITH_STATES_LOCKED(serialize_state(shim, function, FMUstate, serializedState, size));
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    ENTER(fmi2DeSerializeFMUstate);
    REQUIRE_POINTER(function, serializedState);
    REQUIRE_POINTER(function, FMUstate);
    WITH_STATES_LOCKED(deserialize_state(shim, function, serializedState, size, FMUstate));
}

/* ---------------------------------------------------------------------------
 * stepping
 * ------------------------------------------------------------------------ */
fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    const double t = currentCommunicationPoint, h = communicationStepSize;
    fmi2Status status;
    ENTER(fmi2DoStep);
    if (fmi_check_step(&shim->core, function, t, h) != FMI_OK) return fmi2Error;
    /* the slave logs an error (step rejected, u held) or a discard (non-finite input) and returns false */
    status = INNER_CALL(function, 0, INNER.DoStep(shim->inner, t, h, noSetFMUStatePriorToCurrentPoint));
    if (status <= fmi2Discard) fmi_step_done(&shim->core, t, h, (FmiStatus)status);
    return status;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    ENTER(fmi2CancelStep);
    return reject(shim, "fmi2CancelStep: fmi2DoStep never runs asynchronously");
}

/* Status inquiries: fmi2DoStep never runs asynchronously, so there is no pending
 * status; of the others only fmi2LastSuccessfulTime and fmi2Terminated are answered. */
#define NO_STATUS(F, why)                                                                        \
    ENTER(F);                                                                                    \
    (void)s;                                                                                     \
    (void)value;                                                                                 \
    return reject(shim, "%s: %s", function, why)

#define ONE_STATUS(F, kind, answer)                                                              \
    ENTER(F);                                                                                    \
    REQUIRE_POINTER(function, value);                                                            \
    if (s != kind) return reject(shim, "%s: only " #kind, function);                             \
    *value = (answer);                                                                           \
    return fmi2OK

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    NO_STATUS(fmi2GetStatus, "fmi2DoStep never runs asynchronously (no pending status)");
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    ONE_STATUS(fmi2GetRealStatus, fmi2LastSuccessfulTime, shim->core.time);
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    NO_STATUS(fmi2GetIntegerStatus, "no integer status");
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    ONE_STATUS(fmi2GetBooleanStatus, fmi2Terminated, fmi2False); /* neither slave ever asks to end the simulation */
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    NO_STATUS(fmi2GetStringStatus, "fmi2DoStep never runs asynchronously");
}

/* ---------------------------------------------------------------------------
 * not supported (capability flags false in modelDescription.xml)
 * ------------------------------------------------------------------------ */
fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    ENTER(fmi2GetDirectionalDerivative);
    (void)vUnknown_ref, (void)nUnknown, (void)vKnown_ref, (void)nKnown, (void)dvKnown, (void)dvUnknown;
    return reject(shim, "fmi2GetDirectionalDerivative: not provided (providesDirectionalDerivative = false)");
}

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    ENTER(fmi2SetRealInputDerivatives);
    (void)vr, (void)nvr, (void)order, (void)value;
    return reject(shim, "fmi2SetRealInputDerivatives: inputs are sampled, not interpolated (canInterpolateInputs = false)");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    ENTER(fmi2GetRealOutputDerivatives);
    (void)vr, (void)nvr, (void)order, (void)value;
    return reject(shim, "fmi2GetRealOutputDerivatives: not provided (maxOutputDerivativeOrder = 0)");
}
