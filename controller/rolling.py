"""RollingController: the run-time object of both controllers, a facade over the C core.

Construction:
    RollingController.from_model(model, settings)   # a model per fmu_src/CONTRACT.md
    RollingController.from_bundle(directory)        # serialised functions (+ compiled core)
    ctrl.export_bundle(directory)

Use:
    ctrl.start(t0, x0)             # optional: zero-horizon start at (t0, x0) now
    u, info = ctrl.step(t, x)      # x = [theta, psi0, dtheta, dpsi0]; any sampling
    state = ctrl.get_state()       # plain dict (lists, floats): FMU get/set state
    ctrl.set_state(state)

The step (zero-horizon start, acceptance and rejection, the NSLQC fallback,
restart and hold, the warm guard, the terminal fade, the declared loss, the
non-finite-input rule) is controller/core/c/rolling_core.c, the one implementation,
called through ctypes (controller/core/binding.py); its numbers are
controller/step_rules.py.  This module only converts, logs and keeps the
public API.  A C compiler is needed once per structure (n_horizon, kmax,
bounded, derivative): the core is compiled into the cache, or shipped in a
bundle (docs/controller-core.md).  Only numpy, scipy, casadi and this package
(relative imports) are needed at run time, so the directory can be copied
elsewhere (e.g. into an FMU).
"""
from __future__ import annotations

import json
import logging
import math
import shutil
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from . import updates
from .model_functions import ModelFunctions
from .schedule import GaitSchedule
from .settings import NMPC, ControllerSettings
from .step_rules import (FALLBACK_REASONS, LOSS_ANGLE, LOSS_LOOKAHEAD, WARM_GUARD_COUNT, WARM_GUARD_GROWTH,
                         WARM_GUARD_HOLD)

__all__ = ["RollingController", "StepInfo", "FALLBACK_REASONS", "LOSS_ANGLE", "LOSS_LOOKAHEAD",
           "WARM_GUARD_GROWTH", "WARM_GUARD_COUNT", "WARM_GUARD_HOLD", "is_warm", "loss_message", "discarded_message",
           "update_builder"]

log = logging.getLogger(__name__)

BUNDLE_FORMAT = 2  # 2: the compiled C core (1: a compiled CasADi update plus the Python step)
_BUNDLE_FILE = "bundle.json"
_STATE_FIELDS = ("t_last", "horizon_start", "hold_until", "u_last", "steps", "fallbacks", "fallback_steps",
                 "lost_at", "warm_until", "warm_last", "warm_events", "warm_growing")


def is_warm(derivative: str) -> bool:
    """The update of this settings.derivative is a warm defect correction (the
    warm guard applies, and its params "warm_weight" is omega)."""
    return updates.is_warm(derivative)


def loss_message(t: float, x) -> str:
    """The message of a declared loss of control (the library's log and the FMUs')."""
    return (f"control lost at t = {t:.6g} s: theta = {float(x[0]):.4g} rad, dtheta = {float(x[2]):.4g} rad/s "
            f"(|theta + {LOSS_LOOKAHEAD:g} s * dtheta| or |theta| >= "
            f"{'pi/2' if LOSS_ANGLE == 0.5 * math.pi else f'{LOSS_ANGLE:.4g} rad'}, the head-fall angle)")


def discarded_message(t: float, names, x, u_held: float) -> str:
    """The message of a discarded sample (the core's non-finite-input rule decided:
    fallback_reason "non-finite-state"), naming the inputs that are not finite."""
    values = ", ".join(f"{name} = {float(v)}" for name, v in zip(names, x) if not math.isfinite(float(v)))
    return f"non-finite input ({values}) at t = {t}: step discarded, u stays {u_held}"


class StepInfo(NamedTuple):
    solve_time: float      # s, CPU time of this step (thread time, in the C core)
    residual: float        # |F(U, x, t)| of C/GMRES (0 for NSLQC)
    fallback: bool         # NMPC replaced by the NSLQC law in this step
    s_h: float             # gait schedule s_h(t)
    psi0_ref: float        # psi0_d(s_h(t))
    gmres_residual: float  # GMRES residual estimate (0 for NSLQC)
    fallback_reason: str | None = None  # None, or one of FALLBACK_REASONS
    control_lost: bool = False  # the loss is declared (latched; see LOSS_ANGLE)
    warm_guard: bool = False    # this step's update ran with omega = 0 (WARM_GUARD_*)

    def get(self, name, default=None):
        """Mapping-style access (info.get("fallback"))."""
        return getattr(self, name, default)


def update_builder(model: ModelFunctions, settings: ControllerSettings):
    """The CasADi builder of settings.derivative's update (the graph the C core's
    rc_update is generated from, controller/core/codegen.py; here for flop
    counts and the IPOPT check of the bench)."""
    s = settings
    return updates.resolve(s.derivative).builder(model, s.n_horizon, s.kmax, s.bounded)


class RollingController:
    """NSLQC (mode 0) or NMPC (mode 1: C/GMRES, or the real-time iteration with
    derivative "rti") for the passive joint, per ``settings``: the C core's step."""

    def __init__(self, model: ModelFunctions, settings: ControllerSettings | None = None, *,
                 backend: str = "auto", cache_dir=None, search_dirs=(), identified_table=None):
        """identified_table: with settings.model = identified, the identified model's
        table: the path of its CSV (identified_model.csv of
        fmu_src/multibody/identification.py) or that CSV's text.  The C core parses
        and checks it (CoreError naming "model_table" if refused)."""
        from .core.binding import CoreController  # (core.binding imports this module)
        if backend not in ("auto", "compiled"):
            raise ValueError(f"backend must be 'auto' or 'compiled' (the C core), got {backend!r}; the CasADi "
                             "virtual machine is not offered (docs/controller-core.md)")
        settings = ControllerSettings() if settings is None else settings
        self.model = model
        self.settings = s = settings.resolved(model.s_h_range_values)
        self.schedule = GaitSchedule.from_settings(s)
        if s.mode_id == NMPC:
            self._warn_if_horizon_step_is_coarse()
        # NSLQC runs no update: the smallest core serves every mode-0 controller
        core_settings = s if s.mode_id == NMPC else s.replace(**_NSLQC_STRUCTURE)
        self._library = _core_library(model, core_settings, cache_dir, search_dirs)
        # the core decides (NMPC refused, a missing or bad table refused); Python only reads the file
        table = (self._library.parse_model_table(_table_text(identified_table))
                 if s.model_id != 0 and identified_table is not None else None)
        self._core = CoreController(self._library, core_settings, p=model.p, model_table=table)

    def _warn_if_horizon_step_is_coarse(self):
        """Forward Euler over tau steps T_f/N mispredicts an unstable mode of
        rate lambda once lambda*T_f/N > 1 (N = 5 and 8 let the head fall on the
        paper's scenario while C/GMRES converged happily); say so up front."""
        lo, hi = sorted((self.schedule.s_h_start, self.schedule.s_h_end))
        m = self.model
        rates = [np.max(np.real(np.linalg.eigvals(np.asarray(m.linearize(s, m.p)[0], dtype=float))))
                 for s in np.linspace(lo, hi, 25)]
        step = self.settings.horizon / self.settings.n_horizon
        if max(rates) * step > 1.0:
            warnings.warn(f"NMPC horizon step T_f/N = {step:.3g} s is coarse for the plant's unstable "
                          f"mode ({max(rates):.3g} 1/s): the Euler prediction is poor; use "
                          f"n_horizon >= {int(np.ceil(max(rates) * self.settings.horizon))}",
                          RuntimeWarning, stacklevel=3)

    # -- construction ---------------------------------------------------------------
    @classmethod
    def from_model(cls, model, settings: ControllerSettings | None = None, **options) -> "RollingController":
        """From a model object of fmu_src/CONTRACT.md (or ModelFunctions)."""
        return cls(ModelFunctions.from_model(model), settings, **options)

    @classmethod
    def from_bundle(cls, directory, settings: ControllerSettings | None = None, p=None,
                    **options) -> "RollingController":
        """From a directory written by export_bundle.

        settings: default the exported ones.  p: robot parameter vector
        (model PARAMETERS order), default the exported one (a run-time input
        of the core: the shipped library serves any p).  The shipped core is
        used when it matches (model, structure, code); otherwise one is
        compiled into the cache."""
        directory = Path(directory)
        meta = json.loads((directory / _BUNDLE_FILE).read_text())
        if meta.get("format") != BUNDLE_FORMAT:
            raise ValueError(f"{directory}: unsupported bundle format {meta.get('format')!r}")
        model = ModelFunctions.load(directory / "model")
        if p is not None and not np.array_equal(np.asarray(p, dtype=float).reshape(-1), model.p):
            model = model.with_parameters(p)
        if settings is None:
            settings = ControllerSettings.from_dict(meta["settings"])
        options.setdefault("search_dirs", (directory / "native",))
        return cls(model, settings, **options)

    def export_bundle(self, directory) -> Path:
        """Write serialised model functions, settings and the compiled C cores (this
        controller's, and mode 0's) into ``directory``."""
        directory = Path(directory)
        self.model.save(directory / "model")
        native_dir = directory / "native"
        native_dir.mkdir(parents=True, exist_ok=True)
        shipped = []
        for settings in (self.settings, self.settings.replace(mode=0, **_NSLQC_STRUCTURE)):
            library = _core_library(self.model, settings)
            name = library.shipped_name(library.structure_key(self.model, settings.n_horizon, settings.kmax,
                                                              settings.bounded, settings.derivative))
            if name not in shipped:
                shutil.copyfile(library.path, native_dir / name)
                shipped.append(name)
        meta = {"format": BUNDLE_FORMAT, "settings": self.settings.to_dict(), "core_libraries": shipped}
        (directory / _BUNDLE_FILE).write_text(json.dumps(meta, indent=1))
        return directory

    # -- properties -------------------------------------------------------------------
    @property
    def mode(self) -> int:
        return self.settings.mode_id

    @property
    def backend(self) -> str:
        return "C core"

    @property
    def library_path(self) -> Path:
        """The compiled core this controller runs."""
        return self._library.path

    @property
    def fallback_count(self) -> int:
        """Rejected NMPC solutions (each restarts C/GMRES)."""
        return int(self._core.state.fallbacks)

    @property
    def fallback_steps(self) -> int:
        """Steps whose output was the NSLQC law (rejections and hold periods)."""
        return int(self._core.state.fallback_steps)

    @property
    def n_steps(self) -> int:
        return int(self._core.state.steps)

    @property
    def warm_guard_events(self) -> int:
        """How often the warm guard switched the update to omega = 0 (WARM_GUARD_*)."""
        return int(self._core.state.warm_events)

    @property
    def warm_guard_until(self) -> float | None:
        """The update runs with omega = 0 until this time (None: omega = 1)."""
        until = float(self._core.state.warm_until)
        return None if until == -math.inf else until

    @property
    def control_lost(self) -> bool:
        """The loss of control is declared (latched until reset() or start(); see LOSS_ANGLE)."""
        return self._core.control_lost

    @property
    def control_lost_at(self) -> float | None:
        """Time of the step that declared the loss (None: not declared)."""
        return self._core.control_lost_at

    def reference(self, t: float) -> tuple[float, float]:
        """(s_h(t), psi0_d(s_h(t))) of the schedule."""
        s_h, psi0_ref, _ = self._library.reference(self._core.c_settings, float(t), self._core.model_table)
        return s_h, psi0_ref

    def s_h(self, t: float) -> float:
        return self.reference(t)[0]

    def psi0_ref(self, t: float) -> float:
        return self.reference(t)[1]

    def nslqc_law(self, t: float, x) -> float:
        """The NSLQC law u = -B' S(t) (x - x_d) / r at (t, x), unlimited (mode 0's command)."""
        return self._core.nslqc_law(t, x)

    def riccati(self, t: float):
        """(S(t), dS/dt) of the NSLQC Riccati solution the core solved."""
        return self._core.riccati(t)

    def terminal_input(self, t: float) -> np.ndarray:
        """The update's terminal input at t for the present state: the faded
        (1 - T/T_f) S(t + T) and its time derivative along t (rows of 16)."""
        return self._core.terminal_input(t)

    def log_event(self, count: int) -> bool:
        """The one log throttle of fallback and warm-guard events (the core's
        rc_log_fallback): log the count-th event?"""
        return self._library.log_event(count)

    @property
    def core(self):
        """The CoreController underneath (core.binding), for diagnostics."""
        return self._core

    # -- state ------------------------------------------------------------------------
    def reset(self) -> None:
        """Zero counters; the next step() starts C/GMRES (see start())."""
        self._core.reset()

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
        self._core.start(float(t0), _state_vector(x0))

    def get_state(self) -> dict:
        """Everything step() depends on besides its arguments, as plain data."""
        st = self._core.state
        out = {name: getattr(st, name) for name in _STATE_FIELDS}
        n_u = self._library.n_u
        out.update(U=list(st.U[:n_u]), Udot=list(st.Udot[:n_u]),
                   t_last=float(st.t_last) if st.started else None,
                   hold_until=float(st.hold_until) if st.holding else None,
                   lost_at=float(st.lost_at) if st.lost else None,
                   warm_until=None if st.warm_until == -math.inf else float(st.warm_until),
                   mode=self.mode, n_horizon=self.settings.n_horizon, stage_inputs=self.settings.stage_inputs)
        return out

    def set_state(self, state: dict) -> None:
        U = np.asarray(state["U"], dtype=float).reshape(-1)
        if (state.get("mode", self.mode) != self.mode or U.size != self._library.n_u
                or state.get("stage_inputs", self.settings.stage_inputs) != self.settings.stage_inputs):
            raise ValueError("controller state does not match this controller's mode/structure")
        Udot = np.asarray(state["Udot"], dtype=float).reshape(U.shape)
        st = self._core.state
        st.U[:] = U.tolist()
        st.Udot[:] = Udot.tolist()
        st.started = int(state["t_last"] is not None)
        st.t_last = 0.0 if state["t_last"] is None else float(state["t_last"])
        st.horizon_start = float(state["horizon_start"])
        st.holding = int(state["hold_until"] is not None)
        st.hold_until = -math.inf if state["hold_until"] is None else float(state["hold_until"])
        st.steps, st.fallbacks = int(state["steps"]), int(state["fallbacks"])
        st.fallback_steps = int(state["fallback_steps"])
        st.u_last = float(state.get("u_last", 0.0))
        st.lost = int(state.get("lost_at") is not None)
        st.lost_at = 0.0 if state.get("lost_at") is None else float(state["lost_at"])
        st.warm_until = -math.inf if state.get("warm_until") is None else float(state["warm_until"])
        st.warm_last = float(state.get("warm_last", 0.0))
        st.warm_growing = int(state.get("warm_growing", 0))
        st.warm_events = int(state.get("warm_events", 0))

    # -- stepping ------------------------------------------------------------------------
    def step(self, t: float, x) -> tuple[float, StepInfo]:
        """Control input u = d2 psi0/dt2 for the measured state x at time t.

        NMPC: U is first advanced from the previous call by (t - t_previous)
        times the previous U-dot (so the caller's sampling is the continuation
        step), then U-dot is solved for; u = first element of U.  The horizon
        is zero at t_start, or at the first step if that comes later.  A
        rejected solution (non-finite, |F| > fallback_residual or
        |u| > fallback_input) is replaced by the NSLQC law (limited to
        +-fallback_input), logged, counted, and C/GMRES restarts from a zero
        horizon at the current state, whose first command is the LQ law on
        it (the terminal cost); with fallback_hold > 0 the NSLQC law stays in
        charge that long, C/GMRES idle, and the restart happens when it ends.
        info.fallback_reason says why (None, or one of FALLBACK_REASONS).
        info.control_lost: the loss of control is declared (loss_indicator(x)
        >= LOSS_ANGLE at this or an earlier step; logged once, latched until
        reset() or start(); the controller keeps stepping as before).
        info.warm_guard: this step's update ran with omega = 0 ("-warm" updates
        only, e.g. lean-fw: the warm guard, WARM_GUARD_*).
        A non-finite x is a discarded sample: the previous command is returned
        (0 before any) with fallback_reason "non-finite-state" and the
        controller's state is left as it was (see FALLBACK_REASONS).
        """
        core = self._core
        x = _state_vector(x)
        fallbacks, warm_events, t_last = core.state.fallbacks, core.state.warm_events, core.state.t_last
        u, info = core.step(float(t), x)
        if core.stepped_backwards:
            warnings.warn(f"controller stepped backwards in time ({t_last} -> {t}); "
                          "U is not advanced (restore a saved state to roll back)", RuntimeWarning, stacklevel=2)
        if core.state.fallbacks > fallbacks and self.log_event(core.state.fallbacks):
            log.warning("NMPC step at t = %.6g s rejected (%s): NSLQC law used, C/GMRES restarted (event %d)",
                        t, _REJECTIONS[info.fallback_reason], core.state.fallbacks)
        if core.state.warm_events > warm_events and self.log_event(core.state.warm_events):
            log.info("warm guard at t = %.6g s: the defect correction grew %d updates in a row; plain "
                     "Gauss-Newton update (omega = 0) for %g s (event %d)", t, WARM_GUARD_COUNT,
                     WARM_GUARD_HOLD, core.state.warm_events)
        if core.last_output().lost_now:
            log.warning("%s; the controller keeps stepping", loss_message(t, x))
        return u, info


# the core of mode 0 (the NSLQC law needs no update: the smallest structure)
_NSLQC_STRUCTURE = dict(n_horizon=1, kmax=1, u_max=0.0, derivative="exact")


def _core_library(model, settings, cache_dir=None, search_dirs=()):
    from .core.binding import CoreLibrary
    return CoreLibrary.for_model(model, settings.n_horizon, settings.kmax, settings.bounded, settings.derivative,
                                 cache_dir=cache_dir, search_dirs=search_dirs)


# what the log says of a rejection (the reasons are the C core's, RC_REASON_*)
_REJECTIONS = {"non-finite": "non-finite NMPC solution", "residual": "residual |F| > fallback_residual",
               "input": "|u| > fallback_input"}


def _table_text(table) -> str:
    """The CSV text of an identified table given as a path or as its text."""
    if isinstance(table, Path) or (isinstance(table, str) and "\n" not in table):
        return Path(table).read_text()
    return str(table)


def _state_vector(x) -> np.ndarray:
    x = np.asarray(x, dtype=float).reshape(-1)
    if x.size != 4:
        raise ValueError(f"state must have 4 entries (theta, psi0, dtheta, dpsi0), got {x.size}")
    return x
