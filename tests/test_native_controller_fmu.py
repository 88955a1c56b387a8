"""RollingControllerNative.fmu: the C controller FMU on the shared strict wrapper.

Agreement with the former Python step (tests/oracle/rolling_reference.py, the oracle) in the
six scenarios of issue 9, FMU state, reset, independence of instances, memory,
the bad-input rules, and the C driver under valgrind and ASan.
"""
from __future__ import annotations

import ctypes
import math
import subprocess
from pathlib import Path

import numpy as np
import pytest

import c_driver_support
import system_deps
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Model, FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE, fmi2Discard,
                       fmi2LastSuccessfulTime)

from controller.closed_loop import _plant, equilibrium_state
from controller.rolling import is_warm
from controller.fmu.variables import SETTINGS
from controller.fmu.native_build import FMU_DERIVATIVE, MODEL_IDENTIFIER, build_native_controller_fmu
from oracle.rolling_reference import ReferenceController  # the former Python step: an independent oracle
from controller.settings import ControllerSettings
from instance_support import DriverInstance, expect_error, freed_after_test

STATE_NAMES = ("theta", "psi0", "dtheta", "dpsi0")
DT = 1e-3


@pytest.fixture(scope="session")
def fmu_path(tmp_path_factory):
    return build_native_controller_fmu(tmp_path_factory.mktemp("native_controller"))


@pytest.fixture(scope="session")
def unzipdir(fmu_path, tmp_path_factory):
    return Path(extract(fmu_path, tmp_path_factory.mktemp("native_controller_unzipped")))


@pytest.fixture(scope="session")
def md(unzipdir):
    return read_model_description(unzipdir)


class Instance(DriverInstance):
    """The native controller through the project's FMU driver (tests/instance_support.py); values by name."""

    def __init__(self, unzipdir, md, name="controller", logging_on=True, kind="CoSimulation"):
        super().__init__(unzipdir, md, "controller", kind, name, logging_on)
        self.type = {v.name: v.type for v in md.modelVariables}

    def set(self, **values):
        for name, value in values.items():
            if self.type[name] == "Integer":
                self.fmu.setInteger([self.vr[name]], [int(value)])
            else:
                self.fmu.setReal([self.vr[name]], [float(value)])

    def get(self, *names):
        return [self.fmu.getInteger([self.vr[n]])[0] if self.type[n] == "Integer"
                else self.fmu.getReal([self.vr[n]])[0] for n in names]

    def step(self, t, x, h=DT) -> int:
        """Measurement x at t, fmi2DoStep(t, h); returns the status (OK, Warning or Discard)."""
        self.fmu.setReal([self.vr[n] for n in STATE_NAMES], [float(v) for v in x])
        try:
            return int(self.fmu.fmi2DoStep(self.fmu.component, t, h, 1))
        except FMICallException as error:
            if error.status != fmi2Discard:
                raise
            return fmi2Discard


@pytest.fixture
def instance(unzipdir, md):
    yield from freed_after_test(lambda name="controller", logging_on=True: Instance(unzipdir, md, name, logging_on))


def fmu_parameters(settings: ControllerSettings) -> dict:
    """The FMU parameters of resolved Python settings."""
    return {name: (settings.mode_id if name == "mode" else getattr(settings, name)) for name in SETTINGS}


# ---------------------------------------------------------------------------
# the same u as the Python RollingController
# ---------------------------------------------------------------------------

def closed_loop(inst, functions, settings, t_end, x0=None, disturbance=None, nan_at=None):
    """The Python controller closes the loop on the reference plant (RK4,
    controller/closed_loop.py); the native FMU gets the same measurement at
    every sample (a replay: for comparing the FMU with the C core, which must
    agree bit for bit on the same inputs). Returns (t, u_python, u_native,
    statuses, x, python)."""
    python = ReferenceController(functions, settings.replace(derivative=FMU_DERIVATIVE))  # the FMU's update
    settings = python.settings  # resolved (schedule ends filled in)
    inst.initialize(start_time=settings.t_start, **fmu_parameters(settings))
    plant = _plant(functions, python.schedule, DT, 2.5e-4, "continuous", {})
    n = int(round((t_end - settings.t_start) / DT))
    x = equilibrium_state(functions, python.schedule.s_h(settings.t_start)) if x0 is None else np.array(x0, float)
    t_out, u_py, u_native, statuses, xs = [], [], [], [], []
    for k in range(n + 1):
        t = settings.t_start + k * DT
        if disturbance is not None and abs(t - disturbance[0]) < DT / 2:
            x = x.copy()
            x[0] = disturbance[1]
        measured = x.copy()
        if nan_at is not None and abs(t - nan_at) < DT / 2:
            measured[0] = math.nan
        u, _ = python.step(t, measured)
        statuses.append(inst.step(t, measured))
        u_native.append(inst.get("u")[0])
        u_py.append(u)
        t_out.append(t)
        xs.append(x.copy())
        x = np.asarray(plant(x, u, t)[0]).reshape(4).copy()
    return np.array(t_out), np.array(u_py), np.array(u_native), np.array(statuses), np.array(xs), python


# The scenarios of issue 9 as the C core's tests define them
# (controller.core.binding.core_scenarios): settings, start, events by step.
FMU_SCENARIOS = ("nslqc_fig12", "nmpc_fig13", "perturbed_start", "disturbance", "disturbance_fall",
                 "nan_measurement", "terminal_weight_1")
FALLEN = 0.5 * math.pi  # |theta| beyond which the robot has fallen over (compared up to there)
U_TOLERANCE = 1e-9      # relative to max(1, max|u|)
# A warm defect correction (lean-fw*, the default lean-fwc4) carries the C and
# Python tables' 1e-15 difference across updates: measured 2.0e-7 relative in
# the disturbance scenario (tests/test_rolling_core.py, LEAN_U_TOLERANCE).
U_TOLERANCE_WARM = 1e-6


def u_tolerance(derivative: str) -> float:
    return U_TOLERANCE_WARM if is_warm(derivative) else U_TOLERANCE


def lockstep(inst, functions, settings, t_end, x0=None, events=None, derivative=FMU_DERIVATIVE,
             diverge_tolerance=None):
    """The Python RollingController and the native FMU, each closing its own
    loop on the reference plant integration (controller/closed_loop.py), in
    lockstep. (Replaying one loop's measurements into the other controller
    is no test: C/GMRES at 1 ms is not contractive on measurements it does not
    drive, tests/test_rolling_core.py.) events: {step: x -> measured x}; a
    finite result also sets the plant state (a disturbance).  The Python
    controller runs the FMU's update (FMU_DERIVATIVE, the default build's).
    diverge_tolerance (relative to max(1, max|u|)): comparing u stops at
    the first step that differs by more (run["diverged_at"]); both loops step
    on to the fall, recording when each one's warm guard fired (the FMU logs
    it) and each declared the loss: run["guard_at"], run["lost_at"] =
    [Python, FMU].  For a warm update after a large disturbance (measured in
    disturbance_fall, lean-fwc4): from ~5.085 s its defect correction is
    unstable and amplifies the two builds' round-off about 3x per update
    (1e-6 at 5.09 s, 1.6 at 5.116 s) while the guard's signal still decays."""
    events = events or {}
    python = ReferenceController(functions, settings.replace(derivative=derivative))
    inst.initialize(start_time=0.0, **fmu_parameters(python.settings))
    plant = _plant(functions, python.schedule, DT, 2.5e-4, "continuous", {})
    x_py = equilibrium_state(functions, python.schedule.s_h(0.0)) if x0 is None else np.array(x0, float)
    x_fmu = x_py.copy()
    run = {"max_du": 0.0, "max_u": 0.0, "until": t_end, "statuses": [], "u": [], "python": python,
           "diverged_at": None, "guard_at": [None, None], "lost_at": [None, None]}
    for k in range(int(round(t_end / DT)) + 1):
        t = k * DT
        seen_py, seen_fmu = x_py, x_fmu
        if k in events:
            seen_py, seen_fmu = events[k](x_py), events[k](x_fmu)
            if np.all(np.isfinite(seen_py)):
                x_py, x_fmu = seen_py, seen_fmu
        logged = len(inst.messages)
        u_py, _ = python.step(t, seen_py)
        run["statuses"].append(inst.step(t, seen_fmu))
        u_fmu = inst.get("u")[0]
        run["u"].append(u_fmu)
        fmu_guard = any("warm guard" in text for _, _, text in inst.messages[logged:])
        for key, flags in (("guard_at", (python.warm_guard_events > 0, fmu_guard)),
                           ("lost_at", (python.control_lost, inst.get("control_lost")[0] == 1))):
            for side, flag in enumerate(flags):
                if flag and run[key][side] is None:
                    run[key][side] = t
        if run["diverged_at"] is None:
            du = abs(u_fmu - u_py)
            if diverge_tolerance is not None and du > diverge_tolerance * max(1.0, run["max_u"], abs(u_py)):
                run["diverged_at"] = t  # compared up to the step before
            else:
                run["max_du"] = max(run["max_du"], du)
                run["max_u"] = max(run["max_u"], abs(u_py))
        if abs(x_py[0]) > FALLEN:
            run["until"] = t
            break
        x_py = np.asarray(plant(x_py, u_py, t)[0]).reshape(4).copy()
        x_fmu = np.asarray(plant(x_fmu, u_fmu, t)[0]).reshape(4).copy()
    return run


def _check_same_u_as_python(instance, functions, name, t_end):
    from controller.core.binding import core_scenarios
    settings, x0, events = core_scenarios(functions)[name]
    inst = instance()
    warm_fall = name == "disturbance_fall" and is_warm(FMU_DERIVATIVE)
    run = lockstep(inst, functions, settings, t_end, x0, events,
                   diverge_tolerance=u_tolerance(FMU_DERIVATIVE) if warm_fall else None)
    scale = max(1.0, run["max_u"])
    assert run["max_du"] <= u_tolerance(FMU_DERIVATIVE) * scale, \
        f"{name}: max|u_native - u_python| = {run['max_du']:.3g} (max|u| {scale:.3g}, compared to {run['until']} s)"
    assert np.all(np.isfinite(run["u"]))
    if name == "disturbance_fall":
        assert run["until"] < t_end  # fallen over: compared up to there
        if warm_fall:
            # the same u through the disturbance and the fallbacks' restarts, until the
            # defect correction turned unstable (lockstep's docstring); from there both
            # guards fire and both loops declare the loss, a few steps apart
            assert run["diverged_at"] is not None and run["diverged_at"] >= 5.05, run["diverged_at"]
            for key, apart in (("guard_at", 0.005), ("lost_at", 0.02)):
                py_at, fmu_at = run[key]
                assert py_at is not None and fmu_at is not None and abs(py_at - fmu_at) <= apart, (key, run[key])
    else:
        assert run["until"] == t_end
        assert inst.get("fallbacks")[0] == run["python"].fallback_count
    assert inst.get("control_lost") == [int(run["python"].control_lost)]
    statuses = np.array(run["statuses"])
    if name == "nan_measurement":
        k = next(iter(events))
        assert statuses[k] == fmi2Discard and not np.any(np.delete(statuses, k))
        assert run["u"][k] == run["u"][k - 1]  # held
        assert any("not finite" in text and "discarded" in text for _, _, text in inst.messages)
    elif name == "disturbance_fall":  # the declared loss: one fmi2Warning, before the fall
        assert list(statuses[statuses != 0]) == [1] and inst.get("control_lost") == [1]
    else:
        assert not np.any(statuses)
    if name == "disturbance":
        # the jump throws the NMPC off: fallbacks logged as warnings and counted
        warnings = [text for status, cat, text in inst.messages if cat == "logStatusWarning"]
        assert inst.get("fallbacks")[0] > 0 and any("rejected" in w for w in warnings), warnings[:3]


# default suite: 2 s, or just past the event (at 5 s, 3 s) as tests/test_rolling_core.py
SHORT_RUNS = {"disturbance": 5.5, "nan_measurement": 3.5}


@pytest.mark.parametrize("name", [n for n in FMU_SCENARIOS if n != "disturbance_fall"])
def test_same_u_as_the_python_controller_short(instance, functions, name):
    """Default suite (the 10 s runs are slow-marked)."""
    _check_same_u_as_python(instance, functions, name, SHORT_RUNS.get(name, 2.0))


@pytest.mark.slow
@pytest.mark.parametrize("name", FMU_SCENARIOS)
def test_same_u_as_the_python_controller_10_s(instance, functions, name):
    """Issue 9's comparison: 10 s at 1 ms (.ci/run runs the slow tests of this module)."""
    _check_same_u_as_python(instance, functions, name, 10.0)


# disturbance and NaN sample at fractions of a replayed run (bit-for-bit test)
SCENARIOS = {
    "nslqc_fig12": dict(settings=ControllerSettings.paper_nslqc(1e7)),
    "theta_0.5_mid_run": dict(settings=ControllerSettings(), disturbance=(0.5, 0.5)),
    "nan_measurement": dict(settings=ControllerSettings(), nan_at=0.3),
    "terminal_weight_1": dict(settings=ControllerSettings(terminal_weight=1.0), perturbed=True),
}


def _scenario_loop(instance, functions, name, t_end):
    spec = SCENARIOS[name]
    x0 = None
    if spec.get("perturbed"):
        psi0_d = functions.psi0_ref(functions.s_h_range_values[0])
        x0 = [0.02, psi0_d - 0.05, 0.0, 0.0]
    disturbance = spec.get("disturbance")
    if disturbance is not None:
        disturbance = (disturbance[0] * t_end, disturbance[1])
    nan_at = spec["nan_at"] * t_end if "nan_at" in spec else None
    inst = instance()
    return (inst, nan_at) + closed_loop(inst, functions, spec["settings"], t_end, x0, disturbance, nan_at)


@pytest.fixture(scope="session")
def core_library():
    from controller.core.binding import CoreLibrary
    return CoreLibrary.build(k=5, n_horizon=15, kmax=5, bounded=False, derivative=FMU_DERIVATIVE)


@pytest.mark.parametrize("name", ["nslqc_fig12", "theta_0.5_mid_run", "nan_measurement", "terminal_weight_1"])
def test_the_fmu_is_the_c_core_bit_for_bit(instance, functions, core_library, name):
    """The FMU glue adds nothing to the numbers: over a closed loop with
    fallbacks (the disturbance) and a discarded sample, every u equals the C
    core's (controller/core/binding.py) exactly."""
    from controller.core.binding import CoreController
    inst, nan_at, t, u_py, u_native, statuses, xs, python = _scenario_loop(instance, functions, name, 4.0)
    core = CoreController(core_library, python.settings, p=functions.p)
    u_core = []
    for k, (tk, x) in enumerate(zip(t, xs)):
        measured = x.copy()
        if nan_at is not None and abs(tk - nan_at) < DT / 2:
            measured[0] = math.nan
        u_core.append(core.step(tk, measured)[0])
    np.testing.assert_array_equal(u_native, np.array(u_core))
    assert inst.get("fallbacks")[0] == core.fallback_count
    if name == "theta_0.5_mid_run":
        # the disturbance throws the NMPC off: fallbacks logged as warnings and counted
        warnings = [text for status, cat, text in inst.messages if cat == "logStatusWarning"]
        assert inst.get("fallbacks")[0] > 0 and any("rejected" in w for w in warnings), warnings[:3]


# ---------------------------------------------------------------------------
# interface
# ---------------------------------------------------------------------------

def test_the_description_names_the_update_built_in(md, unzipdir):
    """The default build is the lean update (controller/README.md: the fastest
    within 1 % of the exact one); the description and the generated header say so."""
    assert FMU_DERIVATIVE == "lean-fwc4"
    assert f"derivative = {FMU_DERIVATIVE}" in md.description
    assert f'#define RC_DERIVATIVE "{FMU_DERIVATIVE}"' in (unzipdir / "sources" / "rc_generated.h").read_text()


def test_build_refuses_an_unknown_derivative(tmp_path, capsys):
    import build_fmu
    with pytest.raises(SystemExit) as stop:
        build_fmu.main(["--out", str(tmp_path), "--only", "native-controller", "--derivative", "newton"])
    assert stop.value.code != 0 and "--derivative" in capsys.readouterr().err


def test_only_the_fmi_api_is_exported(unzipdir):
    symbols = subprocess.run(["nm", "-D", "--defined-only", str(unzipdir / "binaries" / "linux64" /
                                                                 f"{MODEL_IDENTIFIER}.so")],
                             capture_output=True, text=True, check=True).stdout.split()
    exported = {s for s in symbols if s.startswith(("fmi", "rc_", "MODEL", "casadi"))}
    assert exported and all(s.startswith("fmi2") for s in exported), exported


def test_model_exchange_and_wrong_guid_are_refused_with_a_message(unzipdir, md):
    for kind, guid, expected in (("ModelExchange", md.guid, "does not implement Model Exchange"),
                                 ("CoSimulation", "{00000000-0000-4000-8000-000000000000}", "does not match")):
        messages = []
        cls = FMU2Model if kind == "ModelExchange" else FMU2Slave
        fmu = cls(guid=guid, unzipDirectory=str(unzipdir), modelIdentifier=MODEL_IDENTIFIER, instanceName="x")
        callbacks = fmi2CallbackFunctions()
        callbacks.logger = fmi2CallbackLoggerTYPE(lambda env, n, s, c, m: messages.append(m.decode()))
        from fmpy import calloc, free
        callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        with pytest.raises(Exception, match="Failed to instantiate"):
            fmu.instantiate(callbacks=callbacks)
        assert any(expected in m for m in messages), messages
        fmu.freeLibrary()


# ---------------------------------------------------------------------------
# bad input
# ---------------------------------------------------------------------------

@pytest.mark.parametrize("name, value, built", [("n_horizon", 20, "n_horizon = 15"), ("kmax", 3, "kmax = 5"),
                                                ("u_max", 3.0, "unbounded")])
def test_structural_settings_other_than_built_are_refused_naming_the_built_value(instance, name, value, built):
    inst = instance()
    inst.fmu.enterInitializationMode()
    expect_error(inst, inst.set, **{name: value}, match=built)
    inst.fmu.exitInitializationMode()  # the built value stayed


def test_bad_steps_and_sets_after_initialization_are_refused(instance):
    inst = instance()
    inst.initialize()
    x = [0.0, 0.0, 0.0, 0.0]
    inst.step(0.0, x)
    for h in (0.0, -DT, math.nan, math.inf):
        expect_error(inst, inst.fmu.doStep, DT, h, match="communicationStepSize")
    for t in (0.0, 2 * DT, math.nan):
        expect_error(inst, inst.fmu.doStep, t, DT, match="currentCommunicationPoint")
    expect_error(inst, inst.set, u=1.0, match="computed variables cannot be set")
    expect_error(inst, inst.set, q_theta=1.0, match="parameters are fixed")
    expect_error(inst, inst.set, mode=0, match="parameters are fixed")
    expect_error(inst, inst.fmu.setReal, [inst.vr["mode"]], [1.0], match="of type Integer, not Real")
    expect_error(inst, inst.fmu.getReal, [inst.vr["fallbacks"]], match="of type Integer")
    expect_error(inst, inst.fmu.getDirectionalDerivative, [inst.vr["u"]], [inst.vr["theta"]], [1.0],
                 match="providesDirectionalDerivative = false")
    assert inst.step(DT, x) == 0  # still usable
    assert inst.fmu.getRealStatus(fmi2LastSuccessfulTime) == pytest.approx(2 * DT)


# ---------------------------------------------------------------------------
# C driver
# ---------------------------------------------------------------------------

def test_c_driver_under_valgrind(unzipdir, tmp_path):
    system_deps.require_program("valgrind", "valgrind")
    c_driver_support.run_under_valgrind(unzipdir, tmp_path, MODEL_IDENTIFIER)


def test_c_driver_with_address_sanitizer(unzipdir, tmp_path):
    from fmu_src.fmi import build as fmi_build
    c_driver_support.run_with_address_sanitizer(unzipdir, tmp_path, MODEL_IDENTIFIER, fmi_build.compile_binary,
                                                generated=["rc_casadi.c"])


def test_both_native_fmus_sources_link_into_one_binary(unzipdir, tmp_path):
    """STYLE.md section 6 item 10: each FMU's sources/all.c, compiled with
    FMI2_FUNCTION_PREFIX=<modelIdentifier>_, keeps its internals static, so an
    importer links the plant and the controller into one binary."""
    from fmu_src.fmi import build as fmi_build
    from fmu_src.plant import build as plant_fmu
    plant_sources = fmi_build.write_sources(plant_fmu.plant_spec(), tmp_path / "plant_sources").directory
    objects = []
    for identifier, sources in (("SnakePassiveJoint", plant_sources), (MODEL_IDENTIFIER, unzipdir / "sources")):
        obj = tmp_path / f"{identifier}.o"
        subprocess.run(["gcc", "-O0", "-fPIC", *fmi_build.STRICT_FLAGS, *fmi_build.GENERATED_C_FLAGS,
                        f"-DFMI2_FUNCTION_PREFIX={identifier}_", "-I", str(sources), "-c", str(sources / "all.c"),
                        "-o", str(obj)], check=True, capture_output=True, text=True)
        objects.append(str(obj))
    library = tmp_path / "both.so"
    linked = subprocess.run(["gcc", "-shared", *objects, "-o", str(library), "-lm"], capture_output=True, text=True)
    assert linked.returncode == 0, linked.stderr  # no duplicate symbols
    both = ctypes.CDLL(str(library))
    for identifier in ("SnakePassiveJoint", MODEL_IDENTIFIER):
        get_version = getattr(both, f"{identifier}_fmi2GetVersion")
        get_version.restype = ctypes.c_char_p
        assert get_version() == b"2.0"


@pytest.mark.slow
def test_a_bounded_build_of_another_structure(tmp_path, functions):
    """build_fmu.py --n-horizon 10 --u-max 3 --derivative exact: the bounded
    NMPC (dummy input), its structure in the start values, the same u as the
    Python controller.  The exact update: the bounded continuation at u_max =
    3 amplifies round-off (README: p folded or not moves u by 0.93 rad/s2
    over 10 s), and only the exact update runs the same arithmetic in C and
    Python (the lean ones: Python folds p into its table; measured 0.09 for
    "lean", 0.22 for "lean-fdh" after 10 s, with max|u| 2.9)."""
    import build_fmu
    build_fmu.main(["--out", str(tmp_path), "--only", "native-controller", "--n-horizon", "10", "--u-max", "3",
                    "--derivative", "exact"])
    unzipped = Path(extract(tmp_path / f"{MODEL_IDENTIFIER}.fmu", tmp_path / "unzipped"))
    bounded_md = read_model_description(unzipped)
    starts = {v.name: v.start for v in bounded_md.modelVariables}
    assert (int(starts["n_horizon"]), int(starts["kmax"]), float(starts["u_max"])) == (10, 5, 3.0)
    inst = Instance(unzipped, bounded_md)
    try:
        # the paper's bounded run (terminal_weight = 0, r_v = 1; the FMU derives r_v from
        # terminal_weight as the Python settings do): with the terminal cost the bounded loop
        # amplifies round-off (1e-3 apart after 10 s at N = 10)
        run = lockstep(inst, functions, ControllerSettings.paper_nmpc(u_max=3.0, n_horizon=10), 10.0,
                       derivative="exact")
        assert run["until"] == 10.0 and run["max_du"] <= U_TOLERANCE * max(1.0, run["max_u"]), run["max_du"]
        assert run["max_u"] <= 3.0 + 1e-6  # the bound holds
        inst.fmu.reset()
        inst.fmu.enterInitializationMode()
        expect_error(inst, inst.set, u_max=0.0, match="bounded")
        expect_error(inst, inst.set, n_horizon=15, match="n_horizon = 10")
    finally:
        inst.fmu.freeInstance()
