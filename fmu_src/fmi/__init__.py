"""The FMI layer shared by every native FMU.

``c/`` holds the one call-sequence core (``fmi_core.{h,c}``), the generic
instance (``fmu_instance.{h,c}``) and one entry file per FMI version
(``fmi2Functions.c``, ``fmi3Functions.c``) over the model interface
``fmu_model.h``; ``build`` writes modelDescription.xml and compiles an FMU for
each platform of ``platforms``; ``bench`` times the built binaries.
"""
