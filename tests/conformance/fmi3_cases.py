"""FMI 3.0 abuse cases for the FMI 3.0 editions, and the worker process that runs them.

``python -m tests.conformance.fmi3_cases PROFILE FMU_DIR CASE_ID ...`` runs
the named cases, one fresh instance each, and prints one ``RESULT {json}``
line per case, then ``ALL DONE`` (the protocol of fmi_cases.py, whose
worker machinery tests/test_fmi_conformance.py shares).  The functions are
fmpy's ctypes bindings of the FMU's library (fmpy raises FMICallException on
fmi3Error, which the cases read as the status).  Expectations follow FMI 3.0
(the state machines of sections 3.2 and 4.2) and the project's contract: an
illegal call or argument gives fmi3Error with a logged message and changes
nothing; no non-finite output leaves with fmi3OK.
"""
from __future__ import annotations

import ctypes
import json
import math
import sys
import threading
import traceback
from ctypes import byref, c_bool, c_double, c_int32, c_size_t, c_uint32
from dataclasses import dataclass

from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi3 import FMU3Slave, fmi3IntermediateUpdateCallback, fmi3LogMessageCallback

from tests.conformance.fmi_cases import (CONTROLLER_BAD, LEAK_CYCLES, LEAK_WARMUP, PLANT_BAD, CaseFailure,
                                         _memory_mb)

OK, WARNING, DISCARD, ERROR = 0, 1, 2, 3
NO_INTERMEDIATE_UPDATE = fmi3IntermediateUpdateCallback()  # NULL
ME, CS = "ModelExchange", "CoSimulation"


@dataclass(frozen=True)
class Profile3:
    name: str
    interface: str
    nominal_inputs: dict
    step: float
    bad_parameters: tuple
    error_recipe: tuple
    non_finite_inputs_discard: bool = False  # a NaN input is stored and its step discarded (the controller)
    volatile_outputs: tuple = ()             # differ between identical runs (CPU time)


PROFILES = {
    "fmi3-plant-cs": Profile3("fmi3-plant-cs", CS, {"u": 0.0, "s_h": 0.5}, 0.01, PLANT_BAD, ("s_h", 0.1)),
    "fmi3-plant-me": Profile3("fmi3-plant-me", ME, {"u": 0.0, "s_h": 0.5}, 0.01, PLANT_BAD, ("s_h", 0.1)),
    "fmi3-native-controller": Profile3(
        "fmi3-native-controller", CS, {"theta": 0.0, "psi0": 0.0, "dtheta": 0.0, "dpsi0": 0.0}, 0.01,
        CONTROLLER_BAD, ("q_theta", -1.0), non_finite_inputs_discard=True, volatile_outputs=("solve_time",)),
}


class Fmu3:
    """The FMU's library, bound once (fmpy's FMU3Slave holds the ctypes functions)."""

    def __init__(self, unzip_dir: str, profile: Profile3):
        self.md = read_model_description(unzip_dir)
        self.profile = profile
        self.dir = unzip_dir
        identifier = (self.md.coSimulation or self.md.modelExchange).modelIdentifier
        self.lib = FMU3Slave(guid=self.md.guid, unzipDirectory=unzip_dir, modelIdentifier=identifier)
        self.variables = {v.name: v for v in self.md.modelVariables}
        self.n_states = len(self.md.derivatives)

    def instance(self, token=None, name=b"conformance"):
        return Instance3(self, token, name)


class Instance3:
    def __init__(self, fmu: Fmu3, token=None, name=b"conformance"):
        self.fmu, self.lib, self.messages = fmu, fmu.lib, []
        self.callback = fmi3LogMessageCallback(self._log)
        token = (fmu.md.guid.encode() if token is None else token)
        if fmu.profile.interface == CS:
            self.handle = self.lib.fmi3InstantiateCoSimulation(name, token, None, False, False, False, False, None,
                                                               0, None, self.callback, NO_INTERMEDIATE_UPDATE)
        else:
            self.handle = self.lib.fmi3InstantiateModelExchange(name, token, None, False, False, None,
                                                                self.callback)
        self.time = 0.0

    def _log(self, env, status, category, message):
        self.messages.append((int(status), message.decode(errors="replace")))

    def text(self, since=0):
        return " | ".join(m for _, m in self.messages[since:])

    def call(self, function, *args) -> int:
        try:
            result = getattr(self.lib, function)(self.handle, *args)
            return OK if result is None else int(result)
        except FMICallException as exc:
            return exc.status

    def free(self):
        if self.handle:
            self.lib.fmi3FreeInstance(self.handle)
            self.handle = None

    def _vr(self, names):
        return (c_uint32 * len(names))(*[self.fmu.variables[n].valueReference for n in names])

    def set_value(self, name, value) -> int:
        v = self.fmu.variables[name]
        if v.type == "Int32":
            return self.call("fmi3SetInt32", self._vr([name]), 1, (c_int32 * 1)(int(value)), 1)
        return self.call("fmi3SetFloat64", self._vr([name]), 1, (c_double * 1)(value), 1)

    def get_real(self, *names):
        values = (c_double * len(names))()
        status = self.call("fmi3GetFloat64", self._vr(names), len(names), values, len(names))
        return status, list(values)

    def enter_init(self, start=0.0, stop=None):
        status = self.call("fmi3EnterInitializationMode", False, 0.0, start, stop is not None,
                           0.0 if stop is None else stop)
        for name, value in self.fmu.profile.nominal_inputs.items():
            self.set_value(name, value)
        self.time = start
        return status

    def initialize(self, start=0.0, stop=None):
        expect(self.enter_init(start, stop), OK, "fmi3EnterInitializationMode", self)
        expect(self.call("fmi3ExitInitializationMode"), OK, "fmi3ExitInitializationMode", self)

    def do_step(self, h=None) -> int:
        h = self.fmu.profile.step if h is None else h
        flags = [c_bool() for _ in range(3)]
        last = c_double()
        status = self.call("fmi3DoStep", self.time, h, True, *[byref(f) for f in flags], byref(last))
        if status <= DISCARD:
            self.time = last.value if status == DISCARD else self.time + h
        return status

    def outputs(self, reproducible=False):
        names = [v.name for v in self.fmu.md.modelVariables if v.causality == "output" and v.type == "Float64"
                 and not (reproducible and v.name in self.fmu.profile.volatile_outputs)]
        return self.get_real(*names)


def expect(status, allowed, what, inst=None):
    allowed = {allowed} if isinstance(allowed, int) else set(allowed)
    if status not in allowed:
        raise CaseFailure(f"{what}: status {status}, expected {sorted(allowed)}"
                          + (f"; log: {inst.text()}" if inst else ""))


def expect_error_logged(inst, since, what):
    if not any(status >= ERROR for status, _ in inst.messages[since:]):
        raise CaseFailure(f"{what}: fmi3Error without a logged error message")


# ---------------------------------------------------------------------------
# call-sequence tables (FMI 3.0 sections 3.2 and 4.2; no clocks, no
# structural parameters, hasEventMode = false)
# ---------------------------------------------------------------------------
CS_STATES = ("Instantiated", "InitializationMode", "StepMode", "Terminated", "Error")
ME_STATES = ("Instantiated", "InitializationMode", "EventMode", "ContinuousTimeMode", "Terminated", "Error")
CS_TABLE = {
    "fmi3EnterInitializationMode": {"Instantiated"},
    "fmi3ExitInitializationMode": {"InitializationMode"},
    "fmi3DoStep": {"StepMode"},
    "fmi3Terminate": {"StepMode"},
    "fmi3Reset": set(CS_STATES),
    "fmi3GetFloat64": {"InitializationMode", "StepMode", "Terminated", "Error"},
    "setInput": {"Instantiated", "InitializationMode", "StepMode"},
    "setParameter": {"Instantiated", "InitializationMode"},
    "fmi3GetFMUState": {"Instantiated", "InitializationMode", "StepMode", "Terminated"},
    "fmi3SetDebugLogging": set(CS_STATES),
    "fmi3EnterConfigurationMode": set(),  # no structural parameters
    "fmi3EnterEventMode": set(),          # hasEventMode = false
    "fmi3EnterStepMode": set(),
    # Model Exchange functions on a Co-Simulation instance: never
    "fmi3UpdateDiscreteStates": set(), "fmi3EnterContinuousTimeMode": set(), "fmi3SetTime": set(),
}
ME_TABLE = {
    "fmi3EnterInitializationMode": {"Instantiated"},
    "fmi3ExitInitializationMode": {"InitializationMode"},
    "fmi3EnterEventMode": {"ContinuousTimeMode"},
    "fmi3UpdateDiscreteStates": {"EventMode"},
    "fmi3EnterContinuousTimeMode": {"EventMode"},
    "fmi3CompletedIntegratorStep": {"ContinuousTimeMode"},
    "fmi3SetTime": {"EventMode", "ContinuousTimeMode"},
    "fmi3SetContinuousStates": {"ContinuousTimeMode"},
    "fmi3GetContinuousStateDerivatives": {"InitializationMode", "EventMode", "ContinuousTimeMode", "Terminated",
                                          "Error"},
    "fmi3GetContinuousStates": {"InitializationMode", "EventMode", "ContinuousTimeMode", "Terminated", "Error"},
    "fmi3Terminate": {"EventMode", "ContinuousTimeMode"},
    "fmi3Reset": set(ME_STATES),
    "fmi3GetFloat64": {"InitializationMode", "EventMode", "ContinuousTimeMode", "Terminated", "Error"},
    "setInput": {"Instantiated", "InitializationMode", "EventMode", "ContinuousTimeMode"},
    "setParameter": {"Instantiated", "InitializationMode"},
    "fmi3GetFMUState": {"Instantiated", "InitializationMode", "EventMode", "ContinuousTimeMode", "Terminated"},
    "fmi3SetDebugLogging": set(ME_STATES),
    "fmi3EnterConfigurationMode": set(),
    "fmi3DoStep": set(),  # Co-Simulation function on a Model Exchange instance
}
# readings of the standard differ (as for FMI 2.0 in fmi_cases.SKIPPED_PAIRS)
SKIPPED_PAIRS = {("fmi3EnterEventMode", "EventMode"), ("fmi3GetFMUState", "Error"),
                 ("fmi3SetContinuousStates", "EventMode"), ("fmi3GetContinuousStateDerivatives",
                                                            "InitializationMode")}


def _first(fmu, causality, type_="Float64"):
    return next(v for v in fmu.md.modelVariables if v.causality == causality and v.type == type_)


def reach(fmu, state):
    inst = fmu.instance()
    if not inst.handle:
        raise CaseFailure(f"instantiation failed: {inst.text()}")
    if state == "Instantiated":
        return inst
    inst.enter_init()
    if state == "Error":
        name, value = fmu.profile.error_recipe
        expect(inst.set_value(name, value), OK, f"setting {name} = {value} for the error state", inst)
        expect(inst.call("fmi3ExitInitializationMode"), ERROR, "exitInitializationMode (error recipe)", inst)
        return inst
    if state == "InitializationMode":
        return inst
    expect(inst.call("fmi3ExitInitializationMode"), OK, "fmi3ExitInitializationMode", inst)
    if fmu.profile.interface == ME and state in ("ContinuousTimeMode", "Terminated"):
        expect(inst.call("fmi3EnterContinuousTimeMode"), OK, "fmi3EnterContinuousTimeMode", inst)
    if state == "Terminated":
        expect(inst.call("fmi3Terminate"), OK, "fmi3Terminate", inst)
    return inst


def sequence_call(inst, function):
    fmu = inst.fmu
    n = max(1, fmu.n_states)
    if function == "fmi3EnterInitializationMode":
        return inst.call(function, False, 0.0, inst.time, False, 0.0)
    if function == "fmi3DoStep":
        flags = [c_bool() for _ in range(3)]
        return inst.call(function, inst.time, fmu.profile.step, True, *[byref(f) for f in flags], byref(c_double()))
    if function == "fmi3GetFloat64":
        return inst.get_real(_first(fmu, "output").name)[0]
    if function == "setInput":
        name = next(iter(fmu.profile.nominal_inputs))
        return inst.set_value(name, fmu.profile.nominal_inputs[name])
    if function == "setParameter":
        var = _first(fmu, "parameter")
        return inst.set_value(var.name, float(var.start))
    if function == "fmi3GetFMUState":
        state = ctypes.c_void_p()
        status = inst.call(function, byref(state))
        if state:
            inst.call("fmi3FreeFMUState", byref(state))
        return status
    if function == "fmi3SetDebugLogging":
        return inst.call(function, False, 0, None)
    if function == "fmi3UpdateDiscreteStates":
        flags = [c_bool() for _ in range(5)]
        return inst.call(function, *[byref(f) for f in flags], byref(c_double()))
    if function == "fmi3CompletedIntegratorStep":
        return inst.call(function, True, byref(c_bool()), byref(c_bool()))
    if function == "fmi3SetTime":
        return inst.call(function, inst.time)
    if function in ("fmi3SetContinuousStates", "fmi3GetContinuousStateDerivatives", "fmi3GetContinuousStates"):
        values = (c_double * n)()
        if function == "fmi3SetContinuousStates":
            inst.call("fmi3GetContinuousStates", values, fmu.n_states)
        return inst.call(function, values, fmu.n_states)
    return inst.call(function)


def still_in(inst, state):
    probe = {"Instantiated": "setParameter", "InitializationMode": "fmi3ExitInitializationMode",
             "StepMode": "fmi3DoStep", "EventMode": "fmi3EnterContinuousTimeMode",
             "ContinuousTimeMode": "fmi3CompletedIntegratorStep", "Terminated": "fmi3GetFloat64",
             "Error": "fmi3Reset"}[state]
    expect(sequence_call(inst, probe), OK, f"{probe} after the rejected call (still {state}?)", inst)
    if state == "Terminated":
        expect(sequence_call(inst, "fmi3Terminate"), ERROR, "fmi3Terminate again after the rejected call", inst)


def sequence_case(fmu, function, state):
    inst = reach(fmu, state)
    try:
        legal = state in (CS_TABLE if fmu.profile.interface == CS else ME_TABLE)[function]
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


# ---------------------------------------------------------------------------
# the other cases
# ---------------------------------------------------------------------------
def case_bad_input(fmu, name, value):
    inst = reach(fmu, "CoSimulation" == fmu.profile.interface and "StepMode" or "ContinuousTimeMode")
    try:
        since = len(inst.messages)
        status = inst.set_value(name, value)
        if status == ERROR:
            expect_error_logged(inst, since, f"{name} = {value}")
            return
        if not (fmu.profile.non_finite_inputs_discard and not math.isfinite(value)):
            if not math.isfinite(value):
                raise CaseFailure(f"{name} = {value} accepted with status {status}")
            return
        status = inst.do_step()
        expect(status, {DISCARD, ERROR}, f"doStep after {name} = {value}", inst)
        if not any(logged >= DISCARD for logged, _ in inst.messages[since:]):
            raise CaseFailure(f"doStep after {name} = {value}: status {status} without a message")
        out_status, values = inst.outputs()
        if not all(math.isfinite(x) for x in values):
            raise CaseFailure(f"non-finite output after {name} = {value}: {values}")
    finally:
        inst.free()


def case_bad_parameter(fmu, name, value):
    inst = fmu.instance()
    try:
        inst.enter_init()
        since = len(inst.messages)
        status = inst.set_value(name, value)
        if status != ERROR:
            status = inst.call("fmi3ExitInitializationMode")
        expect(status, ERROR, f"{name} = {value} (at set or exitInitializationMode)", inst)
        expect_error_logged(inst, since, f"{name} = {value}")
        if name not in inst.text(since):
            raise CaseFailure(f"the message does not name {name}: {inst.text(since)}")
    finally:
        inst.free()


def case_bad_step(fmu, kind):
    inst = reach(fmu, "StepMode")
    try:
        t, h = {"zero": (0.0, 0.0), "negative": (0.0, -0.01), "nan": (0.0, math.nan),
                "off-time-line": (0.5, 0.01), "past-stop": (0.0, 20.0)}[kind]
        if kind == "past-stop":
            inst.free()
            inst = fmu.instance()
            inst.enter_init(0.0, 1.0)
            expect(inst.call("fmi3ExitInitializationMode"), OK, "exitInitializationMode", inst)
        since = len(inst.messages)
        flags = [c_bool() for _ in range(3)]
        status = inst.call("fmi3DoStep", t, h, True, *[byref(f) for f in flags], byref(c_double()))
        expect(status, ERROR, f"doStep({t}, {h})", inst)
        expect_error_logged(inst, since, f"doStep({t}, {h})")
        expect(inst.do_step(), {OK, WARNING}, "a good step afterwards", inst)
    finally:
        inst.free()


def case_value_reference(fmu, kind):
    inst = reach(fmu, "InitializationMode")
    try:
        n = len(fmu.md.modelVariables)
        float_vr = _first(fmu, "output").valueReference
        since = len(inst.messages)
        values = (c_double * 2)()
        ints = (c_int32 * 2)()
        calls = {
            "Float64-past-last": lambda: inst.call("fmi3GetFloat64", (c_uint32 * 1)(n), 1, values, 1),
            "Float64-max": lambda: inst.call("fmi3SetFloat64", (c_uint32 * 1)(2**32 - 1), 1, values, 1),
            "Int32-on-Float64": lambda: inst.call("fmi3GetInt32", (c_uint32 * 1)(float_vr), 1, ints, 1),
            "Float64-nValues": lambda: inst.call("fmi3GetFloat64", (c_uint32 * 1)(float_vr), 1, values, 2),
            "Boolean": lambda: inst.call("fmi3GetBoolean", (c_uint32 * 1)(float_vr), 1, (c_bool * 1)(), 1),
            "UInt64": lambda: inst.call("fmi3SetUInt64", (c_uint32 * 1)(float_vr), 1,
                                        (ctypes.c_uint64 * 1)(), 1),
        }
        expect(calls[kind](), ERROR, kind, inst)
        expect_error_logged(inst, since, kind)
        expect(inst.call("fmi3ExitInitializationMode"), OK, "the instance still usable", inst)
    finally:
        inst.free()


def case_instantiate(fmu, kind):
    token = {"wrong-token": b"{00000000-0000-4000-8000-000000000000}", "null-token": None, "empty-name": None}[kind]
    if kind == "null-token":
        inst = Instance3.__new__(Instance3)
        inst.fmu, inst.lib, inst.messages = fmu, fmu.lib, []
        inst.callback = fmi3LogMessageCallback(inst._log)
        inst.handle = (fmu.lib.fmi3InstantiateCoSimulation(b"x", None, None, False, False, False, False, None, 0,
                                                          None, inst.callback, NO_INTERMEDIATE_UPDATE)
                       if fmu.profile.interface == CS else
                       fmu.lib.fmi3InstantiateModelExchange(b"x", None, None, False, False, None, inst.callback))
    else:
        inst = fmu.instance(token, b"" if kind == "empty-name" else b"conformance")
    if inst.handle:
        inst.free()
        raise CaseFailure(f"{kind}: instantiated")
    if not inst.messages:
        raise CaseFailure(f"{kind}: NULL without a message")


def case_serialized_state(fmu, kind):
    inst = reach(fmu, "StepMode" if fmu.profile.interface == CS else "EventMode")
    try:
        state = ctypes.c_void_p()
        expect(inst.call("fmi3GetFMUState", byref(state)), OK, "getFMUState", inst)
        size = c_size_t()
        expect(inst.call("fmi3SerializedFMUStateSize", state, byref(size)), OK, "size", inst)
        data = (ctypes.c_uint8 * size.value)()
        expect(inst.call("fmi3SerializeFMUState", state, data, size.value), OK, "serialize", inst)
        raw = bytearray(data)
        if kind == "truncated":
            raw = raw[:-1]
        elif kind == "token":
            raw[20] ^= 0xFF
        elif kind == "round-trip":
            pass
        buffer = (ctypes.c_uint8 * len(raw))(*raw)
        restored = ctypes.c_void_p()
        since = len(inst.messages)
        status = inst.call("fmi3DeserializeFMUState", buffer, len(raw), byref(restored))
        if kind == "round-trip":
            expect(status, OK, "deserialize", inst)
            expect(inst.call("fmi3SetFMUState", restored), OK, "setFMUState", inst)
            inst.call("fmi3FreeFMUState", byref(restored))
        else:
            expect(status, ERROR, f"deserialize ({kind})", inst)
            expect_error_logged(inst, since, kind)
        inst.call("fmi3FreeFMUState", byref(state))
    finally:
        inst.free()


def _run(fmu, inputs, steps=20):
    inst = fmu.instance()
    inst.initialize()
    for name, value in inputs.items():
        inst.set_value(name, value)
    for _ in range(steps):
        if fmu.profile.interface == CS:
            expect(inst.do_step(), {OK, WARNING}, "doStep", inst)
    result = inst.outputs(reproducible=True)[1]
    inst.free()
    return result


def case_lifecycle_leak(fmu):
    """instantiate / initialise / step / free, repeated: resident memory must not grow
    after a warm-up (LEAK_CYCLES as the FMI 2.0 suite: FMI_CONFORMANCE_LEAK_CYCLES=1000
    for the full figure)."""
    cycles = LEAK_CYCLES
    for _ in range(LEAK_WARMUP):
        _run(fmu, {}, steps=1)
    resident, heap = _memory_mb()
    for _ in range(cycles):
        _run(fmu, {}, steps=1)
    resident_end, heap_end = _memory_mb()
    growth = resident_end - resident
    print(f"MEASURE lifecycle {fmu.profile.name}: RSS {growth:+.3f} MB, heap in use {heap_end - heap:+.3f} MB "
          f"over {cycles} cycles", file=sys.stderr)
    if growth > 5.0 * cycles / 1000 + 1.0:
        raise CaseFailure(f"resident memory grew {growth:.2f} MB over {cycles} instantiate/free cycles "
                          f"(heap in use {heap_end - heap:+.2f} MB)")


def case_two_threads(fmu):
    name, value = next(iter(fmu.profile.nominal_inputs.items()))
    inputs = ({name: value}, {name: value + 0.05})
    alone = [_run(fmu, i) for i in inputs]
    results = {}
    threads = [threading.Thread(target=lambda k=k: results.__setitem__(k, _run(fmu, inputs[k]))) for k in (0, 1)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    if [results[0], results[1]] != alone:
        raise CaseFailure(f"two threads: {results} vs alone {alone}")


def case_ids(profile: Profile3) -> list[str]:
    table, states = (CS_TABLE, CS_STATES) if profile.interface == CS else (ME_TABLE, ME_STATES)
    ids = [f"sequence:{function}@{state}" for function in table for state in states
           if (function, state) not in SKIPPED_PAIRS]
    ids += [f"bad-input:{name}={value!r}" for name in profile.nominal_inputs for value in (math.nan, math.inf, -math.inf)]
    ids += [f"bad-parameter:{name}={value!r}" for name, value in profile.bad_parameters]
    ids += [f"value-reference:{kind}" for kind in ("Float64-past-last", "Float64-max", "Int32-on-Float64",
                                                   "Float64-nValues", "Boolean", "UInt64")]
    ids += [f"instantiate:{kind}" for kind in ("wrong-token", "null-token", "empty-name")]
    ids += [f"serialized-state:{kind}" for kind in ("round-trip", "truncated", "token")]
    if profile.interface == CS:
        ids += [f"bad-step:{kind}" for kind in ("zero", "negative", "nan", "off-time-line", "past-stop")]
    ids += ["lifecycle-leak", "two-threads"]
    return ids


def run_case(fmu, case_id):
    kind, _, rest = case_id.partition(":")
    if kind == "sequence":
        function, _, state = rest.partition("@")
        return sequence_case(fmu, function, state)
    if kind in ("bad-input", "bad-parameter"):
        name, _, value = rest.partition("=")
        value = float(value) if value not in ("nan", "inf", "-inf") else float(value)
        return (case_bad_input if kind == "bad-input" else case_bad_parameter)(fmu, name, value)
    if kind == "value-reference":
        return case_value_reference(fmu, rest)
    if kind == "instantiate":
        return case_instantiate(fmu, rest)
    if kind == "serialized-state":
        return case_serialized_state(fmu, rest)
    if kind == "bad-step":
        return case_bad_step(fmu, rest)
    if kind == "lifecycle-leak":
        return case_lifecycle_leak(fmu)
    if kind == "two-threads":
        return case_two_threads(fmu)
    raise CaseFailure(f"unknown case {case_id}")


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    profile, unzip_dir, cases = PROFILES[argv[0]], argv[1], argv[2:]
    fmu = Fmu3(unzip_dir, profile)
    for case in cases:
        try:
            run_case(fmu, case)
            result = {"case": case, "ok": True, "detail": ""}
        except CaseFailure as exc:
            result = {"case": case, "ok": False, "detail": str(exc)}
        except Exception:
            result = {"case": case, "ok": False, "detail": traceback.format_exc()}
        print("RESULT " + json.dumps(result), flush=True)
    print("ALL DONE", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
