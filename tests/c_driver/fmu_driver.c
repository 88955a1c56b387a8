/*
 * C test driver for the project's native FMUs: loads an FMU's shared library
 * with dlopen and uses it only through the FMI 2.0 API, as a non-Python
 * importer would. Meant to run under valgrind memcheck or AddressSanitizer.
 * Compiled against the FMU's generated model_config.h, it runs the checks of
 * that model:
 *  - SnakePassiveJoint (SNAKE_N_STATES defined): Model Exchange (own
 *    fixed-step RK4 over fmi2GetDerivatives) and Co-Simulation (fmi2DoStep) on
 *    the same held inputs, compared; FMU state, serialisation, directional
 *    derivatives, reset, rejected calls;
 *  - RollingControllerNative (RCFMU_FIRST_ROBOT_PARAMETER defined): a
 *    measurement sequence through fmi2DoStep, FMU state, serialisation, reset,
 *    Integer access, a discarded NaN sample, rejected calls and interfaces.
 *
 * Build (the FMU's sources/ provide the headers and value references):
 *   gcc -I <fmu>/sources fmu_driver.c -o fmu_driver -ldl -lm
 * Run:
 *   fmu_driver <fmu>/binaries/linux64/<modelIdentifier>.so
 * Exit status 0 iff every check passed.
 */
#include <dlfcn.h>
#include <math.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include "model_config.h"

typedef struct {
    void *library;
    fmi2InstantiateTYPE *instantiate;
    fmi2FreeInstanceTYPE *free_instance;
    fmi2SetupExperimentTYPE *setup_experiment;
    fmi2EnterInitializationModeTYPE *enter_initialization_mode;
    fmi2ExitInitializationModeTYPE *exit_initialization_mode;
    fmi2TerminateTYPE *terminate;
    fmi2ResetTYPE *reset;
    fmi2GetRealTYPE *get_real;
    fmi2SetRealTYPE *set_real;
    fmi2GetIntegerTYPE *get_integer;
    fmi2SetIntegerTYPE *set_integer;
    fmi2GetFMUstateTYPE *get_fmu_state;
    fmi2SetFMUstateTYPE *set_fmu_state;
    fmi2FreeFMUstateTYPE *free_fmu_state;
    fmi2SerializedFMUstateSizeTYPE *serialized_size;
    fmi2SerializeFMUstateTYPE *serialize;
    fmi2DeSerializeFMUstateTYPE *deserialize;
    fmi2GetDirectionalDerivativeTYPE *directional_derivative;
    fmi2EnterEventModeTYPE *enter_event_mode;
    fmi2NewDiscreteStatesTYPE *new_discrete_states;
    fmi2EnterContinuousTimeModeTYPE *enter_continuous_time_mode;
    fmi2SetTimeTYPE *set_time;
    fmi2SetContinuousStatesTYPE *set_continuous_states;
    fmi2GetDerivativesTYPE *get_derivatives;
    fmi2GetContinuousStatesTYPE *get_continuous_states;
    fmi2DoStepTYPE *do_step;
} Api;

static int failures = 0;
static int checks = 0;
static int logged_errors = 0; /* driver-side counter, not part of the FMU */

#define CHECK(condition, ...)                                                   \
    do {                                                                        \
        checks++;                                                               \
        if (!(condition)) {                                                     \
            failures++;                                                         \
            fprintf(stderr, "FAILED %s:%d: ", __FILE__, __LINE__);              \
            fprintf(stderr, __VA_ARGS__);                                       \
            fputc('\n', stderr);                                                \
        }                                                                       \
    } while (0)

/* fmi2Error returned and at least one message logged */
#define EXPECT_REJECTED(call, what)                                             \
    do {                                                                        \
        const int errors_before = logged_errors;                                \
        const fmi2Status status = (call);                                       \
        CHECK(status == fmi2Error && logged_errors > errors_before,             \
              "%s: status %d, %d messages", what, (int)status,                  \
              logged_errors - errors_before);                                   \
    } while (0)

static void logger(fmi2ComponentEnvironment env, fmi2String name, fmi2Status status, fmi2String category,
                   fmi2String message, ...) {
    va_list args;
    (void)env;
    if (status >= fmi2Error) logged_errors++;
    if (getenv("FMU_DRIVER_VERBOSE") == NULL) return;
    fprintf(stderr, "[%s %s %d] ", name, category, (int)status);
    va_start(args, message);
    vfprintf(stderr, message, args);
    va_end(args);
    fputc('\n', stderr);
}

static const fmi2CallbackFunctions CALLBACKS = {logger, calloc, free, NULL, NULL};

static void *symbol(void *library, const char *name) {
    void *address = dlsym(library, name);
    if (address == NULL) {
        fprintf(stderr, "missing symbol %s\n", name);
        exit(2);
    }
    return address;
}

static Api load(const char *path) {
    Api api;
    api.library = dlopen(path, RTLD_NOW | RTLD_LOCAL);
    if (api.library == NULL) {
        fprintf(stderr, "dlopen %s: %s\n", path, dlerror());
        exit(2);
    }
#define LOAD(field, name) *(void **)(&api.field) = symbol(api.library, name)
    LOAD(instantiate, "fmi2Instantiate");
    LOAD(free_instance, "fmi2FreeInstance");
    LOAD(setup_experiment, "fmi2SetupExperiment");
    LOAD(enter_initialization_mode, "fmi2EnterInitializationMode");
    LOAD(exit_initialization_mode, "fmi2ExitInitializationMode");
    LOAD(terminate, "fmi2Terminate");
    LOAD(reset, "fmi2Reset");
    LOAD(get_real, "fmi2GetReal");
    LOAD(set_real, "fmi2SetReal");
    LOAD(get_integer, "fmi2GetInteger");
    LOAD(set_integer, "fmi2SetInteger");
    LOAD(get_fmu_state, "fmi2GetFMUstate");
    LOAD(set_fmu_state, "fmi2SetFMUstate");
    LOAD(free_fmu_state, "fmi2FreeFMUstate");
    LOAD(serialized_size, "fmi2SerializedFMUstateSize");
    LOAD(serialize, "fmi2SerializeFMUstate");
    LOAD(deserialize, "fmi2DeSerializeFMUstate");
    LOAD(directional_derivative, "fmi2GetDirectionalDerivative");
    LOAD(enter_event_mode, "fmi2EnterEventMode");
    LOAD(new_discrete_states, "fmi2NewDiscreteStates");
    LOAD(enter_continuous_time_mode, "fmi2EnterContinuousTimeMode");
    LOAD(set_time, "fmi2SetTime");
    LOAD(set_continuous_states, "fmi2SetContinuousStates");
    LOAD(get_derivatives, "fmi2GetDerivatives");
    LOAD(get_continuous_states, "fmi2GetContinuousStates");
    LOAD(do_step, "fmi2DoStep");
#undef LOAD
    return api;
}

#ifdef SNAKE_N_STATES
/* ===========================================================================
 * the plant, SnakePassiveJoint
 * ======================================================================== */

/* Held inputs of communication interval i (of N over [0, T]). */
#define T_END 2.0
#define N_INTERVALS 200
#define H (T_END / N_INTERVALS)
#define RK4_STEP 1e-3

static double s_h_of_interval(int i) {
    const double lo = 0.35, hi = 0.84; /* inside [k*l0, 2*pi*r_c] for the defaults */
    return lo + (hi - lo) * (i + 0.5) / N_INTERVALS;
}

static double u_of_interval(int i) { return 0.5 * sin(0.05 * i); }

static void set_inputs(const Api *api, fmi2Component c, int i) {
    const fmi2ValueReference vr[2] = {VR_U, VR_S_H};
    const double value[2] = {u_of_interval(i), s_h_of_interval(i)};
    CHECK(api->set_real(c, vr, 2, value) == fmi2OK, "set inputs of interval %d", i);
}

static fmi2Component instantiate_initialized(const Api *api, fmi2Type type, const char *name) {
    fmi2Component c = api->instantiate(name, type, MODEL_GUID, "file:///tmp", &CALLBACKS, fmi2False, fmi2False);
    CHECK(c != NULL, "instantiate %s", name);
    if (c == NULL) exit(1);
    CHECK(api->setup_experiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) == fmi2OK, "setup");
    CHECK(api->enter_initialization_mode(c) == fmi2OK, "enter init");
    set_inputs(api, c, 0);
    CHECK(api->exit_initialization_mode(c) == fmi2OK, "exit init");
    return c;
}

/* Model Exchange with the driver's own RK4 (same steps as the FMU's CS). */
static void run_model_exchange(const Api *api, double final_state[SNAKE_N_STATES]) {
    fmi2Component c = instantiate_initialized(api, fmi2ModelExchange, "me");
    fmi2EventInfo info;
    double x[SNAKE_N_STATES], x0[SNAKE_N_STATES], k[SNAKE_N_STATES], sum[SNAKE_N_STATES];
    const int substeps = (int)ceil(H / RK4_STEP - 1e-9);
    const double dt = H / substeps;
    CHECK(api->new_discrete_states(c, &info) == fmi2OK && !info.newDiscreteStatesNeeded, "new discrete states");
    CHECK(api->enter_continuous_time_mode(c) == fmi2OK, "enter continuous time mode");
    CHECK(api->get_continuous_states(c, x, SNAKE_N_STATES) == fmi2OK, "get states");
    for (int i = 0; i < N_INTERVALS; i++) {
        set_inputs(api, c, i);
        for (int s = 0; s < substeps; s++) {
            const double t = i * H + s * dt;
            static const double weight[4] = {1, 2, 2, 1}, next[3] = {0.5, 0.5, 1.0};
            memcpy(x0, x, sizeof x);
            for (int stage = 0; stage < 4; stage++) {
                api->set_time(c, t + (stage == 0 ? 0.0 : next[stage - 1] * dt));
                api->set_continuous_states(c, x, SNAKE_N_STATES);
                CHECK(api->get_derivatives(c, k, SNAKE_N_STATES) == fmi2OK, "derivatives");
                for (int j = 0; j < SNAKE_N_STATES; j++) {
                    sum[j] = (stage == 0 ? 0.0 : sum[j]) + weight[stage] * k[j];
                    x[j] = stage < 3 ? x0[j] + next[stage] * dt * k[j] : x0[j] + dt / 6.0 * sum[j];
                }
            }
        }
    }
    api->set_continuous_states(c, x, SNAKE_N_STATES);
    memcpy(final_state, x, sizeof x);
    {
        const fmi2ValueReference outputs[2] = {VR_FIRST_OUTPUT, VR_FIRST_OUTPUT + 1};
        double y[2];
        CHECK(api->get_real(c, outputs, 2, y) == fmi2OK && isfinite(y[0]) && isfinite(y[1]), "ME outputs");
    }
    CHECK(api->terminate(c) == fmi2OK, "ME terminate");
    api->free_instance(c);
}

static void read_states(const Api *api, fmi2Component c, double x[SNAKE_N_STATES]) {
    const fmi2ValueReference vr[SNAKE_N_STATES] = {VR_FIRST_STATE, VR_FIRST_STATE + 1, VR_FIRST_STATE + 2,
                                                   VR_FIRST_STATE + 3};
    CHECK(api->get_real(c, vr, SNAKE_N_STATES, x) == fmi2OK, "read states");
}

static void co_simulate(const Api *api, fmi2Component c, int first, int last) {
    for (int i = first; i < last; i++) {
        set_inputs(api, c, i);
        CHECK(api->do_step(c, i * H, H, fmi2True) == fmi2OK, "do step %d", i);
    }
}

static void run_co_simulation(const Api *api, const double me_state[SNAKE_N_STATES]) {
    fmi2Component c = instantiate_initialized(api, fmi2CoSimulation, "cs");
    double x[SNAKE_N_STATES], x_again[SNAKE_N_STATES];
    fmi2FMUstate saved = NULL, restored = NULL;
    size_t size = 0;
    fmi2Byte *bytes;

    co_simulate(api, c, 0, N_INTERVALS / 2);
    CHECK(api->get_fmu_state(c, &saved) == fmi2OK && saved != NULL, "get FMU state");
    co_simulate(api, c, N_INTERVALS / 2, N_INTERVALS);
    read_states(api, c, x);
    for (int j = 0; j < SNAKE_N_STATES; j++)
        CHECK(fabs(x[j] - me_state[j]) < 1e-9, "CS state %d = %.17g, ME %.17g", j, x[j], me_state[j]);

    /* restore and repeat: identical */
    CHECK(api->set_fmu_state(c, saved) == fmi2OK, "set FMU state");
    co_simulate(api, c, N_INTERVALS / 2, N_INTERVALS);
    read_states(api, c, x_again);
    CHECK(memcmp(x, x_again, sizeof x) == 0, "FMU state round trip not identical");

    /* serialise, deserialise, restore and repeat: identical */
    CHECK(api->serialized_size(c, saved, &size) == fmi2OK && size > 0, "serialized size");
    bytes = malloc(size);
    CHECK(api->serialize(c, saved, bytes, size) == fmi2OK, "serialize");
    CHECK(api->deserialize(c, bytes, size, &restored) == fmi2OK && restored != NULL, "deserialize");
    CHECK(api->deserialize(c, bytes, size - 1, &restored) == fmi2Error, "truncated bytes rejected");
    CHECK(api->set_fmu_state(c, restored) == fmi2OK, "set deserialized state");
    co_simulate(api, c, N_INTERVALS / 2, N_INTERVALS);
    read_states(api, c, x_again);
    CHECK(memcmp(x, x_again, sizeof x) == 0, "serialisation round trip not identical");
    free(bytes);
    CHECK(api->free_fmu_state(c, &saved) == fmi2OK && saved == NULL, "free state");
    CHECK(api->free_fmu_state(c, &restored) == fmi2OK, "free restored state");

    /* directional derivative d der(dtheta) / d u equals the model's b(x) */
    {
        const fmi2ValueReference unknown[1] = {VR_FIRST_DERIVATIVE + 2}, known[1] = {VR_U};
        const double seed[1] = {1.0};
        double d = NAN, der_before[1], der_after[1];
        const fmi2ValueReference u_vr[1] = {VR_U};
        double u_value[1];
        CHECK(api->directional_derivative(c, unknown, 1, known, 1, seed, &d) == fmi2OK && isfinite(d),
              "directional derivative");
        /* der(dtheta) is affine in u: a finite difference is exact up to rounding */
        api->get_real(c, unknown, 1, der_before);
        api->get_real(c, u_vr, 1, u_value);
        u_value[0] += 1.0;
        api->set_real(c, u_vr, 1, u_value);
        api->get_real(c, unknown, 1, der_after);
        CHECK(fabs((der_after[0] - der_before[0]) - d) < 1e-9 * fmax(1.0, fabs(d)), "d/du = %g vs %g", d,
              der_after[0] - der_before[0]);
    }

    /* rejected calls leave the instance usable */
    {
        const fmi2ValueReference unknown_vr[1] = {9999}, s_h_vr[1] = {VR_S_H};
        const double nan_value[1] = {NAN}, far_value[1] = {5.0};
        double value[1];
        EXPECT_REJECTED(api->get_real(c, unknown_vr, 1, value), "unknown value reference");
        EXPECT_REJECTED(api->set_real(c, s_h_vr, 1, nan_value), "NaN input");
        EXPECT_REJECTED(api->set_real(c, s_h_vr, 1, far_value), "s_h out of range");
        EXPECT_REJECTED(api->do_step(c, T_END, 0.0, fmi2True), "zero step");
        EXPECT_REJECTED(api->do_step(c, T_END, -H, fmi2True), "negative step");
        EXPECT_REJECTED(api->do_step(c, T_END + 1.0, H, fmi2True), "step not at current time");
        EXPECT_REJECTED(api->enter_initialization_mode(c), "out of order call");
        CHECK(api->do_step(c, T_END, H, fmi2True) == fmi2OK, "still usable after rejected calls");
    }

    /* reset and run again from the start: the same first half */
    CHECK(api->reset(c) == fmi2OK, "reset");
    CHECK(api->setup_experiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) == fmi2OK, "setup after reset");
    CHECK(api->enter_initialization_mode(c) == fmi2OK, "init after reset");
    set_inputs(api, c, 0);
    CHECK(api->exit_initialization_mode(c) == fmi2OK, "exit init after reset");
    co_simulate(api, c, 0, N_INTERVALS);
    read_states(api, c, x_again);
    CHECK(memcmp(x, x_again, sizeof x) == 0, "run after reset differs");
    CHECK(api->terminate(c) == fmi2OK, "CS terminate");
    api->free_instance(c);
}

/* invalid robot: error at fmi2ExitInitializationMode, usable again after reset */
static void run_invalid_parameters(const Api *api) {
    fmi2Component c = api->instantiate("bad", fmi2CoSimulation, MODEL_GUID, "", &CALLBACKS, fmi2False, fmi2False);
    const fmi2ValueReference l0[1] = {VR_FIRST_PARAMETER + 3}; /* PARAMETERS order: l0 is fourth */
    const double negative[1] = {-0.07};
    CHECK(c != NULL, "instantiate");
    if (c == NULL) return;
    CHECK(api->enter_initialization_mode(c) == fmi2OK, "enter init");
    CHECK(api->set_real(c, l0, 1, negative) == fmi2OK, "set l0 (checked later)");
    EXPECT_REJECTED(api->exit_initialization_mode(c), "invalid robot detected");
    EXPECT_REJECTED(api->do_step(c, 0.0, H, fmi2True), "error state: no stepping");
    CHECK(api->reset(c) == fmi2OK, "reset from error");
    CHECK(api->enter_initialization_mode(c) == fmi2OK && api->exit_initialization_mode(c) == fmi2OK,
          "defaults valid after reset");
    CHECK(api->do_step(c, 0.0, H, fmi2True) == fmi2OK, "step after reset");
    api->free_instance(c);
    CHECK(api->instantiate("wrong guid", fmi2CoSimulation, "{not-the-guid}", "", &CALLBACKS, fmi2False,
                           fmi2False) == NULL,
          "wrong GUID refused");
}

static void run_model(const Api *api) {
    double me_state[SNAKE_N_STATES];
    (void)SNAKE_CONSTRAINT_MESSAGES;
    run_model_exchange(api, me_state);
    run_co_simulation(api, me_state);
    run_invalid_parameters(api);
    printf("fmu_driver: final ME state theta = %.12g psi0 = %.12g\n", me_state[0], me_state[1]);
}
#endif /* SNAKE_N_STATES */

#ifdef RCFMU_FIRST_ROBOT_PARAMETER
/* ===========================================================================
 * the controller, RollingControllerNative (Co-Simulation only)
 * ======================================================================== */
#define C_STEPS 100 /* steps of C_H; a short schedule (C_T_END) keeps the Riccati sweep small */
#define C_T_END 0.5
#define C_H 1e-3

static void measurement(int i, double x[4]) {
    const double t = i * C_H;
    x[0] = 0.02 * sin(3.0 * t);
    x[1] = 0.1 * t;
    x[2] = 0.06 * cos(3.0 * t);
    x[3] = 0.1;
}

static fmi2Component controller_initialized(const Api *api, const char *name) {
    fmi2Component c = api->instantiate(name, fmi2CoSimulation, MODEL_GUID, "", &CALLBACKS, fmi2False, fmi2False);
    const fmi2ValueReference vr[3] = {VR_U, VR_S_H, VR_PSI0_REF}, t_end[1] = {VR_T_END};
    const double t_end_value[1] = {C_T_END};
    double outputs[3];
    CHECK(c != NULL, "instantiate %s", name);
    if (c == NULL) exit(1);
    CHECK(api->setup_experiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) == fmi2OK, "setup");
    CHECK(api->enter_initialization_mode(c) == fmi2OK, "enter init");
    CHECK(api->set_real(c, t_end, 1, t_end_value) == fmi2OK, "set t_end");
    /* outputs valid in Initialization Mode */
    CHECK(api->get_real(c, vr, 3, outputs) == fmi2OK && outputs[0] == 0.0 && outputs[1] > 0.0 &&
              isfinite(outputs[2]),
          "outputs in Initialization Mode: u = %g, s_h = %g, psi0_ref = %g", outputs[0], outputs[1], outputs[2]);
    CHECK(api->exit_initialization_mode(c) == fmi2OK, "exit init");
    return c;
}

/* steps first..last-1; u of each into u[] (may be NULL) */
static void control(const Api *api, fmi2Component c, int first, int last, double *u) {
    const fmi2ValueReference inputs[4] = {VR_THETA, VR_PSI0, VR_DTHETA, VR_DPSI0}, u_vr[1] = {VR_U};
    for (int i = first; i < last; i++) {
        double x[4], value[1];
        measurement(i, x);
        CHECK(api->set_real(c, inputs, 4, x) == fmi2OK, "set measurement %d", i);
        CHECK(api->do_step(c, i * C_H, C_H, fmi2True) == fmi2OK, "do step %d", i);
        CHECK(api->get_real(c, u_vr, 1, value) == fmi2OK && isfinite(value[0]), "u at step %d", i);
        if (u != NULL) u[i - first] = value[0];
    }
}

static void run_model(const Api *api) {
    fmi2Component c = controller_initialized(api, "controller");
    double u[C_STEPS / 2], u_again[C_STEPS / 2];
    fmi2FMUstate saved = NULL, restored = NULL;
    size_t size = 0;
    fmi2Byte *bytes;

    control(api, c, 0, C_STEPS / 2, NULL);
    CHECK(api->get_fmu_state(c, &saved) == fmi2OK && saved != NULL, "get FMU state");
    control(api, c, C_STEPS / 2, C_STEPS, u);
    CHECK(api->set_fmu_state(c, saved) == fmi2OK, "set FMU state");
    control(api, c, C_STEPS / 2, C_STEPS, u_again);
    CHECK(memcmp(u, u_again, sizeof u) == 0, "FMU state round trip not identical");

    CHECK(api->serialized_size(c, saved, &size) == fmi2OK && size > 0, "serialized size");
    bytes = malloc(size);
    CHECK(api->serialize(c, saved, bytes, size) == fmi2OK, "serialize");
    CHECK(api->deserialize(c, bytes, size, &restored) == fmi2OK && restored != NULL, "deserialize");
    CHECK(api->deserialize(c, bytes, size - 1, &restored) == fmi2Error, "truncated bytes rejected");
    {   /* into a second instance */
        fmi2Component other = controller_initialized(api, "other");
        fmi2FMUstate in_other = NULL;
        CHECK(api->deserialize(other, bytes, size, &in_other) == fmi2OK, "deserialize in another instance");
        CHECK(api->set_fmu_state(other, in_other) == fmi2OK, "set deserialized state in another instance");
        control(api, other, C_STEPS / 2, C_STEPS, u_again);
        CHECK(memcmp(u, u_again, sizeof u) == 0, "serialisation round trip not identical");
        CHECK(api->free_fmu_state(other, &in_other) == fmi2OK, "free state of the other instance");
        api->free_instance(other);
    }
    free(bytes);
    CHECK(api->free_fmu_state(c, &saved) == fmi2OK && saved == NULL, "free state");
    CHECK(api->free_fmu_state(c, &restored) == fmi2OK, "free restored state");

    {   /* Integer variables, type checks, a discarded NaN sample, rejected calls */
        const fmi2ValueReference fallbacks[1] = {VR_FALLBACKS}, mode[1] = {VR_MODE}, u_vr[1] = {VR_U};
        const fmi2ValueReference theta[1] = {VR_THETA}, unknown_vr[1] = {9999};
        const double nan_value[1] = {NAN}, one[1] = {1.0};
        fmi2Integer count[1] = {-1}, one_int[1] = {1};
        double value[1], held[1];
        CHECK(api->get_integer(c, fallbacks, 1, count) == fmi2OK && count[0] >= 0, "fallbacks = %d", count[0]);
        EXPECT_REJECTED(api->get_real(c, fallbacks, 1, value), "Integer read as Real");
        EXPECT_REJECTED(api->set_integer(c, mode, 1, one_int), "parameter after initialization");
        EXPECT_REJECTED(api->set_real(c, u_vr, 1, one), "set an output");
        EXPECT_REJECTED(api->get_real(c, unknown_vr, 1, value), "unknown value reference");
        EXPECT_REJECTED(api->do_step(c, C_STEPS * C_H, 0.0, fmi2True), "zero step");
        EXPECT_REJECTED(api->do_step(c, C_STEPS * C_H, NAN, fmi2True), "NaN step");
        EXPECT_REJECTED(api->do_step(c, C_STEPS * C_H + 1.0, C_H, fmi2True), "step not at current time");
        EXPECT_REJECTED(api->enter_initialization_mode(c), "out of order call");
        api->get_real(c, u_vr, 1, held);
        CHECK(api->set_real(c, theta, 1, nan_value) == fmi2OK, "NaN measurement stored");
        CHECK(api->do_step(c, C_STEPS * C_H, C_H, fmi2True) == fmi2Discard, "NaN sample discarded");
        CHECK(api->get_real(c, u_vr, 1, value) == fmi2OK && value[0] == held[0], "u held");
        control(api, c, C_STEPS + 1, C_STEPS + 2, NULL); /* recovers */
    }

    /* reset and run again from the start: the same second half */
    CHECK(api->reset(c) == fmi2OK, "reset");
    CHECK(api->setup_experiment(c, fmi2False, 0.0, 0.0, fmi2False, 0.0) == fmi2OK, "setup after reset");
    {
        const fmi2ValueReference t_end[1] = {VR_T_END};
        const double t_end_value[1] = {C_T_END};
        CHECK(api->enter_initialization_mode(c) == fmi2OK && api->set_real(c, t_end, 1, t_end_value) == fmi2OK &&
                  api->exit_initialization_mode(c) == fmi2OK,
              "init after reset");
    }
    control(api, c, 0, C_STEPS / 2, NULL);
    control(api, c, C_STEPS / 2, C_STEPS, u_again);
    CHECK(memcmp(u, u_again, sizeof u) == 0, "run after reset differs");
    CHECK(api->terminate(c) == fmi2OK, "terminate");
    api->free_instance(c);

    {   /* bad parameters and structure, interfaces, GUID */
        const fmi2ValueReference r[1] = {VR_R}, n_horizon[1] = {VR_N_HORIZON};
        const double zero[1] = {0.0};
        const fmi2Integer other_n[1] = {RCFMU_N_HORIZON + 1};
        c = api->instantiate("bad", fmi2CoSimulation, MODEL_GUID, "", &CALLBACKS, fmi2False, fmi2False);
        CHECK(c != NULL, "instantiate");
        if (c == NULL) return;
        CHECK(api->enter_initialization_mode(c) == fmi2OK, "enter init");
        EXPECT_REJECTED(api->set_integer(c, n_horizon, 1, other_n), "n_horizon other than built");
        CHECK(api->set_real(c, r, 1, zero) == fmi2OK, "set r = 0 (checked later)");
        EXPECT_REJECTED(api->exit_initialization_mode(c), "r = 0 detected");
        EXPECT_REJECTED(api->do_step(c, 0.0, C_H, fmi2True), "error state: no stepping");
        CHECK(api->reset(c) == fmi2OK, "reset from error");
        CHECK(api->enter_initialization_mode(c) == fmi2OK && api->exit_initialization_mode(c) == fmi2OK,
              "defaults valid after reset");
        control(api, c, 0, 2, NULL);
        api->free_instance(c);
        CHECK(api->instantiate("me", fmi2ModelExchange, MODEL_GUID, "", &CALLBACKS, fmi2False, fmi2False) == NULL,
              "Model Exchange refused");
        CHECK(api->instantiate("wrong guid", fmi2CoSimulation, "{not-the-guid}", "", &CALLBACKS, fmi2False,
                               fmi2False) == NULL,
              "wrong GUID refused");
    }
    printf("fmu_driver: controller u at t = %g: %.12g\n", (C_STEPS - 1) * C_H, u[C_STEPS / 2 - 1]);
}
#endif /* RCFMU_FIRST_ROBOT_PARAMETER */

int main(int argc, char **argv) {
    Api api;
    if (argc != 2) {
        fprintf(stderr, "usage: %s <path to %s.so>\n", argv[0], MODEL_IDENTIFIER_STRING);
        return 2;
    }
    (void)MODEL_VARIABLES;
    api = load(argv[1]);
    run_model(&api);
    dlclose(api.library);
    printf("fmu_driver %s: %d checks, %d failed\n", MODEL_IDENTIFIER_STRING, checks, failures);
    return failures == 0 ? 0 : 1;
}
