"""Both controllers from states away from the equilibrium (the reported
problem: theta(0) = 0.02 rad, psi0(0) = psi0_d(0.35) - 0.05, paper schedule
and NMPC weights, made the NMPC fall over at ~1.5 s and the NSLQC fallback
then command |u| ~ 8e7).

"Converges back" is measured against the run from the equilibrium with the
same controller: the perturbed run's theta must approach it.  The sizes
handled are in controller/README.md; these tests pin a few of them.
"""
import logging

import numpy as np
import pytest

from controller import ControllerSettings, RollingController
from controller.closed_loop import simulate
from fmu_src.model.snake_model import SnakeModel

PSI_OFFSET = -0.05
THETA0 = 0.02


def _perturbed(model, t0=0.0, theta=THETA0, psi_error=PSI_OFFSET, settings=None):
    s_h = 0.35 if settings is None else RollingController.from_model(model, settings).s_h(t0)
    return np.array([theta, model.psi0_ref(s_h) + psi_error, 0.0, 0.0])


def _after(result, t):
    return result.t >= t - 1e-9


def _assert_recovers(run, reference, settle, theta_tol, u_bound, u_late=None, final_tol=1e-4):
    """theta and the psi0 error of ``run`` return to those of ``reference``
    (same controller from the equilibrium): within theta_tol (5 theta_tol)
    after ``settle`` s and within final_tol at the end; u finite and bounded
    throughout (and by u_late after settle)."""
    assert np.all(np.isfinite(run.x)) and np.all(np.isfinite(run.u))
    assert run.max_abs_u() <= u_bound
    late = _after(run, run.t[0] + settle)
    assert np.max(np.abs(run.theta[late] - reference.theta[late])) < theta_tol
    assert np.max(np.abs(run.psi0_error[late] - reference.psi0_error[late])) < 5 * theta_tol
    if u_late is not None:
        assert np.max(np.abs(run.u[late])) < u_late
    # and the gap keeps shrinking to the end
    assert abs(run.theta[-1] - reference.theta[-1]) < final_tol


@pytest.mark.parametrize("n_horizon,dt", [(15, 0.01), (15, 1e-3), (20, 0.01), (20, 1e-3)],
                         ids=["N15-10ms", "N15-1ms", "N20-10ms", "N20-1ms"])
def test_nmpc_recovers_from_the_reported_start(model, n_horizon, dt):
    settings = ControllerSettings(n_horizon=n_horizon, terminal_weight=1.0)  # paper Q = diag(1e5, 2e5, 5e3, 1)
    t_end = 2.0 if dt < 0.005 else 3.0
    run = simulate(model, settings, dt=dt, t_end=t_end, x0=_perturbed(model))
    reference = simulate(model, settings, dt=dt, t_end=t_end)
    assert not run.fallback.any()
    # theta first grows (the psi0 error tilts the head part), then returns
    assert run.max_abs_theta() < 0.07
    _assert_recovers(run, reference, settle=1.0, theta_tol=5e-3, u_bound=70.0, u_late=3.0)


def test_the_paper_formulation_cannot_start_there(model, caplog):
    """The cause, kept visible: without terminal cost (terminal_weight = 0,
    the paper's eq. 33) the short horizon of the zero-horizon start does not
    see the passive joint and theta runs away; the fallback then limits its
    own command (the unbounded LQ law asked for ~1e8 on the fallen robot)."""
    settings = ControllerSettings(terminal_weight=0.0)
    with caplog.at_level(logging.ERROR, logger="controller.rolling"):
        run = simulate(model, settings, dt=0.01, t_end=2.0, x0=_perturbed(model))
    early = run.t <= 1.0
    assert np.max(np.abs(run.theta[early])) > 0.3  # already far off before any fallback
    assert run.max_abs_u() <= settings.fallback_input


def test_nslqc_recovers_from_the_reported_start(model):
    settings = ControllerSettings.paper_nslqc(1e7)
    run = simulate(model, settings, dt=1e-3, t_end=2.0, x0=_perturbed(model))
    reference = simulate(model, settings, dt=1e-3, t_end=2.0)
    assert run.max_abs_theta() < 0.06
    _assert_recovers(run, reference, settle=1.0, theta_tol=2e-3, u_bound=300.0)


@pytest.mark.parametrize("mode", ["nmpc", "nslqc"])
def test_late_start_from_a_perturbed_state(model, mode):
    """A run that begins at t0 = 5 s (as an FMU started mid-schedule), from
    theta = 0.05, psi0 = psi0_d + 0.05: the zero-horizon start is at t0."""
    settings = ControllerSettings(terminal_weight=1.0) if mode == "nmpc" else ControllerSettings.paper_nslqc(1e7)
    dt = 0.01 if mode == "nmpc" else 1e-3
    t0 = 5.0
    x0 = _perturbed(model, t0, theta=0.05, psi_error=0.05, settings=settings)
    run = simulate(model, settings, dt=dt, t0=t0, t_end=t0 + 2.0, x0=x0)
    equilibrium = run.x[0] - [0.05, 0.05, 0, 0]
    reference = simulate(model, settings, dt=dt, t0=t0, t_end=t0 + 2.0, x0=equilibrium)
    assert not run.fallback.any()
    assert run.max_abs_theta() < 0.1
    _assert_recovers(run, reference, settle=1.0, theta_tol=2e-3, u_bound=300.0)


@pytest.mark.parametrize("kick", [[0.1, -0.05, 0.0, 0.0], [0.0, 0.0, 0.5, 0.0]], ids=["theta-psi0", "dtheta"])
def test_nmpc_recovers_from_a_disturbance_mid_run(model, kick):
    """The state jumps at t = 4 s under a running NMPC (horizon ~ T_f): the
    continuation cannot follow a jump (|F| leaps), the step is rejected,
    and the restart at the new state (first command: the LQ law there)
    brings theta back."""
    settings = ControllerSettings(terminal_weight=1.0)
    ctrl = RollingController.from_model(model, settings)
    first = simulate(model, controller=ctrl, dt=0.01, t_end=4.0)
    run = simulate(model, controller=ctrl, dt=0.01, t0=4.0, t_end=6.0, x0=first.x[-1] + kick)
    reference = simulate(model, settings, dt=0.01, t_end=6.0)
    reference_tail = simulate(model, settings, dt=0.01, t0=4.0, t_end=6.0, x0=first.x[-1])
    assert np.allclose(reference.x[-1], reference_tail.x[-1], atol=1e-3)  # same loop, restarted
    assert ctrl.fallback_count <= 2 and run.max_abs_theta() < 0.15
    _assert_recovers(run, reference_tail, settle=1.0, theta_tol=5e-3, u_bound=settings.fallback_input)


def test_bounded_nmpc_from_the_reported_start(model):
    """With |u| <= 10 (dummy input): the bound holds and theta returns (the
    open-loop optimum under this bound, by IPOPT, reaches max|theta| = 0.095)."""
    settings = ControllerSettings(u_max=10.0, terminal_weight=1.0, dummy_weight=100.0)
    run = simulate(model, settings, dt=0.01, t_end=3.0, x0=_perturbed(model))
    reference = simulate(model, settings, dt=0.01, t_end=3.0)
    assert run.max_abs_u() <= 10.0 + 1e-12 and not run.fallback.any()
    assert run.max_abs_theta() < 0.15
    _assert_recovers(run, reference, settle=2.0, theta_tol=2e-3, u_bound=10.0 + 1e-12)


def test_larger_perturbations_within_the_documented_range(model):
    """README: NMPC (defaults, 10 ms) recovers |theta(0)| <= 0.3 rad and
    |psi0(0) - psi0_d| <= 0.2 rad at t0 = 0; the fallback's command stays
    within fallback_input while it does."""
    settings = ControllerSettings(terminal_weight=1.0)
    ctrl = RollingController.from_model(model, settings)
    for x0 in (_perturbed(model, theta=0.3, psi_error=0.0), _perturbed(model, theta=-0.3, psi_error=0.0),
               _perturbed(model, theta=0.0, psi_error=0.2), _perturbed(model, theta=0.0, psi_error=-0.2)):
        ctrl.reset()
        run = simulate(model, controller=ctrl, dt=0.01, t_end=3.0, x0=x0)
        assert np.all(np.isfinite(run.x)) and run.max_abs_u() <= settings.fallback_input
        assert run.max_abs_theta() < 0.4 and abs(run.theta[-1]) < 0.01, x0
        assert np.max(np.abs(run.theta[_after(run, 2.0)])) < 0.01, x0


# -- issue 11: the largest disturbance recovered by default, and the declared loss ------

def _disturbances(model, settings, sizes):
    """controller.bench's trials (Fig. 13 loop, N = 20, kmax = 5, 1 ms, theta :=
    size at 5 s, 3 s after it) from one loop to 5 s: {size: trial figures}."""
    from controller import bench
    ctrl = RollingController.from_model(model, settings.replace(n_horizon=20, kmax=5))
    logging.getLogger("controller.rolling").setLevel(logging.ERROR)
    try:
        before = simulate(model, controller=ctrl, dt=1e-3, t_end=bench.DISTURBANCE_TIME)
        saved = ctrl.get_state()
        return {size: bench.disturbance_trial(model, ctrl, saved, before.x[-1], size, 1e-3,
                                              bench.DISTURBANCE_TIME + bench.RECOVERY_TIME + 1.0)
                for size in sizes}
    finally:
        logging.getLogger("controller.rolling").setLevel(logging.NOTSET)


def test_default_recovers_the_largest_disturbance_and_declares_the_loss_beyond():
    """The default (terminal_weight = 1) recovers theta := 0.41 rad at 5 s (the
    bench's largest, README table), the paper's formulation does not (its limit
    is 0.23); in every recovered run the loss is never declared, and beyond the
    limit (0.42; the issue's 0.5: tests/test_rolling_core.py, disturbance_fall) it
    is declared before |theta| reaches pi/2."""
    model = SnakeModel()
    assert ControllerSettings().terminal_weight == 1.0
    default = _disturbances(model, ControllerSettings(), (0.41, 0.42))
    paper = _disturbances(model, ControllerSettings.paper_nmpc(), (0.23, 0.41))
    assert default[0.41]["recovered"] and paper[0.23]["recovered"]
    assert not paper[0.41]["recovered"]
    for run in (default[0.41], paper[0.23]):
        assert run["lost_at"] is None, run
    for run in (default[0.42], paper[0.41]):
        assert not run["recovered"] and run["fallen_at"] is not None, run
        assert run["lost_at"] is not None and run["lost_at"] < run["fallen_at"], run
        assert abs(run["theta_when_lost"]) < np.pi / 2


def test_recovery_search_bisects_to_the_boundary():
    """controller.bench's search (python -m controller.bench --recovery) on a small
    grid: the last recovered and the first failed size, and the failure's loss time."""
    from controller import bench
    found = bench.largest_recovered_disturbance(SnakeModel(), ControllerSettings().replace(**bench.REFERENCE),
                                                grid=(0.1, 0.2, 0.41, 0.42, 0.6))
    assert (found["largest"], found["first_failure"]) == (0.41, 0.42)
    assert [r["theta"] for r in found["runs"]] == [0.1, 0.41, 0.42]  # bisection, not every point
    assert found["lost_in_recovered"] == [] and found["failures_not_declared_before_fall"] == []
