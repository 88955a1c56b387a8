"""pythonfmu slave of ``SnakeMultibodyPlant.fmu``: the whole snake robot in MuJoCo.

The FMU's ``resources/`` hold this script, a copy of ``snake_multibody_core.py``
(numpy + mujoco only) and a manifest (k, parameter table).  The host's Python
needs numpy and mujoco.  pythonfmu 0.7 executes this script again at
every fmi2Instantiate inside the module object of the first instance, so
nothing here reads files at module level and everything lives on ``self``;
the long module and class names keep apart from other pythonfmu FMUs in the
same process (PITFALLS.md).

Co-Simulation: ``doStep(t, h)`` advances the robot over [t, t + h] with u and
s_h held, in MuJoCo steps of at most ``timestep`` (0.5 ms; h is split
evenly).  Bad input (s_h outside [k*l0, 2*pi*r_c], non-finite u, a bad step)
gives fmi2Error with a logged message and leaves the robot as it was.
"""
from __future__ import annotations

import atexit
import copy
import ctypes
import functools
import importlib.util
import json
import math
import sys
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import DefaultExperiment, Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Real
from pythonfmu.enums import Fmi2Status

MANIFEST_NAME = "snake_multibody_plant_manifest.json"
CORE_MODULE = "snake_multibody_plant_fmu_core"   # the copy of snake_multibody_core.py in resources/

STATES = (  # name, unit, description (outputs with settable start values)
    ("theta", "rad", "passive joint deviation theta from its reference angle (0 = gait shape)"),
    ("psi0", "rad", "roll angle psi0 as commanded (integral of u)"),
    ("dtheta", "rad/s", "passive joint rate"),
    ("dpsi0", "rad/s", "commanded roll rate"),
)
CALCULATED = (
    ("psi0_ref", "rad", "equilibrium roll angle psi0_d(s_h) of this robot (no gravity torque "
                        "about the passive axis at theta = 0)"),
    ("head_z", "m", "height of the head part's centre of mass (body centre line at rest: z = 0)"),
    ("tail_slip", "m", "sideways displacement of the tail's centre of mass minus rolling without slip "
                       "-r0*(psi0 - psi0(start))"),
    ("tail_drift", "m", "fore-aft (world X) displacement of the tail's centre of mass since the start"),
    ("servo_error", "rad", "largest servo tracking error over the servoed joints"),
)
FMI_ENTRY_POINTS = ("setup_experiment", "enter_initialization_mode", "exit_initialization_mode",
                    "do_step", "terminate", "get_real", "set_real", "_get_fmu_state", "_set_fmu_state")


def _balance_pythonfmu_exception_cleanup(method):
    """pythonfmu 0.7 drops references to the slave, its class and log queue once per escaping
    exception and again at free: one extra reference each keeps the count right (see the
    controller FMU's slave for the full story)."""
    @functools.wraps(method)
    def guarded(self, *args, **kwargs):
        try:
            return method(self, *args, **kwargs)
        except BaseException:
            for obj in (self, type(self), self.log_queue):
                ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))
            raise
    return guarded


def _guard_pythonfmu_exit(binary: Path):
    """Reset pythonfmu's interpreter state from an atexit hook (its library destructor writes
    into freed memory at exit otherwise; see the controller FMU's slave)."""
    guarded = globals().setdefault("_EXIT_GUARDED_BINARIES", set())
    if str(binary) in guarded:
        return
    finalize = getattr(ctypes.CDLL(str(binary)), "finalizePythonInterpreter", None)
    if finalize is not None:
        finalize.argtypes, finalize.restype = [], None
        atexit.register(finalize)
    guarded.add(str(binary))


def _load_core(resources: Path, build_id: str):
    loaded = sys.modules.get(CORE_MODULE)
    if loaded is not None and getattr(loaded, "_build_id", None) == build_id:
        return loaded
    spec = importlib.util.spec_from_file_location(CORE_MODULE, resources / "snake_multibody_core.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[CORE_MODULE] = module
    spec.loader.exec_module(module)
    module._build_id = build_id
    return module


class _RealWithUnit(Real):
    def __init__(self, name: str, unit: str = "", **kwargs):
        super().__init__(name, **kwargs)
        self.unit = unit

    def to_xml(self) -> Element:
        node = super().to_xml()
        if self.unit:
            node.find("Real").set("unit", self.unit)
        return node


class SnakeMultibodyPlantSlave(Fmi2Slave):
    """Co-Simulation slave around MultibodySnake (see module docstring)."""

    author = "snake-rolling-fmu"
    version = "0.1.0"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._resources = Path(self.resources)
        with open(self._resources / MANIFEST_NAME, encoding="utf-8") as f:
            self._manifest = json.load(f)
        self.modelName = "SnakeMultibodyPlant"
        self._k = int(self._manifest["k"])
        binary = self._resources.parent / "binaries" / self._manifest["binary_platform"] / f"{self.modelName}.so"
        if binary.is_file():
            _guard_pythonfmu_exit(binary)
        self.description = (
            f"Multibody snake robot (MuJoCo) with passive joint k = {self._k}: the plant of the "
            "simplified passive-joint model's interface on a full robot (servoed yaw/pitch joints, "
            "ground contact with friction). Co-Simulation only; needs numpy and mujoco in "
            "the host's Python.")
        self.default_experiment = DefaultExperiment(start_time=0.0, stop_time=10.0, step_size=1e-3)
        self._core = None
        self._snake = None
        self._start = 0.0
        self._ref_gait = None   # kinematics before initialisation (Initialization Mode reads)
        self._ref_key = None
        self.u = 0.0
        self.s_h = self._k * self._manifest["defaults"]["l0"]
        self.register_variable(_RealWithUnit("u", unit="rad/s2", description="roll acceleration command",
                                             causality=Fmi2Causality.input,
                                             variability=Fmi2Variability.continuous))
        self.register_variable(_RealWithUnit("s_h", unit="m", description=(
            "head position of the crawler gait, valid in [k*l0, 2*pi*r_c]"),
            causality=Fmi2Causality.input, variability=Fmi2Variability.continuous))
        for name, unit, description in STATES:
            setattr(self, "_start_" + name, 0.0)
            self.register_variable(_RealWithUnit(
                name, unit=unit, description=description, causality=Fmi2Causality.output,
                variability=Fmi2Variability.continuous, initial=Fmi2Initial.exact,
                getter=self._state_getter(name), setter=self._state_setter(name)))
        for name, unit, description in CALCULATED:
            self.register_variable(_RealWithUnit(
                name, unit=unit, description=description, causality=Fmi2Causality.output,
                variability=Fmi2Variability.continuous, initial=Fmi2Initial.calculated,
                getter=self._calculated_getter(name)))
        for name, (default, unit, description) in self._manifest["parameters"].items():
            setattr(self, name, float(default))
            self.register_variable(_RealWithUnit(
                name, unit=unit, description=description, causality=Fmi2Causality.parameter,
                variability=Fmi2Variability.fixed, initial=Fmi2Initial.exact,
                setter=self._parameter_setter(name)))

    # -- variables ---------------------------------------------------------------
    def _state_getter(self, name):
        def get():
            if self._snake is None:
                return getattr(self, "_start_" + name)
            s = self._snake
            return {"theta": s.theta, "psi0": s.psi0, "dtheta": s.dtheta, "dpsi0": s.dpsi0}[name]
        return get

    def _state_setter(self, name):
        def put(value):
            if self._snake is not None:
                self.log(f"{name} is a state output; setting it after initialisation is ignored",
                         Fmi2Status.warning)
                return
            setattr(self, "_start_" + name, float(value))
        return put

    def _parameter_setter(self, name):
        def put(value):
            if self._snake is not None:
                self.log(f"parameter {name} is fixed after initialisation; new value {value} ignored",
                         Fmi2Status.warning)
                return
            setattr(self, name, float(value))
        return put

    def _calculated_getter(self, name):
        def get():
            s = self._snake
            if s is None:  # Initialization Mode: from the parameters and inputs set so far
                return self._initial_value(name)
            if name == "psi0_ref":
                return s.psi0_ref(min(max(s.s_h, s.gait.s_range[0]), s.gait.s_range[1]))
            if name == "head_z":
                return s.head_z()
            if name == "tail_slip":
                return s.tail_slip()
            if name == "tail_drift":
                return s.tail_shift()[1]
            return s.servo_error()
        return get

    def _initial_value(self, name):
        """Before the robot exists: psi0_ref and head_z of the reference shape (the robot settles
        slightly at initialisation), the other outputs 0."""
        if name not in ("psi0_ref", "head_z"):
            return 0.0
        try:
            core = self._core_module()
            params = self._params(core)
            key = tuple(sorted(vars(params).items()))
            if self._ref_key != key:
                self._ref_gait = core.MultibodySnake(params, self._k)
                self._ref_key = key
            snake = self._ref_gait
            s_h = min(max(self.s_h, snake.gait.s_range[0]), snake.gait.s_range[1])
            if name == "psi0_ref":
                return snake.psi0_ref(s_h)
            pts = snake.gait.head_points(s_h, self._start_psi0)[0]
            return float((0.5 * (pts[1:] + pts[:-1])).mean(axis=0)[2])
        except Exception as exc:  # bad parameters: reported at exitInitializationMode
            self.log(f"{name} not available yet: {exc}", Fmi2Status.warning)
            return 0.0

    def _core_module(self):
        if self._core is None:
            self._core = _load_core(self._resources, self._manifest["build_id"])
        return self._core

    def _params(self, core):
        return core.Params(**{name: getattr(self, name) for name in self._manifest["parameters"]})

    # -- model description: what pythonfmu 0.7 leaves out ------------------------
    def to_xml(self, model_options=dict()) -> Element:
        root = super().to_xml(model_options)
        used = sorted({v.unit for v in self.vars.values() if isinstance(v, _RealWithUnit) and v.unit})
        units = Element("UnitDefinitions")
        for name in used:
            unit = SubElement(units, "Unit", {"name": name})
            SubElement(unit, "BaseUnit", {k: str(v) for k, v in self._manifest["unit_exponents"][name].items()})
        root.insert(list(root).index(root.find("CoSimulation")) + 1, units)
        structure = root.find("ModelStructure")
        for child in list(structure):
            structure.remove(child)
        outputs = SubElement(structure, "Outputs")
        initial = SubElement(structure, "InitialUnknowns")
        for index, var in enumerate(self.vars.values(), start=1):
            if var.causality != Fmi2Causality.output:
                continue
            SubElement(outputs, "Unknown", {"index": str(index), "dependencies": ""})
            if var.initial == Fmi2Initial.calculated:
                SubElement(initial, "Unknown", {"index": str(index)})
        return root

    # -- life cycle ----------------------------------------------------------------
    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self._start = float(start_time)

    def exit_initialization_mode(self):
        # an exception here becomes the failed status of fmi2ExitInitializationMode, its message logged
        core = self._core_module()
        snake = core.MultibodySnake(self._params(core), self._k)
        snake.reset(self.s_h, theta=self._start_theta, psi0=self._start_psi0, dtheta=self._start_dtheta,
                    dpsi0=self._start_dpsi0, t0=self._start)
        self._snake = snake
        self._ref_gait = None

    def do_step(self, current_time, step_size):
        if self._snake is None:
            self.log("doStep called before initialisation", Fmi2Status.error)
            return False
        saved = self._snake.snapshot()
        try:
            self._snake.step(float(self.u), float(self.s_h), float(step_size))
        except self._core.MultibodyError as exc:
            self._snake.restore(saved)
            self.log(f"doStep at t = {current_time}: {exc}; step rejected, state unchanged", Fmi2Status.error)
            return False
        return True

    # -- FMU state -----------------------------------------------------------------
    def _get_fmu_state(self):
        return {"inputs": {"u": self.u, "s_h": self.s_h},
                "snapshot": None if self._snake is None else copy.deepcopy(self._snake.snapshot())}

    def _set_fmu_state(self, state):
        self.u, self.s_h = state["inputs"]["u"], state["inputs"]["s_h"]
        if state["snapshot"] is not None and self._snake is not None:
            self._snake.restore(copy.deepcopy(state["snapshot"]))


for _name in FMI_ENTRY_POINTS:
    setattr(SnakeMultibodyPlantSlave, _name,
            _balance_pythonfmu_exception_cleanup(getattr(SnakeMultibodyPlantSlave, _name)))
del _name
