"""The C core and the oracle (the former Python step) in lockstep, each closing its own loop.

    run = lockstep(model, settings, CoreLibrary.build(...), t_end)   # max_du, mismatch, ...

Used by tests/test_rolling_core.py, the RTI and warm-guard tests and
`python -m controller.bench --core`.
"""
from __future__ import annotations

import numpy as np

from controller.closed_loop import _plant, equilibrium_state
from controller.model_functions import ModelFunctions
from controller.core.binding import CoreController, CoreLibrary
from controller.updates import same_update

from .rolling_reference import ReferenceController

__all__ = ["lockstep"]


def lockstep(model, settings: ControllerSettings, library: CoreLibrary, t_end: float, dt: float = 1e-3,
             x0=None, events=None, stop_theta: float = 0.5 * np.pi) -> dict:
    """The C core (CoreController) and the oracle (ReferenceController), each closing its own loop on the
    reference plant integration of controller.closed_loop, in lockstep.

    events: {step index: x -> measured x}; a finite result also resets that
    loop's plant state (a disturbance), a non-finite one is only measured.
    Stops early once the Python loop's |theta| > stop_theta (fallen over: from
    there the spinning robot's loop is chaotic and two loops at round-off
    distance separate).  Returns max_du, max_u, the time compared up to, the
    fallback steps and reasons of both, the warm guard's events of both
    (warm_events), and per-step CPU times (s).  A step whose flags (fallback,
    reason, control_lost, warm_guard) or reference differ is in "mismatch"."""

    functions = ModelFunctions.from_model(model)
    events = events or {}
    if not (same_update(settings.derivative, library.derivative)  # a name and its earlier code alike
            or (settings.derivative == "difference" and library.derivative == "exact")):
        raise ValueError(f"settings.derivative {settings.derivative!r} but the core was built with "
                         f"{library.derivative!r}")
    py = ReferenceController(functions, settings)
    core = CoreController(library, settings, p=functions.p)
    plant = _plant(functions, py.schedule, dt, 2.5e-4, "continuous", {})
    n = int(round(t_end / dt))
    x_py = (equilibrium_state(functions, py.schedule.s_h(0.0)) if x0 is None
            else np.array(x0, dtype=float).reshape(4))
    x_c = x_py.copy()
    out = {"max_du": 0.0, "max_u": 0.0, "until": t_end, "mismatch": [], "reasons": set(),
           "fallback_steps": 0, "c_cpu": [], "py_cpu": [], "core": core, "python": py}
    for k in range(n + 1):
        t = k * dt
        seen_py, seen_c = x_py, x_c
        if k in events:
            seen_py, seen_c = events[k](x_py), events[k](x_c)
            if np.all(np.isfinite(seen_py)):
                x_py, x_c = seen_py, seen_c
        u_py, info_py = py.step(t, seen_py)
        u_c, info_c = core.step(t, seen_c)
        out["max_du"] = max(out["max_du"], abs(u_c - u_py))
        out["max_u"] = max(out["max_u"], abs(u_py))
        out["c_cpu"].append(info_c.solve_time)
        out["py_cpu"].append(info_py.solve_time)
        if (info_c.fallback, info_c.fallback_reason, info_c.control_lost, info_c.warm_guard) != \
                (info_py.fallback, info_py.fallback_reason, info_py.control_lost, info_py.warm_guard) \
                or abs(info_c.s_h - info_py.s_h) > 1e-12 or abs(info_c.psi0_ref - info_py.psi0_ref) > 1e-9:
            out["mismatch"].append((t, info_py, info_c))
        out["fallback_steps"] += info_py.fallback
        if info_py.fallback_reason:
            out["reasons"].add(info_py.fallback_reason)
        if abs(x_py[0]) > stop_theta:
            out["until"] = t
            break
        if k < n:
            x_py = plant(x_py, u_py, t)[0].copy()
            x_c = plant(x_c, u_c, t)[0].copy()
    out["fallbacks"] = (py.fallback_count, core.fallback_count)
    out["lost_at"] = (py.control_lost_at, core.control_lost_at)
    out["warm_events"] = (py.warm_guard_events, core.warm_guard_events)
    return out
