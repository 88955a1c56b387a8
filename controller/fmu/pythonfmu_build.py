"""Build ``RollingController.fmu`` (FMI 2.0 Co-Simulation, pythonfmu).

The FMU's ``resources/`` folder is self-contained apart from numpy, scipy and
casadi in the host interpreter:

* the slave script ``snake_rolling_controller_slave_<digest>.py``, the
  slave itself as ``..._impl.py`` (this folder's
  ``snake_rolling_controller_fmu_slave_impl.py``) and its support module as
  ``..._support.py`` (fmu_src/pythonfmu_build.build_pythonfmu_fmu; the
  digest keeps builds apart in one host process);
* a copy of the controller package under ``VENDORED_PACKAGE`` (its imports are
  relative, so it works under another name, and the host's own ``controller``
  package, if any, is never touched);
* the controller bundle exported by the library for the passive joint k
  (serialised CasADi functions and the compiled C/GMRES update for this
  platform);
* a manifest with k, the parameter tables and defaults, and the file names;
* the identified model's table (parameter model = 1) as
  ``identified_model.csv`` if the build was given one (--identified-table).

The pythonfmu step runs in a fresh interpreter: the builder imports the slave
and leaves it, and ``sys.path`` entries, behind, which would otherwise shadow
the FMU's own copy when the caller loads the FMU in the same process.

    python -m controller.fmu.pythonfmu_build --out build/ [--k 5] [--identified-table CSV]
"""
from __future__ import annotations

import hashlib
import importlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from controller.fmu import variables as controller_variables
from fmu_src.pythonfmu import build as pythonfmu_build
from fmu_src.model.units import UNIT_EXPONENTS

HERE = Path(__file__).resolve().parent
REPO_ROOT = HERE.parents[1]
DEFAULT_CONTROLLER_PACKAGE = HERE.parent
SLAVE_STEM = "snake_rolling_controller_slave"
SLAVE_IMPLEMENTATION = HERE / "snake_rolling_controller_fmu_slave_impl.py"
FMU_FILE_NAME = "RollingController.fmu"
VENDORED_PACKAGE = "snake_rolling_controller_fmu_lib"
BUNDLE_DIR = "controller_bundle"
MANIFEST_NAME = "rolling_controller_manifest.json"  # read by the slave script
# pythonfmu ships binaries for linux64 and win64; the compiled controller
# update in the bundle is for this platform only, so only its binary is kept.
# Controller settings exposed as FMU parameters (INTERFACES.md, plus terminal_weight).
SETTINGS_NAMES = tuple(controller_variables.SETTINGS)
# pythonfmu's binary is kept beside the FMU's own (the shim) under this name.
PYTHONFMU_BINARY = "RollingController_pythonfmu.so"


class ControllerFmuBuildError(RuntimeError):
    pass


def build_controller_fmu(out_dir, k: int = 5, controller_package=None, identified_table=None) -> Path:
    """Build RollingController.fmu into ``out_dir`` and return its path.

    ``controller_package`` is the folder of the controller package to vendor
    (default: this repository's ``controller/``).  ``identified_table``: the
    table of parameter model = 1 (identified_model.csv or its .json), shipped in
    resources/ (None: none; model = 1 is then an error at initialisation).
    """
    out_dir = Path(out_dir).resolve()
    command = [sys.executable, "-m", "controller.fmu.pythonfmu_build", "--out", str(out_dir), "--k", str(k)]
    if controller_package is not None:
        command += ["--controller-package", str(Path(controller_package).resolve())]
    if identified_table is not None:
        command += ["--identified-table", str(Path(identified_table).resolve())]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
    result = subprocess.run(command, cwd=REPO_ROOT, env=env, capture_output=True, text=True)
    if result.returncode != 0:
        raise ControllerFmuBuildError(
            f"building {FMU_FILE_NAME} failed (exit {result.returncode}):\n"
            f"{result.stdout}\n{result.stderr}")
    return out_dir / FMU_FILE_NAME


def _vendor_package(source: Path, target: Path):
    """Copy the controller package without the FMU builder (this folder) and caches."""
    def ignore(folder, names):
        skipped = {name for name in names if name == "__pycache__" or name.endswith(".pyc")}
        if Path(folder).resolve() == source.resolve() and "fmu" in names:
            skipped.add("fmu")
        return skipped
    shutil.copytree(source, target, ignore=ignore)


def _robot_parameter_names():
    from fmu_src.model.snake_model import PARAMETERS
    return [p.name for p in PARAMETERS]


def _export_bundle(staging: Path, k: int) -> dict:
    """Export the controller bundle with the vendored copy itself (so the
    compiled update's key matches the code that will load it).  Returns the
    FMU parameters' defaults and the default step size for the manifest."""
    from fmu_src.model.snake_model import SnakeModel
    sys.path.insert(0, str(staging))
    try:
        library = importlib.import_module(VENDORED_PACKAGE)
        model = SnakeModel(k=k)
        controller = library.RollingController.from_model(model, library.ControllerSettings())
        controller.export_bundle(staging / BUNDLE_DIR)
        settings = controller.settings  # defaults with the schedule resolved for k
        defaults = {name: getattr(settings, name) for name in SETTINGS_NAMES}
        default_step_size = library.RECOMMENDED_SAMPLING_PERIOD
    finally:
        sys.path.remove(str(staging))
    return {"settings_defaults": defaults, "default_step_size": default_step_size}


def _tree_digest(*folders: Path) -> str:
    """Hash of file names and contents: tells one build's vendored code from another's."""
    digest = hashlib.sha256()
    for folder in folders:
        for path in sorted(p for p in folder.rglob("*") if p.is_file() and "__pycache__" not in p.parts):
            digest.update(str(path.relative_to(folder)).encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def _build_in_this_process(out_dir: Path, k: int, controller_package: Path, identified_table=None) -> Path:
    import casadi
    from controller.fmu.native_build import IDENTIFIED_TABLE_NAME, identified_table_text
    table_text = None if identified_table is None else identified_table_text(identified_table)

    out_dir.mkdir(parents=True, exist_ok=True)
    fmu_path = out_dir / FMU_FILE_NAME
    with tempfile.TemporaryDirectory(prefix="rolling_controller_fmu_") as tmp:
        staging = Path(tmp)
        _vendor_package(controller_package, staging / VENDORED_PACKAGE)
        exported = _export_bundle(staging, k)
        manifest = {
            "k": k,
            "build_id": _tree_digest(staging / VENDORED_PACKAGE, staging / BUNDLE_DIR),
            "vendored_package": VENDORED_PACKAGE,
            "bundle_dir": BUNDLE_DIR,
            **exported,
            "robot_parameters": _robot_parameter_names(),
            "variables": controller_variables.as_manifest(controller_variables.controller_variables(k)),
            "casadi_version": casadi.__version__,
            "platform": f"{platform.system()}-{platform.machine()}",
            "identified_table": IDENTIFIED_TABLE_NAME,  # the slave looks for it there (model = 1)
        }
        pythonfmu_build.write_manifest(staging / MANIFEST_NAME, PYTHONFMU_BINARY, UNIT_EXPONENTS, manifest,
                                       ControllerFmuBuildError)
        project_files = [staging / VENDORED_PACKAGE, staging / BUNDLE_DIR, staging / MANIFEST_NAME]
        if table_text is not None:
            (staging / IDENTIFIED_TABLE_NAME).write_text(table_text, encoding="utf-8")
            project_files.append(staging / IDENTIFIED_TABLE_NAME)
        # the shim (fmu_src/pythonfmu/shim/fmi2_shim.c, shared with the multibody plant) becomes the
        # FMU's binary, pythonfmu's binary moves beside it as PYTHONFMU_BINARY
        pythonfmu_build.build_pythonfmu_fmu(
            fmu_path, staging, pythonfmu_build.slave_stem(SLAVE_STEM, SLAVE_IMPLEMENTATION, manifest["build_id"]),
            SLAVE_IMPLEMENTATION, project_files,
            PYTHONFMU_BINARY, "numpy, scipy, casadi", "controller/fmu/pythonfmu_build.py", ControllerFmuBuildError)
    return fmu_path


def main(argv=None):
    parser = pythonfmu_build.command_line(FMU_FILE_NAME)
    parser.add_argument("--controller-package", default=str(DEFAULT_CONTROLLER_PACKAGE),
                        help="controller package folder to vendor (default: this repository's)")
    parser.add_argument("--identified-table", type=Path,
                        help="identified_model.csv (or .json) of fmu_src/multibody/identification.py, "
                             "shipped for parameter model = 1")
    args = parser.parse_args(argv)
    path = _build_in_this_process(Path(args.out).resolve(), args.k, Path(args.controller_package),
                                  args.identified_table)
    print(path)


if __name__ == "__main__":
    main()
