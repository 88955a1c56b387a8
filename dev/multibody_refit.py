#!/usr/bin/env python3
"""Does a controller model re-fitted to the multibody keep the head up? (issue 14, round 3)

    .venv/bin/python dev/multibody_refit.py [--summary out/validate/validate_summary.json]
                                            [--cases nmpc_fig13 nslqc_fig13] [--t-end 10]

The NMPC / NSLQC of the controller library on a model whose input coupling (the u-term of the
theta'' row, scaled by the measured ratio multibody/simplified along the gait) and/or equilibrium
(the multibody's settled psi0_d) are fitted to the multibody (harness.validate.report.refit_model_functions),
the loop closed directly on the multibody core as validate's goal variants do (settled robot, gait
moving at the start, roll limits).  Prints one row per case and variant: max|theta|, time of loss
(|theta| > 1 rad), NMPC fallbacks, median residual.

The tables come from a validate summary (--summary: ``goal_equilibrium`` and ``input_gain``, the
closed-form tail the closed loop runs with; ``input_gain_fitted_tail`` with --fitted-tail-gain), or,
without one, are measured here with validate's own functions (~75 s + ~40 s; the core is
deterministic, so both give the same tables).  Run from the repository root.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from harness import validate  # noqa: E402


def tables(summary_path, fitted_tail_gain: bool):
    if summary_path is not None:
        s = json.loads(Path(summary_path).read_text())
        eq = s["goal_equilibrium"]
        equilibrium = (np.array(eq["s_h"]), np.array(eq["psi0_d"]))
        rows = s["input_gain_fitted_tail" if fitted_tail_gain else "input_gain"]
    else:
        print("measuring the settled equilibrium (41 s_h) ...", flush=True)
        grid, measured, _ = validate.measured_equilibrium_table()
        equilibrium = (grid, measured)
        print("measuring the input gain along the gait (13 s_h) ...", flush=True)
        rows = validate.input_gain_along_gait(equilibrium, fitted_tail=fitted_tail_gain)
    gain = (np.array([r["s_h"] for r in rows]), np.array([r["ratio"] for r in rows]))
    return gain, equilibrium, rows


def matched_gain(rows) -> tuple:
    """The u-term ratio r(s_h) that makes the model's roll-step response equal the multibody's.

    validate's ratio divides the whole responses, but the model's theta also answers the roll
    through its psi0-dependent terms (the "roll path", what is left with the u-term removed), so
    scaling the u-term by that ratio does not reproduce the measured response.  The response is
    affine in the u-term's scale r (the same step, RK4 as validate): R(r) = R0 + r (R1 - R0), with
    R1 the model's response (validate's dtheta_simplified_rad) and R0 the roll path alone; solved for
    R(r) = the multibody's response.  Returns (s_h grid, r, R0 per s_h)."""
    from controller.model_functions import ModelFunctions
    from fmu_src.model.snake_model import SnakeModel
    base = ModelFunctions.from_model(SnakeModel(k=validate.K))
    grid = np.array([r["s_h"] for r in rows])
    roll_path_model = validate.refit_model_functions(base, gain=(grid, np.zeros(len(grid))))
    dt = 1e-3
    n = int(round(validate.GAIN_WINDOW / dt))

    def response(model, s_h):
        end = {}
        for label, law in (("step", validate._bang), ("none", lambda t: 0.0)):
            x = np.array([0.0, model.psi0_ref(s_h), 0.0, 0.0])
            for i in range(n):
                u = law(i * dt)
                f = lambda z: np.asarray(model.ode(z, u, s_h, model.p), float).reshape(-1)
                k1 = f(x); k2 = f(x + dt / 2 * k1); k3 = f(x + dt / 2 * k2); k4 = f(x + dt * k3)
                x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            end[label] = x[0]
        return end["step"] - end["none"]

    r0 = np.array([response(roll_path_model, s) for s in grid])
    r1 = np.array([r["dtheta_simplified_rad"] for r in rows])
    mb = np.array([r["dtheta_multibody_rad"] for r in rows])
    return grid, (mb - r0) / (r1 - r0), r0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--summary", help="validate_summary.json holding goal_equilibrium and input_gain")
    ap.add_argument("--fitted-tail-gain", action="store_true",
                    help="use the ratio measured with the tail fitted to the ground lines")
    ap.add_argument("--matched-gain", action="store_true",
                    help="scale the u-term by the response-matched ratio (see matched_gain) instead of "
                         "validate's ratio of the whole responses")
    ap.add_argument("--cases", nargs="+", default=["nmpc_fig13"], choices=sorted(validate.GOAL_CASES))
    ap.add_argument("--variants", nargs="+", default=list(validate.REFIT_VARIANTS),
                    choices=validate.REFIT_VARIANTS)
    ap.add_argument("--t-end", type=float, default=10.0)
    ap.add_argument("--s-h-start", type=float,
                    help="start the gait (and the loop) here instead of at 0.35 m, at the same gait rate "
                         "(the run's and the schedule's length shortened to match)")
    ap.add_argument("--constant-gain", type=float,
                    help="scale the u-term by this constant instead of a measured ratio")
    ap.add_argument("--dt", type=float, default=1e-3)
    args = ap.parse_args(argv)
    try:
        gain, equilibrium, rows = tables(args.summary, args.fitted_tail_gain)
    except (OSError, KeyError, ValueError) as exc:
        print(f"error: cannot read the re-fit tables: {exc}", file=sys.stderr)
        return 2
    if args.matched_gain:
        grid, ratio, roll_path = matched_gain(rows)
        print("roll path alone (model, u-term removed) [rad]:",
              " ".join(f"{s:g}:{v:+.4f}" for s, v in zip(grid, roll_path)))
        gain = (grid, ratio)
    if args.constant_gain is not None:
        gain = (np.array([0.0, 1.0]), np.full(2, args.constant_gain))
    print("u-term ratio:", " ".join(f"{s:g}:{r:.2f}" for s, r in zip(*gain)))
    print("| case | variant | max abs theta [rad] | head lost at [s] | reached [s] | max abs u [rad/s2] "
          "| median residual | fallbacks | wall [s] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for case in args.cases:
        for variant in args.variants:
            t0 = time.time()
            (r,) = validate.refit_goal_runs(gain, equilibrium, cases=(case,), dt=args.dt, t_end=args.t_end,
                                            variants=(variant,), s_h_start=args.s_h_start)
            lost = "-" if r["head_lost_at_s"] is None else f"{r['head_lost_at_s']:.3f}"
            print(f"| {case} | {variant} | {r['max_abs_theta_rad']:.3g} | {lost} | {r['reached_s']:.3f} | "
                  f"{r['max_abs_u_rad_s2']:.3g} | {r['median_residual']:.3g} | {r['nmpc_fallbacks']} | "
                  f"{time.time() - t0:.1f} |" + (f" failed: {r['failed']}" if r["failed"] else ""), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
