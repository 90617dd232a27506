"""Plant parameters of Table I, as plain frozen data.

Every field is in SI units; the docstring under each field names the unit and
the source in the paper. ``PLANT_PARAM_NAMES`` fixes the order in which the
parameters enter the symbolic plant (``ehss_sym.plant``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields

from .errors import InputError


@dataclass(frozen=True)
class PlantParameters:
    """Valve-cylinder-load parameters (Table I of the paper)."""

    m: float = 7.0
    """Load mass [kg] (Table I)."""
    g: float = 9.81
    """Acceleration due to gravity [m/s^2] (Table I; unused by rule R4)."""
    A1: float = 1.77e-4
    """Head-side area A_p1 [m^2] (Table I; Eq. 3 gives pi*D1^2/4)."""
    A2: float = 1.57e-4
    """Rod-side area A_p2 [m^2] (Table I; Eq. 3 gives pi*(D1^2-D2^2)/4)."""
    D1: float = 0.015
    """Bore diameter [m] (Table I)."""
    D2: float = 0.005
    """Rod diameter [m] (Table I)."""
    V0: float = 1.15e-4
    """Chamber volume at y = 0 [m^3] (Table I, Eq. 4)."""
    beta: float = 2e7
    """Effective bulk modulus [Pa] (Table I, Eq. 4)."""
    Ct: float = 8e-12
    """Total internal leakage coefficient [m^5/(N s)] (Table I, Eq. 4)."""
    Cd: float = 0.61
    """Discharge coefficient [-] (Table I, Eq. 6)."""
    w: float = 9.59e-3
    """Spool valve area gradient [m] (Table I, Eq. 6)."""
    kq: float = 2.87e-4
    """Valve discharge gain [m^2/s] (Table I; Eq. 6 is checked, not used: R6)."""
    Ps: float = 2e6
    """Supply pressure [Pa] (Table I)."""
    Pr: float = 0.5e5
    """Return pressure [Pa] (Table I)."""
    rho: float = 830.0
    """Oil density [kg/m^3] (Table I, Eq. 6)."""
    kc: float = 1.38e-4
    """Electrical constant of the valve, x_v = kc*i (Table I, Eq. 8)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise InputError(f"parameter {f.name!r} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise InputError(f"parameter {f.name!r} must be finite, got {value!r}")
        for name in ("m", "A1", "A2", "V0", "beta", "kq", "kc", "rho", "Cd", "w", "D1"):
            if getattr(self, name) <= 0:
                raise InputError(f"parameter {name!r} must be > 0, got {getattr(self, name)!r}")
        for name in ("Ct", "Pr", "D2", "g"):
            if getattr(self, name) < 0:
                raise InputError(f"parameter {name!r} must be >= 0, got {getattr(self, name)!r}")
        if self.Ps <= self.Pr:
            raise InputError(f"parameter 'Ps' must be > Pr = {self.Pr!r}, got {self.Ps!r}")
        if not math.isfinite(self.V0 / self.A1):
            raise InputError(f"parameters 'V0' = {self.V0!r} and 'A1' = {self.A1!r} give a half stroke V0/A1 that is "
                             "not finite (allowed: a finite V0/A1)")

    @property
    def stroke(self) -> float:
        """Half stroke V0/A1 [m]: |y| at which a chamber volume reaches zero (SPEC 2, R2)."""
        return self.V0 / self.A1

    def kq_eq6(self) -> float:
        """Valve discharge gain from Eq. 6, kq = Cd*w*sqrt(2/rho) [m^2/s]."""
        return self.Cd * self.w * math.sqrt(2.0 / self.rho)

    def areas_eq3(self) -> tuple[float, float]:
        """Piston areas (A1, A2) from Eq. 3 and the diameters D1, D2 [m^2]."""
        return math.pi * self.D1**2 / 4.0, math.pi * (self.D1**2 - self.D2**2) / 4.0


PARAMETER_NAMES: tuple[str, ...] = tuple(f.name for f in fields(PlantParameters))

PLANT_PARAM_NAMES: tuple[str, ...] = ("m", "A1", "A2", "V0", "beta", "Ct", "kq", "kc", "Ps", "Pr")
"""Order of the plant parameters in the symbolic parameter vector ``p``."""
