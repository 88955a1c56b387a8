/*
 * A C host (no Python of its own) running the closed loop of
 * SnakePassiveJoint.fmu (Co-Simulation) and RollingController.fmu, as a
 * C/C++ importer does: libpython is loaded into the process first (dlopen
 * RTLD_GLOBAL, the equivalent of LD_PRELOAD), then both FMUs are dlopened.
 *
 *   closed_loop_host LIBPYTHON PLANT_DIR PLANT_GUID CONTROLLER_DIR CONTROLLER_GUID T_END DT
 *
 * (the *_DIR are the unzipped FMUs).  Steps the controller, then the plant
 * with the new command, at every communication point (as the project's
 * harness), prints the final state and exits 0 when every call returned
 * fmi2OK, the state stayed finite and everything was freed.  PYTHONHOME and
 * PYTHONPATH must name an interpreter with numpy, scipy and casadi.
 */
#include <dlfcn.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"

static int errors_logged = 0;

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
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

typedef struct {
    void *library;
    fmi2Component c;
    fmi2InstantiateTYPE *instantiate;
    fmi2FreeInstanceTYPE *free_instance;
    fmi2SetupExperimentTYPE *setup;
    fmi2EnterInitializationModeTYPE *enter_init;
    fmi2ExitInitializationModeTYPE *exit_init;
    fmi2TerminateTYPE *terminate;
    fmi2GetRealTYPE *get_real;
    fmi2SetRealTYPE *set_real;
    fmi2DoStepTYPE *do_step;
} Fmu;

static int load(Fmu *fmu, const char *dir, const char *identifier) {
    char path[4096];
    snprintf(path, sizeof path, "%s/binaries/linux64/%s.so", dir, identifier);
    fmu->library = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (fmu->library == NULL) {
        fprintf(stderr, "cannot load %s: %s\n", path, dlerror());
        return 0;
    }
#define GET(field, name)                                                                                  \
    if ((*(void **)&fmu->field = dlsym(fmu->library, name)) == NULL) {                                    \
        fprintf(stderr, "%s has no %s\n", path, name);                                                    \
        return 0;                                                                                         \
    }
    GET(instantiate, "fmi2Instantiate") GET(free_instance, "fmi2FreeInstance") GET(setup, "fmi2SetupExperiment")
    GET(enter_init, "fmi2EnterInitializationMode") GET(exit_init, "fmi2ExitInitializationMode")
    GET(terminate, "fmi2Terminate") GET(get_real, "fmi2GetReal") GET(set_real, "fmi2SetReal")
    GET(do_step, "fmi2DoStep")
#undef GET
    return 1;
}

#define CHECK(call)                                                                                        \
    do {                                                                                                   \
        fmi2Status status_ = (call);                                                                       \
        if (status_ != fmi2OK) {                                                                           \
            fprintf(stderr, "%s:%d: %s returned %d\n", __FILE__, __LINE__, #call, (int)status_);         \
            return 1;                                                                                      \
        }                                                                                                  \
    } while (0)

int main(int argc, char **argv) {
    static const fmi2CallbackFunctions callbacks = {logger, calloc, free, NULL, NULL};
    char plant_uri[4200], controller_uri[4200];
    Fmu plant, controller;
    /* value references: plant theta..dpsi0 = 0..3, u = 8, s_h = 9; controller theta..dpsi0 = 0..3,
       u = 4, s_h = 5 (checked by the pytest test against the model descriptions) */
    const fmi2ValueReference plant_state[4] = {0, 1, 2, 3}, plant_inputs[2] = {8, 9};
    const fmi2ValueReference controller_inputs[4] = {0, 1, 2, 3}, controller_outputs[2] = {4, 5};
    double x[4], command[2], t_end, dt, t = 0.0;
    long n_steps;
    if (argc != 8) {
        fprintf(stderr, "usage: %s LIBPYTHON PLANT_DIR PLANT_GUID CONTROLLER_DIR CONTROLLER_GUID T_END DT\n", argv[0]);
        return 2;
    }
    if (dlopen(argv[1], RTLD_NOW | RTLD_GLOBAL) == NULL) {
        fprintf(stderr, "cannot load %s: %s\n", argv[1], dlerror());
        return 2;
    }
    t_end = atof(argv[6]);
    dt = atof(argv[7]);
    memset(&plant, 0, sizeof plant);
    memset(&controller, 0, sizeof controller);
    if (!load(&plant, argv[2], "SnakePassiveJoint") || !load(&controller, argv[4], "RollingController")) return 2;
    snprintf(plant_uri, sizeof plant_uri, "file://%s/resources", argv[2]);
    snprintf(controller_uri, sizeof controller_uri, "file://%s/resources", argv[4]);
    plant.c = plant.instantiate("plant", fmi2CoSimulation, argv[3], plant_uri, &callbacks, fmi2False, fmi2False);
    controller.c = controller.instantiate("controller", fmi2CoSimulation, argv[5], controller_uri, &callbacks,
                                          fmi2False, fmi2False);
    if (plant.c == NULL || controller.c == NULL) {
        fprintf(stderr, "fmi2Instantiate failed\n");
        return 1;
    }
    CHECK(controller.setup(controller.c, fmi2False, 0.0, 0.0, fmi2True, t_end));
    CHECK(controller.enter_init(controller.c));
    CHECK(plant.setup(plant.c, fmi2False, 0.0, 0.0, fmi2True, t_end));
    CHECK(plant.enter_init(plant.c));
    /* a perturbed start, the controller's s_h (valid in Initialization Mode) to the plant */
    x[0] = 0.01;
    x[1] = 0.0;
    x[2] = 0.0;
    x[3] = 0.0;
    CHECK(plant.set_real(plant.c, plant_state, 4, x));
    CHECK(controller.set_real(controller.c, controller_inputs, 4, x));
    CHECK(controller.get_real(controller.c, controller_outputs, 2, command));
    CHECK(plant.set_real(plant.c, plant_inputs, 2, command));
    CHECK(controller.exit_init(controller.c));
    CHECK(plant.exit_init(plant.c));
    n_steps = lround(t_end / dt);
    for (long k = 0; k < n_steps; k++) {
        t = k * dt;
        CHECK(plant.get_real(plant.c, plant_state, 4, x));
        CHECK(controller.set_real(controller.c, controller_inputs, 4, x));
        CHECK(controller.do_step(controller.c, t, dt, fmi2True));
        CHECK(controller.get_real(controller.c, controller_outputs, 2, command));
        CHECK(plant.set_real(plant.c, plant_inputs, 2, command));
        CHECK(plant.do_step(plant.c, t, dt, fmi2True));
    }
    CHECK(plant.get_real(plant.c, plant_state, 4, x));
    CHECK(controller.terminate(controller.c));
    CHECK(plant.terminate(plant.c));
    controller.free_instance(controller.c);
    plant.free_instance(plant.c);
    for (int i = 0; i < 4; i++) {
        if (!isfinite(x[i])) {
            fprintf(stderr, "state %d not finite\n", i);
            return 1;
        }
    }
    printf("t=%.6f theta=%.9g psi0=%.9g dtheta=%.9g dpsi0=%.9g u=%.9g s_h=%.9g errors=%d\n", t + dt, x[0], x[1],
           x[2], x[3], command[0], command[1], errors_logged);
    fflush(stdout);
    return errors_logged == 0 ? 0 : 1; /* then the process exits: Python, CasADi and pythonfmu unload here */
}
