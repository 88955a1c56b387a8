"""`python -m harness paper`: the paper's Section 5 with both FMUs, and report.md.

Runs (paper schedule s_h: 0.35 m -> 2*pi*r_c over 10 s, start at equilibrium):

* Fig. 10-11: controllability of the linearisation along the schedule;
* Fig. 12: NSLQC with Q = diag(1e7,1,1,1) and diag(1e8,1,1,1), r = 1;
* Fig. 13: NMPC (C/GMRES, T_f = 1 s, alpha = 1) against NSLQC, both with
  Q = diag(1e5, 2e5, 5e3, 1), r = 1;
* the NMPC again at the controller's recommended sampling period, for the
  computation-time claim (the paper does not state its sampling period).

Each claim of Sections 5.2-5.4 becomes a row of report.md: the claim, the
figure measured here, and whether it holds, by a criterion stated in the row
(its numbers all in CRITERIA).  Every run, the recommended-sampling ones too,
is written to runs/<name>/result.csv, so the verdicts can be recomputed from
the files (tests/paper_check.py does).
"""
from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from harness.master.cosim import RunConfig, run_cosimulation
from harness.master.interface import read_fmu
from harness.master.results import metrics, plot_runs, run_summary, write_csv, write_metrics

Q_FIG13 = dict(q_theta=1e5, q_psi0=2e5, q_dtheta=5e3, q_dpsi0=1.0, r=1.0)
CASES = {  # name -> controller FMU parameters
    "nslqc_q1e7": dict(mode=0, q_theta=1e7, q_psi0=1.0, q_dtheta=1.0, q_dpsi0=1.0, r=1.0),
    "nslqc_q1e8": dict(mode=0, q_theta=1e8, q_psi0=1.0, q_dtheta=1.0, q_dpsi0=1.0, r=1.0),
    "nslqc_fig13": dict(mode=0, **Q_FIG13),
    # the paper's formulation, eq. 33 without terminal cost (the FMUs' default is terminal_weight = 1)
    "nmpc_fig13": dict(mode=1, horizon=1.0, alpha=1.0, terminal_weight=0.0, **Q_FIG13),
}
# Every number the report's verdicts are judged by, in one place (each claim
# row below cites the entries it uses; tests/paper_check.py recomputes the
# verdicts from the run files with its own copy of these values).
CRITERIA = {
    # §5.2, Fig. 10: where the paper sees det Q_C come close to 0, and how close
    "det_min_s_h_m": 0.44,
    "det_min_s_h_tolerance_m": 0.02,
    "det_small_fraction_of_median": 0.1,   # "close to 0": below this share of the median |det|
    # §5.3, Fig. 12: our reading of "closely follow": a small fraction of the 3 rad roll sweep
    "theta_close_rad": 0.05,
    # §5.4: the paper's NMPC computation time for the whole 10 s
    "paper_nmpc_cpu_s": 0.53,
}
# former names, for importers; the rows read CRITERIA
PAPER_NMPC_CPU_S = CRITERIA["paper_nmpc_cpu_s"]
THETA_CLOSE_RAD = CRITERIA["theta_close_rad"]
RECOMMENDED_SAMPLING_FALLBACK = 0.01


def _recommended_sampling_period() -> float:
    try:
        from controller.settings import RECOMMENDED_SAMPLING_PERIOD
        return float(RECOMMENDED_SAMPLING_PERIOD)
    except Exception:
        return RECOMMENDED_SAMPLING_FALLBACK


def riccati_solve_time(params: dict, repeats: int = 3) -> float | None:
    """Wall time of the NSLQC's backward Riccati solve (the library the FMU carries), best of a few."""
    try:
        from controller.model_functions import ModelFunctions
        from controller.nslqc import solve_riccati
        from controller.schedule import GaitSchedule
        from controller.settings import ControllerSettings
        from fmu_src.model.snake_model import SnakeModel
    except ImportError:
        return None
    model = ModelFunctions.from_model(SnakeModel())
    settings = ControllerSettings(**{k: v for k, v in params.items() if k != "mode"},
                                  mode=0).resolved(model.s_h_range_values)
    schedule = GaitSchedule.from_settings(settings)
    return min(solve_riccati(model, schedule, settings.Q, settings.r, use_cache=False).solve_time
               for _ in range(repeats))


def _near(s_h, values, target):
    return float(values[int(np.argmin(np.abs(s_h - target)))])


def controllability_claims(out_dir: Path) -> tuple[list[dict], dict]:
    from fmu_src.model.snake_model import SnakeModel
    from harness.paper.controllability import controllability_along_schedule, write_controllability

    model = SnakeModel()
    summary = write_controllability(out_dir, model)
    s_h, det, inv_cond = controllability_along_schedule(model)
    median_det = float(np.median(np.abs(det)))
    median_ic = float(np.median(inv_cond))
    where = summary["det_min_abs_interior_s_h"]
    det_min = _near(s_h, np.abs(det), where)
    det_end = float(abs(det[-1]))
    ic_min_point, ic_end = _near(s_h, inv_cond, where), float(inv_cond[-1])
    c = CRITERIA
    rows = [
        dict(id="controllable", section="5.2",
             claim="det Q_C < 0 for every s_h in [0.35, 0.846] m: the linearised system is "
                   "uniformly controllable (Fig. 10)",
             measured=f"det Q_C ranges over [{det.min():.4g}, {det.max():.4g}] on {len(s_h)} points",
             criterion="det < 0 at every point",
             holds=bool(np.all(det < 0))),
        dict(id="det_close_to_zero", section="5.2",
             claim="det Q_C comes close to 0 around s_h = 0.44 m and 0.85 m (Fig. 10)",
             measured=f"interior minimum of |det| at s_h = {where:.3f} m (|det| = {det_min:.4g}, "
                      f"{100 * det_min / median_det:.1f} % of the median |det|); at s_h = {s_h[-1]:.3f} m "
                      f"|det| = {det_end:.4g} ({100 * det_end / median_det:.1f} %)",
             criterion=f"minimum within {c['det_min_s_h_tolerance_m']:g} m of {c['det_min_s_h_m']:g} m, both below "
                       f"{100 * c['det_small_fraction_of_median']:g} % of the median |det|",
             holds=bool(abs(where - c["det_min_s_h_m"]) <= c["det_min_s_h_tolerance_m"]
                        and det_min < c["det_small_fraction_of_median"] * median_det
                        and det_end < c["det_small_fraction_of_median"] * median_det)),
        dict(id="inv_cond_large", section="5.2",
             claim="1/cond(Q_C) is rather large at those points: Q_C is not close to singular "
                   "(Fig. 11)",
             measured=f"1/cond = {ic_min_point:.3g} at {where:.3f} m and {ic_end:.3g} at {s_h[-1]:.3f} m; "
                      f"median over the interval {median_ic:.3g}, minimum {inv_cond.min():.3g}",
             criterion="1/cond at both points at least the median over the interval",
             holds=bool(ic_min_point >= median_ic and ic_end >= median_ic)),
    ]
    return rows, summary


def _fmt(x, unit=""):
    return f"{x:.4g}{(' ' + unit) if unit else ''}"


def closed_loop_claims(m: dict, fast: dict, fast_dt: float, dt: float,
                       riccati_s: float | None, t_end: float) -> list[dict]:
    q7, q8, lq, mpc = m["nslqc_q1e7"], m["nslqc_q1e8"], m["nslqc_fig13"], m["nmpc_fig13"]
    theta_close, cpu_paper = CRITERIA["theta_close_rad"], CRITERIA["paper_nmpc_cpu_s"]
    rows = [
        dict(id="nslqc_theta_close", section="5.3",
             claim="With NSLQC the realised theta closely follows the reference theta_d = 0 "
                   "(Fig. 12)",
             measured=f"max |theta| = {_fmt(q7['max_abs_theta_rad'], 'rad')} (Q = diag(1e7,1,1,1)), "
                      f"{_fmt(q8['max_abs_theta_rad'], 'rad')} (diag(1e8,1,1,1)); RMS "
                      f"{_fmt(q7['rms_theta_rad'])}, {_fmt(q8['rms_theta_rad'])} rad",
             criterion=f"max |theta| < {theta_close} rad in both cases, while psi0 sweeps about 3 rad",
             holds=bool(max(q7["max_abs_theta_rad"], q8["max_abs_theta_rad"]) < theta_close)),
        dict(id="nslqc_dpsi0_error_large", section="5.3",
             claim="There is a relatively large tracking error in d(psi0)/dt (Fig. 12)",
             measured=f"max |dpsi0 - 0| = {_fmt(q7['max_abs_dpsi0'], 'rad/s')} and "
                      f"{_fmt(q8['max_abs_dpsi0'], 'rad/s')}; max |dtheta| = {_fmt(q7['max_abs_dtheta'], 'rad/s')} "
                      f"and {_fmt(q8['max_abs_dtheta'], 'rad/s')}",
             criterion="the d(psi0)/dt error exceeds the d(theta)/dt error in both cases",
             holds=bool(q7["max_abs_dpsi0"] > q7["max_abs_dtheta"] and q8["max_abs_dpsi0"] > q8["max_abs_dtheta"])),
        dict(id="weight_reduces_error", section="5.3",
             claim="Increasing the weight on theta reduces the tracking error (Fig. 12)",
             measured=f"max |theta| {_fmt(q7['max_abs_theta_rad'])} -> {_fmt(q8['max_abs_theta_rad'])} rad, "
                      f"RMS {_fmt(q7['rms_theta_rad'])} -> {_fmt(q8['rms_theta_rad'])} rad (1e7 -> 1e8)",
             criterion="both smaller with 1e8",
             holds=bool(q8["max_abs_theta_rad"] < q7["max_abs_theta_rad"]
                        and q8["rms_theta_rad"] < q7["rms_theta_rad"])),
        dict(id="nmpc_smaller_theta", section="5.4",
             claim="NMPC achieves a smaller error in theta than NSLQC with the same Q (Fig. 13)",
             measured=f"max |theta| NMPC {_fmt(mpc['max_abs_theta_rad'], 'rad')}, "
                      f"NSLQC {_fmt(lq['max_abs_theta_rad'], 'rad')}",
             criterion="NMPC < NSLQC",
             holds=bool(mpc["max_abs_theta_rad"] < lq["max_abs_theta_rad"])),
        dict(id="nmpc_smaller_psi0", section="5.4",
             claim="NMPC achieves a smaller error in psi0 than NSLQC (Fig. 13)",
             measured=f"max |psi0 - psi0_d| NMPC {_fmt(mpc['max_abs_psi0_error_rad'], 'rad')}, "
                      f"NSLQC {_fmt(lq['max_abs_psi0_error_rad'], 'rad')}",
             criterion="NMPC < NSLQC",
             holds=bool(mpc["max_abs_psi0_error_rad"] < lq["max_abs_psi0_error_rad"])),
        dict(id="nmpc_smaller_input", section="5.4",
             claim="... with a smaller input (Fig. 13)",
             measured=f"max |u| NMPC {_fmt(mpc['max_abs_u_rad_s2'], 'rad/s2')}, "
                      f"NSLQC {_fmt(lq['max_abs_u_rad_s2'], 'rad/s2')}",
             criterion="NMPC < NSLQC",
             holds=bool(mpc["max_abs_u_rad_s2"] < lq["max_abs_u_rad_s2"])),
    ]
    cpu = mpc["controller_cpu_s"]
    fast_mpc, fast_lq = fast.get("nmpc_fig13"), fast.get("nslqc_fig13")
    measured = f"NMPC controller CPU (sum of solve_time) over {t_end:g} s: {_fmt(cpu, 's')} at dt = {dt:g} s"
    if fast_mpc is not None:
        measured += (f"; {_fmt(fast_mpc['controller_cpu_s'], 's')} at the controller's recommended "
                     f"dt = {fast_dt:g} s (max abs theta there {_fmt(fast_mpc['max_abs_theta_rad'], 'rad')})")
    reference = fast_mpc if fast_mpc is not None else mpc
    if fast_mpc is not None and cpu > cpu_paper:
        measured += f"; at dt = {dt:g} s it is above {cpu_paper} s"
    rows.append(dict(id="nmpc_cpu_paper", section="5.4",
                     claim=f"Solving the NMPC took {cpu_paper} s for the whole 10 s",
                     measured=measured,
                     criterion=f"<= {cpu_paper} s at the controller's recommended sampling period "
                               f"({fast_dt:g} s; the paper does not state its own)",
                     holds=bool(reference["controller_cpu_s"] <= cpu_paper)))
    rows.append(dict(id="nmpc_real_time", section="5.4",
                     claim="... therefore NMPC can be used in real time",
                     measured=f"{_fmt(cpu, 's')} of controller CPU for {t_end:g} s simulated at dt = {dt:g} s; "
                              f"longest single update {_fmt(mpc['max_solve_time_s'] * 1e3, 'ms')}",
                     criterion="total CPU below the simulated time and every update shorter than dt",
                     holds=bool(cpu < t_end and mpc["max_solve_time_s"] < dt)))
    ricc = 0.0 if riccati_s is None else riccati_s

    def totals(lq_run, mpc_run, at):
        return (f"at dt = {at:g} s NSLQC {_fmt(ricc + lq_run['controller_cpu_s'], 's')} "
                f"(online {_fmt(lq_run['controller_cpu_s'], 's')}) vs NMPC {_fmt(mpc_run['controller_cpu_s'], 's')}")

    measured = f"Riccati solve {_fmt(ricc, 's') if riccati_s is not None else 'not measured'}; totals " \
               + totals(lq, mpc, dt)
    compare_lq, compare_mpc = lq, mpc
    if fast_mpc is not None and fast_lq is not None:
        measured += "; " + totals(fast_lq, fast_mpc, fast_dt)
        compare_lq, compare_mpc = fast_lq, fast_mpc
        if ricc + lq["controller_cpu_s"] <= cpu:
            measured += f" (at dt = {dt:g} s the NSLQC total is the smaller one)"
    rows.append(dict(id="nslqc_more_calculation", section="5.4",
                     claim="NSLQC requires more calculation (it solves the Riccati differential "
                           "equation) than NMPC",
                     measured=measured,
                     criterion="NSLQC total (Riccati + online) above the NMPC total, at the recommended "
                               "sampling period as for the 0.53 s claim",
                     holds=bool(riccati_s is not None and ricc + compare_lq["controller_cpu_s"]
                                > compare_mpc["controller_cpu_s"])))
    return rows


def _extra_metrics(data: np.ndarray) -> dict:
    return {"max_abs_dpsi0": float(np.max(np.abs(data["dpsi0"]))),
            "max_abs_dtheta": float(np.max(np.abs(data["dtheta"]))),
            "max_solve_time_s": float(np.max(data["solve_time"])) if "solve_time" in data.dtype.names else 0.0}


# Beyond the paper (issue 11's optional third mode): the real-time iteration
# (controller/nmpc/rti.py, mode 2) beside C/GMRES on the Fig. 13 scenario.  Through
# the controller library's closed loop, not the FMUs: INTERFACES.md names
# modes 0 and 1, so the pythonfmu controller FMU refuses mode 2 and the native
# one runs RTI only as a separate build (build_fmu.py --derivative rti).
def beyond_paper_runs(dt: float, t_end: float) -> dict:
    """{label: ClosedLoopResult.summary() + the update} of the Fig. 13 NMPC
    case (paper formulation, N = 15) with C/GMRES (the native FMU's lean
    update, compiled) and with the RTI, each closing the library's loop."""
    from controller import ControllerSettings
    from controller.closed_loop import simulate
    from controller.model_functions import ModelFunctions
    from controller.fmu.native_build import FMU_DERIVATIVE
    from fmu_src.model.snake_model import SnakeModel

    functions = ModelFunctions.from_model(SnakeModel())
    runs = {}
    for label, overrides in ((f"C/GMRES ({FMU_DERIVATIVE})", dict(mode=1, derivative=FMU_DERIVATIVE)),
                             ("real-time iteration (mode 2)", dict(mode=2))):
        settings = ControllerSettings.paper_nmpc(**overrides)
        result = simulate(functions, settings, dt=dt, t_end=t_end)
        runs[label] = {**result.summary(), "update_us_median": float(np.median(result.solve_time[1:]) * 1e6),
                       "mode": int(result.settings.mode_id), "derivative": result.settings.derivative}
    return runs


def write_report(path: Path, rows: list[dict], runs: dict, settings: dict, beyond: dict | None = None) -> None:
    held = sum(r["holds"] for r in rows)

    def edition(role: str) -> str:  # both editions have the same file names
        version = settings.get(f"{role}_fmi_version")
        return f" (FMI {version})" if version else ""

    lines = [
        "# Reproduction of Sections 5.2-5.4 with the FMUs",
        "",
        f"Ariizumi et al., *Passive Joint Control of a Snake Robot by Rolling Motion*. Plant "
        f"`{settings['plant']}`{edition('plant')} and controller `{settings['controller']}`{edition('controller')} "
        f"co-simulated by the harness "
        f"(`python -m harness paper`): communication step {settings['dt']:g} s, plant as "
        f"{settings['plant_interface'].upper()}"
        + (f" (CVode, rtol {settings['rtol']:g})" if settings["plant_interface"] == "me" else "")
        + f", s_h given to the plant as {settings['s_h_input']}, {settings['t_end']:g} s.",
        "",
        f"**{held} of {len(rows)} claims hold.**",
        "",
        "| § | claim | measured here | criterion | holds |",
        "|---|---|---|---|---|",
    ]
    def cell(text: str) -> str:  # a literal | would end the table cell
        return text.replace("|", "\\|")

    for r in rows:
        lines.append(f"| {r['section']} | {cell(r['claim'])} | {cell(r['measured'])} | {cell(r['criterion'])} | "
                     f"{'yes' if r['holds'] else '**no**'} |")
    lines += ["", "## Runs", "",
              "| run | max abs theta [rad] | RMS theta [rad] | max abs psi0-psi0_d [rad] | max abs u [rad/s2] | "
              "RMS u [rad/s2] | controller CPU [s] | wall [s] | control lost |",
              "|---|---|---|---|---|---|---|---|---|"]
    for name, m in runs.items():
        # the controller's declared loss of control (its control_lost output; "-" if it has none)
        lost = ("-" if "control_lost" not in m else
                f"**yes**, at {m['control_lost_at_s']:.4g} s" if m["control_lost"] else "no")
        lines.append(f"| {name} | {m['max_abs_theta_rad']:.4g} | {m['rms_theta_rad']:.4g} | "
                     f"{m['max_abs_psi0_error_rad']:.4g} | {m['max_abs_u_rad_s2']:.4g} | {m['rms_u_rad_s2']:.4g} | "
                     f"{m['controller_cpu_s']:.4g} | {m['wall_s']:.3g} | {lost} |")
    lines += ["", "Figures: `controllability.png` (Figs. 10-11), `fig12_nslqc.png`, `fig13_nmpc_vs_nslqc.png`; "
              "per-run CSV and metrics in `runs/`.", ""]
    if beyond:
        lines += ["## Beyond the paper: real-time iteration beside C/GMRES", "",
                  f"Fig. 13's NMPC case (paper formulation, N = 15) in the controller library's closed loop "
                  f"at {settings['dt']:g} s (not through the FMUs: the FMU interface names modes 0 and 1; "
                  f"controller/README.md, \"Real-time iteration\"). Controller CPU = the compiled updates' "
                  f"solve_time summed, with the Python call around each.", "",
                  "| update | max abs theta [rad] | max abs psi0-psi0_d [rad] | max abs u [rad/s2] | "
                  "controller CPU [s] | update median [us] | fallbacks |",
                  "|---|---|---|---|---|---|---|"]
        for label, m in beyond.items():
            lines.append(f"| {label} | {m['max_abs_theta']:.4g} | {m['max_abs_psi0_error']:.4g} | "
                         f"{m['max_abs_u']:.4g} | {m['controller_cpu_s']:.4g} | {m['update_us_median']:.3g} | "
                         f"{m['fallbacks']} |")
        lines.append("")
    failed = [r for r in rows if not r["holds"]]
    if failed:
        lines += ["## Claims that do not hold here", ""]
        for r in failed:
            lines.append(f"- §{r['section']} {r['claim']}: {r['measured']} (criterion: {r['criterion']}).")
        lines.append("")
    path.write_text("\n".join(lines))


def run_paper(out_dir: Path, plant_path, controller_path, dt: float = 1e-3, t_end: float = 10.0,
              plant_interface: str | None = None, rtol: float = 1e-12, progress: bool | None = None,
              beyond_paper: bool = False) -> dict:
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    plant = read_fmu(plant_path, "plant")
    controller = read_fmu(controller_path, "controller")
    base = RunConfig(dt=dt, t_end=t_end, plant_interface=plant_interface, rtol=rtol, progress=progress)
    base.validate()

    rows, controllability = controllability_claims(out_dir)
    data, summaries = {}, {}
    for name, params in CASES.items():
        config = replace(base, params=dict(params), label=name)
        result = run_cosimulation(plant, controller, config)
        data[name] = result.data
        summary = run_summary(result, config, plant.path, controller.path)
        summary.update(_extra_metrics(result.data))
        summaries[name] = summary
        run_dir = out_dir / "runs" / name
        run_dir.mkdir(parents=True, exist_ok=True)
        write_csv(run_dir / "result.csv", result.data)
        write_metrics(run_dir / "metrics.json", summary)

    # The computation-time claims again at the controller's recommended sampling period.
    fast_dt = _recommended_sampling_period()
    fast = {}
    if abs(fast_dt - dt) > 1e-12:
        for name in ("nmpc_fig13", "nslqc_fig13"):
            config = replace(base, dt=fast_dt, params=dict(CASES[name]), label=f"{name}_dt{fast_dt:g}")
            result = run_cosimulation(plant, controller, config)
            fast[name] = run_summary(result, config, plant.path, controller.path)
            fast[name].update(_extra_metrics(result.data))
            summaries[f"{name}_dt{fast_dt:g}"] = fast[name]
            # written too, so every figure of the report can be recomputed from files
            run_dir = out_dir / "runs" / f"{name}_dt{fast_dt:g}"
            run_dir.mkdir(parents=True, exist_ok=True)
            write_csv(run_dir / "result.csv", result.data)
            write_metrics(run_dir / "metrics.json", fast[name])

    plot_runs(out_dir / "fig12_nslqc.png",
              [("NSLQC, Q = diag(1e7,1,1,1)", data["nslqc_q1e7"], "--"),
               ("NSLQC, Q = diag(1e8,1,1,1)", data["nslqc_q1e8"], "-")],
              "Fig. 12: NSLQC with two weights (reference dash-dotted)")
    plot_runs(out_dir / "fig13_nmpc_vs_nslqc.png",
              [("NMPC (C/GMRES)", data["nmpc_fig13"], "-"),
               ("NSLQC", data["nslqc_fig13"], "--")],
              "Fig. 13: NMPC vs NSLQC, Q = diag(1e5, 2e5, 5e3, 1) (reference dash-dotted)")

    riccati_s = riccati_solve_time(CASES["nslqc_fig13"])
    rows += closed_loop_claims(summaries, fast, fast_dt, dt, riccati_s, t_end)
    first = summaries["nmpc_fig13"]
    settings = dict(plant=plant.path.name, controller=controller.path.name, plant_fmi_version=plant.fmi_version,
                    controller_fmi_version=controller.fmi_version, dt=dt, t_end=t_end,
                    plant_interface=first["plant_interface"], rtol=rtol, s_h_input=first["s_h_input"])
    beyond = beyond_paper_runs(dt, t_end) if beyond_paper else None
    write_report(out_dir / "report.md", rows, summaries, settings, beyond)
    result = {"claims_total": len(rows), "claims_holding": int(sum(r["holds"] for r in rows)),
              "beyond_paper": beyond,
              "claims": rows, "criteria": dict(CRITERIA), "fast_dt": fast_dt if fast else None,
              "controllability": controllability, "runs": summaries,
              "riccati_solve_s": riccati_s, "settings": settings}
    with open(out_dir / "paper_summary.json", "w") as fh:
        json.dump(result, fh, indent=2)
    return result
