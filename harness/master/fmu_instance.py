"""One FMU instance driven through fmpy: FMI 2.0 and FMI 3.0, Co-Simulation and Model Exchange.

The one driver of the harness, the controller runner and the tests.  It

* picks fmpy's class from the model description (``fmiVersion``, interface):
  ``FMU2Slave``/``FMU2Model`` or ``FMU3Slave``/``FMU3Model``;
* keeps every log message of the instance in ``records`` (``LogRecord``:
  status, category, text) through a logger of its own.  No
  ``fmpy.logging.addLoggerProxy``: it keeps one target per process, so one
  instance's messages would reach another instance's logger (possibly after
  that one was freed), and it formats into a buffer of fixed size.  FMI 2.0
  passes a printf format: a message without arguments has ``%%`` for ``%``;
  FMI 3.0 passes the text;
* raises from one place, :meth:`FmuInstance.call` (and :meth:`fail` for the
  raw calls of the per-step ports): a :class:`CosimError` that carries the
  role, the FMI function, its status, the time and the FMU's recent messages;
* traces every FMI call through fmpy's ``fmiCallLogger`` when one is given
  (the per-step ports then go through fmpy too, so nothing is left out);
* hides the differences between the versions: variables are set and read by
  name by their declared type (``Real``/``Float64``, ``Integer``/``Int32``,
  ``Boolean``), the experiment goes to ``fmi2SetupExperiment`` or to
  ``fmi3EnterInitializationMode``, discrete-state updates and state
  derivatives go to the function of that version.
"""
from __future__ import annotations

import collections
import ctypes
import re
import shutil
from pathlib import Path
from typing import Callable, NamedTuple

from fmpy import calloc, extract, free, platform, platform_tuple, read_model_description, sharedLibraryExtension
from fmpy.fmi1 import FMICallException

STATUS_NAMES = ("OK", "Warning", "Discard", "Error", "Fatal", "Pending")
FLOAT_TYPES = ("Real", "Float64", "Float32")
INTEGER_TYPES = ("Integer", "Enumeration", "Int8", "UInt8", "Int16", "UInt16", "Int32", "UInt32", "Int64", "UInt64")


def status_name(status: int | None) -> str:
    return STATUS_NAMES[status] if status is not None and 0 <= status < len(STATUS_NAMES) else str(status)


class CosimError(Exception):
    """An FMU failed or returned something unusable.

    Attributes (``None`` when they do not apply): ``role`` ("plant",
    "controller"), ``fmu`` (the file name), ``function`` (the FMI function,
    e.g. "fmi2DoStep"), ``status`` (its return code), ``t`` (the time, s),
    ``log`` (the FMU's recent messages, oldest first).
    """

    def __init__(self, message: str, *, role: str | None = None, fmu: str | None = None,
                 function: str | None = None, status: int | None = None, t: float | None = None,
                 log: tuple[str, ...] = ()):
        Exception.__init__(self, message)  # not FMICallException's (a subclass is one too)
        self.role, self.fmu, self.function, self.status, self.t = role, fmu, function, status, t
        self.log = tuple(log)


class FmuCallError(CosimError, FMICallException):
    """An FMI function returned Discard, Error or Fatal (``function`` and ``status`` set).

    Also an fmpy ``FMICallException``: code written against fmpy catches it as one."""

    def __init__(self, message: str, **attributes):
        CosimError.__init__(self, message, **attributes)


class LogRecord(NamedTuple):
    status: int
    category: str
    text: str

    @property
    def status_name(self) -> str:
        return status_name(self.status)


def fmi_major_version(description) -> int:
    """2 or 3 from ``modelDescription.fmiVersion`` ("2.0", "3.0", "3.0.1", ...)."""
    version = str(description.fmiVersion or "")
    if version == "2.0":
        return 2
    if version.startswith("3."):
        return 3
    raise ValueError(f"FMI {version or '(no version)'} is not supported (FMI 2.0 and 3.0 are)")


def shared_library(unzipdir, description, model_identifier: str) -> Path:
    """Where the binary of this platform sits: ``binaries/linux64`` (2.0) or ``binaries/x86_64-linux`` (3.0)."""
    folder = platform if fmi_major_version(description) == 2 else platform_tuple
    return Path(unzipdir) / "binaries" / folder / (model_identifier + sharedLibraryExtension)


def _fmpy_class(version: int, interface: str):
    from fmpy.fmi2 import FMU2Model, FMU2Slave
    from fmpy.fmi3 import FMU3Model, FMU3Slave
    return {(2, "cs"): FMU2Slave, (2, "me"): FMU2Model, (3, "cs"): FMU3Slave, (3, "me"): FMU3Model}[version, interface]


def _clean(text: str) -> str:
    """A log message on one line; pythonfmu's C-API wrapping of a slave's exception dropped."""
    text = " ".join(text.split())
    return re.sub(r"^Fatal py exception encountered: \[\w+\] PyObject_CallMethod ", "", text)


class FmuInstance:
    """One instance of an FMU, in its own extraction folder (or a shared one, left in place).

    ``interface`` is "cs" or "me"; ``role`` names the instance in error
    messages ("plant", "controller").  ``keep_log`` bounds ``records`` (None:
    every message); ``logged`` counts all messages received.
    """

    RECENT = 20  # messages an error message may quote

    def __init__(self, path, interface: str = "cs", role: str | None = None, instance_name: str | None = None, *,
                 description=None, unzipdir=None, fmi_call_logger: Callable[[str], None] | None = None,
                 keep_log: int | None = None):
        self.path = Path(path)
        self.description = description or read_model_description(str(self.path), validate=False)
        self.version = fmi_major_version(self.description)
        if interface not in ("cs", "me"):
            raise ValueError(f"interface must be 'cs' or 'me', got {interface!r}")
        self.interface = interface
        attributes = self.description.coSimulation if interface == "cs" else self.description.modelExchange
        self.role = role or "FMU"
        if attributes is None:
            kind = "Co-Simulation" if interface == "cs" else "Model Exchange"
            raise CosimError(f"{self.role} FMU {self.path.name} has no {kind} interface", role=role,
                             fmu=self.path.name)
        self.model_identifier = attributes.modelIdentifier
        self.variables = {v.name: v for v in self.description.modelVariables}
        self.owns_unzipdir = unzipdir is None
        self.unzipdir = str(unzipdir) if unzipdir is not None else extract(str(self.path))
        self.records: collections.deque[LogRecord] = collections.deque(maxlen=keep_log)
        self.logged = 0
        self.tracing = fmi_call_logger is not None
        self.pythonfmu = (self.description.generationTool or "").startswith("PythonFMU")
        self._experiment = (None, 0.0, None)  # FMI 3.0: handed to fmi3EnterInitializationMode
        try:
            self.fmu = _fmpy_class(self.version, interface)(
                guid=self.description.guid, unzipDirectory=self.unzipdir, modelIdentifier=self.model_identifier,
                instanceName=instance_name or self.role, fmiCallLogger=fmi_call_logger)
        except Exception:
            self._remove_unzipdir()
            raise
        self.instantiated = False

    # -- log ----------------------------------------------------------------
    def _log2(self, env, instance_name, status, category, message):
        # a printf format without arguments: %% stands for %
        self._keep(status, category, (message.decode("utf-8", "replace") if message else "").replace("%%", "%"))

    def _log3(self, env, status, category, message):
        self._keep(status, category, message.decode("utf-8", "replace") if message else "")

    def _keep(self, status, category, text):
        self.records.append(LogRecord(int(status), category.decode("utf-8", "replace") if category else "", text))
        self.logged += 1

    @property
    def messages(self) -> list[str]:
        """The kept messages' text, on one line each."""
        return [_clean(r.text) for r in self.records]

    def recent(self, since: int | None = None) -> list[str]:
        """Messages received after message number ``since`` (the last one when none), unique, oldest first."""
        kept = list(self.records)
        first = len(kept) - (self.logged - since) if since is not None else len(kept)
        chosen = kept[max(0, first):][-self.RECENT:] or kept[-1:]
        return list(dict.fromkeys(_clean(r.text) for r in chosen))

    def explain(self, since: int | None = None) -> str:
        """': messages' logged since message number ``since`` (the last one when none)."""
        recent = self.recent(since)
        return (": " + "; ".join(recent)) if recent else ""

    # -- the one place FMU failures become CosimError ---------------------------
    def error(self, what: str, function: str | None, status: int | None, t: float | None,
              since: int | None = None, detail: str | None = None) -> CosimError:
        at = f" at t = {t:.6g} s" if t is not None else ""
        if detail is None and function is not None:
            detail = str(FMICallException(function=function, status=status))
        recent = self.recent(since)
        text = (f"{self.role} FMU {self.path.name}: {what} failed{at}" + (f" ({detail})" if detail else "")
                + ((": " + "; ".join(recent)) if recent else ""))
        kind = FmuCallError if status is not None else CosimError
        return kind(text, role=self.role, fmu=self.path.name, function=function, status=status, t=t,
                    log=tuple(recent))

    def call(self, function: str, *args, t: float | None = None, what: str | None = None):
        """``self.fmu.<function>(*args)`` (fmpy's method of that name); an FMU status of
        Discard or worse raises CosimError.  ``call(what, fn, *args)`` with a callable
        ``fn`` calls it under the same rule, ``what`` naming it in the message."""
        if args and callable(args[0]) and not isinstance(args[0], ctypes.Array):
            what, fn, args = what or function, args[0], args[1:]
        else:
            fn = getattr(self.fmu, function)
        before = self.logged
        try:
            return fn(*args)
        except FMICallException as exc:
            raise self.error(what or function, exc.function, exc.status, t, before) from None

    def fail(self, what: str, function: str, status: int, t: float | None, logged_before: int):
        """Raise the CosimError of a raw FMI call that returned ``status``."""
        raise self.error(what, function, status, t, logged_before)

    def raw(self, function: str):
        """The FMI function ``function`` (e.g. "fmi2GetReal") as a callable returning its status.

        The loaded ctypes function itself (no fmpy wrapper layers: one call per
        step matters with native FMUs), or, when tracing, fmpy's traced call.
        """
        if not self.tracing:
            return self.fmu._functions[function]

        def traced(*args):
            try:
                return self.fmu._call(function, *args)
            except FMICallException as exc:
                return exc.status
        return traced

    # -- life cycle -------------------------------------------------------------
    def instantiate(self, logging_on: bool = False, debug_categories=None) -> None:
        """Instantiate; ``debug_categories`` (names) are switched on with setDebugLogging."""
        before = self.logged
        try:
            if self.version == 2:
                from fmpy.fmi2 import (fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                                       fmi2CallbackFunctions, fmi2CallbackLoggerTYPE)
                # kept on self: the FMU holds pointers to these for the instance's life
                self.callbacks = fmi2CallbackFunctions()
                self.callbacks.logger = fmi2CallbackLoggerTYPE(self._log2)
                self.callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
                self.callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
                self.fmu.instantiate(callbacks=self.callbacks, loggingOn=logging_on)
            else:
                self.fmu.instantiate(loggingOn=logging_on, logMessage=self._log3)
        except Exception as exc:  # fmpy says only "Failed to instantiate model"
            function = f"fmi{self.version}Instantiate" + ("" if self.version == 2 else
                                                          "CoSimulation" if self.interface == "cs"
                                                          else "ModelExchange")
            raise self.error("instantiate", function, None, None, before, detail=str(exc)) from None
        self.instantiated = True
        if debug_categories:
            self.call("setDebugLogging", True, list(debug_categories))

    def setup_experiment(self, start_time: float = 0.0, stop_time: float | None = None,
                         tolerance: float | None = None) -> None:
        """FMI 2.0: fmi2SetupExperiment now; FMI 3.0: kept for fmi3EnterInitializationMode."""
        if self.version == 2:
            self.call("setupExperiment", tolerance, start_time, stop_time)
        else:
            self._experiment = (tolerance, start_time, stop_time)

    def enter_initialization(self) -> None:
        if self.version == 2:
            self.call("enterInitializationMode")
        else:
            self.call("enterInitializationMode", *self._experiment)

    def exit_initialization(self) -> None:
        self.call("exitInitializationMode")

    def initialize(self, start_time: float = 0.0, stop_time: float | None = None, parameters: dict | None = None,
                   inputs: dict | None = None, tolerance: float | None = None) -> None:
        """Experiment, ``parameters`` before Initialization Mode, ``inputs`` in it, exit."""
        self.setup_experiment(start_time, stop_time, tolerance)
        self.set_values(parameters or {})
        self.enter_initialization()
        self.set_values(inputs or {})
        self.exit_initialization()

    def terminate_and_free(self) -> None:
        """Terminate and free the instance (errors ignored: this is the way out)."""
        if self.instantiated:
            self.instantiated = False
            try:
                self.fmu.terminate()
            except Exception:
                pass
            try:
                self.fmu.freeInstance()
            except Exception:
                pass

    def _remove_unzipdir(self) -> None:
        if self.owns_unzipdir:
            shutil.rmtree(self.unzipdir, ignore_errors=True)
            self.owns_unzipdir = False

    def close(self) -> None:
        self.terminate_and_free()
        self._remove_unzipdir()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- values by name -------------------------------------------------------------
    def vr(self, name: str) -> int:
        return self.variables[name].valueReference

    def get_float(self, vrs, t: float | None = None) -> list[float]:
        return self.call("getReal" if self.version == 2 else "getFloat64", list(vrs), t=t)

    def set_float(self, vrs, values, t: float | None = None) -> None:
        self.call("setReal" if self.version == 2 else "setFloat64", list(vrs), [float(v) for v in values], t=t)

    def get_int(self, vrs, t: float | None = None) -> list[int]:
        return self.call("getInteger" if self.version == 2 else "getInt32", list(vrs), t=t)

    def set_int(self, vrs, values, t: float | None = None) -> None:
        self.call("setInteger" if self.version == 2 else "setInt32", list(vrs), [int(v) for v in values], t=t)

    def set_values(self, values: dict, t: float | None = None) -> None:
        """Set variables by name, each by its declared type."""
        from harness.master.interface import InterfaceError
        for name, value in values.items():
            var = self.variables.get(name)
            if var is None:
                raise InterfaceError(f"{self.role} FMU {self.path.name} has no variable {name}",
                                     role=self.role, problems=[f"{name}: missing"])
            what = f"setting {name}"
            if var.type in FLOAT_TYPES:
                self.call("setReal" if self.version == 2 else f"set{var.type}", [var.valueReference],
                          [float(value)], t=t, what=what)
            elif var.type in INTEGER_TYPES:
                if float(value) != int(value):
                    raise InterfaceError(f"{name} is an {var.type} parameter; got {value:g}", role=self.role,
                                         problems=[f"{name}: not an integer"])
                function = ("setInteger" if self.version == 2 else
                            "setInt64" if var.type == "Enumeration" else f"set{var.type}")
                self.call(function, [var.valueReference], [int(value)], t=t, what=what)
            elif var.type == "Boolean":
                self.call("setBoolean", [var.valueReference], [bool(value)], t=t, what=what)
            else:
                raise InterfaceError(f"{name} has type {var.type}, which cannot be set from a number",
                                     role=self.role, problems=[f"{name}: {var.type}"])

    def get_values(self, names, t: float | None = None) -> list:
        """Values of variables by name, each by its declared type (float, int or bool)."""
        values = []
        for name in names:
            var = self.variables[name]
            if var.type in FLOAT_TYPES:
                function = "getReal" if self.version == 2 else f"get{var.type}"
            elif var.type in INTEGER_TYPES:
                function = ("getInteger" if self.version == 2 else
                            "getInt64" if var.type == "Enumeration" else f"get{var.type}")
            elif var.type == "Boolean":
                function = "getBoolean"
            else:
                raise ValueError(f"{name} has type {var.type}")
            values.append(self.call(function, [var.valueReference], t=t, what=f"getting {name}")[0])
        return values

    # -- stepping ---------------------------------------------------------------------
    def do_step(self, t: float, h: float, accept=(0, 1)) -> int:
        """One communication step from t over h; its status.  A status not in ``accept``
        (default OK, Warning) raises CosimError."""
        before = self.logged
        if self.version == 2:
            status = self.raw("fmi2DoStep")(self.fmu.component, t, h, 1)
            terminate = False
        else:
            flags = [ctypes.c_bool(), ctypes.c_bool(), ctypes.c_bool()]
            last = ctypes.c_double()
            status = self.raw("fmi3DoStep")(self.fmu.component, t, h, ctypes.c_bool(True),
                                            *[ctypes.byref(f) for f in flags], ctypes.byref(last))
            terminate = flags[1].value
        if status not in accept:
            self.fail("doStep", f"fmi{self.version}DoStep", status, t, before)
        if terminate:
            raise self.error("doStep", f"fmi{self.version}DoStep", None, t, before,
                             detail="the FMU asked to terminate the simulation")
        return int(status)

    def update_discrete_states(self, t: float | None = None) -> tuple[bool, bool]:
        """ME: (discrete states need another update, terminate) after an event iteration."""
        needed, terminate, *_ = self.call("newDiscreteStates" if self.version == 2 else "updateDiscreteStates", t=t)
        return bool(needed), bool(terminate)

    @property
    def get_derivatives(self):
        """ME: the fmpy method (array, n) that writes the state derivatives."""
        return self.fmu.getDerivatives if self.version == 2 else self.fmu.getContinuousStateDerivatives

    def port(self, vrs, kind: str = "float") -> "Port":
        return Port(self, vrs, kind)


def _short(function: str) -> str:
    """"fmi2GetReal" -> "getReal" (fmpy's method name, as messages name the call)."""
    return function[4].lower() + function[5:]


class Port:
    """Variables read or written at every communication point with buffers allocated once
    (fmpy's getReal/setReal build new ctypes arrays and lists on every call, most of a
    co-simulation step's cost with native FMUs).  ``kind``: "float" or "int"."""

    def __init__(self, inst: FmuInstance, vrs, kind: str = "float"):
        self.inst = inst
        self.n = len(vrs)
        self.vr = (ctypes.c_uint * self.n)(*vrs)
        v = inst.version
        if kind == "float":
            self.buffer = (ctypes.c_double * self.n)()
            names = ("fmi2GetReal", "fmi2SetReal") if v == 2 else ("fmi3GetFloat64", "fmi3SetFloat64")
        else:
            self.buffer = (ctypes.c_int32 * self.n)()
            names = ("fmi2GetInteger", "fmi2SetInteger") if v == 2 else ("fmi3GetInt32", "fmi3SetInt32")
        import numpy as np
        self.values = np.ctypeslib.as_array(self.buffer)  # a view, no copy
        self._get_name, self._set_name = names
        self._get, self._set = inst.raw(names[0]), inst.raw(names[1])
        self._fmi3 = v == 3

    def get(self, t: float | None = None) -> None:
        before = self.inst.logged
        if self._fmi3:
            status = self._get(self.inst.fmu.component, self.vr, self.n, self.buffer, self.n)
        else:
            status = self._get(self.inst.fmu.component, self.vr, self.n, self.buffer)
        if status > 1:
            self.inst.fail(_short(self._get_name), self._get_name, status, t, before)

    def set(self, source, t: float | None = None) -> None:
        """Set the variables from the first n values of a ctypes array of the port's type."""
        before = self.inst.logged
        if self._fmi3:
            status = self._set(self.inst.fmu.component, self.vr, self.n, source, self.n)
        else:
            status = self._set(self.inst.fmu.component, self.vr, self.n, source)
        if status > 1:
            self.inst.fail(_short(self._set_name), self._set_name, status, t, before)
