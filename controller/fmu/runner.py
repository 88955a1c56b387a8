"""Drive ``RollingController.fmu`` through fmpy, by variable name.

Used by the tests and the overhead benchmark; the harness has its own master
for plant + controller co-simulation.
"""
from __future__ import annotations

import shutil
from pathlib import Path

from fmpy import calloc, extract, free, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import (FMU2Slave, fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)

STATE_INPUTS = ("theta", "psi0", "dtheta", "dpsi0")
OUTPUT_NAMES = ("u", "s_h", "psi0_ref", "solve_time", "residual")
STATUS_NAMES = ("OK", "WARNING", "DISCARD", "ERROR", "FATAL", "PENDING")


class ControllerFmu:
    """One instance of the controller FMU, extracted into its own folder.

    ``messages`` collects (status name, text) of everything the FMU logs,
    ``records`` the same with the category: (status name, category, text).
    """

    def __init__(self, fmu_path, instance_name: str = "controller", unzip_dir=None):
        self.fmu_path = Path(fmu_path)
        self.description = read_model_description(str(self.fmu_path))
        self.variables = {v.name: v for v in self.description.modelVariables}
        self._owns_unzip_dir = unzip_dir is None
        self.unzip_dir = extract(str(self.fmu_path)) if unzip_dir is None else str(unzip_dir)
        self.messages: list[tuple[str, str]] = []
        self.records: list[tuple[str, str, str]] = []
        # kept on self: the C side holds pointers to these for the instance's life
        self._callbacks = fmi2CallbackFunctions()
        self._callbacks.logger = fmi2CallbackLoggerTYPE(self._on_log)
        self._callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        self._callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        # No fmpy.logging.addLoggerProxy: it keeps one target for the whole
        # process (every instance's messages would reach the last one), and
        # pythonfmu passes finished text, not printf formats.
        self.slave = FMU2Slave(guid=self.description.guid, unzipDirectory=self.unzip_dir,
                               modelIdentifier=self.description.coSimulation.modelIdentifier,
                               instanceName=instance_name)
        try:
            self.slave.instantiate(callbacks=self._callbacks, loggingOn=True)
        except Exception as exc:  # fmpy says only "Failed to instantiate model"
            raise RuntimeError(f"{exc}: {self.log_text()}") from None
        self._output_refs = [self.variables[n].valueReference for n in OUTPUT_NAMES]
        self._input_refs = [self.variables[n].valueReference for n in STATE_INPUTS]

    def _on_log(self, env, instance_name, status, category, message):
        text = message.decode("utf-8", "replace") if message else ""
        name = STATUS_NAMES[status] if 0 <= status < len(STATUS_NAMES) else str(status)
        self.messages.append((name, text))
        self.records.append((name, category.decode("utf-8", "replace") if category else "", text))

    def log_text(self) -> str:
        return "\n".join(f"[{status}] {text}" for status, text in self.messages)

    # -- life cycle ----------------------------------------------------------
    def set_parameters(self, values: dict) -> None:
        for name, value in values.items():
            var = self.variables[name]
            if var.type == "Integer":
                if float(value) != int(value):
                    raise ValueError(f"{name} is an Integer parameter, got {value!r}")
                self.slave.setInteger([var.valueReference], [int(value)])
            else:
                self.slave.setReal([var.valueReference], [float(value)])

    def initialize(self, start_time: float, x0, parameters: dict | None = None,
                   stop_time: float | None = None) -> None:
        self.slave.setupExperiment(startTime=start_time, stopTime=stop_time)
        self.slave.enterInitializationMode()
        self.set_parameters(parameters or {})
        self.set_state_inputs(x0)
        self.slave.exitInitializationMode()

    def set_state_inputs(self, x) -> None:
        self.slave.setReal(self._input_refs, [float(v) for v in x])

    def outputs(self) -> dict:
        return dict(zip(OUTPUT_NAMES, self.slave.getReal(self._output_refs)))

    def step(self, t: float, dt: float, x) -> dict:
        """Sample x at t, step to t + dt, return the outputs (the command for [t, t + dt])."""
        self.step_status(t, dt, x)
        return self.outputs()

    def step_status(self, t: float, dt: float, x) -> int:
        """Sample x at t, fmi2DoStep(t, dt); its status (0 OK, 1 Warning; fmpy raises
        FMICallException from Discard on)."""
        self.set_state_inputs(x)
        return int(self.slave.fmi2DoStep(self.slave.component, t, dt, 1))

    def close(self) -> None:
        if self.slave is not None:
            try:
                self.slave.terminate()
            except FMICallException:
                pass
            self.slave.freeInstance()
            self.slave = None
        if self._owns_unzip_dir:
            shutil.rmtree(self.unzip_dir, ignore_errors=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
