/* rolling_core.c -- see rolling_core.h.
 *
 * Hand-written here: the step (the only implementation: controller/rolling.py
 * is a facade; tests/oracle/rolling_reference.py, the former Python step, holds
 * it equal in tests/test_rolling_core.py), the Riccati grid loop and its cubic
 * Hermite interpolation (scipy's CubicHermiteSpline formulas), the faded
 * terminal matrix (the terminal fade), the bounded zero-horizon
 * Newton (cgmres.zero_horizon_solution), a small CARE solver (no LAPACK in
 * a dependency-free FMU), and for model = identified the table's parser,
 * interpolation and Riccati sweep (run-time data: see identified_interval).  Everything model-dependent is generated C
 * (rc_casadi.c) from the CasADi graphs the Python controller uses.
 */
#include "fmu_platform.h" /* first (feature-test macros): fmu_thread_cpu_time */

#include "rolling_core.h"
#include "rc_lean.h"

#include <float.h>
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

/* rc_generated.c */
void rc_runtime_vector(const RcSettings *s, double horizon_start, double *par);

#define NX RC_NX
#define NXX (RC_NX * RC_NX)

typedef int (*RcGenerated)(const casadi_real **arg, casadi_real **res, casadi_int *iw, casadi_real *w, int mem);

struct RcSolver {
    RcSettings s;             /* validated, schedule ends clamped */
    RcAllocate allocate;
    RcFree release;
    double par[RC_NPAR];      /* the update's run-time settings vector */
    /* Riccati solution on an ascending time grid knot[0..n] (knot[n] = t_end) */
    int n_intervals;
    double *knot;             /* n + 1 */
    double *S;                /* 16 (n + 1), column-major vec per knot */
    double *dS;               /* 16 (n + 1), dS/dt per knot */
    double S_f[NXX], S_start[NXX];
    double setup_time;
    size_t heap_bytes;
    double terminal[RC_NTERMINAL];
    /* s.model = identified: the table the NSLQC law and its sweep use (a copy) */
    RcModelTable model_table;
    /* lean update (RC_LEAN): geometry table for p, the update's geometry input */
    RcLeanTable table;
    double geometry[RC_LEAN ? 2 * RC_NG * (RC_N_HORIZON + 1) : 1];
    /* scratch of the generated functions */
    const casadi_real *arg[RC_SZ_ARG_MAX];
    casadi_real *res[RC_SZ_RES_MAX];
    casadi_int iw[RC_SZ_IW_MAX];
    casadi_real w[RC_SZ_W_MAX];
};

/* -- small helpers ---------------------------------------------------------- */

static double thread_cpu_time(void) { return fmu_thread_cpu_time(); } /* per platform: fmu_platform.h */

static void set_error(RcError *err, const char *name, const char *fmt, double a, double b) {
    if (err == NULL) return;
    snprintf(err->name, sizeof err->name, "%s", name);
    snprintf(err->message, sizeof err->message, fmt, a, b);
}

static int all_finite(const double *v, int n) {
    int i;
    for (i = 0; i < n; ++i)
        if (!isfinite(v[i])) return 0;
    return 1;
}

static double clamp(double v, double lo, double hi) { return v < lo ? lo : (v > hi ? hi : v); }

/* Generated-function call with caller scratch: 0 on success. */
static int call(RcGenerated f, const casadi_real **arg, casadi_real **res, casadi_int *iw, casadi_real *w) {
    return f(arg, res, iw, w, 0);
}

/* s_h(t) and its right derivative (controller/schedule.py GaitSchedule). */
static double schedule_s_h(const RcSettings *s, double t) {
    double frac = clamp((t - s->t_start) / (s->t_end - s->t_start), 0.0, 1.0);
    return s->s_h_start + (s->s_h_end - s->s_h_start) * frac;
}

static double schedule_rate(const RcSettings *s, double t) {
    return (s->t_start <= t && t < s->t_end) ? (s->s_h_end - s->s_h_start) / (s->t_end - s->t_start) : 0.0;
}

static int s_h_range(const double *p, double range[2]) {
    const casadi_real *arg[RC_S_H_RANGE_SZ_ARG];
    casadi_real *res[RC_S_H_RANGE_SZ_RES];
    casadi_int iw[RC_S_H_RANGE_SZ_IW];
    casadi_real w[RC_S_H_RANGE_SZ_W];
    arg[0] = p;
    res[0] = range;
    return call(rc_s_h_range, arg, res, iw, w);
}

static double psi0_ref_of(double s_h, const double *p) {
    const casadi_real *arg[RC_PSI0_REF_SZ_ARG];
    casadi_real *res[RC_PSI0_REF_SZ_RES];
    casadi_int iw[RC_PSI0_REF_SZ_IW];
    casadi_real w[RC_PSI0_REF_SZ_W];
    double psi = NAN;
    arg[0] = &s_h;
    arg[1] = p;
    res[0] = &psi;
    if (call(rc_psi0_ref, arg, res, iw, w)) return NAN;
    return psi;
}

/* -- settings --------------------------------------------------------------- */

size_t rc_sizeof_settings(void) { return sizeof(RcSettings); }
size_t rc_sizeof_state(void) { return sizeof(RcState); }

const char *rc_reason_name(int reason) {
    return (reason > 0 && reason < RC_NREASONS) ? rc_reason_names[reason] : NULL;
}

int rc_log_fallback(int64_t count) { return count <= RC_LOGGED_EVENTS || count % RC_LOG_EVENT_PERIOD == 0; }

double rc_auto_dummy_weight(double terminal_weight) {
    return terminal_weight > 0 ? RC_DUMMY_WEIGHT_TERMINAL : RC_DUMMY_WEIGHT_PAPER;
}

double rc_loss_indicator(const double x[NX]) {
    double a = fabs(x[0]), b = fabs(x[0] + RC_LOSS_LOOKAHEAD * x[2]);
    return a > b ? a : b;
}

void rc_warm_guard_rule(double rule[3]) {
    rule[0] = RC_WARM_GUARD_GROWTH;
    rule[1] = RC_WARM_GUARD_COUNT;
    rule[2] = RC_WARM_GUARD_HOLD;
}

int rc_check_structure(const RcSettings *s, RcError *err) {
    if (s->n_horizon != RC_N_HORIZON) {
        set_error(err, "n_horizon", "n_horizon = %.0f is not the built value %.0f (structural: rebuild the "
                  "controller for another N)", (double)s->n_horizon, (double)RC_N_HORIZON);
        return RC_ERROR;
    }
    if (s->kmax != RC_KMAX) {
        set_error(err, "kmax", "kmax = %.0f is not the built value %.0f (structural: rebuild the controller "
                  "for another kmax)", (double)s->kmax, (double)RC_KMAX);
        return RC_ERROR;
    }
    if ((s->u_max > 0) != (RC_BOUNDED != 0)) {
        set_error(err, "u_max", RC_BOUNDED ? "u_max = %g: this controller was built bounded (u_max > 0 "
                  "required%.0s)" : "u_max = %g: this controller was built unbounded (u_max = 0 required%.0s)",
                  s->u_max, 0.0);
        return RC_ERROR;
    }
    return RC_OK;
}

int rc_validate(const RcSettings *s, RcError *err) {
    int i;
    double c[RC_NCONSTRAINTS], range[2];
    if (s->mode != RC_NSLQC && s->mode != RC_NMPC) {
        set_error(err, "mode", "mode must be 0/'nslqc' or 1/'nmpc', got %.0f%.0s", (double)s->mode, 0.0);
        return RC_ERROR;
    }
    if (s->model != RC_MODEL_SIMPLIFIED && s->model != RC_MODEL_IDENTIFIED) {
        set_error(err, "model", "model must be 0/'simplified' or 1/'identified', got %.0f%.0s", (double)s->model, 0.0);
        return RC_ERROR;
    }
    if (s->model == RC_MODEL_IDENTIFIED && s->mode == RC_NMPC) {
        /* the NMPC update is generated C of the simplified model's graph (rc_update) */
        set_error(err, "model", "model = 1 (identified) works with mode = 0 (NSLQC) only: NMPC (mode = %.0f) "
                  "needs the simplified model (model = 0), its update is generated from it%.0s", (double)s->mode, 0.0);
        return RC_ERROR;
    }
    for (i = 0; i < RC_NSETTINGS_RULES; ++i) {
        const RcSettingRule *rule = &rc_setting_rules[i];
        const char *field = (const char *)s + rule->offset;
        double v = rule->is_int ? (double)*(const int *)(const void *)field : *(const double *)(const void *)field;
        double other = 0.0;
        int ok;
        char expectation[96];
        switch (rule->kind) {
        case RC_RULE_GE: case RC_RULE_INT_GE: ok = v >= rule->bound; break;
        case RC_RULE_GT: ok = v > rule->bound; break;
        case RC_RULE_GT_SETTING:
            other = *(const double *)(const void *)((const char *)s + rule->bound_offset);
            ok = v > other;
            break;
        default: ok = 1; break; /* RC_RULE_FINITE */
        }
        if (!isfinite(v) || !ok) {
            snprintf(expectation, sizeof expectation, rule->expectation, other);
            if (err != NULL) {
                snprintf(err->name, sizeof err->name, "%s", rule->name);
                snprintf(err->message, sizeof err->message, "%s must be %s, got %.16g", rule->name, expectation, v);
            }
            return RC_ERROR;
        }
    }
    {
        const casadi_real *arg[RC_CONSTRAINTS_SZ_ARG];
        casadi_real *res[RC_CONSTRAINTS_SZ_RES];
        casadi_int iw[RC_CONSTRAINTS_SZ_IW];
        casadi_real w[RC_CONSTRAINTS_SZ_W];
        arg[0] = s->p;
        res[0] = c;
        if (call(rc_constraints, arg, res, iw, w)) {
            set_error(err, "", "model constraints could not be evaluated%.0s%.0s", 0.0, 0.0);
            return RC_ERROR;
        }
        for (i = 0; i < RC_NCONSTRAINTS; ++i) {
            if (!(c[i] > 0)) {
                if (err != NULL) {
                    snprintf(err->name, sizeof err->name, "%s", rc_constraint_names[i]);
                    snprintf(err->message, sizeof err->message, "invalid robot parameters: %s",
                             rc_constraint_messages[i]);
                }
                return RC_ERROR;
            }
        }
    }
    if (s_h_range(s->p, range)) return RC_ERROR;
    for (i = 0; i < 2; ++i) {
        const char *name = i == 0 ? "s_h_start" : "s_h_end";
        double v = i == 0 ? s->s_h_start : s->s_h_end;
        if (!(isfinite(v) && range[0] - RC_S_H_TOLERANCE <= v && v <= range[1] + RC_S_H_TOLERANCE)) {
            if (err != NULL) {
                snprintf(err->name, sizeof err->name, "%s", name);
                snprintf(err->message, sizeof err->message, "%s must be inside the valid interval [k*l0, 2*pi*r_c]"
                         " = [%.6g, %.6g] m, got %.16g", name, range[0], range[1], v);
            }
            return RC_ERROR;
        }
    }
    return rc_check_structure(s, err);
}

/* Schedule ends clamped onto the valid interval (ControllerSettings.resolved). */
static void clamp_schedule(RcSettings *s) {
    double range[2];
    if (s_h_range(s->p, range) == 0 && isfinite(range[0]) && isfinite(range[1])) {
        s->s_h_start = clamp(s->s_h_start, range[0], range[1]);
        s->s_h_end = clamp(s->s_h_end, range[0], range[1]);
    }
}

int rc_reference(const RcSettings *settings, double t, double *s_h, double *psi0_ref, double *s_h_rate) {
    return rc_reference_model(settings, NULL, t, s_h, psi0_ref, s_h_rate);
}

int rc_reference_model(const RcSettings *settings, const RcModelTable *table, double t, double *s_h,
                       double *psi0_ref, double *s_h_rate) {
    RcSettings s = *settings;
    double sh;
    if (!(isfinite(t) && isfinite(s.t_start) && isfinite(s.t_end) && s.t_end > s.t_start &&
          isfinite(s.s_h_start) && isfinite(s.s_h_end)))
        return RC_ERROR;
    if (s.model == RC_MODEL_IDENTIFIED && table == NULL) return RC_ERROR;
    clamp_schedule(&s);
    sh = schedule_s_h(&s, t);
    if (s_h) *s_h = sh;
    if (psi0_ref) {
        if (s.model == RC_MODEL_IDENTIFIED) {
            double A[NXX], B[NX];
            rc_model_table_eval(table, sh, A, B, psi0_ref);
        } else {
            *psi0_ref = psi0_ref_of(sh, s.p);
        }
    }
    if (s_h_rate) *s_h_rate = schedule_rate(&s, t);
    return (psi0_ref && !isfinite(*psi0_ref)) ? RC_ERROR : RC_OK;
}

/* -- dense linear algebra (n <= 16), column-major --------------------------------- */

/* LU with partial pivoting in place; 0 on success, -1 if singular. */
static int lu_factor(double *a, int n, int *piv) {
    int i, j, k;
    for (k = 0; k < n; ++k) {
        int p = k;
        double best = fabs(a[k + k * n]);
        for (i = k + 1; i < n; ++i)
            if (fabs(a[i + k * n]) > best) { best = fabs(a[i + k * n]); p = i; }
        if (!(best > 0)) return -1;
        piv[k] = p;
        if (p != k)
            for (j = 0; j < n; ++j) { double tmp = a[k + j * n]; a[k + j * n] = a[p + j * n]; a[p + j * n] = tmp; }
        for (i = k + 1; i < n; ++i) {
            a[i + k * n] /= a[k + k * n];
            for (j = k + 1; j < n; ++j) a[i + j * n] -= a[i + k * n] * a[k + j * n];
        }
    }
    return 0;
}

/* Solve with the factors for m right-hand sides b (n x m, overwritten). */
static void lu_solve(const double *lu, int n, const int *piv, double *b, int m) {
    int i, j, c;
    for (c = 0; c < m; ++c) {
        double *x = b + c * n;
        for (i = 0; i < n; ++i)
            if (piv[i] != i) { double tmp = x[i]; x[i] = x[piv[i]]; x[piv[i]] = tmp; }
        for (i = 0; i < n; ++i)
            for (j = 0; j < i; ++j) x[i] -= lu[i + j * n] * x[j];
        for (i = n - 1; i >= 0; --i) {
            for (j = i + 1; j < n; ++j) x[i] -= lu[i + j * n] * x[j];
            x[i] /= lu[i + i * n];
        }
    }
}

static double norm1(const double *a, int n) {
    double best = 0;
    int i, j;
    for (j = 0; j < n; ++j) {
        double sum = 0;
        for (i = 0; i < n; ++i) sum += fabs(a[i + j * n]);
        if (sum > best) best = sum;
    }
    return best;
}

/* Relative residual of A'S + S A - S B B' S / r + Q. */
static double care_residual(const double *A, const double *B, const double *Q, double r, const double *S) {
    double R[NXX], SB[NX], scale = norm1(Q, NX) + 1e-300;
    int i, j, k;
    for (i = 0; i < NX; ++i) {
        SB[i] = 0;
        for (k = 0; k < NX; ++k) SB[i] += S[i + k * NX] * B[k];
    }
    for (i = 0; i < NX; ++i)
        for (j = 0; j < NX; ++j) {
            double v = Q[i + j * NX] - SB[i] * SB[j] / r;
            for (k = 0; k < NX; ++k) v += A[k + i * NX] * S[k + j * NX] + S[i + k * NX] * A[k + j * NX];
            R[i + j * NX] = v;
        }
    return norm1(R, NX) / scale;
}

int rc_care(const double A[NXX], const double B[NX], const double Q[NXX], double r, double S[NXX]) {
    /* 1. Matrix sign function of the Hamiltonian H = [A, -B B'/r; -Q, -A'] by the
     *    scaled Newton iteration Z <- (c Z + (c Z)^-1) / 2, c = |det Z|^(-1/n);
     *    S from the stable invariant subspace: [W12; W22 + I] S = -[W11 + I; W21]
     *    (least squares by the normal equations, refined below). */
    enum { N2 = 2 * NX };
    double Z[N2 * N2], Zinv[N2 * N2], M[NX * NX], rhs[NX * NX];
    double L[NXX * NXX], vecS[NXX], Ac[NXX], K[NX];
    int piv[NXX], i, j, k, it, iterations = 0;
    for (j = 0; j < NX; ++j)
        for (i = 0; i < NX; ++i) {
            Z[i + j * N2] = A[i + j * NX];
            Z[i + (j + NX) * N2] = -B[i] * B[j] / r;
            Z[(i + NX) + j * N2] = -Q[i + j * NX];
            Z[(i + NX) + (j + NX) * N2] = -A[j + i * NX];
        }
    for (it = 0; it < 100; ++it) {
        double det = 1, c, change = 0, size;
        memcpy(Zinv, Z, sizeof Z);
        if (lu_factor(Zinv, N2, piv)) return -1;
        for (i = 0; i < N2; ++i) det *= fabs(Zinv[i + i * N2]);
        /* |det|^(-1/n) via logs (the product can overflow) */
        {
            double logdet = 0;
            for (i = 0; i < N2; ++i) logdet += log(fabs(Zinv[i + i * N2]));
            c = exp(-logdet / N2);
        }
        (void)det;
        {
            double inv[N2 * N2];
            memset(inv, 0, sizeof inv);
            for (i = 0; i < N2; ++i) inv[i + i * N2] = 1;
            lu_solve(Zinv, N2, piv, inv, N2);
            size = 0;
            for (i = 0; i < N2 * N2; ++i) {
                double next = 0.5 * (c * Z[i] + inv[i] / c);
                change += fabs(next - Z[i]);
                size += fabs(next);
                Z[i] = next;
            }
        }
        ++iterations;
        if (change <= 1e-13 * size) break;
    }
    /* normal equations (W12' W12 + (W22+I)'(W22+I)) S = -(W12'(W11+I) + (W22+I)' W21) */
    for (i = 0; i < NX; ++i)
        for (j = 0; j < NX; ++j) {
            double m = 0, b = 0;
            for (k = 0; k < NX; ++k) {
                double w12_ki = Z[k + (i + NX) * N2], w22_ki = Z[(k + NX) + (i + NX) * N2] + (k == i);
                double w12_kj = Z[k + (j + NX) * N2], w22_kj = Z[(k + NX) + (j + NX) * N2] + (k == j);
                double w11_kj = Z[k + j * N2] + (k == j), w21_kj = Z[(k + NX) + j * N2];
                m += w12_ki * w12_kj + w22_ki * w22_kj;
                b += w12_ki * w11_kj + w22_ki * w21_kj;
            }
            M[i + j * NX] = m;
            rhs[i + j * NX] = -b;
        }
    if (lu_factor(M, NX, piv)) return -1;
    lu_solve(M, NX, piv, rhs, NX);
    for (i = 0; i < NX; ++i)
        for (j = 0; j < NX; ++j) S[i + j * NX] = 0.5 * (rhs[i + j * NX] + rhs[j + i * NX]);
    /* 2. Newton-Kleinman refinement to machine precision: K = B'S/r, Ac = A - B K,
     *    Ac' S + S Ac = -(Q + r K'K) as a 16 x 16 system (vec, column-major). */
    for (it = 0; it < 20; ++it) {
        double change = 0, size = 0;
        for (j = 0; j < NX; ++j) {
            K[j] = 0;
            for (k = 0; k < NX; ++k) K[j] += B[k] * S[k + j * NX];
            K[j] /= r;
        }
        for (i = 0; i < NX; ++i)
            for (j = 0; j < NX; ++j) Ac[i + j * NX] = A[i + j * NX] - B[i] * K[j];
        memset(L, 0, sizeof L);
        /* row (i, j) -> i + 4 j; column (k, l) -> k + 4 l:
         * (Ac' S)_{ij} = sum_k Ac_{ki} S_{kj};  (S Ac)_{ij} = sum_l S_{il} Ac_{lj} */
        for (i = 0; i < NX; ++i)
            for (j = 0; j < NX; ++j) {
                for (k = 0; k < NX; ++k) {
                    L[(i + NX * j) + NXX * (k + NX * j)] += Ac[k + i * NX];
                    L[(i + NX * j) + NXX * (i + NX * k)] += Ac[k + j * NX];
                }
                vecS[i + NX * j] = -(Q[i + j * NX] + r * K[i] * K[j]);
            }
        if (lu_factor(L, NXX, piv)) return -1;
        lu_solve(L, NXX, piv, vecS, 1);
        for (i = 0; i < NX; ++i)
            for (j = 0; j < NX; ++j) {
                double next = 0.5 * (vecS[i + NX * j] + vecS[j + NX * i]);
                change += fabs(next - S[i + j * NX]);
                size += fabs(next);
                S[i + j * NX] = next;
            }
        ++iterations;
        if (change <= 4 * DBL_EPSILON * size) break;
    }
    if (!all_finite(S, NXX) || !(care_residual(A, B, Q, r, S) < 1e-8)) return -1;
    return iterations;
}

/* -- Riccati solution ----------------------------------------------------------- */

static int lq_terms(RcSolver *sv, double s_h, double A[NXX], double B[NX], double *psi) {
    if (sv->s.model == RC_MODEL_IDENTIFIED) {
        rc_model_table_eval(&sv->model_table, s_h, A, B, psi);
        return 0;
    }
    sv->arg[0] = &s_h;
    sv->arg[1] = sv->s.p;
    sv->res[0] = A;
    sv->res[1] = B;
    sv->res[2] = psi;
    return call(rc_lq_terms, sv->arg, sv->res, sv->iw, sv->w);
}

/* dS/dt = -(S A + A' S - S B B' S / r + Q), symmetrised (nslqc.riccati_functions' rate). */
static void riccati_rate_of(const double A[NXX], const double B[NX], const double S[NXX], const double q[NX],
                            double r, double rate[NXX]) {
    double SB[NX], raw[NXX];
    int i, j, k;
    for (i = 0; i < NX; ++i) {
        SB[i] = 0;
        for (k = 0; k < NX; ++k) SB[i] += S[i + k * NX] * B[k];
    }
    for (i = 0; i < NX; ++i)
        for (j = 0; j < NX; ++j) {
            double v = SB[i] * SB[j] / r - (i == j ? q[i] : 0.0);
            for (k = 0; k < NX; ++k) v -= S[i + k * NX] * A[k + j * NX] + A[k + i * NX] * S[k + j * NX];
            raw[i + j * NX] = v;
        }
    for (i = 0; i < NX; ++i)
        for (j = 0; j < NX; ++j) rate[i + j * NX] = 0.5 * (raw[i + j * NX] + raw[j + i * NX]);
}

static void identified_rate(const RcSolver *sv, double t, const double S[NXX], const double q[NX], double rate[NXX]) {
    double A[NXX], B[NX], psi;
    rc_model_table_eval(&sv->model_table, schedule_s_h(&sv->s, t), A, B, &psi);
    riccati_rate_of(A, B, S, q, sv->s.r, rate);
}

/* One grid interval of the sweep on the identified table, S(t0) -> S(t0 - h):
 * RC_RICCATI_SUBSTEPS classical RK4 steps backward, as rc_riccati_interval does for
 * the simplified model.  Hand-written because the table is run-time data (a file
 * read at initialisation): the generated sweep is the simplified model's CasADi
 * graph, fixed when the C is generated; the table's A, B are cheap to interpolate,
 * so the sweep needs no generated code. */
static void identified_interval(const RcSolver *sv, const double S0[NXX], double t0, double h, const double q[NX],
                                double S1[NXX], double rate1[NXX]) {
    double y[NXX], k1[NXX], k2[NXX], k3[NXX], k4[NXX], tmp[NXX], k = h / RC_RICCATI_SUBSTEPS;
    int j, e;
    memcpy(y, S0, sizeof y);
    for (j = 0; j < RC_RICCATI_SUBSTEPS; ++j) {
        double ta = t0 - j * k, tm = t0 - (j + 0.5) * k, tb = t0 - (j + 1) * k;
        /* d/dtau S = -dS/dt in reversed time tau = t0 - t */
        identified_rate(sv, ta, y, q, k1);
        for (e = 0; e < NXX; ++e) tmp[e] = y[e] - 0.5 * k * k1[e];
        identified_rate(sv, tm, tmp, q, k2);
        for (e = 0; e < NXX; ++e) tmp[e] = y[e] - 0.5 * k * k2[e];
        identified_rate(sv, tm, tmp, q, k3);
        for (e = 0; e < NXX; ++e) tmp[e] = y[e] - k * k3[e];
        identified_rate(sv, tb, tmp, q, k4);
        for (e = 0; e < NXX; ++e) y[e] -= (k / 6) * (k1[e] + 2 * k2[e] + 2 * k3[e] + k4[e]);
    }
    memcpy(S1, y, sizeof y);
    identified_rate(sv, t0 - h, y, q, rate1);
}

static int solve_riccati(RcSolver *sv, RcError *err) {
    const RcSettings *s = &sv->s;
    double A[NXX], B[NX], Q[NXX], psi, sched[4], q[NX], duration = s->t_end - s->t_start, step, cur[NXX], rate[NXX];
    int n, i, j;
    size_t bytes;
    memset(Q, 0, sizeof Q);
    q[0] = s->q_theta; q[1] = s->q_psi0; q[2] = s->q_dtheta; q[3] = s->q_dpsi0;
    for (i = 0; i < NX; ++i) Q[i + i * NX] = q[i];
    sched[0] = s->t_start; sched[1] = s->t_end; sched[2] = s->s_h_start; sched[3] = s->s_h_end;
    if (lq_terms(sv, schedule_s_h(s, s->t_end), A, B, &psi) || rc_care(A, B, Q, s->r, sv->S_f) < 0) {
        set_error(err, "", "the algebraic Riccati equation at t_end has no stabilising solution for these "
                  "weights and robot parameters%.0s%.0s", 0.0, 0.0);
        return RC_ERROR;
    }
    {
        double cells = ceil(duration / RC_RICCATI_GRID_STEP);
        n = cells < 1 ? 1 : (cells > RC_RICCATI_MAX_INTERVALS ? RC_RICCATI_MAX_INTERVALS : (int)cells);
    }
    bytes = (size_t)(n + 1) * (1 + 2 * NXX) * sizeof(double);
    sv->knot = (double *)sv->allocate((size_t)(n + 1) * (1 + 2 * NXX), sizeof(double));
    if (sv->knot == NULL) {
        set_error(err, "", "out of memory for the Riccati grid (%.0f bytes)%.0s", (double)bytes, 0.0);
        return RC_ERROR;
    }
    sv->heap_bytes += bytes;
    sv->S = sv->knot + (n + 1);
    sv->dS = sv->S + (size_t)(n + 1) * NXX;
    sv->n_intervals = n;
    /* reversed time tau_i = i * (duration / n) (numpy.linspace), knot n - i = t_end - tau_i */
    step = duration / n;
    memcpy(cur, sv->S_f, sizeof cur);
    if (s->model == RC_MODEL_IDENTIFIED) {
        identified_rate(sv, s->t_end, cur, q, rate);
    } else {
        sv->arg[0] = &sv->s.t_end; sv->arg[1] = cur; sv->arg[2] = sched; sv->arg[3] = q; sv->arg[4] = &sv->s.r;
        sv->arg[5] = s->p;
        sv->res[0] = rate;
        if (call(rc_riccati_rate, sv->arg, sv->res, sv->iw, sv->w)) return RC_ERROR;
    }
    sv->knot[n] = s->t_end;
    memcpy(sv->S + (size_t)n * NXX, cur, sizeof cur);
    memcpy(sv->dS + (size_t)n * NXX, rate, sizeof rate);
    for (i = 0; i < n; ++i) {
        double tau_next = i + 1 == n ? duration : (double)(i + 1) * step;
        double t0 = s->t_end - (double)i * step, t1 = s->t_end - tau_next, h = t0 - t1;
        double *S_next = sv->S + (size_t)(n - i - 1) * NXX, *dS_next = sv->dS + (size_t)(n - i - 1) * NXX;
        int failed = 0;
        if (s->model == RC_MODEL_IDENTIFIED) {
            identified_interval(sv, sv->S + (size_t)(n - i) * NXX, t0, h, q, S_next, dS_next);
        } else {
            sv->arg[0] = sv->S + (size_t)(n - i) * NXX; sv->arg[1] = &t0; sv->arg[2] = &h; sv->arg[3] = sched;
            sv->arg[4] = q; sv->arg[5] = &sv->s.r; sv->arg[6] = s->p;
            sv->res[0] = S_next; sv->res[1] = dS_next;
            failed = call(rc_riccati_interval, sv->arg, sv->res, sv->iw, sv->w);
        }
        if (failed || !all_finite(S_next, NXX)) {
            set_error(err, "", "the Riccati sweep diverged at t = %.6g s%.0s", t1, 0.0);
            return RC_ERROR;
        }
        sv->knot[n - i - 1] = t1;
    }
    for (i = 0; i < NX; ++i)
        for (j = 0; j < NX; ++j) sv->S_start[i + j * NX] = 0.5 * (sv->S[i + j * NX] + sv->S[j + i * NX]);
    return RC_OK;
}

/* Interval j (knot[j] <= t < knot[j+1]) and h = t - knot[j]; -1 / -2 for the
 * held values after t_end / before t_start (RiccatiSolution.piece). */
static int riccati_piece(const RcSolver *sv, double t, double *h) {
    int lo = 0, hi = sv->n_intervals; /* bisect_right(knots, t) - 1, clamped to [0, n - 1] */
    if (t >= sv->s.t_end) return -1;
    if (t < sv->s.t_start) return -2;
    while (lo < hi) {
        int mid = (lo + hi) / 2;
        if (t < sv->knot[mid]) hi = mid; else lo = mid + 1;
    }
    lo -= 1;
    if (lo < 0) lo = 0;
    if (lo > sv->n_intervals - 1) lo = sv->n_intervals - 1;
    *h = t - sv->knot[lo];
    return lo;
}

/* Power-basis cubic of entry e on interval j (scipy CubicHermiteSpline): c[0] h^3 + ... + c[3]. */
static void hermite_coefficients(const RcSolver *sv, int j, int e, double c[4]) {
    double dx = sv->knot[j + 1] - sv->knot[j];
    double y0 = sv->S[(size_t)j * NXX + e], y1 = sv->S[(size_t)(j + 1) * NXX + e];
    double d0 = sv->dS[(size_t)j * NXX + e], d1 = sv->dS[(size_t)(j + 1) * NXX + e];
    double slope = (y1 - y0) / dx, t = (d0 + d1 - 2 * slope) / dx;
    c[0] = t / dx;
    c[1] = (slope - d0) / dx - t;
    c[2] = d0;
    c[3] = y0;
}

/* vec S(t) and its rate by weights (w0 on the cubic, w1 on its slope): out0 = sum_k w0[k] c[k]. */
static void riccati_weighted(const RcSolver *sv, double t, const double w0[4], const double w1[4],
                             double out0[NXX], double out1[NXX], int held_by_weight) {
    double h = 0;
    int j = riccati_piece(sv, t, &h), e, k;
    (void)held_by_weight;
    for (e = 0; e < NXX; ++e) {
        double c[4] = {0, 0, 0, 0};
        if (j == -1) c[3] = sv->S_f[e];
        else if (j == -2) c[3] = sv->S_start[e];
        else hermite_coefficients(sv, j, e, c);
        out0[e] = 0;
        if (out1) out1[e] = 0;
        for (k = 0; k < 4; ++k) {
            out0[e] += w0[k] * c[k];
            if (out1) out1[e] += w1[k] * c[k];
        }
    }
}

void rc_riccati(const RcSolver *sv, double t, double S[NXX], double dS[NXX]) {
    double h = 0, w0[4], w1[4];
    int j = riccati_piece(sv, t, &h);
    if (t <= sv->s.t_start && j != -1) j = -2; /* RiccatiSolution.S: t <= t_start -> S_start */
    if (j < 0) {
        memcpy(S, j == -1 ? sv->S_f : sv->S_start, sizeof(double) * NXX);
        if (dS) memset(dS, 0, sizeof(double) * NXX);
        return;
    }
    w0[0] = h * h * h; w0[1] = h * h; w0[2] = h; w0[3] = 1;
    w1[0] = 3 * h * h; w1[1] = 2 * h; w1[2] = 1; w1[3] = 0;
    riccati_weighted(sv, t, w0, w1, S, dS, 0);
}

double rc_nslqc_law(RcSolver *sv, double t, const double x[NX]) {
    double A[NXX], B[NX], psi, S[NXX], xbar[NX], u = 0;
    int i, j;
    if (lq_terms(sv, schedule_s_h(&sv->s, t), A, B, &psi)) return NAN;
    rc_riccati(sv, t, S, NULL);
    for (i = 0; i < NX; ++i) xbar[i] = x[i];
    xbar[1] -= psi;
    for (j = 0; j < NX; ++j) {
        double K = 0;
        for (i = 0; i < NX; ++i) K += B[i] * S[i + j * NX];
        u -= (K / sv->s.r) * xbar[j];
    }
    return u;
}

/* -- solver ----------------------------------------------------------------------- */

RcSolver *rc_solver_create(const RcSettings *settings, RcAllocate allocate, RcFree release, RcError *err) {
    return rc_solver_create_model(settings, NULL, allocate, release, err);
}

RcSolver *rc_solver_create_model(const RcSettings *settings, const RcModelTable *table, RcAllocate allocate,
                                 RcFree release, RcError *err) {
    RcSolver *sv;
    double started = thread_cpu_time();
    if (err) { err->name[0] = 0; err->message[0] = 0; }
    if (allocate == NULL || release == NULL) {
        set_error(err, "", "rc_solver_create needs allocate and free callbacks%.0s%.0s", 0.0, 0.0);
        return NULL;
    }
    if (rc_validate(settings, err) != RC_OK) return NULL;
    if (settings->model == RC_MODEL_IDENTIFIED) {
        if (table == NULL) {
            set_error(err, "model", "model = 1 (identified) needs the identified table%.0s%.0s", 0.0, 0.0);
            return NULL;
        }
        if (rc_model_table_check(table, err) != RC_OK) return NULL;
    }
    sv = (RcSolver *)allocate(1, sizeof(RcSolver));
    if (sv == NULL) {
        set_error(err, "", "out of memory (%.0f bytes)%.0s", (double)sizeof(RcSolver), 0.0);
        return NULL;
    }
    memset(sv, 0, sizeof *sv);
    sv->allocate = allocate;
    sv->release = release;
    sv->s = *settings;
    if (settings->model == RC_MODEL_IDENTIFIED) sv->model_table = *table;
    clamp_schedule(&sv->s);
    sv->heap_bytes = sizeof(RcSolver);
    rc_runtime_vector(&sv->s, sv->s.t_start, sv->par);
    double table_started = thread_cpu_time();
    if (rc_lean_table_build(&sv->table, sv->s.p, allocate, err) != RC_OK) {
        rc_solver_free(sv);
        return NULL;
    }
    if (RC_LEAN) sv->table.build_time = thread_cpu_time() - table_started; /* exact build: no table, 0 */
    sv->heap_bytes += sv->table.bytes;
    if (solve_riccati(sv, err) != RC_OK) {
        if (err && err->message[0] == 0) set_error(err, "", "the Riccati solution failed%.0s%.0s", 0.0, 0.0);
        rc_solver_free(sv);
        return NULL;
    }
    sv->setup_time = thread_cpu_time() - started;
    return sv;
}

void rc_solver_free(RcSolver *sv) {
    RcFree release;
    if (sv == NULL) return;
    release = sv->release;
    if (sv->knot) release(sv->knot);
    rc_lean_table_free(&sv->table, release);
    release(sv);
}

const RcSettings *rc_solver_settings(const RcSolver *sv) { return &sv->s; }
double rc_solver_setup_time(const RcSolver *sv) { return sv->setup_time; }
size_t rc_solver_heap_bytes(const RcSolver *sv) { return sv->heap_bytes; }
int rc_solver_grid_intervals(const RcSolver *sv) { return sv->n_intervals; }
const RcLeanTable *rc_solver_lean_table(const RcSolver *sv) { return &sv->table; }

/* -- C/GMRES pieces ------------------------------------------------------------------ */

/* Zero-horizon solution (cgmres.initial_guess / zero_horizon_solution) into U. */
static void zero_horizon(const RcSolver *sv, double g, double *U) {
    const RcSettings *s = &sv->s;
    int i;
    if (!RC_BOUNDED) {
        for (i = 0; i < RC_NU; ++i) U[i] = -g / (2.0 * s->r);
        return;
    } else {
        double u_max = s->u_max, rv = s->dummy_weight, r = s->r, lo = -u_max, hi = u_max, u, v;
        u = clamp(-g / (2.0 * r + rv / u_max), 0.999 * lo, 0.999 * hi);
        for (i = 0; i < 200; ++i) {
            double value = u * (2.0 * r + rv / sqrt(u_max * u_max - u * u)) + g, v2, slope, next;
            if (value > 0) hi = u; else lo = u;
            v2 = u_max * u_max - u * u;
            slope = 2.0 * r + rv / sqrt(v2) + rv * u * u / pow(v2, 1.5);
            next = u - value / slope;
            if (!(lo < next && next < hi)) next = 0.5 * (lo + hi);
            if (fabs(next - u) <= 1e-15 * u_max) { u = next; break; }
            u = next;
        }
        v = sqrt(u_max * u_max - u * u);
        for (i = 0; i < RC_N_HORIZON; ++i) {
            U[RC_NW * i] = u;
            U[RC_NW * i + 1] = v;
            U[RC_NW * i + 2] = rv / (2.0 * v);
        }
    }
}

static void initial_guess(const RcSolver *sv, double *U) {
    int i;
    for (i = 0; i < RC_N_HORIZON; ++i) {
        U[RC_NW * i] = 0.0;
#if RC_BOUNDED
        U[RC_NW * i + 1] = sv->s.u_max;
        U[RC_NW * i + 2] = sv->s.dummy_weight / (2.0 * sv->s.u_max);
#else
        (void)sv;
#endif
    }
}

/* The zero-horizon (re)start: T = 0 at horizon_start; U exact at (t, x). x may be NULL. */
static void restart(RcSolver *sv, RcState *st, double horizon_start, const double *x, double t) {
    st->horizon_start = horizon_start;
    if (x == NULL || sv->s.terminal_weight == 0 || !all_finite(x, NX)) {
        initial_guess(sv, st->U);
    } else {
        double S[NXX], s_h = schedule_s_h(&sv->s, t), g = NAN;
        rc_riccati(sv, t, S, NULL);
        sv->arg[0] = x; sv->arg[1] = &s_h; sv->arg[2] = S; sv->arg[3] = &sv->s.terminal_weight; sv->arg[4] = sv->s.p;
        sv->res[0] = &g;
        if (call(rc_costate_input, sv->arg, sv->res, sv->iw, sv->w) || !isfinite(g)) initial_guess(sv, st->U);
        else zero_horizon(sv, g, st->U);
    }
    memset(st->Udot, 0, sizeof st->Udot);
    st->warm_last = 0.0; /* the warm guard's count begins afresh */
    st->warm_growing = 0;
}

/* The terminal fade: the faded (1 - T/T_f) S(t + T) and its rate into sv->terminal. */
static void terminal_input(RcSolver *sv, const RcState *st, double t) {
    const RcSettings *s = &sv->s;
    double T, T_rate, fade, a, b, h = 0, h2, w0[4], w1[4];
    if (s->terminal_weight == 0) {
        memset(sv->terminal, 0, sizeof sv->terminal);
        return;
    }
    T = s->horizon * -expm1(-s->alpha * (t - st->horizon_start > 0 ? t - st->horizon_start : 0.0));
    T_rate = t >= st->horizon_start ? s->horizon * s->alpha * exp(-s->alpha * (t - st->horizon_start)) : 0.0;
    fade = 1.0 - T / s->horizon;
    if (fade < 0) fade = 0;
    if (riccati_piece(sv, t + T, &h) < 0) h = 0;
    h2 = h * h;
    a = fade * (1.0 + T_rate);
    b = T_rate / s->horizon;
    w0[0] = fade * h2 * h; w0[1] = fade * h2; w0[2] = fade * h; w0[3] = fade;
    w1[0] = 3.0 * a * h2 - b * h2 * h; w1[1] = 2.0 * a * h - b * h2; w1[2] = a - b * h; w1[3] = -b;
    riccati_weighted(sv, t + T, w0, w1, sv->terminal, sv->terminal + NXX, 1);
}

void rc_terminal_input(RcSolver *sv, const RcState *st, double t, double terminal[RC_NTERMINAL]) {
    terminal_input(sv, st, t); /* sv->terminal is per-call scratch: rc_step rewrites it */
    memcpy(terminal, sv->terminal, sizeof sv->terminal);
}

static double fallback_command(RcSolver *sv, double t, const double *x) {
    const RcSettings *s = &sv->s;
    double limit = (RC_BOUNDED && s->u_max < s->fallback_input) ? s->u_max : s->fallback_input;
    return clamp(rc_nslqc_law(sv, t, x), -limit, limit);
}

/* -- state and step --------------------------------------------------------------------- */

void rc_reset(const RcSolver *sv, RcState *st) {
    memset(st, 0, sizeof *st);
    st->magic = RC_STATE_MAGIC;
    st->size = (uint32_t)sizeof(RcState);
    st->horizon_start = sv->s.t_start;
    st->hold_until = -HUGE_VAL;
    st->warm_until = -HUGE_VAL;
    initial_guess(sv, st->U);
}

int rc_state_check(const RcState *st) {
    return (st != NULL && st->magic == RC_STATE_MAGIC && st->size == (uint32_t)sizeof(RcState)) ? RC_OK : RC_ERROR;
}

int rc_start(RcSolver *sv, RcState *st, double t0, const double x0[NX], RcError *err) {
    if (!(isfinite(t0) && all_finite(x0, NX))) {
        set_error(err, "", "start needs a finite time and state, got t0 = %g, theta = %g", t0, x0[0]);
        return RC_ERROR;
    }
    if (sv->s.mode == RC_NMPC) restart(sv, st, t0 > sv->s.t_start ? t0 : sv->s.t_start, x0, t0);
    st->holding = 0;
    st->hold_until = -HUGE_VAL;
    st->t_last = t0;
    st->started = 1;
    st->lost = 0;
    st->lost_at = 0.0;
    st->warm_until = -HUGE_VAL;
    st->warm_last = 0.0;
    st->warm_growing = 0;
    return RC_OK;
}

/* The warm guard's rule (rc_generated.h, RC_WARM_GUARD_*)
 * after an accepted update, before st->Udot (Udot_prev) is overwritten by Udot. */
static void warm_guard(RcState *st, double t, const double *Udot, int guarded) {
    double change = 0.0;
    int i, grew;
    if (guarded) { /* omega = 0: no defect correction to watch */
        st->warm_last = 0.0;
        st->warm_growing = 0;
        return;
    }
    for (i = 0; i < RC_NU; ++i) change += (Udot[i] - st->Udot[i]) * (Udot[i] - st->Udot[i]);
    change = sqrt(change);
    grew = st->warm_last > 0 && change > RC_WARM_GUARD_GROWTH * st->warm_last;
    st->warm_growing = grew ? st->warm_growing + 1 : 0;
    st->warm_last = change;
    if (st->warm_growing >= RC_WARM_GUARD_COUNT) {
        st->warm_until = t + RC_WARM_GUARD_HOLD;
        st->warm_last = 0.0;
        st->warm_growing = 0;
        st->warm_events += 1;
    }
}

/* The declared loss of control (rolling_core.h), at the end of an accepted step
 * (after a first step's own start, which clears it). */
static void check_loss(RcState *st, double t, const double *x, RcStepOutput *out) {
    if (!st->lost && rc_loss_indicator(x) >= RC_LOSS_ANGLE) {
        st->lost = 1;
        st->lost_at = t;
        out->lost_now = 1;
    }
    out->lost = st->lost;
}

static void fill_reference(RcSolver *sv, double t, RcStepOutput *out) {
    out->s_h = schedule_s_h(&sv->s, t);
    if (sv->s.model == RC_MODEL_IDENTIFIED) {
        double A[NXX], B[NX];
        rc_model_table_eval(&sv->model_table, out->s_h, A, B, &out->psi0_ref);
    } else {
        out->psi0_ref = psi0_ref_of(out->s_h, sv->s.p);
    }
}

int rc_step(RcSolver *sv, RcState *st, double t, const double x[NX], RcStepOutput *out) {
    const RcSettings *s = &sv->s;
    double started = thread_cpu_time(), elapsed = 0.0, U[RC_NU], Udot[RC_NU], u = 0, residual = 0, gres = 0;
    double s_h = 0, psi = 0;
    int reason = RC_REASON_NONE, i, guarded = 0;
    memset(out, 0, sizeof *out);
    out->u = st->u_last;
    if (!isfinite(t)) {
        out->solve_time = thread_cpu_time() - started;
        return RC_ERROR;
    }
    out->s_h_rate = schedule_rate(s, t);
    if (!all_finite(x, NX)) { /* discarded sample: state untouched, command held */
        fill_reference(sv, t, out);
        out->fallback = 1;
        out->reason = RC_REASON_NON_FINITE_STATE;
        out->lost = st->lost;
        out->solve_time = thread_cpu_time() - started;
        return RC_DISCARD;
    }

    if (s->mode == RC_NSLQC) {
        u = rc_nslqc_law(sv, t, x);
        fill_reference(sv, t, out);
        st->t_last = t;
        st->started = 1;
        st->steps += 1;
        st->u_last = u;
        out->u = u;
        check_loss(st, t, x, out);
        out->solve_time = thread_cpu_time() - started;
        return RC_OK;
    }
    if (!st->started) {
        rc_start(sv, st, t, x, NULL); /* zero horizon from max(t, t_start), exact at (t, x) */
    } else {
        elapsed = t - st->t_last;
        if (elapsed < 0) {
            out->warnings |= RC_WARN_BACKWARDS;
            elapsed = 0.0;
        }
    }
    if (st->holding) {
        if (t < st->hold_until) { /* NSLQC in charge after a rejection; C/GMRES idle */
            st->fallback_steps += 1;
            st->t_last = t;
            st->steps += 1;
            u = fallback_command(sv, t, x);
            st->u_last = u;
            fill_reference(sv, t, out);
            out->u = u;
            out->fallback = 1;
            out->reason = RC_REASON_HOLD;
            check_loss(st, t, x, out);
            out->solve_time = thread_cpu_time() - started;
            return RC_OK;
        }
        st->holding = 0; /* end of the hold: zero-horizon start at the current state */
        st->hold_until = -HUGE_VAL;
        restart(sv, st, t > s->t_start ? t : s->t_start, x, t);
    }
    sv->par[RC_PAR_HORIZON_START] = st->horizon_start;
    if (RC_WARM) { /* the warm guard holds omega = 0 */
        guarded = t < st->warm_until;
        sv->par[RC_PAR_WARM_WEIGHT] = guarded ? 0.0 : 1.0;
    }
    terminal_input(sv, st, t);
    sv->arg[0] = st->U; sv->arg[1] = st->Udot; sv->arg[2] = x; sv->arg[3] = &t; sv->arg[4] = &elapsed;
    sv->arg[5] = sv->par; sv->arg[6] = sv->terminal; sv->arg[7] = s->p;
    sv->res[0] = U; sv->res[1] = Udot; sv->res[2] = &u; sv->res[3] = &residual; sv->res[4] = &gres;
    sv->res[5] = &s_h; sv->res[6] = &psi;
    if (RC_LEAN) sv->arg[8] = sv->geometry; /* the table at the stage points */
    if (rc_lean_geometry_input(&sv->table, t, sv->par, sv->geometry) || call(rc_update, sv->arg, sv->res, sv->iw, sv->w))
        u = NAN;
    /* rejection: why the NMPC solution must not reach the plant */
    if (!(isfinite(u) && isfinite(residual) && all_finite(U, RC_NU) && all_finite(Udot, RC_NU)))
        reason = RC_REASON_NON_FINITE;
    else if (residual > s->fallback_residual)
        reason = RC_REASON_RESIDUAL;
    else if (fabs(u) > s->fallback_input)
        reason = RC_REASON_INPUT;
    if (reason == RC_REASON_NONE) {
        if (RC_WARM) warm_guard(st, t, Udot, guarded);
        for (i = 0; i < RC_NU; ++i) { st->U[i] = U[i]; st->Udot[i] = Udot[i]; }
    } else {
        st->fallbacks += 1;
        if (s->fallback_hold > 0) {
            st->holding = 1;
            st->hold_until = t + s->fallback_hold; /* restart when it ends */
        } else {
            restart(sv, st, t > s->t_start ? t : s->t_start, x, t);
        }
        st->fallback_steps += 1;
        u = fallback_command(sv, t, x);
    }
    st->t_last = t;
    st->started = 1;
    st->steps += 1;
    st->u_last = u;
    out->u = u;
    out->s_h = s_h;
    out->psi0_ref = psi;
    out->residual = residual;
    out->gmres_residual = gres;
    out->fallback = reason != RC_REASON_NONE;
    out->reason = reason;
    out->warm_guard = guarded;
    check_loss(st, t, x, out);
    out->solve_time = thread_cpu_time() - started;
    return RC_OK;
}

/* -- the identified model's table ---------------------------------------------------- */

size_t rc_sizeof_model_table(void) { return sizeof(RcModelTable); }

static void table_error(RcError *err, const char *message) {
    if (err == NULL) return;
    snprintf(err->name, sizeof err->name, "%s", "model_table");
    snprintf(err->message, sizeof err->message, "identified table: %s", message);
}

int rc_model_table_check(const RcModelTable *tb, RcError *err) {
    char message[200];
    int i, e;
    if (tb == NULL || tb->n < 2 || tb->n > RC_MODEL_TABLE_MAX_POINTS) {
        snprintf(message, sizeof message, "needs 2 to %d points in s_h, has %d", RC_MODEL_TABLE_MAX_POINTS,
                 tb == NULL ? 0 : (int)tb->n);
        table_error(err, message);
        return RC_ERROR;
    }
    for (i = 0; i < tb->n; ++i) {
        int finite = isfinite(tb->s_h[i]) && isfinite(tb->psi0_d[i]);
        for (e = 0; e < NXX; ++e) finite = finite && isfinite(tb->A[i][e]);
        for (e = 0; e < NX; ++e) finite = finite && isfinite(tb->B[i][e]);
        if (!finite) {
            snprintf(message, sizeof message, "point %d (s_h = %g) has a value that is not finite", i + 1, tb->s_h[i]);
            table_error(err, message);
            return RC_ERROR;
        }
        if (i > 0 && !(tb->s_h[i] > tb->s_h[i - 1])) {
            snprintf(message, sizeof message, "s_h must be strictly ascending: point %d has %.10g after %.10g",
                     i + 1, tb->s_h[i], tb->s_h[i - 1]);
            table_error(err, message);
            return RC_ERROR;
        }
    }
    return RC_OK;
}

void rc_model_table_eval(const RcModelTable *tb, double s_h, double A[NXX], double B[NX], double *psi0_d) {
    /* identification.interpolate: i = clip(searchsorted(s, s_h) - 1, 0, n - 2), a clipped to [0, 1] */
    int lo = 0, hi = tb->n, i, e;
    double a;
    while (lo < hi) { /* first index with s[i] >= s_h */
        int mid = (lo + hi) / 2;
        if (tb->s_h[mid] < s_h) lo = mid + 1; else hi = mid;
    }
    i = lo - 1;
    if (i < 0) i = 0;
    if (i > tb->n - 2) i = tb->n - 2;
    a = clamp((s_h - tb->s_h[i]) / (tb->s_h[i + 1] - tb->s_h[i]), 0.0, 1.0);
    for (e = 0; e < NXX; ++e) A[e] = (1 - a) * tb->A[i][e] + a * tb->A[i + 1][e];
    for (e = 0; e < NX; ++e) B[e] = (1 - a) * tb->B[i][e] + a * tb->B[i + 1][e];
    *psi0_d = (1 - a) * tb->psi0_d[i] + a * tb->psi0_d[i + 1];
}

/* The columns read: s_h, psi0_d, A11..A44 (row-major in the file), B1..B4. */
enum { COL_S_H = 0, COL_PSI0_D = 1, COL_A = 2, COL_B = COL_A + NXX, COL_READ = COL_B + NX, MAX_COLUMNS = 64 };

static const char *line_end(const char *p) {
    while (*p && *p != '\n') ++p;
    return p;
}

/* Column index of the header's field [a, b) (spaces and a CR trimmed), -1 if not read. */
static int column_of(const char *a, const char *b) {
    char name[16];
    size_t n;
    int i, j;
    while (a < b && (*a == ' ' || *a == '\t')) ++a;
    while (b > a && (b[-1] == ' ' || b[-1] == '\t' || b[-1] == '\r')) --b;
    n = (size_t)(b - a);
    if (n == 0 || n >= sizeof name) return -1;
    memcpy(name, a, n);
    name[n] = 0;
    if (strcmp(name, "s_h") == 0) return COL_S_H;
    if (strcmp(name, "psi0_d") == 0) return COL_PSI0_D;
    if (n == 3 && name[0] == 'A' && name[1] >= '1' && name[1] <= '4' && name[2] >= '1' && name[2] <= '4') {
        i = name[1] - '1'; j = name[2] - '1';
        return COL_A + i + j * NX; /* A_ij at column-major index i + 4 j */
    }
    if (n == 2 && name[0] == 'B' && name[1] >= '1' && name[1] <= '4') return COL_B + (name[1] - '1');
    return -1;
}

int rc_model_table_parse(const char *text, RcModelTable *tb, RcError *err) {
    const char *p = text, *end;
    int where[MAX_COLUMNS], n_columns = 0, found[COL_READ], c, line = 2;
    char message[220];
    size_t format_length = strlen(RC_MODEL_TABLE_FORMAT);
    if (tb == NULL) return RC_ERROR;
    memset(tb, 0, sizeof *tb);
    if (text == NULL) {
        table_error(err, "no text");
        return RC_ERROR;
    }
    /* 1. the format line: "# snake-identified-model/1" then a space or the end of the line */
    end = line_end(p);
    if (!(strncmp(p, "# ", 2) == 0 && (size_t)(end - p) >= 2 + format_length &&
          strncmp(p + 2, RC_MODEL_TABLE_FORMAT, format_length) == 0 &&
          (p[2 + format_length] == ' ' || p[2 + format_length] == '\n' || p[2 + format_length] == '\r' ||
           p[2 + format_length] == 0))) {
        snprintf(message, sizeof message, "not a %s table (its first line must be \"# %s ...\", got \"%.40s\")",
                 RC_MODEL_TABLE_FORMAT, RC_MODEL_TABLE_FORMAT, p);
        for (c = 0; message[c]; ++c)
            if (message[c] == '\n' || message[c] == '\r') message[c] = ' ';
        table_error(err, message);
        return RC_ERROR;
    }
    p = *end ? end + 1 : end;
    /* 2. the header */
    end = line_end(p);
    for (c = 0; c < COL_READ; ++c) found[c] = 0;
    while (p <= end && n_columns < MAX_COLUMNS) {
        const char *comma = p;
        while (comma < end && *comma != ',') ++comma;
        where[n_columns] = column_of(p, comma);
        if (where[n_columns] >= 0) found[where[n_columns]] += 1;
        ++n_columns;
        p = comma + 1;
    }
    for (c = 0; c < COL_READ; ++c)
        if (found[c] != 1) {
            snprintf(message, sizeof message, "the header (line 2) must name each of s_h, psi0_d, A11..A44, "
                     "B1..B4 once (column %d %s)", c + 1, found[c] ? "named twice" : "missing");
            table_error(err, message);
            return RC_ERROR;
        }
    p = *end ? end + 1 : end;
    /* 3. one line per point */
    while (*p) {
        double values[COL_READ];
        int column = 0;
        end = line_end(p);
        ++line;
        {
            const char *q = p;
            while (q < end && (*q == ' ' || *q == '\t' || *q == '\r')) ++q;
            if (q == end) { p = *end ? end + 1 : end; continue; } /* blank line */
        }
        if (tb->n >= RC_MODEL_TABLE_MAX_POINTS) {
            snprintf(message, sizeof message, "more than %d points", RC_MODEL_TABLE_MAX_POINTS);
            table_error(err, message);
            return RC_ERROR;
        }
        for (c = 0; c < COL_READ; ++c) values[c] = NAN;
        while (p <= end && column < n_columns) {
            const char *comma = p;
            while (comma < end && *comma != ',') ++comma;
            if (where[column] >= 0) {
                char *stop = NULL;
                double v = strtod(p, &stop);
                while (stop < comma && (*stop == ' ' || *stop == '\t' || *stop == '\r')) ++stop;
                if (stop == p || stop != comma) {
                    snprintf(message, sizeof message, "line %d, column %d: not a number", line, column + 1);
                    table_error(err, message);
                    return RC_ERROR;
                }
                values[where[column]] = v;
            }
            ++column;
            p = comma + 1;
        }
        if (column != n_columns || p <= end) {
            snprintf(message, sizeof message, "line %d has %s fields than the header's %d", line,
                     column < n_columns ? "fewer" : "more", n_columns);
            table_error(err, message);
            return RC_ERROR;
        }
        tb->s_h[tb->n] = values[COL_S_H];
        tb->psi0_d[tb->n] = values[COL_PSI0_D];
        for (c = 0; c < NXX; ++c) tb->A[tb->n][c] = values[COL_A + c];
        for (c = 0; c < NX; ++c) tb->B[tb->n][c] = values[COL_B + c];
        tb->n += 1;
        p = *end ? end + 1 : end;
    }
    return rc_model_table_check(tb, err);
}
