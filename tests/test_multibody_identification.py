"""The controller's model identified from the multibody (fmu_src/multibody/identification.py)."""
import json
import math

import numpy as np
import pytest

pytest.importorskip("mujoco")

from fmu_src.model.snake_model import SnakeModel  # noqa: E402
from fmu_src.multibody import identification as idf  # noqa: E402
from fmu_src.multibody.snake_multibody_core import Params  # noqa: E402

H = 5e-4   # a MuJoCo step of the synthetic plants


@pytest.fixture(scope="module")
def simplified():
    return SnakeModel(k=5)


def _with_extra_modes(A4, B4, modes, coupling, from_input=0.0):
    """A known plant: the four-state (A4, B4) with extra second-order modes (poles p, conj(p)) driven
    by dtheta (and by u with ``from_input``, as the tail rocks under a roll) and pushing on theta''
    with ``coupling`` (state order: the four, then 2 per mode)."""
    n = 4 + 2 * len(modes)
    A = np.zeros((n, n))
    A[:4, :4] = A4
    B = np.zeros(n)
    B[:4] = B4
    for m, p in enumerate(modes):
        i = 4 + 2 * m
        A[i:i + 2, i:i + 2] = [[p.real, p.imag], [-p.imag, p.real]]
        A[i, 2] = 1.0              # the mode is excited by the head's rate ...
        B[i] = from_input
        A[2, i] = coupling         # ... and pushes back on it
    return A, B


def test_four_state_fit_recovers_a_plant_of_its_structure(simplified):
    A, B = (np.asarray(m, float).reshape(s) for m, s in zip(simplified.linearize(0.6), ((4, 4), (4,))))
    fit = idf.fit_four_state(idf.synthetic_linearisation(A, B, H))
    assert np.allclose(fit["A"], A, rtol=1e-5, atol=1e-6 * np.abs(A).max())
    assert fit["B"][2] == pytest.approx(B[2], rel=1e-5, abs=1e-8)
    assert fit["vaf_check"] > 0.9999


def test_four_state_fit_sees_through_a_fast_mode(simplified):
    """A stiff, well damped mode (a servo's) barely changes the fitted four-state model."""
    A4, B4 = (np.asarray(m, float).reshape(s) for m, s in zip(simplified.linearize(0.5), ((4, 4), (4,))))
    A, B = _with_extra_modes(A4, B4, [complex(-800, 600)], coupling=200.0)
    fit = idf.fit_four_state(idf.synthetic_linearisation(A, B, H))
    lam_true = max(np.linalg.eigvals(A).real)
    assert idf.four_state_figures(fit["A"], fit["B"])["lambda"] == pytest.approx(lam_true, rel=0.03)
    assert fit["vaf_check"] > 0.98


def test_higher_order_model_keeps_a_slow_extra_mode_and_drops_a_fast_one(simplified):
    A4, B4 = (np.asarray(m, float).reshape(s) for m, s in zip(simplified.linearize(0.5), ((4, 4), (4,))))
    slow, fast = complex(-2.0, 10.0), complex(-800, 600)
    A, B = _with_extra_modes(A4, B4, [slow, fast], coupling=100.0, from_input=1.0)
    lin = idf.synthetic_linearisation(A, B, H)
    four = idf.fit_four_state(lin)
    high = idf.higher_order_model(lin)
    assert four["vaf_check"] < idf.ORDER_VAF_TARGET    # four states do not explain it
    assert high["order"] == 6 and high["vaf_check"] > 0.99
    # its poles are the plant's slow ones, its first four coordinates the controller's
    kept = np.sort_complex(np.linalg.eigvals(high["A"]))
    true = np.sort_complex(np.linalg.eigvals(A))
    true = true[np.abs(true) < high["cutoff"]]
    assert np.allclose(kept, true, atol=1e-6 * np.abs(true).max())
    # the projection on the kept modes commutes with the dynamics (the fast modes are decoupled)
    assert np.allclose(high["P"] @ lin.Ad, high["Ad"] @ high["P"], atol=1e-9 * np.abs(lin.Ad).max())
    x = idf.simulate(high["Ad"], high["Bd"], high["P"] @ np.r_[0.01, 0, 0, 0, np.zeros(4)], np.zeros(40))
    z = idf.simulate(lin.Ad, lin.Bd, np.r_[0.01, 0, 0, 0, np.zeros(4)], np.zeros(40))
    assert np.allclose(x[:, :4], z[:, :4], atol=1e-4 * 0.01)


def test_input_gain_and_controllability_of_the_four_state_structure():
    a1, a2, a3, a4, b = 40.0, -60.0, 0.5, 3.0, -0.2
    A, B = idf.four_state_matrices(np.array([a1, a2, a3, a4]), b)
    f = idf.four_state_figures(A, B)
    lam = (a3 + math.sqrt(a3 ** 2 + 4 * a1)) / 2
    assert f["lambda"] == pytest.approx(lam)
    assert f["g"] == pytest.approx(b + a4 / lam + a2 / lam ** 2)
    Q = np.column_stack([B, A @ B, A @ A @ B, A @ A @ A @ B])
    assert f["det_QC"] == pytest.approx(np.linalg.det(Q))
    # the modal gain is g scaled by the mode's normalisation lambda / (a1 + lambda^2)
    assert f["modal_gain"] == pytest.approx(f["g"] * lam / (a1 + lam ** 2), rel=1e-9)


def test_unstable_mode_gain_real_none_and_oscillating():
    lam, g = idf.input_gain_at_unstable_pole(64.0, -32.0, 0.0, 0.0, -0.5)   # lambda = 8, g = -0.5 - 32/64
    assert lam == pytest.approx(8.0) and g == pytest.approx(-1.0)
    assert idf.input_gain_at_unstable_pole(0.0, 1.0, 0.0, 4.0, 1.0) == (None, None)
    # a growing oscillation: poles 5 +- 8.66j; g = b + a2/lambda^2 = 1 - 100/lambda^2
    mode = idf.mode_gain(*idf.four_state_matrices(np.array([-100.0, -100.0, 10.0, 0.0]), 1.0))
    lam = complex(5.0, math.sqrt(75.0))
    assert mode["growth"] == pytest.approx(5.0) and mode["frequency_hz"] == pytest.approx(math.sqrt(75) / (2 * math.pi))
    assert mode["g"] is None and mode["g_abs"] == pytest.approx(abs(1 - 100 / lam ** 2))


def test_identified_model_functions_are_the_table():
    from controller.model_functions import ModelFunctions
    base = ModelFunctions.from_model(SnakeModel(k=5))
    rows = []
    for s in (0.35, 0.6, 0.846):
        A, B = idf.four_state_matrices(np.array([50 + 10 * s, -40.0, -0.5, 2.0]), -0.1 * s)
        rows.append({"s_h": s, "psi0_d": 1.0 + s, "A": A, "B": B})
    model = idf.identified_model_functions(base, {"rows": rows})
    A, B = (np.asarray(m, float) for m in model.linearize(0.6, model.p))
    assert A[2].tolist() == pytest.approx([56.0, -40.0, -0.5, 2.0]) and B.ravel()[2] == pytest.approx(-0.06)
    G = np.asarray(model.geometry(0.6, model.p)).ravel()
    assert G[model.g_psi0_ref] == pytest.approx(1.6)
    x_eq = [0.0, G[model.g_psi0_ref], 0.0, 0.0]
    assert np.allclose(np.asarray(model.ode(x_eq, 0.0, 0.6, model.p), float), 0.0)


def test_table_file_round_trip_and_interpolation(tmp_path):
    A0, B0 = idf.four_state_matrices(np.array([10.0, -5.0, 0.0, 1.0]), -0.5)
    A1, B1 = idf.four_state_matrices(np.array([20.0, -7.0, 0.0, 3.0]), 0.5)
    high = {"order": 4, "cutoff": 15.0, "vaf_check": 1.0, "A": A0, "B": B0, "lambda": 3.0, "modal_gain": 0.1}
    rows = [dict(s_h=s, psi0_d=p, equilibrium_residual_nm=0.0, A=A, B=B, vaf_fit=1.0, vaf_check=1.0,
                 lambda_full=1.0, fd=dict(A=A, B=B), high_order=high, **idf.four_state_figures(A, B))
            for s, p, A, B in ((0.4, 0.1, A0, B0), (0.5, 0.3, A1, B1))]
    table = {"format": idf.TABLE_FORMAT, "source_hash": "x", "params": {"n_links": 37.0}, "rows": rows}
    path = tmp_path / "t.json"
    idf.write_table(table, path)
    back = idf.read_table(path)
    assert np.array_equal(back["rows"][1]["A"], A1)
    psi, A, B = idf.interpolate(back, 0.425)
    assert psi == pytest.approx(0.15) and np.allclose(A, 0.75 * A0 + 0.25 * A1) and np.allclose(B, 0.75 * B0 + 0.25 * B1)
    header = path.with_suffix(".csv").read_text().splitlines()
    assert header[0].startswith(f"# {idf.TABLE_FORMAT} source_hash=x")
    columns = header[1].split(",")
    assert len(header) == 4 and columns[:4] == ["s_h", "psi0_d", "equilibrium_residual_nm", "A11"]
    last = dict(zip(columns, header[3].split(",")))
    assert float(last["A31"]) == A1[2, 0] and float(last["B3"]) == B1[2] and float(last["s_h"]) == 0.5
    bad = json.loads(path.read_text())
    bad["format"] = "other/1"
    path.write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="not a snake-identified-model/1 table"):
        idf.read_table(path)


def test_cache_key_follows_parameters_and_points():
    p = Params()
    assert idf.cache_key(p, 41) == idf.cache_key(Params(), 41)
    assert idf.cache_key(p, 41) != idf.cache_key(Params(servo_kp=1e4), 41)
    assert idf.cache_key(p, 41) != idf.cache_key(p, 21)


@pytest.fixture(scope="module")
def robot():
    return idf.settled_robot(idf.default_params())


def test_full_linearisation_follows_the_core_over_a_few_steps(robot):
    """The augmented transition (MuJoCo's plus the commanded roll) against the core's own steps: a
    small dtheta kick and a small roll input over 20 ms."""
    s_h = 0.65
    psi = robot.psi0_ref(s_h)
    robot.reset(s_h, psi0=psi)
    start = robot.snapshot()
    lin = idf.full_linearisation(robot, s_h, psi, start)
    n = 20
    experiments = [(np.array([0, 0, 0.05, 0]), np.zeros(n)), (np.zeros(4), np.full(n, 5.0))]
    core = idf.core_responses(robot, start, s_h, experiments)
    linear = idf.full_responses(lin, experiments, idf.COMM_STEP)
    for (th_c, _), (th_l, _) in zip(core, linear):
        assert idf.vaf(th_c, th_l) > 0.95


@pytest.fixture(scope="module")
def identified_points():
    """Two points of the gait identified and checked on fresh runs (~1 min)."""
    table = idf.identify_gait(s_values=[0.66, 0.76], use_cache=False)
    return table, idf.check_gait(table)


def test_identified_model_predicts_the_multibody_better_where_it_fits(identified_points, simplified):
    table, checks = identified_points
    fitting = [(r, c) for r, c in zip(table["rows"], checks) if r["vaf_check"] >= idf.FOUR_STATE_FITS]
    assert fitting, "no point where the four-state model fits the multibody"
    for row, check in fitting:
        assert check["identified_50_theta"] < 0.9 * check["simplified_50_theta"], (row["s_h"], check)
        assert all(n > 100 for n in check["run_steps"])     # the runs stayed in the linear regime long enough


def test_identified_table_rows_are_complete(identified_points, simplified):
    table, checks = identified_points
    for row, check in zip(table["rows"], checks):
        assert abs(row["equilibrium_residual_nm"]) < 1e-2
        assert np.all(np.isfinite(row["A"])) and np.all(np.isfinite(row["B"]))
        assert row["A"][0, 2] == 1 and row["A"][1, 3] == 1 and row["B"][3] == 1
        assert 0 <= row["high_order"]["vaf_check"] <= 1 and row["high_order"]["order"] >= 4
        for model in ("identified", "fd", "simplified", "high_order"):
            assert math.isfinite(check[f"{model}_1_dtheta"]) and math.isfinite(check[f"{model}_50_theta"])


@pytest.mark.slow
def test_whole_gait_identification_and_checks(tmp_path, monkeypatch):
    """The command over the whole gait (41 points, 2 jobs): table, figure, summary; the identified
    model predicts better than the simplified one at most points where it fits."""
    import time
    monkeypatch.setenv(idf.CACHE_ENV, str(tmp_path / "cache"))
    t0 = time.perf_counter()
    assert idf.main(["--out", str(tmp_path / "out"), "--jobs", "2"]) == 0
    wall = time.perf_counter() - t0
    table = idf.read_table(tmp_path / "out" / "identified_model.json")
    assert table["points"] == idf.IDENT_POINTS and len(table["rows"]) == idf.IDENT_POINTS
    assert (tmp_path / "out" / "identified_model.png").stat().st_size > 10_000
    checks = json.loads((tmp_path / "out" / "prediction_check.json").read_text())
    pairs = [(r, c) for r, c in zip(table["rows"], checks) if r["vaf_check"] >= idf.FOUR_STATE_FITS]
    better = [c["identified_50_theta"] < c["simplified_50_theta"] for _, c in pairs]
    assert len(pairs) >= 10 and np.mean(better) >= 0.75
    # cached: the second identification is read from disk
    t1 = time.perf_counter()
    again = idf.identify_gait(jobs=2)
    assert time.perf_counter() - t1 < 0.05 * wall and len(again["rows"]) == idf.IDENT_POINTS
