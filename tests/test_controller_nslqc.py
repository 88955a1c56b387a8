"""Backward Riccati solution of the NSLQC."""
import numpy as np
import pytest

from controller.model_functions import ModelFunctions
from controller.nslqc import NSLQC, solve_riccati
from controller.schedule import GaitSchedule
from controller.settings import ControllerSettings
from fmu_src.model.snake_model import SnakeModel


@pytest.fixture(scope="module")
def setup():
    model = ModelFunctions.from_model(SnakeModel())
    settings = ControllerSettings.paper_nslqc(1e7).resolved(model.s_h_range_values)
    schedule = GaitSchedule.from_settings(settings)
    return model, settings, schedule, solve_riccati(model, schedule, settings.Q, settings.r)


def _AB(model, s_h):
    A, B = model.linearize(s_h, model.p)
    return np.asarray(A), np.asarray(B)


def test_terminal_value_solves_the_algebraic_riccati_equation(setup):
    model, settings, schedule, sol = setup
    A, B = _AB(model, schedule.s_h_end)
    S = sol.S_f
    care = A.T @ S + S @ A - S @ B @ B.T @ S / settings.r + settings.Q
    assert np.max(np.abs(care)) < 1e-7 * np.max(np.abs(S))
    assert np.allclose(sol.S(schedule.t_end), S) and np.allclose(sol.S(50.0), S)
    assert np.all(np.linalg.eigvalsh(S) > 0)


def test_solution_satisfies_the_riccati_differential_equation(setup):
    model, settings, schedule, sol = setup
    for t in (0.7, 2.3, 5.0, 8.9):
        S = sol.S(t)
        assert np.allclose(S, S.T, rtol=1e-12, atol=0)
        assert np.all(np.linalg.eigvalsh(S) > 0)
        A, B = _AB(model, schedule.s_h(t))
        rate = -(S @ A) - A.T @ S + S @ B @ B.T @ S / settings.r - settings.Q
        h = 1e-4
        numeric = (sol.S(t + h) - sol.S(t - h)) / (2 * h)
        assert np.max(np.abs(numeric - rate)) < 1e-5 * np.max(np.abs(rate))


def test_cvodes_and_radau_agree(setup):
    model, settings, schedule, sol = setup
    radau = solve_riccati(model, schedule, settings.Q, settings.r, method="radau", use_cache=False)
    for t in np.linspace(0.0, 10.0, 23):
        assert np.max(np.abs(sol.S(t) - radau.S(t))) < 1e-7 * np.max(np.abs(radau.S(t)))


def test_solution_is_cached_per_schedule_and_weights(setup):
    model, settings, schedule, sol = setup
    assert solve_riccati(model, schedule, settings.Q, settings.r) is sol
    other = solve_riccati(model, schedule, settings.Q * 2, settings.r)
    assert other is not sol and not np.allclose(other.S(5.0), sol.S(5.0))


def test_law_is_the_lq_feedback_on_the_error(setup):
    model, settings, schedule, sol = setup
    lq = NSLQC(model, settings)
    t = 4.2
    s_h = schedule.s_h(t)
    psi_ref = model.psi0_ref(s_h)
    x = np.array([0.01, psi_ref + 0.05, -0.02, 0.1])
    u, s_out, psi_out = lq.law(t, x)
    _, B = _AB(model, s_h)
    x_bar = x - np.array([0, psi_ref, 0, 0])
    assert u == pytest.approx(-(B.ravel() @ sol.S(t) @ x_bar) / settings.r, rel=1e-12)
    assert (s_out, psi_out) == (pytest.approx(s_h), pytest.approx(psi_ref))
    assert lq.law(t, [0, psi_ref, 0, 0])[0] == pytest.approx(0.0, abs=1e-9)
