"""The multibody robot against the paper's assumption, beside the controller's model identified from it.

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
* the controller's four-state model identified from the robot and its unstable mode's input
  gain g = b + a4/lambda + a2/lambda^2, for it and for the simplified model: not measured here
  but taken from the one identification, ``fmu_src.multibody.identification`` (its table along
  the same grid, cached by it; docs/identified-model.md).

The gait measurements run in a process pool (2 workers) and are cached (``cache_dir``, keyed by
the core's physics, the parameters and the grid); the identification keeps its own cache.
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
MEASUREMENT_VERSION = "2"
DT = 1e-3
SETTLE = 1.5                  # s: settling per equilibrium evaluation (as validate's table)
ROLL_STEP, ROLL_STEP_TIME = 0.1, 0.1      # rad, s: bang-bang roll step (as validate's)
STEP_WINDOW = 0.15            # s: the roll step and a little after, for the ratio and the base
EXPERIMENT_WINDOW = 0.2       # s: each motion experiment (the tail's heights while moving)
ROLL_BAND = 0.3               # rad: rolls around the equilibrium where the gait shape's contact is checked
DTHETA_KICK = 0.2             # rad/s
SINE_ACC = 20.0               # rad/s2, 10 Hz
# name: u(t) and a passive-joint rate kick at the release
EXPERIMENTS = ("free", "kick+", "kick-", "roll+", "roll-", "sine10")


def _law(name):
    a = 4 * ROLL_STEP / ROLL_STEP_TIME ** 2
    bang = lambda t, s=1.0: s * (a if t < ROLL_STEP_TIME / 2 else (-a if t < ROLL_STEP_TIME else 0.0))  # noqa: E731
    return {"free": (lambda t: 0.0, 0.0), "kick+": (lambda t: 0.0, DTHETA_KICK),
            "kick-": (lambda t: 0.0, -DTHETA_KICK), "roll+": (bang, 0.0), "roll-": (lambda t: bang(t, -1.0), 0.0),
            "sine10": (lambda t: SINE_ACC * math.sin(2 * math.pi * 10 * t), 0.0)}[name]


def _run(snake, start, name, window):
    """One motion experiment from the snapshot: the base's position and frame (and psi0, theta) at
    STEP_WINDOW; the tail's grounded centre line heights over the run (min, max)."""
    law, kick = _law(name)
    snake.restore(start)
    snake.data.qvel[snake.dadr[snake.k]] += kick
    snake._mj.mj_forward(snake.model, snake.data)
    base = None
    zmin, zmax = math.inf, -math.inf
    for i in range(int(round(window / DT))):
        snake.step(law(i * DT), snake.s_h, DT)
        z = snake.data.xipos[snake._grounded_bodies, 2]
        zmin, zmax = min(zmin, float(z.min())), max(zmax, float(z.max()))
        if abs((i + 1) * DT - STEP_WINDOW) < DT / 2:
            base = (snake.data.xpos[snake.root_body].copy(), snake.data.xmat[snake.root_body].reshape(3, 3).copy(),
                    snake.psi0, snake.theta)
    return base, (zmin, zmax)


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
    """The gait against the assumption at one s_h (the module docstring's list; one worker's job)."""
    from scipy.spatial.transform import Rotation

    from fmu_src.model.snake_model import SnakeModel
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
    bases, zr = {}, []
    try:
        for name in EXPERIMENTS:
            bases[name], z = _run(snake, start, name, EXPERIMENT_WINDOW)
            zr.append(z)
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


def identified_table(points: int = 41, params: dict | None = None, workers: int = 2) -> dict:
    """The controller's model identified from the multibody at ``points`` s_h (the library's
    table, ``fmu_src.multibody.identification.identify_gait``, cached by it)."""
    from fmu_src.multibody import identification as idf
    from fmu_src.multibody.snake_multibody_core import Params
    return idf.identify_gait(Params(**(params or {})), points, jobs=workers)


def _model_figures(A, B, **scores) -> dict:
    """A four-state model as the report shows it: a1..a4, b, its unstable mode and g."""
    from fmu_src.multibody import identification as idf
    A, B = np.asarray(A, float), np.asarray(B, float)
    return dict(zip(("a1", "a2", "a3", "a4", "b"), map(float, [*A[2], B[2]])), **scores, **idf.mode_gain(A, B))


def gait_along(points: int = 41, params: dict | None = None, workers: int = 2, cache_dir: Path | None = None,
               log=print) -> list[dict]:
    """measure_point over ``points`` s_h from k*l0 to 2*pi*r_c (cached), each row with the
    identified and the simplified four-state model there (``identified``, ``simplified``: a1..a4,
    b, the unstable mode and g; the identified one's VAF of theta on the fit's and on unseen core
    responses)."""
    from fmu_src.model.snake_model import SnakeModel
    from fmu_src.multibody import identification as idf
    from fmu_src.multibody.snake_multibody_core import Params
    grid = idf.gait_points(Params(**(params or {})), points)   # the identification's grid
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
    table = identified_table(points, params, workers)
    model = SnakeModel(k=K)
    for row, ident in zip(rows, table["rows"]):
        if abs(row["s_h"] - ident["s_h"]) > 1e-9:
            raise ValueError(f"gait row at s_h = {row['s_h']} against identification row at {ident['s_h']}")
        if "failed" in row:
            continue
        row["identified"] = _model_figures(ident["A"], ident["B"], vaf_fit=ident["vaf_fit"],
                                           vaf_check=ident["vaf_check"])
        sim = idf.simplified_point(model, row["s_h"])
        row["simplified"] = _model_figures(sim["A"], sim["B"])
    return rows
