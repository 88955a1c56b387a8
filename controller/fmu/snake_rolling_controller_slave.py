"""pythonfmu slave of ``RollingController.fmu``: the NSLQC / NMPC roll controllers.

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
import warnings
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import (DefaultExperiment, Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability,
                       Integer, Real)
from pythonfmu.enums import Fmi2Status

MANIFEST_NAME = "rolling_controller_manifest.json"
# Attribute stamped on the loaded library package, to tell builds apart.
BUILD_ID_ATTRIBUTE = "_rolling_controller_fmu_build_id"


INPUTS = (  # name, unit, description
    ("theta", "rad", "measured passive joint deviation theta"),
    ("psi0", "rad", "measured roll angle psi0"),
    ("dtheta", "rad/s", "measured passive joint rate d(theta)/dt"),
    ("dpsi0", "rad/s", "measured roll rate d(psi0)/dt"),
)
OUTPUTS = (
    ("u", "rad/s2", "roll acceleration command d2(psi0)/dt2, held over the communication step"),
    ("s_h", "m", "gait schedule s_h(t) at the sampling instant, to drive the plant"),
    ("psi0_ref", "rad", "equilibrium roll angle psi0_d(s_h(t)) used by the controller"),
    ("solve_time", "s", "CPU time the controller spent in the last step"),
    ("residual", "", "NMPC optimality residual norm |F| after the last update (0 for NSLQC)"),
)
SETTINGS = {  # name -> (unit, description); defaults are the library's, from the manifest
    "mode": ("", "controller: 0 = nonstationary LQ (NSLQC), 1 = NMPC by C/GMRES"),
    "q_theta": ("", "state weight on the theta error"),
    "q_psi0": ("", "state weight on the psi0 - psi0_d error"),
    "q_dtheta": ("", "state weight on d(theta)/dt"),
    "q_dpsi0": ("", "state weight on d(psi0)/dt"),
    "r": ("", "input weight on u"),
    "t_start": ("s", "start time of the linear gait schedule"),
    "t_end": ("s", "end time of the linear gait schedule"),
    "s_h_start": ("m", "head position parameter s_h at t_start (default k*l0)"),
    "s_h_end": ("m", "head position parameter s_h at t_end (default 2*pi*r_c of the default gait)"),
    "horizon": ("s", "NMPC final horizon length T_f"),
    "alpha": ("1/s", "NMPC horizon growth rate: T(t) = T_f*(1 - exp(-alpha*(t - t_start)))"),
    "n_horizon": ("", "NMPC number of horizon steps N"),
    "zeta": ("1/s", "C/GMRES continuation stabilisation rate"),
    "kmax": ("", "C/GMRES number of GMRES iterations per update"),
    "u_max": ("rad/s2", "NMPC input bound |u| <= u_max, 0 = unbounded"),
    # beyond INTERFACES.md: the paper's NMPC has no terminal cost (0, default)
    "terminal_weight": ("", "NMPC terminal cost weight on the LQ cost-to-go, faded as the horizon "
                            "grows; 0 = the paper's formulation, 1 = recommended off the equilibrium"),
}
INTEGER_SETTINGS = ("mode", "n_horizon", "kmax")
# NMPC fallbacks reported in the FMU log: the first few, then every 1000th.
LOGGED_FALLBACKS = 10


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
            return method(self, *args, **kwargs)
        except BaseException:
            for obj in (self, type(self), self.log_queue):
                ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))
            raise
    return guarded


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

    def parameter_vector(self, robot: dict):
        import numpy as np
        return np.array([robot[par["name"]] for par in self.manifest["robot_parameters"]], dtype=float)

    def make_controller(self, settings: dict, robot: dict):
        """(controller, warnings it raised).  The library raises ValueError
        naming the parameter for bad settings and robot parameters."""
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            controller = self.package.RollingController.from_bundle(
                self.bundle_dir, self.package.ControllerSettings(**settings),
                p=self.parameter_vector(robot))
        return controller, [str(w.message) for w in caught]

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
    def get_state(controller):
        return controller.get_state()

    @staticmethod
    def set_state(controller, state):
        controller.set_state(state)


class SnakeRollingControllerSlave(Fmi2Slave):
    """Co-Simulation slave around the vendored controller library (see module docstring)."""

    author = "snake-rolling-fmu"
    version = "0.1.0"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._resources = Path(self.resources)
        with open(self._resources / MANIFEST_NAME, encoding="utf-8") as f:
            self._manifest = json.load(f)
        self.modelName = "RollingController"
        # the binary running this instance; absent when pythonfmu's builder instantiates
        binary = (self._resources.parent / "binaries" / self._manifest["binary_platform"]
                  / f"{self.modelName}.so")
        if binary.is_file():
            _undo_pythonfmu_import_side_effects(self._resources)
            _guard_pythonfmu_exit(binary)
        self.description = (
            f"Roll controller of the passive-joint snake robot (passive joint k = {self._manifest['k']}): "
            "nonstationary LQ (mode 0) or NMPC by C/GMRES (mode 1) along a linear crawler-gait "
            "schedule. It samples at the communication step it is given: doStep(t, h) reads "
            "the plant state at t and outputs the command u to hold over [t, t + h] and the "
            "schedule value s_h(t); the NMPC advances by the time elapsed since its previous "
            "step. Parameters are read at initialisation.")
        defaults = self._manifest["settings_defaults"]
        self.default_experiment = DefaultExperiment(
            start_time=defaults["t_start"], stop_time=defaults["t_end"],
            step_size=self._manifest["default_step_size"])
        self._robot_names = [par["name"] for par in self._manifest["robot_parameters"]]
        self._library = None      # loaded at initialisation
        self._controller = None
        self._controller_key = None  # parameter values the live controller was built from
        self._start_time = 0.0

        for name, unit, description in INPUTS:
            setattr(self, name, 0.0)
            self.register_variable(_RealWithUnit(
                name, unit=unit, description=description, causality=Fmi2Causality.input,
                variability=Fmi2Variability.continuous))
        for name, unit, description in OUTPUTS:
            setattr(self, name, 0.0)
            self.register_variable(_RealWithUnit(
                name, unit=unit, description=description, causality=Fmi2Causality.output,
                variability=Fmi2Variability.discrete, initial=Fmi2Initial.calculated))
        for name, (unit, description) in SETTINGS.items():
            self._register_parameter(name, defaults[name], unit, description)
        for par in self._manifest["robot_parameters"]:
            self._register_parameter(par["name"], par["default"], par["unit"], par["description"])

    def _register_parameter(self, name, default, unit, description):
        setattr(self, name, int(default) if name in INTEGER_SETTINGS else float(default))
        common = dict(description=description, causality=Fmi2Causality.parameter,
                      variability=Fmi2Variability.fixed, initial=Fmi2Initial.exact,
                      setter=self._parameter_setter(name))
        if name in INTEGER_SETTINGS:
            self.register_variable(Integer(name, **common))
        else:
            self.register_variable(_RealWithUnit(name, unit=unit, **common))

    def _parameter_setter(self, name):
        def set_parameter(value):
            if self._controller is not None:
                # fixed parameters: the controller was built from the values at initialisation
                self.log(f"parameter {name} is fixed after initialisation; new value {value} ignored",
                         Fmi2Status.warning)
                return
            setattr(self, name, value)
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

    def exit_initialization_mode(self):
        # pythonfmu turns an exception here into the failed status of
        # fmi2ExitInitializationMode with its message (naming the parameter)
        # logged; a self.log() call just before would swallow that message.
        self._build_controller()
        x = [self.theta, self.psi0, self.dtheta, self.dpsi0]
        if all(math.isfinite(v) for v in x):
            # the NMPC's zero-horizon start at the initial state, here rather
            # than in the first step (a non-finite state is reported there)
            self._library.start(self._controller, self._start_time, x)
        self.u = 0.0
        self.solve_time = 0.0
        self.residual = 0.0
        self._refresh_schedule_outputs(self._start_time)

    def _parameter_values(self) -> dict:
        return {name: getattr(self, name) for name in (*SETTINGS, *self._robot_names)}

    def _build_controller(self):
        if self._library is None:
            package = _load_vendored_library(self._resources, self._manifest)
            self._library = _ControllerLibrary(package, self._manifest, self._resources)
        values = self._parameter_values()
        self._controller, caught = self._library.make_controller(
            {name: values[name] for name in SETTINGS},
            {name: values[name] for name in self._robot_names})
        self._controller_key = values
        for message in caught:
            self.log(message, Fmi2Status.warning)

    def _refresh_schedule_outputs(self, t):
        self.s_h, self.psi0_ref = self._library.schedule(self._controller, t)

    def do_step(self, current_time, step_size):
        if self._controller is None:
            self.log("doStep called before the controller was initialised", Fmi2Status.error)
            return False
        x = [self.theta, self.psi0, self.dtheta, self.dpsi0]
        bad = [name for (name, _, _), value in zip(INPUTS, x) if not math.isfinite(value)]
        if bad:
            values = ", ".join(f"{name} = {getattr(self, name)}" for name in bad)
            self.log(f"non-finite input ({values}) at t = {current_time}: step discarded, "
                     f"u stays {self.u}", Fmi2Status.error)
            return False
        try:
            u, info = self._library.step(self._controller, current_time, x)
        except (ValueError, ArithmeticError) as exc:
            self.log(f"controller step failed at t = {current_time}: {exc}", Fmi2Status.error)
            return False
        if not math.isfinite(u):
            self.log(f"controller produced a non-finite command at t = {current_time}: "
                     f"step discarded, u stays {self.u}", Fmi2Status.error)
            return False
        if info.fallback:
            count = self._library.fallback_count(self._controller)
            if count <= LOGGED_FALLBACKS or count % 1000 == 0:
                reason = getattr(info, "fallback_reason", None) or "rejected"
                self.log(f"NMPC solution not used at t = {current_time} ({reason}; residual |F| = "
                         f"{info.residual:.3g}): NSLQC command used (event {count})", Fmi2Status.warning)
        self.u = float(u)
        self.solve_time = info.solve_time
        self.residual = info.residual
        self.s_h = info.s_h
        self.psi0_ref = info.psi0_ref
        return True

    # -- FMU state: the variables plus the whole controller state -------------
    def _get_fmu_state(self):
        # pythonfmu keeps the returned object itself as the fmi2FMUstate:
        # it must share no mutable data with the live instance.
        return {
            "variables": {var.name: getattr(self, var.name) for var in self.vars.values()},
            "start_time": self._start_time,
            "controller_key": copy.deepcopy(self._controller_key),
            "controller": (None if self._controller is None
                           else copy.deepcopy(self._library.get_state(self._controller))),
        }

    def _set_fmu_state(self, state):
        for name, value in state["variables"].items():
            setattr(self, name, value)
        self._start_time = state["start_time"]
        if state["controller_key"] is None:  # saved before initialisation
            self._controller, self._controller_key = None, None
            return
        if self._controller is None or state["controller_key"] != self._controller_key:
            self._build_controller()  # saved with other parameter values
        self._library.set_state(self._controller, copy.deepcopy(state["controller"]))
    # The state is plain data (numbers, lists, None): pythonfmu's JSON
    # serialisation (_fmu_state_to_bytes / _from_bytes) round-trips it exactly.


for _name in FMI_ENTRY_POINTS:
    setattr(SnakeRollingControllerSlave, _name,
            _balance_pythonfmu_exception_cleanup(getattr(SnakeRollingControllerSlave, _name)))
del _name
