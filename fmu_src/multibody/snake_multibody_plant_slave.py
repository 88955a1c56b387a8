"""pythonfmu slave of ``SnakeMultibodyPlant.fmu``: the whole snake robot in MuJoCo.

The FMU's ``resources/`` hold the slave script (fmu_src/pythonfmu/slave_script.py),
this file (as ``<script>_impl.py``), its support module (fmu_src/pythonfmu/support.py,
as ``<script>_support.py``; docs/pythonfmu.md), a copy of ``snake_multibody_core.py``
(numpy + mujoco only) and a manifest (k, the variable tables of ``variables.py``, the
parameter table).  The host's Python needs numpy and mujoco.  The first build loaded
in a process provides this module, so nothing here reads files at module level and
everything an instance needs lives on ``self``; the long module and class names keep
apart from other pythonfmu FMUs in the same process (PITFALLS.md).

The FMU's binary is the strict C front fmu_src/pythonfmu/shim/fmi2_shim.c: it
checks the call sequence, value references, causalities, finite parameters
and the doStep time line before anything reaches Python, and keeps the FMU
states.  This slave reports a failure by logging it with Fmi2Status.error and
returning normally; the front turns that into fmi2Error (an exception would
reach pythonfmu, which can only answer fmi2Fatal).

Co-Simulation: ``doStep(t, h)`` advances the robot over [t, t + h] with u and
s_h held, in MuJoCo steps of at most ``timestep`` (0.25 ms; h is split
evenly).  Bad input (s_h outside [k*l0, 2*pi*r_c], non-finite u, a diverging
step) gives fmi2Error with a logged message and leaves the robot as it was.
"""
from __future__ import annotations

import importlib
import importlib.util
import json
import sys
import threading
from pathlib import Path

import mujoco
from pythonfmu import DefaultExperiment, Fmi2Causality, Fmi2Initial, Fmi2Variability
from pythonfmu.enums import Fmi2Status

# this FMU's copy of fmu_src/pythonfmu/support.py, beside this file (fmu_src/pythonfmu/build.py names both)
pythonfmu_support = importlib.import_module(__name__.removesuffix("_impl") + "_support")
RealWithUnit = pythonfmu_support.RealWithUnit

MANIFEST_NAME = "snake_multibody_plant_manifest.json"
CORE_MODULE = "snake_multibody_plant_fmu_core"   # the copy of snake_multibody_core.py in resources/

# Slave methods pythonfmu calls; an exception in any of them becomes fmi2Fatal.
FMI_ENTRY_POINTS = ("setup_experiment", "enter_initialization_mode", "exit_initialization_mode",
                    "do_step", "terminate", "get_real", "set_real", "_get_fmu_state", "_set_fmu_state")

# One lock for every call into the slaves of this process: MuJoCo's warning
# handler (the core installs its own around each step and puts the host's
# back) is process-wide, so two instances stepping in two threads would
# restore each other's.  Kept on the mujoco module, shared by every build.
_LOCK = mujoco.__dict__.setdefault("_snake_multibody_plant_fmu_lock", threading.RLock())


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


def _psi0_ref(snake):
    """This robot's equilibrium roll at the current s_h (clamped to the gait's range)."""
    return snake.psi0_ref(min(max(snake.s_h, snake.gait.s_range[0]), snake.gait.s_range[1]))


# calculated outputs' sources that are not a MultibodySnake method (variables.py)
SOURCES = {"psi0_ref": _psi0_ref}


def _source_function(source: str):
    """snake -> value for a source of variables.CALCULATED_OUTPUTS."""
    if source in SOURCES:
        return SOURCES[source]
    name, _, index = source.partition("[")
    if index:
        i = int(index.rstrip("]"))
        return lambda snake: float(getattr(snake, name)()[i])
    return lambda snake: float(getattr(snake, name)())


def _restore_robot(snake, snapshot):
    """snake.restore(snapshot), and MuJoCo's warning counters back to 0: they count for the
    life of the MjData and the core's divergence check fails a step once any bad-state warning
    was counted, so after one diverged step (undone) every later step failed with "diverged"
    (measured).  MuJoCo only counts them; nothing but that check reads them."""
    snake.restore(snapshot)
    for warning in snake.data.warning:
        warning.number = 0
        warning.lastinfo = 0


# Accessors of the slave's variables: functions of the slave, which register_attribute
# holds weakly (a freed instance must not wait for Python's cyclic collector).
def _state_getter(name, source):
    start = "_start_" + name

    def get(slave):
        s = slave._snake
        return getattr(slave, start) if s is None else getattr(s, source)
    return get


def _state_setter(name):
    def put(slave, value):
        if slave._snake is not None:
            # the FMU's binary rejects this before Python; kept for other front ends
            slave.log(f"{name} is a state output; its start value cannot be set after initialisation",
                      Fmi2Status.error)
            return
        setattr(slave, "_start_" + name, float(value))
    return put


def _parameter_setter(name):
    def put(slave, value):
        if slave._snake is not None:
            slave.log(f"parameter {name} is fixed after initialisation", Fmi2Status.error)
            return
        setattr(slave, name, float(value))
    return put


def _calculated_getter(name, compute):
    def get(slave):
        s = slave._snake
        if s is None:  # Initialization Mode: from the parameters and inputs set so far
            return slave._initial_value(name)
        # computed once per robot state: an importer may read an output more than once per step
        value = slave._calculated.get(name)
        if value is None:
            value = slave._calculated[name] = compute(s)
        return value
    return get


class SnakeMultibodyPlantSlave(pythonfmu_support.PythonFmuSlave):
    """Co-Simulation slave around MultibodySnake (see module docstring)."""

    author = "snake-rolling-fmu"
    version = "0.1.0"
    _STATE_KEYS = {"variables", "start_time", "snapshot"}

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._resources = Path(self.resources)
        with open(self._resources / MANIFEST_NAME, encoding="utf-8") as f:
            self._manifest = json.load(f)
        self.modelName = "SnakeMultibodyPlant"
        self._k = int(self._manifest["k"])
        self._settle_into_host()
        self.description = (
            f"Multibody snake robot (MuJoCo) with passive joint k = {self._k}: the plant of the "
            "simplified passive-joint model's interface on a full robot (servoed yaw/pitch joints, "
            "ground contact with friction). Co-Simulation only; needs numpy and mujoco in "
            "the host's Python.")
        self.default_experiment = DefaultExperiment(start_time=0.0, stop_time=10.0, step_size=1e-3)
        self._core = None
        self._snake = None
        self._snake_parameters = None  # the parameter values the live robot was built from
        self._start = 0.0
        self._ref_gait = None   # kinematics before initialisation (Initialization Mode reads)
        self._ref_key = None
        self._calculated = {}   # calculated outputs of the current robot state (cleared by a step)
        self._parameter_names = list(self._manifest["parameters"])
        self._state_names = [row["name"] for row in self._manifest["state_outputs"]]
        defaults = self._manifest["defaults"]
        initial_inputs = {"u": 0.0, "s_h": self._k * defaults["l0"]}
        for row in self._manifest["inputs"]:
            setattr(self, row["name"], float(initial_inputs.get(row["name"], 0.0)))
            self.register_attribute(RealWithUnit(row["name"], unit=row["unit"], description=row["description"],
                                                 causality=Fmi2Causality.input,
                                                 variability=Fmi2Variability.continuous))
        for row in self._manifest["state_outputs"]:
            setattr(self, "_start_" + row["name"], 0.0)
            self.register_attribute(RealWithUnit(
                row["name"], unit=row["unit"], description=row["description"], causality=Fmi2Causality.output,
                variability=Fmi2Variability.continuous, initial=Fmi2Initial.exact),
                getter=_state_getter(row["name"], row["source"]), setter=_state_setter(row["name"]))
        self._calculators = {row["name"]: _source_function(row["source"]) for row in self._manifest["calculated_outputs"]}
        for row in self._manifest["calculated_outputs"]:
            self.register_attribute(RealWithUnit(
                row["name"], unit=row["unit"], description=row["description"], causality=Fmi2Causality.output,
                variability=Fmi2Variability.continuous, initial=Fmi2Initial.calculated),
                getter=_calculated_getter(row["name"], self._calculators[row["name"]]))
        for name, (default, unit, description) in self._manifest["parameters"].items():
            setattr(self, name, float(default))
            self.register_attribute(RealWithUnit(
                name, unit=unit, description=description, causality=Fmi2Causality.parameter,
                variability=Fmi2Variability.fixed, initial=Fmi2Initial.exact),
                setter=_parameter_setter(name))
        self._vr_of = {var.name: vr for vr, var in self.vars.items()}
        # by value reference, for get_real / set_real
        self._getters = [self.vars[vr].getter for vr in range(len(self.vars))]
        self._setters = [self.vars[vr].setter for vr in range(len(self.vars))]

    # -- variables ---------------------------------------------------------------
    # pythonfmu's get_real / set_real check each reference's type in Python; the FMU's C front
    # has checked references, types and causalities already, so these only call the getters
    # and setters (an importer reads and writes every 1 ms step: setReal + getReal 22 -> 19 us, measured)
    def get_real(self, vrs):
        getters = self._getters
        return [float(getters[vr]()) for vr in vrs]

    def set_real(self, vrs, values):
        setters = self._setters
        for vr, value in zip(vrs, values):
            setters[vr](value)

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
        except (ValueError, ArithmeticError, TypeError) as exc:  # bad parameters: reported at exitInitializationMode
            self.log(f"{name} not available yet: {exc}", Fmi2Status.warning)
            return 0.0

    def _core_module(self):
        if self._core is None:
            self._core = _load_core(self._resources, self._manifest["build_id"])
        return self._core

    def _parameter_values(self) -> dict:
        return {name: getattr(self, name) for name in self._parameter_names}

    def _params(self, core):
        return core.Params(**self._parameter_values())

    # -- life cycle ----------------------------------------------------------------
    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self._start = float(start_time)

    def _build_robot(self):
        """The robot from the parameters and start values set so far (raises MultibodyError)."""
        core = self._core_module()
        snake = core.MultibodySnake(self._params(core), self._k)
        snake.reset(self.s_h, **{name: getattr(self, "_start_" + name) for name in self._state_names},
                    t0=self._start)
        return snake

    def exit_initialization_mode(self):
        # a failure is logged as an error naming the parameter: the FMU's binary returns
        # fmi2Error and enters the error state
        try:
            snake = self._build_robot()
        except (ValueError, ArithmeticError, TypeError) as exc:
            self.log(f"fmi2ExitInitializationMode: {exc}", Fmi2Status.error)
            return
        self._snake, self._snake_parameters = snake, self._parameter_values()
        self._calculated = {}
        self._ref_gait = self._ref_key = None

    def do_step(self, current_time, step_size):
        # sequence, time line and step size are checked by the FMU's binary
        if self._snake is None:
            self.log("doStep called before initialisation", Fmi2Status.error)
            return False
        snake = self._snake
        saved = snake.snapshot()
        try:
            snake.step(float(self.u), float(self.s_h), float(step_size))
        except self._core.MultibodyError as exc:
            # Bad input is refused before MuJoCo steps: nothing to undo, every output as it was.
            # A diverged step is undone; the restore's mj_forward then brings MuJoCo's body
            # positions to the state's end (after a step they are those of its start), so the
            # calculated outputs (head_z, ...) are recomputed from the same state (~1e-4 m apart).
            if snake.data.time != saved.extra["d_time"]:
                _restore_robot(snake, saved)
                self._calculated = {}
            self.log(f"doStep at t = {current_time}: {exc}; step rejected, state unchanged", Fmi2Status.error)
            return False
        self._calculated = {}
        return True

    # -- FMU state: plain data (pythonfmu serialises it as JSON, floats exactly) -----
    def _get_fmu_state(self):
        variables = {"u": self.u, "s_h": self.s_h, **self._parameter_values(),
                     **{"_start_" + name: getattr(self, "_start_" + name) for name in self._state_names}}
        snapshot = None
        if self._snake is not None:
            s = self._snake.snapshot()
            snapshot = {"arrays": {name: getattr(s, name).tolist()
                                   for name in ("qpos", "qvel", "act", "ctrl", "qacc_warmstart")},
                        "psi0": s.psi0, "dpsi0": s.dpsi0, "time": s.time,
                        "extra": {key: value.tolist() if hasattr(value, "tolist") else value
                                  for key, value in s.extra.items()},
                        # as read now: after a step MuJoCo's body positions are those of the step's
                        # start, after the restore's mj_forward those of its end, so head_z & co.
                        # would differ from what was read when the state was saved
                        "calculated": {name: self.vars[self._vr_of[name]].getter() for name in self._calculators},
                        "parameters": dict(self._snake_parameters)}
        return {"variables": variables, "start_time": self._start, "snapshot": snapshot}

    def _fmu_state_problem(self, state):
        if (not isinstance(state, dict) or set(state) != self._STATE_KEYS
                or not isinstance(state["variables"], dict)):
            return "not an FMU state of this plant"
        return None

    def _restore(self, state):
        import numpy as np
        expected = {"u", "s_h", *self._parameter_names, *("_start_" + n for n in self._state_names)}
        if set(state["variables"]) != expected:
            raise KeyError("the state's variables are not this FMU's")
        for name, value in state["variables"].items():
            setattr(self, name, float(value))
        self._start = float(state["start_time"])
        self._calculated = {}
        saved = state["snapshot"]
        if saved is None:  # saved before initialisation
            self._snake = self._snake_parameters = None
            return
        for name, value in saved["parameters"].items():
            setattr(self, name, float(value))
        if self._snake is None or saved["parameters"] != self._snake_parameters:
            # saved by a robot with other parameters (or this instance has none yet): build that
            # robot (its lock servo and gait table are set up by reset), then overwrite its state
            self._snake, self._snake_parameters = self._build_robot(), self._parameter_values()
        core = self._core_module()
        extra = dict(saved["extra"])
        extra["tail_start"] = np.array(extra["tail_start"], dtype=float)
        arrays = {name: np.array(value, dtype=float) for name, value in saved["arrays"].items()}
        _restore_robot(self._snake, core.Snapshot(**arrays, psi0=float(saved["psi0"]), dpsi0=float(saved["dpsi0"]),
                                                  time=float(saved["time"]), extra=extra))
        if set(saved["calculated"]) != set(self._calculators):
            raise KeyError("the state's outputs are not this FMU's")
        self._calculated = {name: float(value) for name, value in saved["calculated"].items()}


pythonfmu_support.serialize_entry_points(SnakeMultibodyPlantSlave, FMI_ENTRY_POINTS, _LOCK)
SLAVE_CLASS = SnakeMultibodyPlantSlave  # what the slave script binds
