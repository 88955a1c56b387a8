"""One FMI 2.0 instance for tests that call the FMU functions one by one.

The project's FMU driver (harness.master.fmu_instance) underneath: its own
logger (no fmpy proxy, so messages are not cut), the log messages in
``messages`` as (status, category, text), values by name and type.
"""
from __future__ import annotations

import pytest
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import fmi2Error

from harness.master.fmu_instance import FmuInstance


class Fmi2Instance:
    def __init__(self, unzipdir, md, role: str, name: str, logging_on: bool, kind: str = "CoSimulation"):
        self.driver = FmuInstance(unzipdir, "cs" if kind == "CoSimulation" else "me", role, name,
                                  description=md, unzipdir=unzipdir)
        self.fmu = self.driver.fmu
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.type = {v.name: v.type for v in md.modelVariables}
        self.driver.instantiate(logging_on=logging_on)

    @property
    def messages(self) -> list[tuple[int, str, str]]:
        return list(self.driver.records)

    def errors(self):
        return [text for status, _, text in self.messages if status >= fmi2Error]

    def set(self, **values):
        for name, value in values.items():
            if self.type[name] == "Integer":
                self.fmu.setInteger([self.vr[name]], [int(value)])
            else:
                self.fmu.setReal([self.vr[name]], [float(value)])

    def get(self, *names):
        return [self.fmu.getInteger([self.vr[n]])[0] if self.type[n] == "Integer"
                else self.fmu.getReal([self.vr[n]])[0] for n in names]

    def initialize(self, start_time=0.0, **values):
        self.fmu.setupExperiment(startTime=start_time)
        self.fmu.enterInitializationMode()
        self.set(**values)
        self.fmu.exitInitializationMode()


def expect_error(inst: Fmi2Instance, call, *args, match: str | None = None, **kwargs):
    """``call(*args, **kwargs)`` returns fmi2Error and logs a message (containing ``match``)."""
    before = len(inst.errors())
    with pytest.raises(FMICallException) as info:
        call(*args, **kwargs)
    assert info.value.status == fmi2Error
    new = inst.errors()[before:]
    assert new, "fmi2Error without a log message"
    if match is not None:
        assert any(match in text for text in new), new
    return new
