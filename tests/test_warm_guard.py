"""The warm guard of the "-warm" lean updates (derivative "lean-fw"; controller/rolling.py
WARM_GUARD_*, controller/core/c/rolling_core.c RC_WARM_GUARD_*).

lean-fw's update is a defect correction carried across updates; it diverges
after a large disturbance.  One generated graph has both corrections, switched
by omega = params["warm_weight"] (1: the defect correction, 0: lean-fd's plain
Gauss-Newton GMRES), and the step logic sets omega = 0 for WARM_GUARD_HOLD once
|Udot_k - Udot_(k-1)| grew WARM_GUARD_COUNT updates in a row.  Checked here:
omega = 0 is lean-fd's update (bit for bit in closed loop); the graphs of the
other updates do not read the slot; the guard stays off in the nominal loops
and fires after theta := 0.3 rad at 5 s, at the same step in C and Python; its
state survives get/set state and is cleared by start and reset.
"""
from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from controller import ControllerSettings, RollingController
from controller.closed_loop import simulate
from controller.core.compiled import find_compiler
from controller.rolling import WARM_GUARD_COUNT, WARM_GUARD_GROWTH, WARM_GUARD_HOLD, is_warm, update_builder
from controller.settings import RUNTIME_PARAMETER_NAMES

WARM = "lean-fw"
DT = 1e-3
# theta := DISTURBANCE at step DISTURBANCE_STEP (5 s): the guard fires (measured at
# 5.105 s with ControllerSettings(), N = 15, 1 ms) and the loop recovers
DISTURBANCE, DISTURBANCE_STEP = 0.3, 5000

needs_gcc = pytest.mark.skipif(find_compiler() is None, reason="needs a C compiler (gcc)")


@pytest.fixture(scope="module")
def warm_lib(model):
    from controller.core.binding import CoreLibrary
    return CoreLibrary.build(k=model.k, n_horizon=15, kmax=5, bounded=False, derivative=WARM)


def _disturb(x):
    return np.array([DISTURBANCE, *x[1:]])


def test_only_warm_updates_read_the_warm_weight(functions):
    """The slot is structurally absent from the exact update and the non-warm
    lean ones (their graphs compute what they did before the slot existed),
    present in lean-fw's."""
    slot = RUNTIME_PARAMETER_NAMES.index("warm_weight")
    for derivative in ("exact", "lean", "lean-fd", "lean-fdh", WARM, "lean-fwc3", "lean-fwi2"):
        settings = ControllerSettings(n_horizon=4, derivative=derivative).resolved(functions.s_h_range_values)
        update = update_builder(functions, settings).update_function()
        params = update.index_in("params")
        read = set()
        for out in range(update.n_out()):
            read |= set(update.sparsity_jac(params, out).get_col())
        assert (slot in read) == is_warm(derivative), derivative
        assert RUNTIME_PARAMETER_NAMES.index("zeta") in read  # the check can see a slot that is read


def test_omega_zero_is_lean_fd(functions):
    """lean-fw held at omega = 0 (its state's warm_until far ahead) gives
    lean-fd's closed loop bit for bit; at omega = 1 it does not."""
    settings = ControllerSettings()
    x0 = np.array([0.05, functions.psi0_ref(0.35) - 0.03, 0.0, 0.0])
    plain = RollingController(functions, settings.replace(derivative="lean-fd"))
    held = RollingController(functions, settings.replace(derivative=WARM))
    free = RollingController(functions, settings.replace(derivative=WARM))
    for ctrl in (plain, held, free):
        ctrl.start(0.0, x0)
    state = held.get_state()
    state["warm_until"] = 1e9
    held.set_state(state)
    runs = [simulate(functions, controller=c, dt=1e-2, x0=x0, t_end=2.0) for c in (plain, held, free)]
    assert np.array_equal(runs[0].u, runs[1].u)  # measured: identical
    assert np.max(np.abs(runs[0].u - runs[2].u)) > 1e-3  # measured 0.38: omega does switch
    assert held.warm_guard_events == 0 and free.warm_guard_events == 0


@pytest.mark.parametrize("case", ["fig13 paper N=20 1 ms", "defaults N=15 10 ms", "defaults paper N=15 10 ms"])
def test_guard_stays_off_in_the_nominal_loops(case, functions):
    """Measured (controller/README.md): at most 2 updates in a row grow by 1.5x
    in these loops, so the guard (WARM_GUARD_COUNT = 4) never fires and
    lean-fw's figures are the defect correction's."""
    settings, dt = {"fig13 paper N=20 1 ms": (ControllerSettings.paper_nmpc(n_horizon=20), 1e-3),
                    "defaults N=15 10 ms": (ControllerSettings(), 1e-2),
                    "defaults paper N=15 10 ms": (ControllerSettings.paper_nmpc(), 1e-2)}[case]
    ctrl = RollingController(functions, settings.replace(derivative=WARM))
    guarded = []
    step = ctrl.step

    def watched(t, x):
        u, info = step(t, x)
        guarded.append(info.warm_guard)
        return u, info

    ctrl.step = watched
    result = simulate(functions, controller=ctrl, dt=dt)
    assert ctrl.warm_guard_events == 0 and not any(guarded) and ctrl.fallback_count == 0
    assert len(guarded) == result.t.size and result.max_abs_theta() < 0.06


@needs_gcc
def test_guard_rule_is_the_same_in_c_and_python(warm_lib):
    assert warm_lib.warm_guard_rule() == (WARM_GUARD_GROWTH, WARM_GUARD_COUNT, WARM_GUARD_HOLD)


@needs_gcc
def test_guard_fires_after_a_disturbance_in_c_and_python_alike(model, functions, warm_lib):
    """theta := 0.3 rad at 5 s (ControllerSettings(), N = 15, 1 ms): the defect
    correction diverges ~0.1 s later; the guard switches to omega = 0 at the
    same step in both (flags compared at every step), holds it 1 s, and the
    loop recovers.  u: the diverging updates before the guard amplify the
    1e-15 difference of the C and Python geometry tables (divided by the
    difference step, ~1e-9 at |Udot| ~ 1e4): measured max|u_C - u_Python| =
    0.10 (|u| up to 100) at the firing step, 2e-7 at 6.5 s."""
    from oracle.lockstep import lockstep
    logging.getLogger("controller.rolling").setLevel(logging.ERROR)  # the jump's rejections
    t_end = 6.5
    run = lockstep(model, ControllerSettings(derivative=WARM), warm_lib, t_end, DT,
                   events={DISTURBANCE_STEP: _disturb})
    assert not run["mismatch"], f"first mismatch of flags at {run['mismatch'][0]}"
    assert run["warm_events"] == (1, 1)
    assert run["until"] == t_end and run["fallbacks"][0] == run["fallbacks"][1] >= 1
    assert run["lost_at"] == (None, None)
    assert run["max_du"] <= 5e-3 * max(1.0, run["max_u"]), run["max_du"]
    py, core = run["python"], run["core"]
    # the hold ended (5.105 + 1 s) and omega is 1 again in both
    assert py.warm_guard_until is not None and 6.0 < py.warm_guard_until < t_end
    assert core.state.warm_until == py.warm_guard_until
    x = np.array([0.0, functions.psi0_ref(py.reference(t_end)[0]), 0.0, 0.0])
    u_py, info_py = py.step(t_end + DT, x)
    u_c, info_c = core.step(t_end + DT, x)
    assert not info_py.warm_guard and not info_c.warm_guard
    assert abs(u_py - u_c) < 1e-5  # measured ~2e-7: back at round-off distance after the hold


def _until_guarded(ctrl, functions, t_end=5.2):
    """Run ctrl in its own loop (theta := 0.3 rad at 5 s) to t_end; returns the
    plant state there.  The guard is holding omega = 0 at the end."""
    from controller.closed_loop import _plant, equilibrium_state
    from controller.schedule import GaitSchedule
    schedule = GaitSchedule.from_settings(ControllerSettings().resolved(functions.s_h_range_values))
    plant = _plant(functions, schedule, DT, 2.5e-4, "continuous", {})
    x = equilibrium_state(functions, 0.35)
    for k in range(int(round(t_end / DT))):
        if k == DISTURBANCE_STEP:
            x = _disturb(x)
        u, _ = ctrl.step(k * DT, x)
        x = np.asarray(plant(x, u, k * DT)[0]).reshape(4).copy()
    return x, int(round(t_end / DT))


@needs_gcc
def test_guard_state_is_saved_restored_and_cleared(functions, warm_lib, model):
    """With the guard active: a saved state continues identically (Python
    dict, C RcState bytes: what the FMU's get/set/serialise FMU state copy);
    start() and reset() clear the hold."""
    from controller.core.binding import CoreController
    logging.getLogger("controller.rolling").setLevel(logging.ERROR)
    py = RollingController(functions, ControllerSettings(derivative=WARM))
    core = CoreController(warm_lib, ControllerSettings(derivative=WARM), p=model.p)
    for ctrl in (py, core):
        x, k0 = _until_guarded(ctrl, functions)
        assert ctrl.warm_guard_events == 1
        saved = ctrl.get_state()
        if ctrl is py:
            assert saved["warm_until"] is not None and saved["warm_until"] > k0 * DT
        else:
            assert ctrl.state.warm_until > k0 * DT
        xs = [x + np.array([0.001 * math.sin(j), 0.0, 0.0, 0.0]) for j in range(50)]
        first = [ctrl.step((k0 + j) * DT, xj) for j, xj in enumerate(xs)]
        assert all(info.warm_guard for _, info in first)
        ctrl.set_state(saved)
        again = [ctrl.step((k0 + j) * DT, xj) for j, xj in enumerate(xs)]
        assert [u for u, _ in first] == [u for u, _ in again]
        ctrl.set_state(saved)
        ctrl.start(k0 * DT, x)  # a new start: omega = 1 at once, events kept
        assert not ctrl.step((k0 + 1) * DT, x)[1].warm_guard and ctrl.warm_guard_events == 1
        ctrl.set_state(saved)
        ctrl.reset()
        assert ctrl.warm_guard_events == 0


@pytest.mark.slow
@pytest.mark.parametrize("weight, largest", [(1.0, 0.41), (0.0, 0.23)])
def test_guarded_lean_fw_recovers_as_far_as_lean_fd(weight, largest, model):
    """The recovery search of `python -m controller.bench --recovery ... --derivative
    lean-fw` (Fig. 13 loop, N = 20, 1 ms, theta := value at 5 s): measured 0.41 /
    0.23 rad with the guard, as lean-fd and exact; 0.29 / 0.16 without it."""
    from controller.bench import REFERENCE, largest_recovered_disturbance
    settings = ControllerSettings(derivative=WARM, terminal_weight=weight).replace(**REFERENCE)
    found = largest_recovered_disturbance(model, settings)
    assert found["largest"] >= largest, found["largest"]
    assert any(r["warm_guard_events"] for r in found["runs"] if r["recovered"])
