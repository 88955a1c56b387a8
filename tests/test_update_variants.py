"""The update variants' registry (controller/updates.py): every name and earlier
code resolves to one record, the records build the graphs the codes built,
and every place that names an update accepts both spellings."""
from __future__ import annotations

import pytest

from controller import updates
from controller.settings import ControllerSettings

# The earlier codes and what they built (the table rolling.LEAN_TANGENTS held,
# "tangent[-half][-warm][-every<m>-<kind>]" for LeanCGMRESBuilder), written out
# as builder options: the oracle the registry's records must reproduce.
EARLIER_CODES = {
    "lean": dict(tangent="exact"),
    "lean-fd": dict(tangent="difference"),
    "lean-gn": dict(tangent="gauss-newton"),
    "lean-h": dict(tangent="exact", half_horizon_tangent=True),
    "lean-fdh": dict(tangent="difference", half_horizon_tangent=True),
    "lean-fw": dict(tangent="difference", warm=True),
    **{f"lean-fw{letter}{m}": dict(tangent="difference", warm=True, every=m, interpolation=kind, kink_guard=True)
       for letter, kind in (("i", "linear"), ("c", "cubic")) for m in (2, 3, 4)},
}
DEFAULTS = dict(half_horizon_tangent=False, warm=False, every=None, interpolation=None, kink_guard=False)


@pytest.mark.parametrize("code", sorted(EARLIER_CODES))
def test_each_earlier_code_is_an_alias_of_the_same_lean_update(code):
    variant = updates.resolve(code)
    assert code in variant.aliases and variant.name != code
    assert updates.resolve(variant.name) is variant and updates.same_update(code, variant.name)
    expected = {**DEFAULTS, **EARLIER_CODES[code]}
    if expected["every"] is None:
        expected["kink_guard"] = variant.kink_guard  # no interpolation: the guard does nothing
    assert variant.lean_options() == expected
    assert variant.warm_guarded == expected["warm"] == updates.is_warm(code)


def test_names_say_what_the_update_does():
    assert updates.canonical("lean-fwc4") == "lean-warm-cubic4"
    assert updates.canonical("lean-fdh") == "lean-difference-half"
    warm = updates.resolve("lean-warm-cubic4")
    assert (warm.tangent, warm.correction, warm.every, warm.interpolation, warm.kink_guard) == \
        ("difference", "warm-defect", 4, "cubic", True)
    assert [v.name for v in updates.VARIANTS if v.warm_guarded] == [
        n for n in updates.names() if n.startswith("lean-warm")]


def test_where_each_update_runs():
    # RollingController is a facade over the C core: what runs in Python is what the core builds
    assert updates.names("python") == updates.names("core")
    assert "rti" in updates.names("core") and "difference" not in updates.names("core")
    with pytest.raises(ValueError, match="unknown update 'difference'"):
        updates.resolve("difference", "core")
    with pytest.raises(ValueError) as error:
        updates.resolve("lean-newton")
    assert "lean-warm-cubic4" in str(error.value) and "lean-fwc4" in str(error.value)


def test_settings_accept_both_spellings_and_key_the_cache_by_the_update():
    from controller.model_functions import ModelFunctions
    from controller.core.binding import CoreLibrary
    from fmu_src.model.snake_model import SnakeModel

    functions = ModelFunctions.from_model(SnakeModel())
    old, new = (ControllerSettings(derivative=d, n_horizon=4).resolved(functions.s_h_range_values)
                for d in ("lean-fwc4", "lean-warm-cubic4"))
    assert old.derivative == "lean-fwc4"  # kept as given (files and FMUs report it)

    def key(s):
        return CoreLibrary.structure_key(functions, s.n_horizon, s.kmax, s.bounded, s.derivative)
    assert key(old) == key(new)
    assert key(old) != key(old.replace(derivative="lean-warm-cubic3"))
    with pytest.raises(ValueError, match="derivative"):
        ControllerSettings(derivative="lean-newton").resolved(functions.s_h_range_values)


def test_core_and_build_options_accept_both_spellings(capsys):
    import build_fmu
    from controller.core.codegen import DERIVATIVES

    assert {"lean-fwc4", "lean-warm-cubic4", "rti", "exact"} <= set(DERIVATIVES)
    assert "difference" not in DERIVATIVES
    for name in ("lean-warm-cubic4", "lean-fwc4"):  # parsed; the bad --kmax stops it before a build
        with pytest.raises(SystemExit):
            build_fmu.main(["--only", "native-controller", "--derivative", name, "--kmax", "0"])
        assert "--kmax" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        build_fmu.main(["--only", "native-controller", "--derivative", "lean-warm-spline4", "--kmax", "0"])
    assert "invalid choice" in capsys.readouterr().err


def test_the_registry_is_the_benches_list():
    from controller import bench
    assert all(updates.resolve(v).core for v in updates.NATIVE_BENCH_VARIANTS)
    assert all(updates.resolve(v).python for v in updates.PYTHON_BENCH_VARIANTS)
    assert bench.NATIVE_VARIANTS == updates.NATIVE_BENCH_VARIANTS
