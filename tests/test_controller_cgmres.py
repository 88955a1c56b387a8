"""C/GMRES pieces on their own: residual F, continuation equation, compiled update."""
import casadi as ca
import numpy as np
import pytest

from controller.core import compiled as native
from controller.nmpc.cgmres import CGMRESBuilder, initial_guess, terminal_vector, zero_horizon_solution
from controller.model_functions import ModelFunctions
from controller.settings import ControllerSettings
from fmu_src.model.snake_model import SnakeModel

N_SMALL = 6


@pytest.fixture(scope="module")
def model():
    return ModelFunctions.from_model(SnakeModel())


def _params(model, **overrides):
    # with the terminal cost on unless a test says otherwise, so its terms are checked too
    overrides.setdefault("terminal_weight", 1.0)
    return ControllerSettings(**overrides).resolved(model.s_h_range_values).runtime_vector()


def _random_point(nU, bounded, seed=0):
    rng = np.random.default_rng(seed)
    U = 0.5 * rng.normal(size=nU)
    if bounded:  # (u, v, mu) per stage with v > 0, mu > 0
        U = U.reshape(-1, 3)
        U[:, 1] = 1.0 + np.abs(U[:, 1])
        U[:, 2] = 0.2 + np.abs(U[:, 2])
        U = U.reshape(-1)
    x = np.array([0.02, 0.9, -0.1, 0.3])
    return U, x, 2.0  # t = 2 s: horizon 0.86 s, schedule moving


def _terminal_pair(seed=0):
    """A symmetric positive definite S_T of the Riccati solution's size and a rate."""
    rng = np.random.default_rng(100 + seed)
    A, B = rng.normal(size=(4, 4)), rng.normal(size=(4, 4))
    return 1e3 * (A @ A.T + np.eye(4)), 300.0 * (B + B.T)


def _terminal(seed=0):
    return terminal_vector(*_terminal_pair(seed))


@pytest.mark.parametrize("bounded", [False, True])
def test_residual_is_the_scaled_gradient_of_the_discretised_cost(model, bounded):
    """F_i = dJ/du_i / dtau for J = sum_i dtau L_i (with the adjoined bound)."""
    builder = CGMRESBuilder(model, N_SMALL, 3, bounded=bounded)
    par = _params(model, u_max=3.0 if bounded else 0.0)
    U, x, t = _random_point(builder.nU, bounded)
    term = _terminal()  # the terminal cost enters through lam_N = 2 w_T S_T e_N
    F = np.asarray(builder.residual_function()(U, x, t, par, term)).ravel()
    Us = ca.MX.sym("U", builder.nU)
    J = builder.cost_function()(Us, x, t, par, term)
    grad = np.asarray(ca.Function("g", [Us], [ca.gradient(J, Us)])(U)).ravel()
    dtau = (1 - np.exp(-t)) / N_SMALL  # T_f = 1, alpha = 1, t_start = 0
    assert np.max(np.abs(F)) > 1.0  # a non-trivial point
    assert np.max(np.abs(grad / dtau - F)) < 1e-9 * np.max(np.abs(F))
    # and it matters: without it (w_T = 0) F is different
    F0 = np.asarray(builder.residual_function()(U, x, t, _params(model, terminal_weight=0.0,
                                                                   u_max=3.0 if bounded else 0.0), term)).ravel()
    assert np.max(np.abs(F0 - F)) > 1e-3 * np.max(np.abs(F))


def _continuation_target(builder, model, U, x, t, par, seed=0):
    """(F_U, -zeta F - F_x xdot - F_t) from the residual function by AD, with
    the terminal matrix moving in time at its given rate."""
    R = builder.residual_function()
    Us, xs, ts = ca.MX.sym("U", builder.nU), ca.MX.sym("x", 4), ca.MX.sym("t")
    S_T, dS_T = _terminal_pair(seed)
    moving = ca.vertcat(ca.vec(ca.DM(S_T) + (ts - t) * ca.DM(dS_T)), ca.vec(ca.DM(dS_T)))
    F = R(Us, xs, ts, par, moving)
    s_h = ControllerSettings().resolved(model.s_h_range_values)
    xdot = np.asarray(model.ode(x, U[0], 0.35 + (s_h.s_h_end - 0.35) * t / 10, model.p)).ravel()
    jac = ca.Function("j", [Us, xs, ts], [ca.jacobian(F, Us), ca.jtimes(F, ca.vertcat(xs, ts), ca.vertcat(xdot, 1)), F])
    F_U, dF_time, F_val = (np.asarray(v) for v in jac(U, x, t))
    zeta = par[7]
    return F_U, (-zeta * F_val - dF_time).ravel()


@pytest.mark.parametrize("bounded", [False, True])
def test_exact_update_solves_the_continuation_equation(model, bounded):
    """With kmax = dim U, U-dot solves F_U Udot = -zeta F - F_x xdot - F_t exactly."""
    builder = CGMRESBuilder(model, N_SMALL, 3 * N_SMALL if bounded else N_SMALL, bounded=bounded)
    par = _params(model, u_max=3.0 if bounded else 0.0)
    U, x, t = _random_point(builder.nU, bounded, seed=1)
    update = builder.update_function()
    out = update(U, np.zeros(builder.nU), x, t, 0.0, par, _terminal())
    Udot = np.asarray(out[1]).ravel()
    F_U, rhs = _continuation_target(builder, model, U, x, t, par)
    assert np.linalg.norm(F_U @ Udot - rhs) < 1e-8 * np.linalg.norm(rhs)
    F = np.asarray(builder.residual_function()(U, x, t, par, _terminal())).ravel()
    assert float(out[3]) == pytest.approx(np.linalg.norm(F))


def test_difference_update_agrees_with_exact(model):
    exact = CGMRESBuilder(model, N_SMALL, N_SMALL, derivative="exact").update_function()
    diff = CGMRESBuilder(model, N_SMALL, N_SMALL, derivative="difference").update_function()
    par = _params(model)
    U, x, t = _random_point(N_SMALL, False, seed=2)
    guess = np.zeros(N_SMALL)
    for term in (_terminal(), terminal_vector(np.zeros((4, 4)))):
        a = np.asarray(exact(U, guess, x, t, 0.0, par, term)[1]).ravel()
        b = np.asarray(diff(U, guess, x, t, 0.0, par, term)[1]).ravel()
        # forward differences: O(h) with h = 1e-6 against F ~ 1e4 and its rates
        assert np.linalg.norm(a - b) < 5e-3 * np.linalg.norm(a)


def test_update_advances_U_by_the_elapsed_time(model):
    update = CGMRESBuilder(model, N_SMALL, 3).update_function()
    par = _params(model)
    U, x, t = _random_point(N_SMALL, False, seed=3)
    Udot_prev = np.linspace(-1, 1, N_SMALL)
    out = update(U, Udot_prev, x, t, 0.01, par, _terminal())
    assert np.allclose(np.asarray(out[0]).ravel(), U + 0.01 * Udot_prev, rtol=0, atol=1e-15)
    assert float(out[2]) == pytest.approx(U[0] + 0.01 * Udot_prev[0], abs=1e-15)


@pytest.mark.parametrize("bounded", [False, True])
def test_zero_horizon_start_is_an_exact_solution(model, bounded):
    u_max = 3.0 if bounded else 0.0
    builder = CGMRESBuilder(model, N_SMALL, 3, bounded=bounded)
    residual = builder.residual_function()
    update = builder.update_function()
    # without terminal cost: U = initial_guess at any state
    par0 = _params(model, u_max=u_max, terminal_weight=0.0)
    # the dummy weight each parameter vector resolves to (auto: by the terminal weight)
    r_v = ControllerSettings(terminal_weight=0.0).resolved(model.s_h_range_values).dummy_weight
    U0 = initial_guess(N_SMALL, u_max, r_v)
    x_eq = np.array([0.0, 0.0, 0.0, 0.0])  # psi0_d(0.35) = 0
    term = _terminal()
    assert np.max(np.abs(np.asarray(residual(U0, x_eq, 0.0, par0, term)))) < 1e-14
    # at the equilibrium nothing moves; off it, the growing horizon (dT/dt =
    # T_f alpha at t_start) makes U-dot non-zero
    assert np.max(np.abs(np.asarray(update(U0, 0 * U0, x_eq, 0.0, 0.0, par0, term)[1]))) == 0.0
    x_off = np.array([0.01, 0.0, 0.1, 0.2])  # velocity errors act first (f_u = [0, 0, b, 1])
    Udot = np.asarray(update(U0, 0 * U0, x_off, 0.0, 0.0, par0, term)[1]).ravel()
    assert np.all(np.isfinite(Udot)) and np.max(np.abs(Udot)) > 1.0
    # with the terminal cost: zero_horizon_solution from g = lam_N' f_u at the state
    par = _params(model, u_max=u_max, terminal_weight=0.7)
    r_v = ControllerSettings(terminal_weight=0.7).resolved(model.s_h_range_values).dummy_weight
    S_T = _terminal_pair()[0]
    G = np.asarray(model.geometry(0.35, model.p)).ravel()
    for x in (np.array([0.02, -0.05, 0.0, 0.0]), np.array([-0.3, 0.2, 1.0, -2.0])):
        f_u = (np.asarray(model.dynamics(x, 1.0, G, model.p)) - np.asarray(model.dynamics(x, 0.0, G, model.p))).ravel()
        g = float((2 * 0.7 * S_T @ (x - [0, G[model.g_psi0_ref], 0, 0])) @ f_u)
        U = zero_horizon_solution(N_SMALL, u_max, r_v, 1.0, g)
        F = np.asarray(residual(U, x, 0.0, par, term)).ravel()
        # bounded and far out, u sits within ~1e-8 of u_max and dF/du ~ r_v u^2 / v^3
        # ~ 1e12: there F is resolved to machine precision in u only
        tolerance = 1e-6 if bounded else 1e-10
        assert np.max(np.abs(F)) < tolerance * max(1.0, abs(g)) and abs(U[0]) > 1.0
        if bounded:
            assert np.all(np.abs(U[0::3]) < u_max) and np.all(U[1::3] > 0)


def test_compiled_update_equals_virtual_machine(model, tmp_path):
    builder = CGMRESBuilder(model, 5, 3)
    function = builder.update_function()
    compiled = native.load_or_compile(lambda: function, "cg_update", "test-key", cache_dir=tmp_path,
                                      backend="compiled")
    vm = native.VirtualMachineFunction(function)
    assert compiled.backend == "compiled" and compiled.path.startswith(str(tmp_path))
    par = _params(model)
    rng = np.random.default_rng(4)
    for trial in range(5):
        U, Udot = 0.3 * rng.normal(size=5), rng.normal(size=5)
        x = np.array([0.01, 0.5, 0.0, 0.1]) + 0.05 * rng.normal(size=4)
        t, elapsed = 0.5 + 2 * trial, 0.01
        term = _terminal(trial)
        a = [v.copy() for v in compiled(U, Udot, x, t, elapsed, par, term)]
        b = vm(U, Udot, x, t, elapsed, par, term)
        for got, want in zip(a, b):
            assert np.max(np.abs(got - want)) <= 1e-10 * max(1.0, np.max(np.abs(want)))
    # a second load finds the cached library without building the graph
    again = native.load_or_compile(lambda: pytest.fail("rebuilt"), "cg_update", "test-key",
                                   cache_dir=tmp_path, backend="compiled")
    assert again.path == compiled.path
