"""Uniform controllability along the gait schedule (paper Section 5.2, Figs. 10-11)."""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from fmu_src.model.snake_model import SnakeModel


def controllability_along_schedule(model: SnakeModel, t_start: float = 0.0, t_end: float = 10.0,
                                   n_points: int = 400):
    """det Q_C and 1/cond(Q_C) on a grid of s_h, for s_h linear over [t_start, t_end].

    ds_h/dt enters Q_C through the chain rule (d/dt p_k = s_h_rate * dp_k/ds_h),
    evaluated symbolically in the model, not by finite differences.
    """
    if t_end <= t_start:
        raise ValueError("t_end must be > t_start")
    lo, hi = model.s_h_range
    rate = (hi - lo) / (t_end - t_start)
    s_h = np.linspace(lo, hi, n_points)
    det = np.empty(n_points)
    inv_cond = np.empty(n_points)
    for i, s in enumerate(s_h):
        Q_C = model.controllability(s, rate)
        det[i] = np.linalg.det(Q_C)
        inv_cond[i] = 1.0 / np.linalg.cond(Q_C)
    return s_h, det, inv_cond


def write_controllability(out_dir: Path, model: SnakeModel | None = None, n_points: int = 400) -> dict:
    """Write controllability.csv and controllability.png; return summary figures."""
    model = model or SnakeModel()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    s_h, det, inv_cond = controllability_along_schedule(model, n_points=n_points)
    with open(out_dir / "controllability.csv", "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(["s_h", "det", "inv_cond"])
        for row in zip(s_h, det, inv_cond):
            writer.writerow([f"{v:.12g}" for v in row])
    _plot(out_dir / "controllability.png", s_h, det, inv_cond)
    interior = (s_h > s_h[0] + 0.05) & (s_h < s_h[-1] - 0.05)
    i_min = np.flatnonzero(interior)[np.argmin(np.abs(det[interior]))]
    return {
        "det_one_sign": bool(np.all(det < 0) or np.all(det > 0)),
        "det_sign": int(np.sign(det[0])),
        "det_min_abs_interior_s_h": float(s_h[i_min]),
        "det_abs_at_end": float(abs(det[-1])),
        "det_abs_median": float(np.median(np.abs(det))),
        "inv_cond_min": float(inv_cond.min()),
    }


def _plot(path: Path, s_h, det, inv_cond) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_det, ax_cond) = plt.subplots(2, 1, figsize=(6.4, 6.0), sharex=True)
    ax_det.plot(s_h, det, color="C0")
    ax_det.axhline(0.0, color="k", lw=0.6)
    ax_det.set_ylabel("det $Q_C$")
    ax_det.set_title("Fig. 10: determinant of the controllability matrix")
    ax_cond.plot(s_h, inv_cond, color="C1")
    ax_cond.set_yscale("log")
    ax_cond.set_ylabel("1 / cond($Q_C$)")
    ax_cond.set_xlabel("head position parameter $s_h$ [m]")
    ax_cond.set_title("Fig. 11: reciprocal of the condition number")
    for ax in (ax_det, ax_cond):
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
