"""pythonfmu slave of ``RollingController.fmu`` (the implementation; see snake_rolling_controller_slave.py): the NSLQC / NMPC roll controllers.

The FMU's ``resources/`` folder holds this script, a copy of the controller
package under a name nothing else uses, the exported controller bundle
(serialised CasADi functions, compiled C/GMRES update) and a manifest written
by ``controller/fmu/build.py``.  The project's own packages are never
imported, so the FMU runs in any Python host with numpy, scipy and casadi.

How pythonfmu 0.7 runs this file shapes the code: every ``fmi2Instantiate``
executes the script's source again inside the module object imported by the
first instance of the process (so ``__file__`` and module globals belong to
whichever instance came first).  Hence no file access at module level, and
everything an instance needs (its resources folder, the library module, the
controller) lives on ``self``.  The long module and class names keep apart
from other pythonfmu FMUs sharing the host's ``sys.modules``.

Sampling: ``doStep(t, h)`` reads the inputs (the plant state measured at t),
computes the command and holds it on the outputs over [t, t + h]; the NMPC
advances its solution by the time elapsed since its previous step.  A master
that steps the controller before the plant at each communication point closes
a zero-order-hold loop without extra delay.
"""
from __future__ import annotations

import atexit
import copy
import ctypes
import functools
import importlib.util
import json
import logging
import math
import os
import sys
import threading
import warnings
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement

import casadi
from pythonfmu import (DefaultExperiment, Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability,
                       Integer, Real)
from pythonfmu.enums import Fmi2Status

MANIFEST_NAME = "rolling_controller_manifest.json"
# Attribute stamped on the loaded library package, to tell builds apart.
BUILD_ID_ATTRIBUTE = "_rolling_controller_fmu_build_id"


# The variables come from the manifest (controller/fmu/variables.py at build
# time, shared with the native controller FMU), in value-reference order.
# Settings of the controller library (the rest of the parameters are robot parameters):
SETTINGS = ("mode", "q_theta", "q_psi0", "q_dtheta", "q_dpsi0", "r", "t_start", "t_end", "s_h_start",
            "s_h_end", "horizon", "alpha", "n_horizon", "zeta", "kmax", "u_max", "terminal_weight")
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


def _balance_pythonfmu_exception_cleanup(method):
    """Let an exception reach pythonfmu without corrupting reference counts.

    pythonfmu 0.7 (PySlaveInstance::handle_py_exception) releases its
    references to the slave class, the instance and its log queue when a
    call raises, and its destructor releases them again: the host then
    crashes at the next garbage collection.  One extra reference per escaping
    exception makes the count come out exact when the instance is freed.
    """
    @functools.wraps(method)
    def guarded(self, *args, **kwargs):
        try:
            with _LIBRARY_LOCK:
                return method(self, *args, **kwargs)
        except BaseException:
            for obj in (self, type(self), self.log_queue):
                ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))
            raise
    return guarded


# One lock for every call into the slaves of this process: CasADi's symbolic
# core is not thread-safe and its Python binding releases the GIL, so two
# instances initialising in two threads crashed the host (measured: segfault
# in casadi cse/call in 2 of 3 runs of the two-thread conformance case).
# FMI lets an importer drive instances from different threads; they take
# turns here.  Kept on the casadi module, so that every build of this FMU
# loaded in the process shares it.
_LIBRARY_LOCK = casadi.__dict__.setdefault("_snake_rolling_controller_fmu_lock", threading.RLock())


def _undo_pythonfmu_import_side_effects(resources: Path):
    """Leave the host's import system as it was before this FMU.

    pythonfmu puts the resources folder first on sys.path for good, so the
    copy of pythonfmu in it becomes the process's ``pythonfmu`` (its builder
    then looks for binaries in a folder fmpy deletes).  This module keeps its
    own references to what it imported, so both can go.
    """
    folder = os.path.normpath(str(resources))
    sys.path[:] = [p for p in sys.path if os.path.normpath(p) != folder]
    embedded = sys.modules.get("pythonfmu")
    origin = getattr(embedded, "__file__", None)
    if origin and os.path.normpath(origin).startswith(folder + os.sep):
        for name in [n for n in sys.modules if n == "pythonfmu" or n.startswith("pythonfmu.")]:
            del sys.modules[name]


def _guard_pythonfmu_exit(binary: Path):
    """Release pythonfmu's global interpreter state before the process exits.

    pythonfmu 0.7 keeps a static std::shared_ptr<PyState> and resets it from
    a library destructor that runs after the C++ static destructors freed it:
    a write into freed memory at exit ("corrupted double-linked list" in
    about half of our NMPC co-simulations).  Its exported
    finalizePythonInterpreter() resets the pointer early; from a Python
    atexit hook (before the C exit handlers) the destructors then find it
    empty.  In a Python host PyState's worker thread has already ended
    (Python was initialised), so this neither finalises nor blocks.
    """
    guarded = globals().setdefault("_EXIT_GUARDED_BINARIES", set())  # survives pythonfmu's re-runs
    if str(binary) in guarded:
        return
    finalize = getattr(ctypes.CDLL(str(binary)), "finalizePythonInterpreter", None)
    if finalize is not None:
        finalize.argtypes, finalize.restype = [], None
        atexit.register(finalize)
    guarded.add(str(binary))


class _RealWithUnit(Real):
    """pythonfmu's Real has no unit attribute; add it to the <Real> element."""

    def __init__(self, name: str, unit: str = "", **kwargs):
        super().__init__(name, **kwargs)
        self.unit = unit

    def to_xml(self) -> Element:
        node = super().to_xml()
        if self.unit:
            node.find("Real").set("unit", self.unit)
        return node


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
        self.package = package
        self.manifest = manifest
        self.bundle_dir = resources / manifest["bundle_dir"]
        self._model = None  # the bundle's model functions, for the outputs in Initialization Mode

    def parameter_vector(self, robot: dict):
        import numpy as np
        return np.array([robot[name] for name in self.manifest["robot_parameters"]], dtype=float)

    def make_controller(self, settings: dict, robot: dict):
        """(controller, warnings it raised).  The library raises ValueError
        naming the parameter for bad settings and robot parameters."""
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            controller = self.package.RollingController.from_bundle(
                self.bundle_dir, self.package.ControllerSettings(**settings),
                p=self.parameter_vector(robot))
        return controller, [str(w.message) for w in caught]

    def reference(self, settings: dict, robot: dict, t: float):
        """(s_h(t), psi0_d(s_h(t))) of the schedule these values give, without
        building a controller (no Riccati solve, no compilation)."""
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


class SnakeRollingControllerSlave(Fmi2Slave):
    """Co-Simulation slave around the vendored controller library (see module docstring).

    Failures are reported by logging them with Fmi2Status.error (or discard)
    and returning normally: the FMU's binary (fmu_src/pythonfmu_shim/fmi2_shim.c)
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
        # pythonfmu's own binary (beside the FMU's binary); absent when pythonfmu's builder instantiates
        binary = (self._resources.parent / "binaries" / self._manifest["binary_platform"]
                  / self._manifest["pythonfmu_binary"])
        if binary.is_file():
            _undo_pythonfmu_import_side_effects(self._resources)
            _guard_pythonfmu_exit(binary)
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
                          initial=Fmi2Initial.exact, setter=self._parameter_setter(name))
        if integer:
            self.register_variable(Integer(name, **common))
        else:
            self.register_variable(_RealWithUnit(name, unit=var["unit"], **common))

    def _parameter_setter(self, name):
        def set_parameter(value):
            if self._controller is not None:
                # the FMU's binary rejects this before Python; kept for other front ends
                self.log(f"parameter {name} is fixed after initialisation", Fmi2Status.error)
                return
            setattr(self, name, value)
            self._reference_stale = True
        return set_parameter

    # -- model description: what pythonfmu 0.7 leaves out ---------------------
    def to_xml(self, model_options=dict()) -> Element:
        root = super().to_xml(model_options)
        self._add_unit_definitions(root)
        self._complete_model_structure(root)
        return root

    def _add_unit_definitions(self, root: Element):
        used = sorted({var.unit for var in self.vars.values()
                       if isinstance(var, _RealWithUnit) and var.unit})
        units = Element("UnitDefinitions")
        for name in used:
            unit = SubElement(units, "Unit", {"name": name})
            SubElement(unit, "BaseUnit", {k: str(v) for k, v in self._manifest["unit_exponents"][name].items()})
        # schema order: CoSimulation, UnitDefinitions, TypeDefinitions, LogCategories, ...
        position = list(root).index(root.find("CoSimulation")) + 1
        root.insert(position, units)

    def _complete_model_structure(self, root: Element):
        structure = root.find("ModelStructure")
        for child in list(structure):
            structure.remove(child)
        outputs = SubElement(structure, "Outputs")
        initial_unknowns = SubElement(structure, "InitialUnknowns")
        for index, var in enumerate(self.vars.values(), start=1):
            if var.causality != Fmi2Causality.output:
                continue
            # Outputs change only in doStep: no direct feedthrough from the inputs.
            SubElement(outputs, "Unknown", {"index": str(index), "dependencies": ""})
            # At initialisation they follow from the parameters (no list = all knowns).
            SubElement(initial_unknowns, "Unknown", {"index": str(index)})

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

    def _set_fmu_state(self, state):
        names = {var.name for var in self.vars.values()}
        if (not isinstance(state, dict) or set(state) != self._STATE_KEYS
                or not isinstance(state["variables"], dict) or set(state["variables"]) != names):
            self.log("fmi2SetFMUstate: not an FMU state of this controller", Fmi2Status.error)
            return
        previous = self._get_fmu_state()
        try:
            self._restore(state)
        except (ValueError, TypeError, KeyError, ArithmeticError) as exc:
            self._restore(previous)
            self.log(f"fmi2SetFMUstate: state rejected ({exc})", Fmi2Status.error)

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


for _name in FMI_ENTRY_POINTS:
    setattr(SnakeRollingControllerSlave, _name,
            _balance_pythonfmu_exception_cleanup(getattr(SnakeRollingControllerSlave, _name)))
del _name
