"""Reference closed loop on the Python model (no FMUs): the ground truth.

The controller is sampled at t_k = t0 + k dt with a zero-order hold; between
samples the plant ode(x, u, s_h(t), p) is integrated by classical RK4 with
substeps of at most ``max_substep`` (default 0.25 ms: the fastest plant mode
is about 9 rad/s, so the RK4 local error is ~1e-14 per step; a test checks
this against scipy's DOP853 at rtol 1e-12).  s_h(t) inside the interval
follows the controller's schedule, exactly as the plant FMU will be driven.
"""
from __future__ import annotations

import hashlib
import math
import time
from pathlib import Path
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from .core import compiled as native
from .model_functions import ModelFunctions
from .rolling import RollingController
from .schedule import GaitSchedule, symbolic_s_h
from .settings import ControllerSettings

__all__ = ["ClosedLoopResult", "simulate", "plant_interval_function", "equilibrium_state"]


@dataclass
class ClosedLoopResult:
    t: np.ndarray            # (n+1,) sample times
    x: np.ndarray            # (n+1, 4) plant state at the samples
    u: np.ndarray            # (n+1,) input computed at t_k, held on [t_k, t_k+1)
    s_h: np.ndarray          # (n+1,)
    psi0_ref: np.ndarray     # (n+1,) psi0_d(s_h(t_k))
    solve_time: np.ndarray   # (n+1,) controller CPU time per step, s
    residual: np.ndarray     # (n+1,) |F| (NMPC)
    fallback: np.ndarray     # (n+1,) bool, NSLQC law used instead of NMPC
    settings: ControllerSettings = None
    dt: float = 0.0
    backend: str = ""
    wall_time: float = 0.0   # s, whole simulation
    extra: dict = field(default_factory=dict)

    @property
    def theta(self) -> np.ndarray:
        return self.x[:, 0]

    @property
    def psi0_error(self) -> np.ndarray:
        return self.x[:, 1] - self.psi0_ref

    def max_abs_theta(self) -> float:
        return float(np.max(np.abs(self.x[:, 0])))

    def max_abs_psi0_error(self) -> float:
        return float(np.max(np.abs(self.psi0_error)))

    def max_abs_u(self) -> float:
        return float(np.max(np.abs(self.u)))

    def controller_cpu(self) -> float:
        return float(np.sum(self.solve_time))

    def summary(self) -> dict:
        return {"max_abs_theta": self.max_abs_theta(), "max_abs_psi0_error": self.max_abs_psi0_error(),
                "max_abs_u": self.max_abs_u(), "controller_cpu_s": self.controller_cpu(),
                "fallbacks": int(np.sum(self.fallback)), "steps": int(self.t.size)}


def equilibrium_state(model: ModelFunctions, s_h: float) -> np.ndarray:
    return np.array([0.0, model.psi0_ref(s_h), 0.0, 0.0])


def plant_interval_function(model: ModelFunctions, schedule: GaitSchedule, dt: float,
                            max_substep: float = 2.5e-4, s_h_input: str = "continuous") -> ca.Function:
    """(x, u, t0) -> x(t0 + dt) by RK4 with ceil(dt / max_substep) substeps.

    The geometry is evaluated at the three distinct stage times of a substep
    and fed to the lean dynamics(x, u, G), which is the ode() the plant FMU
    uses (ode = dynamics(x, u, geometry(s_h))).  s_h_input: "continuous"
    (s_h(t) inside the interval) or "hold" (s_h(t0), like a zero-order-held
    s_h input of the plant FMU)."""
    if s_h_input not in ("continuous", "hold"):
        raise ValueError(f"s_h_input must be 'continuous' or 'hold', got {s_h_input!r}")
    n_sub = max(1, math.ceil(dt / max_substep - 1e-9))
    h = dt / n_sub
    x, u, t, t_sample = ca.SX.sym("x", 4), ca.SX.sym("u"), ca.SX.sym("t"), ca.SX.sym("t_sample")
    p = ca.DM(model.p)

    def geometry(tt):
        tt = t_sample if s_h_input == "hold" else tt
        s = symbolic_s_h(tt, schedule.t_start, schedule.t_end, schedule.s_h_start, schedule.s_h_end)
        return model.geometry(s, p)

    def f(xx, G):
        return model.dynamics(xx, u, G, p)

    G0, G_half, G1 = geometry(t), geometry(t + 0.5 * h), geometry(t + h)
    k1 = f(x, G0)
    k2 = f(x + 0.5 * h * k1, G_half)
    k3 = f(x + 0.5 * h * k2, G_half)
    k4 = f(x + h * k3, G1)
    z_next = ca.vertcat(x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), t + h)
    substep = ca.Function("rk4", [ca.vertcat(x, t), u, t_sample], ca.cse([z_next]))
    x0, u0, t0 = ca.MX.sym("x", 4), ca.MX.sym("u"), ca.MX.sym("t0")
    z_end = substep.fold(n_sub)(ca.vertcat(x0, t0), u0, t0)
    return ca.Function("plant_interval", [x0, u0, t0], [z_end[:4]], ["x", "u", "t0"], ["x_next"])


def _plant(functions, schedule, dt, max_substep, s_h_input, options):
    """The interval map compiled like the controller (cached on disk)."""
    here = Path(__file__).resolve()
    key = hashlib.sha256(f"{functions.key()}|{schedule}|{dt!r}|{max_substep!r}|{s_h_input}".encode()
                         + here.read_bytes()).hexdigest()
    return native.load_or_compile(lambda: plant_interval_function(functions, schedule, dt, max_substep,
                                                                  s_h_input),
                                  "plant_interval", key, cache_dir=options.get("cache_dir"),
                                  backend=options.get("backend", "auto"))


def simulate(model, settings: ControllerSettings | None = None, dt: float = 1e-3,
             t_end: float | None = None, x0=None, t0: float | None = None,
             controller: RollingController | None = None, max_substep: float = 2.5e-4,
             s_h_input: str = "continuous", **controller_options) -> ClosedLoopResult:
    """Closed loop of the controller of ``settings`` on the model.

    model: a model object (fmu_src/CONTRACT.md) or ModelFunctions.
    dt: controller sampling period (zero-order hold).
    t0, t_end: default settings.t_start, settings.t_end.
    x0: default the equilibrium [0, psi0_d(s_h(t0)), 0, 0] (the paper's start).
    controller: an existing RollingController (then settings are its own).
    s_h_input: "continuous" (the gait moves inside the interval, default) or
        "hold" (s_h held at its sampled value, like a zero-order hold).
    controller_options: backend, cache_dir for RollingController.
    """
    started = time.perf_counter()
    functions = ModelFunctions.from_model(model)
    if controller is None:
        controller = RollingController(functions, settings, **controller_options)
    settings = controller.settings
    if dt <= 0:
        raise ValueError(f"dt must be > 0, got {dt}")
    t0 = settings.t_start if t0 is None else float(t0)
    t_end = settings.t_end if t_end is None else float(t_end)
    if t_end <= t0:
        raise ValueError(f"t_end must be > t0 = {t0}, got {t_end}")
    n = int(round((t_end - t0) / dt))
    schedule = controller.schedule
    x = equilibrium_state(functions, schedule.s_h(t0)) if x0 is None else np.asarray(x0, float).reshape(4)
    plant = _plant(functions, schedule, dt, max_substep, s_h_input, controller_options)

    t = t0 + dt * np.arange(n + 1)
    X = np.empty((n + 1, 4))
    U = np.empty(n + 1)
    S = np.empty(n + 1)
    R = np.empty(n + 1)
    CPU = np.empty(n + 1)
    RES = np.empty(n + 1)
    FB = np.zeros(n + 1, dtype=bool)
    for k in range(n + 1):
        X[k] = x
        u, info = controller.step(t[k], x)
        U[k], S[k], R[k] = u, info.s_h, info.psi0_ref
        CPU[k], RES[k], FB[k] = info.solve_time, info.residual, info.fallback
        if k < n:
            x = plant(x, u, t[k])[0].copy()
    return ClosedLoopResult(t, X, U, S, R, CPU, RES, FB, settings, dt, controller.backend,
                            time.perf_counter() - started)
