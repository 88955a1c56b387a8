#!/usr/bin/env python3
"""Instruction-level profile of one native lean update (valgrind's callgrind).

    python dev/profile_lean.py                          # lean-difference-half, Fig. 13 (N = 20, kmax 5, 1 ms)
    python dev/profile_lean.py --derivative lean-warm-cubic4 --steps 500   # names: controller/updates.py
    python dev/profile_lean.py --no-callgrind           # only the operation census and the replay timing

What it does:
1. runs the C core (core.binding.CoreController, the FMU's flags) in its own
   closed loop on the reference plant (as experiments.native_run) and records the
   (t, x) it was called with;
2. writes the core's sources (core.codegen.write_controller_sources) and a
   small C driver that replays those (t, x) through rc_step; the plan U is
   the controller's own state, so the replay makes the same updates as the loop;
3. compiles it with the core's flags plus -g, runs it under callgrind, and
   prints the inclusive / self instruction counts of the update's pieces
   (table lookup, stage functions, mapaccum wrappers, GMRES, libm calls)
   per update;
4. counts the operations of the expanded update graph by kind (sin, cos,
   tanh, sqrt, division, ...): the generated C is straight-line code, so
   these are the executed counts per update.

Not a test and not run by CI: callgrind makes the C ~50x slower (2000 updates
~1 min).  Numbers are instructions (Ir), not time; the replay's thread-CPU
median (without valgrind) is printed for scale.
"""
from __future__ import annotations

import argparse
import collections
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from controller.experiments import REFERENCE, REFERENCE_DT  # noqa: E402
from controller.nmpc.lean import count_flops  # noqa: E402
from controller.closed_loop import _plant, equilibrium_state  # noqa: E402
from controller.model_functions import ModelFunctions  # noqa: E402
from controller.core.codegen import core_functions, write_controller_sources  # noqa: E402
from controller import updates  # noqa: E402
from controller.core.binding import STRICT_FLAGS, CoreController, CoreLibrary  # noqa: E402
from controller.rolling import RollingController  # noqa: E402
from controller.settings import RECOMMENDED_SAMPLING_PERIOD, ControllerSettings  # noqa: E402

DRIVER = r"""
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "rolling_core.h"

/* replay (t, x) rows of argv[1] through rc_step; print the median thread CPU */
static int cmp(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}
int main(int argc, char **argv) {
    RcSettings s;
    RcError err;
    RcState state;
    RcStepOutput out;
    RcSolver *sv;
    FILE *f;
    int n = 0, i, r, cap = 20000;
    double best = 0;
    double *rows = malloc(sizeof(double) * 5 * cap), *times = malloc(sizeof(double) * cap), checksum = 0;
    if (argc < 2 || !(f = fopen(argv[1], "r"))) return 2;
    while (n < cap && fscanf(f, "%lf %lf %lf %lf %lf", rows + 5 * n, rows + 5 * n + 1, rows + 5 * n + 2,
                             rows + 5 * n + 3, rows + 5 * n + 4) == 5) ++n;
    fclose(f);
    rc_settings_default(&s);
    /* rc_settings_default: the built structure and ControllerSettings()'s defaults */
    sv = rc_solver_create(&s, calloc, free, &err);
    if (!sv) { fprintf(stderr, "%s\n", err.message); return 3; }
    /* argv[2]: repeats of the whole replay (from a reset); the smallest median counts (shared machine) */
    for (r = 0; r < (argc > 2 ? atoi(argv[2]) : 1); ++r) {
        rc_reset(sv, &state);
        checksum = 0;
        for (i = 0; i < n; ++i) {
            if (rc_step(sv, &state, rows[5 * i], rows + 5 * i + 1, &out) == RC_ERROR) return 4;
            times[i] = out.solve_time;
            checksum += out.u;
        }
        qsort(times, (size_t)n, sizeof(double), cmp);
        if (r == 0 || times[n / 2] < best) best = times[n / 2];
    }
    printf("%d steps, median %.2f us, sum u %.17g, fallbacks %lld\n", n, 1e6 * best, checksum,
           (long long)state.fallbacks);
    rc_solver_free(sv);
    free(rows);
    free(times);
    return 0;
}
"""


def record(model, settings, library, dt, steps):
    """(t, x) rows of the core's own closed loop (experiments.native_run's loop) and sum(u)."""
    functions = ModelFunctions.from_model(model)
    core = CoreController(library, settings, p=functions.p)
    s = RollingController(functions, settings.replace(derivative="exact")).settings
    plant = _plant(functions, RollingController(functions, s).schedule, dt, 2.5e-4, "continuous", {})
    x = equilibrium_state(functions, RollingController(functions, s).schedule.s_h(s.t_start))
    rows, total = [], 0.0
    for k in range(steps):
        t = s.t_start + k * dt
        rows.append([t, *x])
        u, _ = core.step(t, x)
        total += u
        x = np.asarray(plant(x, u, t)[0]).reshape(4).copy()
    return np.array(rows), total


def census(function) -> dict:
    """Operations of the expanded graph by kind (straight-line code: executed counts)."""
    import casadi as ca
    sx = function.expand() if function.is_a("MXFunction") else function
    names = {getattr(ca, n): n[3:].lower() for n in dir(ca) if n.startswith("OP_")}
    counts = collections.Counter(names.get(sx.instruction_id(k), "?") for k in range(sx.n_instructions()))
    for skip in ("input", "output", "const", "parameter"):
        counts.pop(skip, None)
    return dict(counts.most_common())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--derivative", default="lean-difference-half", choices=updates.accepted_names("core"),
                    help="the update (controller/updates.py name or earlier code; default lean-difference-half)")
    ap.add_argument("--defaults", action="store_true", help="defaults (N = 15, 10 ms) instead of Fig. 13")
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--flags", default=" ".join(STRICT_FLAGS), help="compiler flags (default: the FMU's)")
    ap.add_argument("--no-callgrind", action="store_true")
    ap.add_argument("--keep", default=None, help="folder to keep the sources and callgrind output in")
    args = ap.parse_args(argv)
    from fmu_src.model.snake_model import SnakeModel
    model = SnakeModel(5)
    settings = ControllerSettings() if args.defaults else ControllerSettings().replace(**REFERENCE)
    dt = RECOMMENDED_SAMPLING_PERIOD if args.defaults else REFERENCE_DT
    functions = ModelFunctions.from_model(model)
    s = settings.resolved(functions.s_h_range_values)
    flags = [f for f in args.flags.split() if f != "-shared"]  # -fPIC kept: the FMU is a shared library
    library = CoreLibrary.build(model.k, s.n_horizon, s.kmax, s.bounded, derivative=args.derivative)
    rows, total = record(model, settings, library, dt, args.steps)
    print(f"{args.derivative}, N = {s.n_horizon}, {len(rows)} steps recorded, sum u (Python loop) {total:.17g}")

    update = core_functions(functions, s.n_horizon, s.kmax, s.bounded, args.derivative)[0]
    ops = census(update)
    print(f"expanded update graph: {count_flops(update)} flops; by kind: "
          + ", ".join(f"{k} {v}" for k, v in ops.items()))

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="profile_lean_"))
    work.mkdir(parents=True, exist_ok=True)
    files = write_controller_sources(work, model.k, s.n_horizon, s.kmax, s.bounded, derivative=args.derivative)
    (work / "driver.c").write_text(DRIVER)
    np.savetxt(work / "steps.txt", rows, fmt="%.17g")
    exe = work / "driver"
    cmd = ["gcc", *flags, "-g", *map(str, files), str(work / "driver.c"), "-o", str(exe), "-lm"]
    subprocess.run(cmd, check=True)
    print("replay (best of 5):", subprocess.run([str(exe), str(work / "steps.txt"), "5"], check=True,
                                    capture_output=True, text=True).stdout.strip())
    if args.no_callgrind:
        return 0
    out = work / "callgrind.out"
    subprocess.run(["valgrind", "--tool=callgrind", f"--callgrind-out-file={out}", "--toggle-collect=rc_step",
                    str(exe), str(work / "steps.txt")], check=True, capture_output=True)
    report = subprocess.run(["callgrind_annotate", "--inclusive=yes", str(out)], check=True,
                            capture_output=True, text=True).stdout
    self_report = subprocess.run(["callgrind_annotate", "--inclusive=no", str(out)], check=True,
                                 capture_output=True, text=True).stdout
    n = len(rows)

    def table(text, title):
        print(f"\n{title} (instructions per update, of {n} updates):")
        total_ir = None
        for line in text.splitlines():
            m = re.match(r"\s*([\d,]+)\s+\(\s*([\d.]+)%\)\s+(\S+):(\S+)", line)
            if m is None:
                m2 = re.match(r"\s*([\d,]+)\s+\(100.0%\)\s+PROGRAM TOTALS", line)
                if m2:
                    total_ir = int(m2.group(1).replace(",", ""))
                continue
            ir, share, fn = int(m.group(1).replace(",", "")), float(m.group(2)), m.group(4)
            if share < 0.5:
                continue
            print(f"  {ir / n:>10.0f}  {share:5.1f} %  {fn}")
        if total_ir is not None:
            print(f"  {total_ir / n:>10.0f}  total")

    table(report, "inclusive")
    table(self_report, "self")
    print(f"\ncallgrind output and sources in {work}" if args.keep else "")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
