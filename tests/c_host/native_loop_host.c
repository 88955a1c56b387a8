/*
 * A C host for the native FMUs on any platform: loads SnakePassiveJoint and
 * RollingControllerNative from their unzipped FMU folders as an importer
 * does (the binary of this host's platform folder: dlopen, or LoadLibrary on
 * Windows), runs the closed loop in Co-Simulation and writes one CSV row per
 * communication point.
 *
 *   native_loop_host PLANT_DIR PLANT_GUID CONTROLLER_DIR CONTROLLER_GUID T_END DT OUT_CSV
 *                    PLANT_VRS CONTROLLER_VRS [r:VR=VALUE | i:VR=VALUE]...
 *
 * PLANT_VRS: theta,psi0,dtheta,dpsi0,u,s_h of the plant; CONTROLLER_VRS:
 * theta,psi0,dtheta,dpsi0,u,s_h,solve_time (Real), fallbacks,control_lost
 * (Integer) of the controller (value references, comma-separated, read from
 * the model descriptions by the caller).  r:/i: set a Real/Integer controller
 * parameter before initialisation.  The plant starts from its start values.
 * At each t_k: the plant state to the controller, the controller's step, its
 * command to the plant, the plant's step (as the project's harness).  Row k:
 * t_k, the state at t_k, the command held over [t_k, t_k + DT], solve_time,
 * fallbacks and control_lost after that step.  Exit 0 when every call
 * returned OK (the controller's step: Warning allowed, the declared loss of
 * control) and nothing was logged as an error.
 *
 * One source for both FMI versions: -DFMI_VERSION=3 builds the FMI 3.0 host
 * (GUID: the instantiation token; Real/Integer: Float64/Int32; the 3.0
 * platform folder), the default FMI 2.0.  Only the version layer below
 * differs; the loop is the same code.
 */
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#if defined(_WIN32)
#define WIN32_LEAN_AND_MEAN
#include <windows.h>
#else
#include <dlfcn.h>
#endif

#ifndef FMI_VERSION
#define FMI_VERSION 2
#endif

#if FMI_VERSION == 3
#include "fmi3Functions.h"
#else
#include "fmi2Functions.h"
#endif

#if FMI_VERSION == 3 && defined(_WIN64)
#define PLATFORM_FOLDER "x86_64-windows"
#define LIBRARY_SUFFIX ".dll"
#elif FMI_VERSION == 3 && defined(__APPLE__) && defined(__aarch64__)
#define PLATFORM_FOLDER "aarch64-darwin"
#define LIBRARY_SUFFIX ".dylib"
#elif FMI_VERSION == 3 && defined(__APPLE__)
#define PLATFORM_FOLDER "x86_64-darwin"
#define LIBRARY_SUFFIX ".dylib"
#elif FMI_VERSION == 3 && defined(__linux__) && defined(__x86_64__)
#define PLATFORM_FOLDER "x86_64-linux"
#define LIBRARY_SUFFIX ".so"
#elif defined(_WIN64)
#define PLATFORM_FOLDER "win64"
#define LIBRARY_SUFFIX ".dll"
#elif defined(__APPLE__)
#define PLATFORM_FOLDER "darwin64"
#define LIBRARY_SUFFIX ".dylib"
#elif defined(__linux__) && defined(__aarch64__)
#define PLATFORM_FOLDER "aarch64-linux" /* FMI 2.0 names no ARM platform: the FMI 3.0 tuple */
#define LIBRARY_SUFFIX ".so"
#elif defined(__linux__) && defined(__x86_64__)
#define PLATFORM_FOLDER "linux64"
#define LIBRARY_SUFFIX ".so"
#else
#error "no FMI platform folder known for this target"
#endif

static int errors_logged = 0;

/* ---- the version layer: types, logger, the functions the loop calls ---- */
#if FMI_VERSION == 3
typedef fmi3Status Status;
typedef fmi3ValueReference ValueReference;
typedef fmi3Int32 Integer;
#define STATUS_OK fmi3OK
#define STATUS_WARNING fmi3Warning

static void log_message(fmi3InstanceEnvironment env, fmi3Status status, fmi3String category, fmi3String message) {
    if (status >= fmi3Error) errors_logged++;
    fprintf(stderr, "[%s %d %s] %s\n", env ? (const char *)env : "?", (int)status, category ? category : "",
            message ? message : "");
}
#else
typedef fmi2Status Status;
typedef fmi2ValueReference ValueReference;
typedef fmi2Integer Integer;
#define STATUS_OK fmi2OK
#define STATUS_WARNING fmi2Warning

static void log_message(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                        fmi2String message, ...) {
    va_list args;
    (void)env;
    if (status >= fmi2Error) errors_logged++;
    fprintf(stderr, "[%s %d %s] ", name ? name : "?", (int)status, category ? category : "");
    va_start(args, message);
    vfprintf(stderr, message, args);
    va_end(args);
    fputc('\n', stderr);
}
#endif

typedef void (*Function)(void);

typedef struct {
#if defined(_WIN32)
    HMODULE library;
#else
    void *library;
#endif
#if FMI_VERSION == 3
    fmi3Instance c;
    fmi3InstantiateCoSimulationTYPE *instantiate;
    fmi3FreeInstanceTYPE *free_instance;
    fmi3EnterInitializationModeTYPE *enter_init;
    fmi3ExitInitializationModeTYPE *exit_init;
    fmi3TerminateTYPE *terminate;
    fmi3GetFloat64TYPE *get_real;
    fmi3SetFloat64TYPE *set_real;
    fmi3GetInt32TYPE *get_integer;
    fmi3SetInt32TYPE *set_integer;
    fmi3DoStepTYPE *do_step;
#else
    fmi2Component c;
    fmi2InstantiateTYPE *instantiate;
    fmi2FreeInstanceTYPE *free_instance;
    fmi2SetupExperimentTYPE *setup;
    fmi2EnterInitializationModeTYPE *enter_init;
    fmi2ExitInitializationModeTYPE *exit_init;
    fmi2TerminateTYPE *terminate;
    fmi2GetRealTYPE *get_real;
    fmi2SetRealTYPE *set_real;
    fmi2GetIntegerTYPE *get_integer;
    fmi2SetIntegerTYPE *set_integer;
    fmi2DoStepTYPE *do_step;
#endif
} Fmu;

/* a function pointer from the library (ISO C has no object-to-function pointer cast) */
static Function symbol(Fmu *fmu, const char *name) {
    Function f = NULL;
#if defined(_WIN32)
    FARPROC address = GetProcAddress(fmu->library, name);
    memcpy(&f, &address, sizeof f);
#else
    void *address = dlsym(fmu->library, name);
    memcpy(&f, &address, sizeof f);
#endif
    return f;
}

static int load(Fmu *fmu, const char *dir, const char *identifier) {
    char path[4096];
    Function f;
    snprintf(path, sizeof path, "%s/binaries/" PLATFORM_FOLDER "/%s" LIBRARY_SUFFIX, dir, identifier);
#if defined(_WIN32)
    fmu->library = LoadLibraryA(path);
    if (fmu->library == NULL) {
        fprintf(stderr, "cannot load %s: error %lu\n", path, (unsigned long)GetLastError());
        return 0;
    }
#else
    fmu->library = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (fmu->library == NULL) {
        fprintf(stderr, "cannot load %s: %s\n", path, dlerror());
        return 0;
    }
#endif
#define GET(field, name)                                                                                  \
    if ((f = symbol(fmu, name)) == NULL) {                                                                \
        fprintf(stderr, "%s has no %s\n", path, name);                                                    \
        return 0;                                                                                         \
    }                                                                                                     \
    memcpy(&fmu->field, &f, sizeof f);
#if FMI_VERSION == 3
    GET(instantiate, "fmi3InstantiateCoSimulation") GET(free_instance, "fmi3FreeInstance")
    GET(enter_init, "fmi3EnterInitializationMode") GET(exit_init, "fmi3ExitInitializationMode")
    GET(terminate, "fmi3Terminate") GET(get_real, "fmi3GetFloat64") GET(set_real, "fmi3SetFloat64")
    GET(get_integer, "fmi3GetInt32") GET(set_integer, "fmi3SetInt32") GET(do_step, "fmi3DoStep")
#else
    GET(instantiate, "fmi2Instantiate") GET(free_instance, "fmi2FreeInstance") GET(setup, "fmi2SetupExperiment")
    GET(enter_init, "fmi2EnterInitializationMode") GET(exit_init, "fmi2ExitInitializationMode")
    GET(terminate, "fmi2Terminate") GET(get_real, "fmi2GetReal") GET(set_real, "fmi2SetReal")
    GET(get_integer, "fmi2GetInteger") GET(set_integer, "fmi2SetInteger") GET(do_step, "fmi2DoStep")
#endif
#undef GET
    return 1;
}

/* a Co-Simulation instance; neither FMU has resources, the location is passed as an importer would */
static int instantiate(Fmu *fmu, const char *name, const char *dir, const char *token) {
#if FMI_VERSION == 3
    char resources[4096];
    snprintf(resources, sizeof resources, "%s/resources/", dir);
    /* the instance name is the logger's environment: FMI 3.0's logger is not told the instance */
    fmu->c = fmu->instantiate(name, token, resources, fmi3False, fmi3False, fmi3False, fmi3False, NULL, 0,
                              (fmi3InstanceEnvironment)name, log_message, NULL);
#else
    static const fmi2CallbackFunctions callbacks = {log_message, calloc, free, NULL, NULL};
    (void)dir;
    fmu->c = fmu->instantiate(name, fmi2CoSimulation, token, "file:///resources", &callbacks, fmi2False, fmi2False);
#endif
    if (fmu->c == NULL) fprintf(stderr, "instantiating %s failed\n", name);
    return fmu->c != NULL;
}

/* into Initialization Mode over [0, t_end], no tolerance */
static Status enter_initialization(Fmu *fmu, double t_end) {
#if FMI_VERSION == 3
    return fmu->enter_init(fmu->c, fmi3False, 0.0, 0.0, fmi3True, t_end);
#else
    Status status = fmu->setup(fmu->c, fmi2False, 0.0, 0.0, fmi2True, t_end);
    return status > fmi2OK ? status : fmu->enter_init(fmu->c);
#endif
}

static Status get_real(Fmu *fmu, const ValueReference *vr, size_t n, double *values) {
#if FMI_VERSION == 3
    return fmu->get_real(fmu->c, vr, n, values, n);
#else
    return fmu->get_real(fmu->c, vr, n, values);
#endif
}

static Status set_real(Fmu *fmu, const ValueReference *vr, size_t n, const double *values) {
#if FMI_VERSION == 3
    return fmu->set_real(fmu->c, vr, n, values, n);
#else
    return fmu->set_real(fmu->c, vr, n, values);
#endif
}

static Status get_integer(Fmu *fmu, const ValueReference *vr, size_t n, Integer *values) {
#if FMI_VERSION == 3
    return fmu->get_integer(fmu->c, vr, n, values, n);
#else
    return fmu->get_integer(fmu->c, vr, n, values);
#endif
}

static Status set_integer(Fmu *fmu, const ValueReference *vr, size_t n, const Integer *values) {
#if FMI_VERSION == 3
    return fmu->set_integer(fmu->c, vr, n, values, n);
#else
    return fmu->set_integer(fmu->c, vr, n, values);
#endif
}

/* one communication step [t, t + dt]; FMI 3.0: a full step, no early return, no termination, no event */
static Status do_step(Fmu *fmu, double t, double dt) {
#if FMI_VERSION == 3
    fmi3Boolean event_needed = fmi3True, terminate = fmi3True, early_return = fmi3True;
    fmi3Float64 reached = -1.0;
    Status status = fmu->do_step(fmu->c, t, dt, fmi3True, &event_needed, &terminate, &early_return, &reached);
    if (status <= fmi3Warning && (event_needed || terminate || early_return || reached != t + dt)) {
        fprintf(stderr, "fmi3DoStep at t=%.17g: eventHandlingNeeded=%d terminateSimulation=%d earlyReturn=%d "
                        "lastSuccessfulTime=%.17g\n", t, (int)event_needed, (int)terminate, (int)early_return, reached);
        return fmi3Error;
    }
    return status;
#else
    return fmu->do_step(fmu->c, t, dt, fmi2True);
#endif
}

static void unload(Fmu *fmu) {
#if defined(_WIN32)
    FreeLibrary(fmu->library);
#else
    dlclose(fmu->library);
#endif
}

#define CHECK_AT_MOST(worst, call)                                                                         \
    do {                                                                                                   \
        Status status_ = (call);                                                                       \
        if (status_ > (worst)) {                                                                           \
            fprintf(stderr, "%s:%d: %s returned %d\n", __FILE__, __LINE__, #call, (int)status_);         \
            return 1;                                                                                      \
        }                                                                                                  \
    } while (0)
#define CHECK(call) CHECK_AT_MOST(STATUS_OK, call)

/* "a,b,c" -> n value references; 0 if the list does not have exactly n */
static int parse_refs(const char *text, ValueReference *refs, int n) {
    int count = 0;
    const char *p = text;
    char *end;
    while (*p && count < n) {
        refs[count++] = (ValueReference)strtoul(p, &end, 10);
        if (end == p || (*end != ',' && *end != '\0')) return 0;
        p = *end == ',' ? end + 1 : end;
    }
    return count == n && *p == '\0';
}

int main(int argc, char **argv) {
    Fmu plant, controller;
    ValueReference plant_vr[6], controller_vr[9];
    double x[4], command[3], t_end, dt;
    Integer counters[2] = {0, 0};
    long n_steps, k;
    FILE *csv;
    int i;
    if (argc < 10) {
        fprintf(stderr, "usage: %s PLANT_DIR PLANT_GUID CONTROLLER_DIR CONTROLLER_GUID T_END DT OUT_CSV "
                        "PLANT_VRS CONTROLLER_VRS [r:VR=VALUE | i:VR=VALUE]...\n", argv[0]);
        return 2;
    }
    t_end = atof(argv[5]);
    dt = atof(argv[6]);
    if (!(dt > 0.0) || !(t_end > 0.0) || !parse_refs(argv[8], plant_vr, 6) || !parse_refs(argv[9], controller_vr, 9)) {
        fprintf(stderr, "bad T_END, DT or value reference lists\n");
        return 2;
    }
    memset(&plant, 0, sizeof plant);
    memset(&controller, 0, sizeof controller);
    if (!load(&plant, argv[1], "SnakePassiveJoint") || !load(&controller, argv[3], "RollingControllerNative"))
        return 2;
    if (!instantiate(&plant, "plant", argv[1], argv[2]) || !instantiate(&controller, "controller", argv[3], argv[4]))
        return 1;
    CHECK(enter_initialization(&controller, t_end));
    CHECK(enter_initialization(&plant, t_end));
    for (i = 10; i < argc; i++) {
        unsigned long vr;
        double value;
        char kind;
        if (sscanf(argv[i], "%c:%lu=%lf", &kind, &vr, &value) != 3 || (kind != 'r' && kind != 'i')) {
            fprintf(stderr, "bad parameter argument %s\n", argv[i]);
            return 2;
        }
        ValueReference ref = (ValueReference)vr;
        if (kind == 'r') {
            CHECK(set_real(&controller, &ref, 1, &value));
        } else {
            Integer integer = (Integer)value;
            CHECK(set_integer(&controller, &ref, 1, &integer));
        }
    }
    /* the plant's start state to the controller, the controller's s_h (valid in Initialization Mode) back */
    CHECK(get_real(&plant, plant_vr, 4, x));
    CHECK(set_real(&controller, controller_vr, 4, x));
    CHECK(get_real(&controller, controller_vr + 4, 2, command));
    CHECK(set_real(&plant, plant_vr + 4, 2, command));
    CHECK(controller.exit_init(controller.c));
    CHECK(plant.exit_init(plant.c));
    csv = fopen(argv[7], "w");
    if (csv == NULL) {
        fprintf(stderr, "cannot write %s\n", argv[7]);
        return 2;
    }
    fprintf(csv, "t,theta,psi0,dtheta,dpsi0,u,s_h,solve_time,fallbacks,control_lost\n");
    n_steps = lround(t_end / dt);
    for (k = 0; k < n_steps; k++) {
        double t = (double)k * dt;
        CHECK(get_real(&plant, plant_vr, 4, x));
        CHECK(set_real(&controller, controller_vr, 4, x));
        CHECK_AT_MOST(STATUS_WARNING, do_step(&controller, t, dt));
        CHECK(get_real(&controller, controller_vr + 4, 3, command));
        CHECK(get_integer(&controller, controller_vr + 7, 2, counters));
        CHECK(set_real(&plant, plant_vr + 4, 2, command));
        CHECK(do_step(&plant, t, dt));
        fprintf(csv, "%.17g,%.17g,%.17g,%.17g,%.17g,%.17g,%.17g,%.17g,%d,%d\n", t, x[0], x[1], x[2], x[3],
                command[0], command[1], command[2], (int)counters[0], (int)counters[1]);
    }
    fclose(csv);
    CHECK(get_real(&plant, plant_vr, 4, x));
    CHECK(controller.terminate(controller.c));
    CHECK(plant.terminate(plant.c));
    controller.free_instance(controller.c);
    plant.free_instance(plant.c);
    unload(&controller);
    unload(&plant);
    for (i = 0; i < 4; i++) {
        if (!isfinite(x[i])) {
            fprintf(stderr, "state %d not finite\n", i);
            return 1;
        }
    }
    printf("platform=%s t=%.6f theta=%.17g psi0=%.17g u=%.17g fallbacks=%d control_lost=%d errors=%d\n",
           PLATFORM_FOLDER, (double)n_steps * dt, x[0], x[1], command[0], (int)counters[0], (int)counters[1],
           errors_logged);
    return errors_logged == 0 ? 0 : 1;
}
