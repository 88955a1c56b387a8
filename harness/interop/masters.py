"""Our closed loop in co-simulation masters nobody here wrote.

* libcosim, the Open Simulation Platform's C++ library, through pip
  ``libcosimpy`` (:func:`run_libcosim`);
* Ecos through pip ``ecospy``: its Python API with the scenario as a named
  parameter set (:func:`run_ecos`), its SSP import of
  ``SnakeRollingSystem.ssp`` with the parameter set ``scenario`` named in
  ``init`` (:func:`run_ecos_ssp`), and the ``ecos`` command-line program that
  ships in the same wheel, a C++ host run as a subprocess
  (:func:`run_ecos_cli`; it must exit 0).

Ecos imports FMI 2.0 and 3.0 Co-Simulation FMUs, in any mix; libcosim only
FMI 1.0/2.0, so :func:`run_libcosim` refuses FMI 3.0 ones.

Both masters use a fixed-step Jacobi scheme: at each communication point t_n
every FMU steps over [t_n, t_n+1] from the values exchanged at t_n, so the
plant applies the command the controller computed at t_n-1 (its initial
outputs on the first interval).  Before stepping they initialise the FMUs and
propagate the connections in Initialization Mode (the plant's s_h comes from
the controller's s_h read there), then exit initialisation and exchange the
values once more.  ``harness.master.cosim`` with ``coupling="jacobi"`` and a
Co-Simulation plant makes the same FMI calls with the same values, which is
what :func:`compare_with_harness` checks.

Every runner returns an :class:`InteropRun` whose row k (k = 1 ... N) holds
the time t_k, the plant's state at t_k and the controller's ``u`` and ``s_h``
as the master holds them after its step k (computed by the controller's
doStep at t_k-1): harness rows k for the state, k-1 for the command.

``python -m harness.interop.masters TOOL ...`` runs one of them in its own process
(the tests do, so that a master aborting the process is one failed test):
it writes ``interop.csv`` and prints one JSON line.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import time as wallclock
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from harness.master.fmu_instance import FLOAT_TYPES, INTEGER_TYPES
from harness.master.interface import STATE_NAMES, FmuInterface, InterfaceError, read_fmu

TOOLS = ("libcosim", "ecos", "ecos-ssp", "ecos-cli")
COLUMNS = ("time", *STATE_NAMES, "u", "s_h")


class InteropError(Exception):
    """A third-party master refused or failed the run (one line)."""


@dataclass
class InteropRun:
    tool: str
    data: np.ndarray                 # structured array, COLUMNS, rows k = 1 ... N
    wall_s: float                    # the master's run, loading and initialisation included
    details: dict = field(default_factory=dict)


def _n_steps(dt: float, t_end: float) -> int:
    n = int(round(t_end / dt))
    if not (dt > 0 and n >= 1 and math.isclose(n * dt, t_end, rel_tol=1e-9)):
        raise InterfaceError(f"the third-party masters need a whole number of steps: t_end {t_end:g} s "
                             f"is not a multiple of dt {dt:g} s")
    return n


def _empty(n: int, dt: float) -> np.ndarray:
    data = np.zeros(n, dtype=[(c, np.float64) for c in COLUMNS])
    data["time"] = dt * np.arange(1, n + 1)
    return data


def _typed_parameters(fmu: FmuInterface, params: dict[str, float]) -> dict[str, bool | int | float]:
    """Parameter values as the FMU declares them, FMI 2.0 or 3.0 (Integer/Int32 settings must reach
    set(Integer|Int32), Boolean ones set(Boolean): the masters pick the call by the Python type)."""
    typed = {}
    for name, value in params.items():
        var_type = fmu.variables[name].type
        if var_type in INTEGER_TYPES:
            if float(value) != int(value):
                raise InterfaceError(f"{name} is an {var_type} parameter; got {value:g}")
            typed[name] = int(value)
        elif var_type == "Boolean":
            if float(value) not in (0.0, 1.0):
                raise InterfaceError(f"{name} is a Boolean parameter (0 or 1); got {value:g}")
            typed[name] = bool(value)
        elif var_type in FLOAT_TYPES:
            typed[name] = float(value)
        else:
            raise InterfaceError(f"{name} has type {var_type}, which the interop runs cannot set")
    return typed


def _routed(plant: FmuInterface, controller: FmuInterface, params: dict[str, float]):
    from harness.master.cosim import route_parameters
    to_plant, to_controller = route_parameters(params, plant, controller)
    return _typed_parameters(plant, to_plant), _typed_parameters(controller, to_controller)


def _connections(plant: FmuInterface, controller: FmuInterface):
    """(source FMU, source name, sink FMU, sink name) of INTERFACES.md, by the FMUs' own names."""
    links = [(controller, controller.fmu_name(n), plant, plant.fmu_name(n)) for n in ("u", "s_h")]
    links += [(plant, plant.fmu_name(n), controller, controller.fmu_name(n)) for n in STATE_NAMES]
    return links


def is_pythonfmu(fmu: FmuInterface) -> bool:
    return (fmu.description.generationTool or "").startswith("PythonFMU")


# -- libcosim -----------------------------------------------------------------
def run_libcosim(plant: FmuInterface, controller: FmuInterface, params: dict[str, float],
                 dt: float, t_end: float) -> InteropRun:
    """libcosim's fixed-step algorithm (Jacobi), both FMUs as local slaves, the scenario as
    initial values; results from its time-series observer."""
    from libcosimpy.CosimEnums import CosimVariableType
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    n = _n_steps(dt, t_end)
    newer = [f"{f.role} {f.path.name}" for f in (plant, controller) if not f.fmi_version.startswith(("1.", "2."))]
    if newer:
        # libcosim loads FMUs through FMI Library's FMI 1.0/2.0 API; handed an FMI 3.0 FMU,
        # libcosimpy 0.0.6 ends the process with a segmentation fault (measured)
        verb = "is" if len(newer) == 1 else "are"
        raise InteropError(f"libcosim runs FMI 1.0 and 2.0 FMUs only; {' and '.join(newer)} {verb} FMI 3.0 "
                           f"(use ecos, ecos-ssp or ecos-cli)")
    step_ns = int(round(dt * 1e9))
    plant_params, controller_params = _routed(plant, controller, params)
    log_output_level(CosimLogLevel.WARNING)
    tic = wallclock.perf_counter()
    execution = CosimExecution.from_step_size(step_ns)
    index = {}
    for fmu in (plant, controller):
        index[fmu.role] = execution.add_local_slave(CosimLocalSlave(fmu_path=str(fmu.path.resolve()),
                                                                    instance_name=fmu.role))
        if index[fmu.role] < 0:
            raise InteropError(f"libcosim could not load the {fmu.role} FMU {fmu.path.name}")
    for source, out_name, sink, in_name in _connections(plant, controller):
        if execution.connect_real_variables(index[source.role], source.variables[out_name].valueReference,
                                            index[sink.role], sink.variables[in_name].valueReference) < 0:
            raise InteropError(f"libcosim refused the connection {source.role}.{out_name} -> {sink.role}.{in_name}")
    for fmu, values in ((plant, plant_params), (controller, controller_params)):
        for name, value in values.items():
            vr = fmu.variables[name].valueReference
            ok = (execution.boolean_initial_value(index[fmu.role], vr, value) if isinstance(value, bool)
                  else execution.integer_initial_value(index[fmu.role], vr, value) if isinstance(value, int)
                  else execution.real_initial_value(index[fmu.role], vr, value))
            if not ok:
                raise InteropError(f"libcosim refused the initial value {fmu.role}.{name} = {value}")
    observer = CosimObserver.create_time_series(buffer_size=n + 10)
    execution.add_observer(observer)
    recorded = [(plant, plant.fmu_name(s), s) for s in STATE_NAMES] + \
               [(controller, controller.fmu_name(c), c) for c in ("u", "s_h")]
    for fmu, fmu_name, _ in recorded:
        observer.start_time_series(index[fmu.role], fmu.variables[fmu_name].valueReference, CosimVariableType.REAL)
    # step() rather than simulate_until(): an exact number of steps.  An FMU
    # error inside libcosim ends the process ("terminate called after throwing
    # an instance of 'cosim::error'"), so this runs in a subprocess in the tests.
    if not execution.step(n):
        raise InteropError(f"libcosim stopped before t_end: {execution.status()}")
    wall = wallclock.perf_counter() - tic
    data = _empty(n, dt)
    for fmu, fmu_name, column in recorded:
        # from step 1: libcosimpy 0.0.6 drops as many samples as it finds step
        # numbers equal to 0 in its buffer, so a request from step 0 loses one
        times, steps, values = observer.time_series_real_samples(
            index[fmu.role], fmu.variables[fmu_name].valueReference, from_step=1, sample_count=n)
        if len(values) != n or list(steps) != list(range(1, n + 1)):
            raise InteropError(f"libcosim recorded {len(values)} samples of {fmu.role}.{fmu_name}, expected {n}")
        data[column] = values
    return InteropRun("libcosim", data, wall, {"step_ns": step_ns})


# -- Ecos -----------------------------------------------------------------------
def _ecos_run(simulation, n: int, dt: float, parameter_set: str | None, plant_name: dict, controller_name: dict,
              tool: str, tic: float) -> InteropRun:
    """Initialise an EcosSimulation with the named parameter set, step it n times, record each step."""
    from ecospy import EcosLib, SimulationListener

    data = _empty(n, dt)
    identifiers = [(f"plant::{plant_name[s]}", s) for s in STATE_NAMES] + \
                  [(f"controller::{controller_name[c]}", c) for c in ("u", "s_h")]
    rows = []

    class Recorder(SimulationListener):
        def post(self, info):
            rows.append([simulation.get_real(identifier) for identifier, _ in identifiers])

    simulation.add_listener("interop_recorder", Recorder())
    if not simulation.init(parameter_set=parameter_set):
        raise InteropError(f"Ecos could not initialise the system: {EcosLib.get_last_error()}")
    # step(n), not step_until(t_end): Ecos accumulates t += dt, and 10000 steps of
    # 1 ms end at 9.999999999999897 s, where step_until(10) would take one more
    simulation.step(n)
    simulation.terminate()
    wall = wallclock.perf_counter() - tic
    if len(rows) != n:
        raise InteropError(f"Ecos recorded {len(rows)} steps, expected {n}")
    values = np.array(rows)
    for j, (_, column) in enumerate(identifiers):
        data[column] = values[:, j]
    return InteropRun(tool, data, wall, {"parameter_set": parameter_set})


def run_ecos(plant: FmuInterface, controller: FmuInterface, params: dict[str, float],
             dt: float, t_end: float, parameter_set: str = "scenario") -> InteropRun:
    """ecospy's Python API: a simulation structure with both FMUs, the six connections and
    the scenario as a parameter set named in init()."""
    from ecospy import EcosSimulation, EcosSimulationStructure

    n = _n_steps(dt, t_end)
    plant_params, controller_params = _routed(plant, controller, params)
    tic = wallclock.perf_counter()
    structure = EcosSimulationStructure()
    for fmu in (plant, controller):
        structure.add_model(fmu.role, fmu.path.resolve())
    for source, out_name, sink, in_name in _connections(plant, controller):
        structure.make_real_connection(f"{source.role}::{out_name}", f"{sink.role}::{in_name}")
    values = {f"plant::{k}": v for k, v in plant_params.items()}
    values.update({f"controller::{k}": v for k, v in controller_params.items()})
    if values:
        structure.add_parameter_set(parameter_set, values)
    with EcosSimulation(structure=structure, step_size=dt) as simulation:
        return _ecos_run(simulation, n, dt, parameter_set if values else None, _names(plant), _names(controller),
                         "ecos", tic)


def _names(fmu: FmuInterface) -> dict[str, str]:
    return {n: fmu.fmu_name(n) for n in (*STATE_NAMES, "u", "s_h")}


def write_scenario_ssp(out_dir: Path, plant: FmuInterface, controller: FmuInterface, params: dict[str, float],
                       dt: float, t_end: float) -> Path:
    """SnakeRollingSystem.ssp of harness.interop.ssp, the scenario as its parameter set ``scenario``."""
    from harness.master.cosim import route_parameters
    from harness.interop.ssp import write_ssp
    plant_params, controller_params = route_parameters(params, plant, controller)
    return write_ssp(Path(out_dir), plant, controller, plant_params, controller_params, t_end, dt)


def run_ecos_ssp(plant: FmuInterface, controller: FmuInterface, params: dict[str, float],
                 dt: float, t_end: float, work_dir: Path) -> InteropRun:
    """ecospy's SSP import of SnakeRollingSystem.ssp, its parameter set ``scenario`` named in init()."""
    from ecospy import EcosSimulation
    from harness.interop.ssp import SCENARIO_SET

    n = _n_steps(dt, t_end)
    ssp = write_scenario_ssp(work_dir, plant, controller, params, dt, t_end)
    tic = wallclock.perf_counter()
    with EcosSimulation(ssp_path=str(ssp), step_size=dt) as simulation:
        run = _ecos_run(simulation, n, dt, SCENARIO_SET, _names(plant), _names(controller), "ecos-ssp", tic)
    run.details["ssp"] = str(ssp)
    return run


def ecos_executable(work_dir: Path) -> Path:
    """The ``ecos`` program of the ecospy wheel, as an executable copy in work_dir.

    pip installs the wheel's binaries/ecos without its execute bit (ecospy only
    loads libecosc.so from that folder), so it is copied rather than changed in
    the environment.
    """
    import ecospy
    shipped = Path(ecospy.__file__).parent / "binaries" / "ecos"
    if not shipped.is_file():
        raise InteropError(f"no ecos program in the ecospy package ({shipped})")
    target = Path(work_dir) / "ecos"
    shutil.copy2(shipped, target)
    target.chmod(0o755)
    return target


def python_host_environment() -> dict[str, str]:
    """What a C/C++ host needs to run a pythonfmu FMU: libpython preloaded, and this
    interpreter's home and packages (pythonfmu's documented requirement)."""
    libdir = sysconfig.get_config_var("LIBDIR")
    library = sysconfig.get_config_var("LDLIBRARY") or f"libpython{sysconfig.get_python_version()}.so"
    env = {"LD_PRELOAD": str(Path(libdir) / library), "PYTHONHOME": sys.base_prefix,
           "PYTHONPATH": os.pathsep.join(p for p in sys.path if p and Path(p).is_dir())}
    return env


def read_ecos_csv(path: Path, n: int, dt: float, plant_name: dict, controller_name: dict) -> np.ndarray:
    """The ecos program's result CSV (``iterations, time, instance::name[REAL], ...``), rows 1 ... n.

    It prints values with std::to_string, six decimals: a resolution of 1e-6
    (rounding error up to 5e-7) in theta, u and s_h.
    """
    with open(path) as fh:
        header = [h.strip() for h in fh.readline().split(",")]
        values = np.loadtxt(fh, delimiter=",", ndmin=2)
    column_of = {name: j for j, name in enumerate(header)}
    iterations = values[:, column_of["iterations"]].astype(int)
    rows = {int(k): i for i, k in enumerate(iterations)}
    missing = [k for k in range(1, n + 1) if k not in rows]
    if missing:
        raise InteropError(f"ecos CSV {path.name} lacks {len(missing)} of the steps 1 ... {n}")
    picked = values[[rows[k] for k in range(1, n + 1)]]
    data = _empty(n, dt)
    for column in (*STATE_NAMES, "u", "s_h"):
        key = (f"plant::{plant_name[column]}[REAL]" if column in STATE_NAMES
               else f"controller::{controller_name[column]}[REAL]")
        if key not in column_of:
            raise InteropError(f"ecos CSV {path.name} has no column {key}")
        data[column] = picked[:, column_of[key]]
    return data


def run_ecos_cli(plant: FmuInterface, controller: FmuInterface, params: dict[str, float],
                 dt: float, t_end: float, work_dir: Path, timeout: float = 300) -> InteropRun:
    """``ecos simulate --path SnakeRollingSystem.ssp --parameterSet scenario``, a C++ host in
    its own process; it must exit 0.  A pythonfmu FMU gets libpython preloaded."""
    from harness.interop.ssp import SCENARIO_SET

    n = _n_steps(dt, t_end)
    work_dir = Path(work_dir)
    ssp = write_scenario_ssp(work_dir, plant, controller, params, dt, t_end)
    program = ecos_executable(work_dir)
    env = dict(os.environ)
    python_needed = any(is_pythonfmu(f) for f in (plant, controller))
    if python_needed:
        env.update(python_host_environment())
    command = [str(program), "simulate", "--path", str(ssp), "--stepSize", repr(dt), "--stopTime", repr(t_end),
               "--parameterSet", SCENARIO_SET, "--logLevel", "warn"]
    tic = wallclock.perf_counter()
    done = subprocess.run(command, cwd=work_dir, env=env, capture_output=True, text=True, timeout=timeout)
    wall = wallclock.perf_counter() - tic
    csv_path = work_dir / f"{ssp.stem}.csv"
    details = {"returncode": done.returncode, "command": " ".join(command[1:]), "python_preloaded": python_needed,
               "stderr_tail": done.stderr.strip().splitlines()[-3:], "csv": str(csv_path)}
    if done.returncode != 0:
        tail = "; ".join(details["stderr_tail"]) or "no message"
        raise InteropError(f"ecos exited with status {done.returncode} ({tail}); "
                           f"CSV {'written' if csv_path.is_file() else 'not written'}")
    if not csv_path.is_file():
        raise InteropError(f"ecos exited 0 but wrote no {csv_path.name}")
    data = read_ecos_csv(csv_path, n, dt, _names(plant), _names(controller))
    return InteropRun("ecos-cli", data, wall, details)


def run_tool(tool: str, plant: FmuInterface, controller: FmuInterface, params: dict[str, float],
             dt: float, t_end: float, work_dir: Path) -> InteropRun:
    if tool == "libcosim":
        return run_libcosim(plant, controller, params, dt, t_end)
    if tool == "ecos":
        return run_ecos(plant, controller, params, dt, t_end)
    if tool == "ecos-ssp":
        return run_ecos_ssp(plant, controller, params, dt, t_end, work_dir)
    if tool == "ecos-cli":
        return run_ecos_cli(plant, controller, params, dt, t_end, work_dir)
    raise InterfaceError(f"unknown tool {tool!r}; one of {', '.join(TOOLS)}")


# -- comparison with the harness -------------------------------------------------
def harness_jacobi(plant: FmuInterface, controller: FmuInterface, params: dict[str, float], dt: float,
                   t_end: float):
    """The fmpy harness with the masters' coupling: CS plant, Jacobi, s_h held."""
    from harness.master.cosim import RunConfig, run_cosimulation
    return run_cosimulation(plant, controller, RunConfig(dt=dt, t_end=t_end, params=dict(params),
                                                         plant_interface="cs", coupling="jacobi",
                                                         s_h_hold="zoh", label="harness jacobi"))


def compare_with_harness(run_data: np.ndarray, harness_data: np.ndarray) -> dict:
    """Largest differences: state at t_k against harness row k, command against row k-1."""
    n = len(run_data)
    if len(harness_data) != n + 1:
        raise ValueError(f"harness run has {len(harness_data)} rows, expected {n + 1}")
    diff = {f"max_abs_diff_{s}": float(np.max(np.abs(run_data[s] - harness_data[s][1:]))) for s in STATE_NAMES}
    for c in ("u", "s_h"):
        diff[f"max_abs_diff_{c}"] = float(np.max(np.abs(run_data[c] - harness_data[c][:-1])))
    diff["max_abs_theta_rad"] = float(np.max(np.abs(run_data["theta"])))
    diff["steps_compared"] = n
    return diff


# -- python -m harness.interop.masters ----------------------------------------------------
def main(argv=None) -> int:
    from harness.cli import parse_params
    from harness.master.interface import DEFAULT_PLANT_FMU, default_controller_fmu
    from harness.master.results import write_csv

    parser = argparse.ArgumentParser(prog="python -m harness.interop.masters",
                                     description="one closed loop of a plant and a controller FMU in a "
                                                 "third-party master; writes interop.csv, prints one JSON line")
    parser.add_argument("tool", choices=TOOLS)
    parser.add_argument("--plant", type=Path, default=DEFAULT_PLANT_FMU)
    parser.add_argument("--controller", type=Path, default=None,
                        help="controller FMU (default: the native one when built, else the pythonfmu one)")
    parser.add_argument("--dt", type=float, default=1e-3)
    parser.add_argument("--t-end", type=float, default=10.0)
    parser.add_argument("--param", action="extend", nargs="+", metavar="NAME=VALUE", default=[])
    parser.add_argument("--out", type=Path, required=True, help="folder for interop.csv (and the SSP, the ecos CSV)")
    parser.add_argument("--compare", action="store_true",
                        help="also run the fmpy harness with the same (Jacobi) coupling and print the differences")
    args = parser.parse_args(argv)
    try:
        params = parse_params(args.param)
        plant = read_fmu(args.plant, "plant")
        controller = read_fmu(args.controller or default_controller_fmu(), "controller")
        args.out.mkdir(parents=True, exist_ok=True)
        run = run_tool(args.tool, plant, controller, params, args.dt, args.t_end, args.out)
        write_csv(args.out / "interop.csv", run.data)
        summary = {"tool": run.tool, "wall_s": run.wall_s, "steps": int(len(run.data)),
                   "plant": str(plant.path), "controller": str(controller.path), "params": params,
                   "max_abs_theta_rad": float(np.max(np.abs(run.data["theta"]))), **run.details}
        if args.compare:
            reference = harness_jacobi(plant, controller, params, args.dt, args.t_end)
            summary["vs_harness_jacobi"] = compare_with_harness(run.data, reference.data)
    except Exception as exc:  # one readable line, whatever the master raised
        text = "; ".join(line.strip() for line in str(exc).splitlines() if line.strip()) or type(exc).__name__
        print(f"error: {text}", file=sys.stderr)
        return 2
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
