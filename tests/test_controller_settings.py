"""Bad settings raise ValueError naming the parameter; schedule and horizon."""
import math

import numpy as np
import pytest

from controller import ControllerSettings, RollingController
from controller.schedule import GaitSchedule, horizon_length, horizon_rate
from fmu_src.model.snake_model import SnakeModel

RANGE = (0.35, 2 * math.pi * 0.5 * math.sqrt(0.25 ** 2 + 0.1 ** 2))


@pytest.mark.parametrize("name,value", [
    ("q_theta", -1.0), ("q_psi0", -1e-9), ("q_dtheta", -5.0), ("q_dpsi0", -1.0),
    ("r", 0.0), ("r", -1.0), ("n_horizon", 0), ("n_horizon", 2.5), ("kmax", 0),
    ("zeta", 0.0), ("zeta", -10.0), ("horizon", 0.0), ("horizon", -1.0), ("alpha", 0.0),
    ("u_max", -1.0), ("t_end", 0.0), ("t_end", -1.0), ("s_h_start", 0.3), ("s_h_end", 0.9),
    ("s_h_start", float("nan")), ("q_theta", float("inf")), ("mode", 3), ("mode", "pid"),
])
def test_bad_setting_names_the_parameter(name, value):
    with pytest.raises(ValueError, match=name):
        ControllerSettings(**{name: value}).resolved(RANGE)


def test_t_end_must_follow_t_start():
    with pytest.raises(ValueError, match="t_end"):
        ControllerSettings(t_start=5.0, t_end=5.0).resolved(RANGE)


def test_controller_construction_validates_too():
    model = SnakeModel()
    with pytest.raises(ValueError, match="kmax"):
        RollingController.from_model(model, ControllerSettings(kmax=0))
    with pytest.raises(ValueError, match="s_h_end"):
        RollingController.from_model(model, ControllerSettings(mode="nslqc", s_h_end=1.2))
    # the valid interval is the model's: a longer head part moves its start
    with pytest.raises(ValueError, match="s_h_start"):
        RollingController.from_model(SnakeModel(l0=0.08), ControllerSettings(mode=0))


def test_schedule_end_rounding_is_accepted_and_clamped():
    s = ControllerSettings(s_h_end=0.846).resolved(RANGE)  # the paper's rounded value
    assert s.s_h_end == RANGE[1]
    s = ControllerSettings(s_h_start=None, s_h_end=None).resolved((0.4, 0.8))
    assert (s.s_h_start, s.s_h_end) == (0.4, 0.8)
    assert ControllerSettings(mode="NMPC").resolved(RANGE).mode == 1


def test_schedule_and_horizon():
    sch = GaitSchedule(1.0, 11.0, 0.35, 0.85)
    assert sch.s_h(0.0) == 0.35 and sch.s_h(1.0) == 0.35
    assert sch.s_h(6.0) == pytest.approx(0.6)
    assert sch.s_h(11.0) == 0.85 and sch.s_h(20.0) == 0.85
    assert sch.s_h_rate(0.5) == 0.0 and sch.s_h_rate(1.0) == pytest.approx(0.05)
    assert sch.s_h_rate(11.0) == 0.0
    assert horizon_length(1.0, 1.0, 1.0, 1.0) == 0.0
    assert horizon_length(3.0, 1.0, 1.0, 1.0) == pytest.approx(1 - np.exp(-2.0))
    assert horizon_rate(1.0, 1.0, 2.0, 3.0) == pytest.approx(6.0)
    assert horizon_rate(0.5, 1.0, 2.0, 3.0) == 0.0


def test_settings_round_trip_as_plain_data():
    s = ControllerSettings(kmax=7, u_max=2.0)
    assert ControllerSettings.from_dict(s.to_dict()) == s
    with pytest.raises(ValueError, match="unknown"):
        ControllerSettings.from_dict({"kmax": 3, "nonsense": 1})
