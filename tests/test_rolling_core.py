"""The C core (controller/core/c/rolling_core.c) against the oracle (tests/oracle/rolling_reference.py).

The core is generated (controller/core/codegen.py), built with gcc -Wall
-Wextra -Wpedantic -Werror into a shared library (cached by content) and
called through ctypes (controller/core/binding.py, signatures declared once).
The former Python step (ReferenceController) is the oracle: it closes the loop on the reference
plant integration of controller.closed_loop; the C core sees the same
measurements, and both must give the same u to 1e-9.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import solve_continuous_are

from controller import ControllerSettings
from controller.core.compiled import find_compiler
from controller.core.binding import CORE_SCENARIOS, core_scenarios
from controller.nslqc import solve_riccati
from fmu_src.model.snake_model import SnakeModel
from oracle.rolling_reference import ReferenceController, loss_indicator

pytestmark = pytest.mark.skipif(find_compiler() is None, reason="needs a C compiler (gcc)")

DT = 1e-3
U_TOLERANCE = 1e-9


@pytest.fixture(scope="module")
def lib(model):
    from controller.core.binding import CoreLibrary
    return CoreLibrary.build(k=model.k, n_horizon=15, kmax=5, bounded=False)


def _core(lib, settings, model):
    from controller.core.binding import CoreController
    return CoreController(lib, settings, p=model.p)


# -- closed loops: each controller on its own plant, same plant integration -------------------
#
# Each controller closes its own loop (as the native FMU does with the plant
# FMU), both on the plant interval map of controller.closed_loop, in lockstep.
# (Replaying the Python loop's measurements into the C core instead is not a
# test of the core: with the NMPC's prediction started from its own first
# input, C/GMRES at 1 ms is not contractive on measurements it does not
# drive, and a 1e-16 difference grows by e^(90 t) from ~0.8 s on in the
# terminal-cost runs; in closed loop both stay at round-off distance.)

def _scenario(name, functions):
    return core_scenarios(functions)[name]


SCENARIOS = tuple(s for s in CORE_SCENARIOS if not s.startswith("bounded"))
# |theta| beyond which the robot has fallen over: the loop then spins the robot
# around the passive joint with the input at +-fallback_input, a chaotic
# motion along which two loops at round-off distance separate (by ~1e-8 at
# 6 s, O(1) at 8 s); u is compared up to that moment and its time reported.
FALLEN = 0.5 * math.pi


def _compare(name, model, functions, lib, t_end):
    """(max|u_C - u_Python|, max(1, max|u_Python|), fallback steps, reasons seen, time compared
    up to: t_end, or when the robot had fallen over)."""
    from oracle.lockstep import lockstep
    settings, x0, events = _scenario(name, functions)
    run = lockstep(model, settings, lib, t_end, DT, x0=x0, events=events, stop_theta=FALLEN)
    assert not run["mismatch"], f"{name}: first mismatch of flags/reference at {run['mismatch'][0]}"
    if run["until"] == t_end:
        assert run["fallbacks"][0] == run["fallbacks"][1]
    # the declared loss: the same step in both (the flag is compared at every step above)
    assert run["lost_at"][0] == run["lost_at"][1], f"{name}: loss declared at {run['lost_at']} (Python, C)"
    if name == "disturbance_fall":  # the runaway: declared before the robot has fallen (|theta| > pi/2)
        assert run["lost_at"][0] is not None and run["lost_at"][0] < run["until"], run["lost_at"]
    else:
        assert run["lost_at"][0] is None, f"{name}: loss declared at {run['lost_at'][0]} s"
    return run["max_du"], max(1.0, run["max_u"]), run["fallback_steps"], run["reasons"], run["until"]


# default suite: 2 s, or just past the event (5.5 s for the disturbances, 3.5 s for the NaN)
SHORT_RUNS = {"disturbance": 5.5, "disturbance_fall": 5.5, "nan_measurement": 3.5}


@pytest.mark.parametrize("name", SCENARIOS)
def test_core_gives_the_python_controllers_u_short(name, model, functions, lib):
    worst, scale, fallbacks, reasons, until = _compare(name, model, functions, lib, SHORT_RUNS.get(name, 2.0))
    assert worst <= U_TOLERANCE * scale, f"{name}: max|u_C - u_Python| = {worst:.3g} (max|u| {scale:.3g})"
    if name == "nan_measurement":
        assert reasons == {"non-finite-state"} and fallbacks == 1
    if name == "disturbance":
        assert fallbacks >= 1 and until == 5.5  # the jump costs rejections and restarts, then recovers
    if name == "hold":
        assert {"residual", "hold"} <= reasons
    if name == "disturbance_fall":
        assert 5.0 < until < 5.5 and fallbacks > 10  # fallen over, both alike up to there


@pytest.mark.slow
@pytest.mark.parametrize("name", SCENARIOS)
def test_core_gives_the_python_controllers_u_10s(name, model, functions, lib):
    worst, scale, _, _, until = _compare(name, model, functions, lib, 10.0)
    assert worst <= U_TOLERANCE * scale, f"{name}: max|u_C - u_Python| = {worst:.3g} (max|u| {scale:.3g})"
    assert until == 10.0 or name == "disturbance_fall"


@pytest.mark.slow
def test_bounded_core_gives_the_python_controllers_u(model, functions):
    from controller.core.binding import CoreLibrary
    bounded = CoreLibrary.build(k=model.k, n_horizon=15, kmax=5, bounded=True)
    worst, scale, _, _, until = _compare("bounded", model, functions, bounded, 10.0)
    assert until == 10.0 and worst <= U_TOLERANCE * scale, (worst, scale)  # measured: 0 (same arithmetic)
    # With the terminal cost the bounded continuation is far more sensitive: the
    # round-off differences of the terminal pieces (scipy's CARE and numpy's
    # dot in Python, their C versions here; ~1e-15 relative) grow to ~2e-5 in u
    # after t ~ 4 s (measured 2.0e-5, max|u| 9.8), where the residual |F| sits
    # at ~1e2.  A limit that documents this, not the 1e-9 of the others.
    worst, scale, _, _, until = _compare("bounded_terminal", model, functions, bounded, 10.0)
    assert until == 10.0 and worst <= 1e-4 * scale, (worst, scale)


# -- NSLQC setup ------------------------------------------------------------------------------

@pytest.mark.parametrize("settings", [ControllerSettings.paper_nslqc(1e7), ControllerSettings()],
                         ids=["nslqc_fig12", "nmpc_weights"])
def test_riccati_gains_match_cvodes(settings, model, functions, lib):
    core = _core(lib, settings, model)
    resolved = settings.resolved(functions.s_h_range_values)
    py = ReferenceController(functions, settings)
    reference = solve_riccati(functions, py.schedule, resolved.Q, resolved.r, method="cvodes", use_cache=False)
    worst_cvodes = worst_python = 0.0
    for t in np.linspace(-0.5, 10.5, 1101):
        B = np.asarray(functions.linearize(py.schedule.s_h(t), functions.p)[1]).reshape(-1)
        S_c, _ = core.riccati(t)
        K_c, K_ref, K_py = B @ S_c, B @ reference.S(t), B @ py.nslqc.riccati.S(t)
        worst_cvodes = max(worst_cvodes, np.max(np.abs(K_c - K_ref)) / np.max(np.abs(K_ref)))
        worst_python = max(worst_python, np.max(np.abs(K_c - K_py)) / np.max(np.abs(K_py)))
    assert worst_cvodes < 1e-8, worst_cvodes
    assert worst_python < 1e-11, worst_python  # the same sweep in Python (only S_f differs: scipy's CARE)
    # cost of the setup, bounded memory
    assert core.grid_intervals == 5000 and core.heap_bytes < 2_000_000
    assert 0 < core.setup_time < 5.0


def test_long_schedule_gets_a_bounded_grid(model, lib):
    core = _core(lib, ControllerSettings(mode="nslqc", t_end=1000.0), model)
    assert core.grid_intervals == 20000 and core.heap_bytes < 6_000_000


@pytest.mark.parametrize("q_theta, s_h", [(1e7, 0.8459), (1e5, 0.5), (1e8, 0.36), (1.0, 0.7)])
def test_care_matches_scipy(q_theta, s_h, functions, lib):
    A, B = (np.asarray(v) for v in functions.linearize(s_h, functions.p))
    for Q, r in ((np.diag([q_theta, 1.0, 1.0, 1.0]), 1.0), (np.diag([1e5, 2e5, 5e3, 1.0]), 0.1)):
        S, iterations = lib.care(A, B, Q, r)
        ref = solve_continuous_are(A, B, Q, np.array([[r]]))
        assert iterations > 0
        assert np.max(np.abs(S - ref)) / np.max(np.abs(ref)) < 1e-12  # measured <= 1e-14
        residual = A.T @ S + S @ A - S @ B @ B.T @ S / r + Q
        assert np.max(np.abs(residual)) / np.max(np.abs(Q)) < 1e-9


def test_care_reports_an_unstabilisable_pair(lib):
    # an unstable mode the input cannot reach: no stabilising solution
    A, B = np.diag([1.0, -1.0, -2.0, -3.0]), np.array([[0.0], [1.0], [1.0], [1.0]])
    assert lib.care(A, B, np.eye(4), 1.0)[1] == -1


# -- settings ----------------------------------------------------------------------------------

BAD_SETTINGS = [("q_theta", -1.0), ("q_dpsi0", math.nan), ("r", 0.0), ("t_start", math.inf), ("t_end", -1.0),
                ("horizon", 0.0), ("alpha", -1.0), ("zeta", math.inf), ("u_max", -1.0),
                ("terminal_weight", -0.5), ("dummy_weight", 0.0), ("fallback_residual", 0.0),
                ("fallback_input", -1.0), ("fallback_hold", -1.0), ("s_h_end", 2.0), ("s_h_start", 0.1),
                ("mode", 3)]


@pytest.mark.parametrize("name, value", BAD_SETTINGS)
def test_validation_names_the_same_setting_as_python(name, value, functions, lib):
    settings = ControllerSettings().replace(**{name: value})
    with pytest.raises(ValueError) as python_error:
        settings.resolved(functions.s_h_range_values)
    c_settings = lib.settings(ControllerSettings())
    setattr(c_settings, name, int(value) if name == "mode" else value)
    failure = lib.validate(c_settings)
    assert failure is not None and failure[0] == name
    if name == "mode":  # Python also names mode 2, the alias of mode 1 with derivative "rti"
        assert "0/'nslqc' or 1/'nmpc'" in failure[1] and "2/'rti'" in str(python_error.value)
        return
    # the same text up to the number formatting of the value
    assert failure[1].split(", got")[0] == str(python_error.value).split(", got")[0]


def test_mode_2_is_the_rti_update_under_mode_1(functions, lib):
    """One name for the real-time iteration: mode 1 with derivative "rti" in Python and
    in C; mode 2 is accepted as the old spelling, and the C core itself has 0 and 1 only."""
    for alias in (2, "rti", "2"):
        settings = ControllerSettings(mode=alias)
        assert (settings.mode_id, settings.derivative) == (1, "rti")
    assert lib.settings(ControllerSettings(mode=2)).mode == 1
    c_settings = lib.settings(ControllerSettings())
    c_settings.mode = 2
    failure = lib.validate(c_settings)
    assert failure is not None and failure[0] == "mode"


@pytest.mark.parametrize("parameter, value", [("l0", -0.07), ("n_links", 3.0), ("g", math.inf),
                                              ("h_c", 0.01)])
def test_validation_of_robot_parameters_uses_the_models_constraints(parameter, value, model, functions, lib):
    index = functions.parameter_names.index(parameter)
    p = np.array(model.p, dtype=float)
    p[index] = value
    with pytest.raises(ValueError) as python_error:
        functions.with_parameters(p)
    failure = lib.validate(lib.settings(ControllerSettings(), p=p))
    assert failure is not None and failure[1].removeprefix("invalid robot parameters: ") in str(python_error.value)
    assert failure[0] in (parameter, "l0")  # k*l0 < 2*pi*r_c is reported as l0's


def test_structure_check_names_the_built_value(model, lib):
    from controller.core.binding import CoreError
    for name, value, built in (("n_horizon", 20, "15"), ("kmax", 3, "5")):
        with pytest.raises(CoreError) as failure:
            _core(lib, ControllerSettings().replace(**{name: value}), model)
        assert failure.value.name == name and f"built value {built}" in str(failure.value)
    with pytest.raises(CoreError, match="built unbounded") as failure:
        _core(lib, ControllerSettings(u_max=3.0), model)
    assert failure.value.name == "u_max"


def test_reference_is_valid_from_the_settings_alone(model, functions, lib):
    settings = ControllerSettings(t_start=1.0, t_end=6.0, s_h_end=0.8459 + 5e-4)  # within the tolerance: clamped
    py = ReferenceController(functions, settings)
    c_settings = lib.settings(settings, p=model.p)
    for t in (0.0, 1.0, 2.5, 6.0, 7.0):
        s_h, psi0_ref, rate = lib.reference(c_settings, t)
        assert s_h == pytest.approx(py.reference(t)[0], abs=1e-15)
        assert psi0_ref == pytest.approx(py.reference(t)[1], abs=1e-12)
        assert rate == pytest.approx(py.schedule.s_h_rate(t), abs=1e-15)


# -- state -------------------------------------------------------------------------------------

def test_state_copy_round_trip_continues_identically(model, functions, lib):
    settings = ControllerSettings(terminal_weight=1.0)
    a = _core(lib, settings, model)
    b = _core(lib, settings, model)
    psi0 = functions.psi0_ref(0.35)

    def x_at(t):
        return [0.02 * math.sin(3 * t), psi0 + 0.01 * math.cos(2 * t), 0.06 * math.cos(3 * t), 0.0]

    for k in range(300):
        a.step(k * DT, x_at(k * DT))
    blob = a.get_state()
    first = [a.step(k * DT, x_at(k * DT))[0] for k in range(300, 500)]
    a.set_state(blob)
    again = [a.step(k * DT, x_at(k * DT))[0] for k in range(300, 500)]
    b.set_state(blob)  # another instance continues from the copy
    other = [b.step(k * DT, x_at(k * DT))[0] for k in range(300, 500)]
    assert first == again == other
    assert a.state.steps == b.state.steps == 500
    with pytest.raises(ValueError, match="magic"):
        a.set_state(b"\0" * len(blob))


def test_two_instances_are_independent(model, functions, lib):
    settings = ControllerSettings()
    alone = _core(lib, settings, model)
    a, b = _core(lib, settings, model), _core(lib, ControllerSettings.paper_nslqc(1e7), model)
    psi0 = functions.psi0_ref(0.35)
    x = [0.01, psi0, 0.0, 0.0]
    interleaved = []
    for k in range(50):
        interleaved.append(a.step(k * DT, x)[0])
        b.step(k * DT, [0.3, psi0, 1.0, 0.0])
    assert interleaved == [alone.step(k * DT, x)[0] for k in range(50)]


def test_non_finite_measurement_and_time(model, functions, lib):
    core = _core(lib, ControllerSettings(), model)
    x = [0.01, functions.psi0_ref(0.35), 0.0, 0.0]
    u0, _ = core.step(0.0, x)
    before = core.get_state()
    u, info = core.step(DT, [math.nan, 0, 0, 0])
    assert core.status == 1 and u == u0 and info.fallback_reason == "non-finite-state"
    assert core.get_state() == before
    with pytest.raises(ValueError, match="finite"):
        core.step(math.inf, x)
    assert core.get_state() == before


# -- memory: AddressSanitizer / UBSan over create/step/copy/free cycles -------------------------

ASAN_DRIVER = r"""
#include "rolling_core.h"
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
int main(void) {
    RcSettings s; RcError err; RcState st, copy; RcStepOutput out; int cycle, k;
    double x[4];
    memset(&out, 0, sizeof out);
    for (cycle = 0; cycle < 20; ++cycle) {
        RcSolver *sv;
        rc_settings_default(&s);
        s.terminal_weight = cycle % 2;
        s.mode = cycle % 3 == 0 ? RC_NSLQC : RC_NMPC;
        sv = rc_solver_create(&s, calloc, free, &err);
        if (!sv) { printf("create failed: %s: %s\n", err.name, err.message); return 1; }
        rc_reset(sv, &st);
        x[0] = 0.02; x[1] = 0.0; x[2] = 0; x[3] = 0;
        for (k = 0; k < 300; ++k) {
            x[1] = k == 100 ? NAN : (k == 101 ? 0.0 : x[1]);
            rc_step(sv, &st, k * 1e-3, x, &out);
            x[0] += 1e-3 * x[2]; x[2] += 1e-3 * 0.2 * x[0]; x[1] += 1e-3 * x[3]; x[3] += 1e-3 * out.u;
        }
        memcpy(&copy, &st, sizeof st);
        if (rc_state_check(&copy) != RC_OK) return 2;
        rc_solver_free(sv);
    }
    rc_settings_default(&s); s.r = -1;
    if (rc_solver_create(&s, calloc, free, &err) != NULL || strcmp(err.name, "r") != 0) return 3;
    rc_settings_default(&s); s.p[3] = NAN;
    if (rc_validate(&s, &err) == RC_OK || strcmp(err.name, "l0") != 0) return 4;
    printf("ok %lld steps\n", (long long)st.steps);
    return 0;
}
"""


@pytest.mark.slow
@pytest.mark.parametrize("derivative", ["exact", "lean"])
def test_core_is_clean_under_address_sanitizer(tmp_path, derivative):
    """~90 s of gcc (exact; lean ~30 s): the generated update compiled with -fsanitize."""
    import subprocess
    from controller.core.codegen import write_controller_sources
    files = write_controller_sources(tmp_path, 5, 15, 5, False, derivative=derivative)
    (tmp_path / "driver.c").write_text(ASAN_DRIVER)
    exe = tmp_path / "driver"
    cmd = ["gcc", "-std=c99", "-O1", "-g", "-fsanitize=address,undefined", "-fno-omit-frame-pointer",
           "-fno-sanitize-recover=all", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-I", str(tmp_path),
           *map(str, files), str(tmp_path / "driver.c"), "-o", str(exe), "-lm"]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    run = subprocess.run([str(exe)], capture_output=True, text=True, env={"ASAN_OPTIONS": "detect_leaks=1"})
    assert run.returncode == 0 and "ok 299 steps" in run.stdout, run.stdout + run.stderr


# -- the lean update (the native FMU's, FMU_DERIVATIVE): geometry table built in C from the run-time p
#
# The C core's lean update is nmpc/lean.py's graph with the tabulated
# geometry as an input; rc_lean.c builds the cubic Hermite table from the
# run-time p at rc_solver_create (same nodes and formulas as
# geometry_table).  Python's RollingController(derivative=LEAN) has the
# table of model.p compiled in: same p, same u to round-off.  (The lean
# variants differ only in the generated graph; the FMU's one is tested, and
# the same library serves tests/test_native_controller_fmu.py from the cache.)
from controller.fmu.native_build import FMU_DERIVATIVE as LEAN  # noqa: E402
from controller.rolling import is_warm  # noqa: E402

# A warm defect correction (lean-fw*, the FMU's lean-fwc4) carries the two
# tables' 1e-15 difference across updates instead of solving afresh: measured
# 2.0e-7 relative over 10 s in the disturbance scenario (two restarts), 1e-11
# or less in the nominal ones; lean-fdh (no warm direction) 9.1e-11.
LEAN_U_TOLERANCE = 1e-6 if is_warm(LEAN) else U_TOLERANCE


@pytest.fixture(scope="module")
def lean_lib(model):
    from controller.core.binding import CoreLibrary
    return CoreLibrary.build(k=model.k, n_horizon=15, kmax=5, bounded=False, derivative=LEAN)


def test_lean_core_table_matches_the_exact_geometry(model, functions, lean_lib):
    import casadi as ca
    from controller.nmpc.lean import _geometry_samples, geometry_table
    core = _core(lean_lib, ControllerSettings(derivative=LEAN), model)
    lo, hi = functions.s_h_range_values
    s = lo + (hi - lo) * (np.arange(4000) + 0.37) / 4000
    c_table = core.geometry_table(s)
    exact = _geometry_samples(functions, s)
    python_table = np.asarray(geometry_table(functions)[0].map(s.size)(ca.DM(s).T))
    ng = functions.n_geometry
    error = np.abs(c_table - exact)
    # measured over 20000 points: G 8.0e-9, dG/ds_h 2.5e-5 absolute (README)
    assert error[:ng].max() < 2e-8 and error[ng:].max() < 1e-4, (error[:ng].max(), error[ng:].max())
    assert error[functions.g_psi0_ref].max() < 2e-8
    # the same table as Python's to round-off (measured 1.3e-15 / 1.0e-12)
    assert np.abs(c_table - python_table)[:ng].max() < 1e-13
    assert np.abs(c_table - python_table)[ng:].max() < 1e-10
    assert core.table_cells == 503 and 0 < core.table_build_time < 0.5
    assert core.heap_bytes < 2_000_000  # Riccati grid + ~285 kB of table


LEAN_RUNS = {"nmpc_fig13": 2.0, "terminal_weight_1": 2.0, "disturbance": 5.5}


@pytest.mark.parametrize("name", sorted(LEAN_RUNS))
def test_lean_core_gives_the_python_lean_controllers_u(name, model, functions, lean_lib):
    settings, x0, events = _scenario(name, functions)
    from oracle.lockstep import lockstep
    run = lockstep(model, settings.replace(derivative=LEAN), lean_lib, LEAN_RUNS[name], DT, x0=x0,
                   events=events, stop_theta=FALLEN)
    assert not run["mismatch"], f"{name}: first mismatch at {run['mismatch'][0]}"
    assert run["until"] == LEAN_RUNS[name] and run["fallbacks"][0] == run["fallbacks"][1]
    # measured over 10 s, lean-fdh: 2.3e-12 relative (nmpc_fig13), 1.9e-12
    # (terminal_weight_1), 9.1e-11 (disturbance, |u| up to 100); lean-fwc4: 2.0e-7
    # (disturbance), as LEAN_U_TOLERANCE says
    assert run["max_du"] <= LEAN_U_TOLERANCE * max(1.0, run["max_u"]), run["max_du"]
    if name == "disturbance":
        assert run["fallback_steps"] >= 1


def test_lean_core_takes_other_robot_parameters_at_run_time(lean_lib):
    """The same library with another p: its table is rebuilt from that p
    (Python's lean update is compiled for the other robot)."""
    from oracle.lockstep import lockstep
    other = SnakeModel(m0=0.2, h_c=0.27)  # another mass and gait (s_h interval, kinks)
    run = lockstep(other, ControllerSettings(derivative=LEAN), lean_lib, 1.0, DT)
    assert not run["mismatch"] and run["until"] == 1.0
    assert run["max_du"] <= LEAN_U_TOLERANCE * max(1.0, run["max_u"]), run["max_du"]
    default = lockstep(SnakeModel(), ControllerSettings(derivative=LEAN), lean_lib, 1.0, DT)
    assert abs(default["max_u"] - run["max_u"]) > 1e-3  # the parameters do change the loop


def test_loss_rule_is_the_same_in_c_and_python(model, functions, lib):
    """The C rule (rc_loss_indicator, RC_LOSS_ANGLE generated from step_rules) against
    the oracle's, checked through the declaration, and the flag is latched until reset
    or start, also across a state copy."""
    from controller.core.binding import CoreController
    from controller.step_rules import LOSS_ANGLE
    core = CoreController(lib, ControllerSettings(), p=functions.p)
    rng = np.random.default_rng(3)
    for x in rng.normal(scale=[1.0, 1.0, 10.0, 1.0], size=(200, 4)):
        assert core.loss_indicator(x) == loss_indicator(x)
    # the same auto rule for the dummy weight (the FMUs have no dummy_weight parameter)
    from controller.settings import auto_dummy_weight
    for weight in (0.0, 1e-9, 0.5, 1.0, 10.0):
        assert lib.lib.rc_auto_dummy_weight(weight) == auto_dummy_weight(weight)
        assert ControllerSettings(terminal_weight=weight).resolved(functions.s_h_range_values).dummy_weight \
            == auto_dummy_weight(weight)
    assert ControllerSettings.paper_nmpc().resolved(functions.s_h_range_values).dummy_weight == 1.0
    assert ControllerSettings().resolved(functions.s_h_range_values).dummy_weight == 100.0
    py = ReferenceController(functions, ControllerSettings())
    psi = functions.psi0_ref(ControllerSettings().s_h_start)
    below = np.array([LOSS_ANGLE - 0.1, psi, 0.999, 0.0])     # indicator just below pi/2
    above = np.array([LOSS_ANGLE - 0.1, psi, 1.001, 0.0])     # just above: moving out fast enough
    for ctrl in (core, py):
        ctrl.step(0.0, np.array([0.0, psi, 0.0, 0.0]))
        assert not ctrl.step(0.001, below)[1].control_lost
        assert ctrl.step(0.002, above)[1].control_lost and ctrl.control_lost_at == 0.002
        assert ctrl.step(0.003, np.array([0.0, psi, 0.0, 0.0]))[1].control_lost  # latched
        assert ctrl.step(0.004, np.array([math.nan, psi, 0.0, 0.0]))[1].control_lost  # discarded sample too
        saved = ctrl.get_state()
        ctrl.start(0.005, np.array([0.0, psi, 0.0, 0.0]))
        assert not ctrl.control_lost and not ctrl.step(0.006, np.array([0.0, psi, 0.0, 0.0]))[1].control_lost
        ctrl.set_state(saved)
        assert ctrl.control_lost and ctrl.control_lost_at == 0.002
        ctrl.reset()
        assert not ctrl.control_lost
    # NSLQC declares it by the same rule; a first step beyond it is declared too
    nslqc = CoreController(lib, ControllerSettings.paper_nslqc(1e7), p=functions.p)
    for ctrl in (nslqc, ReferenceController(functions, ControllerSettings.paper_nslqc(1e7)),
                 CoreController(lib, ControllerSettings(), p=functions.p)):
        assert ctrl.step(0.0, np.array([-LOSS_ANGLE, psi, 0.0, 0.0]))[1].control_lost


def test_lean_core_at_n20_with_terminal_cost_starts_like_python(model):
    """N = 20 with the terminal cost (ControllerSettings()'s terminal_weight 1):
    at the zero-horizon start the Gauss-Newton F_U is 2 r I and the GMRES
    right-hand side equal at every stage, so the second Arnoldi vector is
    round-off.  Kept and normalised (before gmres' relative breakdown test),
    it gave U-dot = 1.8e47 in C (the table 1e-15 from Python's) against 346
    in Python: a non-finite update at t = 1 ms, one C fallback, the loops
    0.5 rad/s2 apart."""
    from controller.core.binding import CoreLibrary
    from oracle.lockstep import lockstep
    library = CoreLibrary.build(k=model.k, n_horizon=20, kmax=5, bounded=False, derivative=LEAN)
    settings = ControllerSettings(derivative=LEAN, n_horizon=20)
    assert settings.terminal_weight == 1.0
    run = lockstep(model, settings, library, 1.0, DT, stop_theta=FALLEN)
    assert not run["mismatch"], f"first mismatch at {run['mismatch'][0]}"
    assert run["until"] == 1.0 and run["fallbacks"] == (0, 0) and run["fallback_steps"] == 0
    # measured: 5.5e-12 relative over 1 s
    assert run["max_du"] <= LEAN_U_TOLERANCE * max(1.0, run["max_u"]), run["max_du"]


# -- the facade ----------------------------------------------------------------------------------

def test_facade_adds_no_rule_of_its_own(model, functions, lib, caplog):
    """RollingController is the C core: on a loop with rejections, holds, a discarded
    sample, a backwards step and the declared loss it gives the CoreController's u,
    flags and state bit for bit (its own library, compiled from the same sources), and
    logs each event once through the core's throttle."""
    import warnings

    from controller import RollingController
    settings = ControllerSettings(terminal_weight=1.0, fallback_residual=50.0, fallback_hold=0.02)
    facade = RollingController(functions, settings)
    core = _core(lib, settings, model)
    psi = functions.psi0_ref(ControllerSettings().s_h_start)
    samples = [(0.001 * k, np.array([0.02 * math.sin(0.01 * k), psi + 0.01, 0.1, 0.0])) for k in range(400)]
    samples[150] = (samples[150][0], np.array([math.nan, psi, 0.0, 0.0]))   # discarded
    samples[200] = (0.1, samples[200][1])                                   # backwards in time
    samples[300] = (samples[300][0], np.array([1.5, psi, 1.0, 0.0]))        # beyond the loss rule
    with caplog.at_level("INFO", logger="controller.rolling"), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for t, x in samples:
            u_f, info_f = facade.step(t, x)
            u_c, info_c = core.step(t, x)
            assert u_f == u_c and info_f._replace(solve_time=0.0) == info_c._replace(solve_time=0.0), t
    assert facade.core.get_state() == core.get_state()  # the RcState bytes
    assert facade.fallback_count == core.fallback_count > 3
    assert sum("rejected" in r.message for r in caplog.records) == min(facade.fallback_count, 10)
    assert sum("control lost" in r.message for r in caplog.records) == 1
    assert any("backwards" in str(w.message) for w in caught)
    state = facade.get_state()
    assert state["lost_at"] == 0.3 and state["t_last"] == samples[-1][0] and len(state["U"]) == 15
