"""CasADi model -> self-contained C for the plant FMU.

Generates one C file (plus header) holding these functions, all on dense
column vectors, for the passive joint index ``k``:

* ``snake_ode(x, u, s_h, p) -> xdot[4]``
* ``snake_outputs(x, u, s_h, p) -> y[2]``            (psi0_ref, head_z)
* ``snake_ode_fwd(x, u, s_h, p, dx, du, ds_h, dp) -> dxdot[4]``
* ``snake_outputs_fwd(x, u, s_h, p, dx, du, ds_h, dp) -> dy[2]``
  forward-mode directional derivatives (one seed per call), used by
  ``fmi2GetDirectionalDerivative``
* ``snake_adj(x, u, s_h, p, w_xdot, w_y) -> (a_x, a_u, a_s_h, a_p)``
  reverse mode: the weighted sum ``J_xdot^T w_xdot + J_y^T w_y`` split by
  input, used by ``fmi3GetAdjointDerivative``
* ``snake_stiffness(x, s_h, p) -> (k_damping, k_friction)``: the two terms of
  ``|d der(dtheta) / d dtheta|`` at its largest (``dtheta = 0``, where the
  smoothed Coulomb friction is steepest): damping / m and friction / (w_s m);
  they set the largest stable RK4 step of the Co-Simulation interface
* ``snake_constraints(p) -> c[NC]``                  robot valid iff all c_i > 0
* ``snake_s_h_range(p) -> [lo, hi]``

The C calling convention is CasADi's (``arg``/``res`` pointer arrays plus
work vectors sized by the ``<name>_SZ_*`` macros of the header).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import casadi as ca

from fmu_src.model import snake_model as model

GENERATED_BASENAME = "snake_generated"

# Order of the inputs of snake_ode / snake_outputs (and of the seeds of the
# _fwd variants); sizes for NX states, one u, one s_h, NP parameters.
INPUT_NAMES = ("x", "u", "s_h", "p")


# CasADi's generated functions all take (arg, res, iw, w, mem) and many leave
# some unused.  That one warning is switched off inside each generated file
# only (push ... pop), so a unity build (sources/all.c) of the wrapper, the
# model and the generated code holds to -Wall -Wextra -Wpedantic -Werror.
_QUIET_BEGIN = ('#if defined(__GNUC__)\n#pragma GCC diagnostic push\n'
                '#pragma GCC diagnostic ignored "-Wunused-parameter"\n'
                '#elif defined(_MSC_VER)\n#pragma warning(push)\n#pragma warning(disable: 4100)\n#endif\n')
_QUIET_END = ('\n#if defined(__GNUC__)\n#pragma GCC diagnostic pop\n'
              '#elif defined(_MSC_VER)\n#pragma warning(pop)\n#endif\n')


def quiet_unused_parameters(c_text: str) -> str:
    """Generated C with -Wunused-parameter off from its first line to its last, and only there."""
    return _QUIET_BEGIN + c_text + _QUIET_END


@dataclass(frozen=True)
class GeneratedModel:
    """What the rest of the build needs to know about the generated C."""

    c_file: Path
    h_file: Path
    k: int
    constraint_messages: tuple[str, ...]
    # structural dependencies: for each row of xdot / y, the set of input
    # entries it depends on, as (input name, index) pairs
    ode_dependencies: tuple[frozenset, ...]
    output_dependencies: tuple[frozenset, ...]


def _dense_function(name, inputs, input_names, output, output_name):
    # Generated C writes nonzeros only: a dense output keeps the C layout of
    # res[] equal to the plain vector the FMU wrapper expects.
    return ca.Function(name, inputs, [ca.densify(output)], list(input_names), [output_name])


def _dependencies(expr: ca.SX, blocks: list[tuple[str, ca.SX]]) -> tuple[frozenset, ...]:
    """Structural dependency of each entry of ``expr`` on each input entry."""
    rows: list[set] = [set() for _ in range(expr.numel())]
    for block_name, symbols in blocks:
        pattern = ca.jacobian(expr, symbols).sparsity()
        for row, col in zip(*pattern.get_triplet()):
            rows[row].add((block_name, col))
    return tuple(frozenset(r) for r in rows)


def build_functions(k: int = model.DEFAULT_K):
    """The casadi.Functions that go into the C file, and their dependency patterns."""
    sym = model.symbolic_model(k)
    x = ca.SX.sym("x", model.NX)
    u = ca.SX.sym("u", 1)
    s_h = ca.SX.sym("s_h", 1)
    p = ca.SX.sym("p", model.NP)
    inputs = [x, u, s_h, p]
    seeds = [ca.SX.sym("d" + name, sym_in.numel()) for name, sym_in in zip(INPUT_NAMES, inputs)]
    all_inputs = ca.vertcat(*inputs)
    all_seeds = ca.vertcat(*seeds)

    xdot = sym.ode(x, u, s_h, p)
    y = sym.outputs(x, u, s_h, p)
    w_xdot = ca.SX.sym("w_xdot", model.NX)
    w_y = ca.SX.sym("w_y", y.numel())
    # reverse mode (jtimes with tr=True): one vector-Jacobian product per call
    adjoint = ca.jtimes(xdot, all_inputs, w_xdot, True) + ca.jtimes(y, all_inputs, w_y, True)
    offsets = [0]
    for sym_in in inputs:
        offsets.append(offsets[-1] + sym_in.numel())
    adjoint_parts = [adjoint[offsets[i]:offsets[i + 1]] for i in range(len(inputs))]
    # stiffness of the passive joint's friction and damping (model.py: tau_f), with the mass term at x
    m_c = sym.eom(x, s_h, p)[0]
    par = {name: p[i] for i, name in enumerate(model.PARAMETER_NAMES)}
    stiffness = ca.vertcat(par["damping"] / ca.fabs(m_c),
                           par["friction"] / (model.FRICTION_SMOOTHING_VELOCITY * ca.fabs(m_c)))
    # jtimes on SX is forward-mode AD: one directional derivative per call,
    # without forming the Jacobian.
    dxdot = ca.jtimes(xdot, all_inputs, all_seeds)
    dy = ca.jtimes(y, all_inputs, all_seeds)

    functions = [
        _dense_function("snake_ode", inputs, INPUT_NAMES, xdot, "xdot"),
        _dense_function("snake_outputs", inputs, INPUT_NAMES, y, "y"),
        _dense_function("snake_ode_fwd", inputs + seeds,
                        INPUT_NAMES + tuple("d" + n for n in INPUT_NAMES), dxdot, "dxdot"),
        _dense_function("snake_outputs_fwd", inputs + seeds,
                        INPUT_NAMES + tuple("d" + n for n in INPUT_NAMES), dy, "dy"),
        ca.Function("snake_adj", inputs + [w_xdot, w_y], [ca.densify(a) for a in adjoint_parts],
                    list(INPUT_NAMES) + ["w_xdot", "w_y"], ["a_" + n for n in INPUT_NAMES]),
        _dense_function("snake_stiffness", [x, s_h, p], ["x", "s_h", "p"], stiffness, "k"),
        _dense_function("snake_constraints", [p], ["p"], sym.constraints(p), "c"),
        _dense_function("snake_s_h_range", [p], ["p"], sym.s_h_range(p), "range"),
    ]
    blocks = list(zip(INPUT_NAMES, inputs))
    return sym, functions, _dependencies(xdot, blocks), _dependencies(y, blocks)


def generate_c(out_dir: str | Path, k: int = model.DEFAULT_K) -> GeneratedModel:
    """Write ``snake_generated.c`` and ``snake_generated.h`` into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    sym, functions, ode_deps, output_deps = build_functions(k)
    generator = ca.CodeGenerator(GENERATED_BASENAME + ".c", {
        "with_header": True,
        # the FMU exports only the fmi2 API; keep the generated symbols internal
        "with_export": False,
        "casadi_real": "double",
        "casadi_int": "long long int",
    })
    for function in functions:
        generator.add(function)
    generator.generate(str(out_dir) + "/")
    c_file = out_dir / (GENERATED_BASENAME + ".c")
    c_file.write_text(quiet_unused_parameters(c_file.read_text()))
    messages = tuple(sym.CONSTRAINT_MESSAGES)
    n_constraints = next(f for f in functions if f.name() == "snake_constraints").numel_out(0)
    if len(messages) != n_constraints:
        raise RuntimeError(f"{n_constraints} constraints but {len(messages)} messages")
    return GeneratedModel(
        c_file=out_dir / (GENERATED_BASENAME + ".c"),
        h_file=out_dir / (GENERATED_BASENAME + ".h"),
        k=sym.k,
        constraint_messages=messages,
        ode_dependencies=ode_deps,
        output_dependencies=output_deps,
    )
