"""The numbers of the controller step's rules, written once.

The step itself is controller/core/c/rolling_core.c (rc_step); its generated header
rc_generated.h gets every number below as an RC_* macro
(controller/core/codegen.py), and the Python side (controller/rolling.py,
the FMUs' messages) reads them here.  Nothing else writes them.
"""
from __future__ import annotations

import math

__all__ = ["FALLBACK_REASONS", "LOSS_ANGLE", "LOSS_LOOKAHEAD", "WARM_GUARD_GROWTH", "WARM_GUARD_COUNT",
           "WARM_GUARD_HOLD", "LOGGED_EVENTS", "LOG_EVENT_PERIOD", "DUMMY_WEIGHT_TERMINAL", "DUMMY_WEIGHT_PAPER",
           "c_macros"]

# Why a step's output is the NSLQC law instead of NMPC (StepInfo.fallback_reason;
# RC_REASON_* = 1 + the index here):
#   "non-finite-state"  the measured state has a NaN or inf: the sample is
#                       DISCARDED: state untouched (no counter, no restart, U
#                       not advanced), the previous command held (0 before any);
#                       the next finite sample continues from the last good one
#   "non-finite"        the NMPC solution (U, U-dot, u or |F|) is not finite
#   "residual"          |F(U, x, t)| > fallback_residual
#   "input"             |u| > fallback_input
#   "hold"              within fallback_hold after one of the above (C/GMRES idle)
FALLBACK_REASONS = ("non-finite-state", "non-finite", "residual", "input", "hold")

# The declared loss of control (StepInfo.control_lost, the controller FMUs'
# output control_lost): lost once max(|theta|, |theta + LOSS_LOOKAHEAD * dtheta|)
# >= LOSS_ANGLE on a finite measured sample, in either mode; latched until
# reset() or start().
#   LOSS_ANGLE      the head-fall angle: at |theta| = pi/2 the head is as low as
#                   the recovery criterion's fallen head (controller/bench.py,
#                   head_kept_up: head_z at theta = +-pi/2)
#   LOSS_LOOKAHEAD  s, about the time constant of the passive joint's unstable
#                   mode (its rate is up to ~9 1/s over the schedule): theta +
#                   dtheta / lambda is that mode's coordinate for the pendulum
#                   theta'' = lambda^2 theta, so the rule fires one time
#                   constant before theta reaches the head-fall angle at the
#                   current rate.  Measured (controller/README.md, "Disturbance
#                   recovery and the declared loss"): the 54 runaways of the
#                   recovery table pass it at |theta| = 0.81-1.39 rad, 0.03-0.09 s
#                   before |theta| = pi/2; none of its 70 recovered runs does
#                   (swings up to 1.19 rad).
LOSS_ANGLE = 0.5 * math.pi
LOSS_LOOKAHEAD = 0.1

# The warm guard (updates whose tangent has the "-warm" suffix, e.g. "lean-fw").
# Such an update is a defect correction carried across updates, Udot <- Udot +
# M^-1 (b - F_U Udot) with the Gauss-Newton M: it converges while M^-1 F_U is near
# I and diverges geometrically where it is not (after a large disturbance: the
# costates are large).  The guard watches the correction c_k = |Udot_k - Udot_(k-1)|
# of consecutive accepted updates: once c_k > WARM_GUARD_GROWTH * c_(k-1) in
# WARM_GUARD_COUNT updates in a row, the correction is diverging, and the update
# runs with omega = 0 (params "warm_weight": the plain Gauss-Newton GMRES, lean-fd's
# update, which converges to M^-1 b whatever the costates) for WARM_GUARD_HOLD s,
# then goes back to omega = 1 (and fires again if it still diverges).  A restart
# (rejection, end of a fallback hold, start) begins the count afresh: its first
# correction starts from Udot = 0.  Measured (controller/README.md, "lean-fw"): the
# nominal loops (Fig. 13 at 1 ms, N = 20; the defaults, N = 15 at 10 ms; with and
# without the terminal cost) grow at most 2 updates in a row by 1.5x (from the
# zero-horizon start, and at round-off level mid-run); the corrections that diverge
# after theta := 0.35 / 0.41 rad at 5 s grow 17 / 9 updates in a row, by 2-2.5x
# each.  The hold: a diverging correction that resumes at once costs another
# WARM_GUARD_COUNT steps of growth each time; 1 s covers the recovery transient.
WARM_GUARD_GROWTH = 1.5
WARM_GUARD_COUNT = 4
WARM_GUARD_HOLD = 1.0

# The one log throttle of fallback and warm-guard events (rc_log_fallback): events
# 1..LOGGED_EVENTS individually, then every LOG_EVENT_PERIOD-th (a diverging run
# falls back at every step: the log must not grow with it).
LOGGED_EVENTS = 10
LOG_EVENT_PERIOD = 1000

# The dummy weight r_v for dummy_weight = None (settings.auto_dummy_weight,
# rc_auto_dummy_weight; measured: see ControllerSettings.dummy_weight).
DUMMY_WEIGHT_TERMINAL = 100.0  # terminal_weight > 0
DUMMY_WEIGHT_PAPER = 1.0       # terminal_weight = 0, the paper's formulation


def c_macros() -> list[str]:
    """The #define lines of these numbers for the C core's generated header."""
    return ["/* the step rules' numbers (controller/step_rules.py, where they are explained) */",
            f"#define RC_LOSS_ANGLE {LOSS_ANGLE!r} /* rad, the head-fall angle */",
            f"#define RC_LOSS_LOOKAHEAD {LOSS_LOOKAHEAD!r} /* s */",
            f"#define RC_WARM_GUARD_GROWTH {WARM_GUARD_GROWTH!r}",
            f"#define RC_WARM_GUARD_COUNT {int(WARM_GUARD_COUNT)}",
            f"#define RC_WARM_GUARD_HOLD {WARM_GUARD_HOLD!r} /* s */",
            f"#define RC_LOGGED_EVENTS {int(LOGGED_EVENTS)}",
            f"#define RC_LOG_EVENT_PERIOD {int(LOG_EVENT_PERIOD)}",
            f"#define RC_DUMMY_WEIGHT_TERMINAL {DUMMY_WEIGHT_TERMINAL!r}",
            f"#define RC_DUMMY_WEIGHT_PAPER {DUMMY_WEIGHT_PAPER!r}", ""]
