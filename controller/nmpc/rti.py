"""Real-time iteration (RTI) for the C/GMRES problem: mode 2, beyond the paper.

The SAME discretised OCP as cgmres.py / nmpc/lean.py (forward Euler, N
stages, dtau = T(t)/N with the growing horizon T(t), stage cost
dtau L_i = dtau ((x_i - x_d,i)' Q (x_i - x_d,i) + r u_i^2), terminal cost
0.5 e_N' P e_N with P = 2 w_T S_T, the geometry tabulated in s_h exactly as
the lean update does: nmpc.lean.geometry_table), solved by one
Gauss-Newton SQP iteration per sample instead of the continuation:

1. warm start U_w = U_prev + elapsed * Udot_prev (Udot: WARM_STARTS below);
2. forward simulation from the measured x with U_w (single shooting: the
   linearisation point is feasible, no gaps), and per stage the Jacobian of
   the one nonlinear row a(x, u, G) of f = [dtheta, dpsi0, a, u]:
   A_i = I + dtau f_x, B_i = dtau f_u;
3. the Gauss-Newton QP in (dx, du): the cost is quadratic in (x, u), so
   its Hessian is exact (2 dtau Q, 2 dtau r, terminal P) and only the
   dynamics are linearised (the term lam' f_zz of the full Newton Hessian
   is dropped);
4. a backward Riccati recursion with the linear terms, written with the
   factor dtau cancelled analytically (H_uu = dtau (2 r + dtau b' P b) and
   h_u = dtau (2 r u + b' p), b = f_u), so it stays exact at the zero-horizon
   start dtau = 0, where the step gives cgmres.zero_horizon_solution;
5. a forward pass du_i = K_i dx_i + k_i, dx_{i+1} = A_i dx_i + B_i du_i, and
   the full step U = U_w + du (no line search: RTI).

Outputs, with the C/GMRES update's signature (cgmres.UPDATE_INPUTS/OUTPUTS):
  U               the new plan U_w + du
  Udot            the rate at which the plan is advanced to the next sample
                  (the next warm start), per WARM_STARTS
  u               U[0]
  residual        |F(U_w, x, t)| = |dJ/dU / dtau| at the linearisation point,
                  the same quantity C/GMRES reports (so the same fallback
                  rule, fallback_residual, applies); it comes from the
                  costate recursion lam_i = A_i' lam_{i+1} + 2 dtau Q e_i
                  that runs beside the Riccati one
  gmres_residual  |du|, the size of the Gauss-Newton step (no GMRES here:
                  a convergence indicator of the iteration)
  s_h, psi0_ref   as C/GMRES: s_h(t) and psi0_d there

Unbounded problems only (u_max = 0): a bound would need a QP with
inequalities (or the dummy input's equality, which breaks the Riccati
structure); bounded settings raise ValueError.
"""
from __future__ import annotations

import casadi as ca

from .cgmres import NX, UPDATE_INPUTS, UPDATE_OUTPUTS, CGMRESBuilder, _BoundP
from .lean import _ROW_A, GEOMETRY_GRID_POINTS, LeanCGMRESBuilder, check_rolling_dynamics, geometry_table
from ..model_functions import ModelFunctions

__all__ = ["RTIBuilder", "WARM_STARTS", "DEFAULT_WARM_START"]

# How the plan is carried to the next sample (the output Udot; the next
# update starts from U + elapsed * Udot):
#   "hold"         Udot = 0: the next iteration starts from this plan as it is
#   "shift"        the plan moved along its own time axis: stage j sits at
#                  t + j dtau(t), so d/dt U_j = u'(tau_j) (1 + j d dtau/dt)
#                  with u' by the forward difference of neighbouring stages
#                  (the last stage extrapolates the last slope); 0 while
#                  dtau = 0
#   "extrapolate"  Udot = (U - U_prev) / elapsed: the plan's change over the
#                  last sample continued (0 at elapsed = 0)
# Measured by `python -m controller.bench --rti` (controller/README.md): the
# same speed and closed loop to 0.1 %; IPOPT cost excess at ten instants of
# the Fig. 13 loop at most 1.3e-7 (hold), 1.8e-8 (shift), 1.5e-11
# (extrapolate); largest disturbance recovered (terminal weight 0 / 1) 0.17 /
# 0.29, 0.17 / 0.30, 0.13 / 0.30 rad.  "shift" is the default: the standard
# RTI shift, optimal to 1e-8, and no loss of recovery against "hold"
# ("extrapolate" is the most accurate nominally but recovers less without the
# terminal cost; why was not investigated).
WARM_STARTS = ("hold", "shift", "extrapolate")
DEFAULT_WARM_START = "shift"


class RTIBuilder(CGMRESBuilder):
    """One Gauss-Newton SQP iteration per update, Riccati-structured.

    The inherited plain functions (residual_function, cost_function) keep
    the exact geometry: they are the reference the tests and the bench's
    optimality check measure against."""

    def __init__(self, model: ModelFunctions, n_horizon: int, bounded: bool = False,
                 warm_start: str = DEFAULT_WARM_START, grid_points: int = GEOMETRY_GRID_POINTS,
                 geometry_input: bool = False):
        if bounded:
            raise ValueError("the RTI update (mode 2) is unbounded only: set u_max = 0 "
                             "(an input bound would need an inequality-constrained QP)")
        if warm_start not in WARM_STARTS:
            raise ValueError(f"warm_start must be one of {WARM_STARTS}, got {warm_start!r}")
        # kmax is unused (no GMRES); derivative "difference" builds only the plain functions.
        # geometry_input = False (RollingController): the update takes "p" as its last input
        # like every update, unused (the geometry table and the dynamics have model.p
        # compiled in, as the lean update).  geometry_input = True (the native C core,
        # native_codegen derivative "rti"): p is a real run-time input of the dynamics and
        # the tabulated [G; dG/ds_h] at the N + 1 stage points (LeanCGMRESBuilder.
        # stage_points_function, built by controller/core/c/rc_lean.c) a further last input.
        self.geometry_input = bool(geometry_input)
        super().__init__(model, n_horizon, 1, False, derivative="difference", runtime_p=self.geometry_input)
        if not self.geometry_input:
            self.runtime_p = True
            self._p_mx = ca.MX.sym("p", self.NP)
        self.warm_start = warm_start
        self.table, self.grid = (None, None) if self.geometry_input else geometry_table(model, grid_points)
        self._build_rti_stage_functions()

    # The C core's table pieces (geometry_input: rc_lean.c builds the table and
    # looks it up at these stage points), the lean update's own: they read only
    # what CGMRESBuilder has (the schedule, the model).
    stage_points_function = LeanCGMRESBuilder.stage_points_function
    geometry_slope_function = LeanCGMRESBuilder.geometry_slope_function

    # ------------------------------------------------------------------------
    @staticmethod
    def _fx_times(a_x, dx):
        """f_x dx for f = [x2, x3, a, u]."""
        return ca.vertcat(dx[2], dx[3], ca.dot(a_x, dx), 0)

    @staticmethod
    def _fx_transpose_times(a_x, v):
        """f_x' v."""
        return ca.vertcat(v[_ROW_A] * a_x[0], v[_ROW_A] * a_x[1], v[0] + v[_ROW_A] * a_x[2],
                          v[1] + v[_ROW_A] * a_x[3])

    def _build_rti_stage_functions(self):
        x, G = ca.SX.sym("x", NX), ca.SX.sym("G", self.NG)
        u, dtau = ca.SX.sym("u"), ca.SX.sym("dtau")
        f = self.model.dynamics(x, u, G, self._p)
        check_rolling_dynamics(f, x, u, "RTI update")
        a_z = ca.gradient(f[_ROW_A], ca.vertcat(x, u))  # one reverse sweep: (a_x, a_u)
        outs = ca.cse([x + dtau * f, x, a_z])
        if self.geometry_input:  # p as the last input, bound to the update's "p" symbol
            self.rti_forward = _BoundP(ca.Function("rti_forward", [x, u, G, dtau, self._p], outs), self._p_mx)
        else:
            self.rti_forward = ca.Function("rti_forward", [x, u, G, dtau], outs)

        # backward stage: Riccati (P, p) and the costate lam of the true gradient
        Pv, p, lam = ca.SX.sym("P", NX * NX), ca.SX.sym("p", NX), ca.SX.sym("lam", NX)
        az = ca.SX.sym("a_z", NX + 1)
        weights = ca.SX.sym("weights", 7)
        q, r = weights[0:4], weights[4]
        a_x, a_u = az[:NX], az[NX]
        P = ca.reshape(Pv, NX, NX)
        b = ca.vertcat(0, 0, a_u, 1)                    # f_u; B = dtau b
        A = ca.SX.eye(NX) + dtau * ca.vertcat(ca.horzcat(0, 0, 1, 0), ca.horzcat(0, 0, 0, 1),
                                              a_x.T, ca.SX.zeros(1, NX))
        Pb = P @ b
        g = A.T @ Pb                                    # H_ux' / dtau = A' P b
        den = 2 * r + dtau * ca.dot(b, Pb)              # H_uu / dtau
        hu = 2 * r * u + ca.dot(b, p)                   # h_u / dtau
        err = x - self._reference_state(G[self.model.g_psi0_ref])
        qv = 2 * q * err                                # gradient of L in x
        P_prev = ca.diag(2 * dtau * q) + A.T @ P @ A - dtau * (g @ g.T) / den
        P_prev = 0.5 * (P_prev + P_prev.T)              # keep it symmetric against round-off
        p_prev = dtau * qv + A.T @ p - dtau * g * hu / den
        lam_prev = self._fx_transpose_times(a_x, lam) * dtau + lam + dtau * qv
        F = 2 * r * u + ca.dot(b, lam)                  # dJ/du_i / dtau, lam = lam_{i+1}
        self.rti_backward = ca.Function(
            "rti_backward", [Pv, p, lam, x, u, G, az, dtau, weights],
            ca.cse([ca.vec(P_prev), p_prev, lam_prev, -g / den, -hu / den, F]))

        # forward pass of the step
        dx, K, k = ca.SX.sym("dx", NX), ca.SX.sym("K", NX), ca.SX.sym("k")
        du = ca.dot(K, dx) + k
        dx_next = dx + dtau * (self._fx_times(a_x, dx) + ca.vertcat(0, 0, a_u, 1) * du)
        self.rti_step = ca.Function("rti_step", [dx, K, k, az, dtau], ca.cse([dx_next, du]))

    # ------------------------------------------------------------------------
    def _iteration(self, U, x, t, par, terminal, geometry=None):
        """One Gauss-Newton step at (U, x, t): (dU, F at U, s_h, G, dtau, T rate / N).
        geometry: the tabulated [G; dG/ds] at the stage points (geometry_input)."""
        N, NG = self.N, self.NG
        weights = self._weights(par)
        s, _, dtau, ddtau, s_N, _ = self._stage_schedule(t, par, terminal=True)
        if geometry is None:  # [G; dG/ds] at the stages and at t + T
            GT = self.table.map(N + 1)(ca.horzcat(s, s_N))
        else:
            GT = geometry
        G = GT[:NG, :N]
        psi_T = GT[self.model.g_psi0_ref, N]
        W = ca.reshape(U, 1, N)
        X_next, X, AZ = self.rti_forward.mapaccum("rti_forward_sweep", N)(x, W, G, dtau)
        P, _ = self._terminal_matrices(par, terminal)
        e_N = X_next[:, N - 1] - self._reference_state(psi_T)
        rev = list(range(N - 1, -1, -1))
        _, _, _, K_rev, k_rev, F_rev = self.rti_backward.mapaccum("rti_backward_sweep", N, 3, {})(
            ca.vec(P), P @ e_N, P @ e_N, X[:, rev], W[:, rev], G[:, rev], AZ[:, rev], dtau, weights)
        _, dU = self.rti_step.mapaccum("rti_step_sweep", N)(
            ca.MX.zeros(NX), K_rev[:, rev], k_rev[:, rev], AZ, dtau)
        return ca.vec(dU), ca.vec(F_rev[:, rev]), s, G, dtau, ddtau

    def _next_rate(self, U, U_prev, elapsed, dtau, ddtau):
        N = self.N
        if self.warm_start == "hold":
            return ca.MX.zeros(N)
        if self.warm_start == "extrapolate":
            return ca.if_else(elapsed > 0, (U - U_prev) / ca.fmax(elapsed, 1e-300), ca.MX.zeros(N))
        if N == 1:
            return ca.MX.zeros(N)
        slope = (U[1:] - U[:-1]) / ca.fmax(dtau, 1e-300)
        slope = ca.vertcat(slope, slope[N - 2])            # last stage: the last slope continued
        index = ca.DM(list(range(N)))
        return ca.if_else(dtau > 0, slope * (1 + index * ddtau), ca.MX.zeros(N))

    def step_function(self) -> ca.Function:
        """(U, x, t, params, terminal) -> (dU, F): the Gauss-Newton step at U and
        the gradient dJ/dU / dtau there (tabulated geometry), for tests."""
        if self.geometry_input:
            raise ValueError("step_function needs the compiled-in table (geometry_input=False)")
        U, x, t, par, terminal = self._plain_symbols()
        dU, F, *_ = self._iteration(U, x, t, par, terminal)
        return ca.Function("rti_step_at", [U, x, t, par, terminal], [dU, F],
                           ["U", "x", "t", "params", "terminal"], ["dU", "F"])

    def update_function(self) -> ca.Function:
        """Same signature and outputs as CGMRESBuilder.update_function(),
        with the meanings of the module docstring."""
        U_prev, Udot_prev, x, t, elapsed, par, terminal = self._symbols()
        geometry = ca.MX.sym("geometry", 2 * self.NG, self.N + 1) if self.geometry_input else None
        U_warm = U_prev + elapsed * Udot_prev
        dU, F, s, G, dtau, ddtau = self._iteration(U_warm, x, t, par, terminal, geometry)
        U = U_warm + dU
        Udot = self._next_rate(U, U_prev, elapsed, dtau, ddtau)
        outs = [U, Udot, U[0], ca.norm_2(F), ca.norm_2(dU), s[0], G[self.model.g_psi0_ref, 0]]
        inputs = [U_prev, Udot_prev, x, t, elapsed, par, terminal]
        if geometry is not None:  # (..., p, geometry), as LeanCGMRESBuilder(geometry_input=True)
            return ca.Function("cg_update", [*inputs, self._p_mx, geometry], outs,
                               [*UPDATE_INPUTS, "p", "geometry"], list(UPDATE_OUTPUTS))
        return self._function("cg_update", inputs, outs, UPDATE_INPUTS, UPDATE_OUTPUTS)
