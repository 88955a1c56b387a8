"""Build ``SnakeMultibodyPlant.fmu`` (FMI 2.0 Co-Simulation, pythonfmu, MuJoCo inside).

    python -m fmu_src.multibody.build --out build/ [--k 5]

The FMU's resources hold the slave script, a copy of ``snake_multibody_core.py``
and a manifest (k, parameter table, units).  It runs in Python hosts (fmpy)
whose interpreter has numpy and mujoco.  The pythonfmu step runs in a
fresh interpreter so the builder's imports do not linger in the caller's.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from fmu_src import pythonfmu_build

HERE = Path(__file__).resolve().parent
REPO_ROOT = HERE.parents[1]
FMU_FILE_NAME = "SnakeMultibodyPlant.fmu"
SLAVE_SCRIPT = HERE / "snake_multibody_plant_slave.py"
CORE_SCRIPT = HERE / "snake_multibody_core.py"
MANIFEST_NAME = "snake_multibody_plant_manifest.json"
# units of the multibody parameters beyond the project's table (fmu_src/units.py)
EXTRA_UNITS = {"N.m/rad": {"kg": 1, "m": 2, "s": -2, "rad": -1}, "kg.m2": {"kg": 1, "m": 2}}


class MultibodyFmuBuildError(RuntimeError):
    pass


def build_multibody_fmu(out_dir, k: int = 5) -> Path:
    """Build the FMU into ``out_dir`` (in a fresh interpreter) and return its path."""
    out_dir = Path(out_dir).resolve()
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
    result = subprocess.run([sys.executable, "-m", "fmu_src.multibody.build", "--out", str(out_dir),
                             "--k", str(k)], cwd=REPO_ROOT, env=env, capture_output=True, text=True)
    if result.returncode != 0:
        raise MultibodyFmuBuildError(f"building {FMU_FILE_NAME} failed (exit {result.returncode}):\n"
                                     f"{result.stdout}\n{result.stderr}")
    return out_dir / FMU_FILE_NAME


def _build_in_this_process(out_dir: Path, k: int) -> Path:
    from fmpy.validation import validate_fmu
    from pythonfmu import FmuBuilder

    from fmu_src.multibody.snake_multibody_core import DEFAULTS
    from fmu_src.units import UNIT_EXPONENTS

    this_platform = pythonfmu_build.this_platform(MultibodyFmuBuildError)
    if k < 2:
        raise MultibodyFmuBuildError(f"--k must be at least 2, got {k}")
    out_dir.mkdir(parents=True, exist_ok=True)
    fmu_path = out_dir / FMU_FILE_NAME
    with tempfile.TemporaryDirectory(prefix="snake_multibody_fmu_") as tmp:
        staging = Path(tmp)
        shutil.copy2(CORE_SCRIPT, staging / CORE_SCRIPT.name)
        manifest = {
            "k": k,
            "build_id": hashlib.sha256(CORE_SCRIPT.read_bytes() + SLAVE_SCRIPT.read_bytes()
                                       + str(k).encode()).hexdigest()[:16],
            "binary_platform": this_platform,
            "parameters": {name: list(v) for name, v in DEFAULTS.items()},
            "defaults": {name: v[0] for name, v in DEFAULTS.items()},
            "unit_exponents": {**UNIT_EXPONENTS, **EXTRA_UNITS},
        }
        (staging / MANIFEST_NAME).write_text(json.dumps(manifest, indent=1), encoding="utf-8")
        script = staging / SLAVE_SCRIPT.name
        shutil.copy2(SLAVE_SCRIPT, script)
        FmuBuilder.build_FMU(script, dest=fmu_path,
                             project_files=[staging / CORE_SCRIPT.name, staging / MANIFEST_NAME],
                             needsExecutionTool=False, canGetAndSetFMUstate=True,
                             canHandleVariableCommunicationStepSize=True)
    pythonfmu_build.keep_only_platform(fmu_path, this_platform)
    problems = validate_fmu(str(fmu_path))
    if problems:
        raise MultibodyFmuBuildError(f"{fmu_path} fails fmpy validation:\n" + "\n".join(problems))
    return fmu_path


def main(argv=None):
    parser = argparse.ArgumentParser(description=f"Build {FMU_FILE_NAME} with pythonfmu")
    parser.add_argument("--out", default="build", help="output folder (default: build/)")
    parser.add_argument("--k", type=int, default=5, help="passive joint index (default: 5)")
    args = parser.parse_args(argv)
    try:
        print(_build_in_this_process(Path(args.out).resolve(), args.k))
    except MultibodyFmuBuildError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
