"""``--set NAME=VALUE,...``: change plant parameters and numeric scenario fields by SPEC name.

A perturbation needs no TOML file: ``--set m=7.7,beta=1.8e7,fb_amplitude=0.1``. Names are the
SPEC names of the plant parameters (Table I: ``m, A1, ..., kc``, see
``ehss_sym.parameters.PARAMETER_NAMES``) and of the numeric scenario fields (``yd_amplitude``,
``fb_amplitude``, ``horizon``, ...; everything of ``ehss_sym.scenario.Scenario`` but its
``name``, ``plant`` and ``params``), listed in ``OVERRIDE_NAMES``.

``apply_overrides`` is the one place that replaces such fields in a scenario; the members of an
uncertainty set (``tuning.uncertainty.member``) are built with it too. The result is validated
like any scenario (``PlantParameters`` and ``Scenario`` checks: m > 0, Ps > Pr, ...).
"""
from __future__ import annotations

import math

from .errors import InputError, assignments
from .parameters import PARAMETER_NAMES
from .scenario import SCENARIO_KEYS, Scenario, with_overrides

SCENARIO_NUMERIC_NAMES: tuple[str, ...] = tuple(k for k in SCENARIO_KEYS if k != "plant")
"""Numeric scenario fields settable by name (``plant`` is a string and is chosen by the preset)."""
OVERRIDE_NAMES: tuple[str, ...] = PARAMETER_NAMES + SCENARIO_NUMERIC_NAMES
"""Every name ``--set`` accepts: plant parameters first (Table I order), then scenario fields."""


def _allowed() -> str:
    return ", ".join(OVERRIDE_NAMES)


def check_override_name(name: str, what: str = "--set") -> str:
    """``name`` if it is in ``OVERRIDE_NAMES``, else an InputError naming the allowed names."""
    if name not in OVERRIDE_NAMES:
        raise InputError(f"{what}: unknown name {name!r} (allowed: {_allowed()})")
    return name


def check_override_value(name: str, value, what: str = "--set") -> float:
    """``value`` as a float if it is a finite real number (bool, str, NaN, inf: InputError)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{what}: {name!r} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise InputError(f"{what}: {name!r} must be a finite number, got {value!r}")
    return float(value)


def parse_overrides(text: str | None) -> dict[str, float]:
    """Parse ``NAME=VALUE,NAME=VALUE`` (blanks around items ignored; empty text: no override).

    Raises InputError naming the key for an unknown name (with the allowed names), a value that
    is not a finite number (NaN and inf included), an item without ``=`` or a name given twice.
    """
    values: dict[str, float] = {}
    for item, name, raw in assignments(text):
        if raw is None or not name:
            raise InputError(f"--set: {item!r} is not NAME=VALUE (allowed names: {_allowed()})")
        check_override_name(name)
        try:
            value = float(raw)
        except ValueError:
            raise InputError(f"--set: {name!r} has value {raw.strip()!r}, which is not a number "
                             "(allowed: a finite number)") from None
        check_override_value(name, value)
        if name in values:
            raise InputError(f"--set: {name!r} given twice")
        values[name] = value
    return values


def apply_overrides(scenario: Scenario, values: dict, what: str = "--set") -> Scenario:
    """``scenario`` with the fields ``values`` (SPEC name -> number) replaced, validated.

    Plant parameters go into ``scenario.params``, the others into the scenario itself
    (``dataclasses.replace`` through ``ehss_sym.scenario.with_overrides``); the scenario keeps
    its name. Unset initial pressures keep following R7 (a new Ps moves P2(0) = (Ps + Pr)/2).
    A result that is not physical (m <= 0, Ps <= Pr, |y0| >= V0/A1, ...) raises the InputError
    of the validation, prefixed with ``what``.
    """
    clean = {check_override_name(k, what): check_override_value(k, v, what) for k, v in values.items()}
    if not clean:
        return scenario
    try:
        return with_overrides(scenario, clean)
    except InputError as exc:
        shown = ", ".join(f"{k}={v:g}" for k, v in clean.items())
        raise InputError(f"{what} {shown}: {exc}") from None
