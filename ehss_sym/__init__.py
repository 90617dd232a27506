"""Symbolic EHSS plant, PD and ADRC position control, closed-loop simulation (CasADi).

Main entry points: :func:`simulate` (Python API) and ``python -m ehss_sym.simulate``.
Conventions and the rules R1-R12: ``docs/MODEL.md``.
"""
from .errors import InputError
from .gains import ADRCGains, PDGains, make_gains
from .parameters import PlantParameters
from .scenario import PRESETS, Scenario, load_scenario
from .simulation import SimResult, simulate

__all__ = ["ADRCGains", "InputError", "PDGains", "PRESETS", "PlantParameters", "Scenario", "SimResult",
           "load_scenario", "make_gains", "simulate"]
