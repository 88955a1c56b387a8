"""The controller FMUs' variables: one list for both builds.

``RollingController.fmu`` (pythonfmu) and the native C controller FMU expose
the same variables with the same names, causalities, types, units,
descriptions and defaults (shared/spec/INTERFACES.md plus ``terminal_weight``).
Both builds read them from here: the pythonfmu build writes the list into the
FMU's manifest (the slave may not import this project), the native build
writes its config header and modelDescription.xml from it.

Build-time module: it imports the model (robot parameter table) and the
controller's settings (defaults), which the run-time slave never does.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

__all__ = ["ControllerVariable", "INPUTS", "OUTPUTS", "SETTINGS", "INTEGER_NAMES",
           "controller_variables", "as_manifest"]


@dataclass(frozen=True)
class ControllerVariable:
    name: str
    causality: str          # "input", "output" or "parameter"
    type: str               # "Real" or "Integer"
    unit: str               # FMI unit name ("" = none); see fmu_src/model/units.py
    description: str
    start: float | int      # start value (inputs, parameters); outputs start at it too


INPUTS = (  # name, unit, description
    ("theta", "rad", "measured passive joint deviation theta"),
    ("psi0", "rad", "measured roll angle psi0"),
    ("dtheta", "rad/s", "measured passive joint rate d(theta)/dt"),
    ("dpsi0", "rad/s", "measured roll rate d(psi0)/dt"),
)
OUTPUTS = (  # name, type, unit, description; discrete, initial = calculated
    ("u", "Real", "rad/s2", "roll acceleration command d2(psi0)/dt2, held over the communication step"),
    ("s_h", "Real", "m", "gait schedule s_h(t) at the sampling instant, to drive the plant"),
    ("psi0_ref", "Real", "rad", "equilibrium roll angle psi0_d(s_h(t)) used by the controller"),
    ("solve_time", "Real", "s", "CPU time the controller spent in the last step"),
    ("residual", "Real", "", "NMPC optimality residual norm |F| after the last update (0 for NSLQC)"),
    ("fallbacks", "Integer", "", "number of steps so far where the NMPC result was rejected "
                                 "and the NSLQC law used"),
    # beyond INTERFACES.md: the declared loss of control (controller/rolling.py, LOSS_ANGLE)
    ("control_lost", "Integer", "", "1 once control is declared lost (|theta + 0.1 s * dtheta| or |theta| "
                                    "reached pi/2, the head-fall angle; fmi2Warning at that step), latched "
                                    "until fmi2Reset; 0 otherwise"),
)
SETTINGS = {  # name -> (unit, description); defaults are ControllerSettings' (schedule resolved for k)
    "mode": ("", "controller: 0 = nonstationary LQ (NSLQC), 1 = NMPC by C/GMRES"),
    "q_theta": ("", "state weight on the theta error"),
    "q_psi0": ("", "state weight on the psi0 - psi0_d error"),
    "q_dtheta": ("", "state weight on d(theta)/dt"),
    "q_dpsi0": ("", "state weight on d(psi0)/dt"),
    "r": ("", "input weight on u"),
    "t_start": ("s", "start time of the linear gait schedule"),
    "t_end": ("s", "end time of the linear gait schedule"),
    "s_h_start": ("m", "head position parameter s_h at t_start (default k*l0)"),
    "s_h_end": ("m", "head position parameter s_h at t_end (default 2*pi*r_c of the default gait)"),
    "horizon": ("s", "NMPC final horizon length T_f"),
    "alpha": ("1/s", "NMPC horizon growth rate: T(t) = T_f*(1 - exp(-alpha*(t - t_start)))"),
    "n_horizon": ("", "NMPC number of horizon steps N"),
    "zeta": ("1/s", "C/GMRES continuation stabilisation rate"),
    "kmax": ("", "C/GMRES number of GMRES iterations per update"),
    "u_max": ("rad/s2", "NMPC input bound |u| <= u_max, 0 = unbounded"),
    # beyond INTERFACES.md: the paper's NMPC has no terminal cost (0); 1 (default) recovers twice as far
    "terminal_weight": ("", "NMPC terminal cost weight on the LQ cost-to-go, faded as the horizon "
                            "grows; 1 (default) = recovers from the largest disturbances, 0 = the paper's "
                            "formulation (eq. 33, no terminal cost)"),
    # beyond INTERFACES.md (last of the settings: the earlier value references stay)
    "model": ("", "model of the NSLQC law: 0 = the paper's simplified model, 1 = the model identified from "
                  "the multibody robot (the table resources/identified_model.csv; NSLQC only: mode = 1 with "
                  "model = 1 is an error at initialization)"),
}
INTEGER_NAMES = frozenset({"mode", "model", "n_horizon", "kmax", "fallbacks", "control_lost"})


def controller_variables(k: int = 5) -> tuple[ControllerVariable, ...]:
    """Every variable of a controller FMU for passive joint k, in
    value-reference order: inputs, outputs, settings, robot parameters."""
    from fmu_src.model.snake_model import PARAMETERS
    from controller.settings import ControllerSettings
    from fmu_src.model.snake_model import SnakeModel
    from controller.model_functions import ModelFunctions

    settings = ControllerSettings().resolved(ModelFunctions.from_model(SnakeModel(k=k)).s_h_range_values)
    out = [ControllerVariable(name, "input", "Real", unit, description, 0.0)
           for name, unit, description in INPUTS]
    out += [ControllerVariable(name, "output", type_, unit, description, 0 if type_ == "Integer" else 0.0)
            for name, type_, unit, description in OUTPUTS]
    for name, (unit, description) in SETTINGS.items():
        value = getattr(settings, name)
        type_ = "Integer" if name in INTEGER_NAMES else "Real"
        out.append(ControllerVariable(name, "parameter", type_, unit, description,
                                      int(value) if type_ == "Integer" else float(value)))
    out += [ControllerVariable(p.name, "parameter", "Real", p.unit, p.description, float(p.default))
            for p in PARAMETERS]
    return tuple(out)


def as_manifest(variables) -> list[dict]:
    """Plain data for the pythonfmu FMU's manifest."""
    return [asdict(v) for v in variables]
