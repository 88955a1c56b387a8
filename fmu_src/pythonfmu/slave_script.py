"""pythonfmu slave script of the project's pythonfmu FMUs: binds the slave class, defined once per process.

pythonfmu 0.7's binary (PySlaveInstance.cpp, findClass) runs this file's
source again at every fmi2Instantiate, with the module's dict as globals and
a fresh dict as locals, to find the class deriving from Fmi2Slave; then it
takes the class of that name from the module.  Its scan leaks, for every
class it finds in those locals, the list it makes of the class's ``__mro__``
and, for each class of that MRO, its repr and the repr's UTF-8 bytes (plus
the bytes of the name found); and it releases one reference to the module's
dict it never took.
With the whole slave defined here, every instantiate/free cycle left a new
class, a new import of the FMU's copy of pythonfmu and their code behind:
about 200 KiB per cycle.  So the slave lives in ``<this module>_impl.py``
(beside this file in the FMU; it names its class ``SLAVE_CLASS``), imported
once per process, and the class is bound here only when the module is
imported (pythonfmu's builder and the first fmi2Instantiate of the process).
pythonfmu's re-run defines nothing but gives back the dict reference: with no
class in its locals, the scan finds no name and takes the module's attribute
named "" (PyObject_GetAttr with the empty name), which is this class.  The
re-run thus leaks none of the 12 objects (about 1 kB) a class in its locals
cost per cycle.  (Left: the string of the resources folder pythonfmu's
constructor puts on sys.path and never releases, about 100 B per instance;
it cannot be told safely from an equal string the host owns, so it is not
compensated.)  The first build loaded in a process provides the class;
everything build-specific (manifest, bundle, vendored code) is read per
instance from its own resources folder.
"""
import ctypes
import importlib.machinery
import importlib.util
import sys

if locals() is not globals():
    # pythonfmu's re-run of this source (see above): it will release the
    # module dict once.  Nothing else here: a class bound in these locals
    # would be scanned (and leaked) by pythonfmu.
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(globals()))
else:
    # The build names this script <stem>_<digest>.py, the slave <stem>_<digest>_impl.py
    # and its support module <stem>_<digest>_support.py (fmu_src/pythonfmu/build.py).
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

    # the one class for pythonfmu's builder to find (it takes the longest MRO), named as the slave
    _slave = type(_implementation.SLAVE_CLASS.__name__, (_implementation.SLAVE_CLASS,),
                  {"__doc__": "The FMU's slave (the implementation is the base class).", "__module__": __name__})
    globals()[_slave.__name__] = _slave
    # what pythonfmu's findClass takes when its scan of the re-run finds no class
    globals()[""] = _slave
    del _slave
