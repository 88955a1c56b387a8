"""The CasADi model against the conventions of MODEL.md and the paper's Section 5.2."""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from fmu_src.model.snake_model import SnakeModel, parameter_vector, symbolic_model, PARAMETER_NAMES


def s_grid(model, n=200):
    return np.linspace(*model.s_h_range, n)


def test_lifted_length_and_apex(model):
    assert model.lifted_length == pytest.approx(0.84590, abs=5e-6)
    r_c = model.r_c
    apex, _ = model.backbone(math.pi * r_c)
    np.testing.assert_allclose(apex, [0.0, 0.0, 0.25], atol=1e-12)
    end, _ = model.backbone(2 * math.pi * r_c)
    np.testing.assert_allclose(end, [0.0, 0.1, 0.0], atol=1e-12)
    start, frame0 = model.backbone(0.0)
    np.testing.assert_allclose(start, [0.0, -0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(frame0, np.eye(3), atol=1e-12)


def test_backbone_is_arc_length_parametrised(model):
    # |dP/ds| = 1 everywhere on the lifted part (finite differences)
    s = np.linspace(0.0, model.lifted_length, 301)
    points = np.array([model.backbone(si)[0] for si in s])
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    ds = s[1] - s[0]
    # chord of an arc of radius r_c and length ds
    chord = 2 * model.r_c * math.sin(ds / (2 * model.r_c))
    np.testing.assert_allclose(seg, chord, rtol=1e-9)


def test_link_frame_orthonormal_tangent_and_continuous_at_apex(model):
    for s in np.linspace(-0.1, model.lifted_length + 0.1, 57):
        P, L = model.backbone(s)
        np.testing.assert_allclose(L.T @ L, np.eye(3), atol=1e-12)
        assert np.linalg.det(L) == pytest.approx(1.0, abs=1e-12)
        h = 1e-6
        tangent = (model.backbone(s + h)[0] - model.backbone(s - h)[0]) / (2 * h)
        # O(h) near the apex, where the curvature changes direction
        np.testing.assert_allclose(L[:, 0], tangent, atol=1e-5)
    s_apex = math.pi * model.r_c
    _, L_before = model.backbone(s_apex - 1e-10)
    _, L_after = model.backbone(s_apex + 1e-10)
    np.testing.assert_allclose(L_before, L_after, atol=1e-8)


def test_equilibrium_has_no_angular_acceleration(model):
    for s_h in s_grid(model, 120):
        x = [0.0, model.psi0_ref(s_h), 0.0, 0.0]
        xdot = model.rhs(x, 0.0, s_h)
        assert abs(xdot[2]) < 1e-9
    # and it is a real condition: off the equilibrium there is a gravity torque
    assert abs(model.rhs([0.0, model.psi0_ref(0.6) + 0.3, 0.0, 0.0], 0.0, 0.6)[2]) > 1.0


def test_psi0_ref_continuous_branch_from_zero(model):
    s = s_grid(model, 2001)
    psi = model.psi0_ref(s)
    assert psi[0] == pytest.approx(0.0, abs=1e-12)
    assert np.max(np.abs(np.diff(psi))) < 0.02
    sweep = psi.max() - psi.min()
    assert 2.5 < sweep < 3.5  # MODEL.md: "sweeps about 3 rad"


def test_passive_axis_vertical_at_start(model):
    # at s_h = k l0, psi0 = 0: L(s_p) = I, axis Rx(0) e_z = e_z (vertical)
    _, L = model.backbone(model.s_h_range[0] - model.k * model.params["l0"])
    np.testing.assert_allclose(L @ [0, 0, 1], [0, 0, 1], atol=1e-12)


def test_energy_conserved_in_free_swing(model):
    s_h = 0.6
    x0 = np.array([0.3, model.psi0_ref(s_h) + 0.2, 0.0, 0.0])
    sol = solve_ivp(lambda t, x: model.rhs(x, 0.0, s_h), (0.0, 2.0), x0,
                    method="DOP853", rtol=1e-12, atol=1e-13, dense_output=False,
                    t_eval=np.linspace(0, 2, 41))
    assert sol.success
    energies = np.array([model.energy(x, s_h) for x in sol.y.T])
    kinetic_scale = np.ptp(sol.y[0])  # the swing is real, not a resting state
    assert kinetic_scale > 0.1
    drift = np.max(np.abs(energies - energies[0])) / abs(energies[0])
    assert drift < 1e-8


def test_damping_dissipates_energy():
    model = SnakeModel(damping=0.01, friction=0.005)
    s_h = 0.6
    x0 = np.array([0.3, model.psi0_ref(s_h) + 0.2, 0.0, 0.0])
    sol = solve_ivp(lambda t, x: model.rhs(x, 0.0, s_h), (0.0, 2.0), x0,
                    method="LSODA", rtol=1e-10, atol=1e-12, t_eval=np.linspace(0, 2, 21))
    energies = np.array([model.energy(x, s_h) for x in sol.y.T])
    assert np.all(np.diff(energies) <= 1e-12)
    assert energies[-1] < energies[0] - 1e-4


def test_linearize_matches_finite_differences(model):
    for s_h in (0.36, 0.44, 0.6, 0.84):
        A, B = model.linearize(s_h)
        x_eq = np.array([0.0, model.psi0_ref(s_h), 0.0, 0.0])
        h = 1e-6
        A_fd = np.column_stack([
            (model.rhs(x_eq + h * e, 0.0, s_h) - model.rhs(x_eq - h * e, 0.0, s_h)) / (2 * h)
            for e in np.eye(4)])
        B_fd = ((model.rhs(x_eq, h, s_h) - model.rhs(x_eq, -h, s_h)) / (2 * h)).reshape(4, 1)
        np.testing.assert_allclose(A, A_fd, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(B, B_fd, rtol=1e-6, atol=1e-8)
        # structure of paper eqs. 25-26
        np.testing.assert_allclose(A[[0, 1, 3]], [[0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0]])
        np.testing.assert_allclose(A[2, 2:], 0.0, atol=1e-12)
        np.testing.assert_allclose(B[[0, 1, 3], 0], [0, 0, 1])


def test_a31_changes_sign(model):
    a31 = np.array([model.linearize(s)[0][2, 0] for s in s_grid(model, 100)])
    assert a31.min() < 0 < a31.max()
    assert np.mean(a31 > 0) > 0.5  # unstable over most of the interval


def test_controllability_claims_of_section_5_2(model):
    lo, hi = model.s_h_range
    rate = (hi - lo) / 10.0
    s = s_grid(model, 400)
    det = np.array([np.linalg.det(model.controllability(si, rate)) for si in s])
    assert np.all(det < 0) or np.all(det > 0)
    magnitude = np.abs(det)
    # interior local minimum closest to zero near s_h = 0.44 m; small again at the end
    interior = magnitude[(s > 0.38) & (s < 0.8)]
    s_interior = s[(s > 0.38) & (s < 0.8)]
    assert s_interior[np.argmin(interior)] == pytest.approx(0.44, abs=0.02)
    assert magnitude[-1] < 0.2 * np.median(magnitude)


def test_controllability_derivative_is_exact_chain_rule(model):
    # p1 = -A p0 + rate * dB/ds_h: compare with a finite difference in s_h
    rate, s_h, h = 0.05, 0.6, 1e-6
    Qc = model.controllability(s_h, rate)
    A, B = model.linearize(s_h)
    dB = (model.linearize(s_h + h)[1] - model.linearize(s_h - h)[1]) / (2 * h)
    np.testing.assert_allclose(Qc[:, [0]], B)
    np.testing.assert_allclose(Qc[:, [1]], -A @ B + rate * dB, rtol=1e-6, atol=1e-9)


def test_parameters_change_geometry_and_dynamics_without_code_changes(model):
    taller = SnakeModel(h_c=0.3)
    assert taller.lifted_length > model.lifted_length
    apex, _ = taller.backbone(math.pi * taller.r_c)
    assert apex[2] == pytest.approx(0.3)
    x = [0.1, 0.5, 0.0, 0.0]
    assert not np.allclose(taller.rhs(x, 0.0, 0.6), model.rhs(x, 0.0, 0.6))
    other_k = SnakeModel(k=4)
    assert other_k.s_h_range[0] == pytest.approx(0.28)


@pytest.mark.parametrize("name, value", [
    ("l0", 0.0), ("l0", -0.07), ("r0", 0.0), ("m0", -1.0), ("h_c", 0.0),
    ("w_c", -0.01), ("l0", 0.2),  # 5*0.2 = 1.0 > lifted length
    ("n_links", 5.0), ("r0", float("nan")),
])
def test_invalid_parameters_are_rejected_by_name(name, value):
    with pytest.raises(ValueError, match=name if name != "l0" or value <= 0 else "l0"):
        SnakeModel(**{name: value})


def test_k_not_below_n_links_rejected():
    with pytest.raises(ValueError, match="n_links"):
        SnakeModel(n_links=5)


def test_unknown_parameter_rejected():
    with pytest.raises(ValueError, match="unknown parameter"):
        SnakeModel(h_cc=0.3)


def test_s_h_outside_range_rejected(model):
    for bad in (0.3, 0.9, float("nan")):
        with pytest.raises(ValueError, match=r"valid range \[k\*l0, 2\*pi\*r_c\]"):
            model.rhs([0, 0, 0, 0], 0.0, bad)
    # within the rounding tolerance is accepted
    model.rhs([0, 0, 0, 0], 0.0, model.s_h_range[1] + 1e-10)


def test_parameter_vector_order_matches_names():
    p = parameter_vector(h_c=0.31)
    assert p[PARAMETER_NAMES.index("h_c")] == 0.31
    assert symbolic_model(5) is symbolic_model(5)
