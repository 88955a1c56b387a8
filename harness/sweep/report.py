"""A campaign's summary (pass rates overall, per varied quantity, per controller) and its figures."""
from __future__ import annotations

import itertools
import json
import math
import re
from collections import Counter
from pathlib import Path

import numpy as np

QUANTILE_BINS = 4   # a random (or many-valued) quantity's pass rate is given per quartile
MAX_PAIR_MAPS = 15


def _rate(rows) -> dict:
    n = len(rows)
    passed = sum(bool(r["passed"]) for r in rows)
    return {"runs": n, "passed": passed, "pass_rate": passed / n if n else math.nan}


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _groups(rows, name: str) -> list[tuple[str, list]]:
    """(label, rows) per value of a varied quantity; quartile bins when it has many numeric values."""
    values = [r.get(name) for r in rows]
    distinct = sorted(set(values), key=lambda v: (not _is_number(v), v if _is_number(v) else str(v)))
    if len(distinct) <= 8 or not all(_is_number(v) for v in distinct):
        return [(f"{v:g}" if _is_number(v) else str(v), [r for r in rows if r.get(name) == v]) for v in distinct]
    edges = np.quantile(np.asarray(values, float), np.linspace(0, 1, QUANTILE_BINS + 1))
    groups = []
    for i, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        last = i == QUANTILE_BINS - 1
        members = [r for r in rows if lo <= r[name] < hi or (last and r[name] == hi)]
        groups.append((f"[{lo:.4g}, {hi:.4g}{']' if last else ')'}", members))
    return groups


def summarize(rows: list[dict], campaign) -> dict:
    statuses = Counter(r["status"] for r in rows)
    # failures grouped by their message with the numbers (times, values) left out
    reasons = Counter(re.sub(r"(?<![\w.])[-+]?\d+(\.\d*)?(e[-+]?\d+)?", "#", r["reason"])[:240]
                      for r in rows if r["status"] != "ok")
    missed = Counter(m for r in rows if r["status"] == "ok" for m in r["missed"].split(";") if m)
    summary = {"campaign": campaign.name, "criteria": campaign.criteria, **_rate(rows),
               "status": dict(statuses), "criteria_missed_by_finished_runs": dict(missed),
               "failure_reasons": [{"reason": k, "runs": v} for k, v in reasons.most_common(8)],
               "per_quantity": {}, "per_controller": {}}
    for name in campaign.varied:
        summary["per_quantity"][name] = [{"value": label, **_rate(g)} for label, g in _groups(rows, name)]
    for label in sorted({r["controller"] for r in rows}):
        group = [r for r in rows if r["controller"] == label]
        theta = np.array([r["max_abs_theta"] for r in group if r["status"] == "ok"], float)
        summary["per_controller"][label] = {
            **_rate(group),
            "max_abs_theta_median": float(np.median(theta)) if theta.size else None,
            "max_abs_theta_p95": float(np.quantile(theta, 0.95)) if theta.size else None,
            "max_abs_theta_max": float(theta.max()) if theta.size else None}
    return summary


def summary_text(summary: dict) -> str:
    lines = [f"# Campaign {summary['campaign']}", "",
             f"{summary['passed']} of {summary['runs']} runs pass ({100 * summary['pass_rate']:.1f} %); "
             f"criteria {json.dumps(summary['criteria'])}",
             "status: " + ", ".join(f"{k} {v}" for k, v in sorted(summary["status"].items()))]
    if summary["criteria_missed_by_finished_runs"]:
        lines.append("finished runs missing a criterion: " + ", ".join(
            f"{k} {v}" for k, v in summary["criteria_missed_by_finished_runs"].items()))
    for item in summary["failure_reasons"]:
        lines.append(f"- {item['runs']} x {item['reason']}")
    lines += ["", "## Per controller", "", "| controller | runs | pass rate | max|theta| median | p95 | max |",
              "|---|---|---|---|---|---|"]
    for label, s in summary["per_controller"].items():
        fmt = lambda v: f"{v:.4g}" if v is not None else "-"
        lines.append(f"| {label} | {s['runs']} | {100 * s['pass_rate']:.1f} % | {fmt(s['max_abs_theta_median'])} | "
                     f"{fmt(s['max_abs_theta_p95'])} | {fmt(s['max_abs_theta_max'])} |")
    lines += ["", "## Per varied quantity", ""]
    for name, groups in summary["per_quantity"].items():
        lines.append(f"- `{name}`: " + "; ".join(f"{g['value']}: {100 * g['pass_rate']:.0f} % of {g['runs']}"
                                                  for g in groups))
    return "\n".join(lines) + "\n"


def write_summary(out: Path, summary: dict) -> None:
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    (out / "summary.md").write_text(summary_text(summary))


def _axis_values(rows, name):
    """Numeric positions for a quantity: its values, or category indices for strings."""
    values = [r.get(name) for r in rows]
    distinct = set(values)
    if all(_is_number(v) for v in values):
        if len(distinct) > 8:
            return np.asarray(values, float), None
        # a grid: its values evenly spaced, labelled
        ordered = sorted(distinct)
        return np.array([ordered.index(v) for v in values], float), [f"{v:g}" for v in ordered]
    cats = sorted({str(v) for v in values})
    return np.array([cats.index(str(v)) for v in values], float), cats


def write_figures(out: Path, rows: list[dict], campaign, worst: list[dict]) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder = out / "figures"
    folder.mkdir(exist_ok=True)
    written = []
    varied = [n for n in campaign.varied if len({str(r.get(n)) for r in rows}) > 1]
    passed = np.array([bool(r["passed"]) for r in rows])
    for a, b in list(itertools.combinations(varied, 2))[:MAX_PAIR_MAPS]:
        xa, cats_a = _axis_values(rows, a)
        xb, cats_b = _axis_values(rows, b)
        fig, ax = plt.subplots(figsize=(5.5, 4.5))
        cells = {}
        for x, y, p in zip(xa, xb, passed):
            cells.setdefault((x, y), []).append(p)
        if len(cells) <= 0.5 * len(rows):  # grid x grid: one cell per pair, coloured by its pass rate
            xy = np.array(list(cells))
            rate = np.array([np.mean(v) for v in cells.values()])
            sc = ax.scatter(xy[:, 0], xy[:, 1], c=rate, cmap="RdYlGn", vmin=0, vmax=1, s=380, marker="s")
            for (x, y), members in cells.items():
                ax.annotate(f"{np.mean(members):.0%}\n{len(members)}", (x, y), ha="center", va="center",
                            fontsize=6)
            fig.colorbar(sc, ax=ax, label="pass rate (and runs per cell)")
        else:
            ax.scatter(xa[passed], xb[passed], c="tab:green", s=14, label="pass")
            ax.scatter(xa[~passed], xb[~passed], c="tab:red", marker="x", s=18, label="fail")
            ax.legend(fontsize=8, loc="best")
        for cats, setter in ((cats_a, ax.set_xticks), (cats_b, ax.set_yticks)):
            if cats:
                setter(range(len(cats)), [Path(c).stem if "/" in c else c for c in cats])
        ax.set_xlabel(a)
        ax.set_ylabel(b)
        ax.set_title(f"pass/fail: {a} x {b}", fontsize=10)
        ax.grid(True, alpha=0.3)
        fig.tight_layout()
        path = folder / f"passmap_{a}__{b}.png".replace("/", "_")
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(str(path))

    labels = sorted({r["controller"] for r in rows})
    data = [np.array([r["max_abs_theta"] for r in rows if r["controller"] == c and r["status"] == "ok"], float)
            for c in labels]
    if any(d.size for d in data):
        fig, ax = plt.subplots(figsize=(6.5, 4.0))
        finite = np.concatenate([d for d in data if d.size])
        bins = np.linspace(0, max(float(finite.max()), 1e-6), 40)
        for label, d in zip(labels, data):
            if d.size:
                ax.hist(d, bins=bins, alpha=0.55, label=f"{label} ({d.size} runs)")
        bound = campaign.criteria.get("max_abs_theta")
        if bound is not None:
            ax.axvline(bound, color="k", ls="--", lw=1, label=f"criterion {bound:g} rad")
        ax.set_xlabel("max |theta| over the run [rad]")
        ax.set_ylabel("runs")
        ax.set_title("max |theta| per controller (finished runs)", fontsize=10)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = folder / "max_theta_by_controller.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(str(path))

    if worst:
        fig, ax = plt.subplots(figsize=(7.0, 4.0))
        for w in worst:
            ax.plot(w["time"], w["theta"], lw=1.1,
                    label=f"run {w['index']} {w['controller']}: max {w['max_abs_theta']:.3g} rad"
                          f"{'' if w['passed'] else ' (fails)'}")
        bound = campaign.criteria.get("max_abs_theta")
        if bound is not None:
            for s in (1, -1):
                ax.axhline(s * bound, color="k", ls="--", lw=0.8)
        ax.set_xlabel("time t [s]")
        ax.set_ylabel(r"$\theta$ [rad]")
        ax.set_title(f"the {len(worst)} finished runs with the largest max |theta|", fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = folder / "worst_theta.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(str(path))
    return written
