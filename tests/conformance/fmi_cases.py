"""FMI 2.0 abuse cases run against any FMU, and the worker process that runs them.

``python -m tests.conformance.fmi_cases PROFILE FMU CASE_ID ...`` (from the
repository root) runs the named cases, one fresh instance each, in this
process and prints one ``RESULT {json}`` line per case as soon as it is done,
then ``ALL DONE``.  tests/test_fmi_conformance.py starts it per FMU: a case
that kills the process is the first one without a result (re-run alone there
to name it), and a crash after ``ALL DONE`` is a crash at process exit.

The FMU is called through ctypes directly (not fmpy's wrappers, which raise
on a bad status and do not bind the functions of the other interface), so
every case sees the raw fmi2Status.  Expectations follow FMI 2.0 (section
2.1.3 for statuses, 3.2.3 and 4.2.4 for the call-sequence tables) and the
project's contract (PITFALLS.md, the issues): an illegal call or argument
gives fmi2Error with a logged message and changes nothing; fmi2Fatal is
never acceptable for a usable instance; no non-finite output leaves with
fmi2OK.
"""
from __future__ import annotations

import ctypes
import json
import math
import os
import sys
import threading
import traceback
from ctypes import POINTER, byref, c_char, c_char_p, c_double, c_int, c_size_t, c_uint, c_void_p
from dataclasses import dataclass, field

OK, WARNING, DISCARD, ERROR, FATAL = 0, 1, 2, 3, 4
STATUS = {0: "OK", 1: "Warning", 2: "Discard", 3: "Error", 4: "Fatal", 5: "Pending"}
ME, CS = 0, 1

# ---------------------------------------------------------------------------
# profiles: what a case needs to know about one FMU
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Profile:
    """An FMU under test, seen through one interface."""
    name: str
    interface: int                 # ME or CS
    nominal_inputs: dict           # inputs set before every run
    step: float                    # communication step (CS) / time step (ME)
    bad_parameters: tuple          # (name, value): must be rejected at set or at exitInitializationMode
    error_recipe: tuple            # (name, value) making fmi2ExitInitializationMode fail -> Error state
    maxima: tuple = ()             # (name, maximum): value maximum + 1 rejected naming the maximum
    other_interface_exists: bool = False  # an ME+CS FMU: instantiating the other type is legal
    volatile_outputs: tuple = ()   # outputs that differ between identical runs (CPU time)
    init_output_equals: tuple = () # (output, parameter): equal in Initialization Mode at t = 0
    setup_parameters: tuple = ()   # (name, value) set right after fmi2EnterInitializationMode, every run
    leak_cycles: tuple = ()        # (warm-up, measured) lifecycle cycles, if not the suite's defaults


_ROBOT_BAD = (("r0", -0.05), ("m0", 0.0), ("l0", -0.07), ("h_c", -0.3), ("n_links", 0.0))

PLANT_BAD = _ROBOT_BAD + (("damping", -1.0), ("friction", -1.0), ("cs_max_step", 0.0),
                          ("s_h", 0.1), ("s_h", 2.0))
CONTROLLER_BAD = _ROBOT_BAD + (
    ("q_theta", -1.0), ("r", 0.0), ("n_horizon", 0), ("kmax", 0), ("zeta", 0.0), ("horizon", -1.0),
    ("t_end", -1.0), ("s_h_end", 2.0), ("mode", 2), ("u_max", -1.0), ("alpha", -1.0),
    ("terminal_weight", -1.0))

PROFILES = {
    "plant-cs": Profile("plant-cs", CS, {"u": 0.0, "s_h": 0.5}, 0.01, PLANT_BAD, ("s_h", 0.1),
                        other_interface_exists=True),
    "plant-me": Profile("plant-me", ME, {"u": 0.0, "s_h": 0.5}, 0.01, PLANT_BAD, ("s_h", 0.1),
                        other_interface_exists=True),
    "pythonfmu-controller": Profile(
        "pythonfmu-controller", CS, {"theta": 0.0, "psi0": 0.0, "dtheta": 0.0, "dpsi0": 0.0}, 0.01,
        CONTROLLER_BAD, ("q_theta", -1.0), maxima=(("n_horizon", 40), ("kmax", 20)),
        volatile_outputs=("solve_time",), init_output_equals=(("s_h", "s_h_start"),)),
}
# The native controller FMU has the same variables (controller/fmu/variables.py).
PROFILES["native-controller"] = Profile(
    "native-controller", CS, dict(PROFILES["pythonfmu-controller"].nominal_inputs), 0.01, CONTROLLER_BAD,
    ("q_theta", -1.0), volatile_outputs=("solve_time",), init_output_equals=(("s_h", "s_h_start"),))

# The MuJoCo multibody plant (pythonfmu behind the shared C front).  Each run
# settles for 0.05 s instead of 0.5 s (settle_time; the robot is placed in the
# gait shape either way): initialisation ~0.1 s instead of ~0.2 s.  Leak
# check: 10 + 30 cycles instead of 60 + 100 (0.1-0.2 s each), so it
# sees a leak above ~5 kB/cycle only as the 1 MB one-off allowance (30 kB/cycle);
# FMI_CONFORMANCE_LEAK_CYCLES overrides it as for the others.
MULTIBODY_BAD = _ROBOT_BAD + (("damping", -1.0), ("friction", -1.0), ("floor_friction", -0.5),
                              ("servo_kp", 0.0), ("timestep", 0.0), ("timestep", 0.1),
                              ("passive_locked", 0.5), ("s_h", 0.1), ("s_h", 2.0))
PROFILES["multibody-plant"] = Profile(
    "multibody-plant", CS, {"u": 0.0, "s_h": 0.4}, 1e-3, MULTIBODY_BAD, ("s_h", 0.1),
    setup_parameters=(("settle_time", 0.05),), leak_cycles=(10, 30))

# ---------------------------------------------------------------------------
# raw FMI binding
# ---------------------------------------------------------------------------
LOGGER = ctypes.CFUNCTYPE(None, c_void_p, c_char_p, c_int, c_char_p, c_char_p)
ALLOCATE = ctypes.CFUNCTYPE(c_void_p, c_size_t, c_size_t)
FREE = ctypes.CFUNCTYPE(None, c_void_p)
STEP_FINISHED = ctypes.CFUNCTYPE(None, c_void_p, c_int)


class Callbacks(ctypes.Structure):
    _fields_ = [("logger", LOGGER), ("allocateMemory", ALLOCATE), ("freeMemory", FREE),
                ("stepFinished", c_void_p), ("componentEnvironment", c_void_p)]


class EventInfo(ctypes.Structure):
    _fields_ = [("newDiscreteStatesNeeded", c_int), ("terminateSimulation", c_int),
                ("nominalsOfContinuousStatesChanged", c_int), ("valuesOfContinuousStatesChanged", c_int),
                ("nextEventTimeDefined", c_int), ("nextEventTime", c_double)]


_libc = ctypes.CDLL(None)
_libc.calloc.restype, _libc.calloc.argtypes = c_void_p, [c_size_t, c_size_t]
_libc.free.argtypes = [c_void_p]

C = c_void_p
SIGNATURES = {
    "fmi2Instantiate": ([c_char_p, c_int, c_char_p, c_char_p, POINTER(Callbacks), c_int, c_int], c_void_p),
    "fmi2FreeInstance": ([C], None),
    "fmi2SetDebugLogging": ([C, c_int, c_size_t, POINTER(c_char_p)], c_int),
    "fmi2SetupExperiment": ([C, c_int, c_double, c_double, c_int, c_double], c_int),
    "fmi2EnterInitializationMode": ([C], c_int),
    "fmi2ExitInitializationMode": ([C], c_int),
    "fmi2Terminate": ([C], c_int),
    "fmi2Reset": ([C], c_int),
    "fmi2GetReal": ([C, POINTER(c_uint), c_size_t, POINTER(c_double)], c_int),
    "fmi2GetInteger": ([C, POINTER(c_uint), c_size_t, POINTER(c_int)], c_int),
    "fmi2GetBoolean": ([C, POINTER(c_uint), c_size_t, POINTER(c_int)], c_int),
    "fmi2GetString": ([C, POINTER(c_uint), c_size_t, POINTER(c_char_p)], c_int),
    "fmi2SetReal": ([C, POINTER(c_uint), c_size_t, POINTER(c_double)], c_int),
    "fmi2SetInteger": ([C, POINTER(c_uint), c_size_t, POINTER(c_int)], c_int),
    "fmi2SetBoolean": ([C, POINTER(c_uint), c_size_t, POINTER(c_int)], c_int),
    "fmi2SetString": ([C, POINTER(c_uint), c_size_t, POINTER(c_char_p)], c_int),
    "fmi2GetFMUstate": ([C, POINTER(c_void_p)], c_int),
    "fmi2SetFMUstate": ([C, c_void_p], c_int),
    "fmi2FreeFMUstate": ([C, POINTER(c_void_p)], c_int),
    "fmi2SerializedFMUstateSize": ([C, c_void_p, POINTER(c_size_t)], c_int),
    "fmi2SerializeFMUstate": ([C, c_void_p, POINTER(c_char), c_size_t], c_int),
    "fmi2DeSerializeFMUstate": ([C, POINTER(c_char), c_size_t, POINTER(c_void_p)], c_int),
    "fmi2DoStep": ([C, c_double, c_double, c_int], c_int),
    "fmi2CancelStep": ([C], c_int),
    "fmi2GetRealStatus": ([C, c_int, POINTER(c_double)], c_int),
    "fmi2EnterEventMode": ([C], c_int),
    "fmi2NewDiscreteStates": ([C, POINTER(EventInfo)], c_int),
    "fmi2EnterContinuousTimeMode": ([C], c_int),
    "fmi2CompletedIntegratorStep": ([C, c_int, POINTER(c_int), POINTER(c_int)], c_int),
    "fmi2SetTime": ([C, c_double], c_int),
    "fmi2SetContinuousStates": ([C, POINTER(c_double), c_size_t], c_int),
    "fmi2GetDerivatives": ([C, POINTER(c_double), c_size_t], c_int),
    "fmi2GetEventIndicators": ([C, POINTER(c_double), c_size_t], c_int),
    "fmi2GetContinuousStates": ([C, POINTER(c_double), c_size_t], c_int),
    "fmi2GetNominalsOfContinuousStates": ([C, POINTER(c_double), c_size_t], c_int),
}


def _uint_array(values):
    return (c_uint * max(1, len(values)))(*values)


class Fmu:
    """The unzipped FMU: its library, model description and a way to make instances."""

    def __init__(self, unzip_dir: str, profile: Profile):
        from fmpy import read_model_description
        self.unzip_dir = unzip_dir
        self.profile = profile
        self.md = read_model_description(unzip_dir)
        kind = self.md.coSimulation if profile.interface == CS else self.md.modelExchange
        assert kind is not None, f"{profile.name}: the FMU has no such interface"
        self.identifier = kind.modelIdentifier
        self.lib = ctypes.CDLL(os.path.join(unzip_dir, "binaries", "linux64", self.identifier + ".so"))
        self.functions = {}
        for name, (argtypes, restype) in SIGNATURES.items():
            try:
                function = getattr(self.lib, name)
            except AttributeError:
                continue  # e.g. the ME functions of a CS-only FMU
            function.argtypes, function.restype = argtypes, restype
            self.functions[name] = function
        self.variables = {v.name: v for v in self.md.modelVariables}
        self.n_states = self.md.numberOfContinuousStates if profile.interface == ME else 0
        self.n_indicators = self.md.numberOfEventIndicators if profile.interface == ME else 0

    def resource_uri(self) -> bytes:
        return ("file://" + os.path.join(self.unzip_dir, "resources")).encode()

    def instance(self, **kwargs) -> "Instance":
        return Instance(self, **kwargs)


class Instance:
    """One instance; ``messages`` collects (status, category, text) of everything logged."""

    def __init__(self, fmu: Fmu, name="conformance", guid=None, fmu_type=None, logging_on=False,
                 expect_null=False):
        self.fmu = fmu
        self.messages: list[tuple[int, str, str]] = []
        self.callbacks = Callbacks(LOGGER(self._log), ALLOCATE(_libc.calloc), FREE(_libc.free), None, None)
        self.component = fmu.functions["fmi2Instantiate"](
            name.encode(), fmu.profile.interface if fmu_type is None else fmu_type,
            (fmu.md.guid if guid is None else guid).encode(), fmu.resource_uri(),
            byref(self.callbacks), 0, 1 if logging_on else 0)
        if not expect_null:
            assert self.component, f"fmi2Instantiate returned NULL: {self.log_text()}"
        self.time = 0.0

    def _log(self, env, name, status, category, message):
        self.messages.append((status, (category or b"").decode(), (message or b"").decode("utf-8", "replace")))

    def log_text(self) -> str:
        return " | ".join(f"[{STATUS.get(s, s)}:{c}] {m}" for s, c, m in self.messages[-8:])

    def call(self, function: str, *args) -> int:
        return self.fmu.functions[function](self.component, *args)

    def free(self):
        if self.component:
            self.fmu.functions["fmi2FreeInstance"](self.component)
            self.component = None

    # -- values ---------------------------------------------------------------
    def vr(self, name) -> int:
        return self.fmu.variables[name].valueReference

    def set_real(self, **values) -> int:
        vrs = [self.vr(n) for n in values]
        return self.call("fmi2SetReal", _uint_array(vrs), len(vrs), (c_double * len(vrs))(*values.values()))

    def set_integer(self, **values) -> int:
        vrs = [self.vr(n) for n in values]
        return self.call("fmi2SetInteger", _uint_array(vrs), len(vrs), (c_int * len(vrs))(*values.values()))

    def set_value(self, name, value) -> int:
        if self.fmu.variables[name].type == "Integer":
            if not (isinstance(value, int) or float(value).is_integer()):
                return ERROR  # not representable: counts as rejected
            return self.set_integer(**{name: int(value)})
        return self.set_real(**{name: float(value)})

    def get_real(self, *names):
        vrs = [self.vr(n) for n in names]
        out = (c_double * len(vrs))()
        status = self.call("fmi2GetReal", _uint_array(vrs), len(vrs), out)
        return status, list(out)

    def real_outputs(self, reproducible=False):
        """Every Real output; reproducible: without those that differ between identical runs."""
        names = [v.name for v in self.fmu.md.modelVariables if v.causality == "output" and v.type == "Real"
                 and not (reproducible and v.name in self.fmu.profile.volatile_outputs)]
        status, values = self.get_real(*names)
        return status, dict(zip(names, values))

    # -- life cycle -----------------------------------------------------------
    def setup(self, start=0.0) -> int:
        self.time = start
        return self.call("fmi2SetupExperiment", 0, 0.0, start, 0, 0.0)

    def enter_init(self, start=0.0):
        expect(self.setup(start), OK, "fmi2SetupExperiment", self)
        expect(self.call("fmi2EnterInitializationMode"), OK, "fmi2EnterInitializationMode", self)
        for name, value in self.fmu.profile.setup_parameters:
            expect(self.set_value(name, value), OK, f"setting {name}", self)
        for name, value in self.fmu.profile.nominal_inputs.items():
            expect(self.set_value(name, value), OK, f"setting {name}", self)

    def initialize(self, start=0.0):
        self.enter_init(start)
        expect(self.call("fmi2ExitInitializationMode"), OK, "fmi2ExitInitializationMode", self)
        if self.fmu.profile.interface == ME:  # ready to integrate
            self.new_discrete_states()
            self.enter_continuous()

    def new_discrete_states(self):
        info = EventInfo(1)
        while info.newDiscreteStatesNeeded:
            expect(self.call("fmi2NewDiscreteStates", byref(info)), OK, "fmi2NewDiscreteStates", self)

    def enter_continuous(self):
        expect(self.call("fmi2EnterContinuousTimeMode"), OK, "fmi2EnterContinuousTimeMode", self)

    def do_step(self, h=None) -> int:
        h = self.fmu.profile.step if h is None else h
        status = self.call("fmi2DoStep", self.time, h, 1)
        if status <= WARNING:
            self.time += h
        return status

    def advance(self, h=None) -> int:
        """One step: doStep (CS), or set time + derivatives + completedIntegratorStep (ME)."""
        if self.fmu.profile.interface == CS:
            return self.do_step(h)
        h = self.fmu.profile.step if h is None else h
        n = self.fmu.n_states
        x, dx = (c_double * n)(), (c_double * n)()
        for function, args in (("fmi2GetContinuousStates", (x, n)), ("fmi2GetDerivatives", (dx, n))):
            status = self.call(function, *args)
            if status > WARNING:
                return status
        status = self.call("fmi2SetTime", self.time + h)
        if status > WARNING:
            return status
        new_x = (c_double * n)(*[a + h * b for a, b in zip(x, dx)])
        status = self.call("fmi2SetContinuousStates", new_x, n)
        if status > WARNING:
            return status
        enter, terminate = c_int(0), c_int(0)
        status = self.call("fmi2CompletedIntegratorStep", 1, byref(enter), byref(terminate))
        if status <= WARNING:
            self.time += h
        return status

    # -- FMU state --------------------------------------------------------------
    def get_state(self):
        state = c_void_p()
        expect(self.call("fmi2GetFMUstate", byref(state)), OK, "fmi2GetFMUstate", self)
        return state

    def serialize(self, state) -> bytes:
        size = c_size_t()
        expect(self.call("fmi2SerializedFMUstateSize", state, byref(size)), OK, "fmi2SerializedFMUstateSize", self)
        buffer = (c_char * size.value)()
        expect(self.call("fmi2SerializeFMUstate", state, buffer, size.value), OK, "fmi2SerializeFMUstate", self)
        return bytes(buffer)

    def deserialize(self, data: bytes):
        state = c_void_p()
        buffer = (c_char * max(1, len(data))).from_buffer_copy(data or b"\0")
        return self.call("fmi2DeSerializeFMUstate", buffer, len(data), byref(state)), state


class CaseFailure(AssertionError):
    pass


def expect(status, allowed, what, inst: Instance | None = None):
    """status must be `allowed` (an int, or a set of ints)."""
    allowed_set = {allowed} if isinstance(allowed, int) else set(allowed)
    if status not in allowed_set:
        names = "/".join(STATUS[s] for s in sorted(allowed_set))
        log = f"; log: {inst.log_text()}" if inst is not None else ""
        raise CaseFailure(f"{what}: got {STATUS.get(status, status)}, expected {names}{log}")


def expect_error_logged(inst: Instance, since: int, what: str, status=ERROR):
    """A rejected call must say why: a message with at least the call's status."""
    if not any(s >= status for s, _, _ in inst.messages[since:]):
        raise CaseFailure(f"{what}: returned {STATUS[status]} but logged no message of that status "
                          f"(log: {inst.log_text()})")


def rejected(inst: Instance, what: str, call, *args):
    """call(*args) must give fmi2Error with a logged error."""
    since = len(inst.messages)
    status = call(*args)
    expect(status, ERROR, what, inst)
    expect_error_logged(inst, since, what)


# ---------------------------------------------------------------------------
# call-sequence tables (FMI 2.0 sections 3.2.3 and 4.2.4)
# ---------------------------------------------------------------------------
# States reachable without asynchronous stepping; ERROR via the profile's error_recipe.
CS_STATES = ("Instantiated", "InitializationMode", "StepComplete", "Terminated", "Error")
ME_STATES = ("Instantiated", "InitializationMode", "EventMode", "ContinuousTimeMode", "Terminated", "Error")
ALL = frozenset(CS_STATES + ME_STATES)

# function -> states where FMI 2.0 allows it (SKIPPED_PAIRS are not tested).
CS_TABLE = {
    "fmi2SetupExperiment": {"Instantiated"},
    "fmi2EnterInitializationMode": {"Instantiated"},
    "fmi2ExitInitializationMode": {"InitializationMode"},
    "fmi2DoStep": {"StepComplete"},
    "fmi2Terminate": {"StepComplete"},
    "fmi2Reset": set(CS_STATES),
    "fmi2GetReal": {"InitializationMode", "StepComplete", "Terminated", "Error"},
    "setInput": {"Instantiated", "InitializationMode", "StepComplete"},
    "setParameter": {"Instantiated", "InitializationMode"},
    "fmi2GetFMUstate": {"Instantiated", "InitializationMode", "StepComplete", "Terminated"},
    "fmi2SetDebugLogging": set(CS_STATES),
    "fmi2CancelStep": set(),  # only while a doStep is pending, which never happens here
    # Model Exchange functions on a Co-Simulation instance: never
    "fmi2NewDiscreteStates": set(), "fmi2EnterContinuousTimeMode": set(), "fmi2SetTime": set(),
}
ME_TABLE = {
    "fmi2SetupExperiment": {"Instantiated"},
    "fmi2EnterInitializationMode": {"Instantiated"},
    "fmi2ExitInitializationMode": {"InitializationMode"},
    "fmi2EnterEventMode": {"ContinuousTimeMode"},
    "fmi2NewDiscreteStates": {"EventMode"},
    "fmi2EnterContinuousTimeMode": {"EventMode"},
    "fmi2CompletedIntegratorStep": {"ContinuousTimeMode"},
    "fmi2SetTime": {"EventMode", "ContinuousTimeMode"},
    "fmi2SetContinuousStates": {"ContinuousTimeMode"},
    "fmi2GetDerivatives": {"InitializationMode", "EventMode", "ContinuousTimeMode", "Terminated", "Error"},
    "fmi2GetContinuousStates": {"InitializationMode", "EventMode", "ContinuousTimeMode", "Terminated", "Error"},
    "fmi2Terminate": {"EventMode", "ContinuousTimeMode"},
    "fmi2Reset": set(ME_STATES),
    "fmi2GetReal": {"InitializationMode", "EventMode", "ContinuousTimeMode", "Terminated", "Error"},
    "setInput": {"Instantiated", "InitializationMode", "EventMode", "ContinuousTimeMode"},
    "setParameter": {"Instantiated", "InitializationMode"},
    "fmi2GetFMUstate": {"Instantiated", "InitializationMode", "EventMode", "ContinuousTimeMode", "Terminated"},
    "fmi2SetDebugLogging": set(ME_STATES),
    "fmi2DoStep": set(),  # Co-Simulation function on a Model Exchange instance
}
# Pairs whose legality readings of FMI 2.0 differ (the FMU SDK's state masks
# allow them, the standard's tables are read otherwise by others): not tested.
SKIPPED_PAIRS = {("fmi2EnterEventMode", "EventMode"), ("fmi2GetFMUstate", "Error"),
                 ("fmi2SetTime", "Instantiated"), ("fmi2SetContinuousStates", "EventMode"),
                 ("fmi2GetDerivatives", "InitializationMode")}


def _first(fmu: Fmu, causality: str, type_="Real"):
    for v in fmu.md.modelVariables:
        if v.causality == causality and v.type == type_:
            return v
    raise CaseFailure(f"no {type_} {causality}")


def reach(fmu: Fmu, state: str) -> Instance:
    inst = fmu.instance()
    if state == "Instantiated":
        return inst
    if state == "Error":
        inst.enter_init()
        name, value = fmu.profile.error_recipe
        expect(inst.set_value(name, value), OK, f"setting {name} = {value} for the error state", inst)
        expect(inst.call("fmi2ExitInitializationMode"), ERROR, "exitInitializationMode (error recipe)", inst)
        return inst
    inst.enter_init()
    if state == "InitializationMode":
        return inst
    expect(inst.call("fmi2ExitInitializationMode"), OK, "fmi2ExitInitializationMode", inst)
    if fmu.profile.interface == ME:
        inst.new_discrete_states()
        if state in ("ContinuousTimeMode", "Terminated"):
            inst.enter_continuous()
    if state == "Terminated":
        expect(inst.call("fmi2Terminate"), OK, "fmi2Terminate", inst)
    return inst


def sequence_call(inst: Instance, function: str) -> int:
    fmu = inst.fmu
    n = max(1, fmu.n_states)
    if function == "fmi2SetupExperiment":
        return inst.call(function, 0, 0.0, inst.time, 0, 0.0)
    if function == "fmi2DoStep":
        return inst.call(function, inst.time, fmu.profile.step, 1)
    if function == "fmi2GetReal":
        return inst.get_real(_first(fmu, "output").name)[0]
    if function == "setInput":
        name = next(iter(fmu.profile.nominal_inputs))
        return inst.set_value(name, fmu.profile.nominal_inputs[name])
    if function == "setParameter":
        var = _first(fmu, "parameter")
        return inst.set_real(**{var.name: float(var.start)})
    if function == "fmi2GetFMUstate":
        state = c_void_p()
        status = inst.call(function, byref(state))
        if state:
            inst.call("fmi2FreeFMUstate", byref(state))
        return status
    if function == "fmi2SetDebugLogging":
        return inst.call(function, 0, 0, None)
    if function == "fmi2NewDiscreteStates":
        return inst.call(function, byref(EventInfo()))
    if function == "fmi2CompletedIntegratorStep":
        return inst.call(function, 1, byref(c_int()), byref(c_int()))
    if function == "fmi2SetTime":
        return inst.call(function, inst.time)
    if function in ("fmi2SetContinuousStates", "fmi2GetDerivatives", "fmi2GetContinuousStates"):
        values = (c_double * n)()
        if function == "fmi2SetContinuousStates":
            inst.call("fmi2GetContinuousStates", values, fmu.n_states)
        return inst.call(function, values, fmu.n_states)
    if function not in fmu.functions:
        raise CaseFailure(f"{function} is not exported")
    return inst.call(function)


def still_in(inst: Instance, state: str):
    """After a rejected call the instance must be where it was: one call legal there succeeds."""
    probe = {"Instantiated": "fmi2SetupExperiment", "InitializationMode": "fmi2ExitInitializationMode",
             "StepComplete": "fmi2DoStep", "EventMode": "fmi2EnterContinuousTimeMode",
             "ContinuousTimeMode": "fmi2CompletedIntegratorStep", "Terminated": "fmi2GetReal",
             "Error": "fmi2Reset"}[state]
    expect(sequence_call(inst, probe), OK, f"{probe} after the rejected call (still {state}?)", inst)
    if state == "Terminated":  # and nothing restarted it
        expect(sequence_call(inst, "fmi2Terminate"), ERROR, "fmi2Terminate again after the rejected call", inst)


def sequence_case(fmu: Fmu, function: str, state: str):
    inst = reach(fmu, state)
    try:
        legal = state in (CS_TABLE if fmu.profile.interface == CS else ME_TABLE)[function]
        if function not in ("setInput", "setParameter") and function not in fmu.functions:
            if legal:
                raise CaseFailure(f"{function} is not exported")
            return  # not exported: an importer cannot call it at all
        since = len(inst.messages)
        status = sequence_call(inst, function)
        if legal:
            expect(status, {OK, WARNING}, f"{function} in {state} (legal)", inst)
        else:
            expect(status, ERROR, f"{function} in {state} (illegal)", inst)
            expect_error_logged(inst, since, f"{function} in {state}")
            still_in(inst, state)
    finally:
        inst.free()


def sequence_case_ids(profile: Profile):
    table, states = (CS_TABLE, CS_STATES) if profile.interface == CS else (ME_TABLE, ME_STATES)
    return [f"sequence:{function}@{state}" for function in table for state in states
            if (function, state) not in SKIPPED_PAIRS]


# ---------------------------------------------------------------------------
# the other cases
# ---------------------------------------------------------------------------
BAD_INPUTS = (math.nan, math.inf, -math.inf, 1e300, -1e300)


def _all_finite(values):
    return all(math.isfinite(v) for v in values)


def case_bad_input(fmu: Fmu, name: str, value: float):
    """A non-finite or huge input: rejected at set, or the step is not OK, or
    it is OK with finite outputs; with a message when not OK; then the next
    sample with the nominal input works (no lasting damage).  Logging on: a
    warning (unlike an error) is only logged to an instance that asked for it."""
    inst = fmu.instance(logging_on=True)
    try:
        inst.initialize()
        expect(inst.advance(), OK, "first step", inst)
        _, before = inst.real_outputs()
        since = len(inst.messages)
        status = inst.set_value(name, value)
        if status == ERROR:
            expect_error_logged(inst, since, f"fmi2SetReal {name} = {value}")
        else:
            expect(status, OK, f"fmi2SetReal {name} = {value}", inst)
            if fmu.profile.interface == CS:
                status = inst.advance()
                # fmi2Warning: a step that is taken but flagged (the controllers declare the
                # loss of control for theta = +-1e300), with a warning logged and finite outputs
                expect(status, {OK, WARNING, DISCARD, ERROR}, f"doStep with {name} = {value}", inst)
                _, after = inst.real_outputs()
                if status in (OK, WARNING):
                    if not _all_finite(after.values()):
                        raise CaseFailure(f"doStep with {name} = {value} gave fmi2{STATUS[status]} and "
                                          f"outputs {after}")
                    if status == WARNING:
                        expect_error_logged(inst, since, f"doStep with {name} = {value}", status)
                else:
                    expect_error_logged(inst, since, f"doStep with {name} = {value}", status)
                    if after.get("u") is not None and after["u"] != before["u"]:
                        raise CaseFailure(f"rejected step changed u: {before['u']} -> {after['u']}")
            else:
                n = fmu.n_states
                dx = (c_double * n)()
                status = inst.call("fmi2GetDerivatives", dx, n)
                expect(status, {OK, ERROR}, f"fmi2GetDerivatives with {name} = {value}", inst)
                if status == OK and not _all_finite(dx):
                    raise CaseFailure(f"fmi2GetDerivatives with {name} = {value}: OK and {list(dx)}")
                if status == ERROR:
                    expect_error_logged(inst, since, f"fmi2GetDerivatives with {name} = {value}")
                    return  # the ME instance is in the error state now
        if status in (OK, WARNING, DISCARD) or (status == ERROR and fmu.profile.interface == CS):
            expect(inst.set_value(name, fmu.profile.nominal_inputs[name]), {OK, ERROR}, "restoring the input", inst)
            recovered = inst.advance()
            if status == ERROR and recovered == ERROR:
                return  # an FMU may enter its error state after fmi2Error
            expect(recovered, OK, f"next step after {name} = {value}", inst)
            st, outs = inst.real_outputs()
            if not _all_finite(outs.values()):
                raise CaseFailure(f"outputs after recovery not finite: {outs}")
    finally:
        inst.free()


def case_bad_parameter(fmu: Fmu, name: str, value):
    """Rejected (fmi2Error, never Fatal) at set or at exitInitializationMode,
    naming the parameter; afterwards fmi2Reset gives a usable instance."""
    inst = fmu.instance()
    try:
        inst.enter_init()
        since = len(inst.messages)
        status = inst.set_value(name, value)
        if status == OK:
            status = inst.call("fmi2ExitInitializationMode")
            expect(status, ERROR, f"exitInitializationMode with {name} = {value}", inst)
        else:
            expect(status, ERROR, f"setting {name} = {value}", inst)
        text = " ".join(m for _, _, m in inst.messages[since:])
        if name not in text:
            raise CaseFailure(f"{name} = {value} rejected without naming {name}: {inst.log_text()}")
        expect(inst.call("fmi2Reset"), OK, "fmi2Reset after the rejection", inst)
        inst.initialize()
        expect(inst.advance(), OK, "a step after reset and a good initialisation", inst)
    finally:
        inst.free()


def case_nan_parameters(fmu: Fmu):
    """Every Real parameter set to NaN, one at a time: rejected naming it."""
    for var in fmu.md.modelVariables:
        if var.causality == "parameter" and var.type == "Real":
            case_bad_parameter(fmu, var.name, math.nan)


def case_maximum(fmu: Fmu, name: str, maximum: int):
    inst = fmu.instance()
    try:
        inst.enter_init()
        if "mode" in fmu.variables:
            expect(inst.set_integer(mode=1), OK, "mode = 1", inst)
        since = len(inst.messages)
        status = inst.set_value(name, maximum + 1)
        if status == OK:
            status = inst.call("fmi2ExitInitializationMode")
        expect(status, ERROR, f"{name} = {maximum + 1} (maximum {maximum})", inst)
        text = " ".join(m for _, _, m in inst.messages[since:])
        if name not in text or str(maximum) not in text:
            raise CaseFailure(f"message does not name {name} and its maximum {maximum}: {inst.log_text()}")
    finally:
        inst.free()


BAD_STEPS = {
    "h=0": lambda t, h: (t, 0.0), "h<0": lambda t, h: (t, -h), "h=nan": lambda t, h: (t, math.nan),
    "h=inf": lambda t, h: (t, math.inf), "t=nan": lambda t, h: (math.nan, h),
    "gap": lambda t, h: (t + 5 * h, h), "backwards": lambda t, h: (t - 2 * h, h),
    "t=inf": lambda t, h: (math.inf, h),
}


def case_bad_step(fmu: Fmu, kind: str):
    """Rejected with fmi2Error and a message; nothing computed: the outputs
    stay and the correct next step still works."""
    inst = fmu.instance()
    try:
        inst.initialize()
        for _ in range(3):
            expect(inst.do_step(), OK, "normal step", inst)
        _, before = inst.real_outputs()
        t, h = BAD_STEPS[kind](inst.time, fmu.profile.step)
        rejected(inst, f"doStep({t}, {h})", inst.call, "fmi2DoStep", t, h, 1)
        _, after = inst.real_outputs()
        if before != after:
            raise CaseFailure(f"the rejected step changed outputs: {before} -> {after}")
        expect(inst.do_step(), OK, "the correct next step", inst)
    finally:
        inst.free()


def _state_blob(fmu: Fmu):
    inst = fmu.instance()
    inst.initialize()
    expect(inst.advance(), OK, "step", inst)
    state = inst.get_state()
    data = inst.serialize(state)
    inst.call("fmi2FreeFMUstate", byref(state))
    return inst, data


BAD_BLOBS = {
    "garbage": lambda d: bytes((i * 37 + 11) % 256 for i in range(len(d))),
    "empty": lambda d: b"",
    "truncated-half": lambda d: d[: len(d) // 2],
    "truncated-1": lambda d: d[:-1],
    "padded": lambda d: d + b"\0",
    "flipped-middle": lambda d: d[: len(d) // 2] + bytes([d[len(d) // 2] ^ 0xFF]) + d[len(d) // 2 + 1:],
    # a serialised state of another build: the identity (GUID, after the
    # 8-byte magic and its length) differs
    "foreign-build": lambda d: d[:12] + bytes([d[12] ^ 0x01]) + d[13:],
    "header-only": lambda d: d[:16],
}


def case_bad_serialized_state(fmu: Fmu, kind: str):
    inst, data = _state_blob(fmu)
    try:
        blob = BAD_BLOBS[kind](data)
        since = len(inst.messages)
        status, state = inst.deserialize(blob)
        if kind == "flipped-middle" and status == OK:
            # a format without a checksum may accept a changed value; it must then be a usable state
            expect(inst.call("fmi2SetFMUstate", state), {OK, ERROR}, "setting the accepted state", inst)
            inst.call("fmi2FreeFMUstate", byref(state))
        else:
            expect(status, ERROR, f"deserialising {kind} bytes ({len(blob)} of {len(data)})", inst)
            expect_error_logged(inst, since, f"deserialising {kind} bytes")
        # the instance is untouched and goes on
        expect(inst.advance(), OK, "a step after the rejected state", inst)
    finally:
        inst.free()


def case_state_pointers(fmu: Fmu, kind: str):
    """FMU-state pointers misused: freed twice, used after free, not a state."""
    inst = fmu.instance()
    try:
        inst.initialize()
        state = inst.get_state()
        if kind == "free-twice":
            expect(inst.call("fmi2FreeFMUstate", byref(state)), OK, "first fmi2FreeFMUstate", inst)
            if state.value is not None:
                raise CaseFailure("fmi2FreeFMUstate did not set the caller's pointer to NULL")
            expect(inst.call("fmi2FreeFMUstate", byref(state)), OK, "second fmi2FreeFMUstate (NULL)", inst)
        elif kind == "free-stale-copy":
            copy = c_void_p(state.value)
            expect(inst.call("fmi2FreeFMUstate", byref(state)), OK, "fmi2FreeFMUstate", inst)
            status = inst.call("fmi2FreeFMUstate", byref(copy))
            expect(status, {OK, ERROR}, "fmi2FreeFMUstate of a stale copy", inst)
            rejected(inst, "fmi2SetFMUstate of a freed state", inst.call, "fmi2SetFMUstate", copy)
        elif kind == "not-a-state":
            junk = (c_char * 4096)(*([b"\x5a"] * 4096))
            rejected(inst, "fmi2SetFMUstate(junk)", inst.call, "fmi2SetFMUstate", ctypes.cast(junk, c_void_p))
            rejected(inst, "fmi2SetFMUstate(NULL)", inst.call, "fmi2SetFMUstate", None)
            inst.call("fmi2FreeFMUstate", byref(state))
        elif kind == "round-trip":
            expect(inst.advance(), OK, "step", inst)
            _, reference = inst.real_outputs(reproducible=True)
            data = inst.serialize(state)
            status, restored = inst.deserialize(data)
            expect(status, OK, "deserialising own bytes", inst)
            expect(inst.call("fmi2SetFMUstate", restored), OK, "fmi2SetFMUstate", inst)
            inst.time = 0.0
            expect(inst.advance(), OK, "step from the restored state", inst)
            _, again = inst.real_outputs(reproducible=True)
            if again != reference:
                raise CaseFailure(f"restored run differs: {reference} vs {again}")
            for s in (state, restored):
                inst.call("fmi2FreeFMUstate", byref(s))
        expect(inst.advance(), OK, "a step afterwards", inst)
    finally:
        inst.free()


TYPES = ("Real", "Integer", "Boolean", "String")


def case_value_references(fmu: Fmu, type_: str, direction: str):
    """Every get/set of a type at the boundaries: last valid of the type
    (get: OK), one past the largest reference of any variable, 2^32 - 1
    (both: fmi2Error with a message, never a read)."""
    inst = fmu.instance()
    try:
        inst.initialize()
        largest = max(v.valueReference for v in fmu.md.modelVariables)
        of_type = [v for v in fmu.md.modelVariables if v.type == type_]
        ctype = {"Real": c_double, "Integer": c_int, "Boolean": c_int, "String": c_char_p}[type_]
        function = f"fmi2{'Get' if direction == 'get' else 'Set'}{type_}"

        def call(vr):
            values = (ctype * 1)()
            if direction == "set" and type_ == "String":
                values[0] = b"x"
            return inst.call(function, _uint_array([vr]), 1, values)

        if direction == "get" and of_type:
            last = max(of_type, key=lambda v: v.valueReference)
            expect(call(last.valueReference), OK, f"{function}({last.name}, the last {type_})", inst)
        for vr in (largest + 1, 2 ** 32 - 1):
            rejected(inst, f"{function}(vr {vr})", call, vr)
        # a reference of another type
        for other in fmu.md.modelVariables:
            if other.type != type_:
                rejected(inst, f"{function}({other.name}, a {other.type})", call, other.valueReference)
                break
        expect(inst.advance(), OK, "a step afterwards", inst)
    finally:
        inst.free()


def case_set_outputs_and_fixed(fmu: Fmu):
    """fmi2SetReal on an output (any time) and on a fixed parameter after
    initialisation: fmi2Error, value unchanged."""
    inst = fmu.instance()
    try:
        inst.initialize()
        expect(inst.advance(), OK, "step", inst)
        out = _first(fmu, "output").name
        _, before = inst.get_real(out)
        rejected(inst, f"fmi2SetReal({out}, an output)", lambda: inst.set_real(**{out: 123.0}))
        _, after = inst.get_real(out)
        if before != after:
            raise CaseFailure(f"{out} changed by a rejected set: {before} -> {after}")
        par = _first(fmu, "parameter")
        rejected(inst, f"fmi2SetReal({par.name}, fixed) after initialisation",
                 lambda: inst.set_real(**{par.name: float(par.start) * 1.5 + 1.0}))
    finally:
        inst.free()


def case_instantiate_identity(fmu: Fmu, kind: str):
    """A wrong GUID, an interface the FMU does not have, an empty name: NULL and a message."""
    if kind == "guid":
        inst = fmu.instance(guid="{00000000-0000-0000-0000-000000000000}", expect_null=True)
    elif kind == "type":
        if fmu.profile.other_interface_exists:
            return  # an ME + CS FMU accepts both; nothing to reject
        inst = fmu.instance(fmu_type=ME if fmu.profile.interface == CS else CS, expect_null=True)
    else:
        inst = fmu.instance(name="", expect_null=True)
    if inst.component:
        inst.free()
        if kind == "name":
            return  # FMI 2.0 does not forbid an empty instance name
        raise CaseFailure(f"fmi2Instantiate with a wrong {kind} returned an instance")
    if not inst.messages:
        raise CaseFailure(f"fmi2Instantiate with a wrong {kind} returned NULL without a message")


def case_outputs_in_initialization_mode(fmu: Fmu):
    """Every Real output is readable and finite in Initialization Mode (with
    the start values set): libcosim and Ecos read them there and pass them on
    through the connections before anything is stepped."""
    inst = fmu.instance()
    try:
        inst.enter_init()
        status, outputs = inst.real_outputs()
        expect(status, OK, "fmi2GetReal of the outputs in Initialization Mode", inst)
        if not _all_finite(outputs.values()):
            raise CaseFailure(f"outputs in Initialization Mode: {outputs}")
        for output, parameter in fmu.profile.init_output_equals:
            start = float(fmu.variables[parameter].start)
            if not math.isclose(outputs[output], start, rel_tol=1e-12):
                raise CaseFailure(f"{output} = {outputs[output]} in Initialization Mode, expected {parameter} "
                                  f"= {start} (the schedule at t = 0)")
    finally:
        inst.free()


def case_non_finite_never_ok(fmu: Fmu):
    """A run through bad samples: whenever a step returns fmi2OK, every Real output is finite."""
    if fmu.profile.interface != CS:
        return
    inst = fmu.instance()
    try:
        inst.initialize()
        names = list(fmu.profile.nominal_inputs)
        for k, value in enumerate((0.0, 1e300, math.nan, -1e300, math.inf, 0.0, 1e150, 0.0)):
            inst.set_value(names[k % len(names)], value)
            status = inst.do_step()
            if status == OK:
                _, outs = inst.real_outputs()
                if not _all_finite(outs.values()):
                    raise CaseFailure(f"fmi2OK with non-finite outputs {outs} ({names[k % len(names)]} = {value})")
            elif status == FATAL:
                raise CaseFailure("fmi2Fatal for a bad sample")
            if status not in (OK, WARNING, DISCARD):
                return  # error state: nothing more to check
            inst.set_value(names[k % len(names)], fmu.profile.nominal_inputs[names[k % len(names)]])
    finally:
        inst.free()


class _MallInfo2(ctypes.Structure):
    _fields_ = [(name, c_size_t) for name in
                "arena ordblks smblks hblks hblkhd usmblks fsmblks uordblks fordblks keepcost".split()]


def _memory_mb():
    """(resident MB, glibc heap MB in use) after a collection and malloc_trim:
    trimming returns freed pages, so RSS shows what is really kept."""
    import gc
    gc.collect()
    trim = getattr(_libc, "malloc_trim", None)
    if trim is not None:
        trim(0)
    with open("/proc/self/statm") as f:
        resident = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 1e6
    mallinfo2 = getattr(_libc, "mallinfo2", None)
    heap = math.nan
    if mallinfo2 is not None:
        mallinfo2.restype = _MallInfo2
        info = mallinfo2()
        heap = (info.uordblks + info.hblkhd) / 1e6
    return resident, heap


# Warm-up: the first ~50 cycles of the pythonfmu controller grow the
# allocator's arenas and CasADi's caches (~170 kB/cycle over the first 100,
# then ~0.1 kB/cycle of heap).  FMI_CONFORMANCE_LEAK_CYCLES=1000 gives the
# issue's figure (RSS growth < 5 MB over 1000 cycles; slow).
LEAK_CYCLES = int(os.environ.get("FMI_CONFORMANCE_LEAK_CYCLES", "100"))
LEAK_WARMUP = 60
# 5 kB per cycle, and 1 MB for a one-off growth of a cache or arena
LEAK_LIMIT_MB = 5.0 * LEAK_CYCLES / 1000 + 1.0


def case_discard_then_go_on(fmu: Fmu):
    """After fmi2Discard of [t, t + h] (a non-finite measurement) the last
    successful time is t, and a fixed-step master that ignores the status and
    goes on from t + h gets fmi2OK with finite outputs (a retry from t is
    case bad-input)."""
    name = next(iter(fmu.profile.nominal_inputs))
    inst = fmu.instance()
    try:
        inst.initialize()
        expect(inst.advance(), OK, "first step", inst)
        t = inst.time
        expect(inst.set_value(name, float("nan")), OK, f"fmi2SetReal {name} = nan", inst)
        status = inst.advance()
        if status != DISCARD:
            raise CaseFailure(f"doStep with {name} = nan returned {status}, expected fmi2Discard")
        last = c_double()
        expect(inst.call("fmi2GetRealStatus", 2, byref(last)), OK, "fmi2GetRealStatus(fmi2LastSuccessfulTime)", inst)
        if last.value != t:
            raise CaseFailure(f"last successful time after the discarded step from {t} is {last.value}")
        expect(inst.set_value(name, fmu.profile.nominal_inputs[name]), OK, "restoring the input", inst)
        inst.time = t + fmu.profile.step
        expect(inst.advance(), OK, "doStep from t + h after the discarded step", inst)
        _, outs = inst.real_outputs()
        if not _all_finite(outs.values()):
            raise CaseFailure(f"outputs after going on are not finite: {outs}")
    finally:
        inst.free()


def case_lifecycle_leak(fmu: Fmu):
    """instantiate / initialise / 5 steps / FMU state get-free / terminate /
    free, repeated: resident memory must not grow (after a warm-up)."""
    def cycle():
        inst = fmu.instance()
        inst.initialize()
        for _ in range(5):
            expect(inst.advance(), OK, "step", inst)
        state = inst.get_state()
        inst.call("fmi2FreeFMUstate", byref(state))
        inst.call("fmi2Terminate")
        inst.free()
    warmup, cycles = LEAK_WARMUP, LEAK_CYCLES
    if fmu.profile.leak_cycles and "FMI_CONFORMANCE_LEAK_CYCLES" not in os.environ:
        warmup, cycles = fmu.profile.leak_cycles
    limit = 5.0 * cycles / 1000 + 1.0  # as LEAK_LIMIT_MB
    for _ in range(warmup):
        cycle()
    resident, heap = _memory_mb()
    for _ in range(cycles):
        cycle()
    resident_end, heap_end = _memory_mb()
    growth = resident_end - resident
    print(f"MEASURE lifecycle {fmu.profile.name}: RSS {growth:+.3f} MB, heap in use {heap_end - heap:+.3f} MB "
          f"over {cycles} cycles ({growth * 1e3 / cycles:.2f} kB/cycle RSS)", file=sys.stderr)
    if growth > limit:
        raise CaseFailure(f"resident memory grew {growth:.2f} MB over {cycles} cycles "
                          f"({growth * 1e3 / cycles:.1f} kB per cycle; heap in use {heap_end - heap:+.2f} MB)")


def case_two_threads(fmu: Fmu):
    """Two instances with different inputs stepped at once in two threads give
    exactly what each gives alone."""
    names = list(fmu.profile.nominal_inputs)
    first = names[0]
    variants = (fmu.profile.nominal_inputs[first] + 0.01, fmu.profile.nominal_inputs[first] + 0.02)

    def run(value, results, key):
        inst = fmu.instance(name=f"thread{key}")
        try:
            inst.initialize()
            outs = []
            for _ in range(30):
                inst.set_value(first, value)
                expect(inst.advance(), OK, "step", inst)
                outs.append(inst.real_outputs(reproducible=True)[1])
            results[key] = outs
        except BaseException as exc:  # reported by the caller
            results[key] = exc
        finally:
            inst.free()

    alone: dict = {}
    for key, value in enumerate(variants):
        run(value, alone, key)
    together: dict = {}
    threads = [threading.Thread(target=run, args=(value, together, key)) for key, value in enumerate(variants)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for key in (0, 1):
        for results in (alone, together):
            if isinstance(results[key], BaseException):
                raise results[key]
        if alone[key] != together[key]:
            raise CaseFailure(f"instance {key}: results differ between solo and two-thread runs")
    if alone[0] == alone[1]:
        raise CaseFailure("the two inputs gave identical results: the case tests nothing")


# ---------------------------------------------------------------------------
# registry
# ---------------------------------------------------------------------------

def case_ids(profile: Profile) -> list[str]:
    ids = sequence_case_ids(profile)
    ids += [f"bad-input:{name}={value!r}" for name in profile.nominal_inputs for value in BAD_INPUTS]
    ids += [f"bad-parameter:{name}={value!r}" for name, value in profile.bad_parameters]
    ids += ["bad-parameter:every-real=nan"]
    ids += [f"maximum:{name}={maximum}" for name, maximum in profile.maxima]
    if profile.interface == CS:
        ids += [f"bad-step:{kind}" for kind in BAD_STEPS]
        ids += ["non-finite-never-ok"]
        if profile.name.endswith("controller"):
            ids += ["discard-then-go-on"]
    ids += [f"bad-serialized-state:{kind}" for kind in BAD_BLOBS]
    ids += [f"state-pointer:{kind}" for kind in ("free-twice", "free-stale-copy", "not-a-state", "round-trip")]
    ids += [f"value-reference:{type_}-{direction}" for type_ in TYPES for direction in ("get", "set")]
    ids += ["set-output-and-fixed-parameter", "outputs-in-initialization-mode"]
    ids += [f"instantiate:{kind}" for kind in ("guid", "type", "name")]
    ids += ["lifecycle-leak", "two-threads"]
    return ids


def run_case(fmu: Fmu, case_id: str):
    kind, _, arg = case_id.partition(":")
    if kind == "sequence":
        function, _, state = arg.partition("@")
        return sequence_case(fmu, function, state)
    if kind == "bad-input":
        name, _, value = arg.partition("=")
        return case_bad_input(fmu, name, float(value))
    if kind == "bad-parameter":
        if arg == "every-real=nan":
            return case_nan_parameters(fmu)
        name, _, value = arg.partition("=")
        return case_bad_parameter(fmu, name, float(value) if "." in value or "e" in value else int(value))
    if kind == "maximum":
        name, _, maximum = arg.partition("=")
        return case_maximum(fmu, name, int(maximum))
    if kind == "bad-step":
        return case_bad_step(fmu, arg)
    if kind == "non-finite-never-ok":
        return case_non_finite_never_ok(fmu)
    if kind == "discard-then-go-on":
        return case_discard_then_go_on(fmu)
    if kind == "bad-serialized-state":
        return case_bad_serialized_state(fmu, arg)
    if kind == "state-pointer":
        return case_state_pointers(fmu, arg)
    if kind == "value-reference":
        type_, _, direction = arg.partition("-")
        return case_value_references(fmu, type_, direction)
    if kind == "set-output-and-fixed-parameter":
        return case_set_outputs_and_fixed(fmu)
    if kind == "outputs-in-initialization-mode":
        return case_outputs_in_initialization_mode(fmu)
    if kind == "instantiate":
        return case_instantiate_identity(fmu, arg)
    if kind == "lifecycle-leak":
        return case_lifecycle_leak(fmu)
    if kind == "two-threads":
        return case_two_threads(fmu)
    raise KeyError(case_id)


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    profile, unzip_dir, ids = PROFILES[argv[0]], argv[1], argv[2:]
    fmu = Fmu(unzip_dir, profile)
    for case_id in ids:
        print(f"START {case_id}", flush=True)
        try:
            run_case(fmu, case_id)
            result = {"case": case_id, "ok": True, "detail": ""}
        except Exception as exc:  # noqa: BLE001 - every failure is reported, the batch goes on
            detail = f"{type(exc).__name__}: {exc}"
            if not isinstance(exc, CaseFailure):
                detail += "\n" + traceback.format_exc(limit=4)
            result = {"case": case_id, "ok": False, "detail": detail}
        print("RESULT " + json.dumps(result), flush=True)
    print("ALL DONE", flush=True)


if __name__ == "__main__":
    main()
