"""Campaigns: parameter sweeps of the closed loop, locally or on Dask.

``campaign`` (the campaign file), ``runner`` (the runs, with a watchdog),
``report`` (the tables and figures), ``cli`` (``python -m harness sweep``).
"""
