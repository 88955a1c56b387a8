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
 * returned fmi2OK (the controller's step: fmi2Warning allowed, the declared
 * loss of control) and nothing was logged as an error.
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

#include "fmi2Functions.h"

#if defined(_WIN64)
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

typedef void (*Function)(void);

typedef struct {
#if defined(_WIN32)
    HMODULE library;
#else
    void *library;
#endif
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
    GET(instantiate, "fmi2Instantiate") GET(free_instance, "fmi2FreeInstance") GET(setup, "fmi2SetupExperiment")
    GET(enter_init, "fmi2EnterInitializationMode") GET(exit_init, "fmi2ExitInitializationMode")
    GET(terminate, "fmi2Terminate") GET(get_real, "fmi2GetReal") GET(set_real, "fmi2SetReal")
    GET(get_integer, "fmi2GetInteger") GET(set_integer, "fmi2SetInteger") GET(do_step, "fmi2DoStep")
#undef GET
    return 1;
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
        fmi2Status status_ = (call);                                                                       \
        if (status_ > (worst)) {                                                                           \
            fprintf(stderr, "%s:%d: %s returned %d\n", __FILE__, __LINE__, #call, (int)status_);         \
            return 1;                                                                                      \
        }                                                                                                  \
    } while (0)
#define CHECK(call) CHECK_AT_MOST(fmi2OK, call)

/* "a,b,c" -> n value references; 0 if the list does not have exactly n */
static int parse_refs(const char *text, fmi2ValueReference *refs, int n) {
    int count = 0;
    const char *p = text;
    char *end;
    while (*p && count < n) {
        refs[count++] = (fmi2ValueReference)strtoul(p, &end, 10);
        if (end == p || (*end != ',' && *end != '\0')) return 0;
        p = *end == ',' ? end + 1 : end;
    }
    return count == n && *p == '\0';
}

int main(int argc, char **argv) {
    static const fmi2CallbackFunctions callbacks = {log_message, calloc, free, NULL, NULL};
    Fmu plant, controller;
    fmi2ValueReference plant_vr[6], controller_vr[9];
    double x[4], command[3], t_end, dt;
    fmi2Integer counters[2] = {0, 0};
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
    /* neither FMU has resources; the location is passed as an importer would */
    plant.c = plant.instantiate("plant", fmi2CoSimulation, argv[2], "file:///resources", &callbacks, fmi2False,
                                fmi2False);
    controller.c = controller.instantiate("controller", fmi2CoSimulation, argv[4], "file:///resources", &callbacks,
                                          fmi2False, fmi2False);
    if (plant.c == NULL || controller.c == NULL) {
        fprintf(stderr, "fmi2Instantiate failed\n");
        return 1;
    }
    CHECK(controller.setup(controller.c, fmi2False, 0.0, 0.0, fmi2True, t_end));
    CHECK(controller.enter_init(controller.c));
    CHECK(plant.setup(plant.c, fmi2False, 0.0, 0.0, fmi2True, t_end));
    CHECK(plant.enter_init(plant.c));
    for (i = 10; i < argc; i++) {
        unsigned long vr;
        double value;
        char kind;
        if (sscanf(argv[i], "%c:%lu=%lf", &kind, &vr, &value) != 3 || (kind != 'r' && kind != 'i')) {
            fprintf(stderr, "bad parameter argument %s\n", argv[i]);
            return 2;
        }
        fmi2ValueReference ref = (fmi2ValueReference)vr;
        if (kind == 'r') {
            CHECK(controller.set_real(controller.c, &ref, 1, &value));
        } else {
            fmi2Integer integer = (fmi2Integer)value;
            CHECK(controller.set_integer(controller.c, &ref, 1, &integer));
        }
    }
    /* the plant's start state to the controller, the controller's s_h (valid in Initialization Mode) back */
    CHECK(plant.get_real(plant.c, plant_vr, 4, x));
    CHECK(controller.set_real(controller.c, controller_vr, 4, x));
    CHECK(controller.get_real(controller.c, controller_vr + 4, 2, command));
    CHECK(plant.set_real(plant.c, plant_vr + 4, 2, command));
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
        CHECK(plant.get_real(plant.c, plant_vr, 4, x));
        CHECK(controller.set_real(controller.c, controller_vr, 4, x));
        CHECK_AT_MOST(fmi2Warning, controller.do_step(controller.c, t, dt, fmi2True));
        CHECK(controller.get_real(controller.c, controller_vr + 4, 3, command));
        CHECK(controller.get_integer(controller.c, controller_vr + 7, 2, counters));
        CHECK(plant.set_real(plant.c, plant_vr + 4, 2, command));
        CHECK(plant.do_step(plant.c, t, dt, fmi2True));
        fprintf(csv, "%.17g,%.17g,%.17g,%.17g,%.17g,%.17g,%.17g,%.17g,%d,%d\n", t, x[0], x[1], x[2], x[3],
                command[0], command[1], command[2], (int)counters[0], (int)counters[1]);
    }
    fclose(csv);
    CHECK(plant.get_real(plant.c, plant_vr, 4, x));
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
