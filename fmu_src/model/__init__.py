"""The simplified snake-robot model (paper Section 3) in CasADi.

``snake_model`` (``SnakeModel``: parameters, dynamics, linearisation),
``codegen`` (the model's C for the plant FMU) and ``units``.
"""
