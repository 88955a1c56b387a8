"""Testing a controller FMU against the snake plant with pytest and ``harness.simulate_closed_loop``.

Copy this file next to your own tests, with fixtures ``plant_fmu`` and
``controller_fmu`` that give the FMU paths (examples/conftest.py here: the
environment variables PLANT_FMU and CONTROLLER_FMU, else this repository's
plant and native controller).

    CONTROLLER_FMU=my/Controller.fmu PLANT_FMU=build/SnakePassiveJoint.fmu pytest examples/test_my_controller.py
"""
import math

import pytest

import harness

# what each law must achieve in 1 s from theta = 0.05 rad: max |theta| (rad), |theta| at the end (rad)
REQUIRED = {"nslqc": (0.1, 0.1), "nmpc": (0.1, 0.01)}


@pytest.mark.parametrize("mode", sorted(REQUIRED))
def test_the_controller_keeps_the_passive_joint_small(plant_fmu, controller_fmu, mode):
    # 1 s of the paper's gait at the controller's own sampling period (its DefaultExperiment),
    # from a passive joint deflected by 0.05 rad
    result = harness.simulate_closed_loop(plant_fmu, controller_fmu, mode=mode, t_end=1.0,
                                          parameters={"theta": 0.05})
    max_theta, final_theta = REQUIRED[mode]
    assert result.data["time"][-1] == 1.0
    assert all(math.isfinite(v) for v in result.data["theta"])
    assert result.metrics["max_abs_theta_rad"] < max_theta
    assert abs(result.data["theta"][-1]) < final_theta
    assert result.metrics["max_abs_psi0_error_rad"] < 0.1     # the roll angle follows the gait's reference
    assert not result.metrics.get("control_lost", False)


def test_a_parameter_the_fmus_do_not_have_is_refused(plant_fmu, controller_fmu):
    with pytest.raises(harness.InterfaceError, match="no_such_gain"):
        harness.simulate_closed_loop(plant_fmu, controller_fmu, t_end=0.1, parameters={"no_such_gain": 1.0})
