"""The co-simulation harness: a plant FMU and a controller FMU in a closed loop.

For scripts and tests, in the manner of ``fmpy.simulate_fmu``::

    import harness
    result = harness.simulate_closed_loop("build/SnakePassiveJoint.fmu", "build/RollingControllerNative.fmu",
                                          mode="nmpc", t_end=2.0, parameters={"theta": 0.05})
    result.data["theta"]              # numpy structured array, one row per communication point
    result.metrics["max_abs_theta_rad"]

FMI 2.0 and FMI 3.0 FMUs, in any mix.  The command line (``python -m harness``)
is built on the same call.  Importing this package is cheap: the harness's
modules (and fmpy) load on first use.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

    from harness.master.cosim import RunResult

__all__ = ["simulate_closed_loop", "ClosedLoopResult", "CosimError", "InterfaceError", "FmuInstance", "RunConfig"]

MODES = {"nslqc": 0, "nmpc": 1}


@dataclass
class ClosedLoopResult:
    """What :func:`simulate_closed_loop` returns.

    ``data``: numpy structured array, one row per communication point t_n
    (``time``, ``theta``, ``psi0``, ``dtheta``, ``dpsi0``, ``u``, ``s_h``,
    ``s_h_rate``, and what the FMUs have of ``psi0_ref``, ``solve_time``,
    ``residual``, ``control_lost``, ``head_z``); row n holds the plant state at
    t_n and the command applied on [t_n, t_n+1].  ``metrics``: the figures of
    ``harness.master.results.metrics`` (``max_abs_theta_rad``, ``rms_theta_rad``,
    ``max_abs_psi0_error_rad``, ``max_abs_u_rad_s2``, ``rms_u_rad_s2``,
    ``controller_cpu_s``, ...).  ``dt``, ``t_end``: as resolved.
    ``fallbacks``: the controller's ``fallbacks`` output at the end (None
    without one).  ``log``: the FMUs' last messages.  ``run``: the master's
    full record (``harness.master.cosim.RunResult``: wall times per step, ...).
    """

    data: "np.ndarray"
    metrics: dict
    dt: float
    t_end: float
    plant_interface: str
    fallbacks: int | None
    control_lost_at: float | None
    log: list[str] = field(default_factory=list)
    run: "RunResult | None" = None


def simulate_closed_loop(plant, controller, *, mode: str | int | None = None, dt: float | None = None,
                         t_end: float | None = None, t_start: float = 0.0, parameters: dict | None = None,
                         plant_parameters: dict | None = None, controller_parameters: dict | None = None,
                         plant_interface: str | None = "cs", coupling: str = "gauss-seidel",
                         s_h_hold: str = "zoh", rtol: float = 1e-12, plant_map: dict | None = None,
                         controller_map: dict | None = None, progress: bool = False,
                         fmi_call_logger: Callable[[str], None] | None = None) -> ClosedLoopResult:
    """Run the closed loop of a plant FMU and a controller FMU; return the time series and the metrics.

    Parameters:
        plant                  plant FMU (path), FMI 2.0 or 3.0, Model Exchange and/or Co-Simulation
        controller             controller FMU (path), FMI 2.0 or 3.0 Co-Simulation
        mode                   "nslqc" / "nmpc" (or 0 / 1): the controller's ``mode`` parameter
                               (None: the FMU's default; a controller without one must get None)
        dt                     communication step in s (None: the controller's DefaultExperiment
                               stepSize, else the plant's)
        t_end                  end time in s (None: DefaultExperiment stopTime, controller first)
        t_start                start time in s
        parameters             name -> value, each given to every FMU that has it (robot parameters
                               to both, ``theta`` etc. as the plant's start state); unknown names raise
        plant_parameters       name -> value for the plant only (model mismatch), after ``parameters``
        controller_parameters  name -> value for the controller only, after ``parameters``
        plant_interface        "cs" (the plant's own fmiDoStep), "me" (fmpy's CVode, restarted at every
                               communication point) or None (ME when the plant has it)
        coupling               "gauss-seidel" (the plant applies the command computed at t_n) or
                               "jacobi" (one step late, as fmpy's SSP master, libcosim and Ecos)
        s_h_hold               "zoh" (s_h held like u, as any FMI importer does) or "auto" (the
                               controller's s_h ramp when it tells its rate)
        rtol                   CVode relative tolerance (ME plant only)
        plant_map              interface name -> the plant FMU's variable, for FMUs named otherwise
                               (e.g. {"theta": "q"})
        controller_map         the same for the controller
        progress               show a progress bar on stderr
        fmi_call_logger        callback taking one line per FMI call of both FMUs (fmpy's trace)

    Returns: a :class:`ClosedLoopResult`.
    Raises: ``InterfaceError`` (an FMU that cannot take its role, an unknown parameter, a bad
    option; ``.problems`` lists them) and ``CosimError`` (an FMU failed during the run; ``.role``,
    ``.function``, ``.status``, ``.t``, ``.log`` say what failed).
    """
    from harness.master.cosim import RunConfig, run_cosimulation
    from harness.master.interface import InterfaceError, read_fmu
    from harness.master.results import metrics

    plant_fmu = read_fmu(plant, "plant", plant_map)
    controller_fmu = read_fmu(controller, "controller", controller_map)
    params = dict(parameters or {})
    if mode is not None:
        value = MODES.get(str(mode).lower(), mode)
        if value not in (0, 1):
            raise InterfaceError(f"mode must be 'nslqc', 'nmpc', 0 or 1, got {mode!r}", role="controller")
        if not controller_fmu.has("mode", "parameter"):
            raise InterfaceError(f"mode {mode!r}: controller FMU {controller_fmu.path.name} has no 'mode' "
                                 f"parameter (leave mode=None for a controller with one law)", role="controller")
        params["mode"] = float(value)
    config = RunConfig(dt=dt, t_end=t_end, t_start=t_start, params=params,
                       plant_params=dict(plant_parameters or {}),
                       controller_params=dict(controller_parameters or {}), plant_interface=plant_interface,
                       coupling=coupling, s_h_hold=s_h_hold, rtol=rtol, progress=progress,
                       fmi_call_logger=fmi_call_logger, label="closed loop")
    run = run_cosimulation(plant_fmu, controller_fmu, config)
    return ClosedLoopResult(data=run.data, metrics=metrics(run.data), dt=run.config.dt, t_end=run.config.t_end,
                            plant_interface=run.plant_interface, fallbacks=run.fallbacks,
                            control_lost_at=run.control_lost_at, log=run.log, run=run)


def __getattr__(name):
    # the error types and building blocks, imported on first use
    if name in ("CosimError", "FmuInstance"):
        from harness.master import fmu_instance
        return getattr(fmu_instance, name)
    if name == "InterfaceError":
        from harness.master.interface import InterfaceError
        return InterfaceError
    if name == "RunConfig":
        from harness.master.cosim import RunConfig
        return RunConfig
    raise AttributeError(f"module 'harness' has no attribute {name!r}")
