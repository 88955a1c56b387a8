"""FMI 3.0 FMUs in the harness, alone and mixed with FMI 2.0 ones.

The FMI 3.0 toys (tests/fmi3_toys/toy_fmi3.c) are C editions of the pythonfmu
FMI 2.0 toys with the same variables, laws and arithmetic: a Co-Simulation loop
gives the same numbers whichever edition plays which role, so any difference
is the harness's FMI 3.0 path.  (The project's own FMI 3.0 FMUs are built by
build_fmu.py; these toys keep the harness's FMI 3.0 path tested without them.)
"""
import shutil
import zipfile

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from harness.master.cosim import CosimError, RunConfig, route_parameters, run_cosimulation
from harness.master.fmu_instance import FmuCallError, FmuInstance
from harness.master.interface import InterfaceError, read_fmu
from test_harness_support import fmi3_pd_controller_fmu, fmi3_toy_plant_fmu, pd_controller_fmu, toy_plant_fmu

PARAMS = {"theta": 0.1, "k_psi0": -3.0}   # k_psi0 != 0: the controller's psi0_ref input (from the plant) matters


@pytest.fixture(scope="session")
def toys(tmp_path_factory):
    base = tmp_path_factory.getbasetemp() / "harness_fmus"
    return {("plant", "2.0"): toy_plant_fmu(base), ("controller", "2.0"): pd_controller_fmu(base),
            ("plant", "3.0"): fmi3_toy_plant_fmu(base), ("controller", "3.0"): fmi3_pd_controller_fmu(base)}


def _run(toys, plant_version, controller_version, **options):
    plant = read_fmu(toys["plant", plant_version], "plant")
    controller = read_fmu(toys["controller", controller_version], "controller")
    options = {"dt": 2e-3, "t_end": 1.0, "params": PARAMS, "progress": False, **options}
    return run_cosimulation(plant, controller, RunConfig(**options))


def test_the_fmi3_toys_are_valid_fmi3_fmus(toys):
    for role in ("plant", "controller"):
        path = toys[role, "3.0"]
        assert validate_fmu(str(path)) == []
        fmu = read_fmu(path, role)
        assert fmu.fmi_version == "3.0" and fmu.variables["theta"].type == "Float64"
    assert read_fmu(toys["plant", "3.0"], "plant").supports_me


@pytest.mark.parametrize("plant_version, controller_version", [("2.0", "3.0"), ("3.0", "2.0"), ("3.0", "3.0")])
def test_any_mix_of_editions_gives_the_fmi2_run(toys, plant_version, controller_version):
    reference = _run(toys, "2.0", "2.0", plant_interface="cs").data
    result = _run(toys, plant_version, controller_version, plant_interface="cs")
    assert result.data.dtype.names == reference.dtype.names
    for name in ("theta", "psi0", "dtheta", "dpsi0", "u", "s_h", "psi0_ref"):
        np.testing.assert_allclose(result.data[name], reference[name], rtol=0, atol=1e-12, err_msg=name)
    assert abs(reference["theta"][-1]) < 0.05          # the loop does something: the PD law pulls theta in
    # the FMI 3.0 controller's Int32 output is read as the run's fallback count
    assert result.fallbacks == (0 if controller_version == "3.0" else None)


def test_fmi3_model_exchange_plant_with_cvode_agrees_within_the_integrators_error(toys):
    reference = _run(toys, "2.0", "2.0", plant_interface="cs").data   # RK4 with 1 ms substeps
    for controller_version in ("2.0", "3.0"):
        result = _run(toys, "3.0", controller_version, plant_interface="me")
        assert result.plant_interface == "me"
        error = np.max(np.abs(result.data["theta"] - reference["theta"]))
        assert 0 < error < 1e-6, error   # not the same integrator, so not equal, but close


def test_dt_and_t_end_default_to_the_controllers_default_experiment(toys):
    result = _run(toys, "2.0", "3.0", dt=None, t_end=None)
    assert (result.config.dt, result.config.t_end) == (0.01, 2.0)   # the FMI 3.0 toy's DefaultExperiment
    assert len(result.data) == 201 and result.data["time"][-1] == 2.0


def test_an_fmi3_error_is_a_cosim_error_that_says_what_failed(toys):
    with pytest.raises(CosimError) as info:
        _run(toys, "2.0", "3.0", params={"k_theta": float("nan")})
    error = info.value
    assert isinstance(error, FmuCallError) and isinstance(error, FMICallException)
    assert (error.role, error.function, error.status) == ("controller", "fmi3SetFloat64", 3)
    assert error.fmu == toys["controller", "3.0"].name
    assert any("k_theta = nan is not finite" in line for line in error.log), error.log
    assert "setting k_theta failed" in str(error) and "k_theta = nan is not finite" in str(error)


def test_a_failed_step_names_the_time(toys):
    inst = FmuInstance(toys["controller", "3.0"], "cs", "controller")
    try:
        inst.instantiate()
        inst.initialize(0.0, 1.0)
        inst.do_step(0.0, 0.01)
        with pytest.raises(FmuCallError) as info:
            inst.do_step(0.01, -0.01)
        assert (info.value.function, info.value.status, info.value.t) == ("fmi3DoStep", 3, 0.01)
        assert "h = -0.01 <= 0" in str(info.value)
    finally:
        inst.close()


def test_fmi_call_trace_covers_both_fmi_versions(toys):
    lines = []
    _run(toys, "2.0", "3.0", t_end=0.01, dt=0.005, fmi_call_logger=lines.append)
    assert any(line.startswith("fmi3DoStep(") for line in lines)
    assert any(line.startswith("fmi3GetFloat64(") for line in lines)    # the per-step ports are traced too
    assert any(line.startswith("fmi2DoStep(") for line in lines)
    assert any(line.startswith("fmi3EnterInitializationMode(") and "startTime=0.0" in line for line in lines)


def _edited_fmu(source, target, old, new):
    with zipfile.ZipFile(source) as zin, zipfile.ZipFile(target, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "modelDescription.xml":
                assert old in data.decode()
                data = data.decode().replace(old, new).encode()
            zout.writestr(item, data)
    return target


def test_fmi3_interface_problems_are_listed(toys, tmp_path):
    source = toys["controller", "3.0"]
    shared = _edited_fmu(source, tmp_path / "shared.fmu", 'name="psi0_ref" valueReference="5"',
                         'name="psi0_ref" valueReference="1"')
    with pytest.raises(InterfaceError) as info:
        read_fmu(shared, "controller")
    assert info.value.problems == ["value reference 1 is shared by theta, psi0_ref"]
    assert info.value.role == "controller"
    float32 = _edited_fmu(source, tmp_path / "f32.fmu", '<Float64 name="theta"', '<Float32 name="theta"')
    with pytest.raises(InterfaceError) as info:
        read_fmu(float32, "controller")
    assert info.value.problems == ["theta: is Float32, needs Float64"]


def test_ssp_of_mixed_editions_names_them_and_runs_in_fmpy(toys, tmp_path):
    from harness.interop.ssp import check_ssp, write_ssp

    plant, controller = read_fmu(toys["plant", "2.0"], "plant"), read_fmu(toys["controller", "3.0"], "controller")
    params = {"theta": 0.1}   # k_psi0 = 0: the SSP connects the interface only (no psi0_ref)
    plant_params, controller_params = route_parameters(params, plant, controller)
    path = write_ssp(tmp_path, plant, controller, plant_params, controller_params, 0.5, 5e-3)
    ssd = zipfile.ZipFile(path).read("SystemStructure.ssd").decode()
    assert 'description="FMI 3.0 Co-Simulation FMU (controller)"' in ssd
    assert 'description="FMI 2.0 Co-Simulation FMU (plant)"' in ssd
    report = check_ssp(path, plant, controller, params, 5e-3, 0.5)
    assert report["matches"], report


def test_a_campaign_runs_an_fmi3_controller(toys, tmp_path):
    from harness.sweep.campaign import load_campaign
    from harness.sweep.runner import execute_run

    plant, controller = (shutil.copy(toys[role, version], tmp_path) for role, version in
                         (("plant", "2.0"), ("controller", "3.0")))
    path = tmp_path / "c.toml"
    path.write_text(f'[fmus]\nplant = "{plant}"\ncontroller = "{controller}"\n[run]\ndt = 0.01\nt_end = 0.5\n'
                    f'[plant]\ntheta = 0.05\n[[vary]]\nname = "controller.k_theta"\nvalues = [-20.0, -40.0]\n')
    rows = [execute_run(run, {}) for run in load_campaign(path).runs]
    assert [row["status"] for row in rows] == ["ok", "ok"], [row["reason"] for row in rows]
    assert rows[0]["rms_theta"] != rows[1]["rms_theta"]   # the varied gain reached the FMI 3.0 FMU


def test_the_command_line_runs_and_traces_a_mixed_loop_and_writes_its_ssp(toys, tmp_path):
    import subprocess
    import sys

    common = ["--plant", toys["plant", "3.0"], "--controller", toys["controller", "2.0"], "--dt", "0.01",
              "--t-end", "0.1", "--param", "theta=0.1"]
    trace = tmp_path / "trace.txt"
    run = subprocess.run([sys.executable, "-m", "harness", "run", *map(str, common), "--out", str(tmp_path / "run"),
                          "--trace-fmi", str(trace)], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    import json
    summary = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert (summary["plant_fmi_version"], summary["controller_fmi_version"]) == ("3.0", "2.0")
    calls = trace.read_text().splitlines()
    assert sum(line.startswith("fmi3GetContinuousStateDerivatives(") for line in calls) > 10  # ME plant, CVode
    assert sum(line.startswith("fmi2DoStep(") for line in calls) == 10                          # the controller
    ssp = subprocess.run([sys.executable, "-m", "harness", "ssp", *map(str, common), "--out", str(tmp_path / "ssp")],
                         capture_output=True, text=True, timeout=300)
    assert ssp.returncode == 0, ssp.stderr
    assert json.loads((tmp_path / "ssp" / "ssp_check.json").read_text())["matches"]
