"""MuJoCo as an independent multibody reference for the model's equation of motion.

The reduced system of the paper's Fig. 6 is built as an MJCF model from the
geometry of MODEL.md alone (the crawler-gait backbone is re-derived here with
numpy/scipy, not taken from fmu_src.model.snake_model):

    world -> cart (slide along world Y) -> p1 (hinge about the local X of L(s_p))
          -> passive joint (hinge about Z) -> p2 (hinge about X) -> head

The head is one body whose mass, centre of mass and inertia MuJoCo computes
from its own k cylinder geoms (one per link, along the chord J_j -> J_j+1),
never from the model's head_props.  At fixed s_h the coordinates are
(q_cart, q1, theta, q2) with the constraints q1 = psi0, q2 = -psi0,
q_cart = -r0 psi0 (MODEL.md: R_H = L Rx(psi0) Rz(theta) Rx(-psi0), base moved
by -r0 psi0 Y).  Driving the three constrained coordinates with the
accelerations u implies, the theta row of MuJoCo's M(q) qdd + c(q, qd) = tau
gives theta_ddot.  Damping is MuJoCo's own joint damping (qfrc_passive);
friction, which MuJoCo models only as a constraint, is applied on the joint as
qfrc_applied = -F tanh(theta_dot / w_s), the smoothing of MODEL.md's model.

Kept in a helper module (not a test file) so the mutation script can reuse it.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

FRICTION_SMOOTHING_VELOCITY = 1e-3  # rad/s: MODEL.md/model docs (tanh smoothing of Coulomb friction)


class Backbone:
    """Crawler-gait lifted part (MODEL.md): two semicircles, frame rotating about each arc's normal."""

    def __init__(self, h_c: float, w_c: float):
        X = np.array([1.0, 0.0, 0.0])
        self.P0 = np.array([0.0, -w_c / 2, 0.0])
        self.A = np.array([0.0, 0.0, h_c])
        self.P2 = np.array([0.0, w_c / 2, 0.0])
        self.r_c = 0.5 * np.hypot(h_c, w_c / 2)
        self.e1 = (self.A - self.P0) / np.linalg.norm(self.A - self.P0)
        self.e2 = (self.P2 - self.A) / np.linalg.norm(self.P2 - self.A)
        # tangent t(phi) = cos(phi) X + sin(phi) e1 on arc 1, -cos X + sin e2 on arc 2;
        # d t/d phi = n x t at phi = 0 fixes each plane normal.
        self.n1 = np.cross(X, self.e1)
        self.n2 = np.cross(-X, self.e2)
        self.L_apex = Rotation.from_rotvec(np.pi * self.n1).as_matrix()
        self.X = X

    def point_and_frame(self, s: float):
        r, X = self.r_c, self.X
        if s < -1e-12 or s > 2 * np.pi * r + 1e-12:
            raise ValueError("only the lifted part is needed")
        if s <= np.pi * r:
            phi = s / r
            C = 0.5 * (self.P0 + self.A)
            P = C - r * np.cos(phi) * self.e1 + r * np.sin(phi) * X
            L = Rotation.from_rotvec(phi * self.n1).as_matrix()
        else:
            phi = (s - np.pi * r) / r
            C = 0.5 * (self.A + self.P2)
            P = C - r * np.cos(phi) * self.e2 - r * np.sin(phi) * X
            L = Rotation.from_rotvec(phi * self.n2).as_matrix() @ self.L_apex
        return P, L


def _vec(v) -> str:
    return " ".join(f"{float(x):.17g}" for x in v)


def build_mjcf(params: dict, k: int, s_h: float) -> str:
    """MJCF of the reduced system at head position s_h (all lengths in m, SI)."""
    gait = Backbone(params["h_c"], params["w_c"])
    l0, r0, m0 = params["l0"], params["r0"], params["m0"]
    s_p = s_h - k * l0
    P_p, L_p = gait.point_and_frame(s_p)
    joints = [gait.point_and_frame(s_p + j * l0)[0] for j in range(k + 1)]
    local = [L_p.T @ (J - P_p) for J in joints]
    quat = Rotation.from_matrix(L_p).as_quat(scalar_first=True)
    m_tail = (params["n_links"] - k) * m0
    # Link j: a solid cylinder of length l0 (MODEL.md; the chord J_j -> J_j+1 is
    # slightly shorter on the arc) centred on the chord midpoint, axis along it.
    geoms = "\n".join(
        f'        <geom type="cylinder" size="{r0:.17g} {l0 / 2:.17g}" pos="{_vec((a + b) / 2)}" '
        f'zaxis="{_vec((b - a) / np.linalg.norm(b - a))}" mass="{m0:.17g}"/>'
        for a, b in zip(local[:-1], local[1:]))
    # p1, the passive joint and p2 are three hinges of the head body: MuJoCo
    # applies a body's joints in order, each about its axis as already turned by
    # the ones before (mj_kinematics), i.e. L Rx(q1) Rz(theta) Rx(q2), without
    # massless intermediate bodies (which its compiler rejects).  At theta = 0
    # the p1 and p2 axes coincide and M is singular; the armature on p1 and p2
    # adds to their diagonal entries only, so the theta row (all we use) is
    # unchanged and MuJoCo's factorisation does not warn.
    return f"""
<mujoco model="snake_fig6">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option gravity="0 0 {-params['g']:.17g}" timestep="1e-3"/>
  <worldbody>
    <body name="cart">
      <joint name="cart" type="slide" axis="0 1 0"/>
      <inertial pos="0 0 0" mass="{m_tail:.17g}" diaginertia="1 1 1"/>
      <body name="head" pos="{_vec(P_p)}" quat="{_vec(quat)}">
        <joint name="p1" type="hinge" axis="1 0 0" armature="1"/>
        <joint name="theta" type="hinge" axis="0 0 1" damping="{params['damping']:.17g}"/>
        <joint name="p2" type="hinge" axis="1 0 0" armature="1"/>
{geoms}
      </body>
    </body>
  </worldbody>
</mujoco>
"""


class MujocoReference:
    """theta_ddot of the reduced system at fixed s_h, from MuJoCo's M and bias forces."""

    def __init__(self, params: dict, k: int, s_h: float):
        import mujoco

        self.mujoco = mujoco
        self.params = dict(params)
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(params, k, s_h))
        self.data = mujoco.MjData(self.model)
        self.dof = {name: self.model.joint(name).dofadr[0] for name in ("cart", "p1", "theta", "p2")}
        self.qpos = {name: self.model.joint(name).qposadr[0] for name in ("cart", "p1", "theta", "p2")}

    def head_mass(self) -> float:
        return float(self.model.body("head").mass[0])

    def theta_ddot(self, x, u: float) -> tuple[float, float]:
        """(theta_ddot, M_theta_theta) at state x = [theta, psi0, dtheta, dpsi0], input u."""
        mj, m, d = self.mujoco, self.model, self.data
        theta, psi0, dtheta, dpsi0 = (float(v) for v in x)
        r0, F = self.params["r0"], self.params["friction"]
        # configuration and velocity on the constraint manifold of MODEL.md
        coords = {"cart": (-r0 * psi0, -r0 * dpsi0, -r0 * u), "p1": (psi0, dpsi0, u),
                  "theta": (theta, dtheta, None), "p2": (-psi0, -dpsi0, -u)}
        for name, (q, qd, _) in coords.items():
            d.qpos[self.qpos[name]] = q
            d.qvel[self.dof[name]] = qd
        d.qfrc_applied[:] = 0.0
        d.qfrc_applied[self.dof["theta"]] = -F * np.tanh(dtheta / FRICTION_SMOOTHING_VELOCITY)
        mj.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mj.mj_fullM(m, d, M)  # MuJoCo >= 3.4 signature (the dense copy of d.M)
        i = self.dof["theta"]
        # theta row: M_ii thdd + sum_j M_ij qdd_j + bias_i = passive_i + applied_i
        rhs = d.qfrc_passive[i] + d.qfrc_applied[i] - d.qfrc_bias[i]
        for name, (_, _, acc) in coords.items():
            if acc is not None:
                rhs -= M[i, self.dof[name]] * acc
        return float(rhs / M[i, i]), float(M[i, i])
