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
        from controller.fmu.pythonfmu_build import build_controller_fmu
        from fmu_src.plant.build import build_plant_fmu

        out = base_dir / f"project_k{k}"
        _BUILT[key] = (Path(build_plant_fmu(out, k=k)), Path(build_controller_fmu(out, k=k)))
    return _BUILT[key]


def native_controller_fmu(base_dir: Path, k: int = 5) -> Path | None:
    """The native C controller FMU for passive joint k, built once per session (None while
    the project has no builder for it)."""
    key = ("native_controller", k)
    if key not in _BUILT:
        try:
            from controller.fmu.native_build import build_native_controller_fmu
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


# ---------------------------------------------------------------------------
# FMI 3.0 editions of the toys, built from C (tests/fmi3_toys/toy_fmi3.c)
# ---------------------------------------------------------------------------
# (name, value reference, type, causality, variability, initial, start); FMI 3.0
# value references are unique across types.  Same names, defaults and laws as
# the pythonfmu toys above.
FMI3_TOY_VARIABLES = {
    "HarnessToyPlant3": [
        ("u", 1, "Float64", "input", "continuous", None, 0.0),
        ("s_h", 2, "Float64", "input", "continuous", None, 0.35),
        ("theta", 3, "Float64", "output", "continuous", "exact", 0.0),
        ("psi0", 4, "Float64", "output", "continuous", "exact", 0.0),
        ("dtheta", 5, "Float64", "output", "continuous", "exact", 0.0),
        ("dpsi0", 6, "Float64", "output", "continuous", "exact", 0.0),
        ("psi0_ref", 7, "Float64", "output", "continuous", "calculated", None),
        ("g", 8, "Float64", "parameter", "tunable", "exact", 9.81),
        ("length", 9, "Float64", "parameter", "tunable", "exact", 0.5),
        ("coupling", 10, "Float64", "parameter", "tunable", "exact", 2.0),
        ("max_step", 11, "Float64", "parameter", "tunable", "exact", 1e-3),
        ("der(theta)", 12, "Float64", "local", "continuous", "calculated", None),
        ("der(psi0)", 13, "Float64", "local", "continuous", "calculated", None),
        ("der(dtheta)", 14, "Float64", "local", "continuous", "calculated", None),
        ("der(dpsi0)", 15, "Float64", "local", "continuous", "calculated", None),
    ],
    "HarnessPdController3": [
        ("theta", 1, "Float64", "input", "continuous", None, 0.0),
        ("psi0", 2, "Float64", "input", "continuous", None, 0.0),
        ("dtheta", 3, "Float64", "input", "continuous", None, 0.0),
        ("dpsi0", 4, "Float64", "input", "continuous", None, 0.0),
        ("psi0_ref", 5, "Float64", "input", "continuous", None, 0.0),
        ("u", 6, "Float64", "output", "continuous", "calculated", None),
        ("s_h", 7, "Float64", "output", "continuous", "calculated", None),
        ("k_theta", 8, "Float64", "parameter", "tunable", "exact", -20.0),
        ("k_dtheta", 9, "Float64", "parameter", "tunable", "exact", -4.0),
        ("k_psi0", 10, "Float64", "parameter", "tunable", "exact", 0.0),
        ("k_dpsi0", 11, "Float64", "parameter", "tunable", "exact", 0.0),
        ("s_h_start", 12, "Float64", "parameter", "tunable", "exact", 0.35),
        ("s_h_end", 13, "Float64", "parameter", "tunable", "exact", 0.6),
        ("t_ramp", 14, "Float64", "parameter", "tunable", "exact", 10.0),
        ("fallbacks", 15, "Int32", "output", "discrete", "calculated", None),
    ],
}
FMI3_TOY_SOURCE = Path(__file__).parent / "fmi3_toys" / "toy_fmi3.c"


def _fmi3_header(name: str, token: str) -> str:
    variables = FMI3_TOY_VARIABLES[name]
    n_vr = max(v[1] for v in variables) + 1
    starts = ["0.0"] * n_vr
    names = ['"?"'] * n_vr
    lines = [f'#define INSTANTIATION_TOKEN "{token}"', f"#define N_VR {n_vr}"]
    for var_name, vr, _, _, _, _, start in variables:
        if not var_name.startswith("der("):
            lines.append(f"#define VR_{var_name} {vr}")
        names[vr] = f'"{var_name}"'
        if start is not None:
            starts[vr] = repr(float(start))
    if not any(v[0] == "fallbacks" for v in variables):
        lines.append("#define VR_fallbacks 0")
    lines.append("#define START_VALUES {" + ", ".join(starts) + "}")
    lines.append("static const char *const VARIABLE_NAMES[N_VR] = {" + ", ".join(names) + "};")
    return "\n".join(lines) + "\n"


def _fmi3_model_description(name: str, token: str, model_exchange: bool) -> str:
    variables = FMI3_TOY_VARIABLES[name]
    by_name = {v[0]: v[1] for v in variables}
    rows = ['    <Float64 name="time" valueReference="0" causality="independent" variability="continuous"/>']
    for var_name, vr, var_type, causality, variability, initial, start in variables:
        attrs = f'name="{var_name}" valueReference="{vr}" causality="{causality}" variability="{variability}"'
        if initial is not None and causality != "input":
            attrs += f' initial="{initial}"'
        if var_name.startswith("der("):
            attrs += f' derivative="{by_name[var_name[4:-1]]}"'
        if start is not None:
            attrs += f' start="{start!r}"'
        rows.append(f"    <{var_type} {attrs}/>")
    outputs = [v[1] for v in variables if v[3] == "output"]
    derivatives = [v[1] for v in variables if v[0].startswith("der(")]
    initial_unknowns = [v[1] for v in variables
                        if v[5] == "calculated" and (v[3] == "output" or v[0].startswith("der("))]
    structure = ([f'    <Output valueReference="{vr}"/>' for vr in outputs]
                 + [f'    <ContinuousStateDerivative valueReference="{vr}"/>' for vr in derivatives]
                 + [f'    <InitialUnknown valueReference="{vr}"/>' for vr in initial_unknowns])
    me = f'  <ModelExchange modelIdentifier="{name}"/>\n' if model_exchange else ""
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="3.0" modelName="{name}" instantiationToken="{token}"
  description="FMI 3.0 toy of the harness tests" generationTool="tests/test_harness_support.py">
{me}  <CoSimulation modelIdentifier="{name}" canHandleVariableCommunicationStepSize="true"/>
  <LogCategories>
    <Category name="logEvents"/>
    <Category name="logStatusError"/>
  </LogCategories>
  <DefaultExperiment startTime="0" stopTime="2" stepSize="0.01"/>
  <ModelVariables>
{chr(10).join(rows)}
  </ModelVariables>
  <ModelStructure>
{chr(10).join(structure)}
  </ModelStructure>
</fmiModelDescription>
"""


def _build_fmi3_toy(name: str, out_dir: Path) -> Path:
    """Compile the toy's C for this platform and zip it with its model description."""
    import hashlib
    import re
    import subprocess
    import zipfile

    import fmpy
    from fmpy import platform_tuple, sharedLibraryExtension

    out_dir.mkdir(parents=True, exist_ok=True)
    headers = Path(fmpy.__file__).parent / "c-code"
    model_exchange = name == "HarnessToyPlant3"
    define = "TOY_PLANT" if model_exchange else "TOY_CONTROLLER"
    token = "{" + hashlib.sha1((FMI3_TOY_SOURCE.read_text() + repr(FMI3_TOY_VARIABLES[name])).encode())\
        .hexdigest()[:32] + "}"
    (out_dir / "toy_vrs.h").write_text(_fmi3_header(name, token))
    flags = ["-O2", "-fPIC", "-Wall", f"-D{define}", f"-I{headers}", f"-I{out_dir}"]
    obj = out_dir / "toy.o"
    subprocess.run(["gcc", *flags, "-c", str(FMI3_TOY_SOURCE), "-o", str(obj)], check=True)
    # fmpy looks up every function of fmi3Functions.h: the ones the toy has no use
    # for return fmi3Error (or NULL), as FMI 3.0.1 asks
    declared = re.findall(r"typedef\s+[^;(]*?\b(fmi3\w+)TYPE\s*\(", (headers / "fmi3FunctionTypes.h").read_text())
    defined = set(re.findall(r"\bT\s+(fmi3\w+)$", subprocess.run(["nm", str(obj)], capture_output=True, text=True,
                                                                  check=True).stdout, re.M))
    stubs = []
    for function in sorted(set(declared) - defined):
        if "Instantiate" in function:
            stubs.append(f"void *{function}(void) {{ return 0; }}")
        elif function == "fmi3FreeInstance":
            stubs.append(f"void {function}(void) {{ }}")
        else:
            stubs.append(f"int {function}(void) {{ return 3; /* fmi3Error */ }}")
    (out_dir / "stubs.c").write_text("\n".join(stubs) + "\n")
    binary = out_dir / (name + sharedLibraryExtension)
    subprocess.run(["gcc", "-shared", "-fPIC", "-O2", str(obj), str(out_dir / "stubs.c"), "-o", str(binary), "-lm"],
                   check=True)
    fmu = out_dir / f"{name}.fmu"
    with zipfile.ZipFile(fmu, "w") as zf:
        zf.writestr("modelDescription.xml", _fmi3_model_description(name, token, model_exchange))
        zf.write(binary, f"binaries/{platform_tuple}/{binary.name}")
    return fmu


def fmi3_toy_plant_fmu(base_dir: Path) -> Path:
    """The toy plant as an FMI 3.0 FMU (Co-Simulation and Model Exchange)."""
    key = ("fmi3_toy_plant",)
    if key not in _BUILT:
        _BUILT[key] = _build_fmi3_toy("HarnessToyPlant3", base_dir / "fmi3_toy_plant")
    return _BUILT[key]


def fmi3_pd_controller_fmu(base_dir: Path) -> Path:
    """The PD controller as an FMI 3.0 Co-Simulation FMU."""
    key = ("fmi3_pd_controller",)
    if key not in _BUILT:
        _BUILT[key] = _build_fmi3_toy("HarnessPdController3", base_dir / "fmi3_pd_controller")
    return _BUILT[key]
