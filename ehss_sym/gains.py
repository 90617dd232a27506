"""Controller gains as frozen data (R10, R11, Table II), and their parsing.

The order of the fields is the order of the gains in the symbolic gain vector
``g`` of the controller Functions (``GAIN_NAMES``).
"""
from __future__ import annotations

import math
from dataclasses import astuple, dataclass, fields, is_dataclass, replace

from .errors import InputError, assignments


ZERO_ALLOWED: dict[str, tuple[str, ...]] = {"PDGains": ("Kd",)}
"""Gains that may be 0 (by gains class): PD's Kd (P-only control, Ziegler-Nichols experiments)."""


def _is_real(value) -> bool:
    """A real number: int, float or a numpy integer/floating scalar, never bool or str."""
    import numbers

    return isinstance(value, numbers.Real) and not isinstance(value, (bool,)) and type(value).__name__ != "bool_"


def _value_error(name: str, value, may_be_zero: bool) -> str | None:
    """Why ``value`` is not an allowed gain ``name``, or None: THE rule for every path."""
    if not _is_real(value):
        return f"gain {name!r} must be a number, got {value!r}"
    value = float(value)
    if may_be_zero:
        if not math.isfinite(value) or value < 0:
            return f"gain {name!r} must be finite and >= 0 (0: no derivative action), got {value!r}"
    elif not math.isfinite(value) or value <= 0:
        return f"gain {name!r} must be finite and > 0, got {value!r}"
    return None


def _check_positive(obj, may_be_zero: tuple[str, ...] = ()) -> None:
    for f in fields(obj):
        msg = _value_error(f.name, getattr(obj, f.name), f.name in may_be_zero)
        if msg:
            raise InputError(msg)


@dataclass(frozen=True)
class PDGains:
    """PD position controller, Eq. 13 and R10; paper's values (Sec. IV)."""

    Kp: float = 2.0
    """Proportional gain [A/m] (K_p1)."""
    Kd: float = 0.06
    """Derivative gain [A s/m] (K_d1); 0 gives P-only control (Ziegler-Nichols experiments)."""

    def __post_init__(self) -> None:
        _check_positive(self, may_be_zero=ZERO_ALLOWED["PDGains"])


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
    for item, name, raw in assignments(text):
        if raw is None:
            raise InputError(f"gain {item!r} is not NAME=VALUE (allowed names: {', '.join(GAIN_NAMES[controller])})")
        try:
            value = float(raw)
        except ValueError:
            raise InputError(f"gain {name!r} has value {raw.strip()!r}, which is not a number (allowed: a finite number > 0)") from None
        if name in values:
            raise InputError(f"gain {name!r} given twice")
        values[name] = value
    return make_gains(controller, values)


def allowed_forms(controller: str) -> str:
    """The forms a gain set of ``controller`` may take (for error messages)."""
    names = ", ".join(GAIN_NAMES[controller])
    return (f"None (the paper's), a dict name -> number over ({names}), a {GAIN_CLASSES[controller].__name__}, "
            f"or a sequence of {len(GAIN_NAMES[controller])} numbers ordered as ({names})")


def _describe(value) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def coerce_gains(controller: str, gains):
    """THE validation of one gain set, for ``simulate`` and every batch row: a gains dataclass.

    Accepted (:func:`allowed_forms`): None (the paper's gains), a dict name -> number (the other
    gains at the paper's), the controller's gains dataclass, or a sequence (list, tuple, 1-D
    array) of ``len(GAIN_NAMES[controller])`` numbers in that order. Every value must be a real
    number (not bool, str or None), finite and > 0 (PD's Kd may be 0). Anything else raises
    InputError naming the problem and the allowed forms.
    """
    import numpy as np

    check_controller(controller)
    cls = GAIN_CLASSES[controller]
    names = GAIN_NAMES[controller]
    if gains is None:
        return cls()
    if isinstance(gains, cls):
        return gains
    if isinstance(gains, dict):
        for key, value in gains.items():
            if key not in names:
                raise InputError(f"unknown {controller} gain {key!r} (allowed: {', '.join(names)})")
            msg = _value_error(key, value, key in ZERO_ALLOWED.get(cls.__name__, ()))
            if msg:
                raise InputError(msg)
        return make_gains(controller, {k: float(v) for k, v in gains.items()})
    if isinstance(gains, np.ndarray):
        if gains.ndim != 1:
            raise InputError(f"gains for {controller}: an array of shape {gains.shape} is not one gain set "
                             f"(allowed: {allowed_forms(controller)})")
        gains = gains.tolist()
    if isinstance(gains, (list, tuple)):
        if len(gains) != len(names):
            raise InputError(f"gains for {controller}: {len(gains)} values, need {len(names)} ordered as "
                             f"({', '.join(names)}) (allowed: {allowed_forms(controller)})")
        for name, value in zip(names, gains):
            msg = _value_error(name, value, name in ZERO_ALLOWED.get(cls.__name__, ()))
            if msg:
                raise InputError(msg)
        return cls(*(float(v) for v in gains))
    raise InputError(f"gains for {controller} must be {allowed_forms(controller)}; got {_describe(gains)}")


def gain_matrix(controller: str, gains):
    """THE validation of many gain sets (``batch_metrics``): an (n x n_gains) float array.

    ``gains``: a non-empty list or tuple of gain sets, each in a form of :func:`coerce_gains`
    (None excepted), or a 2-D array with one gain set per row. Every value obeys the rule of
    :func:`coerce_gains`. A single gain set (a flat list of numbers, a dict, a dataclass) is
    refused with a hint to wrap it in a list.
    """
    import numpy as np

    check_controller(controller)
    names = GAIN_NAMES[controller]
    ng = len(names)
    rows_hint = (f"allowed: a non-empty list of gain sets, each {allowed_forms(controller).replace('None (the paper' + chr(39) + 's), ', '')}; "
                 f"or a 2-D array with {ng} columns")
    if isinstance(gains, np.ndarray):
        if gains.ndim != 2 or gains.shape[1] != ng or gains.shape[0] == 0:
            raise InputError(f"gains for {controller}: an array of shape {gains.shape} ({rows_hint})")
        if not np.issubdtype(gains.dtype, np.number) or np.issubdtype(gains.dtype, np.complexfloating) \
                or gains.dtype == bool:
            raise InputError(f"gains for {controller}: an array of {gains.dtype} ({rows_hint})")
        G = np.array(gains, float)
        zero_ok = ZERO_ALLOWED.get(GAIN_CLASSES[controller].__name__, ())
        low_ok = np.array([n in zero_ok for n in names])
        bad = ~np.isfinite(G) | (G < 0) | ((G == 0) & ~low_ok)
        if bad.any():
            r, c = map(int, np.argwhere(bad)[0])
            raise InputError(f"gain set {r}: " + _value_error(names[c], float(G[r, c]), bool(low_ok[c])))
        return G
    if isinstance(gains, (str, bytes, dict)) or gains is None or is_dataclass(gains) \
            or not isinstance(gains, (list, tuple)):
        raise InputError(f"gains for {controller}: got {_describe(gains)} ({rows_hint})")
    if len(gains) == 0:
        raise InputError(f"gains for {controller}: the list is empty ({rows_hint})")
    if all(_is_real(v) for v in gains):
        raise InputError(f"gains for {controller}: {_describe(gains)} is one flat list of numbers, not a list of "
                         f"gain sets (for one set write [[...]]; {rows_hint})")
    rows = []
    for k, row in enumerate(gains):
        if row is None:
            raise InputError(f"gain set {k} is None ({rows_hint})")
        try:
            rows.append(gains_vector(coerce_gains(controller, row)))
        except InputError as exc:
            raise InputError(f"gain set {k}: {exc}") from None
    return np.array(rows, float)
