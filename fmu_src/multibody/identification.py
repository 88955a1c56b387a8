"""The controller's model identified from the multibody robot, along the gait.

At each s_h: the settled equilibrium roll psi0_d (zero holding torque at theta = 0, the core's
``measured_equilibrium``), the full linearisation of one MuJoCo step there (``mujoco.mjd_transitionFD``
on the core's model, with the commanded roll and its rate appended as the core steps them), and two
reductions of it:

* the controller's four-state model (theta, psi0, dtheta, dpsi0; u = roll acceleration) of the
  simplified model's structure, theta'' = a1 theta + a2 psi0 + a3 dtheta + a4 dpsi0 + b u,
  psi0'' = u: fitted by output error to short responses of the full linearisation (kicks, a roll
  step, a roll ramp, a sine, a random input), scored by the variance of theta it explains on
  other responses of the full linearisation (VAF);
* a higher-order model where four states do not fit: the full linearisation's modes slower than a
  cut-off kept (ordered real Schur form, block-diagonalised), the faster ones residualised (their
  static response kept as a feed-through); the cut-off is raised until VAF >= ORDER_VAF_TARGET.

Then checks on runs the fits did not see (fresh perturbation runs of the nonlinear core, other
seeds and amplitudes): one-step and 50-ms-ahead prediction errors of the identified models and of
the simplified model (``fmu_src.model.snake_model.SnakeModel.linearize``) on the same data, and along the gait
the unstable pole lambda, the input gain g = b + a4/lambda + a2/lambda^2 and det Q_C of both
four-state models.

Library: functions return plain tables (lists of dicts); ``identify_gait`` caches its result on
disk keyed by the hash of the core's and this module's sources and the parameters.  The table file
(``write_table`` / ``read_table``) is what a controller would read: docs/identified-model.md.

    python -m fmu_src.multibody.identification --out DIR [--points 41] [--jobs 2]
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import scipy.linalg as sla
from scipy.optimize import least_squares

from fmu_src.multibody import snake_multibody_core as core

K = 5
TABLE_FORMAT = "snake-identified-model/1"
# The gait's s_h points (the settled equilibrium moves ~0.7 rad within 2.5 cm near 0.49 m: 1.2 cm).
IDENT_POINTS = 41
# Settled equilibrium: harness.validate.report's settings (1.5 s of settling, secant to 1e-4 N.m).
EQ_SETTLE = 1.5
EQ_ITERATIONS = 10
EQ_TOL = 1e-4
FD_EPS = 1e-6                   # mjd_transitionFD's perturbation (centred)
COMM_STEP = 1e-3                # s: the controllers' and the harness's step; u held over it
FIT_WINDOW = 0.2                # s of each fit response
# Responses the fit sees (full linearisation): (name, theta0, dtheta0, dpsi0_0, input law).
FIT_SEED = 0
CHECK_SEEDS = (11, 12)          # responses of the full linearisation for the VAF, not fitted
CHECK_AMPLITUDE = 15.0          # rad/s2 of their random input
# Higher-order model: cut-offs tried (rad/s, |log(z)|/h of a mode), and the VAF that stops the search.
ORDER_CUTOFFS = (15.0, 30.0, 60.0, 120.0, 250.0, 500.0, 1000.0)
ORDER_VAF_TARGET = 0.95
FOUR_STATE_FITS = 0.9           # below this VAF the four-state model is flagged as not fitting
EQ_RESIDUAL_OK = 1e-2           # N.m: a larger holding torque left means the equilibrium was not found
# Prediction checks on the nonlinear core (fresh runs): length, random input, kick, stop level.
CHECK_RUN_TIME = 0.25           # s
CHECK_RUN_SEEDS = (101, 102)
CHECK_RUN_AMPLITUDE = 8.0       # rad/s2 rms of the random input (held 10 ms)
CHECK_RUN_HOLD = 0.01           # s
CHECK_RUN_KICK = 0.05           # rad/s of dtheta at the release (second run)
CHECK_RUN_STOP_THETA = 0.3      # rad from the start: the run stops, the linear regime is left
HORIZONS = (1, 50)              # prediction horizons in communication steps
CACHE_ENV = "SNAKE_IDENTIFICATION_CACHE"


# -- parameters, hashes, cache --------------------------------------------------------------
def default_params() -> core.Params:
    """The multibody FMU's defaults (the core's DEFAULTS)."""
    return core.Params()


def source_hash() -> str:
    """sha256 of the core's and this module's sources: a change of either invalidates the cache."""
    h = hashlib.sha256()
    for path in (Path(core.__file__), Path(__file__)):
        h.update(path.read_bytes())
    return h.hexdigest()


def cache_key(params: core.Params, points: int) -> str:
    blob = json.dumps({"source": source_hash(), "params": asdict(params), "k": K, "points": points},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def cache_dir() -> Path:
    env = os.environ.get(CACHE_ENV)
    return Path(env) if env else Path(__file__).resolve().parents[2] / "build" / "identification"


# -- the full linearisation --------------------------------------------------------------------
@dataclass
class FullLinearisation:
    """One MuJoCo step of the core about a settled state, roll appended: z+ = Ad z + Bd u.

    z = [dq (nv, tangent of qpos), dv (nv), dpsi0, ddpsi0]; u held over the step; h the MuJoCo step."""
    Ad: np.ndarray
    Bd: np.ndarray
    h: float
    idx: tuple          # indices in z of (theta, psi0, dtheta, dpsi0)
    qpos: np.ndarray    # the linearisation point
    s_h: float
    psi0: float

    @property
    def substeps(self) -> int:
        return max(1, int(round(COMM_STEP / self.h)))

    def deviation(self, qpos, qvel, psi0, dpsi0, model) -> np.ndarray:
        """z of a measured state of the core (its MuJoCo qpos, qvel and commanded roll)."""
        import mujoco
        nv = model.nv
        dq = np.zeros(nv)
        mujoco.mj_differentiatePos(model, dq, 1.0, self.qpos, qpos)
        return np.concatenate([dq, qvel, [psi0 - self.psi0, dpsi0]])


def servo_roll_slope(snake: core.MultibodySnake, s_h: float, psi0: float) -> np.ndarray:
    """d ctrl / d psi0 of the servo targets the core steps with (its gait table), per actuator."""
    table = snake._table()
    e = table.dpsi if isinstance(table, core.GaitTable) else 1e-4
    slope = np.zeros(snake.model.nu)
    dq = (table(s_h, psi0 + e) - table(s_h, psi0 - e)) / (2 * e)
    slope[snake._servo_act] = dq[snake._servo_joint]
    return slope


def full_linearisation(snake: core.MultibodySnake, s_h: float, psi0: float, start=None) -> FullLinearisation:
    """Settle the robot at (s_h, psi0) (or restore its settled snapshot ``start``), release it at
    rest and linearise one MuJoCo step there."""
    import mujoco
    if start is None:
        snake.reset(s_h, psi0=psi0)
    else:
        snake.restore(start)
    m, d = snake.model, snake.data
    snake._set_targets(s_h, psi0)          # the targets the core steps with (table), passive joint free
    d.qvel[:] = 0.0                        # the settled state at rest (its residual creep is not modelled)
    mujoco.mj_forward(m, d)
    nv, h = m.nv, float(m.opt.timestep)
    A = np.zeros((2 * nv, 2 * nv))
    B = np.zeros((2 * nv, m.nu))
    mujoco.mjd_transitionFD(m, d, FD_EPS, True, A, B, None, None)
    # the core's step: targets at the mid-step roll psi + dpsi h/2 + u h^2/8, then psi, dpsi advance
    bg = B @ servo_roll_slope(snake, s_h, psi0)
    N = 2 * nv + 2
    Ad = np.zeros((N, N))
    Ad[:2 * nv, :2 * nv] = A
    Ad[:2 * nv, 2 * nv] = bg
    Ad[:2 * nv, 2 * nv + 1] = bg * h / 2
    Ad[2 * nv, 2 * nv], Ad[2 * nv, 2 * nv + 1], Ad[2 * nv + 1, 2 * nv + 1] = 1.0, h, 1.0
    Bd = np.concatenate([bg * h * h / 8, [h * h / 2, h]])
    j = snake.dadr[snake.k]
    return FullLinearisation(Ad, Bd, h, (j, 2 * nv, nv + j, 2 * nv + 1), d.qpos.copy(), float(s_h), float(psi0))


def synthetic_linearisation(A_c: np.ndarray, B_c: np.ndarray, h: float, idx=(0, 1, 2, 3)) -> FullLinearisation:
    """A FullLinearisation of a known continuous system (exact ZOH discretisation): for checking the
    reductions against systems they did not come from."""
    Ad, Bd = discretise(A_c, B_c, h)
    return FullLinearisation(Ad, Bd, h, tuple(idx), np.zeros(0), float("nan"), 0.0)


# -- responses -----------------------------------------------------------------------------------
def _bang(n_sub: int, h: float, roll=0.1, duration=0.1) -> np.ndarray:
    a = 4 * roll / duration ** 2
    t = np.arange(n_sub) * h
    return np.where(t < duration / 2, a, np.where(t < duration, -a, 0.0))


def _held(values: np.ndarray, n_sub: int, hold: int) -> np.ndarray:
    return np.repeat(values, hold)[:n_sub]


def fit_experiments(h: float, window: float = FIT_WINDOW, seed: int = FIT_SEED):
    """The fit's responses: (x0 = [theta, psi0, dtheta, dpsi0], u per MuJoCo step), u held per 1 ms."""
    n = int(round(window / h))
    sub = max(1, int(round(COMM_STEP / h)))
    rng = np.random.default_rng(seed)
    t = np.arange(n) * h
    zero = np.zeros(n)
    sine = _held(10.0 * np.sin(2 * math.pi * 10.0 * t[::sub]), n, sub)
    return [(np.array([0.01, 0, 0, 0]), zero), (np.array([0, 0, 0.1, 0]), zero),
            (np.zeros(4), _bang(n, h)), (np.array([0, 0, 0, 0.5]), zero),
            (np.zeros(4), sine), (np.zeros(4), _held(10.0 * rng.standard_normal(n // sub + 1), n, sub))]


def check_experiments(h: float, window: float = FIT_WINDOW, seeds=CHECK_SEEDS, amplitude=CHECK_AMPLITUDE):
    """Responses for the VAF (not fitted): random inputs held 10 ms, with a small kick."""
    n = int(round(window / h))
    hold = max(1, int(round(CHECK_RUN_HOLD / h)))
    out = []
    for s in seeds:
        rng = np.random.default_rng(s)
        x0 = np.array([0.005, 0.0, 0.05, 0.0]) * rng.standard_normal(4)
        out.append((x0, _held(amplitude * rng.standard_normal(n // hold + 1), n, hold)))
    return out


def simulate(Ad, Bd, z0, u) -> np.ndarray:
    """States (len(u)+1, n) of z+ = Ad z + Bd u."""
    z = np.empty((len(u) + 1, len(z0)))
    z[0] = z0
    for i, ui in enumerate(u):
        z[i + 1] = Ad @ z[i] + Bd * ui
    return z


def full_responses(lin: FullLinearisation, experiments, h: float | None = None):
    """(theta, dtheta) responses (steps+1,) of the full linearisation, from x0 in the four
    coordinates, u given per step h (a multiple of the MuJoCo step; default: the MuJoCo step)."""
    sub = 1 if h is None else max(1, int(round(h / lin.h)))
    out = []
    for x0, u in experiments:
        z0 = np.zeros(lin.Ad.shape[0])
        z0[list(lin.idx)] = x0
        z = simulate(lin.Ad, lin.Bd, z0, np.repeat(u, sub))[::sub]
        out.append((z[:, lin.idx[0]], z[:, lin.idx[2]]))
    return out


def vaf(y, y_hat) -> float:
    """Variance of y accounted for by y_hat (1 = all)."""
    y, y_hat = np.asarray(y), np.asarray(y_hat)
    v = np.var(y)
    return float(1 - np.var(y - y_hat) / v) if v > 0 else float("nan")


# -- the four-state model ------------------------------------------------------------------------
def four_state_matrices(a, b):
    """(A, B) of the controller's structure: x = [theta, psi0, dtheta, dpsi0]."""
    A = np.zeros((4, 4))
    A[0, 2] = A[1, 3] = 1.0
    A[2] = a
    return A, np.array([0.0, 0.0, b, 1.0])


def _expm_small(M: np.ndarray) -> np.ndarray:
    """exp(M) of a small matrix: scaling and squaring with a Taylor series (scipy's expm costs ~30 ms
    per 5x5 call here, most of a fit's time)."""
    norm = float(np.abs(M).sum(axis=1).max())
    squarings = max(0, int(math.ceil(math.log2(norm))) + 1) if norm > 0.5 else 0
    X = M / 2.0 ** squarings
    term = np.eye(len(M))
    out = term.copy()
    for j in range(1, 14):
        term = term @ X / j
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


def discretise(A, B, h):
    """Exact zero-order-hold discretisation at step h."""
    n = A.shape[0]
    M = _expm_small(np.block([[A, B.reshape(n, 1)], [np.zeros((1, n + 1))]]) * h)
    return M[:n, :n], M[:n, n]


def _four_state_responses(theta, experiments, h):
    Ad, Bd = discretise(*four_state_matrices(theta[:4], theta[4]), h)
    X0 = np.stack([x0 for x0, _ in experiments], axis=1)
    U = np.stack([u for _, u in experiments], axis=1)
    X = np.empty((U.shape[0] + 1, 4, U.shape[1]))
    X[0] = X0
    for i in range(U.shape[0]):
        X[i + 1] = Ad @ X[i] + Bd[:, None] * U[i]
    return X


def _equation_error_guess(h: float, experiments, responses):
    """Least squares of dtheta's increments on mid-step states and u (a linear start for the fit)."""
    rows, rhs = [], []
    for (x0, u), (th, dth) in zip(experiments, responses):
        psi = simulate(np.array([[1.0, h], [0.0, 1.0]]), np.array([h * h / 2, h]), x0[[1, 3]], u)
        mid = lambda a: 0.5 * (a[1:] + a[:-1])
        rows.append(np.column_stack([mid(th), mid(psi[:, 0]), mid(dth), mid(psi[:, 1]), u]))
        rhs.append(np.diff(dth) / h)
    M, r = np.concatenate(rows), np.concatenate(rhs)
    return np.linalg.lstsq(M, r, rcond=None)[0]


def fit_responses(experiments, responses, h: float, pole_guess: float) -> np.ndarray:
    """(a1, a2, a3, a4, b) of the four-state model fitted by output error to responses (theta,
    dtheta) of experiments (x0, u per step h): theta and dtheta, each response weighted by its own rms."""
    scale = [(max(np.sqrt(np.mean(th ** 2)), 1e-12), max(np.sqrt(np.mean(dth ** 2)), 1e-12))
             for th, dth in responses]

    def residual(theta):
        X = _four_state_responses(theta, experiments, h)
        return np.concatenate([np.concatenate([(X[:, 0, e] - th) / st, (X[:, 2, e] - dth) / sd])
                               for e, ((th, dth), (st, sd)) in enumerate(zip(responses, scale))])

    # starts: the equation-error estimate (biased by the fast modes in dtheta's increments) and the
    # unstable pole as a pendulum's (a1 = lambda^2); the best fit is kept
    guess = _equation_error_guess(h, experiments, responses)
    lam = max(pole_guess, 0.1)
    starts = [guess, np.array([lam ** 2, 0.0, 0.0, 0.0, guess[4]]), np.array([lam ** 2, 0.0, 0.0, 0.0, 0.0])]
    fits = []
    for x0 in starts:
        try:
            fits.append(least_squares(residual, x0, x_scale=np.maximum(np.abs(x0), 1.0), method="lm"))
        except (ValueError, np.linalg.LinAlgError):
            continue
    return min(fits, key=lambda f: f.cost).x


def _score(theta, experiments, responses, h) -> float:
    X = _four_state_responses(theta, experiments, h)
    return float(np.mean([vaf(th, X[:, 0, e]) for e, (th, _) in enumerate(responses)]))


def fit_four_state(lin: FullLinearisation, experiments=None, check=None) -> dict:
    """The four-state model fitted to the full linearisation's responses; VAF of theta on the fit's
    responses and on check responses it did not see."""
    h = lin.h * lin.substeps       # the communication step: u held over it, responses sampled at it
    experiments = experiments if experiments is not None else fit_experiments(h)
    check = check if check is not None else check_experiments(h)
    responses = full_responses(lin, experiments, h)
    lam = float(np.max(np.log(np.abs(np.linalg.eigvals(lin.Ad)) + 1e-300)) / lin.h)
    theta = fit_responses(experiments, responses, h, lam)
    A, B = four_state_matrices(theta[:4], theta[4])
    return {"A": A, "B": B, "vaf_fit": _score(theta, experiments, responses, h),
            "vaf_check": _score(theta, check, full_responses(lin, check, h), h)}


def core_responses(snake, start, s_h: float, experiments, h: float = COMM_STEP):
    """(theta, dtheta) responses of the nonlinear core from the settled state ``start`` (released at
    rest), each minus the response without perturbation (the settled state's own drift)."""
    def run(x0, u):
        snake.restore(start)
        d = snake.data
        d.qvel[:] = 0.0
        d.qpos[snake.qadr[snake.k]] += x0[0]
        d.qvel[snake.dadr[snake.k]] += x0[2]
        snake.psi0 += x0[1]
        snake.dpsi0 = x0[3]
        snake._mj.mj_forward(snake.model, d)
        th, dth = [snake.theta], [snake.dtheta]
        for ui in u:
            snake.step(float(ui), s_h, h)
            th.append(snake.theta), dth.append(snake.dtheta)
        return np.array(th), np.array(dth)
    n = max(len(u) for _, u in experiments)
    th0, dth0 = run(np.zeros(4), np.zeros(n))
    out = []
    for x0, u in experiments:
        th, dth = run(x0, u)
        out.append((th - th0[:len(th)], dth - dth0[:len(th)]))
    return out


def fit_four_state_core(snake, s_h: float, psi0_d: float, pole_guess: float, start=None) -> dict:
    """The four-state model fitted to responses of the nonlinear core itself (same experiments as
    fit_four_state, at the communication step); VAF on core responses it did not see.  start: the
    settled snapshot at (s_h, psi0_d) (default: settle now)."""
    if start is None:
        snake.reset(s_h, psi0=psi0_d)
        start = snake.snapshot()
    experiments, check = fit_experiments(COMM_STEP), check_experiments(COMM_STEP)
    responses = core_responses(snake, start, s_h, experiments)
    theta = fit_responses(experiments, responses, COMM_STEP, pole_guess)
    A, B = four_state_matrices(theta[:4], theta[4])
    return {"A": A, "B": B, "vaf_fit": _score(theta, experiments, responses, COMM_STEP),
            "vaf_check": _score(theta, check, core_responses(snake, start, s_h, check), COMM_STEP)}


def four_state_figures(A, B) -> dict:
    """Unstable pole lambda, input gain g = b + a4/lambda + a2/lambda^2, modal gain (the unstable
    mode's growth of theta per unit u: w.B / w.v with C_theta v = 1), det Q_C = det[B AB A^2B A^3B]."""
    ev = np.linalg.eigvals(A)
    lam = float(ev.real.max())
    pole, g = input_gain_at_unstable_pole(*A[2], B[2])
    # g of a real unstable pole; nan without one or for a growing oscillation (mode_gain has |g| there)
    g = g if pole is not None and not isinstance(pole, complex) else float("nan")
    Q = np.column_stack([np.linalg.matrix_power(A, j) @ B for j in range(4)])
    return {"lambda": lam, "g": float(g), "modal_gain": modal_gain(A, B, np.eye(4)[0]),
            "det_QC": float(np.linalg.det(Q))}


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


def mode_gain(A, B) -> dict:
    """input_gain_at_unstable_pole of the four-state (A, B) as plain numbers: growth rate
    (Re lambda), frequency (|Im lambda| / 2 pi, 0 for a real pole), g (real pole) or |g| and its
    phase (oscillation); all None without an unstable pole."""
    lam, g = input_gain_at_unstable_pole(*np.asarray(A, float)[2], float(np.asarray(B, float)[2]))
    if lam is None:
        return {"growth": None, "frequency_hz": None, "g": None, "g_abs": None, "g_phase": None}
    oscillating = isinstance(lam, complex)
    return {"growth": float(lam.real), "frequency_hz": float(abs(lam.imag) / (2 * math.pi)) if oscillating else 0.0,
            "g": None if oscillating else float(g), "g_abs": float(abs(g)),
            "g_phase": float(np.angle(g)) if oscillating else (0.0 if g >= 0 else math.pi)}


def modal_gain(A, B, c_theta) -> float:
    """w.B / w.v of the most unstable mode (right eigenvector v with c_theta.v = 1, left w); nan
    without an unstable mode (the roll's double integrator at 0 is a Jordan block, w.v = 0)."""
    ev, V = np.linalg.eig(A)
    i = int(np.argmax(ev.real))
    if ev[i].real <= 1e-9 or abs(c_theta @ V[:, i]) < 1e-12:
        return float("nan")
    v = V[:, i] / (c_theta @ V[:, i])
    evl, W = np.linalg.eig(A.T)
    w = W[:, int(np.argmin(np.abs(evl - ev[i])))]
    return float(np.real((w @ B) / (w @ v)))


# -- the higher-order model ----------------------------------------------------------------------
def reduce_modal(lin: FullLinearisation, cutoff: float) -> dict:
    """The full linearisation's modes with |log z|/h < cutoff (rad/s) kept, the faster ones dropped.

    The slow modes (ordered real Schur form, decoupled from the fast ones by a Sylvester equation)
    are written in coordinates x = [theta, psi0, dtheta, dpsi0, extra...]: the four controller
    coordinates first (their slow part), then the rest of the slow subspace (orthonormal complement).
    Returns discrete (Ad, Bd) on x, and P (n, N) giving x of a full deviation z."""
    h, N = lin.h, lin.Ad.shape[0]

    def slow(re, im):
        z = complex(re, im)
        return abs(z) > 1e-12 and abs(np.log(z)) / h < cutoff
    T, Z, n = sla.schur(lin.Ad, output="real", sort=slow)
    if n < 4:
        raise ValueError(f"fewer than four modes slower than {cutoff} rad/s")
    T11, T12, T22 = T[:n, :n], T[:n, n:], T[n:, n:]
    X = sla.solve_sylvester(T11, -T22, -T12) if n < N else np.zeros((n, 0))
    # w = S^-1 Z^T z with S = [[I, X], [0, I]]: slow and fast parts decoupled
    P_w = Z[:, :n].T - X @ Z[:, n:].T
    C_full = np.zeros((4, N))
    C_full[range(4), list(lin.idx)] = 1.0
    C = C_full @ Z[:, :n]
    if np.linalg.matrix_rank(C) < 4:
        raise ValueError(f"the modes slower than {cutoff} rad/s do not span the four controller coordinates")
    extra = sla.null_space(C).T                     # (n-4, n), rows orthonormal, C extra^T = 0
    Tm = np.vstack([C, extra])
    Ti = np.linalg.inv(Tm)
    return {"Ad": Tm @ T11 @ Ti, "Bd": Tm @ P_w @ lin.Bd, "P": Tm @ P_w, "order": n, "cutoff": cutoff}


def reduced_vaf(lin: FullLinearisation, red: dict, experiments) -> float:
    """VAF of theta of the reduced model against the full linearisation, mean over responses."""
    out = []
    for (x0, u), (th, _) in zip(experiments, full_responses(lin, experiments)):
        z0 = np.zeros(lin.Ad.shape[0])
        z0[list(lin.idx)] = x0
        x = simulate(red["Ad"], red["Bd"], red["P"] @ z0, u)
        out.append(vaf(th, x[:, 0]))
    return float(np.mean(out))


def higher_order_model(lin: FullLinearisation, target=ORDER_VAF_TARGET, cutoffs=ORDER_CUTOFFS) -> dict:
    """The lowest-order modal reduction whose theta VAF on the check responses reaches target."""
    check = check_experiments(lin.h)
    best = None
    for c in cutoffs:
        try:
            red = reduce_modal(lin, c)
        except (ValueError, np.linalg.LinAlgError, sla.LinAlgError):
            continue
        red["vaf_check"] = reduced_vaf(lin, red, check)
        best = red
        if red["vaf_check"] >= target:
            break
    if best is None:
        raise ValueError("no modal reduction found")
    # continuous form (the slow modes are near z = 1: the matrix logarithm is well defined)
    n = best["order"]
    M = np.block([[best["Ad"], best["Bd"].reshape(n, 1)], [np.zeros((1, n)), np.ones((1, 1))]])
    L = np.real(sla.logm(M)) / lin.h
    best["A"], best["B"] = L[:n, :n], L[:n, n]
    ev = np.linalg.eigvals(best["A"])
    best["lambda"] = float(ev.real.max())
    best["modal_gain"] = modal_gain(best["A"], best["B"], np.eye(n)[0])
    return best


# -- one point of the gait -------------------------------------------------------------------------
def simplified_point(model, s_h: float) -> dict:
    A, B = model.linearize(s_h)
    A, B = np.asarray(A, float), np.asarray(B, float).reshape(-1)
    return {"psi0_d": float(model.psi0_ref(s_h)), "A": A, "B": B, **four_state_figures(A, B)}


def identify_point(snake, s_h: float, psi0_d: float, residual: float) -> dict:
    """Both identifications at one s_h: the table's model (A, B: fitted to the core's own responses)
    and the reduction of the full linearisation (``fd``: its four-state fit, ``high_order``)."""
    snake.reset(s_h, psi0=psi0_d)
    start = snake.snapshot()
    lin = full_linearisation(snake, s_h, psi0_d, start)
    four = fit_four_state(lin)
    high = higher_order_model(lin)
    ev = np.log(np.linalg.eigvals(lin.Ad).astype(complex)) / lin.h
    lam_full = float(ev.real.max())
    resp = fit_four_state_core(snake, s_h, psi0_d, lam_full, start)
    return {"s_h": float(s_h), "psi0_d": float(psi0_d), "equilibrium_residual_nm": float(residual),
            "A": resp["A"], "B": resp["B"], "vaf_fit": resp["vaf_fit"], "vaf_check": resp["vaf_check"],
            **four_state_figures(resp["A"], resp["B"]),
            "lambda_full": lam_full,
            "fd": {"A": four["A"], "B": four["B"], "vaf_fit": four["vaf_fit"], "vaf_check": four["vaf_check"],
                   **four_state_figures(four["A"], four["B"])},
            "high_order": {k: high[k] for k in ("order", "cutoff", "vaf_check", "A", "B", "lambda",
                                                "modal_gain")},
            "_lin": lin, "_high": high}


def settled_robot(params: core.Params) -> core.MultibodySnake:
    """The core with EQ_SETTLE of settling at every reset (the equilibrium's own settling)."""
    return core.MultibodySnake(replace(params, settle_time=max(params.settle_time, EQ_SETTLE)), K)


def _identify_chunk(args):
    params, s_values = args
    snake = settled_robot(params)
    psi, res = snake.measured_equilibrium(s_values, iterations=EQ_ITERATIONS, tol=EQ_TOL, settle_time=EQ_SETTLE)
    rows = []
    for s_h, p, r in zip(s_values, psi, res):
        row = identify_point(snake, s_h, p, r)
        row.pop("_lin"), row.pop("_high")
        rows.append(row)
    return rows


def gait_points(params: core.Params, points: int = IDENT_POINTS) -> np.ndarray:
    lo, hi = core.Gait(params, K).s_range
    return np.linspace(lo, hi - 1e-9, points)


def _parallel(function, chunks, jobs):
    if jobs <= 1 or len(chunks) <= 1:
        return [function(c) for c in chunks]
    import multiprocessing
    with multiprocessing.get_context("fork").Pool(min(jobs, len(chunks))) as pool:
        return pool.map(function, chunks)


def _chunks(values, jobs):
    # interleaved, so that each worker gets a share of the slow (large-roll) stretch
    return [values[i::jobs] for i in range(jobs)] if jobs > 1 else [values]


def _cpu_seconds() -> float:
    """CPU time of this process and its finished workers (the machine may be shared: wall time alone
    does not say what the identification costs)."""
    import resource
    return time.process_time() + resource.getrusage(resource.RUSAGE_CHILDREN).ru_utime


def identify_gait(params: core.Params | None = None, points: int = IDENT_POINTS, jobs: int = 1,
                  use_cache: bool = True, s_values=None) -> dict:
    """The identified model along the gait (a table: see write_table); cached on disk unless
    s_values is given or use_cache is False."""
    params = params or default_params()
    path = cache_dir() / f"identified-{cache_key(params, points)}.json"
    if use_cache and s_values is None and path.exists():
        return read_table(path)
    grid = np.asarray(s_values, float) if s_values is not None else gait_points(params, points)
    t0, cpu0 = time.perf_counter(), _cpu_seconds()
    rows = [r for part in _parallel(_identify_chunk, [(params, c) for c in _chunks(list(grid), jobs)], jobs)
            for r in part]
    rows.sort(key=lambda r: r["s_h"])
    table = {"format": TABLE_FORMAT, "source_hash": source_hash(), "params": asdict(params), "k": K,
             "points": len(rows), "comm_step": COMM_STEP, "mujoco_step": float(params.timestep),
             "state": ["theta", "psi0", "dtheta", "dpsi0"], "input": "u (roll acceleration, rad/s2)",
             "wall_seconds": time.perf_counter() - t0, "cpu_seconds": _cpu_seconds() - cpu0, "jobs": jobs,
             "rows": rows}
    if use_cache and s_values is None:
        write_table(table, path)
    return table


# -- the table file ------------------------------------------------------------------------------
def _jsonable(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items() if not k.startswith("_")}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    return x


def write_table(table: dict, path) -> None:
    """The table as JSON (everything) and, beside it, CSV (one row per s_h, the four-state model)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(_jsonable(table), indent=1))
    tmp.replace(path)
    with open(path.with_suffix(".csv"), "w", newline="") as fh:
        fh.write(f"# {TABLE_FORMAT} source_hash={table['source_hash']} "
                 f"params={json.dumps(table['params'], sort_keys=True)}\n")
        w = csv.writer(fh)
        head = (["s_h", "psi0_d", "equilibrium_residual_nm"] + [f"A{i}{j}" for i in range(1, 5) for j in range(1, 5)]
                + [f"B{i}" for i in range(1, 5)] + ["vaf_fit", "vaf_check", "lambda", "g", "det_QC",
                                                    "high_order", "high_order_vaf"])
        w.writerow(head)
        for r in table["rows"]:
            A, B = np.asarray(r["A"]), np.asarray(r["B"])
            w.writerow([f"{v:.10g}" for v in [r["s_h"], r["psi0_d"], r["equilibrium_residual_nm"], *A.ravel(), *B,
                                               r["vaf_fit"], r["vaf_check"],
                                               r["lambda"], r["g"], r["det_QC"]]]
                       + [r["high_order"]["order"], f"{r['high_order']['vaf_check']:.6g}"])


def read_table(path) -> dict:
    """A table written by write_table, its matrices as arrays; refuses another format."""
    table = json.loads(Path(path).read_text())
    if table.get("format") != TABLE_FORMAT:
        raise ValueError(f"{path}: not a {TABLE_FORMAT} table (format {table.get('format')!r})")
    for r in table["rows"]:
        r["A"], r["B"] = np.asarray(r["A"], float), np.asarray(r["B"], float)
        r["fd"]["A"], r["fd"]["B"] = np.asarray(r["fd"]["A"], float), np.asarray(r["fd"]["B"], float)
        for k in ("A", "B"):
            r["high_order"][k] = np.asarray(r["high_order"][k], float)
    return table


def interpolate(table: dict, s_h: float):
    """(psi0_d, A, B) at s_h, linear between the table's points (held at its ends)."""
    s = np.array([r["s_h"] for r in table["rows"]])
    i = int(np.clip(np.searchsorted(s, s_h) - 1, 0, len(s) - 2))
    a = float(np.clip((s_h - s[i]) / (s[i + 1] - s[i]), 0.0, 1.0))
    r0, r1 = table["rows"][i], table["rows"][i + 1]
    mix = lambda k: (1 - a) * np.asarray(r0[k]) + a * np.asarray(r1[k])
    return float(mix("psi0_d")), mix("A"), mix("B")


# -- the controller's model from the table ------------------------------------------------------
def identified_tables(table: dict):
    """(s_h grid, {name: values}) of the table's four-state model: a1..a4 (A's theta'' row), b and
    psi0_d (the settled equilibrium the model is identified about)."""
    rows = table["rows"]
    s = np.array([r["s_h"] for r in rows], float)
    A = np.array([np.asarray(r["A"], float)[2] for r in rows])
    tables = {f"a{i + 1}": A[:, i] for i in range(4)}
    tables["b"] = np.array([np.asarray(r["B"], float)[2] for r in rows])
    tables["psi0_d"] = np.array([r["psi0_d"] for r in rows], float)
    return s, tables


def identified_model_functions(base, table: dict):
    """The controller's model (controller.ModelFunctions) identified from the multibody:
    theta'' = a1*theta + a2*(psi0 - psi0_d) + a3*dtheta + a4*dpsi0 + b*u, psi0'' = u, every
    coefficient and psi0_d piecewise linear in s_h over the table's points (held at the ends).
    G is [base G with psi0_d replaced, a1, a2, a3, a4, b], so every controller builder (exact,
    lean, Riccati sweep) takes it as it takes the simplified model."""
    import casadi as ca

    from controller.model_functions import ModelFunctions
    lo, hi = base.s_h_range_values
    idx, ng = base.g_psi0_ref, base.n_geometry
    grid, tables = identified_tables(table)
    padded = np.concatenate(([min(lo, grid[0]) - 1.0], grid, [max(hi, grid[-1]) + 1.0]))

    def piecewise(s, values):
        return ca.pw_lin(s, ca.DM(padded), ca.DM(np.concatenate(([values[0]], values, [values[-1]]))))

    s, p = ca.SX.sym("s_h"), ca.SX.sym("p", base.p.size)
    G = base.geometry(s, p)
    names = ("a1", "a2", "a3", "a4", "b")
    G_id = ca.vertcat(G[:idx], piecewise(s, tables["psi0_d"]), G[idx + 1:], *[piecewise(s, tables[n]) for n in names])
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


# -- prediction checks on the nonlinear multibody ---------------------------------------------------
def perturbation_runs(snake, s_h: float, psi0_d: float, seeds=CHECK_RUN_SEEDS, amplitude=CHECK_RUN_AMPLITUDE,
                      run_time=CHECK_RUN_TIME):
    """Fresh runs of the nonlinear core from its settled equilibrium: a random u (held 10 ms) per seed,
    the second and later also released with a dtheta kick.  Per run: u (steps,), x (steps+1, 4), and
    the MuJoCo (qpos, qvel) per step for the higher-order model's projection."""
    snake.reset(s_h, psi0=psi0_d)
    start = snake.snapshot()
    n = int(round(run_time / COMM_STEP))
    hold = max(1, int(round(CHECK_RUN_HOLD / COMM_STEP)))
    runs = []
    for r, seed in enumerate(seeds):
        rng = np.random.default_rng(seed)
        u = np.repeat(amplitude * rng.standard_normal(n // hold + 1), hold)[:n]
        snake.restore(start)
        snake.data.qvel[:] = 0.0
        snake.data.qvel[snake.dadr[snake.k]] = CHECK_RUN_KICK * (1 if r % 2 else 0) * np.sign(rng.standard_normal())
        snake._mj.mj_forward(snake.model, snake.data)
        xs, qs, vs, us = [], [], [], []
        theta0 = snake.theta

        def record():
            xs.append([snake.theta, snake.psi0, snake.dtheta, snake.dpsi0])
            qs.append(snake.data.qpos.copy())
            vs.append(snake.data.qvel.copy())
        record()
        for i in range(n):
            try:
                snake.step(float(u[i]), s_h, COMM_STEP)
            except core.MultibodyError:
                break
            us.append(float(u[i]))
            record()
            if abs(snake.theta - theta0) > CHECK_RUN_STOP_THETA:
                break
        runs.append({"seed": seed, "u": np.array(us), "x": np.array(xs), "qpos": np.array(qs),
                     "qvel": np.array(vs)})
    return runs


def _predict_four(A, B, x_eq, run, horizon):
    """Predictions of x[k + horizon] from x[k] and u[k..] for every k (LTI about x_eq)."""
    Ad, Bd = discretise(A, B, COMM_STEP)
    X, U = run["x"] - x_eq, run["u"]
    n = len(U) - horizon + 1
    if n <= 0:
        return None, None
    P = X[:n].T.copy()
    for j in range(horizon):
        P = Ad @ P + np.outer(Bd, U[j:j + n])
    return P.T + x_eq, run["x"][horizon:horizon + n]


def _predict_high(high, lin, model, run, horizon):
    """As _predict_four for the higher-order model: its four controller coordinates from the
    measurement, its extra coordinates from the full MuJoCo state (projected on the slow modes)."""
    sub = lin.substeps
    Ad = np.linalg.matrix_power(high["Ad"], sub)
    Bd = sum(np.linalg.matrix_power(high["Ad"], j) @ high["Bd"] for j in range(sub))
    n = len(run["u"]) - horizon + 1
    if n <= 0:
        return None, None
    x_eq = np.array([0.0, lin.psi0, 0.0, 0.0])
    W = np.stack([high["P"] @ lin.deviation(run["qpos"][k], run["qvel"][k], run["x"][k, 1], run["x"][k, 3], model)
                  for k in range(n)], axis=1)
    W[:4] = (run["x"][:n] - x_eq).T
    for j in range(horizon):
        W = Ad @ W + np.outer(Bd, run["u"][j:j + n])
    return W[:4].T + x_eq, run["x"][horizon:horizon + n]


def _errors(pred, actual, start):
    """rms error of theta and dtheta, and each relative to the rms change over the horizon."""
    e = pred - actual
    change = actual - start
    out = {}
    for name, c in (("theta", 0), ("dtheta", 2)):
        rms = float(np.sqrt(np.mean(e[:, c] ** 2)))
        ref = float(np.sqrt(np.mean(change[:, c] ** 2)))
        out[name] = rms
        out[name + "_rel"] = rms / ref if ref > 0 else float("nan")
    return out


def prediction_check(snake, row: dict, simplified: dict, lin=None, high=None, **run_options) -> dict:
    """One-step and 50-ms-ahead prediction errors at one s_h on fresh runs of the nonlinear core:
    the identified four-state model and higher-order model, and the simplified model linearised at
    its own equilibrium applied to deviations from the multibody's (its dynamics, not its equilibrium)."""
    s_h, psi = row["s_h"], row["psi0_d"]
    if lin is None:
        lin = full_linearisation(snake, s_h, psi)
        high = higher_order_model(lin)
    runs = perturbation_runs(snake, s_h, psi, **run_options)
    x_eq = np.array([0.0, psi, 0.0, 0.0])
    out = {"s_h": s_h, "run_steps": [len(r["u"]) for r in runs],
           "max_theta_dev": float(max(np.abs(r["x"][:, 0] - r["x"][0, 0]).max() for r in runs))}
    models = {"identified": lambda run, H: _predict_four(row["A"], row["B"], x_eq, run, H),
              "fd": lambda run, H: _predict_four(row["fd"]["A"], row["fd"]["B"], x_eq, run, H),
              "simplified": lambda run, H: _predict_four(simplified["A"], simplified["B"], x_eq, run, H),
              "high_order": lambda run, H: _predict_high(high, lin, snake.model, run, H)}
    for H in HORIZONS:
        for name, predict in models.items():
            preds, acts, starts = [], [], []
            for run in runs:
                p, a = predict(run, H)
                if p is None:
                    continue
                preds.append(p), acts.append(a), starts.append(run["x"][:len(a)])
            if not preds:
                continue
            for metric, v in _errors(np.concatenate(preds), np.concatenate(acts), np.concatenate(starts)).items():
                out[f"{name}_{H}_{metric}"] = v
    return out


def _check_chunk(args):
    params, rows = args
    from fmu_src.model.snake_model import SnakeModel
    snake = settled_robot(params)
    model = SnakeModel(k=K)
    out = []
    for row in rows:
        row = dict(row, A=np.asarray(row["A"]), B=np.asarray(row["B"]),
                   fd=dict(row["fd"], A=np.asarray(row["fd"]["A"]), B=np.asarray(row["fd"]["B"])))
        out.append(prediction_check(snake, row, simplified_point(model, row["s_h"])))
    return out


def check_gait(table: dict, params: core.Params | None = None, jobs: int = 1, every: int = 1) -> list[dict]:
    """prediction_check at every ``every``-th point of the table."""
    params = params or core.Params(**table["params"])
    rows = table["rows"][::every]
    parts = _parallel(_check_chunk, [(params, c) for c in _chunks(rows, jobs)], jobs)
    return sorted((r for p in parts for r in p), key=lambda r: r["s_h"])


def simplified_along(s_values) -> list[dict]:
    from fmu_src.model.snake_model import SnakeModel
    model = SnakeModel(k=K)
    return [dict(s_h=float(s), **simplified_point(model, s)) for s in s_values]


def sign_changes(s, values) -> list[float]:
    """s where values change sign (linear interpolation between neighbours)."""
    s, v = np.asarray(s), np.asarray(values)
    out = []
    for i in np.nonzero(np.sign(v[:-1]) * np.sign(v[1:]) < 0)[0]:
        out.append(float(s[i] - v[i] * (s[i + 1] - s[i]) / (v[i + 1] - v[i])))
    return out


# -- the command ---------------------------------------------------------------------------------------
def _plot(path: Path, rows, simple) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    s = [r["s_h"] for r in rows]
    fig, ax = plt.subplots(5, 1, figsize=(7, 12), sharex=True)
    for key, a, label in (("psi0_d", ax[0], "psi0_d (rad)"), ("lambda", ax[1], "unstable pole lambda (1/s)"),
                          ("g", ax[2], "input gain g"), ("det_QC", ax[3], "det Q_C")):
        a.plot(s, [r[key] for r in rows], "o-", ms=3, label="identified (multibody)")
        a.plot(s, [r[key] for r in simple], "s--", ms=3, label="simplified model")
        a.set_ylabel(label)
        a.grid(True, alpha=0.3)
    ax[1].plot(s, [r["lambda_full"] for r in rows], ":", label="full linearisation")
    ax[2].axhline(0, color="k", lw=0.5)
    ax[2].set_yscale("symlog", linthresh=1.0)
    ax[3].set_yscale("symlog", linthresh=1e-3)
    ax[4].plot(s, [r["vaf_check"] for r in rows], "o-", ms=3, label="identified four-state vs the multibody")
    ax[4].plot(s, [r["fd"]["vaf_check"] for r in rows], "s:", ms=3, label="fd four-state vs the full linearisation")
    ax[4].plot(s, [r["high_order"]["vaf_check"] for r in rows], "^-", ms=3,
               label="higher-order vs the full linearisation")
    ax[4].set_ylabel("VAF of theta (unseen runs)")
    ax[4].set_ylim(-0.5, 1.05)
    ax[4].set_xlabel("s_h (m)")
    for a in ax:
        a.legend(fontsize=7)
    ax[4].grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(x, d=3):
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{x:.{d}g}"


def _places(s, values) -> str:
    found = sign_changes(s, values)
    return ", ".join(f"{x:.3f} m" for x in found) if found else "nowhere"


def write_summary(path: Path, table, simple, checks) -> None:
    rows = table["rows"]
    s = [r["s_h"] for r in rows]
    unsettled = ", ".join(f"{r['s_h']:.3f}" for r in rows if abs(r["equilibrium_residual_nm"]) > EQ_RESIDUAL_OK)
    lines = ["# Identified model of the multibody along the gait", "",
             f"{len(rows)} points, s_h {s[0]:.3f}-{s[-1]:.3f} m; source hash {table['source_hash'][:12]}; "
             f"identification {table.get('wall_seconds', float('nan')):.0f} s wall, "
             f"{table.get('cpu_seconds', float('nan')):.0f} s CPU, with {table.get('jobs', 1)} job(s).",
             "", f"g changes sign (identified) at s_h = {_places(s, [r['g'] for r in rows])}; "
             f"(simplified) at {_places(s, [r['g'] for r in simple])}.",
             f"det Q_C changes sign (identified) at {_places(s, [r['det_QC'] for r in rows])}; "
             f"(simplified) at {_places(s, [r['det_QC'] for r in simple])}.",
             f"Equilibrium not converged (|holding torque| > {EQ_RESIDUAL_OK} N.m) at s_h = "
             f"{unsettled or 'none'} m.",
             "", "| s_h | residual N.m | psi0_d mb | psi0_d sm | lambda mb | lambda sm | g mb | g sm | det Q_C mb | det Q_C sm | "
             "VAF fit | VAF check | fd: lambda | fd: g | fd: VAF check | order | VAF order |", "|" + "---|" * 17]
    for r, m in zip(rows, simple):
        f = r["fd"]
        lines.append("| " + " | ".join([f"{r['s_h']:.3f}", _fmt(r["equilibrium_residual_nm"], 2), _fmt(r["psi0_d"]),
                                         _fmt(m["psi0_d"]), _fmt(r["lambda"]),
                                         _fmt(m["lambda"]), _fmt(r["g"]), _fmt(m["g"]), _fmt(r["det_QC"]),
                                         _fmt(m["det_QC"]), _fmt(r["vaf_fit"]), _fmt(r["vaf_check"]),
                                         _fmt(f["lambda"]), _fmt(f["g"]), _fmt(f["vaf_check"]),
                                         str(r["high_order"]["order"]), _fmt(r["high_order"]["vaf_check"])]) + " |")
    if checks:
        lines += ["", "## Prediction errors on fresh runs of the multibody (rms; rel = / rms change over the horizon)", "",
                  "| s_h | steps | id 1 dtheta | sm 1 dtheta | ho 1 dtheta | id 50 theta | sm 50 theta | ho 50 theta | "
                  "id 50 rel | fd 50 rel | sm 50 rel | ho 50 rel |", "|" + "---|" * 12]
        for c in checks:
            g = lambda k: c.get(k)
            lines.append("| " + " | ".join([f"{c['s_h']:.3f}", str(sum(c["run_steps"])),
                                             _fmt(g("identified_1_dtheta")), _fmt(g("simplified_1_dtheta")),
                                             _fmt(g("high_order_1_dtheta")), _fmt(g("identified_50_theta")),
                                             _fmt(g("simplified_50_theta")), _fmt(g("high_order_50_theta")),
                                             _fmt(g("identified_50_theta_rel")), _fmt(g("fd_50_theta_rel")),
                                             _fmt(g("simplified_50_theta_rel")),
                                             _fmt(g("high_order_50_theta_rel"))]) + " |")
    path.write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m fmu_src.multibody.identification", description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="folder for the table, figure and summary")
    ap.add_argument("--points", type=int, default=IDENT_POINTS, help="s_h points along the gait")
    ap.add_argument("--jobs", type=int, default=1, help="worker processes")
    ap.add_argument("--check-every", type=int, default=1, help="prediction checks at every n-th point (0: none)")
    ap.add_argument("--no-cache", action="store_true", help="identify again even if cached")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="a multibody parameter other than its default (repeatable)")
    a = ap.parse_args(argv)
    if a.points < 2:
        ap.error("--points must be at least 2")
    overrides = {}
    for item in a.param:
        name, _, value = item.partition("=")
        if name not in core.DEFAULTS:
            ap.error(f"unknown multibody parameter {name!r}")
        try:
            overrides[name] = float(value)
        except ValueError:
            ap.error(f"--param {item!r}: the value is not a number")
    params = core.Params(**overrides)
    try:
        params.check(K)
    except core.MultibodyError as e:
        ap.error(str(e))
    t0 = time.perf_counter()
    table = identify_gait(params, a.points, jobs=a.jobs, use_cache=not a.no_cache)
    t1 = time.perf_counter()
    simple = simplified_along([r["s_h"] for r in table["rows"]])
    checks = check_gait(table, params, jobs=a.jobs, every=a.check_every) if a.check_every > 0 else []
    t2 = time.perf_counter()
    a.out.mkdir(parents=True, exist_ok=True)
    write_table(table, a.out / "identified_model.json")
    (a.out / "simplified_model.json").write_text(json.dumps(_jsonable(simple), indent=1))
    (a.out / "prediction_check.json").write_text(json.dumps(_jsonable(checks), indent=1))
    _plot(a.out / "identified_model.png", table["rows"], simple)
    write_summary(a.out / "identified_model.md", table, simple, checks)
    print(f"identification {t1 - t0:.1f} s (cache: {cache_dir()}), checks {t2 - t1:.1f} s; wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
