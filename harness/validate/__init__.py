"""The multibody validation (``python -m harness validate``).

``report`` runs the experiments on the MuJoCo plant and writes the report;
``gait`` measures the gait against the paper's assumption; ``render`` draws
the frames and animations.
"""
