"""RollingController.fmu (issue 5): description, closed loop against the
library's reference, several instances, FMU state, bad input, self-containment."""
from __future__ import annotations

import json
import math
import subprocess
import sys
import textwrap
import zipfile

import numpy as np
import pytest
from fmpy import read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from controller import ControllerSettings, ModelFunctions, RollingController, StepInfo
from controller.closed_loop import plant_interval_function, simulate
from controller.fmu.bench import measure_fmu_overhead
from controller.fmu.build import (FMU_FILE_NAME, PYTHONFMU_BINARY, REPO_ROOT, SETTINGS_NAMES, VENDORED_PACKAGE,
                                  build_controller_fmu)
from controller.fmu.runner import ControllerFmu
from fmu_src.model import PARAMETERS, SnakeModel

DT = 0.01
T_END = 1.0
FMI_DISCARD, FMI_ERROR = 2, 3

# INTERFACES.md, controller table: name -> (causality, unit)
INTERFACE = {
    "theta": ("input", "rad"), "psi0": ("input", "rad"),
    "dtheta": ("input", "rad/s"), "dpsi0": ("input", "rad/s"),
    "u": ("output", "rad/s2"), "s_h": ("output", "m"), "psi0_ref": ("output", "rad"),
    "solve_time": ("output", "s"), "residual": ("output", None),
    "fallbacks": ("output", None),  # beyond INTERFACES.md: count of NMPC fallbacks (Integer)
    "control_lost": ("output", None),  # beyond INTERFACES.md: the declared loss of control (Integer)
    "t_start": ("parameter", "s"), "t_end": ("parameter", "s"),
    "s_h_start": ("parameter", "m"), "s_h_end": ("parameter", "m"),
    "horizon": ("parameter", "s"), "alpha": ("parameter", "1/s"), "zeta": ("parameter", "1/s"),
    "u_max": ("parameter", "rad/s2"),
}


@pytest.fixture(scope="module")
def fmu_path(tmp_path_factory):
    return build_controller_fmu(tmp_path_factory.mktemp("controller_fmu"), k=5)


def fmu_parameters(settings: ControllerSettings) -> dict:
    return {name: getattr(settings, name) for name in SETTINGS_NAMES}


NSLQC_SETTINGS = ControllerSettings.paper_nslqc(q_theta=1e7)
NMPC_SETTINGS = ControllerSettings.paper_nmpc()


class FmuAsController:
    """The FMU behind the library's controller interface, so the library's own
    closed loop (closed_loop.simulate: same plant, same sampling) can run it."""

    def __init__(self, fmu: ControllerFmu, reference: RollingController, dt: float):
        self.fmu, self.dt = fmu, dt
        self.settings, self.schedule = reference.settings, reference.schedule
        self.backend = "fmu"

    def step(self, t, x):
        out = self.fmu.step(t, self.dt, x)
        return out["u"], StepInfo(out["solve_time"], out["residual"], False,
                                  out["s_h"], out["psi0_ref"], 0.0)


def initialised(fmu_path, settings, x0, name="controller", **kwargs) -> ControllerFmu:
    fmu = ControllerFmu(fmu_path, instance_name=name, **kwargs)
    fmu.initialize(settings.t_start, x0, fmu_parameters(settings))
    return fmu


def perturbed_start(model):
    return np.array([0.01, model.psi0_ref(0.35) - 0.02, 0.0, 0.0])


# -- model description --------------------------------------------------------

def test_validate_fmu_reports_no_problem(fmu_path):
    assert validate_fmu(str(fmu_path)) == []


def test_variables_units_and_capabilities_follow_interfaces(fmu_path):
    md = read_model_description(str(fmu_path))
    cs = md.coSimulation
    assert md.fmiVersion == "2.0" and md.modelExchange is None
    assert cs.modelIdentifier == "RollingController" and fmu_path.name == FMU_FILE_NAME
    assert cs.needsExecutionTool is False
    assert cs.canGetAndSetFMUstate is True and cs.canSerializeFMUstate is True
    assert "samples at the communication step" in md.description
    variables = {v.name: v for v in md.modelVariables}
    robot = {p.name: p for p in PARAMETERS}
    assert set(variables) == {*INTERFACE, *SETTINGS_NAMES, *robot}
    for name, (causality, unit) in INTERFACE.items():
        assert (variables[name].causality, variables[name].unit) == (causality, unit), name
    for name in SETTINGS_NAMES:
        assert variables[name].causality == "parameter" and variables[name].variability == "fixed"
    for name in ("mode", "n_horizon", "kmax", "fallbacks", "control_lost"):
        assert variables[name].type == "Integer"
    for name, par in robot.items():  # same names, defaults and units as the plant's
        var = variables[name]
        assert var.causality == "parameter" and float(var.start) == par.default, name
        assert var.unit == (par.unit or None), name
    assert all(v.description for v in md.modelVariables)
    defaults = RollingController.from_model(SnakeModel(k=5)).settings
    for name in SETTINGS_NAMES:
        assert float(variables[name].start) == pytest.approx(float(getattr(defaults, name)), rel=1e-15), name
    outputs = {v.name for v in md.modelVariables if v.causality == "output"}
    assert {u.variable.name for u in md.outputs} == outputs
    assert {u.variable.name for u in md.initialUnknowns} == outputs
    assert {u.name for u in md.unitDefinitions} >= {"rad", "rad/s", "rad/s2", "m", "s", "kg"}


def test_resources_are_self_contained(fmu_path):
    with zipfile.ZipFile(fmu_path) as zf:
        names = zf.namelist()
        manifest = json.loads(zf.read("resources/rolling_controller_manifest.json"))
    assert f"resources/{VENDORED_PACKAGE}/rolling.py" in names
    assert not any(n.startswith(("resources/controller/", "resources/fmu_src/")) for n in names)
    assert not any(n.startswith(f"resources/{VENDORED_PACKAGE}/fmu/") for n in names)
    # the compiled C cores for this platform (NMPC and NSLQC), next to the serialised functions
    assert sum(n.startswith("resources/controller_bundle/native/rolling_core_") and n.endswith(".so")
               for n in names) == 2
    assert "resources/controller_bundle/model/dynamics.casadi" in names
    # the FMU's binary (controller/fmu/shim) and pythonfmu's beside it
    assert sorted(n for n in names if n.startswith("binaries/")) == [
        "binaries/linux64/RollingController.so", f"binaries/linux64/{PYTHONFMU_BINARY}"]
    assert manifest["k"] == 5


# -- closed loop against the library's reference --------------------------------

@pytest.mark.parametrize("settings", [NSLQC_SETTINGS, NMPC_SETTINGS], ids=["nslqc", "nmpc"])
def test_closed_loop_matches_library_reference(fmu_path, model, settings):
    x0 = perturbed_start(model)
    reference = simulate(model, settings, dt=DT, t_end=T_END, x0=x0)
    library_controller = RollingController.from_model(model, settings)
    with initialised(fmu_path, settings, x0) as fmu:
        run = simulate(model, dt=DT, t_end=T_END, x0=x0,
                       controller=FmuAsController(fmu, library_controller, DT))
        assert not [m for m in fmu.messages if m[0] in ("ERROR", "FATAL")], fmu.log_text()
    assert np.max(np.abs(reference.u)) > 0.1  # the loop is doing something
    np.testing.assert_allclose(run.u, reference.u, rtol=0, atol=1e-8)
    np.testing.assert_allclose(run.s_h, reference.s_h, rtol=0, atol=1e-12)
    np.testing.assert_allclose(run.psi0_ref, reference.psi0_ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(run.residual, reference.residual, rtol=1e-6, atol=1e-9)
    if settings.mode_id == 0:
        assert np.all(run.residual == 0)
    assert np.all(run.solve_time > 0)


def test_robot_parameters_reach_the_controller(fmu_path):
    """A non-default gait height, as FMU parameter, gives the library's loop for that robot."""
    robot = SnakeModel(k=5, h_c=0.27)
    settings = NSLQC_SETTINGS.replace(s_h_end=0.8)  # inside both robots' valid interval
    x0 = perturbed_start(robot)
    reference = simulate(robot, settings, dt=DT, t_end=0.5, x0=x0)
    default_robot = simulate(SnakeModel(k=5), settings, dt=DT, t_end=0.5, x0=x0)
    assert np.max(np.abs(reference.u - default_robot.u)) > 1e-3
    fmu = ControllerFmu(fmu_path, instance_name="h_c")
    with fmu:
        fmu.initialize(0.0, x0, {**fmu_parameters(settings), "h_c": 0.27})
        run = simulate(robot, dt=DT, t_end=0.5, x0=x0,
                       controller=FmuAsController(fmu, RollingController.from_model(robot, settings), DT))
    np.testing.assert_allclose(run.u, reference.u, rtol=0, atol=1e-8)


def _run_with_plant(fmus, x0, plant, n_steps):
    """Step several controller FMUs, each on its own copy of the plant, in lockstep."""
    states = [np.array(x0, dtype=float) for _ in fmus]
    commands = [[] for _ in fmus]
    for k in range(n_steps + 1):
        t = k * DT
        for i, fmu in enumerate(fmus):
            u = fmu.step(t, DT, states[i])["u"]
            commands[i].append(u)
            if k < n_steps:
                states[i] = np.asarray(plant(states[i], u, t)).reshape(-1)
    return [np.array(c) for c in commands]


def test_two_instances_side_by_side_keep_their_own_results(fmu_path, model):
    x0 = perturbed_start(model)
    n_steps = int(round(T_END / DT))
    references = [simulate(model, s, dt=DT, t_end=T_END, x0=x0).u for s in (NSLQC_SETTINGS, NMPC_SETTINGS)]
    assert np.max(np.abs(references[0] - references[1])) > 1e-3  # distinguishable
    functions = ModelFunctions.from_model(model)
    plant = plant_interval_function(functions, RollingController(functions, NMPC_SETTINGS).schedule, DT)
    nslqc = initialised(fmu_path, NSLQC_SETTINGS, x0, name="nslqc")
    # the second instance shares the first one's extracted folder (one loaded binary)
    nmpc = initialised(fmu_path, NMPC_SETTINGS, x0, name="nmpc", unzip_dir=nslqc.unzip_dir)
    try:
        u_nslqc, u_nmpc = _run_with_plant([nslqc, nmpc], x0, plant, n_steps)
    finally:
        nmpc.close()
        nslqc.close()
    np.testing.assert_allclose(u_nslqc, references[0], rtol=0, atol=1e-8)
    np.testing.assert_allclose(u_nmpc, references[1], rtol=0, atol=1e-8)


# -- FMU state ---------------------------------------------------------------------

def _continue(fmu, x, t0, n, plant):
    us = []
    for k in range(n):
        t = t0 + k * DT
        u = fmu.step(t, DT, x)["u"]
        us.append(u)
        x = np.asarray(plant(x, u, t)).reshape(-1)
    return np.array(us)


def test_fmu_state_round_trip_restores_the_whole_controller(fmu_path, model):
    x0 = perturbed_start(model)
    functions = ModelFunctions.from_model(model)
    plant = plant_interval_function(functions, RollingController(functions, NMPC_SETTINGS).schedule, DT)
    with initialised(fmu_path, NMPC_SETTINGS, x0, name="original") as fmu:
        x = x0
        for k in range(30):
            u = fmu.step(k * DT, DT, x)["u"]
            x = np.asarray(plant(x, u, k * DT)).reshape(-1)
        t_saved, x_saved = 30 * DT, x.copy()
        saved = fmu.slave.getFMUstate()
        first = _continue(fmu, x_saved, t_saved, 20, plant)
        fmu.slave.setFMUstate(saved)
        again = _continue(fmu, x_saved, t_saved, 20, plant)
        np.testing.assert_array_equal(again, first)

        # serialised, into another instance that was set up as NSLQC
        fmu.slave.setFMUstate(saved)
        data = fmu.slave.serializeFMUstate(saved)
        fmu.slave.freeFMUstate(saved)
        with initialised(fmu_path, NSLQC_SETTINGS, x0, name="receiver") as other:
            restored = other.slave.deSerializeFMUstate(data)
            other.slave.setFMUstate(restored)
            other.slave.freeFMUstate(restored)
            np.testing.assert_array_equal(_continue(other, x_saved, t_saved, 20, plant), first)

    # U, U-dot and the step counter matter: a controller started afresh at the
    # saved point (zero-horizon start) gives another command sequence.
    fresh = RollingController.from_model(model, NMPC_SETTINGS)
    assert abs(fresh.step(t_saved, x_saved)[0] - first[0]) > 1e-6


# -- bad input -------------------------------------------------------------------------

@pytest.mark.parametrize("name, value", [
    ("q_theta", -1.0), ("r", 0.0), ("n_horizon", 0), ("kmax", 0), ("zeta", 0.0), ("horizon", -1.0),
    ("t_end", -1.0), ("s_h_end", 2.0), ("mode", 2), ("q_psi0", math.nan), ("l0", -0.07),
])
def test_bad_parameter_fails_exit_initialization_naming_it(fmu_path, name, value):
    with ControllerFmu(fmu_path, instance_name=f"bad_{name}") as fmu:
        fmu.slave.setupExperiment(startTime=0.0)
        fmu.slave.enterInitializationMode()
        try:
            fmu.set_parameters({name: value})
        except FMICallException as rejected:  # NaN is rejected by fmi2SetReal already
            assert rejected.status == FMI_ERROR
        else:
            with pytest.raises(FMICallException) as failure:
                fmu.slave.exitInitializationMode()
            assert failure.value.status == FMI_ERROR  # not fmi2Fatal: the instance is still usable
        assert name in fmu.log_text(), fmu.log_text()


def test_parameters_are_fixed_after_initialisation(fmu_path, model):
    x0 = perturbed_start(model)
    with initialised(fmu_path, NSLQC_SETTINGS, x0, name="changed") as changed, \
            initialised(fmu_path, NSLQC_SETTINGS, x0, name="unchanged") as unchanged:
        for name, value in (("q_theta", 1.0), ("mode", 1)):
            with pytest.raises(FMICallException) as failure:
                changed.set_parameters({name: value})
            assert failure.value.status == FMI_ERROR
            assert f"{name} is a fixed parameter" in changed.log_text()
        for k in range(5):
            assert changed.step(k * DT, DT, x0)["u"] == unchanged.step(k * DT, DT, x0)["u"]


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_input_discards_the_step_and_keeps_u(fmu_path, model, bad):
    x0 = [0.0, model.psi0_ref(0.35), 0.0, 0.0]
    with initialised(fmu_path, NMPC_SETTINGS, x0, name="nan_input") as fmu:
        before = fmu.step(0.0, DT, x0)
        with pytest.raises(FMICallException) as failure:
            fmu.step(DT, DT, [0.0, bad, 0.0, 0.0])
        assert failure.value.status == FMI_DISCARD
        assert "psi0" in fmu.messages[-1][1] and fmu.messages[-1][0] == "DISCARD"
        after = fmu.outputs()
        assert math.isfinite(after["u"]) and after["u"] == before["u"]
        # the discarded step left the controller untouched: it goes on normally
        recovered = fmu.step(DT, DT, x0)
        assert all(math.isfinite(v) for v in recovered.values())


# -- self-contained, and a good guest in the host's interpreter ----------------------

def test_runs_without_the_project_packages(fmu_path, tmp_path):
    script = textwrap.dedent(f"""
        import importlib.abc, json, math, sys
        BLOCKED = ("controller", "fmu_src", "harness")

        class BlockProject(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in BLOCKED:
                    raise ImportError("project package " + name + " must not be imported")

        sys.meta_path.insert(0, BlockProject())
        # neither the repository nor the installed copy of its packages
        sys.path = [p for p in sys.path if p not in ("", ".", {str(REPO_ROOT)!r})]
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave
        path = {str(fmu_path)!r}
        md = read_model_description(path)
        vr = {{v.name: v.valueReference for v in md.modelVariables}}
        fmu = FMU2Slave(guid=md.guid, unzipDirectory=extract(path), modelIdentifier="RollingController",
                        instanceName="isolated")
        fmu.instantiate()
        fmu.setupExperiment(startTime=0.0)
        fmu.enterInitializationMode()
        fmu.setInteger([vr["mode"]], [1])
        fmu.exitInitializationMode()
        us = []
        for k in range(5):
            fmu.setReal([vr[n] for n in ("theta", "psi0", "dtheta", "dpsi0")], [0.01, 0.0, 0.0, 0.0])
            fmu.doStep(k * 0.01, 0.01)
            us.append(fmu.getReal([vr["u"]])[0])
        library = sys.modules["{VENDORED_PACKAGE}"]
        fmu.terminate()
        fmu.freeInstance()
        print(json.dumps({{"u": us, "library_file": library.__file__,
                          "project_modules": [m for m in sys.modules if m.split(".")[0] in BLOCKED],
                          "resources_on_path": [p for p in sys.path if p.rstrip("/").endswith("resources")],
                          "pythonfmu": getattr(sys.modules.get("pythonfmu"), "__file__", None)}}))
    """)
    result = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True,
                            text=True, timeout=300)
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert report["project_modules"] == []
    # pythonfmu's side effects undone: no resources folder left on sys.path,
    # and the FMU's copy of pythonfmu is not the process's ``pythonfmu``
    assert report["resources_on_path"] == [] and report["pythonfmu"] is None
    assert "/resources/" in report["library_file"]
    assert not report["library_file"].startswith(str(REPO_ROOT))
    assert all(math.isfinite(u) for u in report["u"]) and any(u != 0 for u in report["u"])


def test_overhead_benchmark_reports_microseconds(fmu_path):
    result = measure_fmu_overhead(fmu_path, mode=0, n_steps=20, warmup_steps=5)
    assert result["do_step_us"] > result["solve_us"] > 0
    assert 0 < result["overhead_us"] < result["do_step_us"]


# -- issue 10: Initialization Mode outputs, fallbacks ----------------------------------

def test_outputs_in_initialization_mode_follow_the_parameters_set_so_far(fmu_path, model):
    """Importers (libcosim, Ecos) read s_h and psi0_ref in Initialization Mode
    and pass s_h on to the plant: they must be the schedule's values for the
    parameters set so far, at the start time; u is 0 until the first doStep."""
    with ControllerFmu(fmu_path, instance_name="init_outputs") as fmu:
        fmu.slave.setupExperiment(startTime=2.0)
        fmu.slave.enterInitializationMode()
        settings = ControllerSettings().resolved(ModelFunctions.from_model(model).s_h_range_values)
        expected_s_h = settings.s_h_start + (settings.s_h_end - settings.s_h_start) * 2.0 / settings.t_end
        first = fmu.outputs()
        assert first["u"] == 0.0
        assert first["s_h"] == pytest.approx(expected_s_h, rel=1e-12)
        assert first["psi0_ref"] == pytest.approx(model.psi0_ref(expected_s_h), rel=1e-9)
        fmu.set_parameters({"s_h_start": 0.4, "s_h_end": 0.6, "t_end": 4.0})
        second = fmu.outputs()
        assert second["s_h"] == pytest.approx(0.5, rel=1e-12)
        assert second["psi0_ref"] == pytest.approx(model.psi0_ref(0.5), rel=1e-9)
        fmu.slave.exitInitializationMode()
        assert fmu.outputs()["s_h"] == pytest.approx(0.5, rel=1e-12)


def test_fallbacks_output_counts_what_the_library_counts_and_the_log_says_so(fmu_path, model):
    """A disturbed sample under the NMPC (dtheta = 1e3 once) costs a rejection; the
    Integer output fallbacks equals the library's count, each is logged
    (category logFallback, through the FMI logger) and no output is non-finite."""
    x0 = np.array([0.0, model.psi0_ref(0.35), 0.0, 0.0])
    reference = RollingController.from_model(model, NMPC_SETTINGS)
    with initialised(fmu_path, NMPC_SETTINGS, x0, name="fallbacks") as fmu:
        fallbacks_ref = fmu.variables["fallbacks"].valueReference
        x = x0.copy()
        for k in range(60):
            x_k = x.copy()
            if k == 30:
                x_k[2] = 1e3
            out = fmu.step(k * DT, DT, x_k)
            u_ref, _ = reference.step(k * DT, x_k)
            assert out["u"] == pytest.approx(u_ref, rel=1e-9, abs=1e-12)
            assert all(math.isfinite(v) for v in out.values())
        count = fmu.slave.getInteger([fallbacks_ref])[0]
        assert count == reference.fallback_count >= 1
        logged = [text for _, text in fmu.messages if "NMPC solution not used" in text]
        assert len(logged) == count


def test_control_lost_is_declared_once_with_a_warning_and_latched_until_reset(fmu_path, model):
    """The declared loss (controller/rolling.py, LOSS_ANGLE): a measured state
    beyond the rule gives fmi2Warning with one logStatusWarning message at that
    step, the Integer output control_lost 1 from there on (0 before), and 0
    again after fmi2Reset and a new initialisation."""
    psi = model.psi0_ref(0.35)
    up, falling = [0.0, psi, 0.0, 0.0], [1.5, psi, 1.0, 0.0]   # 1.5 + 0.1 * 1.0 >= pi/2
    with initialised(fmu_path, NMPC_SETTINGS, up, name="lost") as fmu:
        lost_ref = fmu.variables["control_lost"].valueReference
        statuses, lost = [], []
        for k, x in enumerate((up, up, falling, up, up)):
            statuses.append(fmu.step_status(k * DT, DT, x))
            lost.append(fmu.slave.getInteger([lost_ref])[0])
        assert statuses == [0, 0, 1, 0, 0] and lost == [0, 0, 1, 1, 1]
        declared = [r for r in fmu.records if "control lost" in r[2]]
        assert len(declared) == 1 and declared[0][:2] == ("WARNING", "logStatusWarning"), declared
        assert f"t = {2 * DT:g} s" in declared[0][2]
        fmu.slave.reset()
        fmu.initialize(0.0, up, fmu_parameters(NMPC_SETTINGS))
        assert fmu.slave.getInteger([lost_ref])[0] == 0
        assert fmu.step_status(0.0, DT, up) == 0 and fmu.slave.getInteger([lost_ref])[0] == 0


def test_nmpc_update_is_built_in_the_cache_directory_the_importer_sets(fmu_path, tmp_path, monkeypatch):
    """A structure the bundle does not ship (small ones, quick to compile) is compiled at
    fmi2ExitInitializationMode into $SNAKE_ROLLING_CACHE; an unusable cache
    directory gives fmi2Error naming the variable, not a crash or fmi2Fatal."""
    cache = tmp_path / "importer_cache"
    monkeypatch.setenv("SNAKE_ROLLING_CACHE", str(cache))
    with ControllerFmu(fmu_path, instance_name="cache") as fmu:
        fmu.initialize(0.0, [0.0, 0.0, 0.0, 0.0], {"mode": 1, "n_horizon": 2, "kmax": 1})
        assert any(p.suffix == ".so" for p in cache.rglob("*")), list(cache.rglob("*"))
        assert math.isfinite(fmu.step(0.0, DT, [0.0, 0.0, 0.0, 0.0])["u"])
    blocker = tmp_path / "not_a_directory"
    blocker.write_text("")
    monkeypatch.setenv("SNAKE_ROLLING_CACHE", str(blocker / "cache"))
    with ControllerFmu(fmu_path, instance_name="bad_cache") as fmu:
        fmu.slave.setupExperiment(startTime=0.0)
        fmu.slave.enterInitializationMode()
        fmu.set_parameters({"mode": 1, "n_horizon": 3, "kmax": 1})
        with pytest.raises(FMICallException) as failure:
            fmu.slave.exitInitializationMode()
        assert failure.value.status == FMI_ERROR
        assert "SNAKE_ROLLING_CACHE" in fmu.log_text(), fmu.log_text()
