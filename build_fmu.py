"""Build the project's FMUs: ``python build_fmu.py [--out build/] [--k 5] [--only WHICH] [--fmi-version 2,3] [structure options]``.

Four FMUs, all unless --only names one:
- plant: SnakePassiveJoint.fmu (native C, ME + CS) with its FMI cross-check files;
- controller: RollingController.fmu (pythonfmu: needs Python with numpy, scipy, casadi in the host);
- native-controller: RollingControllerNative.fmu (native C, CS only, no Python at run time);
- multibody: SnakeMultibodyPlant.fmu (pythonfmu + MuJoCo, CS: the whole robot, for validation).

--platforms linux64,win64,aarch64-linux: binaries of the two native FMUs
(plant, native-controller) for these platforms, cross-compiled from each
FMU's sources/all.c (default: every platform whose compiler is installed;
linux64 always). The pythonfmu FMUs run in the importer's Python: linux64 only.
The native ones (plant, native-controller) come in two editions from the
same sources: FMI 2.0 into --out, FMI 3.0 into --out/fmi3 (--fmi-version
picks them, default both); the pythonfmu ones are FMI 2.0 only.

The native controller's structure is fixed at build time (--n-horizon, --kmax,
--u-max; default: the controller's defaults; --derivative: the C/GMRES update,
default lean); a parameter set to another value gets fmi2Error naming the
built one.
"""
import argparse
import sys
from pathlib import Path

from controller.fmu.pythonfmu_build import build_controller_fmu
from controller.core.codegen import DERIVATIVES
from controller.fmu.native_build import FMU_DERIVATIVE, build_native_controller_fmu
from fmu_src.fmi import platforms
from fmu_src.model.snake_model import DEFAULT_K
from fmu_src.plant.build import build_plant_fmu

FMUS = ("plant", "controller", "native-controller", "multibody")
FMI3_SUBFOLDER = "fmi3"


def edition_folder(out: Path, fmi_version: int) -> Path:
    """Where the FMI ``fmi_version`` edition of a native FMU goes."""
    return out if fmi_version == 2 else out / FMI3_SUBFOLDER


def fmi_versions(text: str) -> tuple[int, ...]:
    versions = tuple(sorted({int(v) for v in text.split(",") if v.strip()}))
    if not versions or any(v not in (2, 3) for v in versions):
        raise argparse.ArgumentTypeError(f"expected 2, 3 or 2,3, got {text!r}")
    return versions


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("build"), help="output folder (default: build/)")
    parser.add_argument("--k", type=int, default=DEFAULT_K,
                        help=f"index of the passive joint, counted from the head (default: {DEFAULT_K})")
    parser.add_argument("--only", choices=FMUS, help="build just this FMU")
    parser.add_argument("--platforms", metavar="LIST",
                        help="comma-separated platforms of the native FMUs' binaries: "
                             f"{', '.join(platforms.PLATFORMS)} (default: every one whose compiler is installed; "
                             f"{platforms.HOST_PLATFORM} always); the pythonfmu FMUs are linux64 only")
    parser.add_argument("--fmi-version", type=fmi_versions, default=(2, 3), metavar="2,3",
                        help="editions of the native FMUs: 2 (into --out), 3 (into --out/fmi3) or 2,3 (default); "
                             "the pythonfmu FMUs are built when 2 is among them")
    native = parser.add_argument_group("structure of the native controller (fixed in the binary)")
    native.add_argument("--n-horizon", type=int, help="NMPC horizon steps N (default: the controller's, 15)")
    native.add_argument("--kmax", type=int, help="GMRES iterations per update (default: the controller's, 5)")
    native.add_argument("--u-max", type=float,
                        help="0: unbounded input (default); > 0: bounded build, this the default bound (rad/s2)")
    native.add_argument("--derivative", choices=DERIVATIVES,
                        help=f"C/GMRES update (default: {FMU_DERIVATIVE}: >= 5x cheaper than exact with its optimality; "
                             "exact: the reference, 5x slower)")
    parser.add_argument("--identified-table", type=Path, metavar="CSV",
                        help="both controller FMUs ship this identified model (identified_model.csv of "
                             "python -m fmu_src.multibody.identification) for their parameter model = 1")
    args = parser.parse_args(argv)
    if args.n_horizon is not None and args.n_horizon < 1 or args.kmax is not None and args.kmax < 1 \
            or args.u_max is not None and not args.u_max >= 0:
        parser.exit(2, "build_fmu.py: error: --n-horizon and --kmax must be >= 1, --u-max >= 0\n")
    try:
        chosen = platforms.parse_platforms(args.platforms)
    except ValueError as exc:
        parser.exit(2, f"build_fmu.py: error: --platforms: {exc}\n")
    with platforms.targets(chosen):
        build(args)


def build(args):
    for version in args.fmi_version:
        if args.only in (None, "plant"):
            print(build_plant_fmu(edition_folder(args.out, version), k=args.k, fmi_version=version))
        if args.only in (None, "native-controller"):
            print(build_native_controller_fmu(edition_folder(args.out, version), k=args.k, n_horizon=args.n_horizon,
                                              kmax=args.kmax, u_max=args.u_max, derivative=args.derivative,
                                              fmi_version=version, identified_table=args.identified_table))
    if 2 not in args.fmi_version:
        return
    if args.only in (None, "controller"):
        print(build_controller_fmu(args.out, k=args.k, identified_table=args.identified_table))
    if args.only in (None, "multibody"):
        from fmu_src.multibody.build import build_multibody_fmu  # needs mujoco at build time only here
        print(build_multibody_fmu(args.out, k=args.k))


if __name__ == "__main__":
    sys.exit(main())
