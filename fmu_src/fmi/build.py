"""Generic build of a native FMU on the shared FMI layer of ``fmu_src/fmi/c``.

The C layer: ``fmi_core.{h,c}`` (call sequence, logging, time line),
``fmu_instance.{h,c}`` (the generic instance over a model's ``MODEL_INFO``)
and ``fmi2Functions.c`` or ``fmi3Functions.c`` (the FMI 2.0 / 3.0 API); a
model implements ``fmu_model.h`` once for both versions.

An FMU is described by an :class:`FmuSpec` (identifier, interfaces, variables,
model folder with ``model.c``, extra C files, a function that writes its
generated C, the model structure). :func:`build_fmu` turns it into

1. ``sources/``: the FMI layer, the model's C files, the generated C, the FMI
   headers, ``model_config.h`` (identity, value references, the variable
   table; written from the same variable list as the XML) and a unity
   ``all.c`` for importers that build all sources into one binary;
2. ``modelDescription.xml`` with the GUID (FMI 3.0: instantiationToken)
   hashed from the sources;
3. ``binaries/<platform>/<identifier>.so`` (:func:`binary_path`: ``linux64``
   for FMI 2.0, ``x86_64-linux`` for FMI 3.0): gcc with ``-Wall -Wextra
   -Wpedantic -Werror``, only the FMI API exported;
4. the zipped FMU, checked with ``fmpy.validation.validate_fmu`` (a problem
   raises).

``fmi_version`` (2 or 3) selects the edition; the model files, the generated
numerics and the variable list are the same for both. FMI 3.0 editions carry
``sources/buildDescription.xml``.

The plant (:mod:`fmu_src.plant.build`) and the native controller
(:mod:`controller.fmu.native_build`) are two specs of this build.
"""
from __future__ import annotations

import dataclasses
import hashlib
import re
import shutil
import subprocess
import sys
import tempfile
import uuid
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence
from xml.sax.saxutils import quoteattr

from fmu_src.fmi import platforms
from fmu_src.model.units import UNIT_EXPONENTS

WRAPPER_DIR = Path(__file__).parent / "c"
# the generic C layer: headers, and the C files compiled before the model's
WRAPPER_HEADERS = ("fmu_platform.h", "fmi_core.h", "fmu_model.h", "fmu_instance.h")
FMI_VERSIONS = (2, 3)


def wrapper_c_files(fmi_version: int = 2) -> tuple[str, ...]:
    return ("fmi_core.c", "fmu_instance.c", f"fmi{fmi_version}Functions.c")


FMI_HEADERS_OF_VERSION = {
    2: ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"),
    3: ("fmi3Functions.h", "fmi3FunctionTypes.h", "fmi3PlatformTypes.h"),
}
BUILD_DESCRIPTION = "buildDescription.xml"
CONFIG_HEADER = "model_config.h"
UNITY_FILE = "all.c"
STRICT_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-Wpedantic", "-Werror")
# in the order of LogCategory in fmu_model.h
LOG_CATEGORIES = (
    ("logEvents", "mode changes, initialization, reset"),
    ("logStatusWarning", "warnings, e.g. a controller fallback"),
    ("logStatusError", "errors (always reported)"),
    ("logCalls", "every FMI function call"),
)
INTERFACES = ("ModelExchange", "CoSimulation")

# kind -> (causality, variability, initial); kinds as VariableKind in fmu_model.h
_FMI_ATTRIBUTES = {
    "state": ("output", "continuous", "exact"),
    "derivative": ("local", "continuous", "calculated"),
    "input": ("input", "continuous", None),
    "output": ("output", "continuous", "calculated"),
    "discrete_output": ("output", "discrete", "calculated"),
    "parameter": ("parameter", "fixed", "exact"),
    "independent": ("independent", "continuous", None),  # time: listed by FMI 3.0 only
}
_C_KINDS = {"state": "VAR_STATE", "derivative": "VAR_DERIVATIVE", "input": "VAR_INPUT",
            "output": "VAR_OUTPUT", "discrete_output": "VAR_DISCRETE_OUTPUT", "parameter": "VAR_PARAMETER",
            "independent": "VAR_TIME"}
_C_TYPES = {"Real": "TYPE_REAL", "Integer": "TYPE_INTEGER"}


@dataclass(frozen=True)
class Variable:
    name: str
    kind: str                          # a key of _FMI_ATTRIBUTES
    unit: str
    description: str
    start: float | int | None = None   # states, inputs, parameters (the others start at 0)
    derivative_of: int | None = None   # value reference of the state (derivatives)
    type: str = "Real"                 # "Real" or "Integer"

    def __post_init__(self):
        if self.kind not in _FMI_ATTRIBUTES:
            raise ValueError(f"{self.name}: unknown kind {self.kind!r}")
        if self.type not in _C_TYPES:
            raise ValueError(f"{self.name}: unknown type {self.type!r}")
        if self.type == "Integer" and self.kind in ("state", "derivative", "output"):
            raise ValueError(f"{self.name}: an Integer cannot be continuous ({self.kind})")
        if self.unit and self.unit not in UNIT_EXPONENTS:
            raise ValueError(f"unit {self.unit!r} of {self.name} has no unit definition")


@dataclass(frozen=True)
class Unknown:
    """One ``<Unknown>`` of ModelStructure: value reference and the value
    references it depends on (None: dependencies not declared)."""

    vr: int
    dependencies: tuple[int, ...] | None = None


@dataclass(frozen=True)
class FmuSpec:
    identifier: str
    description: str
    variables: tuple[Variable, ...]    # in value-reference order
    model_dir: Path                    # holds model.c (and any other model files)
    interfaces: tuple[str, ...] = INTERFACES
    extra_files: tuple[Path, ...] = () # further hand-written C (copied into sources/)
    # writes the generated C into sources/, returns the .c file names to compile
    write_generated: Callable[[Path], Sequence[str]] = lambda sources: ()
    config_defines: str = ""          # extra lines of model_config.h
    outputs: tuple[Unknown, ...] = ()
    derivatives: tuple[Unknown, ...] = ()
    initial_unknowns: tuple[Unknown, ...] = ()
    provides_directional_derivative: bool = False
    default_experiment: tuple[float, float, float] = (0.0, 10.0, 0.01)  # start, stop, step
    generation_tool: str = "snake-rolling-fmu fmu_src/fmi/build.py"
    extra_xml_attributes: dict[str, str] = field(default_factory=dict)  # on <fmiModelDescription>
    needs_libm: bool = True

    def vr(self, name: str) -> int:
        return next(i for i, v in enumerate(self.variables) if v.name == name)


# ---------------------------------------------------------------------------
# C configuration header
# ---------------------------------------------------------------------------

def c_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def c_double(value: float) -> str:
    text = repr(float(value))  # shortest representation that round-trips
    return text if any(ch in text for ch in ".eEn") else text + ".0"


def c_name(variable_name: str) -> str:
    """``der(theta)`` -> ``DER_THETA``: the VR_ macro name of a variable."""
    return re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9]", "_", variable_name)).strip("_").upper()


def config_header(spec: FmuSpec, guid: str) -> str:
    rows = []
    for vr, v in enumerate(spec.variables):
        start = c_double(v.start) if v.start is not None else "0.0"
        rows.append(f"    {{{c_string(v.name)}, {_C_KINDS[v.kind]}, {_C_TYPES[v.type]}, {start}}}, /* {vr} */")
    macros = [f"#define VR_{c_name(v.name)} {vr}" for vr, v in enumerate(spec.variables)]
    if len(set(macros)) != len(macros):
        raise ValueError("two variables map to the same VR_ macro name")
    interface_bits = " | ".join({"ModelExchange": "INTERFACE_MODEL_EXCHANGE",
                                 "CoSimulation": "INTERFACE_CO_SIMULATION"}[i] for i in spec.interfaces)
    n_states = sum(v.kind == "state" for v in spec.variables)
    nl = "\n"
    return f"""/* Generated by fmu_src/fmi/build.py together with modelDescription.xml; do not edit. */
#ifndef MODEL_CONFIG_H
#define MODEL_CONFIG_H

#include "fmu_model.h"

#define MODEL_IDENTIFIER {spec.identifier}
#define MODEL_IDENTIFIER_STRING {c_string(spec.identifier)}
#define MODEL_GUID {c_string(guid)}
#define MODEL_INTERFACES ({interface_bits})
#define MODEL_N_VARIABLES {len(spec.variables)}
#define MODEL_N_STATES {n_states}

{nl.join(macros)}

{spec.config_defines.strip()}

static const ModelVariable MODEL_VARIABLES[MODEL_N_VARIABLES] = {{
{nl.join(rows)}
}};

#endif /* MODEL_CONFIG_H */
"""


def unity_source(c_files: Sequence[str]) -> str:
    includes = "\n".join(f'#include "{name}"' for name in c_files)
    return f"""/* Generated by fmu_src/fmi/build.py: every C file of this FMU in one
 * translation unit, with internal symbols static. For importers that build
 * several FMUs' sources into one binary, compile with
 * -DFMI2_FUNCTION_PREFIX=<modelIdentifier>_ (FMI 2.0) or
 * -DFMI3_ACTUAL_FUNCTION_PREFIX=<modelIdentifier>_ (FMI 3.0) as well. */
#ifndef FMU_UNITY_BUILD
#define FMU_UNITY_BUILD
#endif
{includes}
"""


# ---------------------------------------------------------------------------
# modelDescription.xml
# ---------------------------------------------------------------------------

# What the editions write alike is written once below; they differ in the root's
# identity attribute (2.0 guid, 3.0 instantiationToken), the interface elements,
# how a variable is written (2.0: ScalarVariable around a typed element, 3.0: one
# typed element) and how the model structure refers to a variable (2.0: its
# 1-based index, 3.0: its value reference).

def _root_element(spec: FmuSpec, fmi_version: int, identity: str, extra: Sequence[str] = ()) -> list[str]:
    """The XML declaration and the opening <fmiModelDescription> tag, an attribute a line."""
    attributes = [f'fmiVersion="{fmi_version}.0"', f'modelName="{spec.identifier}"', identity,
                  "description=" + quoteattr(spec.description), f'generationTool="{spec.generation_tool}"',
                  'variableNamingConvention="structured"', *extra]
    return ['<?xml version="1.0" encoding="UTF-8"?>', "<fmiModelDescription",
            *[f"  {a}" for a in attributes[:-1]], f"  {attributes[-1]}>", ""]


def _unit_definitions(spec: FmuSpec) -> list[str]:
    lines = ["  <UnitDefinitions>"]
    used_units = {v.unit for v in spec.variables if v.unit}
    for unit, exponents in UNIT_EXPONENTS.items():
        if unit not in used_units:
            continue
        base = " ".join(f'{name}="{exp}"' for name, exp in exponents.items())
        lines.append(f'    <Unit name="{unit}"><BaseUnit {base}/></Unit>')
    return lines + ["  </UnitDefinitions>"]


def _log_categories() -> list[str]:
    return (["  <LogCategories>"] +
            [f'    <Category name="{name}" description="{desc}"/>' for name, desc in LOG_CATEGORIES] +
            ["  </LogCategories>"])


def _sections_before_variables(spec: FmuSpec) -> list[str]:
    """UnitDefinitions, LogCategories, DefaultExperiment and the opening <ModelVariables>."""
    start, stop, step = spec.default_experiment
    return ["", *_unit_definitions(spec), "", *_log_categories(), "",
            f'  <DefaultExperiment startTime="{start:g}" stopTime="{stop:g}" stepSize="{step:g}"/>', "",
            "  <ModelVariables>"]


def _format_start(v: Variable) -> str:
    return str(int(v.start)) if v.type == "Integer" else repr(float(v.start))


def _variable_attributes(vr: int, v: Variable, first_index: int) -> tuple[list[str], list[str]]:
    """(the variable's attributes, its type's attributes: unit, start, derivative); the
    derivative names its state by index counted from ``first_index`` (2.0: 1, its index
    in ModelVariables; 3.0: 0, its value reference)."""
    causality, variability, initial = _FMI_ATTRIBUTES[v.kind]
    if v.type == "Integer" and variability == "continuous":
        variability = "discrete"
    attributes = [f'name="{v.name}"', f'valueReference="{vr}"', f'causality="{causality}"',
                  f'variability="{variability}"']
    if initial:
        attributes.append(f'initial="{initial}"')
    attributes.append("description=" + quoteattr(v.description))
    typed = []
    if v.unit and v.type == "Real":
        typed.append(f'unit="{v.unit}"')
    if v.start is not None and initial != "calculated":
        typed.append(f'start="{_format_start(v)}"')
    if v.derivative_of is not None:
        typed.append(f'derivative="{v.derivative_of + first_index}"')
    return attributes, typed


# ModelStructure: (2.0 group element, 3.0 element, the spec's field)
_STRUCTURE = (("Outputs", "Output", "outputs"), ("Derivatives", "ContinuousStateDerivative", "derivatives"),
              ("InitialUnknowns", "InitialUnknown", "initial_unknowns"))


def _model_structure(spec: FmuSpec, fmi_version: int) -> list[str]:
    """<ModelStructure> to the end of the file: 2.0 groups <Unknown index=...> (1-based
    indices) under Outputs, Derivatives, InitialUnknowns; 3.0 lists Output,
    ContinuousStateDerivative, InitialUnknown elements by value reference."""
    first_index = 1 if fmi_version == 2 else 0
    lines = ["  </ModelVariables>", "", "  <ModelStructure>"]
    for group, element, name in _STRUCTURE:
        unknowns = getattr(spec, name)
        rows = []
        for u in unknowns:
            deps = "" if u.dependencies is None else \
                f' dependencies="{" ".join(str(d + first_index) for d in sorted(u.dependencies))}"'
            rows.append(f'      <Unknown index="{u.vr + 1}"{deps}/>' if fmi_version == 2
                        else f'    <{element} valueReference="{u.vr}"{deps}/>')
        lines += [f"    <{group}>", *rows, f"    </{group}>"] if fmi_version == 2 and rows else rows
    return lines + ["  </ModelStructure>", "", "</fmiModelDescription>", ""]


def model_description(spec: FmuSpec, guid: str, source_files: Sequence[str], fmi_version: int = 2) -> str:
    """modelDescription.xml of the edition ``fmi_version`` (2 or 3)."""
    if fmi_version == 3:
        return model_description_3(spec, guid)
    if fmi_version != 2:
        raise ValueError(f"fmi_version must be one of {FMI_VERSIONS}, got {fmi_version!r}")
    files = "\n".join(f'      <File name="{name}"/>' for name in source_files)
    derivative = "true" if spec.provides_directional_derivative else "false"
    capabilities = ('canGetAndSetFMUstate="true" canSerializeFMUstate="true" '
                    f'providesDirectionalDerivative="{derivative}" canNotUseMemoryManagementFunctions="false" '
                    'canBeInstantiatedOnlyOncePerProcess="false" needsExecutionTool="false"')
    lines = _root_element(spec, 2, f'guid="{guid}"',
                          [*[f"{key}={quoteattr(value)}" for key, value in spec.extra_xml_attributes.items()],
                           'numberOfEventIndicators="0"'])
    if "ModelExchange" in spec.interfaces:
        lines += [f'  <ModelExchange modelIdentifier="{spec.identifier}" completedIntegratorStepNotNeeded="true" '
                  f'{capabilities}>',
                  f"    <SourceFiles>\n{files}\n    </SourceFiles>",
                  "  </ModelExchange>"]
    if "CoSimulation" in spec.interfaces:
        lines += [f'  <CoSimulation modelIdentifier="{spec.identifier}" canHandleVariableCommunicationStepSize="true" '
                  f'canInterpolateInputs="false" maxOutputDerivativeOrder="0" canRunAsynchronuously="false" '
                  f'{capabilities}>',
                  f"    <SourceFiles>\n{files}\n    </SourceFiles>",
                  "  </CoSimulation>"]
    lines += _sections_before_variables(spec)
    for vr, v in enumerate(spec.variables):
        attributes, typed = _variable_attributes(vr, v, first_index=1)
        lines.append(f"    <!-- index {vr + 1} -->")
        lines.append(f"    <ScalarVariable {' '.join(attributes)}>")
        lines.append(f"      <{v.type} {' '.join(typed)}/>" if typed else f"      <{v.type}/>")
        lines.append("    </ScalarVariable>")
    return "\n".join(lines + _model_structure(spec, 2))


_FMI3_TYPES = {"Real": "Float64", "Integer": "Int32"}


def model_description_3(spec: FmuSpec, token: str) -> str:
    """FMI 3.0 modelDescription.xml: the same variables (Real -> Float64,
    Integer -> Int32; value references, names, units, starts as in 2.0) and
    the same model structure, referenced by value reference."""
    derivative = "true" if spec.provides_directional_derivative else "false"
    capabilities = ('canGetAndSetFMUState="true" canSerializeFMUState="true" '
                    f'providesDirectionalDerivatives="{derivative}" providesAdjointDerivatives="{derivative}"')
    lines = _root_element(spec, 3, f'instantiationToken="{token}"')
    if "ModelExchange" in spec.interfaces:
        lines.append(f'  <ModelExchange modelIdentifier="{spec.identifier}" needsCompletedIntegratorStep="false" '
                     f'{capabilities}/>')
    if "CoSimulation" in spec.interfaces:
        lines.append(f'  <CoSimulation modelIdentifier="{spec.identifier}" canHandleVariableCommunicationStepSize="true" '
                     f'maxOutputDerivativeOrder="0" hasEventMode="false" '
                     f'{capabilities}/>')
    lines += _sections_before_variables(spec)
    for vr, v in enumerate(spec.variables):
        attributes, typed = _variable_attributes(vr, v, first_index=0)
        lines.append(f"    <{_FMI3_TYPES[v.type]} {' '.join(attributes + typed)}/>")
    return "\n".join(lines + _model_structure(spec, 3))


def build_description(spec: FmuSpec, c_files: Sequence[str]) -> str:
    """sources/buildDescription.xml of an FMI 3.0 edition."""
    files = "\n".join(f'      <SourceFile name="{name}"/>' for name in c_files)
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiBuildDescription fmiVersion="3.0">
  <BuildConfiguration modelIdentifier="{spec.identifier}" description="C99; link with the C math library (-lm)">
    <SourceFileSet language="C99">
{files}
    </SourceFileSet>
  </BuildConfiguration>
</fmiBuildDescription>
"""


# ---------------------------------------------------------------------------
# build
# ---------------------------------------------------------------------------

def fmi_header_dir() -> Path:
    """The FMI 2.0 and 3.0 headers shipped with fmpy (not copied into this repository)."""
    import fmpy
    return Path(fmpy.__file__).parent / "c-code"


@dataclass(frozen=True)
class Sources:
    directory: Path
    c_files: tuple[str, ...]  # compiled, in this order (also the SourceFiles of the XML)
    generated: tuple[str, ...]  # the generated ones among them
    guid: str


def write_sources(spec: FmuSpec, sources_dir: Path, fmi_version: int = 2) -> Sources:
    """Write the complete C sources of the FMU's edition ``fmi_version`` into ``sources_dir``."""
    if fmi_version not in FMI_VERSIONS:
        raise ValueError(f"fmi_version must be one of {FMI_VERSIONS}, got {fmi_version!r}")
    sources_dir.mkdir(parents=True, exist_ok=True)
    generated = list(spec.write_generated(sources_dir))
    for name in (*WRAPPER_HEADERS, *wrapper_c_files(fmi_version)):
        shutil.copy2(WRAPPER_DIR / name, sources_dir / name)
    for name in FMI_HEADERS_OF_VERSION[fmi_version]:
        shutil.copy2(fmi_header_dir() / name, sources_dir / name)
    model_files = sorted(p for p in spec.model_dir.iterdir() if p.suffix in (".c", ".h"))
    for path in (*model_files, *spec.extra_files):
        if (sources_dir / path.name).exists():
            raise ValueError(f"two source files named {path.name}")
        shutil.copy2(path, sources_dir / path.name)
    c_files = [*wrapper_c_files(fmi_version), *[p.name for p in model_files if p.suffix == ".c"],
               *[p.name for p in spec.extra_files if p.suffix == ".c"], *generated]
    (sources_dir / UNITY_FILE).write_text(unity_source(c_files))
    if fmi_version == 3:
        (sources_dir / BUILD_DESCRIPTION).write_text(build_description(spec, c_files))
    # The GUID / instantiation token identifies this exact model: variables, FMI layer (so the
    # edition), model and generated code.
    digest = hashlib.sha256()
    digest.update(config_header(spec, "").encode())
    for name in sorted(p.name for p in sources_dir.iterdir()):
        digest.update(name.encode() + (sources_dir / name).read_bytes())
    guid = "{" + str(uuid.UUID(bytes=digest.digest()[:16], version=4)) + "}"
    (sources_dir / CONFIG_HEADER).write_text(config_header(spec, guid))
    return Sources(sources_dir, tuple(c_files), tuple(generated), guid)


# CasADi's generated C leaves some arguments (iw, w, mem) unused; everything
# else holds to the strict set.
GENERATED_C_FLAGS = ("-Wno-unused-parameter",)


def compile_binary(sources_dir: Path, c_files: Sequence[str], output: Path, extra_flags: Sequence[str] = (),
                   what: str = "the FMU", generated: Sequence[str] = (), compiler: str = "gcc") -> None:
    """Build of the shared library (gcc-compatible ``compiler``; Linux), strict warnings as
    errors (``generated`` C files: with GENERATED_C_FLAGS)."""
    output.parent.mkdir(parents=True, exist_ok=True)
    common = [compiler, "-fPIC", "-O2", *STRICT_FLAGS,
              # no fused multiply-add: the same arithmetic as CasADi's own
              # evaluation and as controller/core/binding.py (gcc contracts by
              # default on targets with FMA)
              "-ffp-contract=off",
              # export only the fmi2 API (FMI2_Export marks it visible)
              "-fvisibility=hidden", *extra_flags, "-I", str(sources_dir)]
    with tempfile.TemporaryDirectory(prefix="fmu_objects_") as objects_name:
        objects = []
        for index, name in enumerate(c_files):
            obj = Path(objects_name) / f"{index}_{Path(name).stem}.o"
            flags = GENERATED_C_FLAGS if name in generated else ()
            _run_gcc([*common, *flags, "-c", str(sources_dir / name), "-o", str(obj)], what)
            objects.append(str(obj))
        _run_gcc([compiler, "-shared", *extra_flags, *objects, "-o", str(output), "-lm"], what)


def _run_gcc(command: list[str], what: str) -> None:
    completed = subprocess.run(command, capture_output=True, text=True)
    if completed.returncode != 0:
        raise RuntimeError(f"compiling {what} failed:\n{' '.join(command)}\n{completed.stderr}")


def binary_path(fmi_version: int, identifier: str, platform: str | None = None) -> str:
    """``binaries/<platform folder>/<identifier>.so`` inside the FMU: FMI 2.0 names the
    platform ``linux64``, FMI 3.0 by its tuple ``x86_64-linux`` (``platform``
    overrides the folder, e.g. for another target)."""
    host = platforms.PLATFORMS[platforms.HOST_PLATFORM]  # folder names live in platforms.binary_folder only
    return f"binaries/{platform or platforms.binary_folder(host.arch, host.system, fmi_version)}/{identifier}.so"


TIME_VARIABLE = Variable("time", "independent", "s", "simulation time")


def edition_spec(spec: FmuSpec, fmi_version: int) -> FmuSpec:
    """The spec of one edition: FMI 3.0 lists the independent variable (time) as well,
    after the model's variables (their value references stay those of the 2.0 edition)."""
    if fmi_version == 3 and all(v.kind != "independent" for v in spec.variables):
        return dataclasses.replace(spec, variables=spec.variables + (TIME_VARIABLE,))
    return spec


def build_fmu(spec: FmuSpec, out_dir: str | Path, validate: bool = True, fmi_version: int = 2) -> Path:
    """Build ``<out_dir>/<identifier>.fmu`` (the FMI ``fmi_version`` edition); returns its path."""
    spec = edition_spec(spec, fmi_version)
    if not sys.platform.startswith("linux"):
        raise NotImplementedError("the gcc build targets linux64; elsewhere rebuild from the FMU's sources/ "
                                  "with fmpy.build.build_platform_binary")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    fmu_path = out_dir / f"{spec.identifier}.fmu"
    with tempfile.TemporaryDirectory(prefix=f"{spec.identifier}_") as staging_name:
        staging = Path(staging_name)
        sources = write_sources(spec, staging / "sources", fmi_version)
        (staging / "modelDescription.xml").write_text(
            model_description(spec, sources.guid, sources.c_files, fmi_version))
        compile_binary(sources.directory, sources.c_files, staging / binary_path(fmi_version, spec.identifier),
                       what=f"{spec.identifier} (FMI {fmi_version}.0)", generated=sources.generated)
        platforms.add_binaries(staging, spec.identifier, sources.directory, fmi_version)  # win64, aarch64-linux if chosen
        tmp_fmu = out_dir / f".{spec.identifier}.fmu.tmp"
        with zipfile.ZipFile(tmp_fmu, "w", zipfile.ZIP_DEFLATED) as archive:
            for path in sorted(staging.rglob("*")):
                if path.is_file():
                    archive.write(path, path.relative_to(staging).as_posix())
        if validate:
            from fmpy.validation import validate_fmu
            problems = validate_fmu(str(tmp_fmu))
            if problems:
                tmp_fmu.unlink()
                raise RuntimeError(f"{spec.identifier}.fmu is not valid:\n" + "\n".join(problems))
        tmp_fmu.replace(fmu_path)  # never leave a half-written FMU behind
    return fmu_path
