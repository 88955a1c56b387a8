"""Lean C/GMRES update (controller/nmpc/lean.py) against the exact one.

Everything here runs in CasADi's virtual machine (no compilation), so the
file stays within a few seconds; `python -m controller.bench` measures the
compiled updates, the IPOPT optimality and the recovery."""
from __future__ import annotations

import numpy as np
import pytest

from controller.nmpc.cgmres import CGMRESBuilder, terminal_vector
from controller.nmpc.lean import (LeanCGMRESBuilder, computed_stages, count_flops, geometry_breakpoints,
                                    geometry_table_error, interpolation_matrix)
from controller.closed_loop import simulate
from oracle.rolling_reference import ReferenceController
from controller.settings import ControllerSettings
from fmu_src.model.snake_model import SnakeModel

N = 8


@pytest.fixture(scope="module")
def builders(functions):
    return {"exact": CGMRESBuilder(functions, N, 5),
            "lean": LeanCGMRESBuilder(functions, N, 5),
            "lean-fd": LeanCGMRESBuilder(functions, N, 5, tangent="difference"),
            "lean-gn": LeanCGMRESBuilder(functions, N, 5, tangent="gauss-newton")}


def _point(functions, terminal_weight=0.0, u_max=0.0):
    """A plan and state away from the optimum (costates well away from 0)."""
    settings = ControllerSettings(terminal_weight=terminal_weight, u_max=u_max).resolved(
        functions.s_h_range_values)
    params = settings.runtime_vector()
    rng = np.random.default_rng(3)
    U = 0.5 * rng.standard_normal(N)
    if u_max > 0:  # (u, v, mu) per stage, v and mu near the zero-horizon values
        U = np.column_stack([0.5 * U, u_max + 0.1 * U, 1.0 + 0.1 * U]).reshape(-1)
    x = np.array([0.03, functions.psi0_ref(0.5) - 0.02, 0.1, -0.05])
    A = rng.standard_normal((4, 4))
    terminal = terminal_vector(A @ A.T + np.eye(4), 0.1 * (A + A.T))
    return U, x, 2.3, params, terminal


def test_geometry_table_accuracy(functions):
    err = geometry_table_error(functions, n_check=5000)
    # measured (cubic Hermite, 501 nodes): G 2.7e-9, dG/ds_h 8.8e-7 relative, psi0_d 8e-9 rad
    assert err["G_rel"] < 2e-8 and err["dG_rel"] < 5e-6 and err["psi0_ref_abs"] < 5e-8, err
    # the only interior kink of the default robot is among the breakpoints
    assert min(abs(b - 0.7729498549) for b in geometry_breakpoints(functions)) < 1e-9


@pytest.mark.parametrize("terminal_weight", [0.0, 1.0])
def test_lean_residual_equals_exact_residual(functions, builders, terminal_weight):
    """F of the lean sweeps is the exact F up to the geometry table's error."""
    U, x, t, params, terminal = _point(functions, terminal_weight)
    exact = np.asarray(builders["exact"].residual_function()(U, x, t, params, terminal)).ravel()
    lean = np.asarray(builders["lean"].lean_residual_function()(U, x, t, params, terminal)[0]).ravel()
    assert np.max(np.abs(exact)) > 1.0
    assert np.max(np.abs(lean - exact)) < 1e-6 * np.max(np.abs(exact))


def test_lean_time_tangent_is_the_derivative_of_f(functions, builders):
    """F_x xdot + F_t of the lean update (second-order tangent) equals the
    central difference of the exact F(U, x + h xdot, t + h) at fixed U (the
    exact geometry is smooth, the table's G is piecewise linear); the full
    Gauss-Newton variant misses the lam' f_zz part (so the check can fail)."""
    U, x, t, params, terminal = _point(functions, 1.0)
    _, dF, xdot = (np.asarray(v).ravel() for v in builders["lean"].lean_residual_function()(
        U, x, t, params, terminal))
    exact = builders["exact"].residual_function()
    h = 1e-5
    S, dS = terminal[:16], terminal[16:]   # the terminal input's S(t + T) moves at rate dS

    def F(sign):
        moved = np.concatenate([S + sign * h * dS, dS])
        return np.asarray(exact(U, x + sign * h * xdot, t + sign * h, params, moved)).ravel()

    central = (F(1) - F(-1)) / (2 * h)
    scale = np.max(np.abs(central))
    assert scale > 1.0
    assert np.max(np.abs(dF - central)) < 1e-4 * scale
    _, dF_fd, _ = (np.asarray(v).ravel() for v in builders["lean-fd"].lean_residual_function()(
        U, x, t, params, terminal))
    assert np.max(np.abs(dF_fd - central)) < 1e-4 * scale
    _, dF_gn, _ = (np.asarray(v).ravel() for v in builders["lean-gn"].lean_residual_function()(
        U, x, t, params, terminal))
    assert np.max(np.abs(dF_gn - central)) > 1e-2 * scale


def test_half_horizon_tangent_is_gauss_newton_on_the_second_half(functions, builders):
    """"lean-difference-half" (lean-fdh; the native FMU's default before
    lean-warm-cubic4): the tangent's second-order term at the first ceil(N/2) stages only.  dF_i
    collects the stages j >= i (backward sweep), so from stage ceil(N/2) on
    it is lean-gn's exactly, and at the first stage it is not."""
    half = LeanCGMRESBuilder(functions, N, 5, tangent="difference", half_horizon_tangent=True)
    M = half.tangent_stages
    assert M == (N + 1) // 2
    U, x, t, params, terminal = _point(functions, 1.0)
    _, dF_half, _ = (np.asarray(v).ravel() for v in half.lean_residual_function()(U, x, t, params, terminal))
    _, dF_gn, _ = (np.asarray(v).ravel() for v in builders["lean-gn"].lean_residual_function()(
        U, x, t, params, terminal))
    scale = np.max(np.abs(dF_gn))
    np.testing.assert_allclose(dF_half[M:], dF_gn[M:], rtol=0, atol=1e-12 * scale)
    assert abs(dF_half[0] - dF_gn[0]) > 1e-3 * scale


def test_bounded_lean_matches_exact(functions):
    """Dummy-input bound: F and its time tangent of the lean sweeps against
    the exact update's residual and a central difference of it."""
    exact = CGMRESBuilder(functions, N, 5, bounded=True).residual_function()
    lean = LeanCGMRESBuilder(functions, N, 5, bounded=True).lean_residual_function()
    U, x, t, params, terminal = _point(functions, 1.0, u_max=3.0)
    F, dF, xdot = (np.asarray(v).ravel() for v in lean(U, x, t, params, terminal))
    F_exact = np.asarray(exact(U, x, t, params, terminal)).ravel()
    # per stage (dH/du, dH/dv, C): each entry on its own scale (dH/du is ~1e6 here)
    error = np.abs(F - F_exact).reshape(N, 3)
    assert np.all(error < 1e-6 * np.maximum(np.abs(F_exact).reshape(N, 3), 1e-3))
    h, S, dS = 1e-5, terminal[:16], terminal[16:]

    def moved(sign):
        return np.asarray(exact(U, x + sign * h * xdot, t + sign * h, params,
                                np.concatenate([S + sign * h * dS, dS]))).ravel()

    central = (moved(1) - moved(-1)) / (2 * h)
    assert np.max(np.abs(dF - central)) < 1e-4 * np.max(np.abs(central))


def test_lean_update_is_cheaper(functions, builders):
    flops = {name: count_flops(b.update_function()) for name, b in builders.items()}
    assert flops["lean"] < flops["exact"] / 2.5, flops
    assert flops["lean-fd"] < flops["exact"] / 3.5, flops
    assert flops["lean-gn"] < flops["exact"] / 5, flops


@pytest.mark.parametrize("derivative, tolerance, u_max", [("lean", 2e-3, 0.0), ("lean-gn", 5e-2, 0.0),
                                                          ("lean", 2e-3, 3.0)])
def test_lean_closed_loop_matches_exact(derivative, tolerance, u_max):
    """Paper scenario, N = 10, 10 ms, first 3 s (the short-horizon phase
    where max|theta| is reached); unbounded and
    with the input bound u_max = 3 (dummy input); the C core's updates."""
    model = SnakeModel()
    runs = {}
    for name in ("exact", derivative):
        settings = ControllerSettings.paper_nmpc(n_horizon=10, derivative=name, u_max=u_max)
        runs[name] = simulate(model, settings, dt=1e-2, t_end=3.0)
    exact, lean = runs["exact"], runs[derivative]
    assert not lean.fallback.any()
    assert abs(lean.max_abs_theta() / exact.max_abs_theta() - 1) < tolerance
    assert abs(lean.max_abs_psi0_error() / exact.max_abs_psi0_error() - 1) < tolerance
    assert np.max(np.abs(lean.u - exact.u)) < 10 * tolerance * np.max(np.abs(exact.u))


def _total_derivative(functions, U, Udot, x, xdot, t, params, terminal, h=1e-5):
    """Central difference of the exact F along (U + s Udot, x + s xdot, t + s)."""
    exact = CGMRESBuilder(functions, N, 5).residual_function()
    S, dS = terminal[:16], terminal[16:]

    def F(sign):
        return np.asarray(exact(U + sign * h * Udot, x + sign * h * xdot, t + sign * h, params,
                                np.concatenate([S + sign * h * dS, dS]))).ravel()

    return (F(1) - F(-1)) / (2 * h)


def test_warm_tangent_is_the_total_derivative_of_f(functions, builders):
    """"lean-warm" (lean-fw: tangent "difference", warm): the tangent along the warm
    start too, F_x xdot + F_t + F_U Udot, equals the central difference of
    the exact F along (U + h Udot, x + h xdot, t + h); without the second-order
    term (tangent "gauss-newton", warm) it does not (so the check can fail)."""
    U, x, t, params, terminal = _point(functions, 1.0)
    xdot = np.asarray(builders["lean"].lean_residual_function()(U, x, t, params, terminal)[2]).ravel()
    Udot = np.random.default_rng(5).standard_normal(N)
    central = _total_derivative(functions, U, Udot, x, xdot, t, params, terminal)
    scale = np.max(np.abs(central))
    assert scale > 1.0
    for tangent, bound in (("difference", 1e-5), ("exact", 1e-6)):
        _, dF = (np.asarray(v).ravel() for v in LeanCGMRESBuilder(functions, N, 5, tangent=tangent, warm=True)
                 .warm_tangent_function()(U, Udot, x, t, params, terminal))
        assert np.max(np.abs(dF - central)) < bound * scale, tangent
    _, dF_gn = (np.asarray(v).ravel() for v in LeanCGMRESBuilder(functions, N, 5, tangent="gauss-newton", warm=True)
                .warm_tangent_function()(U, Udot, x, t, params, terminal))
    assert np.max(np.abs(dF_gn - central)) > 1e-2 * scale


def test_warm_residual_update_converges_to_the_exact_udot(functions):
    """The point of "lean-fw": GMRES on the Gauss-Newton M corrects the warm
    start against the exact right-hand side, so repeating the update at the
    same (U, x, t) (elapsed = 0: U stays) converges to the exact update's
    U-dot, the solution of F_U Udot = -zeta F - F_x xdot - F_t; plain
    Gauss-Newton ("lean") converges to M^-1 of it, visibly elsewhere.  At a
    point of the paper's closed loop (t = 0.3 s, N = 10): a defect
    correction converges where M^-1 F_U is near I, near the optimum (at the
    far-off random point of _point it diverges, as measured)."""
    n = 10
    model = SnakeModel()
    ctrl = ReferenceController.from_model(model, ControllerSettings.paper_nmpc(n_horizon=n))  # its inputs
    loop = simulate(model, controller=ctrl, dt=1e-2, t_end=0.3)
    t, x = float(loop.t[-1]), loop.x[-1]
    U, params, terminal, p = ctrl._U.copy(), ctrl._params.copy(), ctrl._terminal(t), functions.p

    def fixed_point(builder, iterations=12):
        update = builder.update_function()
        Udot = np.zeros(n)
        for _ in range(iterations):
            Udot = np.asarray(update(U, Udot, x, t, 0.0, params, terminal, p)[1]).ravel()
        return Udot

    exact = fixed_point(CGMRESBuilder(functions, n, 5, runtime_p=True))
    scale = np.max(np.abs(exact))
    assert scale > 1.0
    # measured: 2e-7 (exact-warm: the table's geometry), 4e-7 (difference-warm), 3e-2 (lean)
    for tangent, bound in (("exact", 2e-6), ("difference", 2e-6)):
        warm = fixed_point(LeanCGMRESBuilder(functions, n, 5, tangent=tangent, warm=True, runtime_p=True))
        assert np.max(np.abs(warm - exact)) < bound * scale, tangent
    plain = fixed_point(LeanCGMRESBuilder(functions, n, 5, runtime_p=True))
    assert np.max(np.abs(plain - exact)) > 1e-2 * scale


@pytest.mark.parametrize("argv", [["native", "--variants", "lean-warm", "no-such-update"],
                                  ["--native", "--variants", "lean-fw", "no-such-update"]],  # earlier spelling
                         ids=["subcommand", "flag"])
def test_bench_native_variants_rejects_an_unknown_name(capsys, argv):
    """python -m controller.bench native --variants NAME: an unknown update
    is one readable line and exit 1, before anything is built."""
    from controller import bench
    with pytest.raises(SystemExit) as stop:
        bench.main(argv)
    assert stop.value.code == 1
    err = capsys.readouterr().err.strip()
    assert "no-such-update" in err and "lean-warm-cubic4" in err and "lean-fw" in err and len(err.splitlines()) == 1


# -- "lean-warm-linear<m>" / "lean-warm-cubic<m>" (lean-fwi<m> / lean-fwc<m>): the second-order
#    term at every m-th stage, interpolated between

@pytest.mark.parametrize("n_stages", [8, 15, 20])
@pytest.mark.parametrize("every", [2, 3, 4])
def test_interpolation_matrix_keeps_computed_stages_and_reproduces_polynomials(n_stages, every):
    """nmpc.lean.interpolation_matrix: a computed stage keeps its own data
    (unit column), the others take nothing from a stage that was not
    computed; linear reproduces a linear profile along the stages, cubic a
    cubic one (so a quadratic too), and linear does not reproduce a quadratic."""
    nodes = computed_stages(n_stages, every)
    assert nodes[0] == 0 and nodes[-1] == n_stages - 1 and all(b - a <= every for a, b in zip(nodes, nodes[1:]))
    i = np.arange(n_stages, dtype=float)
    others = [j for j in range(n_stages) if j not in nodes]
    # (cubic: through all nodes if there are fewer than four, N = 8, m = 4: a quadratic)
    for kind, degree in (("linear", 1), ("cubic", min(3, len(nodes) - 1))):
        B = interpolation_matrix(n_stages, every, kind)
        np.testing.assert_array_equal(B[:, nodes], np.eye(n_stages)[:, nodes])
        assert not B[others].any()
        profile = np.vstack([(i - 3.3) ** k for k in range(degree + 1)])  # 1, i, ... rows
        np.testing.assert_allclose(profile @ B, profile, rtol=0, atol=1e-9 * n_stages ** degree)
    quadratic = (i - 3.3) ** 2
    assert np.max(np.abs(quadratic @ interpolation_matrix(n_stages, every, "linear") - quadratic)) > 0.2


def _stage_data(functions, options, U, Udot, x, t, params, terminal):
    """The forward sweep's stage data D ([a_z; da_z] per stage, what the backward sweep gets)
    of the lean-warm update with further builder options (every, interpolation, kink_guard)."""
    import casadi as ca
    b = LeanCGMRESBuilder(functions, N, 5, tangent="difference", warm=True, **options)
    symbols = b._plain_symbols()
    Ud = ca.MX.sym("Udot", b.nU)
    f = ca.Function("stage_data", [*symbols, Ud], [b._sweeps(*symbols, Udot=Ud)["D"]])
    return np.asarray(f(U, x, t, params, terminal, Udot))


def test_interpolated_tangent_takes_the_computed_stages_of_the_full_one(functions):
    """every=m (lean-warm-linear<m> / -cubic<m>) against lean-warm at the
    same point: the forward sweep is the same (a_z at every stage), the
    second-order data of the computed stages is the full tangent's, and at
    the others (without the kink guard) the interpolation of it."""
    U, x, t, params, terminal = _point(functions, 1.0)
    Udot = np.random.default_rng(5).standard_normal(N)
    full = _stage_data(functions, {}, U, Udot, x, t, params, terminal)
    scale = np.abs(full).max()
    assert np.abs(full[5:]).max() > 1.0
    for every, kind in ((2, "cubic"), (3, "linear")):
        D = _stage_data(functions, dict(every=every, interpolation=kind, kink_guard=False),
                        U, Udot, x, t, params, terminal)
        np.testing.assert_allclose(D[:5], full[:5], rtol=1e-13, atol=1e-13 * np.abs(full[:5]).max())
        nodes = computed_stages(N, every)
        np.testing.assert_allclose(D[5:, nodes], full[5:, nodes], rtol=1e-13, atol=1e-13 * scale)
        np.testing.assert_allclose(D[5:], full[5:] @ interpolation_matrix(N, every, kind), rtol=1e-12,
                                   atol=1e-12 * scale)
        others = [j for j in range(N) if j not in nodes]
        assert np.abs(D[5:, others] - full[5:, others]).max() > 1e-9  # interpolated, not recomputed


def test_interpolation_guard_computes_the_stages_around_a_kink(functions):
    """With the guard (the default): a stage whose interpolation window,
    widened by one stage, spans a kink of the direction is computed in full
    at run time (its data is lean-fw's), the others are interpolated.  At
    t = 8.2 s the stage points cross the geometry's kink k l0 + pi r_c
    (~0.773 m), at 9.6 s the schedule's end (s_h stops); at 2.3 s they cross
    the breakpoint pi r_c + l0 (~0.493 m), where G is smooth to what the
    interpolation sees (not guarded)."""
    U, x, _, params, terminal = _point(functions, 1.0)
    Udot = np.random.default_rng(5).standard_normal(N)
    lin = interpolation_matrix(N, 3, "linear")
    lo, hi = functions.s_h_range_values
    s_end = ControllerSettings().resolved(functions.s_h_range_values).s_h_end
    points = LeanCGMRESBuilder(functions, N, 5).stage_points_function()
    for t, expect_guard in ((8.2, True), (9.6, True), (2.3, False)):
        full = _stage_data(functions, {}, U, Udot, x, t, params, terminal)
        D = _stage_data(functions, dict(every=3, interpolation="linear"), U, Udot, x, t, params, terminal)
        s = np.asarray(points(t, params)).ravel()[:N]
        guarded, interpolated = [], []
        for i in (j for j in range(N) if j not in computed_stages(N, 3)):
            window = np.flatnonzero(lin[:, i])
            a, b = max(window.min() - 1, 0), min(window.max() + 1, N - 1)
            kink = s[a] < lo + hi / 2 < s[b] or ((s[a] == s_end) != (s[b] == s_end))
            (guarded if kink else interpolated).append(i)
        assert bool(guarded) == expect_guard, (t, guarded)
        scale = np.abs(full).max()
        if guarded:
            np.testing.assert_allclose(D[5:, guarded], full[5:, guarded], rtol=1e-13, atol=1e-13 * scale)
            assert np.abs(D[5:, guarded] - (full[5:] @ lin)[:, guarded]).max() > 1e-6 * scale  # it matters
        np.testing.assert_allclose(D[5:, interpolated], (full[5:] @ lin)[:, interpolated], rtol=1e-12,
                                   atol=1e-12 * scale)
    assert any(s[0] < p < s[-1] for p in geometry_breakpoints(functions))  # t = 2.3 s: a breakpoint inside


def test_interpolated_tangent_options_are_checked(functions):
    for options in (dict(tangent="gauss-newton", every=2), dict(tangent="difference", half_horizon_tangent=True,
                                                                 every=2),
                    dict(tangent="difference", warm=True, every=0),
                    dict(tangent="difference", warm=True, every=2, interpolation="spline"),
                    dict(tangent="difference", interpolation="cubic")):
        with pytest.raises(ValueError, match="every"):
            LeanCGMRESBuilder(functions, N, 5, **options)
    b = LeanCGMRESBuilder(functions, N, 5, tangent="difference", warm=True, every=3)
    assert (b.every, b.interpolation, b.tangent, b.warm_residual, b.guard) == (3, "linear", "difference", True, True)


def test_interpolated_core_gives_the_python_controllers_u():
    """C core (native_codegen: the same graph, the run-time conditional of
    the kink guard in generated C) against the oracle for "lean-warm-cubic3"
    in lockstep, N = 15, 1 ms, on a 3 s schedule: the horizon crosses the
    geometry's kink (s_h = k l0 + pi r_c at t ~ 2.56 s) and the schedule's end,
    so the guarded stages run too.  Measured: 2.9e-10 relative (max|u| 19.7);
    over the 10 s schedule 4.7e-10 (N = 15), 6.9e-8 (N = 20, paper formulation:
    the difference step divides the two tables' round-off, as for lean-fw)."""
    from controller.core.binding import CoreLibrary
    from oracle.lockstep import lockstep
    model = SnakeModel()
    # the Python side by the new name, the core by the earlier code: one update
    settings = ControllerSettings(derivative="lean-warm-cubic3", t_end=3.0)
    library = CoreLibrary.build(model.k, settings.n_horizon, settings.kmax, False, derivative="lean-fwc3")
    run = lockstep(model, settings, library, 3.5, 1e-3)
    assert not run["mismatch"] and run["until"] == 3.5 and run["fallbacks"] == (0, 0)
    assert run["max_u"] > 5.0
    assert run["max_du"] <= 1e-9 * max(1.0, run["max_u"]), run["max_du"]
