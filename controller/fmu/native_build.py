"""Build RollingControllerNative.fmu: the roll controller in native C, FMI 2.0 or 3.0 Co-Simulation.

The controller's step is the C core ``controller/core/c/rolling_core.{h,c}`` with
the CasADi-generated numerics of ``controller/core/codegen.py``, glued to the
shared FMI wrapper by ``controller/fmu/RollingController/model.c``; this module
is its spec for the generic build :mod:`fmu_src.fmi.build`. No Python at run
time: the FMU runs in any FMI 2.0 importer.

Variables: ``controller/fmu/variables.py``, the one list both controller FMUs
use (same names, causalities, types, units, descriptions and defaults as the
pythonfmu ``RollingController.fmu``). Structural settings are fixed here, at
build time: ``n_horizon``, ``kmax`` and whether the input is bounded
(``u_max > 0``); the FMU refuses another value of these with fmi2Error naming
the built one. Everything else (weights, schedule, horizon, robot parameters)
is a parameter, read at fmi2ExitInitializationMode, where the NSLQC Riccati
equation is solved in C.
"""
from __future__ import annotations

import zipfile
from pathlib import Path

from fmu_src.fmi import build as fmi_build
from fmu_src.fmi.build import Unknown, Variable

MODEL_IDENTIFIER = "RollingControllerNative"
MODEL_DIR = Path(__file__).resolve().parent / "RollingController"
_KINDS = {"input": "input", "output": "discrete_output", "parameter": "parameter"}


# The C/GMRES update compiled into the FMU by default: "lean-fwc4" is the one
# variant that meets all of issue 11's targets in one run (controller/README.md,
# "The FMU's default"): 6.0x / 6.1x cheaper than exact at Fig. 13 / the
# defaults, IPOPT cost excess within 1.3x of exact's at all ten instants, closed
# loop within 0.03 %, disturbance recovery as exact's (with the warm guard).
# "lean-fdh" (the earlier default) is as fast but its plans are up to 2364x
# further from the optimum; "rti" (mode 2's update) is beyond the paper.
# --derivative exact builds the reference.
FMU_DERIVATIVE = "lean-fwc4"

# The identified model's table in the FMU (parameter model = 1): this file of
# resources/, read by model.c at initialisation (the format of
# fmu_src/multibody/identification.py's identified_model.csv).
IDENTIFIED_TABLE_NAME = "identified_model.csv"


def controller_spec(k: int = 5, n_horizon: int | None = None, kmax: int | None = None,
                    u_max: float | None = None, derivative: str | None = None) -> fmi_build.FmuSpec:
    """Spec of the native controller FMU for passive joint k.

    n_horizon, kmax: structure of the C/GMRES update (default: ControllerSettings').
    u_max: 0 = unbounded input (default), > 0 = bounded build with this default bound.
    derivative: the update (core.codegen.DERIVATIVES; default FMU_DERIVATIVE).
    """
    from controller.fmu.variables import controller_variables
    from controller.core.codegen import DERIVATIVES, write_controller_sources
    from controller.settings import RECOMMENDED_SAMPLING_PERIOD, ControllerSettings

    derivative = FMU_DERIVATIVE if derivative is None else str(derivative)
    if derivative not in DERIVATIVES:
        raise ValueError(f"derivative must be one of {DERIVATIVES}, got {derivative!r}")

    variables = list(controller_variables(k))
    defaults = {v.name: v.start for v in variables}
    n_horizon = int(defaults["n_horizon"] if n_horizon is None else n_horizon)
    kmax = int(defaults["kmax"] if kmax is None else kmax)
    u_max = float(defaults["u_max"] if u_max is None else u_max)
    if n_horizon < 1 or kmax < 1 or not u_max >= 0.0:
        raise ValueError(f"need n_horizon >= 1, kmax >= 1, u_max >= 0; got {n_horizon}, {kmax}, {u_max}")
    bounded = u_max > 0.0
    built = {"n_horizon": n_horizon, "kmax": kmax, "u_max": u_max}
    fmu_variables = tuple(
        Variable(v.name, _KINDS[v.causality], v.unit, v.description,
                 built.get(v.name, v.start) if v.causality != "output" else None, type=v.type)
        for v in variables)
    names = [v.name for v in fmu_variables]
    from fmu_src.model.snake_model import PARAMETERS
    first_robot = names.index(PARAMETERS[0].name)
    if names[first_robot:first_robot + len(PARAMETERS)] != [p.name for p in PARAMETERS]:
        raise RuntimeError("the robot parameters must be the last block of the controller variables, "
                           "in model PARAMETERS order (the core's p)")
    rebuild = ("python build_fmu.py --only native-controller --n-horizon N --kmax K --u-max U "
               "--derivative D builds another structure")
    defines = "\n".join([
        f"#define RCFMU_FIRST_ROBOT_PARAMETER {first_robot}",
        f"#define RCFMU_N_ROBOT_PARAMETERS {len(PARAMETERS)}",
        f"#define RCFMU_REBUILD_HINT {fmi_build.c_string(rebuild)}",
        f"#define RCFMU_N_HORIZON {n_horizon}",
        f"#define RCFMU_KMAX {kmax}",
        f"#define RCFMU_BOUNDED {int(bounded)}",
        f"#define RCFMU_IDENTIFIED_TABLE {fmi_build.c_string(IDENTIFIED_TABLE_NAME)}",
    ])
    outputs = [vr for vr, v in enumerate(fmu_variables) if v.kind == "discrete_output"]
    parameters = [vr for vr, v in enumerate(fmu_variables) if v.kind == "parameter"]

    def write_generated(sources: Path):
        # the C defaults (rc_settings_default; the FMU overwrites every parameter) of this structure
        defaults_of_build = ControllerSettings(n_horizon=n_horizon, kmax=kmax, u_max=u_max)
        files = write_controller_sources(sources, k=k, n_horizon=n_horizon, kmax=kmax, bounded=bounded,
                                         defaults=defaults_of_build, derivative=derivative)
        return [Path(f).name for f in files]

    # derivative "rti": mode 1 runs the real-time iteration (controller/nmpc/rti.py) instead of C/GMRES
    nmpc_method = ("real-time iteration (one Gauss-Newton SQP step per sample, beyond the paper)"
                   if derivative == "rti" else "C/GMRES")
    structure = (f"n_horizon = {n_horizon}, kmax = {kmax}, {'bounded (u_max > 0)' if bounded else 'unbounded'}, "
                 f"derivative = {derivative}")
    return fmi_build.FmuSpec(
        identifier=MODEL_IDENTIFIER,
        description=(f"Roll controllers of the passive-joint snake robot (k = {k}, Ariizumi et al.): "
                     f"nonstationary LQ (NSLQC) and NMPC by {nmpc_method}, in native C; built for {structure}. "
                     "doStep(t, h) reads the plant state measured at t and holds the command u over "
                     "[t, t + h]; the NMPC advances by the time elapsed since its previous step. "
                     "Parameters are read at initialisation."),
        variables=fmu_variables,
        model_dir=MODEL_DIR,
        interfaces=("CoSimulation",),
        write_generated=write_generated,
        config_defines=defines,
        # sampled outputs: set by fmi2DoStep, no direct feedthrough from the inputs
        outputs=tuple(Unknown(vr, ()) for vr in outputs),
        # in Initialization Mode they follow from the parameters (schedule, robot)
        initial_unknowns=tuple(Unknown(vr, tuple(parameters)) for vr in outputs),
        default_experiment=(float(defaults["t_start"]), float(defaults["t_end"]), RECOMMENDED_SAMPLING_PERIOD),
        generation_tool="snake-rolling-fmu controller/fmu/native_build.py",
    )


def identified_table_text(identified_table) -> str:
    """The CSV text of an identified table: identified_model.csv, or the .json beside
    which the identification writes it (fmu_src/multibody/identification.write_table).
    Only read here: the C core checks it (a bad table is refused at initialisation)."""
    path = Path(identified_table)
    if path.suffix == ".json":
        path = path.with_suffix(".csv")
    if not path.is_file():
        raise FileNotFoundError(f"identified table {path} not found (python -m fmu_src.multibody.identification "
                                "--out DIR writes DIR/identified_model.csv)")
    return path.read_text()


def add_identified_table(fmu_path, text: str) -> None:
    """Put the identified table's CSV text into the FMU's resources/ (IDENTIFIED_TABLE_NAME)."""
    with zipfile.ZipFile(fmu_path, "a", zipfile.ZIP_DEFLATED) as archive:
        if f"resources/{IDENTIFIED_TABLE_NAME}" in archive.namelist():
            raise ValueError(f"{fmu_path} already has resources/{IDENTIFIED_TABLE_NAME}")
        archive.writestr(f"resources/{IDENTIFIED_TABLE_NAME}", text)


def build_native_controller_fmu(out_dir: str | Path = "build", k: int = 5, n_horizon: int | None = None,
                                kmax: int | None = None, u_max: float | None = None,
                                derivative: str | None = None, fmi_version: int = 2,
                                identified_table=None) -> Path:
    """Build ``<out_dir>/RollingControllerNative.fmu`` (the FMI ``fmi_version`` edition:
    2.0, or 3.0 plain fixed-step Co-Simulation); returns its path.

    identified_table: the table of parameter model = 1 (identified_model.csv of
    fmu_src/multibody/identification.py, or its .json), shipped as
    resources/identified_model.csv; None: the FMU has none, and model = 1 is an
    error at initialisation naming the missing file."""
    text = None if identified_table is None else identified_table_text(identified_table)  # before the build
    fmu = fmi_build.build_fmu(controller_spec(k, n_horizon, kmax, u_max, derivative), out_dir,
                              fmi_version=fmi_version)
    if text is not None:
        add_identified_table(fmu, text)
    return fmu
