"""FMU states of the pythonfmu FMUs' C front (fmu_src/pythonfmu/shim/fmi2_shim.c),
on RollingController.fmu.

The shim keeps one registry of the live states of every instance of the FMU
loaded from one folder, and hands the importer handles: a state of one instance
is used by another, a pointer that is not a live state of this FMU (the owner
freed, freed before, another copy of the FMU, not a state) is refused with
fmi2Error and a logged message, never read.  The contract every controller
build meets (a state restored into an instance of the other mode) is in
tests/test_controller_fmu_contract.py.
"""
from __future__ import annotations

import threading
from ctypes import byref

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import fmi2FMUstate

from controller.fmu.runner import ControllerFmu

K = 5
DT = 0.01
FMI_OK, FMI_ERROR = 0, 3


@pytest.fixture(scope="module")
def fmu_path(tmp_path_factory):
    from controller.fmu.pythonfmu_build import build_controller_fmu
    return build_controller_fmu(tmp_path_factory.mktemp("pythonfmu_states"), k=K)


@pytest.fixture
def open_fmu(fmu_path):
    """open_fmu(name, unzip_dir=None) -> an initialised ControllerFmu (mode 1), closed after the test."""
    opened = []

    def make(name, unzip_dir=None):
        fmu = ControllerFmu(fmu_path, instance_name=name, unzip_dir=unzip_dir)
        opened.append(fmu)
        fmu.initialize(0.0, drift(0.0), {"mode": 1})
        return fmu

    yield make
    for fmu in reversed(opened):
        fmu.close()


def drift(t):
    return [0.02 * np.sin(3 * t), 0.1 * t, 0.06 * np.cos(3 * t), 0.1]


def run(fmu: ControllerFmu, t0: float, n: int) -> np.ndarray:
    return np.array([fmu.step(t0 + k * DT, DT, drift(t0 + k * DT))["u"] for k in range(n)])


def refused(fmu: ControllerFmu, call, *args) -> str:
    """call(*args) gives fmi2Error and logs why; the logged error text."""
    logged = len(fmu.messages)
    with pytest.raises(FMICallException) as failure:
        call(*args)
    assert failure.value.status == FMI_ERROR
    errors = [text for status, text in fmu.messages[logged:] if status == "ERROR"]
    assert errors, "fmi2Error without a logged message"
    return "\n".join(errors)


def test_any_instance_sets_serialises_overwrites_and_frees_another_instances_state(open_fmu):
    first = open_fmu("first")
    second = open_fmu("second", unzip_dir=first.unzip_dir)
    run(first, 0.0, 10)
    state = first.slave.getFMUstate()
    expected = run(first, 0.1, 10)
    # serialised through either instance: the same bytes
    assert second.slave.serializeFMUstate(state) == first.slave.serializeFMUstate(state)
    second.slave.setFMUstate(state)
    np.testing.assert_array_equal(run(second, 0.1, 10), expected)
    # overwritten by the other instance: the handle stays, the content is the other instance's
    run(second, 0.2, 5)
    later = fmi2FMUstate(state.value)
    second.slave.fmi2GetFMUstate(second.slave.component, byref(later))  # *FMUstate != NULL: overwrite
    assert later.value == state.value
    ahead = run(second, 0.25, 5)
    first.slave.setFMUstate(state)
    np.testing.assert_array_equal(run(first, 0.25, 5), ahead)
    second.slave.freeFMUstate(state)  # freed through an instance other than the one that made it
    assert "not a live FMU state" in refused(first, first.slave.setFMUstate, fmi2FMUstate(later.value))


def test_the_states_of_a_freed_instance_are_refused_by_the_others(open_fmu):
    owner = open_fmu("owner")
    other = open_fmu("other", unzip_dir=owner.unzip_dir)
    state = owner.slave.getFMUstate()
    owner.driver.terminate_and_free()  # frees its states with it (the binary stays loaded for `other`)
    assert "not a live FMU state" in refused(other, other.slave.setFMUstate, state)
    refused(other, other.slave.serializeFMUstate, state)
    assert other.step_status(0.0, DT, drift(0.0)) == FMI_OK  # untouched


def test_a_freed_handle_is_not_given_out_again(open_fmu):
    """A state allocated where a freed one was would make the stale pointer valid
    again: handles are handed out in turn, so the stale one stays refused."""
    fmu = open_fmu("reuse")
    stale = []
    for _ in range(20):
        state = fmu.slave.getFMUstate()
        stale.append(state.value)
        fmu.slave.freeFMUstate(state)
    current = fmu.slave.getFMUstate()
    assert current.value not in stale
    for value in stale:
        refused(fmu, fmu.slave.setFMUstate, fmi2FMUstate(value))
    fmu.slave.setFMUstate(current)
    fmu.slave.freeFMUstate(current)


def test_a_state_of_the_same_fmu_loaded_from_another_folder_is_refused_and_travels_serialised(open_fmu):
    """Another extraction is another loaded binary with its own registry: its
    pointers are not this one's; the serialised state moves between them."""
    here = open_fmu("here")
    there = open_fmu("there")
    assert here.unzip_dir != there.unzip_dir
    run(here, 0.0, 10)
    state = here.slave.getFMUstate()
    assert "another folder" in refused(there, there.slave.setFMUstate, state)
    moved = there.slave.deSerializeFMUstate(here.slave.serializeFMUstate(state))
    expected = run(here, 0.1, 5)
    there.slave.setFMUstate(moved)
    np.testing.assert_array_equal(run(there, 0.1, 5), expected)
    for fmu, s in ((here, state), (there, moved)):
        fmu.slave.freeFMUstate(s)


def test_states_taken_set_and_freed_in_two_threads_at_once(open_fmu):
    """Two instances, each in its own thread (FMI allows that), both using one
    shared state of a third and states of their own: the registry is shared."""
    source = open_fmu("shared_source")
    workers = [open_fmu(f"worker_{i}", unzip_dir=source.unzip_dir) for i in range(2)]
    run(source, 0.0, 5)
    shared = source.slave.getFMUstate()
    problems = []

    def work(name, fmu):
        try:
            for _ in range(40):
                own = fmu.slave.getFMUstate()
                fmu.slave.setFMUstate(shared)
                fmu.slave.serializeFMUstate(own)
                fmu.slave.setFMUstate(own)
                fmu.slave.freeFMUstate(own)
        except Exception as exc:  # reported below, in the test's thread
            problems.append(f"{name}: {exc!r}\n{fmu.log_text()[-2000:]}")

    threads = [threading.Thread(target=work, args=(f"worker {i}", fmu)) for i, fmu in enumerate(workers)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert not problems, problems
    expected = run(source, 0.05, 5)
    for fmu in workers:
        fmu.slave.setFMUstate(shared)
        np.testing.assert_array_equal(run(fmu, 0.05, 5), expected)
    source.slave.freeFMUstate(shared)
