/* rc_lean.c -- see rc_lean.h.
 *
 * Hand-written because the table must be built from the RUN-TIME p (the FMU's
 * robot parameters) and CasADi's generated interpolants have their values
 * fixed at generation; the formulas follow controller/nmpc/lean.py
 * (geometry_breakpoints, geometry_grid, geometry_table) step by step, so the
 * C table equals the Python one to round-off (tests/test_rolling_core.py).
 */
/* -O3 for the per-update lookup (the 2 NG Horner forms vectorise; no
 * fast-math, no contraction: the same results), whatever the build's -O2:
 * -1.3 % of a lean-fw update (README, "Where its time goes").  gcc only. */
#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC push_options /* popped at the end: a unity build (all.c) includes more after this file */
#pragma GCC optimize("O3")
#endif
#include "rc_lean.h"

#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#if RC_LEAN


static void lean_fail(RcError *err, const char *message, double value) {
    if (err == NULL) return;
    err->name[0] = 0;
    snprintf(err->message, sizeof err->message, message, value);
}

/* [G; dG/ds_h] of the exact geometry (generated): 0 if evaluated and finite */
static int lean_geometry_slope(double s, const double *p, double *out) {
    const casadi_real *arg[RC_GEOMETRY_SLOPE_SZ_ARG];
    casadi_real *res[RC_GEOMETRY_SLOPE_SZ_RES];
    casadi_int iw[RC_GEOMETRY_SLOPE_SZ_IW];
    casadi_real w[RC_GEOMETRY_SLOPE_SZ_W];
    int i;
    arg[0] = &s;
    arg[1] = p;
    res[0] = out;
    if (rc_geometry_slope(arg, res, iw, w, 0)) return 1;
    for (i = 0; i < 2 * RC_NG; ++i)
        if (!isfinite(out[i])) return 1;
    return 0;
}

/* numpy.linspace(a, b, n)[i]: i * ((b - a) / (n - 1)) + a, the last exactly b */
static double lean_linspace_node(double a, double b, int n, int i) {
    if (i == n - 1) return b;
    return (double)i * ((b - a) / (double)(n - 1)) + a;
}

static int lean_compare_doubles(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

int rc_lean_table_build(RcLeanTable *tab, const double *p, RcAllocate allocate, RcError *err) {
    const casadi_real *arg[RC_S_H_RANGE_SZ_ARG];
    casadi_real *res[RC_S_H_RANGE_SZ_RES];
    casadi_int iw[RC_S_H_RANGE_SZ_IW];
    casadi_real w[RC_S_H_RANGE_SZ_W];
    double range[2], lo, hi, l0, margin, spacing, eps, points[3 * (RC_K + 1)], sample0[2 * RC_NG],
        sample1[2 * RC_NG];
    int k = RC_K > 1 ? RC_K : 1, n_points = 0, j, b, i, piece, cell;
    memset(tab, 0, sizeof *tab);
    arg[0] = p;
    res[0] = range;
    if (rc_s_h_range(arg, res, iw, w, 0) || !isfinite(range[0]) || !isfinite(range[1]) || !(range[1] > range[0])) {
        lean_fail(err, "the geometry table needs a valid s_h interval (got lower end %g)", range[0]);
        return RC_ERROR;
    }
    lo = range[0];
    hi = range[1];
    /* geometry_breakpoints: link ends of the head part (s_h - j l0) at the
     * backbone's joints (s = 0, pi r_c = hi / 2, 2 pi r_c = hi) */
    l0 = lo / (double)k;
    margin = 1e-9 * (hi - lo);
    for (j = 0; j <= k; ++j) {
        const double joints[3] = {0.0, 0.5 * hi, hi};
        for (b = 0; b < 3; ++b) {
            double v = (double)j * l0 + joints[b];
            if (lo + margin < v && v < hi - margin) points[n_points++] = v;
        }
    }
    qsort(points, (size_t)n_points, sizeof(double), lean_compare_doubles);
    tab->cut[0] = lo;
    tab->n_pieces = 0;
    for (i = 0; i < n_points; ++i) /* a set: drop exact duplicates */
        if (i == 0 || points[i] != points[i - 1]) tab->cut[++tab->n_pieces] = points[i];
    tab->cut[++tab->n_pieces] = hi;
    /* geometry_grid: about RC_LEAN_GRID_POINTS nodes, uniform per piece, each
     * piece from a + eps to b - eps */
    spacing = (hi - lo) / (double)(RC_LEAN_GRID_POINTS - 1);
    eps = 1e-9 * (hi - lo);
    tab->n_cells = 0;
    for (piece = 0; piece < tab->n_pieces; ++piece) {
        double a = tab->cut[piece], bb = tab->cut[piece + 1];
        int cells = (int)ceil((bb - a) / spacing);
        if (cells < 1) cells = 1;
        tab->first_cell[piece] = tab->n_cells;
        tab->first_node[piece] = a + eps;
        tab->step[piece] = ((bb - eps) - (a + eps)) / (double)cells;
        tab->inv_step[piece] = 1.0 / tab->step[piece];
        tab->n_cells += cells;
    }
    tab->first_cell[tab->n_pieces] = tab->n_cells;
    tab->bytes = (size_t)tab->n_cells * RC_LEAN_CELL * sizeof(double);
    tab->cells = (double *)allocate((size_t)tab->n_cells * RC_LEAN_CELL, sizeof(double));
    if (tab->cells == NULL) {
        lean_fail(err, "out of memory for the geometry table (%.0f bytes)", (double)tab->bytes);
        tab->bytes = 0;
        return RC_ERROR;
    }
    /* geometry_table: cubic Hermite coefficients per cell from the exact G and dG/ds_h */
    for (piece = 0; piece < tab->n_pieces; ++piece) {
        double a = tab->cut[piece] + eps, bb = tab->cut[piece + 1] - eps;
        int cells = tab->first_cell[piece + 1] - tab->first_cell[piece];
        double s0 = lean_linspace_node(a, bb, cells + 1, 0);
        if (lean_geometry_slope(s0, p, sample0)) {
            lean_fail(err, "the geometry is not finite at s_h = %g (robot parameters?)", s0);
            return RC_ERROR;
        }
        for (cell = 0; cell < cells; ++cell) {
            double s1 = lean_linspace_node(a, bb, cells + 1, cell + 1), h = s1 - s0;
            double *c = tab->cells + (size_t)(tab->first_cell[piece] + cell) * RC_LEAN_CELL;
            if (lean_geometry_slope(s1, p, sample1)) {
                lean_fail(err, "the geometry is not finite at s_h = %g (robot parameters?)", s1);
                return RC_ERROR;
            }
            c[0] = s0;
            c[1] = 1 / h;
            for (i = 0; i < RC_NG; ++i) {
                double g0 = sample0[i], g1 = sample1[i], m0 = h * sample0[RC_NG + i], m1 = h * sample1[RC_NG + i];
                c[2 + i] = g0;
                c[2 + RC_NG + i] = m0;
                c[2 + 2 * RC_NG + i] = 3 * (g1 - g0) - 2 * m0 - m1;
                c[2 + 3 * RC_NG + i] = 2 * (g0 - g1) + m0 + m1;
            }
            s0 = s1;
            memcpy(sample0, sample1, sizeof sample0);
        }
    }
    return RC_OK;
}

void rc_lean_table_free(RcLeanTable *tab, RcFree release) {
    if (tab->cells) release(tab->cells);
    tab->cells = NULL;
}

void rc_lean_table_eval(const RcLeanTable *tab, double s, double *out) {
    int piece = 0, first, last, cell, i;
    const double *c, *c0, *c1, *c2, *c3;
    double t, inv_h;
    while (piece < tab->n_pieces - 1 && s >= tab->cut[piece + 1]) ++piece;
    first = tab->first_cell[piece];
    last = tab->first_cell[piece + 1] - 1;
    /* uniform nodes up to round-off: index by the reciprocal step (the
     * rounding may be one cell off at a node, either way), then correct by
     * comparison with the cells' own left ends: the same cell as a search */
    t = floor((s - tab->first_node[piece]) * tab->inv_step[piece]);
    cell = first + (t < 0 ? 0 : (t > (double)(last - first) ? last - first : (int)t));
    if (cell > first && s < tab->cells[(size_t)cell * RC_LEAN_CELL]) --cell;
    if (cell < last && s >= tab->cells[(size_t)(cell + 1) * RC_LEAN_CELL]) ++cell;
    c = tab->cells + (size_t)cell * RC_LEAN_CELL;
    inv_h = c[1];
    t = (s - c[0]) * inv_h;
    c0 = c + 2;
    c1 = c0 + RC_NG;
    c2 = c1 + RC_NG;
    c3 = c2 + RC_NG;
    for (i = 0; i < RC_NG; ++i) { /* the Horner forms of geometry_table */
        out[i] = c0[i] + t * (c1[i] + t * (c2[i] + t * c3[i]));
        out[RC_NG + i] = inv_h * (c1[i] + t * (2 * c2[i] + 3 * t * c3[i]));
    }
}

int rc_lean_geometry_input(const RcLeanTable *tab, double t, const double *params, double *geometry) {
    const casadi_real *arg[RC_LEAN_STAGES_SZ_ARG];
    casadi_real *res[RC_LEAN_STAGES_SZ_RES];
    casadi_int iw[RC_LEAN_STAGES_SZ_IW];
    casadi_real w[RC_LEAN_STAGES_SZ_W];
    double s[RC_N_HORIZON + 1];
    int j;
    arg[0] = &t;
    arg[1] = params;
    res[0] = s;
    if (rc_lean_stages(arg, res, iw, w, 0)) return 1;
    for (j = 0; j <= RC_N_HORIZON; ++j) {
        if (!isfinite(s[j])) return 1;
        rc_lean_table_eval(tab, s[j], geometry + 2 * RC_NG * j);
    }
    return 0;
}

#else /* exact build: no table */

int rc_lean_table_build(RcLeanTable *tab, const double *p, RcAllocate allocate, RcError *err) {
    (void)p; (void)allocate; (void)err;
    memset(tab, 0, sizeof *tab);
    return RC_OK;
}

void rc_lean_table_free(RcLeanTable *tab, RcFree release) { (void)tab; (void)release; }

void rc_lean_table_eval(const RcLeanTable *tab, double s_h, double *out) {
    int i;
    (void)tab; (void)s_h;
    for (i = 0; i < 2 * RC_NG; ++i) out[i] = NAN;
}

int rc_lean_geometry_input(const RcLeanTable *tab, double t, const double *params, double *geometry) {
    (void)tab; (void)t; (void)params; (void)geometry;
    return 0;
}

#endif

int rc_lean_table_cells(const RcLeanTable *tab) { return tab->n_cells; }
double rc_lean_table_build_time(const RcLeanTable *tab) { return tab->build_time; }

#if defined(__GNUC__) && !defined(__clang__)
#pragma GCC pop_options
#endif
