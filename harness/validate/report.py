"""``python -m harness validate``: the controllers on the multibody robot vs the simplified plant.

What it measures (issue 14), written to ``--out``:

1. ``roll_step.csv/.png``: the roll-step response of theta at five s_h, multibody
   vs simplified model.  Each plant starts at its own equilibrium roll (the
   multibody at its settled one, measured first) with the passive joint just released; a roll step of ``ROLL_STEP`` rad (bang-bang u
   over ``ROLL_STEP_TIME``) is applied, and the response is theta with the step
   minus theta without it (the unstable equilibrium's own drift cancels to
   first order).
2. ``open_loop``: the NSLQC command recorded on the simplified plant applied to
   the multibody FMU unchanged, passive joint locked vs free.
3. Closed loops with the controller FMU on both plant FMUs: NSLQC (Fig. 12,
   Q = diag(1e8,1,1,1)) and NMPC (Fig. 13 weights): max|theta|, RMS theta,
   max|u|, whether the head stays up, tail slip (the multibody runs are
   replayed through the same deterministic core, which gives the tail's
   motion and checks that the replay reproduces the FMU's theta).
4. ``validate_theta.png`` (theta of both plants under each controller), PNG
   frames and an animated GIF of each multibody run rendered offscreen
   (harness.validate.render; skipped with a message without a GL context),
   and ``report.md`` with the numbers.
5. Unless ``goal`` is off: the gait against the paper's assumption and the
   controller's model identified from the multibody at 41 s_h
   (harness.validate.gait, cached; ``gait_assumption.png``,
   ``tail_shape.png``), both controllers with both models on both plants
   (``theta_vs_s_h_models.png``, animations), and the goal experiments.
"""
from __future__ import annotations

import contextlib
import json
import logging
import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np

from controller.settings import DEFAULT_S_H_END, DEFAULT_S_H_START
from fmu_src.multibody.snake_multibody_core import DEFAULTS as MULTIBODY_DEFAULTS
from harness.master.cosim import CosimError, RunConfig, _CSInstance, run_cosimulation
from harness.master.interface import read_fmu
from harness.paper.report import CASES
from harness.master.results import metrics, write_csv

K = 5
ROLL_STEP = 0.1          # rad
ROLL_STEP_TIME = 0.1     # s, bang-bang: +a for half of it, -a for the other half
ROLL_STEP_WINDOW = 0.3   # s of response
ROLL_STEP_S_H = (0.36, 0.45, 0.55, 0.7, 0.83)
GROWTH_THETA0 = 0.01     # rad: perturbation whose growth gives the unstable mode's rate
# The head counts as lost once |theta| exceeds this (rad): the cantilever has folded.
HEAD_LOST_THETA = 1.0
# Closed loops run here (names of harness.paper.report.CASES).
CLOSED_LOOP_CASES = ("nslqc_q1e7", "nslqc_q1e8", "nmpc_fig13")
# Multibody settings of the validation runs: the FMU's defaults, named in the report.  They keep
# MuJoCo stable (0.25 ms internal step; the robot's roll limits 100 rad/s2 and 10 rad/s, a real
# robot's; the controllers' designs have none): a controller that has lost the head commands
# 1e5-1e6 rad/s2 and roll rates of hundreds of rad/s, where MuJoCo diverges at 0.5 ms unbounded.
MULTIBODY_PARAMS = {name: MULTIBODY_DEFAULTS[name][0] for name in ("timestep", "roll_acc_limit", "roll_rate_limit")}
# The gait's rate ds_h/dt of the paper's schedule (0.35 -> 2*pi*r_c in 10 s).  The closed loops
# release the robot moving with it (gait_rate_start), as a robot whose gait is under way.
GAIT_RATE = (DEFAULT_S_H_END - DEFAULT_S_H_START) / 10.0
CLOSED_LOOP_PARAMS = dict(MULTIBODY_PARAMS, gait_rate_start=GAIT_RATE)
FRAME_TIMES = (0.0, 0.5, 1.0, 2.0, 4.0, 6.0, 8.0, 10.0)


def _bang(t: float) -> float:
    a = 4 * ROLL_STEP / ROLL_STEP_TIME ** 2
    return a if t < ROLL_STEP_TIME / 2 else (-a if t < ROLL_STEP_TIME else 0.0)


def roll_step_response(dt: float = 1e-3, s_values=ROLL_STEP_S_H, params: dict | None = None,
                       equilibrium=None) -> dict:
    """theta response to a roll step on both plants, at each s_h (see module docstring).

    equilibrium: (s_h grid, psi0) of measured_equilibrium_table: the multibody then starts at its
    settled equilibrium after MEASURED_EQ_SETTLE of settling (what validate reports).  Without it
    (a quick look only) it starts at the kinematic psi0_ref after the FMU's settle_time: from
    s_h ~0.47 m on, that robot is still rocking into its stance when the step comes."""
    from fmu_src.model.snake_model import SnakeModel
    from fmu_src.multibody.snake_multibody_core import MultibodySnake, Params

    params = dict(params or {})
    if equilibrium is not None:
        params["settle_time"] = MEASURED_EQ_SETTLE
        start_roll = lambda s_h: float(np.interp(s_h, *equilibrium))
    else:
        start_roll = None
    snake = MultibodySnake(Params(**params), K)
    if start_roll is None:
        start_roll = snake.psi0_ref
    model = SnakeModel(k=K)
    n = int(round(ROLL_STEP_WINDOW / dt))
    times = dt * np.arange(n + 1)
    rows = {}
    for s_h in s_values:
        # multibody: settle at its equilibrium, then with and without the step from the same state
        snake.reset(s_h, psi0=start_roll(s_h))
        start = snake.snapshot()
        mb = {}
        for label, law in (("step", _bang), ("none", lambda t: 0.0)):
            snake.restore(start)
            theta = [snake.theta]
            for i in range(n):
                snake.step(law(i * dt), s_h, dt)
                theta.append(snake.theta)
            mb[label] = np.array(theta)
        # growth of a small passive-joint perturbation (the unstable mode), from the same settling
        snake.reset(s_h, theta=GROWTH_THETA0, psi0=start_roll(s_h))
        theta = [snake.theta]
        for i in range(n):
            snake.step(0.0, s_h, dt)
            theta.append(snake.theta)
        diff = np.abs(np.array(theta) - mb["none"])
        half = n // 3
        growth_mb = float(np.polyfit(times[half:], np.log(np.maximum(diff[half:], 1e-12)), 1)[0])
        A, _ = model.linearize(s_h)
        growth_sm = float(np.max(np.real(np.linalg.eigvals(np.asarray(A, float)))))
        # simplified: RK4 on the model's right-hand side (u piecewise constant per step)
        sm = {}
        for label, law in (("step", _bang), ("none", lambda t: 0.0)):
            x = np.array([0.0, float(model.psi0_ref(s_h)), 0.0, 0.0])
            theta = [x[0]]
            for i in range(n):
                u = law(i * dt)
                f = lambda z: np.asarray(model.rhs(z, u=u, s_h=s_h), float).reshape(-1)
                k1 = f(x); k2 = f(x + dt / 2 * k1); k3 = f(x + dt / 2 * k2); k4 = f(x + dt * k3)
                x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                theta.append(x[0])
            sm[label] = np.array(theta)
        rows[s_h] = {"multibody": mb["step"] - mb["none"], "simplified": sm["step"] - sm["none"],
                     "growth_multibody": growth_mb, "growth_simplified": growth_sm,
                     "drift_multibody": float(mb["none"][-1]),
                     "psi0_ref_multibody": start_roll(s_h), "psi0_ref_simplified": float(model.psi0_ref(s_h))}
    return {"times": times, "rows": rows}


SWEEP_FRICTION = (0.3, 1.0, 2.0)
SWEEP_SERVO_KP = (5e3, 2e4, 8e4)
SWEEP_S_H = (0.36, 0.7)
SWEEP_ROLL = 1.0          # rad of commanded roll for the slip figure
SWEEP_ROLL_TIME = 0.5     # s


def friction_servo_sweep(frictions=SWEEP_FRICTION, servo_kps=SWEEP_SERVO_KP, dt: float = 1e-3,
                         equilibrium=None) -> list[dict]:
    """Where the simplified model's assumptions stop holding: for each ground friction and servo
    gain, the roll-step response ratio multibody/simplified at SWEEP_S_H (the input gain), the tail
    slip of a SWEEP_ROLL rad roll as a fraction of rolling without slip (r0 * roll), and the
    largest servo error during it.  equilibrium: as roll_step_response (the default robot's settled
    table is used for every combination: re-measuring it per combination would cost ~75 s each)."""
    from fmu_src.multibody.snake_multibody_core import MultibodySnake, MultibodyError, Params
    rows = []
    for mu in frictions:
        for kp in servo_kps:
            params = dict(MULTIBODY_PARAMS, floor_friction=mu, servo_kp=kp)
            row = {"floor_friction": mu, "servo_kp": kp}
            try:
                resp = roll_step_response(dt=dt, s_values=SWEEP_S_H, params=params, equilibrium=equilibrium)
                for r in _roll_step_summary(resp):
                    row[f"ratio_s{r['s_h']:g}"] = r["ratio"]
                snake = MultibodySnake(Params(**params), K)
                s_h = 0.36
                snake.reset(s_h, psi0=snake.psi0_ref(s_h))
                snake._set_lock(True, 0.0)   # the tail's rolling alone, head held
                a = 4 * SWEEP_ROLL / SWEEP_ROLL_TIME ** 2
                servo = 0.0
                for i in range(int(round(SWEEP_ROLL_TIME / dt))):
                    snake.step(a if i * dt < SWEEP_ROLL_TIME / 2 else -a, s_h, dt)
                    servo = max(servo, snake.servo_error())
                row["slip_fraction"] = snake.tail_slip() / (snake.p.r0 * SWEEP_ROLL)
                row["drift_m"] = snake.tail_shift()[1]
                row["max_servo_error_rad"] = servo
            except MultibodyError as exc:
                row["failed"] = str(exc)
            rows.append(row)
    return rows


GOAL_VARIANTS = ("as designed", "measured equilibrium", "gait moving at the start", "moving start, rates low-passed")
# s_h grid and settling time of the measured (settled) equilibrium: 41 points (1.2 cm) because the
# settled robot's equilibrium rises ~0.7 rad within 2.5 cm near s_h = 0.49 m; 1.5 s because at rolls
# above ~1 rad the robot placed in the gait shape still rocks into its stance after 0.5 s.
MEASURED_EQ_POINTS = 41
MEASURED_EQ_SETTLE = 1.5
# Time constant of the first-order low-pass on the measured rates in the last variant (s): the
# multibody's dtheta carries millisecond jitter (contacts, servos), which the NSLQC gain turns into
# chattering u.
RATE_FILTER_TAU = 0.01
# A goal run stops once |theta| passes this (rad): the head is down, the rest only costs time.
GOAL_STOP_THETA = 1.5


# Controller settings of the goal experiments: the paper's, and NMPC with the faded LQ terminal
# cost (controller/README.md: recommended when the loop may start away from the equilibrium).
GOAL_CASES = {"nslqc_q1e8": CASES["nslqc_q1e8"], "nslqc_fig13": CASES["nslqc_fig13"],
              "nmpc_fig13": CASES["nmpc_fig13"],
              "nmpc_fig13_terminal": dict(CASES["nmpc_fig13"], terminal_weight=1.0)}


def measured_equilibrium_table(points: int = MEASURED_EQ_POINTS, settle_time: float = MEASURED_EQ_SETTLE):
    """(s_h grid, psi0) of the settled robot's equilibrium (zero holding torque at theta = 0) over the
    valid interval, and the largest residual torque (N.m).  ~75 s with the defaults."""
    from fmu_src.multibody.snake_multibody_core import MultibodySnake, Params
    snake = MultibodySnake(Params(**MULTIBODY_PARAMS), K)
    lo, hi = snake.gait.s_range
    grid = np.linspace(lo, hi - 1e-9, points)
    measured, residual = snake.measured_equilibrium(grid, iterations=10, tol=1e-4, settle_time=settle_time)
    return grid, measured, float(np.max(np.abs(residual)))


def goal_runs(cases=tuple(GOAL_CASES), dt: float = 1e-3, t_end: float = 10.0,
              variants=GOAL_VARIANTS, equilibrium=None) -> list[dict]:
    """Towards the goal (head up for 10 s on the multibody): the controller library itself in a
    plain loop with the multibody core (the same sampling as the harness: x(t_n) in, u held over
    the step).  Variants, each adding to the one before:

    * as designed: the paper's controller on the robot at rest;
    * measured equilibrium: the controller is given psi0 - psi0_d_multibody(s_h) + psi0_d_simplified(s_h),
      so it regulates the roll to this robot's own settled equilibrium (the re-fit is in the
      measurement: the controller's model, gains and input gain are unchanged);
    * gait moving at the start: the robot is released moving with the gait (gait_rate_start), not
      at rest (a quasi-static s_h kicks the released head by ~-0.4 rad/s otherwise);
    * rates low-passed: dtheta through a first-order filter of RATE_FILTER_TAU.

    equilibrium: (grid, psi0) of measured_equilibrium_table (computed here if None and needed)."""
    from fmu_src.model.snake_model import SnakeModel
    model = SnakeModel(k=K)
    if equilibrium is None and any(v != "as designed" for v in variants):
        equilibrium = measured_equilibrium_table()[:2]
    rows = []
    with _controller_log_quiet():
        for case in cases:
            for variant in variants:
                rows.append(_goal_run(case, variant, model, dt, t_end, equilibrium))
    return rows


@contextlib.contextmanager
def _controller_log_quiet():
    """The library logs every NMPC fallback; the goal rows count them instead."""
    library_log = logging.getLogger("controller")
    level = library_log.level
    library_log.setLevel(logging.ERROR)
    try:
        yield
    finally:
        library_log.setLevel(level)


# The controller's model re-fitted to the multibody (refit_model_functions), each on the variant
# "gait moving at the start": the u-term of theta'' scaled by the measured input-gain ratio, the
# equilibrium moved to the settled one, both.
REFIT_VARIANTS = ("gain fit", "equilibrium fit", "gain and equilibrium fit")
# Where the re-fitted runs also start the gait: runs started at 0.515 m or earlier lose the head by
# s_h = 0.56 m (README, multibody section); from here NMPC with the equilibrium fit holds it.
REFIT_LATE_START = 0.53


def refit_goal_runs(gain, equilibrium, cases=("nmpc_fig13",), dt: float = 1e-3, t_end: float = 10.0,
                    variants=REFIT_VARIANTS, s_h_start: float | None = None) -> list[dict]:
    """goal_runs with the controller's model re-fitted (REFIT_VARIANTS). gain: (s_h, ratio) of
    input_gain_along_gait; equilibrium: (s_h, psi0) of measured_equilibrium_table.  s_h_start: the
    gait (schedule and robot) starts there instead of at DEFAULT_S_H_START, at the same rate
    GAIT_RATE, and the run is shortened to the rest of the gait."""
    from controller.model_functions import ModelFunctions
    from fmu_src.model.snake_model import SnakeModel
    model = SnakeModel(k=K)
    base = ModelFunctions.from_model(model)
    fits = {"gain fit": lambda: refit_model_functions(base, gain=gain),
            "equilibrium fit": lambda: refit_model_functions(base, equilibrium=equilibrium),
            "gain and equilibrium fit": lambda: refit_model_functions(base, gain=gain, equilibrium=equilibrium)}
    unknown = [v for v in variants if v not in fits]
    if unknown:
        raise ValueError(f"unknown re-fit variant(s) {unknown} (one of {REFIT_VARIANTS})")
    settings, suffix = None, ""
    if s_h_start is not None:
        duration = (DEFAULT_S_H_END - s_h_start) / GAIT_RATE
        if not duration > 0:
            raise ValueError(f"s_h_start = {s_h_start:g} m is not before the gait's end {DEFAULT_S_H_END:g} m")
        settings, suffix = {"s_h_start": s_h_start, "t_end": duration}, f", gait from {s_h_start:g} m"
        t_end = min(t_end, duration)
    rows = []
    with _controller_log_quiet():
        for case in cases:
            for variant in variants:
                row = _goal_run(case, variant, model, dt, t_end, None, controller_model=fits[variant](),
                                settings=settings)
                rows.append(dict(row, variant=f"refit: {variant}{suffix}"))
    return rows


def _goal_run(case, variant, model, dt, t_end, equilibrium, controller_model=None, settings=None,
              trace: bool = False) -> dict:
    """One controller setting and variant of goal_runs.  controller_model: a re-fitted model
    (refit_model_functions) for the controller instead of ``model``: the run is then the variant
    "gait moving at the start" with the robot released at and regulated to that model's
    equilibrium (no shift of the measurement: the model carries any equilibrium re-fit).
    settings: controller settings replacing those of GOAL_CASES[case] (e.g. a later s_h_start).
    trace: the row also has "trace": time, s_h, theta per step and the robot's qpos every
    ANIMATION_STEP (for figures and the animation; not for the JSON summary)."""
    from controller import ControllerSettings, RollingController
    from fmu_src.multibody.snake_multibody_core import MultibodySnake, MultibodyError, Params, model_xml
    from harness.validate.render import ANIMATION_STEP
    if controller_model is None and variant not in GOAL_VARIANTS:
        raise ValueError(f"unknown goal variant {variant!r} (one of {GOAL_VARIANTS})")
    level = GOAL_VARIANTS.index("gait moving at the start") if controller_model is not None \
        else GOAL_VARIANTS.index(variant)
    params = dict(MULTIBODY_PARAMS, gait_rate_start=GAIT_RATE if level >= 2 else 0.0)
    snake = MultibodySnake(Params(**params), K)
    ctrl = RollingController.from_model(model if controller_model is None else controller_model,
                                        ControllerSettings(**dict(GOAL_CASES[case], **(settings or {}))))
    lo, hi = ctrl.model.s_h_range_values
    simplified_eq = lambda s_h: float(ctrl.model.psi0_ref(min(max(s_h, lo), hi)))
    if level >= 1 and controller_model is None:
        grid, measured = equilibrium
        shift = lambda s_h: simplified_eq(s_h) - float(np.interp(s_h, grid, measured))
    else:
        shift = lambda s_h: 0.0
    s_h0 = ctrl.s_h(0.0)
    snake.reset(s_h0, psi0=simplified_eq(s_h0) - shift(s_h0))
    n = int(round(t_end / dt))
    theta, u_abs, head, residual = [snake.theta], [0.0], [snake.head_z()], []
    s_hs, pictures = [ctrl.s_h(0.0)], [(0.0, snake.data.qpos.copy(), snake.theta, ctrl.s_h(0.0))]
    picture_every = max(1, int(round(ANIMATION_STEP / dt)))
    failed = None
    ctrl.start(0.0, [snake.theta, snake.psi0 + shift(s_h0), snake.dtheta, snake.dpsi0])
    filtered = level >= 3
    rate = snake.dtheta
    a = dt / (RATE_FILTER_TAU + dt)
    for i in range(n):
        t = i * dt
        s_h = ctrl.s_h(t)
        rate = rate + a * (snake.dtheta - rate) if filtered else snake.dtheta
        u, info = ctrl.step(t, [snake.theta, snake.psi0 + shift(s_h), rate, snake.dpsi0])
        residual.append(info.residual)
        try:
            snake.step(u, s_h, dt)
        except MultibodyError as exc:
            failed = f"t = {t:.3f} s: {exc}"
            break
        theta.append(snake.theta)
        u_abs.append(abs(u))
        head.append(snake.head_z())
        s_hs.append(s_h)
        if trace and (i + 1) % picture_every == 0:
            pictures.append(((i + 1) * dt, snake.data.qpos.copy(), snake.theta, s_h))
        if abs(snake.theta) > GOAL_STOP_THETA:
            break
    theta = np.array(theta)
    lost = np.nonzero(np.abs(theta) > HEAD_LOST_THETA)[0]
    reached = float((len(theta) - 1) * dt)
    return {"case": case, "variant": variant, "max_abs_theta_rad": float(np.max(np.abs(theta))),
            "rms_theta_rad": float(np.sqrt(np.mean(theta ** 2))), "max_abs_u_rad_s2": float(max(u_abs)),
            "min_head_z_m": float(min(head)), "head_lost_at_s": float(lost[0] * dt) if len(lost) else None,
            "reached_s": reached, "failed": failed,
            "median_residual": float(np.median(residual)) if residual else 0.0,
            "nmpc_fallbacks": int(ctrl.fallback_count),
            "head_up": not len(lost) and failed is None and reached >= t_end - dt / 2,
            **({"trace": {"time": dt * np.arange(len(theta)), "s_h": np.array(s_hs), "theta": theta,
                          "pictures": pictures, "xml_visual": model_xml(snake.gait, visual=True)}}
               if trace else {})}


# Closed loops of both controllers with both models on both plants (model_loops).
MODEL_CASES = ("nslqc_q1e8", "nmpc_fig13")
MODELS = ("simplified", "identified")


def _simplified_plant_run(case, plant_model, controller_model, dt, t_end) -> dict:
    """The controller library on the simplified model as the plant (RK4, u and s_h held over each
    step as in the harness), started at the plant's equilibrium; the rows' figures as _goal_run's."""
    from controller import ControllerSettings, RollingController
    ctrl = RollingController.from_model(controller_model, ControllerSettings(**GOAL_CASES[case]))
    s_h = ctrl.s_h(0.0)
    x = np.array([0.0, float(plant_model.psi0_ref(s_h)), 0.0, 0.0])
    ctrl.start(0.0, list(x))
    n = int(round(t_end / dt))
    theta, s_hs, u_abs = [x[0]], [s_h], [0.0]
    for i in range(n):
        t = i * dt
        s_h = ctrl.s_h(t)
        u, _ = ctrl.step(t, list(x))
        f = lambda z: np.asarray(plant_model.rhs(z, u=u, s_h=s_h), float).reshape(-1)  # noqa: E731
        k1 = f(x); k2 = f(x + dt / 2 * k1); k3 = f(x + dt / 2 * k2); k4 = f(x + dt * k3)  # noqa: E702
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        theta.append(x[0]); s_hs.append(s_h); u_abs.append(abs(u))  # noqa: E702
        if not np.all(np.isfinite(x)) or abs(x[0]) > GOAL_STOP_THETA:
            break
    theta = np.array(theta)
    lost = np.nonzero(~(np.abs(theta) <= HEAD_LOST_THETA))[0]
    reached = float((len(theta) - 1) * dt)
    return {"case": case, "max_abs_theta_rad": float(np.nanmax(np.abs(theta))),
            "rms_theta_rad": float(np.sqrt(np.nanmean(theta ** 2))), "max_abs_u_rad_s2": float(max(u_abs)),
            "min_head_z_m": None, "head_lost_at_s": float(lost[0] * dt) if len(lost) else None, "reached_s": reached,
            "failed": None, "nmpc_fallbacks": int(ctrl.fallback_count),
            "head_up": not len(lost) and reached >= t_end - dt / 2,
            "trace": {"time": dt * np.arange(len(theta)), "s_h": np.array(s_hs), "theta": theta}}


def model_loops(gait_rows, cases=MODEL_CASES, dt: float = 1e-3, t_end: float = 10.0, out_dir: Path | None = None,
                log=print) -> list[dict]:
    """Both controllers (MODEL_CASES) with both models (the simplified one and the one identified
    from the multibody, harness.validate.gait) on both plants, in the controller library (the
    controller FMUs carry the simplified model only).  Multibody: _goal_run's loop, the robot
    released moving with the gait at the controller model's equilibrium.  out_dir: each
    multibody run's animation under runs/model_<case>_<model>_multibody/.  The rows keep their
    trace (pop it before JSON)."""
    from controller.model_functions import ModelFunctions
    from fmu_src.model.snake_model import SnakeModel
    from fmu_src.multibody.identification import identified_model_functions
    from harness.validate.gait import identified_table
    from harness.validate.render import render_run
    model = SnakeModel(k=K)
    base = ModelFunctions.from_model(model)
    # the table gait_rows were joined with (the identification's cache)
    models = {"simplified": base, "identified": identified_model_functions(base, identified_table(len(gait_rows)))}
    rows = []
    with _controller_log_quiet():
        for case in cases:
            for label in MODELS:
                for plant in ("simplified", "multibody"):
                    log(f"  {case}, {label} model, {plant} plant ...")
                    if plant == "multibody":
                        row = _goal_run(case, "gait moving at the start", model, dt, t_end, None,
                                        controller_model=models[label], trace=True)
                    else:
                        row = _simplified_plant_run(case, model, models[label], dt, t_end)
                    row = dict(row, model=label, plant=plant)
                    row.pop("variant", None)
                    pictures = row["trace"].pop("pictures", None)
                    xml = row["trace"].pop("xml_visual", None)
                    if out_dir is not None and pictures:
                        times, qpos, theta, s_h = (np.array(c) for c in zip(*pictures))
                        rendered = render_run(xml, times, qpos, theta, s_h,
                                              Path(out_dir) / "runs" / f"model_{case}_{label}_multibody",
                                              still_times=[t for t in FRAME_TIMES if t <= times[-1] + 1e-9])
                        row["frames"], row["animation"] = rendered["message"], rendered["animation"]
                    rows.append(row)
    return rows


def _plot_models(path: Path, rows) -> None:
    """theta against s_h: a column per plant, a row per controller, a line per model."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    cases = list(dict.fromkeys(r["case"] for r in rows))
    plants = ("simplified", "multibody")
    fig, axes = plt.subplots(len(cases), 2, figsize=(11, 3.2 * len(cases)), sharex=True, sharey=True, squeeze=False)
    for i, case in enumerate(cases):
        for j, plant in enumerate(plants):
            ax = axes[i, j]
            for r in rows:
                if r["case"] == case and r["plant"] == plant:
                    tr = r["trace"]
                    ax.plot(tr["s_h"], np.clip(tr["theta"], -1.6, 1.6), "--" if r["model"] == "simplified" else "-",
                            label=f"{r['model']} model" + ("" if r["head_up"] else
                                                           f" (head lost at s_h = {_lost_s_h(r):.3f} m)"))
            ax.axhspan(-HEAD_LOST_THETA, HEAD_LOST_THETA, color="0.92", zorder=0)
            ax.set_title(f"{case} on the {plant} plant")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8, loc="lower left")
        axes[i, 0].set_ylabel("theta [rad] (clipped at 1.6)")
    for ax in axes[-1]:
        ax.set_xlabel("s_h [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _lost_s_h(row):
    tr = row["trace"]
    lost = np.nonzero(~(np.abs(tr["theta"]) <= HEAD_LOST_THETA))[0]
    return float(tr["s_h"][lost[0]]) if len(lost) else float("nan")


def _plot_gait_along(path: Path, rows) -> None:
    """The gait against the paper's assumption along s_h (harness.validate.gait.gait_along)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    ok = [r for r in rows if "identified" in r]
    s = np.array([r["s_h"] for r in ok])
    col = lambda key: np.array([r[key] if r.get(key) is not None else np.nan for r in ok], float)  # noqa: E731
    sub = lambda m, key: np.array([r[m][key] if r[m].get(key) is not None else np.nan for r in ok], float)  # noqa: E731
    fig, axes = plt.subplots(3, 2, figsize=(11, 9.5), sharex=True)
    ax = axes[0, 0]
    ax.plot(s, 1e3 * col("settled_tail_lift_m"), label="settled: highest grounded-link centre above z = 0")
    ax.plot(s, 1e3 * col("moving_tail_lift_m"), ":", label="same, during the experiments")
    ax.plot(s, 1e3 * col("gait_penetration_band_m"), "--", label=f"gait shape: deepest below ground, psi0_d +- {0.3:g} rad")
    ax.plot(s, 1e3 * col("gait_line_error_band_m"), "-.", label="gait shape: largest grounded-point height error")
    ax.set_ylabel("tail against the ground [mm]")
    ax.legend(fontsize=7)
    ax = axes[0, 1]
    ax.plot(s, 1e3 * col("base_sideways_per_roll_m"), label="multibody base (link k+1)")
    ax.plot(s, 1e3 * col("cart_sideways_per_roll_m"), "--", label="the paper's cart, -r0")
    ax.set_ylabel("sideways motion per roll [mm/rad]")
    ax2 = ax.twinx()
    ax2.plot(s, col("base_rocking_per_roll"), "C3:", label="base rocking [rad/rad] (right)")
    ax2.set_ylabel("base rocking [rad/rad]", color="C3")
    ax.legend(fontsize=7, loc="upper left")
    ax2.legend(fontsize=7, loc="upper right")
    ax = axes[1, 0]
    ax.plot(s, col("roll_step_ratio"), "o-", ms=3)
    ax.axhline(1.0, color="k", lw=0.8, ls="--")
    ax.set_ylabel("roll-step response ratio\nmultibody / simplified")
    ax.set_ylim(-4, 4)
    ax = axes[1, 1]
    ax.plot(s, col("psi0_d_multibody"), label="multibody, settled")
    ax.plot(s, col("psi0_d_simplified"), "--", label="simplified model")
    ax.set_ylabel("equilibrium roll psi0_d [rad]")
    ax.legend(fontsize=7)
    ax = axes[2, 0]
    oscillating = sub("identified", "frequency_hz") > 0
    ax.plot(s, sub("identified", "g"), "o-", ms=3, label="identified from the multibody (real pole)")
    ax.plot(s[oscillating], -sub("identified", "g_abs")[oscillating], "x", color="C0",
            label="identified, growing oscillation: -|g|")
    ax.plot(s, sub("simplified", "g"), "--", label="simplified model")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_ylabel("input gain at the unstable pole\ng = b + a4/lambda + a2/lambda^2")
    ax.set_ylim(-12, 4)
    ax.legend(fontsize=7)
    ax = axes[2, 1]
    ax.plot(s, sub("identified", "growth"), "o-", ms=3, label="unstable mode's growth Re(lambda), identified [1/s]")
    ax.plot(s[oscillating], sub("identified", "growth")[oscillating], "x", color="C3", ms=7,
            label="... a growing oscillation there")
    ax.plot(s, sub("identified", "frequency_hz"), ":", color="C3", label="its frequency [Hz]")
    ax.plot(s, sub("simplified", "growth"), "--", color="C1", label="unstable pole lambda, simplified [1/s]")
    ax.plot(s, 10 * sub("identified", "vaf_check"), ":", color="C2",
            label="VAF of theta on unseen responses, identified (x10)")
    ax.set_ylabel("[1/s], [Hz]")
    ax.legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("s_h [m]")
    for ax in axes.ravel():
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


TAIL_SHAPE_S_H = (0.36, 0.44, 0.5, 0.6, 0.8)


def _plot_tail_shape(path: Path, equilibrium) -> None:
    """Where the gait shape leaves the ground lines: the height of the commanded shape's tail
    (joint points behind the passive joint, z = 0 the centre line's rest height) along the body at
    a few s_h, at the settled equilibrium roll, closed form (the FMU's gait) and least-squares fit
    (Gait.fit_tail), with the reference curve's own height."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from fmu_src.multibody.snake_multibody_core import Gait, Params
    gait = Gait(Params(), K)
    grid, measured = equilibrium
    fig, axes = plt.subplots(1, len(TAIL_SHAPE_S_H), figsize=(3.3 * len(TAIL_SHAPE_S_H), 3.2), sharey=True)
    for ax, s_h in zip(axes, TAIL_SHAPE_S_H):
        psi = float(np.interp(s_h, grid, measured))
        S, P = np.array([s_h]), np.array([psi])
        pts, grounded = gait.tail_points(S, P)
        q = gait.joint_angles_batch(S, P)
        q[:, K + 1:] = gait.fit_tail(S, P)[0]
        fitted, _ = gait.tail_points(S, P, q)
        behind = gait.p.l0 * np.arange(1, pts.shape[1] + 1)
        ref = gait.points(s_h - K * gait.p.l0 - behind)
        ax.plot(behind, 1e3 * ref[:, 2], "k:", label="reference curve")
        ax.plot(behind, 1e3 * pts[0, :, 2], "o-", ms=2.5, label="closed form (FMU)")
        ax.plot(behind, 1e3 * fitted[0, :, 2], "s-", ms=2, alpha=0.7, label="least-squares fit")
        ax.fill_between(behind, -60, 0, where=grounded[0], color="C2", alpha=0.12, step="mid",
                        label="reference on the ground")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_title(f"s_h = {s_h:g} m, psi0 = {psi:.2f} rad", fontsize=9)
        ax.set_xlabel("behind the passive joint [m]")
        ax.set_xlim(0, 1.0)
        ax.set_ylim(-60, 260)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("tail height z [mm]")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def refit_model_functions(base, gain=None, equilibrium=None):
    """The controller's model (a controller.ModelFunctions) re-fitted to the multibody, for the
    goal experiments in Python (the controller FMUs are not touched):

    * gain: (s_h grid, ratio) of input_gain_along_gait: the u-term of the theta'' row (the model's
      p_c*u / m_c) is scaled by ratio(s_h), piecewise linear, held constant outside the grid; the
      psi0'' = u row is unchanged;
    * equilibrium: (s_h grid, psi0) of measured_equilibrium_table: the model's equilibrium is moved
      to the multibody's settled psi0_d_mb(s_h) by shifting the model's roll coordinate,
      f(x) = f_base(x + [0, psi0_d_base(s_h) - psi0_d_mb(s_h), 0, 0]) (the same shift the variant
      "measured equilibrium" applies to the measurement, now inside the model), and G's psi0_d
      entry (the controllers' reference) is psi0_d_mb(s_h).

    Both tables enter G (the per-s_h geometry vector every update already evaluates or tabulates) as
    two appended entries: the base model's own psi0_d and the ratio, so the re-fitted dynamics stay
    a function of (x, u, G, p) and every builder (exact, lean, Riccati sweep) takes them as they are.
    casadi.pw_lin keeps the tables symbolic (SX) so they are differentiated and code-generated like
    the rest of the model."""
    import casadi as ca
    from controller.model_functions import ModelFunctions
    lo, hi = base.s_h_range_values
    idx, ng = base.g_psi0_ref, base.n_geometry

    def table(s, grid, values):
        # padded with the end values so pw_lin (which extrapolates linearly) holds them instead
        grid, values = np.asarray(grid, float), np.asarray(values, float)
        if not (grid.ndim == 1 and grid.shape == values.shape and grid.size >= 2
                and np.all(np.diff(grid) > 0) and np.all(np.isfinite(values))):
            raise ValueError("a re-fit table needs an increasing s_h grid and finite values of the same length")
        g = np.concatenate(([min(lo, grid[0]) - 1.0], grid, [max(hi, grid[-1]) + 1.0]))
        v = np.concatenate(([values[0]], values, [values[-1]]))
        return ca.pw_lin(s, ca.DM(g), ca.DM(v))

    s = ca.SX.sym("s_h")
    p = ca.SX.sym("p", base.p.size)
    G = base.geometry(s, p)
    ratio = table(s, *gain) if gain is not None else ca.SX(1.0)
    psi_fit = table(s, *equilibrium) if equilibrium is not None else G[idx]
    G_fit = ca.vertcat(G[:idx], psi_fit, G[idx + 1:], G[idx], ratio)
    geometry = ca.Function("geometry", [s, p], [G_fit], ["s_h", "p"], ["G"])

    x, u, Gs = ca.SX.sym("x", 4), ca.SX.sym("u"), ca.SX.sym("G", ng + 2)
    G_base = ca.vertcat(Gs[:idx], Gs[ng], Gs[idx + 1:ng])
    x_base = x + ca.vertcat(0, Gs[ng] - Gs[idx], 0, 0)
    f0 = base.dynamics(x_base, 0, G_base, p)
    f_u = base.dynamics(x_base, 1, G_base, p) - f0    # the model is affine in u
    xdot = f0 + u * ca.vertcat(f_u[0], f_u[1], Gs[ng + 1] * f_u[2], f_u[3])
    dynamics = ca.Function("dynamics", [x, u, Gs, p], [xdot], ["x", "u", "G", "p"], ["xdot"])
    ode_expr = dynamics(x, u, geometry(s, p), p)
    ode = ca.Function("ode", [x, u, s, p], [ode_expr], ["x", "u", "s_h", "p"], ["xdot"])
    at_eq = ca.vertcat(0, psi_fit, 0, 0, 0)   # x = [0, psi0_d, 0, 0], u = 0
    A = ca.substitute(ca.jacobian(ode_expr, x), ca.vertcat(x, u), at_eq)
    B = ca.substitute(ca.jacobian(ode_expr, u), ca.vertcat(x, u), at_eq)
    linearize = ca.Function("linearize", [s, p], [A, B], ["s_h", "p"], ["A", "B"])
    return ModelFunctions(geometry, dynamics, ode, linearize, base.s_h_range, base.p, base.k, idx,
                          base.parameter_names, base.constraints, base.constraint_messages)._checked()


GAIN_S_H = tuple(np.round(np.linspace(0.36, 0.84, 13), 3))
# rolls over which the gait's ground contact is checked (5 deg)
CONTACT_ROLLS = np.linspace(0.0, 2 * math.pi, 73)


def gait_ground_contact(equilibrium, s_values=GAIN_S_H) -> list[dict]:
    """The gait generator's tail against the paper's cart on two ground lines, at each s_h: the
    deepest point of the tail's centre line below the ground and the largest height error of the
    points the reference grounds (kinematic, Gait.ground_contact), at the settled equilibrium roll
    and the worst over all rolls, with the roll where it is worst."""
    from fmu_src.multibody.snake_multibody_core import Gait, Params
    gait = Gait(Params(), K)
    grid, measured = equilibrium
    rows = []
    for s_h in s_values:
        psi_eq = float(np.interp(s_h, grid, measured))
        pen_eq, err_eq = gait.ground_contact(np.array([s_h]), np.array([psi_eq]))
        pen, err = gait.ground_contact(np.full(len(CONTACT_ROLLS), s_h), CONTACT_ROLLS)
        rows.append({"s_h": float(s_h), "psi0_d": psi_eq, "penetration_at_eq_m": float(pen_eq[0]),
                     "ground_error_at_eq_m": float(err_eq[0]), "worst_penetration_m": float(pen.max()),
                     "worst_ground_error_m": float(err.max()),
                     "worst_roll_rad": float(CONTACT_ROLLS[np.argmax(np.maximum(pen, err))])})
    return rows


GAIN_WINDOW = 0.15   # s: the roll step (0.1 s) and a little after, before the unstable mode dominates


def input_gain_along_gait(equilibrium, s_values=GAIN_S_H, dt: float = 1e-3, fitted_tail: bool = False) -> list[dict]:
    """The roll-step response of theta (as roll_step_response, window GAIN_WINDOW) on a finer s_h
    grid, each plant at its own settled equilibrium (multibody: the measured table, 1.5 s of
    settling), and what the step does to link k+1 (the passive joint's base): its rotation about
    the passive axis and its tilt against the gait generator's frame, per radian of commanded roll.
    The simplified model's base turns exactly by the commanded roll (the tail rolls without slip).

    fitted_tail: the same with the tail's joints fitted to the ground lines (LocalTailFitTable, a
    +-1 rad roll band around the equilibrium at each s_h), the robot's settled equilibrium
    re-measured with that tail (secant from the table's equilibrium): what a grounded tail changes."""
    from scipy.spatial.transform import Rotation
    from fmu_src.model.snake_model import SnakeModel
    from fmu_src.multibody.snake_multibody_core import LocalTailFitTable, MultibodySnake, Params
    grid, measured = equilibrium
    snake = MultibodySnake(Params(**dict(MULTIBODY_PARAMS, settle_time=MEASURED_EQ_SETTLE)), K)
    model = SnakeModel(k=K)
    n = int(round(GAIN_WINDOW / dt))
    rows = []
    for s_h in s_values:
        psi_eq = float(np.interp(s_h, grid, measured))
        residual = None
        if fitted_tail:
            snake.table = LocalTailFitTable(snake.gait, s_h, psi_eq)
            (psi_eq,), (residual,) = snake.measured_equilibrium([s_h], iterations=10, tol=1e-4, start=[psi_eq])
            q_eq = snake.table(s_h, psi_eq)[None]
        else:
            snake.table = None
            q_eq = None
        snake.reset(s_h, psi0=psi_eq)
        start = snake.snapshot()
        # the gait shape's ground contact there (kinematic), and how far the settled base sits
        # from the gait generator's frame (the robot tilted onto its contacts)
        penetration, ground_error = snake.gait.ground_contact(np.array([s_h]), np.array([psi_eq]), q_eq)
        _, ref0, _ = snake.gait.root_frames(np.array([s_h]), np.array([psi_eq]))
        settled_tilt = float(np.linalg.norm(Rotation.from_matrix(
            ref0[0].T @ snake.data.xmat[snake.root_body].reshape(3, 3)).as_rotvec()))
        end = {}
        for label, law in (("step", _bang), ("none", lambda t: 0.0)):
            snake.restore(start)
            for i in range(n):
                snake.step(law(i * dt), s_h, dt)
            actual = snake.data.xmat[snake.root_body].reshape(3, 3)
            _, ref, _ = snake.gait.root_frames(np.array([s_h]), np.array([snake.psi0]))
            end[label] = (snake.theta, Rotation.from_matrix(ref[0].T @ actual).as_rotvec(), snake.psi0,
                          snake.data.xpos[snake.root_body].copy())
        sm = {}
        for label, law in (("step", _bang), ("none", lambda t: 0.0)):
            x = np.array([0.0, float(model.psi0_ref(s_h)), 0.0, 0.0])
            for i in range(n):
                u = law(i * dt)
                f = lambda z: np.asarray(model.rhs(z, u=u, s_h=s_h), float).reshape(-1)
                k1 = f(x); k2 = f(x + dt / 2 * k1); k3 = f(x + dt / 2 * k2); k4 = f(x + dt * k3)
                x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            sm[label] = x[0]
        d_mb = end["step"][0] - end["none"][0]
        d_sm = sm["step"] - sm["none"]
        roll = end["step"][2] - end["none"][2]
        base = (end["step"][1] - end["none"][1]) / roll
        # the base's (passive joint's) sideways shift per radian of roll: the simplified model's
        # cart carries it by -r0 along Y (its inertial reaction is most of the model's input coupling)
        shift = (end["step"][3] - end["none"][3]) / roll
        rows.append({"s_h": float(s_h), "dtheta_multibody_rad": float(d_mb), "dtheta_simplified_rad": float(d_sm),
                     "ratio": float(d_mb / d_sm) if d_sm != 0 else None,
                     "base_turn_per_roll": float(base[2]), "base_tilt_per_roll": float(np.hypot(base[0], base[1])),
                     "base_shift_y_per_roll_m": float(shift[1]), "base_shift_xz_per_roll_m": float(np.hypot(shift[0], shift[2])),
                     "gait_penetration_m": float(penetration[0]), "gait_ground_error_m": float(ground_error[0]),
                     "settled_base_offset_rad": settled_tilt, "psi0_d_multibody": psi_eq,
                     "psi0_d_simplified": float(model.psi0_ref(s_h)),
                     "equilibrium_residual_nm": None if residual is None else float(residual)})
    snake.table = None
    return rows


def _roll_step_summary(resp: dict) -> list[dict]:
    out = []
    for s_h, row in resp["rows"].items():
        mb, sm = row["multibody"], row["simplified"]
        i = len(mb) - 1
        out.append({"s_h": s_h, "dtheta_multibody_rad": float(mb[i]), "dtheta_simplified_rad": float(sm[i]),
                    "same_sign": bool(np.sign(mb[i]) == np.sign(sm[i])),
                    "ratio": float(mb[i] / sm[i]) if sm[i] != 0 else None,
                    "psi0_ref_multibody": row["psi0_ref_multibody"],
                    "psi0_ref_simplified": row["psi0_ref_simplified"],
                    "growth_multibody_1_s": row["growth_multibody"], "growth_simplified_1_s": row["growth_simplified"],
                    "drift_from_equilibrium_rad": row["drift_multibody"]})
    return out


def _plot_roll_step(path: Path, resp: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = resp["rows"]
    fig, axes = plt.subplots(1, len(rows), figsize=(3.2 * len(rows), 3), sharey=True)
    for ax, (s_h, row) in zip(np.atleast_1d(axes), rows.items()):
        ax.plot(resp["times"], row["simplified"], "--", label="simplified")
        ax.plot(resp["times"], row["multibody"], "-", label="multibody")
        ax.set_title(f"s_h = {s_h:g} m")
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[0].set_ylabel(f"theta response to a {ROLL_STEP:g} rad roll step [rad]")
    np.atleast_1d(axes)[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def open_loop(mb_fmu, schedule: np.ndarray, params: dict) -> dict:
    """Apply a recorded u(t), s_h(t) to the multibody FMU, passive joint locked and free."""
    plant = read_fmu(mb_fmu, "plant")
    out = {}
    for label, locked in (("locked", 1.0), ("free", 0.0)):
        inst = _CSInstance(plant, "plant")
        names = ["theta", "psi0", "head_z", "tail_slip"]
        vrs = [plant.vr(n) for n in names]
        rows = []
        failed = None
        try:
            t0 = float(schedule["time"][0])
            inst.initialize(t0, float(schedule["time"][-1]), dict(params, passive_locked=locked),
                            {"s_h": float(schedule["s_h"][0])})
            for i in range(len(schedule) - 1):
                t, t1 = float(schedule["time"][i]), float(schedule["time"][i + 1])
                rows.append([t, *inst.fmu.getReal(vrs)])
                inst.fmu.setReal([plant.vr("u"), plant.vr("s_h")], [float(schedule["u"][i]), float(schedule["s_h"][i])])
                inst.advance(t, t1)
            rows.append([float(schedule["time"][-1]), *inst.fmu.getReal(vrs)])
        except CosimError as exc:
            failed = str(exc)
        finally:
            inst.close()
        data = np.array(rows)
        out[label] = {"max_abs_theta_rad": float(np.max(np.abs(data[:, 1]))) if len(data) else None,
                      "min_head_z_m": float(np.min(data[:, 3])) if len(data) else None,
                      "max_abs_tail_slip_m": float(np.max(np.abs(data[:, 4]))) if len(data) else None,
                      "t_reached_s": float(data[-1, 0]) if len(data) else None,
                      "failed": failed, "data": data}
    return out


def _head_lost_time(data) -> float | None:
    lost = np.nonzero(np.abs(data["theta"]) > HEAD_LOST_THETA)[0]
    return float(data["time"][lost[0]]) if len(lost) else None


def replay_multibody(data, params: dict, frames_dir: Path | None = None) -> dict:
    """Run the multibody core with a run's recorded inputs (as the FMU got them): the tail's
    motion, servo error, and a check that theta matches the FMU run.  frames_dir: PNG frames at
    FRAME_TIMES and an animation of the run there (harness.validate.render)."""
    from fmu_src.multibody.snake_multibody_core import MultibodySnake, MultibodyError, Params, model_xml
    from harness.validate.render import ANIMATION_STEP, render_run
    snake = MultibodySnake(Params(**params), K)
    # the FMU's start values: theta, dtheta at their defaults (0; row 0 holds them after settling),
    # psi0, dpsi0 the commanded ones
    snake.reset(float(data["s_h"][0]), theta=0.0, psi0=float(data["psi0"][0]), dtheta=0.0,
                dpsi0=float(data["dpsi0"][0]), t0=float(data["time"][0]))
    slip, drift, servo, diff = [0.0], [0.0], [snake.servo_error()], 0.0
    t0 = float(data["time"][0])
    pictures = []   # (t, qpos, theta, s_h) every ANIMATION_STEP and at FRAME_TIMES

    def keep(t, s_h):
        on_grid = abs((t - t0) / ANIMATION_STEP - round((t - t0) / ANIMATION_STEP)) < 1e-6
        if on_grid or any(abs(t - ft) < 1e-9 for ft in FRAME_TIMES):
            pictures.append((t, snake.data.qpos.copy(), snake.theta, s_h))

    for i in range(len(data) - 1):
        t = float(data["time"][i])
        keep(t, float(data["s_h"][i]))
        try:
            snake.step(float(data["u"][i]), float(data["s_h"][i]), float(data["time"][i + 1] - t))
        except MultibodyError:
            break
        diff = max(diff, abs(snake.theta - float(data["theta"][i + 1])))
        slip.append(snake.tail_slip())
        drift.append(snake.tail_shift()[1])
        servo.append(snake.servo_error())
    else:
        keep(float(data["time"][-1]), float(data["s_h"][-1]))
    result = {"max_abs_tail_slip_m": float(np.max(np.abs(slip))), "final_tail_drift_m": float(drift[-1]),
              "max_servo_error_rad": float(np.max(servo)), "replay_max_theta_diff_rad": float(diff)}
    if frames_dir is not None and pictures:
        times, qpos, theta, s_h = (np.array(c) for c in zip(*pictures))
        rendered = render_run(model_xml(snake.gait, visual=True), times, qpos, theta, s_h, frames_dir,
                              still_times=FRAME_TIMES)
        result["frames"] = rendered["message"]
        result["animation"] = rendered["animation"]
    return result


def _closed_loop_row(name, plant_label, data, extra=None, failed=None) -> dict:
    m = metrics(data) if data is not None else {}
    row = {"case": name, "plant": plant_label, "failed": failed}
    if data is not None:
        lost = _head_lost_time(data)
        row.update({"max_abs_theta_rad": m["max_abs_theta_rad"], "rms_theta_rad": m["rms_theta_rad"],
                    "max_abs_u_rad_s2": m["max_abs_u_rad_s2"], "min_head_z_m": float(np.min(data["head_z"])),
                    "head_up": lost is None and failed is None, "head_lost_at_s": lost})
    row.update(extra or {})
    return row


def _plot_theta(path: Path, runs: dict) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(len(CLOSED_LOOP_CASES), 1, figsize=(8, 3 * len(CLOSED_LOOP_CASES)), sharex=True)
    for ax, case in zip(np.atleast_1d(axes), CLOSED_LOOP_CASES):
        for plant_label, style in (("simplified", "--"), ("multibody", "-")):
            data = runs.get((case, plant_label))
            if data is not None:
                ax.plot(data["time"], data["theta"], style, label=f"{plant_label} plant")
        ax.set_title(case)
        ax.set_ylabel("theta [rad]")
        ax.grid(alpha=0.3)
        ax.legend()
    np.atleast_1d(axes)[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_validate(out_dir: Path, mb_fmu, simple_fmu, controller_fmu, dt: float = 1e-3, t_end: float = 10.0,
                 log=print, sweep: bool = True, goal: bool = True) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = {"dt_s": dt, "t_end_s": t_end, "multibody_params": MULTIBODY_PARAMS,
               "closed_loop_params": CLOSED_LOOP_PARAMS}

    if goal:
        from harness.validate.gait import gait_along
        log(f"the gait against the paper's assumption, the model identified from the multibody "
            f"({MEASURED_EQ_POINTS} s_h; a few minutes on 2 cores, then cached) ...")
        gait_rows = gait_along(MEASURED_EQ_POINTS, log=log)
        summary["gait_along"] = gait_rows
        _plot_gait_along(out_dir / "gait_assumption.png", gait_rows)
        _plot_tail_shape(out_dir / "tail_shape.png", ([r["s_h"] for r in gait_rows],
                                                      [r["psi0_d_multibody"] for r in gait_rows]))
        # its settled equilibria are measured_equilibrium_table's (same grid, settling, iterations)
        grid = np.array([r["s_h"] for r in gait_rows])
        measured = np.array([r["psi0_d_multibody"] for r in gait_rows])
        residual = float(np.max(np.abs([r["equilibrium_residual_nm"] for r in gait_rows])))
    else:
        log("settled equilibrium of the multibody (41 s_h, ~75 s) ...")
        grid, measured, residual = measured_equilibrium_table()
    summary["goal_equilibrium"] = {"s_h": grid.tolist(), "psi0_d": measured.tolist()}
    summary["goal_equilibrium_residual_nm"] = residual
    summary["gait_ground_contact"] = gait_ground_contact((grid, measured))
    from fmu_src.model.snake_model import SnakeModel
    simplified = np.array([float(SnakeModel(k=K).psi0_ref(x)) for x in grid])
    summary["equilibrium_vs_simplified"] = {
        "max_abs_difference_rad": float(np.max(np.abs(measured - simplified))),
        "at_s_h_m": float(grid[np.argmax(np.abs(measured - simplified))]),
        "largest_step_between_points_rad": float(np.max(np.abs(np.diff(measured)))),
        "at_s_h_step_m": float(grid[1:][np.argmax(np.abs(np.diff(measured)))])}
    log("roll-step response at five s_h (settled robot) ...")
    resp = roll_step_response(dt=dt, params=MULTIBODY_PARAMS, equilibrium=(grid, measured))
    _plot_roll_step(out_dir / "roll_step.png", resp)
    with open(out_dir / "roll_step.csv", "w") as fh:
        fh.write("s_h,time,theta_multibody,theta_simplified\n")
        for s_h, row in resp["rows"].items():
            for t, a, b in zip(resp["times"], row["multibody"], row["simplified"]):
                fh.write(f"{s_h:.17g},{t:.17g},{a:.17g},{b:.17g}\n")
    summary["roll_step"] = _roll_step_summary(resp)

    if sweep:
        log("friction / servo stiffness sweep ...")
        summary["sweep"] = friction_servo_sweep(dt=dt, equilibrium=(grid, measured))

    simple = read_fmu(simple_fmu, "plant")
    multibody = read_fmu(mb_fmu, "plant")
    controller = read_fmu(controller_fmu, "controller")
    runs, rows = {}, []
    for case in CLOSED_LOOP_CASES:
        for plant_label, plant, extra_params in (("simplified", simple, {}),
                                                 ("multibody", multibody, CLOSED_LOOP_PARAMS)):
            log(f"closed loop {case} on the {plant_label} plant ...")
            config = RunConfig(dt=dt, t_end=t_end, params=dict(CASES[case], **extra_params),
                               label=f"{case} {plant_label}")
            failed = None
            try:
                result = run_cosimulation(plant, controller, config)
            except CosimError as exc:
                # keep the run up to the failure: the same loop again, stopped a little before it
                failed = str(exc)
                at = re.search(r"at t = ([0-9.eE+-]+) s", failed)
                t_stop = (math.floor(float(at.group(1)) / dt) - 10) * dt if at else 0.0
                if t_stop < 2 * dt:
                    rows.append(_closed_loop_row(case, plant_label, None, failed=failed))
                    continue
                log(f"  failed ({failed.split(':')[-1].strip()[:80]}); rerun up to t = {t_stop:.3f} s")
                config = replace(config, t_end=t_stop)
                result = run_cosimulation(plant, controller, config)
            data = result.data
            runs[(case, plant_label)] = data
            run_dir = out_dir / "runs" / f"{case}_{plant_label}"
            run_dir.mkdir(parents=True, exist_ok=True)
            write_csv(run_dir / "result.csv", data)
            extra = {"wall_s": result.wall_s,
                     "plant_step_us_median": float(np.median(result.plant_step_wall_s) * 1e6)}
            if plant_label == "multibody":
                extra.update(replay_multibody(data, CLOSED_LOOP_PARAMS, run_dir / "frames"))
            rows.append(_closed_loop_row(case, plant_label, data, extra, failed=failed))
    summary["closed_loop"] = rows
    _plot_theta(out_dir / "validate_theta.png", runs)

    reference = runs.get(("nslqc_q1e8", "simplified"))
    if reference is not None:
        log("open loop: the NSLQC command of the simplified plant on the multibody, locked vs free ...")
        ol = open_loop(mb_fmu, reference, CLOSED_LOOP_PARAMS)
        summary["open_loop"] = {k: {kk: vv for kk, vv in v.items() if kk != "data"} for k, v in ol.items()}
    if goal:
        log("both controllers with both models on both plants (controller library) ...")
        loops = model_loops(gait_rows, dt=dt, t_end=t_end, out_dir=out_dir, log=log)
        _plot_models(out_dir / "theta_vs_s_h_models.png", loops)
        summary["model_loops"] = [{k: v for k, v in r.items() if k != "trace"} for r in loops]
        log("input gain along the gait (settled robot) ...")
        summary["input_gain"] = input_gain_along_gait((grid, measured))
        log("input gain along the gait with the tail fitted to the ground lines ...")
        summary["input_gain_fitted_tail"] = input_gain_along_gait((grid, measured), fitted_tail=True)
        log("goal experiments: controller library + multibody core, as designed and re-fitted ...")
        summary["goal"] = goal_runs(dt=dt, t_end=t_end, equilibrium=(grid, measured))
        log("goal experiments with NMPC's model re-fitted to the multibody (input gain, equilibrium) ...")
        gain = [(r["s_h"], r["ratio"]) for r in summary["input_gain"] if r["ratio"] is not None]
        gain = tuple(np.array(c) for c in zip(*gain))
        summary["goal"] += refit_goal_runs(gain, (grid, measured), dt=dt, t_end=t_end)
        # the same past the equilibrium's jump (0.49 m) and the input gain's sign change (0.52 m)
        summary["goal"] += refit_goal_runs(gain, (grid, measured), dt=dt, t_end=t_end, s_h_start=REFIT_LATE_START,
                                           variants=("equilibrium fit", "gain and equilibrium fit"))
    write_report(out_dir / "report.md", summary)
    with open(out_dir / "validate_summary.json", "w") as fh:
        json.dump(summary, fh, indent=2, default=float)
    return summary


def command(args) -> None:
    """``python -m harness validate``; a ValueError is the CLI's one-line error."""
    if not (args.dt > 0):
        raise ValueError(f"--dt must be a positive number of seconds, got {args.dt:g}")
    if not (args.t_end > 0):
        raise ValueError(f"--t-end must be positive, got {args.t_end:g}")
    for path in (args.multibody, args.plant, args.controller):
        if not Path(path).is_file():
            raise ValueError(f"{path}: no such FMU (build it first, see README)")
    run_validate(Path(args.out), args.multibody, args.plant, args.controller, dt=args.dt, t_end=args.t_end,
                 log=lambda line: print(line, flush=True), sweep=not args.no_sweep, goal=not args.no_goal)
    print(f"report: {Path(args.out) / 'report.md'}")


def _f(x, digits=3):
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    return f"{x:.{digits}g}"


def _gait_along_report(rows) -> list[str]:
    lines = ["", "## The gait against the paper's assumption, and the model identified from the multibody", "",
             "Each s_h: the robot settled at its own equilibrium (zero holding torque at theta = 0, 1.5 s "
             "settling). *Tail lift / penetration*: the centre line of the links the reference grounds, settled, "
             "above / below its rest height z = 0; *gait shape*: the commanded shape's deepest point below the "
             "ground over psi0_d +- 0.3 rad. *Base sideways*: link k+1's Y motion per radian of a 0.1 rad roll "
             "step (the paper's cart: -r0 = -28 mm/rad); *rocking*: its rotation about the two axes across the "
             "passive axis per radian. *Ratio*: theta's roll-step response multibody / simplified at 0.15 s. "
             "*Identified*: theta'' = a1 theta + a2 (psi0 - psi0_d) + a3 dtheta + a4 dpsi0 + b u fitted by "
             "output error to the robot's responses from its settled state "
             "(fmu_src.multibody.identification, docs/identified-model.md); *VAF fit / check*: the variance "
             "of theta it explains on the fit's responses / on responses it did not see. *Unstable mode*: the pole lambda of theta'' = a1 theta + a3 dtheta "
             "with the largest real part (its growth rate; 'osc f Hz': a growing oscillation, complex "
             "lambda; none: no unstable pole); *g* = b + a4/lambda + a2/lambda^2 there (|g| for an "
             "oscillation). Figure: "
             "[gait_assumption.png](gait_assumption.png).", "",
             "| s_h [m] | psi0_d multibody [rad] | psi0_d simplified [rad] | tail lift [mm] | tail penetration [mm] "
             "| gait shape below ground [mm] | base sideways [mm/rad] | base rocking [rad/rad] | ratio | "
             "unstable mode id / simpl [1/s] | g identified | g simplified | VAF fit / check |",
             "|" + "---|" * 13]
    for r in rows:
        if "identified" not in r:
            lines.append(f"| {r['s_h']:.4g} | {_f(r['psi0_d_multibody'])} | failed: {r.get('failed', '')} ||||||||||")
            continue
        i, m = r["identified"], r["simplified"]
        lines.append(f"| {r['s_h']:.4g} | {_f(r['psi0_d_multibody'])} | {_f(r['psi0_d_simplified'])} | "
                     f"{r['settled_tail_lift_m'] * 1e3:.1f} | {r['settled_tail_penetration_m'] * 1e3:.1f} | "
                     f"{r['gait_penetration_band_m'] * 1e3:.1f} | {r['base_sideways_per_roll_m'] * 1e3:.1f} | "
                     f"{_f(r['base_rocking_per_roll'], 2)} | {_f(r['roll_step_ratio'], 2)} | "
                     f"{_mode(i)} / {_mode(m)} | {_gain(i)} | {_gain(m)} | "
                     f"{_f(i['vaf_fit'], 3)} / {_f(i['vaf_check'], 3)} |")
    return lines


def _mode(m) -> str:
    if m.get("growth") is None:
        return "none"
    return _f(m["growth"]) + (f" osc {m['frequency_hz']:.2g} Hz" if m["frequency_hz"] else "")


def _gain(m) -> str:
    if m.get("growth") is None:
        return "–"
    return _f(m["g"]) if m["frequency_hz"] == 0 else f"abs {_f(m['g_abs'])}"


def _relative(file, folder: Path) -> str:
    try:
        return str(Path(file).resolve().relative_to(Path(folder).resolve()))
    except ValueError:
        return str(file)


def write_report(path: Path, s: dict) -> None:
    lines = ["# Controller-in-the-loop validation on the multibody robot (MuJoCo)", "",
             f"Communication step {s['dt_s']:g} s, {s['t_end_s']:g} s runs; multibody parameters "
             f"{s['multibody_params']} (others at their defaults).", "",
             "## Roll-step response of theta",
             f"A {ROLL_STEP:g} rad roll step (bang-bang u over {ROLL_STEP_TIME:g} s) from each plant's own "
             f"equilibrium (multibody: its settled one, {MEASURED_EQ_SETTLE:g} s settling); theta with the "
             f"step minus theta without, at t = {ROLL_STEP_WINDOW:g} s.", "",
             "Also: the growth rate of a 0.01 rad passive-joint perturbation (multibody, fitted over the "
             "last two thirds of the window) against the simplified model's unstable eigenvalue, and how far "
             "theta drifts in the window when released at the multibody's settled equilibrium.", "",
             "| s_h [m] | multibody [rad] | simplified [rad] | same sign | ratio | psi0_d multibody | psi0_d simplified "
             "| growth multibody [1/s] | growth simplified [1/s] | drift from equilibrium [rad] |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in s["roll_step"]:
        lines.append(f"| {r['s_h']:g} | {_f(r['dtheta_multibody_rad'])} | {_f(r['dtheta_simplified_rad'])} | "
                     f"{_f(r['same_sign'])} | {_f(r['ratio'])} | {_f(r['psi0_ref_multibody'])} | "
                     f"{_f(r['psi0_ref_simplified'])} | {_f(r['growth_multibody_1_s'])} | "
                     f"{_f(r['growth_simplified_1_s'])} | {_f(r['drift_from_equilibrium_rad'])} |")
    lines += ["", "## Closed loop (controller FMU on both plants)", "",
              "| case | plant | max abs theta [rad] | RMS theta [rad] | max abs u [rad/s2] | min head_z [m] | "
              "head up | head lost at [s] | max abs tail slip [m] | tail drift [m] | wall [s] |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in s["closed_loop"]:
        if r.get("failed") and r.get("max_abs_theta_rad") is None:
            lines.append(f"| {r['case']} | {r['plant']} | failed: {r['failed']} |||||||||")
            continue
        lines.append(f"| {r['case']} | {r['plant']} | {_f(r['max_abs_theta_rad'])} | {_f(r['rms_theta_rad'])} | "
                     f"{_f(r['max_abs_u_rad_s2'])} | {_f(r['min_head_z_m'])} | {_f(r['head_up'])} | "
                     f"{_f(r['head_lost_at_s'])} | {_f(r.get('max_abs_tail_slip_m'))} | "
                     f"{_f(r.get('final_tail_drift_m'))} | {_f(r.get('wall_s'))} |")
    for r in s["closed_loop"]:
        if r.get("failed") and r.get("max_abs_theta_rad") is not None:
            lines.append(f"\n{r['case']} on the {r['plant']} plant stopped: {r['failed']} (figures up to "
                         f"the last step before).")
    for r in s["closed_loop"]:
        if r.get("frames"):
            lines.append(f"\nFrames ({r['case']}): {r['frames']}; replay through the core reproduces the FMU's "
                         f"theta to {_f(r['replay_max_theta_diff_rad'])} rad."
                         + (f" Animation: [{_relative(r['animation'], path.parent)}]"
                            f"({_relative(r['animation'], path.parent)})" if r.get("animation") else ""))
    if "open_loop" in s:
        lines += ["", "## Open loop: the simplified plant's NSLQC command on the multibody", "",
                  "| passive joint | max abs theta [rad] | min head_z [m] | max abs tail slip [m] | reached [s] | failure |",
                  "|---|---|---|---|---|---|"]
        for label, r in s["open_loop"].items():
            lines.append(f"| {label} | {_f(r['max_abs_theta_rad'])} | {_f(r['min_head_z_m'])} | "
                         f"{_f(r['max_abs_tail_slip_m'])} | {_f(r['t_reached_s'])} | {r['failed'] or ''} |")
    if s.get("sweep"):
        ratio_keys = [k for k in s["sweep"][0] if k.startswith("ratio_s")]
        lines += ["", "## Ground friction and servo stiffness sweep", "",
                  "Roll-step response ratio multibody/simplified (1 = the simplified model's input gain), "
                  f"tail slip of a {SWEEP_ROLL:g} rad roll (head held) as a fraction of rolling without slip, "
                  "fore-aft drift, largest servo error.", "",
                  "| floor friction | servo kp [N.m/rad] | " + " | ".join(f"ratio at s_h = {k[7:]}" for k in ratio_keys)
                  + " | slip fraction | drift [m] | max servo error [rad] |",
                  "|---|---|" + "---|" * len(ratio_keys) + "---|---|---|"]
        for r in s["sweep"]:
            if r.get("failed"):
                lines.append(f"| {r['floor_friction']:g} | {r['servo_kp']:g} | failed: {r['failed']} |")
                continue
            lines.append(f"| {r['floor_friction']:g} | {r['servo_kp']:g} | "
                         + " | ".join(_f(r[k]) for k in ratio_keys)
                         + f" | {_f(r['slip_fraction'])} | {_f(r['drift_m'])} | {_f(r['max_servo_error_rad'])} |")
    if s.get("goal"):
        lines += ["", "## Goal: head up for the whole run under the controllers on the multibody", "",
                  "The controller library in a plain loop with the multibody core (same sampling as the "
                  "harness). Each variant adds to the one before. *As designed*: the paper's controller, "
                  "the robot released at rest. *Measured equilibrium*: the controller is given "
                  "psi0 - psi0_d_multibody + psi0_d_simplified, psi0_d_multibody the settled robot's "
                  f"equilibrium (zero holding torque; {MEASURED_EQ_POINTS} points, {MEASURED_EQ_SETTLE:g} s "
                  "settling each"
                  + (f", largest residual torque {_f(s.get('goal_equilibrium_residual_nm'))} N.m" if
                     s.get('goal_equilibrium_residual_nm') is not None else "")
                  + "). *Gait moving at the start*: the robot released moving with the gait "
                  f"(gait_rate_start = {GAIT_RATE:.4g} m/s) instead of at rest. *Rates low-passed*: dtheta "
                  f"through a first-order filter of {RATE_FILTER_TAU:g} s. *refit*: the controller's model "
                  "re-fitted to the multibody (refit_model_functions) on the moving-start variant, the robot "
                  "released at and regulated to the model's equilibrium: *gain fit* scales the u-term of "
                  "theta'' by the input-gain ratio of the table below (closed-form tail), *equilibrium fit* "
                  "moves the model's equilibrium to the settled one (the measured-equilibrium shift, inside "
                  "the model), then both; *gait from ... m*: the same with the gait (schedule and robot) "
                  "started there at the same rate, the run shortened to the rest of the gait. A run stops "
                  f"once |theta| > {GOAL_STOP_THETA:g} rad.", "",
                  "| case | variant | max abs theta [rad] | RMS theta [rad] | max abs u [rad/s2] | min head_z [m] | "
                  "head up | head lost at [s] | reached [s] | median NMPC residual | NMPC fallbacks | failure |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in s["goal"]:
            lines.append(f"| {r['case']} | {r['variant']} | {_f(r['max_abs_theta_rad'])} | {_f(r['rms_theta_rad'])} | "
                         f"{_f(r['max_abs_u_rad_s2'])} | {_f(r['min_head_z_m'])} | {_f(r['head_up'])} | "
                         f"{_f(r['head_lost_at_s'])} | {_f(r['reached_s'])} | {_f(r.get('median_residual'))} | "
                         f"{r.get('nmpc_fallbacks', '')} | {r['failed'] or ''} |")
    if s.get("equilibrium_vs_simplified"):
        e = s["equilibrium_vs_simplified"]
        lines += ["", "## Settled equilibrium against the simplified model's", "",
                  f"psi0_d of the settled multibody ({MEASURED_EQ_POINTS} s_h, {MEASURED_EQ_SETTLE:g} s settling) "
                  f"differs from the simplified model's by up to {_f(e['max_abs_difference_rad'])} rad (at s_h = "
                  f"{_f(e['at_s_h_m'])} m); its largest step between neighbouring points is "
                  f"{_f(e['largest_step_between_points_rad'])} rad (at s_h = {_f(e['at_s_h_step_m'])} m)."]
    if s.get("gait_ground_contact"):
        lines += ["", "## The gait's tail on the ground (kinematic)", "",
                  "The paper's tail is a cart on two ground lines. Deepest point of the gait shape's tail "
                  "centre line below the ground (penetration) and the largest height error of the points "
                  "the reference puts on the lines, at the settled equilibrium roll and the worst over "
                  "all rolls (5 deg grid).", "",
                  "| s_h [m] | psi0_d [rad] | penetration at psi0_d [mm] | line error at psi0_d [mm] | "
                  "worst penetration [mm] | worst line error [mm] | worst at roll [rad] |",
                  "|---|---|---|---|---|---|---|"]
        for r in s["gait_ground_contact"]:
            lines.append(f"| {r['s_h']:g} | {_f(r['psi0_d'])} | {r['penetration_at_eq_m'] * 1e3:.1f} | "
                         f"{r['ground_error_at_eq_m'] * 1e3:.1f} | {r['worst_penetration_m'] * 1e3:.1f} | "
                         f"{r['worst_ground_error_m'] * 1e3:.1f} | {_f(r['worst_roll_rad'])} |")
    for key, title in (("input_gain", "Input gain along the gait (settled robot)"),
                       ("input_gain_fitted_tail", "Input gain with the tail fitted to the ground lines (settled robot)")):
        if not s.get(key):
            continue
        lines += ["", f"## {title}", "",
                  f"The roll step above, {GAIN_WINDOW:g} s window, each plant at its own settled equilibrium "
                  f"(multibody: the measured table, {MEASURED_EQ_SETTLE:g} s settling). *Base turn*: how far "
                  "link k+1 (the passive joint's base) turns about the passive axis against the gait "
                  "generator's frame, per radian of commanded roll; *base tilt*: its rotation about the other "
                  "two axes. The simplified model's base follows the roll exactly (both 0); a base turn of b "
                  "moves theta by -b per radian of roll with the head still.", "",
                  "*Settled base offset*: the settled base's rotation from the gait generator's frame "
                  "before the step (the robot tilted onto its contacts).", "",
                  "*Base sideways*: the base's sideways (Y) shift per radian of roll in the step (the simplified "
                  "model's cart: -r0 = -28 mm/rad). *Tail penetration / line error*: the gait shape's tail at "
                  "psi0_d (kinematic, as the ground-contact table).", "",
                  "| s_h [m] | multibody [rad] | simplified [rad] | ratio | base turn [rad/rad] | base tilt [rad/rad] "
                  "| settled base offset [rad] | base sideways [mm/rad] | tail penetration [mm] | tail line error [mm] "
                  "| psi0_d multibody [rad] | psi0_d simplified [rad] |",
                  "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in s[key]:
            lines.append(f"| {r['s_h']:g} | {_f(r['dtheta_multibody_rad'])} | {_f(r['dtheta_simplified_rad'])} | "
                         f"{_f(r['ratio'])} | {_f(r['base_turn_per_roll'])} | {_f(r['base_tilt_per_roll'])} | "
                         f"{_f(r.get('settled_base_offset_rad'))} | {r['base_shift_y_per_roll_m'] * 1e3:.1f} | "
                         f"{r['gait_penetration_m'] * 1e3:.1f} | "
                         f"{r['gait_ground_error_m'] * 1e3:.1f} | {_f(r.get('psi0_d_multibody'))} | "
                         f"{_f(r.get('psi0_d_simplified'))} |")
    if s.get("gait_along"):
        lines += _gait_along_report(s["gait_along"])
    if s.get("model_loops"):
        lines += ["", "## Both controllers, both models, both plants (controller library)", "",
                  "The controller library in the harness's sampling (1 ms, u and s_h held) with the simplified "
                  "model or the model identified from the multibody (table above); the multibody released moving "
                  "with the gait at the controller model's equilibrium, the simplified plant at its own. "
                  "theta against s_h: [theta_vs_s_h_models.png](theta_vs_s_h_models.png).", "",
                  "| case | model | plant | max abs theta [rad] | max abs u [rad/s2] | head up | head lost at [s] | "
                  "reached [s] | NMPC fallbacks | animation |", "|---|---|---|---|---|---|---|---|---|---|"]
        for r in s["model_loops"]:
            anim = f"[gif]({_relative(r['animation'], path.parent)})" if r.get("animation") else ""
            lines.append(f"| {r['case']} | {r['model']} | {r['plant']} | {_f(r['max_abs_theta_rad'])} | "
                         f"{_f(r['max_abs_u_rad_s2'])} | {_f(r['head_up'])} | {_f(r['head_lost_at_s'])} | "
                         f"{_f(r['reached_s'])} | {r.get('nmpc_fallbacks', '')} | {anim} |")
    lines += ["", f"Head up: |theta| stays below {HEAD_LOST_THETA:g} rad for the whole run.", ""]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
