"""Recompute the paper report's verdicts from the files of a `python -m harness paper` run.

The report (paper_summary.json, report.md) says for each claim whether it
holds.  Here every verdict is recomputed from the run CSVs and
controllability.csv with this module's own arithmetic (max, RMS, CPU sums) and
its own copy of the criteria, so the report cannot agree with itself by
construction.  Used by tests/test_harness_fmus.py after its paper run.
"""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

# The criteria as the paper states them (§5.2 Fig. 10: "close to 0 around s_h = 0.44 m";
# §5.4: "0.53 s") and as the project documents its readings of the others (README,
# harness/paper/report.py).  harness.paper.report.CRITERIA must equal these.
EXPECTED_CRITERIA = {
    "det_min_s_h_m": 0.44,
    "det_min_s_h_tolerance_m": 0.02,
    "det_small_fraction_of_median": 0.1,
    "theta_close_rad": 0.05,
    "paper_nmpc_cpu_s": 0.53,
}
INTERIOR_MARGIN_M = 0.05  # the interior minimum of |det| is sought this far from the ends


def _read(path: Path) -> dict[str, list[float]]:
    with open(path) as fh:
        rows = list(csv.reader(fh))
    return {name: [float(r[i]) for r in rows[1:]] for i, name in enumerate(rows[0])}


def _max_abs(values) -> float:
    return max(abs(v) for v in values)


def _rms(values) -> float:
    return math.sqrt(math.fsum(v * v for v in values) / len(values))


def _median(values) -> float:
    ordered = sorted(values)
    n = len(ordered)
    return ordered[n // 2] if n % 2 else 0.5 * (ordered[n // 2 - 1] + ordered[n // 2])


def run_figures(csv_path: Path) -> dict[str, float]:
    """The figures of one run, from its CSV only (last row: t_end, no step after it)."""
    d = _read(csv_path)
    steps = len(d["time"]) - 1
    return {
        "max_theta": _max_abs(d["theta"]),
        "rms_theta": _rms(d["theta"]),
        "max_psi0_error": _max_abs([p - r for p, r in zip(d["psi0"], d["psi0_ref"])]),
        "max_u": _max_abs(d["u"][:steps]),
        "max_dpsi0": _max_abs(d["dpsi0"]),
        "max_dtheta": _max_abs(d["dtheta"]),
        "cpu": math.fsum(d["solve_time"][:steps]),
        "last_solve_time": d["solve_time"][-1],
        "max_solve": max(d["solve_time"][:steps]),
        "dt": d["time"][1] - d["time"][0],
        "t_span": d["time"][-1] - d["time"][0],
    }


def recompute(out_dir: Path) -> dict[str, bool]:
    """claim id -> verdict, from the files alone (plus the measured Riccati time)."""
    out_dir = Path(out_dir)
    summary = json.loads((out_dir / "paper_summary.json").read_text())
    c = EXPECTED_CRITERIA
    ctrl = _read(out_dir / "controllability.csv")
    s_h, det, ic = ctrl["s_h"], ctrl["det"], ctrl["inv_cond"]
    interior = [i for i, s in enumerate(s_h) if s_h[0] + INTERIOR_MARGIN_M < s < s_h[-1] - INTERIOR_MARGIN_M]
    i_min = min(interior, key=lambda i: abs(det[i]))
    median_det = _median([abs(v) for v in det])
    median_ic = _median(ic)
    small = c["det_small_fraction_of_median"] * median_det
    verdicts = {
        "controllable": all(v < 0 for v in det),
        "det_close_to_zero": (abs(s_h[i_min] - c["det_min_s_h_m"]) <= c["det_min_s_h_tolerance_m"]
                              and abs(det[i_min]) < small and abs(det[-1]) < small),
        "inv_cond_large": ic[i_min] >= median_ic and ic[-1] >= median_ic,
    }
    runs = {p.parent.name: run_figures(p) for p in sorted((out_dir / "runs").glob("*/result.csv"))}
    q7, q8, lq, mpc = runs["nslqc_q1e7"], runs["nslqc_q1e8"], runs["nslqc_fig13"], runs["nmpc_fig13"]
    fast_dt = summary.get("fast_dt")
    fast_mpc = runs.get(f"nmpc_fig13_dt{fast_dt:g}") if fast_dt else None
    fast_lq = runs.get(f"nslqc_fig13_dt{fast_dt:g}") if fast_dt else None
    riccati = summary["riccati_solve_s"]
    verdicts.update({
        "nslqc_theta_close": max(q7["max_theta"], q8["max_theta"]) < c["theta_close_rad"],
        "nslqc_dpsi0_error_large": q7["max_dpsi0"] > q7["max_dtheta"] and q8["max_dpsi0"] > q8["max_dtheta"],
        "weight_reduces_error": q8["max_theta"] < q7["max_theta"] and q8["rms_theta"] < q7["rms_theta"],
        "nmpc_smaller_theta": mpc["max_theta"] < lq["max_theta"],
        "nmpc_smaller_psi0": mpc["max_psi0_error"] < lq["max_psi0_error"],
        "nmpc_smaller_input": mpc["max_u"] < lq["max_u"],
        "nmpc_cpu_paper": (fast_mpc or mpc)["cpu"] <= c["paper_nmpc_cpu_s"],
        "nmpc_real_time": mpc["cpu"] < mpc["t_span"] and mpc["max_solve"] < mpc["dt"],
        "nslqc_more_calculation": (riccati is not None and riccati + (fast_lq or lq)["cpu"]
                                   > (fast_mpc or mpc)["cpu"]),
    })
    return verdicts, runs


def check_report(out_dir: Path) -> list[str]:
    """Every disagreement between the report and the recomputation (empty: they agree)."""
    out_dir = Path(out_dir)
    summary = json.loads((out_dir / "paper_summary.json").read_text())
    verdicts, runs = recompute(out_dir)
    problems = []
    if summary.get("criteria") != EXPECTED_CRITERIA:
        problems.append(f"criteria {summary.get('criteria')} differ from the documented {EXPECTED_CRITERIA}")
    rows = {r["id"]: r for r in summary["claims"]}
    if set(rows) != set(verdicts):
        problems.append(f"claim ids {sorted(rows)} differ from the recomputed {sorted(verdicts)}")
    for claim_id, holds in verdicts.items():
        if claim_id in rows and rows[claim_id]["holds"] != holds:
            problems.append(f"{claim_id}: report says holds={rows[claim_id]['holds']}, recomputed {holds}")
    for name, fig in runs.items():
        if fig["last_solve_time"] != 0.0:
            problems.append(f"{name}: last row solve_time {fig['last_solve_time']} (no step after t_end)")
        metrics = summary["runs"][name]
        for key, ours in (("max_abs_theta_rad", "max_theta"), ("rms_theta_rad", "rms_theta"),
                          ("max_abs_u_rad_s2", "max_u"), ("controller_cpu_s", "cpu")):
            if not math.isclose(metrics[key], fig[ours], rel_tol=1e-9, abs_tol=1e-15):
                problems.append(f"{name}: {key} = {metrics[key]!r} in the summary, {fig[ours]!r} from the CSV")
    # the report's table shows the summary's figures (4 significant digits)
    report = (out_dir / "report.md").read_text()
    for name in ("nslqc_q1e7", "nslqc_q1e8", "nslqc_fig13", "nmpc_fig13"):
        fig = runs[name]
        expected = f"| {name} | {fig['max_theta']:.4g} | {fig['rms_theta']:.4g} |"
        if expected not in report:
            problems.append(f"report.md has no run row starting {expected!r}")
    held = sum(verdicts.values())
    if f"**{held} of {len(verdicts)} claims hold.**" not in report:
        problems.append(f"report.md does not say '{held} of {len(verdicts)} claims hold'")
    return problems
