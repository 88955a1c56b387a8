"""Benchmark of the controllers on the paper's scenarios (not a timed test).

    python -m controller.bench [--json] [--no-difference] [--core]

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
terminal_weight = 0, the default): 0.063, 0.049, 0.044 rad at N = 10, 15,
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
import statistics
import time

import numpy as np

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
    step()'s solve_time, so other processes on the machine do not count)."""

    def __init__(self, update):
        self.update = update
        self.durations = []
        self.backend = update.backend
        self.path = update.path
        self.function = update.function

    def __call__(self, *args):
        started = time.thread_time()
        out = self.update(*args)
        self.durations.append(time.thread_time() - started)
        return out


# The start reported to diverge before the terminal cost (robustness figure).
PERTURBED_START = (0.02, -0.05)  # theta(0), psi0(0) - psi0_d(s_h(0))


def run_nmpc(model, settings: ControllerSettings, dt: float, x0=None) -> dict:
    ctrl = RollingController.from_model(model, settings)
    timed = _TimedUpdate(ctrl._update)
    ctrl._update = timed
    result = simulate(model, controller=ctrl, dt=dt, x0=x0)
    step_us = result.solve_time * 1e6
    native_us = np.array(timed.durations) * 1e6
    return {
        "n_horizon": ctrl.settings.n_horizon, "kmax": ctrl.settings.kmax, "dt": dt,
        "derivative": ctrl.settings.derivative, "backend": ctrl.backend,
        "updates": int(result.t.size),
        "step_us_median": float(np.median(step_us)), "step_us_max": float(np.max(step_us)),
        "native_us_median": float(np.median(native_us)), "native_us_max": float(np.max(native_us)),
        "total_cpu_s": result.controller_cpu(),
        "max_abs_theta": result.max_abs_theta(), "max_abs_psi0_error": result.max_abs_psi0_error(),
        "max_abs_u": result.max_abs_u(), "fallbacks": int(np.sum(result.fallback)),
    }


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
    parser.add_argument("--core", action="store_true",
                        help="only the C core against RollingController, every scenario, 10 s at 1 ms")
    args = parser.parse_args(argv)
    from fmu_src.model import SnakeModel  # the tool, not the run-time core, uses the project model

    model = SnakeModel()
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
    defaults = ControllerSettings()
    print("Paper NMPC scenario: Q = diag(1e5, 2e5, 5e3, 1), r = 1, T_f = 1 s, alpha = 1, 10 s, "
          "start at equilibrium (compiled updates cached; first run compiles)")
    ours = run_nmpc(model, defaults, RECOMMENDED_SAMPLING_PERIOD)
    ref = run_nmpc(model, defaults.replace(**REFERENCE), REFERENCE_DT)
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
    t7, t8 = riccati_time(model, 1e7), riccati_time(model, 1e8)
    print(f"NSLQC Riccati solve (S_f by CARE + fixed-step RK4 sweep, 4 steps per 2 ms + spline): "
          f"{t7:.4f} s for Q = diag(1e7,1,1,1), {t8:.4f} s for diag(1e8,1,1,1)")
    print("Defaults: N = 15 is the smallest horizon within 1.2x of the reference's max|theta| "
          "(N = 10 gives 1.28x); kmax = 5 (3 is the minimum that converges at N = 15); 10 ms "
          "sampling changes max|theta| by < 2 % against 1 ms at a tenth of the updates.")
    if args.json:
        figures = {"nmpc_total_s": ours["total_cpu_s"], "nmpc_update_us_median": ours["step_us_median"],
                   "nslqc_riccati_s": t7,
                   "nmpc_update_us_max": ours["step_us_max"], "nmpc_native_us_median": ours["native_us_median"],
                   "nmpc_max_abs_theta": ours["max_abs_theta"],
                   "reference_total_s": ref["total_cpu_s"], "reference_update_us_median": ref["step_us_median"],
                   "reference_max_abs_theta": ref["max_abs_theta"], "theta_ratio": ratio,
                   "perturbed_max_abs_theta": perturbed["max_abs_theta"],
                   "perturbed_fallbacks": perturbed["fallbacks"],
                   "defaults": {"n_horizon": ours["n_horizon"], "kmax": ours["kmax"], "dt": ours["dt"]}}
        if diff is not None:
            figures["difference_total_s"] = diff["total_cpu_s"]
            figures["difference_update_us_median"] = diff["step_us_median"]
        print(json.dumps(figures))


if __name__ == "__main__":
    main()
