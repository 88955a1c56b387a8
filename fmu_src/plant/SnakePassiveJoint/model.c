/*
 * Model-specific part of SnakePassiveJoint: connects the CasADi-generated
 * functions (snake_generated.c) to the generic FMI layer (fmu_model.h: the same file for FMI 2.0 and 3.0).
 *
 * model_config.h (written by fmu_src/fmi/build.py for the spec in
 * fmu_src/plant/build.py, together with modelDescription.xml) holds the
 * variable table and value references. The
 * value references are laid out in contiguous blocks in the order of the
 * generated functions' arguments, so arguments and results point straight
 * into the instance's value array:
 *   states x[4] | der(x)[4] | u | s_h | outputs y[2] | parameters p[NP] | cs_max_step
 */
#include <math.h>

#include "fmu_model.h"
#include "snake_generated.h"
#include "model_config.h"

#define MAX2(a, b) ((a) > (b) ? (a) : (b))
#define MAX_OVER_FUNCTIONS(SZ)                                                                                  \
    MAX2(MAX2(MAX2(MAX2(snake_ode_##SZ, snake_outputs_##SZ), MAX2(snake_ode_fwd_##SZ, snake_outputs_fwd_##SZ)),  \
              MAX2(snake_adj_##SZ, snake_stiffness_##SZ)),                                                       \
         MAX2(snake_constraints_##SZ, snake_s_h_range_##SZ))

/* CasADi work vectors, sized for the largest generated function. */
typedef struct {
    const casadi_real *arg[MAX_OVER_FUNCTIONS(SZ_ARG)];
    casadi_real *res[MAX_OVER_FUNCTIONS(SZ_RES)];
    casadi_int iw[MAX_OVER_FUNCTIONS(SZ_IW) + 1];
    casadi_real w[MAX_OVER_FUNCTIONS(SZ_W) + 1];
} Workspace;

typedef int (*GeneratedFunction)(const casadi_real **arg, casadi_real **res, casadi_int *iw, casadi_real *w,
                                 int mem);

static int call_generated(Instance *inst, GeneratedFunction function, const char *name, Workspace *ws) {
    if (function(ws->arg, ws->res, ws->iw, ws->w, 0) != 0) {
        fmu_log_error(inst, "%s failed", name);
        return 1;
    }
    return 0;
}

/* (x, u, s_h, p) of the generated functions, taken from a value array */
static void point_to_inputs(Workspace *ws, const double *values) {
    ws->arg[0] = values + VR_FIRST_STATE;
    ws->arg[1] = values + VR_U;
    ws->arg[2] = values + VR_S_H;
    ws->arg[3] = values + VR_FIRST_PARAMETER;
}

static int compute_derivatives(Instance *inst, double *values, void *work) {
    Workspace *ws = (Workspace *)work;
    point_to_inputs(ws, values);
    ws->res[0] = values + VR_FIRST_DERIVATIVE;
    return call_generated(inst, snake_ode, "snake_ode", ws);
}

static int compute_outputs(Instance *inst, double *values, void *work) {
    Workspace *ws = (Workspace *)work;
    point_to_inputs(ws, values);
    ws->res[0] = values + VR_FIRST_OUTPUT;
    return call_generated(inst, snake_outputs, "snake_outputs", ws);
}

static int compute_sensitivities(Instance *inst, const double *values, const double *seed, double *sensitivity,
                                 void *work) {
    Workspace *ws = (Workspace *)work;
    point_to_inputs(ws, values);
    /* the seed has the same layout as the values */
    ws->arg[4] = seed + VR_FIRST_STATE;
    ws->arg[5] = seed + VR_U;
    ws->arg[6] = seed + VR_S_H;
    ws->arg[7] = seed + VR_FIRST_PARAMETER;
    ws->res[0] = sensitivity + VR_FIRST_DERIVATIVE;
    if (call_generated(inst, snake_ode_fwd, "snake_ode_fwd", ws) != 0) return 1;
    ws->res[0] = sensitivity + VR_FIRST_OUTPUT;
    return call_generated(inst, snake_outputs_fwd, "snake_outputs_fwd", ws);
}

/* Reverse mode: the weights on der(x) and y (same layout as the values) give
 * the adjoints of x, u, s_h and p. */
static int compute_adjoints(Instance *inst, const double *values, const double *weight, double *adjoint, void *work) {
    Workspace *ws = (Workspace *)work;
    point_to_inputs(ws, values);
    ws->arg[4] = weight + VR_FIRST_DERIVATIVE;
    ws->arg[5] = weight + VR_FIRST_OUTPUT;
    ws->res[0] = adjoint + VR_FIRST_STATE;
    ws->res[1] = adjoint + VR_U;
    ws->res[2] = adjoint + VR_S_H;
    ws->res[3] = adjoint + VR_FIRST_PARAMETER;
    return call_generated(inst, snake_adj, "snake_adj", ws);
}

/* RK4 is stable on a decay rate k for k dt up to about 2.785 (its real
 * stability boundary); the margin keeps the non-linear step well inside. */
#define RK4_STABLE_RATE_STEP 2.0

/* Largest stable RK4 step from the passive joint's friction and damping:
 * the smoothed Coulomb friction acts as a viscous damping of friction / w_s
 * near dtheta = 0, which a large friction makes stiff. */
static double stable_step(Instance *inst, const double *values, void *work, FmuValueReference *limiting_parameter) {
    Workspace *ws = (Workspace *)work;
    double k[2];
    ws->arg[0] = values + VR_FIRST_STATE;
    ws->arg[1] = values + VR_S_H;
    ws->arg[2] = values + VR_FIRST_PARAMETER;
    ws->res[0] = k;
    if (call_generated(inst, snake_stiffness, "snake_stiffness", ws) != 0 || !isfinite(k[0] + k[1])) return 0.0;
    *limiting_parameter = k[1] >= k[0] ? VR_FRICTION : VR_DAMPING;
    return k[0] + k[1] > 0.0 ? RK4_STABLE_RATE_STEP / (k[0] + k[1]) : HUGE_VAL;
}

/* s_h must keep the passive joint in the lifted part: [k*l0, 2*pi*r_c]. */
static int check_s_h(Instance *inst, const double *values, double s_h, Workspace *ws) {
    double range[2];
    ws->arg[0] = values + VR_FIRST_PARAMETER;
    ws->res[0] = range;
    if (call_generated(inst, snake_s_h_range, "snake_s_h_range", ws) != 0) return 1;
    if (s_h < range[0] - SNAKE_S_H_TOLERANCE || s_h > range[1] + SNAKE_S_H_TOLERANCE) {
        fmu_log_error(inst,
                      "s_h = %.17g m is outside the valid range [k*l0, 2*pi*r_c] = [%.17g, %.17g] m "
                      "(k = %d): the passive joint would not be in the lifted part",
                      s_h, range[0], range[1], SNAKE_PASSIVE_JOINT_K);
        return 1;
    }
    return 0;
}

static int check_value(Instance *inst, const double *values, FmuValueReference vr, double value,
                       int parameters_fixed, void *work) {
    /* before initialization the range is checked at ExitInitializationMode,
     * since the parameters that define it may still change */
    if (vr == VR_S_H && parameters_fixed) return check_s_h(inst, values, value, (Workspace *)work);
    return 0;
}

static int check_initialization(Instance *inst, const double *values, void *work) {
    Workspace *ws = (Workspace *)work;
    double constraint[SNAKE_N_CONSTRAINTS];
    int violated = 0;
    ws->arg[0] = values + VR_FIRST_PARAMETER;
    ws->res[0] = constraint;
    if (call_generated(inst, snake_constraints, "snake_constraints", ws) != 0) return 1;
    for (int i = 0; i < SNAKE_N_CONSTRAINTS; i++) {
        if (!(constraint[i] > 0.0)) {
            fmu_log_error(inst, "invalid robot parameters: %s", SNAKE_CONSTRAINT_MESSAGES[i]);
            violated = 1;
        }
    }
    if (violated) return 1; /* the s_h range means nothing for an invalid robot */
    return check_s_h(inst, values, values[VR_S_H], ws);
}

/* angles and rates of order one */
static const double STATE_NOMINALS[SNAKE_N_STATES] = {1.0, 1.0, 1.0, 1.0};

FMU_LINKAGE const ModelInfo MODEL_INFO = {
    .guid = MODEL_GUID,
    .serial_magic = {'S', 'N', 'K', 'P', 'L', 'N', 'T', '2'},
    .interfaces = MODEL_INTERFACES,
    .n_variables = MODEL_N_VARIABLES,
    .variables = MODEL_VARIABLES,
    .n_states = SNAKE_N_STATES,
    .first_state = VR_FIRST_STATE,
    .first_derivative = VR_FIRST_DERIVATIVE,
    .cs_max_step = VR_CS_MAX_STEP,
    .max_substeps = SNAKE_MAX_SUBSTEPS,
    .state_nominals = STATE_NOMINALS,
    .workspace_bytes = sizeof(Workspace),
    .compute_derivatives = compute_derivatives,
    .compute_outputs = compute_outputs,
    .compute_sensitivities = compute_sensitivities,
    .compute_adjoints = compute_adjoints,
    .stable_step = stable_step,
    .check_value = check_value,
    .check_initialization = check_initialization,
};
