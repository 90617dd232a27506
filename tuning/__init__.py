"""Gain tuning of the EHSS closed loop by exact derivatives (``python -m tuning.optimize``)."""
