"""The controller's C core and its Python side.

``c/rolling_core.c`` is the one implementation of the step logic (NSLQC and
NMPC, fallbacks, loss rule); ``codegen`` writes the C the core needs from the
CasADi graphs and the tables of ``controller.step_rules``; ``binding`` is the
ctypes binding (``CoreLibrary`` / ``CoreController``); ``compiled`` compiles
single CasADi functions (the reference plant of ``controller.closed_loop``).
"""
