"""Command line of the harness.

Every failure a user can cause (bad option, missing file, invalid parameter)
ends with exit status 2 and one readable line on stderr, no traceback.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


class UserError(Exception):
    """An error caused by the command's input, reported as one line."""


def _cmd_controllability(args) -> None:
    from fmu_src.model import SnakeModel
    from harness.controllability import write_controllability

    model = SnakeModel(k=args.k)
    summary = write_controllability(Path(args.out), model, n_points=args.points)
    print(json.dumps(summary, indent=2))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m harness",
                                     description="Snake-robot rolling control: FMU harness")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("controllability", help="uniform controllability along the gait (Figs. 10-11)")
    p.add_argument("--out", default="out", help="output folder (default: out)")
    p.add_argument("--k", type=int, default=5, help="passive joint index (default 5)")
    p.add_argument("--points", type=int, default=400, help="number of s_h samples (default 400)")
    p.set_defaults(func=_cmd_controllability)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except (UserError, ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0
