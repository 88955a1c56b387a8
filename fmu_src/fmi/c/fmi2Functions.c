/*
 * FMI 2.0 functions of the project's native FMUs: each is the entry check of
 * the call-sequence core (fmi_core.h: the FMI 2.0 MASK_ table) and one call
 * of the generic instance (fmu_instance.h), with FMI 2.0's types. What a
 * model provides: fmu_model.h.
 */
#include <math.h>
#include <string.h>

#include "fmi2Functions.h"
#include "fmu_instance.h"

/* fmpy's copy of fmi2Functions.h ignores FMI2_FUNCTION_PREFIX; honour it
 * here so a source build can prefix the API (the macros of fmi2Functions.h
 * expand fmi2FullName where the functions are defined, below this line). */
#ifdef FMI2_FUNCTION_PREFIX
#undef fmi2FullName
#define fmi2_paste_(a, b) a##b
#define fmi2_paste(a, b) fmi2_paste_(a, b)
#define fmi2FullName(name) fmi2_paste(FMI2_FUNCTION_PREFIX, name)
#endif

/* The entry check of every instance function: `inst` from `c`, the
 * interface (ANY, ME or CS) and the state against the core's MASK_fmi2<F>.
 * F is stringified and pasted right here, never passed on to another macro:
 * with FMI2_FUNCTION_PREFIX it would expand to the prefixed name. */
#define ENTRY(name, mask, required_type)                                                         \
    Instance *inst = (Instance *)c;                                                              \
    if (!fmi_call_allowed(inst ? &inst->core : NULL, name, (required_type), mask)) return fmi2Error
#define BEGIN(F, required_type) ENTRY(#F, MASK_##F, required_type)
#define TYPE_OF(fmu_type) ((fmu_type) == fmi2ModelExchange ? FMI_MODEL_EXCHANGE : FMI_CO_SIMULATION)
#define ME FMI_MODEL_EXCHANGE
#define CS FMI_CO_SIMULATION
#define ANY FMI_ANY_TYPE
#define STATUS(call) ((fmi2Status)(call))
#define REJECT2(...) STATUS(fmi_reject(&inst->core, __VA_ARGS__))

/* ---------------------------------------------------------------------------
 * inquire platform and version, logging
 * ------------------------------------------------------------------------ */
const char *fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }

const char *fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[]) {
    BEGIN(fmi2SetDebugLogging, ANY);
    return STATUS(fmi_set_debug_logging(&inst->core, "fmi2SetDebugLogging", loggingOn, nCategories, categories));
}

/* ---------------------------------------------------------------------------
 * creation and destruction
 * ------------------------------------------------------------------------ */
fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID,
                              fmi2String fmuResourceLocation, const fmi2CallbackFunctions *functions,
                              fmi2Boolean visible, fmi2Boolean loggingOn) {
    Instance *inst;
    (void)visible; /* no user interface */
    if (functions == NULL) return NULL;
    if (fmuType != fmi2ModelExchange && fmuType != fmi2CoSimulation) {
        fmi_log_without_instance(2, (FmiLogger2)functions->logger, NULL, functions->componentEnvironment,
                                 instanceName, "fmi2Instantiate: unknown fmuType %d", (int)fmuType);
        return NULL;
    }
    inst = fmu_instantiate(2, TYPE_OF(fmuType), "fmi2Instantiate", instanceName, fmuGUID,
                           (FmiLogger2)functions->logger, NULL, functions->componentEnvironment,
                           functions->allocateMemory, functions->freeMemory, loggingOn);
    fmu_set_resource_location(inst, fmuResourceLocation); /* a model may read resources/ (fmu_resource_path) */
    return inst;
}

void fmi2FreeInstance(fmi2Component c) {
    Instance *inst = (Instance *)c;
    if (inst == NULL) return;
    (void)fmi_call_allowed(&inst->core, "fmi2FreeInstance", ANY, MASK_fmi2FreeInstance);
    fmu_free_instance(inst);
}

/* ---------------------------------------------------------------------------
 * initialization, termination, reset
 * ------------------------------------------------------------------------ */
fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance,
                               fmi2Real startTime, fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
    BEGIN(fmi2SetupExperiment, ANY);
    (void)toleranceDefined; /* no internal error control */
    (void)tolerance;
    if (fmi_setup_experiment(&inst->core, "fmi2SetupExperiment", startTime, stopTimeDefined, stopTime) != FMI_OK)
        return fmi2Error;
    fmu_time_changed(inst);
    return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) {
    BEGIN(fmi2EnterInitializationMode, ANY);
    return STATUS(fmu_enter_initialization(inst));
}

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
    BEGIN(fmi2ExitInitializationMode, ANY);
    return STATUS(fmu_exit_initialization(inst, "fmi2ExitInitializationMode"));
}

fmi2Status fmi2Terminate(fmi2Component c) {
    BEGIN(fmi2Terminate, ANY);
    return STATUS(fmu_terminate(inst));
}

fmi2Status fmi2Reset(fmi2Component c) {
    BEGIN(fmi2Reset, ANY);
    return STATUS(fmu_reset(inst, "fmi2Reset"));
}

/* ---------------------------------------------------------------------------
 * getting and setting variable values
 * ------------------------------------------------------------------------ */
#define VALUES_ACCESS(F, call)                                                 \
    ENTRY(#F, MASK_##F, ANY);                                                  \
    if (nvr == 0) return fmi2OK;                                               \
    FMU_REQUIRE_POINTER(#F, vr);                                               \
    FMU_REQUIRE_POINTER(#F, value);                                            \
    return STATUS(call)

fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
    VALUES_ACCESS(fmi2GetReal, fmu_get_values(inst, "fmi2GetReal", vr, nvr, TYPE_REAL, value, NULL));
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
    VALUES_ACCESS(fmi2GetInteger, fmu_get_values(inst, "fmi2GetInteger", vr, nvr, TYPE_INTEGER, NULL, value));
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
    VALUES_ACCESS(fmi2SetReal, fmu_set_values(inst, "fmi2SetReal", vr, nvr, TYPE_REAL, value, NULL));
}

fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
    VALUES_ACCESS(fmi2SetInteger, fmu_set_values(inst, "fmi2SetInteger", vr, nvr, TYPE_INTEGER, NULL, value));
}

/* No model has Boolean or String variables: any value reference is unknown. */
#define NO_VARIABLES(F)                                                        \
    ENTRY(#F, MASK_##F, ANY);                                                  \
    (void)value;                                                               \
    return STATUS(fmu_no_variables_of_type(inst, #F, vr, nvr))

fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
    NO_VARIABLES(fmi2GetBoolean);
}

fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
    NO_VARIABLES(fmi2GetString);
}

fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
    NO_VARIABLES(fmi2SetBoolean);
}

fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
    NO_VARIABLES(fmi2SetString);
}

/* ---------------------------------------------------------------------------
 * FMU state
 * ------------------------------------------------------------------------ */
fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    BEGIN(fmi2GetFMUstate, ANY);
    return STATUS(fmu_get_fmu_state(inst, "fmi2GetFMUstate", FMUstate));
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
    BEGIN(fmi2SetFMUstate, ANY);
    return STATUS(fmu_set_fmu_state(inst, "fmi2SetFMUstate", FMUstate));
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate) {
    BEGIN(fmi2FreeFMUstate, ANY);
    return STATUS(fmu_free_fmu_state(inst, "fmi2FreeFMUstate", FMUstate));
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size) {
    BEGIN(fmi2SerializedFMUstateSize, ANY);
    return STATUS(fmu_serialized_size(inst, "fmi2SerializedFMUstateSize", FMUstate, size));
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
    BEGIN(fmi2SerializeFMUstate, ANY);
    return STATUS(fmu_serialize(inst, "fmi2SerializeFMUstate", FMUstate, (unsigned char *)serializedState, size));
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate) {
    BEGIN(fmi2DeSerializeFMUstate, ANY);
    return STATUS(fmu_deserialize(inst, "fmi2DeSerializeFMUstate", (const unsigned char *)serializedState, size,
                                  FMUstate));
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[]) {
    BEGIN(fmi2GetDirectionalDerivative, ANY);
    return STATUS(fmu_directional_derivative(inst, "fmi2GetDirectionalDerivative", vUnknown_ref, nUnknown,
                                             vKnown_ref, nKnown, dvKnown, dvUnknown));
}

/* ---------------------------------------------------------------------------
 * Model Exchange
 * ------------------------------------------------------------------------ */
fmi2Status fmi2EnterEventMode(fmi2Component c) {
    BEGIN(fmi2EnterEventMode, ME);
    inst->core.state = FMI_EVENT_MODE;
    fmi_log(&inst->core, FMI_OK, LOG_EVENTS, "entered Event Mode at t = %g", inst->core.time);
    return fmi2OK;
}

fmi2Status fmi2NewDiscreteStates(fmi2Component c, fmi2EventInfo *eventInfo) {
    BEGIN(fmi2NewDiscreteStates, ME);
    FMU_REQUIRE_POINTER("fmi2NewDiscreteStates", eventInfo);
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
    BEGIN(fmi2EnterContinuousTimeMode, ME);
    inst->core.state = FMI_CONTINUOUS_TIME_MODE;
    return fmi2OK;
}

fmi2Status fmi2CompletedIntegratorStep(fmi2Component c, fmi2Boolean noSetFMUStatePriorToCurrentPoint,
                                       fmi2Boolean *enterEventMode, fmi2Boolean *terminateSimulation) {
    BEGIN(fmi2CompletedIntegratorStep, ME);
    FMU_REQUIRE_POINTER("fmi2CompletedIntegratorStep", enterEventMode);
    FMU_REQUIRE_POINTER("fmi2CompletedIntegratorStep", terminateSimulation);
    (void)noSetFMUStatePriorToCurrentPoint;
    *enterEventMode = fmi2False;
    *terminateSimulation = fmi2False;
    return fmi2OK;
}

fmi2Status fmi2SetTime(fmi2Component c, fmi2Real time) {
    BEGIN(fmi2SetTime, ME);
    return STATUS(fmu_set_time(inst, "fmi2SetTime", time));
}

fmi2Status fmi2SetContinuousStates(fmi2Component c, const fmi2Real x[], size_t nx) {
    BEGIN(fmi2SetContinuousStates, ME);
    return STATUS(fmu_set_continuous_states(inst, "fmi2SetContinuousStates", x, nx));
}

fmi2Status fmi2GetDerivatives(fmi2Component c, fmi2Real derivatives[], size_t nx) {
    BEGIN(fmi2GetDerivatives, ME);
    return STATUS(fmu_get_derivatives(inst, "fmi2GetDerivatives", derivatives, nx));
}

fmi2Status fmi2GetEventIndicators(fmi2Component c, fmi2Real eventIndicators[], size_t ni) {
    BEGIN(fmi2GetEventIndicators, ME);
    (void)eventIndicators;
    if (ni != 0) return REJECT2("fmi2GetEventIndicators: ni = %zu, the model has no event indicators", ni);
    return fmi2OK;
}

fmi2Status fmi2GetContinuousStates(fmi2Component c, fmi2Real x[], size_t nx) {
    BEGIN(fmi2GetContinuousStates, ME);
    return STATUS(fmu_get_continuous_states(inst, "fmi2GetContinuousStates", x, nx));
}

fmi2Status fmi2GetNominalsOfContinuousStates(fmi2Component c, fmi2Real x_nominal[], size_t nx) {
    BEGIN(fmi2GetNominalsOfContinuousStates, ME);
    return STATUS(fmu_get_nominals(inst, "fmi2GetNominalsOfContinuousStates", x_nominal, nx));
}

/* ---------------------------------------------------------------------------
 * Co-Simulation
 * ------------------------------------------------------------------------ */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[]) {
    BEGIN(fmi2SetRealInputDerivatives, ANY);
    (void)vr; (void)nvr; (void)order; (void)value;
    return REJECT2("fmi2SetRealInputDerivatives: not supported (canInterpolateInputs = false)");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[]) {
    BEGIN(fmi2GetRealOutputDerivatives, ANY);
    (void)vr; (void)nvr; (void)order; (void)value;
    return REJECT2("fmi2GetRealOutputDerivatives: not supported (maxOutputDerivativeOrder = 0)");
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
    BEGIN(fmi2DoStep, CS);
    (void)noSetFMUStatePriorToCurrentPoint;
    return STATUS(fmu_do_step(inst, "fmi2DoStep", currentCommunicationPoint, communicationStepSize));
}

fmi2Status fmi2CancelStep(fmi2Component c) {
    BEGIN(fmi2CancelStep, ANY);
    return REJECT2("fmi2CancelStep: fmi2DoStep never runs asynchronously");
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value) {
    BEGIN(fmi2GetStatus, CS);
    (void)s;
    (void)value;
    return fmi2Discard; /* fmi2DoStep never returns fmi2Pending */
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value) {
    BEGIN(fmi2GetRealStatus, CS);
    FMU_REQUIRE_POINTER("fmi2GetRealStatus", value);
    if (s != fmi2LastSuccessfulTime) return fmi2Discard;
    *value = inst->core.time;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value) {
    BEGIN(fmi2GetIntegerStatus, CS);
    (void)s;
    (void)value;
    return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value) {
    BEGIN(fmi2GetBooleanStatus, CS);
    FMU_REQUIRE_POINTER("fmi2GetBooleanStatus", value);
    if (s != fmi2Terminated) return fmi2Discard;
    *value = fmi2False; /* the FMU never asks to stop */
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value) {
    BEGIN(fmi2GetStringStatus, CS);
    (void)s;
    (void)value;
    return fmi2Discard;
}
