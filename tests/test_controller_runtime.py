"""RollingController as a run-time object: step API, state, bundles, fallbacks."""
import json
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest

from controller import ControllerSettings, RollingController, StepInfo
from controller.core import compiled as native
from controller.fmu.pythonfmu_build import _vendor_package
from fmu_src.model.snake_model import SnakeModel

CONTROLLER_DIR = Path(__file__).resolve().parents[1] / "controller"


@pytest.fixture(scope="module")
def nmpc(model):
    # with the terminal cost: its LQ start and restart behaviour are checked below
    return RollingController.from_model(model, ControllerSettings(terminal_weight=1.0))


def _drive(ctrl, t0=0.0, n=60, dt=0.01, x=None):
    """Step along a fixed synthetic state trajectory (no plant): a perturbed equilibrium."""
    us = []
    for k in range(n):
        t = t0 + k * dt
        s, psi = ctrl.reference(t)
        state = np.array([0.01 * np.sin(3 * t), psi + 0.02, 0.03 * np.cos(3 * t), 0.0]) if x is None else x
        u, info = ctrl.step(t, state)
        us.append(u)
    return np.array(us), info


def test_step_returns_input_and_info(nmpc):
    nmpc.reset()
    u, info = nmpc.step(0.0, [0.0, 0.0, 0.0, 0.0])
    assert isinstance(u, float) and isinstance(info, StepInfo)
    assert u == 0.0 and info.residual == 0.0 and not info.fallback  # zero-horizon start at equilibrium
    us, info = _drive(nmpc, t0=0.01)
    assert np.all(np.isfinite(us)) and info.solve_time > 0 and info.residual > 0
    s_h, psi_ref = nmpc.reference(0.6)
    assert info.s_h == pytest.approx(s_h) and info.psi0_ref == pytest.approx(psi_ref)
    assert info.get("fallback") is False and info.get("missing", 3) == 3
    assert nmpc.backend == "C core" and nmpc.n_steps == 61


def test_state_round_trip_reproduces_the_run(nmpc):
    nmpc.reset()
    _drive(nmpc, n=30)
    saved = nmpc.get_state()
    json.dumps(saved)  # plain data
    first, _ = _drive(nmpc, t0=0.3, n=20)
    nmpc.set_state(saved)
    again, _ = _drive(nmpc, t0=0.3, n=20)
    assert np.array_equal(first, again)
    saved["U"] = saved["U"][:-1]
    with pytest.raises(ValueError, match="structure"):
        nmpc.set_state(saved)


def test_bundle_reproduces_the_controller(model, nmpc, tmp_path):
    nmpc.reset()
    ref, _ = _drive(nmpc)
    nmpc.export_bundle(tmp_path / "bundle")
    meta = json.loads((tmp_path / "bundle" / "bundle.json").read_text())
    # the compiled C cores travel: this controller's and mode 0's
    assert len(meta["core_libraries"]) == 2
    assert all((tmp_path / "bundle" / "native" / name).exists() for name in meta["core_libraries"])
    loaded = RollingController.from_bundle(tmp_path / "bundle")
    assert loaded.settings == nmpc.settings
    assert loaded.library_path.parent == tmp_path / "bundle" / "native"  # shipped library used
    got, _ = _drive(loaded)
    assert np.array_equal(got, ref)
    # NSLQC from a bundle, with settings given at load time
    lq_settings = ControllerSettings.paper_nslqc(1e7)
    lq = RollingController.from_model(model, lq_settings)
    from_bundle = RollingController.from_bundle(tmp_path / "bundle", lq_settings)
    assert np.array_equal(_drive(lq)[0], _drive(from_bundle)[0])


def test_bundle_with_other_robot_parameters(model, nmpc, tmp_path):
    nmpc.export_bundle(tmp_path / "b")
    other = SnakeModel(h_c=0.27)
    ctrl = RollingController.from_bundle(tmp_path / "b", ControllerSettings(mode=0), other.p)
    assert ctrl.reference(5.0)[1] == pytest.approx(other.psi0_ref(ctrl.reference(5.0)[0]), abs=1e-12)
    bad = other.p.copy()
    bad[3] = -0.07  # l0
    with pytest.raises(ValueError, match="l0"):
        RollingController.from_bundle(tmp_path / "b", ControllerSettings(mode=0), bad)


def test_vendored_copy_runs_without_the_project_packages(nmpc, tmp_path):
    """The run-time core under another package name, in a fresh interpreter
    that cannot see this repository: only numpy, scipy, casadi."""
    nmpc.reset()
    ref, _ = _drive(nmpc, n=10)
    nmpc.export_bundle(tmp_path / "bundle")
    vendored = tmp_path / "site" / "some_other_name"
    # vendored as the pythonfmu FMU's build does it (its sub-packages, the C core's sources)
    _vendor_package(CONTROLLER_DIR, vendored)
    script = textwrap.dedent(f"""
        import json, sys
        import numpy as np
        import some_other_name as lib
        ctrl = lib.RollingController.from_bundle({str(tmp_path / 'bundle')!r})
        us = []
        for k in range(10):
            t = 0.01 * k
            s, psi = ctrl.reference(t)
            u, info = ctrl.step(t, [0.01 * np.sin(3 * t), psi + 0.02, 0.03 * np.cos(3 * t), 0.0])
            us.append(u)
        leaked = sorted(m for m in sys.modules if m.split('.')[0] in ('controller', 'fmu_src', 'harness'))
        print(json.dumps({{"u": us, "leaked": leaked, "backend": ctrl.backend}}))
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True,
                          env={"PYTHONPATH": str(tmp_path / "site"), "PATH": "/usr/bin:/bin",
                               "HOME": str(tmp_path)}, timeout=300)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["leaked"] == [] and out["backend"] == "C core"
    assert np.array_equal(np.array(out["u"]), ref)


def test_non_finite_solution_falls_back_to_nslqc(model, caplog):
    ctrl = RollingController.from_model(model, ControllerSettings(fallback_hold=0.05, terminal_weight=1.0))
    _drive(ctrl, n=20)
    state = ctrl.get_state()
    state["U"][0] = float("nan")
    ctrl.set_state(state)
    t = 0.2
    s_h, psi = ctrl.reference(t)
    x = np.array([0.01, psi + 0.02, 0.0, 0.0])
    with caplog.at_level("WARNING", logger="controller.rolling"):
        u, info = ctrl.step(t, x)
    assert info.fallback and info.fallback_reason == "non-finite"
    assert ctrl.fallback_count == 1 and ctrl.fallback_steps == 1
    assert u == pytest.approx(ctrl.nslqc_law(t, x), rel=1e-12)
    assert "non-finite" in caplog.text
    # NSLQC holds for fallback_hold with C/GMRES idle ...
    holds = [ctrl.step(t + 0.01 * k, x) for k in range(1, 5)]
    assert all(info.fallback_reason == "hold" and info.residual == 0.0 for _, info in holds)
    assert ctrl.fallback_count == 1
    assert all(u == pytest.approx(ctrl.nslqc_law(t + 0.01 * k, x)) for k, (u, _) in enumerate(holds, 1))
    # ... then C/GMRES restarts from a zero horizon at the current time and
    # state: exact there (F = 0), and its command is the LQ law on the state
    t2 = t + 0.06
    u2, info2 = ctrl.step(t2, x)
    assert not info2.fallback and info2.fallback_reason is None and ctrl.fallback_steps == 5
    assert ctrl.get_state()["horizon_start"] == t2 and info2.residual < 1e-9
    assert u2 == pytest.approx(ctrl.nslqc_law(t2, x), rel=0.05)


def test_residual_and_input_limits_trigger_fallback(model):
    ctrl = RollingController.from_model(model, ControllerSettings(fallback_residual=1e-30, terminal_weight=1.0))
    us, info = _drive(ctrl, n=5)
    # every step is rejected, the exact start too (|F| ~ 1e-14 > 1e-30); with
    # no hold (the default) C/GMRES restarts at once each time
    assert ctrl.fallback_count == 5 and info.fallback_reason == "residual"
    # with a hold: rejection, hold, rejection (the restart at the hold's end), ...
    # (off the equilibrium the zero-horizon command is the non-zero LQ law)
    ctrl = RollingController.from_model(model, ControllerSettings(fallback_input=1e-9, fallback_hold=0.015, terminal_weight=1.0))
    reasons = [ctrl.step(0.01 * k, [0.01, 0.0, 0.0, 0.0])[1].fallback_reason for k in range(5)]
    assert reasons == ["input", "hold", "input", "hold", "input"] and ctrl.fallback_count == 3
    # the input limit; the fallback's own command is limited to it as well
    ctrl = RollingController.from_model(model, ControllerSettings(fallback_input=1e-9, terminal_weight=1.0))
    us, info = _drive(ctrl, n=5)
    assert ctrl.fallback_count == 5 and info.fallback_reason == "input"
    assert np.max(np.abs(us)) <= 1e-9 and np.max(np.abs(us)) > 0
    # a non-finite measurement is a discarded sample: the last command held, state untouched
    before = ctrl.get_state()
    u, info = ctrl.step(1.0, [np.nan, 0, 0, 0])
    assert u == us[-1] and info.fallback and info.fallback_reason == "non-finite-state"
    assert ctrl.get_state() == before


@pytest.mark.parametrize("mode", ["nslqc", "nmpc"])
def test_non_finite_measurement_is_discarded_and_the_next_sample_continues(model, mode):
    settings = ControllerSettings(mode=mode, terminal_weight=1.0)
    ref = RollingController.from_model(model, settings)
    ctrl = RollingController.from_model(model, settings)
    x = [0.01, ctrl.reference(0.0)[1] + 0.02, 0.0, 0.0]
    u0, _ = ctrl.step(0.0, x)
    ref.step(0.0, x)
    before = ctrl.get_state()
    for bad in (np.nan, np.inf):
        u, info = ctrl.step(0.001, [x[0], bad, x[2], x[3]])
        assert u == u0 and info.fallback and info.fallback_reason == "non-finite-state"
        assert ctrl.get_state() == before and ctrl.fallback_count == 0
    # the next finite sample continues from the last good one, as if the bad one never came
    assert ctrl.step(0.002, x)[0] == ref.step(0.002, x)[0]
    with pytest.raises(ValueError, match="finite time"):
        ctrl.step(np.nan, x)


def test_first_step_after_t_start_is_a_zero_horizon_start(model, nmpc):
    nmpc.reset()
    t = 3.0
    s, psi = nmpc.reference(t)
    x = [0.01, psi, 0.0, 0.0]
    u, info = nmpc.step(t, x)
    # exact (F = 0) for the zero horizon; the command is the LQ law on the state
    assert info.residual < 1e-9 and not info.fallback and info.fallback_reason is None
    # (the input gain b is taken at the state, not at x_d: ~10 % apart at theta = 0.01)
    assert u == pytest.approx(nmpc.nslqc_law(t, x), rel=0.15) and abs(u) > 1.0
    assert nmpc.get_state()["horizon_start"] == t
    us, info = _drive(nmpc, t0=t + 0.01, n=30)
    assert info.residual > 0 and not info.fallback
    # without the terminal cost the zero-horizon solution is U = 0
    paper = RollingController.from_model(model, ControllerSettings(terminal_weight=0.0))
    u, info = paper.step(t, x)
    assert u == 0.0 and info.residual == 0.0


def test_start_is_the_first_step_s_start_done_explicitly(model, nmpc):
    """start(t0, x0) does at once what the first step() would do; the next
    step continues from it (the controller FMU calls it at initialisation)."""
    t0 = 4.0
    s, psi = nmpc.reference(t0)
    x0 = np.array([0.03, psi - 0.02, 0.1, 0.0])
    nmpc.reset()
    implicit = [nmpc.step(t0 + 0.01 * k, x0)[0] for k in range(10)]
    nmpc.reset()
    nmpc.start(t0, x0)
    state = nmpc.get_state()
    assert state["horizon_start"] == t0 and state["t_last"] == t0 and np.all(np.array(state["Udot"]) == 0)
    explicit = [nmpc.step(t0 + 0.01 * k, x0)[0] for k in range(10)]
    assert np.array_equal(implicit, explicit)
    # started earlier than the first step: U is advanced from t0
    nmpc.reset()
    nmpc.start(t0 - 0.01, x0)
    later, info = nmpc.step(t0, x0)
    assert nmpc.get_state()["horizon_start"] == t0 - 0.01 and info.residual > 0
    # before t_start the horizon stays zero until t_start (as for step())
    nmpc.start(-1.0, x0)
    assert nmpc.get_state()["horizon_start"] == nmpc.settings.t_start
    with pytest.raises(ValueError, match="finite"):
        nmpc.start(0.0, [np.nan, 0, 0, 0])
    with pytest.raises(ValueError, match="4 entries"):
        nmpc.start(0.0, [0, 0, 0])
    lq = RollingController.from_model(model, ControllerSettings(mode="nslqc"))
    lq.start(1.0, x0)  # the law has no state: accepted, nothing to do
    assert lq.step(1.0, x0)[0] == pytest.approx(lq.nslqc_law(1.0, x0))


def test_stepping_backwards_warns(nmpc):
    nmpc.reset()
    nmpc.step(0.5, [0, 0, 0, 0])
    with pytest.warns(RuntimeWarning, match="backwards"):
        nmpc.step(0.4, [0, 0, 0, 0])


def test_without_compiler_a_cached_core_loads_and_a_new_one_is_refused(model, nmpc, monkeypatch, tmp_path):
    """The step is the C core: no virtual-machine fallback.  A core compiled before
    (the cache, or a bundle) loads without a compiler; a new structure names it."""
    monkeypatch.setattr(native, "find_compiler", lambda: None)
    cached = RollingController.from_model(model, ControllerSettings(terminal_weight=1.0))
    nmpc.reset()
    assert np.array_equal(_drive(nmpc, n=20)[0], _drive(cached, n=20)[0])
    with pytest.raises(native.CompileError, match="no C compiler"):
        RollingController.from_model(model, ControllerSettings(terminal_weight=1.0), cache_dir=tmp_path)
    with pytest.raises(ValueError, match="virtual machine"):
        RollingController.from_model(model, ControllerSettings(), backend="vm")


def test_coarse_horizon_step_warns(model):
    with pytest.warns(RuntimeWarning, match="n_horizon >= 9"):
        RollingController.from_model(model, ControllerSettings(n_horizon=5))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        RollingController.from_model(model, ControllerSettings(n_horizon=10))
