"""The FMI 3.0 editions of SnakePassiveJoint (ME + CS) and RollingControllerNative (CS).

Built by fmu_src/fmi/build.py from the same model files and generated
numerics as the FMI 2.0 editions, through fmu_src/fmi/c/fmi3Functions.c on the
shared core.  Checked here: fmpy's validate_fmu, the model description
against the 2.0 one (names, units, starts, value references, structure), the
exported API, the closed loop and the plant's ME/CS results against the 2.0
editions, derivatives (forward and adjoint), FMU states, bad input, the
stiffness guard of the Co-Simulation RK4, and Reference-FMUs fmusim.
"""
from __future__ import annotations

import ctypes
import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.fmi1 import FMICallException
from fmpy.validation import validate_fmu

from fmi_editions import Edition, build_editions, closed_loop, exported_fmi3_functions, fmusim_path, unzip
from harness.paper.report import CASES
from paper_check import check_report
from system_deps import missing

SCENARIOS = {"nslqc_fig12": CASES["nslqc_q1e7"], "nmpc_fig13": CASES["nmpc_fig13"]}
DT = 1e-3
THETA_TOLERANCE = 1e-12  # the same C numerics: the editions agree to rounding


@pytest.fixture(scope="session")
def plants(tmp_path_factory):
    return build_editions(tmp_path_factory.mktemp("plant_editions"), "plant")


@pytest.fixture(scope="session")
def controllers(tmp_path_factory):
    return build_editions(tmp_path_factory.mktemp("controller_editions"), "controller")


@pytest.fixture(scope="session")
def fmus(plants, controllers):
    return {"plant": plants, "controller": controllers}


def plant_instance(plants, tmp_path, version=3, fmi_type="CoSimulation"):
    return Edition(plants[version], unzip(plants[version], tmp_path / f"plant{version}"), fmi_type)


@pytest.mark.parametrize("which", ["plant", "controller"])
def test_validate_fmu_is_clean(fmus, which):
    assert validate_fmu(str(fmus[which][3])) == []


@pytest.mark.parametrize("which", ["plant", "controller"])
def test_model_description_matches_the_fmi2_edition(fmus, which):
    md2, md3 = (read_model_description(str(fmus[which][v])) for v in (2, 3))
    assert md3.fmiVersion == "3.0" and md3.guid != md2.guid
    v2 = {v.name: v for v in md2.modelVariables}
    v3 = {v.name: v for v in md3.modelVariables}
    assert set(v3) == set(v2) | {"time"} and v3["time"].causality == "independent"
    types = {"Real": "Float64", "Integer": "Int32"}
    for name, a in v2.items():
        b = v3[name]
        assert (b.valueReference, types[a.type], b.causality, b.variability, b.unit, b.start) == \
               (a.valueReference, b.type, a.causality, a.variability, a.unit, a.start), name
    vrs = [v.valueReference for v in md3.modelVariables]
    assert len(set(vrs)) == len(vrs)  # unique across types

    def structure(md, attribute):
        return {(u.variable.name, tuple(sorted(d.name for d in u.dependencies)))
                for u in getattr(md, attribute)}
    for attribute in ("outputs", "derivatives", "initialUnknowns"):
        assert structure(md3, attribute) == structure(md2, attribute), attribute
    if which == "plant":
        assert md3.modelExchange and md3.coSimulation
        with zipfile.ZipFile(fmus[which][3]) as archive:
            xml = archive.read("modelDescription.xml").decode()
        assert xml.count('providesDirectionalDerivatives="true"') == 2
        assert xml.count('providesAdjointDerivatives="true"') == 2
    else:
        assert md3.coSimulation and md3.modelExchange is None


@pytest.mark.parametrize("which", ["plant", "controller"])
def test_binary_folder_sources_and_build_description(fmus, which):
    with zipfile.ZipFile(fmus[which][3]) as archive:
        names = set(archive.namelist())
        identifier = read_model_description(str(fmus[which][3])).coSimulation.modelIdentifier
        assert f"binaries/x86_64-linux/{identifier}.so" in names
        assert not any(n.startswith("binaries/linux64") for n in names)
        build = archive.read("sources/buildDescription.xml").decode()
    md = read_model_description(str(fmus[which][3]))
    listed = md.buildConfigurations[0].sourceFileSets[0].sourceFiles
    assert "fmi3Functions.c" in listed and "fmi2Functions.c" not in listed and "model.c" in listed
    assert all(f"sources/{name}" in names for name in listed)
    assert 'fmiVersion="3.0"' in build


@pytest.mark.parametrize("which", ["plant", "controller"])
def test_every_fmi3_function_is_exported_and_nothing_else(fmus, which, tmp_path):
    identifier = read_model_description(str(fmus[which][3])).coSimulation.modelIdentifier
    library = unzip(fmus[which][3], tmp_path / "fmu") / "binaries" / "x86_64-linux" / f"{identifier}.so"
    symbols = subprocess.run(["nm", "-D", "--defined-only", str(library)], capture_output=True, text=True,
                             check=True).stdout.split()[2::3]
    exported = {s for s in symbols if not s.startswith("_")}
    assert exported == exported_fmi3_functions()


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_closed_loop_reproduces_the_fmi2_editions(fmus, scenario, tmp_path):
    """CS plant + controller, 1 ms, the first second of the scenario (the full 10 s: the slow test)."""
    runs = {v: closed_loop(fmus["plant"][v], fmus["controller"][v], tmp_path, SCENARIOS[scenario], DT, 1.0)
            for v in (2, 3)}
    assert np.all(np.isfinite(runs[3]))
    assert np.max(np.abs(runs[3][:, 1] - runs[2][:, 1])) <= THETA_TOLERANCE
    assert np.max(np.abs(runs[3][:, 5] - runs[2][:, 5])) <= 1e-9 * max(1.0, np.max(np.abs(runs[2][:, 5])))
    assert np.ptp(runs[3][:, 5]) > 0  # the controller acted


@pytest.mark.slow
@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
def test_closed_loop_reproduces_the_fmi2_editions_over_10_s(fmus, scenario, tmp_path):
    runs = {v: closed_loop(fmus["plant"][v], fmus["controller"][v], tmp_path, SCENARIOS[scenario], DT, 10.0)
            for v in (2, 3)}
    theta_diff = np.max(np.abs(runs[3][:, 1] - runs[2][:, 1]))
    print(f"{scenario}, 10 s at 1 ms, FMI 3.0 vs 2.0: max |theta difference| {theta_diff:.3g} rad, "
          f"max |u difference| {np.max(np.abs(runs[3][:, 5] - runs[2][:, 5])):.3g} rad/s2, "
          f"max |theta| {np.max(np.abs(runs[3][:, 1])):.4g} rad")
    assert theta_diff <= THETA_TOLERANCE
    assert np.max(np.abs(runs[3][:, 1])) > 1e-3  # the loop ran the gait


@pytest.mark.parametrize("fmi_type, options", [("ModelExchange", {"solver": "CVode", "relative_tolerance": 1e-8}),
                                               ("CoSimulation", {})])
def test_plant_reproduces_the_fmi2_edition(plants, fmi_type, options):
    from fmu_src.plant.build import cross_check_scenario
    table = cross_check_scenario().fmpy_input()
    table = table[table["time"] <= 2.0]
    results = {v: simulate_fmu(str(plants[v]), fmi_type=fmi_type, stop_time=2.0, output_interval=0.01,
                               input=table, output=["theta", "psi0", "dtheta", "dpsi0"], **options)
               for v in (2, 3)}
    for name in ("theta", "psi0", "dtheta", "dpsi0"):
        np.testing.assert_allclose(results[3][name], results[2][name], rtol=0, atol=1e-12)
    assert np.ptp(results[3]["theta"]) > 1e-3


def test_directional_and_adjoint_derivatives_agree(plants, tmp_path):
    """Forward (CasADi jtimes) and reverse (CasADi jtimes, transposed) modes: <w, J v> = <J^T w, v>,
    and J v matches the FMI 2.0 edition's fmi2GetDirectionalDerivative."""
    inst = plant_instance(plants, tmp_path)
    inst.initialize(0.0, None)
    inst.set(u=0.3)
    v = inst.variables
    unknowns = [v[n].valueReference for n in ("der(theta)", "der(psi0)", "der(dtheta)", "der(dpsi0)",
                                              "psi0_ref", "head_z")]
    knowns = [v[n].valueReference for n in ("theta", "psi0", "dtheta", "dpsi0", "u", "s_h")]
    rng = np.random.default_rng(1)
    seed, weight = rng.normal(size=len(knowns)), rng.normal(size=len(unknowns))
    forward = np.array(inst.fmu.getDirectionalDerivative(unknowns, knowns, list(seed)))
    adjoint = np.array(inst.fmu.getAdjointDerivative(unknowns, knowns, list(weight)))
    assert np.all(np.isfinite(forward)) and np.all(np.isfinite(adjoint))
    assert abs(weight @ forward - adjoint @ seed) <= 1e-10 * max(1.0, abs(weight @ forward))
    # column by column, the adjoint is the transposed Jacobian
    jac = np.array([inst.fmu.getDirectionalDerivative(unknowns, knowns, list(e)) for e in np.eye(len(knowns))]).T
    np.testing.assert_allclose(adjoint, jac.T @ weight, rtol=1e-12, atol=1e-12)
    two = plant_instance(plants, tmp_path, version=2)
    two.initialize(0.0, None)
    two.set(u=0.3)
    np.testing.assert_array_equal(np.array(two.fmu.getDirectionalDerivative(unknowns, knowns, list(seed))), forward)
    inst.free()
    two.free()


def test_fmu_state_round_trip_through_bytes(plants, tmp_path):
    inst = plant_instance(plants, tmp_path)
    inst.initialize(0.0, None)
    inst.set(u=0.5)
    inst.do_step(0.0, 0.1)
    state = inst.fmu.serializeFMUState(inst.fmu.getFMUState())
    after_first = inst.get("theta", "psi0", "dtheta", "dpsi0")
    inst.do_step(0.1, 0.1)
    end = inst.get("theta", "psi0", "dtheta", "dpsi0")
    inst.fmu.setFMUState(inst.fmu.deserializeFMUState(state))
    assert inst.get("theta", "psi0", "dtheta", "dpsi0") == after_first
    inst.do_step(0.1, 0.1)
    assert inst.get("theta", "psi0", "dtheta", "dpsi0") == end
    with pytest.raises(FMICallException):  # bound to the token: bytes of another build are refused
        inst.fmu.deserializeFMUState(state.replace(read_model_description(str(plants[3])).guid.encode(),
                                                   b"{" + b"0" * 36 + b"}"))
    assert "not a serialised state of this model build" in inst.log_text()
    inst.free()


def test_bad_input_answers_fmi3_error_with_a_message(plants, tmp_path):
    inst = plant_instance(plants, tmp_path)
    fmu, instance = inst.fmu, inst.fmu.component
    vr = (ctypes.c_uint32 * 2)(inst.variables["u"].valueReference, inst.variables["s_h"].valueReference)
    values = (ctypes.c_double * 2)(0.0, 0.5)
    flag = ctypes.c_bool()
    time = ctypes.c_double()
    cases = [  # each through fmpy's binding, which raises on fmi3Error
        ("doStep before initialization",
         lambda: fmu.fmi3DoStep(instance, 0.0, 0.01, True, ctypes.byref(flag), ctypes.byref(flag),
                                ctypes.byref(flag), ctypes.byref(time)), "not allowed in state Instantiated"),
        ("array size", lambda: fmu.fmi3SetFloat64(instance, vr, 2, values, 1), "nValues = 1"),
        ("unknown vr", lambda: fmu.fmi3SetFloat64(instance, (ctypes.c_uint32 * 1)(9999), 1, values, 1),
         "unknown value reference 9999"),
        ("wrong type", lambda: fmu.fmi3SetInt32(instance, vr, 1, (ctypes.c_int32 * 1)(0), 1), "not Int32"),
        ("NaN", lambda: fmu.fmi3SetFloat64(instance, vr, 1, (ctypes.c_double * 1)(float("nan")), 1),
         "rejected (values must be finite)"),
        ("Boolean", lambda: fmu.fmi3SetBoolean(instance, vr, 1, (ctypes.c_bool * 1)(), 1), "no variables"),
        ("clocks", lambda: fmu.fmi3GetClock(instance, vr, 1, (ctypes.c_bool * 1)()), "no clocks"),
        ("configuration", lambda: fmu.fmi3EnterConfigurationMode(instance), "no structural parameters"),
        ("ME function on CS", lambda: fmu.fmi3GetNumberOfContinuousStates(instance, ctypes.byref(ctypes.c_size_t())),
         "only available for Model Exchange"),
    ]
    for what, call, message in cases:
        before = len(inst.messages)
        with pytest.raises(FMICallException):
            call()
        assert any(message in text for _, text in inst.messages[before:]), (what, inst.messages[before:])
    inst.initialize(0.0, 1.0)
    for what, (t, h), message in [("h = 0", (0.0, 0.0), "must be > 0"), ("h < 0", (0.0, -0.1), "must be > 0"),
                                  ("time line", (0.5, 0.1), "the FMU is at t = 0"),
                                  ("past stopTime", (0.0, 2.0), "past stopTime")]:
        before = len(inst.messages)
        with pytest.raises(FMICallException):
            inst.do_step(t, h)
        assert any(message in text for _, text in inst.messages[before:]), what
    assert inst.get("theta") == [0.0]  # every rejected call left the instance as it was
    inst.do_step(0.0, 0.1)
    inst.free()


def test_wrong_instantiation_token_is_refused_with_a_message(plants, tmp_path):
    unzipdir = unzip(plants[3], tmp_path / "plant3")
    library = ctypes.CDLL(str(unzipdir / "binaries" / "x86_64-linux" / "SnakePassiveJoint.so"))
    logged = []
    callback_type = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_char_p)
    callback = callback_type(lambda env, status, category, message: logged.append(message.decode()))
    pointer, boolean = ctypes.c_void_p, ctypes.c_bool
    library.fmi3InstantiateCoSimulation.restype = pointer
    library.fmi3InstantiateCoSimulation.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_char_p, boolean,
                                                    boolean, boolean, boolean, pointer, ctypes.c_size_t, pointer,
                                                    callback_type, pointer]
    instance = library.fmi3InstantiateCoSimulation(b"x", b"{wrong}", None, False, False, False, False, None, 0,
                                                   None, callback, None)
    assert instance is None
    assert any("instantiationToken" in m and "{wrong}" in m for m in logged), logged
    library.fmi3InstantiateScheduledExecution.restype = pointer
    library.fmi3InstantiateScheduledExecution.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_char_p, boolean,
                                                          boolean, pointer, callback_type, pointer, pointer, pointer]
    assert library.fmi3InstantiateScheduledExecution(b"x", b"{wrong}", None, False, False, None, callback,
                                                     None, None, None) is None
    assert any("Scheduled Execution" in m for m in logged)


@pytest.mark.parametrize("version", [2, 3])
def test_stiff_friction_is_refused_naming_the_parameter(plants, tmp_path, version):
    """friction = 1e6 N.m makes the smoothed Coulomb friction a decay rate of ~1e11 1/s:
    RK4 at 1 ms diverged (theta -588 rad within 1 s, every step OK); now the step is refused."""
    inst = plant_instance(plants, tmp_path, version)
    inst.initialize(0.0, None, friction=1e6)
    inst.set(u=0.5)
    with pytest.raises(Exception):
        inst.do_step(0.0, DT)
    assert any("friction" in text and "stable" in text for _, text in inst.messages), inst.log_text()
    assert inst.get("theta") == [0.0]


@pytest.mark.parametrize("version", [2, 3])
def test_moderate_friction_is_integrated_stably(plants, tmp_path, version):
    """friction = 0.5 N.m: 1 ms RK4 steps would be unstable (rate x dt ~ 35); the substeps
    follow the stiffness, and the CS result matches CVode's (ME) to its tolerance."""
    parameters = {"friction": 0.5}
    cs = plant_instance(plants, tmp_path, version)
    cs.initialize(0.0, None, **parameters)
    cs.set(u=0.8)
    theta = []
    for k in range(1000):
        cs.do_step(k * DT, DT)
        theta.append(cs.get("theta")[0])
    cs.free()
    me = simulate_fmu(str(plants[version]), fmi_type="ModelExchange", solver="CVode", relative_tolerance=1e-10,
                      stop_time=1.0, output_interval=DT, start_values={"u": 0.8, **parameters}, output=["theta"])
    assert np.all(np.abs(theta) < 10)
    np.testing.assert_allclose(theta, me["theta"][1:], atol=1e-5)


def _fmusim():
    path = fmusim_path()
    if path is None:
        missing("Reference-FMUs fmusim (/work/shared/tools/bin/fmusim)", "fmusim")
    linked = subprocess.run(["ldd", str(path)], capture_output=True, text=True).stdout
    if "not found" in linked:
        missing(f"fmusim ({linked.strip().splitlines()[0]} ...)", "libsundials-cvode6 libminizip1 libxml2")
    return path


@pytest.mark.parametrize("which, options", [("plant", ["--interface-type", "me", "--solver", "cvode"]),
                                            ("plant", ["--interface-type", "cs"]),
                                            ("controller", ["--interface-type", "cs"])])
def test_reference_fmusim_runs_each_fmi3_fmu(fmus, which, options, tmp_path):
    fmusim = tmp_path / "fmusim"
    fmusim.write_bytes(_fmusim().read_bytes())
    fmusim.chmod(0o755)
    out = tmp_path / "out.csv"
    completed = subprocess.run([str(fmusim), *options, "--stop-time", "1", "--output-interval", "0.01",
                                "--output-file", str(out), str(fmus[which][3])],
                               capture_output=True, text=True, timeout=300)
    assert completed.returncode == 0, completed.stdout + completed.stderr
    rows = np.genfromtxt(out, delimiter=",", names=True)
    assert len(rows) == 101 and np.all(np.isfinite(rows.view((float, len(rows.dtype.names)))))


def test_paper_command_runs_the_fmi3_editions(fmus, tmp_path):
    """`python -m harness paper` with both FMI 3.0 FMUs: 1 s of each scenario with the CS plant (the
    full 10 s, ME plant: 12 of 12 claims, docs/fmi3.md); the report names the editions it ran and
    its every verdict is recomputed from the run files."""
    result = subprocess.run([sys.executable, "-m", "harness", "paper", "--plant", str(fmus["plant"][3]),
                             "--controller", str(fmus["controller"][3]), "--plant-interface", "cs",
                             "--t-end", "1", "--out", str(tmp_path)], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "paper_summary.json").read_text())
    assert summary["claims_total"] == 12
    assert (summary["settings"]["plant_fmi_version"], summary["settings"]["controller_fmi_version"]) == ("3.0", "3.0")
    assert {(m["plant_fmi_version"], m["controller_fmi_version"]) for m in summary["runs"].values()} == {("3.0", "3.0")}
    assert "`SnakePassiveJoint.fmu` (FMI 3.0) and controller `RollingControllerNative.fmu` (FMI 3.0)" in \
        (tmp_path / "report.md").read_text()
    assert check_report(tmp_path) == []
