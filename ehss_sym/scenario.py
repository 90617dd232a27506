"""Scenarios: plant parameters, reference, disturbance, sampling, horizon, initial state.

A scenario is the whole numerical set-up of one simulation (SPEC sections 1 and 3).
The preset ``paper`` is the paper's; a TOML file overrides any field of a preset by
its SPEC name (a flat table: ``m = 8.0``, ``fs = 500``, ``horizon = 2.0``, and
optionally ``preset = "paper"`` to name the base). The reference is a table,
``reference = { kind = "step", amplitude = 0.3, time = 0.1 }`` (kinds and keys:
``ehss_sym.reference``); the flat keys ``yd_amplitude``/``yd_frequency`` set the default sine.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from .errors import InputError
from .parameters import PARAMETER_NAMES, PlantParameters
from .reference import SINE, Reference, check_reference, reference_dict, reference_from_table, reference_period

PLANTS: tuple[str, ...] = ("full", "reduced")


@dataclass(frozen=True)
class Scenario:
    """One simulation set-up. Times in s, positions in m, pressures in Pa."""

    name: str = "paper"
    """Label of the scenario (the preset name or the TOML file's stem)."""
    plant: str = "full"
    """``full``: the plant of SPEC section 1; ``reduced``: the paper's reduced model Eq. 15,
    y'' = reduced_b0*i + f_b(t), which is NOT the paper's plant (explanatory scenario only)."""
    reduced_b0: float = 1.0
    """Input gain of the reduced model [m/(s^2 A)] (Eq. 15 with Table II's b0 = 1)."""
    params: PlantParameters = field(default_factory=PlantParameters)
    """Plant parameters (Table I)."""
    yd_amplitude: float = math.pi / 4
    """Reference amplitude [m]: y_d = A sin(2 pi f t) (Eq. 12; the ``sine`` reference only)."""
    yd_frequency: float = 1.0
    """Reference frequency f [Hz] (Eq. 12; the ``sine`` reference only)."""
    reference: Reference = SINE
    """Kind of reference y_d(t): the paper's sine (default, amplitude and frequency above) or a step,
    point-to-point move, multisine or file reference of ``ehss_sym.reference``."""
    fb_amplitude: float = 0.01
    """Disturbance amplitude [m/s^2] added to v' (Eq. 18, R5)."""
    fb_frequency: float = 5.0
    """Disturbance frequency [Hz]: f_b = a sin(2 pi 5 t) = a sin(10 pi t) (Eq. 18)."""
    fs: float = 1000.0
    """Sampling frequency [Hz] (Sec. III): Ts = 1/fs."""
    horizon: float = 5.0
    """Simulated time T [s]; must be a whole number of samples (SPEC 3)."""
    y0: float = 0.0
    """Initial position [m] (R7)."""
    v0: float = 0.0
    """Initial velocity [m/s] (R7)."""
    P1_0: float | None = None
    """Initial head-side pressure [Pa]; None: P2_0*A2/A1, force balance (R7)."""
    P2_0: float | None = None
    """Initial rod-side pressure [Pa]; None: (Ps + Pr)/2 (R7)."""
    load_force: float = 0.0
    """Load step [N] (not in the paper): a constant force on the load from ``load_time`` on, added to v'
    as the acceleration load_force/m like R5's f_b (0: no load step)."""
    load_time: float = 0.0
    """Time [s] at which the load step is applied."""

    def __post_init__(self) -> None:
        if self.plant not in PLANTS:
            raise InputError(f"scenario key 'plant' = {self.plant!r} is not allowed (allowed: {', '.join(PLANTS)})")
        check_reference(self.reference)
        for f in fields(self):
            if f.name in ("name", "params", "plant", "reference"):
                continue
            value = getattr(self, f.name)
            if value is None and f.name in ("P1_0", "P2_0"):
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise InputError(f"scenario key {f.name!r} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise InputError(f"scenario key {f.name!r} must be finite, got {value!r}")
        for name in ("fs", "horizon", "yd_frequency", "fb_frequency"):
            if getattr(self, name) <= 0:
                raise InputError(f"scenario key {name!r} must be > 0, got {getattr(self, name)!r}")
        n = self.horizon * self.fs
        if not math.isfinite(n):
            raise InputError(f"scenario keys 'horizon' = {self.horizon!r} s and 'fs' = {self.fs!r} Hz give a number "
                             "of samples that is not finite (allowed: horizon * fs a finite whole number)")
        if abs(n - round(n)) > 1e-9 * max(1.0, n):
            raise InputError(
                f"scenario key 'horizon' = {self.horizon!r} s is not a whole number of samples "
                f"at fs = {self.fs!r} Hz (allowed: multiples of Ts = {1.0 / self.fs!r} s)"
            )
        if round(n) < 1:
            raise InputError(f"scenario key 'horizon' = {self.horizon!r} s is shorter than one sample "
                             f"(allowed: multiples >= 1 of Ts = {1.0 / self.fs!r} s)")
        if abs(self.y0) >= self.params.stroke:
            raise InputError(
                f"scenario key 'y0' must satisfy |y0| < V0/A1 = {self.params.stroke:.6g} m, got {self.y0!r}"
            )
        P1, P2 = self.initial_state()[2:]
        if not math.isfinite(P2):
            raise InputError(f"the initial pressure P2_0 = (Ps + Pr)/2 of rule R7 is not finite (Ps = {self.params.Ps!r} Pa, "
                             f"Pr = {self.params.Pr!r} Pa; allowed: a finite sum, or set P2_0)")
        if not math.isfinite(P1):
            p = self.params
            raise InputError(f"the initial pressure P1_0 = P2_0 A2/A1 of rule R7 is not finite (A2 = {p.A2!r} m^2, "
                             f"A1 = {p.A1!r} m^2; allowed: A2/A1 with a finite P1_0, or set P1_0)")

    @property
    def Ts(self) -> float:
        """Sampling period [s]."""
        return 1.0 / self.fs

    @property
    def n_samples(self) -> int:
        """Number of samples N = T*fs."""
        return int(round(self.horizon * self.fs))

    @property
    def period_samples(self) -> int | None:
        """Samples in one reference period (rounded); None when the reference is not periodic."""
        period = reference_period(self)
        n = None if period is None else self.fs * period
        # a period of more samples than a float holds (yd_frequency 5e-324) fits no horizon: as if none
        return None if n is None or not math.isfinite(n) else int(round(n))

    def initial_state(self) -> tuple[float, float, float, float]:
        """Initial plant state (y, v, P1, P2) with rule R7 for unset pressures."""
        p = self.params
        P2 = 0.5 * (p.Ps + p.Pr) if self.P2_0 is None else float(self.P2_0)
        P1 = P2 * p.A2 / p.A1 if self.P1_0 is None else float(self.P1_0)
        return (float(self.y0), float(self.v0), P1, P2)

    def with_horizon(self, horizon: float) -> "Scenario":
        """The same scenario over another horizon [s] (validated)."""
        return replace(self, horizon=float(horizon))

    def signal_vector(self) -> list[float]:
        """Numeric values of ``SIGNAL_PARAM_NAMES`` (reference and disturbance)."""
        return [self.yd_amplitude, self.yd_frequency, self.fb_amplitude, self.fb_frequency]

    @property
    def has_chambers(self) -> bool:
        """True for the full plant: the chamber-volume and pressure checks of SPEC 2 apply."""
        return self.plant == "full"

    def as_dict(self) -> dict:
        """Plain dict of every field (pressures resolved by R7) for JSON output."""
        y, v, P1, P2 = self.initial_state()
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("params", "reference")}
        out.update(P1_0=P1, P2_0=P2, reference=reference_dict(self))
        out["params"] = {name: getattr(self.params, name) for name in PARAMETER_NAMES}
        return out


SCENARIO_KEYS: tuple[str, ...] = tuple(f.name for f in fields(Scenario) if f.name not in ("name", "params"))

PRESETS: dict[str, Scenario] = {
    "paper": Scenario(),
    "reduced": Scenario(name="reduced", plant="reduced"),
    "long-stroke": Scenario(name="long-stroke", params=PlantParameters(V0=2.3e-4)),
}
"""Named scenarios usable by every command. Only ``paper`` is the paper's model: ``reduced``
replaces the plant by Eq. 15 (b0 = 1, f_b as given) and ``long-stroke`` has V0 = 2.3e-4 m^3 so
that the stroke V0/A1 = 1.30 m covers the reference (SPEC 2 note)."""


def preset(name: str) -> Scenario:
    """The preset scenario ``name``."""
    try:
        return PRESETS[name]
    except KeyError:
        raise InputError(f"unknown scenario {name!r} (allowed: {', '.join(sorted(PRESETS))} or a .toml file)") from None


def with_overrides(base: Scenario, overrides: dict, name: str | None = None, base_dir=None) -> Scenario:
    """``base`` with fields replaced by SPEC name; parameters of Table I and scenario keys alike.

    ``reference`` is a table (``ehss_sym.reference.reference_from_table``); a relative reference
    file is resolved against ``base_dir`` (the TOML file's folder). The flat keys ``yd_amplitude``
    and ``yd_frequency`` belong to the sine reference only.
    """
    param_over, scen_over = {}, {}
    overrides = dict(overrides)
    reference = base.reference
    if "reference" in overrides:
        reference, sine_keys = reference_from_table(overrides.pop("reference"), base_dir)
        for key, value in sine_keys.items():
            if key in overrides:
                raise InputError(f"scenario keys {key!r} and 'reference.{key[3:]}' both set the sine reference: "
                                 "give one of them")
            overrides[key] = value
    if reference.kind != "sine":
        for key in ("yd_amplitude", "yd_frequency"):
            if key in overrides:
                raise InputError(f"scenario key {key!r} applies to the sine reference only, not to kind "
                                 f"{reference.kind!r} (set the reference table's own keys)")
    for key, value in overrides.items():
        if key in PARAMETER_NAMES:
            param_over[key] = value
        elif key in SCENARIO_KEYS:
            scen_over[key] = value
        else:
            allowed = ", ".join(("preset",) + PARAMETER_NAMES + SCENARIO_KEYS)
            raise InputError(f"unknown scenario key {key!r} (allowed: {allowed})")
    plant = scen_over.pop("plant", base.plant)
    if not isinstance(plant, str):
        raise InputError(f"scenario key 'plant' must be a string (allowed: {', '.join(PLANTS)}), got {plant!r}")
    for key, value in list(param_over.items()) + list(scen_over.items()):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"scenario key {key!r} must be a number, got {value!r}")
    params = replace(base.params, **{k: float(v) for k, v in param_over.items()})
    return replace(base, name=name or base.name, params=params, plant=plant, reference=reference,
                   **{k: float(v) for k, v in scen_over.items()})


def load_scenario(spec: str | Path) -> Scenario:
    """A preset by name, or a TOML file (``*.toml``) overriding a preset."""
    text = str(spec)
    if not text.endswith(".toml"):
        return preset(text)
    path = Path(text)
    if not path.is_file():
        raise InputError(f"scenario file {text!r} not found")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8-sig"))  # a UTF-8 byte-order mark is accepted
    except OSError as exc:
        raise InputError(f"scenario file {text!r} cannot be read: {exc.strerror}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"scenario file {text!r} is not valid TOML: {exc}") from None
    base_name = data.pop("preset", "paper")
    if not isinstance(base_name, str):
        raise InputError(f"scenario key 'preset' must be a string naming a preset, got {base_name!r}")
    return with_overrides(preset(base_name), data, name=path.stem, base_dir=path.resolve().parent)
