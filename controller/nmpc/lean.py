"""Lean C/GMRES update: the same continuation, 3x to 7x fewer flops.

Still the paper's method (Ohtsuka 2004): U follows F(U, x, t) = 0 through
F_U Udot = -zeta F - F_x xdot - F_t, solved by kmax GMRES iterations
warm-started from the previous U-dot.  What changes against the exact
update of cgmres.py (derivative "exact"), where the per-stage second
derivatives (f_z and H_zz = L_zz + lam' f_zz by AD) and the geometry with
its time tangent were ~90 % of the flops:

* geometry tabulated in s_h: G(s_h) and dG/ds_h of the exact geometry on a
  grid over the model's valid interval [k l0, 2 pi r_c], uniform between
  the points where G has a kink (geometry_breakpoints), cubic Hermite
  interpolation (coefficients in a CasADi interpolant, generated into the C
  as a constant table).  G depends on s_h and p only, and p is a
  compile-time constant here.  Accuracy:
  geometry_table_error().
* one reverse sweep per stage: the dynamics are f = [dtheta, dpsi0, a, u]
  with a single nonlinear row a(x, u, G), so the Jacobian f_z is the
  gradient a_z (5 numbers) and the tangent along (x, G) of the forward
  sweep is a_z dz + a_G dG, from the same gradient.
* F exact (for the tabulated geometry): lam_i = lam_{i+1} + dtau H_x,
  F_i = H_w with f_z' lam built from a_z, so the continuation's
  stabilisation drives the true optimality condition to zero.
* F_U v by Gauss-Newton: the stage Hessian H_zz is replaced by L_zz (the
  cost's and the input bound's own Hessian, exact and cheap); the term
  lam' f_zz is dropped.  That makes F_U v a linear recursion with a_z only.
* F_x xdot + F_t exact to first order in time along the one direction
  (dx_i, dG_i) of each stage: the forward-over-reverse tangent of a_z
  along that direction (one directional second derivative instead of the
  5 x 5 Hessian), so the right-hand side of the continuation does not carry
  the Gauss-Newton error (tangent="difference": the same by a forward
  difference of a_z; tangent="gauss-newton": dropped too).

Everything else (schedule, horizon, terminal cost, dummy-input bound,
zero-horizon start, signature of the update) is inherited from
CGMRESBuilder, so RollingController uses the lean update through the
setting derivative = "lean" and nothing else changes.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .cgmres import NPAR, NX, UPDATE_INPUTS, UPDATE_OUTPUTS, CGMRESBuilder, _BoundP, _PAR
from .gmres import CASADI_OPS, gmres_fixed
from ..model_functions import ModelFunctions

__all__ = ["LeanCGMRESBuilder", "GEOMETRY_GRID_POINTS", "geometry_table", "geometry_table_error", "count_flops",
           "computed_stages", "interpolation_matrix"]

# Nodes of the geometry table over [k l0, 2 pi r_c] (0.5 m for the default
# robot: ~1 mm spacing), cubic Hermite: error ~ h^4; measured by
# geometry_table_error (G 2.7e-9 relative, psi0_d 8e-9 rad; README).  Why
# that accurate: the tabulated G must keep psi0_d an equilibrium of the
# tabulated dynamics to ~1e-7, or the plan optimises a visibly different
# problem mid-run, where the optimal cost is tiny (J ~ 0.005).  With a
# linear table of 2001 nodes (G error 1.4e-6 relative) the IPOPT check of
# the bench found a cost excess of 4.7e-2 at t = 5.5 s against 1.3e-3 for
# the exact update; linear with 8001 nodes: 2.3e-3, but its 2 MB table
# cost ~3 us per update in cache misses.
GEOMETRY_GRID_POINTS = 501
# Time tangent F_x xdot + F_t (LeanCGMRESBuilder tangent=): "exact" (forward
# over reverse along the stage's time direction), "difference" (the same by a
# forward difference of a_z) or "gauss-newton" (lam' f_zz dropped, as in F_U v);
# "state" / "geometry": the exact tangent along dx only / dG only (measurements,
# README).  The named update variants (controller/updates.py) choose among them.
TANGENTS = ("exact", "difference", "gauss-newton", "state", "geometry")
# half_horizon_tangent=True: the tangent's second-order term at the first
# ceil(N / 2) stages only, Gauss-Newton at the others (tangent_stages sets any M).
#
# warm=True (variant "lean-warm"): the tangent is taken along the warm start
# too, d/dt F(U + t Udot_prev, x + t xdot, t), so GMRES's initial residual
# -zeta F - F_x xdot - F_t - F_U Udot_prev carries the second-order term lam'
# f_zz Udot_prev (at the stages where the tangent has it), and GMRES solves the
# Gauss-Newton M dUdot = that residual for the correction dUdot = Udot -
# Udot_prev.  A defect correction carried across updates: its fixed point
# solves the exact F_U Udot = b, the Gauss-Newton M only sets how fast it gets
# there.  Cost: the tangent's, plus the du and dw terms of the linear parts.
#
# every=m, interpolation="linear" | "cubic" (tangent "exact" / "difference",
# warm or not; variant "lean-warm-linear2"): the tangent's second-order term
# (the stage data da_z after a_z, 5 numbers) is computed only at every m-th
# stage and at the last (computed_stages), the Gauss-Newton stage function
# runs at the others, and their da_z is interpolated along the horizon from
# the computed ones (interpolation_matrix: linear between the two neighbours,
# or cubic through the four nearest) before the backward sweep.  Why that
# can do: da_z = a_zz (dx, du, dG) varies smoothly along the horizon, and the
# difference of a_z (~1570 flops per stage, the trig functions of a again)
# is the expensive part of a full stage; the interpolation is 10-20 flops.
INTERPOLATIONS = ("linear", "cubic")
# kink_guard=True (default): the interpolation skips a kink of the direction (a
# stage whose window spans one is computed in full, chosen at run time:
# _interpolation_kinks); False drops that (measured, README).


# GMRES's relative breakdown test (gmres.gmres_fixed): at the zero-horizon
# start (dtau = 0) the Gauss-Newton F_U is 2 r I and the right-hand side the
# same at every stage, so the second Arnoldi vector is round-off; without
# the test it was normalised and kept, and at N = 20, terminal weight 1 the
# update on the C core's table gave U-dot = 1.8e47 (generated C) or 0 (the
# graph in CasADi), where the answer is 346 (Python's table, 1e-15 from the
# C one, got it by luck).  Round-off of the orthogonalisation is
# ~1e-15 |A v|; 1e-12 leaves a margin and drops nothing a solve needs.
GMRES_BREAKDOWN_RTOL = 1e-12
_ROW_A = 2  # the nonlinear row of f = [dtheta, dpsi0, a(x, u, G), u]


def check_rolling_dynamics(f, x, u, update: str) -> None:
    """The lean update's and the RTI's recursions hard-code f = [dtheta,
    dpsi0, a(x, u, G), u] (f_z is the gradient of the one row a): refuse
    dynamics of another form with a clear error."""
    for row, expected in ((0, x[2]), (1, x[3]), (3, u)):
        if not ca.is_equal(ca.simplify(f[row] - expected), ca.SX(0)):
            raise ValueError(f"the {update} needs dynamics of the form [dtheta, dpsi0, a(x, u, G), u]; "
                             "use derivative='exact'")


def _geometry_samples(model: ModelFunctions, grid) -> np.ndarray:
    """Exact [G; dG/ds_h] at the grid points (2 NG x n), by CasADi AD."""
    s = ca.SX.sym("s")
    G = model.geometry(s, ca.DM(model.p))
    both = ca.Function("geometry_and_slope", [s], [ca.vertcat(G, ca.jacobian(G, s))])
    return np.asarray(both.map(len(grid))(ca.DM(grid).T), dtype=float)


def geometry_breakpoints(model: ModelFunctions) -> list[float]:
    """Interior s_h where G may have a kink: a link end of the head part
    (s_h - j l0, j = 0..k) at a joint of the backbone (s = 0, pi r_c, 2 pi r_c),
    where the link frame L(s) is only continuous.  From the valid interval
    [k l0, 2 pi r_c] alone (l0 = lo / k, pi r_c = hi / 2)."""
    lo, hi = model.s_h_range_values
    k = max(int(model.k), 1)
    l0 = lo / k
    points = {j * l0 + b for j in range(k + 1) for b in (0.0, 0.5 * hi, hi)}
    margin = 1e-9 * (hi - lo)
    return sorted(v for v in points if lo + margin < v < hi - margin)


def geometry_grid(model: ModelFunctions, n_points: int = GEOMETRY_GRID_POINTS) -> list[np.ndarray]:
    """About n_points nodes over [k l0, 2 pi r_c], uniform between the
    breakpoints, one array per piece: no cell straddles a kink (dG/ds_h
    jumps there by up to ~7, measured).  Each piece runs from a + eps to
    b - eps, also at lo and hi: the exact dG/ds_h there is one-sided (at s_h
    = k l0 the joint sits where the backbone's line meets the arc)."""
    lo, hi = model.s_h_range_values
    cuts = [lo, *geometry_breakpoints(model), hi]
    spacing = (hi - lo) / (int(n_points) - 1)
    eps = 1e-9 * (hi - lo)
    return [np.linspace(a + eps, b - eps, max(int(np.ceil((b - a) / spacing)), 1) + 1)
            for a, b in zip(cuts[:-1], cuts[1:])]


def geometry_table(model: ModelFunctions, n_points: int = GEOMETRY_GRID_POINTS):
    """(function s_h -> [G; dG/ds_h], nodes): cubic Hermite interpolation of
    the exact G and dG/ds_h at the nodes of geometry_grid.

    CasADi's interpolants are linear or B-splines, so the per-cell Hermite
    coefficients are stored in a linear interpolant on a grid with two nodes
    per cell (at its ends, moved inside by 1e-12 of the cell): the
    coefficients are then constant inside a cell and t = (s - s_c)/h_c is
    linear, exactly; the polynomial is evaluated in the graph (Horner).
    Values per table node: t, 1/h, and c0..c3 of G = c0 + t (c1 + t (c2 + t c3))."""
    ng = model.n_geometry
    pieces = geometry_grid(model, n_points)
    nodes, rows = [], []
    for piece in pieces:
        samples = _geometry_samples(model, piece)
        G, dG = samples[:ng], samples[ng:]
        for j in range(piece.size - 1):
            h = piece[j + 1] - piece[j]
            g0, g1, m0, m1 = G[:, j], G[:, j + 1], h * dG[:, j], h * dG[:, j + 1]
            c2 = 3 * (g1 - g0) - 2 * m0 - m1
            c3 = 2 * (g0 - g1) + m0 + m1
            # between two cells' nodes (a gap of 2 delta h) the linear interpolant
            # blends two cells' coefficients, which is no Hermite polynomial
            # (error up to ~h |dG/ds|): keep that gap a few ulp of s_h wide
            # (1e-7 made it 2e-10 m, hit by ~1 in 5e6 lookups)
            delta = 1e-12
            for t in (delta, 1 - delta):
                nodes.append(piece[j] + t * h)
                rows.append(np.concatenate([[t, 1 / h], g0, m0, c2, c3]))
    values = np.array(rows).T
    table = ca.interpolant("lean_geometry", "linear", [np.array(nodes)], values.ravel(order="F"),
                           {"lookup_mode": ["binary"]})
    s = ca.MX.sym("s_h")
    v = table(s)
    t, inv_h = v[0], v[1]
    c0, c1, c2, c3 = (v[2 + i * ng:2 + (i + 1) * ng] for i in range(4))
    G = c0 + t * (c1 + t * (c2 + t * c3))
    dG = inv_h * (c1 + t * (2 * c2 + 3 * t * c3))
    return ca.Function("lean_geometry_tables", [s], [ca.vertcat(G, dG)]), np.concatenate(pieces)


def geometry_table_error(model: ModelFunctions, n_points: int = GEOMETRY_GRID_POINTS,
                         n_check: int = 20000) -> dict:
    """Largest |table - exact| of G and of dG/ds_h over n_check points (the
    interval's interior, offset from the nodes), absolute and relative to
    max|G| resp. max|dG/ds_h| per entry."""
    table, grid = geometry_table(model, n_points)
    lo, hi = model.s_h_range_values
    s = lo + (hi - lo) * (np.arange(n_check) + 0.37) / n_check
    exact = _geometry_samples(model, s)
    approx = np.asarray(table.map(n_check)(ca.DM(s).T), dtype=float)
    ng = model.n_geometry
    err = np.abs(approx - exact)
    scale = np.maximum(np.max(np.abs(exact), axis=1), 1e-12)
    rel = np.max(err, axis=1) / scale
    return {"n_points": int(grid.size), "spacing": float(grid[1] - grid[0]),
            "G_abs": float(np.max(err[:ng])), "dG_abs": float(np.max(err[ng:])),
            "G_rel": float(np.max(rel[:ng])), "dG_rel": float(np.max(rel[ng:])),
            "psi0_ref_abs": float(np.max(err[model.g_psi0_ref])),
            "psi0_ref_slope_abs": float(np.max(err[ng + model.g_psi0_ref]))}


def computed_stages(n_stages: int, every: int) -> list[int]:
    """Stages whose second-order data is computed: 0, m, 2m, ... and the last
    (so no stage is extrapolated)."""
    if int(every) < 1:
        raise ValueError(f"every must be >= 1, got {every!r}")
    return sorted(set(range(0, int(n_stages), int(every))) | {int(n_stages) - 1})


def interpolation_matrix(n_stages: int, every: int, kind: str = "linear") -> np.ndarray:
    """B (N x N) with da_z[:, i] = sum_j da_z[:, j] B[j, i] over the computed
    stages j (computed_stages; zero rows at the others, the unit column at a
    computed stage).  In the stage index (the stages are uniform in tau):
    "linear" between the two computed neighbours, "cubic" the Lagrange
    polynomial through the four nearest computed stages (two on each side
    where there are, else shifted inwards; fewer nodes if fewer computed)."""
    if kind not in INTERPOLATIONS:
        raise ValueError(f"interpolation must be one of {INTERPOLATIONS}, got {kind!r}")
    nodes = computed_stages(n_stages, every)
    B = np.zeros((n_stages, n_stages))
    for i in range(n_stages):
        if i in nodes:
            B[i, i] = 1.0
            continue
        right = next(k for k, j in enumerate(nodes) if j > i)  # position of the first node after i
        if kind == "linear":
            window = nodes[right - 1:right + 1]
        else:
            start = min(max(right - 2, 0), max(len(nodes) - 4, 0))
            window = nodes[start:start + 4]
        for j in window:  # Lagrange basis polynomial of node j at i
            B[j, i] = np.prod([(i - k) / (j - k) for k in window if k != j])
    return B


def count_flops(function: ca.Function) -> int:
    """Floating-point operations of one call, counted on the expanded SX graph:
    every instruction that is not an input, output, constant or a call.  The
    calls are the geometry table's interpolant (lean update only; its lookup
    and 2 x 70 multiply-adds per stage are not included: ~6k flops at N = 20)."""
    sx = function.expand() if function.is_a("MXFunction") else function
    skipped = (ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST, ca.OP_PARAMETER, ca.OP_CALL)
    return sum(1 for k in range(sx.n_instructions()) if sx.instruction_id(k) not in skipped)


# The forward-difference tangent's shifted point (x + h dx, G + h dG): its
# trigonometric functions of theta and psi0 and the friction's tanh are not
# re-evaluated but continued from the base point's by the addition theorems,
# sin(a + e) = sin a C(e) + cos a S(e), cos(a + e) = cos a C(e) - sin a S(e),
# tanh(b + d) = (tanh b + T(d)) / (1 + tanh b T(d)), with the Taylor series
# S, C, T of the shift's sin, cos, tanh.  The shift is tiny by construction:
# |e| = h |dx_j| <= 1e-5 (h = 1e-5 / max(1, |direction|_inf)) and |d| = |e| /
# FRICTION_SMOOTHING_VELOCITY <= 1e-2, so the series below are exact to
# round-off (first dropped terms: e^7 / 5040 ~ 2e-39 relative to S; 1382 d^11
# / 155925 ~ 1e-24 relative to T).  Saves 2 sincos and 1 tanh per stage
# (callgrind, README "Where its time goes").  LeanCGMRESBuilder(...,
# trig_continuation=False) re-evaluates them (the measurements' "before").
#
# reciprocals=True (default): a's value and gradient with each division x / m
# by a non-constant m written x * (1 / m), one reciprocal per divisor (most of
# a's 17 divisions per gradient are by the mass coefficient m_c): fewer
# divisions, round-off of 1 ulp more per quotient.
_SHIFT_SIN = (1.0, -1.0 / 6, 1.0 / 120)                   # S(e) = e (1 + e^2 (-1/6 + e^2/120))
_SHIFT_COS = (1.0, -1.0 / 2, 1.0 / 24, -1.0 / 720)        # C(e) = 1 - e^2/2 + e^4/24 - e^6/720
_SHIFT_TANH = (1.0, -1.0 / 3, 2.0 / 15, -17.0 / 315, 62.0 / 2835)  # T(d) = d - d^3/3 + ...


def _odd_series(coefficients, e):
    """sum_k c_k e^(2k+1) by Horner in e^2."""
    e2, acc = e * e, 0
    for c in reversed(coefficients):
        acc = acc * e2 + c
    return acc * e


def _even_series(coefficients, e):
    e2, acc = e * e, 0
    for c in reversed(coefficients):
        acc = acc * e2 + c
    return acc


def _replay_shifted(function: ca.Function, base, shift, angles, rates, reciprocals=False) -> tuple[list, int]:
    """Outputs of the SX ``function`` at the inputs base + shift (lists of SX,
    one per input), re-executing its instruction list, with sin / cos of the
    entries ``angles`` ((input, nz) pairs) continued from the base point by the
    addition theorems and tanh(entry / c) of the entries ``rates`` likewise
    (c a constant divisor, as the friction's tanh(dtheta / v_s)).  Returns the
    outputs and the number of operations continued (the caller checks it:
    a model that spells its trig differently must not silently fall back)."""
    point = base if shift is None else [b + d for b, d in zip(base, shift)]
    work = [None] * function.sz_w()
    version = [0] * function.sz_w()  # instruction that last wrote the slot
    inverse = {}  # (slot, version) -> 1 / its value (reciprocals)
    origin = {}  # work slot -> ("in", i, nz) straight from an input, ("div", i, nz, c) entry / c
    constants = {}  # work slot -> the constant it holds
    nonzeros = [[ca.SX(0)] * function.nnz_out(i) for i in range(function.n_out())]
    continued = 0
    for k in range(function.n_instructions()):
        op, ins, res = function.instruction_id(k), function.instruction_input(k), function.instruction_output(k)
        if op == ca.OP_INPUT:
            work[res[0]] = point[ins[0]][ins[1]]
            version[res[0]] = k
            origin[res[0]] = ("in", ins[0], ins[1])
            continue
        if op == ca.OP_OUTPUT:
            nonzeros[res[0]][res[1]] = work[ins[0]]
            continue
        src = origin.get(ins[0]) if ins else None
        if op == ca.OP_CONST:
            value = ca.SX(function.instruction_constant(k))
            new_origin = None
        elif op in (ca.OP_SIN, ca.OP_COS) and src is not None and src[0] == "in" and src[1:] in angles:
            i, nz = src[1:]
            a, e = base[i][nz], shift[i][nz]
            s, c = ca.sin(a), ca.cos(a)
            S, C = _odd_series(_SHIFT_SIN, e), _even_series(_SHIFT_COS, e)
            value = s * C + c * S if op == ca.OP_SIN else c * C - s * S
            continued, new_origin = continued + 1, None
        elif op == ca.OP_TANH and src is not None and src[0] == "div" and src[1:3] in rates:
            i, nz, divisor = src[1:]
            tb, T = ca.tanh(base[i][nz] / divisor), _odd_series(_SHIFT_TANH, shift[i][nz] / divisor)
            value = (tb + T) / (1 + tb * T)
            continued, new_origin = continued + 1, None
        elif reciprocals and op == ca.OP_DIV and ins[1] not in constants:
            key = (ins[1], version[ins[1]])
            if key not in inverse:
                # 0.5 (2 / m): exactly 1 / m, spelled so that CasADi does not
                # simplify x * (1 / m) back to x / m
                inverse[key] = 0.5 * (2 / work[ins[1]])
            value, new_origin = work[ins[0]] * inverse[key], None
        else:
            args = [work[j] for j in ins]
            value = ca.SX.unary(op, args[0]) if len(args) == 1 else ca.SX.binary(op, args[0], args[1])
            new_origin = None
            if op == ca.OP_DIV and src is not None and src[0] == "in" and ins[1] in constants:
                new_origin = ("div", src[1], src[2], constants[ins[1]])
        work[res[0]] = value
        version[res[0]] = k
        origin.pop(res[0], None)
        if new_origin is not None:
            origin[res[0]] = new_origin
        if op == ca.OP_CONST:
            constants[res[0]] = function.instruction_constant(k)
        else:
            constants.pop(res[0], None)
    outs = [ca.SX(function.sparsity_out(i), ca.vertcat(*nz) if nz else ca.SX(0, 1))
            for i, nz in enumerate(nonzeros)]
    return outs, continued


class LeanCGMRESBuilder(CGMRESBuilder):
    """C/GMRES update with tabulated geometry, exact F, Gauss-Newton F_U v."""

    def __init__(self, model: ModelFunctions, n_horizon: int, kmax: int, bounded: bool = False,
                 grid_points: int = GEOMETRY_GRID_POINTS, tangent: str = "exact", *,
                 half_horizon_tangent: bool = False, warm: bool = False, every: int | None = None,
                 interpolation: str | None = None, kink_guard: bool = True,
                 runtime_p: bool = False, geometry_input: bool = False, tangent_stages: int | None = None,
                 trig_continuation: bool = True, reciprocals: bool = True):
        """tangent, half_horizon_tangent / tangent_stages, warm, every,
        interpolation, kink_guard: the update's algorithm (the comments above
        TANGENTS; a named variant's are updates.resolve(name).lean_options()).
        trig_continuation, reciprocals: the speed levers of the difference
        tangent (the comments above _SHIFT_SIN); both on in every variant."""
        # The parent's plain functions (residual, cost) keep the exact geometry:
        # the optimality checks measure against the untabulated problem.
        # geometry_input = False (RollingController): p is compiled in (the
        # CasADi table is the geometry of model.p); runtime_p only gives the
        # public functions the same signature as CGMRESBuilder(runtime_p=True):
        # a last input "p", unused.
        # geometry_input = True (the native C core): p is a real run-time input
        # of the dynamics, and the update takes the tabulated [G; dG/ds_h] at
        # the N + 1 stage points of stage_points_function() as a further last
        # input "geometry" (2 NG x (N + 1)); the C core builds the same cubic
        # Hermite table from its run-time p at rc_solver_create
        # (controller/core/c/rc_lean.c, the same nodes and formulas as geometry_table).
        self.geometry_input = bool(geometry_input)
        super().__init__(model, n_horizon, kmax, bounded, derivative="difference",
                         runtime_p=self.geometry_input)
        if runtime_p and not self.geometry_input:
            self.runtime_p = True
            self._p_mx = ca.MX.sym("p", self.NP)
        self.derivative = "lean"
        self.trig_continuation, self.reciprocals = bool(trig_continuation), bool(reciprocals)
        if tangent not in TANGENTS:
            raise ValueError(f"tangent must be one of {TANGENTS}, got {tangent!r}")
        # every=m: the second-order term at computed_stages only, interpolated between
        self.every, self.interpolation, self.guard = None, None, False
        if every is not None:
            kind = "linear" if interpolation is None else interpolation
            if tangent not in ("exact", "difference") or kind not in INTERPOLATIONS or int(every) < 1 \
                    or half_horizon_tangent or tangent_stages is not None:
                raise ValueError(f"every={every!r}, interpolation={interpolation!r} needs every >= 1, an "
                                 f"interpolation of {INTERPOLATIONS} and tangent 'exact' or 'difference' at "
                                 f"every stage, got tangent {tangent!r}")
            self.every, self.interpolation, self.guard = int(every), kind, bool(kink_guard)
        elif interpolation is not None:
            raise ValueError(f"interpolation={interpolation!r} needs every=m")
        self.warm_residual = bool(warm)
        if self.warm_residual and tangent in ("state", "geometry"):
            raise ValueError(f"tangent {tangent!r} has no warm form")
        if half_horizon_tangent and tangent_stages is None:
            tangent_stages = (self.N + 1) // 2
        self.tangent = tangent
        # tangent_stages M: the tangent's second-order term at the first M
        # stages only, Gauss-Newton at the others (None: all stages)
        self.tangent_stages = self.N if tangent_stages is None else max(0, min(int(tangent_stages), self.N))
        if self.geometry_input:
            self.table, self.grid = None, np.concatenate(geometry_grid(model, grid_points))
        else:
            self.table, self.grid = geometry_table(model, grid_points)
        self._build_lean_stage_functions()

    def _stage_function(self, name, ins, outs):
        """SX stage function; with geometry_input p is its last input, bound
        to the update's p symbol (as CGMRESBuilder does with runtime_p)."""
        outs = ca.cse([ca.SX(o) for o in outs])
        if self.geometry_input:
            return _BoundP(ca.Function(name, [*ins, self._p], outs), self._p_mx)
        return ca.Function(name, ins, outs)

    # ------------------------------------------------------------------------
    def _augmented_cost(self, x, w, G, weights):
        """Stage cost L (+ the dummy input's penalty and adjoined bound)."""
        q, r, u_max, r_dummy = weights[0:4], weights[4], weights[5], weights[6]
        err = x - self._reference_state(G[self.model.g_psi0_ref])
        L = ca.dot(q, err * err) + r * w[0] * w[0]
        if self.bounded:
            L = L - r_dummy * w[1] + w[2] * (w[0] ** 2 + w[1] ** 2 - u_max ** 2)
        return L

    @staticmethod
    def _fz_transpose_times(a_z, lam, nw):
        """f_z' lam for f = [x2, x3, a, u]: size 4 + nw."""
        out = [lam[_ROW_A] * a_z[0], lam[_ROW_A] * a_z[1], lam[0] + lam[_ROW_A] * a_z[2],
               lam[1] + lam[_ROW_A] * a_z[3], lam[3] + lam[_ROW_A] * a_z[4]]
        return ca.vertcat(*out, *([0] * (nw - 1)))

    @staticmethod
    def _fz_times(a_z, dx, du):
        """f_z [dx; du]."""
        return ca.vertcat(dx[2], dx[3], ca.dot(a_z[:NX], dx) + a_z[NX] * du, du)

    def _model_gradient_function(self, with_geometry: bool) -> ca.Function:
        """(x, u, G, p) -> (a, gradient of a in (x, u[, G])) of the model's dynamics."""
        xs, us, Gs = ca.SX.sym("x", NX), ca.SX.sym("u"), ca.SX.sym("G", self.NG)
        ps = ca.SX.sym("p", self.NP)
        a = self.model.dynamics(xs, us, Gs, ps)[_ROW_A]
        wrt = ca.vertcat(xs, us, Gs) if with_geometry else ca.vertcat(xs, us)
        return ca.Function("a_and_gradient", [xs, us, Gs, ps], [a, ca.gradient(a, wrt)])

    def _value_and_gradient(self, x, u, G):
        """a and its gradient in (x, u, G) with reciprocals (the reciprocals option)."""
        (a, a_zG), _ = _replay_shifted(self._model_gradient_function(True), [x, u, G, ca.SX(self._p)], None,
                                       angles=set(), rates=set(), reciprocals=True)
        return a, a_zG

    def _shifted_gradient(self, x, u, G, ex, eu, eG):
        """a_z at (x + ex, u + eu, G + eG) with the trig functions of theta,
        psi0 and the friction's tanh continued from (x, u, G) (_replay_shifted)."""
        p = ca.SX(self._p)
        (_, shifted), continued = _replay_shifted(
            self._model_gradient_function(False), [x, u, G, p], [ex, eu, eG, ca.SX.zeros(self.NP)],
            angles={(0, 0), (0, 1)}, rates={(0, 2)}, reciprocals=self.reciprocals)
        if continued == 0:
            raise ValueError("the model's dynamics have no sin/cos of theta, psi0 or tanh of dtheta to continue; "
                             "pass trig_continuation=False")
        self.trig_continued = continued
        return shifted

    def _build_lean_stage_functions(self):
        nw, NG = self.nw, self.NG
        x, dx = ca.SX.sym("x", NX), ca.SX.sym("dx", NX)
        lam, dlam = ca.SX.sym("lam", NX), ca.SX.sym("dlam", NX)
        w = ca.SX.sym("w", nw)
        G, dG = ca.SX.sym("G", NG), ca.SX.sym("dG", NG)
        dtau, ddtau = ca.SX.sym("dtau"), ca.SX.sym("ddtau")
        weights = ca.SX.sym("weights", 7)
        u = w[0]
        # warm_residual: the direction of the tangent includes the warm start's
        # input rate dw = Udot_prev of the stage (du = dw[0])
        dw = ca.SX.sym("dw", nw) if self.warm_residual else ca.SX.zeros(nw)
        du = dw[0]
        dw_in = [dw] if self.warm_residual else []
        f = self.model.dynamics(x, u, G, self._p)
        check_rolling_dynamics(f, x, u, "lean update")
        a = f[_ROW_A]
        z = ca.vertcat(x, u)
        a_zG = ca.gradient(a, ca.vertcat(z, G))  # one reverse sweep: a_z and a_G
        if self.reciprocals:
            a, a_zG = self._value_and_gradient(x, u, G)
            f = ca.vertcat(f[0], f[1], a, f[3])
        a_z, a_G = a_zG[:NX + 1], a_zG[NX + 1:]
        # forward sweep stage with the time tangent (U fixed: du = 0, unless warm_residual)
        df = self._fz_times(a_z, dx, du) + ca.vertcat(0, 0, ca.dot(a_G, dG), 0)
        stage_data = [a_z]
        if self.tangent == "exact":
            # d/dt a_z along (dx, dG): forward mode over the reverse sweep
            if self.warm_residual:
                stage_data.append(ca.jtimes(a_z, ca.vertcat(x, u, G), ca.vertcat(dx, du, dG)))
            else:
                stage_data.append(ca.jtimes(a_z, ca.vertcat(x, G), ca.vertcat(dx, dG)))
        elif self.tangent == "state":
            stage_data.append(ca.jtimes(a_z, x, dx))
        elif self.tangent == "geometry":
            stage_data.append(ca.jtimes(a_z, G, dG))
        elif self.tangent == "difference":
            # the same by a forward difference: a second reverse sweep (a_z only)
            # at (x + h dx, G + h dG), h = 1e-5 / max(1, |(dx, dG)|_inf).  Not the
            # sqrt(eps) step: the difference divides round-off by h, and two
            # builds of the same loop (C core with p at run time, Python with
            # p folded) drifted apart by 4e-8 relative in u with h = 1e-7; the
            # truncation error ~h (1e-5 of a term worth < 1 % of the loop) is
            # below what the closed loop shows.
            moved, by = (ca.vertcat(x, u, G), ca.vertcat(dx, du, dG)) if self.warm_residual else \
                (ca.vertcat(x, G), ca.vertcat(dx, dG))
            h = 1e-5 / ca.fmax(ca.norm_inf(by), 1)
            if self.trig_continuation:
                shifted = self._shifted_gradient(x, u, G, h * dx, h * du, h * dG)
            else:
                shifted = ca.substitute(ca.gradient(a, z), moved, moved + h * by)
            stage_data.append((shifted - a_z) / h)
        D = ca.vertcat(*stage_data)
        self.n_lean_data = int(D.numel())
        outs = [x + dtau * f, dx + ddtau * f + dtau * df, x, dx, D]
        self.lean_forward = self._stage_function("lean_forward", [x, dx, w, *dw_in, G, dG, dtau, ddtau], outs)
        # first stage: its rate f(x_0, u_0, G_0) is the plant's xdot, the
        # tangent's initial value (saves one dynamics evaluation)
        first = [ca.substitute(o, dx, f) for o in outs] + [f]
        self.lean_forward_first = self._stage_function("lean_forward_first", [x, w, *dw_in, G, dG, dtau, ddtau],
                                                       first)
        # the same stage without the tangent's second-order term (zeros in its place)
        gn_outs = outs[:4] + [ca.vertcat(a_z, ca.SX.zeros(self.n_lean_data - (NX + 1)))]
        self.lean_forward_gn = self._stage_function("lean_forward_gn", [x, dx, w, *dw_in, G, dG, dtau, ddtau],
                                                    gn_outs)
        gn_first = [ca.substitute(o, dx, f) for o in gn_outs] + [f]
        self.lean_forward_first_gn = self._stage_function("lean_forward_first_gn",
                                                          [x, w, *dw_in, G, dG, dtau, ddtau], gn_first)

        # backward sweep stage: exact costate and F from a_z, tangents
        Dsym = ca.SX.sym("D", self.n_lean_data)
        a_z_in = Dsym[:NX + 1]
        L = self._augmented_cost(x, w, G, weights)
        zw = ca.vertcat(x, w)
        Lz = ca.gradient(L, zw)
        Hz = Lz + self._fz_transpose_times(a_z_in, lam, nw)
        dLz = ca.jtimes(Lz, ca.vertcat(x, w, G), ca.vertcat(dx, dw, dG))  # L is quadratic: cheap
        dHz = dLz + self._fz_transpose_times(a_z_in, dlam, nw)
        if self.tangent != "gauss-newton":
            da_z = Dsym[NX + 1:]
            dHz = dHz + ca.vertcat(lam[_ROW_A] * da_z, *([0] * (nw - 1)))
        outs = [lam + dtau * Hz[:NX], dlam + ddtau * Hz[:NX] + dtau * dHz[:NX], Hz[NX:], dHz[NX:]]
        self.lean_backward = self._stage_function("lean_backward",
                                                  [lam, dlam, x, dx, w, *dw_in, G, dG, Dsym, dtau, ddtau, weights],
                                                  outs)
        # L_ww of the stage (x-block is diag(2 q), x-w block is zero)
        self._Lww = ca.Function("lean_Lww", [w, weights], [ca.hessian(L, w)[0]])
        self.gmres_lean = self._lean_gmres_function()

    def _lean_gmres_function(self):
        """GMRES on M Udot = b, M v the Gauss-Newton F_U v:
        dx_0 = 0, dx_{i+1} = dx_i + dtau f_z,i [dx_i; v_i]; dlam_N = P dx_N,
        g_i = L_zz,i [dx_i; v_i] + f_z,i' dlam_{i+1}, (M v)_i = g_i[w],
        dlam_i = dlam_{i+1} + dtau g_i[x]."""
        N, nw = self.N, self.nw
        A = ca.SX.sym("a_z", NX + 1, N)
        W = ca.SX.sym("W", nw, N)
        F = ca.SX.sym("F", nw, N)
        dF = ca.SX.sym("dF_time", nw, N)
        guess = ca.SX.sym("Udot_guess", self.nU)
        dtau, zeta = ca.SX.sym("dtau"), ca.SX.sym("zeta")
        weights = ca.SX.sym("weights", 7)
        P = ca.SX.sym("P", NX, NX)
        two_q = 2 * weights[0:4]
        Lww = [self._Lww(W[:, i], weights) for i in range(N)]

        def matvec(v):
            dx = ca.SX.zeros(NX)
            xs = []
            for i in range(N):
                xs.append(dx)
                dx = dx + dtau * self._fz_times(A[:, i], dx, v[i * nw])
            dlam = P @ dx
            out = [None] * N
            for i in reversed(range(N)):
                vi = v[i * nw:(i + 1) * nw]
                g = self._fz_transpose_times(A[:, i], dlam, nw)
                out[i] = g[NX:] + Lww[i] @ vi
                dlam = dlam + dtau * (g[:NX] + two_q * xs[i])
            return ca.vertcat(*out)

        b = -zeta * ca.vec(F) - ca.vec(dF)
        Udot, est = gmres_fixed(matvec, b, guess, self.kmax, CASADI_OPS, breakdown_rtol=GMRES_BREAKDOWN_RTOL)
        return ca.Function("lean_gmres", [A, W, F, dF, guess, dtau, zeta, weights, P],
                           ca.cse([Udot, est]))

    # ------------------------------------------------------------------------
    def _sweeps(self, U, x, t, par, terminal, geometry=None, Udot=None):
        """Forward and backward sweeps at (U, x, t): F and its time tangent
        F_x xdot + F_t (nw x N each), the stage data, and what the outputs need.
        geometry: the tabulated [G; dG/ds] at the stage points (geometry_input).
        Udot (warm_residual only): the direction of U in the tangent."""
        N, NG = self.N, self.NG
        weights = self._weights(par)
        s, ds, dtau, ddtau, s_N, ds_N = self._stage_schedule(t, par, terminal=True)
        if geometry is None:
            GT = self.table.map(N + 1)(ca.horzcat(s, s_N))      # [G; dG/ds] at the stages and at t + T
        else:
            GT = geometry
        G = GT[:NG, :N]
        dG = GT[NG:, :N] * ca.repmat(ds, NG, 1)
        psi_T = GT[self.model.g_psi0_ref, N]
        dpsi_T = GT[NG + self.model.g_psi0_ref, N] * ds_N
        W = ca.reshape(U, self.nw, N)
        if self.warm_residual:
            dW = ca.reshape(ca.MX.zeros(self.nU) if Udot is None else Udot, self.nw, N)
            dw_at = lambda lo, hi: [dW[:, lo:hi]]  # noqa: E731
        else:
            dw_at = lambda lo, hi: []  # noqa: E731
        M = self.tangent_stages
        first = self.lean_forward_first if M >= 1 else self.lean_forward_first_gn
        x_N, dx_N, xdot, D0, _ = (lambda o: (o[0], o[1], o[3], o[4], o[5]))(
            first(x, W[:, 0], *dw_at(0, 1), G[:, 0], dG[:, 0], dtau, ddtau))
        X, dX, D = [x], [xdot], [D0]
        if self.every is not None:
            kinks = self._interpolation_kinks(s, ds) if self.guard else {}
            x_N, dx_N = self._interpolated_forward(x_N, dx_N, W, dw_at, G, dG, dtau, ddtau, kinks, X, dX, D)
        # (else) stages 1 .. M-1 with the tangent, M .. N-1 without (Gauss-Newton)
        for name, stage, lo, hi in (("lean_forward_sweep", self.lean_forward, 1, max(M, 1)),
                                    ("lean_forward_sweep_gn", self.lean_forward_gn, max(M, 1), N)):
            if hi <= lo or self.every is not None:
                continue
            X_next, dX_next, X_seg, dX_seg, D_seg = stage.mapaccum(name, hi - lo, 2, {})(
                x_N, dx_N, W[:, lo:hi], *dw_at(lo, hi), G[:, lo:hi], dG[:, lo:hi], dtau, ddtau)
            x_N, dx_N = X_next[:, hi - lo - 1], dX_next[:, hi - lo - 1]
            X.append(X_seg), dX.append(dX_seg), D.append(D_seg)
        X, dX, D = ca.horzcat(*X), ca.horzcat(*dX), ca.horzcat(*D)
        if self.every is not None:
            D = self._interpolated_stage_data(D, kinks)
        P, dP = self._terminal_matrices(par, terminal)
        e_N = x_N - self._reference_state(psi_T)
        de_N = dx_N - self._reference_state(dpsi_T)
        rev = list(range(N - 1, -1, -1))
        _, _, F_rev, dF_rev = self.lean_backward.mapaccum("lean_backward_sweep", N, 2, {})(
            P @ e_N, dP @ e_N + P @ de_N, X[:, rev], dX[:, rev], W[:, rev],
            *[d[:, rev] for d in dw_at(0, N)], G[:, rev], dG[:, rev],
            D[:, rev], dtau, ddtau, weights)
        return {"F": F_rev[:, rev], "dF": dF_rev[:, rev], "D": D, "W": W, "G": G, "s": s, "dtau": dtau,
                "P": P, "weights": weights, "xdot": xdot}

    def _interpolated_forward(self, x_N, dx_N, W, dw_at, G, dG, dtau, ddtau, kinks, X, dX, D):
        """Forward sweep stages 1 .. N-1 of an "-every<m>" tangent (appends to
        X, dX, D; returns the state and tangent after the last stage): the
        full stage at computed_stages, the Gauss-Newton one between, or, at a
        stage whose interpolation window spans a kink (kinks[i], run time),
        the full one chosen by a CasADi conditional (only that branch runs).
        Stage by stage: the pattern alternates too often for mapaccum runs."""
        computed = set(computed_stages(self.N, self.every))
        if kinks:
            full, gn = self.lean_forward, self.lean_forward_gn
            if isinstance(full, _BoundP):  # geometry_input: p bound as the last input
                choice = _BoundP(ca.Function.conditional("lean_forward_at_kink", [gn.function], full.function),
                                 full.p)
            else:
                choice = ca.Function.conditional("lean_forward_at_kink", [gn], full)
        for i in range(1, self.N):
            args = (x_N, dx_N, W[:, i], *dw_at(i, i + 1), G[:, i], dG[:, i], dtau, ddtau)
            if i in computed:
                out = self.lean_forward(*args)
            elif i in kinks:
                out = choice(kinks[i], *args)  # index 0: Gauss-Newton, otherwise the full stage
            else:
                out = self.lean_forward_gn(*args)
            x_N, dx_N, X_i, dX_i, D_i = out
            X.append(X_i), dX.append(dX_i), D.append(D_i)
        return x_N, dx_N

    def _interpolation_kinks(self, s, ds):
        """{stage: flag} for the stages that are interpolated: 1 where the
        stage points spanned by the stage's interpolation window (nonzero rows of
        interpolation_matrix) contain a kink of the direction (dx, du, dG),
        else 0 (the window widened by one stage each side).  Kinks: the end
        of the schedule (d s_h/dt jumps to 0 there, and U-dot with it: at t =
        9.5 s the unguarded interpolation failed the IPOPT 2x rule, 4.4x with
        m = 3) and the geometry's kink (dG/ds_h jumps; with geometry_input
        from the run-time p).  The stage points' s_h never decrease along
        the horizon."""
        B = interpolation_matrix(self.N, self.every, self.interpolation)
        # Of geometry_breakpoints only s_h = k l0 + pi r_c (the head part's last
        # link end at the backbone joint pi r_c) is a kink that shows: dG/ds_h
        # jumps by 5.5 there, by <= 1e-4 at the others (measured, default robot,
        # m0 = 0.2 / h_c = 0.27 and k = 4 alike; README).  Guarding those too
        # computed a stage pair most of the time (a kink every 1.4 s, horizon 1 s)
        # and cost the speed-up (lean-fwi2 at N = 20: 5.3x instead of 5.5x).
        lo_hi = self.model.s_h_range(self._p_mx) if self.geometry_input else self.model.s_h_range_values
        points = [lo_hi[0] + 0.5 * lo_hi[1]]
        computed = set(computed_stages(self.N, self.every))
        kinks, spans = {}, {}
        for i in range(self.N):
            if i in computed:
                continue
            window = np.flatnonzero(B[:, i])
            # one stage more on each side: U-dot (the previous plan's rate) has its
            # jump a stage off the schedule end's (measured, t = 9.5 s)
            a, b = max(int(window.min()) - 1, 0), min(int(window.max()) + 1, self.N - 1)
            if (a, b) not in spans:  # stages of one bracket share it
                flag = ca.ne(ds[a] == 0, ds[b] == 0)
                for point in points:
                    flag = ca.logic_or(flag, ca.logic_and(s[a] < point, point < s[b]))
                spans[a, b] = flag
            kinks[i] = spans[a, b]
        return kinks

    def _interpolated_stage_data(self, D, kinks):
        """D with the second-order rows (after a_z) of the Gauss-Newton stages
        filled in from the computed ones (interpolation_matrix, a constant
        sparse matrix: only its nonzeros cost flops); a stage with its kink
        flag set keeps its own (computed) data."""
        B = ca.sparsify(ca.DM(interpolation_matrix(self.N, self.every, self.interpolation)))
        second = ca.mtimes(D[NX + 1:, :], B)
        if kinks:
            second = ca.horzcat(*[ca.if_else(kinks[i], D[NX + 1:, i], second[:, i]) if i in kinks
                                  else second[:, i] for i in range(self.N)])
        return ca.vertcat(D[:NX + 1, :], second)

    def _geometry_symbol(self):
        return ca.MX.sym("geometry", 2 * self.NG, self.N + 1) if self.geometry_input else None

    def _public(self, name, inputs, outputs, input_names, output_names, geometry):
        """CGMRESBuilder._function (p last with runtime_p), then "geometry" if given."""
        if geometry is None:
            return self._function(name, inputs, outputs, input_names, output_names)
        return ca.Function(name, [*inputs, self._p_mx, geometry], outputs,
                           [*input_names, "p", "geometry"], list(output_names))

    def lean_residual_function(self) -> ca.Function:
        """(U, x, t, params, terminal[, p, geometry]) -> (F, F_x xdot + F_t, xdot)
        of the lean sweeps (tabulated geometry; xdot the plant rate with input U[0])."""
        U, x, t, par, terminal = self._plain_symbols()
        geometry = self._geometry_symbol()
        sw = self._sweeps(U, x, t, par, terminal, geometry)
        return self._public("lean_residual", [U, x, t, par, terminal],
                            [ca.vec(sw["F"]), ca.vec(sw["dF"]), sw["xdot"]],
                            ["U", "x", "t", "params", "terminal"], ["F", "dF_time", "xdot"], geometry)

    def warm_tangent_function(self) -> ca.Function:
        """warm_residual only: (U, Udot, x, t, params, terminal[, p, geometry])
        -> (F, dF) with dF = F_x xdot + F_t + F_U Udot of the lean sweeps (the
        second-order term at the tangent's stages): the right-hand side of the
        update's GMRES is -zeta F - dF at Udot = Udot_prev."""
        if not self.warm_residual:
            raise ValueError("warm_tangent_function needs a warm builder (warm=True)")
        U, x, t, par, terminal = self._plain_symbols()
        Udot = ca.MX.sym("Udot", self.nU)
        geometry = self._geometry_symbol()
        sw = self._sweeps(U, x, t, par, terminal, geometry, Udot=Udot)
        return self._public("lean_warm_tangent", [U, Udot, x, t, par, terminal],
                            [ca.vec(sw["F"]), ca.vec(sw["dF"])],
                            ["U", "Udot", "x", "t", "params", "terminal"], ["F", "dF"], geometry)

    def stage_points_function(self) -> ca.Function:
        """(t, params) -> s_h at the N stage times and at t + T (1 x (N + 1)):
        where the C core looks up the geometry table for one update."""
        t, par = ca.MX.sym("t"), ca.MX.sym("params", NPAR)
        s, _, _, _, s_N, _ = self._stage_schedule(t, par, terminal=True)
        return ca.Function("rc_lean_stages", [t, par], [ca.horzcat(s, s_N)], ["t", "params"], ["s_h"])

    def geometry_slope_function(self) -> ca.Function:
        """(s_h, p) -> [G; dG/ds_h] (2 NG) of the exact geometry: the table's samples."""
        s, p = ca.SX.sym("s_h"), ca.SX.sym("p", self.NP)
        G = self.model.geometry(s, p)
        return ca.Function("rc_geometry_slope", [s, p], ca.cse([ca.vertcat(G, ca.jacobian(G, s))]),
                           ["s_h", "p"], ["G_and_slope"])

    def update_function(self) -> ca.Function:
        """Same signature and outputs as CGMRESBuilder.update_function()
        (geometry_input: a further last input "geometry", after "p")."""
        U_prev, Udot_prev, x, t, elapsed, par, terminal = self._symbols()
        geometry = self._geometry_symbol()
        U = U_prev + elapsed * Udot_prev
        if self.warm_residual:
            # omega = params["warm_weight"] in [0, 1] (set per step by the warm
            # guard, RollingController.step / rc_step): the tangent is taken along
            # (dx, omega Udot_prev, dG), so dF = F_x xdot + F_t + omega F_U Udot_prev,
            # and GMRES (Gauss-Newton M) starts from (1 - omega) Udot_prev:
            # omega = 1: from zero, M dUdot = -zeta F - dF, Udot = Udot_prev + dUdot,
            #   the defect correction carried across updates (lean-fw);
            # omega = 0: lean-fd's update exactly (tangent along (dx, dG), GMRES on
            #   M Udot = -zeta F - dF warm-started at Udot_prev).
            # One graph for both: the generated C calls lean_gmres with its guess
            # as an input either way (the matvec of the guess is paid by both).
            omega = par[_PAR["warm_weight"]]
            sw = self._sweeps(U, x, t, par, terminal, geometry, Udot=omega * Udot_prev)
            step, gres = self.gmres_lean(sw["D"][:NX + 1, :], sw["W"], sw["F"], sw["dF"],
                                         (1 - omega) * Udot_prev, sw["dtau"], par[_PAR["zeta"]],
                                         sw["weights"], sw["P"])
            Udot = omega * Udot_prev + step
        else:
            sw = self._sweeps(U, x, t, par, terminal, geometry)
            Udot, gres = self.gmres_lean(sw["D"][:NX + 1, :], sw["W"], sw["F"], sw["dF"], Udot_prev,
                                         sw["dtau"], par[_PAR["zeta"]], sw["weights"], sw["P"])
        outs = self._outputs(U, Udot, ca.norm_2(ca.vec(sw["F"])), gres, sw["s"], sw["G"], par)
        return self._public("cg_update", [U_prev, Udot_prev, x, t, elapsed, par, terminal], outs,
                            UPDATE_INPUTS, UPDATE_OUTPUTS, geometry)
