"""Both editions of the native FMUs side by side: builds and one small driver.

The FMI 2.0 and FMI 3.0 editions of SnakePassiveJoint and
RollingControllerNative come from the same model files and generated
numerics; the tests compare them through this driver, which calls an FMU of
either version by variable name through fmpy (FMU2Slave/FMU2Model,
FMU3Slave/FMU3Model) and records what it logs.
"""
from __future__ import annotations

import shutil
import zipfile
from pathlib import Path

import numpy as np
from fmpy import instantiate_fmu, read_model_description

PLANT_STATES = ("theta", "psi0", "dtheta", "dpsi0")


_BUILT: dict[tuple[str, int], Path] = {}


def build_editions(out: Path, which: str, versions=(2, 3)) -> dict[int, Path]:
    """``which`` = "plant" or "controller": {fmi_version: FMU path} built into out/fmi<v>/,
    once per test session (the native controller takes minutes; the first caller's out/ holds it)."""
    from controller.fmu.native_build import build_native_controller_fmu
    from fmu_src.plant.build import build_plant_fmu
    build = build_plant_fmu if which == "plant" else build_native_controller_fmu
    for v in versions:
        if (which, v) not in _BUILT:
            _BUILT[which, v] = Path(build(out / f"fmi{v}", k=5, fmi_version=v))
    return {v: _BUILT[which, v] for v in versions}


def unzip(fmu: Path, target: Path) -> Path:
    if not target.exists():
        with zipfile.ZipFile(fmu) as archive:
            archive.extractall(target)
    return target


class Edition:
    """One instance of an FMU of either FMI version, values by name."""

    def __init__(self, fmu: Path, unzipdir: Path, fmi_type: str = "CoSimulation", name: str = "edition"):
        self.md = read_model_description(str(fmu))
        self.version = int(self.md.fmiVersion[0])
        self.variables = {v.name: v for v in self.md.modelVariables}
        self.messages: list[tuple[int, str]] = []
        self.fmu = instantiate_fmu(str(unzipdir), self.md, fmi_type=fmi_type, logger=self._log)
        self.fmi_type = fmi_type

    def _log(self, *args):
        # FMI 2.0: (env, instance name, status, category, message); FMI 3.0: (env, status, category, message)
        status, message = (args[2], args[4]) if len(args) == 5 else (args[1], args[3])
        self.messages.append((int(status), message.decode() if isinstance(message, bytes) else str(message)))

    def log_text(self) -> str:
        return "\n".join(m for _, m in self.messages)

    def _typed(self, name):
        v = self.variables[name]
        return v.valueReference, v.type in ("Integer", "Int32")

    def set(self, **values):
        for name, value in values.items():
            vr, integer = self._typed(name)
            if self.version == 2:
                (self.fmu.setInteger if integer else self.fmu.setReal)([vr], [int(value) if integer else value])
            else:
                (self.fmu.setInt32 if integer else self.fmu.setFloat64)([vr], [int(value) if integer else value])

    def get(self, *names) -> list[float]:
        out = []
        for name in names:
            vr, integer = self._typed(name)
            if self.version == 2:
                out += (self.fmu.getInteger if integer else self.fmu.getReal)([vr])
            else:
                out += (self.fmu.getInt32 if integer else self.fmu.getFloat64)([vr])
        return out

    def initialize(self, start: float = 0.0, stop: float | None = None, **parameters):
        if self.version == 2:
            self.fmu.setupExperiment(startTime=start, stopTime=stop)
            self.fmu.enterInitializationMode()
        else:
            self.fmu.enterInitializationMode(startTime=start, stopTime=stop)
        self.set(**parameters)
        self.fmu.exitInitializationMode()

    def do_step(self, t: float, h: float):
        return self.fmu.doStep(t, h)

    def free(self):
        self.fmu.terminate()
        self.fmu.freeInstance()


def closed_loop(plant_fmu: Path, controller_fmu: Path, work: Path, params: dict, dt: float, t_end: float,
                plant_parameters: dict | None = None) -> np.ndarray:
    """Sampled closed loop at dt: the controller steps from the plant's state at t,
    its command u and gait s_h are then held on the plant over [t, t + dt].
    Returns rows (t, theta, psi0, dtheta, dpsi0, u)."""
    plant = Edition(plant_fmu, unzip(plant_fmu, work / f"plant{plant_fmu.parent.name}"), name="plant")
    controller = Edition(controller_fmu, unzip(controller_fmu, work / f"controller{controller_fmu.parent.name}"),
                         name="controller")
    s_h0 = controller.variables["s_h_start"].start
    plant.initialize(0.0, None, **(plant_parameters or {}))
    controller.initialize(0.0, None, **params)
    n = int(round(t_end / dt))
    rows = np.zeros((n + 1, 6))
    for k in range(n + 1):
        t = k * dt
        x = plant.get(*PLANT_STATES)
        controller.set(**dict(zip(PLANT_STATES, x)))
        u = controller.get("u")[0] if k == 0 else rows[k - 1, 5]
        rows[k, :5] = (t, *x)
        if k == n:
            rows[k, 5] = u
            break
        controller.do_step(t, dt)
        u, s_h = controller.get("u", "s_h")
        rows[k, 5] = u
        plant.set(u=u, s_h=s_h if np.isfinite(s_h) else s_h0)
        plant.do_step(t, dt)
    plant.free()
    controller.free()
    return rows


def exported_fmi3_functions() -> set[str]:
    """Every function fmi3Functions.h declares (the FMI 3.0 API an importer may look up)."""
    import re

    import fmpy
    header = (Path(fmpy.__file__).parent / "c-code" / "fmi3Functions.h").read_text()
    return set(re.findall(r"FMI3_Export\s+\w+TYPE\s+(fmi3\w+);", header))


def fmusim_path() -> Path | None:
    """The Reference-FMUs fmusim, copied where it may be made executable (None if absent)."""
    source = Path("/work/shared/tools/bin/fmusim")
    found = shutil.which("fmusim")
    return Path(found) if found else (source if source.is_file() else None)
