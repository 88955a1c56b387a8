"""Generate C from a CasADi function, compile it once, call it natively.

The compiled library is cached on disk under a key the caller supplies (a
hash of the model and of the structural controller settings) plus the
compiler command, so a second process finds it without generating code.
Calls go through ctypes straight into the generated entry point with
preallocated buffers (about a microsecond of overhead, against tens for a
casadi.Function call from Python).  Without a C compiler the CasADi virtual
machine evaluates the same function, with a warning.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = ["default_cache_dir", "find_compiler", "NativeFunction", "VirtualMachineFunction",
           "load_or_compile", "CompileError"]

# -O2 without -ffast-math and without FMA contraction: the compiled update
# then reproduces the virtual machine's arithmetic (tests compare to 1e-10).
COMPILE_FLAGS = ("-O2", "-ffp-contract=off", "-fPIC", "-shared")
_CASADI_INT = ctypes.c_longlong
_CASADI_REAL_P = ctypes.POINTER(ctypes.c_double)


class CompileError(RuntimeError):
    pass


def default_cache_dir() -> Path:
    """$SNAKE_ROLLING_CACHE, else $XDG_CACHE_HOME/snake_rolling, else ~/.cache/snake_rolling."""
    env = os.environ.get("SNAKE_ROLLING_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "snake_rolling"


def find_compiler() -> str | None:
    """$CC if set (and found), else gcc, else cc; None if there is none."""
    for candidate in (os.environ.get("CC"), "gcc", "cc"):
        if candidate:
            path = shutil.which(candidate)
            if path:
                return path
    return None


class NativeFunction:
    """A generated, compiled CasADi function called through ctypes.

    Inputs are dense float64 vectors; outputs are returned as numpy arrays
    that are reused by the next call (copy them to keep them).
    """

    def __init__(self, library_path, name: str, function: ca.Function | None = None):
        self.path = str(library_path)
        self.name = name
        self._lib = ctypes.CDLL(self.path)
        entry = getattr(self._lib, name)
        entry.restype = ctypes.c_int
        entry.argtypes = [ctypes.POINTER(_CASADI_REAL_P), ctypes.POINTER(_CASADI_REAL_P),
                          ctypes.POINTER(_CASADI_INT), _CASADI_REAL_P, ctypes.c_int]
        self._entry = entry
        n_in = getattr(self._lib, f"{name}_n_in")
        n_out = getattr(self._lib, f"{name}_n_out")
        n_in.restype = n_out.restype = _CASADI_INT
        self.n_in, self.n_out = int(n_in()), int(n_out())
        sparsity_in = getattr(self._lib, f"{name}_sparsity_in")
        sparsity_out = getattr(self._lib, f"{name}_sparsity_out")
        for fun in (sparsity_in, sparsity_out):
            fun.restype = ctypes.POINTER(_CASADI_INT)
            fun.argtypes = [_CASADI_INT]
        self.nnz_in = [self._nnz(sparsity_in(i)) for i in range(self.n_in)]
        self.nnz_out = [self._nnz(sparsity_out(i)) for i in range(self.n_out)]
        work = getattr(self._lib, f"{name}_work")
        work.argtypes = [ctypes.POINTER(_CASADI_INT)] * 4
        sizes = [_CASADI_INT() for _ in range(4)]
        if work(*[ctypes.byref(v) for v in sizes]):
            raise CompileError(f"{name}_work failed")
        sz_arg, sz_res, sz_iw, sz_w = (max(int(v.value), 1) for v in sizes)
        # Work arrays belong to this object, so instances never share state.
        self._iw = (_CASADI_INT * sz_iw)()
        self._w = (ctypes.c_double * sz_w)()
        self._inputs = [np.zeros(n) for n in self.nnz_in]
        self._outputs = [np.zeros(n) for n in self.nnz_out]
        self._arg = (_CASADI_REAL_P * max(sz_arg, self.n_in))()
        self._res = (_CASADI_REAL_P * max(sz_res, self.n_out))()
        for i, buf in enumerate(self._inputs):
            self._arg[i] = buf.ctypes.data_as(_CASADI_REAL_P)
        for i, buf in enumerate(self._outputs):
            self._res[i] = buf.ctypes.data_as(_CASADI_REAL_P)
        incref = getattr(self._lib, f"{name}_incref", None)
        if incref is not None:
            incref()
        checkout = getattr(self._lib, f"{name}_checkout", None)
        self._mem = int(checkout()) if checkout is not None else 0
        self._release = getattr(self._lib, f"{name}_release", None)
        self.function = function

    def __del__(self):
        release = getattr(self, "_release", None)
        if release is not None:
            release(self._mem)

    @staticmethod
    def _nnz(sp) -> int:
        # CasADi compressed column storage: [nrow, ncol, dense flag or colind..., row...]
        nrow, ncol = sp[0], sp[1]
        if sp[2] == 1:  # dense shortcut form
            return int(nrow * ncol)
        return int(sp[2 + ncol])

    def __call__(self, *args):
        for buf, value in zip(self._inputs, args):
            buf[:] = value
        if self._entry(self._arg, self._res, self._iw, self._w, self._mem):
            raise RuntimeError(f"native {self.name} returned an error")
        return self._outputs

    backend = "compiled"


class VirtualMachineFunction:
    """Same interface, evaluated by CasADi's virtual machine."""

    backend = "virtual machine"

    def __init__(self, function: ca.Function):
        self.function = function
        self.name = function.name()
        self.path = None

    def __call__(self, *args):
        outputs = self.function(*args)
        if self.function.n_out() == 1:  # CasADi returns a single output bare
            outputs = [outputs]
        return [np.asarray(v, dtype=float).reshape(-1) for v in outputs]


def _compiler_id(compiler: str) -> str:
    try:
        version = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        version = ""
    return f"{compiler}|{version.splitlines()[0] if version else ''}|{' '.join(COMPILE_FLAGS)}"


def library_name(name: str, key: str, compiler: str | None) -> str:
    digest = hashlib.sha256(f"{key}|{ca.__version__}|{_compiler_id(compiler) if compiler else ''}".encode())
    return f"{name}_{digest.hexdigest()[:20]}.so"


def compile_c(source_path: Path, library_path: Path, compiler: str) -> None:
    library_path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=str(library_path.parent))
    os.close(fd)
    cmd = [compiler, *COMPILE_FLAGS, str(source_path), "-o", tmp, "-lm"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        os.unlink(tmp)
        raise CompileError(f"{' '.join(cmd)} failed:\n{proc.stderr[-4000:]}")
    os.replace(tmp, library_path)  # atomic: concurrent processes see all or nothing


def generate_c(function: ca.Function, directory: Path, name: str) -> Path:
    """Write the C source of ``function`` (entry point ``name``) into directory."""
    directory.mkdir(parents=True, exist_ok=True)
    if function.name() != name:
        raise ValueError(f"function is called {function.name()!r}, expected {name!r}")
    generator = ca.CodeGenerator(f"{name}.c", {"with_header": False})
    generator.add(function)
    source = directory / f"{name}.c"
    fd, tmp = tempfile.mkstemp(suffix=".c", dir=str(directory))
    with os.fdopen(fd, "w") as fh:
        fh.write(generator.dump())
    os.replace(tmp, source)
    return source


def load_or_compile(build, name: str, key: str, cache_dir=None, backend: str = "auto",
                    search_dirs=()):
    """Native function for ``key``, compiling ``build()`` (a casadi.Function
    named ``name``) only when no cached library exists.

    backend: "auto" (compile if a C compiler exists, else VM with a warning),
    "compiled" (error without a compiler), "vm" (never compile).
    search_dirs: extra directories (e.g. a bundle) looked up before the cache.
    """
    if backend not in ("auto", "compiled", "vm"):
        raise ValueError(f"backend must be 'auto', 'compiled' or 'vm', got {backend!r}")
    if backend == "vm":
        return VirtualMachineFunction(build())
    compiler = find_compiler()
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    # A library shipped in a bundle was built by some compiler: accept it by
    # its compiler-independent name there.
    for directory in search_dirs:
        shipped = Path(directory) / library_name(name, key, None)
        if shipped.exists():
            try:
                return NativeFunction(shipped, name)
            except OSError as exc:  # e.g. another architecture
                warnings.warn(f"cannot load {shipped}: {exc}; rebuilding", RuntimeWarning)
    if compiler is None:
        if backend == "compiled":
            raise CompileError("no C compiler found (set CC or install gcc)")
        warnings.warn("no C compiler found (set CC or install gcc): the controller update runs in "
                      "CasADi's virtual machine, several times slower", RuntimeWarning, stacklevel=3)
        return VirtualMachineFunction(build())
    library = cache / library_name(name, key, compiler)
    if not library.exists():
        function = build()
        with tempfile.TemporaryDirectory(dir=str(_mkdir(cache))) as tmp:
            source = generate_c(function, Path(tmp), name)
            compile_c(source, library, compiler)
    return NativeFunction(library, name)


def _mkdir(path: Path) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    return path
