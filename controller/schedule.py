"""Gait schedule s_h(t) and the NMPC horizon T(t), numeric and symbolic.

s_h(t) is linear from s_h_start at t_start to s_h_end at t_end and held
constant outside.  Derivatives are right derivatives (at t_start the rate is
the slope, at t_end it is 0), matching a zero-order-hold controller that
looks forward in time.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["GaitSchedule", "horizon_length", "horizon_rate",
           "symbolic_s_h", "symbolic_s_h_rate", "symbolic_horizon"]


@dataclass(frozen=True)
class GaitSchedule:
    t_start: float
    t_end: float
    s_h_start: float
    s_h_end: float

    @classmethod
    def from_settings(cls, settings) -> "GaitSchedule":
        return cls(float(settings.t_start), float(settings.t_end),
                   float(settings.s_h_start), float(settings.s_h_end))

    @property
    def slope(self) -> float:
        return (self.s_h_end - self.s_h_start) / (self.t_end - self.t_start)

    def s_h(self, t: float) -> float:
        frac = min(max((t - self.t_start) / (self.t_end - self.t_start), 0.0), 1.0)
        return self.s_h_start + (self.s_h_end - self.s_h_start) * frac

    def s_h_rate(self, t: float) -> float:
        return self.slope if self.t_start <= t < self.t_end else 0.0


def horizon_length(t, t_start, horizon, alpha):
    """T(t) = T_f (1 - exp(-alpha (t - t_start))), 0 before t_start."""
    return horizon * -math.expm1(-alpha * max(t - t_start, 0.0))


def horizon_rate(t, t_start, horizon, alpha):
    return horizon * alpha * math.exp(-alpha * (t - t_start)) if t >= t_start else 0.0


# -- symbolic versions (CasADi SX or MX arguments) ------------------------------

def symbolic_s_h(t, t_start, t_end, s_start, s_end):
    import casadi as ca
    frac = ca.fmin(ca.fmax((t - t_start) / (t_end - t_start), 0), 1)
    return s_start + (s_end - s_start) * frac


def symbolic_s_h_rate(t, t_start, t_end, s_start, s_end):
    import casadi as ca
    inside = ca.logic_and(t >= t_start, t < t_end)
    return ca.if_else(inside, (s_end - s_start) / (t_end - t_start), 0)


def symbolic_horizon(t, t_start, horizon, alpha):
    """(T(t), dT/dt) symbolically."""
    import casadi as ca
    elapsed = ca.fmax(t - t_start, 0)
    decay = ca.exp(-alpha * elapsed)
    started = t >= t_start
    return horizon * (1 - decay), ca.if_else(started, horizon * alpha * decay, 0)
