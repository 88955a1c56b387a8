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
``<this module>_impl.py`` (beside this file in the FMU), imported
once per process; a run of this script defines only an empty subclass (what
pythonfmu's scan looks for; the first one is handed back to it) and gives back the
dict reference.  The first build loaded in a process provides the class;
everything build-specific (manifest, bundle, vendored library) is read per
instance from its own resources folder.
"""
import ctypes
import importlib.machinery
import importlib.util
import sys

if locals() is not globals():
    # pythonfmu's run of this source (see above): it will release the module dict once
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(globals()))

# The build names this script <stem>_<digest>.py and the implementation
# <stem>_<digest>_impl.py beside it (controller/fmu/build.py).
_IMPLEMENTATION = __name__ + "_impl"
_implementation = sys.modules.get(_IMPLEMENTATION)
if _implementation is None:
    # pythonfmu put this FMU's resources folder first on sys.path
    _spec = importlib.machinery.PathFinder.find_spec(_IMPLEMENTATION)
    if _spec is None:
        raise ImportError(f"{_IMPLEMENTATION}.py not found on sys.path (the FMU's resources folder)")
    _implementation = importlib.util.module_from_spec(_spec)
    sys.modules[_IMPLEMENTATION] = _implementation
    _spec.loader.exec_module(_implementation)

Fmi2Slave = _implementation.SnakeRollingControllerSlave


class SnakeRollingControllerSlave(Fmi2Slave):
    """RollingController.fmu's slave (the implementation is the base class)."""


del Fmi2Slave  # one class for pythonfmu's scan to find
if locals() is not globals():
    # pythonfmu's re-run: its scan gets the class of the first run (which it
    # keeps anyway), so the one just defined is garbage instead of kept
    SnakeRollingControllerSlave = globals()["SnakeRollingControllerSlave"]
