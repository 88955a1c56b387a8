"""Controllers of the passive joint by rolling (paper Sections 4.2-4.3).

Run-time core (numpy, scipy, casadi; relative imports only):
``settings``, ``schedule``, ``gmres``, ``model_functions``, ``nslqc``,
``cgmres``, ``native``, ``rolling``.  ``closed_loop`` (reference simulation)
and ``bench`` are tools on top.  See README.md for the API in five lines.
"""
from .model_functions import ModelFunctions
from .rolling import RollingController, StepInfo
from .schedule import GaitSchedule
from .settings import NMPC, NSLQC, RECOMMENDED_SAMPLING_PERIOD, ControllerSettings

__all__ = ["ControllerSettings", "GaitSchedule", "ModelFunctions", "RollingController",
           "StepInfo", "NMPC", "NSLQC", "RECOMMENDED_SAMPLING_PERIOD"]
