"""Nonstationary LQ control along the gait schedule (paper Section 4.2).

A(t), B(t) = linearize(s_h(t)); S_f solves the algebraic Riccati equation
at t_end (eq. 45); the Riccati differential equation (eq. 31, with the input
weight r)

    -dS/dt = S A + A' S - S B B' S / r + Q,   S(t_end) = S_f

is integrated backward in time, once per schedule and weights (cached in
memory).  Default ("fixed"): classical RK4 with RICCATI_SUBSTEPS fixed steps
per grid interval of RICCATI_GRID_STEP, as ONE CasADi function per interval
(riccati_functions: robot parameters, weights and schedule are inputs) that
is compiled here and generated into the native controller FMU's C
(controller/core/codegen.py), so both solve the same sweep with the same
arithmetic; its gains match the CVODES solution to ~1e-10 relative on the
paper's scenarios (tests/test_rolling_core.py asserts 1e-8).  References:
CasADi's CVODES (BDF, rtol 1e-12; "cvodes") and scipy's Radau IIA
("radau", ~50x slower: every right-hand side is a Python call).  S(t)
between the output grid points is the cubic Hermite interpolant of S and
dS/dt (both exact at the grid points), so the law costs one spline
evaluation.  The law is
u = -B(t)' S(t) (x - x_d(t)) / r.  Outside the schedule interval S is held:
S_f after t_end (A, B are constant there and S_f is their stationary
solution) and S(t_start) before t_start.
"""
from __future__ import annotations

import bisect
import hashlib
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicHermiteSpline
from scipy.linalg import solve_continuous_are

from .model_functions import ModelFunctions
from .schedule import GaitSchedule, symbolic_s_h

__all__ = ["RiccatiSolution", "solve_riccati", "NSLQC"]

NX = 4
_CACHE: "OrderedDict[tuple, RiccatiSolution]" = OrderedDict()
_CACHE_SIZE = 16
_ZERO = np.zeros((NX, NX))

# The fixed-step sweep (also the C core's, via rc_generated.h): grid of S(t)
# and RK4 steps per grid interval.  Measured against CVODES (rtol 1e-12) on
# the paper's NSLQC scenario (Q = diag(1e7, 1, 1, 1)): gain error 5.6e-8
# with 1 step, 3.6e-9 with 2, ~2e-10 with 4.  The grid has at most
# RICCATI_MAX_INTERVALS intervals (bounded memory, 256 bytes per point in
# the C core: 5 MB); a longer schedule gets a coarser grid (and steps).
RICCATI_GRID_STEP = 2e-3
RICCATI_SUBSTEPS = 4
RICCATI_MAX_INTERVALS = 20000
_SWEEP_CACHE: dict = {}


def riccati_grid(duration: float, grid_step: float = RICCATI_GRID_STEP) -> np.ndarray:
    """Reversed-time grid tau_i = t_end - t_i of the sweep (the C core builds
    the same numbers: i * (duration / n), last = duration)."""
    n = min(max(1, int(np.ceil(duration / grid_step))), RICCATI_MAX_INTERVALS)
    return np.linspace(0.0, duration, n + 1)


def riccati_functions(model: ModelFunctions, substeps: int = RICCATI_SUBSTEPS):
    """(interval, rate): the fixed-step sweep as CasADi functions.

    rate(t, vec S, schedule, q, r, p) -> vec dS/dt (symmetrised), with
    schedule = (t_start, t_end, s_h_start, s_h_end), q = diag(Q);
    interval(vec S(t0), t0, h, schedule, q, r, p) -> (vec S(t0 - h), vec dS/dt
    there): ``substeps`` RK4 steps backward in time.  A(t), B(t) are
    evaluated once per distinct stage time (2 substeps + 1), since they
    dominate the cost (linearize is ~3500 of the rate's ~3650 operations)."""
    t, r = ca.SX.sym("t"), ca.SX.sym("r")
    S = ca.SX.sym("S", NX, NX)
    sched, q = ca.SX.sym("schedule", 4), ca.SX.sym("q", NX)
    p = ca.SX.sym("p", int(np.asarray(model.p).size))
    A, B = model.linearize(symbolic_s_h(t, sched[0], sched[1], sched[2], sched[3]), p)
    lin = ca.Function("rc_riccati_lin", [t, sched, p], ca.cse([ca.densify(A), ca.densify(B)]))
    Am, Bm = ca.SX.sym("A", NX, NX), ca.SX.sym("B", NX, 1)
    SB = S @ Bm
    dS = -(S @ Am) - Am.T @ S + (SB @ SB.T) / r - ca.diag(q)
    dS = 0.5 * (dS + dS.T)
    rate_AB = ca.Function("rc_riccati_rate_ab", [Am, Bm, ca.vec(S), q, r], ca.cse([ca.vec(dS)]))
    rate = ca.Function("rc_riccati_rate", [t, ca.vec(S), sched, q, r, p],
                       [rate_AB(*lin(t, sched, p), ca.vec(S), q, r)],
                       ["t", "S", "schedule", "q", "r", "p"], ["dS"])
    Sx, t0, h = ca.MX.sym("S", NX * NX), ca.MX.sym("t0"), ca.MX.sym("h")
    schx, qx, rx, px = ca.MX.sym("schedule", 4), ca.MX.sym("q", NX), ca.MX.sym("r"), ca.MX.sym("p", p.numel())
    k = h / substeps
    y = Sx
    AB_end = lin(t0, schx, px)
    for j in range(substeps):
        AB_start, AB_mid = AB_end, lin(t0 - (j + 0.5) * k, schx, px)
        AB_end = lin(t0 - (j + 1) * k, schx, px)
        # d/dtau S = -dS/dt in reversed time tau = t0 - t
        k1 = -rate_AB(*AB_start, y, qx, rx)
        k2 = -rate_AB(*AB_mid, y + (0.5 * k) * k1, qx, rx)
        k3 = -rate_AB(*AB_mid, y + (0.5 * k) * k2, qx, rx)
        k4 = -rate_AB(*AB_end, y + k * k3, qx, rx)
        y = y + (k / 6) * (k1 + 2 * k2 + 2 * k3 + k4)
    interval = ca.Function("rc_riccati_interval", [Sx, t0, h, schx, qx, rx, px],
                           [y, rate_AB(*AB_end, y, qx, rx)],
                           ["S", "t0", "h", "schedule", "q", "r", "p"], ["S_next", "dS_next"])
    return interval, rate


SWEEP_NAMES = ("rc_riccati_interval", "rc_riccati_rate")


def sweep_key(model: ModelFunctions) -> str:
    """Cache key of the compiled sweep functions (model graph, not p)."""
    return hashlib.sha256(model.linearize.serialize().encode() + f"|{model.k}|{RICCATI_SUBSTEPS}".encode()
                          + Path(__file__).read_bytes()).hexdigest()


def sweep_functions(model: ModelFunctions, search_dirs=()):
    """(interval, rate) compiled (cached on disk and per process; looked up in
    search_dirs first, e.g. a bundle's native/; the VM without a compiler)."""
    from .core import compiled as native
    key = sweep_key(model)
    if key not in _SWEEP_CACHE:
        functions = riccati_functions(model)
        _SWEEP_CACHE[key] = tuple(
            native.load_or_compile(lambda f=f: f, f.name(), f"{key}|{f.name()}", search_dirs=search_dirs)
            for f in functions)
    return _SWEEP_CACHE[key]


@dataclass
class RiccatiSolution:
    schedule: GaitSchedule
    S_f: np.ndarray           # stationary solution at t_end
    S_start: np.ndarray       # S(t_start)
    spline: object            # t -> vec(S(t)) on [t_start, t_end]
    solve_time: float         # s, wall clock of S_f and the backward integration
    method: str

    def S(self, t: float) -> np.ndarray:
        sch = self.schedule
        if t >= sch.t_end:
            return self.S_f
        if t <= sch.t_start:
            return self.S_start
        return self.spline(t).reshape(NX, NX)

    def S_and_rate(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(S(t), dS/dt) as 4 x 4 arrays; the rate is 0 outside the schedule
        interval where S is held (right derivative at t_start; at t_end it is
        0 from both sides since S_f solves the algebraic equation there)."""
        block, h = self.piece(t)
        h2 = h * h
        both = np.array([[h2 * h, h2, h, 1.0], [3.0 * h2, 2.0 * h, 1.0, 0.0]]) @ block
        return both[0].reshape(NX, NX), both[1].reshape(NX, NX)

    def piece(self, t: float) -> tuple[np.ndarray, float]:
        """(C, h) with vec S(t) = [h^3, h^2, h, 1] @ C (C: 4 x 16, the
        spline's cubic on the interval holding t, h = t - its left knot), so
        that S and its rate cost one small product (this runs at every NMPC
        step).  Outside [t_start, t_end) the held S as a constant cubic."""
        pieces = self.__dict__.get("_pieces_cache")
        if pieces is None:
            held_end, held_start = np.zeros((4, NX * NX)), np.zeros((4, NX * NX))
            held_end[3], held_start[3] = self.S_f.reshape(-1), self.S_start.reshape(-1)
            pieces = self.__dict__["_pieces_cache"] = (
                list(map(float, self.spline.x)), np.ascontiguousarray(self.spline.c), held_end, held_start)
        knots, coefficients, held_end, held_start = pieces
        sch = self.schedule
        if t >= sch.t_end:
            return held_end, 0.0
        if t < sch.t_start:
            return held_start, 0.0
        i = min(max(bisect.bisect_right(knots, t) - 1, 0), len(knots) - 2)
        return coefficients[:, i, :], t - knots[i]  # PPoly order: highest power first


def _linearization(model: ModelFunctions) -> ca.Function:
    """linearize(s_h) -> (A, B, psi0_d) with p folded in (fewer operations)."""
    s = ca.SX.sym("s_h")
    A, B = model.linearize(s, ca.DM(model.p))
    G = model.geometry(s, ca.DM(model.p))
    return ca.Function("lq_terms", [s], ca.cse([A, B, G[model.g_psi0_ref]]))


def _riccati_rate(model, schedule, Q, r):
    """(t, vec S) -> vec dS/dt, symmetric, as a CasADi function."""
    t = ca.SX.sym("t")
    S = ca.SX.sym("S", NX, NX)
    s = symbolic_s_h(t, schedule.t_start, schedule.t_end, schedule.s_h_start, schedule.s_h_end)
    A, B = model.linearize(s, ca.DM(model.p))
    SB = S @ B
    dS = -(S @ A) - A.T @ S + (SB @ SB.T) / r - ca.DM(Q)
    dS = 0.5 * (dS + dS.T)
    return ca.Function("riccati_rate", [t, ca.vec(S)], [ca.vec(dS)]), t, S, dS


def solve_riccati(model: ModelFunctions, schedule: GaitSchedule, Q, r: float,
                  rtol: float = 1e-12, grid_step: float = RICCATI_GRID_STEP, method: str = "fixed",
                  use_cache: bool = True, search_dirs=()) -> RiccatiSolution:
    """Backward Riccati solution for the schedule and weights (cached).
    method: "fixed" (default, the C core's sweep), "cvodes" or "radau"
    (references; rtol applies to these)."""
    Q = np.asarray(Q, dtype=float)
    if method not in ("fixed", "cvodes", "radau"):
        raise ValueError(f"method must be 'fixed', 'cvodes' or 'radau', got {method!r}")
    key = (model.key(), schedule, tuple(Q.reshape(-1)), float(r), float(rtol), float(grid_step), method)
    if use_cache and key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    started = time.perf_counter()
    A_f, B_f = (np.asarray(v) for v in model.linearize(schedule.s_h(schedule.t_end), model.p))
    S_f = solve_continuous_are(A_f, B_f, Q, np.array([[r]]))
    S_f = 0.5 * (S_f + S_f.T)
    scale = max(1.0, float(np.abs(S_f).max()))
    duration = schedule.t_end - schedule.t_start
    # integrate in reversed time tau = t_end - t, dS/dtau = -dS/dt, from S_f
    tau_grid = riccati_grid(duration, grid_step)
    n_grid = tau_grid.size
    if method == "fixed":
        values, rates = _fixed_sweep(model, schedule, Q, r, S_f, tau_grid, search_dirs)
        return _solution(schedule, S_f, values, rates, tau_grid, started, method, key, use_cache)
    rate, t_sym, S_sym, dS_sym = _riccati_rate(model, schedule, Q, r)
    if method == "cvodes":
        tau = ca.SX.sym("tau")
        ode = -ca.substitute(ca.vec(dS_sym), t_sym, schedule.t_end - tau)
        integrator = ca.integrator("riccati", "cvodes", {"x": ca.vec(S_sym), "t": tau, "ode": ode},
                                   0.0, tau_grid[1:], {"reltol": rtol, "abstol": rtol * scale,
                                                       "max_num_steps": 1_000_000})
        values = np.asarray(integrator(x0=S_f.reshape(-1, order="F"))["xf"])
        values = np.column_stack([S_f.reshape(-1, order="F"), values])
    else:
        sol = solve_ivp(lambda tau, y: -np.asarray(rate(schedule.t_end - tau, y)).reshape(-1),
                        (0.0, duration), S_f.reshape(-1, order="F"), method="Radau",
                        t_eval=tau_grid, rtol=max(rtol, 1e-10), atol=max(rtol, 1e-10) * scale)
        if not sol.success:
            raise RuntimeError(f"Riccati integration failed: {sol.message}")
        values = sol.y
    t_grid = schedule.t_end - tau_grid
    rates = np.asarray(rate.map(n_grid)(t_grid.reshape(1, -1), values))
    return _solution(schedule, S_f, values, rates, tau_grid, started, method, key, use_cache)


def _fixed_sweep(model, schedule, Q, r, S_f, tau_grid, search_dirs=()):
    """Grid values and rates (16 x n_grid, column-major vec) by the compiled
    fixed-step interval function (the C core's loop, rolling_core.c)."""
    interval, rate = sweep_functions(model, search_dirs)
    sched = [schedule.t_start, schedule.t_end, schedule.s_h_start, schedule.s_h_end]
    q, p = np.diag(Q).copy(), np.asarray(model.p, dtype=float)
    n_grid = tau_grid.size
    values, rates = np.empty((NX * NX, n_grid)), np.empty((NX * NX, n_grid))
    values[:, 0] = S_f.reshape(-1, order="F")
    rates[:, 0] = np.asarray(rate(schedule.t_end, values[:, 0], sched, q, r, p)[0]).reshape(-1)
    for i in range(n_grid - 1):
        t0 = schedule.t_end - tau_grid[i]
        S_next, dS_next = interval(values[:, i], t0, t0 - (schedule.t_end - tau_grid[i + 1]), sched, q, r, p)
        values[:, i + 1] = np.asarray(S_next).reshape(-1)
        rates[:, i + 1] = np.asarray(dS_next).reshape(-1)
    if not np.all(np.isfinite(values)):
        raise RuntimeError("Riccati sweep produced non-finite values")
    return values, rates


def _solution(schedule, S_f, values, rates, tau_grid, started, method, key, use_cache):
    t_grid = schedule.t_end - tau_grid
    # ascending time for the spline; vec is column-major, S is symmetric
    order = np.argsort(t_grid)
    spline = CubicHermiteSpline(t_grid[order], values[:, order].T, rates[:, order].T)
    S_start = values[:, -1].reshape(NX, NX, order="F")
    out = RiccatiSolution(schedule, S_f, 0.5 * (S_start + S_start.T), spline,
                          time.perf_counter() - started, method)
    if use_cache:
        _CACHE[key] = out
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
    return out


class NSLQC:
    """u = -B(t)' S(t) (x - x_d(t)) / r along the schedule of ``settings``
    (a resolved ControllerSettings)."""

    def __init__(self, model: ModelFunctions, settings, **riccati_options):
        self.model = model
        self.schedule = GaitSchedule.from_settings(settings)
        self.r = float(settings.r)
        self.Q = settings.Q
        self.riccati = solve_riccati(model, self.schedule, self.Q, self.r, **riccati_options)
        self._terms = _linearization(model)

    def linearization(self, s_h: float):
        """(A, B) at s_h."""
        A, B, _ = self._terms(s_h)
        return np.asarray(A), np.asarray(B)

    def reference(self, t: float):
        """(s_h(t), psi0_d(s_h(t)))"""
        s = self.schedule.s_h(t)
        return s, float(self._terms(s)[2])

    def gain(self, t: float) -> np.ndarray:
        _, B, _ = self._terms(self.schedule.s_h(t))
        return (np.asarray(B).reshape(-1) @ self.riccati.S(t)) / self.r

    def law(self, t: float, x) -> tuple[float, float, float]:
        """(u, s_h, psi0_d) at time t for state x."""
        s = self.schedule.s_h(t)
        _, B, psi_ref = self._terms(s)
        psi_ref = float(psi_ref)
        x_bar = np.asarray(x, dtype=float).reshape(-1).copy()
        x_bar[1] -= psi_ref
        K = (np.asarray(B).reshape(-1) @ self.riccati.S(t)) / self.r
        return -float(K @ x_bar), s, psi_ref
