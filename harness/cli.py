"""Command line of the harness.

Every failure a user can cause (bad option, missing file, invalid parameter,
an FMU rejecting its input) ends with exit status 2 and one readable line on
stderr, no traceback.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


class UserError(Exception):
    """An error caused by the command's input, reported as one line."""


class _Parser(argparse.ArgumentParser):
    """argparse, but its errors are one line like ours (no usage block)."""

    def error(self, message):
        print(f"error: {message} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(2)


MODES = {"nslqc": 0, "nmpc": 1}


def _cmd_controllability(args) -> None:
    from fmu_src.model.snake_model import SnakeModel
    from harness.paper.controllability import write_controllability

    model = SnakeModel(k=args.k)
    summary = write_controllability(Path(args.out), model, n_points=args.points)
    print(json.dumps(summary, indent=2))


def parse_params(items: list[str] | None) -> dict[str, float]:
    """``["q_theta=1e7", ...]`` -> ``{"q_theta": 1e7}``."""
    params = {}
    for item in items or []:
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise UserError(f"--param expects NAME=VALUE, got {item!r}")
        try:
            value = float(text)
        except ValueError:
            raise UserError(f"--param {name}: {text!r} is not a number") from None
        if not math.isfinite(value):
            raise UserError(f"--param {name}: value must be finite, got {text!r}")
        params[name] = value
    return params


def _run_config(args, params):
    from harness.master.cosim import RunConfig
    return RunConfig(dt=args.dt, t_end=args.t_end, params=params,
                     plant_interface=args.plant_interface, rtol=args.rtol,
                     s_h_hold=args.s_h_hold, coupling=args.coupling,
                     label=f"run {args.mode or ''}".strip())


def _open_fmus(args):
    """(plant, controller, params) from the common options; option errors before any FMU is opened."""
    from harness.master.interface import parse_mapping, read_fmu

    params = parse_params(args.param)
    _run_config(args, params).validate()
    plant = read_fmu(args.plant, "plant", parse_mapping(args.plant_map, "plant"))
    controller = read_fmu(args.controller, "controller", parse_mapping(args.controller_map, "controller"))
    if args.mode is not None:
        if not controller.has("mode", "parameter"):
            raise UserError(f"--mode {args.mode}: controller FMU {controller.path.name} has no 'mode' "
                            f"parameter (leave --mode out for a controller with one law)")
        params.setdefault("mode", float(MODES[args.mode]))
    return plant, controller, params


def _cmd_run(args) -> None:
    from harness.master.cosim import run_cosimulation
    from harness.master.results import plot_runs, run_summary, write_csv, write_metrics

    plant, controller, params = _open_fmus(args)
    config = _run_config(args, params)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    trace = open(args.trace_fmi, "w") if args.trace_fmi else None
    if trace is not None:
        config.fmi_call_logger = lambda line: trace.write(line + "\n")
    try:
        result = run_cosimulation(plant, controller, config)
    finally:
        if trace is not None:
            trace.close()
    write_csv(out / "result.csv", result.data)
    summary = run_summary(result, config, plant.path, controller.path)
    summary["mode"] = args.mode
    write_metrics(out / "metrics.json", summary)
    label = args.mode.upper() if args.mode else controller.path.stem
    plot_runs(out / "result.png", [(label, result.data, "-")],
              f"{label}: {plant.path.name} + {controller.path.name}, dt = {args.dt:g} s")
    print(json.dumps(summary, indent=2))


def _cmd_ssp(args) -> None:
    from harness.master.cosim import route_parameters
    from harness.interop.ssp import check_ssp, write_ssp

    plant, controller, params = _open_fmus(args)
    plant_params, controller_params = route_parameters(params, plant, controller)
    out = Path(args.out)
    path = write_ssp(out, plant, controller, plant_params, controller_params, args.t_end, args.dt)
    print(f"wrote {path}")
    if args.no_check:
        return
    report = check_ssp(path, plant, controller, params, args.dt, args.t_end)
    with open(out / "ssp_check.json", "w") as fh:
        json.dump(report, fh, indent=2)
    same, default = report["vs_harness_same_coupling"], report["vs_harness_default"]
    print(f"fmpy.ssp.simulation.simulate_ssp, {same['steps_compared']} "
          f"steps of {args.dt:g} s: max |theta difference| {same['max_abs_diff_theta']:.3g} rad against the "
          f"harness with the same coupling ({report['harness_same_coupling']}; tolerance "
          f"{report['tolerance_theta_rad']:g} rad), {default['max_abs_diff_theta']:.3g} rad against the "
          f"harness default ({report['harness_default']})")
    if not report["matches"]:
        raise UserError(f"the SSP run differs from the harness by {same['max_abs_diff_theta']:.3g} rad in theta, "
                        f"more than {report['tolerance_theta_rad']:g} rad (see {out / 'ssp_check.json'})")


def _cmd_paper(args) -> None:
    from harness.paper.report import run_paper

    if not (args.dt > 0):
        raise UserError(f"--dt must be a positive number of seconds, got {args.dt:g}")
    result = run_paper(Path(args.out), args.plant, args.controller, dt=args.dt, t_end=args.t_end,
                       plant_interface=args.plant_interface, rtol=args.rtol, beyond_paper=args.beyond_paper)
    for row in result["claims"]:
        print(f"[{'holds' if row['holds'] else 'FAILS'}] {row['section']} {row['claim']}: {row['measured']}")
    for label, m in (result["beyond_paper"] or {}).items():
        print(f"[beyond the paper] {label}: max |theta| {m['max_abs_theta']:.4g} rad, max |psi0 - psi0_d| "
              f"{m['max_abs_psi0_error']:.4g} rad, controller CPU {m['controller_cpu_s']:.4g} s")
    print(f"{result['claims_holding']} of {result['claims_total']} claims hold; report: {Path(args.out) / 'report.md'}")


def _cmd_bench(args) -> None:
    from harness.bench import run_bench

    if not (args.dt > 0):
        raise UserError(f"--dt must be a positive number of seconds, got {args.dt:g}")
    if not (args.t_end > 0):
        raise UserError(f"--t-end must be positive, got {args.t_end:g}")
    others = [] if args.no_compare else [p for p in (args.compare_controller or [_other_build(args.controller)])
                                         if p is not None]
    summary = run_bench(args.plant, args.controller, dt=args.dt, t_end=args.t_end,
                        log=lambda line: print(line, flush=True), other_controllers=others)
    if args.json:
        print(json.dumps(summary, separators=(",", ":")))


def _cmd_validate(args) -> None:
    from harness.validate.report import command
    command(args)


def _other_build(controller: Path) -> Path | None:
    """The other controller build (native <-> pythonfmu) beside ``controller``, if it is there."""
    from harness.master.interface import NATIVE_CONTROLLER_FMU, PYTHONFMU_CONTROLLER_FMU
    names = {NATIVE_CONTROLLER_FMU.name: PYTHONFMU_CONTROLLER_FMU.name,
             PYTHONFMU_CONTROLLER_FMU.name: NATIVE_CONTROLLER_FMU.name}
    other = Path(controller).with_name(names[Path(controller).name]) if Path(controller).name in names else None
    return other if other is not None and other.is_file() else None


def _add_fmu_and_time_options(p, t_end_help: str = "stop time in s (default 10, the paper's)") -> None:
    """--plant, --controller, --dt, --t-end: common to every closed-loop command."""
    from harness.master.interface import (DEFAULT_PLANT_FMU, NATIVE_CONTROLLER_FMU, PYTHONFMU_CONTROLLER_FMU,
                                   default_controller_fmu)
    p.add_argument("--plant", type=Path, default=DEFAULT_PLANT_FMU,
                   help=f"plant FMU (default {DEFAULT_PLANT_FMU})")
    p.add_argument("--controller", type=Path, default=default_controller_fmu(),
                   help=f"controller FMU (default {NATIVE_CONTROLLER_FMU}, the native one; "
                        f"{PYTHONFMU_CONTROLLER_FMU} when only that one is built)")
    p.add_argument("--dt", type=float, default=1e-3, help="communication step in s (default 0.001)")
    p.add_argument("--t-end", type=float, default=10.0, help=t_end_help)


def _add_run_options(p) -> None:
    _add_fmu_and_time_options(p)
    p.add_argument("--param", action="extend", nargs="+", metavar="NAME=VALUE",
                   help="set a parameter (or a plant state's start value) in every FMU that has it")
    p.add_argument("--plant-interface", choices=("me", "cs"), default=None,
                   help="integrate the plant as Model Exchange with CVode (default when it has ME) "
                        "or step its Co-Simulation interface")
    p.add_argument("--rtol", type=float, default=1e-12,
                   help="CVode tolerance for an ME plant, relative and (x nominal) absolute (default 1e-12)")
    p.add_argument("--s-h-hold", choices=("zoh", "auto"), default="zoh",
                   help="zoh (default): s_h held over each step like u, as an FMI importer does; "
                        "auto: s_h as a ramp over each step when the controller tells its rate "
                        "(s_h_rate output or schedule parameters), else held")
    p.add_argument("--coupling", choices=("gauss-seidel", "jacobi"), default="gauss-seidel",
                   help="gauss-seidel (default): the plant gets the command computed at the same instant; "
                        "jacobi: one step later, as fmpy's SSP master")
    p.add_argument("--plant-map", action="extend", nargs="+", metavar="NAME=FMU_NAME",
                   help="plant variable playing an interface role, e.g. theta=q_passive")
    p.add_argument("--controller-map", action="extend", nargs="+", metavar="NAME=FMU_NAME",
                   help="controller variable playing an interface role, e.g. u=roll_acc")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="python -m harness",
                     description="Snake-robot rolling control: FMU co-simulation harness")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("controllability", help="uniform controllability along the gait (Figs. 10-11)")
    p.add_argument("--out", default="out", help="output folder (default: out)")
    p.add_argument("--k", type=int, default=5, help="passive joint index (default 5)")
    p.add_argument("--points", type=int, default=400, help="number of s_h samples (default 400)")
    p.set_defaults(func=_cmd_controllability)

    p = sub.add_parser("run", help="one closed-loop co-simulation of a plant FMU and a controller FMU")
    p.add_argument("--mode", choices=tuple(MODES), default=None,
                   help="controller law (sets the controller FMU's 'mode' parameter); "
                        "default: the FMU's own default")
    _add_run_options(p)
    p.add_argument("--out", required=True, help="output folder: result.csv, metrics.json, result.png")
    p.add_argument("--trace-fmi", type=Path, metavar="FILE",
                   help="write every FMI call of both FMUs to FILE, one line each (fmpy's fmiCallLogger; slow)")
    p.set_defaults(func=_cmd_run)

    p = sub.add_parser("ssp", help="write SnakeRollingSystem.ssp (both FMUs, connections, parameters) "
                                   "and check it with fmpy.ssp")
    p.add_argument("--mode", choices=tuple(MODES), default=None,
                   help="controller law stored in the SSP's parameter set (default: the FMU's own)")
    _add_run_options(p)
    p.add_argument("--no-check", action="store_true", help="only write the SSP, do not run it")
    p.add_argument("--out", required=True, help="output folder: SnakeRollingSystem.ssp, ssp_check.json")
    p.set_defaults(func=_cmd_ssp)

    p = sub.add_parser("paper", help="the paper's Section 5 (Figs. 10-13) with both FMUs, and report.md")
    p.add_argument("--out", default="out", help="output folder (default: out)")
    _add_fmu_and_time_options(p)
    p.add_argument("--plant-interface", choices=("me", "cs"), default=None,
                   help="plant as Model Exchange with CVode (default) or Co-Simulation")
    p.add_argument("--rtol", type=float, default=1e-12, help="CVode tolerance for an ME plant (default 1e-12)")
    p.add_argument("--beyond-paper", action="store_true",
                   help="also the real-time iteration (mode 2) beside C/GMRES on Fig. 13, in the controller "
                        "library's loop (a section of report.md)")
    p.set_defaults(func=_cmd_paper)

    p = sub.add_parser("bench", help="controller timing, co-simulation wall time and FMU overheads")
    p.add_argument("--json", action="store_true", help="end with one line holding all figures as JSON")
    _add_fmu_and_time_options(p, t_end_help="length of the co-simulation runs in s (default 10, the paper's; "
                                            "the controllers' own figures always cover 10 s)")
    p.add_argument("--compare-controller", type=Path, action="append", metavar="FMU",
                   help="another controller FMU to measure the same way, CS plant (default: the other build "
                        "beside --controller, native or pythonfmu, when it is there)")
    p.add_argument("--no-compare", action="store_true", help="measure --controller only")
    p.set_defaults(func=_cmd_bench)

    p = sub.add_parser("validate", help="the controllers on the multibody (MuJoCo) plant vs the simplified one")
    p.add_argument("--out", required=True, help="output folder: report.md, figures, runs/")
    _add_fmu_and_time_options(p)
    p.add_argument("--multibody", type=Path, default=Path("build") / "SnakeMultibodyPlant.fmu",
                   help="multibody plant FMU (default build/SnakeMultibodyPlant.fmu; "
                        "python -m fmu_src.multibody.build --out build/)")
    p.add_argument("--no-sweep", action="store_true", help="leave out the ground friction / servo stiffness sweep")
    p.add_argument("--no-goal", action="store_true",
                   help="leave out the goal experiments (controller library on the multibody, re-fitted variants)")
    p.set_defaults(func=_cmd_validate)

    from harness.sweep.cli import add_sweep_parser  # robustness campaigns on Dask (harness/sweep/runner.py)
    add_sweep_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from harness.master.cosim import CosimError
    from harness.master.interface import InterfaceError

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.func(args)
    except (UserError, InterfaceError, CosimError, ValueError, FileNotFoundError) as exc:
        print("error: " + "; ".join(line.strip() for line in str(exc).splitlines() if line.strip()),
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130
    return 0
