"""The controller FMU contract, checked on both builds: RollingController.fmu
(pythonfmu, controller/fmu/pythonfmu_build.py) and RollingControllerNative.fmu (C,
controller/fmu/native_build.py).

What an importer may rely on whichever build it loads (INTERFACES.md,
"Controller"): the variables, Initialization Mode outputs, bad input answered
with an error status and a logged message, FMU states (in place, serialised,
across instances and modes), the declared loss of control, reset, independent
instances and instantiate/free cycles that do not grow memory.  What one build
does of its own (agreement with the Python library or the C core, the shim,
the C driver) is tested in tests/test_controller_fmu.py and
tests/test_native_controller_fmu.py.
"""
from __future__ import annotations

import gc
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from controller.fmu.runner import ControllerFmu
from controller.fmu.variables import controller_variables
from controller.model_functions import ModelFunctions
from controller.rolling import RollingController
from controller.settings import ControllerSettings
from fmu_src.model.snake_model import PARAMETERS, SnakeModel

K = 5
DT = 0.01
FMI_OK, FMI_WARNING, FMI_DISCARD, FMI_ERROR = 0, 1, 2, 3
STATE_NAMES = ("theta", "psi0", "dtheta", "dpsi0")

# INTERFACES.md, controller table: name -> (causality, unit)
INTERFACE = {
    "theta": ("input", "rad"), "psi0": ("input", "rad"),
    "dtheta": ("input", "rad/s"), "dpsi0": ("input", "rad/s"),
    "u": ("output", "rad/s2"), "s_h": ("output", "m"), "psi0_ref": ("output", "rad"),
    "solve_time": ("output", "s"), "residual": ("output", None),
    "fallbacks": ("output", None),
    "control_lost": ("output", None),  # beyond INTERFACES.md: the declared loss of control (Integer)
    "t_start": ("parameter", "s"), "t_end": ("parameter", "s"),
    "s_h_start": ("parameter", "m"), "s_h_end": ("parameter", "m"),
    "horizon": ("parameter", "s"), "alpha": ("parameter", "1/s"), "zeta": ("parameter", "1/s"),
    "u_max": ("parameter", "rad/s2"),
}
INTEGERS = ("mode", "n_horizon", "kmax", "model", "fallbacks", "control_lost")


@dataclass(frozen=True)
class Build:
    name: str
    path: Path
    model_identifier: str
    # instantiate/free cycles of the memory test and the RSS growth allowed over them
    cycles: int
    rss_bound: int


@pytest.fixture(scope="module", params=["pythonfmu", "native"])
def build(request, tmp_path_factory) -> Build:
    out = tmp_path_factory.mktemp(f"controller_{request.param}")
    if request.param == "pythonfmu":
        from controller.fmu.pythonfmu_build import build_controller_fmu
        # an instance holds a controller of tens of kB: 200 leaked ones exceed the bound many times
        return Build("pythonfmu", build_controller_fmu(out, k=K), "RollingController", 200, 1024 * 1024)
    from controller.fmu.native_build import MODEL_IDENTIFIER, build_native_controller_fmu
    # an instance holds the Riccati grid (kB) and its state ~1 kB
    return Build("native", build_native_controller_fmu(out, k=K), MODEL_IDENTIFIER, 1000, 256 * 1024)


@pytest.fixture(scope="module")
def functions():
    return ModelFunctions.from_model(SnakeModel(k=K))


@pytest.fixture
def open_fmu(build):
    """open_fmu(name, unzip_dir=None) -> ControllerFmu, closed after the test."""
    opened = []

    def make(name="controller", unzip_dir=None):
        opened.append(ControllerFmu(build.path, instance_name=name, unzip_dir=unzip_dir))
        return opened[-1]

    yield make
    for fmu in reversed(opened):
        fmu.close()


def get(fmu: ControllerFmu, *names):
    """Values by name, Integer or Real."""
    return [fmu.slave.getInteger([fmu.variables[n].valueReference])[0] if fmu.variables[n].type == "Integer"
            else fmu.slave.getReal([fmu.variables[n].valueReference])[0] for n in names]


def errors_after(fmu: ControllerFmu, logged: int):
    return [text for status, text in fmu.messages[logged:] if status in ("ERROR", "FATAL")]


def expect_error(fmu: ControllerFmu, call, *args):
    """call(*args) fails with fmi2Error (not Fatal) and logs a message; returns the new error messages."""
    logged = len(fmu.messages)
    with pytest.raises(FMICallException) as failure:
        call(*args)
    assert failure.value.status == FMI_ERROR
    messages = errors_after(fmu, logged)
    assert messages, "fmi2Error without a logged message"
    return messages


def drift(t):
    """A measurement sequence that keeps the NMPC busy (a slow drift, no plant)."""
    return [0.02 * math.sin(3 * t), 0.1 * t, 0.06 * math.cos(3 * t), 0.1]


def run(fmu: ControllerFmu, t0: float, n: int) -> np.ndarray:
    """n steps from t0 on the drifting measurement: u, s_h, residual and fallbacks of each."""
    rows = []
    for k in range(n):
        t = t0 + k * DT
        out = fmu.step(t, DT, drift(t))
        rows.append([out["u"], out["s_h"], out["residual"], *get(fmu, "fallbacks")])
    return np.array(rows)


# -- model description ----------------------------------------------------------------

def test_fmpy_validation_reports_no_problem(build):
    assert validate_fmu(str(build.path)) == []


def test_variables_causalities_types_units_and_defaults_follow_the_interface(build):
    md = read_model_description(str(build.path))
    assert md.fmiVersion == "2.0" and md.modelExchange is None
    cs = md.coSimulation
    assert cs.modelIdentifier == build.model_identifier
    assert cs.canGetAndSetFMUstate and cs.canSerializeFMUstate
    expected = controller_variables(K)
    assert [v.name for v in md.modelVariables] == [v.name for v in expected]  # one list, one order
    variables = {v.name: v for v in md.modelVariables}
    for ref in expected:
        var = variables[ref.name]
        assert (var.causality, var.type, var.description) == (ref.causality, ref.type, ref.description), ref.name
        assert (var.unit or "") == ref.unit, ref.name
        if ref.causality == "output":
            assert (var.variability, var.initial) == ("discrete", "calculated"), ref.name
        else:
            assert float(var.start) == pytest.approx(ref.start, rel=1e-15), ref.name  # pythonfmu writes 16 digits
        if ref.causality == "parameter":
            assert var.variability == "fixed", ref.name
    for name, (causality, unit) in INTERFACE.items():
        assert (variables[name].causality, variables[name].unit) == (causality, unit), name
    for name in INTEGERS:
        assert variables[name].type == "Integer", name
    for par in PARAMETERS:  # the robot's parameters: same names, defaults and units as the plant's
        var = variables[par.name]
        assert var.causality == "parameter" and float(var.start) == par.default, par.name
        assert var.unit == (par.unit or None), par.name
    defaults = RollingController.from_model(SnakeModel(k=K)).settings  # the library's, schedule resolved
    for name in ("q_theta", "t_end", "s_h_start", "s_h_end", "horizon", "n_horizon", "kmax", "model"):
        assert float(variables[name].start) == pytest.approx(float(getattr(defaults, name)), rel=1e-15), name
    outputs = {v.name for v in md.modelVariables if v.causality == "output"}
    assert {u.variable.name for u in md.outputs} == outputs
    assert {u.variable.name for u in md.initialUnknowns} == outputs
    assert {u.name for u in md.unitDefinitions} >= {"rad", "rad/s", "rad/s2", "m", "s"}
    assert {c.name for c in md.logCategories} >= {"logStatusWarning", "logStatusError"}


# -- Initialization Mode ----------------------------------------------------------------

def test_outputs_in_initialization_mode_follow_the_parameters_set_so_far(open_fmu, functions):
    """Importers (libcosim, Ecos) read s_h and psi0_ref in Initialization Mode
    and pass s_h on to the plant: the schedule's values for the parameters set
    so far, at the start time; u and the counters are 0 until the first doStep."""
    fmu = open_fmu("init_outputs")
    fmu.slave.setupExperiment(startTime=2.0)
    fmu.slave.enterInitializationMode()
    library = RollingController(functions, ControllerSettings())
    u, s_h, psi0_ref, fallbacks, lost = get(fmu, "u", "s_h", "psi0_ref", "fallbacks", "control_lost")
    assert (u, fallbacks, lost) == (0.0, 0, 0)
    assert s_h == pytest.approx(library.s_h(2.0), rel=1e-12)
    assert psi0_ref == pytest.approx(library.psi0_ref(2.0), rel=1e-12)
    assert s_h > functions.s_h_range_values[0]  # not the 0 a plant would reject
    fmu.set_parameters({"t_start": 1.0, "t_end": 5.0})
    other = RollingController(functions, ControllerSettings(t_start=1.0, t_end=5.0))
    assert get(fmu, "s_h", "psi0_ref") == pytest.approx([other.s_h(2.0), other.psi0_ref(2.0)], rel=1e-12)
    fmu.slave.exitInitializationMode()
    assert get(fmu, "s_h") == pytest.approx([other.s_h(2.0)], rel=1e-12)


# -- bad input ----------------------------------------------------------------------------

@pytest.mark.parametrize("name, value", [
    ("q_theta", -1.0), ("r", 0.0), ("q_psi0", math.nan), ("t_end", -1.0), ("horizon", -1.0),
    ("zeta", 0.0), ("mode", 2), ("s_h_start", 5.0), ("s_h_end", 2.0), ("l0", -0.07),
])
def test_a_bad_parameter_gives_an_error_naming_it_and_reset_makes_the_instance_usable(open_fmu, name, value):
    """Refused where it is set or at fmi2ExitInitializationMode, with fmi2Error (not
    fmi2Fatal) and a message naming the parameter; after a failed initialisation
    doStep is refused; fmi2Reset makes the instance usable again."""
    fmu = open_fmu(f"bad_{name}")
    fmu.slave.setupExperiment(startTime=0.0)
    fmu.slave.enterInitializationMode()
    try:
        fmu.set_parameters({name: value})
    except FMICallException as refused:
        assert refused.status == FMI_ERROR
        assert name in fmu.log_text(), fmu.log_text()
    else:
        messages = expect_error(fmu, fmu.slave.exitInitializationMode)
        assert any(name in text for text in messages), messages
        assert any("not allowed in state" in text for text in expect_error(fmu, fmu.slave.doStep, 0.0, DT))
    fmu.slave.reset()
    fmu.initialize(0.0, [0.0, 0.0, 0.0, 0.0])
    assert fmu.step_status(0.0, DT, [0.0, 0.0, 0.0, 0.0]) == FMI_OK


def test_parameters_are_fixed_after_initialisation(open_fmu):
    x0 = [0.01, 0.0, 0.0, 0.0]
    changed, unchanged = open_fmu("changed"), open_fmu("unchanged")
    for fmu in (changed, unchanged):
        fmu.initialize(0.0, x0, {"mode": 1})
    for name, value in (("q_theta", 1.0), ("mode", 0)):
        expect_error(changed, changed.set_parameters, {name: value})
    assert get(changed, "q_theta", "mode") == get(unchanged, "q_theta", "mode")
    np.testing.assert_array_equal(run(changed, 0.0, 5), run(unchanged, 0.0, 5))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_input_discards_the_step_holds_u_and_the_next_step_goes_on(open_fmu, functions, bad):
    fmu = open_fmu("non_finite")
    x = [0.01, functions.psi0_ref(0.35), 0.0, 0.0]
    fmu.initialize(0.0, x, {"mode": 1})
    for k in range(5):
        held = fmu.step(k * DT, DT, x)["u"]
    logged = len(fmu.messages)
    with pytest.raises(FMICallException) as discarded:
        fmu.step_status(5 * DT, DT, [x[0], bad, *x[2:]])
    assert discarded.value.status == FMI_DISCARD
    assert any(status == "DISCARD" for status, _ in fmu.messages[logged:]), fmu.messages[logged:]
    outputs = fmu.outputs()
    assert outputs["u"] == held and all(math.isfinite(v) for v in outputs.values())
    # the discarded step left the controller as it was: the next finite sample steps normally
    assert fmu.step_status(5 * DT, DT, x) == FMI_OK
    assert all(math.isfinite(v) for v in fmu.outputs().values())


# -- FMU state ------------------------------------------------------------------------------

def test_fmu_state_round_trip_in_place_and_serialised_into_another_instance(open_fmu):
    """The state is the whole controller (U, its history, the step counter) and its
    parameters: restored in place it repeats the run bit for bit; serialised into an
    instance initialised with other parameters, that instance continues as the
    source and reads the source's parameters."""
    source = open_fmu("source")
    source.initialize(0.0, drift(0.0), {"mode": 1, "q_theta": 2e5})
    run(source, 0.0, 30)
    state = source.slave.getFMUstate()
    data = source.slave.serializeFMUstate(state)
    expected = run(source, 0.3, 20)
    source.slave.setFMUstate(state)
    np.testing.assert_array_equal(run(source, 0.3, 20), expected)
    source.slave.freeFMUstate(state)

    target = open_fmu("target")
    target.initialize(0.0, drift(0.0), {"mode": 1})
    restored = target.slave.deSerializeFMUstate(data)
    target.slave.setFMUstate(restored)
    target.slave.freeFMUstate(restored)
    assert get(target, "q_theta", "mode") == [2e5, 1]
    np.testing.assert_array_equal(run(target, 0.3, 20), expected)

    # the restore carried the controller's history: one started afresh at the saved
    # point (zero-horizon start) commands something else
    fresh = open_fmu("fresh")
    fresh.initialize(0.3, drift(0.3), {"mode": 1, "q_theta": 2e5, "t_start": 0.0})
    assert abs(fresh.step(0.3, DT, drift(0.3))["u"] - expected[0, 0]) > 1e-6


@pytest.mark.parametrize("source_mode, target_mode", [(1, 0), (0, 1)], ids=["nmpc_into_nslqc", "nslqc_into_nmpc"])
def test_a_serialised_state_restores_into_an_instance_of_the_other_mode(open_fmu, source_mode, target_mode):
    """The state carries the parameters: an instance initialised as NSLQC takes an
    NMPC state (and the reverse) and continues as the source, in the source's mode."""
    source = open_fmu("source")
    source.initialize(0.0, drift(0.0), {"mode": source_mode})
    run(source, 0.0, 20)
    data = source.slave.serializeFMUstate(source.slave.getFMUstate())
    expected = run(source, 0.2, 20)
    target = open_fmu("target")
    target.initialize(0.0, drift(0.0), {"mode": target_mode})
    run(target, 0.0, 5)
    restored = target.slave.deSerializeFMUstate(data)
    target.slave.setFMUstate(restored)
    target.slave.freeFMUstate(restored)
    assert get(target, "mode") == [source_mode]
    continued = run(target, 0.2, 20)
    np.testing.assert_array_equal(continued, expected)
    assert np.any(continued[:, 2] != 0) == (source_mode == 1)  # the NMPC's residual, 0 for NSLQC


def test_an_fmu_state_of_an_nmpc_instance_restores_into_an_nslqc_instance(open_fmu):
    """The fmi2FMUstate itself (not serialised) of one instance, given to another
    instance of the same loaded FMU initialised in the other mode: it carries the
    parameters, so that instance continues as the source."""
    source = open_fmu("source")
    target = open_fmu("target", unzip_dir=source.unzip_dir)  # one loaded binary
    source.initialize(0.0, drift(0.0), {"mode": 1})
    target.initialize(0.0, drift(0.0), {"mode": 0})
    run(source, 0.0, 20)
    state = source.slave.getFMUstate()
    expected = run(source, 0.2, 20)
    target.slave.setFMUstate(state)
    source.slave.freeFMUstate(state)
    assert get(target, "mode") == [1]
    np.testing.assert_array_equal(run(target, 0.2, 20), expected)


def test_corrupt_or_truncated_serialised_state_is_refused_with_a_message(open_fmu):
    fmu = open_fmu("corrupt")
    fmu.initialize(0.0, drift(0.0), {"mode": 1})
    run(fmu, 0.0, 3)
    data = fmu.slave.serializeFMUstate(fmu.slave.getFMUstate())
    corrupt = bytearray(data)
    corrupt[0] ^= 0xFF
    assert any("not a serialised state" in text
               for text in expect_error(fmu, fmu.slave.deSerializeFMUstate, bytes(corrupt)))
    expect_error(fmu, fmu.slave.deSerializeFMUstate, data[:-1])
    assert fmu.step_status(3 * DT, DT, drift(3 * DT)) == FMI_OK  # still usable


# -- loss of control, reset, instances, memory -----------------------------------------------

def test_control_lost_is_declared_once_with_a_warning_and_latched_until_reset(open_fmu, functions):
    """The declared loss: a measured state beyond the rule gives fmi2Warning with one
    logStatusWarning message at that step, the Integer output control_lost 1 from
    there on (0 before), and 0 again after fmi2Reset and a new initialisation."""
    psi = functions.psi0_ref(0.35)
    up, falling = [0.0, psi, 0.0, 0.0], [1.5, psi, 1.0, 0.0]   # 1.5 + 0.1 * 1.0 >= pi/2
    fmu = open_fmu("lost")
    fmu.initialize(0.0, up, {"mode": 1})
    statuses, lost = [], []
    for k, x in enumerate((up, up, falling, up, up)):
        statuses.append(fmu.step_status(k * DT, DT, x))
        lost.append(get(fmu, "control_lost")[0])
    assert statuses == [FMI_OK, FMI_OK, FMI_WARNING, FMI_OK, FMI_OK] and lost == [0, 0, 1, 1, 1]
    declared = [record for record in fmu.records if "control lost" in record[2]]
    assert len(declared) == 1 and declared[0][:2] == ("WARNING", "logStatusWarning"), declared
    assert f"t = {2 * DT:g} s" in declared[0][2]
    fmu.slave.reset()
    fmu.initialize(0.0, up, {"mode": 1})
    assert get(fmu, "control_lost") == [0]
    assert fmu.step_status(0.0, DT, up) == FMI_OK and get(fmu, "control_lost") == [0]


def test_reset_brings_back_the_start_values_and_repeats_the_run(open_fmu):
    fmu = open_fmu("reset")
    start_q_theta = float(fmu.variables["q_theta"].start)
    fmu.initialize(0.0, drift(0.0), {"mode": 1, "q_theta": 2e5})
    first = run(fmu, 0.0, 30)
    fmu.slave.reset()
    fmu.slave.setupExperiment(startTime=0.0)
    fmu.slave.enterInitializationMode()
    assert get(fmu, "q_theta", "u", "fallbacks") == [start_q_theta, 0.0, 0]
    fmu.set_parameters({"mode": 1, "q_theta": 2e5})
    fmu.set_state_inputs(drift(0.0))
    fmu.slave.exitInitializationMode()
    np.testing.assert_array_equal(run(fmu, 0.0, 30), first)


def test_two_instances_stepped_in_turn_give_what_each_gives_alone(open_fmu):
    weights = (1e5, 3e5)
    alone = {}
    for q in weights:
        fmu = open_fmu(f"alone_{q:g}")
        fmu.initialize(0.0, drift(0.0), {"mode": 1, "q_theta": q})
        alone[q] = run(fmu, 0.0, 20)
    assert np.max(np.abs(alone[weights[0]][:, 0] - alone[weights[1]][:, 0])) > 1e-6  # distinguishable
    first = open_fmu("first")
    second = open_fmu("second", unzip_dir=first.unzip_dir)  # one extracted folder, one loaded binary
    pair = {weights[0]: first, weights[1]: second}
    for q, fmu in pair.items():
        fmu.initialize(0.0, drift(0.0), {"mode": 1, "q_theta": q})
    rows = {q: [] for q in weights}
    for k in range(20):
        for q, fmu in pair.items():
            rows[q].append(run(fmu, k * DT, 1)[0])
    for q in weights:
        np.testing.assert_array_equal(np.array(rows[q]), alone[q])


def test_instantiate_initialise_step_free_cycles_through_one_importer_object_do_not_grow_memory(build, open_fmu):
    """The importer frees an instance and instantiates again through the same fmpy
    FMU2Slave (the library stays loaded): resident memory stays flat."""
    from test_plant_fmu import _resident_bytes

    fmu = open_fmu("cycles")
    slave = fmu.slave
    inputs = [fmu.variables[n].valueReference for n in STATE_NAMES]
    t_end = fmu.variables["t_end"].valueReference
    callbacks = fmu.driver.callbacks  # the driver's logger and allocator, kept alive by it

    def cycle():
        slave.fmi2FreeInstance(slave.component)  # not freeInstance(): keep the library loaded
        slave.instantiate(callbacks=callbacks, loggingOn=False)
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.setReal([t_end], [0.2])  # a short schedule: a small Riccati sweep per cycle
        slave.exitInitializationMode()
        slave.setReal(inputs, [0.01, 0.0, 0.0, 0.0])
        slave.doStep(0.0, DT)
        state = slave.getFMUstate()
        slave.serializeFMUstate(state)
        slave.freeFMUstate(state)
        slave.terminate()

    for _ in range(30):
        cycle()
    gc.collect()
    before = _resident_bytes()
    for _ in range(build.cycles):
        cycle()
    gc.collect()
    growth = _resident_bytes() - before
    assert growth < build.rss_bound, f"RSS grew by {growth} bytes over {build.cycles} cycles"
