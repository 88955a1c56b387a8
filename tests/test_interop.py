"""Our FMUs in co-simulation masters nobody here wrote: libcosim and Ecos.

Each closed loop (plant + the native C controller, and plant + the pythonfmu
controller; the paper's NSLQC Fig. 12 and NMPC
Fig. 13 scenarios, 1 ms, 10 s) runs in libcosim (libcosimpy), in Ecos through
its Python API, through its SSP import with the scenario as the parameter set
named in init, and in the ``ecos`` command-line program (a C++ host, which
must exit 0).  Each run is compared with the fmpy harness run with the same
coupling: both masters step every FMU from the values exchanged at t
(Jacobi), which the harness does with ``coupling="jacobi"`` and a
Co-Simulation plant.

The FMI 3.0 editions of the plant and the native controller
(docs/fmi3.md) run the same loops in Ecos (Python API, SSP import, the
``ecos`` program: Ecos imports FMI 3.0 Co-Simulation) over a short stretch
of both scenarios; libcosim has no FMI 3.0 import and refuses them.

Every master run is its own process (``python -m harness.interop.masters``): libcosim
ends the whole process on an FMU error, so an in-process run could take the
suite down with it.  The master still hosts the FMUs in a Python process, so
the pythonfmu controller uses that interpreter, as in any Python host.
"""
import json
import subprocess
import sys

import numpy as np
import pytest

from harness.master.interface import read_fmu
from harness.interop.masters import compare_with_harness, harness_jacobi
from harness.paper.report import CASES
from harness.master.results import read_csv
from fmi_editions import build_editions
from system_deps import import_or_skip
from test_harness_support import native_controller_fmu, project_fmus

pytest.importorskip("libcosimpy", reason="libcosimpy (pip, Python >= 3.11) is in the test extra")
import_or_skip("ecospy", "libtbb12")  # the wheel links libtbb.so.12 without declaring it

SCENARIOS = {"nslqc_fig12": CASES["nslqc_q1e7"], "nmpc_fig13": CASES["nmpc_fig13"]}
DT, T_END = 1e-3, 10.0
STEPS = int(round(T_END / DT))
# Same FMI calls with the same values as the harness: the masters agree with it
# to rounding (1e-12 rad measured), except the ecos program's CSV, which has six
# decimals (rounding error up to 5e-7 rad).  The bound:
THETA_TOLERANCE = 1e-6


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    base = tmp_path_factory.getbasetemp() / "harness_fmus"
    plant, pythonfmu_controller = project_fmus(base, k=5)
    return {"plant": plant, "pythonfmu": pythonfmu_controller, "native": native_controller_fmu(base, k=5)}


@pytest.fixture(scope="session")
def harness_reference(fmus):
    """The fmpy harness with the masters' coupling, once per (controller, scenario)."""
    cache = {}

    def reference(controller: str, scenario: str):
        if (controller, scenario) not in cache:
            plant, ctrl = read_fmu(fmus["plant"], "plant"), read_fmu(fmus[controller], "controller")
            cache[controller, scenario] = harness_jacobi(plant, ctrl, SCENARIOS[scenario], DT, T_END).data
        return cache[controller, scenario]
    return reference


def _interop(tool, plant, controller, params, out, timeout=300, t_end=T_END):
    return subprocess.run([sys.executable, "-m", "harness.interop.masters", tool, "--plant", str(plant),
                           "--controller", str(controller), "--dt", repr(DT), "--t-end", repr(t_end),
                           "--param", *(f"{k}={v!r}" for k, v in params.items()), "--out", str(out)],
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
@pytest.mark.parametrize("tool, controller", [
    ("libcosim", "native"),
    ("ecos", "native"),
    ("ecos-ssp", "native"),
    ("ecos-cli", "native"),     # a C++ host, no Python needed
    ("libcosim", "pythonfmu"),
    ("ecos", "pythonfmu"),
    ("ecos-ssp", "pythonfmu"),
    ("ecos-cli", "pythonfmu"),  # a C++ host: libpython preloaded for the pythonfmu binary
])
def test_closed_loop_in_a_third_party_master_matches_the_harness(fmus, harness_reference, tmp_path,
                                                                  tool, controller, scenario):
    if fmus[controller] is None:
        pytest.skip("no native controller FMU builder (controller.fmu.native_build) in this tree")
    result = _interop(tool, fmus["plant"], fmus[controller], SCENARIOS[scenario], tmp_path)
    assert result.returncode == 0, result.stderr.strip()
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    data = read_csv(tmp_path / "interop.csv")
    assert len(data) == STEPS and summary["steps"] == STEPS
    np.testing.assert_allclose(data["time"], DT * np.arange(1, STEPS + 1), rtol=0, atol=1e-12)
    diff = compare_with_harness(data, harness_reference(controller, scenario))
    print(f"{tool} + {controller} controller, {scenario}: max |theta - harness jacobi| "
          f"{diff['max_abs_diff_theta']:.3g} rad, u {diff['max_abs_diff_u']:.3g} rad/s2, "
          f"max |theta| {diff['max_abs_theta_rad']:.4g} rad, wall {summary['wall_s']:.2f} s")
    assert diff["max_abs_diff_theta"] <= THETA_TOLERANCE
    assert diff["max_abs_diff_psi0"] <= THETA_TOLERANCE
    assert diff["max_abs_diff_s_h"] <= THETA_TOLERANCE
    # a closed loop that really ran the gait: s_h from k*l0 to 2*pi*r_c, theta stirred and held
    assert data["s_h"][-1] > 0.84 and 1e-3 < diff["max_abs_theta_rad"] < 0.1


# FMI 3.0: a short stretch, the same comparison.  1.5 s: the ecos program drops the last
# step at some stop times (1 s among them), see the multibody test below.
FMI3_T_END = 1.5
# The Python API and the SSP import hand the values over unrounded: the same FMI calls with
# the same values as the harness, so rounding is all that may differ (measured over 1 s:
# 8e-17 rad NSLQC, 1.5e-13 rad NMPC).  The ecos program's CSV: its six decimals.
FMI3_THETA_TOLERANCE = {"ecos": 1e-12, "ecos-ssp": 1e-12, "ecos-cli": THETA_TOLERANCE}


@pytest.fixture(scope="session")
def fmi3_fmus(tmp_path_factory):
    base = tmp_path_factory.getbasetemp() / "fmi3_editions"
    return {which: build_editions(base, which, versions=(3,))[3] for which in ("plant", "controller")}


@pytest.mark.parametrize("scenario", sorted(SCENARIOS))
@pytest.mark.parametrize("tool", sorted(FMI3_THETA_TOLERANCE))
def test_fmi3_closed_loop_in_ecos_matches_the_harness(fmi3_fmus, tmp_path, tool, scenario):
    steps = int(round(FMI3_T_END / DT))
    result = _interop(tool, fmi3_fmus["plant"], fmi3_fmus["controller"], SCENARIOS[scenario], tmp_path,
                      t_end=FMI3_T_END)
    assert result.returncode == 0, result.stderr.strip()
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    data = read_csv(tmp_path / "interop.csv")
    assert len(data) == steps and summary["steps"] == steps
    plant, controller = read_fmu(fmi3_fmus["plant"], "plant"), read_fmu(fmi3_fmus["controller"], "controller")
    assert plant.fmi_version == controller.fmi_version == "3.0"
    diff = compare_with_harness(data, harness_jacobi(plant, controller, SCENARIOS[scenario], DT, FMI3_T_END).data)
    print(f"FMI 3.0 {tool}, {scenario}, {FMI3_T_END:g} s: max |theta - harness jacobi| "
          f"{diff['max_abs_diff_theta']:.3g} rad, u {diff['max_abs_diff_u']:.3g} rad/s2, "
          f"max |theta| {diff['max_abs_theta_rad']:.4g} rad, wall {summary['wall_s']:.2f} s")
    for name in ("theta", "psi0", "s_h"):
        assert diff[f"max_abs_diff_{name}"] <= FMI3_THETA_TOLERANCE[tool], name
    # the loop ran the gait: s_h moved off its start, the passive joint was stirred
    assert np.ptp(data["s_h"]) > 0 and np.ptp(data["u"]) > 0 and diff["max_abs_theta_rad"] > 1e-3


def test_libcosim_refuses_fmi3_fmus_in_one_line(fmi3_fmus, tmp_path):
    result = _interop("libcosim", fmi3_fmus["plant"], fmi3_fmus["controller"], SCENARIOS["nslqc_fig12"], tmp_path,
                     t_end=0.01)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "libcosim runs FMI 1.0 and 2.0 FMUs only" in lines[0], result.stderr
    assert "plant SnakePassiveJoint.fmu and controller RollingControllerNative.fmu are FMI 3.0" in lines[0]


@pytest.mark.parametrize("args, message", [
    (["--t-end", "0.0105"], "whole number of steps"),
    (["--param", "no_such=1"], "unknown --param no_such"),
    (["--controller", "{plant}"], "lacks the controller interface"),
])
def test_interop_bad_input_is_one_line(fmus, tmp_path, args, message):
    args = [a.format(plant=fmus["plant"]) for a in args]
    result = subprocess.run([sys.executable, "-m", "harness.interop.masters", "ecos", "--plant", str(fmus["plant"]),
                             "--controller", str(fmus["pythonfmu"]), "--t-end", "0.01", *args, "--out", str(tmp_path)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], result.stderr


def test_multibody_plant_in_the_ecos_program_matches_the_harness(fmus, tmp_path):
    """SnakeMultibodyPlant.fmu (pythonfmu + MuJoCo behind the strict C front) with the native
    controller in the ecos program, a C++ host with libpython preloaded: it runs, exits 0 (no
    crash at exit) and agrees with the harness (Jacobi) to the CSV's six decimals.  2 s of
    NSLQC (q = 1e7) at the FMU's default MuJoCo step (0.25 ms) and roll limits, 1.5 s: before the
    head is lost (at 2.08 s with these defaults, docs/multibody-validation.md); the ecos program
    drops the last step at some stop times (0.5, 1 and 5 s: 499 of 500 rows), not at 1.5 s."""
    pytest.importorskip("mujoco")
    if fmus["native"] is None:
        pytest.skip("no native controller FMU builder (controller.fmu.native_build) in this tree")
    from fmu_src.multibody.build import build_multibody_fmu
    multibody = build_multibody_fmu(tmp_path / "fmu", k=5)
    params, t_end = dict(CASES["nslqc_q1e7"]), 1.5
    result = subprocess.run([sys.executable, "-m", "harness.interop.masters", "ecos-cli", "--plant", str(multibody),
                             "--controller", str(fmus["native"]), "--dt", repr(DT), "--t-end", repr(t_end),
                             "--param", *(f"{k}={v!r}" for k, v in params.items()), "--out", str(tmp_path)],
                            capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr.strip()
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["python_preloaded"] and summary["returncode"] == 0
    data = read_csv(tmp_path / "interop.csv")
    reference = harness_jacobi(read_fmu(multibody, "plant"), read_fmu(fmus["native"], "controller"),
                               params, DT, t_end).data
    diff = compare_with_harness(data, reference)
    print(f"ecos-cli + multibody plant + native controller, nslqc q1e7, {t_end:g} s: max |theta - harness| "
          f"{diff['max_abs_diff_theta']:.3g} rad, max |theta| {diff['max_abs_theta_rad']:.3g} rad, "
          f"wall {summary['wall_s']:.2f} s")
    assert len(data) == 1500
    # as the cases above, u not compared: the NSLQC gain (~3e3 rad/s2 per rad) turns state
    # differences below the CSV's 1e-6 resolution into up to 4e-5 rad/s2 (measured)
    for name in ("theta", "psi0", "dtheta", "s_h"):
        assert diff[f"max_abs_diff_{name}"] <= THETA_TOLERANCE, name
    assert 0.05 < diff["max_abs_theta_rad"] < 0.5   # the passive joint moved, the head stayed up
