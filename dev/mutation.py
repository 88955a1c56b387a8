#!/usr/bin/env python3
"""Mutation testing of the project's own tests: seed single errors, see which tests notice.

    python dev/mutation.py              # every mutant (make mutation)
    python dev/mutation.py --list       # the mutants and the tests each runs
    python dev/mutation.py -k ramp      # only mutants whose id contains "ramp"

The tree (tracked and untracked, not ignored files, as they are now) is copied
into a temporary folder next to a link to the spec folder; each mutant
replaces one code pattern in one file of the copy, runs the tests chosen for
it there with ``pytest -x``, and restores the file.  A mutant is *killed* when
those tests fail.  Mutants are found by a code pattern, not a line number,
because the C wrapper, the controller core and the slave are being rewritten:
a pattern that is no longer found exactly once stops the script with an error
saying so, so a refactor shows up here instead of silently mutating nothing.

A baseline run of every selected test on the unmutated copy comes first (a
mutant is only killed by tests that pass without it).  Survivors are listed
with the reason this script's author gave for them.  Exit status: 0 when at
least 90 % are killed, 1 otherwise, 2 on a setup error (pattern not found,
baseline failing).  Not run by CI: a full run takes several minutes.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REQUIRED_KILL_RATE = 0.9


@dataclass(frozen=True)
class Mutant:
    id: str
    path: str              # file, relative to the repository root
    pattern: str           # must occur exactly once
    replacement: str
    tests: tuple[str, ...]  # pytest arguments (files, node ids)
    why: str               # the error it stands for
    survivor_note: str = ""  # filled in for mutants known to survive, with the reason


MUJOCO = "tests/test_reference_mujoco.py"
INTERFACES = "tests/test_independent_interfaces.py"
PATHS = "tests/test_independent_paths.py"
REPORT = "tests/test_independent_report.py"
PLANT = "tests/test_plant_fmu.py"
CONFORMANCE = "tests/test_fmi_conformance.py"
RUNTIME = "tests/test_controller_runtime.py"
CORE = "controller/core/c/rolling_core.c"

MUTANTS = (
    # ---- the model (fmu_src/model/snake_model.py): caught by the MuJoCo reference and the energy balance
    Mutant("model-friction-off", "fmu_src/model/snake_model.py", '- par["friction"] * ca.tanh(',
           '- 0.0 * par["friction"] * ca.tanh(', (MUJOCO,), "the friction torque effectively switched off"),
    Mutant("model-link-transverse-inertia-doubled", "fmu_src/model/snake_model.py", "inertia += I_across * (I3 - aa)",
           "inertia += (2 if j == 0 else 1) * I_across * (I3 - aa)", (MUJOCO,),
           "one link's transverse inertia doubled"),
    Mutant("model-head-rotational-inertia-dropped", "fmu_src/model/snake_model.py",
           "+ 0.5 * ca.dot(omega_body, I_L @ omega_body)", "+ 0.0 * ca.dot(omega_body, I_L @ omega_body)",
           (MUJOCO,), "the head's rotational kinetic energy dropped"),
    Mutant("model-input-coupling-sign", "fmu_src/model/snake_model.py", "theta_ddot = (tau_f - h_c - p_c * u) / m_c",
           "theta_ddot = (tau_f - h_c + p_c * u) / m_c", (MUJOCO,), "the input coupling's sign flipped"),
    Mutant("model-cart-roll-sign", "fmu_src/model/snake_model.py", "vel_L = -r0 * qd[1] * v + R_dot @ c_L",
           "vel_L = r0 * qd[1] * v + R_dot @ c_L", (MUJOCO,), "the tail's roll moves the base by +r0 psi0 Y"),
    Mutant("model-axial-inertia-halved", "fmu_src/model/snake_model.py", "I_axial = 0.5 * m0 * r0**2",
           "I_axial = 0.25 * m0 * r0**2", (MUJOCO,), "a link's axial inertia halved"),
    Mutant("model-damping-sign", "fmu_src/model/snake_model.py", 'tau_f = -par["damping"] * theta_dot',
           'tau_f = par["damping"] * theta_dot', (MUJOCO,), "damping feeds energy in"),
    Mutant("model-parallel-axis-dropped", "fmu_src/model/snake_model.py", "+ m0 * ((d.T @ d) * I3 - d @ d.T)",
           "+ 0.0 * m0 * ((d.T @ d) * I3 - d @ d.T)", (MUJOCO,),
           "the links' inertia summed about their own centres, not the head COM"),
    Mutant("model-gait-radius", "fmu_src/model/snake_model.py", "self.r_c = 0.5 * ca.sqrt(h_c**2 + (w_c / 2) ** 2)",
           "self.r_c = 0.5 * ca.sqrt(h_c**2 + (w_c / 3) ** 2)", (MUJOCO,), "the crawler-gait arc radius"),
    Mutant("model-friction-smoothing", "fmu_src/model/snake_model.py", "FRICTION_SMOOTHING_VELOCITY = 1e-3",
           "FRICTION_SMOOTHING_VELOCITY = 1e-2", (MUJOCO,), "the friction's tanh knee ten times wider"),
    Mutant("model-passive-axis", "fmu_src/model/snake_model.py",
           "passive_axis = ca.vertcat(0, -ca.sin(psi0), ca.cos(psi0))",
           "passive_axis = ca.vertcat(0, ca.sin(psi0), ca.cos(psi0))", (MUJOCO,),
           "the passive axis turned by -psi0 instead of Rx(psi0)"),
    # ---- the plant FMU's modelDescription.xml (fmu_src/plant/build.py)
    Mutant("plant-xml-derivative-unit", "fmu_src/plant/build.py",
           'derivative_units = ("rad/s", "rad/s", "rad/s2", "rad/s2")',
           'derivative_units = ("rad/s", "rad/s", "rad/s", "rad/s2")', (INTERFACES,),
           "a unit of a derivative changed in modelDescription.xml"),
    Mutant("plant-xml-parameter-variability", "fmu_src/fmi/build.py",
           '"parameter": ("parameter", "fixed", "exact"),', '"parameter": ("parameter", "tunable", "exact"),',
           (INTERFACES,), "the variability of the parameters changed in modelDescription.xml"),
    # ---- the C FMI layer (fmu_src/fmi/c: fmu_instance.c, fmi_core.c)
    Mutant("c-rk4-weights", "fmu_src/fmi/c/fmu_instance.c", "weight[4] = {1.0, 2.0, 2.0, 1.0}",
           "weight[4] = {1.0, 2.0, 1.0, 2.0}", (f"{PLANT}::test_co_simulation_matches_python_model",),
           "RK4 stage weights swapped"),
    Mutant("c-rk4-stage-times", "fmu_src/fmi/c/fmu_instance.c", "next_stage[3] = {0.5, 0.5, 1.0}",
           "next_stage[3] = {0.5, 1.0, 1.0}", (f"{PLANT}::test_co_simulation_matches_python_model",),
           "RK4's second stage evaluated at the wrong point"),
    Mutant("c-value-reference-bound", "fmu_src/fmi/c/fmu_instance.c", "if (vr[i] >= MODEL_INFO.n_variables)",
           "if (vr[i] > MODEL_INFO.n_variables)",
           (f"{CONFORMANCE}::test_fmi_conformance[plant-cs-value-reference:Real-get]",
            f"{CONFORMANCE}::test_fmi_conformance[plant-cs-value-reference:Real-set]"),
           "a value-reference bound off by one (getReal one past the last variable reads heap memory)"),
    Mutant("c-setreal-accepts-nan", "fmu_src/fmi/c/fmu_instance.c",
           "if (!isfinite(value) && !(kind == VAR_INPUT", "if (0 && !isfinite(value) && !(kind == VAR_INPUT",
           (f"{PLANT}::test_non_finite_inputs_are_rejected",), "fmi2SetReal stores NaN with fmi2OK"),
    Mutant("c-dostep-zero-step", "fmu_src/fmi/c/fmi_core.c", "if (!isfinite(h) || !(h > 0.0))",
           "if (!isfinite(h) || !(h >= 0.0))", (f"{PLANT}::test_non_positive_communication_steps_are_rejected",),
           "fmi2DoStep accepts a zero communication step"),
    # ---- the controllers
    # (the step's rules live in the C core, controller/core/c/rolling_core.c; RollingController is its facade)
    Mutant("rolling-set-state-horizon-start", "controller/rolling.py",
           'st.horizon_start = float(state["horizon_start"])', 'pass  # horizon_start not restored', (PATHS,),
           "RollingController.set_state not restoring horizon_start"),
    Mutant("rolling-terminal-fade-rate-dropped", CORE, "    b = T_rate / s->horizon;", "    b = 0.0;", (PATHS,),
           "the time-rate term of the faded terminal cost dropped (the fade's own rate)"),
    Mutant("rolling-terminal-horizon-rate-dropped", CORE, "    a = fade * (1.0 + T_rate);", "    a = fade;",
           (PATHS,), "the terminal matrix's rate without the growth of the horizon (t + T(t))"),
    Mutant("rolling-residual-limit-loosened", CORE, "else if (residual > s->fallback_residual)",
           "else if (residual > 1e3 * s->fallback_residual)",
           (f"{RUNTIME}::test_residual_and_input_limits_trigger_fallback",
            f"{PATHS}::test_a_step_is_rejected_exactly_when_its_residual_exceeds_the_limit"),
           "a rejected NMPC solution (large residual) reaching the plant"),
    Mutant("nslqc-law-sign", "controller/nslqc.py", "return -float(K @ x_bar), s, psi_ref",
           "return float(K @ x_bar), s, psi_ref", ("tests/test_controller_nslqc.py",), "positive feedback"),
    # the run-time dT/dt is the C core's (controller/schedule.horizon_rate serves the tests' oracle)
    Mutant("schedule-horizon-rate", CORE,
           "T_rate = t >= st->horizon_start ? s->horizon * s->alpha * exp(",
           "T_rate = t >= st->horizon_start ? s->horizon * exp(", (PATHS,),
           "dT/dt without the factor alpha"),
    Mutant("cgmres-continuation-sign", "controller/nmpc/cgmres.py", "b = -zeta * ca.vec(F) - ca.vec(dF)",
           "b = zeta * ca.vec(F) - ca.vec(dF)", ("tests/test_controller_cgmres.py",),
           "C/GMRES drives the residual up instead of down"),
    Mutant("slave-solve-time-not-reported", "controller/fmu/snake_rolling_controller_fmu_slave_impl.py",
           "self.solve_time = float(info.solve_time)", "self.solve_time = 0.0 * float(info.solve_time)",
           (f"{PATHS}::test_cpu_total_is_the_sum_of_the_step_solve_times",),
           "the controller FMU reports no solve time"),
    # ---- the harness
    Mutant("cosim-cs-ramp-at-substep-start", "harness/master/cosim.py", "[ramp.at(0.5 * (a + b))]", "[ramp.at(a)]",
           (PATHS,), "the CS plant's s_h ramp sampled at the substep start instead of its midpoint"),
    Mutant("cosim-last-row-solve-time", "harness/master/cosim.py", "data[\"solve_time\"][-1] = 0.0  # no step after t_end",
           "pass", (PATHS,), "the last row's solve_time counted twice in the CPU total"),
    Mutant("results-rms-without-sqrt", "harness/master/results.py",
           "float(math.sqrt(np.mean(np.square(values))))", "float(np.mean(np.square(values)))", (PATHS,),
           "RMS figures without the root"),
    Mutant("results-u-with-last-row", "harness/master/results.py", 'u = data["u"][:-1]', 'u = data["u"]', (PATHS,),
           "the held command of the last row counted in the input figures"),
    Mutant("paper-theta-criterion-loosened", "harness/paper/report.py", '"theta_close_rad": 0.05,',
           '"theta_close_rad": 0.5,', (REPORT,), "the paper report's criterion constants loosened tenfold"),
    Mutant("paper-det-criterion-loosened", "harness/paper/report.py", '"det_small_fraction_of_median": 0.1,',
           '"det_small_fraction_of_median": 1.0,', (REPORT,), "the report's 'close to 0' loosened tenfold"),
    Mutant("paper-cpu-verdict-wrong-runs", "harness/paper/report.py",
           "compare_lq, compare_mpc = fast_lq, fast_mpc", "compare_lq, compare_mpc = lq, mpc",
           ("tests/test_harness_fmus.py::test_paper_reproduces_every_claim",),
           "a (timed) verdict judged on other runs than its row states: only the recomputation sees it"),
    Mutant("bench-overhead-sum", "harness/bench.py", "overhead_us = (result.controller_step_wall_s - solve) * 1e6",
           "overhead_us = (result.controller_step_wall_s + solve) * 1e6", (REPORT,),
           "the FMU overhead as a sum instead of the difference of the two figures"),
    Mutant("bench-cpu-window-shifted", "harness/bench.py", 'solve = result.data["solve_time"][:-1]',
           'solve = result.data["solve_time"][1:]', (REPORT,),
           "the CPU total over the wrong rows (first step dropped, last row taken)"),
)


def _tree_files(root: Path) -> list[str]:
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], cwd=root,
                         capture_output=True, text=True, check=True).stdout
    return [p for p in out.split("\0") if p and (root / p).is_file()]


def spec_folder() -> Path | None:
    """The ``shared`` folder (holding ``spec/``) beside the clone, or beside a folder above it
    (a git worktree under /work/wt/<branch> has it at /work/shared)."""
    for parent in ROOT.parents:
        if (parent / "shared" / "spec").is_dir():
            return (parent / "shared").resolve()
    return None


def make_copy(base: Path) -> Path:
    """The current tree under base/tree, and base/shared -> the real spec folder (as in CI:
    the tests find the spec beside the clone)."""
    tree = base / "tree"
    for rel in _tree_files(ROOT):
        target = tree / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, target)
    shared = spec_folder()
    if shared is None:
        print("warning: no shared/spec folder above the clone: the tests that read it skip", file=sys.stderr)
    else:
        os.symlink(shared, base / "shared")
    return tree


def check_patterns(tree: Path, mutants) -> list[str]:
    problems = []
    for m in mutants:
        path = tree / m.path
        if not path.exists():
            problems.append(f"{m.id}: {m.path} does not exist")
            continue
        count = path.read_text().count(m.pattern)
        if count != 1:
            problems.append(f"{m.id}: pattern found {count} times in {m.path} (expected once): {m.pattern!r}")
    return problems


def run_tests(tree: Path, tests, timeout: float) -> tuple[int, str, float]:
    started = time.perf_counter()
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests]
    env = dict(os.environ, PYTHONDONTWRITEBYTECODE="1")
    try:
        proc = subprocess.run(cmd, cwd=tree, capture_output=True, text=True, timeout=timeout, env=env)
    except subprocess.TimeoutExpired:
        return -1, "timeout", time.perf_counter() - started
    lines = [line for line in proc.stdout.strip().splitlines() if line.strip()]
    failed = [line for line in lines if line.startswith(("FAILED", "ERROR"))]
    return proc.returncode, (failed[0] if failed else (lines[-1] if lines else proc.stderr.strip()[-200:])), \
        time.perf_counter() - started


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("-k", default="", help="only mutants whose id contains this text (a,b: either)")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--check", action="store_true", help="only check that every pattern is found once")
    parser.add_argument("--no-baseline", action="store_true", help="skip the unmutated run of the tests")
    parser.add_argument("--timeout", type=float, default=900.0, help="seconds per test run")
    args = parser.parse_args(argv)
    wanted = args.k.split(",")
    mutants = [m for m in MUTANTS if any(w in m.id for w in wanted)]
    if args.list:
        for m in mutants:
            print(f"{m.id:42s} {m.path}: {m.why}  [{' '.join(m.tests)}]")
        return 0
    if not mutants:
        print(f"error: no mutant id contains {args.k!r}", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="mutation_") as tmp:
        tree = make_copy(Path(tmp))
        problems = check_patterns(tree, mutants)
        if args.check and not problems:
            print(f"all {len(mutants)} patterns found once")
            return 0
        if problems:
            print("error: the code no longer has these mutation patterns (refactored? update dev/mutation.py):",
                  file=sys.stderr)
            for p in problems:
                print("  " + p, file=sys.stderr)
            return 2
        if not args.no_baseline:
            selected = sorted({t for m in mutants for t in m.tests})
            print(f"baseline: {len(selected)} test selections on the unmutated tree ...", flush=True)
            code, last, seconds = run_tests(tree, selected, args.timeout)
            if code != 0:
                print(f"error: the tests fail without any mutation ({last}); fix that first", file=sys.stderr)
                return 2
            print(f"baseline passes ({seconds:.0f} s)", flush=True)
        killed, survived = [], []
        for i, m in enumerate(mutants, start=1):
            path = tree / m.path
            original = path.read_text()
            path.write_text(original.replace(m.pattern, m.replacement))
            try:
                code, last, seconds = run_tests(tree, m.tests, args.timeout)
            finally:
                path.write_text(original)
            if code in (0, 5):
                survived.append(m)
                verdict = "SURVIVED" if code == 0 else "SURVIVED (no test ran)"
            else:
                killed.append(m)
                verdict = "killed" if code == 1 else f"killed (pytest exit {code})"
            print(f"[{i:2d}/{len(mutants)}] {verdict:9s} {m.id}  ({seconds:.0f} s; {m.why})", flush=True)
            if code == 1:
                print(f"          {last[:160]}", flush=True)
    total = len(mutants)
    print(f"\n{len(killed)} of {total} mutants killed ({100 * len(killed) / total:.0f} %), "
          f"{len(survived)} survived")
    for m in survived:
        note = m.survivor_note or "no explanation recorded: a test is missing for this error"
        print(f"  survivor {m.id} ({m.path}): {m.why}\n    why: {note}")
    return 0 if len(killed) >= REQUIRED_KILL_RATE * total else 1


if __name__ == "__main__":
    sys.exit(main())
