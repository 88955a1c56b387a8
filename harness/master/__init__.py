"""The co-simulation master.

``fmu_instance`` (the one FMU driver, FMI 2.0 and 3.0), ``interface`` (the
contract of INTERFACES.md checked against an FMU), ``cosim`` (the closed loop:
Gauss-Seidel or Jacobi, CS or ME plant) and ``results`` (result files and
metrics).
"""
