"""Multibody snake robot in MuJoCo: geometry, gait generator and simulator.

This module imports only numpy and mujoco (no project package), so the
multibody plant FMU can carry a copy of it in its ``resources/``.

Robot (paper Section 2.1, MODEL.md defaults): ``n_links`` capsules of radius
``r0`` and length ``l0``, mass ``m0`` each (inertia of the solid cylinder of
MODEL.md), link 1 is the head.  Joint j joins link j and link j+1; joint k is
the passive one and is a yaw joint (its axis is the links' "up" axis), and
yaw and pitch alternate from there.  Every joint but k is position-servoed
(MuJoCo ``position`` actuator, gain ``servo_kp``, velocity gain ``servo_kv``,
rotor ``armature``); joint k is a free hinge with viscous ``damping``,
Coulomb ``friction`` (MuJoCo's frictionloss: a true dry friction that can
stick) and an optional regularised stick-slip term (``static_friction`` above
the Coulomb level, see ``stick_slip_torque``).  A ground plane at z = -r0
(the body's centre line at rest is at z = 0, as MODEL.md's curve) with
Coulomb friction ``floor_friction``.  No self-collision.

Reference shape (MODEL.md's terms, extended behind the hump): s along the
head trajectory; for s in [0, 2*pi*r_c] MODEL.md's two arcs; for
s in [-(2*r_c + d_c), 0] its grounded line y = -w_c/2; behind it the gait
repeats: a hump mirrored in y (from the line y = +w_c/2 to y = -w_c/2, same
arcs), then the grounded line y = +w_c/2 for the rest of the tail.  The tail
so stands on two parallel lines w_c apart, which gives it roll stiffness (a
single straight grounded tail topples).

Gait generator (rolling as the paper's model, Figs. 5-6): the passive joint
sits in a straight piece of the reference: link k+1 (tail side) is laid
along the head's first chord J_0 -> J_1, so the passive joint's reference
angle is 0 for every roll.  The roll psi0 rolls link k+1's frame about its
axis (virtual joint p1: the passive axis turns by psi0 about the body
tangent), and from there the joint angles are computed outwards, towards
the tail and towards the head, each joint aiming its next link at the next
point of the reference curve ("follow the curve" inverse kinematics, closed
form per joint).  The links are axisymmetric, so the head part keeps the
reference centre line whatever its links' roll: its shape relative to the
frame before the roll is the reference shape (virtual joint p2 = -psi0),
and a passive angle theta turns it about the passive axis exactly as
R_H = L * Rx(psi0) * Rz(theta) * Rx(-psi0) of MODEL.md, with L the head's
first chord frame instead of the tangent frame at s_p (the one difference
to the simplified model: discrete links, half a link's bend, 0.26 rad with
the defaults; measured by the equilibrium difference, see README).

theta, dtheta are the passive hinge's angle and rate (0 = reference shape);
psi0, dpsi0 the commanded roll (the integral of u, as the robot knows it).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace

import numpy as np

DEFAULTS = {  # name: (default, unit, description)
    "n_links": (37.0, "", "number of links"),
    "r0": (0.028, "m", "link radius"),
    "m0": (0.16, "kg", "link mass"),
    "l0": (0.07, "m", "link length"),
    "h_c": (0.25, "m", "crawler gait height"),
    "w_c": (0.2, "m", "crawler gait width"),
    "d_c": (0.2, "m", "crawler gait distance between circular arcs"),
    "g": (9.81, "m/s2", "gravitational acceleration"),
    "damping": (0.0, "N.m.s/rad", "passive joint viscous damping"),
    "friction": (0.0, "N.m", "passive joint Coulomb friction torque"),
    # beyond INTERFACES.md: the multibody model's own
    "static_friction": (0.0, "N.m", "passive joint static friction torque (stick-slip); "
                                    "<= friction means none"),
    "stribeck_velocity": (0.05, "rad/s", "passive joint rate over which static friction fades to Coulomb"),
    "floor_friction": (1.0, "", "ground Coulomb friction coefficient"),
    "contact_timeconst": (0.02, "s", "ground contact stiffness as MuJoCo's solref time constant (its default)"),
    "servo_kp": (2e4, "N.m/rad", "joint servo position gain"),
    "servo_kv": (20.0, "N.m.s/rad", "joint servo velocity gain"),
    "armature": (5e-3, "kg.m2", "servoed joint rotor inertia"),
    # The defaults of timestep and the roll limits keep MuJoCo stable under a controller that has
    # lost the head (it commands 1e5 rad/s2 and roll rates of hundreds of rad/s): at 0.5 ms and
    # unbounded, MuJoCo diverged near 40-80 rad/s of roll rate (harness run --mode nmpc at 2.46 s).
    "timestep": (2.5e-4, "s", "MuJoCo internal step (upper bound; a communication step is split evenly)"),
    "settle_time": (0.5, "s", "settling at initialisation with the passive joint held"),
    "passive_locked": (0.0, "", "1 = passive joint held at its start angle for the whole run"),
    "gait_rate_start": (0.0, "m/s", "ds_h/dt of the gait at the start: the robot is released moving with "
                                    "the gait at this rate (0 = at rest)"),
    # 100 rad/s2 is the NMPC's own fallback_input; the simplified plant's closed loops stay far
    # below them (|u| <= 8 rad/s2).
    "roll_acc_limit": (100.0, "rad/s2", "the robot's largest roll acceleration: |u| is clipped to it "
                                        "(0 = unbounded)"),
    "roll_rate_limit": (10.0, "rad/s", "the robot's largest roll rate: u is clipped so that |dpsi0| stays "
                                       "within it over each step (0 = unbounded)"),
}
# Probe of the gait in motion at the start (gait_rate_start): how long the robot is driven along
# the gait, passive joint held, to take its velocities (s).
GAIT_START_PROBE = 0.02
# Regularisation of the stick-slip term's sign (rad/s): well below the rates of interest.
STICK_SLIP_EPS = 1e-3
# Servo targets are recomputed at every MuJoCo step, for the middle of that step (a 1 ms
# staircase kicks the servos: kp times the target step, ~20 N.m at 1 rad/s of roll; it
# doubled the passive joint's rate jitter, 0.11 against 0.067 rad/s rms, measured).
# Gain of the temporary servo holding the passive joint (settling, or passive_locked).
LOCK_KP, LOCK_KV = 2e3, 5.0

_TABLES: dict = {}   # gait tables by geometry (see MultibodySnake._table)

# The tail fit (Gait.fit_tail): weights of its least-squares residuals, in metres per metre of
# error (per radian for the joint term).  The paper's tail is a cart on two ground lines, so the
# points the reference grounds are held at the ground's height (z) most, the line's place on the
# ground (y, x) matters little (the ground is uniform); the lifted points only keep the tail near
# the reference curve and above the ground; the small joint term keeps the fit well posed.
TAIL_FIT_GROUND = np.array([0.03, 0.1, 1.0])    # grounded points: x, y, z
TAIL_FIT_LIFTED = 0.03                          # lifted points, all three
TAIL_FIT_PENETRATION = 3.0                      # lifted points below the ground (z < 0)
TAIL_FIT_JOINTS = 0.003                         # joint angles (m/rad)
TAIL_FIT_ROLL = 1.0                            # grounded links' roll off its target (m/rad)


class MultibodyError(ValueError):
    """Bad parameter or input, or a failed simulation step (message says which)."""


@dataclass
class Params:
    n_links: float = DEFAULTS["n_links"][0]
    r0: float = DEFAULTS["r0"][0]
    m0: float = DEFAULTS["m0"][0]
    l0: float = DEFAULTS["l0"][0]
    h_c: float = DEFAULTS["h_c"][0]
    w_c: float = DEFAULTS["w_c"][0]
    d_c: float = DEFAULTS["d_c"][0]
    g: float = DEFAULTS["g"][0]
    damping: float = DEFAULTS["damping"][0]
    friction: float = DEFAULTS["friction"][0]
    static_friction: float = DEFAULTS["static_friction"][0]
    stribeck_velocity: float = DEFAULTS["stribeck_velocity"][0]
    floor_friction: float = DEFAULTS["floor_friction"][0]
    contact_timeconst: float = DEFAULTS["contact_timeconst"][0]
    servo_kp: float = DEFAULTS["servo_kp"][0]
    servo_kv: float = DEFAULTS["servo_kv"][0]
    armature: float = DEFAULTS["armature"][0]
    timestep: float = DEFAULTS["timestep"][0]
    settle_time: float = DEFAULTS["settle_time"][0]
    passive_locked: float = DEFAULTS["passive_locked"][0]
    gait_rate_start: float = DEFAULTS["gait_rate_start"][0]
    roll_acc_limit: float = DEFAULTS["roll_acc_limit"][0]
    roll_rate_limit: float = DEFAULTS["roll_rate_limit"][0]

    def check(self, k: int) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not math.isfinite(v):
                raise MultibodyError(f"parameter {f.name} = {v} is not finite")
        positive = ("r0", "m0", "l0", "h_c", "w_c", "g", "servo_kp", "timestep", "stribeck_velocity",
                    "contact_timeconst")
        for name in positive:
            if getattr(self, name) <= 0:
                raise MultibodyError(f"parameter {name} = {getattr(self, name)} must be positive")
        for name in ("d_c", "damping", "friction", "static_friction", "floor_friction", "servo_kv",
                     "armature", "settle_time", "roll_acc_limit",
                     "roll_rate_limit"):
            if getattr(self, name) < 0:
                raise MultibodyError(f"parameter {name} = {getattr(self, name)} must not be negative")
        if self.n_links != int(self.n_links) or self.n_links < k + 3:
            raise MultibodyError(f"parameter n_links = {self.n_links} must be an integer >= k + 3 = {k + 3}")
        if self.passive_locked not in (0.0, 1.0):
            raise MultibodyError(f"parameter passive_locked = {self.passive_locked} must be 0 or 1")
        if self.timestep > 0.01:
            raise MultibodyError(f"parameter timestep = {self.timestep} s is too large (at most 0.01 s)")


# -- geometry of the reference curve (MODEL.md, extended) ---------------------
# Everything is vectorised over a batch of (s_h, psi0) pairs: the joint angles
# are tabulated once at initialisation on a grid and interpolated per step
# (a per-step chain in Python costs ~2 ms; the table lookup ~20 us).

def _rodrigues(axis, angle):
    """Rotation matrices (B, 3, 3) about one unit axis by angles (B,)."""
    a = np.asarray(axis, float)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    angle = np.asarray(angle, float)[..., None, None]
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * (K @ K)


def _rodrigues_batch(axes, angles):
    """Rotation matrices (B, 3, 3) about unit axes (B, 3) by angles (B,)."""
    B = axes.shape[0]
    K = np.zeros((B, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -axes[:, 2], axes[:, 1], -axes[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = axes[:, 2], -axes[:, 1], axes[:, 0]
    s, c = np.sin(angles)[:, None, None], np.cos(angles)[:, None, None]
    return np.eye(3) + s * K + (1 - c) * (K @ K)


def _turn(R, q, yaw: bool):
    """R @ Rz(q) (yaw) or R @ Ry(q) (pitch), batched over the leading axis (columns are axes)."""
    c, s = np.cos(q)[:, None], np.sin(q)[:, None]
    x, y, z = R[:, :, 0], R[:, :, 1], R[:, :, 2]
    out = np.empty_like(R)
    if yaw:
        out[:, :, 0], out[:, :, 1], out[:, :, 2] = c * x + s * y, c * y - s * x, z
    else:
        out[:, :, 0], out[:, :, 1], out[:, :, 2] = c * x - s * z, y, s * x + c * z
    return out


def _aim_angle(R, direction, yaw: bool):
    """Hinge angle turning the child's x axis towards ``direction`` as far as the hinge allows
    (closed form: the direction's projection on the hinge's plane)."""
    w = np.einsum("bji,bj->bi", R, direction)
    return np.arctan2(w[:, 1], w[:, 0]) if yaw else np.arctan2(-w[:, 2], w[:, 0])


class Gait:
    """The crawler gait's reference curve P(s), frame L(s), and the robot's joint angles."""

    def __init__(self, p: Params, k: int):
        self.p, self.k = p, k
        self.n = int(p.n_links)
        self.r_c = 0.5 * math.hypot(p.h_c, p.w_c / 2)
        self.hump = 2 * math.pi * self.r_c
        self.line = 2 * self.r_c + p.d_c
        X = np.array([1.0, 0, 0])
        self.P0 = np.array([0, -p.w_c / 2, 0])
        A = np.array([0, 0, p.h_c])
        P2 = np.array([0, p.w_c / 2, 0])
        self.C1, self.u1 = (self.P0 + A) / 2, (A - self.P0) / np.linalg.norm(A - self.P0)
        self.C2, self.u2 = (A + P2) / 2, (P2 - A) / np.linalg.norm(P2 - A)
        self.n1 = np.cross(X, self.u1)
        self.n2 = np.cross(self.u2, X)
        self.L_apex = _rodrigues(self.n1, math.pi)
        self.L_end = _rodrigues(self.n2, math.pi) @ self.L_apex
        self.s_range = (k * p.l0, self.hump)
        # joint j (1..n-1) is yaw (axis z) when j - k is even, else pitch (axis y)
        self.joint_is_yaw = [((j - k) % 2 == 0) for j in range(self.n)]

    def points(self, s):
        """P(s) on the extended curve, s of any shape -> (..., 3)."""
        s = np.asarray(s, float)
        r, X = self.r_c, np.array([1.0, 0, 0])
        out = np.zeros(s.shape + (3,))
        phi1 = np.clip(s / r, 0, math.pi)[..., None]
        arc1 = self.C1 - r * np.cos(phi1) * self.u1 + r * np.sin(phi1) * X
        phi2 = np.clip((s - math.pi * r) / r, 0, math.pi)[..., None]
        arc2 = self.C2 - r * np.cos(phi2) * self.u2 - r * np.sin(phi2) * X
        ahead = np.array([0, self.p.w_c / 2, 0]) + (s - self.hump)[..., None] * (self.L_end @ X)
        front_line = self.P0 + s[..., None] * X
        back = -self.line - self.hump  # where the mirrored hump starts
        sb = s - back
        phi1b = np.clip(sb / r, 0, math.pi)[..., None]
        phi2b = np.clip((sb - math.pi * r) / r, 0, math.pi)[..., None]
        M = np.array([1.0, -1.0, 1.0])
        shift = np.array([-self.line, 0, 0])
        arc1b = M * (self.C1 - r * np.cos(phi1b) * self.u1 + r * np.sin(phi1b) * X) + shift
        arc2b = M * (self.C2 - r * np.cos(phi2b) * self.u2 - r * np.sin(phi2b) * X) + shift
        back_line = np.array([-self.line, self.p.w_c / 2, 0]) + sb[..., None] * X
        sv = s[..., None]
        out = np.where(sv > self.hump, ahead, np.where(sv > math.pi * r, arc2, arc1))
        out = np.where(sv < 0, front_line, out)
        out = np.where(sv < -self.line, np.where(sb[..., None] > math.pi * r, arc2b, arc1b), out)
        out = np.where(sv < back, back_line, out)
        return out

    def point(self, s):
        return self.points(np.array([s]))[0]

    def frames(self, s):
        """L(s) of MODEL.md for s >= 0 (I on the grounded line, rotation-minimising on the arcs)."""
        s = np.atleast_1d(np.asarray(s, float))
        r = self.r_c
        L1 = _rodrigues(self.n1, np.clip(s / r, 0, math.pi))
        L2 = _rodrigues(self.n2, np.clip((s - math.pi * r) / r, 0, math.pi)) @ self.L_apex
        return np.where((s > math.pi * r)[:, None, None], L2, L1)

    def check_s_h(self, s_h):
        lo, hi = self.s_range
        if not (math.isfinite(s_h) and lo - 1e-12 <= s_h <= hi + 1e-12):
            raise MultibodyError(f"s_h = {s_h!r} m outside the valid range [{lo:.6g}, {hi:.6g}] m "
                                 f"(the passive joint must be in the cantilever)")

    def root_frames(self, s_h, psi0):
        """(J_0, frame of link k+1, unrolled chord frame C) for batches s_h (B,), psi0 (B,).

        C is L(s_p) turned (minimal rotation) so its x axis lies along the head's first chord
        J_0 -> J_1; link k+1 gets C * Rx(psi0): p1 = +psi0 about the body axis."""
        l0 = self.p.l0
        s_p = np.asarray(s_h, float) - self.k * l0
        J0, J1 = self.points(s_p), self.points(s_p + l0)
        t = (J1 - J0) / np.linalg.norm(J1 - J0, axis=1, keepdims=True)
        L = self.frames(s_p)
        x = L[:, :, 0]
        axis = np.cross(x, t)
        sn = np.linalg.norm(axis, axis=1)
        safe = np.where(sn[:, None] > 1e-12, axis / np.maximum(sn, 1e-300)[:, None], np.array([0, 0, 1.0]))
        C = _rodrigues_batch(safe, np.arctan2(sn, np.einsum("bi,bi->b", x, t))) @ L
        c, s = np.cos(psi0)[:, None], np.sin(psi0)[:, None]
        R = np.empty_like(C)
        R[:, :, 0], R[:, :, 1], R[:, :, 2] = C[:, :, 0], c * C[:, :, 1] + s * C[:, :, 2], c * C[:, :, 2] - s * C[:, :, 1]
        return J0, R, C

    def _head_chain(self, R_root, J0, q_head):
        """Head joint points J_0..J_k (B, k+1, 3) for head joint angles q_head (B, k-1),
        q_head[:, m] = joint k-1-m, theta = 0."""
        l0, k = self.p.l0, self.k
        pts = [J0, J0 + l0 * R_root[:, :, 0]]
        R = R_root
        for m, joint in enumerate(range(k - 1, 0, -1)):
            R = _turn(R, q_head[:, m], self.joint_is_yaw[joint])
            pts.append(pts[-1] + l0 * R[:, :, 0])
        return np.stack(pts, axis=1)

    def joint_angles_batch(self, s_h, psi0):
        """Servo targets (B, n) at theta = 0 for batches s_h, psi0; column j = joint j
        (column k, the passive joint's reference, is 0; column 0 unused).

        From link k+1 outwards each joint aims its next link at the next point of the reference
        curve (closed form, the projection on the hinge's plane): towards the head at MODEL.md's
        chord points J_j = P(s_p + j*l0), towards the tail at P(s_p - m*l0).  A least-squares fit
        of the head's k-1 joints was tried: it gains little (a yaw/pitch chain cannot reach the
        head's centre of mass for some rolls either) and jumps between branches."""
        k, n, l0 = self.k, self.n, self.p.l0
        s_h = np.asarray(s_h, float)
        psi0 = np.asarray(psi0, float)
        B = len(s_h)
        s_p = s_h - k * l0
        J0, R_root, _ = self.root_frames(s_h, psi0)
        q = np.zeros((B, n))
        R, p = R_root, J0 + l0 * R_root[:, :, 0]     # link k's tip = J_1 (collinear, theta = 0)
        for m, joint in enumerate(range(k - 1, 0, -1)):
            q[:, joint] = _aim_angle(R, self.points(s_p + (m + 2) * l0) - p, self.joint_is_yaw[joint])
            R = _turn(R, q[:, joint], self.joint_is_yaw[joint])
            p = p + l0 * R[:, :, 0]
        # tail: link k+1 along the chord, then aim each joint at the curve behind
        R, p = R_root, J0 - l0 * R_root[:, :, 0]
        for j in range(k + 1, n):
            target = self.points(s_p - (j - k + 1) * l0)
            q[:, j] = _aim_angle(R, p - target, self.joint_is_yaw[j])
            R = _turn(R, q[:, j], self.joint_is_yaw[j])
            p = p - l0 * R[:, :, 0]
        return q

    def joint_angles(self, s_h, psi0):
        return self.joint_angles_batch(np.array([s_h]), np.array([psi0]))[0]

    def tail_points(self, s_h, psi0, q=None):
        """The gait shape's tail: rear ends of links k+1..n (B, n-k, 3) at theta = 0, and which of
        them the reference puts on a grounded line (B, n-k) (the two lines y = -/+w_c/2)."""
        s_h, psi0 = np.atleast_1d(s_h).astype(float), np.atleast_1d(psi0).astype(float)
        if q is None:
            q = self.joint_angles_batch(s_h, psi0)
        J0, R, _ = self.root_frames(s_h, psi0)
        p = J0 - self.p.l0 * R[:, :, 0]
        pts = [p]
        for j in range(self.k + 1, self.n):
            R = _turn(R, q[:, j], self.joint_is_yaw[j])
            p = p - self.p.l0 * R[:, :, 0]
            pts.append(p)
        s = (s_h - self.k * self.p.l0)[:, None] - self.p.l0 * np.arange(1, self.n - self.k + 1)[None, :]
        grounded = ((s <= 0) & (s >= -self.line)) | (s <= -self.line - self.hump)
        return np.stack(pts, axis=1), grounded

    def _tail_residuals(self, pts, ref, grounded, qt):
        w = np.where(grounded[..., None], TAIL_FIT_GROUND, TAIL_FIT_LIFTED)[:, 1:]
        z = pts[:, 1:, 2]
        pen = TAIL_FIT_PENETRATION * np.minimum(z, 0.0) * ~grounded[:, 1:]
        return np.concatenate([(w * (pts[:, 1:] - ref[:, 1:])).reshape(len(z), -1), pen,
                               TAIL_FIT_JOINTS * qt], axis=1)

    def _tail_jacobian(self, pts, R_list, grounded):
        """d residuals / d tail joints: a joint turns every point behind it about its axis,
        dp_i/dq_m = a_m x (p_i - p_m) (written out per component: np.cross on 4-d arrays is ~10x
        slower)."""
        B, N1, _ = pts.shape
        N = N1 - 1
        axes = R_list
        mask = (np.arange(1, N1)[:, None] > np.arange(N)[None, :])[None]
        d = [pts[:, 1:, None, c] - pts[:, None, :N, c] for c in range(3)]
        a = [axes[:, None, :, c] for c in range(3)]
        J = np.empty((B, N, 3, N))
        J[:, :, 0] = (a[1] * d[2] - a[2] * d[1]) * mask
        J[:, :, 1] = (a[2] * d[0] - a[0] * d[2]) * mask
        J[:, :, 2] = (a[0] * d[1] - a[1] * d[0]) * mask
        w = np.where(grounded[..., None], TAIL_FIT_GROUND, TAIL_FIT_LIFTED)[:, 1:]
        active = (pts[:, 1:, 2] < 0) & ~grounded[:, 1:]
        return np.concatenate([(J * w[..., None]).reshape(B, 3 * N, N),
                               TAIL_FIT_PENETRATION * J[:, :, 2, :] * active[:, :, None],
                               np.broadcast_to(TAIL_FIT_JOINTS * np.eye(N), (B, N, N))], axis=1)

    def _tail_chain(self, J0, R, qt):
        """Tail points (B, N+1, 3), joint axes (B, N, 3), and the x axes and roll about the world
        X (B, N) of links k+2..n."""
        l0 = self.p.l0
        p = J0 - l0 * R[:, :, 0]
        pts, axes, xs, zs = [p], [], [], []
        for m, j in enumerate(range(self.k + 1, self.n)):
            yaw = self.joint_is_yaw[j]
            axes.append(R[:, :, 2] if yaw else R[:, :, 1])
            R = _turn(R, qt[:, m], yaw)
            p = p - l0 * R[:, :, 0]
            pts.append(p)
            xs.append(R[:, :, 0])
            zs.append(R[:, :, 2])
        zs = np.stack(zs, axis=1)
        return np.stack(pts, axis=1), np.stack(axes, axis=1), np.stack(xs, axis=1), np.arctan2(-zs[..., 1], zs[..., 2])

    def fit_tail(self, s_h, psi0, qt=None, iterations=40, tol=1e-9, roll_target=None):
        """Tail joint angles (B, n-k-1: joints k+1..n-1) fitted by least squares so that the tail
        stands on the two ground lines (TAIL_FIT_* weights), batched, Levenberg-Marquardt from qt
        (default: the closed-form aim of joint_angles_batch).  Returns (angles, roll of links
        k+2..n about X (B, n-k-1)).  roll_target (B, n-k-1): the roll the grounded links should
        have (a cart: LocalTailFitTable asks for the previous roll plus the change of psi0).

        Why a fit: the closed form aims each joint at the curve one link on; at rolls near 1.3
        rad the joints behind link k+1 bend ~75 deg away from the plane the rising arc needs,
        and it pushes the tail up to 8 cm into the ground where the arc meets the first line
        (measured).  Written by hand (not scipy.optimize.least_squares) because it solves many
        small problems at once."""
        s_h, psi0 = np.atleast_1d(s_h).astype(float), np.atleast_1d(psi0).astype(float)
        if qt is None:
            qt = self.joint_angles_batch(s_h, psi0)[:, self.k + 1:]
        qt = np.array(qt, float)
        J0, R, _ = self.root_frames(s_h, psi0)
        s = (s_h - self.k * self.p.l0)[:, None] - self.p.l0 * np.arange(1, self.n - self.k + 1)[None, :]
        ref = self.points(s)
        grounded = ((s <= 0) & (s >= -self.line)) | (s <= -self.line - self.hump)
        grounded_link = grounded[:, :-1] & grounded[:, 1:]
        N = qt.shape[1]
        below = np.arange(N)[None, :, None] >= np.arange(N)[None, None, :]   # link m after joint j <= m

        def evaluate(q):
            pts, axes, xs, roll = self._tail_chain(J0, R, q)
            r = self._tail_residuals(pts, ref, grounded, q)
            if roll_target is not None:
                off = (roll - roll_target + math.pi) % (2 * math.pi) - math.pi
                r = np.concatenate([r, TAIL_FIT_ROLL * np.where(grounded_link, off, 0.0)], axis=1)
            return r, pts, axes, xs, roll

        r, pts, axes, xs, roll = evaluate(qt)
        cost = (r ** 2).sum(axis=1)
        mu = np.full(len(s_h), 1e-3)
        for _ in range(iterations):
            Jm = self._tail_jacobian(pts, axes, grounded)
            if roll_target is not None:
                # a joint turns the links behind it about its axis: d roll_m / d q_j = a_j . x_m
                Jr = np.einsum("bjc,bmc->bmj", axes, xs) * below
                Jm = np.concatenate([Jm, TAIL_FIT_ROLL * Jr * grounded_link[..., None]], axis=1)
            JtJ = np.matmul(Jm.transpose(0, 2, 1), Jm)
            Jtr = np.matmul(Jm.transpose(0, 2, 1), r[..., None])[..., 0]
            qn = qt - np.linalg.solve(JtJ + mu[:, None, None] * np.eye(N), Jtr[..., None])[..., 0]
            rn, pn, an, xn, rolln = evaluate(qn)
            cn = (rn ** 2).sum(axis=1)
            ok = cn < cost
            gain = np.where(ok, cost - cn, 0.0)
            qt[ok], pts[ok], axes[ok], xs[ok], roll[ok], r[ok], cost[ok] = qn[ok], pn[ok], an[ok], xn[ok], rolln[ok], rn[ok], cn[ok]
            mu = np.where(ok, mu / 3, mu * 5)
            if np.all(ok) and np.all(gain < tol * np.maximum(cost, 1e-12)):
                break
        return qt, roll

    def ground_contact(self, s_h, psi0, q=None):
        """How well the gait shape stands on the ground (m), batched: (deepest point of the tail's
        centre line below the ground's rest height z = 0 (>= 0), largest height error |z| of the
        points the reference grounds).  Kinematic: the shape the servos are asked for, before the
        robot settles onto it."""
        pts, grounded = self.tail_points(s_h, psi0, q)
        z = pts[:, :, 2]
        return np.maximum(-z.min(axis=1), 0.0), np.where(grounded, np.abs(z), 0.0).max(axis=1)

    def head_points(self, s_h, psi0, q=None):
        """Head joint points J_0..J_k (B, k+1, 3) the chain reaches at theta = 0."""
        s_h, psi0 = np.atleast_1d(s_h).astype(float), np.atleast_1d(psi0).astype(float)
        if q is None:
            q = self.joint_angles_batch(s_h, psi0)
        J0, R_root, _ = self.root_frames(s_h, psi0)
        return self._head_chain(R_root, J0, q[:, self.k - 1:0:-1])

    def head_gravity_torque(self, s_h, psi0, q=None):
        """Gravity torque of the head part about the passive axis at theta = 0 (N.m), batched."""
        s_h, psi0 = np.atleast_1d(s_h).astype(float), np.atleast_1d(psi0).astype(float)
        pts = self.head_points(s_h, psi0, q)
        J0, R_root, _ = self.root_frames(s_h, psi0)
        arm = 0.5 * (pts[:, 1:] + pts[:, :-1]).mean(axis=1) - J0
        force = np.array([0, 0, -self.k * self.p.m0 * self.p.g])
        return np.einsum("bi,bi->b", np.cross(arm, force), R_root[:, :, 2])


class GaitTable:
    """Joint angles tabulated on an (s_h, psi0) grid, bilinear lookup (2*pi periodic in psi0)."""

    def __init__(self, gait: Gait, n_s=81, n_psi=241):
        self.gait = gait
        self.s = np.linspace(*gait.s_range, n_s)
        self.psi = np.linspace(0, 2 * math.pi, n_psi)
        S, Pp = np.meshgrid(self.s, self.psi, indexing="ij")
        q = gait.joint_angles_batch(S.ravel(), Pp.ravel()).reshape(n_s, n_psi, -1)
        self.q = q
        # largest change between neighbouring entries (a branch jump would show here)
        self.max_jump = float(max(np.abs(np.diff(q, axis=0)).max(), np.abs(np.diff(q, axis=1)).max()))
        self.ds, self.dpsi = self.s[1] - self.s[0], self.psi[1] - self.psi[0]
        # gravity torque about the passive axis at theta = 0 on the grid -> equilibrium roll
        tau = gait.head_gravity_torque(S.ravel(), Pp.ravel(), q.reshape(-1, gait.n)).reshape(n_s, n_psi)
        self.equilibrium = self._equilibrium(tau)

    def _equilibrium(self, tau):
        """psi0_d on the s grid: the roll where gravity exerts no torque about the passive axis at
        theta = 0, the branch continuous in s_h from the zero nearest 0 at k*l0 (MODEL.md's
        convention); zeros by linear interpolation on the 1 deg grid."""
        out = np.zeros(len(self.s))
        guess = 0.0
        for i, f in enumerate(tau):
            idx = np.nonzero(np.sign(f[:-1]) * np.sign(f[1:]) <= 0)[0]
            if len(idx) == 0:
                raise MultibodyError(f"no equilibrium roll found at s_h = {self.s[i]:.4g} m")
            zeros = self.psi[idx] - f[idx] * self.dpsi / (f[idx + 1] - f[idx] + 1e-300)
            unwrapped = zeros + 2 * math.pi * np.round((guess - zeros) / (2 * math.pi))
            out[i] = guess = unwrapped[np.argmin(np.abs(unwrapped - guess))]
        return out

    def psi0_ref(self, s_h):
        return float(np.interp(s_h, self.s, self.equilibrium))

    def __call__(self, s_h, psi0):
        fs = min(max((s_h - self.s[0]) / self.ds, 0.0), len(self.s) - 1 - 1e-12)
        i = int(fs)
        a = fs - i
        fp = (psi0 % (2 * math.pi)) / self.dpsi
        j = min(int(fp), len(self.psi) - 2)
        b = fp - j
        q = self.q
        return ((1 - a) * ((1 - b) * q[i, j] + b * q[i, j + 1])
                + a * ((1 - b) * q[i + 1, j] + b * q[i + 1, j + 1]))


class LocalTailFitTable:
    """Servo targets at one s_h with the tail fitted to the ground (Gait.fit_tail), on a psi0 band
    around psi_center, continued step by step along psi0 from the centre (one branch).
    ``cart=True`` also asks every grounded link to roll by each step of psi0 (the paper's cart
    rolls one-to-one with psi0; the plain fit's grounded links roll by -0.2..0.6 rad per radian,
    the lifted joints take up the rest).  Measured (README): the cart fit realises it to a few
    per cent but costs ground contact (10-15 mm at 0.2 rad from the centre) and does not bring
    the base's sideways motion to the model's -r0 per radian.

    Why only locally: over the whole (s_h, psi0) grid the fit has many local minima, and
    neighbouring grid points land on different ones (joint jumps up to 3.5 rad, measured), so a
    table for the FMU's whole range is not smooth.  At one s_h near one roll it is, which is
    enough to measure what a grounded tail changes (equilibrium, input gain): harness.validate.report's
    input gain with the fitted tail.  Same interface as GaitTable for MultibodySnake (set
    ``snake.table``); outside the band the targets are those of the band's edge."""

    def __init__(self, gait: Gait, s_h: float, psi_center: float, half_width=1.0, n=41, cart=False):
        self.gait, self.s_h, self.cart = gait, float(s_h), cart
        self.psi = psi_center + np.linspace(-half_width, half_width, n)
        self.dpsi = self.psi[1] - self.psi[0]
        mid = n // 2
        q = gait.joint_angles_batch(np.full(n, self.s_h), self.psi)
        fitted = np.zeros((n, gait.n - gait.k - 1))
        centre, centre_roll = gait.fit_tail(np.array([self.s_h]), self.psi[mid:mid + 1], iterations=60, tol=0.0)
        fitted[mid] = centre[0]
        for order, sign in ((range(mid + 1, n), 1), (range(mid - 1, -1, -1), -1)):
            qt, roll = centre, centre_roll
            for i in order:
                target = roll + sign * self.dpsi if cart else None
                qt, roll = gait.fit_tail(np.array([self.s_h]), self.psi[i:i + 1], qt, iterations=60,
                                         tol=0.0, roll_target=target)
                fitted[i] = qt[0]
        q[:, gait.k + 1:] = fitted
        self.q = q
        self.max_jump = float(np.abs(np.diff(q, axis=0)).max())

    def psi0_ref(self, s_h):
        # the head is the closed form's: the kinematic equilibrium is GaitTable's (not needed here)
        raise MultibodyError("LocalTailFitTable has no equilibrium of its own; use GaitTable's")

    def __call__(self, s_h, psi0):
        if abs(s_h - self.s_h) > 1e-9:
            raise MultibodyError(f"LocalTailFitTable is for s_h = {self.s_h:g} m only, asked for {s_h:g} m")
        f = min(max((psi0 - self.psi[0]) / self.dpsi, 0.0), len(self.psi) - 1 - 1e-12)
        i = int(f)
        a = f - i
        return (1 - a) * self.q[i] + a * self.q[i + 1]


def stick_slip_torque(rate, coulomb, static, v_s):
    """Static friction above the Coulomb level (MuJoCo's frictionloss gives the Coulomb part):
    -(static - coulomb) * exp(-(rate/v_s)^2) * tanh(rate/eps), eps = STICK_SLIP_EPS.
    Zero when static <= coulomb.  Regularised: a smooth sign, so the step stays deterministic."""
    extra = static - coulomb
    if extra <= 0:
        return 0.0
    return -extra * math.exp(-(rate / v_s) ** 2) * math.tanh(rate / STICK_SLIP_EPS)


def _body_xml(gait: Gait, link: int, side: str, p: Params, visual: bool = False) -> str:
    """Nested <body> of ``link`` and everything further out on ``side`` ("head"/"tail").
    visual: the head part coloured apart and the passive joint marked (model_xml)."""
    l0, r0, m0 = p.l0, p.r0, p.m0
    Ia, It = 0.5 * m0 * r0 ** 2, m0 * (3 * r0 ** 2 + l0 ** 2) / 12
    sign = 1.0 if side == "head" else -1.0
    if side == "head":
        joint = link                   # joint `link` is behind head-side link `link`
        pos = "0 0 0" if link == gait.k else f"{l0} 0 0"
        child = link - 1 if link > 1 else None
    else:
        joint = link - 1               # joint link-1 is in front of tail-side link `link`
        pos = f"{-l0} 0 0"
        child = link + 1 if link < gait.n else None
    axis = "0 0 1" if gait.joint_is_yaw[joint] else "0 1 0"
    if joint == gait.k:
        jxml = (f'<joint name="j{joint}" type="hinge" axis="{axis}" damping="{p.damping}" '
                f'frictionloss="{p.friction}"/>')
    else:
        jxml = f'<joint name="j{joint}" type="hinge" axis="{axis}" armature="{p.armature}"/>'
    inner = _body_xml(gait, child, side, p, visual) if child is not None else ""
    look = ""
    if visual:
        look = ' rgba="0.2 0.45 0.85 1"' if side == "head" else ""
        if joint == gait.k:   # a red ball on the passive joint and a rod along its axis
            ax = [float(c) * 3.5 * r0 for c in axis.split()]
            jxml += (f'<site name="passive_joint" type="sphere" size="{1.45 * r0}" rgba="0.9 0.1 0.1 1"/>'
                     f'<site name="passive_axis" type="capsule" size="{0.25 * r0}" rgba="0.9 0.1 0.1 1" '
                     f'fromto="{-ax[0]} {-ax[1]} {-ax[2]} {ax[0]} {ax[1]} {ax[2]}"/>')
    return (f'<body name="link{link}" pos="{pos}">{jxml}'
            f'<inertial pos="{sign * l0 / 2} 0 0" mass="{m0}" diaginertia="{Ia} {It} {It}"/>'
            f'<geom type="capsule" fromto="0 0 0 {sign * l0} 0 0" size="{r0}"{look}/>{inner}</body>')


# What model_xml(visual=True) adds for pictures (nothing that moves: the same qpos, the same
# physics): a checker floor of 10 cm squares, a sun casting shadows, a sky, the head part blue,
# the passive joint a red ball with its axis.
VISUAL_XML = """<visual><headlight ambient="0.25 0.25 0.25" diffuse="0.35 0.35 0.35" specular="0 0 0"/>
    <quality shadowsize="1024"/><map znear="0.01" shadowclip="3"/></visual>
  <asset><texture name="sky" type="skybox" builtin="gradient" rgb1="0.55 0.7 0.9" rgb2="0.95 0.95 1" width="256" height="256"/>
    <texture name="checker" type="2d" builtin="checker" rgb1="0.78 0.78 0.74" rgb2="0.6 0.62 0.64" width="256" height="256" mark="edge" markrgb="0.35 0.35 0.35"/>
    <material name="floor" texture="checker" texrepeat="5 5" texuniform="true" reflectance="0.05"/></asset>"""
SUN_XML = '<light name="sun" directional="true" castshadow="true" pos="0 0 3" dir="0.35 0.45 -1" diffuse="0.75 0.75 0.72"/>'


def model_xml(gait: Gait, visual: bool = False) -> str:
    """The robot's MJCF.  visual: with VISUAL_XML's scenery, for rendering only."""
    p, k, n = gait.p, gait.k, gait.n
    l0, r0, m0 = p.l0, p.r0, p.m0
    Ia, It = 0.5 * m0 * r0 ** 2, m0 * (3 * r0 ** 2 + l0 ** 2) / 12
    head = _body_xml(gait, k, "head", p, visual)
    tail = _body_xml(gait, k + 2, "tail", p, visual)
    look = VISUAL_XML if visual else '<visual><headlight ambient="0.45 0.45 0.45" diffuse="0.6 0.6 0.6"/></visual>'
    # rgba at MuJoCo's own default lets the material's colour show (the geom default is orange)
    floor = 'material="floor" rgba="0.5 0.5 0.5 1"' if visual else 'rgba="0.5 0.6 0.7 1"'
    sun = SUN_XML if visual else ""
    servos = "".join(f'<position name="a{j}" joint="j{j}" kp="{p.servo_kp}" kv="{p.servo_kv}"/>'
                     for j in range(1, n) if j != k)
    lock = f'<position name="lock" joint="j{k}" kp="{LOCK_KP}" kv="{LOCK_KV}"/>'
    return f"""<mujoco model="snake_multibody">
  <option timestep="{p.timestep}" gravity="0 0 {-p.g}" integrator="implicitfast"/>
  {look}
  <default><geom contype="1" conaffinity="0" rgba="0.85 0.55 0.2 1" friction="{p.floor_friction} 0.005 0.0001" condim="3" solref="{p.contact_timeconst} 1"/></default>
  <worldbody>
    <geom name="floor" type="plane" size="0 0 1" pos="0 0 {-r0}" contype="0" conaffinity="1" {floor}/>{sun}
    <body name="link{k + 1}"><freejoint name="root"/>
      <inertial pos="{-l0 / 2} 0 0" mass="{m0}" diaginertia="{Ia} {It} {It}"/>
      <geom type="capsule" fromto="0 0 0 {-l0} 0 0" size="{r0}"/>
      {head}{tail}
    </body>
  </worldbody>
  <actuator>{servos}{lock}</actuator>
</mujoco>"""


def _mat_to_quat(R):
    import mujoco
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).reshape(-1))
    return q


@dataclass
class Snapshot:
    """Everything the next step depends on (for FMU state save/restore)."""
    qpos: np.ndarray
    qvel: np.ndarray
    act: np.ndarray
    ctrl: np.ndarray
    qacc_warmstart: np.ndarray
    psi0: float
    dpsi0: float
    time: float
    extra: dict = field(default_factory=dict)


class MultibodySnake:
    """The simulated robot: build, settle at s_h, then ``step(u, s_h, h)``."""

    def __init__(self, params: Params, k: int = 5):
        import mujoco
        self._mj = mujoco
        params.check(k)
        self.p, self.k = params, k
        self.gait = Gait(params, k)
        self._xml = model_xml(self.gait)
        self.model = mujoco.MjModel.from_xml_string(self._xml)
        self.data = mujoco.MjData(self.model)
        m = self.model
        self.n = self.gait.n
        jid = lambda j: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"j{j}")
        self.qadr = {j: int(m.jnt_qposadr[jid(j)]) for j in range(1, self.n)}
        self.dadr = {j: int(m.jnt_dofadr[jid(j)]) for j in range(1, self.n)}
        self.act_of = {j: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, f"a{j}")
                       for j in range(1, self.n) if j != k}
        self.lock_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_ACTUATOR, "lock")
        self.body_of = {i: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"link{i}")
                        for i in range(1, self.n + 1)}
        self.head_bodies = [self.body_of[i] for i in range(1, k + 1)]
        self.tail_bodies = [self.body_of[i] for i in range(k + 1, self.n + 1)]
        self.root_body = self.body_of[k + 1]
        self._servo_act = np.array([self.act_of[j] for j in sorted(self.act_of)])
        self._servo_joint = np.array(sorted(self.act_of))
        self.psi0 = 0.0
        self.dpsi0 = 0.0
        self.time = 0.0
        self.s_h = self.gait.s_range[0]
        self.tail_start = np.zeros(3)
        self.psi0_start = 0.0
        self.table = None   # GaitTable, built at the first step
        self.last_warning = ""

    # -- equilibrium (the plant's psi0_ref) -----------------------------------
    def psi0_ref(self, s_h):
        """This robot's equilibrium roll at s_h (see GaitTable._equilibrium)."""
        return self._table().psi0_ref(s_h)

    def _table(self):
        if self.table is None:
            # depends on the geometry only; shared by every instance in the process (pure data)
            p = self.p
            key = (self.k, p.n_links, p.l0, p.h_c, p.w_c, p.d_c)
            if key not in _TABLES:
                _TABLES.clear()   # one geometry at a time is the common case; bound the memory
                _TABLES[key] = GaitTable(self.gait)
            self.table = _TABLES[key]
        return self.table

    # -- servo targets ---------------------------------------------------------
    def _set_targets(self, s_h, psi0, exact=False):
        if exact:
            q = self._exact_targets(s_h, psi0)
        else:
            q = self._table()(s_h, psi0)
        self.data.ctrl[self._servo_act] = q[self._servo_joint]

    def _exact_targets(self, s_h, psi0):
        """Targets straight from the gait generator (placing the robot, settling); a
        LocalTailFitTable set as ``table`` is its own generator."""
        if isinstance(self.table, LocalTailFitTable):
            return self.table(s_h, psi0)
        return self.gait.joint_angles(s_h, psi0)

    def _set_lock(self, on: bool, target: float = 0.0):
        m, a = self.model, self.lock_id
        kp, kv = (LOCK_KP, LOCK_KV) if on else (0.0, 0.0)
        m.actuator_gainprm[a, 0] = kp
        m.actuator_biasprm[a, 1] = -kp
        m.actuator_biasprm[a, 2] = -kv
        self.data.ctrl[a] = target

    # -- initialisation --------------------------------------------------------
    def reset(self, s_h, theta=0.0, psi0=0.0, dtheta=0.0, dpsi0=0.0, t0=0.0):
        """Place the robot in the gait shape at (s_h, psi0), let it settle with the passive joint
        held at theta, then release it with rate dtheta."""
        mj, d = self._mj, self.data
        self.gait.check_s_h(s_h)
        for name, v in (("theta", theta), ("psi0", psi0), ("dtheta", dtheta), ("dpsi0", dpsi0), ("t0", t0)):
            if not math.isfinite(v):
                raise MultibodyError(f"start value {name} = {v} is not finite")
        mj.mj_resetData(self.model, d)
        q = self._exact_targets(s_h, psi0)
        J0, R_root, _ = self.gait.root_frames(np.array([s_h]), np.array([psi0]))
        d.qpos[0:3] = J0[0]
        d.qpos[3:7] = _mat_to_quat(R_root[0])
        for j in range(1, self.n):
            d.qpos[self.qadr[j]] = theta if j == self.k else q[j]
        self._set_targets(s_h, psi0, exact=True)
        self._set_lock(True, theta)
        mj.mj_forward(self.model, d)
        self.last_warning = ""
        with self._quiet_warnings():
            for _ in range(int(round(self.p.settle_time / self.model.opt.timestep))):
                mj.mj_step(self.model, d)
        self._check("settling", t0)
        # what holding the passive joint took: the gravity (and posture) torque about it
        self.settle_lock_torque = float(d.actuator_force[self.lock_id])
        if self.p.gait_rate_start != 0.0:
            self._start_moving(s_h, psi0, t0)
        self._set_lock(self.p.passive_locked == 1.0, theta)
        d.qvel[self.dadr[self.k]] += dtheta
        d.time = t0
        self.time, self.s_h, self.psi0, self.dpsi0 = t0, s_h, psi0, dpsi0
        mj.mj_forward(self.model, d)
        self.tail_start = self._tail_centre()
        self.psi0_start = psi0

    def _start_moving(self, s_h, psi0, t0):
        """Give the settled robot the velocities of the gait moving at gait_rate_start.

        Why: s_h is quasi-static in the simplified model, but on the robot the gait turns link
        k+1 (it follows the head's first chord along the curve, ~v/r_c = 0.37 rad/s at the
        paper's 0.05 m/s): a head released at rest lags behind it, a passive-joint rate of
        ~-0.4 rad/s within 2 ms of the start (measured), a kick the paper's controllers are not
        designed for.  A robot whose gait is already under way has its head moving with it.
        The velocities are those of the robot driven along the gait for GAIT_START_PROBE, the
        passive joint held; the positions stay the settled ones at s_h."""
        mj, m, d = self._mj, self.model, self.data
        qpos, act, ctrl, warm = d.qpos.copy(), d.act.copy(), d.ctrl.copy(), d.qacc_warmstart.copy()
        lo, hi = self.gait.s_range
        rate = self.p.gait_rate_start
        n = max(1, int(round(GAIT_START_PROBE / m.opt.timestep)))
        with self._quiet_warnings():
            for i in range(n):
                s = s_h + rate * (i + 0.5) * m.opt.timestep
                self._set_targets(min(max(s, lo), hi), psi0)
                mj.mj_step(m, d)
        self._check("the start of the gait", t0)
        qvel = d.qvel.copy()
        d.qpos[:], d.act[:], d.ctrl[:], d.qacc_warmstart[:] = qpos, act, ctrl, warm
        d.qvel[:] = qvel
        self._set_targets(s_h, psi0, exact=True)

    def measured_equilibrium(self, s_values, iterations=6, step=0.05, tol=1e-3, settle_time=None, start=None):
        """(psi0, residual torque) where the settled robot needs no torque to hold theta = 0, at
        each s_h: secant iterations from the kinematic psi0_ref, one settling per evaluation.
        It differs from psi0_ref because the robot does not settle exactly into the kinematic
        shape (at s_h near k*l0 link k+1, laid along the head's rising first chord, presses into
        the ground and lifts the body ~2 cm).  Slow: calibration only, not used by the FMU.
        settle_time overrides the parameter for these settlings: at rolls above ~1 rad the
        robot placed in the gait shape is still rocking into its stance after the default
        0.5 s (joint rates up to 1.4 rad/s, holding torque off by up to 0.5 N.m, measured at
        s_h = 0.46 m); 1.5 s settles it.  start: the first roll at each s_h (default: psi0_ref)."""
        saved = self.p
        if settle_time is not None:
            self.p = replace(self.p, settle_time=float(settle_time))
        try:
            return self._measured_equilibrium(s_values, iterations, step, tol, start)
        finally:
            self.p = saved

    def _measured_equilibrium(self, s_values, iterations, step, tol, start):
        psis, residuals = [], []
        for n, s_h in enumerate(s_values):
            a = self.psi0_ref(s_h) if start is None else float(start[n])
            self.reset(s_h, psi0=a)
            fa = self.settle_lock_torque
            b = a + step
            self.reset(s_h, psi0=b)
            fb = self.settle_lock_torque
            for _ in range(iterations):
                if abs(fb) < tol or fb == fa:
                    break
                a, b, fa = b, b - fb * (b - a) / (fb - fa), fb
                self.reset(s_h, psi0=b)
                fb = self.settle_lock_torque
            psis.append(b)
            residuals.append(fb)
        return np.array(psis), np.array(residuals)

    def _quiet_warnings(self):
        """MuJoCo's own warnings (its instability warning before it resets the data) go to
        stderr and MUJOCO_LOG.TXT in the working directory by default; while this robot steps
        they are kept for the error message instead, and the host's handler is put back."""
        robot = self

        class _Quiet:
            def __enter__(self):
                self.previous = robot._mj.get_mju_user_warning()
                robot._mj.set_mju_user_warning(robot._on_warning)

            def __exit__(self, *exc):
                robot._mj.set_mju_user_warning(self.previous)
                return False
        return _Quiet()

    def _on_warning(self, message):
        self.last_warning = str(message).strip()

    def _check(self, when, t):
        d = self.data
        bad = [w for w in (self._mj.mjtWarning.mjWARN_BADQACC, self._mj.mjtWarning.mjWARN_BADQPOS,
                           self._mj.mjtWarning.mjWARN_BADQVEL) if d.warning[w].number > 0]
        if bad or not (np.all(np.isfinite(d.qpos)) and np.all(np.isfinite(d.qvel))):
            raise MultibodyError(f"MuJoCo simulation diverged during {when} from t = {t:.6g} s "
                                 f"({self.last_warning or 'non-finite state'}; roll rate {self.dpsi0:.3g} rad/s)")

    # -- time stepping ---------------------------------------------------------
    def step(self, u, s_h, h):
        """Advance by h with u (roll acceleration) and s_h held; raises MultibodyError, the state
        untouched, on bad input."""
        mj, m, d = self._mj, self.model, self.data
        if not math.isfinite(u):
            raise MultibodyError(f"u = {u!r} is not finite")
        self.gait.check_s_h(s_h)
        if not (math.isfinite(h) and h > 0):
            raise MultibodyError(f"communication step {h!r} s must be positive")
        if self.p.roll_acc_limit > 0:   # the robot's roll acceleration limit (psi0 integrates it)
            u = min(max(u, -self.p.roll_acc_limit), self.p.roll_acc_limit)
        if self.p.roll_rate_limit > 0:  # and its roll rate limit, reached at the end of the step
            lim = self.p.roll_rate_limit
            u = min(max(u, (-lim - self.dpsi0) / h), (lim - self.dpsi0) / h)
        n_sub = max(1, math.ceil(h / self.p.timestep - 1e-9))
        dt = h / n_sub
        m.opt.timestep = dt
        psi, dpsi = self.psi0, self.dpsi0
        kp = self.k
        half = dt / 2
        self.last_warning = ""
        with self._quiet_warnings():
            for _ in range(n_sub):
                # targets for the middle of this MuJoCo step (the roll integrated exactly)
                self._set_targets(s_h, psi + dpsi * half + 0.5 * u * half * half)
                rate = d.qvel[self.dadr[kp]]
                d.qfrc_applied[self.dadr[kp]] = stick_slip_torque(rate, self.p.friction, self.p.static_friction,
                                                                  self.p.stribeck_velocity)
                mj.mj_step(m, d)
                psi, dpsi = psi + dpsi * dt + 0.5 * u * dt * dt, dpsi + u * dt
        self._check("a step", self.time)
        self.psi0, self.dpsi0, self.s_h = psi, dpsi, s_h
        self.time += h

    # -- outputs ----------------------------------------------------------------
    @property
    def theta(self):
        return float(self.data.qpos[self.qadr[self.k]])

    @property
    def dtheta(self):
        return float(self.data.qvel[self.dadr[self.k]])

    def head_z(self):
        """Height of the head part's centre of mass (centre line at rest is z = 0)."""
        return float(np.mean(self.data.xipos[self.head_bodies, 2]))

    def _tail_centre(self):
        return np.mean(self.data.xipos[self.tail_bodies], axis=0).copy()

    def tail_shift(self):
        """(sideways y, fore-aft x) displacement of the tail's centre of mass since the start (m)."""
        c = self._tail_centre() - self.tail_start
        return float(c[1]), float(c[0])

    def tail_slip(self):
        """Sideways tail displacement minus the simplified model's rolling without slip,
        -r0*(psi0 - psi0_start) (m)."""
        return self.tail_shift()[0] + self.p.r0 * (self.psi0 - self.psi0_start)

    def servo_error(self):
        q = self.data.qpos[[self.qadr[j] for j in self._servo_joint]]
        return float(np.max(np.abs(q - self.data.ctrl[self._servo_act])))

    # -- FMU state ----------------------------------------------------------------
    def snapshot(self) -> Snapshot:
        d = self.data
        return Snapshot(d.qpos.copy(), d.qvel.copy(), d.act.copy(), d.ctrl.copy(), d.qacc_warmstart.copy(),
                        self.psi0, self.dpsi0, self.time,
                        {"s_h": self.s_h, "tail_start": self.tail_start.copy(), "psi0_start": self.psi0_start,
                         "d_time": d.time})

    def restore(self, s: Snapshot) -> None:
        d = self.data
        d.qpos[:], d.qvel[:], d.act[:], d.ctrl[:] = s.qpos, s.qvel, s.act, s.ctrl
        d.qacc_warmstart[:] = s.qacc_warmstart
        self.psi0, self.dpsi0, self.time = s.psi0, s.dpsi0, s.time
        self.s_h, self.tail_start, self.psi0_start = s.extra["s_h"], s.extra["tail_start"].copy(), s.extra["psi0_start"]
        d.time = s.extra["d_time"]
        self._mj.mj_forward(self.model, d)
