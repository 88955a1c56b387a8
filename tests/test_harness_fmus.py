"""The harness with our own FMUs: the ground-truth match, swapping, SSP, paper, bench.

The FMUs are built once per session into the test tmp dir (plant and
controller for k = 5, and for k = 4).  Everything goes through the command
line, as a user would.
"""
import json
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from harness.master.results import read_csv
from test_harness_support import (PD_ON_SNAKE, native_controller_fmu, pd_controller_fmu, pd_on_snake_model,
                                  project_fmus, stale_init_pd_controller_fmu)

PAPER_NSLQC = dict(mode=0, q_theta=1e7, q_psi0=1.0, q_dtheta=1.0, q_dpsi0=1.0, r=1.0)
PAPER_NMPC = dict(mode=1, q_theta=1e5, q_psi0=2e5, q_dtheta=5e3, q_dpsi0=1.0, r=1.0)


@pytest.fixture(scope="session")
def native_controller(tmp_path_factory):
    fmu = native_controller_fmu(tmp_path_factory.getbasetemp() / "harness_fmus", k=5)
    if fmu is None:
        pytest.skip("no native controller FMU builder (controller.fmu.native_build) in this tree")
    return fmu


@pytest.fixture(scope="session")
def fmus_k4(tmp_path_factory):
    return project_fmus(tmp_path_factory.getbasetemp() / "harness_fmus", k=4)


@pytest.fixture(scope="session")
def pd_fmu(tmp_path_factory):
    return pd_controller_fmu(tmp_path_factory.getbasetemp() / "harness_fmus")


def _harness(*args, timeout=900):
    result = subprocess.run([sys.executable, "-m", "harness", *map(str, args)],
                            capture_output=True, text=True, timeout=timeout)
    return result


def _params(params: dict) -> list[str]:
    return ["--param", *(f"{k}={v!r}" for k, v in params.items())]


def _reference(settings_overrides: dict, t_end: float, dt: float = 1e-3, k: int = 5,
               s_h_input: str = "hold", **model_params):
    """controller.closed_loop.simulate: the controllers' ground truth on the Python model
    (s_h held over each step by default, like the harness's default)."""
    from controller.closed_loop import simulate
    from controller.settings import ControllerSettings
    from fmu_src.model.snake_model import SnakeModel

    return simulate(SnakeModel(k=k, **model_params), ControllerSettings(**settings_overrides), dt=dt, t_end=t_end,
                    s_h_input=s_h_input)


@pytest.mark.parametrize("controller", ["pythonfmu", "native"])
@pytest.mark.parametrize("mode, params", [("nslqc", PAPER_NSLQC), ("nmpc", PAPER_NMPC)])
def test_cosimulation_matches_the_reference_closed_loop(fmus, request, tmp_path, mode, params, controller):
    """Done-when: plant and either controller FMU (ME plant, CVode rtol 1e-12) vs the Python
    closed loop, 10 s at 1 ms."""
    controller_fmu = fmus[1] if controller == "pythonfmu" else request.getfixturevalue("native_controller")
    out = tmp_path / mode
    controller_params = {k: v for k, v in params.items() if k != "mode"}
    result = _harness("run", "--mode", mode, "--plant", fmus[0], "--controller", controller_fmu,
                      *_params(controller_params), "--out", out)
    assert result.returncode == 0, result.stderr
    data = read_csv(out / "result.csv")
    reference = _reference(params, t_end=10.0)
    assert len(data) == len(reference.t) == 10001
    theta_error = np.max(np.abs(data["theta"] - reference.x[:, 0]))
    psi0_error = np.max(np.abs(data["psi0"] - reference.x[:, 1]))
    print(f"{mode}: max |theta - theta_ref| = {theta_error:.3g} rad, psi0 {psi0_error:.3g} rad")
    assert theta_error < 1e-6 and psi0_error < 1e-6
    np.testing.assert_allclose(data["u"][:-1], reference.u[:-1], atol=1e-5)
    np.testing.assert_allclose(data["psi0_ref"][:-1], reference.psi0_ref[:-1], atol=1e-12)
    summary = json.loads((out / "metrics.json").read_text())
    assert summary["plant_interface"] == "me" and summary["s_h_input"] == "held"
    assert summary["param_targets"]["q_theta"] == ["controller"]
    assert summary["max_abs_theta_rad"] == pytest.approx(reference.max_abs_theta(), abs=1e-6)
    assert summary["controller_cpu_s"] > 0 and summary["wall_s"] > 0
    assert (out / "result.png").stat().st_size > 30_000
    # the paper's runs never declare the loss of control
    assert np.all(data["control_lost"] == 0) and summary["control_lost"] is False
    assert summary["control_lost_at_s"] is None


@pytest.mark.parametrize("controller", ["pythonfmu", "native"])
def test_declared_loss_of_control_is_a_csv_column_and_a_metric(fmus, request, tmp_path, controller):
    """A start beyond the loss rule (theta + 0.1 s * dtheta >= pi/2): the controller's
    control_lost output is 1 from the first row, metrics.json says when."""
    controller_fmu = fmus[1] if controller == "pythonfmu" else request.getfixturevalue("native_controller")
    result = _harness("run", "--mode", "nmpc", "--plant", fmus[0], "--controller", controller_fmu,
                      "--t-end", 0.05, *_params({"theta": 1.2, "dtheta": 5.0}), "--out", tmp_path)
    assert result.returncode == 0, result.stderr
    data = read_csv(tmp_path / "result.csv")
    summary = json.loads((tmp_path / "metrics.json").read_text())
    assert np.all(data["control_lost"] == 1) and summary["control_lost"] is True
    assert summary["control_lost_at_s"] == 0.0


def test_cs_plant_matches_the_reference_too(fmus, tmp_path):
    result = _harness("run", "--mode", "nmpc", "--plant", fmus[0], "--controller", fmus[1], "--t-end", 2,
                      "--plant-interface", "cs", *_params({k: v for k, v in PAPER_NMPC.items() if k != "mode"}),
                      "--out", tmp_path)
    assert result.returncode == 0, result.stderr
    data = read_csv(tmp_path / "result.csv")
    reference = _reference(PAPER_NMPC, t_end=2.0)
    assert np.max(np.abs(data["theta"] - reference.x[:, 0])) < 1e-6


def test_s_h_ramp_matches_the_moving_reference_and_not_the_held_one(fmus, tmp_path):
    """--s-h-hold auto: s_h as a ramp over each step (the gait moves continuously),
    against the reference with a continuously moving s_h.

    Holding s_h lags the gait by half a step on average, which the two ground
    truths tell apart clearly."""
    result = _harness("run", "--mode", "nslqc", "--plant", fmus[0], "--controller", fmus[1], "--t-end", 2,
                      "--s-h-hold", "auto", *_params({k: v for k, v in PAPER_NSLQC.items() if k != "mode"}),
                      "--out", tmp_path)
    assert result.returncode == 0, result.stderr
    data = read_csv(tmp_path / "result.csv")
    assert np.all(data["s_h_rate"][:-1] > 0.0)
    assert json.loads((tmp_path / "metrics.json").read_text())["s_h_input"] == "ramp"
    moving = _reference(PAPER_NSLQC, t_end=2.0, s_h_input="continuous")
    assert np.max(np.abs(data["theta"] - moving.x[:, 0])) < 1e-6
    held = _reference(PAPER_NSLQC, t_end=2.0, s_h_input="hold")
    assert np.max(np.abs(data["theta"] - held.x[:, 0])) > 1e-5


def test_our_plant_under_a_different_controller_fmu(fmus, pd_fmu, tmp_path):
    """Swap: a fixed-gain PD law built with pythonfmu drives our plant FMU (--controller)."""
    from fmu_src.model.snake_model import SnakeModel

    model = SnakeModel()
    x0 = [0.02, model.psi0_ref(PD_ON_SNAKE["s_h_start"]), 0.0, 0.0]
    params = dict(PD_ON_SNAKE, theta=x0[0], psi0=x0[1])
    result = _harness("run", "--plant", fmus[0], "--controller", pd_fmu, "--t-end", 2, *_params(params),
                      "--out", tmp_path)
    assert result.returncode == 0, result.stderr
    data = read_csv(tmp_path / "result.csv")
    expected = pd_on_snake_model(model, PD_ON_SNAKE, x0, 1e-3, 2.0)
    assert np.max(np.abs(data["theta"] - expected[:, 1])) < 1e-6
    assert np.max(np.abs(data["psi0"] - expected[:, 2])) < 1e-6
    summary = json.loads((tmp_path / "metrics.json").read_text())
    assert summary["param_targets"]["k_theta"] == ["controller"]
    assert summary["param_targets"]["theta"] == ["plant"]
    assert summary["s_h_input"] == "held"  # the PD FMU does not tell its s_h rate
    assert abs(data["theta"][-1]) < 0.05


def test_our_controller_on_a_plant_fmu_built_for_another_k(fmus_k4, tmp_path):
    """Swap: plant and controller FMUs built for passive joint k = 4 (--plant, --controller)."""
    from fmu_src.model.snake_model import SnakeModel

    plant, controller = fmus_k4
    psi0_start = SnakeModel(k=4).psi0_ref(0.35)  # the schedule starts at 0.35 m, inside k=4's [0.28, 0.846]
    result = _harness("run", "--mode", "nslqc", "--plant", plant, "--controller", controller, "--t-end", 3,
                      *_params(dict(q_theta=1e7, q_psi0=1.0, q_dtheta=1.0, q_dpsi0=1.0, psi0=psi0_start)),
                      "--out", tmp_path)
    assert result.returncode == 0, result.stderr
    data = read_csv(tmp_path / "result.csv")
    reference = _reference(PAPER_NSLQC, t_end=3.0, k=4)
    assert reference.x[0, 1] == pytest.approx(psi0_start)
    assert np.max(np.abs(data["theta"] - reference.x[:, 0])) < 1e-6


def test_gait_parameter_reaches_both_fmus(fmus, tmp_path):
    """Swap: a plant with another gait height; --param h_c goes to the plant and the controller."""
    from harness.master.interface import read_fmu

    # the controller's schedule end is a parameter (2*pi*r_c of the default gait), not re-derived from h_c
    s_h_end = float(read_fmu(fmus[1], "controller").variables["s_h_end"].start)
    result = _harness("run", "--mode", "nslqc", "--plant", fmus[0], "--controller", fmus[1], "--t-end", 3,
                      *_params(dict(q_theta=1e7, q_psi0=1.0, q_dtheta=1.0, q_dpsi0=1.0, h_c=0.26)),
                      "--out", tmp_path)
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "metrics.json").read_text())
    assert summary["param_targets"]["h_c"] == ["plant", "controller"]
    data = read_csv(tmp_path / "result.csv")
    reference = _reference(dict(PAPER_NSLQC, s_h_end=s_h_end), t_end=3.0, h_c=0.26)
    assert np.max(np.abs(data["theta"] - reference.x[:, 0])) < 1e-6
    default_gait = _reference(dict(PAPER_NSLQC, s_h_end=s_h_end), t_end=3.0)
    assert np.max(np.abs(data["theta"] - default_gait.x[:, 0])) > 1e-4  # really another plant


def test_bad_parameter_value_is_the_fmus_one_line_error(fmus, tmp_path):
    result = _harness("run", "--mode", "nslqc", "--plant", fmus[0], "--controller", fmus[1], "--t-end", 0.01,
                      "--param", "l0=-0.07", "--out", tmp_path)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "l0" in lines[0], result.stderr
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize("interface", ["me", "cs"])
def test_plant_rejecting_s_h_is_a_one_line_error_with_its_reason(fmus, pd_fmu, tmp_path, interface):
    """A controller driving s_h beyond 2*pi*r_c: the plant's fmi2Error and its log message."""
    result = _harness("run", "--plant", fmus[0], "--controller", pd_fmu, "--plant-interface", interface,
                      *_params(dict(s_h_start=0.6, s_h_end=0.95, t_ramp=1.0)), "--t-end", 1, "--out", tmp_path)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in result.stderr, result.stderr
    assert lines[0].startswith("error: plant FMU SnakePassiveJoint.fmu") and "outside the valid range" in lines[0]


def test_plant_starts_from_the_controller_outputs_in_initialization_mode(fmus, tmp_path_factory, tmp_path):
    """The harness seeds the plant's s_h with the controller's s_h read in Initialization Mode,
    as libcosim and Ecos do: a controller that computes it only when leaving that mode hands
    the plant s_h = 0, and the error says so."""
    stale = stale_init_pd_controller_fmu(tmp_path_factory.getbasetemp() / "harness_fmus")
    result = _harness("run", "--plant", fmus[0], "--controller", stale, *_params(PD_ON_SNAKE), "--t-end", 0.1,
                      "--out", tmp_path)
    assert result.returncode == 2
    line = result.stderr.strip()
    assert "\n" not in line and "Traceback" not in line, line
    assert "s_h = 0 m is outside the valid range" in line
    assert "s_h = 0 in Initialization Mode, 0.6 after it" in line and "not valid in Initialization Mode" in line


def test_unknown_param_names_the_known_ones(fmus, tmp_path):
    result = _harness("run", "--plant", fmus[0], "--controller", fmus[1], "--param", "q_tehta=1",
                      "--out", tmp_path)
    assert result.returncode == 2
    line = result.stderr.strip()
    assert "\n" not in line and "unknown --param q_tehta" in line and "q_theta" in line and "h_c" in line


def test_ssp_runs_in_fmpy_like_the_harness(fmus, tmp_path):
    from fmpy.ssp.ssd import read_ssd

    result = _harness("ssp", "--mode", "nslqc", "--plant", fmus[0], "--controller", fmus[1], "--t-end", 0.5,
                      "--out", tmp_path)
    assert result.returncode == 0, result.stderr
    ssp = tmp_path / "SnakeRollingSystem.ssp"
    with zipfile.ZipFile(ssp) as zf:
        names = set(zf.namelist())
    assert {"SystemStructure.ssd", "resources/SnakePassiveJoint.fmu", "resources/RollingController.fmu"} <= names
    ssd = read_ssd(str(ssp))  # validates against the SSP 1.0 schema
    assert len(ssd.system.connections) == 6
    check = json.loads((tmp_path / "ssp_check.json").read_text())
    assert check["matches"] and check["vs_harness_same_coupling"]["max_abs_diff_theta"] <= 1e-9
    assert check["vs_harness_same_coupling"]["steps_compared"] == 500
    assert "simulate_ssp" in result.stdout


def test_paper_reproduces_every_claim(fmus, tmp_path):
    """The whole Section 5 (10 s runs, CS plant to keep the suite quick)."""
    result = _harness("paper", "--plant", fmus[0], "--controller", fmus[1], "--plant-interface", "cs",
                      "--out", tmp_path)
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "paper_summary.json").read_text())
    rows = summary["claims"]
    assert len(rows) == 12
    timed = [r for r in rows if "0.53" in r["claim"] or "real time" in r["claim"] or "Riccati" in r["claim"]]
    assert len(timed) == 3  # CPU-time claims are measured, not asserted (machine load)
    failing = [r["claim"] for r in rows if r not in timed and not r["holds"]]
    assert failing == []
    report = (tmp_path / "report.md").read_text()
    assert report.count("\n| 5.") == 12 and "| yes |" in report
    assert report.count(" | no |\n") >= 4  # the runs table's "control lost" column: never in the paper runs
    for png in ("controllability.png", "fig12_nslqc.png", "fig13_nmpc_vs_nslqc.png"):
        data = (tmp_path / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 50_000
    for run in ("nslqc_q1e7", "nslqc_q1e8", "nslqc_fig13", "nmpc_fig13"):
        assert (tmp_path / "runs" / run / "result.csv").exists()
        assert np.all(read_csv(tmp_path / "runs" / run / "result.csv")["control_lost"] == 0), run
    # every verdict (the timed ones too) recomputed from the run CSVs with the documented criteria
    from paper_check import check_report

    assert check_report(tmp_path) == []
    # ... and the recomputation notices a report that disagrees with its files
    summary["claims"][3]["holds"] = not summary["claims"][3]["holds"]
    (tmp_path / "paper_summary.json").write_text(json.dumps(summary))
    assert any(p.startswith(summary["claims"][3]["id"]) for p in check_report(tmp_path))


def test_bench_json_last_line(fmus):
    result = _harness("bench", "--json", "--plant", fmus[0], "--controller", fmus[1], "--t-end", 0.5)
    assert result.returncode == 0, result.stderr
    figures = json.loads(result.stdout.strip().splitlines()[-1])
    for key in ("nmpc_total_s", "nmpc_update_us_median", "nslqc_riccati_s", "cosim_wall_s",
                "controller_fmu_overhead_us", "pythonfmu_controller_fmu_overhead_us",
                "pythonfmu_cosim_wall_cs_plant_s"):
        assert isinstance(figures[key], float) and figures[key] > 0, key
    assert figures["controller_fmu_kind"] == "pythonfmu"
    # relations between the figures that hold exactly whatever the machine's load
    for label in ("nmpc_default", "nmpc_n20_k5_1ms"):
        run = figures["library"][label]
        steps = round(10.0 / run["dt_s"]) + 1
        # a total of per-update times: at least half of them are >= the median, none > the max
        assert 0.5 * steps * run["update_us_median"] * 1e-6 <= run["total_cpu_s"] <= steps * run["update_us_max"] * 1e-6
        assert run["native_update_us_median"] <= run["update_us_median"] <= run["update_us_max"]  # call inside step
    me = figures["cosim"][figures["controller_fmu_kind"]]["me"]
    assert figures["cosim_controller_cpu_s"] == me["controller_cpu_s"]
    assert figures["controller_fmu_overhead_us"] == me["controller_fmu_overhead_us_median"]
    assert me["controller_fmu_overhead_us_mean"] == pytest.approx(
        me["controller_do_step_us_mean"] - me["controller_solve_us_mean"], rel=1e-9)
    assert me["controller_cpu_s"] == pytest.approx(me["controller_solve_us_mean"] * 1e-6 * 500, rel=1e-9)  # 0.5 s
