"""The experiments of the controller benchmarks, and what tests reuse of them.

A closed loop with the update timed and its plans recorded (run_nmpc, and
native_run for the C core), the disturbance-recovery search (a disturbance
trial from a saved controller state, largest_recovered_disturbance with its
criterion), the IPOPT optimality check of a plan (optimality_check), flops
of an update (update_flops, native_flops) and the NSLQC's Riccati solve time
(riccati_time).  Reports and the command line: controller/bench.py.
"""
from __future__ import annotations

import math
import statistics
import time

import numpy as np

from . import updates
from .closed_loop import simulate
from .model_functions import ModelFunctions
from .nslqc import solve_riccati
from .rolling import RollingController
from .schedule import GaitSchedule
from .settings import RUNTIME_PARAMETER_NAMES, ControllerSettings

# The Fig. 13 setting (N = 20, kmax = 5, 1 ms): the reference closed loop of the benchmarks.
REFERENCE = dict(n_horizon=20, kmax=5)
REFERENCE_DT = 1e-3


class _PlanRecorder:
    """Keeps the inputs and the plan U of the first step at or after each of
    ``instants`` (for the optimality check), from the controller's state and
    its terminal input (the C core's)."""

    def __init__(self, ctrl, instants=()):
        self.ctrl = ctrl
        self.pending = sorted(instants)
        self.records = []

    def __call__(self, step, t, x):
        out = step(t, x)
        if self.pending and t >= self.pending[0] - 1e-12:
            self.pending.pop(0)
            state = self.ctrl.get_state()
            params = self.ctrl.settings.runtime_vector()
            params[RUNTIME_PARAMETER_NAMES.index("horizon_start")] = state["horizon_start"]
            self.records.append({"t": float(t), "x": np.array(x, float), "params": params,
                                 "terminal": np.asarray(self.ctrl.terminal_input(t), float).reshape(-1),
                                 "U": np.array(state["U"], float)})
        return out


# The start reported to diverge before the terminal cost (robustness figure).
PERTURBED_START = (0.02, -0.05)  # theta(0), psi0(0) - psi0_d(s_h(0))


def run_nmpc(model, settings: ControllerSettings, dt: float, x0=None, instants=(),
             disturbance=None, ctrl=None) -> dict:
    """One closed loop; disturbance = (t_d, theta_d): theta set to theta_d at t_d.
    ctrl: a controller built for ``settings`` (default: built here)."""
    ctrl = RollingController.from_model(model, settings) if ctrl is None else ctrl
    recorder, step = _PlanRecorder(ctrl, instants), ctrl.step
    ctrl.step = lambda t, x: recorder(step, t, x)
    try:
        if disturbance is None:
            result = simulate(model, controller=ctrl, dt=dt, x0=x0)
        else:
            result = _disturbed_loop(model, ctrl, dt, x0, *disturbance)
    finally:
        del ctrl.step
    step_us = result.solve_time * 1e6
    native_us = step_us  # the C core's rc_step: the update and its step logic
    return {
        "n_horizon": ctrl.settings.n_horizon, "kmax": ctrl.settings.kmax, "dt": dt,
        "derivative": ctrl.settings.derivative, "backend": ctrl.backend,
        "updates": int(result.t.size),
        "step_us_median": float(np.median(step_us)), "step_us_max": float(np.max(step_us)),
        "native_us_median": float(np.median(native_us)), "native_us_max": float(np.max(native_us)),
        "native_us_p99": float(np.percentile(native_us, 99)), "native_total_s": float(np.sum(native_us) * 1e-6),
        "total_cpu_s": result.controller_cpu(),
        "max_abs_theta": result.max_abs_theta(), "max_abs_psi0_error": result.max_abs_psi0_error(),
        "max_abs_u": result.max_abs_u(), "fallbacks": int(np.sum(result.fallback)),
        "records": recorder.records, "result": result,
    }


def _disturbed_loop(model, ctrl, dt, x0, t_disturb, theta_disturb, t_end=None):
    """Closed loop to t_disturb, theta set to theta_disturb there, then on
    (same controller: its next step sees the jump; t_end default settings')."""
    first = simulate(model, controller=ctrl, dt=dt, x0=x0, t_end=t_disturb)
    x = first.x[-1].copy()
    x[0] = theta_disturb
    second = simulate(model, controller=ctrl, dt=dt, x0=x, t0=t_disturb, t_end=t_end)
    fields = ("t", "x", "u", "s_h", "psi0_ref", "solve_time", "residual", "fallback")
    joined = {f: np.concatenate([getattr(first, f)[:-1], getattr(second, f)]) for f in fields}
    return type(first)(*[joined[f] for f in fields], second.settings, dt, second.backend,
                       first.wall_time + second.wall_time)


def head_kept_up(model, result) -> bool:
    """head_z(x(t)) above head_z with theta at +-pi/2 (same psi0, s_h) all along."""
    p = model.p
    for x, s in zip(result.x, result.s_h):
        fallen = np.array(x, float)
        fallen[0] = np.copysign(np.pi / 2, x[0])
        if float(model.sym.head_z(x, s, p)) <= float(model.sym.head_z(fallen, s, p)):
            return False
    return True


RECOVERY_THETA = 0.05     # rad: theta back below this ...
RECOVERY_TIME = 2.0       # s:   ... within this time after the disturbance, and stays there
DISTURBANCE_TIME = 5.0    # s
# theta := k * 0.01 rad, k = 1 .. 150: the bisection's grid (0.01 rad resolution, up to 1.5 rad)
DISTURBANCE_STEP = 0.01
DISTURBANCE_GRID = tuple(round(DISTURBANCE_STEP * k, 10) for k in range(1, 151))
# the settings the recovery search compares (name -> overrides of the Fig. 13
# setting, N = 20, kmax = 5, 1 ms, exact update unless derivative is given)
RECOVERY_SETTINGS = {
    "paper (terminal_weight=0)": dict(terminal_weight=0.0),
    "terminal_weight=0.5": dict(terminal_weight=0.5),
    "terminal_weight=1": dict(terminal_weight=1.0),
    "terminal_weight=2": dict(terminal_weight=2.0),
    "terminal_weight=3": dict(terminal_weight=3.0),
    "terminal_weight=10": dict(terminal_weight=10.0),
    "terminal_weight=1, fallback_input=50": dict(terminal_weight=1.0, fallback_input=50.0),
    "terminal_weight=1, fallback_input=200": dict(terminal_weight=1.0, fallback_input=200.0),
    "terminal_weight=1, fallback_input=1000": dict(terminal_weight=1.0, fallback_input=1000.0),
    "terminal_weight=1, fallback_hold=0.3": dict(terminal_weight=1.0, fallback_hold=0.3),
    "terminal_weight=1, fallback_residual=1e4": dict(terminal_weight=1.0, fallback_residual=1e4),
    "terminal_weight=1, horizon=0.5": dict(terminal_weight=1.0, horizon=0.5),
    "terminal_weight=1, horizon=2": dict(terminal_weight=1.0, horizon=2.0),
    "terminal_weight=1, zeta=10": dict(terminal_weight=1.0, zeta=10.0),
    "terminal_weight=1, zeta=200": dict(terminal_weight=1.0, zeta=200.0),
    "NSLQC, same Q and r": dict(mode="nslqc"),
}


def recovered(model, result, t_disturb=DISTURBANCE_TIME) -> bool:
    late = result.t >= t_disturb + RECOVERY_TIME
    after = result.t >= t_disturb
    return (bool(np.all(np.abs(result.x[late, 0]) < RECOVERY_THETA))
            and np.all(np.isfinite(result.x)) and head_kept_up(model, _subset(result, after)))


def _subset(result, mask):
    fields = ("t", "x", "u", "s_h", "psi0_ref", "solve_time", "residual", "fallback")
    return type(result)(*[getattr(result, f)[mask] for f in fields], result.settings, result.dt,
                        result.backend, result.wall_time)


class _LossRecorder:
    """Wraps a controller for closed_loop.simulate and notes the step at which
    it declared the loss of control (StepInfo.control_lost)."""

    def __init__(self, ctrl):
        self.ctrl, self.settings, self.schedule = ctrl, ctrl.settings, ctrl.schedule
        self.backend = ctrl.backend
        self.lost_at = None

    def step(self, t, x):
        u, info = self.ctrl.step(t, x)
        if info.control_lost and self.lost_at is None:
            self.lost_at = (float(t), float(x[0]))
        return u, info


def disturbance_trial(model, ctrl, saved, x_disturb, theta_d, dt, t_end) -> dict:
    """One disturbance from a saved controller state: theta := theta_d at
    DISTURBANCE_TIME, the loop run to t_end; the verdict and its figures."""
    import logging
    ctrl.set_state(saved)
    x = np.array(x_disturb, dtype=float)
    x[0] = theta_d
    recorder = _LossRecorder(ctrl)
    quiet = logging.getLogger("controller.rolling")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # the runaways log their fallbacks
    try:
        result = simulate(model, controller=recorder, dt=dt, x0=x, t0=DISTURBANCE_TIME, t_end=t_end)
    finally:
        quiet.setLevel(level)
    theta = result.x[:, 0]
    fallen = np.nonzero(~(np.abs(theta) < np.pi / 2))[0]
    return {"theta": theta_d, "recovered": bool(recovered(model, result)),
            "warm_guard_events": ctrl.warm_guard_events - int(saved.get("warm_events", 0)),
            "max_abs_theta": float(np.max(np.abs(theta))) if np.all(np.isfinite(theta)) else math.inf,
            "fallback_steps": int(np.sum(result.fallback)),
            "lost_at": None if recorder.lost_at is None else recorder.lost_at[0],
            "theta_when_lost": None if recorder.lost_at is None else recorder.lost_at[1],
            "fallen_at": float(result.t[fallen[0]]) if fallen.size else None}


def largest_recovered_disturbance(model, settings, dt=REFERENCE_DT, grid=DISTURBANCE_GRID,
                                  t_end=DISTURBANCE_TIME + RECOVERY_TIME + 1.0, sign=1.0,
                                  make_controller=None) -> dict:
    """Largest theta := sign * value at t = 5 s on ``grid`` from which theta is
    below 0.05 rad from 2 s after on, with the head kept up, by bisection: the
    grid's first point is tried, then the interval between the last recovered
    and the first failed point is halved (assumes one boundary: every size
    below a recovered one recovers; the ascending search it replaced saw no
    exception on its coarser grid).  One loop to 5 s per setting, then each
    trial from the controller state saved there; the loop runs to t_end (the
    criterion's window + 1 s).  Also: at each failure, when the loss was
    declared (StepInfo.control_lost) and when |theta| first reached pi/2.
    make_controller(model, settings): the controller (default RollingController.from_model)."""
    import logging
    quiet = logging.getLogger("controller.rolling")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # fallbacks before the disturbance are not this figure's
    try:
        ctrl = (make_controller or RollingController.from_model)(model, settings)
        before = simulate(model, controller=ctrl, dt=dt, t_end=DISTURBANCE_TIME)
    finally:
        quiet.setLevel(level)
    saved, x_disturb = ctrl.get_state(), before.x[-1].copy()
    ctrl.set_state(saved)
    runs = {}

    def trial(i):
        if i not in runs:
            runs[i] = disturbance_trial(model, ctrl, saved, x_disturb, sign * grid[i], dt, t_end)
        return runs[i]["recovered"]

    lo, hi = -1, len(grid)  # grid[lo] recovered (-1: none), grid[hi] failed (len: none)
    if not trial(0):
        hi = 0
    else:
        lo = 0
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if trial(mid):
                lo = mid
            else:
                hi = mid
    ordered = [runs[i] for i in sorted(runs)]
    return {"largest": sign * grid[lo] if lo >= 0 else 0.0,
            "first_failure": sign * grid[hi] if hi < len(grid) else None,
            "runs": ordered,
            "lost_in_recovered": [r["theta"] for r in ordered if r["recovered"] and r["lost_at"] is not None],
            "failures_not_declared_before_fall": [
                r["theta"] for r in ordered if not r["recovered"] and r["fallen_at"] is not None
                and (r["lost_at"] is None or r["lost_at"] >= r["fallen_at"])]}


def optimality_check(model, settings: ControllerSettings, records) -> list[dict]:
    """The discretised OCP of the update (exact geometry, same N, horizon,
    terminal cost) solved to convergence by IPOPT (tol 1e-10) from the same
    (t, x) at each record, warm-started at the C/GMRES plan; per record the
    relative cost excess (J(U) - J*)/J* of the plan and |u - u*| of its
    first input.  Unbounded problems only (u_max = 0)."""
    import casadi as ca
    from .nmpc.cgmres import NPAR, NTERMINAL, CGMRESBuilder

    functions = ModelFunctions.from_model(model)
    s = settings.resolved(functions.s_h_range_values)
    if s.bounded:
        raise ValueError("optimality_check handles the unbounded problem only (u_max = 0)")
    cost = CGMRESBuilder(functions, s.n_horizon, s.kmax, derivative="difference").cost_function()
    U = ca.MX.sym("U", s.n_horizon)
    data = ca.MX.sym("data", 4 + 1 + NPAR + NTERMINAL)
    x, t, params, terminal = data[:4], data[4], data[5:5 + NPAR], data[5 + NPAR:]
    solver = ca.nlpsol("ocp", "ipopt", {"x": U, "p": data, "f": cost(U, x, t, params, terminal)},
                       {"ipopt.tol": 1e-10, "ipopt.print_level": 0, "print_time": False,
                        "ipopt.sb": "yes", "ipopt.max_iter": 500})
    out = []
    for rec in records:
        values = np.concatenate([rec["x"], [rec["t"]], rec["params"], rec["terminal"]])
        solution = solver(x0=rec["U"], p=values)
        J_opt = float(solution["f"])
        J_plan = float(cost(rec["U"], rec["x"], rec["t"], rec["params"], rec["terminal"]))
        U_opt = np.asarray(solution["x"]).reshape(-1)
        out.append({"t": rec["t"], "J_plan": J_plan, "J_opt": J_opt,
                    "cost_excess": (J_plan - J_opt) / abs(J_opt),
                    "u_error": float(abs(rec["U"][0] - U_opt[0])),
                    "status": solver.stats()["return_status"]})
    return out


def update_flops(model, settings: ControllerSettings) -> int:
    """Flops of one compiled update, counted on its expanded CasADi graph."""
    from .nmpc.lean import count_flops
    from .rolling import update_builder
    functions = ModelFunctions.from_model(model)
    return count_flops(update_builder(functions, settings.resolved(functions.s_h_range_values))
                       .update_function())


def riccati_time(model, q_theta: float, repeats: int = 3) -> float:
    functions = ModelFunctions.from_model(model)
    settings = ControllerSettings.paper_nslqc(q_theta).resolved(functions.s_h_range_values)
    schedule = GaitSchedule.from_settings(settings)
    times = [solve_riccati(functions, schedule, settings.Q, settings.r, use_cache=False).solve_time
             for _ in range(repeats)]
    return statistics.median(times)


# Ten instants of the closed loop for the IPOPT optimality check (s).
OPTIMALITY_INSTANTS = tuple(0.5 + k for k in range(10))


# -- real-time iteration (mode 2, controller/nmpc/rti.py) with another warm start -----------------------

def rti_controller(model, settings: ControllerSettings, warm_start: str) -> RollingController:
    """RollingController in mode 2 whose update carries the plan by ``warm_start``
    (rti.WARM_STARTS; the default one is what mode 2 builds)."""
    from .core import compiled as native
    from .nmpc.rti import DEFAULT_WARM_START, RTIBuilder
    ctrl = RollingController.from_model(model, settings)
    if warm_start != DEFAULT_WARM_START:  # the C core has the default one: the oracle's Python step
        from tests.oracle.rolling_reference import ReferenceController, update_key
        ctrl = ReferenceController.from_model(model, settings)
        functions = ModelFunctions.from_model(model)
        s = ctrl.settings
        ctrl._update = native.load_or_compile(
            lambda: RTIBuilder(functions, s.n_horizon, warm_start=warm_start).update_function(),
            "cg_update", update_key(functions, s) + f"|warm={warm_start}")
    return ctrl


# -- the native C core (what the native controller FMU runs) -------------------------------------

def native_flops(model, settings: ControllerSettings, derivative: str) -> dict:
    """Flops of one native update: the generated rc_update (expanded CasADi
    graph) plus, for a lean one, the hand-written table lookups of rc_lean.c
    (per stage point: 2 NG Horner forms, 6 + 7 flops per entry, and the cell
    index: ~5)."""
    from .nmpc.lean import count_flops
    from .core.codegen import core_functions
    functions = ModelFunctions.from_model(model)
    s = settings.resolved(functions.s_h_range_values)
    update = core_functions(functions, s.n_horizon, s.kmax, s.bounded, derivative)[0]
    tabulated = updates.resolve(derivative).tabulated_geometry
    lookups = (s.n_horizon + 1) * (13 * functions.n_geometry + 5) if tabulated else 0
    graph = count_flops(update)
    return {"graph": graph, "lookups": lookups, "total": graph + lookups}


def native_run(model, settings: ControllerSettings, library, dt: float, instants=(), t_end=None) -> dict:
    """The C core (controller/core/binding.py) in its own closed loop on the
    reference plant integration (controller.closed_loop), as the native FMU
    runs it: per step the core's own solve_time (thread CPU of rc_step), the
    closed-loop figures, and at each of ``instants`` the inputs and plan U
    of the update there (for optimality_check)."""
    from .closed_loop import _plant, equilibrium_state
    from .core.binding import CoreController
    functions = ModelFunctions.from_model(model)
    core = CoreController(library, settings, p=functions.p)
    s = settings.resolved(functions.s_h_range_values)
    schedule = GaitSchedule.from_settings(s)
    plant = _plant(functions, schedule, dt, 2.5e-4, "continuous", {})
    t_end = s.t_end if t_end is None else t_end
    n = int(round((t_end - s.t_start) / dt))
    x = equilibrium_state(functions, schedule.s_h(s.t_start))
    pending, records = sorted(instants), []
    solve, theta, psi_error = [], 0.0, 0.0
    horizon_start = RUNTIME_PARAMETER_NAMES.index("horizon_start")
    for k in range(n + 1):
        t = s.t_start + k * dt
        u, info = core.step(t, x)
        solve.append(info.solve_time)
        theta, psi_error = max(theta, abs(x[0])), max(psi_error, abs(x[1] - info.psi0_ref))
        if pending and t >= pending[0] - 1e-12:
            pending.pop(0)
            state = core.state
            params = s.runtime_vector()
            params[horizon_start] = state.horizon_start
            records.append({"t": t, "x": np.array(x, float), "params": params,
                            "terminal": core.terminal_input(t).reshape(-1), "U": np.array(state.U[:], float)})
        if k < n:
            x = np.asarray(plant(x, u, t)[0]).reshape(4).copy()
    us = np.array(solve) * 1e6
    return {"updates": int(us.size), "native_us_median": float(np.median(us)),
            "native_us_p99": float(np.percentile(us, 99)), "native_us_max": float(np.max(us)),
            "total_cpu_s": float(np.sum(us) * 1e-6), "max_abs_theta": theta, "max_abs_psi0_error": psi_error,
            "fallbacks": int(core.state.fallback_steps), "warm_guard_events": core.warm_guard_events,
            "records": records,
            "setup_s": core.setup_time, "table_s": core.table_build_time}
