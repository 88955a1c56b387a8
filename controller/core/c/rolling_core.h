/* rolling_core.h -- the roll controller's step (NSLQC and NMPC by C/GMRES) in plain C99.
 *
 * The one implementation of the controller step (controller/rolling.py's
 * RollingController, and through it the pythonfmu controller FMU, is a ctypes
 * facade over it; the native controller FMU calls it directly):
 * zero-horizon start, C/GMRES update, rejection of non-finite or diverging NMPC
 * solutions, NSLQC fallback limited to fallback_input, restart, hold, counters.
 * The numerics come from the CasADi graphs the Python controller uses, generated
 * to C by controller/core/codegen.py (write_controller_sources(dir, k,
 * n_horizon, kmax, bounded)), which writes into dir: "rc_casadi.c/.h" (the
 * generated CasADi functions, robot parameters p a run-time input),
 * "rc_generated.h" (structural macros, work sizes), "rc_generated.c" (the
 * settings' validation table, the model's constraint messages, the defaults)
 * and copies of rolling_core.c/.h and rc_lean.c/.h (the lean update's geometry
 * table, built from p in rc_solver_create; a no-op in an exact build).
 * Compile rc_casadi.c, rc_generated.c, rolling_core.c and rc_lean.c together
 * (C99; the whole passes -Wall -Wextra -Wpedantic -Werror; generated code
 * only has "unused parameter" silenced); link -lm.
 *
 * Properties:
 * - no globals with state, no malloc: the only heap memory (the Riccati grid,
 *   sized by the schedule) comes from the caller's allocator, given to
 *   rc_solver_create (FMI 2.0 allocateMemory/freeMemory signatures);
 * - RcSettings: every run-time setting (FMU parameters + numerics fixed to the
 *   Python defaults + the robot parameter vector p);
 * - RcSolver: derived from the settings at rc_solver_create (the NSLQC Riccati
 *   solution, solved there in C) plus the scratch memory of the generated
 *   functions; opaque; one per controller instance (not shared between threads);
 * - RcState: everything a step depends on besides its arguments; plain data of
 *   a fixed size for the built N, so an FMU snapshots/serialises it by memcpy.
 *
 * Rule for a non-finite measurement:
 * the sample is DISCARDED.  rc_step returns RC_DISCARD, leaves the state
 * untouched (no counter, no restart, U not advanced) and reports the previous
 * command held (out->u = state->u_last, 0 before any command) with
 * out->fallback = 1, out->reason = RC_REASON_NON_FINITE_STATE.  The next finite
 * sample continues from the last good one.
 *
 * Declared loss of control (numbers: controller/step_rules.py): on a finite measured sample,
 * in either mode, once max(|theta|, |theta + RC_LOSS_LOOKAHEAD * dtheta|) >=
 * RC_LOSS_ANGLE (the head-fall angle pi/2; the lookahead is about one time
 * constant of the passive joint's unstable mode), state->lost is set and
 * state->lost_at records the time; out->lost_now is 1 at that step only,
 * out->lost at every step after.  Latched until rc_reset or rc_start; the
 * step itself goes on as before (NMPC, fallback, restart).
 */
#ifndef ROLLING_CORE_H
#define ROLLING_CORE_H

#include <stddef.h>
#include <stdint.h>

#include "rc_generated.h"
/* rc_generated.h defines (values fixed when the C is generated):
 *   RC_NX          4, state (theta, psi0, dtheta, dpsi0)
 *   RC_NP          robot parameters, model PARAMETERS order (fmu_src/model/snake_model.py)
 *   RC_K           passive joint index of the model
 *   RC_N_HORIZON   NMPC horizon steps N
 *   RC_KMAX        GMRES iterations per update
 *   RC_BOUNDED     1: input bound by the dummy-input method (u_max > 0 required), 0: u_max = 0
 *   RC_NW          unknowns per stage (3 bounded, 1 not), RC_NU = RC_NW * RC_N_HORIZON
 *   RC_RICCATI_SUBSTEPS  fixed RK4 steps per Riccati grid interval
 *   RC_RICCATI_GRID_STEP grid step of S(t) (s), RC_RICCATI_MAX_INTERVALS its bound
 *   RC_NSETTINGS_RULES, RC_NCONSTRAINTS  sizes of the validation tables
 *   the step rules' numbers, written once in controller/step_rules.py (where
 *   they are explained): RC_LOSS_ANGLE, RC_LOSS_LOOKAHEAD (the declared loss),
 *   RC_WARM_GUARD_GROWTH / _COUNT / _HOLD (the warm guard of a "-warm" update:
 *   once |Udot_k - Udot_(k-1)| of consecutive accepted updates grew by more than
 *   RC_WARM_GUARD_GROWTH in RC_WARM_GUARD_COUNT updates in a row, the update runs
 *   with omega = 0 (params RC_PAR_WARM_WEIGHT) for RC_WARM_GUARD_HOLD s; a restart
 *   begins the count afresh), RC_LOGGED_EVENTS / RC_LOG_EVENT_PERIOD (the log
 *   throttle, rc_log_fallback), RC_DUMMY_WEIGHT_TERMINAL / _PAPER
 *   (rc_auto_dummy_weight), and the RC_REASON_* enum (why a step's output is not
 *   the NMPC solution: RC_REASON_NONE, then step_rules.FALLBACK_REASONS in order,
 *   e.g. RC_REASON_NON_FINITE_STATE = 1 for "non-finite-state")
 */

#ifdef __cplusplus
extern "C" {
#endif

#define RC_STATE_MAGIC 0x52435333u /* "RCS3": bump when RcState changes */

enum { RC_NSLQC = 0, RC_NMPC = 1 };

/* RcSettings.model: the model the NSLQC law and its Riccati sweep use.
 * RC_MODEL_SIMPLIFIED: the paper's model (the generated functions of rc_casadi.c);
 * RC_MODEL_IDENTIFIED: a table identified from the multibody robot
 * (fmu_src/multibody/identification.py, RcModelTable below), given to
 * rc_solver_create_model.  NMPC needs the simplified model (its update is
 * generated from it): rc_validate refuses mode = NMPC with model = identified. */
enum { RC_MODEL_SIMPLIFIED = 0, RC_MODEL_IDENTIFIED = 1 };

/* Return codes of rc_step / rc_start / rc_validate. */
enum { RC_OK = 0, RC_DISCARD = 1, RC_ERROR = -1 };

/* Warning bits of RcStepOutput.warnings. */
enum { RC_WARN_BACKWARDS = 1 /* t < t_last: U not advanced (elapsed taken as 0) */ };

/* Run-time settings (names = the controller FMU's parameters, controller/settings.py). */
typedef struct {
    int mode;                 /* RC_NSLQC or RC_NMPC */
    int model;                /* RC_MODEL_SIMPLIFIED or RC_MODEL_IDENTIFIED (NSLQC only) */
    double q_theta, q_psi0, q_dtheta, q_dpsi0; /* Q = diag(...) >= 0 */
    double r;                 /* input weight > 0 */
    double t_start, t_end;    /* schedule interval, t_end > t_start */
    double s_h_start, s_h_end;/* schedule ends, inside [k*l0, 2*pi*r_c] (+-S_H_TOLERANCE, then clamped) */
    double horizon, alpha;    /* T(t) = horizon (1 - exp(-alpha (t - horizon_start))) */
    double zeta;              /* continuation stabilisation > 0 */
    double u_max;             /* 0 = unbounded; > 0 needs a bounded build */
    double terminal_weight;   /* w_T >= 0 */
    int n_horizon, kmax;      /* structural: must equal RC_N_HORIZON, RC_KMAX */
    /* numerics, FMU-fixed to the Python defaults (rc_settings_default) */
    double dummy_weight, fallback_residual, fallback_input, fallback_hold;
    double p[RC_NP];          /* robot parameters, model PARAMETERS order */
} RcSettings;

/* A failed validation or creation: the offending setting's name ("" if none)
 * and a readable message ("q_theta must be >= 0, got -1"). */
typedef struct {
    char name[32];
    char message[256];
} RcError;

/* Whole controller state (plain data, memcpy-able, fixed size). */
typedef struct {
    uint32_t magic;           /* RC_STATE_MAGIC */
    uint32_t size;            /* sizeof(RcState) */
    int32_t started;          /* 0: the next rc_step does the zero-horizon start (t_last invalid) */
    int32_t holding;          /* 1: NSLQC in charge until hold_until */
    double U[RC_NU], Udot[RC_NU];
    double t_last;            /* time of the last accepted (non-discarded) step */
    double horizon_start;     /* T = 0 here */
    double hold_until;
    double u_last;            /* last command output (held for a discarded sample) */
    int64_t steps, fallbacks, fallback_steps;
    double lost_at;           /* time of the step that declared the loss (valid when lost) */
    int32_t lost;             /* 1: loss of control declared (latched until rc_reset / rc_start) */
    int32_t reserved;         /* 0 (padding, so the layout has no hidden bytes) */
    /* the warm guard (RC_WARM builds; untouched otherwise) */
    double warm_until;        /* omega = 0 while t < warm_until (-HUGE_VAL: off) */
    double warm_last;         /* |Udot - Udot_prev| of the last accepted omega = 1 update (0: none) */
    int64_t warm_events;      /* times the guard switched to omega = 0 */
    int32_t warm_growing;     /* consecutive updates in which that grew by RC_WARM_GUARD_GROWTH */
    int32_t warm_reserved;    /* 0 (padding) */
} RcState;

typedef struct {
    double u;                 /* command d2 psi0/dt2 (rad/s2) */
    double s_h, psi0_ref, s_h_rate;
    double residual;          /* |F| of C/GMRES (0 for NSLQC) */
    double gmres_residual;
    double solve_time;        /* s, thread CPU time of the step */
    int fallback;             /* 1: output is not the NMPC solution */
    int reason;               /* RC_REASON_* */
    int warnings;             /* RC_WARN_* bits */
    int lost;                 /* the loss of control is declared (state->lost) */
    int lost_now;             /* 1: declared at this step */
    int warm_guard;           /* 1: this step's update ran with omega = 0 (the warm guard) */
} RcStepOutput;

typedef struct RcSolver RcSolver;

/* The identified model as data: per s_h (strictly ascending) the settled
 * equilibrium roll psi0_d and the continuous-time linearisation about it,
 * dx/dt = A (x - [0, psi0_d, 0, 0]) + B u.  Between points A, B and psi0_d are
 * interpolated linearly in s_h, held at the ends (the rule of
 * fmu_src/multibody/identification.py's interpolate).  Plain data. */
#define RC_MODEL_TABLE_FORMAT "snake-identified-model/1"
#define RC_MODEL_TABLE_MAX_POINTS 256
typedef struct {
    int32_t n;                /* points, 2 .. RC_MODEL_TABLE_MAX_POINTS */
    int32_t reserved;         /* 0 (padding) */
    double s_h[RC_MODEL_TABLE_MAX_POINTS];
    double psi0_d[RC_MODEL_TABLE_MAX_POINTS];
    double A[RC_MODEL_TABLE_MAX_POINTS][RC_NX * RC_NX]; /* column-major */
    double B[RC_MODEL_TABLE_MAX_POINTS][RC_NX];
} RcModelTable;

/* Parse the identification's CSV (identified_model.csv, NUL-terminated text):
 * a first line "# snake-identified-model/1 ...", a header naming the columns
 * (s_h, psi0_d, A11 .. A44 row-major, B1 .. B4 are read; others ignored), one
 * line per s_h.  Then rc_model_table_check.  RC_OK, or RC_ERROR with err filled
 * (wrong format version, missing column, unreadable or non-finite value,
 * too few / too many points, s_h not strictly ascending). */
int rc_model_table_parse(const char *text, RcModelTable *table, RcError *err);
/* n in range, every value finite, s_h strictly ascending: RC_OK or RC_ERROR. */
int rc_model_table_check(const RcModelTable *table, RcError *err);
/* (A column-major, B, psi0_d) at s_h, interpolated as above. */
void rc_model_table_eval(const RcModelTable *table, double s_h, double A[RC_NX * RC_NX], double B[RC_NX],
                         double *psi0_d);
size_t rc_sizeof_model_table(void);

/* FMI 2.0 memory callbacks (calloc-like / free). */
typedef void *(*RcAllocate)(size_t nobj, size_t size);
typedef void (*RcFree)(void *obj);

/* The defaults given at generation (ControllerSettings() unless the builder
 * passed others; n_horizon, kmax the built ones; p the model's defaults).  A
 * bounded build needs u_max > 0: with the plain defaults (u_max = 0) it fails
 * rc_validate until u_max is set. */
void rc_settings_default(RcSettings *s);

/* Same rules as ControllerSettings.validate (one generated table) and the
 * model's constraints(p), plus the structure check (n_horizon, kmax, u_max > 0
 * against the build: the message names the built value).  RC_OK or RC_ERROR
 * with err filled (err may be NULL). */
int rc_validate(const RcSettings *s, RcError *err);

/* Structure check alone (part of rc_validate). */
int rc_check_structure(const RcSettings *s, RcError *err);

/* Schedule reference from the settings alone (valid before rc_solver_create,
 * e.g. in FMI Initialization Mode): s_h(t) (schedule ends clamped onto the
 * valid interval), psi0_d(s_h(t)), and the right derivative of s_h.  RC_ERROR
 * if t or the schedule settings are not finite. */
int rc_reference(const RcSettings *s, double t, double *s_h, double *psi0_ref, double *s_h_rate);
/* The same for either model: psi0_d from the table when s->model = identified
 * (RC_ERROR if the table is NULL then); the table is not read otherwise. */
int rc_reference_model(const RcSettings *s, const RcModelTable *table, double t, double *s_h, double *psi0_ref,
                       double *s_h_rate);

/* Validate, copy the settings, solve the algebraic Riccati equation at t_end
 * and the backward Riccati differential equation over the schedule (fixed-step
 * RK4, grid of RC_RICCATI_GRID_STEP, at most RC_RICCATI_MAX_INTERVALS intervals:
 * a longer schedule gets a coarser grid).  NULL with err filled on failure. */
RcSolver *rc_solver_create(const RcSettings *s, RcAllocate allocate, RcFree release, RcError *err);
/* The same with the identified table (copied: the caller may free it after):
 * needed when s->model = identified (checked by rc_model_table_check), not read
 * otherwise (rc_solver_create(s, ...) = rc_solver_create_model(s, NULL, ...)). */
RcSolver *rc_solver_create_model(const RcSettings *s, const RcModelTable *table, RcAllocate allocate,
                                 RcFree release, RcError *err);
void rc_solver_free(RcSolver *solver);

/* The validated settings with the schedule ends clamped (what the solver uses). */
const RcSettings *rc_solver_settings(const RcSolver *solver);
/* Cost of rc_solver_create: thread CPU time (s), heap bytes, Riccati grid intervals. */
double rc_solver_setup_time(const RcSolver *solver);
size_t rc_solver_heap_bytes(const RcSolver *solver);
int rc_solver_grid_intervals(const RcSolver *solver);

/* Fresh state: counters 0, not started (the next rc_step starts C/GMRES). */
void rc_reset(const RcSolver *solver, RcState *state);

/* Zero-horizon start at (t0, x0) now (RollingController.start): horizon zero at
 * max(t0, t_start), U exact for that zero horizon at x0; counters kept, hold
 * cleared.  RC_ERROR (err filled) for a non-finite t0 or x0. */
int rc_start(RcSolver *solver, RcState *state, double t0, const double x0[RC_NX], RcError *err);

/* One controller step at time t with the measured state x (any sampling: the
 * NMPC advances U by t - t_last).  RC_OK, RC_DISCARD (non-finite x: see the
 * rule above), or RC_ERROR (non-finite t; state untouched, out->u held). */
int rc_step(RcSolver *solver, RcState *state, double t, const double x[RC_NX], RcStepOutput *out);

/* A state copied from another instance / deserialised: RC_OK if its magic and
 * size match this build (then it can be memcpy'd over the live state). */
int rc_state_check(const RcState *state);

/* sizeof(RcSettings), sizeof(RcState): lets a foreign-function caller (ctypes) check its layout. */
size_t rc_sizeof_settings(void);
size_t rc_sizeof_state(void);

/* The dummy weight r_v for a terminal weight (controller/settings.py, auto_dummy_weight):
 * RC_DUMMY_WEIGHT_TERMINAL if terminal_weight > 0, else RC_DUMMY_WEIGHT_PAPER.  The
 * FMU, where dummy_weight is no parameter, sets it so from its terminal_weight. */
double rc_auto_dummy_weight(double terminal_weight);

/* max(|theta|, |theta + RC_LOSS_LOOKAHEAD * dtheta|): the loss is declared once it reaches RC_LOSS_ANGLE. */
double rc_loss_indicator(const double x[RC_NX]);

/* The warm guard's numbers {RC_WARM_GUARD_GROWTH, RC_WARM_GUARD_COUNT, RC_WARM_GUARD_HOLD},
 * for a caller without the header (the tests hold them equal to Python's). */
void rc_warm_guard_rule(double rule[3]);

/* "non-finite-state", ... (NULL for RC_REASON_NONE or unknown). */
const char *rc_reason_name(int reason);

/* The one log throttle of fallback and warm-guard events (every front end): 1 for
 * events 1..RC_LOGGED_EVENTS, then for every RC_LOG_EVENT_PERIOD-th; 0 otherwise. */
int rc_log_fallback(int64_t count);

/* -- pieces, exposed for tests and diagnostics -------------------------------- */

/* The update's terminal input at t for this state (RollingController.terminal_input):
 * vec of the faded (1 - T/T_f) S(t + T) and its rate (2 x 16, RC_NTERMINAL); zero
 * without a terminal cost. */
void rc_terminal_input(RcSolver *solver, const RcState *state, double t, double terminal[RC_NTERMINAL]);
/* NSLQC Riccati solution S(t) and dS/dt (4x4 column-major; held outside the schedule). */
void rc_riccati(const RcSolver *solver, double t, double S[RC_NX * RC_NX], double dS[RC_NX * RC_NX]);
/* NSLQC law u = -B' S (x - x_d) / r at t (unlimited). */
double rc_nslqc_law(RcSolver *solver, double t, const double x[RC_NX]);

/* Stabilising solution of A'S + S A - S B B' S / r + Q = 0 (n = 4, single input)
 * by the matrix sign function of the Hamiltonian plus Newton-Kleinman refinement,
 * dense LU by hand (no LAPACK).  Returns iterations used, or -1 if it failed. */
int rc_care(const double A[RC_NX * RC_NX], const double B[RC_NX], const double Q[RC_NX * RC_NX],
            double r, double S[RC_NX * RC_NX]);

#ifdef __cplusplus
}
#endif

#endif /* ROLLING_CORE_H */
