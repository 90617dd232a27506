"""Reference trajectories y_d(t) beyond the paper's sine: step, point-to-point, multisine, file.

A scenario's ``reference`` is one of the frozen dataclasses below. Every kind gives y_d [m] and
its time derivative y_d' [m/s] twice, from one definition:

- :func:`reference_values` ``(scenario, t) -> (yd, yd_dot)``: numpy, for the metrics, the
  fast-path reference samples, the stroke bound and the CSV output;
- :func:`reference_expression` ``(scenario_or_spec, t, p=None) -> (yd, yd_dot)``: CasADi (SX or
  MX), what the closed loop evaluates (``ehss_sym.plant.reference``).

Kinds (TOML: ``reference = { kind = "...", ... }``; times in s, positions in m):

- ``sine`` (default, Eq. 12): y_d = A sin(2 pi f t). Amplitude and frequency are the scenario's
  ``yd_amplitude`` and ``yd_frequency`` (also accepted as ``amplitude``/``frequency`` in the table);
  symbolically they are read from the parameter vector p (``yd_amp``, ``yd_freq``), exactly as
  before this module existed.
- ``step``: y_d = amplitude for t >= time, 0 before. y_d' = 0 everywhere: the step's impulse is
  not applied (continuous PD sees the step through Kp only; the ADRC's TD smooths it anyway).
- ``point-to-point`` (alias ``ramp``): a smooth move from ``start`` by ``distance`` over
  ``duration`` beginning at ``time``: y_d = start + distance*s(tau), tau = clip((t - time)/duration,
  0, 1), with ``profile`` ``quintic`` s = 10 tau^3 - 15 tau^4 + 6 tau^5 (zero velocity and
  acceleration at both ends) or ``cycloidal`` s = tau - sin(2 pi tau)/(2 pi) (zero velocity and
  acceleration at both ends, peak velocity 2 distance/duration). y_d' = distance/duration*s'(tau).
- ``multisine``: y_d = sum_j a_j sin(2 pi f_j t + phi_j) (``amplitudes`` [m], ``frequencies``
  [Hz], ``phases`` [rad], default 0); y_d' its exact derivative. Periodic with the fundamental
  1/gcd(f_j) when every f_j is a fraction p/q with q <= 100 (for the steady-state metrics).
- ``file``: a CSV of (t [s], y_d [m]) rows (``path``; relative paths are resolved against the
  folder of the TOML file), t strictly increasing. y_d is the piecewise-LINEAR interpolation of
  the rows, held at the first/last value outside their time range; y_d' is the exact derivative
  of that interpolant (the slope of the segment containing t, 0 outside the range), so the TD and
  the continuous modes see the derivative of the very signal the sampled controller reads. A file
  whose rows lie on the sample grid reproduces those samples exactly (up to rounding).
  Symbolically: a CasADi ``linear`` interpolant (an SX call node, so kernels expand and compile).

Only the sine has a period in general, so only it (and a commensurate multisine) gets a
steady-state MAE and a lag (``Scenario.period_samples`` is None otherwise).
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from fractions import Fraction
from functools import lru_cache
from pathlib import Path
from typing import Union

import casadi as ca
import numpy as np

from .errors import InputError

REFERENCE_KINDS: tuple[str, ...] = ("sine", "step", "point-to-point", "multisine", "file")
"""Allowed values of ``reference.kind`` (plus the alias ``ramp`` for ``point-to-point``)."""
KIND_ALIASES: dict[str, str] = {"ramp": "point-to-point"}
PROFILES: tuple[str, ...] = ("quintic", "cycloidal")
"""Motion laws of the point-to-point reference."""


@dataclass(frozen=True)
class SineReference:
    """y_d = A sin(2 pi f t) (Eq. 12) with A, f the scenario's ``yd_amplitude``, ``yd_frequency``."""

    kind = "sine"

    def as_dict(self) -> dict:
        return {"kind": self.kind}


@dataclass(frozen=True)
class StepReference:
    """y_d = amplitude for t >= time, else 0; y_d' = 0 (the impulse of the step is not applied)."""

    amplitude: float
    """Height of the step [m]."""
    time: float = 0.0
    """Time of the step [s] (>= 0)."""
    kind = "step"

    def __post_init__(self) -> None:
        _check_number("amplitude", self.amplitude)
        _check_number("time", self.time, minimum=0.0)
        _as_floats(self, ("amplitude", "time"))

    def as_dict(self) -> dict:
        return {"kind": self.kind, "amplitude": self.amplitude, "time": self.time}


@dataclass(frozen=True)
class PointToPointReference:
    """A smooth move from ``start`` by ``distance`` over ``duration`` starting at ``time``."""

    distance: float
    """Length of the move [m] (signed)."""
    duration: float
    """Duration of the move [s] (> 0)."""
    time: float = 0.0
    """Start of the move [s] (>= 0)."""
    start: float = 0.0
    """Position before the move [m]."""
    profile: str = "quintic"
    """``quintic`` (s = 10 tau^3 - 15 tau^4 + 6 tau^5) or ``cycloidal`` (s = tau - sin(2 pi tau)/(2 pi))."""
    kind = "point-to-point"

    def __post_init__(self) -> None:
        _check_number("distance", self.distance)
        _check_number("duration", self.duration, positive=True)
        _check_number("time", self.time, minimum=0.0)
        _check_number("start", self.start)
        _as_floats(self, ("distance", "duration", "time", "start"))
        if self.profile not in PROFILES:
            raise InputError(f"scenario key 'reference.profile' = {self.profile!r} is not allowed "
                             f"(allowed: {', '.join(PROFILES)})")

    def as_dict(self) -> dict:
        return {"kind": self.kind, "distance": self.distance, "duration": self.duration, "time": self.time,
                "start": self.start, "profile": self.profile}


@dataclass(frozen=True)
class MultisineReference:
    """y_d = sum_j a_j sin(2 pi f_j t + phi_j)."""

    amplitudes: tuple[float, ...]
    """a_j [m]."""
    frequencies: tuple[float, ...]
    """f_j [Hz] (> 0)."""
    phases: tuple[float, ...] = ()
    """phi_j [rad]; empty: all zero."""
    kind = "multisine"

    def __post_init__(self) -> None:
        for name in ("amplitudes", "frequencies", "phases"):
            value = getattr(self, name)
            if not isinstance(value, (list, tuple)):
                raise InputError(f"scenario key 'reference.{name}' must be a list of numbers, got {value!r}")
            for x in value:
                _check_number(name, x, positive=name == "frequencies", what="a list of")
            object.__setattr__(self, name, tuple(float(x) for x in value))
        if not self.amplitudes:
            raise InputError("scenario key 'reference.amplitudes' must be a non-empty list of numbers")
        if not self.phases:
            object.__setattr__(self, "phases", (0.0,) * len(self.amplitudes))
        if not (len(self.amplitudes) == len(self.frequencies) == len(self.phases)):
            raise InputError(f"scenario keys 'reference.amplitudes', 'reference.frequencies' and 'reference.phases' "
                             f"must have the same length, got {len(self.amplitudes)}, {len(self.frequencies)}, "
                             f"{len(self.phases)}")

    @property
    def period_s(self) -> float | None:
        """1/gcd(f_j) [s] when every f_j is a fraction with denominator <= 100 (to 1e-9 relative), else None."""
        fr = [Fraction(f).limit_denominator(100) for f in self.frequencies]
        if any(abs(float(q) - f) > 1e-9 * f for q, f in zip(fr, self.frequencies)):
            return None
        den = math.lcm(*[q.denominator for q in fr])
        g = math.gcd(*[q.numerator * (den // q.denominator) for q in fr])  # gcd of f_j in units of 1/den Hz
        return float(den / g)

    def as_dict(self) -> dict:
        return {"kind": self.kind, "amplitudes": list(self.amplitudes), "frequencies": list(self.frequencies),
                "phases": list(self.phases)}


@dataclass(frozen=True)
class FileReference:
    """Piecewise-linear interpolation of (t, y_d) rows read from a CSV file."""

    times: tuple[float, ...]
    """Sample times [s], strictly increasing (at least two)."""
    values: tuple[float, ...]
    """y_d at those times [m]."""
    path: str = ""
    """The file the rows came from (for the record only; equality and hashing use the rows)."""
    kind = "file"

    def __post_init__(self) -> None:
        t = np.asarray(self.times, float)
        v = np.asarray(self.values, float)
        where = f"reference file {self.path!r}" if self.path else "file reference"
        if t.ndim != 1 or t.shape != v.shape or len(t) < 2:
            raise InputError(f"{where} needs at least two rows of (t, y_d), got {len(t)}")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
            raise InputError(f"{where} holds a non-finite number")
        bad = np.nonzero(np.diff(t) <= 0)[0]
        if len(bad):
            raise InputError(f"{where}: times must be strictly increasing, row {bad[0] + 2} has t = {t[bad[0] + 1]!r} "
                             f"after {t[bad[0]]!r}")
        object.__setattr__(self, "times", tuple(float(x) for x in t))
        object.__setattr__(self, "values", tuple(float(x) for x in v))

    def __eq__(self, other) -> bool:
        return isinstance(other, FileReference) and self.times == other.times and self.values == other.values

    def __hash__(self) -> int:
        return hash((self.kind, self.times, self.values))

    @classmethod
    def from_csv(cls, path: str | Path) -> "FileReference":
        """Rows ``t, y_d`` (comma-separated; one optional header line; ``#`` comments and blank lines skipped)."""
        return cls(*read_reference_csv(path), path=str(path))

    def as_dict(self) -> dict:
        return {"kind": self.kind, "path": self.path, "rows": len(self.times), "t_first": self.times[0],
                "t_last": self.times[-1]}


Reference = Union[SineReference, StepReference, PointToPointReference, MultisineReference, FileReference]
REFERENCE_CLASSES = (SineReference, StepReference, PointToPointReference, MultisineReference, FileReference)
SINE = SineReference()
"""The paper's reference (Eq. 12); the default of every scenario."""


def _as_floats(obj, names: tuple[str, ...]) -> None:
    """Store the (checked) numeric fields of a frozen spec as floats (TOML integers included)."""
    for name in names:
        object.__setattr__(obj, name, float(getattr(obj, name)))


def _check_number(name: str, value, positive: bool = False, minimum: float | None = None, what: str = "") -> None:
    kind = f"{what} numbers" if what else "a number"
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"scenario key 'reference.{name}' must be {kind} (finite), got {value!r}")
    if positive and value <= 0:
        raise InputError(f"scenario key 'reference.{name}' must be > 0, got {value!r}")
    if minimum is not None and value < minimum:
        raise InputError(f"scenario key 'reference.{name}' must be >= {minimum:g}, got {value!r}")


def read_reference_csv(path: str | Path) -> tuple[list[float], list[float]]:
    """(times, values) of a reference CSV; InputError naming the file and the line on any defect."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"reference file {str(path)!r} (scenario key 'reference.path') not found")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"reference file {str(path)!r} cannot be read: {exc}") from None
    times, values = [], []
    first_data = True
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        cells = [c.strip() for c in row]
        if not cells or not any(cells) or cells[0].startswith("#"):
            continue
        if len(cells) != 2:
            raise InputError(f"reference file {str(path)!r} line {lineno}: expected 2 columns (t [s], y_d [m]), "
                             f"got {len(cells)}")
        try:
            t, v = float(cells[0]), float(cells[1])
        except ValueError:
            if first_data and not times:  # one header line
                first_data = False
                continue
            raise InputError(f"reference file {str(path)!r} line {lineno}: {','.join(row)!r} is not two numbers"
                             ) from None
        first_data = False
        times.append(t)
        values.append(v)
    return times, values


_TABLE_KEYS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    # kind: (required keys, optional keys)
    "sine": ((), ("amplitude", "frequency")),
    "step": (("amplitude",), ("time",)),
    "point-to-point": (("distance", "duration"), ("time", "start", "profile")),
    "multisine": (("amplitudes", "frequencies"), ("phases",)),
    "file": (("path",), ()),
}


def reference_from_table(table, base_dir: str | Path | None = None) -> tuple[Reference, dict]:
    """Parse a TOML ``reference`` table into (reference, scenario overrides).

    The overrides are the flat sine keys (``yd_amplitude``, ``yd_frequency``) for a ``sine`` table,
    else empty. ``base_dir`` resolves a relative ``path`` of a ``file`` reference (the folder of the
    TOML file). Raises :class:`InputError` naming the offending key.
    """
    if isinstance(table, (SineReference, StepReference, PointToPointReference, MultisineReference, FileReference)):
        return table, {}
    if isinstance(table, str):
        table = {"kind": table}
    if not isinstance(table, dict):
        raise InputError(f"scenario key 'reference' must be a table such as {{ kind = \"step\", amplitude = 0.3 }}, "
                         f"got {table!r}")
    data = dict(table)
    kind = data.pop("kind", "sine")
    allowed_kinds = ", ".join(REFERENCE_KINDS + tuple(KIND_ALIASES))
    if not isinstance(kind, str) or KIND_ALIASES.get(kind, kind) not in REFERENCE_KINDS:
        raise InputError(f"scenario key 'reference.kind' = {kind!r} is not allowed (allowed: {allowed_kinds})")
    kind = KIND_ALIASES.get(kind, kind)
    required, optional = _TABLE_KEYS[kind]
    for key in data:
        if key not in required + optional:
            raise InputError(f"unknown scenario key 'reference.{key}' for kind {kind!r} "
                             f"(allowed: {', '.join(('kind',) + required + optional)})")
    for key in required:
        if key not in data:
            raise InputError(f"scenario key 'reference.{key}' is required for kind {kind!r}")
    if kind == "sine":
        for key in data:
            _check_number(key, data[key], positive=key == "frequency")
        names = {"amplitude": "yd_amplitude", "frequency": "yd_frequency"}
        return SINE, {names[k]: float(v) for k, v in data.items()}
    if kind == "step":
        return StepReference(**data), {}
    if kind == "point-to-point":
        profile = data.get("profile", "quintic")
        if not isinstance(profile, str):
            raise InputError(f"scenario key 'reference.profile' must be a string (allowed: {', '.join(PROFILES)}), "
                             f"got {profile!r}")
        return PointToPointReference(**data), {}
    if kind == "multisine":
        return MultisineReference(**data), {}
    path = data["path"]
    if not isinstance(path, str) or not path:
        raise InputError(f"scenario key 'reference.path' must be a file name, got {path!r}")
    p = Path(path).expanduser()
    if not p.is_absolute() and base_dir is not None:
        p = Path(base_dir) / p
    return FileReference.from_csv(p), {}


def reference_dict(scenario) -> dict:
    """JSON object of the scenario's reference (the sine with its amplitude and frequency)."""
    ref = scenario.reference
    if ref.kind == "sine":
        return {"kind": "sine", "amplitude": scenario.yd_amplitude, "frequency": scenario.yd_frequency}
    return ref.as_dict()


def reference_period(scenario) -> float | None:
    """Period of the scenario's reference [s], or None when it is not periodic."""
    ref = scenario.reference
    if ref.kind == "sine":
        return 1.0 / scenario.yd_frequency
    if ref.kind == "multisine":
        return ref.period_s
    return None


# ------------------------------------------------------------------------------------------ numbers
def _profile_numpy(profile: str, tau):
    if profile == "quintic":
        return tau**3 * (10 - 15 * tau + 6 * tau**2), 30 * tau**2 * (1 - tau) ** 2
    return tau - np.sin(2 * np.pi * tau) / (2 * np.pi), 1 - np.cos(2 * np.pi * tau)


def reference_values(scenario, t) -> tuple[np.ndarray, np.ndarray]:
    """(y_d(t) [m], y_d'(t) [m/s]) of ``scenario``'s reference at the times ``t`` [s] (numpy).

    The one numeric definition used by simulation, fast path, tuning and the stroke bound; the
    sine is computed exactly as before (``A*np.sin(2*np.pi*f*t)``).
    """
    t = np.asarray(t, float)
    ref = scenario.reference
    if ref.kind == "sine":
        A, f = scenario.yd_amplitude, scenario.yd_frequency
        return A * np.sin(2 * np.pi * f * t), A * 2 * np.pi * f * np.cos(2 * np.pi * f * t)
    if ref.kind == "step":
        return np.where(t >= ref.time, float(ref.amplitude), 0.0), np.zeros_like(t)
    if ref.kind == "point-to-point":
        tau = np.clip((t - ref.time) / ref.duration, 0.0, 1.0)
        s, ds = _profile_numpy(ref.profile, tau)
        return ref.start + ref.distance * s, ref.distance / ref.duration * ds
    if ref.kind == "multisine":
        yd, yd_dot = np.zeros_like(t), np.zeros_like(t)
        for a, f, phi in zip(ref.amplitudes, ref.frequencies, ref.phases):
            w = 2 * np.pi * f
            yd = yd + a * np.sin(w * t + phi)
            yd_dot = yd_dot + a * w * np.cos(w * t + phi)
        return yd, yd_dot
    ts, vs = np.asarray(ref.times), np.asarray(ref.values)
    yd = np.interp(t, ts, vs)
    j = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, len(ts) - 2)
    slope = (vs[j + 1] - vs[j]) / (ts[j + 1] - ts[j])
    return yd, np.where((t < ts[0]) | (t >= ts[-1]), 0.0, slope)


# ------------------------------------------------------------------------------------------ symbols
@lru_cache(maxsize=None)
def file_reference_function(ref: FileReference) -> ca.Function:
    """Named Function ``file_reference(t) -> (yd, yd_dot)``: the clamped linear interpolant and its slope."""
    interp = ca.interpolant("file_reference_interp", "linear", [list(ref.times)], list(ref.values))
    t = ca.SX.sym("t")
    t0, t1 = ref.times[0], ref.times[-1]
    tc = ca.fmin(ca.fmax(t, t0), t1)
    yd = interp(tc)
    inside = ca.logic_and(t >= t0, t < t1)
    yd_dot = ca.if_else(inside, ca.jacobian(interp(t), t), 0)
    f = ca.Function("file_reference", [t], [yd, yd_dot], ["t"], ["yd", "yd_dot"])
    assert not f.has_free()
    return f


def _profile_symbolic(profile: str, tau):
    if profile == "quintic":
        return tau**3 * (10 - 15 * tau + 6 * tau**2), 30 * tau**2 * (1 - tau) ** 2
    return tau - ca.sin(2 * ca.pi * tau) / (2 * ca.pi), 1 - ca.cos(2 * ca.pi * tau)


def reference_expression(source, t, p=None):
    """(y_d(t), y_d'(t)) as CasADi expressions of ``t`` (SX or MX).

    ``source`` is a scenario or a reference spec. The sine reads its amplitude and frequency
    from the parameter vector ``p`` (``yd_amp``, ``yd_freq``, ordered as ``ehss_sym.plant.P_NAMES``)
    when ``p`` is given, else from the scenario; every other kind is baked from its numbers.
    """
    ref = getattr(source, "reference", source)
    if ref.kind == "sine":
        if p is not None:
            from .plant import P_NAMES

            A, f = p[P_NAMES.index("yd_amp")], p[P_NAMES.index("yd_freq")]
        elif hasattr(source, "yd_amplitude"):
            A, f = source.yd_amplitude, source.yd_frequency
        else:
            raise InputError("the sine reference reads its amplitude and frequency from the scenario or from p")
        omega = 2 * ca.pi * f
        return A * ca.sin(omega * t), A * omega * ca.cos(omega * t)
    if ref.kind == "step":
        return ca.if_else(t >= ref.time, ref.amplitude, 0.0), 0 * t
    if ref.kind == "point-to-point":
        tau = ca.fmin(ca.fmax((t - ref.time) / ref.duration, 0.0), 1.0)
        s, ds = _profile_symbolic(ref.profile, tau)
        return ref.start + ref.distance * s, ref.distance / ref.duration * ds
    if ref.kind == "multisine":
        yd, yd_dot = 0 * t, 0 * t
        for a, f, phi in zip(ref.amplitudes, ref.frequencies, ref.phases):
            w = 2 * math.pi * f
            yd = yd + a * ca.sin(w * t + phi)
            yd_dot = yd_dot + a * w * ca.cos(w * t + phi)
        return yd, yd_dot
    out = file_reference_function(ref)(t)
    return out[0], out[1]


def check_reference(ref) -> Reference:
    """``ref`` if it is a reference spec of this module, else InputError."""
    if not isinstance(ref, REFERENCE_CLASSES):
        raise InputError(f"scenario key 'reference' must be one of {', '.join(c.__name__ for c in REFERENCE_CLASSES)}, "
                         f"got {ref!r}")
    return ref


__all__ = ["FileReference", "MultisineReference", "PointToPointReference", "REFERENCE_KINDS", "Reference", "SINE",
           "SineReference", "StepReference", "read_reference_csv", "reference_dict", "reference_expression",
           "reference_from_table", "reference_period", "reference_values"]
