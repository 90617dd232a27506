"""The search space of the tuner: a box of gains, searched in log-gain coordinates.

Every gain g of a controller lies in [lo, hi] (absolute values, in the gain's unit, see
``ehss_sym.gains``). The optimisers work on u in [0, 1]^n, u = (log g - log lo)/(log hi - log lo),
so a factor of 10 is the same step anywhere in the box and every variable is O(1) (STYLE 5).

The default box is wide: it contains the paper's gains, Gao's bandwidth family for observer
bandwidths 1..1e4 rad/s and controller bandwidths 0.1..3000 rad/s, and the slow-TD, small-beta3
sets that independent searches found (k1 ~ 200-300, beta3 ~ 14). Gains far outside it make the
sampled loop unstable at fs = 1 kHz (forward-Euler ESO: beta1*Ts must stay O(1)), so a wider box
would only add unstable volume. ``--bounds NAME=LO:HI,...`` replaces any entry.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ehss_sym.errors import InputError, assignments
from ehss_sym.gains import GAIN_NAMES

DEFAULT_BOUNDS: dict[str, dict[str, tuple[float, float]]] = {
    "pd": {"Kp": (1e-2, 1e4), "Kd": (1e-4, 1e3)},
    "adrc": {"b0": (1e-3, 1e3), "k1": (1.0, 1e8), "k2": (1e-1, 1e5), "beta1": (1.0, 3e3),
             "beta2": (1.0, 3e6), "beta3": (1e-2, 1e9), "Kp": (1e-2, 1e7), "Kd": (1e-2, 1e5)},
}
"""Default box of each gain [its unit]: lower and upper bound (both > 0: the search is in log-gains)."""


def parse_bounds(text: str | None, controllers) -> dict[str, dict[str, tuple[float, float]]]:
    """``NAME=LO:HI,...`` -> per-controller overrides (a name applies to every controller that has it)."""
    out: dict[str, dict[str, tuple[float, float]]] = {c: {} for c in controllers}
    if not text:
        return out
    allowed = sorted({n for c in controllers for n in GAIN_NAMES[c]})
    seen: set[str] = set()
    for item, name, rng in assignments(text):
        if rng is None or name not in allowed:
            raise InputError(f"--bounds: {item!r} is not NAME=LO:HI with NAME one of {', '.join(allowed)}")
        lo_s, sep2, hi_s = rng.partition(":")
        try:
            lo, hi = float(lo_s), float(hi_s)
        except ValueError:
            lo = hi = float("nan")
        if not sep2 or not (math.isfinite(lo) and math.isfinite(hi)) or not 0 < lo < hi:
            raise InputError(f"--bounds: {item!r} needs finite 0 < LO < HI (the search is in log-gains)")
        if name in seen:
            raise InputError(f"--bounds: {name!r} given twice")
        seen.add(name)
        for c in controllers:
            if name in GAIN_NAMES[c]:
                out[c][name] = (lo, hi)
    return out


@dataclass(frozen=True)
class SearchSpace:
    """The free gains of one tuning run and their box; the other gains stay at ``fixed``."""

    controller: str
    free: tuple[str, ...]
    """Tuned gains, in the controller's gain order."""
    lower: tuple[float, ...]
    """Lower bound of each free gain [its unit]."""
    upper: tuple[float, ...]
    """Upper bound of each free gain [its unit]."""
    fixed: tuple[float, ...]
    """Every gain of the controller (controller order); the free entries are overwritten."""

    def __post_init__(self) -> None:
        names = GAIN_NAMES[self.controller]
        if any(n not in names for n in self.free) or len(self.fixed) != len(names):
            raise InputError(f"free gains {self.free} must be among {', '.join(names)}")
        for n, lo, hi in zip(self.free, self.lower, self.upper):
            if not 0 < lo < hi:
                raise InputError(f"bounds of {n!r} must satisfy 0 < lo < hi, got [{lo!r}, {hi!r}]")

    @classmethod
    def build(cls, controller: str, free, fixed, overrides: dict | None = None) -> "SearchSpace":
        names = GAIN_NAMES[controller]
        free = tuple(n for n in names if n in set(free))
        box = dict(DEFAULT_BOUNDS[controller])
        box.update(overrides or {})
        return cls(controller, free, tuple(box[n][0] for n in free), tuple(box[n][1] for n in free),
                   tuple(float(v) for v in fixed))

    @property
    def n(self) -> int:
        return len(self.free)

    @property
    def log_lo(self) -> np.ndarray:
        return np.log(np.asarray(self.lower))

    @property
    def log_span(self) -> np.ndarray:
        return np.log(np.asarray(self.upper)) - self.log_lo

    def gains(self, u) -> list[float]:
        """All gains (controller order) at the unit-box point u (clipped into [0, 1])."""
        u = np.clip(np.asarray(u, float), 0.0, 1.0)
        g = list(self.fixed)
        names = GAIN_NAMES[self.controller]
        vals = np.exp(self.log_lo + u * self.log_span)
        for k, name in enumerate(self.free):
            g[names.index(name)] = float(vals[k])
        return g

    def unit(self, gains) -> np.ndarray:
        """The unit-box point of a full gain vector (may lie outside [0, 1] if the gains do)."""
        names = GAIN_NAMES[self.controller]
        logs = np.log([gains[names.index(n)] for n in self.free])
        return (logs - self.log_lo) / self.log_span

    def contains(self, gains) -> bool:
        u = self.unit(gains)
        return bool(np.all(u >= -1e-12) and np.all(u <= 1 + 1e-12))

    def as_dict(self) -> dict:
        return {n: [lo, hi] for n, lo, hi in zip(self.free, self.lower, self.upper)}
