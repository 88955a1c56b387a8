"""The lean update's speed levers keep its numbers (issue 11, controller/README.md
"Where its time goes"): the trig continuation at the difference tangent's
shifted point, the inlined fmax / fmin of the generated C."""
from __future__ import annotations

import shutil
import subprocess

import casadi as ca
import numpy as np
import pytest

from controller.core import codegen as native_codegen
from controller.nmpc.lean import LeanCGMRESBuilder, _replay_shifted
from controller.model_functions import ModelFunctions
from fmu_src.model.snake_model import FRICTION_SMOOTHING_VELOCITY, SnakeModel


def test_replay_continues_trig_and_tanh_like_direct_evaluation():
    """Shifts far larger than the tangent's (<= 1e-5, tanh argument <= 1e-2) so
    that every series term counts: angle shift 3e-2 (its e^5 / 120 term is 2e-10,
    the first dropped one 4e-15), tanh argument shift 0.1 (d^9 term 2e-11, the
    first dropped one 9e-14)."""
    x, y = ca.SX.sym("x", 3), ca.SX.sym("y", 2)
    v = FRICTION_SMOOTHING_VELOCITY
    out = ca.vertcat(ca.sin(x[0]) * y[1] + ca.cos(x[1]) ** 2, ca.sin(x[1]) / (2 + ca.cos(x[0])),
                     ca.tanh(x[2] / v) * y[0], ca.sin(y[0]))  # sin(y[0]): not continued
    f = ca.Function("f", [x, y], [out, ca.jacobian(out, x)])
    rng = np.random.default_rng(3)
    for _ in range(5):
        bx, by = rng.normal(size=3), rng.normal(size=2)
        bx[2] *= v  # tanh argument of order one
        ex = np.array([3e-2, -3e-2, 0.1 * v]) * rng.uniform(0.8, 1, size=3)
        ey = np.array([1e-2, 1e-2])
        outs, continued = _replay_shifted(f, [ca.SX(bx), ca.SX(by)], [ca.SX(ex), ca.SX(ey)],
                                          angles={(0, 0), (0, 1)}, rates={(0, 2)})
        direct = f(bx + ex, by + ey)
        for got, want in zip(outs, direct):
            got, want = np.asarray(ca.DM(got), float), np.asarray(want, float)
            assert np.allclose(got, want, rtol=1e-12, atol=1e-12), np.max(np.abs(got - want))
        # sin/cos of x0, x1 (and the derivatives' cos/sin) and the tanh (and its derivative's)
        assert continued >= 5


def _forward_stage(warm, trig):
    model = ModelFunctions.from_model(SnakeModel(5))
    builder = LeanCGMRESBuilder(model, 4, 2, tangent="difference", warm=warm, geometry_input=True,
                                trig_continuation=trig)
    return model, builder


@pytest.mark.parametrize("warm", [True, False], ids=["lean-warm", "lean-difference"])
def test_lean_stage_with_trig_continuation_equals_the_re_evaluated_one(warm):
    model, fast = _forward_stage(warm, True)
    _, slow = _forward_stage(warm, False)
    stage_fast, stage_slow = fast.lean_forward.function, slow.lean_forward.function
    ops = {name: sum(1 for k in range(stage_fast.n_instructions()) if stage_fast.instruction_id(k) == op)
           for name, op in (("sin", ca.OP_SIN), ("cos", ca.OP_COS), ("tanh", ca.OP_TANH))}
    assert ops == {"sin": 2, "cos": 2, "tanh": 1}  # the base point's only
    lo, hi = model.s_h_range_values
    rng = np.random.default_rng(7)
    for s_h in np.linspace(lo, hi, 7)[1:-1]:
        G = np.asarray(model.geometry(s_h, model.p), float).reshape(-1)
        x = np.array([rng.normal(0, 0.3), model.psi0_ref(s_h) + rng.normal(0, 0.2), rng.normal(0, 2e-3),
                      rng.normal(0, 0.5)])
        args = [x, rng.normal(size=4), rng.normal(size=fast.nw)]
        if warm:
            args.append(rng.normal(size=fast.nw) * 50)
        args += [G, rng.normal(size=G.size) * 0.3, 1e-2, 1e-2, model.p]
        got, want = stage_fast(*args), stage_slow(*args)
        for a, b in zip(got, want):
            a, b = np.asarray(a, float), np.asarray(b, float)
            # the tangent divides the shifted point's round-off by h ~ 1e-5
            assert np.allclose(a, b, rtol=1e-8, atol=1e-8 * max(1.0, np.max(np.abs(b)))), np.max(np.abs(a - b))


def test_generated_fmax_fmin_are_inline_with_the_c99_nan_rule(tmp_path):
    """The inline casadi_fmax / casadi_fmin of rc_casadi.c against libm's fmax / fmin."""
    text = "casadi_real casadi_fmax(casadi_real x, casadi_real y) {\n  return fmax(x, y);\n}\n" \
           "casadi_real casadi_fmin(casadi_real x, casadi_real y) {\n  return fmin(x, y);\n}\n"
    inlined = native_codegen._inline_min_max(text)
    assert "fmax(x, y)" not in inlined and "fmin(x, y)" not in inlined
    assert native_codegen._inline_min_max(text + text) == text + text  # not CasADi's helper once: unchanged
    assert "no-semantic-interposition" in native_codegen.GENERATED_PRAGMAS
    compiler = shutil.which("gcc") or shutil.which("cc")
    if compiler is None:
        pytest.skip("no C compiler")
    program = tmp_path / "minmax.c"
    program.write_text("#include <math.h>\n#include <stdio.h>\n#define casadi_real double\n"
                       + inlined.replace("casadi_fmax", "my_fmax").replace("casadi_fmin", "my_fmin") + r"""
int main(void) {
    double v[] = {1.0, -2.5, 3.0, NAN, INFINITY, -INFINITY, 0.5};
    int i, j, bad = 0;
    for (i = 0; i < 7; ++i)
        for (j = 0; j < 7; ++j) {
            double a = my_fmax(v[i], v[j]), b = fmax(v[i], v[j]), c = my_fmin(v[i], v[j]), d = fmin(v[i], v[j]);
            if (!((a == b) || (isnan(a) && isnan(b))) || !((c == d) || (isnan(c) && isnan(d)))) ++bad;
        }
    printf("%d\n", bad);
    return bad != 0;
}
""")
    exe = tmp_path / "minmax"
    subprocess.run([compiler, "-std=c99", "-O2", str(program), "-o", str(exe), "-lm"], check=True)
    assert subprocess.run([str(exe)], capture_output=True, text=True).stdout.strip() == "0"


def test_generated_update_dispatches_to_its_avx_copy(tmp_path):
    """rc_update calls rc_update_avx where the CPU has AVX (bit-identical: AVX
    without FMA, no contraction); the copy is one more C file of the build,
    with rc_update's work sizes."""
    files = native_codegen.write_controller_sources(tmp_path, n_horizon=2, kmax=1, derivative="lean-fdh")
    names = [f.name for f in files]
    assert "rc_casadi_avx.c" in names
    main = (tmp_path / "rc_casadi.c").read_text()
    assert main.count("if (rc_update_avx_supported()) return rc_update_avx(arg, res, iw, w, mem);") == 1
    avx = (tmp_path / "rc_casadi_avx.c").read_text()
    assert '#pragma GCC target("avx")' in avx and "fma" not in avx.split("*/", 1)[0].lower()
    assert "int rc_update_avx(const casadi_real** arg" in avx
    # a CasADi that spells rc_update differently: no dispatch (and no copy)
    assert native_codegen._dispatch_update("int rc_update(void) { return 0; }") is None


def test_reciprocal_replay_equals_the_model_value_and_gradient():
    """a and its gradient in (x, u, G) with x / m written x * (1 / m)
    (LeanCGMRESBuilder's reciprocals option) against the model's own graph, to round-off;
    the builder with reciprocals=False keeps the model's divisions."""
    model = ModelFunctions.from_model(SnakeModel(5))
    builder = LeanCGMRESBuilder(model, 2, 1, tangent="difference", geometry_input=True)
    reference = builder._model_gradient_function(True)
    x, u, G, p = ca.SX.sym("x", 4), ca.SX.sym("u"), ca.SX.sym("G", model.n_geometry), ca.SX.sym("p", model.p.size)
    (a, grad), _ = _replay_shifted(reference, [x, u, G, p], None, angles=set(), rates=set(), reciprocals=True)
    replayed = ca.Function("replayed", [x, u, G, p], [a, grad])
    ops = [replayed.instruction_id(k) for k in range(replayed.n_instructions())]
    assert ops.count(ca.OP_DIV) < 5  # of 17 (the ones by constants stay)
    lo, hi = model.s_h_range_values
    rng = np.random.default_rng(11)
    for s_h in np.linspace(lo, hi, 6)[1:-1]:
        G0 = np.asarray(model.geometry(s_h, model.p), float).reshape(-1)
        args = [rng.normal(0, 0.5, size=4), rng.normal(), G0, model.p]
        for got, want in zip(replayed(*args), reference(*args)):
            got, want = np.asarray(got, float), np.asarray(want, float)
            assert np.allclose(got, want, rtol=1e-13, atol=1e-13 * np.max(np.abs(want))), np.max(np.abs(got - want))
    # the option reaches the update's stage: without it, the model's divisions stay
    divisions = {}
    for reciprocals in (True, False):
        stage = LeanCGMRESBuilder(model, 2, 1, tangent="difference", geometry_input=True,
                                  reciprocals=reciprocals).lean_forward.function
        divisions[reciprocals] = sum(1 for k in range(stage.n_instructions())
                                     if stage.instruction_id(k) == ca.OP_DIV)
    assert divisions[True] + 10 < divisions[False], divisions
