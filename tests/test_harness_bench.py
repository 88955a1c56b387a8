"""The benchmarks' command (controller/bench.py) and harness/bench.py glue that need no FMU run."""
from types import SimpleNamespace

import pytest

from controller import bench as controller_bench
from harness import bench


def test_two_controllers_of_one_kind_keep_both_figures(monkeypatch):
    # two native builds (e.g. exact vs lean) used to share the key "native", so the
    # second replaced the first and the summary's "me" lookup raised KeyError
    native = SimpleNamespace(description=SimpleNamespace(generationTool="snake native build"))
    monkeypatch.setattr(bench, "read_fmu", lambda path, role: native)
    monkeypatch.setattr(bench, "_cosim_run", lambda plant, controller, dt, t_end, interface: {"interface": interface})
    out = bench._cosim_figures("plant.fmu", ["build/exact/C.fmu", "build/lean/C.fmu", "other/C.fmu"], 1e-3, 1.0)
    assert list(out) == ["native", "native-C", "native-C-2"]
    assert set(out["native"]) == {"fmu", "me", "cs"}
    assert set(out["native-C"]) == {"fmu", "cs"} and out["native-C"]["fmu"] == "build/lean/C.fmu"


@pytest.mark.parametrize("argv, expected", [
    ([], ["updates"]),
    (["--json", "--no-recovery"], ["updates", "--json", "--no-recovery"]),
    (["--native", "--no-optimality", "--variants", "lean-fwc4", "rti"],
     ["native", "--no-optimality", "--variants", "lean-fwc4", "rti"]),
    (["--recovery", "terminal_weight=1", "--negative"], ["recovery", "terminal_weight=1", "--negative"]),
    (["--rti", "--json"], ["rti", "--json"]),
    (["--core"], ["core"]),
    (["native", "--variants", "rti"], ["native", "--variants", "rti"]),  # already a subcommand
])
def test_earlier_flag_spelling_maps_to_the_subcommand(argv, expected):
    assert controller_bench._subcommand_argv(argv) == expected


def _recording(monkeypatch, name):
    seen = []
    monkeypatch.setattr(controller_bench, name, lambda args, parser: seen.append(args))
    return seen


def test_earlier_entry_points_run_the_same_subcommands(monkeypatch):
    from controller.fmu import bench as fmu_bench

    seen = _recording(monkeypatch, "_cmd_fmu")
    assert fmu_bench.main(["build/X.fmu", "--steps", "7"]) == 0
    assert (seen[0].command, seen[0].fmu, seen[0].steps) == ("fmu", "build/X.fmu", 7)
    seen = _recording(monkeypatch, "_cmd_native")
    controller_bench.main(["--native", "--no-optimality", "--variants", "lean-fwc4", "rti"])
    assert (seen[0].command, seen[0].variants, seen[0].no_optimality) == ("native", ["lean-fwc4", "rti"], True)
    seen = _recording(monkeypatch, "_cmd_native_fmu")
    controller_bench.main(["native-fmu", "out/build"])
    assert seen[0].build_dir == "out/build"


def test_cosim_subcommand_is_the_harness_bench(monkeypatch):
    import harness.cli

    calls = []
    monkeypatch.setattr(harness.cli, "main", lambda argv: calls.append(argv) or 2)
    assert controller_bench.main(["cosim", "--json", "--t-end", "0.5"]) == 2  # its exit status passed on
    assert calls == [["bench", "--json", "--t-end", "0.5"]]


def test_native_bench_labels_each_update_once_by_its_name(monkeypatch, capsys):
    """native --variants lean-fwc4 lean-warm-cubic4: one run of that update (the
    FMU's default), keyed by its name, beside exact."""
    import controller.core.binding as native_core

    built = []
    monkeypatch.setattr(native_core.CoreLibrary, "build", classmethod(
        lambda cls, *a, derivative="exact", **k: built.append(derivative) or derivative))
    fake = {"native_us_median": 1.0, "native_us_p99": 1.0, "native_us_max": 1.0, "total_cpu_s": 1.0,
            "max_abs_theta": 1.0, "max_abs_psi0_error": 1.0, "fallbacks": 0, "warm_guard_events": 0,
            "records": [], "table_s": 0.0}
    monkeypatch.setattr(controller_bench, "native_run", lambda model, settings, library, dt, instants=(): dict(fake))
    monkeypatch.setattr(controller_bench, "native_flops", lambda model, settings, name: {"total": 1})
    monkeypatch.setattr(controller_bench, "_model", lambda: SimpleNamespace(k=5))
    controller_bench.main(["native", "--no-optimality", "--json", "--variants", "lean-fwc4", "lean-warm-cubic4"])
    assert sorted(set(built)) == ["exact", "lean-warm-cubic4"] and len(built) == 8  # 2 settings x 2 loops x 2
    figures = __import__("json").loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert figures["native_fmu_derivative"] == "lean-warm-cubic4"
    assert "native_fig13_lean-warm-cubic4_speedup" in figures and not any("lean-fwc4" in k for k in figures)
