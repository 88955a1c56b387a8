"""Real-time iteration (controller/nmpc/rti.py: mode 1 with derivative "rti"; mode 2 is its
old spelling) against independent solves.

The update checks run in CasADi's virtual machine at N = 8 (fractions of a
second); the closed loops run the C core (compiled once per structure, cached
in ~/.cache/snake_rolling), 10 s at 10 ms beside the exact C/GMRES update."""
from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from controller.nmpc.cgmres import CGMRESBuilder, terminal_vector, zero_horizon_solution
from controller.closed_loop import simulate
from controller.model_functions import ModelFunctions
from controller.rolling import RollingController
from controller.nmpc.rti import WARM_STARTS, RTIBuilder
from controller.settings import NMPC, RTI, ControllerSettings
from fmu_src.model.snake_model import SnakeModel
from oracle.rolling_reference import ReferenceController

N = 8


def _point(functions, seed=3):
    settings = ControllerSettings(terminal_weight=1.0).resolved(functions.s_h_range_values)
    rng = np.random.default_rng(seed)
    U = 0.5 * rng.standard_normal(N)
    x = np.array([0.03, functions.psi0_ref(0.5) - 0.02, 0.1, -0.05])
    A = rng.standard_normal((4, 4))
    return U, x, 2.3, settings.runtime_vector(), terminal_vector(A @ A.T + np.eye(4))


def _dense_gauss_newton(model, U, x, t, params, terminal, settings):
    """The Gauss-Newton step written independently of rti.py: J = |r(U)|^2 with
    r = [sqrt(dtau q_j) e_ij; sqrt(dtau r) u_i; C' e_N] (P / 2 = C C', exact
    geometry), step = -(R' R)^-1 R' r with R = dr/dU by CasADi AD (dense)."""
    s = settings
    T = s.horizon * (1 - np.exp(-s.alpha * (t - s.t_start)))
    dtau = T / N
    schedule = lambda tt: s.s_h_start + (s.s_h_end - s.s_h_start) * min(max((tt - s.t_start) / (s.t_end - s.t_start), 0), 1)  # noqa: E731
    Us = ca.MX.sym("U", N)
    xi, res = ca.MX(x), []
    for i in range(N):
        G = model.geometry(schedule(t + i * dtau), model.p)
        err = xi - ca.vertcat(0, G[model.g_psi0_ref], 0, 0)
        res += [np.sqrt(dtau * np.array(s.Q.diagonal())) * err, np.sqrt(dtau * s.r) * Us[i]]
        xi = xi + dtau * model.dynamics(xi, Us[i], G, model.p)
    G_T = model.geometry(schedule(t + T), model.p)
    P = 2 * s.terminal_weight * np.asarray(terminal[:16]).reshape(4, 4, order="F")
    C = np.linalg.cholesky(P / 2)
    res.append(C.T @ (xi - ca.vertcat(0, G_T[model.g_psi0_ref], 0, 0)))
    r = ca.vertcat(*res)
    fun = ca.Function("dense", [Us], [r, ca.jacobian(r, Us)])
    rv, R = (np.asarray(v) for v in fun(U))
    return -np.linalg.solve(R.T @ R, R.T @ rv).ravel()


def test_riccati_step_equals_dense_gauss_newton_solve(functions):
    U, x, t, params, terminal = _point(functions)
    settings = ControllerSettings(terminal_weight=1.0).resolved(functions.s_h_range_values)
    builder = RTIBuilder(functions, N)
    dU, F = (np.asarray(v).ravel() for v in builder.step_function()(U, x, t, params, terminal))
    dense = _dense_gauss_newton(functions, U, x, t, params, terminal, settings)
    # tabulated (RTI) against exact (dense) geometry: ~1e-9 relative
    assert np.max(np.abs(dU - dense)) < 1e-6 * np.max(np.abs(dense)), (dU, dense)
    # the gradient it reports is C/GMRES's F (same OCP)
    F_exact = np.asarray(CGMRESBuilder(functions, N, 5, derivative="difference")
                         .residual_function()(U, x, t, params, terminal)).ravel()
    assert np.max(np.abs(F - F_exact)) < 1e-7 * np.max(np.abs(F_exact))


def test_zero_horizon_step_is_the_exact_zero_horizon_solution(functions):
    """dtau = 0 (the restart): the cancelled-dtau Riccati gives the LQ law of cgmres."""
    settings = ControllerSettings(terminal_weight=1.0).resolved(functions.s_h_range_values)
    U, x, _, params, terminal = _point(functions)
    out = RTIBuilder(functions, N).update_function()(U, np.zeros(N), x, 0.0, 0.0, params, terminal, functions.p)
    U_new = np.asarray(out[0]).ravel()
    # g = lam_N' f_u with lam_N = P e_0
    G = np.asarray(functions.geometry(settings.s_h_start, functions.p)).ravel()
    f_u = (np.asarray(functions.dynamics(x, 1.0, G, functions.p)) - np.asarray(functions.dynamics(x, 0.0, G, functions.p))).ravel()
    e = x - np.array([0, G[functions.g_psi0_ref], 0, 0])
    P = 2 * np.asarray(terminal[:16]).reshape(4, 4, order="F")
    want = zero_horizon_solution(N, 0.0, 1.0, settings.r, float((P @ e) @ f_u))
    assert np.all(np.isfinite(U_new))
    assert np.max(np.abs(U_new - want)) < 1e-7 * np.max(np.abs(want))


def _linear_model(reference: ModelFunctions) -> ModelFunctions:
    """Dynamics of the form [dtheta, dpsi0, a, u] with a affine in (x, u) (the
    geometry enters only additively): the Gauss-Newton QP is the OCP itself."""
    s, p = ca.SX.sym("s"), ca.SX.sym("p", reference.p.size)
    x, u, G = ca.SX.sym("x", 4), ca.SX.sym("u"), ca.SX.sym("G", 2)
    a = 30.0 * x[0] - 20.0 * (x[1] - G[0]) + 0.5 * x[2] - 0.2 * x[3] + 3.0 * u + G[1]
    geometry = ca.Function("geometry", [s, p], [ca.vertcat(0.2 + 0.3 * s, ca.sin(4 * s))])
    dynamics = ca.Function("dynamics", [x, u, G, p], [ca.vertcat(x[2], x[3], a, u)])
    lo_hi = ca.Function("s_h_range", [p], [ca.DM(reference.s_h_range_values)])
    return ModelFunctions(geometry, dynamics, reference.ode, reference.linearize, lo_hi,
                          reference.p, reference.k, 0)


def test_one_step_solves_the_linear_quadratic_problem(functions):
    """On a linear model one RTI step from any plan is the optimum: the exact
    gradient (C/GMRES's F, exact geometry) vanishes there, and the next step is 0."""
    model = _linear_model(functions)
    U, x, t, params, terminal = _point(model)
    step = RTIBuilder(model, N).step_function()
    F_of = CGMRESBuilder(model, N, 5, derivative="difference").residual_function()
    dU, F0 = (np.asarray(v).ravel() for v in step(U, x, t, params, terminal))
    U1 = U + dU
    F1 = np.asarray(F_of(U1, x, t, params, terminal)).ravel()
    assert np.linalg.norm(F0) > 1.0
    assert np.linalg.norm(F1) < 1e-8 * np.linalg.norm(F0), (np.linalg.norm(F1), np.linalg.norm(F0))
    dU1, _ = (np.asarray(v).ravel() for v in step(U1, x, t, params, terminal))
    assert np.linalg.norm(dU1) < 1e-8 * np.linalg.norm(dU)


def test_bounded_settings_refused(functions):
    with pytest.raises(ValueError, match="unbounded only"):
        RTIBuilder(functions, N, bounded=True)
    with pytest.raises(ValueError, match="u_max"):
        ControllerSettings(mode=RTI, u_max=3.0).resolved(functions.s_h_range_values)
    rti = ControllerSettings(mode="rti").resolved(functions.s_h_range_values)
    assert (rti.mode_id, rti.derivative) == (NMPC, "rti")  # the old spelling, normalised


def test_fig13_closed_loop_at_10ms_matches_exact_cgmres():
    """N = 20 at 10 ms, paper formulation: RTI within a measured bound of exact C/GMRES
    (measured: max|theta| 0.04439 vs 0.04464 rad (-0.56 %), max|psi0 - psi0_d|
    0.02356 vs 0.02370 rad (-0.60 %); bound 2 %)."""
    model = SnakeModel()
    base = ControllerSettings.paper_nmpc(n_horizon=20)
    runs = {}
    for name, settings in (("exact", base), ("rti", base.replace(mode=RTI))):
        result = simulate(model, controller=RollingController.from_model(model, settings), dt=0.01)
        runs[name] = result
        assert not np.any(result.fallback), name
    for figure in ("max_abs_theta", "max_abs_psi0_error"):
        exact, rti = getattr(runs["exact"], figure)(), getattr(runs["rti"], figure)()
        assert abs(rti / exact - 1) < 0.02, (figure, rti, exact)


def test_warm_starts_carry_the_plan_as_documented(functions):
    """Udot of each warm start (rti.WARM_STARTS): hold 0, extrapolate the plan's
    change per time, shift the plan's slope along its stage times."""
    U_prev, x, t, params, terminal = _point(functions)
    Udot_prev, elapsed = 0.3 * np.cos(np.arange(N)), 0.01
    outs = {}
    for warm in WARM_STARTS:
        out = RTIBuilder(functions, N, warm_start=warm).update_function()(
            U_prev, Udot_prev, x, t, elapsed, params, terminal, functions.p)
        outs[warm] = [np.asarray(v).ravel() for v in out]
    U = outs["hold"][0]
    for warm in WARM_STARTS:  # the iteration itself does not depend on how the plan is carried on
        assert np.allclose(outs[warm][0], U, rtol=0, atol=1e-12 * np.max(np.abs(U)))
    assert np.all(outs["hold"][1] == 0)
    assert np.allclose(outs["extrapolate"][1], (U - U_prev) / elapsed, rtol=1e-12)
    s = ControllerSettings(terminal_weight=1.0).resolved(functions.s_h_range_values)
    dtau = s.horizon * (1 - np.exp(-s.alpha * t)) / N
    ddtau = s.horizon * s.alpha * np.exp(-s.alpha * t) / N
    slope = np.append(np.diff(U), U[-1] - U[-2]) / dtau
    assert np.allclose(outs["shift"][1], slope * (1 + np.arange(N) * ddtau), rtol=1e-10)


def test_step_logic_falls_back_and_restarts_as_nmpc(functions):
    """The RTI update goes through the core's NMPC step logic: a residual above
    fallback_residual is rejected, the NSLQC law used, the plan restarted."""
    model = SnakeModel()
    settings = ControllerSettings(mode="rti", n_horizon=10, fallback_residual=1e-9)
    ctrl = RollingController.from_model(model, settings)
    x = np.array([0.02, functions.psi0_ref(0.35), 0.0, 0.0])
    for k in range(1, 4):
        u, info = ctrl.step(0.01 * k, x)
        assert info.fallback and info.fallback_reason == "residual"
        assert u == pytest.approx(ctrl.nslqc_law(0.01 * k, x))
    assert ctrl.fallback_count == 3 and ctrl.mode == NMPC and ctrl.settings.derivative == "rti"
    accepted = RollingController.from_model(model, settings.replace(fallback_residual=1e6))
    u, info = accepted.step(0.0, x)
    assert not info.fallback and np.isfinite(u) and info.residual > 0


def test_native_core_rti_build_runs_the_same_loop_as_python():
    """The C core built with derivative "rti" (native_codegen; run under its mode 1,
    geometry table built in C from the run-time p) against the oracle's RTI step,
    each closing its own loop, with a disturbance (theta := 0.05 rad at
    2 s: rejections and restarts in both).  Measured: max|du| 2.5e-11 with max|u| 100
    (14 fallback steps, "residual" and "input"); 7e-13 without the disturbance."""
    from controller.core.binding import CoreLibrary
    from oracle.lockstep import lockstep
    model = SnakeModel()
    library = CoreLibrary.build(k=model.k, n_horizon=15, kmax=5, bounded=False, derivative="rti")

    def disturb(x):
        x = np.array(x, dtype=float)
        x[0] = 0.05
        return x

    out = lockstep(model, ControllerSettings(mode=RTI), library, t_end=4.0, dt=1e-2, events={200: disturb})
    assert out["until"] == 4.0 and not out["mismatch"], out["mismatch"][:3]
    assert out["fallback_steps"] >= 1 and "residual" in out["reasons"], out["reasons"]
    assert out["max_du"] < 1e-8 * out["max_u"], (out["max_du"], out["max_u"])
    with pytest.raises(ValueError, match="rti"):
        lockstep(model, ControllerSettings(mode=1), library, t_end=0.1, dt=1e-2)


def test_native_fmu_built_with_rti_runs_the_python_mode_2_loop(tmp_path):
    """build_fmu.py --only native-controller --derivative rti: the native FMU's
    mode 1 runs the RTI update; against the oracle's RTI step, each closing
    its own loop, 2 s at 1 ms (measured over 3 s: max|du| 6.4e-13)."""
    import zipfile

    from fmpy import read_model_description

    import test_native_controller_fmu as native_fmu_tests  # its fmpy Instance wrapper
    from controller.closed_loop import _plant, equilibrium_state
    from controller.fmu.native_build import build_native_controller_fmu

    path = build_native_controller_fmu(tmp_path, derivative="rti")
    zipfile.ZipFile(path).extractall(tmp_path / "unzipped")
    md = read_model_description(str(path))
    assert "real-time iteration" in md.description and "derivative = rti" in md.description
    functions = ModelFunctions.from_model(SnakeModel())
    inst = native_fmu_tests.Instance(tmp_path / "unzipped", md)
    try:
        python = ReferenceController(functions, ControllerSettings(mode=RTI))
        parameters = native_fmu_tests.fmu_parameters(python.settings)
        parameters["mode"] = 1  # the FMU's NMPC mode, with the update it was built with
        inst.initialize(0.0, **parameters)
        dt = native_fmu_tests.DT
        plant = _plant(functions, python.schedule, dt, 2.5e-4, "continuous", {})
        x_py = equilibrium_state(functions, python.schedule.s_h(0.0))
        x_fmu, max_du, max_u = x_py.copy(), 0.0, 0.0
        for k in range(int(round(2.0 / dt)) + 1):
            t = k * dt
            u_py, _ = python.step(t, x_py)
            inst.step(t, x_fmu, dt)
            u_fmu = inst.get("u")[0]
            max_du, max_u = max(max_du, abs(u_fmu - u_py)), max(max_u, abs(u_py))
            x_py = np.asarray(plant(x_py, u_py, t)[0]).reshape(4).copy()
            x_fmu = np.asarray(plant(x_fmu, u_fmu, t)[0]).reshape(4).copy()
        assert not inst.errors() and max_u > 1.0
        assert max_du < 1e-9 * max_u, (max_du, max_u)
    finally:
        inst.fmu.freeInstance()
