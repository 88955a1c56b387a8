"""RollingController.fmu (pythonfmu): the closed loop against the library's reference,
several instances, its structure limits, freed instances, self-containment, fallbacks.
The contract both controller builds meet is tests/test_controller_fmu_contract.py."""
from __future__ import annotations

import gc
import json
import math
import subprocess
import sys
import textwrap
import zipfile

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException

from controller import ControllerSettings, ModelFunctions, RollingController, StepInfo
from controller.closed_loop import plant_interval_function, simulate
from controller.fmu.bench import measure_fmu_overhead
from controller.fmu.pythonfmu_build import (FMU_FILE_NAME, PYTHONFMU_BINARY, REPO_ROOT, SETTINGS_NAMES, VENDORED_PACKAGE,
                                  build_controller_fmu)
from controller.fmu.runner import ControllerFmu
from fmu_src.model.snake_model import SnakeModel

DT = 0.01
T_END = 1.0
FMI_ERROR = 3

# INTERFACES.md, controller table: name -> (causality, unit)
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


# -- bad input, freed instances ---------------------------------------------------------

@pytest.mark.parametrize("name", ["n_horizon", "kmax"])
def test_a_structure_of_zero_fails_exit_initialization_naming_it(fmu_path, name):
    """This build compiles any structure up to its maxima at initialisation; 0 is none."""
    with ControllerFmu(fmu_path, instance_name=f"bad_{name}") as fmu:
        fmu.slave.setupExperiment(startTime=0.0)
        fmu.slave.enterInitializationMode()
        fmu.set_parameters({name: 0})
        with pytest.raises(FMICallException) as failure:
            fmu.slave.exitInitializationMode()
        assert failure.value.status == FMI_ERROR  # not fmi2Fatal: the instance is still usable
        assert name in fmu.log_text(), fmu.log_text()


def _live_slaves() -> int:
    return sum(type(obj).__name__ == "SnakeRollingControllerSlave" for obj in gc.get_objects())


def test_a_freed_instance_leaves_no_slave_behind(fmu_path, model):
    """pythonfmu frees an instance by dropping its reference to the slave: a reference
    cycle through the slave (its variables' accessors) kept every freed instance and
    its controller until Python's cyclic collector ran, and an importer freeing and
    instantiating again grew by tens of kB per cycle (fmu_src/pythonfmu_support.held_weakly)."""
    gc.collect()
    gc.disable()  # what is left must be freed by reference counting alone
    try:
        before = _live_slaves()
        with initialised(fmu_path, NMPC_SETTINGS, perturbed_start(model), name="freed") as fmu:
            fmu.step(0.0, DT, perturbed_start(model))
            fmu.slave.freeFMUstate(fmu.slave.getFMUstate())
            assert _live_slaves() == before + 1
        assert _live_slaves() == before
    finally:
        gc.enable()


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
