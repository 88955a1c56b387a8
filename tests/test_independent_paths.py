"""Paths issue 12 found untested, each with a test that fails on the error seeded there.

* RollingController.set_state restores horizon_start (seeded: not restored;
  commands then differed by up to 35 rad/s2 after a restore following a restart);
* the faded terminal cost's time-rate row is the time derivative of its value
  row (seeded: the time-rate term dropped; du up to 0.88 rad/s2);
* a Co-Simulation plant gets the s_h ramp at each substep's midpoint (seeded:
  sampled at the substep start; error vs the moving reference 4e-8 -> 1e-4 rad);
* the CPU total is the sum of the per-step solve times, the last row (no step
  after it) counting zero (seeded: the last row's solve_time counted twice);
* an NMPC step is rejected exactly when its residual exceeds the limit (the
  existing tests use limits far from the residuals, so a loosened rule passed).
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller import ControllerSettings, RollingController
from fmu_src.model.snake_model import SnakeModel


def _drive(ctrl, t0: float, n: int, dt: float = 0.01) -> np.ndarray:
    """Step along a fixed synthetic measured trajectory (a perturbed equilibrium), no plant."""
    us = []
    for i in range(n):
        t = t0 + i * dt
        _, psi = ctrl.reference(t)
        u, _ = ctrl.step(t, np.array([0.01 * math.sin(3 * t), psi + 0.02, 0.03 * math.cos(3 * t), 0.0]))
        us.append(u)
    return np.array(us)


# --- set_state after a restart ----------------------------------------------------------------

@pytest.mark.parametrize("terminal_weight", [1.0, 0.0])
def test_restore_after_a_restart_reproduces_the_run(model, terminal_weight):
    """A state saved before a restart (new horizon start), restored after it, gives the same commands."""
    ctrl = RollingController.from_model(model, ControllerSettings(terminal_weight=terminal_weight))
    _drive(ctrl, t0=0.0, n=30)
    saved = ctrl.get_state()
    expected = _drive(ctrl, t0=0.3, n=25)
    # restart: C/GMRES starts afresh with a zero horizon at t = 0.9 (as after a rejected step)
    _, psi = ctrl.reference(0.9)
    ctrl.start(0.9, [0.02, psi, 0.0, 0.0])
    assert ctrl.get_state()["horizon_start"] == pytest.approx(0.9)
    ctrl.set_state(saved)
    assert ctrl.get_state() == saved
    again = _drive(ctrl, t0=0.3, n=25)
    np.testing.assert_array_equal(again, expected)


# --- the faded terminal cost's time rate --------------------------------------------------

@pytest.mark.parametrize("alpha", [1.0, 2.5])
def test_terminal_rate_row_is_the_time_derivative_of_the_terminal_matrix(model, alpha):
    """The update gets (1 - T/T_f) S(t + T) and d/dt of it; the second must be the first's
    derivative along t (central differences; the horizon start held fixed).  alpha != 1
    as well, where a rate missing the factor alpha shows."""
    ctrl = RollingController.from_model(model, ControllerSettings(terminal_weight=1.0, alpha=alpha))
    ctrl.reset()
    ctrl.start(0.0, [0.0, ctrl.reference(0.0)[1], 0.0, 0.0])
    h = 1e-5
    checked = 0
    # up to where the fade exp(-alpha t) is 1e-3 or more: beyond, 1 - T/T_f cancels and the
    # central difference is rounding noise
    for t in np.linspace(0.05, min(9.0, math.log(1e3) / alpha), 17):
        value = np.array(ctrl.terminal_input(t)).reshape(2, 16)[0].copy()
        rate = np.array(ctrl.terminal_input(t)).reshape(2, 16)[1].copy()
        plus = np.array(ctrl.terminal_input(t + h)).reshape(2, 16)[0].copy()
        minus = np.array(ctrl.terminal_input(t - h)).reshape(2, 16)[0].copy()
        numeric = (plus - minus) / (2 * h)
        scale = np.max(np.abs(numeric)) + 1e-3 * np.max(np.abs(value))
        assert np.max(np.abs(rate - numeric)) <= 1e-5 * scale, (t, rate, numeric)
        checked += np.max(np.abs(numeric)) > 0
    assert checked >= 10  # the fade really moves the matrix


# --- the CS plant's s_h ramp at substep midpoints ----------------------------------------------

class _Recorder:
    def __init__(self):
        self.calls = []

    def set_float(self, vrs, values, t=None):
        self.calls.append(("set", tuple(vrs), tuple(values)))

    def do_step(self, t, h):
        self.calls.append(("step", t, h))


def test_cs_plant_substeps_hold_the_ramp_midpoint():
    """Each substep of a communication interval holds s_h at its midpoint and the substeps tile it."""
    from harness.master.cosim import SHRamp, _CSPlant

    plant = object.__new__(_CSPlant)  # only the stepping logic; no FMU behind it
    recorder = _Recorder()
    plant.set_float, plant.do_step = recorder.set_float, recorder.do_step
    ramp = SHRamp(vr=9, t0=1.0, s_h=0.5, rate=0.05)
    t, t_next = 1.0, 1.0 + 1e-3
    plant.advance(t, t_next, ramp)
    sets = [c for c in recorder.calls if c[0] == "set"]
    steps = [c for c in recorder.calls if c[0] == "step"]
    assert len(steps) >= 4 and len(sets) == len(steps)
    assert steps[0][1] == t and math.isclose(steps[-1][1] + steps[-1][2], t_next, abs_tol=1e-15)
    for (_, vrs, (value,)), (_, a, h) in zip(sets, steps):
        assert vrs == (9,) and h <= _CSPlant.RAMP_SUBSTEP + 1e-15
        assert value == pytest.approx(0.5 + 0.05 * (a + h / 2 - 1.0), abs=1e-15)
    for (_, a, h), (_, b, _) in zip(steps[:-1], steps[1:]):
        assert math.isclose(a + h, b, abs_tol=1e-15)


def test_cs_plant_with_the_ramp_follows_the_moving_reference(fmus):
    """CS plant, s_h as a ramp (midpoint substeps): theta within 1e-6 rad of the closed loop on the
    continuously moving gait (the held gait differs by more than 1e-5 rad)."""
    from controller.closed_loop import simulate
    from harness.master.cosim import RunConfig, run_cosimulation
    from harness.master.interface import read_fmu

    params = dict(mode=0, q_theta=1e7, q_psi0=1.0, q_dtheta=1.0, q_dpsi0=1.0, r=1.0)
    plant, controller = read_fmu(fmus[0], "plant"), read_fmu(fmus[1], "controller")
    config = RunConfig(dt=1e-3, t_end=1.0, params=params, plant_interface="cs", s_h_hold="auto",
                       progress=False)
    data = run_cosimulation(plant, controller, config).data
    assert np.all(data["s_h_rate"][:-1] > 0)
    settings = ControllerSettings(**params)
    moving = simulate(SnakeModel(), settings, dt=1e-3, t_end=1.0, s_h_input="continuous")
    held = simulate(SnakeModel(), settings, dt=1e-3, t_end=1.0, s_h_input="hold")
    error = np.max(np.abs(data["theta"] - moving.x[:, 0]))
    assert error < 1e-6, f"CS plant with the s_h ramp: {error:.3g} rad from the moving-gait reference"
    assert np.max(np.abs(data["theta"] - held.x[:, 0])) > 1e-5


# --- CPU totals --------------------------------------------------------------------------------

def test_cpu_total_is_the_sum_of_the_step_solve_times(fmus):
    """Row n holds the solve_time of the step from t_n; the last row (t_end) has no step: 0.
    metrics()' controller CPU is then exactly the sum of the per-step times."""
    from harness.master.cosim import RunConfig, run_cosimulation
    from harness.master.interface import read_fmu
    from harness.master.results import metrics

    plant, controller = read_fmu(fmus[0], "plant"), read_fmu(fmus[1], "controller")
    config = RunConfig(dt=1e-2, t_end=0.5, params=dict(mode=1), plant_interface="cs", progress=False)
    result = run_cosimulation(plant, controller, config)
    solve = result.data["solve_time"]
    assert len(solve) == 51 and solve[-1] == 0.0
    assert np.all(solve[:-1] > 0)
    # every step's controller time is inside the wall time the master measured around its doStep
    assert np.all(solve[:-1] <= result.controller_step_wall_s + 1e-4)
    total = math.fsum(solve[:-1])
    assert metrics(result.data)["controller_cpu_s"] == pytest.approx(total, rel=1e-12)


def test_metrics_cpu_total_on_a_hand_made_run():
    """metrics() on a synthetic run whose numbers are known: max, RMS and CPU sum recomputed here."""
    from harness.master.results import metrics

    n = 6
    data = np.zeros(n, dtype=[(c, float) for c in ("time", "theta", "psi0", "dtheta", "dpsi0", "u", "s_h",
                                                     "psi0_ref", "solve_time", "residual")])
    data["theta"] = [0.0, 0.01, -0.03, 0.02, 0.0, 0.005]
    data["psi0"] = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    data["psi0_ref"] = [0.0, 0.1, 0.25, 0.3, 0.4, 0.5]
    data["u"] = [1.0, -2.0, 3.0, -4.0, 0.5, -4.0]  # the last row repeats the held command
    data["solve_time"] = [0.001, 0.002, 0.003, 0.004, 0.005, 0.0]
    m = metrics(data)
    assert m["max_abs_theta_rad"] == 0.03
    assert m["rms_theta_rad"] == pytest.approx(math.sqrt(sum(v * v for v in data["theta"]) / n))
    assert m["max_abs_psi0_error_rad"] == pytest.approx(0.05)
    assert m["max_abs_u_rad_s2"] == 4.0 and m["rms_u_rad_s2"] == pytest.approx(math.sqrt(30.25 / 5))
    assert m["controller_cpu_s"] == pytest.approx(0.015, rel=1e-15)


# --- the NMPC rejection rule at its limit ------------------------------------------------------

def test_a_step_is_rejected_exactly_when_its_residual_exceeds_the_limit(model):
    """Rejection iff |F| > fallback_residual, per step, with the limit inside the range of the
    residuals the run produces (the other tests use limits far away from them)."""
    free = RollingController.from_model(model, ControllerSettings(terminal_weight=1.0))
    residuals = []
    for i in range(40):
        t = 0.01 * i
        _, psi = free.reference(t)
        x = [0.01 * math.sin(3 * t), psi + 0.02, 0.03 * math.cos(3 * t), 0.0]
        residuals.append(free.step(t, x)[1].residual)
    limit = float(np.median(residuals[1:]))
    ctrl = RollingController.from_model(model, ControllerSettings(terminal_weight=1.0, fallback_residual=limit))
    rejected = 0
    for i in range(40):
        t = 0.01 * i
        _, psi = ctrl.reference(t)
        _, info = ctrl.step(t, [0.01 * math.sin(3 * t), psi + 0.02, 0.03 * math.cos(3 * t), 0.0])
        assert (info.fallback_reason == "residual") == (info.residual > limit), (t, info.residual, limit)
        rejected += info.fallback_reason == "residual"
    assert 0 < rejected < 40
