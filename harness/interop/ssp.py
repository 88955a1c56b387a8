"""The closed loop as an SSP 1.0 file (SnakeRollingSystem.ssp), and its check.

The SSP holds both FMUs under ``resources/``, a ``SystemStructure.ssd`` with one
component per FMU, the connections of INTERFACES.md, the scenario's
parameter values inline, bound to each component as a parameter set named
``scenario`` (``mode``, ``q_theta`` on the controller, ``l0`` on the plant,
...), and a DefaultExperiment.  Ecos takes that set by name
(``ecos simulate --parameterSet scenario``, ``EcosSimulation.init(parameter_set=
"scenario")``; it reads parameter sets only from components), fmpy through
:func:`scenario_parameters`.

The FMUs may be FMI 2.0 or 3.0 in any mix (each component's description says
which; SSP 1.0 has one MIME type for both, and Real/Integer connectors for
Float64/Int32 variables).  Running it with ``fmpy.ssp.simulation.simulate_ssp``
(fixed step, Co-Simulation only; FMI 1.0 and 2.0 only, so FMI 3.0 components are
instantiated here) needs two things the SSD cannot express to fmpy 0.3.32:

* simulate_ssp applies only the parameter set given as an argument, not the
  SSD's bindings: :func:`scenario_parameters` reads them back from the file;
* simulate_ssp starts every connector at 0.0 and exchanges values only after
  the first step, so the plant's first step would see s_h = 0 m, outside its
  valid range [k*l0, 2*pi*r_c] (the plant FMU rejects it with fmi2Error).
  :func:`simulate_ssp_file` therefore seeds each input connector with the
  initial value of the output connected to it, right after the FMUs are
  initialised (a wrapper around fmpy's own ``instantiate_fmu``); the stepping
  loop is fmpy's, unchanged.

fmpy's loop is a Jacobi scheme: both FMUs step from the values exchanged at
t_n, so the plant applies the command computed one step earlier.  The harness
reproduces it with ``coupling="jacobi"`` (the SSP result then matches it to
rounding), and the one-step delay is what separates it from the harness's
default loop.
"""
from __future__ import annotations

import contextlib
import zipfile
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

from harness.master.fmu_instance import FLOAT_TYPES, INTEGER_TYPES
from harness.master.interface import STATE_NAMES, FmuInterface

SSP_NAME = "SnakeRollingSystem"
CONNECTIONS = [("controller", "u", "plant", "u"), ("controller", "s_h", "plant", "s_h")] + \
    [("plant", name, "controller", name) for name in STATE_NAMES]


def _ssp_type(var_type: str) -> str:
    """The SSP 1.0 type of an FMI 2.0 or 3.0 variable type (SSP 1.0 knows Real, Integer, Boolean)."""
    return "Integer" if var_type in INTEGER_TYPES else "Boolean" if var_type == "Boolean" else "Real"


def _connectors(fmu: FmuInterface, names: list[str]) -> str:
    lines = []
    for name in names:
        var = fmu.variables[fmu.fmu_name(name)]
        tag = _ssp_type(var.type)
        unit = f" unit={quoteattr(var.unit)}" if tag == "Real" and getattr(var, "unit", None) else ""
        lines.append(f'          <ssd:Connector name={quoteattr(var.name)} kind="{var.causality}">'
                     f'<ssc:{tag}{unit}/></ssd:Connector>')
    return "\n".join(lines)


def _component_description(fmu: FmuInterface) -> str:
    """What the component is, FMI version included (SSP 1.0 gives every FMU the same MIME type)."""
    return f"FMI {fmu.fmi_version} Co-Simulation FMU ({fmu.role})"


SCENARIO_SET = "scenario"   # name of the parameter set the SSD carries (``ecos --parameterSet scenario``)


def _parameter_bindings(params: dict[str, tuple[str, float]], indent: str) -> str:
    """A component's ParameterBindings: one inline ParameterSet named SCENARIO_SET.

    Bound per component (names relative to it), not on the system: that is
    where Ecos's SSP import looks for named parameter sets (it ignores
    system-level bindings), and fmpy and libcosim read them there as well.
    """
    if not params:
        return ""
    lines = []
    for name, (var_type, value) in params.items():
        tag = _ssp_type(var_type)
        text = (str(int(value)) if tag == "Integer" else str(bool(value)).lower() if tag == "Boolean"
                else repr(float(value)))
        lines.append(f'{indent}      <ssv:Parameter name={quoteattr(name)}><ssv:{tag} value="{text}"/></ssv:Parameter>')
    body = "\n".join(lines)
    return (f'{indent}<ssd:ParameterBindings>\n{indent}  <ssd:ParameterBinding>\n{indent}   <ssd:ParameterValues>\n'
            f'{indent}    <ssv:ParameterSet version="1.0" name="{SCENARIO_SET}">\n{indent}     <ssv:Parameters>\n'
            f'{body}\n{indent}     </ssv:Parameters>\n{indent}    </ssv:ParameterSet>\n{indent}   </ssd:ParameterValues>\n'
            f'{indent}  </ssd:ParameterBinding>\n{indent}</ssd:ParameterBindings>\n')


def system_structure(plant: FmuInterface, controller: FmuInterface, parameters: dict,
                     t_end: float, dt: float) -> str:
    """SystemStructure.ssd; ``parameters`` maps 'component.variable' to (type, value)."""
    plant_names = ["u", "s_h", *STATE_NAMES]
    controller_names = [*STATE_NAMES, "u", "s_h"]
    connections = "\n".join(
        f'      <ssd:Connection startElement="{a}" startConnector={quoteattr(_fmu_name(plant, controller, a, x))} '
        f'endElement="{b}" endConnector={quoteattr(_fmu_name(plant, controller, b, y))}/>'
        for a, x, b, y in CONNECTIONS)
    per_component = {"controller": {}, "plant": {}}
    for key, typed_value in parameters.items():
        component, _, name = key.partition(".")
        per_component[component][name] = typed_value
    bindings = {c: _parameter_bindings(p, " " * 8) for c, p in per_component.items()}
    # Components in this order: fmpy steps them in document order.
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<ssd:SystemStructureDescription version="1.0" name="{SSP_NAME}"
    xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon"
    xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription"
    xmlns:ssv="http://ssp-standard.org/SSP1/SystemStructureParameterValues">
  <ssd:System name="{SSP_NAME}" description="passive-joint snake robot controlled by rolling, sampled every {dt:g} s">
    <ssd:Elements>
      <ssd:Component name="controller" type="application/x-fmu-sharedlibrary" source="resources/{controller.path.name}"
          description={quoteattr(_component_description(controller))}>
        <ssd:Connectors>
{_connectors(controller, controller_names)}
        </ssd:Connectors>
{bindings["controller"]}      </ssd:Component>
      <ssd:Component name="plant" type="application/x-fmu-sharedlibrary" source="resources/{plant.path.name}"
          description={quoteattr(_component_description(plant))}>
        <ssd:Connectors>
{_connectors(plant, plant_names)}
        </ssd:Connectors>
{bindings["plant"]}      </ssd:Component>
    </ssd:Elements>
    <ssd:Connections>
{connections}
    </ssd:Connections>
  </ssd:System>
  <ssd:DefaultExperiment startTime="0" stopTime="{t_end!r}"/>
</ssd:SystemStructureDescription>
"""


def _fmu_name(plant, controller, element, name):
    return (plant if element == "plant" else controller).fmu_name(name)


def write_ssp(out_dir: Path, plant: FmuInterface, controller: FmuInterface,
              plant_params: dict[str, float], controller_params: dict[str, float],
              t_end: float, dt: float) -> Path:
    """Write SnakeRollingSystem.ssp with both FMUs and the scenario's parameters."""
    if plant.path.name == controller.path.name:
        raise ValueError("plant and controller FMU files must have different names inside the SSP")
    parameters = {}
    for prefix, fmu, params in (("controller", controller, controller_params), ("plant", plant, plant_params)):
        for name, value in params.items():
            parameters[f"{prefix}.{name}"] = (fmu.variables[name].type, value)
    # A plant start state also starts the controller's inputs, as in the harness,
    # so the controller's initial command is computed from the same x(0).
    for state in STATE_NAMES:
        if plant.fmu_name(state) in plant_params:
            name = controller.fmu_name(state)
            parameters[f"controller.{name}"] = (controller.variables[name].type, plant_params[plant.fmu_name(state)])
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f"{SSP_NAME}.ssp"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("SystemStructure.ssd", system_structure(plant, controller, parameters, t_end, dt))
        for fmu in (controller, plant):
            zf.write(fmu.path, f"resources/{fmu.path.name}")
    return path


def scenario_parameters(ssp_path: Path):
    """The components' inline parameter sets, as the one ParameterSet simulate_ssp takes
    (names prefixed with the component, which is how fmpy matches them)."""
    from fmpy.ssp.ssd import Component, Parameter, ParameterSet, read_ssd
    ssd = read_ssd(str(ssp_path))
    merged = ParameterSet(name=SCENARIO_SET)
    for element in ssd.system.elements:
        if not isinstance(element, Component):
            continue
        for binding in element.parameterBindings:
            for parameter_set in binding.parameterValues:
                for p in parameter_set.parameters:
                    merged.parameters.append(Parameter(name=f"{element.name}.{p.name}", type=p.type,
                                                       value=p.value))
    return merged


def _fmi3_instantiate(component, ssp_unzipdir, start_time, stop_time=None, parameter_set=None):
    """fmpy.ssp.simulation.instantiate_fmu for an FMI 3.0 component (fmpy 0.3.32 has FMI 1.0 and 2.0 only)."""
    import os

    import fmpy.ssp.simulation as ssp_simulation
    from fmpy import extract, read_model_description
    from fmpy.fmi3 import FMU3Slave

    fmu_filename = os.path.join(ssp_unzipdir, component.source)
    component.unzipdir = extract(fmu_filename)
    description = read_model_description(fmu_filename, validate=False)
    component.variables = {v.name: v for v in description.modelVariables}
    component.fmu = FMU3Slave(guid=description.guid, unzipDirectory=component.unzipdir,
                              modelIdentifier=description.coSimulation.modelIdentifier, instanceName=component.name)
    component.fmu.instantiate()
    if parameter_set is not None:
        ssp_simulation.set_parameters(component, parameter_set)
    component.fmu.enterInitializationMode(startTime=start_time)
    component.fmu.exitInitializationMode()


def _accessor(component, name: str, prefix: str):
    """fmpy's get/set method of an FMI 3.0 variable's type, and its value reference."""
    var = component.variables[name]
    kind = ("Float64" if var.type in FLOAT_TYPES else "Boolean" if var.type == "Boolean"
            else "Int64" if var.type == "Enumeration" else var.type)
    return getattr(component.fmu, prefix + kind), [var.valueReference], var.type


@contextlib.contextmanager
def _connectors_seeded_from_initial_values():
    """Wrap fmpy.ssp.simulation: once every component of a system is
    initialised, give each input connector the current value of the output it
    is connected to (instead of fmpy's 0.0); run FMI 3.0 components too."""
    import fmpy.ssp.simulation as ssp_simulation
    from fmpy import read_model_description
    from fmpy.fmi3 import FMU3Slave
    from fmpy.ssp.ssd import Component

    originals = {name: getattr(ssp_simulation, name) for name in ("instantiate_fmu", "get_value", "set_value")}
    ready = []

    def get_value(component, name):
        if not isinstance(component.fmu, FMU3Slave):
            return originals["get_value"](component, name)
        get, vr, var_type = _accessor(component, name, "get")
        return get(vr)[0]

    def set_value(component, name, value):
        if not isinstance(component.fmu, FMU3Slave):
            return originals["set_value"](component, name, value)
        set_, vr, var_type = _accessor(component, name, "set")
        set_(vr, [float(value) if var_type in FLOAT_TYPES else bool(value) if var_type == "Boolean"
                  else int(value)])

    def instantiate_and_seed(component, ssp_unzipdir, *args, **kwargs):
        import os
        source = os.path.join(ssp_unzipdir, component.source)
        if str(read_model_description(source, validate=False).fmiVersion).startswith("3."):
            _fmi3_instantiate(component, ssp_unzipdir, *args, **kwargs)
        else:
            originals["instantiate_fmu"](component, ssp_unzipdir, *args, **kwargs)
        for connector in component.connectors:
            if connector.kind == "output":
                connector.value = ssp_simulation.get_value(component, connector.name)
        ready.append(component)
        system = component.parent
        siblings = [e for e in system.elements if isinstance(e, Component)]
        if not all(any(s is r for r in ready) for s in siblings):
            return
        by_name = {c.name: {k.name: k for k in c.connectors} for c in siblings}
        for connection in system.connections:
            if connection.startElement in by_name and connection.endElement in by_name:
                start = by_name[connection.startElement][connection.startConnector]
                end = by_name[connection.endElement][connection.endConnector]
                end.value = start.value

    ssp_simulation.instantiate_fmu = instantiate_and_seed
    ssp_simulation.get_value, ssp_simulation.set_value = get_value, set_value
    try:
        yield
    finally:
        for name, original in originals.items():
            setattr(ssp_simulation, name, original)


def simulate_ssp_file(ssp_path: Path, dt: float, t_end: float) -> np.ndarray:
    """fmpy.ssp.simulation.simulate_ssp on the file (see the module docstring).

    fmpy's result as it comes: row n, labelled with the step's start time t_n,
    holds the connector values after that step, i.e. the plant's x(t_n+1) and
    the controller's command computed at t_n.
    """
    from fmpy.ssp.simulation import simulate_ssp

    with _connectors_seeded_from_initial_values():
        return simulate_ssp(str(ssp_path), start_time=0.0, stop_time=t_end, step_size=dt,
                            parameter_set=scenario_parameters(ssp_path))


def compare_with_harness(ssp_result: np.ndarray, harness_data: np.ndarray) -> dict:
    """Largest differences between the SSP run and a harness run of the same system."""
    n = min(len(ssp_result), len(harness_data) - 1)
    diff = {}
    for name in STATE_NAMES:
        diff[f"max_abs_diff_{name}"] = float(np.max(np.abs(ssp_result[f"plant.{name}"][:n]
                                                             - harness_data[name][1:n + 1])))
    for name in ("u", "s_h"):
        diff[f"max_abs_diff_{name}"] = float(np.max(np.abs(ssp_result[f"controller.{name}"][:n]
                                                             - harness_data[name][:n])))
    diff["steps_compared"] = int(n)
    return diff


# The SSP run and the harness run with fmpy's coupling make the same FMI calls
# in the same order with the same values, up to how the step times are
# accumulated, so they agree to rounding; this is the bound the check states.
SAME_COUPLING_TOLERANCE_RAD = 1e-9


def check_ssp(ssp_path: Path, plant: FmuInterface, controller: FmuInterface, params: dict,
              dt: float, t_end: float) -> dict:
    """simulate_ssp on the file against the harness, with fmpy's coupling and with the default one."""
    from harness.master.cosim import RunConfig, run_cosimulation

    ssp_result = simulate_ssp_file(ssp_path, dt, t_end)
    same = run_cosimulation(plant, controller, RunConfig(dt=dt, t_end=t_end, params=params, plant_interface="cs",
                                                         coupling="jacobi", s_h_hold="zoh", label="ssp check"))
    default = run_cosimulation(plant, controller, RunConfig(dt=dt, t_end=t_end, params=params,
                                                            label="ssp check (default)"))
    vs_same = compare_with_harness(ssp_result, same.data)
    vs_default = compare_with_harness(ssp_result, default.data)
    return {
        "ssp": str(ssp_path),
        "dt_s": dt, "t_end_s": t_end,
        "tolerance_theta_rad": SAME_COUPLING_TOLERANCE_RAD,
        "matches": vs_same["max_abs_diff_theta"] <= SAME_COUPLING_TOLERANCE_RAD,
        "vs_harness_same_coupling": vs_same,
        "vs_harness_default": vs_default,
        "harness_same_coupling": "CS plant, Jacobi coupling (plant one step behind), s_h held",
        "harness_default": f"{default.plant_interface.upper()} plant, Gauss-Seidel coupling, s_h "
                           f"{'ramp' if default.s_h_ramp else 'held'}",
    }
