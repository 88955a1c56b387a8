"""The former Python controller step, kept as an independent oracle of the C core.

controller/core/c/rolling_core.c (rc_step) is the one implementation of the step at
run time; this is the Python step it replaced (zero-horizon start, acceptance
and rejection, the NSLQC fallback clamp, restart and hold, the warm guard, the
terminal fade, the declared loss, the non-finite-input rule), over the same
CasADi graphs compiled by controller/core/compiled.py, with the NSLQC of
controller/nslqc.py (scipy's CARE).  The lockstep tests (tests/oracle/lockstep.py,
tests/test_rolling_core.py) hold the C core equal to it.  Only the numbers are
shared (controller/step_rules.py).

    ReferenceController(functions, settings)   # settings: ControllerSettings
    u, info = ref.step(t, x)                  # info: controller.StepInfo
"""
from __future__ import annotations

import copy
import hashlib
import logging
import math
import time
import warnings
from pathlib import Path

import numpy as np

from controller.core import compiled as native
from controller.nmpc.cgmres import initial_guess, terminal_vector, zero_horizon_solution
from controller.model_functions import ModelFunctions
from controller.nslqc import NSLQC
from controller import updates
from controller.rolling import StepInfo, is_warm
from controller.schedule import GaitSchedule, horizon_length, horizon_rate
from controller.settings import NMPC, RTI_UPDATE, RUNTIME_PARAMETER_NAMES, ControllerSettings
from controller.step_rules import (LOGGED_EVENTS, LOG_EVENT_PERIOD, LOSS_ANGLE, LOSS_LOOKAHEAD,
                                   WARM_GUARD_COUNT, WARM_GUARD_GROWTH, WARM_GUARD_HOLD)

__all__ = ["ReferenceController"]

log = logging.getLogger("tests.oracle")

_UPDATE_NAME = "cg_update"
# Sources whose text defines the generated update: part of the cache key.
_GRAPH_SOURCES = ("nmpc/cgmres.py", "nmpc/lean.py", "nmpc/gmres.py", "nmpc/rti.py", "schedule.py", "settings.py",
                  "updates.py")  # relative to the controller package


def loss_indicator(x) -> float:
    theta, dtheta = float(x[0]), float(x[2])
    return max(abs(theta), abs(theta + LOSS_LOOKAHEAD * dtheta))


def _logged(count: int) -> bool:
    return count <= LOGGED_EVENTS or count % LOG_EVENT_PERIOD == 0


def update_builder(model: ModelFunctions, settings: ControllerSettings):
    """The builder of the compiled update for settings.derivative (every
    update takes p as its last input; the lean one has p compiled into its
    geometry table and ignores that input, see update_key).  Mode 2 (rti):
    the real-time iteration of rti.py (same OCP, signature and step logic)."""
    s = settings  # the graph comes from the registry: the oracle re-implements the step, not the update
    return updates.resolve(s.derivative).builder(model, s.n_horizon, s.kmax, s.bounded)


def update_key(model: ModelFunctions, settings: ControllerSettings) -> str:
    """Hash identifying the compiled update: model functions (not the robot
    parameters p: a run-time input of the update), structural settings, and
    the text of the code that builds the graph."""
    # the lean update tabulates the geometry of model.p at build: p is part of its key
    # (so does the RTI update, mode 2; kmax and derivative do not enter its graph)
    compiled_p = updates.resolve(settings.derivative).tabulated_geometry
    digest = hashlib.sha256((model.key() if compiled_p else model.graph_key()).encode())
    if settings.derivative == RTI_UPDATE:
        digest.update(f"rti|N={settings.n_horizon}|bounded={settings.bounded}".encode())
    else:
        digest.update(f"N={settings.n_horizon}|kmax={settings.kmax}|bounded={settings.bounded}|"
                      f"derivative={updates.canonical(settings.derivative)}".encode())
    here = Path(native.__file__).resolve().parents[1]
    for name in _GRAPH_SOURCES:
        digest.update((here / name).read_bytes())
    return digest.hexdigest()


class ReferenceController:
    """NSLQC, NMPC (C/GMRES) or RTI (mode 2) for the passive joint, per ``settings.mode``."""

    def __init__(self, model: ModelFunctions, settings: ControllerSettings | None = None, *,
                 backend: str = "auto", cache_dir=None, search_dirs=()):
        settings = ControllerSettings() if settings is None else settings
        self.model = model
        self.settings = settings.resolved(model.s_h_range_values)
        self.schedule = GaitSchedule.from_settings(self.settings)
        self._params = self.settings.runtime_vector()
        # the robot parameters: a run-time input of the update (as in the C core,
        # controller/core/c/rolling_core.c), so both run the same generated arithmetic
        self._p = np.asarray(model.p, dtype=float).copy()
        # NSLQC is the law in mode 0 and the fallback of NMPC.
        self.nslqc = NSLQC(model, self.settings, search_dirs=search_dirs)
        self._terminal_buffer = terminal_vector(np.zeros((4, 4)))
        self._terminal_rows = self._terminal_buffer.reshape(2, 16)  # a view: (S_T row, rate row)
        self._update = None
        self._key = None
        self._warm = self.settings.mode_id == NMPC and is_warm(self.settings.derivative)
        if self.settings.mode_id == NMPC:
            self._warn_if_horizon_step_is_coarse()
            self._key = update_key(model, self.settings)
            s = self.settings
            self._update = native.load_or_compile(
                lambda: update_builder(model, s).update_function(),
                _UPDATE_NAME, self._key, cache_dir=cache_dir, backend=backend, search_dirs=search_dirs)
        self.reset()

    def _warn_if_horizon_step_is_coarse(self):
        """Forward Euler over tau steps T_f/N mispredicts an unstable mode of
        rate lambda once lambda*T_f/N > 1 (N = 5 and 8 let the head fall on the
        paper's scenario while C/GMRES converged happily); say so up front."""
        lo, hi = sorted((self.schedule.s_h_start, self.schedule.s_h_end))
        rates = [np.max(np.real(np.linalg.eigvals(np.asarray(self.nslqc.linearization(s)[0]))))
                 for s in np.linspace(lo, hi, 25)]
        step = self.settings.horizon / self.settings.n_horizon
        if max(rates) * step > 1.0:
            warnings.warn(f"NMPC horizon step T_f/N = {step:.3g} s is coarse for the plant's unstable "
                          f"mode ({max(rates):.3g} 1/s): the Euler prediction is poor; use "
                          f"n_horizon >= {int(np.ceil(max(rates) * self.settings.horizon))}",
                          RuntimeWarning, stacklevel=3)

    @classmethod
    def from_model(cls, model, settings: ControllerSettings | None = None, **options) -> "ReferenceController":
        return cls(ModelFunctions.from_model(model), settings, **options)

    # -- properties -------------------------------------------------------------------
    @property
    def mode(self) -> int:
        return self.settings.mode_id

    @property
    def backend(self) -> str:
        return "python" if self._update is None else self._update.backend

    @property
    def fallback_count(self) -> int:
        """Rejected NMPC solutions (each restarts C/GMRES)."""
        return self._fallbacks

    @property
    def fallback_steps(self) -> int:
        """Steps whose output was the NSLQC law (rejections and hold periods)."""
        return self._fallback_steps

    @property
    def n_steps(self) -> int:
        return self._steps

    @property
    def warm_guard_events(self) -> int:
        """How often the warm guard switched the update to omega = 0 (WARM_GUARD_*)."""
        return self._warm_events

    @property
    def warm_guard_until(self) -> float | None:
        """The update runs with omega = 0 until this time (None: omega = 1)."""
        return None if self._warm_until == -math.inf else self._warm_until

    @property
    def control_lost(self) -> bool:
        """The loss of control is declared (latched until reset() or start(); see LOSS_ANGLE)."""
        return self._lost_at is not None

    @property
    def control_lost_at(self) -> float | None:
        """Time of the step that declared the loss (None: not declared)."""
        return self._lost_at

    def s_h(self, t: float) -> float:
        return self.schedule.s_h(t)

    def psi0_ref(self, t: float) -> float:
        return self.nslqc.reference(t)[1]

    def reference(self, t: float) -> tuple[float, float]:
        """(s_h(t), psi0_d(s_h(t))) of the schedule."""
        return self.nslqc.reference(t)

    # -- state ------------------------------------------------------------------------
    def reset(self) -> None:
        """Zero counters; the next step() starts C/GMRES (see start())."""
        self._restart(self.settings.t_start, None)
        self._t_last = None
        self._steps = 0
        self._fallbacks = 0
        self._fallback_steps = 0
        self._hold_until = -math.inf
        self._u_last = 0.0
        self._lost_at = None
        self._warm_events = 0
        self._warm_clear()

    def _warm_clear(self):
        """The warm guard's hold off and its count begun afresh (reset, start)."""
        self._warm_until = -math.inf
        self._warm_last = 0.0   # |Udot - Udot_prev| of the last accepted omega = 1 update (0: none)
        self._warm_growing = 0  # consecutive updates in which it grew by WARM_GUARD_GROWTH

    def start(self, t0: float, x0) -> None:
        """Zero-horizon start of C/GMRES at (t0, x0), now.

        The horizon T is zero at max(t0, t_start) and grows from there; U is
        the exact solution of F(U, x0, t0) = 0 for that zero horizon (with the
        terminal cost: the LQ law on x0 in every stage, or its bounded
        version by a scalar Newton solve; without: U = 0).  The next step(t,
        x) with t >= t0 then continues from it (U advanced by t - t0).  step()
        does the same by itself at its first call; start() lets a caller do it
        at a chosen moment (e.g. an FMU in exit_initialization_mode when its
        run begins after t_start).  Counters are kept; a pending fallback
        hold is cleared, and so is the warm guard's hold (WARM_GUARD_HOLD) and
        a declared loss of control (control_lost).
        NSLQC: only records t0 (the law has no state)."""
        t0 = float(t0)
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if x0.size != 4:
            raise ValueError(f"state must have 4 entries (theta, psi0, dtheta, dpsi0), got {x0.size}")
        if not (math.isfinite(t0) and np.all(np.isfinite(x0))):
            raise ValueError(f"start needs a finite time and state, got t0 = {t0}, x0 = {x0.tolist()}")
        if self._update is not None:
            self._restart(max(t0, self.settings.t_start), x0, t0)
        self._hold_until = -math.inf
        self._t_last = t0
        self._lost_at = None
        self._warm_clear()

    def get_state(self) -> dict:
        """Everything step() depends on besides its arguments, as plain data."""
        return {"U": self._U.tolist(), "Udot": self._Udot.tolist(), "t_last": self._t_last,
                "horizon_start": self._horizon_start,
                "hold_until": None if self._hold_until == -math.inf else self._hold_until,
                "steps": self._steps, "fallbacks": self._fallbacks, "fallback_steps": self._fallback_steps,
                "u_last": self._u_last, "lost_at": self._lost_at,
                "warm_until": None if self._warm_until == -math.inf else self._warm_until,
                "warm_last": self._warm_last, "warm_growing": self._warm_growing,
                "warm_events": self._warm_events,
                "mode": self.mode, "n_horizon": self.settings.n_horizon,
                "stage_inputs": self.settings.stage_inputs}

    def set_state(self, state: dict) -> None:
        state = copy.deepcopy(state)
        U = np.asarray(state["U"], dtype=float)
        if (state.get("mode", self.mode) != self.mode or U.shape != self._U.shape
                or state.get("stage_inputs", self.settings.stage_inputs) != self.settings.stage_inputs):
            raise ValueError("controller state does not match this controller's mode/structure")
        self._U = U.copy()
        self._Udot = np.asarray(state["Udot"], dtype=float).reshape(U.shape).copy()
        self._t_last = None if state["t_last"] is None else float(state["t_last"])
        self._horizon_start = float(state["horizon_start"])
        self._hold_until = -math.inf if state["hold_until"] is None else float(state["hold_until"])
        self._steps = int(state["steps"])
        self._fallbacks = int(state["fallbacks"])
        self._fallback_steps = int(state["fallback_steps"])
        self._u_last = float(state.get("u_last", 0.0))
        self._lost_at = None if state.get("lost_at") is None else float(state["lost_at"])
        self._warm_until = -math.inf if state.get("warm_until") is None else float(state["warm_until"])
        self._warm_last = float(state.get("warm_last", 0.0))
        self._warm_growing = int(state.get("warm_growing", 0))
        self._warm_events = int(state.get("warm_events", 0))

    # -- stepping ------------------------------------------------------------------------
    def step(self, t: float, x) -> tuple[float, StepInfo]:
        """What ``controller.rolling.RollingController.step`` does (its docstring
        is the contract), written independently in Python: the oracle the C core
        is checked against in lockstep."""
        started = time.thread_time()
        t = float(t)
        x = np.asarray(x, dtype=float).reshape(-1)
        if x.size != 4:
            raise ValueError(f"state must have 4 entries (theta, psi0, dtheta, dpsi0), got {x.size}")
        if not math.isfinite(t):
            raise ValueError(f"controller step needs a finite time, got t = {t}")
        if not np.all(np.isfinite(x)):
            s_h, psi_ref = self.nslqc.reference(t)
            return self._u_last, StepInfo(time.thread_time() - started, 0.0, True, s_h, psi_ref, 0.0,
                                          "non-finite-state", self.control_lost)
        if self._update is None:
            u, s_h, psi_ref = self.nslqc.law(t, x)
            self._t_last = t
            self._steps += 1
            self._u_last = u
            self._check_loss(t, x)
            return u, StepInfo(time.thread_time() - started, 0.0, False, s_h, psi_ref, 0.0, None,
                               self.control_lost)
        return self._step_nmpc(t, x, started)

    def _check_loss(self, t, x):
        """The declared loss of control (LOSS_ANGLE), at the end of an accepted
        step (after a first step's own start(), which clears it), as the C core."""
        if self._lost_at is None and loss_indicator(x) >= LOSS_ANGLE:
            self._lost_at = t
            log.warning("control lost at t = %.6g s: theta = %.4g rad, dtheta = %.4g rad/s (|theta + %g s * "
                        "dtheta| or |theta| >= %.4g rad, the head-fall angle); the controller keeps "
                        "stepping", t, x[0], x[2], LOSS_LOOKAHEAD, LOSS_ANGLE)

    def _step_nmpc(self, t, x, started):
        if self._t_last is None:
            elapsed = 0.0
            self.start(t, x)  # zero horizon from max(t, t_start), exact at (t, x)
        else:
            elapsed = t - self._t_last
            if elapsed < 0:
                warnings.warn(f"controller stepped backwards in time ({self._t_last} -> {t}); "
                              "U is not advanced (restore a saved state to roll back)", RuntimeWarning)
                elapsed = 0.0
        if self._hold_until > -math.inf:
            if t < self._hold_until:  # NSLQC in charge after a rejection; C/GMRES idle
                self._fallback_steps += 1
                self._t_last = t
                self._steps += 1
                s_h, psi_ref = self.nslqc.reference(t)
                self._u_last = self._fallback_input(t, x)
                self._check_loss(t, x)
                return self._u_last, StepInfo(time.thread_time() - started, 0.0, True,
                                              s_h, psi_ref, 0.0, "hold", self.control_lost)
            # end of the hold: zero-horizon start at the current state
            self._hold_until = -math.inf
            self._restart(max(t, self.settings.t_start), x, t)
        self._params[_HORIZON_START] = self._horizon_start
        guarded = self._warm and t < self._warm_until  # the warm guard holds omega = 0
        if self._warm:
            self._params[_WARM_WEIGHT] = 0.0 if guarded else 1.0
        U, Udot, u, residual, gres, s_h, psi_ref = self._update(
            self._U, self._Udot, x, t, elapsed, self._params, self._terminal(t), self._p)
        u, residual, gres = float(u[0]), float(residual[0]), float(gres[0])
        reason, detail = self._rejection(U, Udot, u, residual)
        if reason is None:
            if self._warm:
                self._warm_guard(t, Udot, guarded)
            self._U[:] = U
            self._Udot[:] = Udot
        else:
            self._fallbacks += 1
            if _logged(self._fallbacks):
                log.warning("NMPC step at t = %.6g s rejected (%s): NSLQC law used, C/GMRES restarted "
                            "(event %d)", t, detail, self._fallbacks)
            if self.settings.fallback_hold > 0:
                self._hold_until = t + self.settings.fallback_hold  # restart when it ends
            else:  # (horizon from t_start at the earliest, as in start())
                self._restart(max(t, self.settings.t_start), x, t)
        if reason is not None:
            self._fallback_steps += 1
            u = self._fallback_input(t, x)
        self._t_last = t
        self._steps += 1
        self._u_last = u
        self._check_loss(t, x)
        return u, StepInfo(time.thread_time() - started, residual, reason is not None,
                           float(s_h[0]), float(psi_ref[0]), gres, reason, self.control_lost, guarded)

    def _warm_guard(self, t, Udot, guarded):
        """The warm guard's rule (WARM_GUARD_*) after an accepted update, before
        Udot_prev (self._Udot) is overwritten by Udot."""
        if guarded:  # omega = 0: no defect correction to watch
            self._warm_last, self._warm_growing = 0.0, 0
            return
        correction = Udot - self._Udot
        change = math.sqrt(float(np.dot(correction, correction)))
        grew = self._warm_last > 0 and change > WARM_GUARD_GROWTH * self._warm_last
        self._warm_growing = self._warm_growing + 1 if grew else 0
        self._warm_last = change
        if self._warm_growing >= WARM_GUARD_COUNT:
            self._warm_until = t + WARM_GUARD_HOLD
            self._warm_last, self._warm_growing = 0.0, 0
            self._warm_events += 1
            if _logged(self._warm_events):
                log.info("warm guard at t = %.6g s: the defect correction grew %d updates in a row "
                         "(|dUdot| = %.3g); plain Gauss-Newton update (omega = 0) for %g s (event %d)",
                         t, WARM_GUARD_COUNT, change, WARM_GUARD_HOLD, self._warm_events)

    def _fallback_input(self, t, x):
        """The NSLQC law, limited to what an NMPC output may be (+-fallback_input,
        and +-u_max if bounded): far from the reference the linear law's
        command grows without bound (|u| ~ 1e8 on a fallen robot), which no
        actuator follows and which only drives the model's states to overflow."""
        s = self.settings
        limit = min(s.fallback_input, s.u_max) if s.bounded else s.fallback_input
        return min(max(self.nslqc.law(t, x)[0], -limit), limit)

    def _rejection(self, U, Udot, u, residual):
        """(reason, message) why this NMPC solution must not reach the plant
        ((None, None) if it may); reason is one of FALLBACK_REASONS (a
        non-finite measurement never gets here: step() discards it)."""
        if not (math.isfinite(u) and math.isfinite(residual) and np.all(np.isfinite(U))
                and np.all(np.isfinite(Udot))):
            return "non-finite", "non-finite NMPC solution"
        if residual > self.settings.fallback_residual:
            return "residual", f"residual |F| = {residual:.3g} > fallback_residual"
        if abs(u) > self.settings.fallback_input:
            return "input", f"|u| = {abs(u):.3g} > fallback_input"
        return None, None

    def _restart(self, horizon_start, x, t=None):
        """Zero-horizon start of C/GMRES: T = 0 at horizon_start, growing as
        T_f (1 - exp(-alpha (t' - horizon_start))) after it; U solves F = 0
        exactly at (t, x) (t default horizon_start) for that zero horizon.
        x = None (state unknown yet, or not finite): the solution without
        terminal cost (U = 0, exact only at the equilibrium); step() calls
        start() at its first step anyway."""
        s = self.settings
        horizon_start = float(horizon_start)
        t = horizon_start if t is None else float(t)
        self._horizon_start = horizon_start
        if x is None or s.terminal_weight == 0 or not np.all(np.isfinite(x)):
            self._U = initial_guess(s.n_horizon, s.u_max, s.dummy_weight)
        else:
            self._U = zero_horizon_solution(s.n_horizon, s.u_max, s.dummy_weight, s.r,
                                            self._zero_horizon_costate_input(t, x))
        self._Udot = np.zeros_like(self._U)
        self._warm_last, self._warm_growing = 0.0, 0  # the warm guard's count begins afresh

    def _zero_horizon_costate_input(self, t, x):
        """g = lam_N' f_u(x, G(t)) with lam_N = 2 w_T S(t) (x - x_d(t)): the
        terminal costate of a zero horizon times the input direction of the
        dynamics (which are affine in u: f_u = f(x, 1) - f(x, 0))."""
        m = self.model
        G = np.asarray(m.geometry(self.schedule.s_h(t), m.p)).reshape(-1)
        f_u = (np.asarray(m.dynamics(x, 1.0, G, m.p)) - np.asarray(m.dynamics(x, 0.0, G, m.p))).reshape(-1)
        error = np.array(x, dtype=float)
        error[1] -= G[m.g_psi0_ref]
        lam = 2.0 * self.settings.terminal_weight * (self.nslqc.riccati.S(t) @ error)
        return float(lam @ f_u)

    def _terminal(self, t):
        """The update's terminal input: the faded terminal matrix
        (1 - T/T_f) S(t + T) and its time derivative along t (T = T(t)).

        The fade makes the terminal cost a homotopy from the LQ law (T = 0:
        the zero-horizon start gives the NSLQC command on the measured
        state) to the paper's NMPC without terminal cost (T -> T_f).  A short
        horizon needs the tail cost (it cannot see the passive joint); a
        long one must not keep it: single shooting through the unstable
        mode then weights the most sensitive state, x_N, with S ~ 1e5, F_U's
        eigenvalues spread from 2 to 1e8 and turn negative, and C/GMRES
        diverges (t ~ 2.5-3 s of the paper run at every sampling tried)."""
        s = self.settings
        if s.terminal_weight == 0:
            # the update multiplies this input by w_T: skip the spline on the
            # per-step path (the buffer is only ever written below, so stays 0)
            return self._terminal_buffer
        T = horizon_length(t, self._horizon_start, s.horizon, s.alpha)
        T_rate = horizon_rate(t, self._horizon_start, s.horizon, s.alpha)
        fade = max(1.0 - T / s.horizon, 0.0)
        block, h = self.nslqc.riccati.piece(t + T)
        # vec S(t + T) = [h^3, h^2, h, 1] C; d/dt [fade S(t + T)] =
        # fade (1 + dT/dt) dS/dt - (dT/dt / T_f) S  (S symmetric: any vec order)
        h2 = h * h
        a, b = fade * (1.0 + T_rate), T_rate / s.horizon
        weights = np.array([[fade * h2 * h, fade * h2, fade * h, fade],
                            [3.0 * a * h2 - b * h2 * h, 2.0 * a * h - b * h2, a - b * h, -b]])
        np.dot(weights, block, out=self._terminal_rows)
        return self._terminal_buffer


_HORIZON_START = RUNTIME_PARAMETER_NAMES.index("horizon_start")
_WARM_WEIGHT = RUNTIME_PARAMETER_NAMES.index("warm_weight")
