"""pythonfmu slave script of ``RollingController.fmu``: binds the slave class, defined once per process.

pythonfmu 0.7's binary (PySlaveInstance.cpp, findClass) runs this file's
source again at every fmi2Instantiate, with the module's dict as globals and
a fresh dict as locals, to find the class deriving from Fmi2Slave; then it
takes the class of that name from the module, and
 - keeps a list of each such class's MRO it never releases (the classes of
   every run stay alive),
 - releases one reference to the module's dict it never took.
With the whole slave defined here, every instantiate/free cycle left a new
class, a new import of the FMU's copy of pythonfmu and their code behind:
about 200 KiB per cycle.  So the slave lives in
``snake_rolling_controller_fmu_slave_impl.py`` (beside this file), imported
once per process; a run of this script defines only an empty subclass (what
pythonfmu's scan looks for, about 2 kB kept per cycle) and gives back the
dict reference.  The first build loaded in a process provides the class;
everything build-specific (manifest, bundle, vendored library) is read per
instance from its own resources folder.
"""
import ctypes
import importlib.util
import os
import sys

if locals() is not globals():
    # pythonfmu's run of this source (see above): it will release the module dict once
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(globals()))

_IMPLEMENTATION = "snake_rolling_controller_fmu_slave_impl"
_implementation = sys.modules.get(_IMPLEMENTATION)
if _implementation is None:
    _spec = importlib.util.spec_from_file_location(
        _IMPLEMENTATION, os.path.join(os.path.dirname(os.path.abspath(__file__)), _IMPLEMENTATION + ".py"))
    _implementation = importlib.util.module_from_spec(_spec)
    sys.modules[_IMPLEMENTATION] = _implementation
    _spec.loader.exec_module(_implementation)

Fmi2Slave = _implementation.SnakeRollingControllerSlave


class SnakeRollingControllerSlave(Fmi2Slave):
    """RollingController.fmu's slave (the implementation is the base class)."""


del Fmi2Slave  # one class for pythonfmu's scan to find
