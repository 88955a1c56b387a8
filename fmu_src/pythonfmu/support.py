"""What a pythonfmu 0.7 slave of this project needs beyond pythonfmu (docs/pythonfmu.md).

Run time: each pythonfmu FMU (the controller, the multibody plant) carries a
copy of this file in its ``resources/`` as ``<slave script>_support.py``
beside ``<slave script>_impl.py`` (the slave); the per-build name keeps two
builds apart in one host process.  It imports only the standard library and
pythonfmu, so it runs in any host interpreter.  The harness imports
``guard_pythonfmu_exit`` from here for the pythonfmu FMUs it loads.

* ``PythonFmuSlave``: the slave base class.  It leaves the host's import
  system as it found it, guards the process exit, registers variables without
  a reference cycle through the instance, completes the model description
  (units, ModelStructure) and restores FMU states with a rollback.
* ``serialize_entry_points``: one lock per FMU around the slave's FMI
  methods, and exceptions that reach pythonfmu without corrupting reference
  counts.
"""
from __future__ import annotations

import atexit
import ctypes
import functools
import os
import sys
import weakref
from pathlib import Path
from xml.etree.ElementTree import Element, SubElement

from pythonfmu import Fmi2Causality, Fmi2Initial, Fmi2Slave, Real
from pythonfmu.enums import Fmi2Status

# Exceptions a restore may raise on a malformed or foreign state: the instance rolls back.
STATE_ERRORS = (ValueError, TypeError, KeyError, ArithmeticError)
_EXIT_GUARDED_BINARIES: set[str] = set()


def guard_pythonfmu_exit(binary) -> None:
    """Release pythonfmu's global interpreter state before the process exits.

    pythonfmu 0.7 keeps a static std::shared_ptr<PyState> and resets it from
    a library destructor that runs after the C++ static destructors freed it:
    a write into freed memory at exit ("corrupted double-linked list" in
    about half of the NMPC co-simulations).  Its exported
    finalizePythonInterpreter() resets the pointer early; from a Python
    atexit hook (before the C exit handlers) the destructors then find it
    empty.  In a Python host PyState's worker thread has already ended
    (Python was initialised), so this neither finalises nor blocks.  The
    handle held here also keeps an importer's freeInstance from unloading
    the library.  Once per binary and process.
    """
    binary = str(binary)
    if binary in _EXIT_GUARDED_BINARIES:
        return
    finalize = getattr(ctypes.CDLL(binary), "finalizePythonInterpreter", None)
    if finalize is not None:
        finalize.argtypes, finalize.restype = [], None
        atexit.register(finalize)
    _EXIT_GUARDED_BINARIES.add(binary)


def undo_pythonfmu_import_side_effects(resources) -> None:
    """Leave the host's import system as it was before this FMU.

    pythonfmu puts the resources folder first on sys.path for good, so the
    copy of pythonfmu in it becomes the process's ``pythonfmu`` (its builder
    then looks for binaries in a folder fmpy deletes).  The slave modules keep
    their own references to what they imported, so both can go.
    """
    folder = os.path.normpath(str(resources))
    sys.path[:] = [p for p in sys.path if os.path.normpath(p) != folder]
    embedded = sys.modules.get("pythonfmu")
    origin = getattr(embedded, "__file__", None)
    if origin and os.path.normpath(origin).startswith(folder + os.sep):
        for name in [n for n in sys.modules if n == "pythonfmu" or n.startswith("pythonfmu.")]:
            del sys.modules[name]


def serialize_entry_points(slave_class, names, lock) -> None:
    """Wrap the slave's FMI methods ``names``: calls take turns on ``lock``, and
    an exception reaches pythonfmu without corrupting reference counts.

    pythonfmu 0.7 (PySlaveInstance::handle_py_exception) releases its
    references to the slave class, the instance and its log queue when a
    call raises, and its destructor releases them again: the host then
    crashes at the next garbage collection.  One extra reference per escaping
    exception makes the count come out exact when the instance is freed.
    (An exception still becomes fmi2Fatal: the slaves log errors instead.)
    """
    def entry_point(method):
        @functools.wraps(method)
        def guarded(self, *args, **kwargs):
            try:
                with lock:
                    return method(self, *args, **kwargs)
            except BaseException:
                for obj in (self, type(self), self.log_queue):
                    ctypes.pythonapi.Py_IncRef(ctypes.py_object(obj))
                raise
        return guarded

    for name in names:
        setattr(slave_class, name, entry_point(getattr(slave_class, name)))


def held_weakly(slave, function):
    """``function(slave, *args)`` as a callable that does not keep the slave alive.

    pythonfmu frees an instance by dropping its reference (fmi2FreeInstance
    calls nothing in Python).  A getter or setter that holds the slave makes
    a cycle (slave -> vars -> accessor -> slave), so a freed instance and all
    it owns (the controller, the MuJoCo model) stayed until Python's cyclic
    collector ran: RSS grew ~10-40 KiB per instantiate/free cycle (measured
    on the controller).  ``function`` itself must not hold the slave either.
    """
    ref = weakref.ref(slave)
    return lambda *args: function(ref(), *args)


def _get_attribute(name):
    return lambda slave: getattr(slave, name)


def _set_attribute(name):
    return lambda slave, value: setattr(slave, name, value)


class RealWithUnit(Real):
    """pythonfmu's Real has no unit attribute; add it to the <Real> element."""

    def __init__(self, name: str, unit: str = "", **kwargs):
        super().__init__(name, **kwargs)
        self.unit = unit

    def to_xml(self) -> Element:
        node = super().to_xml()
        if self.unit:
            node.find("Real").set("unit", self.unit)
        return node


class PythonFmuSlave(Fmi2Slave):
    """Base class of the project's pythonfmu slaves.

    A subclass reads its manifest (``binary_platform``, ``pythonfmu_binary``,
    ``unit_exponents``) into ``self._manifest`` and calls ``_settle_into_host``
    in ``__init__``, registers variables through ``register_attribute`` (or
    gives accessors made with ``held_weakly``), and implements
    ``_fmu_state_problem(state)`` and ``_restore(state)`` for its FMU state.
    Failures are logged with Fmi2Status.error (or discard) and the method
    returns normally: the FMU's binary (fmu_src/pythonfmu/shim/fmi2_shim.c)
    turns that into the call's status.
    """

    _manifest: dict

    def _settle_into_host(self):
        """Undo pythonfmu's import side effects and guard the process exit; only when
        pythonfmu's binary is there (not when pythonfmu's builder instantiates)."""
        resources = Path(self.resources)
        binary = (resources.parent / "binaries" / self._manifest["binary_platform"]
                  / self._manifest["pythonfmu_binary"])
        if binary.is_file():
            undo_pythonfmu_import_side_effects(resources)
            guard_pythonfmu_exit(binary)

    def register_attribute(self, var, getter=None, setter=None):
        """register_variable with accessors that hold the instance weakly (held_weakly):
        by default the attribute of the variable's name."""
        var.getter = held_weakly(self, getter or _get_attribute(var.name))
        var.setter = held_weakly(self, setter or _set_attribute(var.name))
        self.register_variable(var)

    # -- model description: what pythonfmu 0.7 leaves out ---------------------
    def to_xml(self, model_options=dict()) -> Element:
        root = super().to_xml(model_options)
        used = sorted({var.unit for var in self.vars.values() if isinstance(var, RealWithUnit) and var.unit})
        units = Element("UnitDefinitions")
        for name in used:
            unit = SubElement(units, "Unit", {"name": name})
            SubElement(unit, "BaseUnit", {k: str(v) for k, v in self._manifest["unit_exponents"][name].items()})
        # schema order: CoSimulation, UnitDefinitions, TypeDefinitions, LogCategories, ...
        root.insert(list(root).index(root.find("CoSimulation")) + 1, units)
        structure = root.find("ModelStructure")
        for child in list(structure):
            structure.remove(child)
        outputs = SubElement(structure, "Outputs")
        initial_unknowns = SubElement(structure, "InitialUnknowns")
        for index, var in enumerate(self.vars.values(), start=1):
            if var.causality != Fmi2Causality.output:
                continue
            # Outputs change only in doStep: no direct feedthrough from the inputs.
            SubElement(outputs, "Unknown", {"index": str(index), "dependencies": ""})
            # calculated at initialisation from the parameters (no list = all knowns)
            if var.initial == Fmi2Initial.calculated:
                SubElement(initial_unknowns, "Unknown", {"index": str(index)})
        return root

    # -- FMU state -------------------------------------------------------------
    # pythonfmu keeps the object _get_fmu_state returns as the fmi2FMUstate and
    # serialises it as JSON: plain data (numbers, lists, dicts, None), sharing
    # nothing mutable with the live instance.
    def _fmu_state_problem(self, state) -> str | None:
        """Why ``state`` cannot be this FMU's (a message), or None."""
        raise NotImplementedError

    def _restore(self, state) -> None:
        """Make ``state`` the instance's (may raise one of STATE_ERRORS)."""
        raise NotImplementedError

    def _set_fmu_state(self, state):
        problem = self._fmu_state_problem(state)
        if problem is not None:
            self.log(f"fmi2SetFMUstate: {problem}", Fmi2Status.error)
            return
        previous = self._get_fmu_state()
        try:
            self._restore(state)
        except STATE_ERRORS as exc:
            self._restore(previous)
            self.log(f"fmi2SetFMUstate: state rejected ({exc})", Fmi2Status.error)
