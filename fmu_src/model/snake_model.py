"""Simplified passive-joint snake model (paper Sections 2-3), one source of truth.

Everything is a CasADi SX expression of the parameter vector ``p`` (ordered as
``PARAMETERS``), so the same graph feeds the generated C of the plant FMU, the
controllers and the analysis.  Only the passive joint index ``k`` is fixed when
the graph is built.  Conventions are those of ``shared/spec/MODEL.md``:

* backbone ``P(s)`` of the crawler gait: a grounded straight line, two
  semicircles of radius ``r_c`` (the lifted part), straight again;
* link frame ``L(s)``: identity on the grounded line, rotation-minimising along
  each arc (so continuous at the apex);
* head part = the ``k`` links ahead of the passive joint, rigid in the
  reference shape; tail part = a cart rolling sideways without slip;
* head orientation ``R_H = L(s_p) Rx(psi0) Rz(theta) Rx(-psi0)``.

The equation of motion ``m*thdd + h + p*u = tau_f`` is obtained from the
Lagrangian by automatic differentiation; nothing is hand-expanded.

Expressions are split into ``geometry(s_h, p) -> G`` (everything that depends
on the gait parameter only) and ``dynamics(x, u, G, p)`` (the lean per-stage
part), so an optimiser can evaluate the geometry once per time instant.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

__all__ = [
    "Parameter", "PARAMETERS", "PARAMETER_NAMES", "NP", "NX", "STATE_NAMES",
    "DEFAULT_K", "S_H_TOLERANCE", "FRICTION_SMOOTHING_VELOCITY",
    "default_parameter_vector", "parameter_vector", "symbolic_model",
    "SymbolicModel", "SnakeModel", "NG", "G_SLICES", "G_PSI0_REF",
]


@dataclass(frozen=True)
class Parameter:
    name: str
    default: float
    unit: str
    description: str


# Order = order of the parameter vector p of every CasADi function below.
PARAMETERS: tuple[Parameter, ...] = (
    Parameter("n_links", 37.0, "", "number of links of the robot"),
    Parameter("r0", 0.028, "m", "link radius"),
    Parameter("m0", 0.16, "kg", "link mass"),
    Parameter("l0", 0.07, "m", "link length"),
    Parameter("h_c", 0.25, "m", "crawler gait height"),
    Parameter("w_c", 0.2, "m", "crawler gait width"),
    Parameter("d_c", 0.2, "m", "crawler gait distance between circular arcs"),
    Parameter("g", 9.81, "m/s2", "gravitational acceleration"),
    Parameter("damping", 0.0, "N.m.s/rad", "viscous damping of the passive joint"),
    Parameter("friction", 0.0, "N.m", "Coulomb friction torque of the passive joint (smoothed)"),
)
PARAMETER_NAMES = tuple(par.name for par in PARAMETERS)
NP = len(PARAMETERS)
NX = 4
STATE_NAMES = ("theta", "psi0", "dtheta", "dpsi0")
DEFAULT_K = 5
# s_h may leave the valid interval by this much (rounding of schedules).
S_H_TOLERANCE = 1e-9
# Coulomb friction F*sign(w) is replaced by F*tanh(w/w_s): smooth, so variable
# step integrators do not chatter at w = 0; below w_s it acts as viscous damping.
FRICTION_SMOOTHING_VELOCITY = 1e-3  # rad/s


def default_parameter_vector() -> np.ndarray:
    return np.array([par.default for par in PARAMETERS], dtype=float)


def parameter_vector(**overrides: float) -> np.ndarray:
    """Default parameter vector with some entries replaced by name."""
    unknown = sorted(set(overrides) - set(PARAMETER_NAMES))
    if unknown:
        raise ValueError(f"unknown parameter(s) {unknown}; known: {list(PARAMETER_NAMES)}")
    p = default_parameter_vector()
    for name, value in overrides.items():
        p[PARAMETER_NAMES.index(name)] = float(value)
    return p


# ----------------------------------------------------------------------------
# small SX helpers
# ----------------------------------------------------------------------------

def _skew(v):
    return ca.vertcat(
        ca.horzcat(0, -v[2], v[1]),
        ca.horzcat(v[2], 0, -v[0]),
        ca.horzcat(-v[1], v[0], 0),
    )


def _rotation(axis, angle):
    """Rodrigues' formula; ``axis`` must be a unit vector."""
    K = _skew(axis)
    return ca.SX.eye(3) + ca.sin(angle) * K + (1 - ca.cos(angle)) * (K @ K)


def _vee(S):
    """Axial vector of a skew-symmetric matrix."""
    return ca.vertcat(S[2, 1], S[0, 2], S[1, 0])


def _function(name, inputs, outputs, input_names, output_names):
    """casadi.Function with common subexpressions eliminated (about a third fewer
    operations for the dynamics), since the same graph is code-generated to C."""
    return ca.Function(name, inputs, ca.cse([ca.SX(o) for o in outputs]),
                       input_names, output_names)


def _wrap(angle):
    """Angle wrapped into (-pi, pi]."""
    return ca.atan2(ca.sin(angle), ca.cos(angle))


# Index layout of the geometry vector G (depends on s_h and p only).
_G_FIELDS = (
    ("c_L", 3),    # head COM in the frame L(s_p), relative to P(s_p)
    ("I_L", 6),    # head inertia about its COM in L(s_p): xx yy zz xy xz yz
    ("w", 3),      # world up axis Z expressed in L(s_p)
    ("v", 3),      # world lateral axis Y expressed in L(s_p)
    ("P_z", 1),    # height of the passive joint point P(s_p)
    ("psi0_d", 1), # equilibrium roll angle psi0_d(s_h)
)


def _g_slices():
    out, start = {}, 0
    for name, size in _G_FIELDS:
        out[name] = slice(start, start + size)
        start += size
    return out, start


G_SLICES, NG = _g_slices()
G_PSI0_REF = G_SLICES["psi0_d"].start


class _Gait:
    """Crawler-gait backbone P(s) and link frame L(s) (MODEL.md), symbolic in p."""

    def __init__(self, h_c, w_c):
        self.r_c = 0.5 * ca.sqrt(h_c**2 + (w_c / 2) ** 2)
        X = ca.DM([1, 0, 0])
        self.P0 = ca.vertcat(0, -w_c / 2, 0)
        self.apex = ca.vertcat(0, 0, h_c)
        self.P2 = ca.vertcat(0, w_c / 2, 0)
        # arc 1: tangent +X at P0, plane span{X, A-P0}; its normal makes
        # n1 x X point from P0 towards the apex.
        d1 = self.apex - self.P0
        self.n1 = ca.cross(X, d1) / ca.norm_2(d1)
        self.C1 = 0.5 * (self.P0 + self.apex)
        # arc 2: tangent -X at the apex, plane span{X, P2-A}.
        d2 = self.P2 - self.apex
        self.n2 = ca.cross(-X, d2) / ca.norm_2(d2)
        self.C2 = 0.5 * (self.apex + self.P2)
        self.L_apex = _rotation(self.n1, ca.pi)
        self.lifted_length = 2 * ca.pi * self.r_c

    def point_and_frame(self, s):
        """P(s) (3-vector) and L(s) (3x3, columns tangent/lateral/up)."""
        r_c = self.r_c
        X = ca.DM([1, 0, 0])
        # each piece evaluated with its own argument clamped to its domain, so
        # if_else never blends values computed outside a piece's validity.
        s1 = ca.fmin(ca.fmax(s, 0), ca.pi * r_c)
        s2 = ca.fmin(ca.fmax(s - ca.pi * r_c, 0), ca.pi * r_c)
        R1 = _rotation(self.n1, s1 / r_c)
        R2 = _rotation(self.n2, s2 / r_c)
        P_line0 = self.P0 + s * X
        P_arc1 = self.C1 + R1 @ (self.P0 - self.C1)
        P_arc2 = self.C2 + R2 @ (self.apex - self.C2)
        L_end = R2 @ self.L_apex
        P_line2 = self.P2 + (s - self.lifted_length) * (L_end @ X)
        in_arc1 = s <= ca.pi * r_c
        in_arc2 = s <= self.lifted_length
        P = ca.if_else(s <= 0, P_line0,
                       ca.if_else(in_arc1, P_arc1, ca.if_else(in_arc2, P_arc2, P_line2)))
        L = ca.if_else(s <= 0, ca.SX.eye(3),
                       ca.if_else(in_arc1, R1, R2 @ self.L_apex))
        return P, L


class SymbolicModel:
    """The CasADi graph of the model for one passive joint index ``k``."""

    # layout of the geometry vector G, also reachable from an instance
    NG = NG
    G_SLICES = G_SLICES
    G_PSI0_REF = G_PSI0_REF

    def __init__(self, k: int = DEFAULT_K):
        if int(k) != k or k < 1:
            raise ValueError(f"k (passive joint index) must be a positive integer, got {k!r}")
        self.k = k = int(k)
        p = ca.SX.sym("p", NP)
        par = {name: p[i] for i, name in enumerate(PARAMETER_NAMES)}
        self._p = p
        gait = _Gait(par["h_c"], par["w_c"])
        s = ca.SX.sym("s")
        P_s, L_s = gait.point_and_frame(s)
        self.backbone = _function("backbone", [s, p], [P_s, L_s], ["s", "p"], ["P", "L"])
        self.r_c = ca.Function("r_c", [p], [gait.r_c])

        s_h = ca.SX.sym("s_h")
        s_lo = k * par["l0"]
        s_hi = gait.lifted_length
        self.s_h_range = _function("s_h_range", [p], [ca.vertcat(s_lo, s_hi)], ["p"], ["range"])

        m_H, c_L, I_L, P_z, w, v = self._head_part(gait, s_h, par)
        self.head_inertia = _function("head_inertia", [s_h, p], [m_H, c_L, I_L], ["s_h", "p"], ["m_H", "c_L", "I_L"])

        # -- equilibrium psi0_d(s_h): gravity exerts no torque about the passive
        # axis a = Rx(psi0) e_z at theta = 0:  dV/dtheta ~ w.(a x c_L) = a.(c_L x w)
        # = -sin(psi0) n_y + cos(psi0) n_z with n = c_L x w, i.e. (cos, sin) || (n_y, n_z).
        geom_raw = ca.Function("geom_raw", [s_h, p], [c_L, w])

        def normal_angle(sh):
            c_i, w_i = geom_raw(sh, p)
            n = ca.cross(c_i, w_i)
            return n[1], n[2]

        # Branch: psi0_d(k l0) = 0.  At s_p = 0 the normal is (., c_y, 0): its sign
        # picks which of the two solutions (pi apart) is the continuous branch.
        ny0, _ = normal_angle(s_lo)
        sigma = ca.sign(ny0) + (ny0 == 0)  # +1 or -1, never 0

        def oriented_angle(sh, around):
            ny, nz = normal_angle(sh)
            return around + _wrap(ca.atan2(sigma * nz, sigma * ny) - around)

        # Continuous branch without numeric unwrapping: the interval is cut into
        # segments at anchor points; each anchor angle is taken nearest to the
        # previous one, and s_h inside a segment nearest to its left anchor.
        # Continuous and exact as long as psi0_d moves less than pi per segment
        # (the paper's gait sweeps about 3 rad in total).
        n_segments = 3
        anchors_s = [s_lo + (s_hi - s_lo) * i / n_segments for i in range(n_segments)]
        anchors_psi = [ca.SX(0)]
        for s_a in anchors_s[1:]:
            anchors_psi.append(oriented_angle(s_a, anchors_psi[-1]))
        ny, nz = normal_angle(s_h)
        raw = ca.atan2(sigma * nz, sigma * ny)
        psi0_d = anchors_psi[0] + _wrap(raw - anchors_psi[0])
        for s_a, psi_a in zip(anchors_s[1:], anchors_psi[1:]):
            psi0_d = ca.if_else(s_h >= s_a, psi_a + _wrap(raw - psi_a), psi0_d)
        self.psi0_ref = _function("psi0_ref", [s_h, p], [psi0_d], ["s_h", "p"], ["psi0_ref"])

        G = ca.vertcat(c_L, I_L, w, v, P_z, psi0_d)
        assert G.numel() == NG
        self.geometry = _function("geometry", [s_h, p], [G], ["s_h", "p"], ["G"])

        # -- dynamics from the Lagrangian ---------------------------------------
        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u")
        Gs = ca.SX.sym("G", NG)
        eom, energy, head_z, lagr = self._lagrangian_eom(x, Gs, par)
        m_c, h_c, p_c = eom
        theta_dot = x[2]
        tau_f = -par["damping"] * theta_dot - par["friction"] * ca.tanh(
            theta_dot / FRICTION_SMOOTHING_VELOCITY)
        theta_ddot = (tau_f - h_c - p_c * u) / m_c
        xdot = ca.vertcat(x[2], x[3], theta_ddot, u)
        self.dynamics = _function("dynamics", [x, u, Gs, p], [xdot],
                                    ["x", "u", "G", "p"], ["xdot"])
        self.eom_from_geometry = ca.Function("eom_G", [x, Gs, p], [m_c, h_c, p_c])

        G_sh = self.geometry(s_h, p)
        ode = self.dynamics(x, u, G_sh, p)
        self.ode = _function("ode", [x, u, s_h, p], [ode], ["x", "u", "s_h", "p"], ["xdot"])
        m_e, h_e, p_e = self.eom_from_geometry(x, G_sh, p)
        self.eom = _function("eom", [x, s_h, p], [m_e, h_e, p_e],
                               ["x", "s_h", "p"], ["m", "h", "p_coef"])
        E_sh = ca.substitute(energy, Gs, G_sh)
        z_sh = ca.substitute(head_z, Gs, G_sh)
        self.energy = _function("energy", [x, s_h, p], [E_sh], ["x", "s_h", "p"], ["E"])
        self.head_z = _function("head_z", [x, s_h, p], [z_sh], ["x", "s_h", "p"], ["head_z"])
        self.lagrangian = ca.Function("lagrangian", [x, s_h, p], [ca.substitute(lagr, Gs, G_sh)])
        self.outputs = _function("outputs", [x, u, s_h, p],
                                   [ca.vertcat(G_sh[G_PSI0_REF], z_sh)],
                                   ["x", "u", "s_h", "p"], ["y"])

        # -- linearisation at the equilibrium x = [0, psi0_d, 0, 0], u = 0 ------
        x_eq = ca.vertcat(0, psi0_d, 0, 0)
        A_sym = ca.jacobian(ode, x)
        B_sym = ca.jacobian(ode, u)
        A_eq = ca.substitute(ca.substitute(A_sym, u, 0), x, x_eq)
        B_eq = ca.substitute(ca.substitute(B_sym, u, 0), x, x_eq)
        self.linearize = _function("linearize", [s_h, p], [A_eq, B_eq],
                                     ["s_h", "p"], ["A", "B"])

        # -- Silverman-Meadows controllability matrix along s_h(t) with rate
        # s_h_rate:  p_0 = B,  p_{j+1} = -A p_j + d/dt p_j,  d/dt = s_h_rate d/ds_h
        s_rate = ca.SX.sym("s_h_rate")
        cols = [B_eq]
        for _ in range(NX - 1):
            prev = cols[-1]
            cols.append(-A_eq @ prev + ca.jacobian(prev, s_h) * s_rate)
        self.controllability = _function("controllability", [s_h, s_rate, p], [ca.horzcat(*cols)],
            ["s_h", "s_h_rate", "p"], ["Q_C"])

        # -- validity of the parameters ----------------------------------------
        checks = [
            (par["l0"] > 0, "l0 (link length) must be > 0"),
            (par["r0"] > 0, "r0 (link radius) must be > 0"),
            (par["m0"] > 0, "m0 (link mass) must be > 0"),
            (par["h_c"] > 0, "h_c (gait height) must be > 0"),
            (par["w_c"] >= 0, "w_c (gait width) must be >= 0"),
            (par["d_c"] >= 0, "d_c (gait arc distance) must be >= 0"),
            (par["n_links"] > k, f"n_links must be > k = {k} (the passive joint index)"),
            (s_lo < s_hi, f"k*l0 must be < 2*pi*r_c (the lifted length) so that the "
                          f"passive joint k = {k} can be in the lifted part; reduce l0 or "
                          f"increase h_c/w_c"),
            (par["damping"] >= 0, "damping must be >= 0"),
            (par["friction"] >= 0, "friction must be >= 0"),
        ]
        # NaN compares false, so a NaN parameter fails its check; the finiteness
        # checks catch +-inf (and parameters without another check, like g).
        for i, name in enumerate(PARAMETER_NAMES):
            checks.append((ca.fabs(p[i]) < ca.inf, f"{name} must be finite"))
        self.CONSTRAINT_MESSAGES = tuple(msg for _, msg in checks)
        self.constraints = _function("constraints", [p], [ca.vertcat(*[c for c, _ in checks])], ["p"], ["ok"])

    # ------------------------------------------------------------------------
    def _head_part(self, gait: _Gait, s_h, par):
        """Head mass, COM and inertia in L(s_p), plus frame data, for head position s_h."""
        k, l0, m0, r0 = self.k, par["l0"], par["m0"], par["r0"]
        s_p = s_h - k * l0
        joints = [gait.point_and_frame(s_p + j * l0)[0] for j in range(k + 1)]
        P_p, L_p = gait.point_and_frame(s_p)
        m_H = k * m0
        mids = [0.5 * (joints[j] + joints[j + 1]) for j in range(k)]
        c = sum(mids[1:], mids[0]) / k
        I_axial = 0.5 * m0 * r0**2
        I_across = m0 * (3 * r0**2 + l0**2) / 12
        I3 = ca.SX.eye(3)
        inertia = ca.SX.zeros(3, 3)
        for j in range(k):
            chord = joints[j + 1] - joints[j]
            a = chord / ca.norm_2(chord)
            aa = a @ a.T
            d = mids[j] - c
            inertia += I_across * (I3 - aa) + I_axial * aa + m0 * ((d.T @ d) * I3 - d @ d.T)
        c_L = L_p.T @ (c - P_p)
        I_Lm = L_p.T @ inertia @ L_p
        I_L = ca.vertcat(I_Lm[0, 0], I_Lm[1, 1], I_Lm[2, 2], I_Lm[0, 1], I_Lm[0, 2], I_Lm[1, 2])
        w = L_p.T @ ca.DM([0, 0, 1])
        v = L_p.T @ ca.DM([0, 1, 0])
        return m_H, c_L, I_L, P_p[2], w, v

    def _lagrangian_eom(self, x, G, par):
        """theta row of the Euler-Lagrange equations, by AD of the Lagrangian.

        Velocities are expressed in the frame L(s_p) (orthonormal, constant
        because s_h is quasi-static), which keeps the graph small.
        """
        k = self.k
        q, qd = x[0:2], x[2:4]
        theta, psi0 = q[0], q[1]
        c_L = G[G_SLICES["c_L"]]
        Ixx, Iyy, Izz, Ixy, Ixz, Iyz = (G[G_SLICES["I_L"].start + i] for i in range(6))
        I_L = ca.vertcat(ca.horzcat(Ixx, Ixy, Ixz), ca.horzcat(Ixy, Iyy, Iyz),
                         ca.horzcat(Ixz, Iyz, Izz))
        w = G[G_SLICES["w"]]
        v = G[G_SLICES["v"]]
        P_z = G[G_SLICES["P_z"]]
        m_H = k * par["m0"]
        m_T = (par["n_links"] - k) * par["m0"]
        r0, grav = par["r0"], par["g"]

        # Rx(psi0) Rz(theta) Rx(-psi0) is the rotation by theta about the passive
        # axis Rx(psi0) e_z; Rodrigues' form of it gives a smaller graph.
        passive_axis = ca.vertcat(0, -ca.sin(psi0), ca.cos(psi0))
        R_rel = _rotation(passive_axis, theta)
        R_dot = ca.reshape(ca.jtimes(ca.vec(R_rel), q, qd), 3, 3)
        com_L = R_rel @ c_L
        # cart displacement -r0*psi0*Y, in L coordinates -r0*psi0*v
        vel_L = -r0 * qd[1] * v + R_dot @ c_L
        omega_body = _vee(R_rel.T @ R_dot)
        T = (0.5 * m_H * ca.dot(vel_L, vel_L)
             + 0.5 * ca.dot(omega_body, I_L @ omega_body)
             + 0.5 * m_T * r0**2 * qd[1] ** 2)
        head_z = P_z + ca.dot(w, com_L)
        V = m_H * grav * head_z
        L = T - V
        dL_dthd = ca.gradient(L, qd)[0]
        m_coef = ca.gradient(dL_dthd, qd)[0]          # d2L/dthd2
        p_coef = ca.gradient(dL_dthd, qd)[1]          # d2L/dthd dpsid
        # d/dt(dL/dthd) = (d/dq dL/dthd) qd + (d/dqd dL/dthd) qdd; the rest is h
        h_coef = ca.dot(ca.gradient(dL_dthd, q), qd) - ca.gradient(L, q)[0]
        return (m_coef, h_coef, p_coef), T + V, head_z, L


@functools.lru_cache(maxsize=None)
def symbolic_model(k: int = DEFAULT_K) -> SymbolicModel:
    """The model graph for passive joint index k (built once per k)."""
    return SymbolicModel(k)


def _scalar(value) -> float:
    return float(np.asarray(value, dtype=float).reshape(-1)[0])


class SnakeModel:
    """Numeric front end: fixed parameters, numpy in and out.

    >>> model = SnakeModel(h_c=0.3)
    >>> model.rhs([0, model.psi0_ref(0.5), 0, 0], 0.0, 0.5)
    """

    def __init__(self, k: int = DEFAULT_K, **params: float):
        self.sym = symbolic_model(k)
        self.k = self.sym.k
        self.p = parameter_vector(**params)
        self.params = dict(zip(PARAMETER_NAMES, self.p.tolist()))
        ok = np.asarray(self.sym.constraints(self.p)).reshape(-1)
        failed = [msg for flag, msg in zip(ok, self.sym.CONSTRAINT_MESSAGES) if flag < 0.5]
        if failed:
            raise ValueError("invalid robot parameters: " + "; ".join(failed))
        lo, hi = np.asarray(self.sym.s_h_range(self.p)).reshape(-1)
        self.s_h_range = (float(lo), float(hi))
        self.r_c = _scalar(self.sym.r_c(self.p))

    # -- checks -------------------------------------------------------------
    def check_s_h(self, s_h) -> np.ndarray:
        s = np.asarray(s_h, dtype=float)
        lo, hi = self.s_h_range
        if not np.all(np.isfinite(s)) or np.any(s < lo - S_H_TOLERANCE) or np.any(s > hi + S_H_TOLERANCE):
            bad = s[~((s >= lo - S_H_TOLERANCE) & (s <= hi + S_H_TOLERANCE))]
            raise ValueError(
                f"s_h = {float(bad.reshape(-1)[0]):.9g} m is outside the valid range "
                f"[k*l0, 2*pi*r_c] = [{lo:.6g}, {hi:.6g}] m (passive joint not in the lifted part)")
        return s

    @staticmethod
    def _state(x) -> np.ndarray:
        arr = np.asarray(x, dtype=float).reshape(-1)
        if arr.size != NX:
            raise ValueError(f"state must have {NX} entries {STATE_NAMES}, got {arr.size}")
        return arr

    # -- numeric API ----------------------------------------------------------
    def psi0_ref(self, s_h):
        """Equilibrium roll angle psi0_d(s_h) (scalar or array)."""
        s = self.check_s_h(s_h)
        values = np.asarray(self.sym.psi0_ref.map(s.size)(s.reshape(1, -1), self.p)).reshape(s.shape)
        return float(values) if values.ndim == 0 else values

    def rhs(self, x, u, s_h) -> np.ndarray:
        self.check_s_h(s_h)
        return np.asarray(self.sym.ode(self._state(x), float(u), float(s_h), self.p)).reshape(-1)

    def linearize(self, s_h):
        self.check_s_h(s_h)
        A, B = self.sym.linearize(float(s_h), self.p)
        return np.asarray(A), np.asarray(B)

    def eom(self, x, s_h):
        """(m, h, p) of m*theta_ddot + h + p*u = tau_f."""
        self.check_s_h(s_h)
        return tuple(_scalar(v) for v in self.sym.eom(self._state(x), float(s_h), self.p))

    def energy(self, x, s_h) -> float:
        self.check_s_h(s_h)
        return _scalar(self.sym.energy(self._state(x), float(s_h), self.p))

    def head_z(self, x, s_h) -> float:
        self.check_s_h(s_h)
        return _scalar(self.sym.head_z(self._state(x), float(s_h), self.p))

    def head_inertia(self, s_h):
        """(m_H, c_L (3,), I_L (6,) as xx yy zz xy xz yz)."""
        self.check_s_h(s_h)
        m_H, c_L, I_L = self.sym.head_inertia(float(s_h), self.p)
        return _scalar(m_H), np.asarray(c_L).reshape(-1), np.asarray(I_L).reshape(-1)

    def backbone(self, s):
        """P(s) (3,) and L(s) (3, 3) of the crawler gait at arc length s."""
        P, L = self.sym.backbone(float(s), self.p)
        return np.asarray(P).reshape(-1), np.asarray(L)

    def controllability(self, s_h, s_h_rate):
        """Silverman-Meadows matrix Q_C = [p0..p3] at s_h, for ds_h/dt = s_h_rate."""
        self.check_s_h(s_h)
        return np.asarray(self.sym.controllability(float(s_h), float(s_h_rate), self.p))

    @property
    def lifted_length(self) -> float:
        return 2 * math.pi * self.r_c
