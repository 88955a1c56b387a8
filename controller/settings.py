"""Controller settings: the controller FMU's parameters plus a few numerics.

Field names are those of the controller FMU (shared/spec/INTERFACES.md):
mode, q_theta, q_psi0, q_dtheta, q_dpsi0, r, t_start, t_end, s_h_start,
s_h_end, horizon, alpha, n_horizon, zeta, kmax, u_max.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from . import updates
from .step_rules import DUMMY_WEIGHT_PAPER, DUMMY_WEIGHT_TERMINAL

__all__ = ["ControllerSettings", "NSLQC", "NMPC", "RTI", "SIMPLIFIED", "IDENTIFIED", "RTI_UPDATE", "RECOMMENDED_SAMPLING_PERIOD",
           "RUNTIME_PARAMETER_NAMES", "S_H_TOLERANCE", "SETTING_RULES", "auto_dummy_weight"]

# The real-time iteration (beyond the paper: the same OCP as NMPC solved by one
# Gauss-Newton SQP iteration per sample, controller/nmpc/rti.py) is an NMPC update, named
# as in the C core: mode 1 with derivative RTI_UPDATE.  The older spelling mode 2 /
# "rti" (RTI) is accepted as an alias and normalised to it at construction.
NSLQC, NMPC, RTI = 0, 1, 2
RTI_UPDATE = "rti"
_MODE_NAMES = {"nslqc": NSLQC, "lq": NSLQC, "nmpc": NMPC, "cgmres": NMPC, "rti": RTI}
_MODE_TEXT = "0/'nslqc', 1/'nmpc' or 2/'rti' (= 1 with derivative 'rti')"

# The model the NSLQC law uses (settings.model; the C core's RC_MODEL_*): the
# paper's simplified model, or the table identified from the multibody robot
# (fmu_src/multibody/identification.py), which the C core takes as data.
SIMPLIFIED, IDENTIFIED = 0, 1
_MODEL_NAMES = {"simplified": SIMPLIFIED, "identified": IDENTIFIED}
_MODEL_TEXT = "0/'simplified' or 1/'identified'"

# Sampling period the defaults below are tuned for (and the bench's default).
# Measured on the paper's NMPC scenario (python -m controller.bench and the
# sweep quoted in its docstring; with the terminal cost): max|theta| is set
# by the horizon discretisation N (forward Euler with tau step T/N: N = 8 ->
# 0.023 rad, 10 -> 0.0133, 15 -> 0.0107, 20 -> 0.0105), hardly by the
# sampling (1, 5, 10, 20 ms: 0.0106 .. 0.0108), zeta (10, 50, 100 within
# 1 %; 10 has one fallback) or kmax >= 3.  10 ms samples the unstable
# passive-joint mode (|eig| up to ~9 rad/s) about 11 times per time
# constant; at 10 ms the continuation (explicit Euler in U) is stable up to
# N ~ 20 (N = 30 has a fallback at 3.8 s; 5 ms is fine).
RECOMMENDED_SAMPLING_PERIOD = 0.01

# A schedule end may exceed the model's valid s_h interval by this much
# (2*pi*r_c is irrational, a user's 0.846 should not be rejected).
S_H_TOLERANCE = 1e-3

# Paper defaults of the schedule ends (INTERFACES.md): k*l0 and 2*pi*r_c of
# the default robot and gait (k = 5, l0 = 0.07, h_c = 0.25, w_c = 0.2).  Set
# them to None to take the valid interval of whatever model is used.
DEFAULT_S_H_START = 5 * 0.07
DEFAULT_S_H_END = 2 * math.pi * 0.5 * math.sqrt(0.25 ** 2 + (0.2 / 2) ** 2)

# dummy_weight = None (default): r_v follows the terminal cost (measured, see the
# dummy_weight field below); the numbers are step_rules' (the C core's
# rc_auto_dummy_weight gets them generated; the FMUs apply it, dummy_weight is
# not an FMU parameter).


def auto_dummy_weight(terminal_weight: float) -> float:
    """The dummy weight r_v for dummy_weight = None: 100 with a terminal cost, 1 without."""
    return DUMMY_WEIGHT_TERMINAL if float(terminal_weight) > 0 else DUMMY_WEIGHT_PAPER


# The NMPC update (settings.derivative): a name or earlier code of controller/updates.py
# (the old spelling mode 2 means derivative RTI_UPDATE).
DERIVATIVES = updates.accepted_names()

# Numeric settings passed to the compiled update at run time, in this order.
# Changing any of them needs no recompilation (structural ones are n_horizon,
# kmax, u_max > 0 or not, and the derivative method).
RUNTIME_PARAMETER_NAMES = (
    "q_theta", "q_psi0", "q_dtheta", "q_dpsi0", "r",
    "horizon", "alpha", "zeta",
    "t_start", "t_end", "s_h_start", "s_h_end",
    "u_max", "dummy_weight", "fd_step", "terminal_weight",
    "horizon_start",  # time at which T = 0: t_start, or a later (re)start of C/GMRES
    # omega of a warm lean update (updates.UpdateVariant.warm_guarded: lean-warm*),
    # set per step by the step logic (RollingController.step, rc_step: the warm
    # guard): 1 = the defect correction (lean-warm), 0 = the plain Gauss-Newton
    # correction (lean-difference's update).  Every other update ignores it.
    "warm_weight",
)

# The numeric settings' rules, in checking order: ONE table read by
# ControllerSettings.validate and written into the C core's generated
# rc_generated.c (controller/core/codegen.py), so both give the same
# verdict and name the same setting.  (name, kind, bound, expectation):
#   ">=" / ">"  value compared with the number bound
#   "finite"    any finite number
#   ">setting"  value > the setting named by bound ("{bound}" in the text)
#   "int>="     an integer >= bound
# Besides the table: mode (0/1 or a name), derivative (Python only), and the
# schedule ends inside the model's valid s_h interval (S_H_TOLERANCE).
SETTING_RULES = (
    ("q_theta", ">=", 0.0, ">= 0"),
    ("q_psi0", ">=", 0.0, ">= 0"),
    ("q_dtheta", ">=", 0.0, ">= 0"),
    ("q_dpsi0", ">=", 0.0, ">= 0"),
    ("r", ">", 0.0, "> 0"),
    ("t_start", "finite", None, "finite"),
    ("t_end", ">setting", "t_start", "> t_start = {bound}"),
    ("horizon", ">", 0.0, "> 0 (T_f)"),
    ("alpha", ">", 0.0, "> 0"),
    ("zeta", ">", 0.0, "> 0"),
    ("n_horizon", "int>=", 1, ">= 1"),
    ("kmax", "int>=", 1, ">= 1"),
    ("u_max", ">=", 0.0, ">= 0 (0 = unbounded)"),
    ("dummy_weight", ">", 0.0, "> 0"),
    ("fd_step", ">", 0.0, "> 0"),
    ("fallback_residual", ">", 0.0, "> 0"),
    ("fallback_input", ">", 0.0, "> 0"),
    ("fallback_hold", ">=", 0.0, ">= 0"),
    ("terminal_weight", ">=", 0.0, ">= 0 (0 = no terminal cost)"),
)


@dataclass(frozen=True)
class ControllerSettings:
    """All settings of both controllers; defaults = the paper's NMPC scenario.

    mode: 0 / "nslqc" (nonstationary LQ) or 1 / "nmpc" (C/GMRES, or the
        real-time iteration with derivative "rti"); 2 / "rti" is an alias of
        mode 1 with derivative "rti" (normalised at construction).
    model: 0 / "simplified" (the paper's model, default) or 1 / "identified"
        (a table identified from the multibody robot, docs/identified-model.md;
        NSLQC only: the C core refuses it with NMPC).
    q_*, r: state weights Q = diag(q_theta, q_psi0, q_dtheta, q_dpsi0) on
        x - x_d and input weight r (cost x~'Q x~ + r u^2, paper eqs. 29, 33).
    t_start, t_end, s_h_start, s_h_end: the linear gait schedule s_h(t),
        held constant outside [t_start, t_end]; defaults 0.35 m and
        2*pi*r_c = 0.8459 m of the default robot; None = the ends of the
        model's valid interval [k*l0, 2*pi*r_c].
    horizon (T_f), alpha: prediction horizon T(t) = T_f (1 - exp(-alpha (t - t_start))).
    n_horizon (N): discretisation steps of the horizon.
    zeta: stabilisation rate of the continuation dF/dt = -zeta F (1/s).
    kmax: GMRES iterations per update.
    u_max: input bound |u| <= u_max by the dummy-input method; 0 = unbounded.
    dummy_weight: weight r_v of the dummy input's linear penalty -r_v v
        (keeps the dummy away from 0 where the bound's Jacobian is singular);
        None (default) = auto_dummy_weight(terminal_weight): 100 with the
        terminal cost, 1 without (resolved() fills it in).
    derivative: the NMPC update (structural: one C core per update, see
        docs/controller-core.md), a name of controller/updates.py (its table:
        docs/nmpc-updates-registry.md) or the earlier code it replaces:
        "exact" (directional derivatives by CasADi AD, per-stage
        linearisation), "rti" (the real-time iteration, controller/nmpc/rti.py: one
        Gauss-Newton SQP step per sample by a Riccati recursion; unbounded
        only, u_max = 0; kmax and zeta do not apply), "difference" (Ohtsuka's
        forward differences, step fd_step: a graph of CGMRESBuilder only, the
        C core has no such update), "lean-ad" / "lean" (nmpc/lean.py: tabulated geometry, exact F,
        Gauss-Newton F_U v, exact time tangent; 3.3x cheaper, closed loop
        equal to 4 digits), "lean-difference" / "lean-fd" (that tangent by a
        forward difference), "lean-difference-half" / "lean-fdh" (the forward
        difference at the first half of the stages, Gauss-Newton at the rest:
        ~5.8x cheaper in C, closed loop within 0.1 %, plans up to 2364x further
        from the optimum), "lean-gauss-newton" / "lean-gn" (also the time
        tangent Gauss-Newton; 5x cheaper, closed loop within ~1.5 %) or
        "lean-warm" / "lean-fw" (lean-fd's tangent taken along the warm start
        U-dot too, GMRES on the Gauss-Newton F_U for the correction: converges
        to the exact update's U-dot; 5.0x cheaper in C, optimality as exact;
        where that correction diverges, after a large disturbance, the warm
        guard switches it to lean-fd's update for a while: rolling.WARM_GUARD_*,
        controller/README.md), "lean-warm-linear<m>" / "lean-warm-cubic<m>" =
        "lean-fwi<m>" / "lean-fwc<m>" (m = 2, 3, 4: lean-warm with its
        second-order term computed at every m-th stage only, linear / cubic
        interpolation between, full stages around the schedule's end and the
        geometry's kink; lean-warm-cubic3 / lean-warm-cubic4: 5.8x / 6.0x
        cheaper in C, optimality within 1.03x / 1.3x of exact,
        controller/README.md).  lean-warm-cubic4 (lean-fwc4) is the native
        FMU's default (controller/fmu/native_build.FMU_DERIVATIVE).  The name is kept
        as given; compare updates with updates.same_update.
    fallback_residual, fallback_input: an NMPC step whose residual |F| or
        |u| exceeds these (or is not finite) is replaced by the NSLQC law.
    fallback_hold: after such a step C/GMRES restarts from a zero horizon at
        the current state (whose first command is the LQ law there, see
        terminal_weight); with a hold > 0 the NSLQC law stays in charge this
        long (s) and the restart happens at its end.  The NSLQC command of a
        fallback is limited to +-fallback_input (and +-u_max if bounded).
    terminal_weight: w_T of the NMPC terminal cost w_T e_N' S(t + T) e_N, S the
        NSLQC Riccati solution for the same Q and r (the LQ cost-to-go of the
        rest of the schedule), faded as the horizon grows.  1 (default) = that
        cost-to-go: the largest disturbance recovered (controller/README.md,
        "Disturbance recovery"); 0 = the paper's eq. 33 without terminal cost
        (MODEL.md; paper_nmpc() sets it), which cannot start from a state away
        from the equilibrium (the horizon grows from zero, and a short horizon
        does not see the passive joint) and recovers about half as far.
    """

    mode: int | str = NMPC
    model: int | str = SIMPLIFIED
    q_theta: float = 1e5
    q_psi0: float = 2e5
    q_dtheta: float = 5e3
    q_dpsi0: float = 1.0
    r: float = 1.0
    t_start: float = 0.0
    t_end: float = 10.0
    s_h_start: float | None = DEFAULT_S_H_START
    s_h_end: float | None = DEFAULT_S_H_END
    horizon: float = 1.0
    alpha: float = 1.0
    # N = 15 (tau step 67 ms): max|theta| within 1.03x of the N = 20, kmax = 5,
    # 1 ms reference (N = 10: 1.28x) at 3/4 of its cost per update (see above).
    # kmax = 5: 1 diverges at N = 15, 2 falls back once on the paper run and
    # does not recover the perturbed start, 3 is the minimum; with the exact
    # derivative a GMRES iteration is a few hundred flops, so the margin is
    # nearly free.
    # zeta = 50 1/s: zeta*dt = 0.5 at 10 ms (explicit Euler in U needs < 2).
    n_horizon: int = 15
    zeta: float = 50.0
    kmax: int = 5
    u_max: float = 0.0
    # r_v depends on the terminal cost (measured, bounded variant, 10 ms):
    # None = by the terminal weight (auto_dummy_weight), as measured:
    # * paper formulation (terminal_weight = 0, paper_nmpc()): r_v = 1; the
    #   paper run with u_max = 3 gives max|theta| 0.060 (r_v = 10: 0.088,
    #   r_v = 100 falls over);
    # * terminal_weight = 1 (the default): r_v = 100.  The terminal
    #   cost puts the costates (and dH/du) at ~1e3-1e4 and the dummy's penalty must count
    #   against that or v collapses to 0 where the bound is active: from
    #   theta0 = 0.02, psi0_d - 0.05 with u_max = 10, r_v = 1, 10, 30 fall
    #   over, 100 and 300 recover (max|theta| 0.107, 0.126; the IPOPT
    #   open-loop optimum 0.095); the paper run with u_max = 3 gives 0.036.
    dummy_weight: float | None = None
    derivative: str = "exact"
    fd_step: float = 1e-6
    # Healthy runs of the paper scenarios stay below |F| ~ 1e4 and |u| ~ 10
    # rad/s2; a diverging continuation passes these within one or two steps.
    fallback_residual: float = 1e6
    fallback_input: float = 100.0
    # 0: the restart's zero-horizon solution is already the LQ law on the
    # measured state (terminal cost), so there is no weak short-horizon phase
    # to bridge.  (Before the terminal cost this was 1 s of NSLQC while C/GMRES
    # regrew in the background, tracking a trajectory driven by another input.)
    fallback_hold: float = 0.0
    # Default 1 (issue 11): the LQ cost-to-go (faded by 1 - T/T_f as the
    # horizon grows, see RollingController._terminal).  Measured with
    # `python -m controller.bench --recovery` (Fig. 13 loop, theta set at 5 s,
    # 0.01 rad grid): 0.41 rad recovered against 0.23 for the paper's
    # formulation (0: paper_nmpc(), the paper scenarios); 0.5 -> 0.35, 2 ->
    # 0.41, 3 -> 0.40, 10 -> 0.32; an open-loop optimum (IPOPT, |u| <= the
    # fallback's 100 rad/s2) exists from 0.40 but not from 0.45.  From theta(0) = 0.02 rad, psi0(0) = psi0_d
    # - 0.05 rad the paper's formulation (0) falls over at N = 15 (10 and 1 ms)
    # and the exact solution of its discretised problem does too; N = 20 at 1
    # ms survives with theta up to 0.27 rad.  With 1 theta peaks at 0.053 and is
    # back on the unperturbed run within ~1 s; the paper run (start at the
    # equilibrium) improves from max|theta| 0.049 to 0.011 rad, as its maximum
    # was also in the short-horizon phase.
    terminal_weight: float = 1.0

    def __post_init__(self):
        # the real-time iteration's old spelling (mode 2) -> its one name (RTI_UPDATE)
        if not isinstance(self.mode, bool) and _is_rti_alias(self.mode):
            object.__setattr__(self, "mode", NMPC)
            object.__setattr__(self, "derivative", RTI_UPDATE)

    # -- constructors for the paper's scenarios ---------------------------------
    @classmethod
    def paper_nslqc(cls, q_theta: float = 1e7, **overrides) -> "ControllerSettings":
        """Section 5.3: r = 1, Q = diag(q_theta, 1, 1, 1)."""
        base = dict(mode=NSLQC, q_theta=q_theta, q_psi0=1.0, q_dtheta=1.0, q_dpsi0=1.0, r=1.0)
        base.update(overrides)
        return cls(**base)

    @classmethod
    def paper_nmpc(cls, **overrides) -> "ControllerSettings":
        """Section 5.4: Q = diag(1e5, 2e5, 5e3, 1), r = 1, T_f = 1 s, alpha = 1, and no
        terminal cost (eq. 33, MODEL.md: terminal_weight = 0; the dummy weight
        r_v then resolves to 1)."""
        base = dict(terminal_weight=0.0)
        base.update(overrides)
        return cls(**base)

    def replace(self, **changes) -> "ControllerSettings":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "ControllerSettings":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown controller setting(s) {unknown}")
        return cls(**data)

    # -- derived ----------------------------------------------------------------
    @property
    def mode_id(self) -> int:
        return _mode_id(self.mode)

    @property
    def model_id(self) -> int:
        return _model_id(self.model)

    @property
    def bounded(self) -> bool:
        return self.u_max > 0

    @property
    def stage_inputs(self) -> int:
        """Unknowns per horizon stage: u, or (u, dummy v, multiplier mu)."""
        return 3 if self.bounded else 1

    @property
    def Q(self) -> np.ndarray:
        return np.diag([self.q_theta, self.q_psi0, self.q_dtheta, self.q_dpsi0]).astype(float)

    def resolved(self, s_h_range) -> "ControllerSettings":
        """Validated copy with the schedule ends filled in from the model's
        valid interval and clamped onto it (within S_H_TOLERANCE)."""
        lo, hi = (float(v) for v in s_h_range)
        s_start = lo if self.s_h_start is None else float(self.s_h_start)
        s_end = hi if self.s_h_end is None else float(self.s_h_end)
        dummy = self.dummy_weight
        if dummy is None:
            _require("terminal_weight", self.terminal_weight, lambda v: v >= 0, ">= 0 (0 = no terminal cost)")
            dummy = auto_dummy_weight(self.terminal_weight)
        out = self.replace(s_h_start=s_start, s_h_end=s_end, mode=self.mode_id, model=self.model_id,
                           n_horizon=_as_int(self.n_horizon, "n_horizon"),
                           kmax=_as_int(self.kmax, "kmax"), dummy_weight=dummy)
        out.validate(s_h_range)
        return out.replace(s_h_start=min(max(s_start, lo), hi), s_h_end=min(max(s_end, lo), hi))

    def validate(self, s_h_range=None) -> None:
        """Raise ValueError naming the first bad parameter."""
        _mode_id(self.mode)  # 0/1 or a name (raises otherwise)
        _model_id(self.model)
        for name, kind, bound, expectation in SETTING_RULES:
            value = getattr(self, name)
            if name == "dummy_weight" and value is None:
                continue  # by the terminal weight (auto_dummy_weight)
            if kind == "int>=":
                _require(name, _as_int(value, name), lambda v: v >= bound, expectation)
            elif kind == ">=":
                _require(name, value, lambda v: v >= bound, expectation)
            elif kind == ">":
                _require(name, value, lambda v: v > bound, expectation)
            elif kind == "finite":
                _require(name, value, lambda v: True, expectation)
            elif kind == ">setting":
                other = getattr(self, bound)
                _require(name, value, lambda v: v > other, expectation.format(bound=f"{float(other):.16g}"))
            else:  # pragma: no cover - a typo in the table
                raise AssertionError(f"unknown rule kind {kind!r}")
        if self.derivative == RTI_UPDATE and float(self.u_max) > 0:
            raise ValueError(f"u_max must be 0 with derivative 'rti' (unbounded only), got {self.u_max!r}")
        try:
            updates.resolve(self.derivative)
        except ValueError as error:
            raise ValueError(f"derivative: {error}") from None
        if s_h_range is not None:
            lo, hi = (float(v) for v in s_h_range)
            for name in ("s_h_start", "s_h_end"):
                value = getattr(self, name)
                if value is None:
                    continue
                _require(name, value,
                         lambda v: lo - S_H_TOLERANCE <= v <= hi + S_H_TOLERANCE,
                         f"inside the valid interval [k*l0, 2*pi*r_c] = [{lo:.6g}, {hi:.6g}] m")

    def runtime_vector(self) -> np.ndarray:
        """Numeric settings in RUNTIME_PARAMETER_NAMES order (schedule resolved)."""
        if self.s_h_start is None or self.s_h_end is None or self.dummy_weight is None:
            raise ValueError("resolve the schedule and dummy weight first (ControllerSettings.resolved)")
        values = {n: getattr(self, n) for n in RUNTIME_PARAMETER_NAMES if n not in ("horizon_start", "warm_weight")}
        values["horizon_start"] = self.t_start
        values["warm_weight"] = 1.0  # the defect correction; the warm guard sets 0 (rolling.py)
        return np.array([float(values[n]) for n in RUNTIME_PARAMETER_NAMES])


def _is_rti_alias(mode) -> bool:
    if isinstance(mode, str):
        return mode.strip().lower() in ("rti", "2", "2.0")
    try:
        return float(mode) == RTI
    except (TypeError, ValueError):
        return False


def _mode_id(mode) -> int:
    if isinstance(mode, str):
        key = mode.strip().lower()
        if key in _MODE_NAMES:
            return _MODE_NAMES[key]
        try:
            mode = float(key)
        except ValueError:
            raise ValueError(f"mode must be {_MODE_TEXT}, got {mode!r}") from None
    if mode in (NSLQC, NMPC):
        return int(mode)
    raise ValueError(f"mode must be {_MODE_TEXT}, got {mode!r}")


def _model_id(model) -> int:
    if isinstance(model, str):
        key = model.strip().lower()
        if key in _MODEL_NAMES:
            return _MODEL_NAMES[key]
        try:
            model = float(key)
        except ValueError:
            raise ValueError(f"model must be {_MODEL_TEXT}, got {model!r}") from None
    if not isinstance(model, bool) and model in (SIMPLIFIED, IDENTIFIED):
        return int(model)
    raise ValueError(f"model must be {_MODEL_TEXT}, got {model!r}")


def _as_int(value, name) -> int:
    try:
        as_float = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be an integer, got {value!r}") from None
    if not math.isfinite(as_float) or as_float != int(as_float):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    return int(as_float)


def _require(name, value, ok, expectation):
    try:
        as_float = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(as_float) or not ok(as_float):
        raise ValueError(f"{name} must be {expectation}, got {value!r}")
