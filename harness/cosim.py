"""Co-simulation master: a plant FMU and a controller FMU in a sampled loop.

At every communication point t_n the master

1. reads the plant's state outputs x(t_n) and gives them to the controller,
2. steps the controller from t_n to t_n + dt (it samples x(t_n) and returns the
   command for the coming interval),
3. holds the controller's ``u`` constant over [t_n, t_n + dt] (zero-order
   hold) and advances the plant to t_n + dt: a Model Exchange plant with
   fmpy's CVode, restarted at every communication point because the held
   inputs jump there; a Co-Simulation plant with its own ``fmi2DoStep``.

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
still the controller's outputs at t_n.  ``harness.interop`` checks that those
masters give the same run.

Initialisation is the masters' too: the controller enters Initialization Mode
with the plant's start state, its outputs are read there (FMI 2.0 lets an
importer read outputs with initial="calculated" in that mode, and libcosim and
Ecos pass them through the connections before anyone exits it), and the
plant is initialised with that s_h.  A controller whose outputs are only
right after fmi2ExitInitializationMode fails here as it would there.
"""
from __future__ import annotations

import collections
import ctypes
import functools
import math
import os
import re
import shutil
import sys
import time as wallclock
from ctypes import c_double, c_int, c_void_p
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from fmpy import extract
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Model, FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
from fmpy import calloc, free

from harness.interface import (CONTROLLER_OPTIONAL_OUTPUTS, PLANT_OPTIONAL_OUTPUTS, STATE_NAMES,
                               FmuInterface, InterfaceError)


class CosimError(Exception):
    """An FMU failed during the run (its status and last log message, one line)."""


@dataclass
class RunConfig:
    dt: float = 1e-3
    t_end: float = 10.0
    t_start: float = 0.0
    params: dict[str, float] = field(default_factory=dict)
    plant_interface: str | None = None   # "me", "cs" or None = ME when the FMU has it
    rtol: float = 1e-12                  # CVode relative (and, times the nominals, absolute) tolerance
    progress: bool | None = None         # None: a bar on a terminal, for runs longer than a second
    label: str = "co-simulation"
    coupling: str = "gauss-seidel"       # or "jacobi" (one-step input delay, as fmpy.ssp)
    s_h_hold: str = "zoh"                # "zoh": held like u; "auto": ramp when the rate is known
    # Hooks for campaigns (harness/sweep.py).  plant_params / controller_params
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

    def validate(self) -> None:
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise InterfaceError(f"--dt must be a positive number of seconds, got {self.dt:g}")
        if not (math.isfinite(self.t_end) and self.t_end > self.t_start):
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
    controller_step_wall_s: np.ndarray   # per step: wall time inside the controller's fmi2DoStep
    plant_step_wall_s: np.ndarray        # per step: wall time advancing the plant
    log: list[str]
    controller_init_wall_s: float = 0.0  # instantiate to exitInitializationMode (NSLQC: the Riccati solve)
    s_h_ramp: bool = False               # whether the plant got s_h as a ramp
    param_targets: dict = field(default_factory=dict)  # --param name -> the FMUs it was given to
    fallbacks: int | None = None         # the controller's ``fallbacks`` output at t_end, when it has one
    control_lost_at: float | None = None  # first communication point with the controller's control_lost = 1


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
                             f"(known: {', '.join(known)})")
    return to_plant, to_controller


def _guard_pythonfmu_exit(binary: str) -> None:
    """Reset a pythonfmu 0.7 binary's interpreter state from an atexit hook and keep it loaded
    (fmu_src/pythonfmu_support.guard_pythonfmu_exit, the one implementation)."""
    from fmu_src.pythonfmu_support import guard_pythonfmu_exit
    guard_pythonfmu_exit(binary)


class _Instance:
    """An fmpy FMI 2.0 instance with its own extraction folder and log buffer."""

    def __init__(self, fmu: FmuInterface, fmu_class, model_identifier: str, instance_name: str,
                 unzipdir: str | None = None):
        self.fmu_if = fmu
        self.role = fmu.role
        self.owns_unzipdir = unzipdir is None
        self.unzipdir = unzipdir or extract(str(fmu.path))
        self.messages = collections.deque(maxlen=20)
        self.logged = 0  # messages received in all (the deque keeps the last 20)
        self.callbacks = fmi2CallbackFunctions()
        self.callbacks.logger = fmi2CallbackLoggerTYPE(self._log)
        self.callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self.callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        # No fmpy.logging.addLoggerProxy (it formats printf arguments): it keeps
        # one target per process, so one instance's messages would reach another
        # instance's logger, possibly after that one was freed.  Our plant and
        # pythonfmu pass finished text.
        self.fmu = fmu_class(guid=fmu.description.guid, unzipDirectory=self.unzipdir,
                             modelIdentifier=model_identifier, instanceName=instance_name)
        self.pythonfmu = (fmu.description.generationTool or "").startswith("PythonFMU")
        if self.pythonfmu:
            _guard_pythonfmu_exit(self.fmu.dll._name)
        self.instantiated = False

    def _log(self, env, instance_name, status, category, message):
        # the message is a format string without arguments: %% stands for %
        text = " ".join((message.decode("utf-8", "replace") if message else "").split()).replace("%%", "%")
        # pythonfmu wraps a slave's exception in C-API detail; keep the exception
        text = re.sub(r"^Fatal py exception encountered: \[\w+\] PyObject_CallMethod ", "", text)
        self.messages.append(text)
        self.logged += 1

    def explain(self, since: int = 0) -> str:
        """': messages' logged since message number ``since`` (the last one when none)."""
        logged = list(self.messages)[since:] or list(self.messages)[-1:]
        return (": " + "; ".join(dict.fromkeys(logged))) if logged else ""

    def call(self, what: str, fn, *args, t: float | None = None):
        before = self.logged
        try:
            return fn(*args)
        except FMICallException as exc:
            at = f" at t = {t:.6g} s" if t is not None else ""
            since = len(self.messages) - (self.logged - before)
            raise CosimError(f"{self.role} FMU {self.fmu_if.path.name}: {what} failed{at} ({exc})"
                             f"{self.explain(max(0, since))}") from None

    def fail(self, what: str, function: str, status: int, t: float | None, logged_before: int):
        """The CosimError of a raw FMI call that returned ``status`` (as call() words it)."""
        exc = FMICallException(function=function, status=status)
        at = f" at t = {t:.6g} s" if t is not None else ""
        since = len(self.messages) - (self.logged - logged_before)
        raise CosimError(f"{self.role} FMU {self.fmu_if.path.name}: {what} failed{at} ({exc})"
                         f"{self.explain(max(0, since))}")

    def instantiate(self, start_time: float, stop_time: float, tolerance: float | None = None):
        # pythonfmu FMUs log nothing unless logging is on, and report a Python
        # exception under no category, so they get everything; other FMUs get
        # their problem categories only (all of them could mean per-call tracing).
        self.call("instantiate", lambda: self.fmu.instantiate(callbacks=self.callbacks, loggingOn=self.pythonfmu))
        self.instantiated = True
        problems = [c.name for c in self.fmu_if.description.logCategories
                    if any(word in c.name.lower() for word in ("warning", "discard", "error", "fatal"))]
        if problems and not self.pythonfmu:
            self.call("setDebugLogging", self.fmu.setDebugLogging, True, problems)
        self.call("setupExperiment", self.fmu.setupExperiment, tolerance, start_time, stop_time)

    def set_values(self, values: dict[str, float]) -> None:
        """Set variables by FMU name, by their declared type."""
        for name, value in values.items():
            var = self.fmu_if.variables[name]
            if var.type == "Real":
                self.call(f"setting {name}", self.fmu.setReal, [var.valueReference], [float(value)])
            elif var.type in ("Integer", "Enumeration"):
                if float(value) != int(value):
                    raise InterfaceError(f"{name} is an Integer parameter; got {value:g}")
                self.call(f"setting {name}", self.fmu.setInteger, [var.valueReference], [int(value)])
            elif var.type == "Boolean":
                self.call(f"setting {name}", self.fmu.setBoolean, [var.valueReference], [bool(value)])
            else:
                raise InterfaceError(f"{name} has type {var.type}, which --param cannot set")

    def close(self) -> None:
        if self.instantiated:
            try:
                self.fmu.terminate()
            except Exception:
                pass
            try:
                self.fmu.freeInstance()
            except Exception:
                pass
            self.instantiated = False
        if self.owns_unzipdir:
            shutil.rmtree(self.unzipdir, ignore_errors=True)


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

    interface = "me"

    def __init__(self, fmu: FmuInterface, rtol: float, unzipdir: str | None = None):
        super().__init__(fmu, FMU2Model, fmu.description.modelExchange.modelIdentifier, "plant", unzipdir)
        self.rtol = rtol
        self.nx = fmu.description.numberOfContinuousStates
        self.solver = None
        self.ramp: SHRamp | None = None

    def _set_time(self, t):
        self.fmu.setTime(t)
        if self.ramp is not None:
            self.fmu.setReal([self.ramp.vr], [self.ramp.at(t)])

    def initialize(self, start_time, stop_time, params, inputs):
        self.instantiate(start_time, stop_time, self.rtol)
        self.set_values(params)
        self.call("enterInitializationMode", self.fmu.enterInitializationMode)
        self.set_values(inputs)
        self.call("exitInitializationMode", self.fmu.exitInitializationMode)
        while True:
            needed, terminate, *_ = self.call("newDiscreteStates", self.fmu.newDiscreteStates)
            if terminate:
                raise CosimError("plant FMU requested termination during initialisation")
            if not needed:
                break
        self.call("enterContinuousTimeMode", self.fmu.enterContinuousTimeMode)
        if self.nx == 0:
            return
        self.solver = _guarded_cvode_class()(
            nx=self.nx, nz=0,
            get_x=self.fmu.getContinuousStates, set_x=self.fmu.setContinuousStates,
            get_dx=self.fmu.getDerivatives, get_z=self.fmu.getEventIndicators,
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
                last = self.explain(max(0, len(self.messages) - (self.logged - before)))
                info = getattr(self.solver, "error_info", None)
                detail = info[-1].strip().rstrip(".") if info else str(exc)
                what = (f"model evaluation failed ({cause})" if cause is not None
                        else f"CVode failed ({detail}; is the closed loop diverging?)")
                raise CosimError(f"plant FMU {self.fmu_if.path.name}: {what} between t = {t:.6g} "
                                 f"and {t_next:.6g} s{last}") from None
        self.call("setTime", self._set_time, t_next, t=t_next)
        if self.fmu_if.description.modelExchange.needsCompletedIntegratorStep:
            step_event, terminate = self.call("completedIntegratorStep", self.fmu.completedIntegratorStep,
                                              t=t_next)
            if terminate:
                raise CosimError(f"plant FMU requested termination at t = {t_next:.6g} s")

    def close(self):
        self.solver = None  # frees CVode memory before the FMU goes
        super().close()


class _CSInstance(_Instance):
    """A Co-Simulation instance (the controller, or the plant by option)."""

    def __init__(self, fmu: FmuInterface, instance_name: str, unzipdir: str | None = None):
        super().__init__(fmu, FMU2Slave, fmu.description.coSimulation.modelIdentifier, instance_name, unzipdir)

    def initialize(self, start_time, stop_time, params, inputs):
        self.enter_initialization(start_time, stop_time, params, inputs)
        self.exit_initialization()

    def enter_initialization(self, start_time, stop_time, params, inputs):
        """Instantiate, set parameters, enter Initialization Mode and set the inputs."""
        self.instantiate(start_time, stop_time)
        self.set_values(params)
        self.call("enterInitializationMode", self.fmu.enterInitializationMode)
        self.set_values(inputs)

    def exit_initialization(self):
        self.call("exitInitializationMode", self.fmu.exitInitializationMode)

    def advance(self, t: float, t_next: float) -> None:
        # fmpy's doStep without its Python wrapper layers (one call per step)
        before = self.logged
        status = self.fmu._functions["fmi2DoStep"](self.fmu.component, t, t_next - t, 1)
        if status > 1:  # discard, error, fatal: what fmpy raises for
            self.fail("doStep", "fmi2DoStep", status, t, before)


class _RealPort:
    """Real variables read or written at every communication point, by the FMU's own
    fmi2GetReal / fmi2SetReal with buffers allocated once (fmpy's getReal and
    setReal build new ctypes arrays and lists on every call, which is most of
    a co-simulation step's cost with native FMUs)."""

    def __init__(self, inst: _Instance, vrs: list[int]):
        self.inst = inst
        self.n = len(vrs)
        self.vr = (ctypes.c_uint * self.n)(*vrs)
        self.buffer = (c_double * self.n)()
        self.values = np.ctypeslib.as_array(self.buffer)  # a view, no copy
        self._get = inst.fmu._functions["fmi2GetReal"]
        self._set = inst.fmu._functions["fmi2SetReal"]

    def get(self, t: float) -> None:
        before = self.inst.logged
        status = self._get(self.inst.fmu.component, self.vr, self.n, self.buffer)
        if status > 1:
            self.inst.fail("getReal", "fmi2GetReal", status, t, before)

    def set(self, source, t: float) -> None:
        """Set the variables from the first n values of a ctypes double array."""
        before = self.inst.logged
        status = self._set(self.inst.fmu.component, self.vr, self.n, source)
        if status > 1:
            self.inst.fail("setReal", "fmi2SetReal", status, t, before)


class _IntegerPort:
    """Integer variables read at every communication point (fmi2GetInteger, buffers allocated once)."""

    def __init__(self, inst: _Instance, vrs: list[int]):
        self.inst = inst
        self.n = len(vrs)
        self.vr = (ctypes.c_uint * self.n)(*vrs)
        self.buffer = (ctypes.c_int * self.n)()
        self._get = inst.fmu._functions["fmi2GetInteger"]

    def get(self, t: float) -> None:
        before = self.inst.logged
        status = self._get(self.inst.fmu.component, self.vr, self.n, self.buffer)
        if status > 1:
            self.inst.fail("getInteger", "fmi2GetInteger", status, t, before)


class _CSPlant(_CSInstance):
    interface = "cs"
    # A CS plant cannot take a ramp input (FMI 2.0 canInterpolateInputs is rare):
    # the interval is split into substeps of at most this length, each holding
    # s_h at its midpoint value (error ~ substep squared).
    RAMP_SUBSTEP = 2.5e-4

    def __init__(self, fmu: FmuInterface, unzipdir: str | None = None):
        super().__init__(fmu, "plant", unzipdir)

    def advance(self, t: float, t_next: float, ramp: SHRamp | None = None) -> None:
        if ramp is None or ramp.rate == 0.0:
            return super().advance(t, t_next)
        n_sub = max(1, math.ceil((t_next - t) / self.RAMP_SUBSTEP - 1e-9))
        edges = np.linspace(t, t_next, n_sub + 1)
        for a, b in zip(edges[:-1], edges[1:]):
            self.call("setReal", self.fmu.setReal, [ramp.vr], [ramp.at(0.5 * (a + b))], t=a)
            self.call("doStep", self.fmu.doStep, a, b - a, t=a)


SCHEDULE_PARAMETERS = ("t_start", "t_end", "s_h_start", "s_h_end")


def _s_h_rate_source(controller: FmuInterface, ctrl_inst: _Instance):
    """How the controller's s_h moves between samples: a function (t, held) -> rate, or None."""
    if controller.has("s_h_rate", "output"):
        return lambda t, held: held["s_h_rate"]
    if all(controller.has(n, "parameter") for n in SCHEDULE_PARAMETERS):
        t_start, t_end, s_start, s_end = ctrl_inst.fmu.getReal([controller.vr(n) for n in SCHEDULE_PARAMETERS])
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
    """Run the closed loop; see the module docstring for the sampling convention."""
    config.validate()
    if config.plant_interface == "me" and not plant.supports_me:
        raise InterfaceError(f"plant FMU {plant.path.name} has no Model Exchange interface; use --plant-interface cs")
    if config.plant_interface == "cs" and not plant.supports_cs:
        raise InterfaceError(f"plant FMU {plant.path.name} has no Co-Simulation interface; use --plant-interface me")
    interface = config.plant_interface or ("me" if plant.supports_me else "cs")
    plant_params, controller_params = route_parameters(config.params, plant, controller)
    for role, fmu, given, routed in (("plant", plant, config.plant_params, plant_params),
                                     ("controller", controller, config.controller_params, controller_params)):
        unknown = sorted(set(given) - set(fmu.tunable()))
        if unknown:
            raise InterfaceError(f"{role} FMU {fmu.path.name} has no parameter {', '.join(unknown)}")
        routed.update(given)

    # Extra connections by name: controller inputs the plant provides (e.g. a
    # third-party controller reading psi0_ref), plant inputs the controller provides.
    to_controller = [n for n in STATE_NAMES]
    to_controller += [v.name for v in controller.description.modelVariables
                      if v.causality == "input" and v.type == "Real" and v.name not in
                      {controller.fmu_name(s) for s in STATE_NAMES} and plant.has(v.name, "output")]
    to_plant = ["u", "s_h"]
    to_plant += [v.name for v in plant.description.modelVariables
                 if v.causality == "input" and v.type == "Real" and v.name not in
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
    plant_inst = _MEPlant(plant, config.rtol, plant_dir) if interface == "me" else _CSPlant(plant, plant_dir)
    ctrl_inst = _CSInstance(controller, "controller", ctrl_dir)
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
        ctrl_inst.enter_initialization(config.t_start, config.t_end, controller_params, x0)
        in_init = dict(zip(ctrl_out_names, ctrl_inst.call("getReal in Initialization Mode", ctrl_inst.fmu.getReal,
                                                          ctrl_read_vr)))
        ctrl_inst.exit_initialization()
        ctrl_init_wall = wallclock.perf_counter() - tic
        held = dict(zip(ctrl_out_names, ctrl_inst.fmu.getReal(ctrl_read_vr)))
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
                             f"co-simulation master reads them") from None
        rate_of = (_s_h_rate_source(controller, ctrl_inst)
                   if config.s_h_hold == "auto" and config.coupling == "gauss-seidel" else None)
        s_h_vr = plant.vr("s_h")
        ramp = None
        s_h_rate = np.zeros(n_steps + 1)

        # plant_read_names starts with to_controller and ctrl_out_names with
        # to_plant (u, s_h first), so each buffer's head is the other FMU's input vector
        plant_out = _RealPort(plant_inst, plant_read_vr)
        ctrl_in = _RealPort(ctrl_inst, controller_in_vr)
        ctrl_out = _RealPort(ctrl_inst, ctrl_read_vr)
        lost_port = _IntegerPort(ctrl_inst, [controller.vr(lost_port_name)]) if lost_port_name else None
        lost_rows = np.zeros(n_steps + 1)
        plant_in = _RealPort(plant_inst, plant_in_vr)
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
            fallbacks = int(ctrl_inst.call("getInteger", ctrl_inst.fmu.getInteger,
                                           [controller.vr("fallbacks")], t=config.t_end)[0])
    finally:
        ctrl_inst.close()
        plant_inst.close()
    wall = wallclock.perf_counter() - wall_start
    return RunResult(data=data, plant_interface=interface, wall_s=wall,
                     controller_step_wall_s=ctrl_wall, plant_step_wall_s=plant_wall,
                     log=list(plant_inst.messages) + list(ctrl_inst.messages),
                     controller_init_wall_s=ctrl_init_wall, s_h_ramp=rate_of is not None, fallbacks=fallbacks,
                     control_lost_at=control_lost_at,
                     param_targets={name: [role for role, given in (("plant", plant_params),
                                                                    ("controller", controller_params))
                                           if name in given] for name in config.params})


def _check_finite(values: dict[str, float], controller: FmuInterface, t: float) -> None:
    for name in ("u", "s_h"):
        if not math.isfinite(values[name]):
            raise CosimError(f"controller FMU {controller.path.name} returned {name} = {values[name]} "
                             f"at t = {t:.6g} s")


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
