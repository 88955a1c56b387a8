"""Third-party co-simulation masters on the same loop.

``masters`` runs the closed loop in libcosim and Ecos and compares it with the
harness; ``ssp`` writes the loop as an SSP for importers.
"""
