"""GMRES with a fixed iteration count: numpy and CasADi back ends."""
import casadi as ca
import numpy as np
import pytest

from controller.nmpc.gmres import CASADI_OPS, NUMPY_OPS, gmres_fixed


def _well_posed(n, seed):
    rng = np.random.default_rng(seed)
    # diagonally shifted random matrix: nonsymmetric, condition number ~10
    A = rng.normal(size=(n, n)) / np.sqrt(n) + 3.0 * np.eye(n)
    return A, rng.normal(size=n)


@pytest.mark.parametrize("n,seed", [(5, 0), (12, 1), (30, 2)])
def test_full_krylov_space_matches_dense_solve(n, seed):
    A, b = _well_posed(n, seed)
    x, estimate = gmres_fixed(lambda v: A @ v, b, np.zeros(n), kmax=n)
    exact = np.linalg.solve(A, b)
    assert np.max(np.abs(x - exact)) < 1e-10 * np.max(np.abs(exact))
    assert estimate < 1e-10 * np.linalg.norm(b)


def test_truncated_gmres_minimises_the_residual_over_the_krylov_space():
    n, k = 20, 4
    A, b = _well_posed(n, 3)
    x0 = np.random.default_rng(4).normal(size=n)
    x, estimate = gmres_fixed(lambda v: A @ v, b, x0, kmax=k)
    true_residual = np.linalg.norm(b - A @ x)
    assert estimate == pytest.approx(true_residual, rel=1e-9)
    # least-squares solution over x0 + K_k(A, r0), computed densely
    r0 = b - A @ x0
    K = np.column_stack([np.linalg.matrix_power(A, j) @ r0 for j in range(k)])
    y, *_ = np.linalg.lstsq(A @ K, r0, rcond=None)
    assert true_residual == pytest.approx(np.linalg.norm(r0 - A @ K @ y), rel=1e-8)
    assert true_residual < np.linalg.norm(r0)


def test_breakdowns_give_finite_exact_answers():
    b = np.arange(1.0, 6.0)
    # A = 2 I: the Krylov space is exhausted after one step
    x, estimate = gmres_fixed(lambda v: 2.0 * v, b, np.zeros(5), kmax=4)
    assert np.all(np.isfinite(x)) and np.allclose(x, b / 2, rtol=0, atol=1e-15)
    # exact warm start: zero initial residual
    x, estimate = gmres_fixed(lambda v: 2.0 * v, b, b / 2, kmax=3)
    assert np.array_equal(x, b / 2) and estimate == 0.0


def test_casadi_unrolled_gmres_equals_numpy():
    n, k = 9, 5
    A, b = _well_posed(n, 5)
    x0 = np.random.default_rng(6).normal(size=n)
    bs, x0s = ca.SX.sym("b", n), ca.SX.sym("x0", n)
    xs, es = gmres_fixed(lambda v: ca.DM(A) @ v, bs, x0s, k, CASADI_OPS)
    f = ca.Function("g", [bs, x0s], [xs, es])
    x_cas, e_cas = f(b, x0)
    x_np, e_np = gmres_fixed(lambda v: A @ v, b, x0, k, NUMPY_OPS)
    assert np.max(np.abs(np.asarray(x_cas).ravel() - x_np)) < 1e-12
    assert float(e_cas) == pytest.approx(e_np, rel=1e-10)
    # and the symbolic one survives the zero-residual breakdown without NaN
    x_zero, _ = f(b, np.linalg.solve(A, b))
    assert np.all(np.isfinite(np.asarray(x_zero)))


def test_kmax_below_one_is_rejected():
    with pytest.raises(ValueError, match="kmax"):
        gmres_fixed(lambda v: v, np.ones(2), np.zeros(2), kmax=0)


def test_relative_breakdown_test_drops_a_round_off_arnoldi_vector():
    """The lean update's zero-horizon start (nmpc.lean.GMRES_BREAKDOWN_RTOL):
    A = 2 I and b equal in every entry.  Unrolled in CasADi, the second Arnoldi
    vector is round-off parallel to the first; kept (breakdown_rtol = 0) the
    back substitution divides round-off by round-off (measured: x = 0 here,
    1.8e47 in the generated C of the N = 20 update)."""
    n, k = 20, 5
    b_value = np.full(n, 692.2707153676794)  # the measured right-hand side
    bs = ca.SX.sym("b", n)
    xs, es = gmres_fixed(lambda v: 2.0 * v, bs, ca.SX.zeros(n), k, CASADI_OPS, breakdown_rtol=1e-12)
    x, estimate = (np.asarray(v).ravel() for v in ca.Function("g", [bs], [xs, es])(b_value))
    assert np.allclose(x, b_value / 2, rtol=1e-14, atol=0) and estimate[0] < 1e-9
    x_np, _ = gmres_fixed(lambda v: 2.0 * v, b_value, np.zeros(n), k, NUMPY_OPS, breakdown_rtol=1e-12)
    assert np.allclose(x_np, b_value / 2, rtol=1e-14, atol=0)


@pytest.mark.parametrize("n,k,seed", [(9, 5, 7), (20, 5, 8)])
def test_relative_breakdown_test_leaves_a_normal_solve_unchanged(n, k, seed):
    A, b = _well_posed(n, seed)
    x0 = np.random.default_rng(seed).normal(size=n)
    plain = gmres_fixed(lambda v: A @ v, b, x0, k)
    tested = gmres_fixed(lambda v: A @ v, b, x0, k, breakdown_rtol=1e-12)
    assert np.array_equal(plain[0], tested[0]) and plain[1] == tested[1]
