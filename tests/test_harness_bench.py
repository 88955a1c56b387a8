"""harness/bench.py glue that needs no FMU run."""
from types import SimpleNamespace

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
