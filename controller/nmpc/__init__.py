"""The NMPC's optimal-control problem and its updates (CasADi graphs).

``cgmres`` (C/GMRES, the paper's exact update), ``lean`` (the cheaper lean
updates over a tabulated geometry), ``rti`` (one Gauss-Newton step per sample)
and ``gmres`` (the fixed-iteration GMRES they share).  The graphs become C in
``controller.core.codegen``; nothing here runs in the control loop.
"""
