"""An FMU instance for the tests of one native FMU (tests/test_plant_fmu.py,
tests/test_native_controller_fmu.py): the project's FMU driver
(harness.master.fmu_instance) with the log kept whole and the checks those
tests share.  (No tests here.)"""
from __future__ import annotations

import pytest
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import fmi2Error

from harness.master.fmu_instance import FmuInstance


class DriverInstance:
    """One instance: ``fmu`` the fmpy object, ``vr`` value references by name,
    ``messages`` everything logged as (status, category, text) through the
    driver's own logger (no fmpy proxy: messages are not cut).  A subclass
    says how values are set (``set``)."""

    def __init__(self, unzipdir, md, role: str, kind: str, name: str, logging_on: bool):
        self.driver = FmuInstance(unzipdir, "cs" if kind == "CoSimulation" else "me", role, name,
                                  description=md, unzipdir=unzipdir)
        self.fmu = self.driver.fmu
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.driver.instantiate(logging_on=logging_on)

    @property
    def messages(self) -> list[tuple[int, str, str]]:
        return list(self.driver.records)

    def errors(self):
        return [text for status, _, text in self.messages if status >= fmi2Error]

    def set(self, **values):
        raise NotImplementedError

    def initialize(self, start_time=0.0, **values):
        self.fmu.setupExperiment(startTime=start_time)
        self.fmu.enterInitializationMode()
        if values:
            self.set(**values)
        self.fmu.exitInitializationMode()


def freed_after_test(make):
    """The body of an ``instance`` fixture: yields ``make`` (same arguments) and frees
    every instance it made after the test."""
    created = []

    def tracked(*args, **kwargs):
        created.append(make(*args, **kwargs))
        return created[-1]

    yield tracked
    for inst in created:
        inst.fmu.freeInstance()


def expect_error(inst: DriverInstance, call, *args, match: str | None = None, **kwargs):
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
