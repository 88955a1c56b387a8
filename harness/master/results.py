"""Results of a closed-loop run: CSV, metrics JSON, and the paper-style plot."""
from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np


def write_csv(path: Path, data: np.ndarray) -> None:
    """One column per field; 17 significant digits so the file round-trips exactly."""
    with open(path, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(data.dtype.names)
        for row in data:
            writer.writerow([f"{float(v):.17g}" for v in row])


def read_csv(path: Path) -> np.ndarray:
    with open(path) as fh:
        rows = list(csv.reader(fh))
    names = rows[0]
    values = np.array(rows[1:], dtype=float)
    data = np.zeros(len(values), dtype=[(n, np.float64) for n in names])
    for i, name in enumerate(names):
        data[name] = values[:, i]
    return data


def _rms(values: np.ndarray) -> float:
    return float(math.sqrt(np.mean(np.square(values)))) if values.size else 0.0


def metrics(data: np.ndarray) -> dict:
    """Tracking and effort figures of one run.

    The commands are those applied on each interval, so the last row (which
    repeats the held command at t_end) is left out of the u figures.
    """
    names = data.dtype.names
    theta = data["theta"]
    u = data["u"][:-1]
    result = {
        "max_abs_theta_rad": float(np.max(np.abs(theta))),
        "rms_theta_rad": _rms(theta),
        "max_abs_psi0_error_rad": (float(np.max(np.abs(data["psi0"] - data["psi0_ref"])))
                                   if "psi0_ref" in names else None),
        "max_abs_u_rad_s2": float(np.max(np.abs(u))) if u.size else 0.0,
        "rms_u_rad_s2": _rms(u),
        "controller_cpu_s": float(np.sum(data["solve_time"])) if "solve_time" in names else None,
    }
    if "residual" in names:
        result["max_residual"] = float(np.max(data["residual"][:-1])) if u.size else 0.0
    if "control_lost" in names:  # the controller's declared loss of control (latched output)
        lost = np.nonzero(data["control_lost"])[0]
        result["control_lost"] = bool(lost.size)
        result["control_lost_at_s"] = float(data["time"][lost[0]]) if lost.size else None
    return result


def run_summary(result, config, plant_path, controller_path) -> dict:
    """metrics() plus how the run was made and where the time went."""
    summary = metrics(result.data)
    config = getattr(result, "config", None) or config   # dt and t_end as resolved from the FMUs
    ctrl_us = result.controller_step_wall_s * 1e6
    summary.update({
        "wall_s": result.wall_s,
        "dt_s": config.dt,
        "t_end_s": config.t_end,
        "n_steps": int(len(result.data) - 1),
        "plant_interface": result.plant_interface,
        "cvode_rtol": config.rtol if result.plant_interface == "me" else None,
        "s_h_input": "ramp" if result.s_h_ramp else "held",
        "coupling": config.coupling,
        "controller_init_wall_s": result.controller_init_wall_s,
        "plant_fmu": str(plant_path),
        "controller_fmu": str(controller_path),
        "plant_fmi_version": getattr(result, "fmi_versions", {}).get("plant"),
        "controller_fmi_version": getattr(result, "fmi_versions", {}).get("controller"),
        "params": dict(config.params),
        "param_targets": dict(result.param_targets),
        "controller_step_us_median": float(np.median(ctrl_us)),
        "plant_step_us_median": float(np.median(result.plant_step_wall_s * 1e6)),
    })
    if "solve_time" in result.data.dtype.names:
        # what the controller FMU costs beyond the controller's own computation
        overhead = ctrl_us - result.data["solve_time"][:-1] * 1e6
        summary["controller_fmu_overhead_us_median"] = float(np.median(overhead))
    return summary


def write_metrics(path: Path, summary: dict) -> None:
    with open(path, "w") as fh:
        json.dump(summary, fh, indent=2)
        fh.write("\n")


_PANELS = (  # field, axis label, reference (field name or constant)
    ("theta", r"$\theta$ [rad]", 0.0),
    ("psi0", r"$\psi_0$ [rad]", "psi0_ref"),
    ("dtheta", r"$\dot\theta$ [rad/s]", 0.0),
    ("dpsi0", r"$\dot\psi_0$ [rad/s]", 0.0),
    ("u", r"$u = \ddot\psi_0$ [rad/s$^2$]", None),
)


def plot_runs(path: Path, runs: list[tuple[str, np.ndarray, str]], title: str) -> None:
    """Paper Figs. 12-13 style: theta, psi0, dtheta, dpsi0, u against time.

    ``runs`` is a list of (legend label, data, line style); the reference
    x_d = [0, psi0_d(s_h(t)), 0, 0] is drawn dash-dotted (from the first run).
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(_PANELS), 1, figsize=(7.0, 10.5), sharex=True)
    reference_data = runs[0][1]
    for ax, (name, label, reference) in zip(axes, _PANELS):
        if isinstance(reference, str) and reference in reference_data.dtype.names:
            ax.plot(reference_data["time"], reference_data[reference], "k-.", lw=1.0, label="reference")
        elif isinstance(reference, float):
            ax.axhline(reference, color="k", ls="-.", lw=1.0, label="reference")
        for i, (run_label, data, style) in enumerate(runs):
            t, values = data["time"], data[name]
            if name == "u":  # the command is held over each interval
                ax.step(t, values, where="post", ls=style, color=f"C{i}", lw=1.1, label=run_label)
            else:
                ax.plot(t, values, ls=style, color=f"C{i}", lw=1.1, label=run_label)
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("time t [s]")
    axes[0].set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
