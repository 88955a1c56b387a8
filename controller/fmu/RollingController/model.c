/*
 * Model-specific part of RollingControllerNative: the roll controller of
 * controller/core/c/rolling_core.h (NSLQC and NMPC by C/GMRES, step logic in C)
 * behind the generic FMI layer (fmu_src/fmi/c/fmu_model.h, for FMI 2.0 and 3.0), Co-Simulation
 * only, no continuous states.
 *
 * model_config.h (written by fmu_src/fmi/build.py for the spec in
 * controller/fmu/native_build.py, together with modelDescription.xml, from the one
 * variable list controller/fmu/variables.py) holds the variable table and the
 * VR_ macros: inputs (measured state), outputs, settings, robot parameters.
 *
 * Sampling: doStep(t, h) reads the inputs (plant state measured at t),
 * calls rc_step at t and holds the outputs over [t, t + h]; the NMPC advances
 * its solution by the time since its previous step. Before the first step (in
 * Initialization Mode too) u = 0 (no measurement taken yet) and s_h, psi0_ref
 * follow the schedule of the parameters set so far.
 *
 * Memory: `state` is the core's RcState (plain data: copied whole into FMU
 * states and their serialised bytes); `work` holds the RcSolver (the Riccati
 * solution for the parameters, from ExitInitializationMode) and the
 * settings it was made from, and the identified table once read.
 *
 * The identified model (parameter model = 1): the table is the file
 * resources/RCFMU_IDENTIFIED_TABLE of the FMU (identified_model.csv of
 * fmu_src/multibody/identification.py), read when model = 1 is first needed
 * (at ExitInitializationMode, or for the outputs in Initialization Mode) and
 * parsed and checked by the core (rc_model_table_parse); a missing or bad file
 * is an error with the core's message, as is model = 1 with mode = 1 (NMPC).
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmu_model.h"
#include "model_config.h"
#include "rolling_core.h"

#if RCFMU_N_ROBOT_PARAMETERS != RC_NP
#error "the FMU's robot parameters and the controller core's p differ in number"
#endif

typedef struct {
    RcSolver *solver;      /* NULL before initialization */
    RcSettings settings;   /* what the solver was made from */
    int table_loaded;      /* 1: table holds resources/RCFMU_IDENTIFIED_TABLE */
    RcModelTable table;    /* the identified model (model = 1) */
} Work;

/* Largest table file read (a 256-point table is ~100 kB). */
#define TABLE_FILE_MAX_BYTES (4L << 20)

/* The identified table from the FMU's resources into w->table (once per instance). */
static int load_table(Instance *inst, Work *w) {
    const char *folder = fmu_resource_path(inst);
    char *path, *text = NULL;
    FILE *file;
    long size = -1;
    RcError err;
    int ok;
    if (w->table_loaded) return 0;
    if (folder == NULL) {
        fmu_log_error(inst, "model = 1 (identified) reads resources/%s, but the importer gave no resource "
                            "location", RCFMU_IDENTIFIED_TABLE);
        return 1;
    }
    path = (char *)fmu_allocate(inst, strlen(folder) + strlen(RCFMU_IDENTIFIED_TABLE) + 1, 1);
    if (path == NULL) {
        fmu_log_error(inst, "out of memory reading the identified table");
        return 1;
    }
    strcpy(path, folder);
    strcat(path, RCFMU_IDENTIFIED_TABLE);
    file = fopen(path, "rb");
    if (file != NULL && fseek(file, 0, SEEK_END) == 0) size = ftell(file);
    if (file == NULL || size < 0 || size > TABLE_FILE_MAX_BYTES || fseek(file, 0, SEEK_SET) != 0 ||
        (text = (char *)fmu_allocate(inst, (size_t)size + 1, 1)) == NULL ||
        fread(text, 1, (size_t)size, file) != (size_t)size) {
        fmu_log_error(inst, "model = 1 (identified) needs the identified table %s: %s%s", path,
                      file == NULL ? "cannot open it (an FMU built without an identified table has none: build "
                                     "it with one, or put identified_model.csv of "
                                     "fmu_src/multibody/identification.py there)"
                                   : "cannot read it",
                      size > TABLE_FILE_MAX_BYTES ? " (larger than 4 MB)" : "");
        if (file != NULL) fclose(file);
        fmu_release(inst, text);
        fmu_release(inst, path);
        return 1;
    }
    fclose(file);
    text[size] = 0;
    memset(&err, 0, sizeof err);
    ok = rc_model_table_parse(text, &w->table, &err) == RC_OK;
    if (!ok) fmu_log_error(inst, "%s: %s", path, err.message);
    else fmu_log(inst, FMI_OK, LOG_EVENTS, "identified table %s: %d points, s_h %.4g .. %.4g m", path,
                 (int)w->table.n, w->table.s_h[0], w->table.s_h[w->table.n - 1]);
    fmu_release(inst, text);
    fmu_release(inst, path);
    w->table_loaded = ok;
    return ok ? 0 : 1;
}

/* Settings from the FMU's values: the parameters set, the numerics at their defaults. */
static void settings_from_values(const double *values, RcSettings *s) {
    memset(s, 0, sizeof *s); /* padding too: settings are compared with memcmp */
    rc_settings_default(s);
    s->mode = (int)values[VR_MODE];
    s->model = (int)values[VR_MODEL];
    s->q_theta = values[VR_Q_THETA];
    s->q_psi0 = values[VR_Q_PSI0];
    s->q_dtheta = values[VR_Q_DTHETA];
    s->q_dpsi0 = values[VR_Q_DPSI0];
    s->r = values[VR_R];
    s->t_start = values[VR_T_START];
    s->t_end = values[VR_T_END];
    s->s_h_start = values[VR_S_H_START];
    s->s_h_end = values[VR_S_H_END];
    s->horizon = values[VR_HORIZON];
    s->alpha = values[VR_ALPHA];
    s->n_horizon = (int)values[VR_N_HORIZON];
    s->zeta = values[VR_ZETA];
    s->kmax = (int)values[VR_KMAX];
    s->u_max = values[VR_U_MAX];
    s->terminal_weight = values[VR_TERMINAL_WEIGHT];
    s->dummy_weight = rc_auto_dummy_weight(s->terminal_weight); /* no FMU parameter: by the terminal weight */
    for (int i = 0; i < RC_NP; i++) s->p[i] = values[RCFMU_FIRST_ROBOT_PARAMETER + i];
}

static int same_settings(const RcSettings *a, const RcSettings *b) { return memcmp(a, b, sizeof *a) == 0; }

/* Structural settings (n_horizon, kmax, bounded or not by u_max) are fixed by
 * the build: another value is refused when it is set, naming the built one. */
static int check_value(Instance *inst, const double *values, FmuValueReference vr, double value,
                       int parameters_fixed, void *work) {
    RcSettings s;
    RcError err;
    const char *name;
    (void)parameters_fixed;
    (void)work;
    if (vr != VR_N_HORIZON && vr != VR_KMAX && vr != VR_U_MAX) return 0;
    name = vr == VR_N_HORIZON ? "n_horizon" : vr == VR_KMAX ? "kmax" : "u_max";
    settings_from_values(values, &s);
    if (vr == VR_N_HORIZON) s.n_horizon = (int)value;
    if (vr == VR_KMAX) s.kmax = (int)value;
    if (vr == VR_U_MAX) s.u_max = value;
    memset(&err, 0, sizeof err);
    if (rc_check_structure(&s, &err) != RC_OK && strcmp(err.name, name) == 0) {
        fmu_log_error(inst, "%s [built: n_horizon = %d, kmax = %d, %s; %s]", err.message,
                      RC_N_HORIZON, RC_KMAX, RC_BOUNDED ? "bounded input" : "unbounded input",
                      RCFMU_REBUILD_HINT);
        return 1;
    }
    return 0;
}

/* Outputs before the first step: no command yet, the schedule of the parameters set so far. */
static int initial_outputs(Instance *inst, double time, double *values, void *state, void *work) {
    RcSettings s;
    Work *w = (Work *)work;
    double s_h, psi0_ref, s_h_rate;
    (void)state;
    settings_from_values(values, &s);
    if (s.model == RC_MODEL_IDENTIFIED && load_table(inst, w) != 0) return 1;
    if (rc_reference_model(&s, s.model == RC_MODEL_IDENTIFIED ? &w->table : NULL, time, &s_h, &psi0_ref,
                           &s_h_rate) != RC_OK) {
        fmu_log_error(inst, "the gait schedule of the parameters set so far is not valid at t = %g "
                            "(t_start, t_end, s_h_start, s_h_end and the robot parameters must be finite)", time);
        return 1;
    }
    values[VR_U] = 0.0;
    values[VR_S_H] = s_h;
    values[VR_PSI0_REF] = psi0_ref;
    values[VR_SOLVE_TIME] = 0.0;
    values[VR_RESIDUAL] = 0.0;
    values[VR_FALLBACKS] = 0.0;
    values[VR_CONTROL_LOST] = 0.0;
    return 0;
}

static int make_solver(Instance *inst, const double *values, Work *w) {
    RcSettings s;
    RcError err;
    settings_from_values(values, &s);
    memset(&err, 0, sizeof err);
    if (rc_validate(&s, &err) != RC_OK) {
        fmu_log_error(inst, "parameter %s: %s", err.name[0] ? err.name : "(settings)", err.message);
        return 1;
    }
    if (w->solver != NULL && same_settings(&w->settings, &s)) return 0;
    if (s.model == RC_MODEL_IDENTIFIED && load_table(inst, w) != 0) return 1;
    if (w->solver != NULL) rc_solver_free(w->solver);
    w->solver = rc_solver_create_model(&s, s.model == RC_MODEL_IDENTIFIED ? &w->table : NULL, fmu_allocator(inst),
                                       fmu_deallocator(inst), &err);
    if (w->solver == NULL) {
        fmu_log_error(inst, "the controller could not be set up: %s%s%s", err.name[0] ? err.name : "",
                      err.name[0] ? ": " : "", err.message);
        return 1;
    }
    w->settings = s;
    fmu_log(inst, FMI_OK, LOG_EVENTS, "controller set up in %.3g ms (%s model, Riccati grid of %d intervals, "
            "%zu bytes)", 1e3 * rc_solver_setup_time(w->solver),
            s.model == RC_MODEL_IDENTIFIED ? "identified" : "simplified", rc_solver_grid_intervals(w->solver),
            rc_solver_heap_bytes(w->solver));
    return 0;
}

/* ExitInitializationMode: validate (naming the parameter), solve the Riccati equation, fresh state. */
static int exit_initialization(Instance *inst, double time, double *values, void *state, void *work) {
    Work *w = (Work *)work;
    if (make_solver(inst, values, w) != 0) return 1;
    rc_reset(w->solver, (RcState *)state);
    return initial_outputs(inst, time, values, state, work);
}

static int reset(Instance *inst, double time, double *values, void *state, void *work) {
    (void)inst;
    (void)time;
    (void)values;
    (void)work;
    /* the solver is kept (freed or replaced at the next initialization); the
     * state is a fresh one (no solver needed for that) */
    memset(state, 0, sizeof(RcState));
    ((RcState *)state)->magic = RC_STATE_MAGIC;
    ((RcState *)state)->size = (uint32_t)sizeof(RcState);
    return 0;
}

/* After SetFMUstate: the solver must match the restored parameters. */
static int state_restored(Instance *inst, double time, double *values, void *state, void *work, int initialized) {
    (void)time;
    (void)state;
    if (!initialized) return 0; /* made at ExitInitializationMode */
    return make_solver(inst, values, (Work *)work);
}

static int check_state(Instance *inst, const void *state) {
    if (rc_state_check((const RcState *)state) != RC_OK) {
        fmu_log_error(inst, "the controller state is not one of this build");
        return 1;
    }
    return 0;
}

static FmiStatus do_step(Instance *inst, double t, double h, double *values, void *state, void *work) {
    Work *w = (Work *)work;
    RcState *rc = (RcState *)state;
    RcStepOutput out;
    const double x[RC_NX] = {values[VR_THETA], values[VR_PSI0], values[VR_DTHETA], values[VR_DPSI0]};
    FmiStatus status = FMI_OK;
    int result;
    const int64_t warm_events = rc->warm_events;
    (void)h;
    memset(&out, 0, sizeof out);
    result = rc_step(w->solver, rc, t, x, &out);
    if (result == RC_ERROR) {
        fmu_log_error(inst, "controller step at t = %.17g failed", t);
        return FMI_ERROR;
    }
    if (result == RC_DISCARD) {
        /* non-finite measurement: the sample is discarded, the command held */
        fmu_log(inst, FMI_DISCARD, LOG_STATUS_WARNING,
                "measured state (theta, psi0, dtheta, dpsi0) = (%g, %g, %g, %g) at t = %.17g is not finite: "
                "sample discarded, u = %.17g held; the next finite sample continues",
                x[0], x[1], x[2], x[3], t, values[VR_U]);
        status = FMI_DISCARD;
    } else if (out.fallback && out.reason != RC_REASON_HOLD) {
        if (rc_log_fallback(rc->fallbacks))
            fmu_log(inst, FMI_WARNING, LOG_STATUS_WARNING,
                    "NMPC step at t = %.6g s rejected (%s, |F| = %g): NSLQC law used, C/GMRES restarted (event %lld)",
                    t, rc_reason_name(out.reason), out.residual, (long long)rc->fallbacks);
    }
    if (rc->warm_events > warm_events && rc_log_fallback(rc->warm_events))
        /* a warm build's defect correction diverged (rolling_core.h, RC_WARM_GUARD_*): the
         * same event as the Python controller's log, so an importer can tell the two apart */
        fmu_log(inst, FMI_OK, LOG_EVENTS,
                "warm guard at t = %.6g s: the defect correction grew %d updates in a row; plain "
                "Gauss-Newton update (omega = 0) for %g s (event %lld)",
                t, RC_WARM_GUARD_COUNT, RC_WARM_GUARD_HOLD, (long long)rc->warm_events);
    if (isfinite(out.u)) values[VR_U] = out.u; /* the core never commands a non-finite u; held if it did */
    if (isfinite(out.s_h) && isfinite(out.psi0_ref)) {
        values[VR_S_H] = out.s_h;
        values[VR_PSI0_REF] = out.psi0_ref;
    }
    values[VR_SOLVE_TIME] = isfinite(out.solve_time) ? out.solve_time : 0.0;
    /* a non-finite |F| (rejected solution) is not an output value: the last finite one is held */
    if (isfinite(out.residual)) values[VR_RESIDUAL] = out.residual;
    values[VR_FALLBACKS] = (double)rc->fallbacks;
    values[VR_CONTROL_LOST] = out.lost ? 1.0 : 0.0;
    if (out.lost_now) { /* once: latched in the core until Reset / a new initialization */
        fmu_log(inst, FMI_WARNING, LOG_STATUS_WARNING,
                "control lost at t = %.6g s: theta = %.4g rad, dtheta = %.4g rad/s (|theta + %g s * dtheta| or "
                "|theta| >= %.4g rad, the head-fall angle); output control_lost = 1, the controller keeps stepping",
                t, x[0], x[2], RC_LOSS_LOOKAHEAD, RC_LOSS_ANGLE);
        if (status == FMI_OK) status = FMI_WARNING;
    }
    return status;
}

static void free_model(Instance *inst, void *state, void *work) {
    Work *w = (Work *)work;
    (void)inst;
    (void)state;
    if (w->solver != NULL) rc_solver_free(w->solver);
    w->solver = NULL;
}

FMU_LINKAGE const ModelInfo MODEL_INFO = {
    .guid = MODEL_GUID,
    .serial_magic = {'R', 'C', 'N', 'A', 'T', 'V', 'E', '1'},
    .interfaces = MODEL_INTERFACES,
    .n_variables = MODEL_N_VARIABLES,
    .variables = MODEL_VARIABLES,
    .non_finite_inputs_allowed = 1, /* a NaN measurement is the core's to discard */
    .n_states = 0,
    .workspace_bytes = sizeof(Work),
    .state_bytes = sizeof(RcState),
    .check_value = check_value,
    .initial_outputs = initial_outputs,
    .exit_initialization = exit_initialization,
    .reset = reset,
    .state_restored = state_restored,
    .check_state = check_state,
    .do_step = do_step,
    .free_model = free_model,
};
