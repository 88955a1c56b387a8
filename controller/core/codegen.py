"""All generated C of the native controller core (controller/core/c/rolling_core.c).

    write_controller_sources(directory, k, n_horizon, kmax, bounded, derivative=...) -> [C files]

writes into ``directory``:

* ``rc_casadi.c`` / ``rc_casadi.h``: the CasADi functions, every one with the
  robot parameter vector p as a RUN-TIME input (the FMU accepts other robot
  parameters without a compiler):
  - ``rc_update``: the C/GMRES update: derivative "exact" = controller/nmpc/cgmres.py
    (CGMRESBuilder(..., runtime_p=True)); a lean one ("lean-ad", "lean-warm-cubic4", ...)
    = controller/nmpc/lean.py (LeanCGMRESBuilder(..., geometry_input=True)),
    with the tabulated geometry at the stage points as a last input, plus
    ``rc_lean_stages(t, params)`` (those stage points) and
    ``rc_geometry_slope(s_h, p)`` (the exact [G; dG/ds_h], the table's
    samples) for controller/core/c/rc_lean.c; "rti" = the real-time iteration of
    controller/nmpc/rti.py (RTIBuilder(..., geometry_input=True), Python's mode 2),
    with the same inputs and table as a lean one, run under the core's mode 1;
  - ``rc_riccati_interval``, ``rc_riccati_rate``: the fixed-step backward
    Riccati sweep of controller/nslqc.py (riccati_functions), the same
    function the Python NSLQC evaluates;
  - ``rc_lq_terms(s_h, p) -> (A, B, psi0_d)``: the NSLQC law's linearisation;
  - ``rc_costate_input(x, s_h, S, w_T, p) -> g``: the zero-horizon start's
    g = (2 w_T S (x - x_d))' f_u(x, G(s_h)) (RollingController._zero_horizon_costate_input);
  - ``rc_constraints(p)``, ``rc_s_h_range(p)``: the model's validity checks;
* ``rc_generated.h``: structural macros (RC_N_HORIZON, RC_KMAX, RC_BOUNDED, ...),
  work sizes of the functions above, table types;
* ``rc_generated.c``: the settings' rules (controller/settings.py SETTING_RULES),
  the model's constraint messages, the Python defaults;
* ``rolling_core.c`` / ``rolling_core.h``, ``rc_lean.c`` / ``rc_lean.h`` copied from controller/core/c/;
* ``rc_casadi_avx.c``: rc_update again as ``rc_update_avx``, compiled for AVX
  and called by rc_update where the CPU has it (DISPATCH_AVX; bit-identical).

Compile all ``*.c`` together (``-std=c99 -lm``).
"""
from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import casadi as ca
import numpy as np

from .. import updates
from ..nmpc.cgmres import NPAR, NTERMINAL
from ..nmpc.lean import GEOMETRY_GRID_POINTS
from ..model_functions import ModelFunctions
from ..nslqc import RICCATI_GRID_STEP, RICCATI_MAX_INTERVALS, RICCATI_SUBSTEPS, riccati_functions
from ..settings import RUNTIME_PARAMETER_NAMES, S_H_TOLERANCE, SETTING_RULES, ControllerSettings, auto_dummy_weight
from ..step_rules import FALLBACK_REASONS, c_macros

__all__ = ["write_controller_sources", "core_functions", "C_SETTING_FIELDS", "CORE_DIR", "DERIVATIVES",
           "DEFAULT_DERIVATIVE"]

CORE_DIR = Path(__file__).resolve().parent / "c"
# The C core's update (settings.derivative of the Python controller): a name or
# earlier code of controller/updates.py that the core builds: "exact"
# (cgmres.py), a lean one (nmpc/lean.py, geometry table built in C from the
# run-time p at rc_solver_create), or "rti", the real-time iteration of
# controller/nmpc/rti.py (Python's mode 2) as the core's update, run under the core's
# mode 1 (same step logic; geometry table as the lean ones).
RTI_DERIVATIVE = "rti"
DERIVATIVES = updates.accepted_names("core")
DEFAULT_DERIVATIVE = "exact"
OPTIMIZE_GENERATED = True
NX = 4
# RcSettings fields (rolling_core.h) in ControllerSettings terms; int fields.
C_SETTING_FIELDS = ("mode", "model", "q_theta", "q_psi0", "q_dtheta", "q_dpsi0", "r", "t_start", "t_end",
                    "s_h_start", "s_h_end", "horizon", "alpha", "zeta", "u_max", "terminal_weight",
                    "n_horizon", "kmax", "dummy_weight", "fallback_residual", "fallback_input",
                    "fallback_hold")
_INT_FIELDS = ("mode", "model", "n_horizon", "kmax")
_RULE_KINDS = {">=": "RC_RULE_GE", ">": "RC_RULE_GT", "finite": "RC_RULE_FINITE",
               ">setting": "RC_RULE_GT_SETTING", "int>=": "RC_RULE_INT_GE"}


def _default_model(k: int) -> ModelFunctions:
    from fmu_src.model.snake_model import SnakeModel  # build time only (the run-time core never imports it)
    return ModelFunctions.from_model(SnakeModel(k))


def core_functions(model: ModelFunctions, n_horizon: int, kmax: int, bounded: bool,
                   derivative: str = "exact") -> list[ca.Function]:
    """The CasADi functions of the C core (named as in rc_casadi.h); a lean
    derivative adds rc_lean_stages and rc_geometry_slope (the table's pieces,
    controller/core/c/rc_lean.c) and its rc_update takes the "geometry" input."""
    NP = int(np.asarray(model.p).size)
    variant = updates.resolve(derivative, "core")
    builder = variant.builder(model, n_horizon, kmax, bounded, core=True)
    # the table's pieces (controller/core/c/rc_lean.c), for every update that takes the geometry
    extra = [builder.stage_points_function(), builder.geometry_slope_function()] if variant.tabulated_geometry else []
    update = builder.update_function()
    ins = update.mx_in()
    update = ca.Function("rc_update", ins, update(*ins), update.name_in(), update.name_out())
    interval, rate = riccati_functions(model)

    s, w_T = ca.SX.sym("s_h"), ca.SX.sym("w_T")
    p, x, S = ca.SX.sym("p", NP), ca.SX.sym("x", NX), ca.SX.sym("S", NX, NX)
    A, B = model.linearize(s, p)
    G = model.geometry(s, p)
    psi = G[model.g_psi0_ref]
    lq = ca.Function("rc_lq_terms", [s, p], ca.cse([ca.densify(A), ca.densify(B), psi]),
                     ["s_h", "p"], ["A", "B", "psi0_ref"])
    psi_only = ca.Function("rc_psi0_ref", [s, p], ca.cse([psi]), ["s_h", "p"], ["psi0_ref"])
    f_u = model.dynamics(x, 1.0, G, p) - model.dynamics(x, 0.0, G, p)  # dynamics are affine in u
    error = x - ca.vertcat(0, psi, 0, 0)
    g = ca.dot(2.0 * w_T * (S @ error), f_u)
    costate = ca.Function("rc_costate_input", [x, s, ca.vec(S), w_T, p], ca.cse([g]),
                          ["x", "s_h", "S", "w_T", "p"], ["g"])
    if model.constraints is None:
        raise ValueError("the model has no constraints(p) function (fmu_src/CONTRACT.md)")
    pc = ca.SX.sym("p", NP)
    constraints = ca.Function("rc_constraints", [pc], [ca.densify(ca.SX(model.constraints(pc)))],
                              ["p"], ["ok"])
    s_h_range = ca.Function("rc_s_h_range", [pc], [ca.densify(ca.SX(model.s_h_range(pc)))], ["p"], ["range"])
    return [update, interval, rate, lq, costate, constraints, s_h_range, psi_only, *extra]


# Optimisation of the generated numerics only (rc_casadi.c), whatever the
# build's flags (the FMU's -O2 -fPIC); none changes a result (no fast-math, no
# contraction, the same libm), all are portable (gcc only: clang ignores GCC
# optimize and binds calls inside a file locally anyway).  Measured on the lean
# update (README, "Where its time goes"):
# * O3, no errno: ~5 % (lean-fdh 16.5 -> 15.3 us);
# * no-semantic-interposition: -7.5 % on lean-fw (17.6 -> 16.3 us in the
#   replay driver of dev/profile_lean.py).  With -fPIC (every shared library,
#   the FMU) gcc must assume CasADi's global helpers (casadi_copy, casadi_clear,
#   casadi_dot, casadi_fmax, ...) can be replaced at load time, so it calls them
#   through the PLT instead of inlining them: ~200 calls per update from the
#   mapaccum wrappers and the update's own MX code.  Nothing outside this file
#   calls them (rc_update and the other entry points are still exported).
GENERATED_PRAGMAS = ('#if defined(__GNUC__) && !defined(__clang__)\n'
                     '#pragma GCC optimize("O3", "no-math-errno", "no-semantic-interposition")\n#endif\n')
_OPTIMIZE_GUARD = "defined(__GNUC__) && !defined(__clang__)"


def _scoped_optimize(text: str) -> str:
    """text under GENERATED_PRAGMAS, restored at its end (push_options / pop_options)."""
    return (f"#if {_OPTIMIZE_GUARD}\n#pragma GCC push_options\n#endif\n" + GENERATED_PRAGMAS + text
            + f"\n#if {_OPTIMIZE_GUARD}\n#pragma GCC pop_options\n#endif\n")


# CasADi's casadi_fmax / casadi_fmin call libm's fmax / fmin, which gcc does
# not inline on x86-64 without -ffinite-math-only (maxsd's NaN rule differs):
# 462 calls per lean-fw update at N = 20 (the difference step's norm_inf), and
# every call spills the live SSE registers.  The same C99 rule written inline
# (a NaN argument gives the other one); -1.7 % on lean-fw.  The result
# differs from libm's only in which zero max(-0, +0) returns.
_MIN_MAX_INLINE = {"  return fmax(x, y);": "  return (x >= y || y != y) ? x : y; /* C99 fmax, inline */",
                   "  return fmin(x, y);": "  return (x <= y || y != y) ? x : y; /* C99 fmin, inline */"}


# A second copy of the update compiled for AVX (rc_casadi_avx.c, "#pragma GCC
# target"), taken at run time when the CPU has it (__builtin_cpu_supports,
# which also checks that the OS saves the AVX registers), the baseline x86-64
# code otherwise: the FMU still runs on every x86-64.  AVX alone (no FMA, no
# contraction) computes the same IEEE operations, so the results are
# bit-identical; the gain is the three-operand encoding (SSE2's two-operand
# form costs a register copy per operation: 1000 movapd in the forward stage).
# Measured: -7 % on lean-fw (README).  Off for other compilers and CPUs (the
# copy is then compiled but never called).
DISPATCH_AVX = True
_AVX_GUARD = "defined(__GNUC__) && !defined(__clang__) && (defined(__x86_64__) || defined(__i386__))"
_UPDATE_BODY = "  return casadi_f0(arg, res, iw, w, mem);\n}"
_UPDATE_HEAD = "int rc_update(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem){\n"
_AVX_SELECT = f"""/* the AVX copy of rc_update (rc_casadi_avx.c, core.codegen.DISPATCH_AVX) */
int rc_update_avx(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);
int rc_update_avx_supported(void);
int rc_update_avx_supported(void) {{
#if {_AVX_GUARD}
  static int supported = -1; /* a benign race: every thread stores the same value */
  if (supported < 0) {{
    __builtin_cpu_init();
    supported = __builtin_cpu_supports("avx") ? 1 : 0;
  }}
  return supported;
#else
  return 0;
#endif
}}

"""


def _dispatch_update(text: str) -> str | None:
    """rc_casadi.c with rc_update calling rc_update_avx where the CPU has AVX
    (None if CasADi spelled rc_update differently: then no AVX copy)."""
    call = _UPDATE_HEAD + _UPDATE_BODY
    if text.count(call) != 1:
        return None
    return text.replace(call, _AVX_SELECT + _UPDATE_HEAD + "  if (rc_update_avx_supported()) "
                        "return rc_update_avx(arg, res, iw, w, mem);\n" + _UPDATE_BODY)


def _inline_min_max(text: str) -> str:
    """rc_casadi.c with casadi_fmax / casadi_fmin's libm calls written inline
    (each pattern at most once: CasADi's helper; another CasADi version that
    spells it differently keeps its libm call)."""
    for call, inline in _MIN_MAX_INLINE.items():
        if text.count(call) == 1:
            text = text.replace(call, inline)
    return text


def _c_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _c_double(value: float) -> str:
    return repr(float(value)) if np.isfinite(value) else ("(1.0/0.0)" if value > 0 else "(-1.0/0.0)")


def _constraint_name(message: str, names) -> str:
    """The parameter a model constraint's message is about (its first known name)."""
    import re
    for token in re.findall(r"[A-Za-z_][A-Za-z_0-9]*", message):
        if token in names:
            return token
    return ""


def write_controller_sources(directory, k: int = 5, n_horizon: int = 15, kmax: int = 5,
                             bounded: bool = False, model: ModelFunctions | None = None,
                             defaults: ControllerSettings | None = None,
                             derivative: str = DEFAULT_DERIVATIVE) -> list[Path]:
    """Write every C file of the controller core for this structure into
    ``directory``; returns the .c files to compile (all headers next to them).
    model: default fmu_src.model.snake_model.SnakeModel(k) (its p becomes the C default p).
    defaults: the settings rc_settings_default writes, default ControllerSettings()
    (n_horizon and kmax are always the built ones; a bounded build needs
    defaults with u_max > 0 for them to pass rc_validate)."""
    # build time only: the vendored run-time package (pythonfmu FMU) has no fmu_src
    from fmu_src.model.codegen import quiet_unused_parameters
    from fmu_src.fmi.platforms import PLATFORM_HEADER
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    n_horizon, kmax, k = int(n_horizon), int(kmax), int(k)
    if n_horizon < 1 or kmax < 1:
        raise ValueError(f"n_horizon and kmax must be >= 1, got {n_horizon}, {kmax}")
    model = _default_model(k) if model is None else ModelFunctions.from_model(model)
    functions = core_functions(model, n_horizon, kmax, bool(bounded), derivative)
    variant = updates.resolve(derivative, "core")
    generator = ca.CodeGenerator("rc_casadi.c", {"with_header": True, "with_export": False,
                                                "casadi_real": "double", "casadi_int": "long long int"})
    for function in functions:
        generator.add(function)
    generator.generate(str(directory) + "/")
    # -Wunused-parameter off, and the optimize pragmas on, in the generated
    # file only: in a unity build (the FMU's sources/all.c) neither reaches the
    # files after it
    source = directory / "rc_casadi.c"
    text = _inline_min_max(source.read_text()) if OPTIMIZE_GENERATED else source.read_text()
    dispatched = _dispatch_update(text) if OPTIMIZE_GENERATED and DISPATCH_AVX else None
    source.write_text(quiet_unused_parameters(
        (_scoped_optimize(dispatched or text) if OPTIMIZE_GENERATED else (dispatched or text))))
    extra_c = []
    if dispatched is not None:
        update = functions[0]
        ins = update.mx_in()
        avx = ca.CodeGenerator("rc_casadi_avx.c", {"with_header": False, "with_export": False,
                                                   "casadi_real": "double", "casadi_int": "long long int"})
        copy = ca.Function("rc_update_avx", ins, update(*ins), update.name_in(), update.name_out())
        # rc_update's work arrays (RC_UPDATE_SZ_*) are what the core passes to either
        for size in ("sz_arg", "sz_res", "sz_iw", "sz_w"):
            if getattr(copy, size)() > getattr(update, size)():
                raise RuntimeError(f"rc_update_avx needs a larger {size} than rc_update")
        avx.add(copy)
        avx.generate(str(directory) + "/")
        avx_source = directory / "rc_casadi_avx.c"
        # in a unity build (the FMU's sources/all.c) this file follows
        # rc_casadi.c in one translation unit: its own helper prefix
        # (rc_casadi_avx_), and the target pragma popped at its end
        avx_source.write_text(quiet_unused_parameters(
            "#undef CASADI_PREFIX\n#ifdef CODEGEN_PREFIX\n#undef CODEGEN_PREFIX\n#endif\n"
            + f"#if {_AVX_GUARD}\n#pragma GCC push_options\n#pragma GCC target(\"avx\")\n#endif\n"
            + _scoped_optimize(_inline_min_max(avx_source.read_text()))
            + f"\n#if {_AVX_GUARD}\n#pragma GCC pop_options\n#endif\n"))
        extra_c = [avx_source]

    NP = int(np.asarray(model.p).size)
    nw = 3 if bounded else 1
    n_constraints = int(functions[5].numel_out(0))
    messages = list(model.constraint_messages)
    if len(messages) != n_constraints:
        raise ValueError(f"{n_constraints} model constraints but {len(messages)} messages")
    defaults = ControllerSettings() if defaults is None else defaults
    rules = [r for r in SETTING_RULES if r[0] in C_SETTING_FIELDS]

    h = [f"/* Generated by controller/core/codegen.py for k = {k}, n_horizon = {n_horizon}, "
         f"kmax = {kmax}, bounded = {int(bool(bounded))}, derivative = {derivative}. Do not edit. */",
         "#ifndef RC_GENERATED_H", "#define RC_GENERATED_H", "", "#include <stddef.h>",
         '#include "rc_casadi.h"', "",
         f"#define RC_NX {NX}", f"#define RC_NP {NP}", f"#define RC_K {k}",
         f"#define RC_N_HORIZON {n_horizon}", f"#define RC_KMAX {kmax}",
         f"#define RC_BOUNDED {int(bool(bounded))}", f"#define RC_NW {nw}",
         f"#define RC_NU {nw * n_horizon}", f"#define RC_NPAR {NPAR}", f"#define RC_NTERMINAL {NTERMINAL}",
         f"#define RC_NG {model.n_geometry}",
         f"#define RC_LEAN {int(variant.tabulated_geometry)}  /* 1: lean update, geometry table (rc_lean.h) */",
         f"#define RC_LEAN_GRID_POINTS {GEOMETRY_GRID_POINTS}",
         f"#define RC_WARM {int(variant.warm_guarded)}  /* 1: a warm defect correction: the warm guard applies */",
         f"#define RC_DERIVATIVE {_c_string(derivative)}",
         f"#define RC_RICCATI_SUBSTEPS {RICCATI_SUBSTEPS}",
         f"#define RC_RICCATI_GRID_STEP {RICCATI_GRID_STEP!r}",
         f"#define RC_RICCATI_MAX_INTERVALS {RICCATI_MAX_INTERVALS}",
         f"#define RC_S_H_TOLERANCE {S_H_TOLERANCE!r}",
         f"#define RC_NCONSTRAINTS {n_constraints}", f"#define RC_NSETTINGS_RULES {len(rules)}",
         f"#define RC_NREASONS {len(FALLBACK_REASONS) + 1}", "", *c_macros(),
         "/* why a step's output is not the NMPC solution (step_rules.FALLBACK_REASONS, 1-based) */",
         "enum {", "    RC_REASON_NONE = 0,",
         *[f"    RC_REASON_{reason.upper().replace('-', '_')} = {i}," for i, reason in enumerate(FALLBACK_REASONS, 1)],
         "};", ""]
    h.append("/* work sizes (arg, res, iw, w) of the generated functions */")
    for f in functions:
        tag = f.name().upper()
        h += [f"#define {tag}_SZ_ARG {max(f.sz_arg(), f.n_in())}", f"#define {tag}_SZ_RES {max(f.sz_res(), f.n_out())}",
              f"#define {tag}_SZ_IW {max(f.sz_iw(), 1)}", f"#define {tag}_SZ_W {max(f.sz_w(), 1)}"]
    for kind, index in (("ARG", "sz_arg"), ("RES", "sz_res"), ("IW", "sz_iw"), ("W", "sz_w")):
        biggest = max(max(getattr(f, index)(), f.n_in() if kind == "ARG" else f.n_out() if kind == "RES" else 1)
                      for f in functions)
        h.append(f"#define RC_SZ_{kind}_MAX {biggest}")
    h.append("/* indices into the update's params vector (controller/settings.py RUNTIME_PARAMETER_NAMES) */")
    h += [f"#define RC_PAR_{name.upper()} {i}" for i, name in enumerate(RUNTIME_PARAMETER_NAMES)]
    h += ["", "enum { RC_RULE_GE, RC_RULE_GT, RC_RULE_FINITE, RC_RULE_GT_SETTING, RC_RULE_INT_GE };",
          "typedef struct {",
          "    const char *name;          /* the setting (RcSettings field) */",
          "    int kind;                  /* RC_RULE_* */",
          "    int is_int;                /* the field is an int */",
          "    size_t offset;             /* offsetof(RcSettings, name) */",
          "    double bound;              /* RC_RULE_GE / GT / INT_GE */",
          "    size_t bound_offset;       /* RC_RULE_GT_SETTING: offsetof the other (double) setting */",
          "    const char *expectation;   /* \"> 0\"; for GT_SETTING a printf format with %.16g */",
          "} RcSettingRule;", "",
          "/* defined in rc_generated.c (needs RcSettings: include rolling_core.h first) */",
          "extern const RcSettingRule rc_setting_rules[RC_NSETTINGS_RULES];",
          "extern const char *const rc_constraint_messages[RC_NCONSTRAINTS];",
          "extern const char *const rc_constraint_names[RC_NCONSTRAINTS];",
          "extern const char *const rc_reason_names[RC_NREASONS];",
          "extern const char *const rc_parameter_names[RC_NP];",
          "extern const double rc_default_p[RC_NP];",
          "/* RC_DERIVATIVE, for a caller without the header (ctypes, the FMU's log) */",
          "const char *rc_derivative(void);", "",
          "#endif", ""]
    (directory / "rc_generated.h").write_text("\n".join(h))

    c = [h[0], "#include <stddef.h>", '#include "rolling_core.h"', "",
         "const RcSettingRule rc_setting_rules[RC_NSETTINGS_RULES] = {"]
    for name, kind, bound, expectation in rules:
        is_int = int(name in _INT_FIELDS)
        if kind == ">setting":
            c.append(f"    {{{_c_string(name)}, {_RULE_KINDS[kind]}, {is_int}, offsetof(RcSettings, {name}), 0.0, "
                     f"offsetof(RcSettings, {bound}), {_c_string(expectation.replace('{bound}', '%.16g'))}}},")
        else:
            c.append(f"    {{{_c_string(name)}, {_RULE_KINDS[kind]}, {is_int}, offsetof(RcSettings, {name}), "
                     f"{_c_double(bound or 0.0)}, 0, {_c_string(expectation)}}},")
    c.append("};")
    c.append("const char *const rc_constraint_messages[RC_NCONSTRAINTS] = {")
    c += [f"    {_c_string(m)}," for m in messages] + ["};"]
    names = tuple(model.parameter_names)
    c.append("const char *const rc_constraint_names[RC_NCONSTRAINTS] = {")
    c += [f"    {_c_string(_constraint_name(m, names))}," for m in messages] + ["};"]
    c.append("const char *const rc_reason_names[RC_NREASONS] = {NULL, "
             + ", ".join(_c_string(r) for r in FALLBACK_REASONS) + "};")
    c.append("const char *const rc_parameter_names[RC_NP] = {"
             + ", ".join(_c_string(n) for n in (names or [f"p{i}" for i in range(NP)])) + "};")
    c.append("const char *rc_derivative(void) { return RC_DERIVATIVE; }")
    c.append("const double rc_default_p[RC_NP] = {" + ", ".join(_c_double(v) for v in model.p) + "};")
    c += ["", "void rc_settings_default(RcSettings *s) {", "    int i;"]
    values = dataclasses.asdict(defaults)
    values["mode"] = defaults.mode_id
    values["model"] = defaults.model_id
    values["n_horizon"], values["kmax"] = n_horizon, kmax  # the built structure
    for name in C_SETTING_FIELDS:
        value = values[name]
        if name in _INT_FIELDS:
            c.append(f"    s->{name} = {int(value)};")
        elif name == "dummy_weight" and value is None:  # by the terminal weight (settings.py)
            c.append(f"    s->{name} = {_c_double(auto_dummy_weight(values['terminal_weight']))};")
        elif name in ("s_h_start", "s_h_end") and value is None:
            lo, hi = model.s_h_range_values
            c.append(f"    s->{name} = {_c_double(lo if name == 's_h_start' else hi)};")
        else:
            c.append(f"    s->{name} = {_c_double(value)};")
    c += ["    for (i = 0; i < RC_NP; ++i) s->p[i] = rc_default_p[i];", "}", ""]
    # the update's params vector from the settings (fd_step: the Python default;
    # the C core's update uses exact derivatives)
    c += ["void rc_runtime_vector(const RcSettings *s, double horizon_start, double *par) {"]
    for i, name in enumerate(RUNTIME_PARAMETER_NAMES):
        if name == "horizon_start":
            c.append(f"    par[{i}] = horizon_start;")
        elif name == "warm_weight":  # the defect correction; rc_step's warm guard sets it per step
            c.append(f"    par[{i}] = 1.0;")
        elif name == "fd_step":
            c.append(f"    par[{i}] = {_c_double(defaults.fd_step)};")
        else:
            c.append(f"    par[{i}] = s->{name};")
    c += ["}", ""]
    (directory / "rc_generated.c").write_text("\n".join(c))

    for name in ("rolling_core.c", "rolling_core.h", "rc_lean.c", "rc_lean.h"):
        shutil.copyfile(CORE_DIR / name, directory / name)
    shutil.copyfile(PLATFORM_HEADER, directory / PLATFORM_HEADER.name)  # rolling_core.c's timer
    return [directory / "rc_casadi.c", directory / "rc_generated.c", directory / "rolling_core.c",
            directory / "rc_lean.c", *extra_c]
