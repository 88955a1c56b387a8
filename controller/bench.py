"""Benchmark of the controllers on the paper's scenarios (not a timed test).

    python -m controller.bench [--json] [--no-difference] [--no-recovery] [--core] [--native]
    python -m controller.bench --native [--variants DERIVATIVE ...] [--no-optimality]
    python -m controller.bench --recovery [NAME ...] [--negative] [--derivative D] [--json]
    python -m controller.bench --rti [--no-recovery] [--json]

--rti: the real-time iteration (mode 2, controller/rti.py, beyond the paper)
beside the compiled exact C/GMRES update in the same run, at the Fig. 13
setting and the defaults: median / p99 update time, closed loop, every warm
start of rti.WARM_STARTS, the IPOPT check at the ten instants, and the
disturbance recovery (unless --no-recovery).

--native: the native C core's updates (what RollingControllerNative.fmu
runs: exact, lean, lean-fd, lean-fdh, lean-gn, lean-fw, lean-fwc3, lean-fwc4 = the
FMU's default, rti;
--variants picks some), same flags, one run: flops per update, median /
p99 / max, total CPU, closed loop against exact, IPOPT check at ten
instants for each.  The
JSON's headline keys nmpc_update_us_median, nmpc_update_us_exact_median,
nmpc_speedup, nmpc_total_s, nmpc_max_cost_excess are these native figures
of the FMU's default at the Fig. 13 setting (the full run prints them too,
after the Python/CasADi ones, which are python_nmpc_*).

--recovery: only the disturbance-recovery table (issue 11): for each setting
of RECOVERY_SETTINGS (or the names given), the Fig. 13 loop (N = 20, kmax =
5, 1 ms, exact update) with theta set to a value at t = 5 s; the largest
value on a 0.01 rad grid (bisection, up to 1.5 rad) from which theta is back
below 0.05 rad within 2 s and stays there with the head kept up (head_z above
its value at theta = +-pi/2), the first failure, and for it when the loss of
control was declared against when |theta| reached pi/2.  --negative: theta
set to minus the value.  --derivative: the update of every setting (default
exact; e.g. lean-fw, whose warm guard's events are counted per loop).  About
8 loops of 3 s per setting (3-30 s each).

--core: the C core (controller/c/rolling_core.c, built and cached on first
use, ~20 s of gcc) against RollingController on every scenario of
native_core.CORE_SCENARIOS, 10 s at 1 ms, each in its own closed loop
(native_core.lockstep): max|u_C - u_Python|, the C and Python step times,
and the C setup (Riccati) cost.

For the paper's NMPC scenario (Q = diag(1e5, 2e5, 5e3, 1), r = 1, T_f = 1 s,
alpha = 1, 10 s schedule, start at equilibrium) it runs the reference closed
loop at the library defaults and at N = 20, kmax = 5, 1 ms sampling, and
prints per update: the CPU time of RollingController.step() (what a caller
such as the FMU pays, median and max) and of the native update call alone,
the total controller CPU for the 10 s, and max|theta|.  Then the same
defaults with Ohtsuka's forward-difference directional derivatives instead
of the exact ones, the defaults with the faded terminal cost
(terminal_weight = 1) from the perturbed start theta(0) = 0.02 rad,
psi0(0) = psi0_d - 0.05 rad, and the NSLQC Riccati solve time (paper Q =
diag(1e7, 1, 1, 1)).

Then the lean updates (controller/cgmres_lean.py, derivative "lean",
"lean-gn" and "lean-fw") side by side with the exact one, at N = 20, kmax = 5, 1 ms (the
paper's Fig. 13) and at the defaults: flops per update, native update
median / p99 / max, total CPU, closed-loop figures; the IPOPT optimality
check at ten instants of the Fig. 13 loop (exact and those); and the
disturbance-recovery search (theta := value at t = 5 s, terminal_weight 0
and 1, exact and lean).  JSON: python_nmpc_* are the Python "lean"
update's at the Fig. 13 setting; the defaults' exact figures are
reference_* / defaults_exact_*.

Why the defaults (N = 15, kmax = 5, 10 ms; measured with this command and a
sweep of N in {5, 8, 10, 15, 20, 30}, kmax in {1, 2, 3, 5}, zeta in
{10, 50, 100}, sampling in {1, 5, 10, 20} ms, with the faded terminal cost):
max|theta| is set by N (Euler step T/N of the prediction: 0.023 rad at N =
8, 0.0133 at 10, 0.0107 at 15, 0.0105 at 20; N = 5 reaches 0.18), barely
by sampling (2 %), zeta (1 %) or kmax >= 3, so N = 15 is the smallest
horizon within 1.2x of the N = 20 reference (N = 10: 1.28x), kmax = 5
keeps a margin over the minimum of 3 (2 does not bring the perturbed start
back), and 10 ms is about 11 samples per time constant of the unstable
passive-joint mode.  Without the terminal cost (the paper's formulation,
terminal_weight = 0, paper_nmpc()): 0.063, 0.049, 0.044 rad at N = 10, 15,
20, the maximum always in the short-horizon phase t < 1 s, so N = 15 is
again the smallest horizon within 1.2x (1.11x).

Exact versus forward-difference directional derivatives (native us per
update at N = 15, 10 ms; same max|theta|; measured without the terminal
cost, which adds one 4 x 4 product per sweep): kmax = 3: 61 vs 47, kmax = 5:
62 vs 56, kmax = 10: 66 vs 82.  The exact variant pays once per update for
the per-stage Hessians and then a few hundred flops per GMRES iteration;
forward differences pay a nonlinear F evaluation per iteration.  The exact
one is the default: within 10 % at kmax = 5, cheaper from kmax ~ 7, no
difference step to tune and no O(h) error.
"""
from __future__ import annotations

import argparse
import json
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
from .settings import RECOMMENDED_SAMPLING_PERIOD, ControllerSettings

REFERENCE = dict(n_horizon=20, kmax=5)
REFERENCE_DT = 1e-3
THETA_TOLERANCE = 1.2   # max|theta| at the defaults may exceed the reference's by this factor
PAPER_CPU_S = 0.53      # the paper's figure for the 10 s run


class _TimedUpdate:
    """Wraps the native update to time the call alone (thread CPU time, like
    step()'s solve_time, so other processes on the machine do not count), and
    keeps the inputs and the plan U of the first update at or after each of
    ``instants`` (for the optimality check)."""

    def __init__(self, update, instants=()):
        self.update = update
        self.durations = []
        self.backend = update.backend
        self.path = update.path
        self.function = update.function
        self.pending = sorted(instants)
        self.records = []

    def __call__(self, *args):
        started = time.thread_time()
        out = self.update(*args)
        self.durations.append(time.thread_time() - started)
        if self.pending and args[3] >= self.pending[0] - 1e-12:
            self.pending.pop(0)
            x, t, params, terminal = args[2], args[3], args[5], args[6]  # (args[7]: p)
            self.records.append({"t": float(t), "x": np.array(x, float), "params": np.array(params, float),
                                 "terminal": np.array(terminal, float), "U": np.array(out[0], float)})
        return out


# The start reported to diverge before the terminal cost (robustness figure).
PERTURBED_START = (0.02, -0.05)  # theta(0), psi0(0) - psi0_d(s_h(0))


def run_nmpc(model, settings: ControllerSettings, dt: float, x0=None, instants=(),
             disturbance=None, ctrl=None) -> dict:
    """One closed loop; disturbance = (t_d, theta_d): theta set to theta_d at t_d.
    ctrl: a controller built for ``settings`` (default: built here)."""
    ctrl = RollingController.from_model(model, settings) if ctrl is None else ctrl
    timed = _TimedUpdate(ctrl._update, instants)
    ctrl._update = timed
    if disturbance is None:
        result = simulate(model, controller=ctrl, dt=dt, x0=x0)
    else:
        result = _disturbed_loop(model, ctrl, dt, x0, *disturbance)
    step_us = result.solve_time * 1e6
    native_us = np.array(timed.durations) * 1e6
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
        "records": timed.records, "result": result,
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


def recovery_table(model, names=None, base=None, sign=1.0, echo=print, derivative=None) -> dict:
    """largest_recovered_disturbance for each of RECOVERY_SETTINGS (or the
    given names), on the Fig. 13 setting (N = 20, kmax = 5, 1 ms) of ``base``
    (default ControllerSettings()), with ``derivative`` if given; echo prints
    one line per setting."""
    base = ControllerSettings() if base is None else base
    if derivative is not None:
        base = base.replace(derivative=derivative)
    table = {}
    for name in names or RECOVERY_SETTINGS:
        settings = base.replace(**REFERENCE).replace(**RECOVERY_SETTINGS[name])
        started = time.perf_counter()
        found = largest_recovered_disturbance(model, settings, sign=sign)
        found["wall_s"] = time.perf_counter() - started
        table[name] = found
        failure = next((r for r in found["runs"] if r["theta"] == found["first_failure"]), None)
        detail = ("" if failure is None else
                  f"; at {failure['theta']:g}: max|theta| {failure['max_abs_theta']:.3g}, "
                  f"{failure['fallback_steps']} fallback steps, loss declared at "
                  + ("-" if failure["lost_at"] is None else
                     f"{failure['lost_at']:.3f} s (theta {failure['theta_when_lost']:.3g})")
                  + ", |theta| >= pi/2 at " + ("-" if failure["fallen_at"] is None else
                                               f"{failure['fallen_at']:.3f} s"))
        guard = ("" if not any(r["warm_guard_events"] for r in found["runs"]) else
                 "; warm guard fired in " + ", ".join(f"{r['theta']:g} ({r['warm_guard_events']}x)"
                                                       for r in found["runs"] if r["warm_guard_events"]))
        echo(f"  {name:<40s} largest recovered {found['largest']:g} rad, first failure "
             f"{found['first_failure']}{detail}{guard} ({len(found['runs'])} loops, {found['wall_s']:.0f} s)")
        if found["lost_in_recovered"] or found["failures_not_declared_before_fall"]:
            echo(f"  {'':<40s} LOSS RULE: declared in recovered runs {found['lost_in_recovered']}, "
                 f"not declared before the fall in {found['failures_not_declared_before_fall']}")
    return table


def print_optimality(name: str, checks) -> None:
    """One update variant's rows of the IPOPT check (optimality_check's records)."""
    print(f"  {name:<8s} t = " + " ".join(f"{c['t']:.1f}" for c in checks))
    print(f"  {'':<8s} cost excess " + " ".join(f"{c['cost_excess']:.2e}" for c in checks))
    print(f"  {'':<8s} |u - u*|    " + " ".join(f"{c['u_error']:.2e}" for c in checks))
    bad = [c for c in checks if c["status"] != "Solve_Succeeded"]
    if bad:
        print(f"  {'':<8s} IPOPT not Solve_Succeeded at t = {[c['t'] for c in bad]}: "
              f"{sorted({c['status'] for c in bad})}")


def optimality_check(model, settings: ControllerSettings, records) -> list[dict]:
    """The discretised OCP of the update (exact geometry, same N, horizon,
    terminal cost) solved to convergence by IPOPT (tol 1e-10) from the same
    (t, x) at each record, warm-started at the C/GMRES plan; per record the
    relative cost excess (J(U) - J*)/J* of the plan and |u - u*| of its
    first input.  Unbounded problems only (u_max = 0)."""
    import casadi as ca
    from .cgmres import NPAR, NTERMINAL, CGMRESBuilder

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
    from .cgmres_lean import count_flops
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


def _line(label, r):
    return (f"{label:<34s} N={r['n_horizon']:<3d} kmax={r['kmax']} dt={r['dt'] * 1e3:g} ms "
            f"[{r['derivative']}, {r['backend']}]\n"
            f"    per update: step() {r['step_us_median']:.1f} us median, {r['step_us_max']:.1f} us max; "
            f"native call {r['native_us_median']:.1f} us median, {r['native_us_max']:.1f} us max\n"
            f"    total controller CPU for 10 s ({r['updates']} updates): {r['total_cpu_s']:.4f} s\n"
            f"    max|theta| = {r['max_abs_theta']:.5f} rad, max|psi0 - psi0_d| = "
            f"{r['max_abs_psi0_error']:.5f} rad, max|u| = {r['max_abs_u']:.3f} rad/s2, "
            f"fallback steps = {r['fallbacks']}")


# Ten instants of the closed loop for the IPOPT optimality check (s).
OPTIMALITY_INSTANTS = tuple(0.5 + k for k in range(10))
LEAN = updates.PYTHON_BENCH_VARIANTS[0]  # the lean update the targets are about (settings.derivative)
LEAN_VARIANTS = updates.PYTHON_BENCH_VARIANTS
SPEEDUP_TARGET = 5.0


def _against_exact(r, exact) -> tuple[float, float, float]:
    """(median speed-up, relative change of max|theta|, of max|psi0 - psi0_d|)
    of run r against the exact update's run of the same scenario."""
    return (exact["native_us_median"] / r["native_us_median"],
            r["max_abs_theta"] / exact["max_abs_theta"] - 1,
            r["max_abs_psi0_error"] / exact["max_abs_psi0_error"] - 1)


def _timing_line(label, r, flops):
    return (f"  {label:<8s} {flops:>7d} flops/update; native update {r['native_us_median']:.2f} us median, "
            f"{r['native_us_p99']:.2f} p99, {r['native_us_max']:.2f} max; total CPU step() "
            f"{r['total_cpu_s']:.4f} s, native calls {r['native_total_s']:.4f} s; max|theta| "
            f"{r['max_abs_theta']:.6f}, max|psi0 - psi0_d| {r['max_abs_psi0_error']:.6f}, "
            f"fallback steps {r['fallbacks']}")


def lean_comparison(model, defaults, exact_defaults, exact_reference, recovery=True) -> dict:
    """Exact versus lean updates side by side (same run of this command):
    timing, flops, closed loop, IPOPT optimality, disturbance recovery.
    Returns the JSON figures."""
    from .cgmres_lean import geometry_table_error
    figures = {}
    table = geometry_table_error(ModelFunctions.from_model(model))
    print(f"\nLean C/GMRES (controller/cgmres_lean.py). Geometry table: {table['n_points']} nodes "
          f"(spacing {table['spacing'] * 1e3:.3f} mm, breakpoints at the kinks): max|G error| "
          f"{table['G_abs']:.2e} (relative {table['G_rel']:.2e}), max|dG/ds_h error| {table['dG_abs']:.2e} "
          f"(relative {table['dG_rel']:.2e}), psi0_d {table['psi0_ref_abs']:.2e} rad")
    figures["geometry_table"] = table
    scenarios = (("Fig. 13 (N=20, kmax=5, 1 ms)", defaults.replace(**REFERENCE), REFERENCE_DT,
                  exact_reference, "fig13"),
                 ("defaults (N=15, kmax=5, 10 ms)", defaults, RECOMMENDED_SAMPLING_PERIOD,
                  exact_defaults, "defaults"))
    for label, settings, dt, exact, tag in scenarios:
        instants = OPTIMALITY_INSTANTS if tag == "fig13" else ()
        runs = {"exact": exact}
        for variant in LEAN_VARIANTS:
            runs[variant] = run_nmpc(model, settings.replace(derivative=variant), dt, instants=instants)
        flops = {name: update_flops(model, settings.replace(derivative=name)) for name in runs}
        print(f"{label}:")
        for name, r in runs.items():
            print(_timing_line(name, r, flops[name]))
        for variant in LEAN_VARIANTS:
            r = runs[variant]
            speedup, d_theta, d_psi = _against_exact(r, exact)
            print(f"  {variant}: median update {speedup:.2f}x cheaper than exact (target >= {SPEEDUP_TARGET:g}), "
                  f"{flops['exact'] / flops[variant]:.2f}x "
                  f"fewer flops; max|theta| {d_theta:+.2%}, max|psi0 - psi0_d| {d_psi:+.2%} against exact "
                  f"(target within 1 %)")
            figures[f"{tag}_{variant}_speedup"] = speedup
            figures[f"{tag}_{variant}_theta_change"] = d_theta
            figures[f"{tag}_{variant}_psi0_error_change"] = d_psi
        for name, r in runs.items():
            figures[f"{tag}_{name}_flops"] = flops[name]
            figures[f"{tag}_{name}_update_us_median"] = r["native_us_median"]
            figures[f"{tag}_{name}_update_us_p99"] = r["native_us_p99"]
            figures[f"{tag}_{name}_update_us_max"] = r["native_us_max"]
            figures[f"{tag}_{name}_total_s"] = r["total_cpu_s"]
            figures[f"{tag}_{name}_max_abs_theta"] = r["max_abs_theta"]
            figures[f"{tag}_{name}_max_abs_psi0_error"] = r["max_abs_psi0_error"]
        if tag == "fig13":
            fig13 = runs
            figures["python_nmpc_update_us_median"] = runs[LEAN]["native_us_median"]
            figures["python_nmpc_update_us_exact_median"] = exact["native_us_median"]
            figures["python_nmpc_speedup"] = exact["native_us_median"] / runs[LEAN]["native_us_median"]
            figures["python_nmpc_total_s"] = runs[LEAN]["total_cpu_s"]
            figures["python_nmpc_native_total_s"] = runs[LEAN]["native_total_s"]
    # optimality at ten instants of the Fig. 13 loop
    print("Optimality (IPOPT, tol 1e-10, same discretised OCP with the exact geometry, from the same (t, x)):")
    excess = {}
    for name, r in fig13.items():
        checks = optimality_check(model, defaults.replace(**REFERENCE, derivative=name), r["records"])
        excess[name] = [c["cost_excess"] for c in checks]
        figures[f"optimality_{name}"] = checks
        print_optimality(name, checks)
    for variant in LEAN_VARIANTS:
        ratio = max(le / max(ex, 1e-300) for le, ex in zip(excess[variant], excess["exact"]))
        print(f"  {variant}: largest ratio of cost excess lean/exact over the ten instants {ratio:.2f} (target <= 2)")
        figures[f"{variant}_max_excess_ratio"] = ratio
    figures["python_nmpc_max_cost_excess"] = max(excess[LEAN])
    figures["python_nmpc_exact_max_cost_excess"] = max(excess["exact"])
    if recovery:
        print(f"Disturbance recovery, exact and {LEAN} (Fig. 13 loop at 1 ms, theta := value at t = "
              f"{DISTURBANCE_TIME:g} s, bisection on a {DISTURBANCE_STEP:g} rad grid; recovered = |theta| < "
              f"{RECOVERY_THETA} rad from {RECOVERY_TIME:g} s after on, head kept up):")
        for weight in sorted({0.0, ControllerSettings().terminal_weight}):  # the paper's and the default
            for name in ("exact", LEAN):
                found = largest_recovered_disturbance(
                    model, defaults.replace(**REFERENCE, derivative=name, terminal_weight=weight))
                print(f"  terminal_weight={weight:g} {name:<6s}: largest recovered {found['largest']:g} rad, "
                      f"first failure {found['first_failure']}")
                figures[f"recovery_w{weight:g}_{name}"] = found["largest"]
    return figures


# -- real-time iteration (mode 2, controller/rti.py), beside exact C/GMRES ---------------------------

def rti_controller(model, settings: ControllerSettings, warm_start: str) -> RollingController:
    """RollingController in mode 2 whose update carries the plan by ``warm_start``
    (rti.WARM_STARTS; the default one is what mode 2 builds)."""
    from . import native
    from .rti import DEFAULT_WARM_START, RTIBuilder
    from .rolling import update_key
    ctrl = RollingController.from_model(model, settings)
    if warm_start != DEFAULT_WARM_START:
        functions = ModelFunctions.from_model(model)
        s = ctrl.settings
        ctrl._update = native.load_or_compile(
            lambda: RTIBuilder(functions, s.n_horizon, warm_start=warm_start).update_function(),
            "cg_update", update_key(functions, s) + f"|warm={warm_start}")
    return ctrl


def rti_comparison(model, defaults: ControllerSettings, recovery=True) -> dict:
    """The RTI update against the compiled exact C/GMRES update, same run: the
    Fig. 13 setting (N = 20, kmax = 5, 1 ms) and the defaults (N = 15, 10 ms):
    median / p99 update time, closed-loop figures, every warm start of
    rti.WARM_STARTS; IPOPT cost excess at the ten instants of the Fig. 13 loop;
    the disturbance recovery (terminal weight 0 and 1).  Returns the JSON figures."""
    from .cgmres_lean import count_flops
    from .rti import DEFAULT_WARM_START, WARM_STARTS, RTIBuilder
    from .settings import RTI
    figures = {}
    functions = ModelFunctions.from_model(model)
    print(f"\nReal-time iteration (mode 2, controller/rti.py: one Gauss-Newton SQP step per sample by a "
          f"Riccati recursion, same OCP and tabulated geometry as the lean update; default warm start "
          f"{DEFAULT_WARM_START!r}) against exact C/GMRES, compiled, same run:")
    scenarios = (("Fig. 13 (N=20, kmax=5, 1 ms)", defaults.replace(**REFERENCE), REFERENCE_DT, "fig13"),
                 ("defaults (N=15, kmax=5, 10 ms)", defaults, RECOMMENDED_SAMPLING_PERIOD, "defaults"))
    records = {}
    for label, settings, dt, tag in scenarios:
        instants = OPTIMALITY_INSTANTS if tag == "fig13" else ()
        rti_settings = settings.replace(mode=RTI)
        runs = {"exact": run_nmpc(model, settings, dt, instants=instants)}
        for warm in WARM_STARTS:
            runs[f"rti-{warm}"] = run_nmpc(model, rti_settings, dt, instants=instants,
                                           ctrl=rti_controller(model, rti_settings, warm))
        s_res = rti_settings.resolved(functions.s_h_range_values)
        flops = {"exact": update_flops(model, settings),
                 **{f"rti-{w}": count_flops(RTIBuilder(functions, s_res.n_horizon, warm_start=w).update_function())
                    for w in WARM_STARTS}}
        print(f"{label}:")
        exact = runs["exact"]
        for name, r in runs.items():
            print(_timing_line(name, r, flops[name]))
            if name != "exact":
                speed, d_theta, d_psi = _against_exact(r, exact)
                print(f"    {name}: median update {speed:.2f}x cheaper than exact (p99 "
                      f"{exact['native_us_p99'] / r['native_us_p99']:.2f}x); max|theta| {d_theta:+.3%}, "
                      f"max|psi0 - psi0_d| {d_psi:+.3%} against exact")
                figures[f"rti_{tag}_{name}_speedup"] = speed
                figures[f"rti_{tag}_{name}_theta_change"] = d_theta
                figures[f"rti_{tag}_{name}_psi0_error_change"] = d_psi
            for key in ("native_us_median", "native_us_p99", "native_us_max", "total_cpu_s", "max_abs_theta",
                        "max_abs_psi0_error", "fallbacks"):
                figures[f"rti_{tag}_{name}_{key}"] = r[key]
        if tag == "fig13":
            records = {name: r["records"] for name, r in runs.items()}
    print("Optimality at the ten instants of the Fig. 13 loop (IPOPT, tol 1e-10, same discretised OCP with "
          "the exact geometry, from the same (t, x)):")
    for name, recs in records.items():
        checks = optimality_check(model, defaults.replace(**REFERENCE), recs)
        print_optimality(name, checks)
        figures[f"rti_optimality_{name}"] = checks
        figures[f"rti_max_cost_excess_{name}"] = max(c["cost_excess"] for c in checks)
    if recovery:
        print(f"Disturbance recovery (Fig. 13 loop at 1 ms, theta := value at t = {DISTURBANCE_TIME:g} s, "
              f"bisection on a {DISTURBANCE_STEP:g} rad grid; recovered = |theta| < {RECOVERY_THETA} rad from "
              f"{RECOVERY_TIME:g} s after on, head kept up):")
        variants = [("exact", 1, None)] + [(f"rti-{warm}", RTI, warm) for warm in WARM_STARTS]
        for weight in sorted({0.0, ControllerSettings().terminal_weight}):
            for name, mode, warm in variants:
                make = None if warm is None else (lambda m, st, w=warm: rti_controller(m, st, w))
                found = largest_recovered_disturbance(
                    model, defaults.replace(**REFERENCE, mode=mode, terminal_weight=weight), make_controller=make)
                print(f"  terminal_weight={weight:g} {name:<16s}: largest recovered {found['largest']:g} rad, "
                      f"first failure {found['first_failure']}")
                figures[f"rti_recovery_w{weight:g}_{name}"] = found["largest"]
    return figures


# -- the native C core (what the native controller FMU runs) -------------------------------------

def native_flops(model, settings: ControllerSettings, derivative: str) -> dict:
    """Flops of one native update: the generated rc_update (expanded CasADi
    graph) plus, for a lean one, the hand-written table lookups of rc_lean.c
    (per stage point: 2 NG Horner forms, 6 + 7 flops per entry, and the cell
    index: ~5)."""
    from .cgmres_lean import count_flops
    from .native_codegen import core_functions
    functions = ModelFunctions.from_model(model)
    s = settings.resolved(functions.s_h_range_values)
    update = core_functions(functions, s.n_horizon, s.kmax, s.bounded, derivative)[0]
    lookups = (s.n_horizon + 1) * (13 * functions.n_geometry + 5) if updates.resolve(derivative).tabulated_geometry else 0
    graph = count_flops(update)
    return {"graph": graph, "lookups": lookups, "total": graph + lookups}


def native_run(model, settings: ControllerSettings, library, dt: float, instants=(), t_end=None) -> dict:
    """The C core (controller/native_core.py) in its own closed loop on the
    reference plant integration (controller.closed_loop), as the native FMU
    runs it: per step the core's own solve_time (thread CPU of rc_step), the
    closed-loop figures, and at each of ``instants`` the inputs and plan U
    of the update there (for optimality_check)."""
    from .closed_loop import _plant, equilibrium_state
    from .native_core import CoreController
    from .settings import RUNTIME_PARAMETER_NAMES
    functions = ModelFunctions.from_model(model)
    core = CoreController(library, settings, p=functions.p)
    python = RollingController(functions, settings.replace(derivative="exact"))  # terminal input only
    s = python.settings
    plant = _plant(functions, python.schedule, dt, 2.5e-4, "continuous", {})
    t_end = s.t_end if t_end is None else t_end
    n = int(round((t_end - s.t_start) / dt))
    x = equilibrium_state(functions, python.schedule.s_h(s.t_start))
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
            python._horizon_start = state.horizon_start
            records.append({"t": t, "x": np.array(x, float), "params": params,
                            "terminal": np.array(python._terminal(t), float), "U": np.array(state.U[:], float)})
        if k < n:
            x = np.asarray(plant(x, u, t)[0]).reshape(4).copy()
    us = np.array(solve) * 1e6
    return {"updates": int(us.size), "native_us_median": float(np.median(us)),
            "native_us_p99": float(np.percentile(us, 99)), "native_us_max": float(np.max(us)),
            "total_cpu_s": float(np.sum(us) * 1e-6), "max_abs_theta": theta, "max_abs_psi0_error": psi_error,
            "fallbacks": int(core.state.fallback_steps), "warm_guard_events": core.warm_guard_events,
            "records": records,
            "setup_s": core.setup_time, "table_s": core.table_build_time}


NATIVE_VARIANTS = updates.NATIVE_BENCH_VARIANTS


def native_comparison(model, defaults: ControllerSettings, variants=NATIVE_VARIANTS, optimality=True) -> dict:
    """The native core's exact and lean updates side by side, same flags
    (native_core.STRICT_FLAGS, the FMU's), same machine, one run: flops,
    update median / p99 / max, total CPU, closed loop against exact, and the
    IPOPT check at ten instants of the Fig. 13 loop for exact and the FMU's
    default.  JSON: the headline nmpc_* keys are the FMU default's."""
    from .native_core import CoreLibrary
    from .native_fmu import FMU_DERIVATIVE
    fmu_default = updates.canonical(FMU_DERIVATIVE, "core")
    # one run per update however it is spelled, labelled by its name; exact first (the reference)
    variants = tuple(dict.fromkeys(["exact", fmu_default, *(updates.canonical(v, "core") for v in variants)]))
    figures = {"native_fmu_derivative": fmu_default}
    print(f"\nNative C core (controller/c/rolling_core.c + rc_lean.c; the native FMU's update; FMU default "
          f"{fmu_default} = {FMU_DERIVATIVE}), compiled with the FMU's flags, each update's thread CPU from rc_step:")
    for label, settings, dt, tag in (("Fig. 13 (N=20, kmax=5, 1 ms)", defaults.replace(**REFERENCE), REFERENCE_DT,
                                      "fig13"),
                                     ("defaults (N=15, kmax=5, 10 ms)", defaults, RECOMMENDED_SAMPLING_PERIOD,
                                      "defaults")):
        runs, flops = {}, {}
        for name in variants:
            library = CoreLibrary.build(model.k, settings.n_horizon, settings.kmax, settings.bounded, derivative=name)
            instants = OPTIMALITY_INSTANTS if tag == "fig13" else ()
            # two loops each, interleaved below: the smaller median counts (shared machine)
            runs[name] = native_run(model, settings, library, dt, instants)
            flops[name] = native_flops(model, settings, name)
        for name in variants:
            library = CoreLibrary.build(model.k, settings.n_horizon, settings.kmax, settings.bounded, derivative=name)
            again = native_run(model, settings, library, dt)
            if again["native_us_median"] < runs[name]["native_us_median"]:
                again["records"] = runs[name]["records"]
                runs[name] = again
        exact = runs["exact"]
        print(f"{label}:")
        for name, r in runs.items():
            speedup, d_theta, d_psi = _against_exact(r, exact)
            print(f"  {name:<8s} {flops[name]['total']:>7d} flops/update; update {r['native_us_median']:.2f} us median, "
                  f"{r['native_us_p99']:.1f} p99, {r['native_us_max']:.1f} max; total CPU {r['total_cpu_s']:.4f} s; "
                  f"{speedup:.2f}x cheaper than exact; max|theta| {r['max_abs_theta']:.6f} ({d_theta:+.3%}), "
                  f"max|psi0 - psi0_d| {r['max_abs_psi0_error']:.6f} ({d_psi:+.3%}); fallback steps {r['fallbacks']}"
                  + (f"; warm guard events {r['warm_guard_events']}" if updates.is_warm(name) else ""))
            for key, value in (("flops", flops[name]["total"]), ("update_us_median", r["native_us_median"]),
                               ("update_us_p99", r["native_us_p99"]), ("update_us_max", r["native_us_max"]),
                               ("total_s", r["total_cpu_s"]), ("speedup", speedup), ("theta_change", d_theta),
                               ("psi0_error_change", d_psi), ("max_abs_theta", r["max_abs_theta"]),
                               ("warm_guard_events", r["warm_guard_events"]),
                               ("max_abs_psi0_error", r["max_abs_psi0_error"])):
                figures[f"native_{tag}_{name}_{key}"] = value
        if tag == "fig13":
            fig13 = runs
            lean = runs[fmu_default]
            figures["nmpc_update_us_median"] = lean["native_us_median"]
            figures["nmpc_update_us_exact_median"] = exact["native_us_median"]
            figures["nmpc_speedup"] = exact["native_us_median"] / lean["native_us_median"]
            figures["nmpc_total_s"] = lean["total_cpu_s"]
            figures["nmpc_exact_total_s"] = exact["total_cpu_s"]
            figures["native_table_build_s"] = lean["table_s"]
    if optimality:
        print("  Optimality (IPOPT, tol 1e-10, the same discretised OCP with the exact geometry, from the same "
              "(t, x) of each native loop):")
        excess = {}
        for name in variants:
            checks = optimality_check(model, defaults.replace(**REFERENCE), fig13[name]["records"])
            excess[name] = [c["cost_excess"] for c in checks]
            figures[f"native_optimality_{name}"] = checks
            print_optimality(name, checks)
        for name in variants[1:]:
            ratios = [le / max(ex, 1e-300) for le, ex in zip(excess[name], excess["exact"])]
            worst = int(np.argmax(ratios))
            print(f"  {name}: largest ratio of cost excess lean/exact {ratios[worst]:.2f} at t = "
                  f"{OPTIMALITY_INSTANTS[worst]:g} s (target <= 2); instants above 2: "
                  f"{[OPTIMALITY_INSTANTS[i] for i, r in enumerate(ratios) if r > 2]}")
            figures[f"native_{name}_max_excess_ratio"] = ratios[worst]
        ratios = [le / max(ex, 1e-300) for le, ex in zip(excess[fmu_default], excess["exact"])]
        worst = int(np.argmax(ratios))
        figures["nmpc_max_cost_excess"] = max(excess[fmu_default])
        figures["nmpc_exact_max_cost_excess"] = max(excess["exact"])
        figures["nmpc_max_excess_ratio"] = ratios[worst]
    return figures


def core_comparison(model, t_end: float = 10.0) -> dict:
    """Figures of the C core against RollingController (see --core)."""
    import logging
    from .native_core import CORE_SCENARIOS, CoreLibrary, core_scenarios, lockstep
    functions = ModelFunctions.from_model(model)
    libraries = {}
    figures = {}
    logging.getLogger("controller.rolling").setLevel(logging.ERROR)  # the fallen runs log thousands
    for name, (settings, x0, events) in core_scenarios(functions).items():
        bounded = settings.u_max > 0
        if bounded not in libraries:
            libraries[bounded] = CoreLibrary.build(model.k, settings.n_horizon, settings.kmax, bounded)
        run = lockstep(model, settings, libraries[bounded], t_end, 1e-3, x0=x0, events=events)
        figures[name] = {"max_du": run["max_du"], "max_u": run["max_u"], "until": run["until"],
                         "fallback_steps": run["fallback_steps"], "mismatches": len(run["mismatch"]),
                         "c_step_us_median": 1e6 * statistics.median(run["c_cpu"]),
                         "python_step_us_median": 1e6 * statistics.median(run["py_cpu"]),
                         "c_setup_s": run["core"].setup_time, "c_heap_bytes": run["core"].heap_bytes}
    assert set(figures) == set(CORE_SCENARIOS)
    return figures


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="also print one JSON line of the figures")
    parser.add_argument("--no-difference", action="store_true",
                        help="skip the forward-difference comparison run")
    parser.add_argument("--no-recovery", action="store_true",
                        help="skip the disturbance-recovery search (about 30 closed loops)")
    parser.add_argument("--recovery", nargs="*", metavar="NAME", default=None,
                        help="only the disturbance-recovery table (every setting, or the names given)")
    parser.add_argument("--negative", action="store_true", help="--recovery with theta set to -value")
    parser.add_argument("--derivative", default=None, help="--recovery with this update (default exact)")
    parser.add_argument("--core", action="store_true",
                        help="only the C core against RollingController, every scenario, 10 s at 1 ms")
    parser.add_argument("--native", action="store_true",
                        help="only the native core's exact and lean updates side by side (and IPOPT check)")
    parser.add_argument("--no-optimality", action="store_true", help="with --native: skip the IPOPT check")
    parser.add_argument("--rti", action="store_true",
                        help="only the real-time iteration (mode 2) beside exact C/GMRES (with --no-recovery: "
                             "without the recovery search)")
    parser.add_argument("--variants", nargs="+", metavar="DERIVATIVE", default=None,
                        help=f"with --native: the updates to compare (default {' '.join(NATIVE_VARIANTS)}; "
                             "exact and the FMU's default are always included)")
    args = parser.parse_args(argv)
    from fmu_src.model import SnakeModel  # the tool, not the run-time core, uses the project model

    model = SnakeModel()
    if args.recovery is not None:
        unknown = [n for n in args.recovery if n not in RECOVERY_SETTINGS]
        if unknown:
            raise SystemExit(f"controller.bench: unknown recovery setting(s) {unknown}; known: "
                             f"{list(RECOVERY_SETTINGS)}")
        sign = -1.0 if args.negative else 1.0
        from .settings import DERIVATIVES
        if args.derivative is not None and args.derivative not in DERIVATIVES:
            raise SystemExit(f"controller.bench: unknown --derivative {args.derivative!r}; known: {list(DERIVATIVES)}")
        print(f"Disturbance recovery (Fig. 13 loop, N = 20, kmax = 5, 1 ms, {args.derivative or 'exact'} update; theta := "
              f"{'-' if sign < 0 else ''}value at t = {DISTURBANCE_TIME:g} s; bisection on a "
              f"{DISTURBANCE_STEP:g} rad grid up to {DISTURBANCE_GRID[-1]:g} rad; recovered = |theta| < "
              f"{RECOVERY_THETA} rad from {RECOVERY_TIME:g} s after on, head kept up):")
        table = recovery_table(model, args.recovery or None, sign=sign, derivative=args.derivative)
        if args.json:
            print(json.dumps({name: {"largest": f["largest"], "first_failure": f["first_failure"],
                                     "runs": f["runs"]} for name, f in table.items()}))
        return
    if args.core:
        figures = core_comparison(model)
        for name, f in figures.items():
            print(f"{name:<18s} max|u_C - u_Python| = {f['max_du']:.3g} (max|u| {f['max_u']:.3g}) "
                  f"compared to t = {f['until']:.3f} s, flag mismatches {f['mismatches']}; step C "
                  f"{f['c_step_us_median']:.1f} us, Python {f['python_step_us_median']:.1f} us (median); "
                  f"C setup {f['c_setup_s'] * 1e3:.1f} ms, {f['c_heap_bytes'] / 1e6:.2f} MB")
        if args.json:
            print(json.dumps(figures))
        return
    # the paper's formulation (the controllers' default is terminal_weight = 1)
    defaults = ControllerSettings.paper_nmpc()
    if args.rti:
        figures = rti_comparison(model, defaults, recovery=not args.no_recovery)
        if args.json:
            print(json.dumps(figures))
        return
    if args.native:
        variants = NATIVE_VARIANTS
        if args.variants:
            unknown = [v for v in args.variants if v not in updates.accepted_names("core")]
            if unknown:
                parser.exit(1, f"bench: unknown --variants {unknown}; known: "
                               f"{', '.join(updates.accepted_names('core'))}\n")
            variants = args.variants
        figures = native_comparison(model, defaults, variants=variants, optimality=not args.no_optimality)
        if args.json:
            print(json.dumps(figures))
        return
    print("Paper NMPC scenario: Q = diag(1e5, 2e5, 5e3, 1), r = 1, T_f = 1 s, alpha = 1, 10 s, "
          "start at equilibrium (compiled updates cached; first run compiles)")
    ours = run_nmpc(model, defaults, RECOMMENDED_SAMPLING_PERIOD)
    ref = run_nmpc(model, defaults.replace(**REFERENCE), REFERENCE_DT, instants=OPTIMALITY_INSTANTS)
    print(_line("defaults", ours))
    print(_line("reference (N=20, kmax=5, 1 ms)", ref))
    theta0, psi_error0 = PERTURBED_START
    x0 = [theta0, model.psi0_ref(defaults.s_h_start) + psi_error0, 0.0, 0.0]
    perturbed = run_nmpc(model, defaults.replace(terminal_weight=1.0), RECOMMENDED_SAMPLING_PERIOD, x0=x0)
    print(_line(f"terminal_weight=1, start ({theta0:g}, psi0_d{psi_error0:+g})", perturbed))
    ratio = ours["max_abs_theta"] / ref["max_abs_theta"]
    print(f"max|theta| ratio defaults/reference = {ratio:.3f} (target <= {THETA_TOLERANCE}); "
          f"total NMPC CPU at defaults {ours['total_cpu_s']:.4f} s (target <= {PAPER_CPU_S} s, "
          f"stretch <= 0.1 s)")
    diff = None
    if not args.no_difference:
        diff = run_nmpc(model, defaults.replace(derivative="difference"), RECOMMENDED_SAMPLING_PERIOD)
        print(_line("defaults, forward differences", diff))
    lean = lean_comparison(model, defaults, ours, ref, recovery=not args.no_recovery)
    native = native_comparison(model, defaults)
    t7, t8 = riccati_time(model, 1e7), riccati_time(model, 1e8)
    print(f"NSLQC Riccati solve (S_f by CARE + fixed-step RK4 sweep, 4 steps per 2 ms + spline): "
          f"{t7:.4f} s for Q = diag(1e7,1,1,1), {t8:.4f} s for diag(1e8,1,1,1)")
    print("Defaults: N = 15 is the smallest horizon within 1.2x of the reference's max|theta| "
          "(N = 10 gives 1.28x); kmax = 5 (3 is the minimum that converges at N = 15); 10 ms "
          "sampling changes max|theta| by < 2 % against 1 ms at a tenth of the updates.")
    if args.json:
        figures = {"defaults_exact_total_s": ours["total_cpu_s"],
                   "defaults_exact_update_us_median": ours["step_us_median"],
                   "nslqc_riccati_s": t7,
                   "defaults_exact_update_us_max": ours["step_us_max"],
                   "defaults_exact_native_us_median": ours["native_us_median"],
                   "defaults_exact_max_abs_theta": ours["max_abs_theta"],
                   "reference_total_s": ref["total_cpu_s"], "reference_update_us_median": ref["step_us_median"],
                   "reference_max_abs_theta": ref["max_abs_theta"], "theta_ratio": ratio,
                   "perturbed_max_abs_theta": perturbed["max_abs_theta"],
                   "perturbed_fallbacks": perturbed["fallbacks"],
                   "defaults": {"n_horizon": ours["n_horizon"], "kmax": ours["kmax"], "dt": ours["dt"]}}
        figures.update(lean)
        figures.update(native)  # the headline nmpc_* keys: the native FMU's update
        if diff is not None:
            figures["difference_total_s"] = diff["total_cpu_s"]
            figures["difference_update_us_median"] = diff["step_us_median"]
        print(json.dumps(figures))


if __name__ == "__main__":
    main()
