"""The benchmarks of the controllers and the FMUs: one command, a subcommand each.

Not timed tests: they print figures, ratios measured within one run on one machine.

    python -m controller.bench updates [--json] [--no-difference] [--no-recovery]
    python -m controller.bench native [--variants NAME ...] [--no-optimality] [--json]
    python -m controller.bench recovery [SETTING ...] [--negative] [--derivative NAME] [--json]
    python -m controller.bench rti [--no-recovery] [--json]
    python -m controller.bench core [--json]
    python -m controller.bench fmu [FMU] [--steps N]
    python -m controller.bench native-fmu [BUILD_DIR]
    python -m controller.bench cosim [python -m harness bench's options]

Update names (--variants, --derivative) are those of controller/updates.py or
their earlier codes (lean-fwc4 = lean-warm-cubic4).  The earlier spellings
still work: ``python -m controller.bench [--native | --recovery [NAME ...] |
--rti | --core] ...`` (no flag: updates), ``python -m controller.fmu.bench``
(fmu), ``python -m fmu_src.fmi.bench`` (native-fmu), ``python -m harness
bench`` (cosim).  The experiments the benchmarks run (closed loops, the
recovery search, the IPOPT check) are controller/experiments.py.

updates: for the paper's NMPC scenario, the library's compiled updates in
Python (defaults, Fig. 13 setting, forward differences, the perturbed start
with the terminal cost), then the lean updates beside exact (flops, timing,
closed loop, IPOPT optimality, recovery), then `native`, then the NSLQC
Riccati solve.  JSON: python_nmpc_* are the Python lean update's at the
Fig. 13 setting; the defaults' exact figures are reference_* /
defaults_exact_*; the headline nmpc_* keys are native (below).

native: the native C core's updates (what RollingControllerNative.fmu runs;
updates.NATIVE_BENCH_VARIANTS, or --variants, with exact and the FMU's default
always in), compiled with the FMU's flags, one run: flops per update, median /
p99 / max, total CPU, closed loop against exact, IPOPT check at ten instants
of the Fig. 13 loop for each.  JSON: nmpc_update_us_median,
nmpc_update_us_exact_median, nmpc_speedup, nmpc_total_s, nmpc_max_cost_excess
are the FMU default's at the Fig. 13 setting; per update
native_<fig13|defaults>_<name>_<figure>, by the update's name.

recovery: the disturbance-recovery table: for each setting of
experiments.RECOVERY_SETTINGS (or the names given), the Fig. 13 loop (N = 20,
kmax = 5, 1 ms, exact update) with theta set to a value at t = 5 s; the
largest value on a 0.01 rad grid (bisection, up to 1.5 rad) from which theta
is back below 0.05 rad within 2 s and stays there with the head kept up
(head_z above its value at theta = +-pi/2), the first failure, and for it when
the loss of control was declared against when |theta| reached pi/2.
--negative: theta set to minus the value.  --derivative: the update of every
setting (default exact; e.g. lean-warm, whose warm guard's events are counted
per loop).  About 8 loops of 3 s per setting (3-30 s each).

rti: the real-time iteration (mode 2, controller/nmpc/rti.py, beyond the paper)
beside the compiled exact C/GMRES update in the same run, at the Fig. 13
setting and the defaults: median / p99 update time, closed loop, every warm
start of rti.WARM_STARTS, the IPOPT check at the ten instants, and the
disturbance recovery (unless --no-recovery).

core: the C core (controller/core/c/rolling_core.c, built and cached on first
use, ~20 s of gcc) against RollingController on every scenario of
core.binding.CORE_SCENARIOS, 10 s at 1 ms, each in its own closed loop
(core.binding.lockstep): max|u_C - u_Python|, the C and Python step times,
and the C setup (Riccati) cost.

fmu: what the pythonfmu controller FMU adds per doStep beyond its own
solve_time (controller/fmu/bench.py), modes 0 and 1.  native-fmu: the native
FMUs in BUILD_DIR (default build/): fmi2DoStep beyond rc_step, and the 10 s
closed loop's wall time through fmpy and through ctypes (fmu_src/fmi/bench.py;
JSON).  cosim: the harness's figures (harness/bench.py): controller timing,
co-simulation wall time with both FMUs, FMU overheads, the multibody plant.

For the paper's NMPC scenario (Q = diag(1e5, 2e5, 5e3, 1), r = 1, T_f = 1 s,
alpha = 1, 10 s schedule, start at equilibrium) it runs the reference closed
loop at the library defaults and at N = 20, kmax = 5, 1 ms sampling, and
prints per update: the CPU time of RollingController.step() (what a caller
such as the FMU pays, median and max) and of the native update call alone,
the total controller CPU for the 10 s, and max|theta|.  Then the same
defaults with Ohtsuka's forward-difference directional derivatives instead
of the exact ones, the defaults with the faded terminal cost
(terminal_weight = 1) from the perturbed start theta(0) = 0.02 rad,
psi0(0) = psi0_d - 0.05 rad, and the NSLQC Riccati solve time (paper Q =
diag(1e7, 1, 1, 1)).

Then the lean updates (controller/nmpc/lean.py; updates.PYTHON_BENCH_VARIANTS:
lean-ad, lean-gauss-newton, lean-warm) side by side with the exact one, at N = 20, kmax = 5, 1 ms (the
paper's Fig. 13) and at the defaults: flops per update, native update
median / p99 / max, total CPU, closed-loop figures; the IPOPT optimality
check at ten instants of the Fig. 13 loop (exact and those); and the
disturbance-recovery search (theta := value at t = 5 s, terminal_weight 0
and 1, exact and lean-ad).  JSON: python_nmpc_* are the Python lean-ad
update's at the Fig. 13 setting; the defaults' exact figures are
reference_* / defaults_exact_*.

Why the defaults (N = 15, kmax = 5, 10 ms; measured with this command and a
sweep of N in {5, 8, 10, 15, 20, 30}, kmax in {1, 2, 3, 5}, zeta in
{10, 50, 100}, sampling in {1, 5, 10, 20} ms, with the faded terminal cost):
max|theta| is set by N (Euler step T/N of the prediction: 0.023 rad at N =
8, 0.0133 at 10, 0.0107 at 15, 0.0105 at 20; N = 5 reaches 0.18), barely
by sampling (2 %), zeta (1 %) or kmax >= 3, so N = 15 is the smallest
horizon within 1.2x of the N = 20 reference (N = 10: 1.28x), kmax = 5
keeps a margin over the minimum of 3 (2 does not bring the perturbed start
back), and 10 ms is about 11 samples per time constant of the unstable
passive-joint mode.  Without the terminal cost (the paper's formulation,
terminal_weight = 0, paper_nmpc()): 0.063, 0.049, 0.044 rad at N = 10, 15,
20, the maximum always in the short-horizon phase t < 1 s, so N = 15 is
again the smallest horizon within 1.2x (1.11x).

Exact versus forward-difference directional derivatives (native us per
update at N = 15, 10 ms; same max|theta|; measured without the terminal
cost, which adds one 4 x 4 product per sweep): kmax = 3: 61 vs 47, kmax = 5:
62 vs 56, kmax = 10: 66 vs 82.  The exact variant pays once per update for
the per-stage Hessians and then a few hundred flops per GMRES iteration;
forward differences pay a nonlinear F evaluation per iteration.  The exact
one is the default: within 10 % at kmax = 5, cheaper from kmax ~ 7, no
difference step to tune and no O(h) error.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time

import numpy as np

from . import updates
from .experiments import (DISTURBANCE_GRID, DISTURBANCE_STEP, DISTURBANCE_TIME, OPTIMALITY_INSTANTS,  # noqa: F401
                          PERTURBED_START, RECOVERY_SETTINGS, RECOVERY_THETA, RECOVERY_TIME, REFERENCE,
                          REFERENCE_DT, disturbance_trial, head_kept_up, largest_recovered_disturbance,
                          native_flops, native_run, optimality_check, recovered, riccati_time, rti_controller,
                          run_nmpc, update_flops)
from .model_functions import ModelFunctions
from .settings import RECOMMENDED_SAMPLING_PERIOD, ControllerSettings

THETA_TOLERANCE = 1.2   # max|theta| at the defaults may exceed the reference's by this factor
PAPER_CPU_S = 0.53      # the paper's figure for the 10 s run


def recovery_table(model, names=None, base=None, sign=1.0, echo=print, derivative=None) -> dict:
    """largest_recovered_disturbance for each of RECOVERY_SETTINGS (or the
    given names), on the Fig. 13 setting (N = 20, kmax = 5, 1 ms) of ``base``
    (default ControllerSettings()), with ``derivative`` if given; echo prints
    one line per setting."""
    base = ControllerSettings() if base is None else base
    if derivative is not None:
        base = base.replace(derivative=derivative)
    table = {}
    for name in names or RECOVERY_SETTINGS:
        settings = base.replace(**REFERENCE).replace(**RECOVERY_SETTINGS[name])
        started = time.perf_counter()
        found = largest_recovered_disturbance(model, settings, sign=sign)
        found["wall_s"] = time.perf_counter() - started
        table[name] = found
        failure = next((r for r in found["runs"] if r["theta"] == found["first_failure"]), None)
        detail = ("" if failure is None else
                  f"; at {failure['theta']:g}: max|theta| {failure['max_abs_theta']:.3g}, "
                  f"{failure['fallback_steps']} fallback steps, loss declared at "
                  + ("-" if failure["lost_at"] is None else
                     f"{failure['lost_at']:.3f} s (theta {failure['theta_when_lost']:.3g})")
                  + ", |theta| >= pi/2 at " + ("-" if failure["fallen_at"] is None else
                                               f"{failure['fallen_at']:.3f} s"))
        guard = ("" if not any(r["warm_guard_events"] for r in found["runs"]) else
                 "; warm guard fired in " + ", ".join(f"{r['theta']:g} ({r['warm_guard_events']}x)"
                                                       for r in found["runs"] if r["warm_guard_events"]))
        echo(f"  {name:<40s} largest recovered {found['largest']:g} rad, first failure "
             f"{found['first_failure']}{detail}{guard} ({len(found['runs'])} loops, {found['wall_s']:.0f} s)")
        if found["lost_in_recovered"] or found["failures_not_declared_before_fall"]:
            echo(f"  {'':<40s} LOSS RULE: declared in recovered runs {found['lost_in_recovered']}, "
                 f"not declared before the fall in {found['failures_not_declared_before_fall']}")
    return table


def print_optimality(name: str, checks) -> None:
    """One update variant's rows of the IPOPT check (optimality_check's records)."""
    print(f"  {name:<17s} t = " + " ".join(f"{c['t']:.1f}" for c in checks))
    print(f"  {'':<17s} cost excess " + " ".join(f"{c['cost_excess']:.2e}" for c in checks))
    print(f"  {'':<17s} |u - u*|    " + " ".join(f"{c['u_error']:.2e}" for c in checks))
    bad = [c for c in checks if c["status"] != "Solve_Succeeded"]
    if bad:
        print(f"  {'':<17s} IPOPT not Solve_Succeeded at t = {[c['t'] for c in bad]}: "
              f"{sorted({c['status'] for c in bad})}")


def _line(label, r):
    return (f"{label:<34s} N={r['n_horizon']:<3d} kmax={r['kmax']} dt={r['dt'] * 1e3:g} ms "
            f"[{r['derivative']}, {r['backend']}]\n"
            f"    per update: step() {r['step_us_median']:.1f} us median, {r['step_us_max']:.1f} us max; "
            f"native call {r['native_us_median']:.1f} us median, {r['native_us_max']:.1f} us max\n"
            f"    total controller CPU for 10 s ({r['updates']} updates): {r['total_cpu_s']:.4f} s\n"
            f"    max|theta| = {r['max_abs_theta']:.5f} rad, max|psi0 - psi0_d| = "
            f"{r['max_abs_psi0_error']:.5f} rad, max|u| = {r['max_abs_u']:.3f} rad/s2, "
            f"fallback steps = {r['fallbacks']}")


LEAN = updates.PYTHON_BENCH_VARIANTS[0]  # the lean update the targets are about (settings.derivative)
LEAN_VARIANTS = updates.PYTHON_BENCH_VARIANTS
SPEEDUP_TARGET = 5.0


def _against_exact(r, exact) -> tuple[float, float, float]:
    """(median speed-up, relative change of max|theta|, of max|psi0 - psi0_d|)
    of run r against the exact update's run of the same scenario."""
    return (exact["native_us_median"] / r["native_us_median"],
            r["max_abs_theta"] / exact["max_abs_theta"] - 1,
            r["max_abs_psi0_error"] / exact["max_abs_psi0_error"] - 1)


def _timing_line(label, r, flops):
    return (f"  {label:<17s} {flops:>7d} flops/update; native update {r['native_us_median']:.2f} us median, "
            f"{r['native_us_p99']:.2f} p99, {r['native_us_max']:.2f} max; total CPU step() "
            f"{r['total_cpu_s']:.4f} s, native calls {r['native_total_s']:.4f} s; max|theta| "
            f"{r['max_abs_theta']:.6f}, max|psi0 - psi0_d| {r['max_abs_psi0_error']:.6f}, "
            f"fallback steps {r['fallbacks']}")


def lean_comparison(model, defaults, exact_defaults, exact_reference, recovery=True) -> dict:
    """Exact versus lean updates side by side (same run of this command):
    timing, flops, closed loop, IPOPT optimality, disturbance recovery.
    Returns the JSON figures."""
    from .nmpc.lean import geometry_table_error
    figures = {}
    table = geometry_table_error(ModelFunctions.from_model(model))
    print(f"\nLean C/GMRES (controller/nmpc/lean.py). Geometry table: {table['n_points']} nodes "
          f"(spacing {table['spacing'] * 1e3:.3f} mm, breakpoints at the kinks): max|G error| "
          f"{table['G_abs']:.2e} (relative {table['G_rel']:.2e}), max|dG/ds_h error| {table['dG_abs']:.2e} "
          f"(relative {table['dG_rel']:.2e}), psi0_d {table['psi0_ref_abs']:.2e} rad")
    figures["geometry_table"] = table
    scenarios = (("Fig. 13 (N=20, kmax=5, 1 ms)", defaults.replace(**REFERENCE), REFERENCE_DT,
                  exact_reference, "fig13"),
                 ("defaults (N=15, kmax=5, 10 ms)", defaults, RECOMMENDED_SAMPLING_PERIOD,
                  exact_defaults, "defaults"))
    for label, settings, dt, exact, tag in scenarios:
        instants = OPTIMALITY_INSTANTS if tag == "fig13" else ()
        runs = {"exact": exact}
        for variant in LEAN_VARIANTS:
            runs[variant] = run_nmpc(model, settings.replace(derivative=variant), dt, instants=instants)
        flops = {name: update_flops(model, settings.replace(derivative=name)) for name in runs}
        print(f"{label}:")
        for name, r in runs.items():
            print(_timing_line(name, r, flops[name]))
        for variant in LEAN_VARIANTS:
            r = runs[variant]
            speedup, d_theta, d_psi = _against_exact(r, exact)
            print(f"  {variant}: median update {speedup:.2f}x cheaper than exact (target >= {SPEEDUP_TARGET:g}), "
                  f"{flops['exact'] / flops[variant]:.2f}x "
                  f"fewer flops; max|theta| {d_theta:+.2%}, max|psi0 - psi0_d| {d_psi:+.2%} against exact "
                  f"(target within 1 %)")
            figures[f"{tag}_{variant}_speedup"] = speedup
            figures[f"{tag}_{variant}_theta_change"] = d_theta
            figures[f"{tag}_{variant}_psi0_error_change"] = d_psi
        for name, r in runs.items():
            figures[f"{tag}_{name}_flops"] = flops[name]
            figures[f"{tag}_{name}_update_us_median"] = r["native_us_median"]
            figures[f"{tag}_{name}_update_us_p99"] = r["native_us_p99"]
            figures[f"{tag}_{name}_update_us_max"] = r["native_us_max"]
            figures[f"{tag}_{name}_total_s"] = r["total_cpu_s"]
            figures[f"{tag}_{name}_max_abs_theta"] = r["max_abs_theta"]
            figures[f"{tag}_{name}_max_abs_psi0_error"] = r["max_abs_psi0_error"]
        if tag == "fig13":
            fig13 = runs
            figures["python_nmpc_update_us_median"] = runs[LEAN]["native_us_median"]
            figures["python_nmpc_update_us_exact_median"] = exact["native_us_median"]
            figures["python_nmpc_speedup"] = exact["native_us_median"] / runs[LEAN]["native_us_median"]
            figures["python_nmpc_total_s"] = runs[LEAN]["total_cpu_s"]
            figures["python_nmpc_native_total_s"] = runs[LEAN]["native_total_s"]
    # optimality at ten instants of the Fig. 13 loop
    print("Optimality (IPOPT, tol 1e-10, same discretised OCP with the exact geometry, from the same (t, x)):")
    excess = {}
    for name, r in fig13.items():
        checks = optimality_check(model, defaults.replace(**REFERENCE, derivative=name), r["records"])
        excess[name] = [c["cost_excess"] for c in checks]
        figures[f"optimality_{name}"] = checks
        print_optimality(name, checks)
    for variant in LEAN_VARIANTS:
        ratio = max(le / max(ex, 1e-300) for le, ex in zip(excess[variant], excess["exact"]))
        print(f"  {variant}: largest ratio of cost excess lean/exact over the ten instants {ratio:.2f} (target <= 2)")
        figures[f"{variant}_max_excess_ratio"] = ratio
    figures["python_nmpc_max_cost_excess"] = max(excess[LEAN])
    figures["python_nmpc_exact_max_cost_excess"] = max(excess["exact"])
    if recovery:
        print(f"Disturbance recovery, exact and {LEAN} (Fig. 13 loop at 1 ms, theta := value at t = "
              f"{DISTURBANCE_TIME:g} s, bisection on a {DISTURBANCE_STEP:g} rad grid; recovered = |theta| < "
              f"{RECOVERY_THETA} rad from {RECOVERY_TIME:g} s after on, head kept up):")
        for weight in sorted({0.0, ControllerSettings().terminal_weight}):  # the paper's and the default
            for name in ("exact", LEAN):
                found = largest_recovered_disturbance(
                    model, defaults.replace(**REFERENCE, derivative=name, terminal_weight=weight))
                print(f"  terminal_weight={weight:g} {name:<17s}: largest recovered {found['largest']:g} rad, "
                      f"first failure {found['first_failure']}")
                figures[f"recovery_w{weight:g}_{name}"] = found["largest"]
    return figures


def rti_comparison(model, defaults: ControllerSettings, recovery=True) -> dict:
    """The RTI update against the compiled exact C/GMRES update, same run: the
    Fig. 13 setting (N = 20, kmax = 5, 1 ms) and the defaults (N = 15, 10 ms):
    median / p99 update time, closed-loop figures, every warm start of
    rti.WARM_STARTS; IPOPT cost excess at the ten instants of the Fig. 13 loop;
    the disturbance recovery (terminal weight 0 and 1).  Returns the JSON figures."""
    from .nmpc.lean import count_flops
    from .nmpc.rti import DEFAULT_WARM_START, WARM_STARTS, RTIBuilder
    from .settings import RTI
    figures = {}
    functions = ModelFunctions.from_model(model)
    print(f"\nReal-time iteration (mode 2, controller/nmpc/rti.py: one Gauss-Newton SQP step per sample by a "
          f"Riccati recursion, same OCP and tabulated geometry as the lean update; default warm start "
          f"{DEFAULT_WARM_START!r}) against exact C/GMRES, compiled, same run:")
    scenarios = (("Fig. 13 (N=20, kmax=5, 1 ms)", defaults.replace(**REFERENCE), REFERENCE_DT, "fig13"),
                 ("defaults (N=15, kmax=5, 10 ms)", defaults, RECOMMENDED_SAMPLING_PERIOD, "defaults"))
    records = {}
    for label, settings, dt, tag in scenarios:
        instants = OPTIMALITY_INSTANTS if tag == "fig13" else ()
        rti_settings = settings.replace(mode=RTI)
        runs = {"exact": run_nmpc(model, settings, dt, instants=instants)}
        for warm in WARM_STARTS:
            runs[f"rti-{warm}"] = run_nmpc(model, rti_settings, dt, instants=instants,
                                           ctrl=rti_controller(model, rti_settings, warm))
        s_res = rti_settings.resolved(functions.s_h_range_values)
        flops = {"exact": update_flops(model, settings),
                 **{f"rti-{w}": count_flops(RTIBuilder(functions, s_res.n_horizon, warm_start=w).update_function())
                    for w in WARM_STARTS}}
        print(f"{label}:")
        exact = runs["exact"]
        for name, r in runs.items():
            print(_timing_line(name, r, flops[name]))
            if name != "exact":
                speed, d_theta, d_psi = _against_exact(r, exact)
                print(f"    {name}: median update {speed:.2f}x cheaper than exact (p99 "
                      f"{exact['native_us_p99'] / r['native_us_p99']:.2f}x); max|theta| {d_theta:+.3%}, "
                      f"max|psi0 - psi0_d| {d_psi:+.3%} against exact")
                figures[f"rti_{tag}_{name}_speedup"] = speed
                figures[f"rti_{tag}_{name}_theta_change"] = d_theta
                figures[f"rti_{tag}_{name}_psi0_error_change"] = d_psi
            for key in ("native_us_median", "native_us_p99", "native_us_max", "total_cpu_s", "max_abs_theta",
                        "max_abs_psi0_error", "fallbacks"):
                figures[f"rti_{tag}_{name}_{key}"] = r[key]
        if tag == "fig13":
            records = {name: r["records"] for name, r in runs.items()}
    print("Optimality at the ten instants of the Fig. 13 loop (IPOPT, tol 1e-10, same discretised OCP with "
          "the exact geometry, from the same (t, x)):")
    for name, recs in records.items():
        checks = optimality_check(model, defaults.replace(**REFERENCE), recs)
        print_optimality(name, checks)
        figures[f"rti_optimality_{name}"] = checks
        figures[f"rti_max_cost_excess_{name}"] = max(c["cost_excess"] for c in checks)
    if recovery:
        print(f"Disturbance recovery (Fig. 13 loop at 1 ms, theta := value at t = {DISTURBANCE_TIME:g} s, "
              f"bisection on a {DISTURBANCE_STEP:g} rad grid; recovered = |theta| < {RECOVERY_THETA} rad from "
              f"{RECOVERY_TIME:g} s after on, head kept up):")
        variants = [("exact", 1, None)] + [(f"rti-{warm}", RTI, warm) for warm in WARM_STARTS]
        for weight in sorted({0.0, ControllerSettings().terminal_weight}):
            for name, mode, warm in variants:
                make = None if warm is None else (lambda m, st, w=warm: rti_controller(m, st, w))
                found = largest_recovered_disturbance(
                    model, defaults.replace(**REFERENCE, mode=mode, terminal_weight=weight), make_controller=make)
                print(f"  terminal_weight={weight:g} {name:<16s}: largest recovered {found['largest']:g} rad, "
                      f"first failure {found['first_failure']}")
                figures[f"rti_recovery_w{weight:g}_{name}"] = found["largest"]
    return figures


# -- the native C core (what the native controller FMU runs) -------------------------------------

NATIVE_VARIANTS = updates.NATIVE_BENCH_VARIANTS


def native_comparison(model, defaults: ControllerSettings, variants=NATIVE_VARIANTS, optimality=True) -> dict:
    """The native core's exact and lean updates side by side, same flags
    (core.binding.STRICT_FLAGS, the FMU's), same machine, one run: flops,
    update median / p99 / max, total CPU, closed loop against exact, and the
    IPOPT check at ten instants of the Fig. 13 loop for exact and the FMU's
    default.  JSON: the headline nmpc_* keys are the FMU default's."""
    from .core.binding import CoreLibrary
    from .fmu.native_build import FMU_DERIVATIVE
    fmu_default = updates.canonical(FMU_DERIVATIVE, "core")
    # one run per update however it is spelled, labelled by its name; exact first (the reference)
    variants = tuple(dict.fromkeys(["exact", fmu_default, *(updates.canonical(v, "core") for v in variants)]))
    figures = {"native_fmu_derivative": fmu_default}
    print(f"\nNative C core (controller/core/c/rolling_core.c + rc_lean.c; the native FMU's update; FMU default "
          f"{fmu_default} = {FMU_DERIVATIVE}), compiled with the FMU's flags, each update's thread CPU from rc_step:")
    for label, settings, dt, tag in (("Fig. 13 (N=20, kmax=5, 1 ms)", defaults.replace(**REFERENCE), REFERENCE_DT,
                                      "fig13"),
                                     ("defaults (N=15, kmax=5, 10 ms)", defaults, RECOMMENDED_SAMPLING_PERIOD,
                                      "defaults")):
        runs, flops = {}, {}
        for name in variants:
            library = CoreLibrary.build(model.k, settings.n_horizon, settings.kmax, settings.bounded, derivative=name)
            instants = OPTIMALITY_INSTANTS if tag == "fig13" else ()
            # two loops each, interleaved below: the smaller median counts (shared machine)
            runs[name] = native_run(model, settings, library, dt, instants)
            flops[name] = native_flops(model, settings, name)
        for name in variants:
            library = CoreLibrary.build(model.k, settings.n_horizon, settings.kmax, settings.bounded, derivative=name)
            again = native_run(model, settings, library, dt)
            if again["native_us_median"] < runs[name]["native_us_median"]:
                again["records"] = runs[name]["records"]
                runs[name] = again
        exact = runs["exact"]
        print(f"{label}:")
        for name, r in runs.items():
            speedup, d_theta, d_psi = _against_exact(r, exact)
            print(f"  {name:<17s} {flops[name]['total']:>7d} flops/update; "
                  f"update {r['native_us_median']:.2f} us median, "
                  f"{r['native_us_p99']:.1f} p99, {r['native_us_max']:.1f} max; total CPU {r['total_cpu_s']:.4f} s; "
                  f"{speedup:.2f}x cheaper than exact; max|theta| {r['max_abs_theta']:.6f} ({d_theta:+.3%}), "
                  f"max|psi0 - psi0_d| {r['max_abs_psi0_error']:.6f} ({d_psi:+.3%}); fallback steps {r['fallbacks']}"
                  + (f"; warm guard events {r['warm_guard_events']}" if updates.is_warm(name) else ""))
            for key, value in (("flops", flops[name]["total"]), ("update_us_median", r["native_us_median"]),
                               ("update_us_p99", r["native_us_p99"]), ("update_us_max", r["native_us_max"]),
                               ("total_s", r["total_cpu_s"]), ("speedup", speedup), ("theta_change", d_theta),
                               ("psi0_error_change", d_psi), ("max_abs_theta", r["max_abs_theta"]),
                               ("warm_guard_events", r["warm_guard_events"]),
                               ("max_abs_psi0_error", r["max_abs_psi0_error"])):
                figures[f"native_{tag}_{name}_{key}"] = value
        if tag == "fig13":
            fig13 = runs
            lean = runs[fmu_default]
            figures["nmpc_update_us_median"] = lean["native_us_median"]
            figures["nmpc_update_us_exact_median"] = exact["native_us_median"]
            figures["nmpc_speedup"] = exact["native_us_median"] / lean["native_us_median"]
            figures["nmpc_total_s"] = lean["total_cpu_s"]
            figures["nmpc_exact_total_s"] = exact["total_cpu_s"]
            figures["native_table_build_s"] = lean["table_s"]
    if optimality:
        print("  Optimality (IPOPT, tol 1e-10, the same discretised OCP with the exact geometry, from the same "
              "(t, x) of each native loop):")
        excess = {}
        for name in variants:
            checks = optimality_check(model, defaults.replace(**REFERENCE), fig13[name]["records"])
            excess[name] = [c["cost_excess"] for c in checks]
            figures[f"native_optimality_{name}"] = checks
            print_optimality(name, checks)
        for name in variants[1:]:
            ratios = [le / max(ex, 1e-300) for le, ex in zip(excess[name], excess["exact"])]
            worst = int(np.argmax(ratios))
            print(f"  {name}: largest ratio of cost excess lean/exact {ratios[worst]:.2f} at t = "
                  f"{OPTIMALITY_INSTANTS[worst]:g} s (target <= 2); instants above 2: "
                  f"{[OPTIMALITY_INSTANTS[i] for i, r in enumerate(ratios) if r > 2]}")
            figures[f"native_{name}_max_excess_ratio"] = ratios[worst]
        ratios = [le / max(ex, 1e-300) for le, ex in zip(excess[fmu_default], excess["exact"])]
        worst = int(np.argmax(ratios))
        figures["nmpc_max_cost_excess"] = max(excess[fmu_default])
        figures["nmpc_exact_max_cost_excess"] = max(excess["exact"])
        figures["nmpc_max_excess_ratio"] = ratios[worst]
    return figures


def core_comparison(model, t_end: float = 10.0) -> dict:
    """Figures of the C core against RollingController (see --core)."""
    import logging
    from tests.oracle.lockstep import lockstep  # the C core against the former Python step
    from .core.binding import CORE_SCENARIOS, CoreLibrary, core_scenarios
    functions = ModelFunctions.from_model(model)
    libraries = {}
    figures = {}
    logging.getLogger("controller.rolling").setLevel(logging.ERROR)  # the fallen runs log thousands
    for name, (settings, x0, events) in core_scenarios(functions).items():
        bounded = settings.u_max > 0
        if bounded not in libraries:
            libraries[bounded] = CoreLibrary.build(model.k, settings.n_horizon, settings.kmax, bounded)
        run = lockstep(model, settings, libraries[bounded], t_end, 1e-3, x0=x0, events=events)
        figures[name] = {"max_du": run["max_du"], "max_u": run["max_u"], "until": run["until"],
                         "fallback_steps": run["fallback_steps"], "mismatches": len(run["mismatch"]),
                         "c_step_us_median": 1e6 * statistics.median(run["c_cpu"]),
                         "python_step_us_median": 1e6 * statistics.median(run["py_cpu"]),
                         "c_setup_s": run["core"].setup_time, "c_heap_bytes": run["core"].heap_bytes}
    assert set(figures) == set(CORE_SCENARIOS)
    return figures




def _model():
    from fmu_src.model.snake_model import SnakeModel  # the tool, not the run-time core, uses the project model
    return SnakeModel()


def _print_json(args, figures) -> None:
    if args.json:
        print(json.dumps(figures))


def _cmd_updates(args, parser) -> None:
    model = _model()
    # the paper's formulation (the controllers' default is terminal_weight = 1)
    defaults = ControllerSettings.paper_nmpc()
    print("Paper NMPC scenario: Q = diag(1e5, 2e5, 5e3, 1), r = 1, T_f = 1 s, alpha = 1, 10 s, "
          "start at equilibrium (compiled updates cached; first run compiles)")
    ours = run_nmpc(model, defaults, RECOMMENDED_SAMPLING_PERIOD)
    ref = run_nmpc(model, defaults.replace(**REFERENCE), REFERENCE_DT, instants=OPTIMALITY_INSTANTS)
    print(_line("defaults", ours))
    print(_line("reference (N=20, kmax=5, 1 ms)", ref))
    theta0, psi_error0 = PERTURBED_START
    x0 = [theta0, model.psi0_ref(defaults.s_h_start) + psi_error0, 0.0, 0.0]
    perturbed = run_nmpc(model, defaults.replace(terminal_weight=1.0), RECOMMENDED_SAMPLING_PERIOD, x0=x0)
    print(_line(f"terminal_weight=1, start ({theta0:g}, psi0_d{psi_error0:+g})", perturbed))
    ratio = ours["max_abs_theta"] / ref["max_abs_theta"]
    print(f"max|theta| ratio defaults/reference = {ratio:.3f} (target <= {THETA_TOLERANCE}); "
          f"total NMPC CPU at defaults {ours['total_cpu_s']:.4f} s (target <= {PAPER_CPU_S} s, "
          f"stretch <= 0.1 s)")
    diff = None
    if not args.no_difference:
        diff = run_nmpc(model, defaults.replace(derivative="difference"), RECOMMENDED_SAMPLING_PERIOD)
        print(_line("defaults, forward differences", diff))
    lean = lean_comparison(model, defaults, ours, ref, recovery=not args.no_recovery)
    native = native_comparison(model, defaults)
    t7, t8 = riccati_time(model, 1e7), riccati_time(model, 1e8)
    print(f"NSLQC Riccati solve (S_f by CARE + fixed-step RK4 sweep, 4 steps per 2 ms + spline): "
          f"{t7:.4f} s for Q = diag(1e7,1,1,1), {t8:.4f} s for diag(1e8,1,1,1)")
    print("Defaults: N = 15 is the smallest horizon within 1.2x of the reference's max|theta| "
          "(N = 10 gives 1.28x); kmax = 5 (3 is the minimum that converges at N = 15); 10 ms "
          "sampling changes max|theta| by < 2 % against 1 ms at a tenth of the updates.")
    if args.json:
        figures = {"defaults_exact_total_s": ours["total_cpu_s"],
                   "defaults_exact_update_us_median": ours["step_us_median"],
                   "nslqc_riccati_s": t7,
                   "defaults_exact_update_us_max": ours["step_us_max"],
                   "defaults_exact_native_us_median": ours["native_us_median"],
                   "defaults_exact_max_abs_theta": ours["max_abs_theta"],
                   "reference_total_s": ref["total_cpu_s"], "reference_update_us_median": ref["step_us_median"],
                   "reference_max_abs_theta": ref["max_abs_theta"], "theta_ratio": ratio,
                   "perturbed_max_abs_theta": perturbed["max_abs_theta"],
                   "perturbed_fallbacks": perturbed["fallbacks"],
                   "defaults": {"n_horizon": ours["n_horizon"], "kmax": ours["kmax"], "dt": ours["dt"]}}
        figures.update(lean)
        figures.update(native)  # the headline nmpc_* keys: the native FMU's update
        if diff is not None:
            figures["difference_total_s"] = diff["total_cpu_s"]
            figures["difference_update_us_median"] = diff["step_us_median"]
        print(json.dumps(figures))


def _cmd_native(args, parser) -> None:
    variants = NATIVE_VARIANTS
    if args.variants:
        unknown = [v for v in args.variants if v not in updates.accepted_names("core")]
        if unknown:
            parser.exit(1, f"bench: unknown --variants {unknown}; known: "
                           f"{', '.join(updates.accepted_names('core'))}\n")
        variants = args.variants
    figures = native_comparison(_model(), ControllerSettings.paper_nmpc(), variants=variants,
                                optimality=not args.no_optimality)
    _print_json(args, figures)


def _cmd_recovery(args, parser) -> None:
    unknown = [n for n in args.settings if n not in RECOVERY_SETTINGS]
    if unknown:
        parser.exit(1, f"bench: unknown recovery setting(s) {unknown}; known: {list(RECOVERY_SETTINGS)}\n")
    if args.derivative is not None and args.derivative not in updates.accepted_names("python"):
        parser.exit(1, f"bench: unknown --derivative {args.derivative!r}; known: "
                       f"{', '.join(updates.accepted_names('python'))}\n")
    sign = -1.0 if args.negative else 1.0
    print(f"Disturbance recovery (Fig. 13 loop, N = 20, kmax = 5, 1 ms, {args.derivative or 'exact'} update; "
          f"theta := {'-' if sign < 0 else ''}value at t = {DISTURBANCE_TIME:g} s; bisection on a "
          f"{DISTURBANCE_STEP:g} rad grid up to {DISTURBANCE_GRID[-1]:g} rad; recovered = |theta| < "
          f"{RECOVERY_THETA} rad from {RECOVERY_TIME:g} s after on, head kept up):")
    table = recovery_table(_model(), args.settings or None, sign=sign, derivative=args.derivative)
    _print_json(args, {name: {"largest": f["largest"], "first_failure": f["first_failure"], "runs": f["runs"]}
                       for name, f in table.items()})


def _cmd_rti(args, parser) -> None:
    _print_json(args, rti_comparison(_model(), ControllerSettings.paper_nmpc(), recovery=not args.no_recovery))


def _cmd_core(args, parser) -> None:
    figures = core_comparison(_model())
    for name, f in figures.items():
        print(f"{name:<18s} max|u_C - u_Python| = {f['max_du']:.3g} (max|u| {f['max_u']:.3g}) "
              f"compared to t = {f['until']:.3f} s, flag mismatches {f['mismatches']}; step C "
              f"{f['c_step_us_median']:.1f} us, Python {f['python_step_us_median']:.1f} us (median); "
              f"C setup {f['c_setup_s'] * 1e3:.1f} ms, {f['c_heap_bytes'] / 1e6:.2f} MB")
    _print_json(args, figures)


def _cmd_fmu(args, parser) -> None:
    from .fmu.bench import format_overhead, measure_fmu_overhead
    for mode in (0, 1):
        print(format_overhead(measure_fmu_overhead(args.fmu, mode=mode, n_steps=args.steps)))


def _cmd_native_fmu(args, parser) -> None:
    from fmu_src.fmi.bench import bench
    print(json.dumps(bench(args.build_dir), indent=2))


def _cmd_cosim(args, parser) -> int:
    from harness.cli import main as harness_main  # the harness's own options and error rules
    return harness_main(["bench", *args.options])


def _cosim_options(argv: list[str]) -> list[str] | None:
    """What follows "cosim" (given to the harness as they are: argparse would
    take a leading --option as its own), or None for another subcommand."""
    return argv[1:] if argv[:1] == ["cosim"] else None


# The earlier spelling: one mode flag (python -m controller.bench --native ...), none = updates.
_LEGACY_FLAGS = {"--native": "native", "--recovery": "recovery", "--rti": "rti", "--core": "core"}


def _subcommand_argv(argv: list[str]) -> list[str]:
    """argv of the earlier flag spelling as a subcommand's (others unchanged)."""
    if argv and not argv[0].startswith("-") or argv[:1] in (["-h"], ["--help"]):
        return argv
    flags = [a for a in argv if a in _LEGACY_FLAGS]
    if len(flags) > 1:
        raise SystemExit(f"controller.bench: one of {', '.join(_LEGACY_FLAGS)} at a time, got {flags}")
    return [_LEGACY_FLAGS[flags[0]] if flags else "updates", *(a for a in argv if a not in _LEGACY_FLAGS)]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m controller.bench", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="SUBCOMMAND")

    def add(name, help_text, func):
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(func=func)
        return p

    def add_json(p):
        p.add_argument("--json", action="store_true", help="also print one JSON line of the figures")

    p = add("updates", "the paper's NMPC scenario: Python updates, lean beside exact, native core, Riccati",
            _cmd_updates)
    add_json(p)
    p.add_argument("--no-difference", action="store_true", help="skip the forward-difference comparison run")
    p.add_argument("--no-recovery", action="store_true",
                   help="skip the disturbance-recovery search (about 30 closed loops)")
    p = add("native", "the native C core's updates side by side (and the IPOPT check)", _cmd_native)
    add_json(p)
    p.add_argument("--variants", nargs="+", metavar="NAME", default=None,
                   help=f"the updates to compare (default {' '.join(NATIVE_VARIANTS)}; exact and the FMU's "
                        "default are always included; earlier codes such as lean-fwc4 accepted)")
    p.add_argument("--no-optimality", action="store_true", help="skip the IPOPT check")
    p = add("recovery", "the disturbance-recovery table (every setting, or the names given)", _cmd_recovery)
    add_json(p)
    p.add_argument("settings", nargs="*", metavar="SETTING", help="names of experiments.RECOVERY_SETTINGS")
    p.add_argument("--negative", action="store_true", help="theta set to -value")
    p.add_argument("--derivative", default=None, help="the update of every setting (default exact)")
    p.add_argument("--no-recovery", action="store_true", help=argparse.SUPPRESS)  # earlier spelling, unused
    p = add("rti", "the real-time iteration (mode 2) beside exact C/GMRES", _cmd_rti)
    add_json(p)
    p.add_argument("--no-recovery", action="store_true", help="without the recovery search")
    p = add("core", "the C core against RollingController, every scenario, 10 s at 1 ms", _cmd_core)
    add_json(p)
    p = add("fmu", "the pythonfmu controller FMU's overhead per doStep (modes 0 and 1)", _cmd_fmu)
    p.add_argument("fmu", nargs="?", default="build/RollingController.fmu")
    p.add_argument("--steps", type=int, default=300)
    p = add("native-fmu", "the native FMUs: fmi2DoStep beyond the update, closed-loop wall time (JSON)",
            _cmd_native_fmu)
    p.add_argument("build_dir", nargs="?", default="build",
                   help="folder with SnakePassiveJoint.fmu and RollingControllerNative.fmu (default build/)")
    p = add("cosim", "python -m harness bench: co-simulation wall time, FMU overheads, multibody plant",
            _cmd_cosim)
    p.add_argument("options", nargs=argparse.REMAINDER, help="python -m harness bench's options (cosim --help lists them)")
    return parser


def main(argv=None):
    parser = build_parser()
    argv = _subcommand_argv(list(sys.argv[1:] if argv is None else argv))
    options = _cosim_options(argv)
    args = parser.parse_args(argv) if options is None else argparse.Namespace(command="cosim", options=options,
                                                                               func=_cmd_cosim)
    status = args.func(args, parser)
    return status or 0


if __name__ == "__main__":
    sys.exit(main())
