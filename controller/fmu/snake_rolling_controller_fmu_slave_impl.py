"""pythonfmu slave of ``RollingController.fmu``: the NSLQC / NMPC roll controllers.

The FMU's ``resources/`` folder holds this script, a copy of the controller
package under a name nothing else uses, the exported controller bundle
(serialised CasADi functions, compiled C/GMRES update) and a manifest written
by ``controller/fmu/pythonfmu_build.py``.  The project's own packages are never
imported, so the FMU runs in any Python host with numpy, scipy and casadi.

This file is the FMU's ``<slave script>_impl.py``, loaded once per process
by the slave script (fmu_src/pythonfmu/slave_script.py) and served by the
support module beside it (fmu_src/pythonfmu/support.py; docs/pythonfmu.md).
The first build loaded in a process provides the module, so nothing here
reads files at module level, and everything an instance needs (its
resources folder, the library module, the controller) lives on ``self``.
The long module and class names keep apart from other pythonfmu FMUs sharing
the host's ``sys.modules``.

Sampling: ``doStep(t, h)`` reads the inputs (the plant state measured at t),
computes the command and holds it on the outputs over [t, t + h]; the NMPC
advances its solution by the time elapsed since its previous step.  A master
that steps the controller before the plant at each communication point closes
a zero-order-hold loop without extra delay.
"""
from __future__ import annotations

import copy
import importlib
import importlib.util
import json
import logging
import math
import sys
import threading
import warnings
from pathlib import Path

import casadi
from pythonfmu import DefaultExperiment, Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Integer
from pythonfmu.enums import Fmi2Status

# this FMU's copy of fmu_src/pythonfmu/support.py, beside this file (fmu_src/pythonfmu/build.py names both)
pythonfmu_support = importlib.import_module(__name__.removesuffix("_impl") + "_support")

MANIFEST_NAME = "rolling_controller_manifest.json"
# Attribute stamped on the loaded library package, to tell builds apart.
BUILD_ID_ATTRIBUTE = "_rolling_controller_fmu_build_id"


# The variables come from the manifest (controller/fmu/variables.py at build
# time, shared with the native controller FMU), in value-reference order.
# Settings of the controller library (the rest of the parameters are robot parameters):
SETTINGS = ("mode", "q_theta", "q_psi0", "q_dtheta", "q_dpsi0", "r", "t_start", "t_end", "s_h_start",
            "s_h_end", "horizon", "alpha", "n_horizon", "zeta", "kmax", "u_max", "terminal_weight", "model")
STATE_INPUTS = ("theta", "psi0", "dtheta", "dpsi0")
# Largest NMPC structures accepted: the C/GMRES update for them is generated
# and compiled at fmi2ExitInitializationMode when neither the bundle nor the
# cache holds it.  Measured on a 2-core machine with
# ``python -m controller.fmu.compile_limits N:KMAX`` (README, "limits of the
# pythonfmu controller FMU"): at the maxima together the build stays below
# 60 s and 2 GB.
MAX_N_HORIZON = 40
MAX_KMAX = 20
# where a compiled update is built and cached (read by the vendored library)
CACHE_ENVIRONMENT_VARIABLE = "SNAKE_ROLLING_CACHE"
FALLBACK_CATEGORY = "logFallback"


# Slave methods pythonfmu calls; an exception in any of them becomes fmi2Fatal.
FMI_ENTRY_POINTS = (
    "setup_experiment", "enter_initialization_mode", "exit_initialization_mode", "do_step",
    "terminate", "get_real", "get_integer", "get_boolean", "get_string", "set_real",
    "set_integer", "set_boolean", "set_string", "_get_fmu_state", "_set_fmu_state",
)


# One lock for every call into the slaves of this process: CasADi's symbolic
# core is not thread-safe and its Python binding releases the GIL, so two
# instances initialising in two threads crashed the host (measured: segfault
# in casadi cse/call in 2 of 3 runs of the two-thread conformance case).
# FMI lets an importer drive instances from different threads; they take
# turns here.  Kept on the casadi module, so that every build of this FMU
# loaded in the process shares it.
_LIBRARY_LOCK = casadi.__dict__.setdefault("_snake_rolling_controller_fmu_lock", threading.RLock())


def _load_vendored_library(resources: Path, manifest: dict):
    """The vendored controller package, loaded from this FMU's resources.

    Reused when the process already holds it from the same build and its
    files still exist (fmpy deletes a freed instance's folder); otherwise
    loaded afresh from ``resources``.  The package's ``__init__`` imports
    every run-time module, so nothing is imported later from a folder that
    may disappear (the tool modules, e.g. closed_loop, are never loaded).
    """
    name, build_id = manifest["vendored_package"], manifest["build_id"]
    loaded = sys.modules.get(name)
    if (loaded is not None and getattr(loaded, BUILD_ID_ATTRIBUTE, None) == build_id
            and Path(loaded.__file__).is_file()):
        return loaded
    for key in [k for k in sys.modules if k == name or k.startswith(name + ".")]:
        del sys.modules[key]
    folder = resources / name
    spec = importlib.util.spec_from_file_location(
        name, folder / "__init__.py", submodule_search_locations=[str(folder)])
    package = importlib.util.module_from_spec(spec)
    sys.modules[name] = package
    spec.loader.exec_module(package)
    # The slave reports fallbacks through the FMI logger; without this the
    # library's own warnings would also reach the host's stderr.
    library_log = logging.getLogger(name)
    library_log.addHandler(logging.NullHandler())
    library_log.propagate = False
    setattr(package, BUILD_ID_ATTRIBUTE, build_id)
    return package


class _ControllerLibrary:
    """Every call the slave makes into the controller library, in one place."""

    def __init__(self, package, manifest: dict, resources: Path):
        self.resources = resources
        self.package = package
        self.manifest = manifest
        self.bundle_dir = resources / manifest["bundle_dir"]
        self._model = None  # the bundle's model functions, for the outputs in Initialization Mode

    def parameter_vector(self, robot: dict):
        import numpy as np
        return np.array([robot[name] for name in self.manifest["robot_parameters"]], dtype=float)

    def identified_table(self, settings: dict):
        """The identified table's path for model = 1 (None otherwise: the core then
        decides, e.g. refuses NMPC); ValueError if this FMU carries none."""
        if int(settings.get("model", 0)) == 0:
            return None
        path = self.resources / self.manifest.get("identified_table", "identified_model.csv")
        if not path.is_file():
            raise ValueError(f"model = 1 (identified) needs the identified table {path}: this FMU was built "
                             "without one (controller/fmu/pythonfmu_build.py --identified-table)")
        return path

    def make_controller(self, settings: dict, robot: dict):
        """(controller, warnings it raised).  The library raises ValueError
        naming the parameter for bad settings, robot parameters and tables."""
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            controller = self.package.RollingController.from_bundle(
                self.bundle_dir, self.package.ControllerSettings(**settings),
                p=self.parameter_vector(robot), identified_table=self.identified_table(settings))
        return controller, [str(w.message) for w in caught]

    def reference(self, settings: dict, robot: dict, t: float):
        """(s_h(t), psi0_d(s_h(t))) of the schedule these values give, without
        building a controller (no Riccati solve, no compilation); with model = 1
        from the controller on the identified table (the core's interpolation)."""
        if int(settings.get("model", 0)) != 0:
            controller, _ = self.make_controller(settings, robot)
            return self.schedule(controller, t)
        if self._model is None:
            self._model = self.package.ModelFunctions.load(self.bundle_dir / "model")
        model = self._model.with_parameters(self.parameter_vector(robot))
        resolved = self.package.ControllerSettings(**settings).resolved(model.s_h_range_values)
        s_h = self.package.GaitSchedule.from_settings(resolved).s_h(t)
        return s_h, model.psi0_ref(s_h)

    @staticmethod
    def schedule(controller, t: float):
        """(s_h(t), psi0_d(s_h(t))) of the controller's gait schedule."""
        return controller.s_h(t), controller.psi0_ref(t)

    @staticmethod
    def start(controller, t: float, x):
        """Zero-horizon start of the NMPC at (t, x) (nothing for NSLQC)."""
        controller.start(t, x)

    @staticmethod
    def step(controller, t: float, x):
        """(u, info): info has solve_time, residual, fallback, s_h, psi0_ref."""
        return controller.step(t, x)

    @staticmethod
    def fallback_count(controller) -> int:
        return controller.fallback_count

    @staticmethod
    def log_event(controller, count: int) -> bool:
        """The library's one log throttle of fallback events."""
        return controller.log_event(count)

    def discarded_message(self, t: float, x, u_held: float) -> str:
        return self.package.rolling.discarded_message(t, STATE_INPUTS, x, u_held)

    def loss_message(self, t: float, x) -> str:
        return self.package.rolling.loss_message(t, x)

    @staticmethod
    def get_state(controller):
        return controller.get_state()

    @staticmethod
    def set_state(controller, state):
        controller.set_state(state)


class SnakeRollingControllerSlave(pythonfmu_support.PythonFmuSlave):
    """Co-Simulation slave around the vendored controller library (see module docstring).

    Failures are reported by logging them with Fmi2Status.error (or discard)
    and returning normally: the FMU's binary (fmu_src/pythonfmu/shim/fmi2_shim.c)
    turns that into the call's status.  An exception would reach pythonfmu,
    which can only answer fmi2Fatal.
    """

    author = "snake-rolling-fmu"
    version = "0.1.0"
    log_categories = {**Fmi2Slave.log_categories,
                      FALLBACK_CATEGORY: "NMPC steps whose solution was rejected and the NSLQC law used "
                                         "(the output fallbacks counts them)"}

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._resources = Path(self.resources)
        with open(self._resources / MANIFEST_NAME, encoding="utf-8") as f:
            self._manifest = json.load(f)
        self.modelName = "RollingController"
        self._settle_into_host()
        self.description = (
            f"Roll controller of the passive-joint snake robot (passive joint k = {self._manifest['k']}): "
            "nonstationary LQ (mode 0) or NMPC by C/GMRES (mode 1) along a linear crawler-gait "
            "schedule. It samples at the communication step it is given: doStep(t, h) reads "
            "the plant state at t and outputs the command u to hold over [t, t + h] and the "
            "schedule value s_h(t); the NMPC advances by the time elapsed since its previous "
            "step. Parameters are read at initialisation; s_h and psi0_ref follow them already "
            "in Initialization Mode (u is 0 until the first doStep).")
        defaults = {var["name"]: var["start"] for var in self._manifest["variables"]}
        self.default_experiment = DefaultExperiment(
            start_time=defaults["t_start"], stop_time=defaults["t_end"],
            step_size=self._manifest["default_step_size"])
        self._robot_names = list(self._manifest["robot_parameters"])
        self._library = None      # loaded at Initialization Mode
        self._controller = None
        self._controller_key = None  # parameter values the live controller was built from
        self._start_time = 0.0
        self._initializing = False
        self._reference_stale = True  # s_h, psi0_ref to recompute from the parameters (Initialization Mode)
        for var in self._manifest["variables"]:
            self._register(var)

    def _register(self, var: dict):
        name, causality, integer = var["name"], var["causality"], var["type"] == "Integer"
        setattr(self, name, int(var["start"]) if integer else float(var["start"]))
        common = dict(description=var["description"])
        if causality == "input":
            common.update(causality=Fmi2Causality.input, variability=Fmi2Variability.continuous)
        elif causality == "output":
            common.update(causality=Fmi2Causality.output, variability=Fmi2Variability.discrete,
                          initial=Fmi2Initial.calculated)
        else:
            common.update(causality=Fmi2Causality.parameter, variability=Fmi2Variability.fixed,
                          initial=Fmi2Initial.exact)
        setter = (lambda slave, value: slave._set_parameter(name, value)) if causality == "parameter" else None
        self.register_attribute(Integer(name, **common) if integer
                                else pythonfmu_support.RealWithUnit(name, unit=var["unit"], **common), setter=setter)

    def _set_parameter(self, name, value):
        if self._controller is not None:
            # the FMU's binary rejects this before Python; kept for other front ends
            self.log(f"parameter {name} is fixed after initialisation", Fmi2Status.error)
            return
        setattr(self, name, value)
        self._reference_stale = True

    # -- FMI life cycle --------------------------------------------------------
    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self._start_time = float(start_time)

    def enter_initialization_mode(self):
        self._initializing = True
        self._reference_stale = True

    def _load_library(self):
        if self._library is None:
            package = _load_vendored_library(self._resources, self._manifest)
            self._library = _ControllerLibrary(package, self._manifest, self._resources)
        return self._library

    def _refresh_initial_outputs(self):
        """u, s_h, psi0_ref in Initialization Mode, from the parameters set so
        far (importers read them there and pass s_h on to the plant)."""
        self._reference_stale = False
        values = self._parameter_values()
        try:
            self.s_h, self.psi0_ref = self._load_library().reference(
                {name: values[name] for name in SETTINGS}, {name: values[name] for name in self._robot_names},
                self._start_time)
        except (ValueError, ArithmeticError, TypeError) as exc:
            # reported at fmi2ExitInitializationMode, which validates everything
            self.log(f"s_h and psi0_ref not yet defined: {exc}", Fmi2Status.warning)
            self.s_h = self.psi0_ref = math.nan
        self.u = 0.0

    def get_real(self, vrs):
        if self._initializing and self._reference_stale:
            self._refresh_initial_outputs()
        return super().get_real(vrs)

    def exit_initialization_mode(self):
        # a failure is logged as an error naming the parameter: the FMU's
        # binary returns fmi2Error and enters the error state
        problem = self._structure_problem()
        if problem is not None:
            self.log(problem, Fmi2Status.error)
            return
        try:
            self._build_controller()
        except (ValueError, TypeError, ArithmeticError) as exc:
            self.log(f"fmi2ExitInitializationMode: {exc}", Fmi2Status.error)
            return
        except (OSError, RuntimeError) as exc:  # compiling the C core into the cache (no compiler, ...)
            self.log(f"fmi2ExitInitializationMode: building the NMPC update failed ({exc}); the build "
                     f"directory is ${CACHE_ENVIRONMENT_VARIABLE} (default ~/.cache/snake_rolling)",
                     Fmi2Status.error)
            return
        x = [getattr(self, name) for name in STATE_INPUTS]
        try:
            # the NMPC's zero-horizon start at the initial state, here rather than in the first step
            self._library.start(self._controller, self._start_time, x)
        except ValueError:
            pass  # a non-finite state: the library refuses the start; the first step reports it
        self.u = 0.0
        self.solve_time = 0.0
        self.residual = 0.0
        self.fallbacks = 0
        self.control_lost = 0
        self._initializing = False
        self._refresh_schedule_outputs(self._start_time)

    def _structure_problem(self):
        """A message if n_horizon or kmax exceed what may be compiled here."""
        if int(self.mode) == 2:  # ControllerSettings knows it; this FMU's interface does not (yet)
            return ("fmi2ExitInitializationMode: mode = 2 (real-time iteration) is not offered by this FMU: "
                    "mode must be 0 (NSLQC) or 1 (NMPC by C/GMRES)")
        if int(self.mode) != 1:
            return None  # NSLQC compiles nothing
        for name, maximum in (("n_horizon", MAX_N_HORIZON), ("kmax", MAX_KMAX)):
            value = getattr(self, name)
            if value > maximum:
                return (f"fmi2ExitInitializationMode: {name} = {value} is above its maximum {maximum} "
                        f"(the C/GMRES update is compiled here at initialisation; larger structures "
                        f"take minutes and gigabytes)")
        return None

    def _parameter_values(self) -> dict:
        return {name: getattr(self, name) for name in (*SETTINGS, *self._robot_names)}

    def _build_controller(self):
        library = self._load_library()
        values = self._parameter_values()
        self._controller, caught = library.make_controller(
            {name: values[name] for name in SETTINGS},
            {name: values[name] for name in self._robot_names})
        self._controller_key = values
        for message in caught:
            self.log(message, Fmi2Status.warning)

    def _refresh_schedule_outputs(self, t):
        self.s_h, self.psi0_ref = self._library.schedule(self._controller, t)

    def terminate(self):
        self._initializing = False

    def do_step(self, current_time, step_size):
        # sequence, time line and step size are checked by the FMU's binary
        if self._controller is None:
            self.log("doStep called before the controller was initialised", Fmi2Status.error)
            return False
        x = [getattr(self, name) for name in STATE_INPUTS]
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                u, info = self._library.step(self._controller, current_time, x)
            except (ValueError, ArithmeticError) as exc:
                self.log(f"controller step failed at t = {current_time}: {exc}", Fmi2Status.error)
                return False
        for warning in caught:  # numpy's RuntimeWarnings and the like: to the FMI logger, not stderr
            self.log(f"t = {current_time}: {warning.message}", Fmi2Status.warning)
        if info.fallback_reason == "non-finite-state":  # the library's rule: the sample is discarded
            self.log(self._library.discarded_message(current_time, x, self.u), Fmi2Status.discard)
            return False
        lost = int(bool(getattr(info, "control_lost", False)))
        if lost and not self.control_lost:
            # declared at this step, whatever follows (latched in the library until a new initialisation)
            self.log(f"{self._library.loss_message(current_time, x)}; output control_lost = 1, the controller "
                     f"keeps stepping", Fmi2Status.warning)
        self.control_lost = lost
        outputs = {"u": u, "solve_time": info.solve_time, "residual": info.residual,
                   "s_h": info.s_h, "psi0_ref": info.psi0_ref}
        bad = [name for name, value in outputs.items() if not math.isfinite(value)]
        if bad:
            self.log(f"controller produced non-finite {', '.join(bad)} at t = {current_time} "
                     f"(inputs {dict(zip(STATE_INPUTS, x))}): step rejected, outputs keep their values "
                     f"(u = {self.u})", Fmi2Status.error)
            return False
        self.fallbacks = int(self._library.fallback_count(self._controller))
        if info.fallback:
            count = self.fallbacks
            if self._library.log_event(self._controller, count):
                reason = getattr(info, "fallback_reason", None) or "rejected"
                self.log(f"NMPC solution not used at t = {current_time} ({reason}; residual |F| = "
                         f"{info.residual:.3g}): NSLQC command used (event {count})",
                         Fmi2Status.ok, category=FALLBACK_CATEGORY)
        self.u = float(u)
        self.solve_time = float(info.solve_time)
        self.residual = float(info.residual)
        self.s_h = float(info.s_h)
        self.psi0_ref = float(info.psi0_ref)
        return True

    # -- FMU state: the variables plus the whole controller state -------------
    _STATE_KEYS = {"variables", "start_time", "initializing", "controller_key", "controller"}

    def _get_fmu_state(self):
        # pythonfmu keeps the returned object itself as the fmi2FMUstate:
        # it must share no mutable data with the live instance.
        return {
            "variables": {var.name: getattr(self, var.name) for var in self.vars.values()},
            "start_time": self._start_time,
            "initializing": self._initializing,
            "controller_key": copy.deepcopy(self._controller_key),
            "controller": (None if self._controller is None
                           else copy.deepcopy(self._library.get_state(self._controller))),
        }

    def _fmu_state_problem(self, state):
        names = {var.name for var in self.vars.values()}
        if (not isinstance(state, dict) or set(state) != self._STATE_KEYS
                or not isinstance(state["variables"], dict) or set(state["variables"]) != names):
            return "not an FMU state of this controller"
        return None

    def _restore(self, state):
        for name, value in state["variables"].items():
            setattr(self, name, value)
        self._start_time = float(state["start_time"])
        self._initializing = bool(state["initializing"])
        self._reference_stale = self._initializing
        if state["controller_key"] is None:  # saved before initialisation
            self._controller, self._controller_key = None, None
            return
        if self._controller is None or state["controller_key"] != self._controller_key:
            self._controller_key = None
            for name, value in state["controller_key"].items():
                setattr(self, name, value)
            self._build_controller()  # saved with other parameter values
        self._library.set_state(self._controller, copy.deepcopy(state["controller"]))
    # The state is plain data (numbers, lists, None): pythonfmu's JSON
    # serialisation (_fmu_state_to_bytes / _from_bytes) round-trips it exactly.


pythonfmu_support.serialize_entry_points(SnakeRollingControllerSlave, FMI_ENTRY_POINTS, _LIBRARY_LOCK)
SLAVE_CLASS = SnakeRollingControllerSlave  # what the slave script binds
