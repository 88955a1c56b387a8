"""Nonstationary LQ control along the gait schedule (paper Section 4.2).

A(t), B(t) = linearize(s_h(t)); S_f solves the algebraic Riccati equation
at t_end (eq. 45); the Riccati differential equation (eq. 31, with the input
weight r)

    -dS/dt = S A + A' S - S B B' S / r + Q,   S(t_end) = S_f

is integrated backward in time, once per schedule and weights (cached in
memory), with a stiff integrator to tight tolerance: CasADi's CVODES (BDF,
Newton with the exact Jacobian, everything in C; about 25 ms for the paper's
10 s) by default, or scipy's Radau IIA (a cross-check, ~50x slower because
every right-hand side is a Python call).  S(t) between the output grid
points is the cubic Hermite interpolant of S and dS/dt (both exact at the
grid points), so the law costs one spline evaluation.  The law is
u = -B(t)' S(t) (x - x_d(t)) / r.  Outside the schedule interval S is held:
S_f after t_end (A, B are constant there and S_f is their stationary
solution) and S(t_start) before t_start.
"""
from __future__ import annotations

import bisect
import time
from collections import OrderedDict
from dataclasses import dataclass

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
                  rtol: float = 1e-12, grid_step: float = 2e-3, method: str = "cvodes",
                  use_cache: bool = True) -> RiccatiSolution:
    """Backward Riccati solution for the schedule and weights (cached)."""
    Q = np.asarray(Q, dtype=float)
    if method not in ("cvodes", "radau"):
        raise ValueError(f"method must be 'cvodes' or 'radau', got {method!r}")
    key = (model.key(), schedule, tuple(Q.reshape(-1)), float(r), float(rtol), float(grid_step), method)
    if use_cache and key in _CACHE:
        _CACHE.move_to_end(key)
        return _CACHE[key]
    started = time.perf_counter()
    A_f, B_f = (np.asarray(v) for v in model.linearize(schedule.s_h(schedule.t_end), model.p))
    S_f = solve_continuous_are(A_f, B_f, Q, np.array([[r]]))
    S_f = 0.5 * (S_f + S_f.T)
    scale = max(1.0, float(np.abs(S_f).max()))
    rate, t_sym, S_sym, dS_sym = _riccati_rate(model, schedule, Q, r)
    duration = schedule.t_end - schedule.t_start
    n_grid = max(2, int(np.ceil(duration / grid_step)) + 1)
    # integrate in reversed time tau = t_end - t, dS/dtau = -dS/dt, from S_f
    tau_grid = np.linspace(0.0, duration, n_grid)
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
