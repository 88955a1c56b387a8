"""The multibody against the paper's assumption (harness/validate/gait.py; the model identified
from it is fmu_src/multibody/identification.py's, tested in test_multibody_identification.py)."""
import math

import numpy as np
import pytest

pytest.importorskip("mujoco")

from harness.validate import gait as mi  # noqa: E402


def test_measure_point_where_the_tail_rolls_like_the_cart():
    """At s_h = 0.36 m the base moves sideways as the paper's cart (-r0 per radian of roll, within
    15 %), at a settled equilibrium."""
    row = mi.measure_point(0.36)
    assert row["base_sideways_per_roll_m"] == pytest.approx(-0.028, rel=0.15)
    assert math.isfinite(row["psi0_d_multibody"]) and abs(row["equilibrium_residual_nm"]) < 1e-3


def test_report_has_the_gait_table_and_both_models_with_head_up(tmp_path):
    """validate's report: the gait-against-assumption rows (a real and an oscillating mode) and the
    model loops' table with its head-up column and the animation linked relative to the report."""
    from harness.validate.report import write_report
    from fmu_src.multibody.identification import four_state_matrices
    real = mi._model_figures(*four_state_matrices(np.array([64.0, -32.0, 0.0, 0.0]), -0.5), vaf_fit=0.99,
                             vaf_check=0.97)
    osc = mi._model_figures(*four_state_matrices(np.array([-100.0, -32.0, 10.0, 0.0]), -0.5), vaf_fit=0.99,
                            vaf_check=0.97)
    row = {"s_h": 0.4, "psi0_d_multibody": 0.5, "psi0_d_simplified": 0.4, "settled_tail_lift_m": 0.03,
           "settled_tail_penetration_m": 0.0, "gait_penetration_band_m": 0.02, "base_sideways_per_roll_m": -0.028,
           "base_rocking_per_roll": 0.05, "roll_step_ratio": 0.5}
    rows = [dict(row, identified=real, simplified=real), dict(row, s_h=0.45, identified=osc, simplified=real)]
    anim = tmp_path / "runs" / "model_x" / "animation.gif"
    loops = [{"case": "nmpc_fig13", "model": "identified", "plant": "multibody", "max_abs_theta_rad": 1.5,
              "max_abs_u_rad_s2": 100.0, "head_up": False, "head_lost_at_s": 1.9, "reached_s": 2.0,
              "nmpc_fallbacks": 2, "animation": str(anim)}]
    write_report(tmp_path / "report.md", {"dt_s": 1e-3, "t_end_s": 10.0, "multibody_params": {}, "roll_step": [],
                                          "closed_loop": [], "gait_along": rows, "model_loops": loops})
    text = (tmp_path / "report.md").read_text()
    assert "| 0.4 | 0.5 | 0.4 | 30.0 | 0.0 | 20.0 | -28.0 |" in text
    assert "| 8 / 8 | -1 | -1 | 0.99 / 0.97 |" in text        # lambda = 8, g = -0.5 - 32/64
    assert "5 osc 1.4 Hz / 8 | abs " in text                  # the growing oscillation
    assert "| head up |" in text and "| nmpc_fig13 | identified | multibody | 1.5 | 100 | no | 1.9 |" in text
    assert "[gif](runs/model_x/animation.gif)" in text


def test_cache_key_follows_the_physics_not_the_pictures(monkeypatch):
    from fmu_src.multibody import snake_multibody_core as core
    grid = np.linspace(0.35, 0.8, 5)
    key = mi._cache_key(grid, None)
    monkeypatch.setattr(core, "VISUAL_XML", core.VISUAL_XML.replace("1024", "2048"))
    assert mi._cache_key(grid, None) == key
    assert mi._cache_key(grid, {"floor_friction": 0.5}) != key
    assert mi._cache_key(grid[:4], None) != key
