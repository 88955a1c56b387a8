"""Build SnakePassiveJoint.fmu: Model Exchange + Co-Simulation in one C binary, FMI 2.0 or 3.0.

The plant is one spec (:func:`plant_spec`) of the generic native build
:mod:`fmu_src.fmi.build`: the variables (one list, written into both
``model_config.h`` and ``modelDescription.xml``), the model glue
``fmu_src/plant/SnakePassiveJoint/model.c``, the C generated from the CasADi model
(:mod:`fmu_src.model.codegen`) and the model structure from its Jacobian sparsity;
the FMI 3.0 edition (``fmi_version=3``) is built from the same spec.
:func:`build_plant_fmu` builds it (strict gcc, zip with ``sources/``,
``validate_fmu``) and writes the FMI Cross-Check files next to the FMU:
``SnakePassiveJoint_in.csv`` (prescribed inputs), ``_ref.csv`` (the Python
model's solution) and ``_ref.opt``.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fmu_src.model import codegen, snake_model as model
from fmu_src.fmi import build as fmi_build
from fmu_src.fmi.build import Unknown, Variable

MODEL_IDENTIFIER = "SnakePassiveJoint"
MODEL_DIR = Path(__file__).resolve().parent / MODEL_IDENTIFIER
DEFAULT_CS_MAX_STEP = 1e-3  # s
# Bounded work per fmi2DoStep: 1e5 RK4 substeps (100 s at the default
# cs_max_step, well under a second of CPU); a longer step gets fmi2Error.
MAX_SUBSTEPS = 100_000
STOP_TIME = 10.0


@dataclass(frozen=True)
class VariableLayout:
    """Value references, which are also positions in ``variables`` (index - 1)."""

    variables: tuple[Variable, ...]
    first_state: int
    first_derivative: int
    u: int
    s_h: int
    first_output: int
    first_parameter: int
    cs_max_step: int

    def vr(self, name: str) -> int:
        return next(i for i, v in enumerate(self.variables) if v.name == name)


def variable_layout(k: int = model.DEFAULT_K) -> VariableLayout:
    """All variables of the FMU, in value-reference order.

    Blocks follow the argument order of the generated functions (x, der(x),
    u, s_h, y, p) so the C side can pass pointers into its value array.
    """
    sym = model.symbolic_model(k)
    p0 = model.default_parameter_vector()
    s_h_start = float(np.asarray(sym.s_h_range(p0)).reshape(-1)[0])
    psi0_start = float(np.asarray(sym.psi0_ref(s_h_start, p0)).reshape(-1)[0])
    states = (
        ("theta", "rad", "passive joint deviation theta", 0.0),
        ("psi0", "rad", "roll angle psi0", psi0_start),
        ("dtheta", "rad/s", "passive joint rate d(theta)/dt", 0.0),
        ("dpsi0", "rad/s", "roll rate d(psi0)/dt", 0.0),
    )
    assert tuple(s[0] for s in states) == model.STATE_NAMES
    derivative_units = ("rad/s", "rad/s", "rad/s2", "rad/s2")
    variables = [Variable(name, "state", unit, desc, start) for name, unit, desc, start in states]
    first_derivative = len(variables)
    for i, (name, _, _, _) in enumerate(states):
        variables.append(Variable(f"der({name})", "derivative", derivative_units[i],
                                  f"time derivative of {name}", derivative_of=i))
    u = len(variables)
    variables.append(Variable("u", "input", "rad/s2", "roll acceleration command (d2 psi0/dt2)", 0.0))
    s_h = len(variables)
    variables.append(Variable("s_h", "input", "m",
                              f"head position parameter of the crawler gait, valid in [k*l0, 2*pi*r_c] (k = {sym.k})",
                              s_h_start))
    first_output = len(variables)
    variables.append(Variable("psi0_ref", "output", "rad", "equilibrium roll angle psi0_d(s_h)"))
    variables.append(Variable("head_z", "output", "m", "height of the head part's centre of mass"))
    first_parameter = len(variables)
    for par in model.PARAMETERS:
        variables.append(Variable(par.name, "parameter", par.unit, par.description, float(par.default)))
    cs_max_step = len(variables)
    variables.append(Variable("cs_max_step", "parameter", "s",
                              "Co-Simulation: largest internal RK4 step of fmi2DoStep "
                              f"(at most {MAX_SUBSTEPS} substeps per fmi2DoStep)", DEFAULT_CS_MAX_STEP))
    return VariableLayout(tuple(variables), 0, first_derivative, u, s_h, first_output,
                          first_parameter, cs_max_step)


def _config_defines(layout: VariableLayout, k: int, constraint_messages: tuple[str, ...]) -> str:
    messages = ",\n".join("    " + fmi_build.c_string(m) for m in constraint_messages)
    return f"""#define SNAKE_PASSIVE_JOINT_K {k}
#define SNAKE_N_STATES {model.NX}
#define SNAKE_N_CONSTRAINTS {len(constraint_messages)}
#define SNAKE_S_H_TOLERANCE {fmi_build.c_double(model.S_H_TOLERANCE)}
#define SNAKE_MAX_SUBSTEPS {MAX_SUBSTEPS}

#define VR_FIRST_STATE {layout.first_state}
#define VR_FIRST_DERIVATIVE {layout.first_derivative}
#define VR_FIRST_OUTPUT {layout.first_output}
#define VR_FIRST_PARAMETER {layout.first_parameter}

static const char *const SNAKE_CONSTRAINT_MESSAGES[SNAKE_N_CONSTRAINTS] = {{
{messages}
}};"""


def _dependencies(dependencies: frozenset, layout: VariableLayout, with_parameters: bool) -> tuple[int, ...]:
    """Value references of the knowns an expression depends on."""
    first_vr = {"x": layout.first_state, "u": layout.u, "s_h": layout.s_h, "p": layout.first_parameter}
    return tuple(sorted(first_vr[block] + offset for block, offset in dependencies
                        if with_parameters or block != "p"))


def plant_spec(k: int = model.DEFAULT_K) -> fmi_build.FmuSpec:
    """The plant as a spec of the generic native build."""
    layout = variable_layout(k)
    sym, functions, ode_deps, out_deps = codegen.build_functions(k)
    messages = tuple(sym.CONSTRAINT_MESSAGES)
    n_constraints = next(f for f in functions if f.name() == "snake_constraints").numel_out(0)
    if len(messages) != n_constraints:
        raise RuntimeError(f"{n_constraints} constraints but {len(messages)} messages")
    defines = _config_defines(layout, sym.k, messages)
    states = [vr for vr, v in enumerate(layout.variables) if v.kind == "state"]
    outputs = [vr for vr, v in enumerate(layout.variables) if v.kind == "output"]
    derivatives = [layout.first_derivative + i for i in range(model.NX)]
    return fmi_build.FmuSpec(
        identifier=MODEL_IDENTIFIER,
        description=(f"Simplified dynamics of a snake robot with a passive joint (k = {sym.k}) "
                     "controlled by rolling (Ariizumi et al.), generated from CasADi"),
        variables=layout.variables,
        model_dir=MODEL_DIR,
        write_generated=lambda sources: [codegen.generate_c(sources, k).c_file.name],
        config_defines=defines,
        # a state output depends on no other known
        outputs=tuple([Unknown(vr, ()) if vr in states else
                       Unknown(vr, _dependencies(out_deps[vr - layout.first_output], layout, False))
                       for vr in sorted(states + outputs)]),
        derivatives=tuple(Unknown(vr, _dependencies(ode_deps[i], layout, False))
                          for i, vr in enumerate(derivatives)),
        # initial unknowns (increasing index): derivatives and calculated outputs;
        # at initialization the parameters are knowns as well
        initial_unknowns=tuple([Unknown(vr, _dependencies(ode_deps[i], layout, True))
                                for i, vr in enumerate(derivatives)] +
                               [Unknown(layout.first_output + j, _dependencies(out_deps[j], layout, True))
                                for j in range(len(out_deps))]),
        provides_directional_derivative=True,
        default_experiment=(0.0, STOP_TIME, 0.01),
        generation_tool="snake-rolling-fmu fmu_src/plant/build.py",
    )


def compile_binary(sources_dir: Path, c_files, output: Path, extra_flags=(), generated=()) -> None:
    """gcc build of the plant's shared library (see :func:`fmu_src.fmi.build.compile_binary`)."""
    fmi_build.compile_binary(sources_dir, c_files, output, extra_flags, what="the plant FMU", generated=generated)


def build_plant_fmu(out_dir: str | Path = "build", k: int = model.DEFAULT_K, fmi_version: int = 2) -> Path:
    """Build ``<out_dir>/SnakePassiveJoint.fmu`` (the FMI ``fmi_version`` edition) plus the
    cross-check files; returns the FMU path."""
    fmu_path = fmi_build.build_fmu(plant_spec(k), out_dir, fmi_version=fmi_version)
    write_cross_check_files(out_dir, k)
    return fmu_path


# ---------------------------------------------------------------------------
# cross-check scenario and the Python model's reference solution
# ---------------------------------------------------------------------------

OUTPUT_INTERVAL = 0.01  # s
INPUT_HOLD = 0.05       # s: inputs are piecewise constant on this grid
CROSS_CHECK_RELTOL = 1e-8
REFERENCE_COLUMNS = ("theta", "psi0", "dtheta", "dpsi0", "psi0_ref", "head_z")


def prescribed_roll_acceleration(t):
    """u(t) of the cross-check run: a slow swing of the roll angle (rad/s2)."""
    return 0.8 * np.sin(2 * np.pi * t / 5.0)


@dataclass(frozen=True)
class Scenario:
    """Inputs held constant on [t_i, t_{i+1}): exactly what fmpy feeds a
    Model Exchange FMU (CVode is restarted at each input step) and a
    Co-Simulation FMU (inputs set before each fmi2DoStep)."""

    hold_times: np.ndarray  # N+1 increasing times
    u: np.ndarray           # N values
    s_h: np.ndarray         # N values

    def fmpy_input(self) -> np.ndarray:
        """Staircase table for fmpy's ``input=`` (duplicate times mark the steps)."""
        n = len(self.u)
        rows = np.zeros(2 * n, dtype=[("time", float), ("u", float), ("s_h", float)])
        rows["time"][0::2] = self.hold_times[:-1]
        rows["time"][1::2] = self.hold_times[1:]
        rows["u"][0::2] = rows["u"][1::2] = self.u
        rows["s_h"][0::2] = rows["s_h"][1::2] = self.s_h
        return rows


def cross_check_scenario(k: int = model.DEFAULT_K, **params: float) -> Scenario:
    """The paper's gait s_h linear from k*l0 to 2*pi*r_c over 10 s, with the
    prescribed u(t); both sampled at the middle of each hold interval."""
    lo, hi = model.SnakeModel(k, **params).s_h_range
    n = int(round(STOP_TIME / INPUT_HOLD))
    hold_times = np.linspace(0.0, STOP_TIME, n + 1)
    mid = 0.5 * (hold_times[:-1] + hold_times[1:])
    return Scenario(hold_times, prescribed_roll_acceleration(mid), lo + (hi - lo) * mid / STOP_TIME)


def reference_solution(scenario: Scenario, k: int = model.DEFAULT_K, x0=None, rtol: float = 1e-12,
                       atol: float = 1e-12, output_interval: float = OUTPUT_INTERVAL, **params: float) -> np.ndarray:
    """``SnakeModel.rhs`` integrated tightly (DOP853) over each hold interval.

    Returns a structured array (time + REFERENCE_COLUMNS) on the output grid;
    outputs that depend on the inputs use the inputs in force just before each
    sample time (as an importer that samples after a step sees them).
    """
    from scipy.integrate import solve_ivp

    snake = model.SnakeModel(k, **params)
    # default: the FMU's start values, the equilibrium at the start of the gait
    x = np.array([0.0, snake.psi0_ref(snake.s_h_range[0]), 0.0, 0.0] if x0 is None else x0, dtype=float)
    t_end = scenario.hold_times[-1]
    n_out = int(round((t_end - scenario.hold_times[0]) / output_interval))
    t_out = scenario.hold_times[0] + output_interval * np.arange(n_out + 1)
    result = np.zeros(n_out + 1, dtype=[("time", float)] + [(c, float) for c in REFERENCE_COLUMNS])
    result["time"] = t_out

    def record(index, state, s_h):
        result[index]["theta"], result[index]["psi0"], result[index]["dtheta"], result[index]["dpsi0"] = state
        result[index]["psi0_ref"] = snake.psi0_ref(s_h)
        result[index]["head_z"] = snake.head_z(state, s_h)

    record(0, x, scenario.s_h[0])
    next_out = 1
    for i, (t0, t1) in enumerate(zip(scenario.hold_times[:-1], scenario.hold_times[1:])):
        u_i, s_h_i = float(scenario.u[i]), float(scenario.s_h[i])
        samples = []
        while next_out <= n_out and t_out[next_out] <= t1 + 1e-9 * output_interval:
            samples.append(next_out)
            next_out += 1
        sol = solve_ivp(lambda t, state: snake.rhs(state, u_i, s_h_i), (t0, t1), x, method="DOP853",
                        rtol=rtol, atol=atol, dense_output=True)
        if not sol.success:
            raise RuntimeError(f"reference integration failed on [{t0}, {t1}]: {sol.message}")
        x = sol.y[:, -1]  # the step end itself, not the interpolant
        for index in samples:
            at_end = abs(t_out[index] - t1) <= 1e-9 * output_interval
            record(index, x if at_end else sol.sol(t_out[index]), s_h_i)
    return result


def write_cross_check_files(out_dir: str | Path, k: int = model.DEFAULT_K) -> dict[str, Path]:
    """``<model>_in.csv``, ``_ref.csv`` and ``_ref.opt`` in the FMI Cross-Check layout."""
    from fmpy.util import write_csv

    out_dir = Path(out_dir)
    scenario = cross_check_scenario(k)
    paths = {suffix: out_dir / f"{MODEL_IDENTIFIER}{suffix}" for suffix in ("_in.csv", "_ref.csv", "_ref.opt")}
    write_csv(paths["_in.csv"], scenario.fmpy_input())
    write_csv(paths["_ref.csv"], reference_solution(scenario, k))
    paths["_ref.opt"].write_text(
        f"StartTime, 0.0\nStopTime, {STOP_TIME!r}\nStepSize, {OUTPUT_INTERVAL!r}\nRelTol, {CROSS_CHECK_RELTOL!r}\n")
    return paths
