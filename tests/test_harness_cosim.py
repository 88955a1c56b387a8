"""The co-simulation master on tiny pythonfmu FMUs (no dependency on our own FMUs).

The toy plant and the PD controller are replayed by a plain Python loop with
the same sampling, hold and RK4 steps, so the master's bookkeeping is checked
to rounding error.
"""
import json
import subprocess
import sys

import numpy as np
import pytest

from harness.master.cosim import RunConfig, run_cosimulation
from harness.master.interface import InterfaceError, read_fmu
from harness.master.results import metrics, read_csv
from test_harness_support import pd_controller_fmu, renamed_toy_plant_fmu, toy_closed_loop, toy_plant_fmu


@pytest.fixture(scope="session")
def toy_fmus(tmp_path_factory):
    base = tmp_path_factory.getbasetemp() / "harness_fmus"
    return toy_plant_fmu(base), pd_controller_fmu(base)


def _harness(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "harness", *map(str, args)],
                          capture_output=True, text=True, timeout=timeout)


def test_master_samples_holds_and_records_like_a_plain_loop(toy_fmus):
    plant, controller = (read_fmu(toy_fmus[0], "plant"), read_fmu(toy_fmus[1], "controller"))
    result = run_cosimulation(plant, controller, RunConfig(dt=2e-3, t_end=1.5, params={"theta": 0.1}))
    expected = toy_closed_loop(2e-3, 1.5, theta0=0.1)
    data = result.data
    assert result.plant_interface == "cs"  # a pythonfmu plant has no Model Exchange
    assert len(data) == len(expected) == 751
    np.testing.assert_allclose(data["time"], expected[:, 0], atol=1e-15)
    for col, name in enumerate(("theta", "psi0", "dtheta", "dpsi0"), start=1):
        np.testing.assert_allclose(data[name], expected[:, col], rtol=0, atol=1e-12)
    np.testing.assert_allclose(data["u"][:-1], expected[:-1, 5], atol=1e-12)
    np.testing.assert_allclose(data["s_h"][:-1], expected[:-1, 6], atol=1e-15)
    assert data["u"][-1] == data["u"][-2]  # the last row repeats the held command
    # the PD law pulls the pendulum up: theta decays from 0.1
    assert abs(data["theta"][-1]) < 1e-3


def test_communication_step_that_does_not_divide_the_run(toy_fmus):
    plant, controller = (read_fmu(toy_fmus[0], "plant"), read_fmu(toy_fmus[1], "controller"))
    result = run_cosimulation(plant, controller, RunConfig(dt=0.3, t_end=1.0, params={"theta": 0.05,
                                                                                    "max_step": 0.01}))
    expected = toy_closed_loop(0.3, 1.0, theta0=0.05, max_step=0.01)
    np.testing.assert_allclose(result.data["time"], [0, 0.3, 0.6, 0.9, 1.0], atol=1e-15)
    np.testing.assert_allclose(result.data["theta"], expected[:, 1], atol=1e-12)


def test_parameters_reach_the_fmu_that_has_them(toy_fmus):
    plant, controller = (read_fmu(toy_fmus[0], "plant"), read_fmu(toy_fmus[1], "controller"))
    params = {"theta": 0.1, "coupling": 3.0, "k_theta": -30.0, "s_h_end": 0.5}
    result = run_cosimulation(plant, controller, RunConfig(dt=1e-3, t_end=0.5, params=params))
    expected = toy_closed_loop(1e-3, 0.5, theta0=0.1, coupling=3.0, k=(-30.0, -4.0, 0.0, 0.0), s_h_end=0.5)
    np.testing.assert_allclose(result.data["theta"], expected[:, 1], atol=1e-12)
    with pytest.raises(InterfaceError, match="unknown --param no_such") as info:
        run_cosimulation(plant, controller, RunConfig(t_end=0.1, params={"no_such": 1.0}))
    assert info.value.problems == ["no_such: no such parameter"]


def test_mapping_lets_a_differently_named_fmu_take_the_role(toy_fmus, tmp_path):
    from harness.master.interface import parse_mapping
    # the PD controller's output u, looked up under another name, is missing ...
    with pytest.raises(InterfaceError) as info:
        read_fmu(toy_fmus[1], "controller", parse_mapping(["u=roll_acc"], "controller"))
    assert info.value.problems == ["u (mapped to roll_acc): missing"] and info.value.role == "controller"
    # ... and a mapping to its real name is accepted
    fmu = read_fmu(toy_fmus[1], "controller", parse_mapping(["u=u", "s_h=s_h"], "controller"))
    assert fmu.has("u", "output")
    with pytest.raises(InterfaceError, match="NAME=FMU_VARIABLE"):
        parse_mapping(["theta"], "plant")


def test_plant_with_other_names_runs_through_the_mapping_option(toy_fmus, tmp_path_factory, tmp_path):
    renamed = renamed_toy_plant_fmu(tmp_path_factory.getbasetemp() / "harness_fmus")
    base = ["--plant", renamed, "--controller", toy_fmus[1], "--t-end", 0.5, "--out", tmp_path]
    unmapped = _harness("run", *base)
    assert unmapped.returncode == 2 and "theta: missing" in unmapped.stderr
    result = _harness("run", *base, "--plant-map", "theta=passive_angle", "--param", "passive_angle=0.1")
    assert result.returncode == 0, result.stderr
    data = read_csv(tmp_path / "result.csv")
    np.testing.assert_allclose(data["theta"], toy_closed_loop(1e-3, 0.5, theta0=0.1)[:, 1], atol=1e-12)


def test_run_command_writes_csv_metrics_and_plot(toy_fmus, tmp_path):
    out = tmp_path / "run"
    result = _harness("run", "--plant", toy_fmus[0], "--controller", toy_fmus[1], "--t-end", 1.0,
                      "--param", "theta=0.1", "--out", out)
    assert result.returncode == 0, result.stderr
    data = read_csv(out / "result.csv")
    expected = toy_closed_loop(1e-3, 1.0, theta0=0.1)
    np.testing.assert_allclose(data["theta"], expected[:, 1], atol=1e-12)
    summary = json.loads((out / "metrics.json").read_text())
    assert summary == json.loads(result.stdout)
    assert summary["max_abs_theta_rad"] == pytest.approx(0.1)
    assert summary["max_abs_theta_rad"] == metrics(data)["max_abs_theta_rad"]
    assert summary["controller_cpu_s"] is None  # the PD FMU reports no solve_time
    assert summary["n_steps"] == 1000 and summary["wall_s"] > 0
    png = (out / "result.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20_000
    assert result.stderr == ""  # no progress bar when stderr is not a terminal


@pytest.mark.parametrize("args, message", [
    (["--plant", "{tmp}/missing.fmu"], "plant FMU not found"),
    (["--plant", "{tmp}/not_an_fmu.fmu"], "is not an FMU"),
    (["--controller", "{plant}"], "controller FMU HarnessToyPlant.fmu lacks the controller interface: "
                                  "theta: is output, needs input"),
    (["--plant", "{controller}"], "plant FMU HarnessPdController.fmu lacks the plant interface: "
                                  "u: is output, needs input"),
    (["--param", "no_such=1"], "unknown --param no_such"),
    (["--param", "theta"], "--param expects NAME=VALUE"),
    (["--dt", "0"], "--dt must be a positive"),
    (["--dt", "-0.001"], "--dt must be a positive"),
    (["--t-end", "-1"], "--t-end must be after"),
    (["--mode", "nmpc"], "has no 'mode' parameter"),
    (["--plant-interface", "me"], "has no Model Exchange interface"),
    (["--plant-map", "nonsense=x"], "not an interface variable"),
])
def test_run_bad_input_is_one_line(toy_fmus, tmp_path, args, message):
    (tmp_path / "not_an_fmu.fmu").write_text("plain text")
    args = [a.format(tmp=tmp_path, plant=toy_fmus[0], controller=toy_fmus[1]) for a in args]
    base = ["--plant", toy_fmus[0], "--controller", toy_fmus[1], "--t-end", "0.05"]
    result = _harness("run", *base, *args, "--out", tmp_path / "out")
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ") and message in lines[0]
    assert "Traceback" not in result.stderr


def test_missing_variables_are_all_listed(tmp_path):
    from pythonfmu.builder import FmuBuilder
    script = tmp_path / "harness_test_half_plant.py"
    script.write_text(
        "from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Real\n"
        "class HarnessHalfPlant(Fmi2Slave):\n"
        "    def __init__(self, **kwargs):\n"
        "        super().__init__(**kwargs)\n"
        "        self.u = 0.0\n"
        "        self.theta = 0.0\n"
        "        self.register_variable(Real('u', causality=Fmi2Causality.input,"
        " variability=Fmi2Variability.continuous))\n"
        "        self.register_variable(Real('theta', causality=Fmi2Causality.output,"
        " variability=Fmi2Variability.continuous))\n"
        "    def do_step(self, t, h):\n"
        "        return True\n")
    fmu = FmuBuilder.build_FMU(script, dest=tmp_path, needsExecutionTool="false")
    with pytest.raises(InterfaceError) as info:
        read_fmu(fmu, "plant")
    text = str(info.value)
    for name in ("s_h", "psi0", "dtheta", "dpsi0"):
        assert f"{name}: missing" in text
    assert "theta: missing" not in text.replace("dtheta: missing", "")


def test_progress_bar_on_a_terminal_for_runs_longer_than_a_second(toy_fmus, tmp_path):
    import os
    import pty

    master, slave = pty.openpty()
    try:
        # 200 000 steps of the toy loop: a few seconds, so the bar (delayed by 1 s) shows
        process = subprocess.Popen(
            [sys.executable, "-m", "harness", "run", "--plant", str(toy_fmus[0]), "--controller", str(toy_fmus[1]),
             "--dt", "2e-5", "--t-end", "4", "--out", str(tmp_path)],
            stdout=subprocess.DEVNULL, stderr=slave)
        os.close(slave)
        chunks = []
        while True:
            try:
                chunk = os.read(master, 4096)
            except OSError:  # the child closed the terminal
                break
            if not chunk:
                break
            chunks.append(chunk)
        assert process.wait(timeout=300) == 0
    finally:
        os.close(master)
    shown = b"".join(chunks).decode("utf-8", "replace")
    assert "step" in shown and "%" in shown, shown


def test_default_controller_is_the_native_build_when_it_is_there(tmp_path):
    from harness.master.interface import default_controller_fmu
    native, python = tmp_path / "RollingControllerNative.fmu", tmp_path / "RollingController.fmu"
    assert default_controller_fmu(tmp_path) == native  # nothing built: the native one is named
    python.write_bytes(b"")
    assert default_controller_fmu(tmp_path) == python  # only the pythonfmu build there
    native.write_bytes(b"")
    assert default_controller_fmu(tmp_path) == native
