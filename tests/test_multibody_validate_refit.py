"""harness.validate.report.refit_model_functions: the controller's model re-fitted to the multibody
(input-gain ratio and settled equilibrium), checked against the base model by hand."""
import numpy as np
import pytest

from controller.model_functions import ModelFunctions
from fmu_src.model.snake_model import SnakeModel
from harness.validate.report import refit_model_functions

GAIN = ([0.4, 0.5, 0.6], [2.0, -1.0, 0.5])
EQUILIBRIUM = ([0.4, 0.6], [1.0, 1.4])
X = np.array([0.1, 1.3, 0.2, -0.3])


@pytest.fixture(scope="module")
def base():
    return ModelFunctions.from_model(SnakeModel(k=5))


def _ode(model, x, u, s_h):
    return np.asarray(model.ode(x, u, s_h, model.p), float).reshape(-1)


def test_without_tables_the_refit_is_the_base_model(base):
    same = refit_model_functions(base)
    for s_h in (0.38, 0.55, 0.8):
        assert np.allclose(_ode(same, X, 2.0, s_h), _ode(base, X, 2.0, s_h), rtol=0, atol=1e-12)
        assert same.psi0_ref(s_h) == pytest.approx(base.psi0_ref(s_h), abs=1e-12)


@pytest.mark.parametrize("s_h", [0.3, 0.45, 0.52, 0.7])
def test_gain_and_equilibrium_fit(base, s_h):
    fit = refit_model_functions(base, gain=GAIN, equilibrium=EQUILIBRIUM)
    lo, hi = base.s_h_range_values
    s_h = min(max(s_h, lo), hi)
    ratio, psi_mb = np.interp(s_h, *GAIN), np.interp(s_h, *EQUILIBRIUM)   # held outside the grid
    # the base model at the shifted roll, its theta'' u-term scaled by the ratio, psi0'' = u kept
    x_base = X + [0, base.psi0_ref(s_h) - psi_mb, 0, 0]
    f0 = _ode(base, x_base, 0.0, s_h)
    f_u = _ode(base, x_base, 1.0, s_h) - f0
    want = f0 + 2.0 * np.array([f_u[0], f_u[1], ratio * f_u[2], f_u[3]])
    assert np.allclose(_ode(fit, X, 2.0, s_h), want, rtol=1e-12, atol=1e-12)
    assert fit.psi0_ref(s_h) == pytest.approx(psi_mb, abs=1e-12)
    # linearised at its own equilibrium: the base's A, the base's B with its theta'' entry scaled
    A0, B0 = (np.asarray(v, float) for v in base.linearize(s_h, base.p))
    A1, B1 = (np.asarray(v, float) for v in fit.linearize(s_h, fit.p))
    assert np.allclose(A1, A0, atol=1e-9)
    assert np.allclose(B1.reshape(-1), [0, 0, ratio * B0.reshape(-1)[2], 1.0], atol=1e-12)


def test_bad_tables_are_refused(base):
    with pytest.raises(ValueError, match="increasing"):
        refit_model_functions(base, gain=([0.5, 0.4], [1.0, 2.0]))
    with pytest.raises(ValueError, match="finite"):
        refit_model_functions(base, equilibrium=([0.4, 0.5], [1.0, float("nan")]))


def test_equilibrium_fit_in_the_model_is_the_measured_equilibrium_shift():
    """NSLQC's gain depends on A and B only, which the equilibrium fit leaves as they are, so the
    fit inside the model must give the very loop of round 1's measurement shift (same table)."""
    from harness.validate import report as validate
    model = SnakeModel(k=5)
    grid = np.linspace(0.35, 0.84, 12)
    table = (grid, np.array([float(model.psi0_ref(s)) for s in grid]) - 0.1)
    shifted = validate._goal_run("nslqc_fig13", "gait moving at the start", model, 1e-3, 0.2, table)
    (fitted,) = validate.refit_goal_runs(None, table, cases=("nslqc_fig13",), t_end=0.2,
                                         variants=("equilibrium fit",))
    assert fitted["variant"] == "refit: equilibrium fit" and fitted["reached_s"] == pytest.approx(0.2)
    for key in ("max_abs_theta_rad", "rms_theta_rad", "max_abs_u_rad_s2", "min_head_z_m"):
        assert fitted[key] == pytest.approx(shifted[key], rel=1e-9, abs=1e-12), key
    assert fitted["max_abs_u_rad_s2"] > 0
    (late,) = validate.refit_goal_runs(None, table, cases=("nslqc_fig13",), t_end=0.05, s_h_start=0.8,
                                       variants=("equilibrium fit",))
    assert late["variant"] == "refit: equilibrium fit, gait from 0.8 m" and late["reached_s"] == pytest.approx(0.05)
    with pytest.raises(ValueError, match="not before the gait's end"):
        validate.refit_goal_runs(None, table, cases=("nslqc_fig13",), s_h_start=0.9)
