"""The SnakePassiveJoint plant FMU (Model Exchange + Co-Simulation).

``SnakePassiveJoint/model.c`` is the model file on the FMI layer of
``fmu_src.fmi``; ``build`` generates its numerics from ``fmu_src.model`` and
builds the FMI 2.0 / 3.0 editions.
"""
