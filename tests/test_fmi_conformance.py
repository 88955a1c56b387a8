"""One FMI conformance suite for every FMU of the project: FMI 2.0 and the FMI 3.0 editions.

The same abuse cases (tests/conformance/fmi_cases.py: the full call-sequence
table, non-finite and huge inputs, bad parameters, bad steps, bad FMU states
and state pointers, value references at every boundary for every get/set
type, wrong types, wrong GUID / interface, a lifecycle leak check, two
instances in two threads) run against each FMU in FMUS.  All cases of one
FMU run in one worker process, one fresh instance each; a case that kills
the process is re-run alone to name it, and the rest go on in a new
process, so a crash is a failed test, not a dead suite.  A crash when the
worker exits (after its last case) fails test_worker_process_exits_cleanly.

Adding an FMU is one line in FMUS (a profile in fmi_cases.PROFILES says what
its inputs, bad parameters and error recipe are).  The FMI 3.0 editions of
the native FMUs have their profiles ("fmi3-...") and cases in
tests/conformance/fmi3_cases.py (the FMI 3.0 call-sequence tables for ME and
CS, bad inputs, parameters, steps, value-reference and type boundaries,
instantiation, serialised states, a leak check over 1000 cycles, two threads),
run by the same worker machinery.
"""
from __future__ import annotations

import importlib
import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import pytest
from fmpy import extract

from tests.conformance import fmi3_cases, fmi_cases

FMI3_PREFIX = "fmi3-"


def _cases_module(profile: str):
    return fmi3_cases if profile.startswith(FMI3_PREFIX) else fmi_cases


def case_ids(profile: str) -> list[str]:
    module = _cases_module(profile)
    return module.case_ids(module.PROFILES[profile])

REPO_ROOT = Path(__file__).resolve().parents[1]
BATCH_TIMEOUT_S = 400


class NotAvailable(Exception):
    """The FMU cannot be built here (its builder is missing): its cases are skipped with the reason."""


def _plant3(out: Path) -> Path:
    from fmu_src.plant.build import build_plant_fmu
    return Path(build_plant_fmu(out, k=5, fmi_version=3))


def _native_controller3(out: Path) -> Path:
    from controller.fmu.native_build import build_native_controller_fmu
    return Path(build_native_controller_fmu(out, k=5, fmi_version=3))


def _plant(out: Path) -> Path:
    from fmu_src.plant.build import build_plant_fmu
    return Path(build_plant_fmu(out, k=5))


def _pythonfmu_controller(out: Path) -> Path:
    from controller.fmu.pythonfmu_build import build_controller_fmu
    return Path(build_controller_fmu(out, k=5))


def _native_controller(out: Path) -> Path:
    # branch native-fmu (issue 9) brings the builder; until it is merged the cases skip
    try:
        module = importlib.import_module("controller.fmu.native_build")
    except ImportError as exc:
        raise NotAvailable(f"the native controller FMU's builder (controller.fmu.native_build) does not exist "
                           f"on this branch yet ({exc})") from None
    build = getattr(module, "build_native_controller_fmu", None)
    if build is None:
        raise NotAvailable("controller.fmu.native_build has no build_native_controller_fmu(out_dir, k)")
    return Path(build(out, k=5))


def _multibody_plant(out: Path) -> Path:
    try:
        import mujoco  # noqa: F401
    except ImportError as exc:
        raise NotAvailable(f"the multibody plant needs mujoco ({exc})") from None
    from fmu_src.multibody.build import build_multibody_fmu
    return Path(build_multibody_fmu(out, k=5))


@dataclass(frozen=True)
class FmuUnderTest:
    profile: str                      # key of fmi_cases.PROFILES (interface, inputs, bad values)
    build: Callable[[Path], Path]     # builds the FMU into a folder, returns its path


FMUS = [
    FmuUnderTest("plant-cs", _plant),
    FmuUnderTest("plant-me", _plant),
    FmuUnderTest("pythonfmu-controller", _pythonfmu_controller),
    FmuUnderTest("native-controller", _native_controller),
    FmuUnderTest("multibody-plant", _multibody_plant),
    FmuUnderTest("fmi3-plant-cs", _plant3),
    FmuUnderTest("fmi3-plant-me", _plant3),
    FmuUnderTest("fmi3-native-controller", _native_controller3),
]

# (profile, case) -> reason: known failures, strict (a fix makes them fail as XPASS).
KNOWN_FAILURES: dict = {}


def _params():
    for fmu in FMUS:
        for case in case_ids(fmu.profile):
            marks = []
            if (fmu.profile, case) in KNOWN_FAILURES:
                marks.append(pytest.mark.xfail(strict=True, reason=KNOWN_FAILURES[(fmu.profile, case)]))
            yield pytest.param(fmu.profile, case, id=f"{fmu.profile}-{case}", marks=marks)


# ---------------------------------------------------------------------------
# building, running the worker
# ---------------------------------------------------------------------------
_BUILT: dict = {}
_RESULTS: dict = {}


def _unzipped(fmu: FmuUnderTest, tmp_path_factory) -> str:
    if fmu.build not in _BUILT:
        try:
            path = fmu.build(tmp_path_factory.mktemp(f"conformance_{fmu.profile}"))
            _BUILT[fmu.build] = extract(str(path), str(tmp_path_factory.mktemp(f"unzipped_{fmu.profile}")))
        except NotAvailable as exc:
            _BUILT[fmu.build] = exc
    built = _BUILT[fmu.build]
    if isinstance(built, NotAvailable):
        pytest.skip(str(built))
    return built


def _run_worker(profile: str, unzip_dir: str, cases: list[str]):
    """(results by case, return code, finished, stderr) of one worker process."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
    try:
        proc = subprocess.run([sys.executable, "-m", _cases_module(profile).__name__, profile, unzip_dir, *cases],
                              cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=BATCH_TIMEOUT_S)
        stdout, stderr, code = proc.stdout, proc.stderr, proc.returncode
    except subprocess.TimeoutExpired as exc:
        stdout = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        stderr, code = f"timed out after {BATCH_TIMEOUT_S} s", None
    results = {}
    for line in stdout.splitlines():
        if line.startswith("RESULT "):
            result = json.loads(line[len("RESULT "):])
            results[result["case"]] = result
    finished = "ALL DONE" in stdout.splitlines()
    return results, code, finished, stderr or ""


def _results_for(profile: str, unzip_dir: str) -> dict:
    if profile in _RESULTS:
        return _RESULTS[profile]
    pending = case_ids(profile)
    results, exit_problems, stray_output = {}, [], []
    while pending:
        got, code, finished, full_stderr = _run_worker(profile, unzip_dir, pending)
        stderr = "\n".join(full_stderr.splitlines()[-15:])
        # the cases print their measurements as MEASURE lines; anything else came from the FMU
        stray_output += [line for line in full_stderr.splitlines()
                         if line.strip() and not line.startswith("MEASURE ") and code == 0]
        results.update(got)
        remaining = [case for case in pending if case not in got]
        if finished and code != 0:
            exit_problems.append(f"worker exited with {code} after its last case:\n{stderr}")
        if not remaining:
            break
        culprit = remaining[0]  # the case running when the process died
        alone, alone_code, alone_finished, alone_stderr = _run_worker(profile, unzip_dir, [culprit])
        if culprit in alone and alone_finished and alone_code == 0:
            results[culprit] = {"case": culprit, "ok": False, "detail": (
                f"the worker process died (exit {code}) during this case after others; alone it "
                f"gives: {alone[culprit]}\n{stderr}")}
        else:
            results[culprit] = {"case": culprit, "ok": False, "detail": (
                f"crashes the process (exit {alone_code if culprit not in alone else code}):\n"
                f"{chr(10).join(alone_stderr.splitlines()[-15:])}")}
        pending = remaining[1:]
    _RESULTS[profile] = {"cases": results, "exit": exit_problems, "stderr": stray_output}
    return _RESULTS[profile]


def _fmu(profile: str) -> FmuUnderTest:
    return next(fmu for fmu in FMUS if fmu.profile == profile)


@pytest.mark.parametrize("profile, case", list(_params()))
def test_fmi_conformance(profile, case, tmp_path_factory):
    unzip_dir = _unzipped(_fmu(profile), tmp_path_factory)
    result = _results_for(profile, unzip_dir)["cases"][case]
    assert result["ok"], result["detail"]


@pytest.mark.parametrize("profile", [fmu.profile for fmu in FMUS])
def test_worker_process_exits_cleanly(profile, tmp_path_factory):
    """No crash at process exit with the FMU loaded (the pythonfmu FMU used to crash here)."""
    unzip_dir = _unzipped(_fmu(profile), tmp_path_factory)
    problems = _results_for(profile, unzip_dir)["exit"]
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("profile", [fmu.profile for fmu in FMUS])
def test_fmu_writes_nothing_to_stderr(profile, tmp_path_factory):
    """Everything an FMU has to say goes through the FMI logger (issue 10: a
    step backwards printed a Python RuntimeWarning on the host's stderr)."""
    unzip_dir = _unzipped(_fmu(profile), tmp_path_factory)
    stray = _results_for(profile, unzip_dir)["stderr"]
    assert not stray, "\n".join(stray[:20])


def test_every_profile_has_cases():
    """The table-driven part really is the full table, and each category is present."""
    for fmu in FMUS:
        ids = case_ids(fmu.profile)
        kinds = {case.partition(":")[0] for case in ids}
        if fmu.profile.startswith(FMI3_PREFIX):
            assert {"sequence", "bad-input", "bad-parameter", "serialized-state", "value-reference",
                    "instantiate", "lifecycle-leak", "two-threads"} <= kinds, fmu.profile
        else:
            assert {"sequence", "bad-input", "bad-parameter", "bad-serialized-state", "state-pointer",
                    "value-reference", "instantiate", "lifecycle-leak", "two-threads"} <= kinds, fmu.profile
        assert sum(case.startswith("sequence:") for case in ids) >= 60, fmu.profile
