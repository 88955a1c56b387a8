"""SnakeMultibodyPlant.fmu (pythonfmu + MuJoCo) in fmpy and in the harness, and `harness validate`."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException

pytest.importorskip("mujoco")

from harness.master.cosim import CosimError, _CSInstance  # noqa: E402
from harness.master.interface import read_fmu  # noqa: E402


@pytest.fixture(scope="session")
def multibody_fmu(tmp_path_factory):
    from fmu_src.multibody.build import build_multibody_fmu
    return build_multibody_fmu(tmp_path_factory.getbasetemp() / "multibody_fmu")


def test_interface_of_the_plant(multibody_fmu):
    from fmpy.validation import validate_fmu
    assert validate_fmu(str(multibody_fmu)) == []
    plant = read_fmu(multibody_fmu, "plant")
    causality = {v.name: v.causality for v in plant.description.modelVariables}
    for name in ("u", "s_h"):
        assert causality[name] == "input"
    for name in ("theta", "psi0", "dtheta", "dpsi0", "psi0_ref", "head_z", "tail_slip"):
        assert causality[name] == "output"
    for name in ("n_links", "r0", "m0", "l0", "h_c", "w_c", "d_c", "g", "damping", "friction",
                 "floor_friction", "servo_kp", "static_friction"):
        assert causality[name] == "parameter"
    assert plant.description.coSimulation.modelIdentifier == "SnakeMultibodyPlant"


def _instance(fmu, params=None, s_h=0.35):
    plant = read_fmu(fmu, "plant")
    inst = _CSInstance(plant, "plant")
    inst.instantiate(0.0, 1.0)
    inst.set_values(params or {})
    inst.call("enterInitializationMode", inst.fmu.enterInitializationMode)
    inst.set_values({"s_h": s_h})
    return plant, inst


def test_initialisation_outputs_and_bad_input(multibody_fmu):
    plant, inst = _instance(multibody_fmu, s_h=0.6)
    try:
        # calculated outputs are readable in Initialization Mode (INTERFACES.md)
        psi0_ref, head_z = inst.fmu.getReal([plant.vr("psi0_ref"), plant.vr("head_z")])
        assert 2.0 < psi0_ref < 2.7 and 0.1 < head_z < 0.3
        inst.call("exitInitializationMode", inst.fmu.exitInitializationMode)
        with pytest.raises(FMICallException, match="status 3"):   # a start value, only before initialisation
            inst.fmu.setReal([plant.vr("psi0")], [psi0_ref])
        assert inst.fmu.getReal([plant.vr("psi0")]) == [0.0]    # unchanged
        vr = [plant.vr(n) for n in ("theta", "psi0", "dtheta", "psi0_ref", "head_z", "tail_slip", "tail_drift",
                                    "servo_error")]
        inst.advance(0.0, 0.001)
        before = inst.fmu.getReal(vr)
        inst.fmu.setReal([plant.vr("s_h")], [0.2])          # outside [k*l0, 2*pi*r_c]
        with pytest.raises(CosimError, match=r"s_h = 0.2 m outside the valid range"):
            inst.advance(0.001, 0.002)
        inst.fmu.setReal([plant.vr("s_h"), plant.vr("u")], [0.6, float("nan")])
        with pytest.raises(CosimError, match="u = nan is not finite"):
            inst.advance(0.001, 0.002)
        assert inst.fmu.getReal(vr) == before                 # rejected steps leave the robot as it was
        inst.fmu.setReal([plant.vr("u")], [0.0])
        inst.advance(0.001, 0.002)                            # and it goes on
        assert np.all(np.isfinite(inst.fmu.getReal(vr)))
    finally:
        inst.close()


def test_bad_parameter_fails_initialisation_with_its_name(multibody_fmu):
    plant, inst = _instance(multibody_fmu, params={"floor_friction": -0.5})
    try:
        with pytest.raises(CosimError, match="floor_friction"):
            inst.call("exitInitializationMode", inst.fmu.exitInitializationMode)
    finally:
        inst.close()


def _harness(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "harness", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_plant_option_swaps_in_the_multibody(multibody_fmu, fmus, tmp_path):
    """A short NSLQC loop on the multibody plant: the head stays up over 0.3 s from the start."""
    plant, controller = fmus
    proc = _harness("run", "--mode", "nslqc", "--plant", str(multibody_fmu), "--controller", str(controller),
                    "--t-end", "0.3", "--out", str(tmp_path), "--param", "floor_friction=0.8")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "metrics.json").read_text())
    assert summary["param_targets"]["floor_friction"] == ["plant"]
    assert summary["plant_interface"] == "cs"
    assert summary["max_abs_theta_rad"] < 0.5


def test_validate_command_short(multibody_fmu, fmus, tmp_path):
    plant, controller = fmus
    proc = _harness("validate", "--out", str(tmp_path), "--multibody", str(multibody_fmu), "--plant", str(plant),
                    "--controller", str(controller), "--t-end", "0.2", "--no-sweep", "--no-goal")
    assert proc.returncode == 0, proc.stderr
    report = (tmp_path / "report.md").read_text()
    for heading in ("Roll-step response", "Closed loop", "Open loop"):
        assert heading in report
    summary = json.loads((tmp_path / "validate_summary.json").read_text())
    assert len(summary["roll_step"]) == 5
    cases = {(r["case"], r["plant"]) for r in summary["closed_loop"]}
    assert cases == {(c, p) for c in ("nslqc_q1e7", "nslqc_q1e8", "nmpc_fig13") for p in ("simplified", "multibody")}
    for row in summary["closed_loop"]:
        if row["plant"] == "multibody":
            assert row["replay_max_theta_diff_rad"] == 0.0      # the FMU is the deterministic core
    assert (tmp_path / "validate_theta.png").is_file() and (tmp_path / "roll_step.png").is_file()


def test_validate_missing_fmu_is_one_line(tmp_path):
    proc = _harness("validate", "--out", str(tmp_path), "--multibody", str(tmp_path / "none.fmu"))
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: ") and len(proc.stderr.strip().splitlines()) == 1


def test_fmu_state_get_and_set_replays_exactly(multibody_fmu):
    plant, inst = _instance(multibody_fmu)
    try:
        inst.call("exitInitializationMode", inst.fmu.exitInitializationMode)
        vr = [plant.vr(n) for n in ("theta", "psi0", "dtheta", "head_z")]
        inst.fmu.setReal([plant.vr("u")], [20.0])
        for i in range(5):
            inst.advance(i * 1e-3, (i + 1) * 1e-3)
        saved = inst.fmu.getFMUstate()
        runs = []
        for _ in range(2):
            inst.fmu.setFMUstate(saved)
            inst.fmu.setReal([plant.vr("u")], [-30.0])
            for i in range(5, 25):
                inst.advance(i * 1e-3, (i + 1) * 1e-3)
            runs.append(inst.fmu.getReal(vr))
        inst.fmu.freeFMUstate(saved)
        assert runs[0] == runs[1]
        assert runs[0][1] != 0.0
    finally:
        inst.close()


def test_two_instances_in_one_process_are_independent(multibody_fmu):
    """pythonfmu re-runs the slave script per instance in one module: nothing may be shared."""
    (plant, a), (_, b) = _instance(multibody_fmu), _instance(multibody_fmu)
    try:
        for inst in (a, b):
            inst.call("exitInitializationMode", inst.fmu.exitInitializationMode)
        vr = [plant.vr(n) for n in ("theta", "psi0", "dtheta")]
        a.fmu.setReal([plant.vr("u")], [25.0])
        for i in range(10):
            a.advance(i * 1e-3, (i + 1) * 1e-3)
        assert b.fmu.getReal(vr)[1] == 0.0           # b untouched by a's steps
        b.fmu.setReal([plant.vr("u")], [25.0])
        for i in range(10):
            b.advance(i * 1e-3, (i + 1) * 1e-3)
        assert a.fmu.getReal(vr) == b.fmu.getReal(vr)
    finally:
        a.close()
        b.close()


def test_fmu_steps_the_robot_exactly_as_the_core(multibody_fmu):
    """The FMU (C front, pythonfmu, slave with its own get/set) runs the physics of
    snake_multibody_core unchanged: the same outputs, bit for bit, as the core stepped
    directly with the same parameters, start values and inputs."""
    from fmu_src.multibody.snake_multibody_core import MultibodySnake, Params
    params = {"settle_time": 0.1, "timestep": 2.5e-4}
    plant, inst = _instance(multibody_fmu, params=params, s_h=0.4)
    robot = MultibodySnake(Params(**params), 5)
    robot.reset(0.4)
    try:
        inst.call("exitInitializationMode", inst.fmu.exitInitializationMode)
        names = ("theta", "psi0", "dtheta", "dpsi0", "psi0_ref", "head_z", "tail_slip", "tail_drift",
                 "servo_error")
        vr = [plant.vr(n) for n in names]
        for i in range(150):
            u, s_h = 40.0 * np.sin(20e-3 * i), 0.4 + 2e-4 * i
            inst.fmu.setReal([plant.vr("u"), plant.vr("s_h")], [u, s_h])
            inst.advance(i * 1e-3, (i + 1) * 1e-3)
            robot.step(u, s_h, (i + 1) * 1e-3 - i * 1e-3)   # the step size the FMU is given
        expected = [robot.theta, robot.psi0, robot.dtheta, robot.dpsi0, robot.psi0_ref(robot.s_h), robot.head_z(),
                    robot.tail_slip(), robot.tail_shift()[1], robot.servo_error()]
        assert inst.fmu.getReal(vr) == expected
        assert abs(expected[0]) > 1e-3   # the passive joint moved
    finally:
        inst.close()


def test_bench_multibody_figures_add_up(multibody_fmu, fmus):
    """harness bench's multibody figures on a short run: the FMU's per-step cost is its three
    calls, the robot's step includes MuJoCo's, the loop ran its steps."""
    from harness.bench import MULTIBODY_LOOP_TIMESTEP, MULTIBODY_TIMESTEPS, multibody_figures
    figures = multibody_figures(multibody_fmu, fmus[1], t_end=0.05, n_steps=40, log=lambda line: None)
    assert set(figures["steps"]) == {f"{t:g}" for t in MULTIBODY_TIMESTEPS}
    for fig in figures["steps"].values():
        assert fig["fmu_total_us"] == pytest.approx(fig["fmu_set_us"] + fig["fmu_do_step_us"] + fig["fmu_get_us"])
        assert 0 < fig["mujoco_us"] < fig["core_step_us"]
        assert fig["substeps"] == round(1e-3 / fig["timestep_s"])
    fine, coarse = (figures["steps"][f"{t:g}"] for t in (2.5e-4, 5e-4))
    assert fine["mujoco_us"] > coarse["mujoco_us"]          # twice the mj_step calls
    loop = figures["loop"]
    assert loop["timestep_s"] == MULTIBODY_LOOP_TIMESTEP and 0 < loop["stepping_wall_s"] < loop["wall_s"]


def test_serialised_state_moves_the_robot_into_a_fresh_instance(multibody_fmu):
    """A state serialised by one instance (its own parameters) and restored in another that was
    only instantiated: the second builds that robot and goes on exactly as the first."""
    plant, a = _instance(multibody_fmu, params={"settle_time": 0.05, "floor_friction": 0.7}, s_h=0.42)
    b = _CSInstance(plant, "second")
    b.instantiate(0.0, 1.0)
    try:
        a.call("exitInitializationMode", a.fmu.exitInitializationMode)
        vr = [plant.vr(n) for n in ("theta", "psi0", "dtheta", "head_z", "tail_slip")]
        a.fmu.setReal([plant.vr("u")], [30.0])
        for i in range(20):
            a.advance(i * 1e-3, (i + 1) * 1e-3)
        state = a.fmu.getFMUstate()
        data = a.fmu.serializeFMUstate(state)
        a.fmu.freeFMUstate(state)
        copied = b.fmu.deSerializeFMUstate(data)
        b.fmu.setFMUstate(copied)
        b.fmu.freeFMUstate(copied)
        assert b.fmu.getReal(vr) == a.fmu.getReal(vr)
        assert b.fmu.getReal([plant.vr("floor_friction")]) == [0.7]
        for inst in (a, b):
            inst.fmu.setReal([plant.vr("u")], [-50.0])
            for i in range(20, 40):
                inst.advance(i * 1e-3, (i + 1) * 1e-3)
        assert b.fmu.getReal(vr) == a.fmu.getReal(vr)
        assert a.fmu.getReal(vr)[0] != 0.0
    finally:
        a.close()
        b.close()


def test_diverged_step_is_undone(multibody_fmu):
    """A roll command MuJoCo cannot follow makes it diverge within a few steps: fmi2Error naming
    it, the robot's state as before the failed step; the instance stays usable (an FMU state
    from before the command restores it and it steps on)."""
    plant, inst = _instance(multibody_fmu, params={"settle_time": 0.05, "roll_acc_limit": 0.0,
                                                   "roll_rate_limit": 0.0}, s_h=0.4)
    try:
        inst.call("exitInitializationMode", inst.fmu.exitInitializationMode)
        vr = [plant.vr(n) for n in ("theta", "psi0", "dtheta", "dpsi0", "head_z")]
        start = inst.fmu.getFMUstate()
        inst.fmu.setReal([plant.vr("u")], [2e6])
        t, before = 0.0, None
        with pytest.raises(CosimError, match="MuJoCo simulation diverged"):
            for _ in range(200):
                before = inst.fmu.getReal(vr)
                inst.advance(t, t + 1e-3)
                t += 1e-3
        assert t > 0.0 and np.isfinite(before).all()
        assert inst.fmu.getReal(vr)[:4] == before[:4]   # the failed step left no trace in the state
        inst.fmu.setFMUstate(start)
        inst.fmu.freeFMUstate(start)
        inst.fmu.setReal([plant.vr("u")], [0.0])
        inst.advance(0.0, 1e-3)
        assert np.all(np.isfinite(inst.fmu.getReal(vr))) and abs(inst.fmu.getReal(vr)[3]) < 1e-12
    finally:
        inst.close()


def test_bench_summary_takes_the_multibody_beside_the_plant(tmp_path, monkeypatch):
    """run_bench's glue: the multibody FMU beside the plant FMU is measured and its figures
    reach the summary's keys; a failure there is reported and the other figures kept; no FMU,
    no keys.  (The measurements are replaced: the test is about the summary.)"""
    from harness import bench
    cosim = {"me": {"wall_s": 1.0, "controller_cpu_s": 0.1, "controller_fmu_overhead_us_median": 1.0,
                    "plant_step_us_median": 1.0, "process_cpu_s": 1.0, "controller_init_s": 0.1,
                    "controller_do_step_us_median": 1.0},
             "fmu": "c.fmu"}
    cosim["cs"] = dict(cosim["me"])
    monkeypatch.setattr(bench, "_library_figures", lambda: {"nslqc_riccati_s": 0.1, "source": "test"})
    monkeypatch.setattr(bench, "_cosim_figures", lambda *args: {"native": cosim})
    monkeypatch.setattr(bench, "_native_step_figures", lambda path: None)
    steps = {f"{t:g}": {"fmu_total_us": 100.0 * (i + 1), "fmi_layer_us": 30.0}
             for i, t in enumerate(bench.MULTIBODY_TIMESTEPS)}
    seen = []

    def figures(path, controller, dt, t_end, log):
        seen.append(Path(path))
        return {"steps": steps, "loop": {"wall_s": 7.0}}
    monkeypatch.setattr(bench, "multibody_figures", figures)
    plant = tmp_path / "SnakePassiveJoint.fmu"
    plant.write_bytes(b"")
    quiet = dict(log=lambda line: None)
    assert "multibody" not in bench.run_bench(plant, "c.fmu", **quiet)
    (tmp_path / bench.MULTIBODY_FMU_NAME).write_bytes(b"")
    summary = bench.run_bench(plant, "c.fmu", **quiet)
    assert seen == [tmp_path / bench.MULTIBODY_FMU_NAME]
    assert (summary["multibody_step_us"], summary["multibody_step_fine_us"], summary["multibody_fmi_layer_us"],
            summary["multibody_nmpc_loop_wall_s"]) == (100.0, 200.0, 30.0, 7.0)

    def failing(*args):
        raise RuntimeError("the multibody FMU's doStep returned 3 at step 7")
    monkeypatch.setattr(bench, "multibody_figures", failing)
    summary = bench.run_bench(plant, "c.fmu", **quiet)
    assert "returned 3" in summary["multibody"]["error"] and summary["nslqc_riccati_s"] == 0.1
