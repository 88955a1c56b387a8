/*
 * FMI 3.0 functions of the project's native FMUs, over the same generic
 * instance (fmu_instance.h) and call-sequence core (fmi_core.h: the FMI 3.0
 * MASK_ table) as fmi2Functions.c, for the same model files. Every function
 * of fmi3Functions.h is exported (importers look them all up); what the FMUs
 * do not have (clocks, Scheduled Execution, structural parameters, early
 * return, output derivatives, variables of types other than Float64 and
 * Int32) answers fmi3Error with a logged message.
 *
 * Memory: FMI 3.0 has no allocator callbacks; the instance uses the C
 * library's calloc/free.
 */
#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "fmi3Functions.h"
#include "fmu_instance.h"

/* The entry check of every instance function (see fmi2Functions.c: F is
 * stringified and pasted here, never passed on, so a prefix cannot change it). */
#define ENTRY(name, mask, required_type)                                                         \
    Instance *inst = (Instance *)instance;                                                       \
    if (!fmi_call_allowed(inst ? &inst->core : NULL, name, (required_type), mask)) return fmi3Error
#define BEGIN(F, required_type) ENTRY(#F, MASK_##F, required_type)
#define ME FMI_MODEL_EXCHANGE
#define CS FMI_CO_SIMULATION
#define ANY FMI_ANY_TYPE
#define STATUS(call) ((fmi3Status)(call))
#define REJECT3(...) STATUS(fmi_reject(&inst->core, __VA_ARGS__))

/* ---------------------------------------------------------------------------
 * inquire version, logging
 * ------------------------------------------------------------------------ */
const char *fmi3GetVersion(void) { return fmi3Version; }

fmi3Status fmi3SetDebugLogging(fmi3Instance instance, fmi3Boolean loggingOn, size_t nCategories,
                               const fmi3String categories[]) {
    BEGIN(fmi3SetDebugLogging, ANY);
    return STATUS(fmi_set_debug_logging(&inst->core, "fmi3SetDebugLogging", loggingOn, nCategories, categories));
}

/* ---------------------------------------------------------------------------
 * creation and destruction
 * ------------------------------------------------------------------------ */
fmi3Instance fmi3InstantiateModelExchange(fmi3String instanceName, fmi3String instantiationToken,
                                          fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                          fmi3InstanceEnvironment instanceEnvironment,
                                          fmi3LogMessageCallback logMessage) {
    Instance *inst;
    (void)visible; /* no user interface */
    inst = fmu_instantiate(3, FMI_MODEL_EXCHANGE, "fmi3InstantiateModelExchange", instanceName, instantiationToken,
                           NULL, (FmiLogger3)logMessage, instanceEnvironment, calloc, free, loggingOn);
    fmu_set_resource_location(inst, resourcePath); /* a model may read resources/ (fmu_resource_path) */
    return inst;
}

fmi3Instance fmi3InstantiateCoSimulation(fmi3String instanceName, fmi3String instantiationToken,
                                         fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                         fmi3Boolean eventModeUsed, fmi3Boolean earlyReturnAllowed,
                                         const fmi3ValueReference requiredIntermediateVariables[],
                                         size_t nRequiredIntermediateVariables,
                                         fmi3InstanceEnvironment instanceEnvironment,
                                         fmi3LogMessageCallback logMessage,
                                         fmi3IntermediateUpdateCallback intermediateUpdate) {
    Instance *inst;
    (void)visible;
    (void)requiredIntermediateVariables;
    (void)intermediateUpdate; /* never called: no intermediate update */
    /* eventModeUsed: the FMU has no events (hasEventMode = false), so it never asks for Event Mode;
     * earlyReturnAllowed: it never returns early */
    (void)eventModeUsed;
    (void)earlyReturnAllowed;
    if (nRequiredIntermediateVariables > 0) {
        fmi_log_without_instance(3, NULL, (FmiLogger3)logMessage, instanceEnvironment, instanceName,
                                 "fmi3InstantiateCoSimulation: %zu required intermediate variables, but the FMU "
                                 "provides no intermediate update",
                                 nRequiredIntermediateVariables);
        return NULL;
    }
    inst = fmu_instantiate(3, FMI_CO_SIMULATION, "fmi3InstantiateCoSimulation", instanceName, instantiationToken,
                           NULL, (FmiLogger3)logMessage, instanceEnvironment, calloc, free, loggingOn);
    fmu_set_resource_location(inst, resourcePath); /* a model may read resources/ (fmu_resource_path) */
    return inst;
}

fmi3Instance fmi3InstantiateScheduledExecution(fmi3String instanceName, fmi3String instantiationToken,
                                               fmi3String resourcePath, fmi3Boolean visible, fmi3Boolean loggingOn,
                                               fmi3InstanceEnvironment instanceEnvironment,
                                               fmi3LogMessageCallback logMessage, fmi3ClockUpdateCallback clockUpdate,
                                               fmi3LockPreemptionCallback lockPreemption,
                                               fmi3UnlockPreemptionCallback unlockPreemption) {
    (void)instantiationToken; (void)resourcePath; (void)visible; (void)loggingOn;
    (void)clockUpdate; (void)lockPreemption; (void)unlockPreemption;
    fmi_log_without_instance(3, NULL, (FmiLogger3)logMessage, instanceEnvironment, instanceName,
                             "fmi3InstantiateScheduledExecution: this FMU does not implement Scheduled Execution");
    return NULL;
}

void fmi3FreeInstance(fmi3Instance instance) {
    Instance *inst = (Instance *)instance;
    if (inst == NULL) return;
    (void)fmi_call_allowed(&inst->core, "fmi3FreeInstance", ANY, MASK_fmi3FreeInstance);
    fmu_free_instance(inst);
}

/* ---------------------------------------------------------------------------
 * initialization, termination, reset
 * ------------------------------------------------------------------------ */
fmi3Status fmi3EnterInitializationMode(fmi3Instance instance, fmi3Boolean toleranceDefined, fmi3Float64 tolerance,
                                       fmi3Float64 startTime, fmi3Boolean stopTimeDefined, fmi3Float64 stopTime) {
    const char *function = "fmi3EnterInitializationMode";
    BEGIN(fmi3EnterInitializationMode, ANY);
    /* no internal error control: a defined tolerance is checked, not used */
    if (toleranceDefined && !(isfinite(tolerance) && tolerance > 0.0))
        return REJECT3("%s: tolerance = %g must be > 0", function, tolerance);
    if (fmi_setup_experiment(&inst->core, function, startTime, stopTimeDefined, stopTime) != FMI_OK) return fmi3Error;
    fmu_time_changed(inst);
    return STATUS(fmu_enter_initialization(inst));
}

fmi3Status fmi3ExitInitializationMode(fmi3Instance instance) {
    BEGIN(fmi3ExitInitializationMode, ANY);
    return STATUS(fmu_exit_initialization(inst, "fmi3ExitInitializationMode"));
}

fmi3Status fmi3EnterEventMode(fmi3Instance instance) {
    BEGIN(fmi3EnterEventMode, ANY);
    if (inst->core.type == FMI_CO_SIMULATION)
        return REJECT3("fmi3EnterEventMode: the Co-Simulation interface has no Event Mode (hasEventMode = false)");
    inst->core.state = FMI_EVENT_MODE;
    fmi_log(&inst->core, FMI_OK, LOG_EVENTS, "entered Event Mode at t = %g", inst->core.time);
    return fmi3OK;
}

fmi3Status fmi3Terminate(fmi3Instance instance) {
    BEGIN(fmi3Terminate, ANY);
    return STATUS(fmu_terminate(inst));
}

fmi3Status fmi3Reset(fmi3Instance instance) {
    BEGIN(fmi3Reset, ANY);
    return STATUS(fmu_reset(inst, "fmi3Reset"));
}

/* ---------------------------------------------------------------------------
 * getting and setting variable values: scalars only, so nValues = nValueReferences
 * ------------------------------------------------------------------------ */
#define VALUES_ACCESS(F, mask, call)                                                                            \
    ENTRY(#F, mask, ANY);                                                                                       \
    if (nValues != nValueReferences)                                                                            \
        return REJECT3("%s: nValues = %zu, but the %zu value references name scalars (%zu values)", #F, nValues, \
                       nValueReferences, nValueReferences);                                                     \
    if (nValueReferences == 0) return fmi3OK;                                                                   \
    FMU_REQUIRE_POINTER(#F, valueReferences);                                                                   \
    FMU_REQUIRE_POINTER(#F, values);                                                                            \
    return STATUS(call)

fmi3Status fmi3GetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          fmi3Float64 values[], size_t nValues) {
    VALUES_ACCESS(fmi3GetFloat64, MASK_fmi3GetFloat64,
                  fmu_get_values(inst, "fmi3GetFloat64", valueReferences, nValueReferences, TYPE_REAL, values, NULL));
}

fmi3Status fmi3GetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Int32 values[], size_t nValues) {
    VALUES_ACCESS(fmi3GetInt32, MASK_fmi3GetInt32,
                  fmu_get_values(inst, "fmi3GetInt32", valueReferences, nValueReferences, TYPE_INTEGER, NULL, values));
}

fmi3Status fmi3SetFloat64(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                          const fmi3Float64 values[], size_t nValues) {
    VALUES_ACCESS(fmi3SetFloat64, MASK_fmi3SetFloat64,
                  fmu_set_values(inst, "fmi3SetFloat64", valueReferences, nValueReferences, TYPE_REAL, values, NULL));
}

fmi3Status fmi3SetInt32(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        const fmi3Int32 values[], size_t nValues) {
    VALUES_ACCESS(fmi3SetInt32, MASK_fmi3SetInt32,
                  fmu_set_values(inst, "fmi3SetInt32", valueReferences, nValueReferences, TYPE_INTEGER, NULL, values));
}

/* The models have Float64 and Int32 variables only: any value reference of another type is unknown. */
#define OTHER_TYPE(F, mask)                                                                                     \
    ENTRY(#F, mask, ANY);                                                                                       \
    (void)values;                                                                                               \
    (void)nValues;                                                                                              \
    return STATUS(fmu_no_variables_of_type(inst, #F, valueReferences, nValueReferences))
#define GETTER(F, T)                                                                                            \
    fmi3Status F(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,    \
                 T values[], size_t nValues) {                                                                  \
        OTHER_TYPE(F, MASK_fmi3GetOtherType);                                                                   \
    }
#define SETTER(F, T)                                                                                            \
    fmi3Status F(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,    \
                 const T values[], size_t nValues) {                                                            \
        OTHER_TYPE(F, MASK_fmi3SetOtherType);                                                                   \
    }
GETTER(fmi3GetFloat32, fmi3Float32)
GETTER(fmi3GetInt8, fmi3Int8)
GETTER(fmi3GetUInt8, fmi3UInt8)
GETTER(fmi3GetInt16, fmi3Int16)
GETTER(fmi3GetUInt16, fmi3UInt16)
GETTER(fmi3GetUInt32, fmi3UInt32)
GETTER(fmi3GetInt64, fmi3Int64)
GETTER(fmi3GetUInt64, fmi3UInt64)
GETTER(fmi3GetBoolean, fmi3Boolean)
GETTER(fmi3GetString, fmi3String)
SETTER(fmi3SetFloat32, fmi3Float32)
SETTER(fmi3SetInt8, fmi3Int8)
SETTER(fmi3SetUInt8, fmi3UInt8)
SETTER(fmi3SetInt16, fmi3Int16)
SETTER(fmi3SetUInt16, fmi3UInt16)
SETTER(fmi3SetUInt32, fmi3UInt32)
SETTER(fmi3SetInt64, fmi3Int64)
SETTER(fmi3SetUInt64, fmi3UInt64)
SETTER(fmi3SetBoolean, fmi3Boolean)
SETTER(fmi3SetString, fmi3String)

fmi3Status fmi3GetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         size_t valueSizes[], fmi3Binary values[], size_t nValues) {
    (void)valueSizes;
    OTHER_TYPE(fmi3GetBinary, MASK_fmi3GetOtherType);
}

fmi3Status fmi3SetBinary(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                         const size_t valueSizes[], const fmi3Binary values[], size_t nValues) {
    (void)valueSizes;
    OTHER_TYPE(fmi3SetBinary, MASK_fmi3SetOtherType);
}

/* ---------------------------------------------------------------------------
 * clocks: none
 * ------------------------------------------------------------------------ */
#define NO_CLOCKS(F)                                                                                            \
    ENTRY(#F, MASK_fmi3Clocks, ANY);                                                                            \
    (void)valueReferences;                                                                                      \
    (void)nValueReferences;                                                                                     \
    return REJECT3("%s: the FMU has no clocks", #F)

fmi3Status fmi3GetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        fmi3Clock values[]) {
    (void)values;
    NO_CLOCKS(fmi3GetClock);
}
fmi3Status fmi3SetClock(fmi3Instance instance, const fmi3ValueReference valueReferences[], size_t nValueReferences,
                        const fmi3Clock values[]) {
    (void)values;
    NO_CLOCKS(fmi3SetClock);
}
fmi3Status fmi3GetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, fmi3Float64 intervals[], fmi3IntervalQualifier qualifiers[]) {
    (void)intervals; (void)qualifiers;
    NO_CLOCKS(fmi3GetIntervalDecimal);
}
fmi3Status fmi3GetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[],
                                   fmi3IntervalQualifier qualifiers[]) {
    (void)counters; (void)resolutions; (void)qualifiers;
    NO_CLOCKS(fmi3GetIntervalFraction);
}
fmi3Status fmi3GetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, fmi3Float64 shifts[]) {
    (void)shifts;
    NO_CLOCKS(fmi3GetShiftDecimal);
}
fmi3Status fmi3GetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, fmi3UInt64 counters[], fmi3UInt64 resolutions[]) {
    (void)counters; (void)resolutions;
    NO_CLOCKS(fmi3GetShiftFraction);
}
fmi3Status fmi3SetIntervalDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                  size_t nValueReferences, const fmi3Float64 intervals[]) {
    (void)intervals;
    NO_CLOCKS(fmi3SetIntervalDecimal);
}
fmi3Status fmi3SetIntervalFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                   size_t nValueReferences, const fmi3UInt64 counters[],
                                   const fmi3UInt64 resolutions[]) {
    (void)counters; (void)resolutions;
    NO_CLOCKS(fmi3SetIntervalFraction);
}
fmi3Status fmi3SetShiftDecimal(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                               size_t nValueReferences, const fmi3Float64 shifts[]) {
    (void)shifts;
    NO_CLOCKS(fmi3SetShiftDecimal);
}
fmi3Status fmi3SetShiftFraction(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                size_t nValueReferences, const fmi3UInt64 counters[], const fmi3UInt64 resolutions[]) {
    (void)counters; (void)resolutions;
    NO_CLOCKS(fmi3SetShiftFraction);
}

fmi3Status fmi3EvaluateDiscreteStates(fmi3Instance instance) {
    BEGIN(fmi3EvaluateDiscreteStates, ANY);
    return REJECT3("fmi3EvaluateDiscreteStates: the FMU has no clocks");
}

fmi3Status fmi3ActivateModelPartition(fmi3Instance instance, fmi3ValueReference clockReference,
                                      fmi3Float64 activationTime) {
    BEGIN(fmi3ActivateModelPartition, ANY);
    (void)clockReference;
    (void)activationTime;
    return REJECT3("fmi3ActivateModelPartition: only available for Scheduled Execution, which this FMU does not "
                   "implement");
}

/* ---------------------------------------------------------------------------
 * variable dependencies, configuration
 * ------------------------------------------------------------------------ */
fmi3Status fmi3GetNumberOfVariableDependencies(fmi3Instance instance, fmi3ValueReference valueReference,
                                               size_t *nDependencies) {
    BEGIN(fmi3GetNumberOfVariableDependencies, ANY);
    (void)valueReference;
    (void)nDependencies;
    return REJECT3("fmi3GetNumberOfVariableDependencies: not supported (providesPerElementDependencies = false; "
                   "the dependencies are in modelDescription.xml)");
}

fmi3Status fmi3GetVariableDependencies(fmi3Instance instance, fmi3ValueReference dependent,
                                       size_t elementIndicesOfDependent[], fmi3ValueReference independents[],
                                       size_t elementIndicesOfIndependents[], fmi3DependencyKind dependencyKinds[],
                                       size_t nDependencies) {
    BEGIN(fmi3GetVariableDependencies, ANY);
    (void)dependent; (void)elementIndicesOfDependent; (void)independents;
    (void)elementIndicesOfIndependents; (void)dependencyKinds; (void)nDependencies;
    return REJECT3("fmi3GetVariableDependencies: not supported (providesPerElementDependencies = false; "
                   "the dependencies are in modelDescription.xml)");
}

/* Configuration Mode is for structural parameters; the FMUs have none (their
 * structure is fixed when they are built). */
fmi3Status fmi3EnterConfigurationMode(fmi3Instance instance) {
    BEGIN(fmi3EnterConfigurationMode, ANY);
    return REJECT3("fmi3EnterConfigurationMode: the FMU has no structural parameters");
}

fmi3Status fmi3ExitConfigurationMode(fmi3Instance instance) {
    BEGIN(fmi3ExitConfigurationMode, ANY);
    return fmi3Error; /* unreachable: Configuration Mode is never entered */
}

/* ---------------------------------------------------------------------------
 * FMU state, derivatives
 * ------------------------------------------------------------------------ */
fmi3Status fmi3GetFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    BEGIN(fmi3GetFMUState, ANY);
    return STATUS(fmu_get_fmu_state(inst, "fmi3GetFMUState", FMUState));
}

fmi3Status fmi3SetFMUState(fmi3Instance instance, fmi3FMUState FMUState) {
    BEGIN(fmi3SetFMUState, ANY);
    return STATUS(fmu_set_fmu_state(inst, "fmi3SetFMUState", FMUState));
}

fmi3Status fmi3FreeFMUState(fmi3Instance instance, fmi3FMUState *FMUState) {
    BEGIN(fmi3FreeFMUState, ANY);
    return STATUS(fmu_free_fmu_state(inst, "fmi3FreeFMUState", FMUState));
}

fmi3Status fmi3SerializedFMUStateSize(fmi3Instance instance, fmi3FMUState FMUState, size_t *size) {
    BEGIN(fmi3SerializedFMUStateSize, ANY);
    return STATUS(fmu_serialized_size(inst, "fmi3SerializedFMUStateSize", FMUState, size));
}

fmi3Status fmi3SerializeFMUState(fmi3Instance instance, fmi3FMUState FMUState, fmi3Byte serializedState[],
                                 size_t size) {
    BEGIN(fmi3SerializeFMUState, ANY);
    return STATUS(fmu_serialize(inst, "fmi3SerializeFMUState", FMUState, serializedState, size));
}

fmi3Status fmi3DeserializeFMUState(fmi3Instance instance, const fmi3Byte serializedState[], size_t size,
                                   fmi3FMUState *FMUState) {
    BEGIN(fmi3DeserializeFMUState, ANY);
    return STATUS(fmu_deserialize(inst, "fmi3DeserializeFMUState", serializedState, size, FMUState));
}

/* scalars only: one seed per known, one sensitivity per unknown */
#define CHECK_DERIVATIVE_SIZES(F, n_seed_expected, n_result_expected)                                           \
    if (nSeed != (n_seed_expected) || nSensitivity != (n_result_expected))                                      \
        return REJECT3("%s: nSeed = %zu and nSensitivity = %zu, expected %zu and %zu (all variables are scalars)", \
                       F, nSeed, nSensitivity, (size_t)(n_seed_expected), (size_t)(n_result_expected))

fmi3Status fmi3GetDirectionalDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                        const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                        size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    BEGIN(fmi3GetDirectionalDerivative, ANY);
    CHECK_DERIVATIVE_SIZES("fmi3GetDirectionalDerivative", nKnowns, nUnknowns);
    return STATUS(fmu_directional_derivative(inst, "fmi3GetDirectionalDerivative", unknowns, nUnknowns, knowns,
                                             nKnowns, seed, sensitivity));
}

fmi3Status fmi3GetAdjointDerivative(fmi3Instance instance, const fmi3ValueReference unknowns[], size_t nUnknowns,
                                    const fmi3ValueReference knowns[], size_t nKnowns, const fmi3Float64 seed[],
                                    size_t nSeed, fmi3Float64 sensitivity[], size_t nSensitivity) {
    BEGIN(fmi3GetAdjointDerivative, ANY);
    CHECK_DERIVATIVE_SIZES("fmi3GetAdjointDerivative", nUnknowns, nKnowns);
    return STATUS(fmu_adjoint_derivative(inst, "fmi3GetAdjointDerivative", unknowns, nUnknowns, knowns, nKnowns, seed,
                                         sensitivity));
}

/* ---------------------------------------------------------------------------
 * Model Exchange
 * ------------------------------------------------------------------------ */
fmi3Status fmi3UpdateDiscreteStates(fmi3Instance instance, fmi3Boolean *discreteStatesNeedUpdate,
                                    fmi3Boolean *terminateSimulation, fmi3Boolean *nominalsOfContinuousStatesChanged,
                                    fmi3Boolean *valuesOfContinuousStatesChanged, fmi3Boolean *nextEventTimeDefined,
                                    fmi3Float64 *nextEventTime) {
    BEGIN(fmi3UpdateDiscreteStates, ANY);
    /* no discrete states, no time events; NULL arguments are allowed (the importer does not need them) */
    if (discreteStatesNeedUpdate) *discreteStatesNeedUpdate = fmi3False;
    if (terminateSimulation) *terminateSimulation = fmi3False;
    if (nominalsOfContinuousStatesChanged) *nominalsOfContinuousStatesChanged = fmi3False;
    if (valuesOfContinuousStatesChanged) *valuesOfContinuousStatesChanged = fmi3False;
    if (nextEventTimeDefined) *nextEventTimeDefined = fmi3False;
    if (nextEventTime) *nextEventTime = 0.0;
    return fmi3OK;
}

fmi3Status fmi3EnterContinuousTimeMode(fmi3Instance instance) {
    BEGIN(fmi3EnterContinuousTimeMode, ME);
    inst->core.state = FMI_CONTINUOUS_TIME_MODE;
    return fmi3OK;
}

fmi3Status fmi3CompletedIntegratorStep(fmi3Instance instance, fmi3Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi3Boolean *enterEventMode, fmi3Boolean *terminateSimulation) {
    BEGIN(fmi3CompletedIntegratorStep, ME);
    FMU_REQUIRE_POINTER("fmi3CompletedIntegratorStep", enterEventMode);
    FMU_REQUIRE_POINTER("fmi3CompletedIntegratorStep", terminateSimulation);
    (void)noSetFMUStatePriorToCurrentPoint;
    *enterEventMode = fmi3False;
    *terminateSimulation = fmi3False;
    return fmi3OK;
}

fmi3Status fmi3SetTime(fmi3Instance instance, fmi3Float64 time) {
    BEGIN(fmi3SetTime, ME);
    return STATUS(fmu_set_time(inst, "fmi3SetTime", time));
}

fmi3Status fmi3SetContinuousStates(fmi3Instance instance, const fmi3Float64 continuousStates[],
                                   size_t nContinuousStates) {
    BEGIN(fmi3SetContinuousStates, ME);
    return STATUS(fmu_set_continuous_states(inst, "fmi3SetContinuousStates", continuousStates, nContinuousStates));
}

fmi3Status fmi3GetContinuousStateDerivatives(fmi3Instance instance, fmi3Float64 derivatives[],
                                             size_t nContinuousStates) {
    BEGIN(fmi3GetContinuousStateDerivatives, ME);
    return STATUS(fmu_get_derivatives(inst, "fmi3GetContinuousStateDerivatives", derivatives, nContinuousStates));
}

fmi3Status fmi3GetEventIndicators(fmi3Instance instance, fmi3Float64 eventIndicators[], size_t nEventIndicators) {
    BEGIN(fmi3GetEventIndicators, ME);
    (void)eventIndicators;
    if (nEventIndicators != 0)
        return REJECT3("fmi3GetEventIndicators: nEventIndicators = %zu, the model has no event indicators",
                       nEventIndicators);
    return fmi3OK;
}

fmi3Status fmi3GetContinuousStates(fmi3Instance instance, fmi3Float64 continuousStates[], size_t nContinuousStates) {
    BEGIN(fmi3GetContinuousStates, ME);
    return STATUS(fmu_get_continuous_states(inst, "fmi3GetContinuousStates", continuousStates, nContinuousStates));
}

fmi3Status fmi3GetNominalsOfContinuousStates(fmi3Instance instance, fmi3Float64 nominals[], size_t nContinuousStates) {
    BEGIN(fmi3GetNominalsOfContinuousStates, ME);
    return STATUS(fmu_get_nominals(inst, "fmi3GetNominalsOfContinuousStates", nominals, nContinuousStates));
}

fmi3Status fmi3GetNumberOfEventIndicators(fmi3Instance instance, size_t *nEventIndicators) {
    BEGIN(fmi3GetNumberOfEventIndicators, ME);
    FMU_REQUIRE_POINTER("fmi3GetNumberOfEventIndicators", nEventIndicators);
    *nEventIndicators = 0;
    return fmi3OK;
}

fmi3Status fmi3GetNumberOfContinuousStates(fmi3Instance instance, size_t *nContinuousStates) {
    BEGIN(fmi3GetNumberOfContinuousStates, ME);
    FMU_REQUIRE_POINTER("fmi3GetNumberOfContinuousStates", nContinuousStates);
    *nContinuousStates = MODEL_INFO.n_states;
    return fmi3OK;
}

/* ---------------------------------------------------------------------------
 * Co-Simulation
 * ------------------------------------------------------------------------ */
fmi3Status fmi3EnterStepMode(fmi3Instance instance) {
    BEGIN(fmi3EnterStepMode, CS);
    return fmi3Error; /* unreachable: a Co-Simulation instance never is in Event Mode */
}

fmi3Status fmi3GetOutputDerivatives(fmi3Instance instance, const fmi3ValueReference valueReferences[],
                                    size_t nValueReferences, const fmi3Int32 orders[], fmi3Float64 values[],
                                    size_t nValues) {
    BEGIN(fmi3GetOutputDerivatives, ANY);
    (void)valueReferences; (void)nValueReferences; (void)orders; (void)values; (void)nValues;
    return REJECT3("fmi3GetOutputDerivatives: not supported (maxOutputDerivativeOrder = 0)");
}

fmi3Status fmi3DoStep(fmi3Instance instance, fmi3Float64 currentCommunicationPoint, fmi3Float64 communicationStepSize,
                      fmi3Boolean noSetFMUStatePriorToCurrentPoint, fmi3Boolean *eventHandlingNeeded,
                      fmi3Boolean *terminateSimulation, fmi3Boolean *earlyReturn, fmi3Float64 *lastSuccessfulTime) {
    const char *function = "fmi3DoStep";
    fmi3Status status;
    BEGIN(fmi3DoStep, CS);
    (void)noSetFMUStatePriorToCurrentPoint;
    FMU_REQUIRE_POINTER(function, eventHandlingNeeded);
    FMU_REQUIRE_POINTER(function, terminateSimulation);
    FMU_REQUIRE_POINTER(function, earlyReturn);
    FMU_REQUIRE_POINTER(function, lastSuccessfulTime);
    status = STATUS(fmu_do_step(inst, function, currentCommunicationPoint, communicationStepSize));
    *eventHandlingNeeded = fmi3False;
    *terminateSimulation = fmi3False;
    *earlyReturn = fmi3False;
    *lastSuccessfulTime = inst->core.time; /* t + h, or t after a Discard */
    return status;
}
