"""ctypes binding of the C core (controller/core/c/rolling_core.{c,h}): its signatures, declared once.

    lib = CoreLibrary.for_model(functions, n_horizon=15, kmax=5, bounded=False)  # gcc, cached
    core = CoreController(lib, ControllerSettings(), p=model.p)
    u, info = core.step(t, x)          # info: StepInfo of controller/rolling.py
    blob = core.get_state()            # bytes of RcState (memcpy); core.set_state(blob)

controller/rolling.RollingController (the library's run-time object) wraps
CoreController; the bench and the tests use both directly.  The library is
built from write_controller_sources with the flags of the FMU's strict build
(-Wall -Wextra -Wpedantic -Werror, no FMA contraction so it reproduces
CasADi's own arithmetic) and cached under native.default_cache_dir():
CoreLibrary.build by the hash of every generated source and the flags,
CoreLibrary.for_model by a key of the model's functions, the structure and
the text of every source that generates the C (known before generating, so a
cached core loads without CasADi code generation; the generated update is
~1 MB of C: ~20 s of gcc, once per structure).
"""
from __future__ import annotations

import ctypes
import functools
import hashlib
import math
import os
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from . import compiled as native
from .. import updates
from .codegen import C_SETTING_FIELDS, DEFAULT_DERIVATIVE, DERIVATIVES, write_controller_sources
from ..rolling import StepInfo
from ..settings import ControllerSettings, auto_dummy_weight
from ..step_rules import FALLBACK_REASONS

__all__ = ["CoreLibrary", "CoreController", "CoreError", "STRICT_FLAGS", "core_scenarios", "CORE_SCENARIOS",
           "RC_WARN_BACKWARDS"]

STRICT_FLAGS = ("-std=c99", "-O2", "-ffp-contract=off", "-fPIC", "-shared",
                "-Wall", "-Wextra", "-Wpedantic", "-Werror")
RC_OK, RC_DISCARD, RC_ERROR = 0, 1, -1
RC_WARN_BACKWARDS = 1  # RcStepOutput.warnings: t < t_last, U not advanced
# Everything whose text defines a core library's C (its cache key in for_model).
# (Of rolling.py only its table of lean updates enters the C: keyed by value.)
# Paths relative to the controller package (vendored under another name in the pythonfmu FMU).
_CORE_SOURCES = ("nmpc/cgmres.py", "nmpc/lean.py", "nmpc/gmres.py", "nmpc/rti.py", "schedule.py", "settings.py",
                 "nslqc.py", "model_functions.py", "core/codegen.py", "step_rules.py", "updates.py",
                 "core/c/rolling_core.c", "core/c/rolling_core.h", "core/c/rc_lean.c", "core/c/rc_lean.h")
_INT_FIELDS = ("mode", "model", "n_horizon", "kmax")


class CoreError(ValueError):
    """A setting the C core refused: .name is the setting, str() the message."""

    def __init__(self, name: str, message: str):
        super().__init__(message)
        self.name = name


class RcError(ctypes.Structure):
    _fields_ = [("name", ctypes.c_char * 32), ("message", ctypes.c_char * 256)]


class RcStepOutput(ctypes.Structure):
    _fields_ = [(n, ctypes.c_double) for n in ("u", "s_h", "psi0_ref", "s_h_rate", "residual",
                                                "gmres_residual", "solve_time")] + \
               [(n, ctypes.c_int) for n in ("fallback", "reason", "warnings", "lost", "lost_now", "warm_guard")]


# One ctypes type per size, made once: ctypes caches POINTER(T) for every T for good
# (ctypes._pointer_type_cache), so a fresh Structure class per controller leaked
# ~10 kB per controller created (measured: RollingController(...) 200 times).
@functools.lru_cache(maxsize=None)
def _state_type(n_u: int):
    """RcState of rolling_core.h (layout checked against the C sizeof at load)."""
    fields = [("magic", ctypes.c_uint32), ("size", ctypes.c_uint32), ("started", ctypes.c_int32),
              ("holding", ctypes.c_int32), ("U", ctypes.c_double * n_u), ("Udot", ctypes.c_double * n_u)]
    fields += [(n, ctypes.c_double) for n in ("t_last", "horizon_start", "hold_until", "u_last")]
    fields += [(n, ctypes.c_int64) for n in ("steps", "fallbacks", "fallback_steps")]
    fields += [("lost_at", ctypes.c_double), ("lost", ctypes.c_int32), ("reserved", ctypes.c_int32)]
    fields += [("warm_until", ctypes.c_double), ("warm_last", ctypes.c_double), ("warm_events", ctypes.c_int64),
               ("warm_growing", ctypes.c_int32), ("warm_reserved", ctypes.c_int32)]
    return type("RcState", (ctypes.Structure,), {"_fields_": fields})


MODEL_TABLE_MAX_POINTS = 256  # RC_MODEL_TABLE_MAX_POINTS (the layout is checked against C at load)


class RcModelTable(ctypes.Structure):
    """RcModelTable of rolling_core.h: the identified model as data (A column-major)."""
    _fields_ = [("n", ctypes.c_int32), ("reserved", ctypes.c_int32),
                ("s_h", ctypes.c_double * MODEL_TABLE_MAX_POINTS), ("psi0_d", ctypes.c_double * MODEL_TABLE_MAX_POINTS),
                ("A", (ctypes.c_double * 16) * MODEL_TABLE_MAX_POINTS),
                ("B", (ctypes.c_double * 4) * MODEL_TABLE_MAX_POINTS)]


@functools.lru_cache(maxsize=None)
def _settings_type(n_p: int):
    fields = [(n, ctypes.c_int if n in _INT_FIELDS else ctypes.c_double) for n in C_SETTING_FIELDS]
    return type("RcSettings", (ctypes.Structure,), {"_fields_": fields + [("p", ctypes.c_double * n_p)]})


def _compile(compiler: str, flags, files, library: Path) -> None:
    """gcc the core's sources into library (atomically: concurrent processes see all or nothing)."""
    fd, out = tempfile.mkstemp(suffix=".so", dir=str(library.parent))
    os.close(fd)
    cmd = [compiler, *flags, *map(str, files), "-o", out, "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        os.unlink(out)
        raise native.CompileError(f"{' '.join(cmd)} failed:\n{proc.stderr[-4000:]}")
    os.replace(out, library)


class CoreLibrary:
    """The compiled core for one structure, with its ctypes signatures (declared once here)."""

    def __init__(self, path, n_p: int, n_u: int, n_horizon: int, kmax: int, bounded: bool,
                 derivative: str = DEFAULT_DERIVATIVE, n_geometry: int = 0):
        self.path = Path(path)
        self.n_geometry = int(n_geometry)
        self.n_p, self.n_u, self.n_horizon, self.kmax, self.bounded = n_p, n_u, n_horizon, kmax, bounded
        self.derivative = derivative
        self.Settings = _settings_type(n_p)
        lib = self.lib = ctypes.CDLL(str(self.path))
        S, E, O = ctypes.POINTER(self.Settings), ctypes.POINTER(RcError), ctypes.POINTER(RcStepOutput)
        D = ctypes.POINTER(ctypes.c_double)
        vp = ctypes.c_void_p
        self.allocate = ctypes.CFUNCTYPE(vp, ctypes.c_size_t, ctypes.c_size_t)(("calloc", ctypes.CDLL(None)))
        self.release = ctypes.CFUNCTYPE(None, vp)(("free", ctypes.CDLL(None)))
        signatures = {
            "rc_settings_default": (None, [S]),
            "rc_validate": (ctypes.c_int, [S, E]),
            "rc_check_structure": (ctypes.c_int, [S, E]),
            "rc_reference": (ctypes.c_int, [S, ctypes.c_double, D, D, D]),
            "rc_solver_create": (vp, [S, vp, vp, E]),
            "rc_solver_create_model": (vp, [S, vp, vp, vp, E]),
            "rc_reference_model": (ctypes.c_int, [S, vp, ctypes.c_double, D, D, D]),
            "rc_model_table_parse": (ctypes.c_int, [ctypes.c_char_p, vp, E]),
            "rc_model_table_check": (ctypes.c_int, [vp, E]),
            "rc_model_table_eval": (None, [vp, ctypes.c_double, D, D, D]),
            "rc_sizeof_model_table": (ctypes.c_size_t, []),
            "rc_solver_free": (None, [vp]),
            "rc_solver_setup_time": (ctypes.c_double, [vp]),
            "rc_solver_heap_bytes": (ctypes.c_size_t, [vp]),
            "rc_solver_grid_intervals": (ctypes.c_int, [vp]),
            "rc_reset": (None, [vp, ctypes.c_void_p]),
            "rc_start": (ctypes.c_int, [vp, vp, ctypes.c_double, D, E]),
            "rc_step": (ctypes.c_int, [vp, vp, ctypes.c_double, D, O]),
            "rc_state_check": (ctypes.c_int, [vp]),
            "rc_sizeof_settings": (ctypes.c_size_t, []),
            "rc_sizeof_state": (ctypes.c_size_t, []),
            "rc_reason_name": (ctypes.c_char_p, [ctypes.c_int]),
            "rc_log_fallback": (ctypes.c_int, [ctypes.c_int64]),
            "rc_loss_indicator": (ctypes.c_double, [D]),
            "rc_warm_guard_rule": (None, [D]),
            "rc_auto_dummy_weight": (ctypes.c_double, [ctypes.c_double]),
            "rc_riccati": (None, [vp, ctypes.c_double, D, D]),
            "rc_nslqc_law": (ctypes.c_double, [vp, ctypes.c_double, D]),
            "rc_care": (ctypes.c_int, [D, D, D, ctypes.c_double, D]),
            "rc_derivative": (ctypes.c_char_p, []),
            "rc_solver_lean_table": (vp, [vp]),
            "rc_lean_table_eval": (None, [vp, ctypes.c_double, D]),
            "rc_lean_table_cells": (ctypes.c_int, [vp]),
            "rc_lean_table_build_time": (ctypes.c_double, [vp]),
            "rc_terminal_input": (None, [vp, vp, ctypes.c_double, D]),
        }
        for name, (restype, argtypes) in signatures.items():
            fn = getattr(lib, name)
            fn.restype, fn.argtypes = restype, argtypes
        if lib.rc_sizeof_settings() != ctypes.sizeof(self.Settings):
            raise RuntimeError(f"RcSettings layout mismatch: C {lib.rc_sizeof_settings()} bytes, "
                               f"ctypes {ctypes.sizeof(self.Settings)}")
        if lib.rc_derivative().decode() != derivative:
            raise RuntimeError(f"{self.path} was built with derivative {lib.rc_derivative().decode()!r}, "
                               f"not {derivative!r}")
        if lib.rc_sizeof_model_table() != ctypes.sizeof(RcModelTable):
            raise RuntimeError(f"RcModelTable layout mismatch: C {lib.rc_sizeof_model_table()} bytes, "
                               f"ctypes {ctypes.sizeof(RcModelTable)}")
        self.State = _state_type(n_u)
        self.state_size = int(lib.rc_sizeof_state())
        if self.state_size != ctypes.sizeof(self.State):
            raise RuntimeError(f"RcState layout mismatch: C {self.state_size} bytes, ctypes {ctypes.sizeof(self.State)}")

    @staticmethod
    def structure_key(model, n_horizon: int, kmax: int, bounded: bool, derivative: str) -> str:
        """Identifies the C a core library is built from, without generating it:
        the model's functions (not p: a run-time input), its constraints, the
        structure, CasADi's version and the text of every source (_CORE_SOURCES)."""
        import casadi
        digest = hashlib.sha256(model.graph_key().encode())
        if model.constraints is not None:
            digest.update(model.constraints.serialize().encode())
        # the update by its record: a name and its earlier code share one core
        digest.update(repr((tuple(model.constraint_messages), tuple(model.parameter_names), int(n_horizon),
                            int(kmax), bool(bounded), updates.resolve(derivative, "core"),
                            casadi.__version__)).encode())
        here = Path(__file__).resolve().parents[1]  # the controller package
        for name in _CORE_SOURCES:
            digest.update(name.encode() + (here / name).read_bytes())
        return digest.hexdigest()

    @classmethod
    def for_model(cls, model, n_horizon: int, kmax: int, bounded: bool, derivative: str = DEFAULT_DERIVATIVE,
                  cache_dir=None, search_dirs=(), compiler: str | None = None) -> "CoreLibrary":
        """The core for this model (ModelFunctions) and structure: from a search
        directory (e.g. a bundle's native/, named by structure_key alone), else
        the cache (named by the key and the compiler), else generated and
        compiled there.  Loading a cached core needs no C compiler."""
        if derivative not in DERIVATIVES:
            raise ValueError(f"derivative must be one of {DERIVATIVES} (the C core's updates), got {derivative!r}")
        key = cls.structure_key(model, n_horizon, kmax, bounded, derivative)
        shape = dict(n_p=int(np.asarray(model.p).size), n_u=(3 if bounded else 1) * int(n_horizon),
                     n_horizon=int(n_horizon), kmax=int(kmax), bounded=bool(bounded), derivative=derivative,
                     n_geometry=int(model.n_geometry))
        for directory in search_dirs:
            shipped = Path(directory) / cls.shipped_name(key)
            if shipped.exists():
                try:
                    return cls(shipped, **shape)
                except OSError:  # another platform's library: build here
                    pass
        compiler = compiler or native.find_compiler()
        cache = Path(cache_dir) if cache_dir is not None else native.default_cache_dir()
        if compiler is None:  # a core some compiler built for this key will do
            built = sorted(cache.glob(f"rolling_core_{key[:20]}_*.so"), key=lambda path: path.stat().st_mtime)
            if built:
                return cls(built[-1], **shape)
            raise native.CompileError("no C compiler found (set CC or install gcc): the controller step is "
                                      "the C core, compiled once per structure (docs/controller-core.md)")
        compiler_id = hashlib.sha256(" ".join((native._compiler_id(compiler), *STRICT_FLAGS)).encode()).hexdigest()
        library = cache / f"rolling_core_{key[:20]}_{compiler_id[:8]}.so"
        if not library.exists():
            cache.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=str(cache)) as tmp:
                files = write_controller_sources(tmp, model.k, n_horizon, kmax, bounded, model=model,
                                                 derivative=derivative)
                _compile(compiler, STRICT_FLAGS, files, library)
        return cls(library, **shape)

    @staticmethod
    def shipped_name(key: str) -> str:
        """A core library's file name in a bundle (compiler-independent)."""
        return f"rolling_core_{key[:20]}.so"

    @classmethod
    def build(cls, k: int = 5, n_horizon: int = 15, kmax: int = 5, bounded: bool = False,
              model=None, cache_dir=None, compiler: str | None = None,
              derivative: str = DEFAULT_DERIVATIVE, flags=STRICT_FLAGS) -> "CoreLibrary":
        """Generate the sources, compile them (strict flags unless given: the
        bench compares others) unless cached, load.  derivative: the update,
        core.codegen.DERIVATIVES."""
        flags = tuple(flags)
        compiler = compiler or native.find_compiler()
        if compiler is None:
            raise native.CompileError("no C compiler found (set CC or install gcc)")
        cache = Path(cache_dir) if cache_dir is not None else native.default_cache_dir()
        cache.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=str(cache)) as tmp:
            files = write_controller_sources(tmp, k, n_horizon, kmax, bounded, model=model, derivative=derivative)
            digest = hashlib.sha256(" ".join((compiler, *flags)).encode())
            for path in sorted(Path(tmp).iterdir()):
                digest.update(path.name.encode() + path.read_bytes())
            library = cache / f"rolling_core_{digest.hexdigest()[:20]}.so"
            if not library.exists():
                _compile(compiler, flags, files, library)
            header = (Path(tmp) / "rc_generated.h").read_text().splitlines()
            n_p = int(next(line.split()[2] for line in header if line.startswith("#define RC_NP ")))
            n_g = int(next(line.split()[2] for line in header if line.startswith("#define RC_NG ")))
        return cls(library, n_p, (3 if bounded else 1) * int(n_horizon), int(n_horizon), int(kmax), bool(bounded),
                   derivative, n_g)

    def log_event(self, count: int) -> bool:
        """The one log throttle (rc_log_fallback): log the count-th fallback / warm-guard event?"""
        return bool(self.lib.rc_log_fallback(int(count)))

    # -- settings -------------------------------------------------------------------------
    def warm_guard_rule(self) -> tuple[float, int, float]:
        """(RC_WARM_GUARD_GROWTH, RC_WARM_GUARD_COUNT, RC_WARM_GUARD_HOLD) of the C core."""
        rule = (ctypes.c_double * 3)()
        self.lib.rc_warm_guard_rule(rule)
        return float(rule[0]), int(rule[1]), float(rule[2])

    def settings(self, settings: ControllerSettings | None = None, p=None):
        """RcSettings from ControllerSettings (the defaults of rc_settings_default
        for None), p default the C defaults (the model's)."""
        out = self.Settings()
        self.lib.rc_settings_default(ctypes.byref(out))
        if settings is not None:
            for name in C_SETTING_FIELDS:
                value = (settings.mode_id if name == "mode" else settings.model_id if name == "model"
                         else getattr(settings, name))
                if name == "dummy_weight" and value is None:
                    value = auto_dummy_weight(settings.terminal_weight)
                if value is None:
                    raise ValueError(f"{name} must be set for the C core (None = model interval is Python only)")
                setattr(out, name, int(value) if name in _INT_FIELDS else float(value))
        if p is not None:
            p = np.asarray(p, dtype=float).reshape(-1)
            if p.size != self.n_p:
                raise ValueError(f"p must have {self.n_p} entries, got {p.size}")
            out.p[:] = p.tolist()
        return out

    def validate(self, c_settings) -> tuple[str, str] | None:
        """None if valid, else (setting name, message)."""
        err = RcError()
        if self.lib.rc_validate(ctypes.byref(c_settings), ctypes.byref(err)) == RC_OK:
            return None
        return err.name.decode(), err.message.decode()

    def reference(self, c_settings, t: float, model_table: RcModelTable | None = None):
        out = [ctypes.c_double() for _ in range(3)]
        table = ctypes.byref(model_table) if model_table is not None else None
        status = self.lib.rc_reference_model(ctypes.byref(c_settings), table, t, *[ctypes.byref(v) for v in out])
        if status != RC_OK:
            raise ValueError("reference needs finite schedule settings and time (and the table with "
                             "model = identified)")
        return tuple(v.value for v in out)

    def parse_model_table(self, text: str | bytes) -> RcModelTable:
        """The identified table from its CSV text (the core's parser and checks);
        CoreError(name "model_table") with the core's message if it is refused."""
        table, err = RcModelTable(), RcError()
        data = text.encode() if isinstance(text, str) else bytes(text)
        if self.lib.rc_model_table_parse(data, ctypes.byref(table), ctypes.byref(err)) != RC_OK:
            raise CoreError(err.name.decode(), err.message.decode())
        return table

    def model_table_eval(self, table: RcModelTable, s_h: float):
        """(psi0_d, A, B) of the table at s_h (the core's interpolation)."""
        A, B, psi = (ctypes.c_double * 16)(), (ctypes.c_double * 4)(), ctypes.c_double()
        self.lib.rc_model_table_eval(ctypes.byref(table), float(s_h), A, B, ctypes.byref(psi))
        return psi.value, np.array(A[:]).reshape(4, 4, order="F"), np.array(B[:])

    def care(self, A, B, Q, r):
        """(S, iterations) of the C CARE solver."""
        def buf(a):
            return (ctypes.c_double * a.size)(*np.asarray(a, dtype=float).reshape(-1, order="F"))
        S = (ctypes.c_double * 16)()
        iterations = self.lib.rc_care(buf(np.asarray(A)), buf(np.asarray(B)), buf(np.asarray(Q)), float(r), S)
        return np.array(S[:]).reshape(4, 4, order="F"), int(iterations)


class CoreController:
    """RollingController's step, computed by the C core (same call shape)."""

    def __init__(self, library: CoreLibrary, settings: ControllerSettings | None = None, p=None,
                 model_table: RcModelTable | None = None):
        """model_table: the identified table (CoreLibrary.parse_model_table), read by
        the core when settings.model is identified."""
        self.library = lib = library
        self.c_settings = lib.settings(settings, p)
        self.model_table = model_table
        err = RcError()
        table = ctypes.byref(model_table) if model_table is not None else None
        handle = lib.lib.rc_solver_create_model(ctypes.byref(self.c_settings), table,
                                                ctypes.cast(lib.allocate, ctypes.c_void_p),
                                                ctypes.cast(lib.release, ctypes.c_void_p), ctypes.byref(err))
        if not handle:
            raise CoreError(err.name.decode(), err.message.decode())
        self._solver = ctypes.c_void_p(handle)
        self._state = lib.State()
        self._x = (ctypes.c_double * 4)()
        self._out = RcStepOutput()
        self.reset()

    def __del__(self):
        solver = getattr(self, "_solver", None)
        if solver:
            self.library.lib.rc_solver_free(solver)
            self._solver = None

    @property
    def setup_time(self) -> float:
        return float(self.library.lib.rc_solver_setup_time(self._solver))

    @property
    def heap_bytes(self) -> int:
        return int(self.library.lib.rc_solver_heap_bytes(self._solver))

    @property
    def grid_intervals(self) -> int:
        return int(self.library.lib.rc_solver_grid_intervals(self._solver))

    def reset(self) -> None:
        self.library.lib.rc_reset(self._solver, ctypes.byref(self._state))

    def start(self, t0: float, x0) -> None:
        self._x[:] = [float(v) for v in x0]
        err = RcError()
        if self.library.lib.rc_start(self._solver, ctypes.byref(self._state), float(t0), self._x,
                                     ctypes.byref(err)) != RC_OK:
            raise ValueError(err.message.decode())

    def step(self, t: float, x):
        """(u, StepInfo); the status (RC_OK / RC_DISCARD / RC_ERROR) is info-side: .status."""
        self._x[:] = [float(v) for v in x]
        self.status = self.library.lib.rc_step(self._solver, ctypes.byref(self._state), float(t), self._x,
                                                ctypes.byref(self._out))
        o = self._out
        if self.status == RC_ERROR:
            raise ValueError(f"controller step needs a finite time, got t = {t}")
        reason = FALLBACK_REASONS[o.reason - 1] if o.reason else None
        return o.u, StepInfo(o.solve_time, o.residual, bool(o.fallback), o.s_h, o.psi0_ref, o.gmres_residual,
                             reason, bool(o.lost), bool(o.warm_guard))

    def last_output(self) -> RcStepOutput:
        return self._out

    @property
    def stepped_backwards(self) -> bool:
        """The last step's t was before the previous one (U not advanced)."""
        return bool(self._out.warnings & RC_WARN_BACKWARDS)

    # -- state: the raw RcState bytes ---------------------------------------------------------
    def get_state(self) -> bytes:
        return ctypes.string_at(ctypes.addressof(self._state), ctypes.sizeof(self._state))

    def set_state(self, blob: bytes) -> None:
        if len(blob) != self.library.state_size:
            raise ValueError(f"state has {len(blob)} bytes, this build's RcState {self.library.state_size}")
        candidate = ctypes.create_string_buffer(bytes(blob), len(blob))
        if self.library.lib.rc_state_check(candidate) != RC_OK:
            raise ValueError("state was not made by this build (magic/size)")
        ctypes.memmove(ctypes.addressof(self._state), candidate, len(blob))

    @property
    def state(self):
        """The live RcState (ctypes structure: .U, .steps, .fallbacks, ...)."""
        return self._state

    @property
    def fallback_count(self) -> int:
        return int(self._state.fallbacks)

    @property
    def control_lost(self) -> bool:
        return bool(self._state.lost)

    @property
    def warm_guard_events(self) -> int:
        return int(self._state.warm_events)

    @property
    def control_lost_at(self) -> float | None:
        return float(self._state.lost_at) if self._state.lost else None

    def loss_indicator(self, x) -> float:
        """rc_loss_indicator (the C side of rolling.loss_indicator)."""
        self._x[:] = [float(v) for v in x]
        return float(self.library.lib.rc_loss_indicator(self._x))

    def riccati(self, t: float):
        S, dS = (ctypes.c_double * 16)(), (ctypes.c_double * 16)()
        self.library.lib.rc_riccati(self._solver, float(t), S, dS)
        return np.array(S[:]).reshape(4, 4, order="F"), np.array(dS[:]).reshape(4, 4, order="F")

    # -- the lean update's geometry table (built at rc_solver_create from p) -------------------
    def geometry_table(self, s_h) -> np.ndarray:
        """[G; dG/ds_h] of the C table at each s_h (2 NG x n); NaN in an exact build."""
        s_h = np.atleast_1d(np.asarray(s_h, dtype=float))
        table = self.library.lib.rc_solver_lean_table(self._solver)
        n_out = 2 * int(self.library.n_geometry)
        out = np.empty((n_out, s_h.size))
        buf = (ctypes.c_double * n_out)()
        for j, s in enumerate(s_h):
            self.library.lib.rc_lean_table_eval(table, float(s), buf)
            out[:, j] = buf[:]
        return out

    @property
    def table_cells(self) -> int:
        return int(self.library.lib.rc_lean_table_cells(self.library.lib.rc_solver_lean_table(self._solver)))

    @property
    def table_build_time(self) -> float:
        """s, thread CPU of building the geometry table (part of setup_time)."""
        return float(self.library.lib.rc_lean_table_build_time(self.library.lib.rc_solver_lean_table(self._solver)))

    def nslqc_law(self, t: float, x) -> float:
        self._x[:] = [float(v) for v in x]
        return float(self.library.lib.rc_nslqc_law(self._solver, float(t), self._x))

    def terminal_input(self, t: float) -> np.ndarray:
        """The update's terminal input at t for the live state (rc_terminal_input): 2 x 16."""
        out = (ctypes.c_double * 32)()
        self.library.lib.rc_terminal_input(self._solver, ctypes.byref(self._state), float(t), out)
        return np.array(out[:]).reshape(2, 16)



CORE_SCENARIOS = ("nslqc_fig12", "nmpc_fig13", "defaults", "perturbed_start", "disturbance", "disturbance_fall",
                  "nan_measurement", "terminal_weight_1", "hold", "bounded", "bounded_terminal")


def core_scenarios(functions) -> dict:
    """{name: (settings, x0, events)} of the C-core-versus-Python comparisons
    (tests/test_rolling_core.py, python -m controller.bench): events maps a
    step index (1 ms) to a callable x -> measured x (see lockstep)."""
    psi0 = functions.psi0_ref(ControllerSettings().s_h_start)
    nan_step = 3000
    disturbance_step = 5000
    perturbed = np.array([0.02, psi0 - 0.05, 0.0, 0.0])
    table = {
        "nslqc_fig12": (ControllerSettings.paper_nslqc(1e7), None, {}),
        "nmpc_fig13": (ControllerSettings.paper_nmpc(), None, {}),
        "defaults": (ControllerSettings(), None, {}),
        "perturbed_start": (ControllerSettings(terminal_weight=1.0), perturbed, {}),
        # theta set to 0.2 rad at 5 s: recovered (one rejection and restart, then
        # a second one); 0.5 rad (the size) is beyond what the NMPC
        # recovers from at 5 s (controller/README.md: -0.4 .. +0.3): the robot
        # falls, and the loops are compared until then (lockstep's stop_theta)
        "disturbance": (ControllerSettings(terminal_weight=1.0), None,
                        {disturbance_step: lambda x: np.array([0.2, *x[1:]])}),
        "disturbance_fall": (ControllerSettings(terminal_weight=1.0), None,
                             {disturbance_step: lambda x: np.array([0.5, *x[1:]])}),
        "nan_measurement": (ControllerSettings.paper_nmpc(), None,
                            {nan_step: lambda x: np.array([x[0], math.nan, x[2], x[3]])}),
        "terminal_weight_1": (ControllerSettings(terminal_weight=1.0), None, {}),
        # rejections by a tight residual limit, each followed by 20 ms of the NSLQC law
        # (4 rejections, 80 fallback steps in 10 s; recovered)
        "hold": (ControllerSettings(terminal_weight=1.0, fallback_residual=50.0, fallback_hold=0.02), None, {}),
        # the bounded variant (dummy input), its own build: the paper's run with
        # u_max = 3, and the perturbed start with the terminal cost (README)
        "bounded": (ControllerSettings.paper_nmpc(u_max=3.0), None, {}),
        "bounded_terminal": (ControllerSettings(terminal_weight=1.0, u_max=10.0, dummy_weight=100.0),
                             perturbed, {}),
    }
    return table
