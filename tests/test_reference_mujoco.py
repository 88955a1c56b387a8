"""The model's equation of motion against MuJoCo, an independent multibody code (issue 12).

Every other physics test compares the CasADi model with something derived
from it; here MuJoCo builds the reduced system of the paper's Fig. 6 from
MODEL.md's geometry (tests/reference_mujoco.py) and computes theta_ddot from
its own mass matrix and bias forces.  The seeded-error tests load a mutated
copy of fmu_src/model/snake_model.py and show the comparison rejects each mutant.
"""
from __future__ import annotations

import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco", reason="MuJoCo is the test extra's multibody reference (pip install mujoco)")

from reference_mujoco import Backbone, MujocoReference  # noqa: E402

MODEL_PY = Path(__file__).resolve().parents[1] / "fmu_src" / "model" / "snake_model.py"
REL_TOL = 1e-8
W_S = 1e-3  # rad/s, the friction smoothing velocity of MODEL.md's model

# (k, parameters): the paper's robot, and variations of every geometric and
# inertial parameter the head and tail depend on, with and without losses.
PARAMETER_SETS = [
    (5, dict()),
    (5, dict(damping=0.02, friction=0.01)),
    (4, dict(h_c=0.30, w_c=0.15, d_c=0.10, r0=0.030, m0=0.20, l0=0.080, n_links=30,
             damping=0.05, friction=0.02)),
    (6, dict(h_c=0.22, w_c=0.25, d_c=0.30, r0=0.025, m0=0.12, l0=0.060, g=9.7,
             damping=0.01, friction=0.005)),
    (5, dict(h_c=0.27, w_c=0.05, d_c=0.0, r0=0.035, m0=0.25, l0=0.065, n_links=12, friction=0.03)),
]


def _load_model_module(source: str, name: str, folder: Path):
    """Import a (possibly mutated) copy of fmu_src/model/snake_model.py as its own module."""
    import sys

    path = folder / f"{name}.py"
    path.write_text(source)
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


def random_cases(rng, model, n_s_h: int, n_states: int):
    """(s_h, x, u) over the valid interval; half the theta rates inside the friction's tanh knee."""
    lo, hi = model.s_h_range
    for s_h in rng.uniform(lo, hi, n_s_h):
        psi_ref = float(model.psi0_ref(s_h))
        for i in range(n_states):
            dtheta = rng.normal(0, 2.0) if i % 2 == 0 else rng.uniform(-3 * W_S, 3 * W_S)
            x = np.array([rng.uniform(-0.6, 0.6), psi_ref + rng.uniform(-1.5, 1.5), dtheta, rng.normal(0, 2.0)])
            yield float(s_h), x, float(rng.normal(0, 20.0))


def max_relative_error(model, k: int, seed: int, n_s_h: int = 6, n_states: int = 6) -> float:
    """Largest |thdd_model - thdd_mujoco| / |thdd_mujoco| over random states, inputs and s_h."""
    rng = np.random.default_rng(seed)
    worst = 0.0
    by_s_h = {}
    for s_h, x, u in random_cases(rng, model, n_s_h, n_states):
        ref = by_s_h.get(s_h) or by_s_h.setdefault(s_h, MujocoReference(model.params, k, s_h))
        expected, _ = ref.theta_ddot(x, u)
        got = float(model.rhs(x, u, s_h)[2])
        worst = max(worst, abs(got - expected) / abs(expected))
    return worst


@pytest.mark.parametrize("k, params", PARAMETER_SETS,
                         ids=[f"k{k}-" + ("-".join(sorted(p)) or "paper") for k, p in PARAMETER_SETS])
def test_theta_acceleration_matches_mujoco(k, params):
    from fmu_src.model.snake_model import SnakeModel

    model = SnakeModel(k=k, **params)
    error = max_relative_error(model, k, seed=k * 100 + len(params))
    assert error <= REL_TOL, f"model vs MuJoCo theta_ddot: max relative error {error:.3g}"


def test_backbone_matches_the_independent_construction():
    """The re-derived MODEL.md backbone agrees with the model's (so MuJoCo gets the same gait)."""
    from fmu_src.model.snake_model import SnakeModel

    for params in (dict(), dict(h_c=0.3, w_c=0.15)):
        model = SnakeModel(**params)
        gait = Backbone(model.params["h_c"], model.params["w_c"])
        for s in np.linspace(0.0, model.lifted_length, 23):
            P, L = gait.point_and_frame(s)
            P_model, L_model = model.backbone(s)
            np.testing.assert_allclose(P_model, P, atol=1e-14)
            np.testing.assert_allclose(L_model, L, atol=1e-13)
        assert np.allclose(gait.point_and_frame(gait.r_c * np.pi)[0], gait.A)
        assert np.allclose(gait.point_and_frame(2 * np.pi * gait.r_c)[0], gait.P2)


def test_head_inertia_matches_mujoco_composite_body():
    """MuJoCo's composite of the k link geoms is the model's head mass, COM and inertia."""
    from scipy.spatial.transform import Rotation

    from fmu_src.model.snake_model import SnakeModel

    model = SnakeModel(k=6, h_c=0.22, w_c=0.25, l0=0.06)
    for s_h in np.linspace(*model.s_h_range, 5):
        body = MujocoReference(model.params, 6, s_h).model.body("head")
        R = Rotation.from_quat(body.iquat, scalar_first=True).as_matrix()
        I = R @ np.diag(body.inertia) @ R.T
        m_H, c_L, I_L = model.head_inertia(s_h)
        assert math.isclose(m_H, float(body.mass[0]), rel_tol=1e-14)
        np.testing.assert_allclose(c_L, body.ipos, atol=1e-14)
        np.testing.assert_allclose(I_L, [I[0, 0], I[1, 1], I[2, 2], I[0, 1], I[0, 2], I[1, 2]], atol=1e-15)


# Seeded single errors of the issue: (pattern in fmu_src/model/snake_model.py, replacement, parameters
# that make the error visible).  A pattern that is no longer found fails the test loudly.
SEEDED_ERRORS = {
    "friction_off": ('- par["friction"] * ca.tanh(', '- 0.0 * par["friction"] * ca.tanh(',
                     dict(friction=0.01)),
    "one_link_transverse_inertia_doubled": ("inertia += I_across * (I3 - aa)",
                                            "inertia += (2 if j == 0 else 1) * I_across * (I3 - aa)", dict()),
    "head_rotational_inertia_dropped": ("+ 0.5 * ca.dot(omega_body, I_L @ omega_body)",
                                        "+ 0.0 * ca.dot(omega_body, I_L @ omega_body)", dict()),
    "input_coupling_sign_flipped": ("theta_ddot = (tau_f - h_c - p_c * u) / m_c",
                                    "theta_ddot = (tau_f - h_c + p_c * u) / m_c", dict()),
}


@pytest.mark.parametrize("name", sorted(SEEDED_ERRORS))
def test_mujoco_comparison_catches_seeded_error(name, tmp_path):
    pattern, replacement, params = SEEDED_ERRORS[name]
    source = MODEL_PY.read_text()
    assert source.count(pattern) == 1, f"seeded error {name}: pattern {pattern!r} not found once in model.py"
    mutant = _load_model_module(source.replace(pattern, replacement), f"model_mutant_{name}", tmp_path)
    model = mutant.SnakeModel(k=5, **params)
    error = max_relative_error(model, 5, seed=7, n_s_h=3, n_states=4)
    assert error > 100 * REL_TOL, f"the MuJoCo comparison misses {name} (max relative error {error:.3g})"


# --- energy balance with losses (issue 12, bullet 2) -----------------------------------------

def _energy_rate(model, x, s_h):
    """dE/dt along the model's own flow with u = 0, by the gradient of its energy."""
    import casadi as ca

    xs = ca.SX.sym("x", 4)
    grad = ca.Function("dE", [xs], [ca.gradient(model.sym.energy(xs, s_h, model.p), xs)])
    return float(np.asarray(grad(x)).reshape(-1) @ model.rhs(x, 0.0, s_h))


LOSSES = {"friction": dict(friction=0.004), "damping": dict(damping=0.003),
          "both": dict(damping=0.003, friction=0.004)}


@pytest.mark.parametrize("losses", sorted(LOSSES))
def test_energy_falls_at_the_rate_of_the_loss_torque(losses):
    """With psi0 at rest and u = 0 the only power is the passive joint's: dE/dt = tau_f * dtheta."""
    from fmu_src.model.snake_model import SnakeModel

    model = SnakeModel(**LOSSES[losses])
    F, c = model.params["friction"], model.params["damping"]
    rng = np.random.default_rng(3)
    for _ in range(12):
        s_h = float(rng.uniform(*model.s_h_range))
        dtheta = rng.choice([rng.normal(0, 1.0), rng.uniform(-3 * W_S, 3 * W_S)])
        x = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-3, 3), dtheta, 0.0])
        tau = -c * dtheta - F * np.tanh(dtheta / W_S)
        rate = _energy_rate(model, x, s_h)
        assert rate == pytest.approx(tau * dtheta, rel=1e-9, abs=1e-15), (x, s_h)


@pytest.mark.parametrize("losses", sorted(LOSSES))
def test_energy_lost_equals_the_integrated_loss_work(losses):
    """E(t) - E(0) = integral of tau_f * dtheta dt along a free swing (integrated alongside)."""
    from scipy.integrate import solve_ivp

    from fmu_src.model.snake_model import SnakeModel

    model = SnakeModel(**LOSSES[losses])
    F, c = model.params["friction"], model.params["damping"]
    s_h = 0.6
    x0 = np.array([0.3, float(model.psi0_ref(s_h)) + 0.2, 0.0, 0.0])

    def flow(t, y):
        x = y[:4]
        work_rate = (-c * x[2] - F * np.tanh(x[2] / W_S)) * x[2]
        return np.append(model.rhs(x, 0.0, s_h), work_rate)

    sol = solve_ivp(flow, (0.0, 1.5), np.append(x0, 0.0), method="DOP853", rtol=1e-11, atol=1e-13,
                    dense_output=True)
    assert sol.success
    E0 = model.energy(x0, s_h)
    times = np.linspace(0, 1.5, 31)
    lost = np.array([model.energy(sol.sol(t)[:4], s_h) - E0 for t in times])
    work = sol.sol(times)[4]
    assert work[-1] < -1e-4, "the losses should do noticeable negative work on this swing"
    np.testing.assert_allclose(lost, work, rtol=1e-6, atol=1e-10)
    assert np.all(np.diff(lost) <= 1e-12), "energy must not rise with only dissipative torques"
