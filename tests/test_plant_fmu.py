"""SnakePassiveJoint.fmu: build, FMI conformance, agreement with the Python model, bad input.

The FMU is built once per session (through build_fmu.py's entry point) into a
temporary folder; each test works on the extracted FMU.
"""
from __future__ import annotations

import ctypes
import gc
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import c_driver_support
import system_deps
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, fmi2Error, fmi2LastSuccessfulTime)
from fmpy.util import read_csv, read_ref_opt_file, validate_result
from fmpy.validation import validate_fmu

import build_fmu
from fmu_src.model import snake_model as model
from fmu_src.plant import build as plant_fmu
from instance_support import DriverInstance, expect_error, freed_after_test

STATES = model.STATE_NAMES


# ---------------------------------------------------------------------------
# fixtures and helpers
# ---------------------------------------------------------------------------

@pytest.fixture(scope="session")
def build_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("plant_build")
    build_fmu.main(["--out", str(out), "--only", "plant"])
    return out


@pytest.fixture(scope="session")
def fmu_path(build_dir):
    return build_dir / "SnakePassiveJoint.fmu"


@pytest.fixture(scope="session")
def unzipdir(fmu_path, tmp_path_factory):
    return Path(extract(fmu_path, tmp_path_factory.mktemp("plant_unzipped")))


@pytest.fixture(scope="session")
def md(unzipdir):
    return read_model_description(unzipdir)


@pytest.fixture(scope="session")
def vrs(md):
    return {v.name: v.valueReference for v in md.modelVariables}


@pytest.fixture(scope="session")
def scenario():
    return plant_fmu.cross_check_scenario()


@pytest.fixture(scope="session")
def reference(scenario):
    return plant_fmu.reference_solution(scenario)


class Instance(DriverInstance):
    """The plant through the project's FMU driver (tests/instance_support.py)."""

    def __init__(self, unzipdir, md, kind="CoSimulation", name="instance", logging_on=False):
        super().__init__(unzipdir, md, "plant", kind, name, logging_on)

    def set(self, **values):
        self.fmu.setReal([self.vr[n] for n in values], list(values.values()))

    def get(self, *names):
        return self.fmu.getReal([self.vr[n] for n in names])


@pytest.fixture
def instance(unzipdir, md):
    """Factory of instances that are all freed after the test."""
    yield from freed_after_test(lambda *args, **kwargs: Instance(unzipdir, md, *args, **kwargs))


def raw_call(inst: Instance, function: str, *args) -> int:
    """Status of an FMI function called straight through ctypes."""
    return getattr(inst.fmu.dll, function)(ctypes.c_void_p(inst.fmu.component), *args)


def co_simulate(inst: Instance, scenario, t_start=0.0, t_stop=plant_fmu.STOP_TIME, step=plant_fmu.OUTPUT_INTERVAL):
    """fmi2DoStep over [t_start, t_stop] with the scenario's held inputs; states at every step."""
    n = int(round((t_stop - t_start) / step))
    rows = []
    for i in range(n):
        t = t_start + i * step
        hold = min(int(np.searchsorted(scenario.hold_times, t + 1e-9, side="right")) - 1, len(scenario.u) - 1)
        inst.set(u=float(scenario.u[hold]), s_h=float(scenario.s_h[hold]))
        inst.fmu.doStep(currentCommunicationPoint=t, communicationStepSize=step)
        rows.append(inst.get(*STATES))
    return np.array(rows)


def max_error(result, reference, names, mask=None):
    mask = np.ones(len(reference), bool) if mask is None else mask
    return {n: float(np.max(np.abs(result[n][mask] - reference[n][mask]))) for n in names}


# ---------------------------------------------------------------------------
# model description and build
# ---------------------------------------------------------------------------

def test_validate_fmu_reports_no_problem(fmu_path):
    assert validate_fmu(str(fmu_path)) == []


def test_model_description_interface(md):
    variables = {v.name: v for v in md.modelVariables}
    assert md.numberOfEventIndicators == 0
    assert md.modelExchange is not None and md.coSimulation is not None
    assert md.coSimulation.canHandleVariableCommunicationStepSize
    assert md.modelExchange.providesDirectionalDerivative and md.coSimulation.canSerializeFMUstate
    assert (md.defaultExperiment.startTime, md.defaultExperiment.stopTime) == ("0", "10")
    expected = {"u": ("input", "rad/s2"), "s_h": ("input", "m"), "theta": ("output", "rad"),
                "psi0": ("output", "rad"), "dtheta": ("output", "rad/s"), "dpsi0": ("output", "rad/s"),
                "psi0_ref": ("output", "rad"), "head_z": ("output", "m"), "damping": ("parameter", "N.m.s/rad"),
                "friction": ("parameter", "N.m"), "cs_max_step": ("parameter", "s")}
    for name, (causality, unit) in expected.items():
        assert (variables[name].causality, variables[name].unit) == (causality, unit), name
    for par in model.PARAMETERS:
        assert variables[par.name].causality == "parameter"
        assert float(variables[par.name].start) == par.default
        assert variables[par.name].description
    assert {u.name for u in md.unitDefinitions} >= {"rad", "rad/s", "rad/s2", "m", "s", "kg", "N.m.s/rad", "N.m"}
    # four states with der() variables, start values settable
    derivatives = [u.variable for u in md.derivatives]
    assert [d.name for d in derivatives] == [f"der({s})" for s in STATES]
    assert [d.derivative.name for d in derivatives] == list(STATES)
    assert all(variables[s].initial == "exact" for s in STATES)
    assert float(variables["s_h"].start) == pytest.approx(0.35)


def test_model_structure_dependencies(md):
    def names(unknown):
        return {v.name for v in unknown.dependencies}

    derivatives = {u.variable.name: u for u in md.derivatives}
    assert names(derivatives["der(theta)"]) == {"dtheta"}
    assert names(derivatives["der(psi0)"]) == {"dpsi0"}
    assert names(derivatives["der(dpsi0)"]) == {"u"}
    assert names(derivatives["der(dtheta)"]) == {"theta", "psi0", "dtheta", "dpsi0", "u", "s_h"}
    outputs = {u.variable.name: u for u in md.outputs}
    assert set(outputs) == set(STATES) | {"psi0_ref", "head_z"}
    assert names(outputs["psi0_ref"]) == {"s_h"}
    assert names(outputs["head_z"]) == {"theta", "psi0", "s_h"}
    assert all(names(outputs[s]) == set() for s in STATES)
    initial = {u.variable.name: u for u in md.initialUnknowns}
    assert set(initial) == {f"der({s})" for s in STATES} | {"psi0_ref", "head_z"}
    assert {"h_c", "w_c", "l0"} <= names(initial["psi0_ref"])  # parameters are knowns at initialization
    assert "g" in names(initial["der(dtheta)"])


def test_fmu_contains_complete_sources(unzipdir, md):
    sources = {p.name for p in (unzipdir / "sources").iterdir()}
    listed = md.buildConfigurations[0].sourceFileSets[0].sourceFiles
    assert set(listed) <= sources
    assert {"fmi2Functions.h", "fmi_core.h", "fmu_model.h", "fmu_instance.h", "snake_generated.h", "model_config.h", "model.c", "all.c"} <= sources
    assert (unzipdir / "binaries" / "linux64" / "SnakePassiveJoint.so").is_file()


def test_only_the_fmi_api_is_exported(unzipdir):
    symbols = subprocess.run(["nm", "-D", "--defined-only",
                              str(unzipdir / "binaries" / "linux64" / "SnakePassiveJoint.so")],
                             capture_output=True, text=True, check=True).stdout.split()
    exported = {s for s in symbols if s.startswith(("fmi", "snake", "MODEL", "casadi"))}
    assert exported and all(s.startswith("fmi2") for s in exported), exported


def test_wrapper_and_model_compile_without_warnings(unzipdir):
    sources = unzipdir / "sources"
    completed = subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-fsyntax-only",
                                "-I", str(sources), *[str(sources / name) for name in
                                                      ("fmi_core.c", "fmu_instance.c", "fmi2Functions.c", "model.c")]],
                               capture_output=True, text=True)
    assert completed.returncode == 0, completed.stderr


def test_unity_source_with_prefix_exports_only_prefixed_names(unzipdir, tmp_path):
    """sources/all.c with FMI2_FUNCTION_PREFIX: every global symbol is the
    prefixed FMI API or a generated function named after the model, so two
    FMUs' sources link into one importer."""
    sources = unzipdir / "sources"
    obj = tmp_path / "all.o"
    subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-Wno-unused-parameter",
                    "-c", "-DFMI2_FUNCTION_PREFIX=SnakePassiveJoint_", "-I", str(sources), str(sources / "all.c"),
                    "-o", str(obj)], check=True, capture_output=True, text=True)
    symbols = subprocess.run(["nm", "--defined-only", "-g", str(obj)], capture_output=True, text=True,
                             check=True).stdout.split()[2::3]
    assert "SnakePassiveJoint_fmi2Instantiate" in symbols
    assert all(s.startswith(("SnakePassiveJoint_fmi2", "snake_")) for s in symbols), symbols


def test_build_for_another_passive_joint(tmp_path):
    path = plant_fmu.build_plant_fmu(tmp_path, k=4)
    md4 = read_model_description(path)
    s_h = next(v for v in md4.modelVariables if v.name == "s_h")
    assert float(s_h.start) == pytest.approx(4 * 0.07)
    assert "k = 4" in md4.description
    result = simulate_fmu(str(path), fmi_type="CoSimulation", stop_time=0.5, output=["theta", "psi0_ref"])
    assert np.all(np.isfinite(result["theta"]))


# ---------------------------------------------------------------------------
# agreement with the Python model
# ---------------------------------------------------------------------------

def test_model_exchange_with_cvode_matches_python_model(unzipdir, scenario, reference):
    result = simulate_fmu(str(unzipdir), fmi_type="ModelExchange", solver="CVode", relative_tolerance=1e-10,
                          stop_time=plant_fmu.STOP_TIME, output_interval=plant_fmu.OUTPUT_INTERVAL,
                          record_events=False, input=scenario.fmpy_input(), output=list(plant_fmu.REFERENCE_COLUMNS))
    np.testing.assert_allclose(result["time"], reference["time"], atol=1e-12)
    errors = max_error(result, reference, ("theta", "psi0"))
    assert errors["theta"] < 1e-6 and errors["psi0"] < 1e-6, errors
    # input-dependent outputs: an ME importer samples them after the input step
    # at the hold times, the reference just before; compare between them
    between_steps = ~np.isclose(np.mod(reference["time"] + 1e-9, plant_fmu.INPUT_HOLD), 1e-9, atol=1e-7)
    errors = max_error(result, reference, ("psi0_ref", "head_z"), between_steps)
    assert max(errors.values()) < 1e-6, errors


def test_co_simulation_matches_python_model(unzipdir, scenario, reference):
    result = simulate_fmu(str(unzipdir), fmi_type="CoSimulation", stop_time=plant_fmu.STOP_TIME,
                          output_interval=plant_fmu.OUTPUT_INTERVAL, input=scenario.fmpy_input(),
                          output=list(plant_fmu.REFERENCE_COLUMNS))
    errors = max_error(result, reference, plant_fmu.REFERENCE_COLUMNS)
    assert errors["theta"] < 1e-6 and errors["psi0"] < 1e-6, errors
    assert max(errors.values()) < 1e-5, errors
    assert np.ptp(reference["theta"]) > 1.0  # the run is not trivially at rest


def test_co_simulation_variable_steps_and_internal_step_parameter(instance):
    """Irregular communication steps give the RK4 (<= cs_max_step) result;
    cs_max_step is honoured: a coarse internal step is visibly less accurate."""
    u, s_h = 0.3, 0.6
    snake = model.SnakeModel()
    from scipy.integrate import solve_ivp
    x0 = [0.0, snake.psi0_ref(s_h), 0.0, 0.0]
    exact = solve_ivp(lambda t, x: snake.rhs(x, u, s_h), (0, 2.0), x0, method="DOP853", rtol=1e-12,
                      atol=1e-12).y[:, -1]
    steps = np.tile([0.013, 0.0005, 0.0865, 0.1], 10)  # sums to 2 s
    final = {}
    for max_step in (1e-3, 0.05):
        inst = instance()
        inst.initialize(u=u, s_h=s_h, psi0=x0[1], cs_max_step=max_step)
        t = 0.0
        for h in steps:
            inst.fmu.doStep(currentCommunicationPoint=t, communicationStepSize=float(h))
            t += float(h)
        assert inst.fmu.getRealStatus(fmi2LastSuccessfulTime) == pytest.approx(2.0)
        final[max_step] = np.array(inst.get(*STATES))
    fine_error = np.max(np.abs(final[1e-3] - exact))
    coarse_error = np.max(np.abs(final[0.05] - exact))
    assert fine_error < 1e-7
    assert coarse_error > 100 * fine_error


def test_rebuilt_from_sources_gives_the_same_results(unzipdir, tmp_path, scenario, reference, monkeypatch):
    from fmpy.build import build_platform_binary

    # fmpy calls `cmake`; the PyPI cmake that fmpy depends on lives next to python
    monkeypatch.setenv("PATH", str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", ""))

    rebuilt = tmp_path / "rebuilt"
    shutil.copytree(unzipdir, rebuilt)
    shutil.rmtree(rebuilt / "binaries")
    (tmp_path / "cmake").mkdir()
    build_platform_binary(rebuilt, build_dir=tmp_path / "cmake")
    assert (rebuilt / "binaries" / "linux64" / "SnakePassiveJoint.so").is_file()
    kwargs = dict(stop_time=plant_fmu.STOP_TIME, output_interval=plant_fmu.OUTPUT_INTERVAL,
                  input=scenario.fmpy_input(), output=list(plant_fmu.REFERENCE_COLUMNS))
    original = simulate_fmu(str(unzipdir), fmi_type="CoSimulation", **kwargs)
    again = simulate_fmu(str(rebuilt), fmi_type="CoSimulation", **kwargs)
    assert max(max_error(again, original, plant_fmu.REFERENCE_COLUMNS).values()) < 1e-9
    errors = max_error(again, reference, ("theta", "psi0"))
    assert max(errors.values()) < 1e-6
    me = simulate_fmu(str(rebuilt), fmi_type="ModelExchange", relative_tolerance=1e-10, record_events=False,
                      **kwargs)
    assert max(max_error(me, reference, ("theta", "psi0")).values()) < 1e-6


def test_cross_check_files(build_dir, unzipdir):
    stem = build_dir / "SnakePassiveJoint"
    opts = read_ref_opt_file(f"{stem}_ref.opt")
    assert (opts["StartTime"], opts["StopTime"]) == (0.0, 10.0)
    inputs = read_csv(f"{stem}_in.csv")
    reference = read_csv(f"{stem}_ref.csv")
    assert inputs.dtype.names == ("time", "u", "s_h")
    assert reference.dtype.names == ("time",) + plant_fmu.REFERENCE_COLUMNS
    assert inputs["s_h"].min() >= 0.35 and inputs["s_h"].max() <= 2 * math.pi * 0.13463
    for fmi_type in ("ModelExchange", "CoSimulation"):
        result = simulate_fmu(str(unzipdir), fmi_type=fmi_type, start_time=opts["StartTime"],
                              stop_time=opts["StopTime"], output_interval=opts["StepSize"],
                              relative_tolerance=opts["RelTol"], input=inputs,
                              output=list(plant_fmu.REFERENCE_COLUMNS))
        assert validate_result(result, reference, stop_time=opts["StopTime"]) == 0, fmi_type


# ---------------------------------------------------------------------------
# FMI features
# ---------------------------------------------------------------------------

def test_directional_derivatives_match_finite_differences(instance):
    inst = instance("ModelExchange")
    inst.initialize(u=0.4, s_h=0.6, damping=0.02)
    inst.fmu.enterContinuousTimeMode()
    x = np.array([0.3, 0.5, 0.2, -0.1])
    inst.fmu.setContinuousStates(x.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), 4)
    unknowns = [f"der({s})" for s in STATES] + ["psi0_ref", "head_z", "theta"]
    knowns = list(STATES) + ["u", "s_h"]

    def unknown_values(x_values, inputs):
        inst.fmu.setContinuousStates(x_values.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), 4)
        inst.set(**inputs)
        return np.array(inst.get(*unknowns))

    inputs = {"u": 0.4, "s_h": 0.6}
    for known in knowns:
        analytic = np.array(inst.fmu.getDirectionalDerivative([inst.vr[n] for n in unknowns],
                                                              [inst.vr[known]], [1.0]))
        step = 1e-6
        if known in STATES:
            dx = np.zeros(4)
            dx[STATES.index(known)] = step
            plus, minus = unknown_values(x + dx, inputs), unknown_values(x - dx, inputs)
        else:
            plus = unknown_values(x, {**inputs, known: inputs[known] + step})
            minus = unknown_values(x, {**inputs, known: inputs[known] - step})
        unknown_values(x, inputs)
        numeric = (plus - minus) / (2 * step)
        np.testing.assert_allclose(analytic, numeric, rtol=1e-6, atol=1e-6, err_msg=f"d/d{known}")
    # a seed over several knowns is the sum of the single ones
    combined = inst.fmu.getDirectionalDerivative([inst.vr["der(dtheta)"]], [inst.vr["theta"], inst.vr["u"]],
                                                 [2.0, -1.0])[0]
    single = [inst.fmu.getDirectionalDerivative([inst.vr["der(dtheta)"]], [inst.vr[n]], [1.0])[0]
              for n in ("theta", "u")]
    assert combined == pytest.approx(2 * single[0] - single[1], rel=1e-12)


def test_directional_derivative_with_respect_to_a_parameter(instance):
    """In Initialization Mode parameters are knowns too: d der(dtheta)/d damping = -dtheta/m."""
    inst = instance("ModelExchange")
    inst.fmu.setupExperiment()
    inst.fmu.enterInitializationMode()
    inst.set(dtheta=0.7, s_h=0.5)
    d = inst.fmu.getDirectionalDerivative([inst.vr["der(dtheta)"]], [inst.vr["damping"]], [1.0])[0]
    snake = model.SnakeModel()
    m, _, _ = snake.eom([0, 0, 0.7, 0], 0.5)
    assert d == pytest.approx(-0.7 / m, rel=1e-10)


def test_fmu_state_round_trip(instance, scenario):
    inst = instance()
    inst.initialize()
    co_simulate(inst, scenario, 0.0, 5.0)
    saved = inst.fmu.getFMUstate()
    first = co_simulate(inst, scenario, 5.0, 10.0)
    inst.fmu.setFMUstate(saved)
    assert inst.fmu.getRealStatus(fmi2LastSuccessfulTime) == pytest.approx(5.0)
    second = co_simulate(inst, scenario, 5.0, 10.0)
    np.testing.assert_array_equal(first, second)
    # overwriting an existing state and freeing it
    inst.fmu.fmi2GetFMUstate(inst.fmu.component, ctypes.byref(saved))
    inst.fmu.freeFMUstate(saved)
    assert not saved  # NULL after free


def test_fmu_state_round_trip_model_exchange(instance):
    inst = instance("ModelExchange")
    inst.initialize(u=0.2, s_h=0.5)
    inst.fmu.enterContinuousTimeMode()
    x = np.array([0.1, 0.2, 0.3, 0.4])
    inst.fmu.setContinuousStates(x.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), 4)
    saved = inst.fmu.getFMUstate()
    derivatives = inst.get(*[f"der({s})" for s in STATES])
    inst.set(u=-3.0)
    inst.fmu.setContinuousStates(np.zeros(4).ctypes.data_as(ctypes.POINTER(ctypes.c_double)), 4)
    inst.fmu.setFMUstate(saved)
    assert inst.get(*STATES) == list(x)
    assert inst.get(*[f"der({s})" for s in STATES]) == derivatives
    inst.fmu.freeFMUstate(saved)


def test_serialisation_round_trip(instance, scenario):
    source = instance(name="source")
    source.initialize()
    co_simulate(source, scenario, 0.0, 4.0)
    state = source.fmu.getFMUstate()
    data = source.fmu.serializeFMUstate(state)
    source.fmu.freeFMUstate(state)
    expected = co_simulate(source, scenario, 4.0, 6.0)
    # into a fresh instance, which continues exactly as the original
    target = instance(name="target")
    target.initialize()
    restored = target.fmu.deSerializeFMUstate(data)
    target.fmu.setFMUstate(restored)
    np.testing.assert_array_equal(co_simulate(target, scenario, 4.0, 6.0), expected)
    # deserialising into an existing state overwrites it in place
    again = target.fmu.deSerializeFMUstate(data, restored)
    assert again.value == restored.value
    target.fmu.freeFMUstate(restored)
    # corrupt, truncated or foreign bytes are rejected
    corrupt = bytearray(data)
    corrupt[0] ^= 0xFF
    expect_error(target, target.fmu.deSerializeFMUstate, bytes(corrupt), match="not a serialised state")
    expect_error(target, target.fmu.deSerializeFMUstate, data[:-1], match="bytes given")
    nan_values = bytearray(data)
    # the last value (cs_max_step), before the size of the (empty) model state
    nan_values[-16:-8] = np.array([np.nan]).tobytes()
    expect_error(target, target.fmu.deSerializeFMUstate, bytes(nan_values), match="corrupt")
    model_exchange = instance("ModelExchange", name="me")
    expect_error(model_exchange, model_exchange.fmu.deSerializeFMUstate, data, match="Co-Simulation")


def test_two_instances_with_different_parameters_are_independent(instance, scenario):
    def solo(**parameters):
        inst = instance(name="solo")
        inst.initialize(**parameters)
        return co_simulate(inst, scenario, 0.0, 3.0)

    default_alone, heavy_alone = solo(), solo(m0=0.3, damping=0.05)
    a, b = instance(name="a"), instance(name="b")
    a.initialize()
    b.initialize(m0=0.3, damping=0.05)
    rows_a, rows_b = [], []
    for i in range(300):  # interleaved steps
        t = i * 0.01
        hold = int(t / plant_fmu.INPUT_HOLD + 1e-9)
        for inst, rows in ((a, rows_a), (b, rows_b)):
            inst.set(u=float(scenario.u[hold]), s_h=float(scenario.s_h[hold]))
            inst.fmu.doStep(currentCommunicationPoint=t, communicationStepSize=0.01)
            rows.append(inst.get(*STATES))
    np.testing.assert_array_equal(np.array(rows_a), default_alone)
    np.testing.assert_array_equal(np.array(rows_b), heavy_alone)
    assert np.max(np.abs(default_alone - heavy_alone)) > 1e-3


def _resident_bytes():
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * 4096  # pages (4 KiB on x86-64 Linux)


def _heap_bytes_in_use():
    """glibc's count of allocated heap bytes (exact, unlike RSS, which does not
    grow while freed memory inside the heap can be reused); None elsewhere."""
    class MallInfo2(ctypes.Structure):
        _fields_ = [(name, ctypes.c_size_t) for name in
                    "arena ordblks smblks hblks hblkhd usmblks fsmblks uordblks fordblks keepcost".split()]

    mallinfo2 = getattr(ctypes.CDLL(None), "mallinfo2", None)
    if mallinfo2 is None:
        return None
    mallinfo2.restype = MallInfo2
    info = mallinfo2()
    return info.uordblks + info.hblkhd


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="RSS from /proc")
def test_instantiate_free_cycles_do_not_grow_memory(unzipdir, md):
    from fmpy import calloc, free

    fmu = FMU2Slave(guid=md.guid, unzipDirectory=str(unzipdir), modelIdentifier="SnakePassiveJoint",
                    instanceName="cycle")
    callbacks = fmi2CallbackFunctions()
    callbacks.logger = fmi2CallbackLoggerTYPE(lambda *args: None)
    callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
    callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)

    def cycle():
        fmu.instantiate(callbacks=callbacks)
        fmu.setupExperiment()
        fmu.enterInitializationMode()
        fmu.exitInitializationMode()
        fmu.doStep(0.0, 0.01)
        state = fmu.getFMUstate()
        fmu.serializeFMUstate(state)
        fmu.freeFMUstate(state)
        fmu.terminate()
        fmu.fmi2FreeInstance(fmu.component)  # not freeInstance(): keep the library loaded

    for _ in range(100):  # warm up allocator and ctypes caches
        cycle()
    gc.collect()
    rss_before, heap_before = _resident_bytes(), _heap_bytes_in_use()
    for _ in range(1000):
        cycle()
    gc.collect()
    rss_growth, heap_after = _resident_bytes() - rss_before, _heap_bytes_in_use()
    fmu.freeLibrary()
    # an instance holds ~1.5 KiB and an FMU state 240 bytes on the heap:
    # leaking either would add >= 240 kB over 1000 cycles
    assert rss_growth < 128 * 1024, f"RSS grew by {rss_growth} bytes over 1000 cycles"
    if heap_before is not None:
        heap_growth = heap_after - heap_before
        assert heap_growth < 16 * 1024, f"heap in use grew by {heap_growth} bytes over 1000 cycles"


def test_reset_restores_start_values_and_repeats_the_run(instance, scenario, md):
    inst = instance()
    inst.initialize(h_c=0.3)
    first = co_simulate(inst, scenario, 0.0, 2.0)
    inst.fmu.reset()
    starts = {v.name: float(v.start) for v in md.modelVariables if v.start is not None}
    inst.fmu.setupExperiment()
    inst.fmu.enterInitializationMode()
    names = [n for n in starts]
    assert inst.get(*names) == [starts[n] for n in names]  # h_c back to its default
    inst.set(h_c=0.3)
    inst.fmu.exitInitializationMode()
    np.testing.assert_array_equal(co_simulate(inst, scenario, 0.0, 2.0), first)


def test_log_categories(instance, md):
    inst = instance(logging_on=False)
    inst.initialize()
    inst.fmu.doStep(0.0, 0.01)
    assert inst.messages == []  # nothing but errors is logged while logging is off
    inst.fmu.setDebugLogging(True, ["logEvents"])  # just this category
    inst.fmu.doStep(0.01, 0.01)
    inst.fmu.terminate()
    categories = {cat for _, cat, _ in inst.messages}
    assert categories == {"logEvents"}
    inst.fmu.setDebugLogging(True, [c.name for c in md.logCategories])  # every declared one is known
    inst.fmu.reset()
    assert ("logCalls", "fmi2Reset") in [(cat, text) for _, cat, text in inst.messages]
    assert any(cat == "logEvents" and "reset" in text for _, cat, text in inst.messages)
    inst.fmu.setDebugLogging(False, ["logCalls"])
    count = len(inst.messages)
    inst.fmu.setupExperiment()
    assert len(inst.messages) == count
    expect_error(inst, inst.fmu.setDebugLogging, True, ["noSuchCategory"], match="noSuchCategory")
    inst.fmu.setDebugLogging(False, [])  # all off; errors are still reported
    expect_error(inst, inst.fmu.doStep, 0.0, 0.01)


# ---------------------------------------------------------------------------
# bad input: fmi2Error and a message, never a crash or a silent NaN
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["u", "s_h"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_inputs_are_rejected(instance, name, bad):
    inst = instance()
    inst.initialize()
    expect_error(inst, inst.set, **{name: bad}, match="finite")
    # rejected, not stored: the instance keeps working with finite values
    inst.fmu.doStep(0.0, 0.01)
    assert all(math.isfinite(v) for v in inst.get(*STATES, "psi0_ref", "head_z"))
    assert inst.get("u", "s_h") == [0.0, pytest.approx(0.35)]


@pytest.mark.parametrize("name", list(STATES))
def test_non_finite_start_states_are_rejected(instance, name):
    inst = instance()
    inst.fmu.setupExperiment()
    inst.fmu.enterInitializationMode()
    expect_error(inst, inst.set, **{name: math.nan}, match=name)
    inst.fmu.exitInitializationMode()
    inst.fmu.doStep(0.0, 0.01)
    assert all(math.isfinite(v) for v in inst.get(*STATES))


def test_non_finite_continuous_states_are_rejected(instance):
    inst = instance("ModelExchange")
    inst.initialize(s_h=0.5)
    inst.fmu.enterContinuousTimeMode()
    good = np.array([0.1, 0.2, 0.0, 0.0])
    inst.fmu.setContinuousStates(good.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), 4)
    bad = np.array([0.1, np.inf, 0.0, 0.0])
    expect_error(inst, inst.fmu.setContinuousStates, bad.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), 4,
                 match="psi0")
    assert inst.get(*STATES) == list(good)
    dx = np.zeros(4)
    inst.fmu.getDerivatives(dx.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), 4)
    assert np.all(np.isfinite(dx))
    expect_error(inst, inst.fmu.getDerivatives, dx.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), 3,
                 match="nx = 3")
    expect_error(inst, inst.fmu.setTime, math.nan, match="time")


@pytest.mark.parametrize("name", [p.name for p in model.PARAMETERS] + ["cs_max_step"])
def test_non_finite_parameters_are_rejected(instance, name):
    inst = instance()
    inst.fmu.setupExperiment()
    inst.fmu.enterInitializationMode()
    expect_error(inst, inst.set, **{name: math.inf}, match=name)
    expect_error(inst, inst.set, **{name: math.nan}, match=name)
    inst.fmu.exitInitializationMode()  # the defaults are still in place
    inst.fmu.doStep(0.0, 0.01)


def test_s_h_range_after_initialization(instance):
    inst = instance()
    inst.initialize()
    lo, hi = model.SnakeModel().s_h_range
    inst.set(s_h=lo - 0.5e-9)  # rounding tolerance
    inst.set(s_h=hi + 0.5e-9)
    for bad in (lo - 2e-9, hi + 2e-9, 0.0, 5.0):
        expect_error(inst, inst.set, s_h=bad, match="outside the valid range")
    assert inst.get("s_h") == [hi + 0.5e-9]  # the last accepted value
    inst.fmu.doStep(0.0, 0.01)
    assert all(math.isfinite(v) for v in inst.get(*STATES))


def test_s_h_range_checked_at_exit_initialization(instance):
    inst = instance()
    inst.fmu.setupExperiment()
    inst.fmu.enterInitializationMode()
    inst.set(s_h=0.2)  # accepted for now: l0 may still change
    expect_error(inst, inst.fmu.exitInitializationMode, match="outside the valid range")
    # cleanly unusable until reset
    expect_error(inst, inst.fmu.doStep, 0.0, 0.01, match="not allowed in state Error")
    inst.fmu.reset()
    inst.fmu.enterInitializationMode()
    inst.set(s_h=0.2, l0=0.04)  # k*l0 = 0.2: now valid
    inst.fmu.exitInitializationMode()
    inst.fmu.doStep(0.0, 0.01)


@pytest.mark.parametrize("parameters, message", [
    ({"l0": -0.07}, "l0 (link length) must be > 0"),
    ({"r0": 0.0}, "r0 (link radius) must be > 0"),
    ({"m0": -1.0}, "m0 (link mass) must be > 0"),
    ({"h_c": 0.0}, "h_c (gait height) must be > 0"),
    ({"n_links": 5.0}, "n_links must be > k = 5"),
    ({"l0": 0.2}, "k*l0 must be < 2*pi*r_c"),
    ({"damping": -0.1}, "damping must be >= 0"),
    ({"friction": -0.1}, "friction must be >= 0"),
    ({"cs_max_step": 0.0}, "cs_max_step = 0 must be > 0"),
])
@pytest.mark.parametrize("kind", ["CoSimulation", "ModelExchange"])
def test_invalid_robot_detected_at_exit_initialization(instance, kind, parameters, message):
    inst = instance(kind)
    inst.fmu.setupExperiment()
    inst.fmu.enterInitializationMode()
    inst.set(**parameters)
    expect_error(inst, inst.fmu.exitInitializationMode, match=message)
    # error state: values may be read, nothing computed, until fmi2Reset
    inst.get("theta")
    if kind == "CoSimulation":
        expect_error(inst, inst.fmu.doStep, 0.0, 0.01, match="Error")
    else:
        expect_error(inst, inst.fmu.enterContinuousTimeMode, match="Error")
    inst.fmu.reset()
    inst.fmu.enterInitializationMode()
    inst.fmu.exitInitializationMode()
    assert all(math.isfinite(v) for v in inst.get("der(dtheta)", "head_z"))


def test_diverging_step_enters_error_state_and_fmu_state_recovers(instance, scenario):
    """A finite but absurd input makes the states overflow: fmi2Error, no NaN
    handed out; a state saved earlier brings the instance back."""
    inst = instance()
    inst.initialize()
    saved = inst.fmu.getFMUstate()
    expected = co_simulate(inst, scenario, 0.0, 0.5)
    inst.fmu.setFMUstate(saved)
    inst.set(u=1e308)
    expect_error(inst, inst.fmu.doStep, 0.0, 0.01, match="non-finite")
    assert all(math.isfinite(v) for v in inst.get(*STATES))  # the states before the failed step
    expect_error(inst, inst.fmu.doStep, 0.0, 0.01, match="not allowed in state Error")
    inst.fmu.setFMUstate(saved)
    np.testing.assert_array_equal(co_simulate(inst, scenario, 0.0, 0.5), expected)
    inst.fmu.freeFMUstate(saved)

    me = instance("ModelExchange", name="me")
    me.initialize()
    me.fmu.enterContinuousTimeMode()
    fast = np.array([0.0, 0.0, 1e200, 1e200])  # finite, but the Coriolis terms overflow
    me.fmu.setContinuousStates(fast.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), 4)
    dx = np.zeros(4)
    expect_error(me, me.fmu.getDerivatives, dx.ctypes.data_as(ctypes.POINTER(ctypes.c_double)), 4,
                 match="der(")


def test_unknown_value_references_are_rejected(instance):
    inst = instance()
    inst.initialize()
    for call, args in ((inst.fmu.getReal, ([9999],)), (inst.fmu.setReal, ([9999], [1.0])),
                       (inst.fmu.getInteger, ([9999],)), (inst.fmu.setBoolean, ([0], [True])),
                       (inst.fmu.getString, ([0],))):
        expect_error(inst, call, *args, match="unknown value reference")
    # every variable has one type: Integer access to a Real is refused
    expect_error(inst, inst.fmu.getInteger, [0], match="theta (value reference 0) is a variable of type Real")
    expect_error(inst, inst.fmu.setInteger, [inst.vr["u"]], [1], match="of type Real, not Integer")
    expect_error(inst, inst.fmu.getDirectionalDerivative, [inst.vr["der(dtheta)"]], [777], [1.0],
                 match="unknown value reference 777")
    # known/unknown roles are checked too
    expect_error(inst, inst.fmu.getDirectionalDerivative, [inst.vr["u"]], [inst.vr["theta"]], [1.0],
                 match="cannot be an unknown")
    expect_error(inst, inst.fmu.setReal, [inst.vr["head_z"]], [1.0], match="computed variables cannot be set")
    # a call mixing valid and invalid references changes nothing
    expect_error(inst, inst.fmu.setReal, [inst.vr["u"], 9999], [1.0, 2.0])
    assert inst.get("u") == [0.0]
    inst.fmu.doStep(0.0, 0.01)


@pytest.mark.parametrize("step", [0.0, -0.01, math.nan, math.inf])
def test_non_positive_communication_steps_are_rejected(instance, step):
    inst = instance()
    inst.initialize()
    inst.fmu.doStep(0.0, 0.01)
    expect_error(inst, inst.fmu.doStep, 0.01, step, match="communicationStepSize")
    inst.fmu.doStep(0.01, 0.01)  # still usable, clock unchanged
    assert inst.fmu.getRealStatus(fmi2LastSuccessfulTime) == pytest.approx(0.02)


def test_steps_must_start_at_the_current_time(instance):
    inst = instance()
    inst.initialize(start_time=1.0)
    for t in (0.0, 1.5, 1.0 + 1e-6):
        expect_error(inst, inst.fmu.doStep, t, 0.01, match="currentCommunicationPoint")
    inst.fmu.doStep(1.0, 0.01)
    inst.fmu.doStep(1.01, 0.02)  # variable steps
    expect_error(inst, inst.fmu.doStep, 1.01, 0.01, match="currentCommunicationPoint")


def test_call_sequence_is_enforced(instance):
    inst = instance()
    expect_error(inst, inst.fmu.doStep, 0.0, 0.01, match="not allowed in state Instantiated")
    expect_error(inst, inst.fmu.getReal, [0], match="not allowed in state Instantiated")
    expect_error(inst, inst.fmu.exitInitializationMode, match="not allowed")
    inst.initialize()
    expect_error(inst, inst.fmu.exitInitializationMode, match="not allowed in state Step Complete")
    expect_error(inst, inst.fmu.setupExperiment, match="not allowed")
    expect_error(inst, inst.set, h_c=0.3, match="parameters are fixed")
    expect_error(inst, inst.set, theta=0.3, match="states are outputs")
    # Model Exchange functions of a Co-Simulation instance and vice versa (not
    # wrapped by fmpy for the other interface: called directly)
    assert raw_call(inst, "fmi2EnterContinuousTimeMode") == fmi2Error
    assert "only available for Model Exchange" in inst.errors()[-1]
    expect_error(inst, inst.fmu.setRealInputDerivatives, [8], [1], [0.0], match="not supported")
    inst.fmu.doStep(0.0, 0.01)
    inst.fmu.terminate()
    expect_error(inst, inst.fmu.doStep, 0.01, 0.01, match="not allowed in state Terminated")
    inst.get("theta")  # reading after terminate is allowed

    me = instance("ModelExchange", name="me")
    me.initialize()
    assert raw_call(me, "fmi2DoStep", ctypes.c_double(0.0), ctypes.c_double(0.01), 1) == fmi2Error
    assert "only available for Co-Simulation" in me.errors()[-1]
    me.fmu.enterContinuousTimeMode()
    expect_error(me, me.set, theta=1.0, match="fmi2SetContinuousStates")
    expect_error(me, me.fmu.newDiscreteStates, match="not allowed in state Continuous-Time Mode")


def test_wrong_guid_is_refused(unzipdir, md):
    fmu = FMU2Slave(guid="{00000000-0000-4000-8000-000000000000}", unzipDirectory=str(unzipdir),
                    modelIdentifier="SnakePassiveJoint", instanceName="wrong")
    with pytest.raises(Exception, match="Failed to instantiate"):
        fmu.instantiate()
    fmu.freeLibrary()


# ---------------------------------------------------------------------------
# C driver: the FMI API from C, under valgrind memcheck and AddressSanitizer
# ---------------------------------------------------------------------------

def test_c_driver_under_valgrind(unzipdir, tmp_path):
    system_deps.require_program("valgrind", "valgrind")
    c_driver_support.run_under_valgrind(unzipdir, tmp_path, "SnakePassiveJoint")


def test_c_driver_with_address_sanitizer(unzipdir, tmp_path):
    c_driver_support.run_with_address_sanitizer(unzipdir, tmp_path, "SnakePassiveJoint", plant_fmu.compile_binary,
                                                generated=["snake_generated.c"])


# ---------------------------------------------------------------------------
# shared wrapper: bounded work per call, messages of any length
# ---------------------------------------------------------------------------

def test_a_step_needing_too_many_substeps_is_refused_naming_the_limit(instance):
    """h = 1e6 s at cs_max_step = 1 ms would be 1e9 RK4 substeps in one
    uncancellable call; the wrapper refuses it at once and stays usable."""
    import time
    inst = instance()
    inst.initialize()
    started = time.perf_counter()
    expect_error(inst, inst.fmu.doStep, 0.0, 1e6, match=f"more than the limit of {plant_fmu.MAX_SUBSTEPS} per call")
    assert time.perf_counter() - started < 0.5
    # the largest allowed step runs, one more substep does not
    limit_step = plant_fmu.MAX_SUBSTEPS * plant_fmu.DEFAULT_CS_MAX_STEP
    expect_error(inst, inst.fmu.doStep, 0.0, limit_step * 1.001, match="RK4 substeps")
    inst.set(u=0.0)
    inst.fmu.doStep(0.0, 1.0)
    assert inst.fmu.getRealStatus(fmi2LastSuccessfulTime) == pytest.approx(1.0)


def test_long_messages_are_not_cut(instance):
    """The wrapper sizes its messages (no 1024-byte cut) and escapes '%' (the printf
    format of FMI 2.0's logger), so a logger that does not format, here the
    driver's (%% read as %), gets the full text."""
    inst = instance()
    name = "x" * 5000 + "%_end"
    expect_error(inst, inst.fmu.setDebugLogging, True, [name], match=name + '"')
