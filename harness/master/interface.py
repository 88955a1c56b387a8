"""The variables by which the plant and controller FMUs fit together.

Names follow ``shared/spec/INTERFACES.md``.  An FMU whose variables are named
differently can still be used: a mapping ``{interface name: FMU name}`` says
which of its variables plays which role.
"""
from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from pathlib import Path

from fmpy import read_model_description
from fmpy.model_description import ModelDescription, ScalarVariable

# Types of the interface's real-valued variables: FMI 2.0 Real, FMI 3.0 Float64
FLOAT_TYPES = ("Real", "Float64")

STATE_NAMES = ("theta", "psi0", "dtheta", "dpsi0")

# (role, interface name) -> causality the FMU must give it
PLANT_REQUIRED = {"u": "input", "s_h": "input",
                  "theta": "output", "psi0": "output", "dtheta": "output", "dpsi0": "output"}
CONTROLLER_REQUIRED = {"theta": "input", "psi0": "input", "dtheta": "input", "dpsi0": "input",
                       "u": "output", "s_h": "output"}
# Recorded when present, never required.
PLANT_OPTIONAL_OUTPUTS = ("psi0_ref", "head_z")
CONTROLLER_OPTIONAL_OUTPUTS = ("psi0_ref", "solve_time", "residual", "s_h_rate")

DEFAULT_PLANT_FMU = Path("build") / "SnakePassiveJoint.fmu"
# Two controller FMUs with the same variables: the native C one runs in any
# importer; the pythonfmu one needs numpy, scipy and casadi in the host's Python.
NATIVE_CONTROLLER_FMU = Path("build") / "RollingControllerNative.fmu"
PYTHONFMU_CONTROLLER_FMU = Path("build") / "RollingController.fmu"
DEFAULT_CONTROLLER_FMU = NATIVE_CONTROLLER_FMU


def default_controller_fmu(build_dir: Path | None = None) -> Path:
    """The native controller FMU, or the pythonfmu one when only that was built."""
    native, python = NATIVE_CONTROLLER_FMU, PYTHONFMU_CONTROLLER_FMU
    if build_dir is not None:
        native, python = Path(build_dir) / native.name, Path(build_dir) / python.name
    return python if (not native.is_file() and python.is_file()) else native


class InterfaceError(Exception):
    """An FMU that cannot take its role (missing file, not an FMU, missing variables), or an option
    that does not fit the FMUs.

    Attributes: ``role`` ("plant", "controller" or None), ``fmu`` (the file, or None), ``problems``
    (one line per problem, e.g. ``"u (mapped to roll_acc): missing"``; empty when the message is one).
    """

    def __init__(self, message: str, *, role: str | None = None, fmu: str | None = None, problems=()):
        super().__init__(message)
        self.role, self.fmu, self.problems = role, fmu, list(problems)


@dataclass
class FmuInterface:
    """One FMU, read and checked for a role ("plant" or "controller")."""

    role: str
    path: Path
    description: ModelDescription
    mapping: dict[str, str] = field(default_factory=dict)
    variables: dict[str, ScalarVariable] = field(default_factory=dict)

    def fmu_name(self, interface_name: str) -> str:
        return self.mapping.get(interface_name, interface_name)

    def has(self, interface_name: str, causality: str | None = None) -> bool:
        var = self.variables.get(self.fmu_name(interface_name))
        return var is not None and (causality is None or var.causality == causality)

    def vr(self, interface_name: str) -> int:
        return self.variables[self.fmu_name(interface_name)].valueReference

    @property
    def fmi_version(self) -> str:
        """"2.0" or "3.0" (as the model description says)."""
        return self.description.fmiVersion

    @property
    def supports_me(self) -> bool:
        return self.description.modelExchange is not None

    @property
    def supports_cs(self) -> bool:
        return self.description.coSimulation is not None

    def tunable(self) -> dict[str, ScalarVariable]:
        """Variables a user may set with --param: parameters, and states' start values."""
        names = {}
        for var in self.description.modelVariables:
            if var.causality == "parameter" and var.variability in ("fixed", "tunable"):
                names[var.name] = var
            elif (self.role == "plant" and var.name in {self.fmu_name(s) for s in STATE_NAMES}
                  and var.initial == "exact"):
                names[var.name] = var
        return names


def parse_mapping(items: list[str] | None, role: str) -> dict[str, str]:
    """``["theta=q", ...]`` -> ``{"theta": "q"}``; keys must be interface names."""
    known = set(PLANT_REQUIRED) | set(CONTROLLER_REQUIRED) | set(PLANT_OPTIONAL_OUTPUTS) \
        | set(CONTROLLER_OPTIONAL_OUTPUTS)
    mapping = {}
    for item in items or []:
        name, sep, fmu_name = item.partition("=")
        name, fmu_name = name.strip(), fmu_name.strip()
        if not sep or not name or not fmu_name:
            raise InterfaceError(f"--{role}-map expects NAME=FMU_VARIABLE, got {item!r}", role=role)
        if name not in known:
            raise InterfaceError(f"--{role}-map: {name!r} is not an interface variable; "
                                 f"known: {', '.join(sorted(known))}", role=role)
        mapping[name] = fmu_name
    return mapping


def read_fmu(path, role: str, mapping: dict[str, str] | None = None) -> FmuInterface:
    """Read an FMU's model description (FMI 2.0 or 3.0) and check it has every variable its role needs."""
    path = Path(path)
    if not path.is_file():
        hint = " (build it with `python build_fmu.py`)" if path.name in (
            DEFAULT_PLANT_FMU.name, NATIVE_CONTROLLER_FMU.name, PYTHONFMU_CONTROLLER_FMU.name) else ""
        raise InterfaceError(f"{role} FMU not found: {path}{hint}", role=role, fmu=str(path))
    if not zipfile.is_zipfile(path):
        raise InterfaceError(f"{role} FMU {path} is not an FMU (not a zip archive)", role=role, fmu=str(path))
    try:
        description = read_model_description(str(path), validate=False)
    except Exception as exc:  # fmpy raises plain Exception / KeyError / XML errors
        first_line = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise InterfaceError(f"{role} FMU {path} has no readable modelDescription.xml: {first_line}",
                             role=role, fmu=str(path))
    version = str(description.fmiVersion)
    if version != "2.0" and not version.startswith("3."):
        raise InterfaceError(f"{role} FMU {path} is FMI {description.fmiVersion}; the harness runs FMI 2.0 and 3.0",
                             role=role, fmu=str(path))
    fmu = FmuInterface(role=role, path=path, description=description, mapping=dict(mapping or {}),
                       variables={v.name: v for v in description.modelVariables})
    required = PLANT_REQUIRED if role == "plant" else CONTROLLER_REQUIRED
    float_type = "Real" if version == "2.0" else "Float64"
    problems = []
    for name, causality in required.items():
        fmu_name = fmu.fmu_name(name)
        var = fmu.variables.get(fmu_name)
        shown = name if fmu_name == name else f"{name} (mapped to {fmu_name})"
        if var is None:
            problems.append(f"{shown}: missing")
        elif var.type != float_type:
            problems.append(f"{shown}: is {var.type}, needs {float_type}")
        elif var.causality != causality:
            problems.append(f"{shown}: is {var.causality}, needs {causality}")
    if version != "2.0":
        # FMI 3.0 value references are unique across types: the harness addresses variables by them
        owners = {}
        for var in description.modelVariables:
            owners.setdefault(var.valueReference, []).append(var.name)
        problems += [f"value reference {vr} is shared by {', '.join(names)}"
                     for vr, names in owners.items() if len(names) > 1]
    if problems:
        raise InterfaceError(f"{role} FMU {path.name} lacks the {role} interface: " + "; ".join(problems),
                             role=role, fmu=path.name, problems=problems)
    if role == "controller" and not fmu.supports_cs:
        raise InterfaceError(f"controller FMU {path.name} has no Co-Simulation interface", role=role, fmu=path.name)
    if role == "plant" and not (fmu.supports_me or fmu.supports_cs):
        raise InterfaceError(f"plant FMU {path.name} has neither Model Exchange nor Co-Simulation",
                             role=role, fmu=path.name)
    return fmu
