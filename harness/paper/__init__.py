"""The paper's scenarios (Figs. 10-13) and their report.

``report`` runs the scenarios through the FMUs and checks the paper's claims;
``controllability`` the Silverman-Meadows test along the gait.
"""
