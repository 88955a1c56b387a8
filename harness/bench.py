"""`python -m harness bench`: timing figures of the controllers and of the FMUs.

* the controllers' own figures (``controller.bench`` on the paper's NMPC
  scenario, 10 s): microseconds per controller step and total controller CPU
  at the library's default N, kmax and sampling period, and at N = 20,
  kmax = 5, 1 ms; the NSLQC's Riccati solve time (median of 3);
* the co-simulation wall time of the 10 s NMPC run with both FMUs (plant as
  ME with CVode, and as CS), at the harness's 1 ms step, for the main
  controller FMU (the native one by default), and with the CS plant for the
  other build (the pythonfmu one) when it is there;
* the FMU overheads: per controller doStep, the wall time beyond the
  controller's own solve_time (as the harness calls it, through fmpy's ctypes
  functions), per plant step the time to advance it, and for the native
  controller its fmi2DoStep cost beyond the update with the Python call cost
  taken out (``fmu_src.native_bench``).

With ``--json`` the last line of the output is one JSON object.
"""
from __future__ import annotations

import time

import numpy as np

from harness.cosim import RunConfig, run_cosimulation
from harness.interface import read_fmu
from harness.paper import CASES

NMPC_PAPER = CASES["nmpc_fig13"]


def _library_figures() -> dict:
    """The controllers' own benchmark (controller.bench), on the reference closed loop."""
    from controller import bench as controller_bench
    from controller.settings import RECOMMENDED_SAMPLING_PERIOD, ControllerSettings
    from fmu_src.model import SnakeModel

    model = SnakeModel()
    defaults = ControllerSettings()
    figures = {"source": "controller.bench"}
    for label, settings, dt in (("default", defaults, RECOMMENDED_SAMPLING_PERIOD),
                                ("n20_k5_1ms", defaults.replace(n_horizon=20, kmax=5), 1e-3)):
        run = controller_bench.run_nmpc(model, settings, dt)
        figures[f"nmpc_{label}"] = {
            "n_horizon": run["n_horizon"], "kmax": run["kmax"], "dt_s": run["dt"],
            "total_cpu_s": run["total_cpu_s"],
            "update_us_median": run["step_us_median"], "update_us_max": run["step_us_max"],
            "native_update_us_median": run["native_us_median"],
            "max_abs_theta_rad": run["max_abs_theta"], "backend": run["backend"],
        }
    figures["nslqc_riccati_s"] = controller_bench.riccati_time(model, 1e7)
    return figures


def controller_kind(fmu) -> str:
    """"pythonfmu" or "native" (our two controller builds; anything not made by PythonFMU is native)."""
    return "pythonfmu" if (fmu.description.generationTool or "").startswith("PythonFMU") else "native"


def _cosim_run(plant, controller, dt: float, t_end: float, interface: str) -> dict:
    config = RunConfig(dt=dt, t_end=t_end, params=dict(NMPC_PAPER), plant_interface=interface,
                       label=f"bench nmpc {controller_kind(controller)} {interface}")
    cpu_start = time.process_time()
    result = run_cosimulation(plant, controller, config)
    # process CPU beside the wall time: on a loaded machine the wall time also
    # counts the time spent waiting for a core
    return dict(cosim_figures(result), process_cpu_s=time.process_time() - cpu_start)


def _cosim_figures(plant_path, controller_paths, dt: float, t_end: float) -> dict:
    """The 10 s NMPC run per controller FMU: the first with the plant as ME and as CS,
    the others with the CS plant.  kind -> interface -> figures."""
    plant = read_fmu(plant_path, "plant")
    out = {}
    for i, path in enumerate(controller_paths):
        controller = read_fmu(path, "controller")
        kind = controller_kind(controller)
        out[kind] = {"fmu": str(path)}
        for interface in (("me", "cs") if i == 0 else ("cs",)):
            out[kind][interface] = _cosim_run(plant, controller, dt, t_end, interface)
    return out


def cosim_figures(result) -> dict:
    """The timing figures of one co-simulation run (a harness.cosim.RunResult).

    Per step n the master measured the wall time around the controller's
    fmi2DoStep; the controller reported its own CPU time as solve_time in row
    n (the last row, t_end, has no step).  The FMU overhead of a step is the
    difference of the two."""
    solve = result.data["solve_time"][:-1]
    overhead_us = (result.controller_step_wall_s - solve) * 1e6
    return {
        "wall_s": result.wall_s,
        "controller_cpu_s": float(np.sum(solve)),
        "controller_init_s": result.controller_init_wall_s,
        "controller_fmu_overhead_us_median": float(np.median(overhead_us)),
        "controller_fmu_overhead_us_mean": float(np.mean(overhead_us)),
        "controller_do_step_us_median": float(np.median(result.controller_step_wall_s * 1e6)),
        "controller_do_step_us_mean": float(np.mean(result.controller_step_wall_s * 1e6)),
        "controller_solve_us_mean": float(np.mean(solve) * 1e6),
        "plant_step_us_median": float(np.median(result.plant_step_wall_s * 1e6)),
        "max_abs_theta_rad": float(np.max(np.abs(result.data["theta"]))),
    }


def _native_step_figures(controller_path) -> dict | None:
    """The native controller FMU's doStep cost beyond its update: each fmi2DoStep
    call's wall time minus the update's own time (solve_time) minus the cost of a
    trivial call into the library (fmu_src.native_bench, the native build's
    measurement), or None without that module."""
    try:
        from fmu_src.native_bench import native_dostep_overhead
    except ImportError:
        return None
    return native_dostep_overhead(controller_path)


def run_bench(plant_path, controller_path, dt: float = 1e-3, t_end: float = 10.0, log=print,
              other_controllers=()) -> dict:
    """All figures; ``controller_path`` is the main controller FMU, ``other_controllers``
    more builds to compare (CS plant only)."""
    started = time.perf_counter()
    log("controllers (library) ...")
    lib = _library_figures()
    default, fine = lib.get("nmpc_default", {}), lib.get("nmpc_n20_k5_1ms", {})
    for label, fig in (("NMPC, library defaults", default), ("NMPC, N = 20, kmax = 5, 1 ms", fine)):
        if fig:
            log(f"  {label} (N = {fig['n_horizon']}, kmax = {fig['kmax']}, dt = {fig['dt_s']:g} s): "
                f"update {fig['update_us_median']:.1f} us median, {fig['update_us_max']:.1f} us max; "
                f"total {fig['total_cpu_s']:.3f} s for 10 s; max |theta| {fig['max_abs_theta_rad']:.4g} rad")
    log(f"  NSLQC Riccati solve: {lib['nslqc_riccati_s'] * 1e3:.1f} ms   [{lib['source']}]")

    log(f"co-simulation, NMPC paper scenario, dt = {dt:g} s, {t_end:g} s ...")
    paths = [controller_path, *[p for p in other_controllers if str(p) != str(controller_path)]]
    cosim = _cosim_figures(plant_path, paths, dt, t_end)
    for kind, runs in cosim.items():
        for interface in ("me", "cs"):
            if interface not in runs:
                continue
            fig = runs[interface]
            log(f"  {kind} controller, plant {interface.upper()}: wall {fig['wall_s']:.2f} s, process CPU "
                f"{fig['process_cpu_s']:.2f} s (controller CPU {fig['controller_cpu_s']:.3f} s, "
                f"init {fig['controller_init_s']:.2f} s); "
                f"controller doStep {fig['controller_do_step_us_median']:.1f} us = FMU overhead "
                f"{fig['controller_fmu_overhead_us_median']:.1f} us + controller; plant step "
                f"{fig['plant_step_us_median']:.1f} us  [medians, through fmpy's ctypes functions]")
    main_kind = next(iter(cosim))
    main = cosim[main_kind]
    native_step = _native_step_figures(cosim["native"]["fmu"]) if "native" in cosim else None
    if native_step:
        log(f"  native controller fmi2DoStep beyond its update: {native_step['overhead_median_us']:.3f} us median, "
            f"{native_step['overhead_p90_us']:.3f} us 90th percentile (target <= 1 us median; doStep "
            f"{native_step['dostep_median_us']:.2f} us, update {native_step['update_median_us']:.2f} us, "
            f"empty ctypes call {native_step['ctypes_call_median_us']:.2f} us subtracted)")

    summary = {
        "nmpc_total_s": default.get("total_cpu_s"),
        "nmpc_update_us_median": default.get("update_us_median"),
        "nmpc_update_us_max": default.get("update_us_max"),
        "nmpc_n20_k5_1ms_total_s": fine.get("total_cpu_s"),
        "nmpc_n20_k5_1ms_update_us_median": fine.get("update_us_median"),
        "nslqc_riccati_s": lib["nslqc_riccati_s"],
        "controller_fmu_kind": main_kind,
        "cosim_wall_s": main["me"]["wall_s"],
        "cosim_wall_cs_plant_s": main["cs"]["wall_s"],
        "cosim_controller_cpu_s": main["me"]["controller_cpu_s"],
        "controller_fmu_overhead_us": main["me"]["controller_fmu_overhead_us_median"],
        "plant_me_step_us": main["me"]["plant_step_us_median"],
        "plant_cs_step_us": main["cs"]["plant_step_us_median"],
        "cosim_dt_s": dt,
    }
    for kind, runs in cosim.items():
        # the same figure for each build, measured the same way in this run
        summary[f"{kind}_controller_fmu_overhead_us"] = runs["cs"]["controller_fmu_overhead_us_median"]
        summary[f"{kind}_cosim_wall_cs_plant_s"] = runs["cs"]["wall_s"]
        summary[f"{kind}_cosim_cpu_cs_plant_s"] = runs["cs"]["process_cpu_s"]
        summary[f"{kind}_cosim_controller_cpu_cs_plant_s"] = runs["cs"]["controller_cpu_s"]
    if native_step:
        summary["native_do_step_overhead_us"] = native_step["overhead_median_us"]
        summary["native_do_step"] = native_step
    summary.update({"bench_wall_s": time.perf_counter() - started, "library": lib, "cosim": cosim})
    return summary
