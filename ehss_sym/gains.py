"""Controller gains as frozen data (R10, R11, Table II), and their parsing.

The order of the fields is the order of the gains in the symbolic gain vector
``g`` of the controller Functions (``GAIN_NAMES``).
"""
from __future__ import annotations

import math
from dataclasses import astuple, dataclass, fields, replace

from .errors import InputError


def _check_positive(obj, may_be_zero: tuple[str, ...] = ()) -> None:
    for f in fields(obj):
        value = getattr(obj, f.name)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"gain {f.name!r} must be a number, got {value!r}")
        if f.name in may_be_zero:
            if not math.isfinite(value) or value < 0:
                raise InputError(f"gain {f.name!r} must be finite and >= 0 (0: no derivative action), got {value!r}")
        elif not math.isfinite(value) or value <= 0:
            raise InputError(f"gain {f.name!r} must be finite and > 0, got {value!r}")


@dataclass(frozen=True)
class PDGains:
    """PD position controller, Eq. 13 and R10; paper's values (Sec. IV)."""

    Kp: float = 2.0
    """Proportional gain [A/m] (K_p1)."""
    Kd: float = 0.06
    """Derivative gain [A s/m] (K_d1); 0 gives P-only control (Ziegler-Nichols experiments)."""

    def __post_init__(self) -> None:
        _check_positive(self, may_be_zero=("Kd",))


@dataclass(frozen=True)
class ADRCGains:
    """ADRC gains, Eqs. 14, 16, 17 and R11, R12; defaults are Table II."""

    b0: float = 1.0
    """Input gain estimate of the reduced model Eq. 15 [m/(s^2 A)]."""
    k1: float = 1e6
    """TD gain on v1 - y_d [1/s^2] (Eq. 14)."""
    k2: float = 2000.0
    """TD damping gain [1/s] (Eq. 14)."""
    beta1: float = 300.0
    """ESO gain [1/s] (Eq. 16)."""
    beta2: float = 3e4
    """ESO gain [1/s^2] (Eq. 16)."""
    beta3: float = 1e6
    """ESO gain [1/s^3] (Eq. 16)."""
    Kp: float = 2500.0
    """Law proportional gain K_p2 [1/s^2] (Eq. 17)."""
    Kd: float = 100.0
    """Law derivative gain K_d2 [1/s] (Eq. 17)."""

    def __post_init__(self) -> None:
        _check_positive(self)


GAIN_CLASSES = {"pd": PDGains, "adrc": ADRCGains}
CONTROLLERS: tuple[str, ...] = tuple(GAIN_CLASSES)
GAIN_NAMES: dict[str, tuple[str, ...]] = {c: tuple(f.name for f in fields(k)) for c, k in GAIN_CLASSES.items()}


def check_controller(controller: str) -> str:
    if controller not in GAIN_CLASSES:
        raise InputError(f"unknown controller {controller!r} (allowed: {', '.join(CONTROLLERS)})")
    return controller


def default_gains(controller: str):
    """The paper's gains for ``controller`` (PD: Sec. IV; ADRC: Table II)."""
    return GAIN_CLASSES[check_controller(controller)]()


def make_gains(controller: str, values: dict | None = None):
    """Gains of ``controller``: the paper's, with ``values`` (name -> number) replaced."""
    base = default_gains(controller)
    values = dict(values or {})
    names = GAIN_NAMES[controller]
    for key in values:
        if key not in names:
            raise InputError(f"unknown {controller} gain {key!r} (allowed: {', '.join(names)})")
    return replace(base, **values)


def gains_from_vector(controller: str, vector) -> object:
    """Gains from a sequence ordered as ``GAIN_NAMES[controller]``."""
    return GAIN_CLASSES[check_controller(controller)](*(float(v) for v in vector))


def gains_vector(gains) -> list[float]:
    """The gains as a list ordered as their fields."""
    return [float(v) for v in astuple(gains)]


def gains_dict(gains) -> dict[str, float]:
    return {f.name: float(getattr(gains, f.name)) for f in fields(gains)}


def parse_gains(controller: str, text: str | None):
    """Parse ``NAME=VALUE,NAME=VALUE`` into gains of ``controller`` (others at the paper's)."""
    check_controller(controller)
    values: dict[str, float] = {}
    for item in (text or "").split(","):
        item = item.strip()
        if not item:
            continue
        name, sep, raw = item.partition("=")
        name = name.strip()
        if not sep:
            raise InputError(f"gain {item!r} is not NAME=VALUE (allowed names: {', '.join(GAIN_NAMES[controller])})")
        try:
            value = float(raw)
        except ValueError:
            raise InputError(f"gain {name!r} has value {raw.strip()!r}, which is not a number (allowed: a finite number > 0)") from None
        if name in values:
            raise InputError(f"gain {name!r} given twice")
        values[name] = value
    return make_gains(controller, values)
