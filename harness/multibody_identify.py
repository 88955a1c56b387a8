"""The multibody robot against the paper's assumption, and the controller's model identified from it.

The paper's model (Section 3) assumes that rolling does not change the body's shape but only
moves the robot sideways, the grounded part acting as a cart (it moves by -r0 per radian of
roll).  ``gait_along(points)`` measures, at each s_h of a grid over [k*l0, 2*pi*r_c], the robot
released at its own settled equilibrium (``MultibodySnake.measured_equilibrium``):

* the tail on the ground: the centre line of the links the reference puts on the ground lines,
  settled (lift: highest above the rest height z = 0; penetration: deepest below it) and in the
  gait shape itself (``Gait.ground_contact``, at the equilibrium and the worst over +-ROLL_BAND);
* the base (link k+1, the passive joint's) per radian of commanded roll in a roll step: its
  sideways (Y) motion against the cart's -r0, and its rocking (rotation about the two axes
  across the passive axis, against the gait generator's frame);
* the roll-step response of theta against the simplified model's (the input-gain ratio);
* the settled equilibrium psi0_d against the simplified model's;
* the controller's four-state model identified from the robot: theta'' = a1*theta +
  a2*(psi0 - psi0_d) + a3*dtheta + a4*dpsi0 + b*u + c, fitted by output error (theta over
  IDENT_WINDOW) over the FIT_EXPERIMENTS, each from the same settled snapshot; checked on
  the CHECK_EXPERIMENTS the fit did not see (one-step error of dtheta and 50-ms-ahead error of
  theta, beside the simplified model's on the same data);
* the unstable mode's input gain from the roll g = b + a4/lambda + a2/lambda^2 (lambda the
  unstable pole of theta'' = a1*theta + a3*dtheta) for both models.

The grid runs in a process pool (2 workers) and is cached (``cache_dir``, keyed by the core's
source, the parameters and the grid).
"""
from __future__ import annotations

import hashlib
import json
import math
import os
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

K = 5
# Part of the cache key with the core's source: change it with any change to what is measured.
MEASUREMENT_VERSION = "1"
DT = 1e-3
SETTLE = 1.5                  # s: settling per equilibrium evaluation (as validate's table)
ROLL_STEP, ROLL_STEP_TIME = 0.1, 0.1      # rad, s: bang-bang roll step (as validate's)
STEP_WINDOW = 0.15            # s: the roll step and a little after, for the ratio and the base
IDENT_WINDOW = 0.2            # s: each fit experiment
CHECK_WINDOW = 0.12           # s: each check experiment
PREDICT_AHEAD = 0.05          # s: the check's multi-step prediction horizon
ROLL_BAND = 0.3               # rad: rolls around the equilibrium where the gait shape's contact is checked
DTHETA_KICK = 0.2             # rad/s
SINE_ACC = 20.0               # rad/s2, 10 Hz
# name: u(t) and a passive-joint rate kick at the release
FIT_EXPERIMENTS = ("free", "kick+", "kick-", "roll+", "roll-", "sine10")
CHECK_EXPERIMENTS = ("ramp", "sine4")


def _law(name):
    a = 4 * ROLL_STEP / ROLL_STEP_TIME ** 2
    bang = lambda t, s=1.0: s * (a if t < ROLL_STEP_TIME / 2 else (-a if t < ROLL_STEP_TIME else 0.0))  # noqa: E731
    return {"free": (lambda t: 0.0, 0.0), "kick+": (lambda t: 0.0, DTHETA_KICK),
            "kick-": (lambda t: 0.0, -DTHETA_KICK), "roll+": (bang, 0.0), "roll-": (lambda t: bang(t, -1.0), 0.0),
            "sine10": (lambda t: SINE_ACC * math.sin(2 * math.pi * 10 * t), 0.0),
            # unseen: a roll ramp (rate up to 0.6 rad/s and held) and a 4 Hz sine
            "ramp": (lambda t: 10.0 if t < 0.06 else 0.0, 0.0),
            "sine4": (lambda t: 12.0 * math.sin(2 * math.pi * 4 * t), 0.1)}[name]


def _run(snake, start, name, window):
    """One experiment from the snapshot: arrays t, theta, psi0, dtheta, dpsi0, u; the base's
    position and frame at STEP_WINDOW; the tail's grounded centre line heights (min, max)."""
    law, kick = _law(name)
    snake.restore(start)
    snake.data.qvel[snake.dadr[snake.k]] += kick
    snake._mj.mj_forward(snake.model, snake.data)
    n = int(round(window / DT))
    rows = [(0.0, snake.theta, snake.psi0, snake.dtheta, snake.dpsi0, law(0.0))]
    base = None
    zmin, zmax = math.inf, -math.inf
    for i in range(n):
        u = law(i * DT)
        snake.step(u, snake.s_h, DT)
        rows.append(((i + 1) * DT, snake.theta, snake.psi0, snake.dtheta, snake.dpsi0, law((i + 1) * DT)))
        z = snake.data.xipos[snake._grounded_bodies, 2]
        zmin, zmax = min(zmin, float(z.min())), max(zmax, float(z.max()))
        if abs((i + 1) * DT - STEP_WINDOW) < DT / 2:
            base = (snake.data.xpos[snake.root_body].copy(), snake.data.xmat[snake.root_body].reshape(3, 3).copy(),
                    snake.psi0, snake.theta)
    return np.array(rows), base, (zmin, zmax)


def _simulate_theta(coef, r, psi_eq, dtheta0):
    """theta of the four-state model along run r: the roll (psi0, dpsi0, u) as measured (it is
    commanded), theta and dtheta from their start (dtheta0) by the exact discretisation of the
    theta rows over each step."""
    from scipy.linalg import expm
    a1, a2, a3, a4, b, c = coef
    t, th, ps, dth, dps, u = r.T
    M = np.zeros((3, 3))
    M[0, 1], M[1, 0], M[1, 1], M[1, 2] = 1.0, a1, a3, 1.0
    E = expm(M * DT)
    Phi, Gam = E[:2, :2], E[:2, 2]
    w = a2 * (ps - psi_eq) + a4 * dps + b * u + c     # the theta'' terms the roll drives, per step
    z = np.array([th[0], dtheta0])
    out = np.empty(len(t))
    out[0] = z[0]
    for i in range(len(t) - 1):
        z = Phi @ z + Gam * w[i]
        out[i + 1] = z[0]
    return out


def _fit(runs, psi_eq, start):
    """Output-error least squares: the model's theta against the measured one over every run,
    from each run's measured start (its dtheta fitted too: the measured rate jitters by ~0.07
    rad/s), from ``start`` (the simplified model's coefficients).  Returns the coefficients
    (a1, a2, a3, a4, b, c) and the share of theta's variation over the runs it explains.
    Output error, not equation error: the rate's millisecond jitter (servo and contact modes the
    four states do not have) dominates the changes of dtheta over short windows, and a fit of
    those turns the unstable passive joint into a stable oscillator."""
    from scipy.optimize import least_squares
    scale = max(float(np.sqrt(np.mean(np.concatenate([r[:, 1] - r[0, 1] for r in runs]) ** 2))), 1e-6)

    def residual(x):
        coef, d0 = x[:6], x[6:]
        return np.concatenate([(_simulate_theta(coef, r, psi_eq, d) - r[:, 1]) / scale for r, d in zip(runs, d0)])

    x0 = np.concatenate([start, [r[0, 3] for r in runs]])
    sol = least_squares(residual, x0, x_scale=np.concatenate([np.abs(start) + 1.0, np.full(len(runs), 0.1)]))
    sse = float(np.sum((sol.fun * scale) ** 2))
    sst = float(np.sum(np.concatenate([r[:, 1] - r[:, 1].mean() for r in runs]) ** 2))
    return sol.x[:6], 1.0 - sse / max(sst, 1e-300)


def _linear(coef):
    """(A, B, bias) of the four-state model x = [theta, psi0 - psi0_d, dtheta, dpsi0]."""
    a1, a2, a3, a4, b, c = coef
    A = np.array([[0, 0, 1, 0], [0, 0, 0, 1], [a1, a2, a3, a4], [0, 0, 0, 0]], float)
    return A, np.array([0, 0, b, 1.0]), np.array([0, 0, c, 0.0])


def _discrete(A, B, bias, dt):
    from scipy.linalg import expm
    M = np.zeros((6, 6))
    M[:4, :4], M[:4, 4], M[:4, 5] = A, B, bias
    E = expm(M * dt)
    return E[:4, :4], E[:4, 4], E[:4, 5]


def _predict_errors(runs, psi_eq, coef):
    """RMS one-step error of dtheta and PREDICT_AHEAD-ahead error of theta over the runs."""
    Ad, Bd, cd = _discrete(*_linear(coef), DT)
    h = int(round(PREDICT_AHEAD / DT))
    one, ahead = [], []
    for r in runs:
        t, th, ps, dth, dps, u = r.T
        x = np.stack([th, ps - psi_eq, dth, dps], axis=1)
        pred = x[:-1] @ Ad.T + np.outer(u[:-1], Bd) + cd
        one.append(pred[:, 2] - x[1:, 2])
        for i in range(0, len(t) - h, 5):
            z = x[i].copy()
            for m in range(h):
                z = Ad @ z + Bd * u[i + m] + cd
            ahead.append(z[0] - x[i + h, 0])
    rms = lambda e: float(np.sqrt(np.mean(np.concatenate([np.atleast_1d(v) for v in e]) ** 2)))  # noqa: E731
    return rms(one), rms(ahead)


def input_gain_at_unstable_pole(a1, a2, a3, a4, b):
    """(lambda, g): the pole of theta'' = a1*theta + a3*dtheta with the largest real part, if that
    is positive (else (None, None)), and the roll's input gain on that mode,
    g = b + a4/lambda + a2/lambda^2.  Both are complex where the mode is a growing oscillation
    (a1 < 0 with negative damping: the fit's answer where the robot rocks on its contacts)."""
    lam = max(np.roots([1.0, -a3, -a1]), key=lambda r: r.real)
    if not lam.real > 0:
        return None, None
    if abs(lam.imag) < 1e-12:
        lam = float(lam.real)
    return lam, b + a4 / lam + a2 / lam ** 2


def mode_gain(coef) -> dict:
    """input_gain_at_unstable_pole as plain numbers: growth rate (Re lambda), frequency
    (|Im lambda| / 2 pi, 0 for a real pole), g (real pole) or |g| and its phase (oscillation)."""
    lam, g = input_gain_at_unstable_pole(*[coef[n] for n in ("a1", "a2", "a3", "a4", "b")])
    if lam is None:
        return {"growth": None, "frequency_hz": None, "g": None, "g_abs": None, "g_phase": None}
    oscillating = isinstance(lam, complex)
    return {"growth": float(lam.real), "frequency_hz": float(abs(lam.imag) / (2 * math.pi)) if oscillating else 0.0,
            "g": None if oscillating else float(g), "g_abs": float(abs(g)),
            "g_phase": float(np.angle(g)) if oscillating else (0.0 if g >= 0 else math.pi)}


def _simplified(model, s_h):
    """The simplified model's four-state coefficients at s_h (its own equilibrium)."""
    A, B = model.linearize(s_h)
    A, B = np.asarray(A, float), np.asarray(B, float).reshape(-1)
    return np.array([A[2, 0], A[2, 1], A[2, 2], A[2, 3], B[2], 0.0])


def _simplified_roll_step(model, s_h, n):
    """theta of the simplified model at n*DT after the roll step, minus without (RK4)."""
    law, _ = _law("roll+")
    out = {}
    for label, f_u in (("step", law), ("none", lambda t: 0.0)):
        x = np.array([0.0, float(model.psi0_ref(s_h)), 0.0, 0.0])
        for i in range(n):
            u = f_u(i * DT)
            f = lambda z: np.asarray(model.rhs(z, u=u, s_h=s_h), float).reshape(-1)  # noqa: E731
            k1 = f(x); k2 = f(x + DT / 2 * k1); k3 = f(x + DT / 2 * k2); k4 = f(x + DT * k3)  # noqa: E702
            x = x + DT / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out[label] = x[0]
    return out["step"] - out["none"]


def measure_point(s_h: float, params: dict | None = None) -> dict:
    """Everything of the module docstring at one s_h (one worker's job)."""
    from scipy.spatial.transform import Rotation

    from fmu_src.model import SnakeModel
    from fmu_src.multibody.snake_multibody_core import MultibodySnake, MultibodyError, Params
    snake = MultibodySnake(Params(**dict(params or {}, settle_time=SETTLE)), K)
    model = SnakeModel(k=K)
    (psi_eq,), (residual,) = snake.measured_equilibrium([s_h], iterations=10, tol=1e-4)
    snake.reset(s_h, psi0=psi_eq)
    gait = snake.gait
    _, grounded = gait.tail_points(np.array([s_h]), np.array([psi_eq]))
    snake._grounded_bodies = [snake.body_of[snake.k + 1 + i] for i in range(len(grounded[0]) - 1)
                              if grounded[0, i] and grounded[0, i + 1]]   # both ends on a line
    z = snake.data.xipos[snake._grounded_bodies, 2]
    row = {"s_h": float(s_h), "psi0_d_multibody": float(psi_eq), "psi0_d_simplified": float(model.psi0_ref(s_h)),
           "equilibrium_residual_nm": float(residual), "settled_tail_lift_m": float(max(z.max(), 0.0)),
           "settled_tail_penetration_m": float(max(-z.min(), 0.0))}
    rolls = psi_eq + np.linspace(-ROLL_BAND, ROLL_BAND, 13)
    pen, err = gait.ground_contact(np.full(len(rolls), s_h), rolls)
    pen_eq, err_eq = gait.ground_contact(np.array([s_h]), np.array([psi_eq]))
    row.update(gait_penetration_eq_m=float(pen_eq[0]), gait_line_error_eq_m=float(err_eq[0]),
               gait_penetration_band_m=float(pen.max()), gait_line_error_band_m=float(err.max()))
    start = snake.snapshot()
    runs, check, bases, zr = {}, {}, {}, []
    try:
        for name in FIT_EXPERIMENTS:
            runs[name], bases[name], z = _run(snake, start, name, IDENT_WINDOW)
            zr.append(z)
        for name in CHECK_EXPERIMENTS:
            check[name], _, _ = _run(snake, start, name, CHECK_WINDOW)
    except MultibodyError as exc:
        row["failed"] = str(exc)
        return row
    row["moving_tail_lift_m"] = float(max(max(z[1] for z in zr), 0.0))
    row["moving_tail_penetration_m"] = float(max(-min(z[0] for z in zr), 0.0))
    # the roll step: theta, the base's sideways motion and rocking per radian, against no step
    (p1, R1, psi1, th1), (p0, R0, psi0_, th0) = bases["roll+"], bases["free"]
    roll = psi1 - psi0_
    _, ref1, _ = gait.root_frames(np.array([s_h]), np.array([psi1]))
    _, ref0, _ = gait.root_frames(np.array([s_h]), np.array([psi0_]))
    rock = (Rotation.from_matrix(ref1[0].T @ R1).as_rotvec() - Rotation.from_matrix(ref0[0].T @ R0).as_rotvec()) / roll
    d_sm = _simplified_roll_step(model, s_h, int(round(STEP_WINDOW / DT)))
    row.update(base_sideways_per_roll_m=float((p1 - p0)[1] / roll), cart_sideways_per_roll_m=-snake.p.r0,
               base_rocking_per_roll=float(np.hypot(rock[0], rock[1])), base_turn_per_roll=float(rock[2]),
               roll_step_multibody_rad=float(th1 - th0), roll_step_simplified_rad=float(d_sm),
               roll_step_ratio=float((th1 - th0) / d_sm) if d_sm else None)
    sim = _simplified(model, s_h)
    coef, explained = _fit(list(runs.values()), psi_eq, sim)
    row["identified"] = dict(zip(("a1", "a2", "a3", "a4", "b", "c"), map(float, coef)), explained=explained)
    row["simplified"] = dict(zip(("a1", "a2", "a3", "a4", "b"), map(float, sim[:5])))
    for label, c in (("identified", coef), ("simplified", sim)):
        one, ahead = _predict_errors(list(check.values()), psi_eq, c)
        row[label].update(check_one_step_dtheta_rms=one, check_ahead_theta_rms=ahead)
        # controllability of (A, B) for the four states (det of [B, AB, A^2B, A^3B])
        A, B, _ = _linear(c)
        row[label]["det_controllability"] = float(np.linalg.det(np.stack([B, A @ B, A @ A @ B, A @ A @ A @ B], 1)))
    return row


def _cache_key(grid, params) -> str:
    """What the measurement depends on: the robot's physics model (its MJCF without the scenery of
    pictures), the code that generates the gait and steps the robot, this module's
    MEASUREMENT_VERSION, the parameters and the grid."""
    import inspect

    from fmu_src.multibody import snake_multibody_core as core
    p = core.Params(**dict(params or {}, settle_time=SETTLE))
    h = hashlib.sha256(core.model_xml(core.Gait(p, K)).encode())
    for part in (core.Gait, core.GaitTable, core.MultibodySnake, core.stick_slip_torque):
        h.update(inspect.getsource(part).encode())
    h.update(MEASUREMENT_VERSION.encode())
    h.update(json.dumps({"grid": [round(float(s), 9) for s in grid], "params": params or {}}, sort_keys=True).encode())
    return h.hexdigest()[:16]


def default_cache_dir() -> Path:
    return Path(os.environ.get("SNAKE_CACHE_DIR", Path.home() / ".cache" / "snake-passive-joint"))


def gait_along(points: int = 41, params: dict | None = None, workers: int = 2, cache_dir: Path | None = None,
               log=print) -> list[dict]:
    """measure_point over ``points`` s_h from k*l0 to 2*pi*r_c (cached)."""
    from fmu_src.multibody.snake_multibody_core import Gait, Params
    lo, hi = Gait(Params(), K).s_range
    grid = np.linspace(lo, hi - 1e-9, points)
    cache = Path(cache_dir or default_cache_dir()) / f"multibody_gait_{_cache_key(grid, params)}.json"
    if cache.is_file():
        log(f"  (cached: {cache})")
        rows = json.loads(cache.read_text())
    else:
        import multiprocessing
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            rows = list(pool.map(measure_point, grid, [params] * len(grid)))
        cache.parent.mkdir(parents=True, exist_ok=True)
        cache.write_text(json.dumps(rows, indent=1))
    for row in rows:   # the unstable mode from the coefficients (not cached: derived)
        for label in ("identified", "simplified"):
            if label in row:
                for stale in ("unstable_pole", "g"):
                    row[label].pop(stale, None)
                row[label].update(mode_gain(row[label]))
    return rows


def identified_tables(rows):
    """(s_h grid, {name: values}) of the identified model along the gait: a1..a4, b and its
    equilibrium psi0_d = settled psi0 - c/a2 (where the fitted bias c is balanced by the roll),
    from the rows of gait_along that have a fit."""
    good = [r for r in rows if "identified" in r]
    s = np.array([r["s_h"] for r in good])
    tables = {n: np.array([r["identified"][n] for r in good]) for n in ("a1", "a2", "a3", "a4", "b")}
    tables["psi0_d"] = np.array([r["psi0_d_multibody"] - r["identified"]["c"] / r["identified"]["a2"]
                                 for r in good])
    return s, tables


def identified_model_functions(base, rows):
    """The controller's model (controller.ModelFunctions) identified from the multibody:
    theta'' = a1*theta + a2*(psi0 - psi0_d) + a3*dtheta + a4*dpsi0 + b*u, psi0'' = u, every
    coefficient and psi0_d piecewise linear in s_h over the identification grid (held at the ends).
    G is [base G with psi0_d replaced, a1, a2, a3, a4, b], so every controller builder (exact,
    lean, Riccati sweep) takes it as it takes the simplified model."""
    import casadi as ca

    from controller.model_functions import ModelFunctions
    lo, hi = base.s_h_range_values
    idx, ng = base.g_psi0_ref, base.n_geometry
    grid, tables = identified_tables(rows)
    padded = np.concatenate(([min(lo, grid[0]) - 1.0], grid, [max(hi, grid[-1]) + 1.0]))

    def table(s, values):
        return ca.pw_lin(s, ca.DM(padded), ca.DM(np.concatenate(([values[0]], values, [values[-1]]))))

    s, p = ca.SX.sym("s_h"), ca.SX.sym("p", base.p.size)
    G = base.geometry(s, p)
    names = ("a1", "a2", "a3", "a4", "b")
    G_id = ca.vertcat(G[:idx], table(s, tables["psi0_d"]), G[idx + 1:], *[table(s, tables[n]) for n in names])
    geometry = ca.Function("geometry", [s, p], [G_id], ["s_h", "p"], ["G"])
    x, u, Gs = ca.SX.sym("x", 4), ca.SX.sym("u"), ca.SX.sym("G", ng + len(names))
    a1, a2, a3, a4, b = (Gs[ng + i] for i in range(len(names)))
    xdot = ca.vertcat(x[2], x[3], a1 * x[0] + a2 * (x[1] - Gs[idx]) + a3 * x[2] + a4 * x[3] + b * u, u)
    dynamics = ca.Function("dynamics", [x, u, Gs, p], [xdot], ["x", "u", "G", "p"], ["xdot"])
    ode_expr = dynamics(x, u, geometry(s, p), p)
    ode = ca.Function("ode", [x, u, s, p], [ode_expr], ["x", "u", "s_h", "p"], ["xdot"])
    at_eq = ca.vertcat(0, G_id[idx], 0, 0, 0)
    A = ca.substitute(ca.jacobian(ode_expr, x), ca.vertcat(x, u), at_eq)
    B = ca.substitute(ca.jacobian(ode_expr, u), ca.vertcat(x, u), at_eq)
    linearize = ca.Function("linearize", [s, p], [A, B], ["s_h", "p"], ["A", "B"])
    return ModelFunctions(geometry, dynamics, ode, linearize, base.s_h_range, base.p, base.k, idx,
                          base.parameter_names, base.constraints, base.constraint_messages)._checked()
