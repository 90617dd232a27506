"""Uncertainty sets: ranges of plant and scenario fields by SPEC name, plus design margins.

No real servo's mass, bulk modulus or leakage is known to 10 %. An uncertainty set says how
far each uncertain field may be from the scenario's value, and which margins (SPEC section 2
plus ``ehss_sym.margins``) a design must keep on every member of the set. Robust tuning
(``tuning.optimize --robust``) and the Monte Carlo check (``python -m tuning.robustness``)
read the same sets.

A set is a built-in name (``BUILTIN_SETS``: ``practical``) or a TOML file::

    name = "my-servo"            # optional; default: the file's stem
    moves = [[0.4, 0.75]]        # optional: [distance m, duration s] of moves that then hold still
    [ranges]                     # field = [lo, hi], lo < hi, by SPEC name
    m = [5.6, 8.4]
    beta = [1.6e7, 2.4e7]
    [margins]                    # optional; each key optional (default: 0, 0, no limit)
    pressure_margin = 0.05       # fraction of Ps - Pr kept from each pressure bound
    stroke_margin = 5.0          # mm kept from the stroke V0/A1
    current_limit = 0.2          # A, bound on max |i| (absent: no limit)

Fields: every plant parameter of Table I and every numeric scenario field except the sample
grid (``fs``, ``horizon``: all members share one grid); all other fields stay as the scenario
has them (``g``, ``D1``, ``D2``, ``Cd``, ``w`` and ``rho`` are accepted but do not enter the plant, R4 and
R6). A member is the scenario with the drawn values replaced (``member``, which is
``ehss_sym.overrides.apply_overrides``); unset initial pressures follow R7 on every member.

Physical members: every validation of a plant or scenario (m > 0, Ct >= 0, Ps > Pr,
|y0| < V0/A1, ...) is monotone in one field or linear in two (Ps - Pr, V0 - |y0| A1), and the
stroke margin must stay below V0/A1; such a condition holds on the whole box iff it holds at its
2^k corners, so ``check_physical`` builds every corner (at most ``MAX_RANGES`` ranges).

Moves (``UncertaintySet.moves``): the scenario's sine keeps the valve moving, and a loop tuned on it
alone can be unstable standing still (the robust ADRC set tuned without moves limit-cycled into P2 > Ps
on every move of ``tuning.robustness``). Each move (quintic, from the initial position at ``MOVE_START``,
then held to the end of the horizon) adds the nominal plant and every corner on that reference to the
members the robust tuner must keep inside the margins (``move_members``; a move that leaves less than ``HOLD_MIN`` of the horizon
to stand still is left out); their MAE counts in the robust objective like any member's (on the paper
scenario it is a tenth of the sine's).
"""
from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from ehss_sym.errors import InputError
from ehss_sym.margins import DesignMargins
from ehss_sym.overrides import OVERRIDE_NAMES, apply_overrides
from ehss_sym.reference import PointToPointReference
from ehss_sym.scenario import PRESETS, Scenario

FIXED_GRID_FIELDS: tuple[str, ...] = ("fs", "horizon")
"""Scenario fields that cannot be uncertain: every member shares one sample grid."""
UNCERTAIN_FIELDS: tuple[str, ...] = tuple(n for n in OVERRIDE_NAMES if n not in FIXED_GRID_FIELDS)
"""Fields an uncertainty set may range over (plant parameters, then scenario fields)."""
MAX_RANGES = 16
"""At most this many ranges (``check_physical`` builds all 2^k corners)."""
MARGIN_KEYS: tuple[str, ...] = ("pressure_margin", "stroke_margin", "current_limit")
"""Keys of a set file's ``[margins]`` table: fraction of Ps - Pr, mm, A."""
TOP_KEYS: tuple[str, ...] = ("name", "ranges", "margins", "moves")
MOVE_START = 0.5
"""Start [s] of every move of a set (``move_scenario``) and of ``tuning.robustness``'s check moves."""
HOLD_MIN = 1.0
"""Least standing still [s] after a move for it to count (``fitting_moves``)."""


@dataclass(frozen=True)
class UncertaintySet:
    """Ranges of uncertain fields and the margins every member must keep."""

    name: str
    """Label of the set (a built-in name or the TOML file's ``name``/stem)."""
    ranges: tuple[tuple[str, float, float], ...]
    """(field, lo, hi) per uncertain field, SPEC names, lo < hi, in the units of the field (SI; the
    plant parameters of Table I, ``fb_amplitude`` in m/s^2, ...). Their order fixes the order of
    ``corners`` and of the draws of ``sample``."""
    margins: DesignMargins = field(default_factory=DesignMargins)
    """Design margins held on every member (pressure fraction, stroke in mm, current limit in A)."""
    moves: tuple[tuple[float, float], ...] = ()
    """(distance [m], duration [s]) of the moves that hold still (module docstring); () for none."""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise InputError(f"uncertainty set name must be a non-empty string, got {self.name!r}")
        if not isinstance(self.margins, DesignMargins):
            raise InputError(f"uncertainty set {self.name!r}: margins must be a DesignMargins")
        if not self.ranges:
            raise InputError(f"uncertainty set {self.name!r} has no ranges (allowed fields: "
                             f"{', '.join(UNCERTAIN_FIELDS)})")
        if len(self.ranges) > MAX_RANGES:
            raise InputError(f"uncertainty set {self.name!r} has {len(self.ranges)} ranges "
                             f"(allowed: at most {MAX_RANGES})")
        seen = set()
        for item in self.ranges:
            if not isinstance(item, tuple) or len(item) != 3:
                raise InputError(f"uncertainty set {self.name!r}: a range must be (field, lo, hi), got {item!r}")
            name, lo, hi = item
            check_field(name, self.name)
            if name in seen:
                raise InputError(f"uncertainty set {self.name!r}: field {name!r} has two ranges")
            seen.add(name)
            for v in (lo, hi):
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise InputError(f"uncertainty set {self.name!r}: range of {name!r} must be two finite "
                                     f"numbers [lo, hi], got [{lo!r}, {hi!r}]")
            if lo > hi:
                raise InputError(f"uncertainty set {self.name!r}: range of {name!r} is reversed "
                                 f"[{lo!r}, {hi!r}] (allowed: lo < hi)")
            if lo == hi:
                raise InputError(f"uncertainty set {self.name!r}: range of {name!r} is empty [{lo!r}, {hi!r}] "
                                 f"(allowed: lo < hi; a fixed value belongs in the scenario, --set {name}=VALUE)")
        for item in self.moves:
            ok = isinstance(item, tuple) and len(item) == 2 and all(
                not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v) for v in item)
            if not ok or item[0] == 0 or item[1] <= 0:
                raise InputError(f"uncertainty set {self.name!r}: a move must be [distance m, duration s] with "
                                 f"distance != 0 and duration > 0, got {list(item) if isinstance(item, tuple) else item!r}")

    @property
    def fields(self) -> tuple[str, ...]:
        """Names of the uncertain fields, in range order."""
        return tuple(r[0] for r in self.ranges)

    @property
    def lower(self) -> np.ndarray:
        return np.array([float(r[1]) for r in self.ranges])

    @property
    def upper(self) -> np.ndarray:
        return np.array([float(r[2]) for r in self.ranges])

    def values(self, row) -> dict[str, float]:
        """Field -> value for one row of values in range order (a corner, a draw)."""
        return {name: float(v) for name, v in zip(self.fields, row)}

    def as_dict(self) -> dict:
        """Plain dict for JSON output: name, ranges (field -> [lo, hi]) and margins."""
        return {"name": self.name, "ranges": {n: [float(lo), float(hi)] for n, lo, hi in self.ranges},
                "margins": self.margins.as_dict(), "moves": [[float(d), float(T)] for d, T in self.moves]}

    def toml_text(self) -> str:
        """The set as a TOML file that ``load_uncertainty`` reads back to an equal set."""
        lines = [f"name = {_toml_string(self.name)}"]
        if self.moves:
            lines.append("moves = [" + ", ".join(f"[{float(d)!r}, {float(T)!r}]" for d, T in self.moves) + "]")
        lines += ["", "[ranges]"]
        lines += [f"{n} = [{float(lo)!r}, {float(hi)!r}]" for n, lo, hi in self.ranges]
        m = self.margins
        lines += ["", "[margins]", f"pressure_margin = {float(m.pressure)!r}", f"stroke_margin = {float(m.stroke_mm)!r}"]
        if m.current_limit is not None:
            lines.append(f"current_limit = {float(m.current_limit)!r}")
        return "\n".join(lines) + "\n"


def _toml_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def check_field(name, set_name: str = "?") -> str:
    """``name`` if an uncertainty set may range over it, else an InputError naming the allowed ones."""
    if name in FIXED_GRID_FIELDS:
        raise InputError(f"uncertainty set {set_name!r}: field {name!r} cannot be uncertain (every member shares "
                         f"one sample grid; allowed: {', '.join(UNCERTAIN_FIELDS)})")
    if name not in UNCERTAIN_FIELDS:
        raise InputError(f"uncertainty set {set_name!r}: unknown field {name!r} (allowed: {', '.join(UNCERTAIN_FIELDS)})")
    return name


BUILTIN_SETS: dict[str, UncertaintySet] = {
    "practical": UncertaintySet(
        "practical",
        (("m", 5.6, 8.4), ("beta", 1.6e7, 2.4e7), ("Ct", 4e-12, 1.6e-11), ("kq", 2.583e-4, 3.157e-4),
         ("Ps", 1.8e6, 2.2e6), ("fb_amplitude", 0.0, 0.1)),
        DesignMargins(pressure=0.05, stroke_mm=5.0), moves=((0.4, 0.75),)),
}
"""Built-in sets. ``practical``: m +-20 %, beta +-20 %, Ct x0.5..x2, kq +-10 %, Ps +-10 % of Table I,
a disturbance 0..10x Eq. 18's; 5 % pressure margin, 5 mm stroke margin, no current limit (the issue's
set), plus one move of +0.4 m in 0.75 s that then holds still (module docstring; none of the moves of
``tuning.robustness``'s check, so that check stays one the tuning never sees)."""


# ------------------------------------------------------------------------------------- members
def member(scenario: Scenario, values: dict) -> Scenario:
    """``scenario`` with the fields ``values`` (SPEC name -> number) replaced (validated)."""
    return apply_overrides(scenario, values, what="uncertainty member")


def corners(scenario: Scenario, uset: UncertaintySet) -> list[Scenario]:
    """All 2^k corner members (k = number of ranges).

    Order: ``itertools.product`` of (lo, hi) over the ranges in their order, so the first range
    varies slowest: corner j has range r at hi iff bit (k - 1 - r) of j is set (j = 0: all lo,
    j = 2^k - 1: all hi).
    """
    return [member(scenario, uset.values(row)) for row in corner_values(uset)]


def corner_values(uset: UncertaintySet) -> list[tuple[float, ...]]:
    """Values of the corners of ``corners`` in the same order (range order within a row)."""
    return list(itertools.product(*[(float(lo), float(hi)) for _, lo, hi in uset.ranges]))


def center(scenario: Scenario, uset: UncertaintySet) -> Scenario:
    """The member at the midpoint (lo + hi)/2 of every range."""
    return member(scenario, uset.values(0.5 * (uset.lower + uset.upper)))


def draws(uset: UncertaintySet, n: int, seed: int) -> np.ndarray:
    """n x k values drawn uniformly from the box (row j: the values of sample j in range order).

    ``numpy.random.default_rng(seed).random((n, k))``, mapped to lo + (hi - lo) u: all draws are
    made here, in one fixed order (sample by sample, ranges in order), so the same seed gives the
    same plants whatever evaluates them, and the first n rows of a larger draw equal a draw of n.
    """
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise InputError(f"number of samples must be an integer >= 1, got {n!r}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be an integer >= 0, got {seed!r}")
    u = np.random.default_rng(int(seed)).random((int(n), len(uset.ranges)))
    lo, hi = uset.lower, uset.upper
    return lo + (hi - lo) * u


def sample(scenario: Scenario, uset: UncertaintySet, n: int, seed: int) -> list[Scenario]:
    """n members drawn uniformly from the box (``draws``), in draw order."""
    return [member(scenario, uset.values(row)) for row in draws(uset, n, seed)]


def move_scenario(scenario: Scenario, distance: float, duration: float) -> Scenario:
    """``scenario`` with its reference replaced by a quintic move of ``distance`` [m] over ``duration`` [s]
    from its initial position at ``MOVE_START``, held to the end of its horizon."""
    ref = PointToPointReference(distance=distance, duration=duration, time=MOVE_START, start=scenario.y0)
    return dataclasses.replace(scenario, reference=ref)


def fitting_moves(scenario: Scenario, uset: UncertaintySet) -> list[tuple[float, float]]:
    """The moves of ``uset`` that fit ``scenario``'s horizon with at least ``HOLD_MIN`` of standing still
    after them (a shorter horizon tests no hold: those moves are left out, and the callers say so)."""
    return [(d, T) for d, T in uset.moves if MOVE_START + T + HOLD_MIN <= scenario.horizon]


def move_members(scenario: Scenario, uset: UncertaintySet) -> list[Scenario]:
    """Per move of ``fitting_moves`` (in order): the nominal plant, then every corner (``corners`` order), on
    that move."""
    plants = [scenario] + corners(scenario, uset)
    return [move_scenario(m, d, T) for d, T in fitting_moves(scenario, uset) for m in plants]


def check_physical(scenario: Scenario, uset: UncertaintySet) -> None:
    """InputError unless every corner of ``uset`` around ``scenario`` is a valid plant and scenario
    and the stroke margin stays below its stroke (enough for the whole box: module docstring)."""
    for row in corner_values(uset):
        values = uset.values(row)
        shown = ", ".join(f"{k}={v:g}" for k, v in values.items())
        try:
            m = member(scenario, values)
            uset.margins.stroke_limit(m.params)
        except InputError as exc:
            msg = str(exc).removeprefix("uncertainty member ").removeprefix(shown + ": ")
            raise InputError(f"uncertainty set {uset.name!r}: the corner {shown} is not a physical plant of "
                             f"scenario {scenario.name!r}: {msg}") from None
        for d, T in uset.moves:
            limit = uset.margins.stroke_limit(m.params)
            if abs(m.y0 + d) >= limit:
                raise InputError(f"uncertainty set {uset.name!r}: the move [{d:g}, {T:g}] ends beyond the stroke of "
                                 f"scenario {scenario.name!r} at the corner {shown} (allowed: |y0 + distance| < "
                                 f"{limit:.6g} m, the stroke less its margin)")


# ------------------------------------------------------------------------------------- loading
def parse_uncertainty(data: dict, name: str) -> UncertaintySet:
    """An UncertaintySet from the parsed TOML ``data`` (``name``: the default label)."""
    where = f"uncertainty set {name!r}"
    for key in data:
        if key not in TOP_KEYS:
            raise InputError(f"{where}: unknown key {key!r} (allowed: {', '.join(TOP_KEYS)})")
    label = data.get("name", name)
    if not isinstance(label, str) or not label.strip():
        raise InputError(f"{where}: 'name' must be a non-empty string, got {label!r}")
    ranges = data.get("ranges")
    if not isinstance(ranges, dict):
        raise InputError(f"{where}: needs a [ranges] table of field = [lo, hi] (allowed fields: "
                         f"{', '.join(UNCERTAIN_FIELDS)})")
    items = []
    for key, value in ranges.items():
        check_field(key, label)
        if not isinstance(value, list) or len(value) != 2:
            raise InputError(f"{where}: range of {key!r} must be [lo, hi] (two numbers), got {value!r}")
        for v in value:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise InputError(f"{where}: range of {key!r} must be two numbers [lo, hi], got {value!r}")
        items.append((key, float(value[0]), float(value[1])))
    margins = data.get("margins", {})
    if not isinstance(margins, dict):
        raise InputError(f"{where}: 'margins' must be a table with keys {', '.join(MARGIN_KEYS)}, got {margins!r}")
    for key, value in margins.items():
        if key not in MARGIN_KEYS:
            raise InputError(f"{where}: unknown margin {key!r} (allowed: {', '.join(MARGIN_KEYS)})")
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where}: margin {key!r} must be a number, got {value!r}")
    try:
        dm = DesignMargins(pressure=float(margins.get("pressure_margin", 0.0)),
                           stroke_mm=float(margins.get("stroke_margin", 0.0)),
                           current_limit=None if "current_limit" not in margins else float(margins["current_limit"]))
    except InputError as exc:
        raise InputError(f"{where}: {exc}") from None
    moves = data.get("moves", [])
    if not isinstance(moves, list) or not all(isinstance(mv, list) and len(mv) == 2 for mv in moves):
        raise InputError(f"{where}: 'moves' must be a list of [distance m, duration s], got {moves!r}")
    for mv in moves:
        if any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in mv):
            raise InputError(f"{where}: a move must be two numbers [distance m, duration s], got {mv!r}")
    return UncertaintySet(label, tuple(items), dm, tuple((float(d), float(T)) for d, T in moves))


def load_uncertainty(name_or_path: str | Path, scenario: Scenario | None = None) -> UncertaintySet:
    """A built-in set by name (``BUILTIN_SETS``) or a ``.toml`` file, checked physical around
    ``scenario`` (default: the ``paper`` preset) with ``check_physical``.

    Every problem (missing or unreadable file, malformed TOML, unknown field or key, a range that is
    not two numbers, empty or reversed, a corner that is no physical plant, bad margins) raises
    InputError with one line naming it and the allowed values.
    """
    text = str(name_or_path)
    if text.endswith(".toml"):
        path = Path(text)
        if not path.is_file():
            raise InputError(f"uncertainty set file {text!r} not found")
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except OSError as exc:
            raise InputError(f"uncertainty set file {text!r} cannot be read: {exc.strerror}") from None
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise InputError(f"uncertainty set file {text!r} is not valid TOML: {exc}") from None
        uset = parse_uncertainty(data, path.stem)
    elif text in BUILTIN_SETS:
        uset = BUILTIN_SETS[text]
    else:
        raise InputError(f"unknown uncertainty set {text!r} (allowed: {', '.join(sorted(BUILTIN_SETS))} "
                         "or a .toml file)")
    check_physical(PRESETS["paper"] if scenario is None else scenario, uset)
    return uset
