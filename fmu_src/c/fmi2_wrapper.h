/*
 * Generic, strict FMI 2.0 layer (Model Exchange and Co-Simulation in one
 * binary) and the interface a model implements to plug into it.
 *
 * The wrapper (fmi2_wrapper.c) owns everything FMI: the call-sequence state
 * machine, logging, value access by value reference, FMU state snapshots and
 * their serialisation, directional derivatives, and the fixed-step RK4
 * integrator of fmi2DoStep. A model (e.g. snake_model.c) only describes its
 * variables and computes derivatives, outputs and their sensitivities; it
 * provides exactly one `const ModelInfo MODEL_INFO`.
 *
 * Conventions the wrapper relies on:
 *  - every variable is an fmi2Real and value references are 0 .. n_variables-1,
 *    so instance data is one array indexed by value reference;
 *  - state i has value reference first_state + i, its derivative
 *    first_derivative + i;
 *  - the model is autonomous apart from its inputs (time is not an argument).
 */
#ifndef FMI2_WRAPPER_H
#define FMI2_WRAPPER_H

#include <stddef.h>

#include "fmi2Functions.h"

typedef enum {
    VAR_STATE,      /* continuous state, output, start value settable (initial = exact) */
    VAR_DERIVATIVE, /* der(state), computed */
    VAR_INPUT,      /* continuous input */
    VAR_OUTPUT,     /* computed output (initial = calculated) */
    VAR_PARAMETER   /* fixed parameter, settable before fmi2ExitInitializationMode */
} VariableKind;

typedef struct {
    const char *name;
    VariableKind kind;
    double start;
} RealVariable;

/* The instance is opaque to the model; it is passed only so the model can log. */
typedef struct Instance Instance;

/* Report an error found by the model through the importer's logger
 * (category logStatusError). printf-style. */
void fmu_log_error(Instance *instance, const char *format, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 2, 3)))
#endif
    ;

/* All model callbacks return 0 on success; on failure they log why (with
 * fmu_log_error) and return non-zero. `work` is the model's own scratch
 * memory of workspace_bytes bytes, one per instance. */
typedef struct {
    const char *guid;
    size_t n_variables;
    const RealVariable *variables;       /* indexed by value reference */
    size_t n_states;
    fmi2ValueReference first_state;
    fmi2ValueReference first_derivative;
    fmi2ValueReference cs_max_step;      /* parameter: largest internal RK4 step of fmi2DoStep */
    size_t workspace_bytes;

    /* derivatives of `values` from its states, inputs and parameters */
    int (*compute_derivatives)(Instance *instance, double *values, void *work);
    /* computed outputs of `values` */
    int (*compute_outputs)(Instance *instance, double *values, void *work);
    /* Forward sensitivities: given a seed on states, inputs and parameters
     * (zeros elsewhere), write the directional derivatives of all derivatives
     * and computed outputs into `sensitivity` (same indexing as values). */
    int (*compute_sensitivities)(Instance *instance, const double *values, const double *seed,
                                 double *sensitivity, void *work);
    /* Model-specific check of a finite new value before it is stored;
     * parameters_fixed is non-zero after initialization. May be NULL. */
    int (*check_value)(Instance *instance, const double *values, fmi2ValueReference vr,
                       double value, int parameters_fixed, void *work);
    /* Checks of the complete initial values at fmi2ExitInitializationMode
     * (e.g. that the parameters describe a valid system). May be NULL. */
    int (*check_initialization)(Instance *instance, const double *values, void *work);
} ModelInfo;

extern const ModelInfo MODEL_INFO;

#endif /* FMI2_WRAPPER_H */
