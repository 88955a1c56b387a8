"""What the FMU wrapping costs around the controller: microseconds per doStep
beyond the controller's own ``solve_time``.

The controller is fed the reference state it reports (psi0 = psi0_ref of the
previous step, a small theta offset; no plant), so the figures are the FMU's
and the controller's alone.  ``python -m controller.bench fmu
build/RollingController.fmu`` prints them (``python -m controller.fmu.bench``:
the same, the earlier spelling).
"""
from __future__ import annotations

import statistics
import time

from .runner import ControllerFmu


def measure_fmu_overhead(fmu_path, mode: int = 1, n_steps: int = 300, dt: float = 0.01,
                         warmup_steps: int = 20) -> dict:
    """Run ``n_steps`` doSteps and time them.

    Returns microseconds (median over steps, except where noted):
    ``do_step_us`` wall time of fmi2DoStep, ``solve_us`` the controller's own
    time (the solve_time output), ``overhead_us`` their difference per step,
    ``set_inputs_us`` / ``get_outputs_us`` the fmi2SetReal of the four inputs
    and the fmi2GetReal of the five outputs, and ``overhead_mean_us``.
    """
    with ControllerFmu(fmu_path, instance_name=f"bench_mode{mode}") as fmu:
        x = [0.001, 0.0, 0.0, 0.0]
        fmu.initialize(0.0, x, {"mode": mode})
        do_step, solve, set_inputs, get_outputs = [], [], [], []
        for n in range(warmup_steps + n_steps):
            t = n * dt
            start = time.perf_counter()
            fmu.set_state_inputs(x)
            after_set = time.perf_counter()
            fmu.slave.doStep(t, dt)
            after_step = time.perf_counter()
            outputs = fmu.outputs()
            after_get = time.perf_counter()
            x = [0.001, outputs["psi0_ref"], 0.0, 0.0]
            if n >= warmup_steps:
                set_inputs.append(after_set - start)
                do_step.append(after_step - after_set)
                get_outputs.append(after_get - after_step)
                solve.append(outputs["solve_time"])
    overhead = [step - own for step, own in zip(do_step, solve)]
    us = 1e6
    return {
        "mode": mode,
        "steps": n_steps,
        "do_step_us": statistics.median(do_step) * us,
        "solve_us": statistics.median(solve) * us,
        "overhead_us": statistics.median(overhead) * us,
        "overhead_mean_us": statistics.fmean(overhead) * us,
        "set_inputs_us": statistics.median(set_inputs) * us,
        "get_outputs_us": statistics.median(get_outputs) * us,
    }


def format_overhead(result: dict) -> str:
    name = {0: "NSLQC", 1: "NMPC"}.get(result["mode"], str(result["mode"]))
    return (f"controller FMU, {name}: doStep {result['do_step_us']:.1f} us = controller "
            f"{result['solve_us']:.1f} us + FMU overhead {result['overhead_us']:.1f} us "
            f"(mean {result['overhead_mean_us']:.1f} us); setReal(4 inputs) "
            f"{result['set_inputs_us']:.1f} us, getReal(5 outputs) {result['get_outputs_us']:.1f} us "
            f"[median of {result['steps']} steps]")


def main(argv=None):
    """python -m controller.bench fmu [FMU] [--steps N]."""
    import sys

    from controller.bench import main as bench_main
    return bench_main(["fmu", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    raise SystemExit(main())
