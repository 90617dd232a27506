"""Scenarios from presets and TOML files (SPEC 1, 3; R7) and the parsing of gains (R10, R11)."""
from __future__ import annotations

import math

import pytest

from ehss_sym import InputError, PDGains, ADRCGains, Scenario, load_scenario
from ehss_sym.gains import parse_gains
from ehss_sym.parameters import PARAMETER_NAMES


def toml(tmp_path, text: str, name: str = "case"):
    path = tmp_path / f"{name}.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_paper_preset_is_the_spec():
    sc = load_scenario("paper")
    assert sc.name == "paper"
    assert (sc.fs, sc.Ts, sc.horizon, sc.n_samples) == (1000.0, 1e-3, 5.0, 5000)
    assert sc.yd_amplitude == math.pi / 4 and sc.yd_frequency == 1.0
    assert (sc.fb_amplitude, sc.fb_frequency) == (0.01, 5.0)
    p = sc.params
    assert (p.m, p.A1, p.A2, p.V0, p.Ps, p.Pr) == (7.0, 1.77e-4, 1.57e-4, 1.15e-4, 2e6, 0.5e5)


def test_toml_overrides_by_spec_name(tmp_path):
    path = toml(tmp_path, "m = 8.5\nV0 = 2e-4\nfs = 500\nhorizon = 2.0\nyd_amplitude = 0.3\n", name="lab")
    sc = load_scenario(path)
    assert sc.name == "lab"
    assert sc.params.m == 8.5 and sc.params.V0 == 2e-4
    assert sc.fs == 500.0 and sc.Ts == 0.002
    assert sc.horizon == 2.0 and sc.n_samples == 1000
    assert sc.yd_amplitude == 0.3
    assert sc.params.stroke == pytest.approx(2e-4 / 1.77e-4)
    # everything else stays at the paper's
    assert sc.params.A1 == 1.77e-4 and sc.yd_frequency == 1.0 and sc.fb_amplitude == 0.01
    assert isinstance(sc.fs, float)  # TOML integer 500 becomes a float


def test_toml_preset_key_and_path_object(tmp_path):
    path = toml(tmp_path, 'preset = "paper"\nhorizon = 1.0\n')
    sc = load_scenario(path)  # a pathlib.Path works too
    assert sc.horizon == 1.0 and sc.params == load_scenario("paper").params
    assert load_scenario(toml(tmp_path, "", name="empty")) == Scenario(name="empty")


def test_unknown_key_names_it_and_lists_allowed(tmp_path):
    with pytest.raises(InputError) as exc:
        load_scenario(toml(tmp_path, "mass = 7.0\n"))
    msg = str(exc.value)
    assert "'mass'" in msg and "allowed" in msg
    for key in ("preset", "m", "V0", "Ps", "fs", "horizon", "yd_amplitude"):
        assert key in msg


@pytest.mark.parametrize("text,key", [('m = "heavy"\n', "m"), ("fs = true\n", "fs"), ("horizon = [1.0]\n", "horizon"),
                                      ("[params]\nm = 7\n", "params"), ('preset = 1\n', "preset")])
def test_wrong_type(tmp_path, text, key):
    with pytest.raises(InputError, match=f"'{key}'"):
        load_scenario(toml(tmp_path, text))


@pytest.mark.parametrize("text,key", [("m = nan\n", "m"), ("V0 = inf\n", "V0"), ("horizon = inf\n", "horizon"),
                                      ("yd_amplitude = -nan\n", "yd_amplitude"), ("fs = -inf\n", "fs")])
def test_non_finite(tmp_path, text, key):
    with pytest.raises(InputError, match=f"'{key}'.*finite"):
        load_scenario(toml(tmp_path, text))


@pytest.mark.parametrize("text,key", [("V0 = 1.7976931348623157e308\n", "'V0'.*V0/A1 that is not finite"),
                                      ("fs = 1.7976931348623157e308\n", "'fs'.*not finite"),
                                      ("horizon = 1.7976931348623157e308\n", "'horizon'.*not finite")])
def test_finite_values_whose_products_overflow(tmp_path, text, key):
    """Each value is finite, but V0/A1 (A1 = 1.77e-4) or horizon * fs (5 s, 1 kHz) is 1.8e308 / 1.8e-4 or
    1.8e308 * 5 = inf: bad input naming both factors (the random scenario-file sweep found them crashing)."""
    with pytest.raises(InputError, match=key):
        load_scenario(toml(tmp_path, text))


def test_a_reference_period_longer_than_a_float_counts_is_no_period(tmp_path):
    """yd_frequency = 5e-324 Hz: the period 1/f overflows, so fs * period samples is inf; no horizon holds a
    period, which is what period_samples None means (no steady MAE, no lag)."""
    sc = load_scenario(toml(tmp_path, "yd_frequency = 5e-324\n"))
    assert sc.period_samples is None
    assert load_scenario("paper").period_samples == 1000


@pytest.mark.parametrize("text,key", [
    ("m = 0.0\n", "m"), ("m = -1.0\n", "m"),
    ("V0 = 0.0\n", "V0"), ("V0 = -1e-4\n", "V0"),
    ("Ps = 4e4\n", "Ps"), ("Ps = 5e4\nPr = 5e4\n", "Ps"), ("Pr = 3e6\n", "Ps"),
    ("fs = 0\n", "fs"), ("fs = -1000\n", "fs"),
    ("horizon = 0.0015\n", "horizon"), ("horizon = 0\n", "horizon"), ("fs = 300\nhorizon = 0.005\n", "horizon"),
])
def test_non_physical_values_name_the_key(tmp_path, text, key):
    with pytest.raises(InputError) as exc:
        load_scenario(toml(tmp_path, text))
    assert f"'{key}'" in str(exc.value)


def test_horizon_not_whole_samples_lists_allowed(tmp_path):
    with pytest.raises(InputError) as exc:
        load_scenario(toml(tmp_path, "horizon = 0.0015\n"))
    msg = str(exc.value)
    assert "whole number of samples" in msg and "allowed" in msg and "0.001" in msg
    assert load_scenario(toml(tmp_path, "horizon = 0.002\n")).n_samples == 2


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_scenario(tmp_path / "absent.toml")


def test_malformed_toml(tmp_path):
    with pytest.raises(InputError, match="not valid TOML"):
        load_scenario(toml(tmp_path, "m = = 3\n"))
    with pytest.raises(InputError, match="not valid TOML"):
        load_scenario(toml(tmp_path, "m = 7\nm = 8\n", name="dup"))  # TOML forbids duplicate keys


def test_unknown_preset():
    with pytest.raises(InputError, match="'lab'.*allowed.*paper"):
        load_scenario("lab")


def test_r7_initial_state_by_hand():
    y, v, P1, P2 = load_scenario("paper").initial_state()
    assert (y, v) == (0.0, 0.0)
    # P2 = (Ps + Pr)/2 = (2e6 + 5e4)/2 = 1.025e6 Pa
    assert P2 == pytest.approx(1.025e6, rel=1e-15)
    # P1 = P2*A2/A1 = 1.025e6 * 1.57/1.77 = 1.60925e6/1.77 = 909180.7909604520 Pa
    assert P1 == pytest.approx(909180.7909604520, rel=1e-12)
    assert P1 * 1.77e-4 == pytest.approx(P2 * 1.57e-4, rel=1e-14)  # force balance: v'(0) = 0 without f_b


def test_r7_follows_overridden_pressures(tmp_path):
    sc = load_scenario(toml(tmp_path, "Ps = 3e6\nPr = 1e5\n"))
    _, _, P1, P2 = sc.initial_state()
    assert P2 == pytest.approx(1.55e6)  # (3e6 + 1e5)/2
    assert P1 == pytest.approx(1.55e6 * 1.57 / 1.77)  # = 1374858.757... Pa
    sc = load_scenario(toml(tmp_path, "P1_0 = 1.2e6\nP2_0 = 1.0e6\n", name="explicit"))
    assert sc.initial_state()[2:] == (1.2e6, 1.0e6)
    d = sc.as_dict()
    assert (d["P1_0"], d["P2_0"]) == (1.2e6, 1.0e6) and set(PARAMETER_NAMES) == set(d["params"])


def test_horizon_shorter_than_one_sample_is_rejected():
    with pytest.raises(InputError, match="horizon"):
        Scenario(horizon=1e-13)


def test_an_initial_pressure_that_rule_r7_makes_infinite_is_rejected(tmp_path):
    """A2 = 1e300 m^2: P1_0 = P2_0 A2/A1 = 1.025e6 * 1e300 / 1.77e-4 overflows (found by the fault test's
    random scenario files: the run then had no valid sample and its metrics crashed). An explicit finite
    P1_0 is still a scenario (the domain check then judges it)."""
    with pytest.raises(InputError, match="P1_0 = P2_0 A2/A1 of rule R7 is not finite"):
        load_scenario(toml(tmp_path, "A2 = 1e300\n", name="huge_a2"))
    sc = load_scenario(toml(tmp_path, "A2 = 1e300\nP1_0 = 1e6\n", name="huge_a2_set"))
    assert sc.initial_state()[2] == 1e6


# --- gains ---------------------------------------------------------------------------------------

def test_parse_gains_pd():
    assert parse_gains("pd", "Kp=3,Kd=0.1") == PDGains(Kp=3.0, Kd=0.1)
    assert parse_gains("pd", " Kd = 0.2 ,") == PDGains(Kp=2.0, Kd=0.2)
    assert parse_gains("pd", None) == PDGains(2.0, 0.06)  # the paper's PD gains
    assert parse_gains("pd", "") == PDGains()


def test_parse_gains_adrc_defaults_are_table2():
    g = parse_gains("adrc", "beta1=200")
    assert g == ADRCGains(b0=1.0, k1=1e6, k2=2000.0, beta1=200.0, beta2=3e4, beta3=1e6, Kp=2500.0, Kd=100.0)


@pytest.mark.parametrize("controller,text,words", [
    ("pd", "Kx=1", ["'Kx'", "allowed", "Kp, Kd"]),
    ("pd", "b0=1", ["'b0'", "allowed"]),
    ("adrc", "beta4=1", ["'beta4'", "allowed", "beta3"]),
    ("pd", "Kp", ["'Kp'", "NAME=VALUE"]),
    ("pd", "Kp=fast", ["'Kp'", "not a number"]),
    ("pd", "Kp=0", ["'Kp'", "> 0"]),
    ("pd", "Kd=-0.06", ["'Kd'", ">= 0"]),
    ("pd", "Kp=nan", ["'Kp'", "finite"]),
    ("adrc", "k1=inf", ["'k1'", "finite"]),
    ("pid", "Kp=1", ["'pid'", "allowed", "pd, adrc"]),
])
def test_parse_gains_rejects(controller, text, words):
    with pytest.raises(InputError) as exc:
        parse_gains(controller, text)
    for word in words:
        assert word in str(exc.value)
