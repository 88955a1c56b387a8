"""NMPC by C/GMRES (Ohtsuka 2004) as CasADi functions, ready for code generation.

Optimal control problem at time t (paper eqs. 33-37), horizon T(t), N steps
of length dtau = T/N, forward Euler prediction, and a terminal cost:

    x_0 = x(t),  x_{i+1} = x_i + dtau f(x_i, u_i, G_i),   G_i = geometry(s_h(t + i dtau))
    J   = sum_i dtau L_i + w_T e_N' S_T e_N,   L_i = (x_i - x_d,i)' Q (x_i - x_d,i) + r u_i^2

with e_N = x_N - x_d(t + T) and S_T = S(t + T) the NSLQC's Riccati solution
for the same Q and r, i.e. the LQ cost-to-go of the rest of the schedule
(w_T = settings.terminal_weight; 0 gives the paper's eq. 33 without a
terminal cost).  Why: without it the problem over a short horizon cannot see
the passive joint (u acts on theta through psi0, a fourth-order chain), so
the zero-horizon start, where T grows from 0 over ~1/alpha, lets theta run
away from any start that is not the equilibrium (see the README).  S_T and
dS_T/dt come from the caller (input ``terminal``), computed from the spline
of the Riccati solution: no recompilation when weights or schedule change.

Stationarity of the discretised problem: with H_i = L_i + lam_{i+1}' f_i,
lam_N = P e_N (P = 2 w_T S_T), lam_i = lam_{i+1} + dtau dH_i/dx, the residual
is F_i(U, x, t) = dH_i/du, which equals dJ/du_i / dtau.  C/GMRES keeps F = 0
along time by solving dF/dt = -zeta F for U-dot every update:

    F_U Udot = -zeta F - F_x xdot - F_t,

matrix-free by GMRES with kmax iterations, warm-started from the previous
U-dot, and U is advanced by the sampling step.

The horizon starts from zero at ``horizon_start`` (t_start, or a later
(re)start): with T = 0 every stage sits at (x, t), lam_i = lam_N = P e_0 for
all i, and the stationarity conditions decouple into one scalar equation
per stage whose solution is explicit (see zero_horizon_solution): the
zero-horizon start of C/GMRES, exact for any state.  Without a terminal
cost that solution is U = 0 (initial_guess).

Input bound |u| <= u_max (optional): the dummy-input method of the C/GMRES
literature.  Per stage the unknowns are (u, v, mu), the equality constraint
C = u^2 + v^2 - u_max^2 = 0 is adjoined with multiplier mu, and the dummy v
gets a small linear penalty -r_v v so that it stays away from 0 (where the
constraint's Jacobian is singular); F_i = (dH/du, dH/dv, C).

Two ways to get the directional derivatives (settings.derivative):
* "exact": during the one nominal backward sweep each stage also returns its
  Jacobian f_z and Hessian H_zz (z = x, w), by CasADi AD.  F_U v is then a
  linear forward/backward recursion with these small matrices, a few hundred
  flops per stage, so a GMRES iteration costs almost nothing compared with a
  model evaluation; F_x xdot + F_t comes from forward-mode tangents carried
  through the same two sweeps (the time enters through G_i(t), dtau(t) and
  the reference).
* "difference": Ohtsuka's forward differences, F_U v ~ (F(U + h v, x + h xdot,
  t + h) - F(U, x + h xdot, t + h)) / h, i.e. one nonlinear F evaluation per
  GMRES iteration plus three per update.

In both, everything that depends on time only (geometry and reference per
stage) is computed once per update (twice, at t and t + h, for the
difference variant).  The model parameter vector p is either a
compile-time constant (CasADi then folds every p-only subexpression, about
half of the geometry's operations, into numbers) or, with ``runtime_p``
(what RollingController and the C core controller/core/c/rolling_core.c use, so
both run the same generated arithmetic and p changes need no compiler), the
update's last input "p".
"""
from __future__ import annotations

import math

import casadi as ca
import numpy as np

from .gmres import CASADI_OPS, gmres_fixed
from ..model_functions import ModelFunctions
from ..schedule import symbolic_horizon, symbolic_s_h, symbolic_s_h_rate
from ..settings import RUNTIME_PARAMETER_NAMES

__all__ = ["CGMRESBuilder", "UPDATE_INPUTS", "UPDATE_OUTPUTS", "NTERMINAL", "initial_guess",
           "zero_horizon_solution", "terminal_vector"]

NX = 4
_PAR = {name: i for i, name in enumerate(RUNTIME_PARAMETER_NAMES)}
NPAR = len(RUNTIME_PARAMETER_NAMES)
# Terminal data per update: S(t + T) and its total time derivative
# d/dt S(t + T(t)), each 4 x 4 in column-major order.
NTERMINAL = 2 * NX * NX

# Signature of the update function (one call per controller step).
UPDATE_INPUTS = ("U_prev", "Udot_prev", "x", "t", "elapsed", "params", "terminal")
UPDATE_OUTPUTS = ("U", "Udot", "u", "residual", "gmres_residual", "s_h", "psi0_ref")


def initial_guess(n_horizon: int, u_max: float, dummy_weight: float) -> np.ndarray:
    """Exact solution of F = 0 for a zero-length horizon: u = 0, and for the
    bounded variant v = u_max (the dummy takes the whole slack) with
    mu = r_v / (2 v) so that dH/dv = -r_v + 2 mu v = 0."""
    if u_max > 0:
        stage = [0.0, u_max, dummy_weight / (2.0 * u_max)]
    else:
        stage = [0.0]
    return np.tile(np.array(stage, dtype=float), int(n_horizon))


def terminal_vector(S_T, dS_T=None) -> np.ndarray:
    """The update's ``terminal`` input from S(t + T) and d/dt S(t + T(t))."""
    S_T = np.asarray(S_T, dtype=float).reshape(NX, NX)
    dS_T = np.zeros((NX, NX)) if dS_T is None else np.asarray(dS_T, dtype=float).reshape(NX, NX)
    return np.concatenate([S_T.reshape(-1, order="F"), dS_T.reshape(-1, order="F")])


def zero_horizon_solution(n_horizon: int, u_max: float, dummy_weight: float, r: float,
                          costate_input: float) -> np.ndarray:
    """Exact solution of F = 0 for a zero-length horizon with a terminal cost.

    With T = 0 each stage's conditions read 2 r u + g = 0 (unbounded), or
    2 r u + g + 2 mu u = 0, -r_v + 2 mu v = 0, u^2 + v^2 = u_max^2 (dummy
    input), where g = lam_N' f_u(x, G(t)) (``costate_input``) is the same for
    all stages.  Unbounded: u = -g / (2 r), the LQ law with the terminal
    weight's S.  Bounded: mu = r_v / (2 v) and u (2 r + r_v / sqrt(u_max^2 -
    u^2)) = -g, whose left side increases monotonically from -inf to +inf on
    (-u_max, u_max): the unique root by safeguarded Newton (bisection steps
    whenever Newton leaves the bracket).  g = 0 gives initial_guess."""
    g = float(costate_input)
    if not math.isfinite(g):
        raise ValueError(f"costate_input must be finite, got {g}")
    if u_max <= 0:
        return np.full(int(n_horizon), -g / (2.0 * r))
    rv = float(dummy_weight)

    def residual(u):
        return u * (2.0 * r + rv / math.sqrt(u_max * u_max - u * u)) + g

    lo, hi = -u_max, u_max
    u = min(max(-g / (2.0 * r + rv / u_max), 0.999 * lo), 0.999 * hi)  # unbounded-like guess
    for _ in range(200):
        value = residual(u)
        if value > 0:
            hi = u
        else:
            lo = u
        v2 = u_max * u_max - u * u
        slope = 2.0 * r + rv / math.sqrt(v2) + rv * u * u / v2 ** 1.5
        nxt = u - value / slope
        if not (lo < nxt < hi):
            nxt = 0.5 * (lo + hi)
        if abs(nxt - u) <= 1e-15 * u_max:
            u = nxt
            break
        u = nxt
    v = math.sqrt(u_max * u_max - u * u)
    return np.tile(np.array([u, v, rv / (2.0 * v)], dtype=float), int(n_horizon))


class CGMRESBuilder:
    """Builds the C/GMRES CasADi functions for one model and one structure
    (n_horizon, kmax, bounded or not, derivative method).  Every numeric
    setting (weights, horizon, zeta, schedule, u_max) stays a run-time input."""

    def __init__(self, model: ModelFunctions, n_horizon: int, kmax: int,
                 bounded: bool = False, derivative: str = "exact", runtime_p: bool = False):
        if derivative not in ("exact", "difference"):
            raise ValueError(f"derivative must be 'exact' or 'difference', got {derivative!r}")
        self.model = model
        self.N = int(n_horizon)
        self.kmax = int(kmax)
        self.bounded = bool(bounded)
        self.derivative = derivative
        self.nw = 3 if self.bounded else 1
        self.nU = self.nw * self.N
        self.NG = model.n_geometry
        # runtime_p: the robot parameter vector is the update's last input "p"
        # (the native controller FMU, robot parameters without a compiler);
        # otherwise model.p is folded in as a constant (fewer operations).
        self.runtime_p = bool(runtime_p)
        self.NP = int(np.asarray(model.p).size)
        self._p = ca.SX.sym("p", self.NP) if self.runtime_p else ca.DM(model.p)
        self._p_mx = ca.MX.sym("p", self.NP) if self.runtime_p else None
        self._build_stage_functions()

    # ------------------------------------------------------------------------
    # per-stage SX functions
    # ------------------------------------------------------------------------
    def _hamiltonian(self, x, w, lam, G, weights):
        q, r, u_max, r_dummy = weights[0:4], weights[4], weights[5], weights[6]
        u = w[0]
        x_ref = ca.vertcat(0, G[self.model.g_psi0_ref], 0, 0)
        err = x - x_ref
        L = ca.dot(q, err * err) + r * u * u
        f = self.model.dynamics(x, u, G, self._p)
        H = L + ca.dot(lam, f)
        if self.bounded:
            v, mu = w[1], w[2]
            H = H - r_dummy * v + mu * (u * u + v * v - u_max * u_max)
        return H, f, L

    def _build_stage_functions(self):
        nw, NG = self.nw, self.NG
        x, dx = ca.SX.sym("x", NX), ca.SX.sym("dx", NX)
        lam, dlam = ca.SX.sym("lam", NX), ca.SX.sym("dlam", NX)
        w = ca.SX.sym("w", nw)
        G, dG = ca.SX.sym("G", NG), ca.SX.sym("dG", NG)
        s, ds = ca.SX.sym("s_h"), ca.SX.sym("ds_h")
        dtau, ddtau = ca.SX.sym("dtau"), ca.SX.sym("ddtau")
        weights = ca.SX.sym("weights", 7)  # q(4), r, u_max, dummy_weight
        self._weights_index = [_PAR[n] for n in
                               ("q_theta", "q_psi0", "q_dtheta", "q_dpsi0", "r", "u_max", "dummy_weight")]

        def fn(name, ins, outs):
            if self.runtime_p:  # p as the last input, bound to the update's "p" symbol
                return _BoundP(ca.Function(name, [*ins, self._p], ca.cse([ca.SX(o) for o in outs])),
                               self._p_mx)
            return ca.Function(name, ins, ca.cse([ca.SX(o) for o in outs]))

        # geometry and its time tangent dG = dG/ds_h * ds_h/dt along the stage time
        G_s = self.model.geometry(s, self._p)
        self.geometry_stage = fn("cg_geometry", [s, ds], [G_s, ca.jtimes(G_s, s, ds)])
        self.geometry_plain = fn("cg_geometry_plain", [s], [G_s])
        # psi0_d at the end of the horizon and its time tangent (only the part of
        # the geometry it needs)
        psi_s = G_s[self.model.g_psi0_ref]
        self.terminal_reference = fn("cg_terminal_reference", [s, ds], [psi_s, ca.jtimes(psi_s, s, ds)])

        f = self.model.dynamics(x, w[0], G, self._p)
        self.dynamics_stage = fn("cg_dynamics", [x, w, G], [f])

        # plain sweeps (residual F; the difference variant and the tests)
        self.forward_plain = fn("cg_forward", [x, w, G, dtau], [x + dtau * f, x])
        H, _, L = self._hamiltonian(x, w, lam, G, weights)
        z = ca.vertcat(x, w)
        Hz = ca.gradient(H, z)
        self.backward_plain = fn("cg_backward", [lam, x, w, G, dtau, weights],
                                 [lam + dtau * Hz[:NX], Hz[NX:]])
        # discretised stage cost (+ adjoined constraint), for optimality checks
        L_aug = L
        if self.bounded:
            L_aug = L - weights[6] * w[1] + w[2] * (w[0] ** 2 + w[1] ** 2 - weights[5] ** 2)
        self.stage_cost = fn("cg_stage_cost", [x, w, G, weights], [L_aug])

        if self.derivative != "exact":
            return
        # forward sweep with the time tangent: d/dt x_{i+1} = d/dt x_i
        #   + ddtau f + dtau (f_x dx + f_G dG)   (U held fixed)
        df = ca.jtimes(f, ca.vertcat(x, G), ca.vertcat(dx, dG))
        self.forward_tangent = fn("cg_forward_t", [x, dx, w, G, dG, dtau, ddtau],
                                  [x + dtau * f, dx + ddtau * f + dtau * df, x, dx])
        # backward sweep: nominal costate and F, their time tangents, and the
        # stage data (f_z, H_zz) for the linear recursion F_U v.
        fz = ca.jacobian(f, z)
        Hzz = ca.hessian(H, z)[0]
        # dHz = H_zx dx + f_z' dlam + dHz/dG dG  (H is linear in lam: dHz/dlam = f_z')
        dHz = Hzz[:, :NX] @ dx + fz.T @ dlam + ca.jtimes(Hz, G, dG)
        self._fz_sparsity = fz.sparsity()
        self._Hzz_sparsity = Hzz.sparsity()
        self.n_stage_data = self._fz_sparsity.nnz() + self._Hzz_sparsity.nnz()
        self.backward_tangent = fn(
            "cg_backward_t", [lam, dlam, x, dx, w, G, dG, dtau, ddtau, weights],
            [lam + dtau * Hz[:NX], dlam + ddtau * Hz[:NX] + dtau * dHz[:NX],
             Hz[NX:], dHz[NX:], ca.vertcat(*fz.nonzeros(), *Hzz.nonzeros())])
        self.gmres_linear = self._linear_gmres_function()

    # ------------------------------------------------------------------------
    def _stage_matrices(self, D_column):
        n_fz = self._fz_sparsity.nnz()
        fz = ca.SX(self._fz_sparsity, D_column[:n_fz])
        Hzz = ca.SX(self._Hzz_sparsity, D_column[n_fz:])
        return fz, Hzz

    def _linear_gmres_function(self):
        """GMRES on F_U Udot = b with F_U v by the stage-matrix recursion:
        dx_0 = 0, dx_{i+1} = dx_i + dtau f_z,i [dx_i; v_i];
        dlam_N = P dx_N, dz_i = H_zz,i [dx_i; v_i] + f_z,i' dlam_{i+1},
        dF_i = dz_i[w], dlam_i = dlam_{i+1} + dtau dz_i[x]."""
        N, nw = self.N, self.nw
        D = ca.SX.sym("D", self.n_stage_data, N)
        F = ca.SX.sym("F", nw, N)
        dF = ca.SX.sym("dF_time", nw, N)
        guess = ca.SX.sym("Udot_guess", self.nU)
        dtau, zeta = ca.SX.sym("dtau"), ca.SX.sym("zeta")
        P = ca.SX.sym("P", NX, NX)  # terminal cost Hessian 2 w_T S_T
        mats = [self._stage_matrices(D[:, i]) for i in range(N)]

        def matvec(v):
            dx = ca.SX.zeros(NX)
            dz_in = []
            for i in range(N):
                zi = ca.vertcat(dx, v[i * nw:(i + 1) * nw])
                dz_in.append(zi)
                dx = dx + dtau * (mats[i][0] @ zi)
            dlam = P @ dx
            out = [None] * N
            for i in reversed(range(N)):
                dz = mats[i][1] @ dz_in[i] + mats[i][0].T @ dlam
                out[i] = dz[NX:]
                dlam = dlam + dtau * dz[:NX]
            return ca.vertcat(*out)

        b = -zeta * ca.vec(F) - ca.vec(dF)
        Udot, est = gmres_fixed(matvec, b, guess, self.kmax, CASADI_OPS)
        return ca.Function("cg_gmres", [D, F, dF, guess, dtau, zeta, P],
                           ca.cse([Udot, est]), ["D", "F", "dF_time", "Udot_guess", "dtau", "zeta", "P"],
                           ["Udot", "gmres_residual"])

    # ------------------------------------------------------------------------
    # time-only quantities of one update (MX)
    # ------------------------------------------------------------------------
    def _stage_schedule(self, t, par, terminal=False):
        """Stage times' s_h and d s_h/dt, plus dtau and d dtau/dt, at time t
        (terminal: also s_h and its rate at the end t + T of the horizon)."""
        N = self.N
        T, T_rate = symbolic_horizon(t, par[_PAR["horizon_start"]], par[_PAR["horizon"]], par[_PAR["alpha"]])
        dtau, ddtau = T / N, T_rate / N
        sched = [par[_PAR[n]] for n in ("t_start", "t_end", "s_h_start", "s_h_end")]
        n_points = N + 1 if terminal else N
        idx = ca.DM(list(range(n_points))).T
        t_stage = t + idx * dtau
        s = symbolic_s_h(t_stage, *sched)
        ds = symbolic_s_h_rate(t_stage, *sched) * (1 + idx * ddtau)
        if terminal:
            return s[:, :N], ds[:, :N], dtau, ddtau, s[:, N], ds[:, N]
        return s, ds, dtau, ddtau

    @staticmethod
    def _terminal_matrices(par, terminal):
        """(P, dP/dt) = 2 w_T (S_T, d/dt S_T) from the ``terminal`` input."""
        scale = 2 * par[_PAR["terminal_weight"]]
        S_T = ca.reshape(terminal[:NX * NX], NX, NX)
        dS_T = ca.reshape(terminal[NX * NX:], NX, NX)
        return scale * S_T, scale * dS_T

    @staticmethod
    def _reference_state(psi):
        return ca.vertcat(0, psi, 0, 0)

    def _weights(self, par):
        return ca.vertcat(*[par[i] for i in self._weights_index])

    def _residual(self, U, x, G, dtau, weights, P, psi_T):
        """F(U, x, t) for given stage geometry G (NG x N), terminal cost
        Hessian P and terminal reference psi0_d(t + T)."""
        N = self.N
        W = ca.reshape(U, self.nw, N)
        X_next, X = self.forward_plain.mapaccum(N)(x, W, G, dtau)
        lam_N = P @ (X_next[:, N - 1] - self._reference_state(psi_T))
        rev = list(range(N - 1, -1, -1))
        _, F_rev = self.backward_plain.mapaccum(N)(lam_N, X[:, rev], W[:, rev], G[:, rev],
                                                    dtau, weights)
        return ca.vec(F_rev[:, rev])

    def _symbols(self):
        return (ca.MX.sym("U_prev", self.nU), ca.MX.sym("Udot_prev", self.nU), ca.MX.sym("x", NX),
                ca.MX.sym("t"), ca.MX.sym("elapsed"), ca.MX.sym("params", NPAR),
                ca.MX.sym("terminal", NTERMINAL))

    def _function(self, name, inputs, outputs, input_names, output_names):
        """The public function; with runtime_p, "p" is appended as last input."""
        if self.runtime_p:
            inputs, input_names = [*inputs, self._p_mx], [*input_names, "p"]
        return ca.Function(name, inputs, outputs, list(input_names), list(output_names))

    def _outputs(self, U, Udot, residual_norm, gres, s, G, par):
        u = U[0]
        if self.bounded:
            # the dummy-input constraint holds only to the continuation's accuracy
            u_max = par[_PAR["u_max"]]
            u = ca.fmin(ca.fmax(u, -u_max), u_max)
        return [U, Udot, u, residual_norm, gres, s[0], G[self.model.g_psi0_ref, 0]]

    # ------------------------------------------------------------------------
    # public functions
    # ------------------------------------------------------------------------
    def _plain_symbols(self):
        return (ca.MX.sym("U", self.nU), ca.MX.sym("x", NX), ca.MX.sym("t"), ca.MX.sym("params", NPAR),
                ca.MX.sym("terminal", NTERMINAL))

    def residual_function(self) -> ca.Function:
        """F(U, x, t, params, terminal) -> F (nU), the C/GMRES optimality residual."""
        U, x, t, par, terminal = self._plain_symbols()
        s, _, dtau, _, s_N, _ = self._stage_schedule(t, par, terminal=True)
        G = self.geometry_plain.map(self.N)(s)
        P, _ = self._terminal_matrices(par, terminal)
        psi_T = self.terminal_reference(s_N, 0)[0]
        return self._function("cg_residual", [U, x, t, par, terminal],
                              [self._residual(U, x, G, dtau, self._weights(par), P, psi_T)],
                              ["U", "x", "t", "params", "terminal"], ["F"])

    def cost_function(self) -> ca.Function:
        """Discretised cost sum_i dtau L_i (with the adjoined bound for the
        bounded variant) + w_T e_N' S_T e_N: dJ/dU / dtau must equal F."""
        N = self.N
        U, x, t, par, terminal = self._plain_symbols()
        s, _, dtau, _, s_N, _ = self._stage_schedule(t, par, terminal=True)
        G = self.geometry_plain.map(N)(s)
        W = ca.reshape(U, self.nw, N)
        X_next, X = self.forward_plain.mapaccum(N)(x, W, G, dtau)
        costs = self.stage_cost.map(N)(X, W, G, self._weights(par))
        P, _ = self._terminal_matrices(par, terminal)
        e_N = X_next[:, N - 1] - self._reference_state(self.terminal_reference(s_N, 0)[0])
        J = dtau * ca.sum2(costs) + 0.5 * ca.dot(e_N, P @ e_N)
        return self._function("cg_cost", [U, x, t, par, terminal], [J],
                              ["U", "x", "t", "params", "terminal"], ["J"])

    def update_function(self) -> ca.Function:
        """One C/GMRES update: advance U by the elapsed time, solve for U-dot.

        (U_prev, Udot_prev, x, t, elapsed, params, terminal) ->
        (U, Udot, u = U[0], |F(U, x, t)|, GMRES residual, s_h(t), psi0_d(s_h(t)))

        terminal: terminal_vector(S(t + T), d/dt S(t + T(t))) of the Riccati
        solution (ignored when params' terminal_weight is 0).
        """
        if self.derivative == "exact":
            return self._update_exact()
        return self._update_difference()

    def _update_exact(self) -> ca.Function:
        N = self.N
        U_prev, Udot_prev, x, t, elapsed, par, terminal = self._symbols()
        U = U_prev + elapsed * Udot_prev
        weights = self._weights(par)
        s, ds, dtau, ddtau, s_N, ds_N = self._stage_schedule(t, par, terminal=True)
        G, dG = self.geometry_stage.map(N)(s, ds)
        W = ca.reshape(U, self.nw, N)
        xdot = self.dynamics_stage(x, W[:, 0], G[:, 0])  # plant rate with the applied input
        X_next, dX_next, X, dX = self.forward_tangent.mapaccum("cg_forward_sweep", N, 2, {})(
            x, xdot, W, G, dG, dtau, ddtau)
        # terminal costate lam_N = P e_N and its time tangent
        P, dP = self._terminal_matrices(par, terminal)
        psi_T, dpsi_T = self.terminal_reference(s_N, ds_N)
        e_N = X_next[:, N - 1] - self._reference_state(psi_T)
        de_N = dX_next[:, N - 1] - self._reference_state(dpsi_T)
        rev = list(range(N - 1, -1, -1))
        _, _, F_rev, dF_rev, D_rev = self.backward_tangent.mapaccum("cg_backward_sweep", N, 2, {})(
            P @ e_N, dP @ e_N + P @ de_N, X[:, rev], dX[:, rev], W[:, rev], G[:, rev], dG[:, rev],
            dtau, ddtau, weights)
        F, dF, D = F_rev[:, rev], dF_rev[:, rev], D_rev[:, rev]
        Udot, gres = self.gmres_linear(D, F, dF, Udot_prev, dtau, par[_PAR["zeta"]], P)
        outs = self._outputs(U, Udot, ca.norm_2(ca.vec(F)), gres, s, G, par)
        return self._function("cg_update", [U_prev, Udot_prev, x, t, elapsed, par, terminal], outs,
                              UPDATE_INPUTS, UPDATE_OUTPUTS)

    def _update_difference(self) -> ca.Function:
        N = self.N
        U_prev, Udot_prev, x, t, elapsed, par, terminal = self._symbols()
        U = U_prev + elapsed * Udot_prev
        weights = self._weights(par)
        h, zeta = par[_PAR["fd_step"]], par[_PAR["zeta"]]
        s0, _, dtau0, _, s0_N, _ = self._stage_schedule(t, par, terminal=True)
        s1, _, dtau1, _, s1_N, _ = self._stage_schedule(t + h, par, terminal=True)
        geometry = self.geometry_plain.map(N)
        G0, G1 = geometry(s0), geometry(s1)
        P0, dP = self._terminal_matrices(par, terminal)
        P1 = P0 + h * dP
        psi0_T, psi1_T = self.terminal_reference(s0_N, 0)[0], self.terminal_reference(s1_N, 0)[0]
        W = ca.reshape(U, self.nw, N)
        xdot = self.dynamics_stage(x, W[:, 0], G0[:, 0])
        x1 = x + h * xdot
        F0 = self._residual(U, x, G0, dtau0, weights, P0, psi0_T)
        F1 = self._residual(U, x1, G1, dtau1, weights, P1, psi1_T)
        F2 = self._residual(U + h * Udot_prev, x1, G1, dtau1, weights, P1, psi1_T)
        # b = -zeta F0 - (F1 - F0)/h;  r0 = b - (F2 - F1)/h (Ohtsuka's saving)
        r0 = (1 / h - zeta) * F0 - F2 / h
        b = -zeta * F0 - (F1 - F0) / h

        def matvec(v):
            return (self._residual(U + h * v, x1, G1, dtau1, weights, P1, psi1_T) - F1) / h

        Udot, gres = gmres_fixed(matvec, b, Udot_prev, self.kmax, CASADI_OPS, r0=r0)
        outs = self._outputs(U, Udot, ca.norm_2(F0), gres, s0, G0, par)
        return self._function("cg_update", [U_prev, Udot_prev, x, t, elapsed, par, terminal], outs,
                              UPDATE_INPUTS, UPDATE_OUTPUTS)


class _BoundP:
    """A stage function whose last input p is bound to the update's p symbol:
    called, mapped and map-accumulated like the function without p."""

    def __init__(self, function: ca.Function, p: ca.MX):
        self.function, self.p = function, p

    def __call__(self, *args):
        return self.function(*args, self.p)

    def map(self, *args):
        mapped = self.function.map(*args)
        return lambda *inputs: mapped(*inputs, self.p)

    def mapaccum(self, *args):
        accumulated = self.function.mapaccum(*args)
        return lambda *inputs: accumulated(*inputs, self.p)
