"""`python -m harness paper --beyond-paper`: the real-time iteration (mode 1, update "rti")
beside C/GMRES on Fig. 13 as a section of report.md (issue 11's optional
mode, compared side by side in the paper report)."""
from __future__ import annotations

import math

from controller.fmu.native_build import FMU_DERIVATIVE
from harness.paper.report import beyond_paper_runs, write_report


def test_beyond_paper_section_compares_rti_with_cgmres(tmp_path):
    runs = beyond_paper_runs(dt=1e-2, t_end=3.0)
    (cgmres, cg), (rti, rt) = runs.items()
    assert cgmres.startswith("C/GMRES") and rti.startswith("real-time iteration")
    # the settings the loops ran with: both NMPC (mode 1), the RTI by its update's one name
    assert (cg["mode"], rt["mode"]) == (1, 1) and rt["derivative"] == "rti"
    assert cg["derivative"] == FMU_DERIVATIVE  # the native FMU's C/GMRES update
    for m in (cg, rt):
        assert m["steps"] == 301 and m["fallbacks"] == 0
        assert all(math.isfinite(m[k]) and m[k] > 0 for k in ("max_abs_theta", "controller_cpu_s"))
    # two solvers of the same OCP: the same closed loop to a few per cent (measured over
    # 10 s at 1 ms: max|theta| 0.04871 / 0.04867 rad); a wrong mode or model would not be
    assert abs(rt["max_abs_theta"] - cg["max_abs_theta"]) <= 0.05 * cg["max_abs_theta"]
    assert rt["max_abs_theta"] != cg["max_abs_theta"]  # two solvers: never the same loop to the last bit
    report = tmp_path / "report.md"
    settings = dict(plant="p.fmu", controller="c.fmu", dt=1e-2, t_end=3.0, plant_interface="cs", rtol=1e-12,
                    s_h_input="continuous")
    write_report(report, [], {}, settings, runs)
    text = report.read_text()
    assert "## Beyond the paper: real-time iteration beside C/GMRES" in text
    assert f"| {rti} | {rt['max_abs_theta']:.4g} |" in text and f"| {cgmres} | {cg['max_abs_theta']:.4g} |" in text
    write_report(report, [], {}, settings)  # without: no section
    assert "Beyond the paper" not in report.read_text()
