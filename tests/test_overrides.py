"""``--set NAME=VALUE,...`` (``ehss_sym.overrides``): parsing, replacement, validation.

Expected values are typed from SPEC.md (Table I, R7), not taken from the package.
"""
from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ehss_sym.errors import InputError
from ehss_sym.overrides import OVERRIDE_NAMES, apply_overrides, parse_overrides
from ehss_sym.scenario import preset


def test_parse_values_and_blanks():
    assert parse_overrides("m=7.7, beta=1.8e7 ,fb_amplitude=0.1,") == {"m": 7.7, "beta": 1.8e7, "fb_amplitude": 0.1}
    assert parse_overrides("") == {}
    assert parse_overrides(None) == {}


def test_names_are_spec_names():
    for name in ("m", "A1", "A2", "D1", "D2", "V0", "beta", "Ct", "Cd", "w", "kq", "Ps", "Pr", "rho", "kc",
                 "yd_amplitude", "fb_amplitude", "fb_frequency", "horizon", "fs", "y0"):
        assert name in OVERRIDE_NAMES
    for name in ("name", "params", "plant", "mass"):
        assert name not in OVERRIDE_NAMES


@pytest.mark.parametrize("text, fragments", [
    ("mass=7", ["'mass'", "allowed", "beta", "fb_amplitude"]),
    ("plant=1", ["'plant'", "allowed"]),
    ("m=heavy", ["'m'", "'heavy'", "not a number"]),
    ("m=nan", ["'m'", "finite"]),
    ("beta=inf", ["'beta'", "finite"]),
    ("m", ["'m'", "NAME=VALUE"]),
    ("=3", ["NAME=VALUE"]),
    ("m=7,m=8", ["'m'", "twice"]),
])
def test_parse_errors_name_the_key(text, fragments):
    with pytest.raises(InputError) as exc:
        parse_overrides(text)
    msg = str(exc.value)
    assert "\n" not in msg
    for f in fragments:
        assert f in msg, msg


def test_apply_replaces_params_and_scenario_fields():
    sc = apply_overrides(preset("paper"), {"m": 8.0, "fb_amplitude": 0.1, "horizon": 2.0})
    assert sc.params.m == 8.0 and sc.fb_amplitude == 0.1 and sc.n_samples == 2000
    assert sc.params.beta == 2e7 and sc.yd_amplitude == pytest.approx(math.pi / 4, rel=1e-15)  # the rest untouched
    assert sc.name == "paper"


def test_apply_keeps_r7_following_ps():
    sc = apply_overrides(preset("paper"), {"Ps": 2.2e6})
    y, v, P1, P2 = sc.initial_state()
    assert P2 == pytest.approx((2.2e6 + 0.5e5) / 2, rel=1e-15)          # R7
    assert P1 == pytest.approx(P2 * 1.57e-4 / 1.77e-4, rel=1e-15)


@pytest.mark.parametrize("values, fragments", [
    ({"m": 0.0}, ["'m'", "> 0"]),
    ({"Ps": 4e4}, ["'Ps'", "Pr"]),
    ({"y0": 0.7}, ["'y0'", "V0/A1"]),
    ({"horizon": 0.0015}, ["'horizon'", "whole number"]),
    ({"mass": 1.0}, ["'mass'", "allowed"]),
    ({"m": float("nan")}, ["'m'", "finite"]),
    ({"m": True}, ["'m'", "number"]),
])
def test_apply_rejects_non_physical(values, fragments):
    with pytest.raises(InputError) as exc:
        apply_overrides(preset("paper"), values)
    for f in fragments:
        assert f in str(exc.value), str(exc.value)


@settings(max_examples=60, deadline=None)
@given(name=st.sampled_from(("m", "beta", "Ct", "kq", "V0", "fb_amplitude", "yd_amplitude")),
       value=st.floats(min_value=1e-13, max_value=1e9, allow_nan=False, allow_infinity=False))
def test_parse_round_trips_any_number(name, value):
    """Whatever positive finite number is typed (repr), parsing gives it back exactly."""
    assert parse_overrides(f"{name}={value!r}") == {name: value}
