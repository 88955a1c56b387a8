"""RollingController.fmu in a C host (issue 10): closed_loop_host.c loads libpython,
dlopens the plant and the pythonfmu controller, runs 1 s of the loop, frees
both and exits; it must exit 0 (the FMU of main crashed every such host at
exit: a segfault in pythonfmu's and CasADi's teardown)."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import fmpy
import pytest
from fmpy import extract, read_model_description

HERE = Path(__file__).resolve().parent
HOST_SOURCE = HERE / "closed_loop_host.c"
# value references the host uses (see its main())
PLANT_REFS = {"theta": 0, "psi0": 1, "dtheta": 2, "dpsi0": 3, "u": 8, "s_h": 9}
CONTROLLER_REFS = {"theta": 0, "psi0": 1, "dtheta": 2, "dpsi0": 3, "u": 4, "s_h": 5}


def _libpython() -> Path:
    if not sysconfig.get_config_var("Py_ENABLE_SHARED"):
        pytest.skip("this Python has no shared libpython for a C host to load")
    path = Path(sysconfig.get_config_var("LIBDIR")) / sysconfig.get_config_var("LDLIBRARY")
    if not path.is_file():
        pytest.skip(f"libpython not found at {path}")
    return path


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    from controller.fmu.pythonfmu_build import build_controller_fmu
    from fmu_src.plant.build import build_plant_fmu
    out = tmp_path_factory.mktemp("c_host_fmus")
    plant = extract(str(build_plant_fmu(out, k=5)), str(out / "plant"))
    controller = extract(str(build_controller_fmu(out, k=5)), str(out / "controller"))
    return plant, controller


@pytest.fixture(scope="module")
def host(tmp_path_factory):
    compiler = shutil.which("cc") or shutil.which("gcc")
    if compiler is None:
        pytest.skip("no C compiler")
    binary = tmp_path_factory.mktemp("c_host") / "closed_loop_host"
    subprocess.run([compiler, "-O2", "-Wall", "-Wextra", "-Werror", f"-I{Path(fmpy.__file__).parent / 'c-code'}",
                    str(HOST_SOURCE), "-o", str(binary), "-ldl", "-lm"], check=True, capture_output=True, text=True)
    return binary


def _refs(unzip_dir, names):
    variables = {v.name: v.valueReference for v in read_model_description(unzip_dir).modelVariables}
    return {name: variables[name] for name in names}


def test_host_value_references_match_the_model_descriptions(fmus):
    plant, controller = fmus
    assert _refs(plant, PLANT_REFS) == PLANT_REFS
    assert _refs(controller, CONTROLLER_REFS) == CONTROLLER_REFS


def test_closed_loop_in_a_c_host_runs_and_exits_cleanly(fmus, host):
    plant, controller = fmus
    env = dict(os.environ)
    # the host has no Python of its own: point libpython at this interpreter and its packages
    env["PYTHONHOME"] = sys.base_prefix
    env["PYTHONPATH"] = sysconfig.get_paths()["purelib"]
    command = [str(host), str(_libpython()), plant, read_model_description(plant).guid,
               controller, read_model_description(controller).guid, "1.0", "0.01"]
    outputs = []
    for _ in range(2):  # the old teardown crash was not every run in every host
        run = subprocess.run(command, env=env, capture_output=True, text=True, timeout=120)
        assert run.returncode == 0, f"exit {run.returncode}\n{run.stdout}\n{run.stderr[-3000:]}"
        outputs.append(run.stdout)
    match = re.search(r"t=([\d.]+) theta=(\S+) psi0=(\S+) .* errors=0", outputs[0])
    assert match, outputs[0]
    t, theta, psi0 = (float(v) for v in match.groups())
    assert t == pytest.approx(1.0) and abs(theta) < 0.05 and abs(psi0) < 1.0, outputs[0]
    assert outputs[0] == outputs[1]  # deterministic
