"""Drive ``RollingController.fmu`` through fmpy, by variable name.

Used by the tests and the overhead benchmark; the closed loop of a plant and a
controller is ``harness.simulate_closed_loop``.
"""
from __future__ import annotations

from harness.master.fmu_instance import FmuInstance

STATE_INPUTS = ("theta", "psi0", "dtheta", "dpsi0")
OUTPUT_NAMES = ("u", "s_h", "psi0_ref", "solve_time", "residual")


class ControllerFmu:
    """One instance of the controller FMU (FMI 2.0 or 3.0), extracted into its own folder.

    A thin layer over the project's FMU driver (``harness.master.fmu_instance``);
    ``driver`` is that instance, ``slave`` its fmpy object.  ``messages``
    holds (status name, text) of everything the FMU logs, ``records`` the same
    with the category: (status name, category, text); names upper case
    ("OK", "WARNING", "DISCARD", "ERROR", "FATAL").  Failed calls raise
    ``harness.master.fmu_instance.FmuCallError``, an fmpy ``FMICallException``.
    """

    def __init__(self, fmu_path, instance_name: str = "controller", unzip_dir=None, fmi_call_logger=None):
        self.driver = FmuInstance(fmu_path, "cs", "controller", instance_name, unzipdir=unzip_dir,
                                  fmi_call_logger=fmi_call_logger)
        self.fmu_path = self.driver.path
        self.description = self.driver.description
        self.variables = self.driver.variables
        self.unzip_dir = self.driver.unzipdir
        self.slave = self.driver.fmu
        self.driver.instantiate(logging_on=True)
        self._output_refs = [self.variables[n].valueReference for n in OUTPUT_NAMES]
        self._input_refs = [self.variables[n].valueReference for n in STATE_INPUTS]

    @property
    def records(self) -> list[tuple[str, str, str]]:
        return [(r.status_name.upper(), r.category, r.text) for r in self.driver.records]

    @property
    def messages(self) -> list[tuple[str, str]]:
        return [(r.status_name.upper(), r.text) for r in self.driver.records]

    def log_text(self) -> str:
        return "\n".join(f"[{status}] {text}" for status, text in self.messages)

    # -- life cycle ----------------------------------------------------------
    def set_parameters(self, values: dict) -> None:
        self.driver.set_values(values)

    def initialize(self, start_time: float, x0, parameters: dict | None = None,
                   stop_time: float | None = None) -> None:
        self.driver.setup_experiment(start_time, stop_time)
        self.driver.enter_initialization()
        self.set_parameters(parameters or {})
        self.set_state_inputs(x0)
        self.driver.exit_initialization()

    def set_state_inputs(self, x) -> None:
        self.driver.set_float(self._input_refs, x)

    def outputs(self) -> dict:
        return dict(zip(OUTPUT_NAMES, self.driver.get_float(self._output_refs)))

    def step(self, t: float, dt: float, x) -> dict:
        """Sample x at t, step to t + dt, return the outputs (the command for [t, t + dt])."""
        self.step_status(t, dt, x)
        return self.outputs()

    def step_status(self, t: float, dt: float, x) -> int:
        """Sample x at t, do one step of dt; its status (0 OK, 1 Warning; Discard and worse raise)."""
        self.set_state_inputs(x)
        return self.driver.do_step(t, dt)

    def close(self) -> None:
        if self.slave is not None:
            self.driver.close()
            self.slave = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
