"""Timing of the native FMUs (for ``python -m harness bench --json``;
``python -m controller.bench native-fmu [BUILD_DIR]`` prints both figures).

:func:`native_dostep_overhead`: what RollingControllerNative's fmi2DoStep costs
beyond the controller update itself, per call: the wall time of the call
minus the update's own time (the FMU's ``solve_time`` output, thread CPU
time of rc_step) minus the cost of calling into the library through ctypes
(measured on a trivial FMI call, fmi2GetRealStatus). Median and 90th
percentile in microseconds.

:func:`native_closed_loop_wall_time`: the 10 s closed loop at 1 ms of both
native FMUs (CS plant) through fmpy's FMU2Slave calls, controller first at
each communication point, as the fmpy harness steps them: wall time (and
the process's CPU time, less sensitive to other load on the machine).

Both take the built FMUs (``python build_fmu.py``); timings on a shared
machine are noisy, so compare figures of one run.
"""
from __future__ import annotations

import ctypes
import time
from pathlib import Path

import numpy as np

STATE_NAMES = ("theta", "psi0", "dtheta", "dpsi0")


def _slave(fmu_path: Path, name: str):
    from fmpy import extract, read_model_description
    from fmpy.fmi2 import FMU2Slave

    unzipdir = extract(str(fmu_path))
    md = read_model_description(unzipdir)
    fmu = FMU2Slave(guid=md.guid, unzipDirectory=unzipdir, modelIdentifier=md.coSimulation.modelIdentifier,
                    instanceName=name)
    fmu.instantiate(loggingOn=False)
    return fmu, {v.name: v.valueReference for v in md.modelVariables}, unzipdir


def _measurement(t: float) -> list[float]:
    """A plausible slow motion near the equilibrium (the update's cost does not depend on it much)."""
    return [0.02 * np.sin(3 * t), 0.1 * t, 0.06 * np.cos(3 * t), 0.1]


def native_dostep_overhead(controller_fmu: str | Path, steps: int = 3000, mode: int = 1, dt: float = 1e-3) -> dict:
    """Per-call cost of the native controller's fmi2DoStep beyond rc_step (us)."""
    import shutil
    fmu, vr, unzipdir = _slave(Path(controller_fmu), "bench")
    try:
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.setInteger([vr["mode"]], [mode])
        fmu.exitInitializationMode()
        component = ctypes.c_void_p(fmu.component)
        do_step = fmu.dll.fmi2DoStep
        do_step.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int]
        do_step.restype = ctypes.c_int
        real_status = fmu.dll.fmi2GetRealStatus
        real_status.argtypes = [ctypes.c_void_p, ctypes.c_int, ctypes.POINTER(ctypes.c_double)]
        real_status.restype = ctypes.c_int
        status_value = ctypes.c_double()
        inputs = [vr[n] for n in STATE_NAMES]
        clock = time.perf_counter_ns
        call_ns, step_ns, solve_s = [], [], []
        for k in range(steps):
            t = k * dt
            fmu.setReal(inputs, _measurement(t))
            start = clock()
            status = do_step(component, t, dt, 1)
            step_ns.append(clock() - start)
            if status > 1:
                raise RuntimeError(f"fmi2DoStep returned {status} at t = {t}")
            solve_s.append(fmu.getReal([vr["solve_time"]])[0])
            start = clock()
            real_status(component, 2, ctypes.byref(status_value))  # fmi2LastSuccessfulTime
            call_ns.append(clock() - start)
        step_us = np.array(step_ns[100:]) * 1e-3  # without the first steps (caches, page faults)
        solve_us = np.array(solve_s[100:]) * 1e6
        call_us = float(np.median(np.array(call_ns[100:]) * 1e-3))
        overhead = step_us - solve_us - call_us
        return {"mode": mode, "steps": steps - 100,
                "dostep_median_us": float(np.median(step_us)),
                "update_median_us": float(np.median(solve_us)),
                "ctypes_call_median_us": call_us,
                "overhead_median_us": float(np.median(overhead)),
                "overhead_p90_us": float(np.percentile(overhead, 90))}
    finally:
        fmu.terminate()
        fmu.freeInstance()
        shutil.rmtree(unzipdir, ignore_errors=True)


def native_closed_loop_wall_time(plant_fmu: str | Path, controller_fmu: str | Path, t_end: float = 10.0,
                                 dt: float = 1e-3, mode: int = 1, calls: str = "fmpy") -> dict:
    """Wall time of the closed loop of both native FMUs.

    calls: "fmpy" (FMU2Slave.setReal/doStep/getReal, as the harness) or
    "ctypes" (the same FMI functions with preallocated arguments: what is
    left without fmpy's per-call Python work)."""
    if calls not in ("fmpy", "ctypes"):
        raise ValueError(f"calls must be 'fmpy' or 'ctypes', got {calls!r}")
    import shutil
    plant, pvr, plant_dir = _slave(Path(plant_fmu), "plant")
    controller, cvr, controller_dir = _slave(Path(controller_fmu), "controller")
    try:
        started, started_cpu = time.perf_counter(), time.process_time()
        for fmu in (plant, controller):
            fmu.setupExperiment(startTime=0.0)
            fmu.enterInitializationMode()
        controller.setInteger([cvr["mode"]], [mode])
        # s_h from the controller in Initialization Mode (valid there), as third-party masters pass it
        plant.setReal([pvr["s_h"]], controller.getReal([cvr["s_h"]]))
        plant.exitInitializationMode()
        controller.exitInitializationMode()
        x_vr = [pvr[n] for n in STATE_NAMES]
        c_in = [cvr[n] for n in STATE_NAMES]
        c_out = [cvr["u"], cvr["s_h"]]
        p_in = [pvr["u"], pvr["s_h"]]
        n = int(round(t_end / dt))
        theta_max = 0.0
        if calls == "fmpy":
            for k in range(n):
                t = k * dt
                x = plant.getReal(x_vr)
                theta_max = max(theta_max, abs(x[0]))
                controller.setReal(c_in, x)
                controller.doStep(t, dt)
                plant.setReal(p_in, controller.getReal(c_out))
                plant.doStep(t, dt)
        else:
            theta_max = _ctypes_loop(plant, controller, x_vr, c_in, c_out, p_in, n, dt)
        wall, cpu = time.perf_counter() - started, time.process_time() - started_cpu
        fallbacks = controller.getInteger([cvr["fallbacks"]])[0]
        return {"mode": mode, "calls": calls, "t_end": t_end, "dt": dt, "steps": n, "wall_time_s": wall,
                "cpu_time_s": cpu,  # this process's CPU time: less sensitive to a loaded machine
                "max_abs_theta": theta_max, "fallbacks": int(fallbacks)}
    finally:
        for fmu in (plant, controller):
            fmu.terminate()
            fmu.freeInstance()
        shutil.rmtree(plant_dir, ignore_errors=True)
        shutil.rmtree(controller_dir, ignore_errors=True)


def _ctypes_loop(plant, controller, x_vr, c_in, c_out, p_in, n, dt) -> float:
    from fmpy.fmi2 import fmi2Real, fmi2ValueReference

    def refs(values):
        return (fmi2ValueReference * len(values))(*values)

    x_ref, cin_ref, cout_ref, pin_ref = refs(x_vr), refs(c_in), refs(c_out), refs(p_in)
    x, y = (fmi2Real * 4)(), (fmi2Real * 2)()
    p, c = ctypes.c_void_p(plant.component), ctypes.c_void_p(controller.component)
    get_p, set_p, step_p = plant.dll.fmi2GetReal, plant.dll.fmi2SetReal, plant.dll.fmi2DoStep
    get_c, set_c, step_c = controller.dll.fmi2GetReal, controller.dll.fmi2SetReal, controller.dll.fmi2DoStep
    for function in (step_p, step_c):
        function.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_double, ctypes.c_int]
    theta_max = 0.0
    for k in range(n):
        t = k * dt
        status = get_p(p, x_ref, 4, x) | set_c(c, cin_ref, 4, x) | step_c(c, t, dt, 1) | \
            get_c(c, cout_ref, 2, y) | set_p(p, pin_ref, 2, y) | step_p(p, t, dt, 1)
        if status > 1:
            raise RuntimeError(f"an FMI call failed at t = {t}")
        theta_max = max(theta_max, abs(x[0]))
    return theta_max


def bench(build_dir: str | Path = "build") -> dict:
    """Both figures for the FMUs in build_dir (SnakePassiveJoint.fmu, RollingControllerNative.fmu)."""
    build_dir = Path(build_dir)
    plant = build_dir / "SnakePassiveJoint.fmu"
    controller = build_dir / "RollingControllerNative.fmu"
    return {"native_dostep_overhead": native_dostep_overhead(controller),
            "native_closed_loop_nmpc": native_closed_loop_wall_time(plant, controller),
            "native_closed_loop_nmpc_ctypes": native_closed_loop_wall_time(plant, controller, calls="ctypes")}


if __name__ == "__main__":  # the earlier spelling of python -m controller.bench native-fmu [BUILD_DIR]
    import sys

    from controller.bench import main
    sys.exit(main(["native-fmu", *sys.argv[1:]]))
