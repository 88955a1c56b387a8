"""The paper report's criteria and the bench's figures, checked by relations that can fail.

* harness.paper.report.CRITERIA holds every constant the verdicts use and equals the
  paper's numbers and the project's documented readings (seeded: loosened
  tenfold); the full recomputation of the verdicts from the run CSVs runs after
  the paper run in tests/test_harness_fmus.py (tests/paper_check.py);
* the bench's co-simulation figures: the CPU total is the sum of the per-step
  solve times of the run, the FMU overhead the difference of the two measured
  per-step figures (doStep wall time minus the controller's own solve time).
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from paper_check import EXPECTED_CRITERIA


def test_paper_criteria_are_the_documented_ones():
    from harness.paper import report as paper

    assert paper.CRITERIA == EXPECTED_CRITERIA
    assert paper.PAPER_NMPC_CPU_S == 0.53 and paper.THETA_CLOSE_RAD == 0.05


def test_paper_rows_use_the_criteria(monkeypatch):
    """The verdicts follow CRITERIA (a criterion written a second time in a row would not)."""
    from harness.paper import report as paper

    run = dict(max_abs_theta_rad=0.04, rms_theta_rad=0.01, max_abs_psi0_error_rad=0.1, max_abs_u_rad_s2=3.0,
               controller_cpu_s=0.4, max_abs_dpsi0=1.0, max_abs_dtheta=0.1, max_solve_time_s=1e-4)
    runs = {name: dict(run) for name in ("nslqc_q1e7", "nslqc_q1e8", "nslqc_fig13", "nmpc_fig13")}
    runs["nslqc_q1e8"].update(max_abs_theta_rad=0.02, rms_theta_rad=0.005)

    def verdicts():
        rows = paper.closed_loop_claims(runs, {}, 0.01, 1e-3, 0.1, 10.0)
        return {r["id"]: r["holds"] for r in rows}

    assert verdicts()["nslqc_theta_close"] and verdicts()["nmpc_cpu_paper"]
    monkeypatch.setitem(paper.CRITERIA, "theta_close_rad", 0.03)
    monkeypatch.setitem(paper.CRITERIA, "paper_nmpc_cpu_s", 0.3)
    assert not verdicts()["nslqc_theta_close"] and not verdicts()["nmpc_cpu_paper"]


# --- bench relations ------------------------------------------------------------------------

def _fake_run(solve, ctrl_wall, plant_wall, theta):
    n = len(solve)
    data = np.zeros(n, dtype=[("theta", float), ("solve_time", float)])
    data["solve_time"] = solve
    data["theta"] = theta
    return SimpleNamespace(data=data, controller_step_wall_s=np.asarray(ctrl_wall, float),
                           plant_step_wall_s=np.asarray(plant_wall, float), wall_s=1.5,
                           controller_init_wall_s=0.25)


def test_bench_figures_of_a_hand_made_run():
    """Numbers known by hand: the last row (no step) is not part of the CPU total."""
    from harness.bench import cosim_figures

    run = _fake_run(solve=[1e-4, 2e-4, 3e-4, 0.0], ctrl_wall=[3e-4, 5e-4, 4e-4],
                    plant_wall=[1e-5, 3e-5, 2e-5], theta=[0.0, -0.2, 0.1, 0.05])
    fig = cosim_figures(run)
    assert fig["controller_cpu_s"] == pytest.approx(6e-4, rel=1e-14)
    assert fig["controller_fmu_overhead_us_median"] == pytest.approx(200.0)  # overheads 200, 300, 100 us
    assert fig["controller_fmu_overhead_us_mean"] == pytest.approx(200.0)
    assert fig["controller_do_step_us_median"] == pytest.approx(400.0)
    assert fig["plant_step_us_median"] == pytest.approx(20.0)
    assert fig["max_abs_theta_rad"] == 0.2 and fig["wall_s"] == 1.5 and fig["controller_init_s"] == 0.25


def test_bench_figures_are_relations_of_the_measured_run(fmus):
    """On a real run: CPU total = sum of the per-step solve times; overhead = doStep wall - solve time."""
    from harness.bench import NMPC_PAPER, cosim_figures
    from harness.master.cosim import RunConfig, run_cosimulation
    from harness.master.interface import read_fmu

    plant, controller = read_fmu(fmus[0], "plant"), read_fmu(fmus[1], "controller")
    result = run_cosimulation(plant, controller, RunConfig(dt=1e-2, t_end=0.5, params=dict(NMPC_PAPER),
                                                           plant_interface="cs", progress=False))
    fig = cosim_figures(result)
    solve = result.data["solve_time"]
    wall = result.controller_step_wall_s
    assert solve[-1] == 0.0 and len(wall) == len(solve) - 1
    assert fig["controller_cpu_s"] == pytest.approx(math.fsum(solve), rel=1e-12)
    # means are linear: the mean overhead is exactly the difference of the two mean figures
    assert fig["controller_fmu_overhead_us_mean"] == pytest.approx(
        fig["controller_do_step_us_mean"] - fig["controller_solve_us_mean"], rel=1e-9, abs=1e-9)
    assert fig["controller_fmu_overhead_us_median"] == pytest.approx(float(np.median(wall - solve[:-1])) * 1e6)
    # the controller's own time is part of the wall time around its doStep
    assert np.all(solve[:-1] <= wall + 1e-4)
    assert 0 < fig["controller_fmu_overhead_us_median"] < fig["controller_do_step_us_median"]
