"""`python -m harness bench` (= `python -m controller.bench cosim`, one
subcommand of the benchmarks' command): timing figures of the controllers and
of the FMUs.

* the controllers' own figures (``controller.experiments.run_nmpc`` on the paper's NMPC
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
  taken out (``fmu_src.fmi.bench``);
* the multibody plant (``SnakeMultibodyPlant.fmu``, beside the plant FMU or
  given as ``multibody_path``; skipped with a message when absent): its cost
  per 1 ms communication step, split into fmi2SetReal (u, s_h), fmi2DoStep
  and fmi2GetReal (the harness's six outputs), against the robot's own step
  (the FMU's copy of snake_multibody_core, no FMI) and MuJoCo's mj_step
  alone, at the FMU's default internal step (0.5 ms) and validate's 0.25 ms;
  and the wall time of the 10 s NMPC closed loop (Fig. 13 weights, the main
  controller FMU, 0.25 ms as validate runs it; target < 10 s).

With ``--json`` the last line of the output is one JSON object.
"""
from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from harness.master.cosim import RunConfig, run_cosimulation
from harness.master.interface import read_fmu
from harness.paper.report import CASES

NMPC_PAPER = CASES["nmpc_fig13"]


def _library_figures() -> dict:
    """The controllers' own benchmark (controller.experiments), on the reference closed loop."""
    from controller import experiments
    from controller.settings import RECOMMENDED_SAMPLING_PERIOD, ControllerSettings
    from fmu_src.model.snake_model import SnakeModel

    model = SnakeModel()
    defaults = ControllerSettings()
    figures = {"source": "controller.bench"}
    for label, settings, dt in (("default", defaults, RECOMMENDED_SAMPLING_PERIOD),
                                ("n20_k5_1ms", defaults.replace(n_horizon=20, kmax=5), 1e-3)):
        run = experiments.run_nmpc(model, settings, dt)
        figures[f"nmpc_{label}"] = {
            "n_horizon": run["n_horizon"], "kmax": run["kmax"], "dt_s": run["dt"],
            "total_cpu_s": run["total_cpu_s"],
            "update_us_median": run["step_us_median"], "update_us_max": run["step_us_max"],
            "native_update_us_median": run["native_us_median"],
            "max_abs_theta_rad": run["max_abs_theta"], "backend": run["backend"],
        }
    figures["nslqc_riccati_s"] = experiments.riccati_time(model, 1e7)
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
        # keyed by build kind; a second FMU of the same kind (two native builds,
        # e.g. exact vs lean) gets its file name too, or it would replace the first
        kind = controller_kind(controller)
        if kind in out:
            kind = f"{kind}-{Path(path).stem}"
        while kind in out:
            kind += f"-{i}"
        out[kind] = {"fmu": str(path)}
        for interface in (("me", "cs") if i == 0 else ("cs",)):
            out[kind][interface] = _cosim_run(plant, controller, dt, t_end, interface)
    return out


def cosim_figures(result) -> dict:
    """The timing figures of one co-simulation run (a harness.master.cosim.RunResult).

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
    trivial call into the library (fmu_src.fmi.bench, the native build's
    measurement), or None without that module."""
    try:
        from fmu_src.fmi.bench import native_dostep_overhead
    except ImportError:
        return None
    return native_dostep_overhead(controller_path)


MULTIBODY_FMU_NAME = "SnakeMultibodyPlant.fmu"
# MuJoCo internal steps measured: the FMU's default and the one harness validate runs with
MULTIBODY_TIMESTEPS = (5e-4, 2.5e-4)
MULTIBODY_LOOP_TIMESTEP = 2.5e-4
MULTIBODY_COST_STEPS = 1000


def _multibody_step_costs(fmu_path, timestep: float, dt: float, n_steps: int) -> dict:
    """Medians (us) per communication step of dt: the FMU's fmi2SetReal / fmi2DoStep /
    fmi2GetReal through its own ctypes functions, then, on the FMU's copy of the core (the
    same file, loaded from the unzipped resources, so the same code), the robot's step
    without FMI and MuJoCo's mj_step alone.  A gentle roll command and s_h ramp from 0.4 m."""
    import ctypes
    import importlib.util
    import shutil
    import sys
    import tempfile

    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    description = read_model_description(str(fmu_path))
    refs = {v.name: v.valueReference for v in description.modelVariables}
    unzipped = extract(str(fmu_path), tempfile.mkdtemp(prefix="bench_multibody_"))
    try:
        fmu = FMU2Slave(guid=description.guid, unzipDirectory=unzipped,
                        modelIdentifier=description.coSimulation.modelIdentifier, instanceName="bench")
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.setReal([refs["timestep"], refs["s_h"]], [timestep, 0.4])
        fmu.exitInitializationMode()
        do_step, get, put = (fmu._functions[f"fmi2{name}"] for name in ("DoStep", "GetReal", "SetReal"))
        outputs = ("theta", "psi0", "dtheta", "dpsi0", "psi0_ref", "head_z")
        out_refs = (ctypes.c_uint * len(outputs))(*(refs[n] for n in outputs))
        out_values = (ctypes.c_double * len(outputs))()
        in_refs = (ctypes.c_uint * 2)(refs["u"], refs["s_h"])
        in_values = (ctypes.c_double * 2)()
        clock = time.perf_counter
        times = {"set": [], "do_step": [], "get": []}

        def command(i):
            return 5.0 * math.sin(6.0 * dt * i), 0.4 + 1e-5 * i

        for i in range(n_steps):
            in_values[0], in_values[1] = command(i)
            a = clock()
            put(fmu.component, in_refs, 2, in_values)
            b = clock()
            status = do_step(fmu.component, i * dt, dt, 1)
            c = clock()
            get(fmu.component, out_refs, len(outputs), out_values)
            d = clock()
            if status != 0:
                raise RuntimeError(f"the multibody FMU's doStep returned {status} at step {i}")
            times["set"].append(b - a)
            times["do_step"].append(c - b)
            times["get"].append(d - c)
        fmu.terminate()
        fmu.freeInstance()

        spec = importlib.util.spec_from_file_location(
            "bench_multibody_core", Path(unzipped) / "resources" / "snake_multibody_core.py")
        core = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = core  # dataclasses look their module up while the file runs
        try:
            spec.loader.exec_module(core)
        finally:
            del sys.modules[spec.name]
        robot = core.MultibodySnake(core.Params(timestep=timestep), 5)
        robot.reset(0.4)
        core_times = []
        for i in range(n_steps):
            u, s_h = command(i)
            a = clock()
            robot.step(u, s_h, dt)
            core_times.append(clock() - a)
        substeps = max(1, math.ceil(dt / timestep - 1e-9))
        mj_times = []
        for _ in range(n_steps):
            a = clock()
            for _ in range(substeps):
                robot._mj.mj_step(robot.model, robot.data)
            mj_times.append(clock() - a)
    finally:
        shutil.rmtree(unzipped, ignore_errors=True)
    median = lambda values: float(np.median(values) * 1e6)  # noqa: E731
    figures = {f"fmu_{name}_us": median(values) for name, values in times.items()}
    figures["fmu_total_us"] = figures["fmu_set_us"] + figures["fmu_do_step_us"] + figures["fmu_get_us"]
    figures.update(timestep_s=timestep, substeps=substeps, core_step_us=median(core_times),
                   mujoco_us=median(mj_times))
    # what the FMI layer (C front, pythonfmu, slave) adds to the robot's step, and the core's
    # own Python (servo targets, friction, checks) beyond MuJoCo
    figures["fmi_layer_us"] = figures["fmu_total_us"] - figures["core_step_us"]
    figures["core_python_us"] = figures["core_step_us"] - figures["mujoco_us"]
    return figures


def multibody_figures(multibody_path, controller_path, dt: float = 1e-3, t_end: float = 10.0,
                      log=print, n_steps: int = MULTIBODY_COST_STEPS) -> dict:
    """The multibody plant's figures (module docstring): per-step costs at each of
    MULTIBODY_TIMESTEPS and the NMPC closed loop over t_end at MULTIBODY_LOOP_TIMESTEP."""
    from harness.master.cosim import CosimError

    out = {"fmu": str(multibody_path), "dt_s": dt, "steps": {}}
    for timestep in MULTIBODY_TIMESTEPS:
        fig = _multibody_step_costs(multibody_path, timestep, dt, n_steps)
        out["steps"][f"{timestep:g}"] = fig
        log(f"  multibody, MuJoCo step {timestep * 1e3:g} ms: {fig['fmu_total_us']:.1f} us per {dt * 1e3:g} ms "
            f"step = setReal {fig['fmu_set_us']:.1f} + doStep {fig['fmu_do_step_us']:.1f} + getReal "
            f"{fig['fmu_get_us']:.1f}; robot step without FMI {fig['core_step_us']:.1f} us (MuJoCo "
            f"{fig['mujoco_us']:.1f} us for {fig['substeps']} mj_step, core Python {fig['core_python_us']:.1f} us), "
            f"FMI layer {fig['fmi_layer_us']:.1f} us  [medians]")
    plant = read_fmu(multibody_path, "plant")
    controller = read_fmu(controller_path, "controller")
    params = dict(NMPC_PAPER, timestep=MULTIBODY_LOOP_TIMESTEP)
    config = RunConfig(dt=dt, t_end=t_end, params=params, plant_interface="cs",
                       label=f"bench nmpc multibody {controller_kind(controller)}")
    cpu_start = time.process_time()
    try:
        result = run_cosimulation(plant, controller, config)
    except CosimError as exc:  # MuJoCo diverged (a controller losing the head commands such roll rates)
        out["loop"] = {"failed": str(exc).splitlines()[0]}
        log(f"  multibody NMPC loop failed: {out['loop']['failed']}")
        return out
    loop = dict(cosim_figures(result), process_cpu_s=time.process_time() - cpu_start,
                controller_fmu_kind=controller_kind(controller), t_end_s=t_end, timestep_s=MULTIBODY_LOOP_TIMESTEP,
                stepping_wall_s=float(np.sum(result.plant_step_wall_s) + np.sum(result.controller_step_wall_s)),
                min_head_z_m=float(np.min(result.data["head_z"])) if "head_z" in result.data.dtype.names else None)
    out["loop"] = loop
    log(f"  multibody NMPC loop ({t_end:g} s, {controller_kind(controller)} controller, MuJoCo step "
        f"{MULTIBODY_LOOP_TIMESTEP * 1e3:g} ms): wall {loop['wall_s']:.2f} s (target < 10 s for 10 s), process CPU "
        f"{loop['process_cpu_s']:.2f} s, in the FMUs' doSteps {loop['stepping_wall_s']:.2f} s; plant step "
        f"{loop['plant_step_us_median']:.1f} us median; max |theta| {loop['max_abs_theta_rad']:.3g} rad")
    return out


def run_bench(plant_path, controller_path, dt: float = 1e-3, t_end: float = 10.0, log=print,
              other_controllers=(), multibody_path=None) -> dict:
    """All figures; ``controller_path`` is the main controller FMU, ``other_controllers``
    more builds to compare (CS plant only), ``multibody_path`` the multibody plant FMU
    (default: SnakeMultibodyPlant.fmu beside the plant FMU; skipped when absent)."""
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

    multibody_path = Path(multibody_path) if multibody_path else Path(plant_path).parent / MULTIBODY_FMU_NAME
    if multibody_path.is_file():
        log(f"multibody plant {multibody_path} ...")
        try:
            multibody = multibody_figures(multibody_path, controller_path, dt, t_end, log)
        except Exception as exc:  # noqa: BLE001 - the other figures are measured already: keep them
            message = "; ".join(line.strip() for line in str(exc).splitlines() if line.strip()) or type(exc).__name__
            log(f"  multibody figures failed: {message}")
            summary["multibody"] = {"fmu": str(multibody_path), "error": message}
        else:
            default_steps = multibody["steps"][f"{MULTIBODY_TIMESTEPS[0]:g}"]
            loop_steps = multibody["steps"][f"{MULTIBODY_LOOP_TIMESTEP:g}"]
            summary.update({
                "multibody_step_us": default_steps["fmu_total_us"],
                "multibody_step_fine_us": loop_steps["fmu_total_us"],
                "multibody_fmi_layer_us": default_steps["fmi_layer_us"],
                "multibody_nmpc_loop_wall_s": multibody.get("loop", {}).get("wall_s"),
                "multibody": multibody,
            })
    else:
        log(f"multibody plant: no {multibody_path} (build it with build_fmu.py --only multibody); skipped")
    summary.update({"bench_wall_s": time.perf_counter() - started, "library": lib, "cosim": cosim})
    return summary
