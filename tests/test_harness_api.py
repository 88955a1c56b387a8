"""harness.simulate_closed_loop, the Python API, on the toy FMUs (FMI 2.0 and 3.0)."""
import numpy as np
import pytest

import harness
from harness.master.cosim import RunConfig, run_cosimulation
from harness.master.interface import read_fmu
from harness.master.results import metrics
from test_harness_support import fmi3_pd_controller_fmu, pd_controller_fmu, toy_plant_fmu


@pytest.fixture(scope="session")
def toys(tmp_path_factory):
    base = tmp_path_factory.getbasetemp() / "harness_fmus"
    return toy_plant_fmu(base), pd_controller_fmu(base), fmi3_pd_controller_fmu(base)


def test_the_api_is_the_master_with_keyword_options(toys):
    plant, controller, _ = toys
    result = harness.simulate_closed_loop(plant, controller, dt=2e-3, t_end=0.5, parameters={"theta": 0.1},
                                          controller_parameters={"k_theta": -30.0})
    direct = run_cosimulation(read_fmu(plant, "plant"), read_fmu(controller, "controller"),
                              RunConfig(dt=2e-3, t_end=0.5, params={"theta": 0.1}, plant_interface="cs",
                                        controller_params={"k_theta": -30.0}, progress=False))
    assert result.data.dtype.names == direct.data.dtype.names
    np.testing.assert_array_equal(result.data["theta"], direct.data["theta"])
    assert result.metrics == metrics(direct.data)
    assert (result.dt, result.t_end, result.plant_interface) == (2e-3, 0.5, "cs")


def test_none_takes_the_default_experiment_and_an_fmu_without_one_must_be_told(toys):
    plant, controller2, controller3 = toys
    result = harness.simulate_closed_loop(plant, controller3, t_end=0.1)   # dt from the FMI 3.0 toy: 0.01 s
    assert result.dt == 0.01 and len(result.data) == 11
    with pytest.raises(harness.InterfaceError, match="no dt given") as info:
        harness.simulate_closed_loop(plant, controller2, t_end=0.1)       # pythonfmu toys have no stepSize
    assert info.value.problems == ["dt: not given"]


def test_mode_is_refused_for_a_controller_without_one(toys):
    plant, controller, _ = toys
    with pytest.raises(harness.InterfaceError, match="has no 'mode' parameter"):
        harness.simulate_closed_loop(plant, controller, mode="nmpc", dt=0.01, t_end=0.1)
    with pytest.raises(harness.InterfaceError, match="mode must be"):
        harness.simulate_closed_loop(plant, controller, mode="lqr", dt=0.01, t_end=0.1)
