"""A user's first run on the multibody plant: ``harness run --mode nmpc --plant SnakeMultibodyPlant.fmu
--plant-interface cs`` with the FMU's defaults.  NMPC loses the head on this robot within a second;
what it commands then (1e5 rad/s2) diverged MuJoCo at t = 2.46 s with a 0.5 ms internal step and
no roll limits.  The defaults (0.25 ms, roll limits 100 rad/s2 and 10 rad/s) carry the run to its end."""
import json
import subprocess
import sys

import pytest

pytest.importorskip("mujoco")

from test_harness_support import native_controller_fmu  # noqa: E402


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    from fmu_src.multibody.build import build_multibody_fmu
    base = tmp_path_factory.getbasetemp()
    controller = native_controller_fmu(base / "harness_fmus", k=5)
    if controller is None:
        pytest.skip("no native controller FMU builder")
    return build_multibody_fmu(base / "multibody_fmu"), controller


def _first_run(fmus, out, t_end):
    plant, controller = fmus
    proc = subprocess.run([sys.executable, "-m", "harness", "run", "--mode", "nmpc", "--plant", str(plant),
                           "--controller", str(controller), "--plant-interface", "cs", "--t-end", str(t_end),
                           "--out", str(out)], capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads((out / "metrics.json").read_text())


def test_first_run_passes_where_the_old_defaults_diverged(fmus, tmp_path):
    """3 s: past the old failure at 2.46 s, with the head long lost (the run's commands are the
    ones that diverged MuJoCo before)."""
    m = _first_run(fmus, tmp_path, 3.0)
    assert m["n_steps"] == 3000 and m["control_lost"]


@pytest.mark.slow
def test_first_run_lasts_the_paper_s_10_s(fmus, tmp_path):
    m = _first_run(fmus, tmp_path, 10.0)
    assert m["n_steps"] == 10000
