"""The MuJoCo multibody snake (fmu_src/multibody/snake_multibody_core.py): geometry, gait, stepping."""
import math

import numpy as np
import pytest

pytest.importorskip("mujoco")

from fmu_src.model.snake_model import SnakeModel  # noqa: E402
from fmu_src.multibody.snake_multibody_core import (  # noqa: E402
    Gait, GaitTable, MultibodyError, MultibodySnake, Params, stick_slip_torque)

K = 5


@pytest.fixture(scope="module")
def gait():
    return Gait(Params(), K)


@pytest.fixture(scope="module")
def settled():
    """A robot settled at s_h = k*l0 at its own equilibrium roll (built once: ~2 s)."""
    snake = MultibodySnake(Params(), K)
    snake.reset(0.35, psi0=snake.psi0_ref(0.35))
    return snake


def test_curve_matches_model_md_on_the_lifted_part(gait):
    r_c = 0.5 * math.hypot(0.25, 0.1)
    assert gait.point(0.0) == pytest.approx([0, -0.1, 0])
    assert gait.point(math.pi * r_c) == pytest.approx([0, 0, 0.25])
    assert gait.point(2 * math.pi * r_c) == pytest.approx([0, 0.1, 0], abs=1e-12)
    # the head's centre of mass on the reference chords is the simplified model's head_z
    model = SnakeModel()
    for s_h in (0.35, 0.5, 0.7, 0.84):
        chords = gait.points(s_h - K * 0.07 + 0.07 * np.arange(K + 1))
        com_z = (0.5 * (chords[1:] + chords[:-1])).mean(axis=0)[2]
        assert com_z == pytest.approx(float(model.head_z([0, 0, 0, 0], s_h)), abs=1e-9)


def test_extension_behind_the_hump_stands_on_two_lines(gait):
    line = 2 * gait.r_c + 0.2
    assert gait.point(-0.3) == pytest.approx([-0.3, -0.1, 0])           # grounded line y = -w_c/2
    back = -line - gait.hump
    assert gait.point(back - 0.5) == pytest.approx([-line - 0.5, 0.1, 0])  # second line y = +w_c/2
    # continuous through the joins
    for s in (0.0, -line, back):
        assert np.linalg.norm(gait.point(s + 1e-7) - gait.point(s - 1e-7)) < 1e-6


def test_passive_joint_reference_is_straight_and_axis_turns_with_roll(gait):
    for psi0 in (0.0, 1.0, 2.5):
        q = gait.joint_angles(0.5, psi0)
        assert q[K] == 0.0
        J0, R, C = gait.root_frames(np.array([0.5]), np.array([psi0]))
        # p1: the passive axis is the chord frame's z turned by psi0 about the chord
        expected = math.cos(psi0) * C[0, :, 2] - math.sin(psi0) * C[0, :, 1]
        assert R[0, :, 2] == pytest.approx(expected)


def test_head_follows_reference_within_documented_error(gait):
    """The yaw/pitch chain cannot bend about arbitrary axes: the head's joint points stay within
    4 cm of MODEL.md's chords and its centre of mass within 2.5 cm for every roll."""
    s = np.repeat(np.linspace(0.35, 0.8459, 6), 24)
    psi = np.tile(np.linspace(0, 2 * math.pi, 24, endpoint=False), 6)
    pts = gait.head_points(s, psi)
    ref = gait.points((s - K * 0.07)[:, None] + 0.07 * np.arange(K + 1)[None, :])
    assert np.max(np.linalg.norm(pts - ref, axis=2)) < 0.04
    com = (0.5 * (pts[:, 1:] + pts[:, :-1])).mean(axis=1)
    com_ref = (0.5 * (ref[:, 1:] + ref[:, :-1])).mean(axis=1)
    assert np.max(np.linalg.norm(com - com_ref, axis=1)) < 0.025
    # 2*pi periodic in the roll
    q0 = gait.joint_angles_batch(s[:5], psi[:5])
    q1 = gait.joint_angles_batch(s[:5], psi[:5] + 2 * math.pi)
    assert np.max(np.abs(q0 - q1)) < 1e-9


def test_table_interpolates_the_exact_targets(gait):
    table = GaitTable(gait, n_s=41, n_psi=121)
    rng = np.random.default_rng(1)
    for _ in range(30):
        s_h, psi0 = rng.uniform(0.35, 0.8459), rng.uniform(-4, 4)
        assert np.max(np.abs(table(s_h, psi0) - gait.joint_angles(s_h, psi0))) < 0.01


def test_stick_slip_torque():
    assert stick_slip_torque(0.3, 0.1, 0.05, 0.05) == 0.0     # static below Coulomb: none
    assert stick_slip_torque(0.01, 0.1, 0.3, 0.05) < 0         # opposes the rate
    assert stick_slip_torque(-0.01, 0.1, 0.3, 0.05) > 0
    assert abs(stick_slip_torque(1.0, 0.1, 0.3, 0.05)) < 1e-6  # faded at high rates
    assert stick_slip_torque(0.05, 0.1, 0.3, 0.05) == pytest.approx(-0.2 * math.exp(-1), rel=1e-6)


def test_settled_stance(settled):
    assert settled.servo_error() < 1e-3
    assert abs(settled.theta) < 1e-3
    assert settled.head_z() == pytest.approx(0.1008, abs=0.03)


def test_equilibrium_close_to_the_simplified_models(settled):
    model = SnakeModel()
    assert abs(settled.psi0_ref(0.35) - 0.0) < 0.15
    for s_h in (0.6, 0.7, 0.84):
        assert abs(settled.psi0_ref(s_h) - float(model.psi0_ref(s_h))) < 0.15


def test_bad_input_rejected_and_state_untouched(settled):
    before = settled.snapshot()
    with pytest.raises(MultibodyError, match="s_h"):
        settled.step(0.0, 0.2, 1e-3)
    with pytest.raises(MultibodyError, match="u ="):
        settled.step(float("nan"), 0.35, 1e-3)
    with pytest.raises(MultibodyError, match="step"):
        settled.step(0.0, 0.35, -1e-3)
    assert np.array_equal(settled.data.qpos, before.qpos)
    with pytest.raises(MultibodyError, match="n_links"):
        MultibodySnake(Params(n_links=6.0), K)
    with pytest.raises(MultibodyError, match="floor_friction"):
        MultibodySnake(Params(floor_friction=-1.0), K)


def _run(snake, u_of_t, t_end, s_h=0.35):
    thetas = []
    for i in range(int(round(t_end / 1e-3))):
        snake.step(u_of_t(i * 1e-3), s_h, 1e-3)
        thetas.append(snake.theta)
    return np.array(thetas)


def test_deterministic_and_roll_moves_the_tail_sideways(settled):
    """Same inputs from the same state: bit-identical; a commanded roll of 0.2 rad moves the
    tail sideways close to rolling without slip, -r0 * 0.2 = -5.6 mm."""
    start = settled.snapshot()
    bang = lambda t: 80.0 if t < 0.05 else (-80.0 if t < 0.1 else 0.0)   # +0.2 rad of roll
    first = _run(settled, bang, 0.2)
    slip_first = settled.tail_slip()
    shift = settled.tail_shift()[0]
    settled.restore(start)
    second = _run(settled, bang, 0.2)
    assert np.array_equal(first, second)
    assert settled.psi0 == pytest.approx(start.psi0 + 0.2, abs=1e-9)
    assert shift == pytest.approx(-0.028 * 0.2, rel=0.5)
    assert abs(slip_first) < 0.5 * 0.028 * 0.2
    settled.restore(start)


def test_locked_passive_joint_holds_and_free_one_moves(settled):
    start = settled.snapshot()
    free = _run(settled, lambda t: 0.0, 0.3)
    settled.restore(start)
    settled._set_lock(True, 0.0)
    try:
        locked = _run(settled, lambda t: 0.0, 0.3)
    finally:
        settled._set_lock(False)
        settled.restore(start)
    assert np.max(np.abs(locked)) < 5e-3
    assert np.max(np.abs(free)) > 2 * np.max(np.abs(locked))


def test_sweep_row_has_the_figures():
    from harness.validate.report import friction_servo_sweep
    (row,) = friction_servo_sweep(frictions=(1.0,), servo_kps=(2e4,))
    assert "failed" not in row
    assert row["ratio_s0.36"] == pytest.approx(1.0, abs=0.3)   # the input gain near s_h = k*l0
    assert abs(row["slip_fraction"]) < 0.5
    assert row["max_servo_error_rad"] < 0.05


def test_measured_equilibrium_needs_no_holding_torque(settled):
    psi, residual = settled.measured_equilibrium([0.35])
    assert abs(residual[0]) < 1e-3
    # the settled robot's equilibrium differs from the kinematic one (posture on the ground)
    assert abs(psi[0] - settled.psi0_ref(0.35)) < 0.2
    settled.reset(0.35, psi0=psi[0])
    for _ in range(200):
        settled.step(0.0, 0.35, 1e-3)
    assert abs(settled.theta) < 0.01   # released there, the head stays for 0.2 s


def test_goal_runs_rows():
    from harness.validate.report import GOAL_VARIANTS, goal_runs
    # a flat made-up equilibrium table: the rows' plumbing, not the calibration (~75 s)
    table = (np.array([0.35, 0.85]), np.array([0.1, 0.1]))
    rows = goal_runs(cases=("nslqc_q1e8",), t_end=0.05, variants=GOAL_VARIANTS, equilibrium=table)
    assert [r["variant"] for r in rows] == list(GOAL_VARIANTS)
    for r in rows:
        assert r["reached_s"] == pytest.approx(0.05) and r["head_up"] and r["failed"] is None
    with pytest.raises(ValueError, match="unknown goal variant"):
        goal_runs(cases=("nslqc_q1e8",), t_end=0.01, variants=("no such",), equilibrium=table)


def test_gait_moving_at_the_start_does_not_kick_the_head():
    """Released at rest, the gait's s_h motion turns link k+1 under the head: ~-0.46 rad/s of
    passive-joint rate within 10 ms (measured); released moving with the gait, a fraction of it."""
    rates = {}
    for rate in (0.0, 0.0496):
        snake = MultibodySnake(Params(gait_rate_start=rate, settle_time=0.3), K)
        snake.reset(0.35, psi0=0.12)
        for i in range(10):
            snake.step(0.0, 0.35 + 0.0496 * (i + 1) * 1e-3, 1e-3)
        rates[rate] = snake.dtheta
    assert rates[0.0] < -0.3
    assert abs(rates[0.0496]) < 0.3 * abs(rates[0.0])


def test_roll_limits_clip_the_command():
    snake = MultibodySnake(Params(roll_acc_limit=100.0, roll_rate_limit=0.15, settle_time=0.05), K)
    snake.reset(0.35)
    snake.step(1e4, 0.35, 1e-3)
    assert snake.dpsi0 == pytest.approx(0.1)          # 100 rad/s2 over 1 ms
    snake.step(1e4, 0.35, 1e-3)
    assert snake.dpsi0 == pytest.approx(0.15)         # the rate limit
    snake.step(-1e4, 0.35, 1e-3)
    assert snake.dpsi0 == pytest.approx(0.05)
    with pytest.raises(MultibodyError, match="roll_rate_limit"):
        Params(roll_rate_limit=-1.0).check(K)


def test_measured_equilibrium_settle_time_is_temporary(settled):
    before = settled.p
    settled.measured_equilibrium([0.35], iterations=0, settle_time=0.1)
    assert settled.p is before


def test_divergence_is_an_error_with_mujocos_reason_and_no_log_file(tmp_path, monkeypatch):
    import mujoco
    monkeypatch.chdir(tmp_path)
    # the 0.5 ms step and no roll limits (the defaults keep MuJoCo stable against this)
    snake = MultibodySnake(Params(settle_time=0.05, timestep=5e-4, roll_acc_limit=0.0, roll_rate_limit=0.0), K)
    snake.reset(0.35)
    with pytest.raises(MultibodyError, match="diverged.*QACC"):
        for i in range(2000):   # a roll command far beyond what the servos follow
            snake.step(1500.0 * math.sin(2 * math.pi * 3 * i * 1e-3), 0.35, 1e-3)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()
    assert mujoco.get_mju_user_warning() is None   # the host's (default) handler is back


def test_defaults_keep_mujoco_stable_where_the_old_settings_diverge():
    """The command that diverges the robot at a 0.5 ms step without roll limits (above), under the
    defaults (0.25 ms, 100 rad/s2, 10 rad/s): the run goes on, the roll limits hold."""
    snake = MultibodySnake(Params(settle_time=0.05), K)
    assert (snake.p.timestep, snake.p.roll_acc_limit, snake.p.roll_rate_limit) == (2.5e-4, 100.0, 10.0)
    snake.reset(0.35)
    for i in range(2000):
        snake.step(1500.0 * math.sin(2 * math.pi * 3 * i * 1e-3), 0.35, 1e-3)
        assert abs(snake.dpsi0) <= 10.0 + 1e-9
    assert np.all(np.isfinite(snake.data.qpos)) and abs(snake.dpsi0) > 5.0   # it did roll hard


def test_input_gain_along_gait_at_the_start_of_the_lift():
    """At s_h = 0.36 the base follows the commanded roll and theta answers a roll step with the
    simplified model's sign (measured ratio 0.62)."""
    from harness.validate.report import input_gain_along_gait
    table = (np.array([0.35, 0.85]), np.array([0.12, 0.12]))   # ~ the settled equilibrium at 0.36 m
    (row,) = input_gain_along_gait(table, s_values=(0.36,))
    assert row["dtheta_simplified_rad"] < 0 and 0.3 < row["ratio"] < 1.5
    assert abs(row["base_turn_per_roll"]) < 0.05 and row["base_tilt_per_roll"] < 0.1


def test_closed_form_tail_misses_the_ground_where_the_fit_does_not(gait):
    """The closed-form tail pushes the rising arc's end up to 8 cm into the ground at rolls near
    1.3 rad (measured: 81 mm at s_h = 0.44); the least-squares fit stands on the lines to < 5 mm
    where link k+1 is high enough (s_h >= 0.52)."""
    pen, err = gait.ground_contact(np.array([0.44]), np.array([1.31]))
    assert pen[0] > 0.05 and err[0] > 0.05
    s_h, psi0 = np.array([0.52, 0.60, 0.76]), np.array([2.05, 1.4, 1.05])
    closed_pen, closed_err = gait.ground_contact(s_h, psi0)
    q = gait.joint_angles_batch(s_h, psi0)
    q[:, K + 1:] = gait.fit_tail(s_h, psi0)[0]
    pen, err = gait.ground_contact(s_h, psi0, q)
    assert np.all(pen < 0.005) and np.all(err < 0.005)
    assert np.max(closed_err) > 0.02            # the closed form there: 10-45 mm off the lines
    # the fit leaves the head's joints and the passive reference alone
    assert np.array_equal(q[:, :K + 1], gait.joint_angles_batch(s_h, psi0)[:, :K + 1])


def _grounded_link_rolls(gait, s_h, psi0, q):
    J0, R, _ = gait.root_frames(np.array([s_h]), np.array([psi0]))
    _, _, _, roll = gait._tail_chain(J0, R, q[None, K + 1:])
    pts, grounded = gait.tail_points(s_h, psi0, q[None])
    return roll[0][grounded[0, :-1] & grounded[0, 1:]]


def test_local_tail_fit_table_is_one_smooth_branch_and_can_roll_as_a_cart(gait):
    """The fitted tail stands on the lines; its grounded links roll by a fraction of psi0 (-0.15
    at s_h = 0.52, measured), with cart=True one-to-one as the paper's cart."""
    from fmu_src.multibody.snake_multibody_core import LocalTailFitTable
    cart = LocalTailFitTable(gait, 0.52, 2.05, half_width=0.2, n=9, cart=True)
    plain = LocalTailFitTable(gait, 0.52, 2.05, half_width=0.2, n=9)
    assert plain.max_jump < 0.15                  # neighbours 0.05 rad apart: no branch jump
    q = plain(0.52, 2.05)
    assert q[K] == 0.0
    pen, err = gait.ground_contact(np.array([0.52]), np.array([2.05]), q[None])
    assert pen[0] < 0.005 and err[0] < 0.005
    for table, lo, hi in ((cart, 0.85, 1.15), (plain, -0.5, 0.5)):
        a, b = 2.05 - 0.1, 2.05 + 0.1
        rate = (_grounded_link_rolls(gait, 0.52, b, table(0.52, b))
                - _grounded_link_rolls(gait, 0.52, a, table(0.52, a))) / (b - a)
        assert len(rate) > 5 and np.all((lo < rate) & (rate < hi)), rate
    with pytest.raises(MultibodyError, match="s_h = 0.52 m only"):
        plain(0.53, 2.05)


def test_fitted_tail_grounds_the_base_but_does_not_carry_it_like_the_cart():
    """With the tail on the ground lines the settled base sits in the gait generator's frame and
    follows the roll, but at s_h = 0.52 it moves sideways +81 mm per radian of roll, the opposite
    of the simplified model's cart (-r0 = -28 mm/rad), and theta answers a roll step with the
    opposite sign (measured ratio -0.56): the open problem README describes."""
    from harness.validate.report import input_gain_along_gait
    table = (np.array([0.35, 0.85]), np.array([2.05, 2.05]))
    (row,) = input_gain_along_gait(table, s_values=(0.52,), fitted_tail=True)
    assert abs(row["equilibrium_residual_nm"]) < 1e-3
    assert row["gait_penetration_m"] < 0.005 and row["gait_ground_error_m"] < 0.005
    assert row["settled_base_offset_rad"] < 0.02
    assert row["base_tilt_per_roll"] < 0.15 and abs(row["base_turn_per_roll"]) < 0.1
    assert row["base_shift_y_per_roll_m"] > 0.04
    assert row["dtheta_simplified_rad"] < 0 < row["dtheta_multibody_rad"]


def test_roll_step_starts_at_the_given_settled_equilibrium():
    from harness.validate.report import MULTIBODY_PARAMS, gait_ground_contact, roll_step_response
    table = (np.array([0.35, 0.85]), np.array([0.12, 0.12]))
    resp = roll_step_response(s_values=(0.36,), params=MULTIBODY_PARAMS, equilibrium=table)
    row = resp["rows"][0.36]
    assert row["psi0_ref_multibody"] == pytest.approx(0.12)
    assert np.sign(row["multibody"][-1]) == np.sign(row["simplified"][-1])
    (contact,) = gait_ground_contact(table, s_values=(0.44,))
    assert contact["worst_penetration_m"] > 0.05 and contact["psi0_d"] == pytest.approx(0.12)
