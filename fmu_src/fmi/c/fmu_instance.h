/*
 * The generic instance of a native FMU over MODEL_INFO (fmu_model.h) and
 * the call-sequence core (fmi_core.h): everything the FMI 2.0 and FMI 3.0
 * functions (fmi2Functions.c, fmi3Functions.c) have in common. Each fmu_*
 * function below is one FMI function's work after its entry check
 * (fmi_call_allowed), with `function` the FMI name for messages; it returns an
 * FmiStatus the caller casts to its version's status type.
 *
 * Error policy (fmi_core.h): a call with bad arguments (unknown value
 * reference, wrong variable type, NaN/inf value, value the model rejects,
 * bad step) is *rejected* and leaves the instance as it was; a failure while
 * computing (invalid parameters at ExitInitializationMode, non-finite
 * derivatives or outputs, a diverging step) puts it into the error state.
 *
 * Bounded work: one doStep of a model with states runs at most
 * MODEL_INFO.max_substeps RK4 substeps (FMU_DEFAULT_MAX_SUBSTEPS if 0), as
 * many as cs_max_step and the model's stable step ask for; a step that
 * would need more is rejected with the limit and the parameter in the message.
 */
#ifndef FMU_INSTANCE_H
#define FMU_INSTANCE_H

#include "fmu_model.h"

struct Instance {
    FmiCore core; /* first: states, logging, time line */
    char *name;
    char *resources; /* the resources folder as a file-system path ending in '/', or NULL */

    double *values; /* indexed by value reference */
    int derivatives_stale;
    int outputs_stale;         /* VAR_OUTPUT */
    int initial_outputs_stale; /* VAR_DISCRETE_OUTPUT before initialization */

    void *model_state; /* MODEL_INFO.state_bytes, part of FMU states */
    void *model_work;  /* MODEL_INFO.workspace_bytes, scratch and derived data */
    /* scratch of doStep and the directional/adjoint derivatives */
    double *stage_values;
    double *seed;
    double *sensitivity;
    double *rk_start;
    double *rk_sum;
};

/* The importer's resource location (FMI 2.0: a file URI; FMI 3.0: a path) kept as a
 * path for fmu_resource_path; NULL or another URI scheme: none. */
FMU_LINKAGE void fmu_set_resource_location(Instance *inst, const char *location);

/* NULL on refusal, logged through the given logger (no instance exists). */
FMU_LINKAGE Instance *fmu_instantiate(int fmi_version, FmiType type, const char *function, const char *name,
                                      const char *token, FmiLogger2 logger2, FmiLogger3 logger3,
                                      void *logger_environment, void *(*allocate)(size_t, size_t),
                                      void (*release)(void *), int logging_on);
FMU_LINKAGE void fmu_free_instance(Instance *inst);

FMU_LINKAGE FmiStatus fmu_enter_initialization(Instance *inst);
FMU_LINKAGE FmiStatus fmu_exit_initialization(Instance *inst, const char *function);
FMU_LINKAGE FmiStatus fmu_terminate(Instance *inst);
FMU_LINKAGE FmiStatus fmu_reset(Instance *inst, const char *function);
/* the discrete outputs depend on the time: after a new start time */
FMU_LINKAGE void fmu_time_changed(Instance *inst);

FMU_LINKAGE FmiStatus fmu_get_values(Instance *inst, const char *function, const FmuValueReference vr[], size_t nvr,
                                     VariableType type, double *real_value, int *integer_value);
FMU_LINKAGE FmiStatus fmu_set_values(Instance *inst, const char *function, const FmuValueReference vr[], size_t nvr,
                                     VariableType type, const double *real_value, const int *integer_value);
/* the model has no variables of this type: any value reference is unknown */
FMU_LINKAGE FmiStatus fmu_no_variables_of_type(Instance *inst, const char *function, const FmuValueReference vr[],
                                               size_t nvr);
FMU_LINKAGE VariableType fmu_variable_type(FmuValueReference vr);
FMU_LINKAGE FmiStatus fmu_check_types(Instance *inst, const char *function, const FmuValueReference vr[], size_t nvr,
                                      VariableType type);

FMU_LINKAGE FmiStatus fmu_get_fmu_state(Instance *inst, const char *function, void **state);
FMU_LINKAGE FmiStatus fmu_set_fmu_state(Instance *inst, const char *function, const void *state);
FMU_LINKAGE FmiStatus fmu_free_fmu_state(Instance *inst, const char *function, void **state);
FMU_LINKAGE FmiStatus fmu_serialized_size(Instance *inst, const char *function, const void *state, size_t *size);
FMU_LINKAGE FmiStatus fmu_serialize(Instance *inst, const char *function, const void *state, unsigned char *bytes,
                                    size_t size);
FMU_LINKAGE FmiStatus fmu_deserialize(Instance *inst, const char *function, const unsigned char *bytes, size_t size,
                                      void **state);

/* dvUnknown = J dvKnown (forward) and dvKnown = J^T dvUnknown-weights (adjoint) */
FMU_LINKAGE FmiStatus fmu_directional_derivative(Instance *inst, const char *function, const FmuValueReference unknowns[],
                                                 size_t n_unknowns, const FmuValueReference knowns[], size_t n_knowns,
                                                 const double seed[], double sensitivity[]);
FMU_LINKAGE FmiStatus fmu_adjoint_derivative(Instance *inst, const char *function, const FmuValueReference unknowns[],
                                             size_t n_unknowns, const FmuValueReference knowns[], size_t n_knowns,
                                             const double weight[], double adjoint[]);

/* Model Exchange */
FMU_LINKAGE FmiStatus fmu_set_time(Instance *inst, const char *function, double time);
FMU_LINKAGE FmiStatus fmu_set_continuous_states(Instance *inst, const char *function, const double x[], size_t nx);
FMU_LINKAGE FmiStatus fmu_get_derivatives(Instance *inst, const char *function, double dx[], size_t nx);
FMU_LINKAGE FmiStatus fmu_get_continuous_states(Instance *inst, const char *function, double x[], size_t nx);
FMU_LINKAGE FmiStatus fmu_get_nominals(Instance *inst, const char *function, double x_nominal[], size_t nx);
FMU_LINKAGE FmiStatus fmu_check_state_count(Instance *inst, const char *function, size_t nx);

/* Co-Simulation: the step from t over h, time line checked by the core */
FMU_LINKAGE FmiStatus fmu_do_step(Instance *inst, const char *function, double t, double h);

#define FMU_REQUIRE_POINTER(function, pointer)                                                     \
    if ((pointer) == NULL) return (int)fmi_reject(&inst->core, "%s: argument %s is NULL", function, #pointer)

#endif /* FMU_INSTANCE_H */
