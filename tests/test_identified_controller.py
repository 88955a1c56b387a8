"""NSLQC on the identified model (settings.model = identified): the C core's table
parser, its interpolation, its Riccati sweep and law, against a Python reference
on the same table (scipy's integration of the Riccati ODE on the interpolated
A, B), and the refusals (NMPC, bad tables)."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import solve_continuous_are

from controller import ControllerSettings
from controller.core.compiled import find_compiler
from controller.rolling import RollingController
from fmu_src.multibody import identification as ident

pytestmark = pytest.mark.skipif(find_compiler() is None, reason="needs a C compiler (gcc)")

S_H_RANGE = (0.35, 0.8458997098232027)  # SnakeModel().s_h_range: the paper's gait


def write_identified_csv(path, rows) -> str:
    """identified_model.csv by the identification's own writer, for rows of
    (s_h, psi0_d, A, B); the figures the controller does not read are left nan."""
    figures = dict(equilibrium_residual_nm=0.0, vaf_fit=math.nan, vaf_check=math.nan, **{"lambda": math.nan},
                   g=math.nan, det_QC=math.nan, high_order={"order": 4, "vaf_check": math.nan})
    table = {"source_hash": "test", "params": {}, "rows": [
        dict(s_h=float(s), psi0_d=float(psi), A=np.asarray(A, float), B=np.asarray(B, float).reshape(-1), **figures)
        for s, psi, A, B in rows]}
    ident.write_table(table, path)
    return path.with_suffix(".csv").read_text()


def simplified_rows(model, points=41):
    return [(r["s_h"], r["psi0_d"], r["A"], r["B"]) for r in ident.simplified_along(np.linspace(*S_H_RANGE, points))]


def perturbed_rows(model, points=25):
    """A table unlike the simplified model: its passive-joint row scaled along s_h, psi0_d shifted."""
    rows = []
    for i, (s, psi, A, B) in enumerate(simplified_rows(model, points)):
        A, B = A.copy(), B.copy()
        A[2] *= 0.7 + 0.02 * i
        B[2] *= 1.3 - 0.01 * i
        rows.append((s, psi + 0.1 * math.sin(7 * s), A, B))
    return rows


def read_csv(text: str):
    """(s_h, psi0_d, A (n x 4 x 4), B (n x 4)) read back by numpy (the Python side of the parse)."""
    lines = text.splitlines()
    names = lines[1].split(",")
    data = np.array([[float(v) for v in line.split(",")] for line in lines[2:] if line.strip()])
    col = {n: data[:, i] for i, n in enumerate(names)}
    A = np.stack([np.stack([col[f"A{i}{j}"] for j in range(1, 5)], -1) for i in range(1, 5)], 1)
    B = np.stack([col[f"B{i}"] for i in range(1, 5)], -1)
    return col["s_h"], col["psi0_d"], A, B


def interpolated(table, s_h):
    """identification.interpolate on the parsed table."""
    s, psi, A, B = table
    rows = [dict(s_h=s[i], psi0_d=psi[i], A=A[i], B=B[i]) for i in range(len(s))]
    return ident.interpolate({"rows": rows}, s_h)


def reference_riccati(table, settings: ControllerSettings):
    """S(t) by scipy: the CARE at t_end, then the Riccati ODE backwards (LSODA, tight tolerances)."""
    s = settings.resolved(S_H_RANGE)
    schedule = lambda t: s.s_h_start + (s.s_h_end - s.s_h_start) * min(max((t - s.t_start) / (s.t_end - s.t_start),
                                                                            0.0), 1.0)
    Q, r = s.Q, s.r
    _, A_f, B_f = interpolated(table, schedule(s.t_end))
    S_f = solve_continuous_are(A_f, B_f.reshape(4, 1), Q, np.array([[r]]))

    def rate(t, y):
        _, A, B = interpolated(table, schedule(t))
        S = y.reshape(4, 4)
        SB = S @ B
        return (-(S @ A) - A.T @ S + np.outer(SB, SB) / r - Q).ravel()

    # the table's kinks (linear interpolation) as integration breakpoints
    kinks = sorted({s.t_start + (x - s.s_h_start) / (s.s_h_end - s.s_h_start) * (s.t_end - s.t_start)
                    for x in table[0] if s.s_h_start < x < s.s_h_end} | {s.t_start, s.t_end}, reverse=True)
    pieces, y = [], S_f.ravel()
    for t0, t1 in zip(kinks[:-1], kinks[1:]):
        sol = solve_ivp(rate, (t0, t1), y, method="LSODA", rtol=1e-11, atol=1e-9, dense_output=True)
        pieces.append((t1, t0, sol.sol))
        y = sol.y[:, -1]

    def S(t):
        for lo, hi, f in pieces:
            if lo <= t <= hi:
                return f(t).reshape(4, 4)
        raise ValueError(t)
    return S, schedule


@pytest.fixture(scope="module")
def perturbed_table(tmp_path_factory, model):
    path = tmp_path_factory.mktemp("identified") / "identified_model.json"
    return write_identified_csv(path, perturbed_rows(model))


NSLQC = ControllerSettings.paper_nslqc(1e5, t_end=4.0)


def test_core_reads_the_table_and_interpolates_as_the_identification(functions, perturbed_table):
    ctrl = RollingController(functions, NSLQC.replace(model="identified"), identified_table=perturbed_table)
    table = read_csv(perturbed_table)
    lib, c_table = ctrl._library, ctrl.core.model_table
    assert c_table.n == len(table[0]) == 25
    for s_h in (0.2, 0.35, 0.3501, 0.5, 0.6123, 0.8459, 1.0):  # inside, at points, held beyond the ends
        psi_c, A_c, B_c = lib.model_table_eval(c_table, s_h)
        psi_p, A_p, B_p = interpolated(table, s_h)
        assert abs(psi_c - psi_p) <= 1e-15 and np.max(np.abs(A_c - A_p)) <= 1e-12 and np.max(np.abs(B_c - B_p)) <= 1e-14


def test_identified_nslqc_matches_scipy_on_the_same_table(functions, perturbed_table):
    settings = NSLQC.replace(model=1)
    ctrl = RollingController(functions, settings, identified_table=perturbed_table)
    table = read_csv(perturbed_table)
    S_ref, schedule = reference_riccati(table, settings)
    worst = 0.0
    for t in np.linspace(0.0, 4.0, 81):
        psi, _, B = interpolated(table, schedule(t))
        K_c, K_ref = B @ ctrl.riccati(t)[0], B @ S_ref(t)
        worst = max(worst, np.max(np.abs(K_c - K_ref)) / np.max(np.abs(K_ref)))
    assert worst < 1e-6, worst
    # the law and the reference about the table's equilibrium
    x = np.array([0.02, 0.3, -0.1, 0.05])
    for t in (0.0, 1.3, 3.99):
        psi, _, B = interpolated(table, schedule(t))
        u_ref = -(B @ S_ref(t) @ (x - [0, psi, 0, 0])) / settings.r
        u, info = ctrl.step(t, x)
        assert abs(u - u_ref) <= 1e-6 * max(1.0, abs(u_ref)), (t, u, u_ref)
        assert info.psi0_ref == pytest.approx(psi, abs=1e-15) and ctrl.psi0_ref(t) == info.psi0_ref


def test_a_table_of_the_simplified_model_gives_the_simplified_nslqc(functions, tmp_path, model):
    text = write_identified_csv(tmp_path / "identified_model.json", simplified_rows(model, 201))
    simplified = RollingController(functions, NSLQC)
    identified = RollingController(functions, NSLQC.replace(model="identified"), identified_table=text)
    x = np.array([0.01, 0.2, 0.0, 0.0])
    for t in np.linspace(0.0, 4.0, 41):
        u_s, u_i = simplified.nslqc_law(t, x), identified.nslqc_law(t, x)
        # only the table's linear interpolation between 201 points differs
        assert abs(u_i - u_s) <= 2e-3 * max(1.0, abs(u_s)), (t, u_s, u_i)
        assert abs(identified.psi0_ref(t) - simplified.psi0_ref(t)) < 1e-4


def test_nmpc_with_the_identified_model_is_refused_by_the_core(functions, perturbed_table):
    from controller.core.binding import CoreError
    with pytest.raises(CoreError, match=r"NMPC .* needs the simplified model") as caught:
        RollingController(functions, ControllerSettings(model="identified"), identified_table=perturbed_table)
    assert caught.value.name == "model"


def test_identified_without_a_table_is_refused(functions):
    from controller.core.binding import CoreError
    with pytest.raises(CoreError, match="needs the identified table"):
        RollingController(functions, NSLQC.replace(model=1))
    with pytest.raises(ValueError, match="model must be"):
        NSLQC.replace(model="multibody").validate()


def _mutate(text, line, column, value):
    lines = text.splitlines()
    fields = lines[line].split(",")
    fields[column] = value
    lines[line] = ",".join(fields)
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("change, message", [
    (lambda t: t.replace("snake-identified-model/1", "snake-identified-model/2", 1), "not a snake-identified-model/1"),
    (lambda t: t.split("\n", 1)[1], "not a snake-identified-model/1"),
    (lambda t: _mutate(t, 5, 5, "nan"), r"point 4 .* not finite"),
    (lambda t: _mutate(t, 7, 0, "0.2"), "strictly ascending: point 6"),
    (lambda t: _mutate(t, 3, 4, "x1"), "line 4, column 5: not a number"),
    (lambda t: t.replace("psi0_d,", "psi_d,", 1), "column 2 missing"),
    (lambda t: "\n".join(t.splitlines()[:3]) + "\n", "needs 2 to 256 points in s_h, has 1"),
    (lambda t: t.rstrip("\n") + ",1\n", "more fields"),
], ids=["version", "no-format-line", "nan", "non-monotone", "text", "missing-column", "one-point", "extra-field"])
def test_bad_tables_are_refused_with_a_message(functions, perturbed_table, change, message):
    from controller.core.binding import CoreError
    with pytest.raises(CoreError, match=message) as caught:
        RollingController(functions, NSLQC.replace(model=1), identified_table=change(perturbed_table))
    assert caught.value.name == "model_table" and str(caught.value).startswith("identified table: ")


ASAN_DRIVER = r"""
#include "rolling_core.h"
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
/* argv[1]: a good table; argv[2..]: texts to parse (each must be refused, never crash) */
static char *slurp(const char *path) {
    FILE *f = fopen(path, "rb"); long n; char *text;
    if (!f) return NULL;
    fseek(f, 0, SEEK_END); n = ftell(f); fseek(f, 0, SEEK_SET);
    text = (char *)malloc((size_t)n + 1);
    if (fread(text, 1, (size_t)n, f) != (size_t)n) { fclose(f); free(text); return NULL; }
    fclose(f); text[n] = 0; return text;
}
int main(int argc, char **argv) {
    static RcModelTable table; RcSettings s; RcError err; RcState st; RcStepOutput out; int i, k, refused = 0;
    double x[4] = {0.02, 0.2, 0, 0};
    char *good = slurp(argv[1]);
    if (!good || rc_model_table_parse(good, &table, &err) != RC_OK) { printf("good: %s\n", err.message); return 1; }
    for (i = 2; i < argc; ++i) {
        char *text = slurp(argv[i]);
        if (text && rc_model_table_parse(text, &table, &err) == RC_ERROR && err.message[0]) ++refused;
        free(text);
    }
    if (rc_model_table_parse(good, &table, &err) != RC_OK) return 2;
    rc_settings_default(&s);
    s.mode = RC_NSLQC; s.model = RC_MODEL_IDENTIFIED; s.t_end = 2.0;
    for (k = 0; k < 3; ++k) {
        RcSolver *sv = rc_solver_create_model(&s, &table, calloc, free, &err);
        if (!sv) { printf("create failed: %s\n", err.message); return 3; }
        rc_reset(sv, &st);
        for (i = 0; i < 300; ++i) rc_step(sv, &st, i * 1e-3, x, &out);
        rc_solver_free(sv);
    }
    if (rc_solver_create_model(&s, NULL, calloc, free, &err) != NULL) return 4;
    free(good);
    printf("ok refused %d\n", refused);
    return 0;
}
"""


def test_table_parser_is_clean_under_address_sanitizer(tmp_path, perturbed_table):
    """Bad texts (cut short, a last row without its newline and fields, empty, a huge header) through the
    C parser with -fsanitize=address,undefined: refused, never a crash or a leak."""
    import subprocess
    from controller.core.codegen import write_controller_sources
    files = write_controller_sources(tmp_path, 5, 1, 1, False, derivative="exact")  # the NSLQC structure
    (tmp_path / "driver.c").write_text(ASAN_DRIVER)
    good = tmp_path / "good.csv"
    good.write_text(perturbed_table)
    bad = ["", "#", "# snake-identified-model/1", "# snake-identified-model/1\n", perturbed_table[:200],
           perturbed_table.rstrip("\n").rsplit(",", 3)[0], "# snake-identified-model/1 x\n" + ",".join(["A11"] * 500) + "\n",
           perturbed_table.replace(",", ",,", 1), perturbed_table.replace("\n", "\n\n") + "1,2,3\n",
           "\n".join(perturbed_table.splitlines()[:2] + perturbed_table.splitlines()[2:3] * 300) + "\n"]
    paths = []
    for i, text in enumerate(bad):
        paths.append(tmp_path / f"bad{i}.csv")
        paths[-1].write_text(text)
    exe = tmp_path / "driver"
    cmd = ["gcc", "-std=c99", "-O1", "-g", "-fsanitize=address,undefined", "-fno-omit-frame-pointer",
           "-fno-sanitize-recover=all", "-Wall", "-Wextra", "-Wpedantic", "-Werror", "-I", str(tmp_path),
           *map(str, files), str(tmp_path / "driver.c"), "-o", str(exe), "-lm"]
    subprocess.run(cmd, check=True, capture_output=True, text=True)
    run = subprocess.run([str(exe), str(good), *map(str, paths)], capture_output=True, text=True,
                         env={"ASAN_OPTIONS": "detect_leaks=1"})
    assert run.returncode == 0 and f"ok refused {len(bad)}" in run.stdout, run.stdout + run.stderr
