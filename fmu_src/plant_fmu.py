"""Build SnakePassiveJoint.fmu: FMI 2.0 Model Exchange + Co-Simulation in one C binary.

Steps of :func:`build_plant_fmu`:

1. generate C from the CasADi model (:mod:`fmu_src.codegen`);
2. write the variable table twice from one Python list: as
   ``snake_model_config.h`` for the C side and as ``modelDescription.xml``;
3. compile the generic FMI 2.0 wrapper (``fmu_src/c/fmi2_wrapper.c``), the
   model glue (``fmu_src/c/snake_model.c``) and the generated code with gcc
   into ``binaries/linux64/SnakePassiveJoint.so``;
4. zip it with a complete ``sources/`` folder (FMI headers included) so the
   binary can be rebuilt elsewhere, e.g. by ``fmpy.build.build_platform_binary``;
5. write the FMI Cross-Check files next to the FMU: ``SnakePassiveJoint_in.csv``
   (prescribed inputs), ``_ref.csv`` (the Python model's solution) and ``_ref.opt``.
"""
from __future__ import annotations

import hashlib
import shutil
import subprocess
import sys
import tempfile
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from fmu_src import codegen, model
from fmu_src.units import UNIT_EXPONENTS

MODEL_IDENTIFIER = "SnakePassiveJoint"
C_SOURCE_DIR = Path(__file__).parent / "c"
WRAPPER_FILES = ("fmi2_wrapper.c", "fmi2_wrapper.h", "snake_model.c")
FMI_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
CONFIG_HEADER = "snake_model_config.h"
# in the order of LOG_CATEGORY_NAMES in fmi2_wrapper.c
LOG_CATEGORIES = (
    ("logEvents", "mode changes, initialization, reset"),
    ("logStatusError", "errors (always reported)"),
    ("logCalls", "every FMI function call"),
)
DEFAULT_CS_MAX_STEP = 1e-3  # s
STOP_TIME = 10.0


# kind -> (causality, variability, initial); kinds as in fmi2_wrapper.h
_FMI_ATTRIBUTES = {
    "state": ("output", "continuous", "exact"),
    "derivative": ("local", "continuous", "calculated"),
    "input": ("input", "continuous", None),
    "output": ("output", "continuous", "calculated"),
    "parameter": ("parameter", "fixed", "exact"),
}
_C_KINDS = {"state": "VAR_STATE", "derivative": "VAR_DERIVATIVE", "input": "VAR_INPUT",
            "output": "VAR_OUTPUT", "parameter": "VAR_PARAMETER"}


@dataclass(frozen=True)
class Variable:
    name: str
    kind: str
    unit: str
    description: str
    start: float | None = None      # states, inputs, parameters
    derivative_of: int | None = None  # value reference of the state (derivatives)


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
                              "Co-Simulation: largest internal RK4 step of fmi2DoStep", DEFAULT_CS_MAX_STEP))
    for v in variables:
        if v.unit and v.unit not in UNIT_EXPONENTS:
            raise ValueError(f"unit {v.unit!r} of {v.name} has no unit definition")
    return VariableLayout(tuple(variables), 0, first_derivative, u, s_h, first_output,
                          first_parameter, cs_max_step)


# ---------------------------------------------------------------------------
# C configuration header
# ---------------------------------------------------------------------------

def _c_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _c_double(value: float) -> str:
    text = repr(float(value))  # shortest representation that round-trips
    return text if any(ch in text for ch in ".eE") else text + ".0"


def config_header(layout: VariableLayout, generated: codegen.GeneratedModel, guid: str) -> str:
    rows = []
    for vr, v in enumerate(layout.variables):
        start = _c_double(v.start) if v.start is not None else "0.0"
        rows.append(f"    {{{_c_string(v.name)}, {_C_KINDS[v.kind]}, {start}}}, /* {vr} */")
    messages = ",\n".join("    " + _c_string(m) for m in generated.constraint_messages)
    return f"""/* Generated by fmu_src/plant_fmu.py together with modelDescription.xml; do not edit. */
#ifndef SNAKE_MODEL_CONFIG_H
#define SNAKE_MODEL_CONFIG_H

#define SNAKE_GUID {_c_string(guid)}
#define SNAKE_PASSIVE_JOINT_K {generated.k}
#define SNAKE_N_VARIABLES {len(layout.variables)}
#define SNAKE_N_STATES {model.NX}
#define SNAKE_N_CONSTRAINTS {len(generated.constraint_messages)}
#define SNAKE_S_H_TOLERANCE {_c_double(model.S_H_TOLERANCE)}

#define VR_FIRST_STATE {layout.first_state}
#define VR_FIRST_DERIVATIVE {layout.first_derivative}
#define VR_U {layout.u}
#define VR_S_H {layout.s_h}
#define VR_FIRST_OUTPUT {layout.first_output}
#define VR_FIRST_PARAMETER {layout.first_parameter}
#define VR_CS_MAX_STEP {layout.cs_max_step}

static const RealVariable SNAKE_VARIABLES[SNAKE_N_VARIABLES] = {{
{chr(10).join(rows)}
}};

static const char *const SNAKE_CONSTRAINT_MESSAGES[SNAKE_N_CONSTRAINTS] = {{
{messages}
}};

#endif /* SNAKE_MODEL_CONFIG_H */
"""


# ---------------------------------------------------------------------------
# modelDescription.xml
# ---------------------------------------------------------------------------

def _dependency_indices(dependencies: frozenset, layout: VariableLayout, with_parameters: bool) -> list[int]:
    """1-based ModelVariables indices of the knowns an expression depends on."""
    first_vr = {"x": layout.first_state, "u": layout.u, "s_h": layout.s_h, "p": layout.first_parameter}
    indices = []
    for block, offset in dependencies:
        if block == "p" and not with_parameters:
            continue
        indices.append(first_vr[block] + offset + 1)
    return sorted(indices)


def _unknown(index: int, dependencies: list[int] | None) -> str:
    deps = "" if dependencies is None else f' dependencies="{" ".join(map(str, dependencies))}"'
    return f'      <Unknown index="{index}"{deps}/>'


def model_description(layout: VariableLayout, generated: codegen.GeneratedModel, guid: str,
                      source_files: list[str]) -> str:
    files = "\n".join(f'      <File name="{name}"/>' for name in source_files)
    capabilities = ('canGetAndSetFMUstate="true" canSerializeFMUstate="true" '
                    'providesDirectionalDerivative="true" canNotUseMemoryManagementFunctions="false" '
                    'canBeInstantiatedOnlyOncePerProcess="false" needsExecutionTool="false"')
    lines = [
        '<?xml version="1.0" encoding="UTF-8"?>',
        "<fmiModelDescription",
        '  fmiVersion="2.0"',
        f'  modelName="{MODEL_IDENTIFIER}"',
        f'  guid="{guid}"',
        "  description=" + quoteattr(
            f"Simplified dynamics of a snake robot with a passive joint (k = {generated.k}) "
            "controlled by rolling (Ariizumi et al.), generated from CasADi"),
        '  generationTool="snake-rolling-fmu fmu_src/plant_fmu.py"',
        '  variableNamingConvention="structured"',
        '  numberOfEventIndicators="0">',
        "",
        f'  <ModelExchange modelIdentifier="{MODEL_IDENTIFIER}" completedIntegratorStepNotNeeded="true" {capabilities}>',
        f"    <SourceFiles>\n{files}\n    </SourceFiles>",
        "  </ModelExchange>",
        f'  <CoSimulation modelIdentifier="{MODEL_IDENTIFIER}" canHandleVariableCommunicationStepSize="true" '
        f'canInterpolateInputs="false" maxOutputDerivativeOrder="0" canRunAsynchronuously="false" {capabilities}>',
        f"    <SourceFiles>\n{files}\n    </SourceFiles>",
        "  </CoSimulation>",
        "",
        "  <UnitDefinitions>",
    ]
    used_units = {v.unit for v in layout.variables if v.unit}
    for unit, exponents in UNIT_EXPONENTS.items():
        if unit not in used_units:
            continue
        base = " ".join(f'{name}="{exp}"' for name, exp in exponents.items())
        lines.append(f'    <Unit name="{unit}"><BaseUnit {base}/></Unit>')
    lines += ["  </UnitDefinitions>", "", "  <LogCategories>"]
    lines += [f'    <Category name="{name}" description="{desc}"/>' for name, desc in LOG_CATEGORIES]
    lines += ["  </LogCategories>", "",
              f'  <DefaultExperiment startTime="0" stopTime="{STOP_TIME:g}" stepSize="0.01"/>', "",
              "  <ModelVariables>"]
    for vr, v in enumerate(layout.variables):
        causality, variability, initial = _FMI_ATTRIBUTES[v.kind]
        attributes = f'name="{v.name}" valueReference="{vr}" causality="{causality}" variability="{variability}"'
        if initial:
            attributes += f' initial="{initial}"'
        attributes += " description=" + quoteattr(v.description)
        real = []
        if v.unit:
            real.append(f'unit="{v.unit}"')
        if v.start is not None:
            real.append(f'start="{float(v.start)!r}"')
        if v.derivative_of is not None:
            real.append(f'derivative="{v.derivative_of + 1}"')
        lines.append(f"    <!-- index {vr + 1} -->")
        lines.append(f"    <ScalarVariable {attributes}>")
        lines.append(f"      <Real {' '.join(real)}/>" if real else "      <Real/>")
        lines.append("    </ScalarVariable>")
    lines += ["  </ModelVariables>", "", "  <ModelStructure>", "    <Outputs>"]
    ode_deps = generated.ode_dependencies
    out_deps = generated.output_dependencies
    for vr, v in enumerate(layout.variables):
        if v.kind == "state":
            lines.append(_unknown(vr + 1, []))  # a state output depends on no other known
        elif v.kind == "output":
            lines.append(_unknown(vr + 1, _dependency_indices(out_deps[vr - layout.first_output], layout, False)))
    lines += ["    </Outputs>", "    <Derivatives>"]
    for i in range(model.NX):
        lines.append(_unknown(layout.first_derivative + i + 1, _dependency_indices(ode_deps[i], layout, False)))
    lines += ["    </Derivatives>", "    <InitialUnknowns>"]
    # initial unknowns (increasing index): derivatives and calculated outputs;
    # at initialization the parameters are knowns as well
    for i in range(model.NX):
        lines.append(_unknown(layout.first_derivative + i + 1, _dependency_indices(ode_deps[i], layout, True)))
    for j in range(len(out_deps)):
        lines.append(_unknown(layout.first_output + j + 1, _dependency_indices(out_deps[j], layout, True)))
    lines += ["    </InitialUnknowns>", "  </ModelStructure>", "", "</fmiModelDescription>", ""]
    return "\n".join(lines)


# ---------------------------------------------------------------------------
# build
# ---------------------------------------------------------------------------

def fmi_header_dir() -> Path:
    """The FMI 2.0 headers shipped with fmpy (not copied into this repository)."""
    import fmpy
    return Path(fmpy.__file__).parent / "c-code"


def write_sources(sources_dir: Path, k: int = model.DEFAULT_K):
    """Write the complete C sources of the FMU; returns (C files, GUID, layout, generated)."""
    sources_dir.mkdir(parents=True, exist_ok=True)
    generated = codegen.generate_c(sources_dir, k)
    layout = variable_layout(k)
    for name in WRAPPER_FILES:
        shutil.copy2(C_SOURCE_DIR / name, sources_dir / name)
    for name in FMI_HEADERS:
        shutil.copy2(fmi_header_dir() / name, sources_dir / name)
    # The GUID identifies this exact model: variables, generated code and wrapper.
    digest = hashlib.sha256()
    digest.update(config_header(layout, generated, "").encode())
    for name in sorted(p.name for p in sources_dir.iterdir()):
        digest.update(name.encode() + (sources_dir / name).read_bytes())
    guid = "{" + str(uuid.UUID(bytes=digest.digest()[:16], version=4)) + "}"
    (sources_dir / CONFIG_HEADER).write_text(config_header(layout, generated, guid))
    c_files = ["fmi2_wrapper.c", "snake_model.c", generated.c_file.name]
    return c_files, guid, layout, generated


def compile_binary(sources_dir: Path, c_files: list[str], output: Path, extra_flags: list[str] = ()) -> None:
    """gcc build of the shared library (Linux)."""
    output.parent.mkdir(parents=True, exist_ok=True)
    command = ["gcc", "-shared", "-fPIC", "-O2", "-std=c99", "-Wall",
               # export only the fmi2 API (FMI2_Export marks it visible)
               "-fvisibility=hidden", *extra_flags,
               "-I", str(sources_dir), *[str(sources_dir / f) for f in c_files], "-o", str(output), "-lm"]
    completed = subprocess.run(command, capture_output=True, text=True)
    if completed.returncode != 0:
        raise RuntimeError(f"compiling the plant FMU failed:\n{' '.join(command)}\n{completed.stderr}")


def build_plant_fmu(out_dir: str | Path = "build", k: int = model.DEFAULT_K) -> Path:
    """Build ``<out_dir>/SnakePassiveJoint.fmu`` plus the cross-check files; returns the FMU path."""
    if not sys.platform.startswith("linux"):
        raise NotImplementedError("the gcc build targets linux64; elsewhere rebuild from the FMU's sources/ "
                                  "with fmpy.build.build_platform_binary")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fmu_path = out_dir / f"{MODEL_IDENTIFIER}.fmu"
    with tempfile.TemporaryDirectory(prefix="snake_fmu_") as staging_name:
        staging = Path(staging_name)
        sources = staging / "sources"
        c_files, guid, layout, generated = write_sources(sources, k)
        (staging / "modelDescription.xml").write_text(model_description(layout, generated, guid, c_files))
        compile_binary(sources, c_files, staging / "binaries" / "linux64" / f"{MODEL_IDENTIFIER}.so")
        tmp_fmu = out_dir / f".{MODEL_IDENTIFIER}.fmu.tmp"
        with zipfile.ZipFile(tmp_fmu, "w", zipfile.ZIP_DEFLATED) as archive:
            for path in sorted(staging.rglob("*")):
                if path.is_file():
                    archive.write(path, path.relative_to(staging).as_posix())
        tmp_fmu.replace(fmu_path)  # never leave a half-written FMU behind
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
