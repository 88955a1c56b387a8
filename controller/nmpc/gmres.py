"""GMRES (no restart) with a fixed number of Arnoldi iterations.

One algorithm, two array back ends: numpy (reference, tests) and CasADi
SX/MX (unrolled into the symbolic C/GMRES update, so it is generated to C).
A fixed iteration count is what C/GMRES needs (Ohtsuka 2004): the cost of an
update is then constant, and the continuation tolerates an inexact solve.

Written out instead of calling scipy.sparse.linalg.gmres because it must also
run on symbolic vectors (no branches on values, no early exit); exact
breakdowns are handled with guarded divisions that give 0 instead of NaN.
A breakdown in floating point is usually not exact: the new Arnoldi vector
is then round-off, normalised to length 1, and (when the stages of the
problem are identical, as at the zero-horizon start of C/GMRES, where F_U is
a multiple of I) can be parallel to the basis already built; the Hessenberg
matrix is then singular to round-off and the back substitution divides
round-off by round-off (1e47 measured).  breakdown_rtol > 0 treats a new
vector shorter than breakdown_rtol |A v_j| as an exact breakdown.
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["NUMPY_OPS", "CASADI_OPS", "gmres_fixed"]

# Denominators at or below this are treated as exact zeros (a breakdown).
_TINY = 1e-300


class _NumpyOps:
    @staticmethod
    def dot(a, b):
        return float(np.dot(a, b))

    @staticmethod
    def sqrt(a):
        return math.sqrt(a)

    @staticmethod
    def safe_divide(num, den, default=0.0):
        return num / den if abs(den) > _TINY else default + 0.0 * num

    @staticmethod
    def zeros_like(v):
        return np.zeros_like(v)

    @staticmethod
    def zero_below(value, threshold):
        return value if value > threshold else 0.0


class _CasadiOps:
    @staticmethod
    def dot(a, b):
        import casadi as ca
        return ca.dot(a, b)

    @staticmethod
    def sqrt(a):
        import casadi as ca
        return ca.sqrt(a)

    @staticmethod
    def safe_divide(num, den, default=0.0):
        # Both branches of if_else are evaluated: divide by a patched
        # denominator so the discarded branch is never inf/NaN.
        import casadi as ca
        ok = ca.fabs(den) > _TINY
        return ca.if_else(ok, num / ca.if_else(ok, den, 1.0), default + 0.0 * num)

    @staticmethod
    def zeros_like(v):
        return 0.0 * v

    @staticmethod
    def zero_below(value, threshold):
        import casadi as ca
        return ca.if_else(value > threshold, value, 0.0)


NUMPY_OPS = _NumpyOps()
CASADI_OPS = _CasadiOps()


def _givens(a, b, ops):
    """(c, s) with [c s; -s c] [a; b] = [rho; 0]; (1, 0) when a = b = 0."""
    rho = ops.sqrt(a * a + b * b)
    return ops.safe_divide(a, rho, default=1.0), ops.safe_divide(b, rho)


def gmres_fixed(matvec, b, x0, kmax, ops=NUMPY_OPS, r0=None, breakdown_rtol: float = 0.0):
    """Approximately solve ``A x = b`` with exactly ``kmax`` Arnoldi steps.

    matvec(v) -> A v; x0: initial guess (warm start); r0: b - A x0 if the
    caller already has it (saves one matvec, as in Ohtsuka's C/GMRES).
    Modified Gram-Schmidt orthogonalisation, Givens rotations on the
    Hessenberg matrix, back substitution.  Returns (x, |residual| estimate).
    breakdown_rtol: relative breakdown test (module docstring); 0 = only
    exact zeros (the graph is then the same as before the option existed).
    """
    kmax = int(kmax)
    if kmax < 1:
        raise ValueError(f"kmax must be >= 1, got {kmax}")
    if r0 is None:
        r0 = b - matvec(x0)
    beta = ops.sqrt(ops.dot(r0, r0))
    basis = [ops.safe_divide(r0, beta)]
    # R: upper triangular part of the rotated Hessenberg matrix, by columns.
    R = []
    cos_, sin_ = [], []
    g = [beta]  # rotated right-hand side beta*e1
    for j in range(kmax):
        w = matvec(basis[j])
        if breakdown_rtol > 0:
            w_norm = ops.sqrt(ops.dot(w, w))
        column = []
        for i in range(j + 1):
            h_ij = ops.dot(w, basis[i])
            w = w - h_ij * basis[i]
            column.append(h_ij)
        h_next = ops.sqrt(ops.dot(w, w))
        if breakdown_rtol > 0:  # round-off left by the orthogonalisation: a breakdown
            h_next = ops.zero_below(h_next, breakdown_rtol * w_norm)
        basis.append(ops.safe_divide(w, h_next))
        # apply the previous rotations to the new column
        for i in range(j):
            a, c = column[i], column[i + 1]
            column[i] = cos_[i] * a + sin_[i] * c
            column[i + 1] = -sin_[i] * a + cos_[i] * c
        c_j, s_j = _givens(column[j], h_next, ops)
        column[j] = c_j * column[j] + s_j * h_next
        cos_.append(c_j)
        sin_.append(s_j)
        g.append(-s_j * g[j])
        g[j] = c_j * g[j]
        R.append(column)
    # back substitution R y = g[:kmax]; a zero pivot (breakdown) gives y = 0
    y = [None] * kmax
    for i in reversed(range(kmax)):
        acc = g[i]
        for l in range(i + 1, kmax):
            acc = acc - R[l][i] * y[l]
        y[i] = ops.safe_divide(acc, R[i][i])
    x = x0
    for i in range(kmax):
        x = x + y[i] * basis[i]
    return x, ops.sqrt(g[kmax] * g[kmax])
