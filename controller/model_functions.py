"""The controller's view of the model: a few CasADi functions and numbers.

Taken either from a live model object (fmu_src/CONTRACT.md: ``model.sym``
functions, ``model.p``, ``model.k``) or from a bundle directory of
serialised functions, so the runtime never imports the project's model
package (the controller FMU carries only this directory and the bundle).
"""
from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

__all__ = ["ModelFunctions"]

# Functions of the model contract the controllers use.
_FUNCTION_NAMES = ("geometry", "dynamics", "ode", "linearize", "s_h_range")
_META_FILE = "model.json"


@dataclass(frozen=True)
class ModelFunctions:
    geometry: ca.Function      # (s_h, p) -> G
    dynamics: ca.Function      # (x, u, G, p) -> xdot
    ode: ca.Function           # (x, u, s_h, p) -> xdot
    linearize: ca.Function     # (s_h, p) -> (A, B) at x = [0, psi0_d, 0, 0], u = 0
    s_h_range: ca.Function     # (p) -> [k*l0, 2*pi*r_c]
    p: np.ndarray              # numeric parameter vector
    k: int                     # passive joint index
    g_psi0_ref: int            # index of psi0_d(s_h) in G
    parameter_names: tuple = ()
    constraints: ca.Function | None = None   # (p) -> c, valid iff every c_i > 0
    constraint_messages: tuple = ()

    # -- construction -------------------------------------------------------------
    @classmethod
    def from_model(cls, model) -> "ModelFunctions":
        """From a model object following fmu_src/CONTRACT.md (e.g. SnakeModel)."""
        if isinstance(model, ModelFunctions):
            return model
        sym = model.sym
        p = np.asarray(model.p, dtype=float).reshape(-1)
        index = getattr(sym, "G_PSI0_REF", None)
        module = sys.modules.get(type(model).__module__)
        if index is None and module is not None:
            index = getattr(module, "G_PSI0_REF", None)
        names = tuple(getattr(module, "PARAMETER_NAMES", ())) if module is not None else ()
        out = cls(sym.geometry, sym.dynamics, sym.ode, sym.linearize, sym.s_h_range,
                  p, int(getattr(model, "k", getattr(sym, "k", 0))),
                  -1 if index is None else int(index), names,
                  getattr(sym, "constraints", None), tuple(getattr(sym, "CONSTRAINT_MESSAGES", ())))
        return out._checked(getattr(sym, "psi0_ref", None))

    def _checked(self, psi0_ref_function=None) -> "ModelFunctions":
        """Check p against the model's constraints, and verify (or find) the
        psi0_d entry of G against psi0_ref(s_h, p)."""
        if self.constraints is not None:
            ok = np.asarray(self.constraints(self.p)).reshape(-1)
            failed = [self.constraint_messages[i] if i < len(self.constraint_messages) else f"constraint {i}"
                      for i, flag in enumerate(ok) if not flag > 0]
            if failed:
                raise ValueError("invalid robot parameters: " + "; ".join(failed))
        lo, hi = self.s_h_range_values
        probes = [lo + (hi - lo) * f for f in (0.2, 0.5, 0.8)]
        G = np.column_stack([np.asarray(self.geometry(s, self.p)).reshape(-1) for s in probes])
        if psi0_ref_function is not None:
            want = np.array([float(psi0_ref_function(s, self.p)) for s in probes])
            if not (0 <= self.g_psi0_ref < G.shape[0]) or not np.allclose(G[self.g_psi0_ref], want, atol=1e-12):
                matches = [i for i in range(G.shape[0]) if np.allclose(G[i], want, atol=1e-12)]
                if not matches:
                    raise ValueError("model geometry G has no entry equal to psi0_ref(s_h, p)")
                object.__setattr__(self, "g_psi0_ref", matches[-1])
        elif not (0 <= self.g_psi0_ref < G.shape[0]):
            raise ValueError(f"g_psi0_ref = {self.g_psi0_ref} is not an index of G (size {G.shape[0]})")
        return self

    # -- numbers ------------------------------------------------------------------
    @property
    def s_h_range_values(self) -> tuple[float, float]:
        lo, hi = np.asarray(self.s_h_range(self.p)).reshape(-1)
        return float(lo), float(hi)

    @property
    def n_geometry(self) -> int:
        return int(self.geometry.size1_out(0))

    def psi0_ref(self, s_h: float) -> float:
        return float(np.asarray(self.geometry(s_h, self.p)).reshape(-1)[self.g_psi0_ref])

    def graph_key(self) -> str:
        """Hash of the functions alone (not p): for code whose p is an input."""
        cached = self.__dict__.get("_graph_key")
        if cached is None:
            digest = hashlib.sha256()
            for name in _FUNCTION_NAMES:
                digest.update(getattr(self, name).serialize().encode())
            digest.update(f"{self.k}:{self.g_psi0_ref}".encode())
            cached = self.__dict__["_graph_key"] = digest.hexdigest()  # frozen dataclass: memo only
        return cached

    def key(self) -> str:
        """Hash of the functions and the parameter vector (for compile caches)."""
        cached = self.__dict__.get("_key")
        if cached is not None:
            return cached
        digest = hashlib.sha256()
        for name in _FUNCTION_NAMES:
            digest.update(getattr(self, name).serialize().encode())
        digest.update(np.asarray(self.p, dtype="<f8").tobytes())
        digest.update(f"{self.k}:{self.g_psi0_ref}".encode())
        object.__setattr__(self, "_key", digest.hexdigest())  # frozen dataclass: memo only
        return self.__dict__["_key"]

    # -- bundle I/O -------------------------------------------------------------------
    def save(self, directory) -> None:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        for name in _FUNCTION_NAMES:
            getattr(self, name).save(str(directory / f"{name}.casadi"))
        if self.constraints is not None:
            self.constraints.save(str(directory / "constraints.casadi"))
        meta = {"p": [float(v) for v in self.p], "k": self.k, "g_psi0_ref": self.g_psi0_ref,
                "parameter_names": list(self.parameter_names),
                "constraint_messages": list(self.constraint_messages)}
        (directory / _META_FILE).write_text(json.dumps(meta, indent=1))

    @classmethod
    def load(cls, directory) -> "ModelFunctions":
        directory = Path(directory)
        meta = json.loads((directory / _META_FILE).read_text())
        functions = {name: ca.Function.load(str(directory / f"{name}.casadi")) for name in _FUNCTION_NAMES}
        constraints_file = directory / "constraints.casadi"
        return cls(p=np.asarray(meta["p"], dtype=float), k=int(meta["k"]),
                   g_psi0_ref=int(meta["g_psi0_ref"]),
                   parameter_names=tuple(meta.get("parameter_names", ())),
                   constraints=ca.Function.load(str(constraints_file)) if constraints_file.exists() else None,
                   constraint_messages=tuple(meta.get("constraint_messages", ())), **functions)._checked()

    def with_parameters(self, p=None, **by_name) -> "ModelFunctions":
        """Copy with another parameter vector (by vector or by name)."""
        new_p = np.array(self.p if p is None else p, dtype=float).reshape(-1)
        if new_p.size != self.p.size:
            raise ValueError(f"parameter vector must have {self.p.size} entries, got {new_p.size}")
        for name, value in by_name.items():
            if name not in self.parameter_names:
                raise ValueError(f"unknown model parameter {name!r}; known: {list(self.parameter_names)}")
            new_p[self.parameter_names.index(name)] = float(value)
        return ModelFunctions(self.geometry, self.dynamics, self.ode, self.linearize, self.s_h_range,
                              new_p, self.k, self.g_psi0_ref, self.parameter_names,
                              self.constraints, self.constraint_messages)._checked()
