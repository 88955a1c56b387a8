"""The multibody against the paper's assumption and the model identified from it
(harness/multibody_identify.py)."""
import math

import numpy as np
import pytest

pytest.importorskip("mujoco")

from harness import multibody_identify as mi  # noqa: E402


def test_input_gain_at_the_unstable_pole():
    # theta'' = 64 theta - 32 psi0 - 0.5 u: lambda = 8, g = -0.5 + 0 - 32/64
    lam, g = mi.input_gain_at_unstable_pole(64.0, -32.0, 0.0, 0.0, -0.5)
    assert lam == pytest.approx(8.0) and g == pytest.approx(-1.0)
    lam, g = mi.input_gain_at_unstable_pole(0.0, 1.0, 0.0, 4.0, 1.0)   # no unstable pole
    assert lam is None and g is None
    # a growing oscillation: poles 5 +- 8.66j; g = b + a2/lambda^2 = 1 - 100/lambda^2
    mode = mi.mode_gain({"a1": -100.0, "a2": -100.0, "a3": 10.0, "a4": 0.0, "b": 1.0})
    lam = complex(5.0, math.sqrt(75.0))
    assert mode["growth"] == pytest.approx(5.0) and mode["frequency_hz"] == pytest.approx(math.sqrt(75) / (2 * math.pi))
    assert mode["g"] is None and mode["g_abs"] == pytest.approx(abs(1 - 100 / lam ** 2))


def test_output_error_fit_recovers_the_coefficients():
    """Runs made by the model itself (with the experiments' roll laws): the fit finds its
    coefficients from the simplified model's as the start."""
    true = np.array([40.0, -60.0, -1.0, 3.0, -0.2, 0.5])
    runs = []
    for name in mi.FIT_EXPERIMENTS:
        law, kick = mi._law(name)
        n = int(round(mi.IDENT_WINDOW / mi.DT))
        t = mi.DT * np.arange(n + 1)
        u = np.array([law(x) for x in t])
        dps = np.concatenate([[0.0], np.cumsum(u[:-1]) * mi.DT])
        ps = 1.0 + np.concatenate([[0.0], np.cumsum(0.5 * (dps[1:] + dps[:-1])) * mi.DT])
        r = np.stack([t, np.zeros_like(t), ps, np.zeros_like(t), dps, u], axis=1)
        r[:, 1] = mi._simulate_theta(true, r, 1.0, kick)
        r[:, 3] = np.gradient(r[:, 1], mi.DT)
        runs.append(r)
    coef, explained = mi._fit(runs, 1.0, np.array([60.0, -40.0, 0.0, 0.0, -0.15, 0.0]))
    assert np.allclose(coef, true, rtol=2e-3, atol=2e-3) and explained > 0.999


def test_identified_model_is_the_tables():
    from controller.model_functions import ModelFunctions
    from fmu_src.model import SnakeModel
    base = ModelFunctions.from_model(SnakeModel(k=5))
    rows = [{"s_h": s, "psi0_d_multibody": 1.0 + s, "identified": {"a1": 50 + 10 * s, "a2": -40.0, "a3": -0.5,
                                                                     "a4": 2.0, "b": -0.1 * s, "c": 4.0}}
            for s in (0.35, 0.6, 0.846)]
    model = mi.identified_model_functions(base, rows)
    A, B = (np.asarray(m, float) for m in model.linearize(0.6, model.p))
    assert A[2].tolist() == pytest.approx([56.0, -40.0, -0.5, 2.0]) and B.ravel()[2] == pytest.approx(-0.06)
    G = np.asarray(model.geometry(0.6, model.p)).ravel()
    assert G[model.g_psi0_ref] == pytest.approx(1.6 + 4.0 / 40.0)   # psi0_d - c/a2: no bias left
    x_eq = [0.0, G[model.g_psi0_ref], 0.0, 0.0]
    assert np.allclose(np.asarray(model.ode(x_eq, 0.0, 0.6, model.p), float), 0.0)


def test_measure_point_where_the_tail_rolls_like_the_cart():
    """At s_h = 0.36 m the base moves sideways as the paper's cart (-r0 per radian of roll, within
    15 %), the four-state fit explains theta, and its 50 ms predictions on unseen runs are no
    worse than the simplified model's."""
    row = mi.measure_point(0.36)
    assert row["base_sideways_per_roll_m"] == pytest.approx(-0.028, rel=0.15)
    assert row["identified"]["explained"] > 0.9
    assert row["identified"]["check_ahead_theta_rms"] <= 1.2 * row["simplified"]["check_ahead_theta_rms"]
    assert math.isfinite(row["psi0_d_multibody"]) and abs(row["equilibrium_residual_nm"]) < 1e-3


def test_report_has_the_gait_table_and_both_models_with_head_up(tmp_path):
    """validate's report: the gait-against-assumption rows (a real and an oscillating mode) and the
    model loops' table with its head-up column and the animation linked relative to the report."""
    from harness.validate import write_report
    coef = {"a1": 64.0, "a2": -32.0, "a3": 0.0, "a4": 0.0, "b": -0.5, "c": 0.0, "explained": 0.99,
            "check_ahead_theta_rms": 1e-3, "check_one_step_dtheta_rms": 1e-2}
    osc = dict(coef, a1=-100.0, a3=10.0)
    row = {"s_h": 0.4, "psi0_d_multibody": 0.5, "psi0_d_simplified": 0.4, "settled_tail_lift_m": 0.03,
           "settled_tail_penetration_m": 0.0, "gait_penetration_band_m": 0.02, "base_sideways_per_roll_m": -0.028,
           "base_rocking_per_roll": 0.05, "roll_step_ratio": 0.5}
    rows = [dict(row, identified=dict(coef, **mi.mode_gain(coef)), simplified=dict(coef, **mi.mode_gain(coef))),
            dict(row, s_h=0.45, identified=dict(osc, **mi.mode_gain(osc)), simplified=dict(coef, **mi.mode_gain(coef)))]
    anim = tmp_path / "runs" / "model_x" / "animation.gif"
    loops = [{"case": "nmpc_fig13", "model": "identified", "plant": "multibody", "max_abs_theta_rad": 1.5,
              "max_abs_u_rad_s2": 100.0, "head_up": False, "head_lost_at_s": 1.9, "reached_s": 2.0,
              "nmpc_fallbacks": 2, "animation": str(anim)}]
    write_report(tmp_path / "report.md", {"dt_s": 1e-3, "t_end_s": 10.0, "multibody_params": {}, "roll_step": [],
                                          "closed_loop": [], "gait_along": rows, "model_loops": loops})
    text = (tmp_path / "report.md").read_text()
    assert "| 0.4 | 0.5 | 0.4 | 30.0 | 0.0 | 20.0 | -28.0 |" in text
    assert "| 8 / 8 | -1 | -1 |" in text                      # lambda = 8, g = -0.5 - 32/64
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
