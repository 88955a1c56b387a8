"""pythonfmu slave script of ``SnakeMultibodyPlant.fmu``: binds the slave class, defined once per process.

pythonfmu 0.7 runs the slave script's source again at every fmi2Instantiate
(with the module's dict as globals and a fresh dict as locals) and its class
scan leaks what it finds there (controller/fmu/snake_rolling_controller_slave.py
tells the whole story; this is the same binder).  So the slave lives in
``<this module>_impl.py`` beside this file (the build copies
snake_multibody_plant_slave.py there), imported once per process; the re-run
defines nothing, gives back the reference to the module dict pythonfmu
releases, and pythonfmu's scan, finding no class, takes the module attribute
named "".
"""
import ctypes
import importlib.machinery
import importlib.util
import sys

if locals() is not globals():
    # pythonfmu's re-run: it will release the module dict once
    ctypes.pythonapi.Py_IncRef(ctypes.py_object(globals()))
else:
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

    Fmi2Slave = _implementation.SnakeMultibodyPlantSlave

    class SnakeMultibodyPlantSlave(Fmi2Slave):
        """SnakeMultibodyPlant.fmu's slave (the implementation is the base class)."""

    del Fmi2Slave  # one class for pythonfmu's builder to find
    globals()[""] = SnakeMultibodyPlantSlave
