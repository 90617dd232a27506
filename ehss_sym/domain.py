"""The model's validity domain (SPEC section 2, rule R8), checked on the sample grid.

Statuses, in order of precedence:

- ``diverged``: a non-finite state or an integrator failure; the run stops there;
- ``invalid``: a chamber volume reached zero (|y| >= V0/A1); the run stops there;
- ``left_domain``: a pressure left [Pr, Ps]; the run goes on, the first excursion is reported;
- ``ok``: the run stayed inside the domain.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

STATUSES: tuple[str, ...] = ("ok", "left_domain", "invalid", "diverged")


@dataclass(frozen=True)
class DomainEvent:
    """What left the domain, where and by how much."""

    kind: str
    """``pressure``, ``chamber_volume``, ``non_finite`` or ``integrator_failure``."""
    quantity: str
    """The state or chamber concerned (``P1``, ``P2``, ``V1``, ``V2``, a state name, or ``cvodes``)."""
    time_s: float
    """First time [s] it was seen (for a chamber: the crossing of the stroke, extrapolated from the
    last valid sample with its velocity, at most one sample later)."""
    bound: float | None
    """The bound crossed (Pa for pressures, m for the stroke), or None."""
    value: float | None
    """Extreme value beyond the bound over the valid part of the run (or the value seen), or None."""
    message: str
    """One readable line."""

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class DomainReport:
    """Status of one run and the index of its first unusable sample."""

    status: str
    stop_index: int | None
    """First sample index not to be used (None: the run finished)."""
    stop_time_s: float | None
    event: DomainEvent | None
    """The stopping event, else the first pressure excursion, else None."""
    pressure_event: DomainEvent | None


def check_domain(t: np.ndarray, X: np.ndarray, names: tuple[str, ...], stroke: float, Pr: float, Ps: float,
                 failure: tuple[int, str] | None = None, Ts: float | None = None) -> DomainReport:
    """Status of a run with states ``X[k, :]`` at times ``t[k]`` (R8).

    ``failure`` = (k, reason) when the integrator failed while advancing from sample k:
    samples after k do not exist. ``Ts`` [s] dates a stop past the last sample given
    (default: the spacing of ``t``).
    """
    n = len(t)
    stop, event = None, None
    finite = np.all(np.isfinite(X), axis=1)
    if not finite.all():
        k = int(np.argmin(finite))
        bad = names[int(np.argmin(np.isfinite(X[k])))]
        stop = k
        event = DomainEvent("non_finite", bad, float(t[k]), None, None,
                            f"state {bad} became non-finite at t = {t[k]:.4f} s")
    if failure is not None and (stop is None or failure[0] + 1 < stop):
        k, reason = failure
        stop = k + 1
        event = DomainEvent("integrator_failure", "cvodes", float(t[k]), None, None,
                            f"integrator failed advancing from t = {t[k]:.4f} s: {reason}")
    y = np.where(finite, X[:, 0], 0.0)
    out = np.abs(y) >= stroke
    if out.any() and (stop is None or int(np.argmax(out)) < stop):
        k = int(np.argmax(out))
        chamber = "V2" if y[k] > 0 else "V1"
        t_cross = float(t[k])
        if k > 0:  # the plant is frozen past the stroke: extrapolate from the last valid sample
            gap, speed = stroke - abs(y[k - 1]), abs(X[k - 1, 1])
            step = float(t[k] - t[k - 1])
            t_cross = float(t[k - 1] + (min(step, gap / speed) if speed > 0 else step))
        stop = k
        event = DomainEvent("chamber_volume", chamber, t_cross, float(np.sign(y[k]) * stroke), float(y[k]),
                            f"chamber volume {chamber} reached zero (|y| >= V0/A1 = {stroke:.6g} m) "
                            f"at t = {t_cross:.4f} s")
    used = slice(0, n if stop is None else stop)
    pressure_event = _first_pressure_excursion(t[used], X[used], Pr, Ps)
    if event is not None:
        status = "invalid" if event.kind == "chamber_volume" else "diverged"
        if Ts is None:
            Ts = float(t[1] - t[0]) if n > 1 else 0.0
        stop_time = float(t[stop]) if stop < n else float(t[0] + stop * Ts)
        return DomainReport(status, stop, stop_time, event, pressure_event)
    if pressure_event is not None:
        return DomainReport("left_domain", None, None, pressure_event, pressure_event)
    return DomainReport("ok", None, None, None, None)


def _first_pressure_excursion(t, X, Pr, Ps) -> DomainEvent | None:
    first = None
    for col, name in ((2, "P1"), (3, "P2")):
        P = X[:, col]
        for bad, bound, extreme in ((P < Pr, Pr, np.min), (P > Ps, Ps, np.max)):
            if bad.any():
                k = int(np.argmax(bad))
                if first is None or t[k] < first.time_s:
                    value = float(extreme(P))
                    first = DomainEvent("pressure", name, float(t[k]), float(bound), value,
                                        f"pressure {name} left [Pr, Ps] at t = {t[k]:.4f} s "
                                        f"(bound {bound:.6g} Pa, extreme {value:.6g} Pa, "
                                        f"{abs(value - bound):.3g} Pa beyond it)")
    return first
