"""Reference closed loop and the paper's claims (Sections 5.3, 5.4).

Paper schedule (s_h from 0.35 m to 2*pi*r_c in 10 s), start at the
equilibrium [0, psi0_d(0.35), 0, 0], perfect model: the errors come from the
moving schedule only, as in the paper.
"""
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from controller import ControllerSettings, RECOMMENDED_SAMPLING_PERIOD
from controller.closed_loop import equilibrium_state, plant_interval_function, simulate
from controller.model_functions import ModelFunctions
from controller.schedule import GaitSchedule

NMPC_Q = dict(q_theta=1e5, q_psi0=2e5, q_dtheta=5e3, q_dpsi0=1.0)


@pytest.fixture(scope="module")
def runs(model):
    """The closed loops the claims compare (about 3 s together once compiled)."""
    return {
        "nslqc_1e7": simulate(model, ControllerSettings.paper_nslqc(1e7), dt=1e-3),
        "nslqc_1e8": simulate(model, ControllerSettings.paper_nslqc(1e8), dt=1e-3),
        "nslqc_nmpcQ": simulate(model, ControllerSettings(mode="nslqc", **NMPC_Q), dt=1e-3),
        "nmpc": simulate(model, ControllerSettings(**NMPC_Q), dt=RECOMMENDED_SAMPLING_PERIOD),
        "nmpc_1ms": simulate(model, ControllerSettings(**NMPC_Q), dt=1e-3),
    }


def test_plant_interval_is_tightly_integrated(model):
    functions = ModelFunctions.from_model(model)
    schedule = GaitSchedule(0.0, 10.0, *functions.s_h_range_values)
    dt = 0.01
    step = plant_interval_function(functions, schedule, dt)
    x = np.array([0.05, 0.8, -0.3, 0.4])
    t0, u = 2.0, 1.7
    rk4 = np.asarray(step(x, u, t0)).ravel()
    ode = lambda t, y: np.asarray(functions.ode(y, u, schedule.s_h(t), functions.p)).ravel()
    ref = solve_ivp(ode, (t0, t0 + dt), x, method="DOP853", rtol=1e-13, atol=1e-14).y[:, -1]
    assert np.max(np.abs(rk4 - ref)) < 1e-11


def test_held_s_h_input(model):
    functions = ModelFunctions.from_model(model)
    schedule = GaitSchedule(0.0, 10.0, *functions.s_h_range_values)
    held = plant_interval_function(functions, schedule, 0.01, s_h_input="hold")
    x, u, t0 = np.array([0.05, 0.8, -0.3, 0.4]), 1.7, 2.0
    ode = lambda t, y: np.asarray(functions.ode(y, u, schedule.s_h(t0), functions.p)).ravel()
    ref = solve_ivp(ode, (t0, t0 + 0.01), x, method="DOP853", rtol=1e-13, atol=1e-14).y[:, -1]
    assert np.max(np.abs(np.asarray(held(x, u, t0)).ravel() - ref)) < 1e-11
    with pytest.raises(ValueError, match="s_h_input"):
        plant_interval_function(functions, schedule, 0.01, s_h_input="ramp")


def test_result_arrays(runs, model):
    r = runs["nmpc"]
    n = 1001
    assert r.t.shape == (n,) and r.x.shape == (n, 4) and r.u.shape == (n,)
    assert r.t[0] == 0.0 and r.t[-1] == pytest.approx(10.0)
    assert np.allclose(r.x[0], equilibrium_state(ModelFunctions.from_model(model), 0.35))
    assert r.s_h[0] == pytest.approx(0.35) and r.s_h[-1] == pytest.approx(model.s_h_range[1])
    assert np.allclose(r.psi0_ref, model.psi0_ref(r.s_h), atol=1e-12)
    assert r.backend == "C core" and not r.fallback.any()


def test_static_schedule_keeps_the_equilibrium(model):
    """No schedule motion, start at equilibrium: nothing may move."""
    for mode in ("nslqc", "nmpc"):
        r = simulate(model, ControllerSettings(mode=mode, s_h_start=0.5, s_h_end=0.5), dt=0.01, t_end=2.0)
        assert np.max(np.abs(r.x[:, [0, 2, 3]])) < 1e-9  # psi0_d itself is exact to ~1e-16
        assert np.max(np.abs(r.psi0_error)) < 1e-9 and np.max(np.abs(r.u)) < 1e-8


def test_nslqc_keeps_theta_small(runs):
    """Section 5.3: theta follows its zero reference (Fig. 12)."""
    r = runs["nslqc_1e7"]
    assert r.max_abs_theta() < 0.05  # rad, about 2.5 deg while psi0_d sweeps 2.4 rad
    assert np.sqrt(np.mean(r.theta ** 2)) < 0.02
    assert abs(r.theta[-1]) < 0.01


def test_nslqc_heavier_theta_weight_reduces_the_error(runs):
    """Section 5.3: Q = diag(1e8, 1, 1, 1) tracks theta better than diag(1e7, 1, 1, 1)."""
    assert runs["nslqc_1e8"].max_abs_theta() < 0.8 * runs["nslqc_1e7"].max_abs_theta()


@pytest.mark.parametrize("nmpc_run", ["nmpc", "nmpc_1ms"])
def test_nmpc_beats_nslqc_with_the_same_weights(runs, nmpc_run):
    """Section 5.4: with Q = diag(1e5, 2e5, 5e3, 1) NMPC has smaller theta and
    psi0 errors than NSLQC, with a smaller input (Fig. 13)."""
    nmpc, lq = runs[nmpc_run], runs["nslqc_nmpcQ"]
    assert nmpc.max_abs_theta() < 0.5 * lq.max_abs_theta()
    assert nmpc.max_abs_psi0_error() < 0.5 * lq.max_abs_psi0_error()
    assert nmpc.max_abs_u() < 0.5 * lq.max_abs_u()
    assert not nmpc.fallback.any()


def test_nmpc_real_time_budget(runs):
    """The paper's 0.53 s for the 10 s run, at the recommended sampling (a
    loose bound here; python -m controller.bench measures it properly)."""
    assert runs["nmpc"].controller_cpu() < 0.53


def test_bounded_nmpc_respects_the_bound(model):
    r = simulate(model, ControllerSettings(u_max=3.0), dt=RECOMMENDED_SAMPLING_PERIOD)
    assert r.max_abs_u() <= 3.0 + 1e-12
    assert r.max_abs_theta() < 0.1 and not r.fallback.any()
