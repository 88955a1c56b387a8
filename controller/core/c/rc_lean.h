/* rc_lean.h -- the geometry table of the lean C/GMRES update (controller/nmpc/lean.py).
 *
 * The lean update (derivative "lean", "lean-gn", "lean-fd") takes the geometry
 * G(s_h) and dG/ds_h at its N + 1 stage points as an input instead of
 * evaluating the exact geometry per stage.  This file builds, from the
 * run-time robot parameters p, the cubic Hermite table of nmpc/lean.py's
 * geometry_table (same nodes: geometry_grid, uniform between the kinks of
 * geometry_breakpoints; same coefficient formulas), once at rc_solver_create,
 * and evaluates it per update.  In an exact build (RC_LEAN 0) everything here
 * is a no-op.  Memory: from the caller's allocator (about 285 kB for the
 * default robot: ~510 cells of 2 + 4 NG doubles).
 */
#ifndef RC_LEAN_H
#define RC_LEAN_H

#include "rolling_core.h"

#ifdef __cplusplus
extern "C" {
#endif

/* pieces between the kinks: at most 3 (k + 1) interior breakpoints */
#define RC_LEAN_MAX_PIECES (3 * (RC_K + 1) + 1)
/* doubles per cell: s_left, 1/h, then c0, c1, c2, c3 (NG each) of
 * G = c0 + t (c1 + t (c2 + t c3)), t = (s_h - s_left) / h */
#define RC_LEAN_CELL (2 + 4 * RC_NG)

typedef struct {
    int n_pieces, n_cells;
    double cut[RC_LEAN_MAX_PIECES + 1];   /* piece j covers [cut[j], cut[j + 1]] */
    double first_node[RC_LEAN_MAX_PIECES], step[RC_LEAN_MAX_PIECES], inv_step[RC_LEAN_MAX_PIECES];
    int first_cell[RC_LEAN_MAX_PIECES + 1]; /* cells of piece j: first_cell[j] .. first_cell[j + 1] - 1 */
    double *cells;            /* n_cells * RC_LEAN_CELL, from the caller's allocator */
    size_t bytes;
    double build_time;        /* s, thread CPU of rc_lean_table_build (timed by rc_solver_create) */
} RcLeanTable;

/* Build the table for p (RC_OK; RC_ERROR with err filled if allocation fails
 * or the geometry is not finite).  No-op returning RC_OK in an exact build. */
int rc_lean_table_build(RcLeanTable *table, const double *p, RcAllocate allocate, RcError *err);
void rc_lean_table_free(RcLeanTable *table, RcFree release);

/* [G; dG/ds_h] (2 RC_NG) of the table at s_h (outside the interval: the end cell's polynomial). */
void rc_lean_table_eval(const RcLeanTable *table, double s_h, double *out);

/* The update's "geometry" input at time t (params: the update's settings
 * vector): the table at the N + 1 stage points of rc_lean_stages.  0 on
 * success.  No-op returning 0 in an exact build. */
int rc_lean_geometry_input(const RcLeanTable *table, double t, const double *params, double *geometry);

/* The solver's table (rolling_core.c), its cells and build time: for tests and the bench. */
const RcLeanTable *rc_solver_lean_table(const RcSolver *solver);
int rc_lean_table_cells(const RcLeanTable *table);
double rc_lean_table_build_time(const RcLeanTable *table);

#ifdef __cplusplus
}
#endif

#endif /* RC_LEAN_H */
