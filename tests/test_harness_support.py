"""Helpers for the harness tests: tiny pythonfmu FMUs and a build cache.

(No tests here; the module is shared by tests/test_harness*.py.)

* ``HarnessToyPlant``: a pendulum-like plant with the plant interface of
  INTERFACES.md (Co-Simulation only, RK4 inside), so the master's sampling,
  hold and bookkeeping can be checked exactly against a plain Python loop.
* ``HarnessPdController``: a fixed-gain state-feedback ("PD") law with the
  controller interface, reading the plant's ``psi0_ref`` through an extra
  connection by name; it is the "different controller" of the swap tests.

Built FMUs are cached per test session (module global), so every test module
shares one build.
"""
from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np

TOY_PLANT_SOURCE = textwrap.dedent('''
    import math
    from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Real


    class HarnessToyPlant(Fmi2Slave):
        """Pendulum-like passive joint: thdd = (g/length) sin(th) - coupling cos(th) u, psi0dd = u."""

        description = "toy plant for the harness tests"

        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.u = 0.0
            self.s_h = 0.35
            self.theta = 0.0
            self.psi0 = 0.0
            self.dtheta = 0.0
            self.dpsi0 = 0.0
            self.psi0_ref = 0.0
            self.g = 9.81
            self.length = 0.5
            self.coupling = 2.0
            self.max_step = 1e-3
            for name in ("u", "s_h"):
                self.register_variable(Real(name, causality=Fmi2Causality.input,
                                            variability=Fmi2Variability.continuous))
            for name in ("theta", "psi0", "dtheta", "dpsi0"):
                self.register_variable(Real(name, causality=Fmi2Causality.output,
                                            variability=Fmi2Variability.continuous,
                                            initial=Fmi2Initial.exact))
            self.register_variable(Real("psi0_ref", causality=Fmi2Causality.output,
                                        variability=Fmi2Variability.continuous,
                                        initial=Fmi2Initial.calculated))
            for name in ("g", "length", "coupling", "max_step"):
                self.register_variable(Real(name, causality=Fmi2Causality.parameter,
                                            variability=Fmi2Variability.tunable))

        def _rhs(self, x):
            th, ps, dth, dps = x
            return (dth, dps, self.g / self.length * math.sin(th) - self.coupling * math.cos(th) * self.u,
                    self.u)

        def exit_initialization_mode(self):
            self.psi0_ref = 2.0 * (self.s_h - 0.35)

        def do_step(self, current_time, step_size):
            n = max(1, math.ceil(step_size / self.max_step - 1e-9))
            h = step_size / n
            x = (self.theta, self.psi0, self.dtheta, self.dpsi0)
            for _ in range(n):
                k1 = self._rhs(x)
                k2 = self._rhs([a + 0.5 * h * b for a, b in zip(x, k1)])
                k3 = self._rhs([a + 0.5 * h * b for a, b in zip(x, k2)])
                k4 = self._rhs([a + h * b for a, b in zip(x, k3)])
                x = [a + h / 6.0 * (b + 2 * c + 2 * d + e) for a, b, c, d, e in zip(x, k1, k2, k3, k4)]
            self.theta, self.psi0, self.dtheta, self.dpsi0 = x
            self.psi0_ref = 2.0 * (self.s_h - 0.35)
            return True
''')

PD_CONTROLLER_SOURCE = textwrap.dedent('''
    from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Fmi2Variability, Real


    class HarnessPdController(Fmi2Slave):
        """u = -(k_theta theta + k_dtheta dtheta + k_psi0 (psi0 - psi0_ref) + k_dpsi0 dpsi0),
        s_h linear from s_h_start to s_h_end over [0, t_ramp].  Samples at each step."""

        description = "fixed-gain state feedback for the harness swap tests"

        def __init__(self, **kwargs):
            super().__init__(**kwargs)
            self.theta = 0.0
            self.psi0 = 0.0
            self.dtheta = 0.0
            self.dpsi0 = 0.0
            self.psi0_ref = 0.0
            self.u = 0.0
            self.s_h = 0.35
            self.k_theta = -20.0
            self.k_dtheta = -4.0
            self.k_psi0 = 0.0
            self.k_dpsi0 = 0.0
            self.s_h_start = 0.35
            self.s_h_end = 0.6
            self.t_ramp = 10.0
            for name in ("theta", "psi0", "dtheta", "dpsi0", "psi0_ref"):
                self.register_variable(Real(name, causality=Fmi2Causality.input,
                                            variability=Fmi2Variability.continuous))
            # In Initialization Mode the outputs follow from the parameters and
            # inputs set so far (masters read them there); afterwards they hold
            # what exit_initialization_mode / do_step computed.
            self._initializing = True
            self.register_variable(Real("u", causality=Fmi2Causality.output,
                                        variability=Fmi2Variability.continuous,
                                        initial=Fmi2Initial.calculated,
                                        getter=lambda: self._law() if self._initializing else self.u))
            self.register_variable(Real("s_h", causality=Fmi2Causality.output,
                                        variability=Fmi2Variability.continuous,
                                        initial=Fmi2Initial.calculated,
                                        getter=lambda: self._schedule(0.0) if self._initializing else self.s_h))
            for name in ("k_theta", "k_dtheta", "k_psi0", "k_dpsi0", "s_h_start", "s_h_end", "t_ramp"):
                self.register_variable(Real(name, causality=Fmi2Causality.parameter,
                                            variability=Fmi2Variability.tunable))

        def _schedule(self, t):
            frac = min(max(t / self.t_ramp, 0.0), 1.0)
            return self.s_h_start + frac * (self.s_h_end - self.s_h_start)

        def _law(self):
            return -(self.k_theta * self.theta + self.k_dtheta * self.dtheta
                     + self.k_psi0 * (self.psi0 - self.psi0_ref) + self.k_dpsi0 * self.dpsi0)

        def exit_initialization_mode(self):
            self._initializing = False
            self.s_h = self._schedule(0.0)
            self.u = self._law()

        def do_step(self, current_time, step_size):
            self.s_h = self._schedule(current_time)
            self.u = self._law()
            return True
''')

_BUILT: dict[tuple, Path] = {}


def _build_pythonfmu(source: str, module_name: str, out_dir: Path) -> Path:
    from pythonfmu.builder import FmuBuilder

    out_dir.mkdir(parents=True, exist_ok=True)
    script = out_dir / f"{module_name}.py"
    script.write_text(source)
    return FmuBuilder.build_FMU(script, dest=out_dir, needsExecutionTool="false")


def toy_plant_fmu(base_dir: Path) -> Path:
    key = ("toy_plant",)
    if key not in _BUILT:
        _BUILT[key] = _build_pythonfmu(TOY_PLANT_SOURCE, "harness_test_toy_plant", base_dir / "toy_plant")
    return _BUILT[key]


def pd_controller_fmu(base_dir: Path) -> Path:
    key = ("pd_controller",)
    if key not in _BUILT:
        _BUILT[key] = _build_pythonfmu(PD_CONTROLLER_SOURCE, "harness_test_pd_controller",
                                       base_dir / "pd_controller")
    return _BUILT[key]


def stale_init_pd_controller_fmu(base_dir: Path) -> Path:
    """The PD controller as a naive pythonfmu slave writes it: u and s_h read 0 in
    Initialization Mode and get their values only in exit_initialization_mode
    (what our pythonfmu controller did before issue 10)."""
    key = ("stale_init_pd_controller",)
    if key not in _BUILT:
        source = PD_CONTROLLER_SOURCE.replace("self.s_h = 0.35", "self.s_h = 0.0")
        source = source.replace("getter=lambda: self._law() if self._initializing else self.u", "")
        source = source.replace("getter=lambda: self._schedule(0.0) if self._initializing else self.s_h", "")
        source = source.replace("class HarnessPdController", "class HarnessStaleInitPdController")
        assert "getter" not in source
        _BUILT[key] = _build_pythonfmu(source, "harness_test_stale_init_pd_controller",
                                       base_dir / "stale_init_pd_controller")
    return _BUILT[key]


def toy_closed_loop(dt, t_end, theta0=0.1, g=9.81, length=0.5, coupling=2.0, max_step=1e-3,
                    k=(-20.0, -4.0, 0.0, 0.0), s_h_start=0.35, s_h_end=0.6, t_ramp=10.0):
    """The toy plant under the PD law, sampled as the master does, in plain Python."""
    def rhs(x, u):
        th, ps, dth, dps = x
        return np.array([dth, dps, g / length * math.sin(th) - coupling * math.cos(th) * u, u])

    n_steps = int(math.ceil(t_end / dt - 1e-9))
    x = np.array([theta0, 0.0, 0.0, 0.0])
    psi0_ref = 0.0
    rows = []
    for n in range(n_steps + 1):
        t = n * dt
        s_h = s_h_start + min(max(t / t_ramp, 0.0), 1.0) * (s_h_end - s_h_start)
        u = -(k[0] * x[0] + k[1] * x[2] + k[2] * (x[1] - psi0_ref) + k[3] * x[3])
        rows.append((t, *x, u, s_h))
        if n == n_steps:
            break
        h_total = min(dt, t_end - t)
        m = max(1, math.ceil(h_total / max_step - 1e-9))
        h = h_total / m
        for _ in range(m):
            k1 = rhs(x, u)
            k2 = rhs(x + 0.5 * h * k1, u)
            k3 = rhs(x + 0.5 * h * k2, u)
            k4 = rhs(x + h * k3, u)
            x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        psi0_ref = 2.0 * (s_h - 0.35)
    return np.array(rows)


# Gains of HarnessPdController for the swap test on our plant: LQR at s_h = 0.62 m
# (Q = diag(1e4, 1e2, 10, 1), r = 1), stable along s_h in [0.6, 0.8] m, where
# the input gain b(s_h) keeps one sign (it crosses zero near 0.45 m).
PD_ON_SNAKE = dict(k_theta=-352.27, k_psi0=391.18, k_dtheta=-40.67, k_dpsi0=21.62,
                   s_h_start=0.6, s_h_end=0.8, t_ramp=2.0)


def pd_on_snake_model(model, params, x0, dt, t_end, rtol=1e-12):
    """HarnessPdController on the Python model, sampled as the master does.

    The PD law reads the plant's psi0_ref output, which at t_n reflects the
    s_h the plant held on the interval before (s_h(t_0) at the start).
    """
    from scipy.integrate import solve_ivp

    k = [params[n] for n in ("k_theta", "k_psi0", "k_dtheta", "k_dpsi0")]
    n_steps = int(math.ceil(t_end / dt - 1e-9))
    x = np.array(x0, dtype=float)

    def schedule(t):
        frac = min(max(t / params["t_ramp"], 0.0), 1.0)
        return params["s_h_start"] + frac * (params["s_h_end"] - params["s_h_start"])

    previous_s_h = schedule(0.0)
    rows = []
    for n in range(n_steps + 1):
        t = n * dt
        psi0_ref = model.psi0_ref(previous_s_h)
        s_h = schedule(t)
        u = -(k[0] * x[0] + k[1] * (x[1] - psi0_ref) + k[2] * x[2] + k[3] * x[3])
        rows.append((t, *x, u, s_h))
        if n == n_steps:
            break
        sol = solve_ivp(lambda _t, y: model.rhs(y, u, s_h), (t, min(t + dt, t_end)), x,
                        method="DOP853", rtol=rtol, atol=rtol)
        x = sol.y[:, -1]
        previous_s_h = s_h
    return np.array(rows)


def project_fmus(base_dir: Path, k: int = 5) -> tuple[Path, Path]:
    """Our plant and controller FMUs for passive joint k, built once per session."""
    key = ("project", k)
    if key not in _BUILT:
        from controller.fmu.build import build_controller_fmu
        from fmu_src.plant_fmu import build_plant_fmu

        out = base_dir / f"project_k{k}"
        _BUILT[key] = (Path(build_plant_fmu(out, k=k)), Path(build_controller_fmu(out, k=k)))
    return _BUILT[key]


def native_controller_fmu(base_dir: Path, k: int = 5) -> Path | None:
    """The native C controller FMU for passive joint k, built once per session (None while
    the project has no builder for it)."""
    key = ("native_controller", k)
    if key not in _BUILT:
        try:
            from controller.native_fmu import build_native_controller_fmu
        except ImportError:
            return None
        # the exact update: these tests hold it equal to the Python and pythonfmu
        # controllers, which use the exact update (the default build's lean one is
        # held equal to Python's lean update in tests/test_native_controller_fmu.py)
        _BUILT[key] = Path(build_native_controller_fmu(base_dir / f"project_k{k}", k=k, derivative="exact"))
    return _BUILT[key]


def renamed_toy_plant_fmu(base_dir: Path) -> Path:
    """The toy plant with its passive joint angle called ``passive_angle`` instead of ``theta``."""
    import re

    key = ("renamed_toy_plant",)
    if key not in _BUILT:
        source = re.sub(r"\btheta\b", "passive_angle", TOY_PLANT_SOURCE).replace(
            "class HarnessToyPlant", "class HarnessRenamedToyPlant")
        _BUILT[key] = _build_pythonfmu(source, "harness_test_renamed_toy_plant", base_dir / "renamed_toy_plant")
    return _BUILT[key]
