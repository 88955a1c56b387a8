"""Build the project's FMUs: ``python build_fmu.py [--out build/] [--k 5] [--only plant|controller]``.

The plant, SnakePassiveJoint.fmu (with its FMI cross-check files), and the
controller, RollingController.fmu (pythonfmu); both unless --only names one.
"""
import argparse
from pathlib import Path

from controller.fmu.build import build_controller_fmu
from fmu_src.model import DEFAULT_K
from fmu_src.plant_fmu import build_plant_fmu


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("build"), help="output folder (default: build/)")
    parser.add_argument("--k", type=int, default=DEFAULT_K,
                        help=f"index of the passive joint, counted from the head (default: {DEFAULT_K})")
    parser.add_argument("--only", choices=("plant", "controller"), help="build just this FMU")
    args = parser.parse_args(argv)
    if args.only in (None, "plant"):
        print(build_plant_fmu(args.out, k=args.k))
    if args.only in (None, "controller"):
        print(build_controller_fmu(args.out, k=args.k))


if __name__ == "__main__":
    main()
