"""Co-simulation master: a plant FMU and a controller FMU in a sampled loop.

At every communication point t_n the master

1. reads the plant's state outputs x(t_n) and gives them to the controller,
2. steps the controller from t_n to t_n + dt (it samples x(t_n) and returns the
   command for the coming interval),
3. holds the controller's ``u`` constant over [t_n, t_n + dt] (zero-order
   hold) and advances the plant to t_n + dt: a Model Exchange plant with
   fmpy's CVode, restarted at every communication point because the held
   inputs jump there; a Co-Simulation plant with its own ``fmiDoStep``.

``s_h`` is held like u by default (``s_h_hold="zoh"``): that is what any FMI
importer does with a connection, so a run here is what a user's own tool
gets.  The gait's head position really moves continuously, though, and the
hold lags it by half a step on average (on the paper's runs about 1e-3 rad
in theta at dt = 1 ms).  With ``s_h_hold="auto"``, when the controller tells
its rate (an ``s_h_rate`` output, or the linear schedule parameters
``t_start``, ``t_end``, ``s_h_start``, ``s_h_end`` of INTERFACES.md), the plant
gets the ramp s_h(t_n) + rate * (t - t_n) over the interval instead: exactly
for an ME plant (set at every CVode evaluation), by midpoint substeps for a
CS plant.

Row n of the result holds x(t_n) and the command applied on [t_n, t_n+1].  The
last row (t_end) has no step after it: its controller columns repeat the
command held up to t_end and its ``solve_time`` is 0.

``coupling="jacobi"`` instead steps both FMUs from the values exchanged at t_n,
as fmpy's SSP master, libcosim and Ecos do: the plant then applies on
[t_n, t_n+1] the command computed at t_n-1 (the controller's outputs after
initialisation on the first interval); the controller columns of row n are
still the controller's outputs at t_n.  ``harness.interop.masters`` checks that those
masters give the same run.

Initialisation is the masters' too: the controller enters Initialization Mode
with the plant's start state, its outputs are read there (FMI 2.0 and 3.0 let an
importer read outputs with initial="calculated" in that mode, and libcosim and
Ecos pass them through the connections before anyone exits it), and the
plant is initialised with that s_h.  A controller whose outputs are only
right after exitInitializationMode fails here as it would there.

Either FMU may be FMI 2.0 or FMI 3.0 (any mix): each instance is the one FMU
driver of ``harness.master.fmu_instance``, which hides the version.
"""
from __future__ import annotations

import ctypes
import dataclasses
import functools
import math
import os
import sys
import time as wallclock
from ctypes import c_double, c_int, c_void_p
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from harness.master.fmu_instance import CosimError, FmuInstance
from harness.master.interface import (CONTROLLER_OPTIONAL_OUTPUTS, FLOAT_TYPES, PLANT_OPTIONAL_OUTPUTS, STATE_NAMES,
                               FmuInterface, InterfaceError)


@dataclass
class RunConfig:
    """Options of one closed-loop run (``harness.simulate_closed_loop`` documents each).

    ``dt`` and ``t_end`` None: from the FMUs' DefaultExperiment (stepSize and
    stopTime, the controller's first, then the plant's); see :func:`resolve_experiment`.
    """

    dt: float | None = None              # communication step, s
    t_end: float | None = None           # end of the run, s
    t_start: float = 0.0
    params: dict[str, float] = field(default_factory=dict)
    plant_interface: str | None = None   # "me", "cs" or None = ME when the FMU has it
    rtol: float = 1e-12                  # CVode relative (and, times the nominals, absolute) tolerance
    progress: bool | None = None         # None: a bar on a terminal, for runs longer than a second
    label: str = "co-simulation"
    coupling: str = "gauss-seidel"       # or "jacobi" (one-step input delay, as fmpy.ssp)
    s_h_hold: str = "zoh"                # "zoh": held like u; "auto": ramp when the rate is known
    # Hooks for campaigns (harness/sweep/runner.py).  plant_params / controller_params
    # go to that FMU only (model mismatch: the controller believes m0 = 0.16,
    # the plant has 0.18), after the routed ``params``.
    plant_params: dict[str, float] = field(default_factory=dict)
    controller_params: dict[str, float] = field(default_factory=dict)
    # measure(n, t, values) -> what the controller reads at step n instead of
    # the plant's outputs ``values`` (theta, psi0, dtheta, dpsi0 first): noise,
    # delay.  It may raise to abort the run (a campaign's timeout).
    measure: Callable[[int, float, list], list] | None = None
    # FMU path -> a folder it is already extracted in: used as is and left in
    # place, so many runs in one process share one extraction and one loaded binary.
    extracted: dict[str, str] = field(default_factory=dict)
    # fmpy's fmiCallLogger: called with one line per FMI call of both FMUs (a trace; slow)
    fmi_call_logger: Callable[[str], None] | None = None

    def validate(self) -> None:
        """Check the options (dt and t_end only when given: None is resolved from the FMUs)."""
        if self.dt is not None and not (math.isfinite(self.dt) and self.dt > 0):
            raise InterfaceError(f"--dt must be a positive number of seconds, got {self.dt:g}")
        if self.t_end is not None and not (math.isfinite(self.t_end) and self.t_end > self.t_start):
            raise InterfaceError(f"--t-end must be after the start time {self.t_start:g} s, got {self.t_end:g}")
        if self.plant_interface not in (None, "me", "cs"):
            raise InterfaceError(f"plant interface must be 'me' or 'cs', got {self.plant_interface!r}")
        if self.s_h_hold not in ("auto", "zoh"):
            raise InterfaceError(f"s_h hold must be 'auto' or 'zoh', got {self.s_h_hold!r}")
        if self.coupling not in ("gauss-seidel", "jacobi"):
            raise InterfaceError(f"coupling must be 'gauss-seidel' or 'jacobi', got {self.coupling!r}")
        if not (0 < self.rtol < 1):
            raise InterfaceError(f"--rtol must be in (0, 1), got {self.rtol:g}")


@dataclass
class RunResult:
    data: np.ndarray            # structured array, one row per communication point
    plant_interface: str
    wall_s: float               # whole run, initialisation included
    controller_step_wall_s: np.ndarray   # per step: wall time inside the controller's doStep
    plant_step_wall_s: np.ndarray        # per step: wall time advancing the plant
    log: list[str]
    controller_init_wall_s: float = 0.0  # instantiate to exitInitializationMode (NSLQC: the Riccati solve)
    s_h_ramp: bool = False               # whether the plant got s_h as a ramp
    param_targets: dict = field(default_factory=dict)  # --param name -> the FMUs it was given to
    fallbacks: int | None = None         # the controller's ``fallbacks`` output at t_end, when it has one
    control_lost_at: float | None = None  # first communication point with the controller's control_lost = 1
    config: RunConfig | None = None      # the options of the run, dt and t_end resolved
    fmi_versions: dict = field(default_factory=dict)  # role -> "2.0" / "3.0"


def resolve_experiment(config: RunConfig, plant: FmuInterface, controller: FmuInterface) -> RunConfig:
    """A copy of ``config`` with dt and t_end filled in from the DefaultExperiment where None:
    the controller's stepSize (its sampling period) and stopTime first, then the plant's."""
    found = {}
    for option, attribute in (("dt", "stepSize"), ("t_end", "stopTime")):
        if getattr(config, option) is not None:
            continue
        for fmu in (controller, plant):
            experiment = fmu.description.defaultExperiment
            value = getattr(experiment, attribute, None) if experiment is not None else None
            if value is not None:
                found[option] = float(value)
                break
        else:
            raise InterfaceError(f"no {option} given and neither {controller.path.name} nor {plant.path.name} "
                                 f"has a DefaultExperiment {attribute}", problems=[f"{option}: not given"])
    return dataclasses.replace(config, **found) if found else config


def route_parameters(params: dict[str, float], plant: FmuInterface, controller: FmuInterface):
    """Send each --param to every FMU that has it (robot parameters go to both)."""
    plant_tunable, controller_tunable = plant.tunable(), controller.tunable()
    to_plant, to_controller, unknown = {}, {}, []
    for name, value in params.items():
        hit = False
        if name in plant_tunable:
            to_plant[name] = value
            hit = True
        if name in controller_tunable:
            to_controller[name] = value
            hit = True
        if not hit:
            unknown.append(name)
    if unknown:
        known = sorted(set(plant_tunable) | set(controller_tunable))
        raise InterfaceError(f"unknown --param {', '.join(unknown)}: neither FMU has it "
                             f"(known: {', '.join(known)})", problems=[f"{name}: no such parameter" for name in unknown])
    return to_plant, to_controller


def _guard_pythonfmu_exit(binary: str) -> None:
    """Reset a pythonfmu 0.7 binary's interpreter state from an atexit hook and keep it loaded
    (fmu_src/pythonfmu_support.guard_pythonfmu_exit, the one implementation)."""
    from fmu_src.pythonfmu.support import guard_pythonfmu_exit
    guard_pythonfmu_exit(binary)


class _Instance(FmuInstance):
    """The harness's policy over the one FMU driver (harness.master.fmu_instance): which log
    categories are switched on, the experiment at instantiation, the pythonfmu exit guard."""

    def __init__(self, fmu: FmuInterface, interface: str, instance_name: str, unzipdir: str | None = None,
                 fmi_call_logger=None):
        super().__init__(fmu.path, interface, fmu.role, instance_name, description=fmu.description,
                         unzipdir=unzipdir, fmi_call_logger=fmi_call_logger, keep_log=FmuInstance.RECENT)
        self.fmu_if = fmu
        if self.pythonfmu:
            _guard_pythonfmu_exit(self.fmu.dll._name)

    def instantiate(self, start_time: float, stop_time: float, tolerance: float | None = None):
        """Instantiate for the experiment [start_time, stop_time]."""
        # pythonfmu FMUs log nothing unless logging is on, and report a Python
        # exception under no category, so they get everything; other FMUs get
        # their problem categories only (all of them could mean per-call tracing).
        problems = [c.name for c in self.description.logCategories
                    if any(word in c.name.lower() for word in ("warning", "discard", "error", "fatal"))]
        super().instantiate(logging_on=self.pythonfmu, debug_categories=None if self.pythonfmu else problems)
        self.setup_experiment(start_time, stop_time, tolerance)

    def begin(self, start_time, stop_time, params, inputs, tolerance=None):
        """Instantiate, set parameters, enter Initialization Mode and set the inputs."""
        self.instantiate(start_time, stop_time, tolerance)
        self.set_values(params)
        self.enter_initialization()
        self.set_values(inputs)


@functools.lru_cache(maxsize=None)
def _cvode_set_stop_time():
    """CVodeSetStopTime from fmpy's SUNDIALS library (fmpy does not wrap it)."""
    from fmpy.sundials.libraries import sundials_cvode
    fn = sundials_cvode.CVodeSetStopTime
    fn.argtypes = [c_void_p, c_double]
    fn.restype = c_int
    return fn


class _NoInput:
    """fmpy's CVodeSolver calls input.apply() in its root function; the plant has no events."""

    def apply(self, *args, **kwargs):
        pass


@dataclass
class SHRamp:
    """s_h(t) = s_h + rate * (t - t0) on one communication interval (first-order hold)."""

    vr: int
    t0: float
    s_h: float
    rate: float

    def at(self, t: float) -> float:
        return self.s_h + self.rate * (t - self.t0)


def _guarded_cvode_class():
    """fmpy's CVodeSolver whose right-hand side reports FMU failures to CVode.

    fmpy's own callback lets an FMICallException escape into ctypes, which
    prints a traceback and returns success; here the failure is kept and the
    callback returns -1, so CVode stops and the master can say what happened.
    """
    from fmpy.sundials import CVodeSolver
    from fmpy.sundials.nvector_serial import NV_DATA_S

    class GuardedCVodeSolver(CVodeSolver):
        failure = None

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            # SUNDIALS' default handler prints every error to stderr; keep only
            # fmpy's, which records it for the exception message.
            from fmpy.sundials.sundials_context import SUNContext_PushErrHandler, sundials_core
            clear = sundials_core.SUNContext_ClearErrHandlers
            clear.argtypes = [type(self.sunctx)]
            clear.restype = c_int
            clear(self.sunctx)
            SUNContext_PushErrHandler(self.sunctx, self.ehfun_, None)

        def f(self, t, y, ydot, user_data):
            try:
                self.set_time(t)
                self.set_x(NV_DATA_S(y), self.nx)
                self.get_dx(NV_DATA_S(ydot), self.nx)
            except Exception as exc:  # anything raised here would be lost in ctypes
                self.failure = exc
                return -1
            return 0

    return GuardedCVodeSolver


class _MEPlant(_Instance):
    """Model Exchange plant integrated with fmpy's CVode between communication points."""

    def __init__(self, fmu: FmuInterface, rtol: float, unzipdir: str | None = None, fmi_call_logger=None):
        super().__init__(fmu, "me", "plant", unzipdir, fmi_call_logger)
        self.rtol = rtol
        self.nx = fmu.description.numberOfContinuousStates
        self.solver = None
        self.ramp: SHRamp | None = None

    def _set_time(self, t):
        # fmpy's own calls: inside CVode's right-hand side a failure is kept as the cause
        self.fmu.setTime(t)
        if self.ramp is not None:
            (self.fmu.setReal if self.version == 2 else self.fmu.setFloat64)([self.ramp.vr], [self.ramp.at(t)])

    def initialize(self, start_time, stop_time, params, inputs):
        self.begin(start_time, stop_time, params, inputs, self.rtol)
        self.exit_initialization()
        while True:
            needed, terminate = self.update_discrete_states()
            if terminate:
                raise CosimError("plant FMU requested termination during initialisation", role=self.role,
                                 fmu=self.path.name, t=start_time)
            if not needed:
                break
        self.call("enterContinuousTimeMode")
        if self.nx == 0:
            return
        self.solver = _guarded_cvode_class()(
            nx=self.nx, nz=0,
            get_x=self.fmu.getContinuousStates, set_x=self.fmu.setContinuousStates,
            get_dx=self.get_derivatives, get_z=self.fmu.getEventIndicators,
            get_nominals=self.fmu.getNominalsOfContinuousStates, set_time=self._set_time,
            input=_NoInput(), startTime=start_time, relativeTolerance=self.rtol, maxNumSteps=100_000)
        self._set_stop_time = _cvode_set_stop_time()

    def advance(self, t: float, t_next: float, ramp: SHRamp | None = None) -> None:
        self.ramp = ramp
        if self.solver is not None:
            # The held inputs jumped at t: restart the multistep history there,
            # and stop exactly at t_next instead of overshooting and interpolating.
            self.solver.failure = None
            before = self.logged
            self.solver.reset(t)
            self._set_stop_time(self.solver.cvode_mem, t_next)
            try:
                self.solver.step(t, t_next)
            except RuntimeError as exc:
                cause = self.solver.failure
                info = getattr(self.solver, "error_info", None)
                detail = info[-1].strip().rstrip(".") if info else str(exc)
                recent = self.recent(before)
                what = (f"model evaluation failed ({cause})" if cause is not None
                        else f"CVode failed ({detail}; is the closed loop diverging?)")
                raise CosimError(f"plant FMU {self.path.name}: {what} between t = {t:.6g} "
                                 f"and {t_next:.6g} s" + ((": " + "; ".join(recent)) if recent else ""),
                                 role=self.role, fmu=self.path.name, function=getattr(cause, "function", None),
                                 status=getattr(cause, "status", None), t=t, log=tuple(recent)) from None
        self.call("setTime", self._set_time, t_next, t=t_next)
        if self.description.modelExchange.needsCompletedIntegratorStep:
            step_event, terminate = self.call("completedIntegratorStep", t=t_next)
            if terminate:
                raise CosimError(f"plant FMU requested termination at t = {t_next:.6g} s", role=self.role,
                                 fmu=self.path.name, t=t_next)

    def close(self):
        self.solver = None  # frees CVode memory before the FMU goes
        super().close()


class _CSInstance(_Instance):
    """A Co-Simulation instance (the controller, or the plant by option)."""

    def __init__(self, fmu: FmuInterface, instance_name: str, unzipdir: str | None = None, fmi_call_logger=None):
        super().__init__(fmu, "cs", instance_name, unzipdir, fmi_call_logger)

    def initialize(self, start_time, stop_time, params, inputs):
        self.begin(start_time, stop_time, params, inputs)
        self.exit_initialization()

    def advance(self, t: float, t_next: float) -> None:
        self.do_step(t, t_next - t)


class _CSPlant(_CSInstance):
    # A CS plant cannot take a ramp input (canInterpolateInputs is rare): the
    # interval is split into substeps of at most this length, each holding
    # s_h at its midpoint value (error ~ substep squared).
    RAMP_SUBSTEP = 2.5e-4

    def __init__(self, fmu: FmuInterface, unzipdir: str | None = None, fmi_call_logger=None):
        super().__init__(fmu, "plant", unzipdir, fmi_call_logger)

    def advance(self, t: float, t_next: float, ramp: SHRamp | None = None) -> None:
        if ramp is None or ramp.rate == 0.0:
            return super().advance(t, t_next)
        n_sub = max(1, math.ceil((t_next - t) / self.RAMP_SUBSTEP - 1e-9))
        edges = np.linspace(t, t_next, n_sub + 1)
        for a, b in zip(edges[:-1], edges[1:]):
            self.set_float([ramp.vr], [ramp.at(0.5 * (a + b))], t=a)
            self.do_step(a, b - a)


SCHEDULE_PARAMETERS = ("t_start", "t_end", "s_h_start", "s_h_end")


def _s_h_rate_source(controller: FmuInterface, ctrl_inst: _Instance):
    """How the controller's s_h moves between samples: a function (t, held) -> rate, or None."""
    if controller.has("s_h_rate", "output"):
        return lambda t, held: held["s_h_rate"]
    if all(controller.has(n, "parameter") for n in SCHEDULE_PARAMETERS):
        t_start, t_end, s_start, s_end = ctrl_inst.get_float([controller.vr(n) for n in SCHEDULE_PARAMETERS])
        slope = (s_end - s_start) / (t_end - t_start)
        # right derivative: the rate over the interval that starts at t
        return lambda t, held: slope if t_start <= t < t_end else 0.0
    return None


def _start_value(fmu: FmuInterface, interface_name: str, overrides: dict[str, float]) -> float:
    name = fmu.fmu_name(interface_name)
    if name in overrides:
        return float(overrides[name])
    start = fmu.variables[name].start
    return float(start) if start is not None else 0.0


def _progress_bar(total: int, config: RunConfig):
    from tqdm import tqdm
    enabled = sys.stderr.isatty() if config.progress is None else config.progress
    size = {}
    if enabled:
        try:  # a terminal that reports no size (e.g. a fresh pty) would get no bar from tqdm
            columns, lines = os.get_terminal_size(sys.stderr.fileno())
        except OSError:
            columns = lines = 0
        if columns == 0 or lines == 0:
            size = {"ncols": 80, "nrows": 24}
    # delay: a bar appears only once the run has lasted a second
    return tqdm(total=total, desc=config.label, unit="step", disable=not enabled,
                delay=1.0 if config.progress is None else 0.0, leave=False, file=sys.stderr, **size)


def run_cosimulation(plant: FmuInterface, controller: FmuInterface, config: RunConfig) -> RunResult:
    """Run the closed loop; see the module docstring for the sampling convention.

    The low-level entry (FMUs already read); ``harness.simulate_closed_loop`` is the documented one.
    """
    config.validate()
    if config.plant_interface == "me" and not plant.supports_me:
        raise InterfaceError(f"plant FMU {plant.path.name} has no Model Exchange interface; use --plant-interface cs",
                             role="plant", fmu=plant.path.name)
    if config.plant_interface == "cs" and not plant.supports_cs:
        raise InterfaceError(f"plant FMU {plant.path.name} has no Co-Simulation interface; use --plant-interface me",
                             role="plant", fmu=plant.path.name)
    interface = config.plant_interface or ("me" if plant.supports_me else "cs")
    plant_params, controller_params = route_parameters(config.params, plant, controller)
    for role, fmu, given, routed in (("plant", plant, config.plant_params, plant_params),
                                     ("controller", controller, config.controller_params, controller_params)):
        unknown = sorted(set(given) - set(fmu.tunable()))
        if unknown:
            raise InterfaceError(f"{role} FMU {fmu.path.name} has no parameter {', '.join(unknown)}", role=role,
                                 fmu=fmu.path.name, problems=[f"{name}: no such parameter" for name in unknown])
        routed.update(given)
    config = resolve_experiment(config, plant, controller)
    config.validate()

    # Extra connections by name: controller inputs the plant provides (e.g. a
    # third-party controller reading psi0_ref), plant inputs the controller provides.
    to_controller = [n for n in STATE_NAMES]
    to_controller += [v.name for v in controller.description.modelVariables
                      if v.causality == "input" and v.type in FLOAT_TYPES and v.name not in
                      {controller.fmu_name(s) for s in STATE_NAMES} and plant.has(v.name, "output")]
    to_plant = ["u", "s_h"]
    to_plant += [v.name for v in plant.description.modelVariables
                 if v.causality == "input" and v.type in FLOAT_TYPES and v.name not in
                 {plant.fmu_name("u"), plant.fmu_name("s_h")} and controller.has(v.name, "output")]
    controller_in_vr = [controller.vr(n) for n in to_controller]
    controller_out_vr = [controller.vr(n) for n in to_plant]
    plant_in_vr = [plant.vr(n) for n in to_plant]

    plant_extra = [n for n in PLANT_OPTIONAL_OUTPUTS if plant.has(n, "output")]
    controller_extra = [n for n in CONTROLLER_OPTIONAL_OUTPUTS if controller.has(n, "output")]
    # s_h_rate: slope of the s_h ramp the plant got over [t_n, t_n+1] (0: held)
    columns = ["time", *STATE_NAMES, "u", "s_h", "s_h_rate", "psi0_ref"]
    columns += [n for n in ("solve_time", "residual") if n in controller_extra]
    # the declared loss of control (an Integer output of this project's controllers, latched)
    lost_port_name = "control_lost" if controller.has("control_lost", "output") else None
    if lost_port_name:
        columns.append("control_lost")
    columns += [n for n in plant_extra if n != "psi0_ref"]
    if "psi0_ref" not in plant_extra and "psi0_ref" not in controller_extra:
        columns.remove("psi0_ref")
    # the reference tracked is the controller's own; a plant's psi0_ref is the fallback
    psi0_ref_source = ("controller" if "psi0_ref" in controller_extra
                       else "plant" if "psi0_ref" in plant_extra else None)

    n_steps = max(1, int(math.ceil((config.t_end - config.t_start) / config.dt - 1e-9)))
    times = config.t_start + config.dt * np.arange(n_steps + 1)
    times[-1] = config.t_end
    ctrl_wall = np.zeros(n_steps)
    plant_wall = np.zeros(n_steps)

    wall_start = wallclock.perf_counter()
    plant_dir, ctrl_dir = config.extracted.get(str(plant.path)), config.extracted.get(str(controller.path))
    trace = config.fmi_call_logger
    plant_inst = (_MEPlant(plant, config.rtol, plant_dir, trace) if interface == "me"
                  else _CSPlant(plant, plant_dir, trace))
    try:
        ctrl_inst = _CSInstance(controller, "controller", ctrl_dir, trace)
    except BaseException:
        plant_inst.close()
        raise
    ctrl_out_names = to_plant + controller_extra
    ctrl_read_vr = controller_out_vr + [controller.vr(n) for n in controller_extra]
    plant_read_names = to_controller + [n for n in plant_extra if n not in to_controller]
    plant_read_vr = [plant.vr(n) for n in plant_read_names]
    try:
        # The controller is initialised first with the plant's start state, and
        # the plant starts with the controller's s_h(t_start) (a valid gait
        # position even when --param moves the valid interval) as read in the
        # controller's Initialization Mode: that is the value libcosim, Ecos and
        # SSP runners pass through the connection before anyone exits it.
        x0 = {controller.fmu_name(n): _start_value(plant, n, plant_params) for n in STATE_NAMES}
        tic = wallclock.perf_counter()
        ctrl_inst.begin(config.t_start, config.t_end, controller_params, x0)
        in_init = dict(zip(ctrl_out_names, ctrl_inst.call("getReal in Initialization Mode", ctrl_inst.get_float,
                                                          ctrl_read_vr)))
        ctrl_inst.exit_initialization()
        ctrl_init_wall = wallclock.perf_counter() - tic
        held = dict(zip(ctrl_out_names, ctrl_inst.get_float(ctrl_read_vr)))
        plant_inputs = {plant.fmu_name(n): in_init[n] for n in to_plant}
        try:
            plant_inst.initialize(config.t_start, config.t_end, plant_params, plant_inputs)
        except CosimError as exc:
            changed = [f"{n} = {in_init[n]:.6g} in Initialization Mode, {held[n]:.6g} after it"
                       for n in to_plant if in_init[n] != held[n]]
            if not changed:
                raise
            raise CosimError(f"{exc}; the controller FMU {controller.path.name} gives {', '.join(changed)}: "
                             f"its outputs are not valid in Initialization Mode, where every "
                             f"co-simulation master reads them", role=exc.role, fmu=exc.fmu, function=exc.function,
                             status=exc.status, t=exc.t, log=exc.log) from None
        rate_of = (_s_h_rate_source(controller, ctrl_inst)
                   if config.s_h_hold == "auto" and config.coupling == "gauss-seidel" else None)
        s_h_vr = plant.vr("s_h")
        ramp = None
        s_h_rate = np.zeros(n_steps + 1)

        # plant_read_names starts with to_controller and ctrl_out_names with
        # to_plant (u, s_h first), so each buffer's head is the other FMU's input vector
        plant_out = plant_inst.port(plant_read_vr)
        ctrl_in = ctrl_inst.port(controller_in_vr)
        ctrl_out = ctrl_inst.port(ctrl_read_vr)
        lost_port = ctrl_inst.port([controller.vr(lost_port_name)], "int") if lost_port_name else None
        lost_rows = np.zeros(n_steps + 1)
        plant_in = plant_inst.port(plant_in_vr)
        # what the plant holds: the controller's outputs after initialisation
        # first, then (jacobi) the command of the step before
        applied = (c_double * len(to_plant))(*[held[k] for k in to_plant])
        plant_rows = np.empty((n_steps + 1, plant_out.n))
        ctrl_rows = np.empty((n_steps + 1, ctrl_out.n))
        gauss_seidel = config.coupling == "gauss-seidel"
        measure = config.measure
        measured = (c_double * ctrl_in.n)()

        bar = _progress_bar(n_steps, config)
        chunk = max(1, n_steps // 200)
        try:
            for n in range(n_steps):
                t, t_next = times[n], times[n + 1]
                plant_out.get(t)
                plant_rows[n] = plant_out.values
                tic = wallclock.perf_counter()
                if measure is None:
                    ctrl_in.set(plant_out.buffer, t)
                else:  # what the controller is given: noisy, delayed (harness sweep)
                    measured[:] = measure(n, t, plant_out.values[:ctrl_in.n].tolist())
                    ctrl_in.set(measured, t)
                ctrl_inst.advance(t, t_next)
                ctrl_wall[n] = wallclock.perf_counter() - tic
                ctrl_out.get(t)
                ctrl_rows[n] = ctrl_out.values
                if lost_port is not None:
                    lost_port.get(t)
                    lost_rows[n] = lost_port.buffer[0]
                if not (math.isfinite(ctrl_out.buffer[0]) and math.isfinite(ctrl_out.buffer[1])):
                    _check_finite(dict(zip(ctrl_out_names, ctrl_out.values)), controller, t)
                if gauss_seidel:
                    ctypes.memmove(applied, ctrl_out.buffer, ctypes.sizeof(applied))
                if rate_of is not None:
                    held = dict(zip(ctrl_out_names, ctrl_out.values))
                    rate = rate_of(t, held)
                    s_h_rate[n] = rate
                    ramp = SHRamp(s_h_vr, t, held["s_h"], rate)
                tic = wallclock.perf_counter()
                plant_in.set(applied, t)
                plant_inst.advance(t, t_next, ramp)
                plant_wall[n] = wallclock.perf_counter() - tic
                if not gauss_seidel:
                    ctypes.memmove(applied, ctrl_out.buffer, ctypes.sizeof(applied))
                if (n + 1) % chunk == 0:
                    bar.update(chunk)
        finally:
            bar.close()
        plant_out.get(config.t_end)
        plant_rows[n_steps] = plant_out.values
        ctrl_rows[n_steps] = ctrl_rows[n_steps - 1]  # the command held up to t_end
        lost_rows[n_steps] = lost_rows[n_steps - 1]
        data = _table(columns, times, plant_read_names, plant_rows, ctrl_out_names, ctrl_rows, s_h_rate,
                      psi0_ref_source)
        control_lost_at = None
        if lost_port is not None:
            data["control_lost"] = lost_rows
            lost = np.nonzero(lost_rows)[0]
            control_lost_at = float(times[lost[0]]) if lost.size else None
        fallbacks = None
        if controller.has("fallbacks", "output"):
            fallbacks = int(ctrl_inst.get_values([controller.fmu_name("fallbacks")], t=config.t_end)[0])
    finally:
        ctrl_inst.close()
        plant_inst.close()
    wall = wallclock.perf_counter() - wall_start
    return RunResult(data=data, plant_interface=interface, wall_s=wall,
                     controller_step_wall_s=ctrl_wall, plant_step_wall_s=plant_wall,
                     log=list(plant_inst.messages) + list(ctrl_inst.messages),
                     controller_init_wall_s=ctrl_init_wall, s_h_ramp=rate_of is not None, fallbacks=fallbacks,
                     control_lost_at=control_lost_at, config=config,
                     fmi_versions={"plant": plant.fmi_version, "controller": controller.fmi_version},
                     param_targets={name: [role for role, given in (("plant", plant_params),
                                                                    ("controller", controller_params))
                                           if name in given] for name in config.params})


def _check_finite(values: dict[str, float], controller: FmuInterface, t: float) -> None:
    for name in ("u", "s_h"):
        if not math.isfinite(values[name]):
            raise CosimError(f"controller FMU {controller.path.name} returned {name} = {values[name]} "
                             f"at t = {t:.6g} s", role="controller", fmu=controller.path.name, t=t)


def _table(columns, times, plant_names, plant_rows, ctrl_names, ctrl_rows, s_h_rate, psi0_ref_source):
    """The result array from the rows read at each communication point."""
    plant_col = {name: j for j, name in reversed(list(enumerate(plant_names)))}
    ctrl_col = {name: j for j, name in reversed(list(enumerate(ctrl_names)))}
    data = np.zeros(len(times), dtype=[(c, np.float64) for c in columns])
    data["time"] = times
    for name in STATE_NAMES:
        data[name] = plant_rows[:, plant_col[name]]
    data["u"] = ctrl_rows[:, ctrl_col["u"]]
    data["s_h"] = ctrl_rows[:, ctrl_col["s_h"]]
    data["s_h_rate"] = s_h_rate
    if psi0_ref_source == "controller":
        data["psi0_ref"] = ctrl_rows[:, ctrl_col["psi0_ref"]]
    elif psi0_ref_source == "plant":
        data["psi0_ref"] = plant_rows[:, plant_col["psi0_ref"]]
    for name in ("solve_time", "residual"):
        if name in columns:
            data[name] = ctrl_rows[:, ctrl_col[name]]
    if "solve_time" in columns:
        data["solve_time"][-1] = 0.0  # no step after t_end
    if "head_z" in columns:
        data["head_z"] = plant_rows[:, plant_col["head_z"]]
    return data
