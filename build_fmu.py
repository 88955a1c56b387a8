"""Build the project's FMUs: ``python build_fmu.py [--out build/] [--k 5]``.

Currently the plant, SnakePassiveJoint.fmu (with its FMI cross-check files).
"""
import argparse
from pathlib import Path

from fmu_src.model import DEFAULT_K
from fmu_src.plant_fmu import build_plant_fmu


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("build"), help="output folder (default: build/)")
    parser.add_argument("--k", type=int, default=DEFAULT_K,
                        help=f"index of the passive joint, counted from the head (default: {DEFAULT_K})")
    args = parser.parse_args(argv)
    print(build_plant_fmu(args.out, k=args.k))


if __name__ == "__main__":
    main()
