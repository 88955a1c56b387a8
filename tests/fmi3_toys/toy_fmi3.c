/* FMI 3.0 editions of the harness tests' toy FMUs (tests/test_harness_support.py):
 * TOY_PLANT: the pendulum-like plant (Co-Simulation with the Python toy's RK4
 * substeps, and Model Exchange); TOY_CONTROLLER: the fixed-gain PD controller
 * (Co-Simulation).  Same variables, laws and arithmetic as the pythonfmu FMI 2.0
 * toys, so a loop with any mix of editions gives the same numbers.
 * toy_vrs.h (written by the test support from its variable table) defines
 * VR_<name>, N_VR and the start values START_VALUES.  A test fixture, not a
 * project FMU: the call sequence is checked only as far as the tests need. */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "toy_vrs.h"

typedef enum { INSTANTIATED, INITIALIZATION, STEP, EVENT, CONTINUOUS, TERMINATED } State;

typedef struct {
    State state;
    int co_simulation;
    fmi3InstanceEnvironment env;
    fmi3LogMessageCallback log;
    double time;
    double v[N_VR];          /* Float64 variables by value reference */
    int fallbacks;           /* the controller's Int32 output (always 0: one law) */
} Toy;

static void logf3(Toy *toy, fmi3Status status, const char *fmt, const char *detail, double value) {
    char text[256];
    if (toy->log == NULL) return;
    snprintf(text, sizeof text, fmt, detail, value);
    toy->log(toy->env, status, status == fmi3OK ? "logEvents" : "logStatusError", text);
}

static int known_float(fmi3ValueReference vr) { return vr > 0 && vr < N_VR && vr != VR_fallbacks; }

#ifdef TOY_PLANT
static void rhs(const Toy *toy, const double x[4], double dx[4]) {
    double u = toy->v[VR_u];
    dx[0] = x[2];
    dx[1] = x[3];
    dx[2] = toy->v[VR_g] / toy->v[VR_length] * sin(x[0]) - toy->v[VR_coupling] * cos(x[0]) * u;
    dx[3] = u;
}
static const fmi3ValueReference STATES[4] = {VR_theta, VR_psi0, VR_dtheta, VR_dpsi0};
static void update_reference(Toy *toy) { toy->v[VR_psi0_ref] = 2.0 * (toy->v[VR_s_h] - 0.35); }
#else
static double schedule(const Toy *toy, double t) {
    double frac = t / toy->v[VR_t_ramp];
    frac = frac < 0.0 ? 0.0 : frac > 1.0 ? 1.0 : frac;
    return toy->v[VR_s_h_start] + frac * (toy->v[VR_s_h_end] - toy->v[VR_s_h_start]);
}
static double law(const Toy *toy) {
    const double *v = toy->v;
    return -(v[VR_k_theta] * v[VR_theta] + v[VR_k_dtheta] * v[VR_dtheta]
             + v[VR_k_psi0] * (v[VR_psi0] - v[VR_psi0_ref]) + v[VR_k_dpsi0] * v[VR_dpsi0]);
}
#endif

static Toy *instantiate(fmi3String token, int co_simulation, fmi3InstanceEnvironment env,
                        fmi3LogMessageCallback log) {
    static const double start[N_VR] = START_VALUES;
    Toy *toy;
    if (token == NULL || strcmp(token, INSTANTIATION_TOKEN) != 0) {
        if (log) log(env, fmi3Error, "logStatusError", "wrong instantiation token");
        return NULL;
    }
    toy = calloc(1, sizeof *toy);
    if (toy == NULL) return NULL;
    toy->co_simulation = co_simulation;
    toy->env = env;
    toy->log = log;
    memcpy(toy->v, start, sizeof start);
    return toy;
}

const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    (void)instance; (void)loggingOn; (void)nCategories; (void)categories;
    return fmi3OK;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    (void)instanceName; (void)resourcePath; (void)visible; (void)loggingOn; (void)eventModeUsed;
    (void)earlyReturnAllowed; (void)requiredIntermediateVariables; (void)nRequiredIntermediateVariables;
    (void)intermediateUpdate;
    return instantiate(instantiationToken, 1, instanceEnvironment, logMessage);
}

#ifdef TOY_PLANT
fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    (void)instanceName; (void)resourcePath; (void)visible; (void)loggingOn;
    return instantiate(instantiationToken, 0, instanceEnvironment, logMessage);
}
#endif

void fmi3FreeInstance(fmi3Instance instance) { free(instance); }

fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    Toy *toy = instance;
    (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
    if (toy->state != INSTANTIATED) return fmi3Error;
    toy->time = startTime;
    toy->state = INITIALIZATION;
    return fmi3OK;
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    Toy *toy = instance;
    if (toy->state != INITIALIZATION) return fmi3Error;
#ifdef TOY_PLANT
    update_reference(toy);
#else
    toy->v[VR_s_h] = schedule(toy, 0.0);
    toy->v[VR_u] = law(toy);
#endif
    toy->state = toy->co_simulation ? STEP : EVENT;
    return fmi3OK;
}

fmi3Status fmi3Terminate(fmi3Instance instance) { ((Toy *)instance)->state = TERMINATED; return fmi3OK; }

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, fmi3Float64 values[],
                          size_t nValues) {
    Toy *toy = instance;
    if (nvr != nValues) return fmi3Error;
    for (size_t i = 0; i < nvr; i++) {
        if (!known_float(vr[i])) {
            logf3(toy, fmi3Error, "fmi3GetFloat64: unknown value reference%s %g", "", (double)vr[i]);
            return fmi3Error;
        }
#ifndef TOY_PLANT
        /* in Initialization Mode the outputs follow from what is set so far (masters read them there) */
        if (toy->state == INITIALIZATION && vr[i] == VR_u) { values[i] = law(toy); continue; }
        if (toy->state == INITIALIZATION && vr[i] == VR_s_h) { values[i] = schedule(toy, 0.0); continue; }
#else
        if (!toy->co_simulation && vr[i] == VR_psi0_ref && toy->state != INITIALIZATION) update_reference(toy);
#endif
        values[i] = toy->v[vr[i]];
    }
    return fmi3OK;
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr,
                          const fmi3Float64 values[], size_t nValues) {
    Toy *toy = instance;
    if (nvr != nValues) return fmi3Error;
    for (size_t i = 0; i < nvr; i++) {
        if (!known_float(vr[i])) {
            logf3(toy, fmi3Error, "fmi3SetFloat64: unknown value reference%s %g", "", (double)vr[i]);
            return fmi3Error;
        }
        if (!isfinite(values[i])) {
            logf3(toy, fmi3Error, "%s = %g is not finite", VARIABLE_NAMES[vr[i]], values[i]);
            return fmi3Error;
        }
        toy->v[vr[i]] = values[i];
    }
    return fmi3OK;
}

fmi3Status fmi3GetInt32(fmi3Instance instance, const fmi3ValueReference vr[], size_t nvr, fmi3Int32 values[],
                        size_t nValues) {
    Toy *toy = instance;
    if (nvr != nValues) return fmi3Error;
    for (size_t i = 0; i < nvr; i++) {
        if (vr[i] != VR_fallbacks) {
            logf3(toy, fmi3Error, "fmi3GetInt32: value reference%s %g is not an Int32", "", (double)vr[i]);
            return fmi3Error;
        }
        values[i] = toy->fallbacks;
    }
    return fmi3OK;
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint,
                      fmi3Float64 communicationStepSize, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                      fmi3Boolean *eventHandlingNeeded, fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn,
                      fmi3Float64 *lastSuccessfulTime) {
    Toy *toy = instance;
    (void)noSetFMUStatePriorToCurrentPoint;
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = toy->time;
    if (toy->state != STEP || !(communicationStepSize > 0.0)) {
        logf3(toy, fmi3Error, "fmi3DoStep%s: not in Step Mode, or h = %g <= 0", "", communicationStepSize);
        return fmi3Error;
    }
#ifdef TOY_PLANT
    {
        int n = (int)ceil(communicationStepSize / toy->v[VR_max_step] - 1e-9);
        double h, x[4], k1[4], k2[4], k3[4], k4[4], y[4];
        if (n < 1) n = 1;
        h = communicationStepSize / n;
        for (int j = 0; j < 4; j++) x[j] = toy->v[STATES[j]];
        for (int s = 0; s < n; s++) {
            rhs(toy, x, k1);
            for (int j = 0; j < 4; j++) y[j] = x[j] + 0.5 * h * k1[j];
            rhs(toy, y, k2);
            for (int j = 0; j < 4; j++) y[j] = x[j] + 0.5 * h * k2[j];
            rhs(toy, y, k3);
            for (int j = 0; j < 4; j++) y[j] = x[j] + h * k3[j];
            rhs(toy, y, k4);
            for (int j = 0; j < 4; j++) x[j] = x[j] + h / 6.0 * (k1[j] + 2 * k2[j] + 2 * k3[j] + k4[j]);
        }
        for (int j = 0; j < 4; j++) toy->v[STATES[j]] = x[j];
        update_reference(toy);
    }
#else
    toy->v[VR_s_h] = schedule(toy, currentCommunicationPoint);
    toy->v[VR_u] = law(toy);
#endif
    toy->time = currentCommunicationPoint + communicationStepSize;
    *lastSuccessfulTime = toy->time;
    return fmi3OK;
}

#ifdef TOY_PLANT
fmi3Status fmi3EnterEventMode(fmi3Instance instance) { ((Toy *)instance)->state = EVENT; return fmi3OK; }

fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation,
                                    fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged, fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    (void)instance;
    *discreteStatesNeedUpdate = *terminateSimulation = *nominalsOfContinuousStatesChanged = fmi3False;
    *valuesOfContinuousStatesChanged = *nextEventTimeDefined = fmi3False;
    *nextEventTime = 0.0;
    return fmi3OK;
}

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    Toy *toy = instance;
    if (toy->state != EVENT) return fmi3Error;
    toy->state = CONTINUOUS;
    return fmi3OK;
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    (void)instance; (void)noSetFMUStatePriorToCurrentPoint;
    *enterEventMode = *terminateSimulation = fmi3False;
    return fmi3OK;
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) { ((Toy *)instance)->time = time; return fmi3OK; }

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 x[], size_t n) {
    Toy *toy = instance;
    if (n != 4) return fmi3Error;
    for (int j = 0; j < 4; j++) toy->v[STATES[j]] = x[j];
    return fmi3OK;
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 x[], size_t n) {
    Toy *toy = instance;
    if (n != 4) return fmi3Error;
    for (int j = 0; j < 4; j++) x[j] = toy->v[STATES[j]];
    return fmi3OK;
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 dx[], size_t n) {
    Toy *toy = instance;
    double x[4];
    if (n != 4) return fmi3Error;
    for (int j = 0; j < 4; j++) x[j] = toy->v[STATES[j]];
    rhs(toy, x, dx);
    return fmi3OK;
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[], size_t n) {
    (void)instance;
    for (size_t j = 0; j < n; j++) nominals[j] = 1.0;
    return fmi3OK;
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 z[], size_t n) {
    (void)instance; (void)z;
    return n == 0 ? fmi3OK : fmi3Error;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *n) { (void)instance; *n = 4; return fmi3OK; }

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *n) { (void)instance; *n = 0; return fmi3OK; }
#endif
