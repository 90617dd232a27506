"""Design margins: how far inside the validity domain (SPEC section 2) a design must stay.

The validity domain alone (Pr <= P1, P2 <= Ps; |y| < V0/A1) is the ``paper`` profile: all margins
zero, no current limit. A real servo needs room for what the model does not know, so tuning
(``tuning.optimize``) and the optimal-control limit (``tuning.limit``) accept the same margins:

- pressure margin f (fraction): P1, P2 within [Pr + f (Ps - Pr), Ps - f (Ps - Pr)];
- stroke margin d [mm]: |y| <= V0/A1 - d;
- current limit [A]: max |i| <= limit (None: no limit).

``PROFILES`` holds the named sets: ``paper`` (none) and ``practical`` (5 % pressure margin, 5 mm
stroke margin, the set that ships with the ``practical`` uncertainty set of ``tuning.uncertainty``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

from .errors import InputError
from .parameters import PlantParameters


@dataclass(frozen=True)
class DesignMargins:
    """Margins of one design profile (all zero/None: the validity domain of SPEC 2 only)."""

    pressure: float = 0.0
    """Pressure margin as a fraction of Ps - Pr [-], in [0, 0.5)."""
    stroke_mm: float = 0.0
    """Stroke margin [mm]: |y| <= V0/A1 - stroke_mm/1000, >= 0."""
    current_limit: float | None = None
    """Bound on |i| [A] (the valve current), > 0; None: unbounded."""

    def __post_init__(self) -> None:
        for name in ("pressure", "stroke_mm"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise InputError(f"margin {name!r} must be a finite number, got {v!r}")
        if not 0.0 <= self.pressure < 0.5:
            raise InputError(f"pressure margin must be a fraction in [0, 0.5), got {self.pressure!r}")
        if self.stroke_mm < 0:
            raise InputError(f"stroke margin must be >= 0 mm, got {self.stroke_mm!r}")
        c = self.current_limit
        if c is not None and (isinstance(c, bool) or not isinstance(c, (int, float)) or not math.isfinite(c)
                              or c <= 0):
            raise InputError(f"current limit must be a finite number > 0 A (or none), got {c!r}")

    @property
    def is_zero(self) -> bool:
        """True for the validity domain alone (the ``paper`` profile)."""
        return self.pressure == 0.0 and self.stroke_mm == 0.0 and self.current_limit is None

    def pressure_bounds(self, params: PlantParameters) -> tuple[float, float]:
        """(lower, upper) admissible chamber pressure [Pa]."""
        span = params.Ps - params.Pr
        return params.Pr + self.pressure * span, params.Ps - self.pressure * span

    def stroke_limit(self, params: PlantParameters) -> float:
        """Admissible |y| [m]: V0/A1 - stroke margin (an InputError if the margin eats the stroke)."""
        s = params.stroke - 1e-3 * self.stroke_mm
        if s <= 0:
            raise InputError(f"stroke margin {self.stroke_mm!r} mm is not below the stroke "
                             f"{1e3 * params.stroke:.4f} mm")
        return s

    def excesses(self, params: PlantParameters, extremes, i_absmax: float | None = None) -> dict[str, float]:
        """Worst normalised excess over each kind of margin (<= 0: inside) of a run with ``extremes`` =
        (y_max, y_min, P1_max, P1_min, P2_max, P2_min) [m, Pa] and max |i| [A]: ``stroke`` over V0/A1,
        ``pressure`` over Ps - Pr, and ``current`` over the limit (only with a current limit and a value)."""
        y_max, y_min, p1_max, p1_min, p2_max, p2_min = (float(x) for x in extremes)
        s_lim, (lo, hi), span = self.stroke_limit(params), self.pressure_bounds(params), params.Ps - params.Pr
        out = {"stroke": max(y_max - s_lim, -y_min - s_lim) / params.stroke,
               "pressure": max(p1_max - hi, lo - p1_min, p2_max - hi, lo - p2_min) / span}
        if self.current_limit is not None and i_absmax is not None:
            out["current"] = (float(i_absmax) - self.current_limit) / self.current_limit
        return out

    def excess(self, params: PlantParameters, extremes, i_absmax: float | None = None) -> float:
        """The worst of ``excesses`` (<= 0: inside every margin)."""
        return max(self.excesses(params, extremes, i_absmax).values())

    def tightened(self, kind: str, fraction: float, params: PlantParameters) -> "DesignMargins":
        """These margins with the ``kind`` one (``stroke``, ``pressure`` or ``current``) tightened by ``fraction``
        of its normalising range (V0/A1, Ps - Pr, the current limit): the back-off of a winner that leaves it
        over a longer horizon (``tuning.tuner.back_off_long``)."""
        if kind == "stroke":
            return replace(self, stroke_mm=self.stroke_mm + 1e3 * fraction * params.stroke)
        if kind == "pressure":
            return replace(self, pressure=self.pressure + fraction)
        if kind == "current" and self.current_limit is not None:
            return replace(self, current_limit=self.current_limit * (1 - fraction))
        raise ValueError(f"no {kind!r} margin to tighten (allowed: stroke, pressure, current with a limit)")

    def as_dict(self) -> dict:
        return {"pressure_margin": self.pressure, "stroke_margin_mm": self.stroke_mm,
                "current_limit_a": self.current_limit}


PROFILES: dict[str, DesignMargins] = {
    "paper": DesignMargins(),
    "practical": DesignMargins(pressure=0.05, stroke_mm=5.0),
}
"""Named design profiles: ``paper`` (SPEC 2's domain only) and ``practical``."""
