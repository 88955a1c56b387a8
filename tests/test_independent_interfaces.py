"""Each FMU's modelDescription.xml against the variable tables of shared/spec/INTERFACES.md.

The expected variables are parsed from the spec file itself (not from the
build code's own variable lists), so a builder that drifts from the contract
fails here: names, causality, variability, initial, type, unit, and for the
plant's states the derivative variables and their units.  The seeded-error
tests mutate a built modelDescription.xml and show the checker reports it.

Interpretation of the tables (written down once, here):
* ``output (state)``: a continuous output with initial="exact" (the spec: "Start
  values of the four states are settable (initial = exact)"), with a local
  ``der(name)`` whose ``derivative`` points at it and whose unit is the state's
  unit per second;
* ``output (Integer)``: an Integer output; other inputs and outputs are Real;
* the plant's inputs and outputs are continuous (Model Exchange), the
  controller's outputs are discrete (sample-and-hold commands), its inputs
  continuous;
* parameters are variability="fixed", initial="exact": both FMUs build their
  geometry (and the controller its Riccati solution) at initialisation, so a
  "tunable" parameter would promise what the FMU does not do;
* unit "–": no unit, except the plant's robot and gait parameters, whose units
  MODEL.md states (Table 1 and 2 values: r0, l0 m; m0 kg; g m/s²; h_c, w_c, d_c m);
  a unit list shorter than the name list gives each unit to a consecutive,
  equal group of names ("rad, rad/s" for theta, psi0, dtheta, dpsi0);
* the outputs the spec's Initialization Mode paragraph names must have
  initial="calculated";
* the controller's ``terminal_weight`` and the plant's ``cs_max_step`` are
  allowed extra parameters, the controller's ``control_lost`` (Integer, the
  declared loss of control) an allowed extra output.
"""
from __future__ import annotations

import importlib
import re
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import pytest

from test_harness_support import project_fmus

# The spec beside the clone, or beside a folder above it (a git worktree under
# <work>/wt/<branch> has it at <work>/shared/spec).
SPEC_DIR = next((folder / "shared" / "spec" for folder in Path(__file__).resolve().parents[1].parents
                 if (folder / "shared" / "spec").is_dir()),
                Path(__file__).resolve().parents[1].parent / "shared" / "spec")
INTERFACES = SPEC_DIR / "INTERFACES.md"

# MODEL.md's units of the robot and gait parameters (the table writes "–" for them).
MODEL_MD_UNITS = {"n_links": "", "r0": "m", "m0": "kg", "l0": "m", "h_c": "m", "w_c": "m", "d_c": "m",
                  "g": "m/s2"}
# Extras beyond the tables, name -> (causality, type): the plant's Co-Simulation
# RK4 step bound and the controller's terminal cost weight (parameters, never
# connected), the controller's declared loss of control (an output an
# importer may watch; never connected to the plant) and its model switch
# (simplified or identified from the multibody, docs/identified-model.md).
ALLOWED_EXTRAS = {"plant": {"cs_max_step": ("parameter", "Real")},
                  "controller": {"terminal_weight": ("parameter", "Real"),
                                 "control_lost": ("output", "Integer"),
                                 "model": ("parameter", "Integer")}}

# The FMUs to check: (id, role, builder).  A builder returns the FMU path or None
# when that FMU is not in this tree.  The native controller FMU (branch native-fmu)
# is one line: put its build function's "module:function" here when it lands.
NATIVE_CONTROLLER_BUILDER = "controller.fmu.native_build:build_native_controller_fmu"


def _project(role):
    def build(base):
        plant, controller = project_fmus(base / "independent_interfaces", k=5)
        return plant if role == "plant" else controller
    return build


def _native_controller(base):
    module_name, function = NATIVE_CONTROLLER_BUILDER.split(":")
    try:
        module = importlib.import_module(module_name)
    except ImportError:
        return None
    return Path(getattr(module, function)(base / "native_controller", k=5))


FMUS = [("plant", "plant", _project("plant")),
        ("pythonfmu-controller", "controller", _project("controller")),
        ("native-controller", "controller", _native_controller)]

# Real gaps of the current tree, reported to the lead and kept visible as xfail
# (the rest of that FMU's description is still checked): fmu id -> problem text.
KNOWN_GAPS: dict[str, set[str]] = {}


# --- the spec tables ------------------------------------------------------------------------

def _table_rows(text: str, heading_prefix: str) -> list[list[str]]:
    """Rows of the first Markdown table after the heading that starts with heading_prefix."""
    match = re.search(rf"^## {re.escape(heading_prefix)}.*?$", text, flags=re.M)
    if not match:
        raise AssertionError(f"INTERFACES.md has no section '## {heading_prefix}'")
    lines = text[match.end():].splitlines()
    rows, started = [], False
    for line in lines:
        if line.startswith("|"):
            started = True
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not set("".join(cells)) <= set("-: "):
                rows.append(cells)
        elif started:
            break
    return rows[1:]  # without the header row


def _units(cell: str, n: int) -> list[str]:
    units = [u.strip() for u in cell.split(",")]
    units = ["" if u in ("–", "-") else u for u in units]
    if len(units) == 1:
        return units * n
    if n % len(units) == 0:  # "rad, rad/s" for theta, psi0, dtheta, dpsi0: consecutive equal groups
        return [u for u in units for _ in range(n // len(units))]
    raise AssertionError(f"INTERFACES.md: {n} names but units {cell!r}")


def parse_spec(text: str) -> dict[str, dict[str, dict]]:
    """{"plant"|"controller": {name: {causality, kind, unit (None = take the plant's), type}}}."""
    spec = {}
    for role, heading in (("plant", "Plant"), ("controller", "Controller")):
        table = {}
        for name_cell, causality_cell, unit_cell, _meaning in _table_rows(text, heading):
            names = re.findall(r"`([^`]+)`", name_cell)
            if not names and name_cell.startswith("robot and gait parameters"):
                names = [n for n, v in spec["plant"].items() if v["causality"] == "parameter"]
                units = [None] * len(names)  # "same names and defaults as the plant"
            else:
                units = _units(unit_cell, len(names))
            if not names:
                raise AssertionError(f"INTERFACES.md {heading} row without variable names: {name_cell!r}")
            causality, _, note = causality_cell.partition(" ")
            note = note.strip("()")
            for name, unit in zip(names, units):
                table[name] = {"causality": causality, "state": note == "state",
                               "type": "Integer" if note == "Integer" else None, "unit": unit}
        spec[role] = table
    for name, entry in spec["plant"].items():
        if entry["causality"] == "parameter" and name in MODEL_MD_UNITS and entry["unit"] == "":
            entry["unit"] = MODEL_MD_UNITS[name]
    for name, entry in spec["controller"].items():
        if entry["unit"] is None:
            entry["unit"] = spec["plant"][name]["unit"]
    init = re.search(r"Initialization Mode: every output with initial=\"calculated\" \(the\s+controller's "
                     r"([^;]+); the plant's ([^)]+)\)", text)
    if not init:
        raise AssertionError("INTERFACES.md: the Initialization Mode paragraph no longer names its outputs")
    for role, group in (("controller", init.group(1)), ("plant", init.group(2))):
        for name in re.split(r",\s*", group.strip()):
            spec[role][name]["initial"] = "calculated"
    return spec


@pytest.fixture(scope="module")
def spec():
    if not INTERFACES.exists():
        pytest.skip(f"the spec folder is not next to the clone ({INTERFACES} missing)")
    return parse_spec(INTERFACES.read_text())


def test_spec_parsing_finds_every_row(spec):
    """The parser really read the tables (counts from INTERFACES.md as written)."""
    plant, controller = spec["plant"], spec["controller"]
    assert len(plant) == 18 and len(controller) == 4 + 6 + 1 + 5 + 4 + 5 + 1 + 10
    assert plant["theta"]["state"] and plant["u"]["unit"] == "rad/s2" and plant["friction"]["unit"] == "N.m"
    assert controller["s_h_end"]["unit"] == "m" and controller["t_end"]["unit"] == "s"
    assert controller["dtheta"]["unit"] == "rad/s" and controller["fallbacks"]["type"] == "Integer"
    assert controller["alpha"]["unit"] == "1/s" and controller["kmax"]["unit"] == ""
    assert controller["u"]["initial"] == "calculated" and plant["head_z"]["initial"] == "calculated"


# --- the checker ----------------------------------------------------------------------------

def _derivative_unit(unit: str) -> str:
    """rad -> rad/s, rad/s -> rad/s2 (the FMI unit names of INTERFACES.md)."""
    if unit.endswith("/s"):
        return unit + "2"
    return unit + "/s"


_BASE = {"rad": {"rad": 1}, "s": {"s": 1}, "m": {"m": 1}, "kg": {"kg": 1},
         "N": {"kg": 1, "m": 1, "s": -2}, "1": {}}


def si_exponents(unit: str) -> dict[str, int]:
    """Base-unit exponents of an FMI unit name as INTERFACES.md writes them
    ("N.m.s/rad", "rad/s2", "1/s"): factors joined by ".", one "/", trailing digits = power."""
    numerator, _, denominator = unit.partition("/")
    total: dict[str, int] = {}
    for sign, part in ((1, numerator), (-1, denominator)):
        for factor in filter(None, part.split(".")):
            if factor.isdigit():  # "1/s"
                continue
            name = factor.rstrip("0123456789")
            power = int(factor[len(name):] or 1)
            for base, exp in _BASE[name].items():
                total[base] = total.get(base, 0) + sign * power * exp
    return {k: v for k, v in total.items() if v}


def check_model_description(xml_text: str, role: str, spec: dict) -> list[str]:
    """Every difference between a modelDescription.xml and the spec table of its role."""
    root = ET.fromstring(xml_text)
    variables = root.find("ModelVariables").findall("ScalarVariable")
    by_name, problems = {}, []
    for index, var in enumerate(variables, start=1):
        if var.get("name") in by_name:
            problems.append(f"{var.get('name')}: declared twice")
        by_name[var.get("name")] = (index, var)
    declared_units = {u.get("name") for u in root.iter("Unit")}
    for unit in root.iter("Unit"):
        base = unit.find("BaseUnit")
        declared = {k: int(v) for k, v in (base.attrib if base is not None else {}).items()
                    if k not in ("factor", "offset") and int(v)}
        if declared != si_exponents(unit.get("name")):
            problems.append(f"unit {unit.get('name')}: BaseUnit {declared}, expected {si_exponents(unit.get('name'))}")
    expected = spec[role]
    fmu_is_controller = role == "controller"

    def type_and_unit(var):
        element = next(iter(var))
        return element.tag, element.get("unit", ""), element

    for name, want in expected.items():
        if name not in by_name:
            problems.append(f"{name}: missing (spec: {want['causality']}"
                            + (" (state)" if want["state"] else "") + (f" ({want['type']})" if want["type"]
                                                                      else "") + ")")
            continue
        index, var = by_name[name]
        tag, unit, _ = type_and_unit(var)
        causality, variability, initial = var.get("causality"), var.get("variability"), var.get("initial")
        if causality != want["causality"]:
            problems.append(f"{name}: causality {causality!r}, spec {want['causality']!r}")
        want_type = want["type"] or ("Real" if want["causality"] != "parameter" else tag)
        if want["causality"] == "parameter" and tag not in ("Real", "Integer"):
            problems.append(f"{name}: parameter of type {tag}")
        elif tag != want_type:
            problems.append(f"{name}: type {tag}, spec {want_type}")
        if tag == "Real" and unit != want["unit"]:
            problems.append(f"{name}: unit {unit!r}, spec {want['unit']!r}")
        if unit and unit not in declared_units:
            problems.append(f"{name}: unit {unit!r} not in UnitDefinitions")
        if want["causality"] == "parameter":
            if variability != "fixed" or initial != "exact":
                problems.append(f"{name}: parameter variability/initial {variability}/{initial}, "
                                "expected fixed/exact")
        elif want["causality"] == "input":
            if variability != "continuous":
                problems.append(f"{name}: input variability {variability!r}, expected continuous")
        else:
            want_var = "discrete" if fmu_is_controller or tag == "Integer" else "continuous"
            if variability != want_var:
                problems.append(f"{name}: output variability {variability!r}, expected {want_var}")
            want_initial = "exact" if want["state"] else want.get("initial")
            if want_initial and initial != want_initial:
                problems.append(f"{name}: initial {initial!r}, expected {want_initial}")
        if want["state"]:
            der = by_name.get(f"der({name})")
            if der is None:
                problems.append(f"{name}: no der({name}) variable")
                continue
            _, der_var = der
            der_tag, der_unit, der_element = type_and_unit(der_var)
            if der_element.get("derivative") != str(index):
                problems.append(f"der({name}): derivative={der_element.get('derivative')!r}, "
                                f"expected {index} (the index of {name})")
            if der_unit != _derivative_unit(unit):
                problems.append(f"der({name}): unit {der_unit!r}, expected {_derivative_unit(unit)!r}")
            if der_var.get("causality") != "local" or der_var.get("variability") != "continuous":
                problems.append(f"der({name}): causality/variability {der_var.get('causality')}/"
                                f"{der_var.get('variability')}, expected local/continuous")
    derivatives = {f"der({n})" for n, w in expected.items() if w["state"]}
    extras = set(by_name) - set(expected) - derivatives - set(ALLOWED_EXTRAS[role])
    for name in sorted(extras):
        problems.append(f"{name}: not in INTERFACES.md (and not an allowed extra)")
    for name in sorted(set(ALLOWED_EXTRAS[role]) & set(by_name)):
        causality, type_name = ALLOWED_EXTRAS[role][name]
        if by_name[name][1].get("causality") != causality:
            problems.append(f"{name}: an allowed extra only as a {causality}")
        if type_and_unit(by_name[name][1])[0] != type_name:
            problems.append(f"{name}: an allowed extra only of type {type_name}")
    return problems


def _model_description(fmu: Path) -> str:
    with zipfile.ZipFile(fmu) as zf:
        return zf.read("modelDescription.xml").decode("utf-8")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    cache = {}

    def get(fmu_id):
        if fmu_id not in cache:
            _, _, builder = next(f for f in FMUS if f[0] == fmu_id)
            cache[fmu_id] = builder(tmp_path_factory.getbasetemp())
        return cache[fmu_id]
    return get


@pytest.mark.parametrize("fmu_id, role", [(f[0], f[1]) for f in FMUS], ids=[f[0] for f in FMUS])
def test_model_description_matches_interfaces_md(fmu_id, role, spec, built):
    path = built(fmu_id)
    if path is None:
        pytest.skip(f"{fmu_id} FMU is not in this tree yet (builder {NATIVE_CONTROLLER_BUILDER} not importable; "
                    "it is being built on branch native-fmu)")
    problems = check_model_description(_model_description(path), role, spec)
    known = KNOWN_GAPS.get(fmu_id, set())
    unexpected = [p for p in problems if p not in known]
    assert unexpected == [], f"{path.name} differs from INTERFACES.md:\n  " + "\n  ".join(unexpected)
    if known & set(problems):
        pytest.xfail(f"known gap of {fmu_id}, reported: {sorted(known & set(problems))}")


def test_controller_robot_defaults_are_the_plants(built):
    """"robot and gait parameters: same names and defaults as the plant"."""
    def starts(path):
        root = ET.fromstring(_model_description(path))
        return {v.get("name"): float(next(iter(v)).get("start")) for v in root.iter("ScalarVariable")
                if v.get("causality") == "parameter"}

    plant, controller = starts(built("plant")), starts(built("pythonfmu-controller"))
    robot = {n: plant[n] for n in MODEL_MD_UNITS}
    assert {n: controller[n] for n in robot} == pytest.approx(robot, rel=1e-15)
    assert robot == pytest.approx(dict(n_links=37, r0=0.028, m0=0.16, l0=0.07, h_c=0.25, w_c=0.2, d_c=0.2,
                                       g=9.81), rel=1e-15)  # MODEL.md Tables 1-2
    r_c = 0.5 * (0.25 ** 2 + 0.1 ** 2) ** 0.5
    assert controller["t_start"] == 0 and controller["t_end"] == 10 and controller["s_h_start"] == pytest.approx(0.35)
    assert controller["s_h_end"] == pytest.approx(2 * 3.141592653589793 * r_c, rel=1e-12)


# --- the checker catches seeded errors in a built description ---------------------------------

def _variable(xml_text: str, name: str) -> re.Match:
    match = re.search(rf'<ScalarVariable name="{re.escape(name)}"[^>]*>\s*<(Real|Integer)[^>]*/>', xml_text)
    assert match, f"variable {name} not found in the built modelDescription.xml"
    return match


def _replace_in_variable(xml_text: str, name: str, old: str, new: str) -> str:
    match = _variable(xml_text, name)
    block = match.group(0)
    assert old in block, f"{old!r} not in the declaration of {name}"
    return xml_text[:match.start()] + block.replace(old, new, 1) + xml_text[match.end():]


SEEDED_XML_ERRORS = [
    ("plant", "der(dtheta)", 'unit="rad/s2"', 'unit="rad/s"', "der(dtheta): unit 'rad/s'"),
    ("plant", "der(psi0)", 'unit="rad/s"', 'unit="rad"', "der(psi0): unit 'rad'"),
    ("plant", "h_c", 'variability="fixed"', 'variability="tunable"', "h_c: parameter variability/initial tunable"),
    ("pythonfmu-controller", "q_theta", 'variability="fixed"', 'variability="tunable"',
     "q_theta: parameter variability/initial tunable"),
    ("plant", "theta", 'initial="exact"', 'initial="approx"', "theta: initial 'approx'"),
    ("plant", "u", 'causality="input"', 'causality="local"', "u: causality 'local'"),
    ("pythonfmu-controller", "u", 'unit="rad/s2"', 'unit="rad/s"', "u: unit 'rad/s'"),
    ("pythonfmu-controller", "solve_time", 'variability="discrete"', 'variability="continuous"',
     "solve_time: output variability 'continuous'"),
    ("plant", "der(theta)", 'derivative="1"', 'derivative="2"', "der(theta): derivative='2'"),
]


def test_unit_names_parse_to_their_si_exponents():
    assert si_exponents("N.m.s/rad") == {"kg": 1, "m": 2, "s": -1, "rad": -1}
    assert si_exponents("rad/s2") == {"rad": 1, "s": -2} and si_exponents("1/s") == {"s": -1}
    assert si_exponents("m/s2") == {"m": 1, "s": -2} and si_exponents("N.m") == {"kg": 1, "m": 2, "s": -2}


def test_checker_reports_a_wrong_unit_definition(spec, built):
    text = _model_description(built("plant"))
    bad = text.replace('<Unit name="rad/s2"><BaseUnit rad="1" s="-2"/>',
                       '<Unit name="rad/s2"><BaseUnit rad="1" s="-1"/>')
    assert bad != text
    assert any(p.startswith("unit rad/s2: BaseUnit") for p in check_model_description(bad, "plant", spec))


@pytest.mark.parametrize("fmu_id, name, old, new, expected", SEEDED_XML_ERRORS,
                         ids=[f"{e[0]}-{e[1]}-{e[2].split('=')[0]}" for e in SEEDED_XML_ERRORS])
def test_checker_reports_a_seeded_error(fmu_id, name, old, new, expected, spec, built):
    role = "plant" if fmu_id == "plant" else "controller"
    text = _model_description(built(fmu_id))
    before = set(check_model_description(text, role, spec))
    after = set(check_model_description(_replace_in_variable(text, name, old, new), role, spec))
    new_problems = after - before
    assert any(p.startswith(expected) for p in new_problems), (expected, sorted(new_problems))
