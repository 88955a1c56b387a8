"""Where examples/test_my_controller.py gets its FMUs.

PLANT_FMU and CONTROLLER_FMU name them; without those, this repository's
plant and native controller are used: the builds the test suite made earlier
in the same pytest session when there are any (``pytest`` runs tests/ first),
else built once for the session into a temporary folder.
"""
import os
import sys
from pathlib import Path

import pytest


def _built_by_the_test_suite(key):
    support = sys.modules.get("test_harness_support")   # tests/'s build cache, when tests/ ran first
    return getattr(support, "_BUILT", {}).get(key) if support is not None else None


@pytest.fixture(scope="session")
def plant_fmu(tmp_path_factory) -> Path:
    given = os.environ.get("PLANT_FMU")
    if given:
        return Path(given)
    built = _built_by_the_test_suite(("project", 5))
    if built:
        return Path(built[0])
    import build_fmu
    out = tmp_path_factory.mktemp("example_plant")
    build_fmu.main(["--out", str(out), "--only", "plant"])
    return out / "SnakePassiveJoint.fmu"


@pytest.fixture(scope="session")
def controller_fmu(tmp_path_factory) -> Path:
    given = os.environ.get("CONTROLLER_FMU")
    if given:
        return Path(given)
    built = _built_by_the_test_suite(("native_controller", 5))
    if built:
        return Path(built)
    import build_fmu
    out = tmp_path_factory.mktemp("example_controller")
    build_fmu.main(["--out", str(out), "--only", "native-controller"])
    return out / "RollingControllerNative.fmu"
