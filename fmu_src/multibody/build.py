"""Build ``SnakeMultibodyPlant.fmu`` (FMI 2.0 Co-Simulation, pythonfmu, MuJoCo inside).

    python -m fmu_src.multibody.build --out build/ [--k 5]

The FMU's resources hold the slave script ``snake_multibody_plant_slave_<digest>.py``,
the slave itself beside it (``..._impl.py``, from ``snake_multibody_plant_slave.py``)
and its support module (``..._support.py``; fmu_src/pythonfmu_build.build_pythonfmu_fmu;
the digest keeps builds apart in one host process), a copy of
``snake_multibody_core.py`` and a manifest (k, the variable tables of ``variables.py``,
parameter table, units).
The FMU's binary is the strict C front ``fmu_src/pythonfmu/shim/fmi2_shim.c``
(compiled here for this FMU), pythonfmu's binary beside it.  It runs in Python
hosts (fmpy) whose interpreter has numpy and mujoco, and in C hosts that
preload libpython.  The pythonfmu step runs in a fresh interpreter so the
builder's imports do not linger in the caller's.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from fmu_src.pythonfmu import build as pythonfmu_build

HERE = Path(__file__).resolve().parent
REPO_ROOT = HERE.parents[1]
FMU_FILE_NAME = "SnakeMultibodyPlant.fmu"
SLAVE_IMPLEMENTATION = HERE / "snake_multibody_plant_slave.py"
SLAVE_STEM = "snake_multibody_plant_slave"
CORE_SCRIPT = HERE / "snake_multibody_core.py"
VARIABLES_SCRIPT = HERE / "variables.py"
MANIFEST_NAME = "snake_multibody_plant_manifest.json"
# pythonfmu's binary is kept beside the FMU's own (the shim) under this name.
PYTHONFMU_BINARY = "SnakeMultibodyPlant_pythonfmu.so"
# units of the multibody parameters beyond the project's table (fmu_src/model/units.py)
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
    from fmu_src.multibody.snake_multibody_core import DEFAULTS
    from fmu_src.model.units import UNIT_EXPONENTS

    pythonfmu_build.this_platform(MultibodyFmuBuildError)  # refused before any work where pythonfmu has no binary
    if k < 2:
        raise MultibodyFmuBuildError(f"--k must be at least 2, got {k}")
    out_dir.mkdir(parents=True, exist_ok=True)
    fmu_path = out_dir / FMU_FILE_NAME
    from fmu_src.multibody import variables

    sources = (CORE_SCRIPT, pythonfmu_build.SLAVE_SCRIPT, pythonfmu_build.SUPPORT_MODULE, SLAVE_IMPLEMENTATION,
               VARIABLES_SCRIPT)
    build_id = hashlib.sha256(b"".join(p.read_bytes() for p in sources) + str(k).encode()).hexdigest()[:16]
    stem = pythonfmu_build.slave_stem(SLAVE_STEM, SLAVE_IMPLEMENTATION, build_id)
    with tempfile.TemporaryDirectory(prefix="snake_multibody_fmu_") as tmp:
        staging = Path(tmp)
        shutil.copy2(CORE_SCRIPT, staging / CORE_SCRIPT.name)
        manifest = {
            "k": k,
            "build_id": build_id,
            **variables.as_manifest(),
            "parameters": {name: list(v) for name, v in DEFAULTS.items()},
            "defaults": {name: v[0] for name, v in DEFAULTS.items()},
        }
        pythonfmu_build.write_manifest(staging / MANIFEST_NAME, PYTHONFMU_BINARY, {**UNIT_EXPONENTS, **EXTRA_UNITS},
                                       manifest, MultibodyFmuBuildError)
        pythonfmu_build.build_pythonfmu_fmu(
            fmu_path, staging, stem, SLAVE_IMPLEMENTATION, [staging / CORE_SCRIPT.name, staging / MANIFEST_NAME],
            PYTHONFMU_BINARY, "numpy, mujoco", "fmu_src/multibody/build.py", MultibodyFmuBuildError)
    return fmu_path


def main(argv=None):
    args = pythonfmu_build.command_line(FMU_FILE_NAME).parse_args(argv)
    try:
        print(_build_in_this_process(Path(args.out).resolve(), args.k))
    except MultibodyFmuBuildError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
