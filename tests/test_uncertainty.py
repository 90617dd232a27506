"""Uncertainty sets (``tuning.uncertainty``): the built-in set, TOML files, corners, draws.

The numbers of the ``practical`` set are typed from the issue; the draws are re-derived here with
numpy's documented generator, not read from the package.
"""
from __future__ import annotations

import numpy as np
import pytest

from ehss_sym.errors import InputError
from ehss_sym.margins import DesignMargins
from ehss_sym.scenario import preset
from tuning.uncertainty import (BUILTIN_SETS, UncertaintySet, center, check_physical, corners, draws,
                                load_uncertainty, member, sample)

PRACTICAL = {"m": (5.6, 8.4), "beta": (1.6e7, 2.4e7), "Ct": (4e-12, 1.6e-11), "kq": (2.583e-4, 3.157e-4),
             "Ps": (1.8e6, 2.2e6), "fb_amplitude": (0.0, 0.1)}


def _write(tmp_path, text, name="set.toml"):
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return str(p)


def test_practical_is_the_issue_set():
    u = load_uncertainty("practical")
    assert u.name == "practical"
    assert {n: (lo, hi) for n, lo, hi in u.ranges} == PRACTICAL
    assert u.fields == tuple(PRACTICAL)
    assert u.margins == DesignMargins(pressure=0.05, stroke_mm=5.0, current_limit=None)
    assert u.as_dict()["margins"] == {"pressure_margin": 0.05, "stroke_margin_mm": 5.0, "current_limit_a": None}
    assert u.moves == ((0.4, 0.75),)  # beyond the issue's set: one move that holds still (module docstring)


def test_move_members_are_the_nominal_plant_and_corners_on_each_fitting_move():
    """The practical set's move on the paper scenario: 1 + 64 members, quintic from y0 at MOVE_START, the
    corners in ``corners`` order; a horizon that leaves under HOLD_MIN of standing still has none."""
    from tuning.uncertainty import HOLD_MIN, MOVE_START, corners, move_members

    u = BUILTIN_SETS["practical"]
    sc = preset("paper")
    ms = move_members(sc, u)
    assert len(ms) == 1 + 2 ** len(u.ranges)
    assert [m.params for m in ms] == [sc.params] + [c.params for c in corners(sc, u)]
    ref = ms[0].reference
    assert (ref.kind, ref.distance, ref.duration, ref.time, ref.start) == ("point-to-point", 0.4, 0.75, MOVE_START, 0.0)
    assert move_members(sc.with_horizon(MOVE_START + 0.75 + HOLD_MIN - 0.01), u) == []
    assert len(move_members(sc.with_horizon(MOVE_START + 0.75 + HOLD_MIN), u)) == 65


def test_toml_file_and_round_trip(tmp_path):
    path = _write(tmp_path, 'name = "my-servo"\n[ranges]\nm = [5.6, 8.4]\nbeta = [1.6e7, 2.4e7]\n'
                            '[margins]\npressure_margin = 0.05\nstroke_margin = 5.0\ncurrent_limit = 0.3\n')
    u = load_uncertainty(path)
    assert u == UncertaintySet("my-servo", (("m", 5.6, 8.4), ("beta", 1.6e7, 2.4e7)),
                               DesignMargins(0.05, 5.0, 0.3))
    again = load_uncertainty(_write(tmp_path, u.toml_text(), "again.toml"))
    assert again == u
    for name in BUILTIN_SETS:
        b = BUILTIN_SETS[name]
        assert load_uncertainty(_write(tmp_path, b.toml_text(), f"{name}.toml")) == b


def test_name_defaults_to_stem_and_margins_to_zero(tmp_path):
    u = load_uncertainty(_write(tmp_path, "[ranges]\nm = [6, 8]\n", "bench.toml"))
    assert u.name == "bench" and u.margins.is_zero and u.ranges == (("m", 6.0, 8.0),)


def test_corners_order_and_values():
    u = UncertaintySet("c", (("m", 6.0, 8.0), ("beta", 1.5e7, 2.5e7), ("fb_amplitude", 0.0, 0.1)))
    cs = corners(preset("paper"), u)
    assert len(cs) == 8
    got = [(c.params.m, c.params.beta, c.fb_amplitude) for c in cs]
    # first range slowest: corner j has range r at hi iff bit (k-1-r) of j is set
    want = [(8.0 if j & 4 else 6.0, 2.5e7 if j & 2 else 1.5e7, 0.1 if j & 1 else 0.0) for j in range(8)]
    assert got == want
    for c in cs:  # every other field as the scenario
        assert c.params.kq == 2.87e-4 and c.params.Ps == 2e6 and c.fs == 1000.0


def test_center_is_the_midpoint():
    c = center(preset("paper"), BUILTIN_SETS["practical"])
    assert c.params.m == pytest.approx(7.0, rel=1e-15)
    assert c.params.beta == pytest.approx(2e7, rel=1e-15)
    assert c.params.Ct == pytest.approx(1e-11, rel=1e-14)
    assert c.params.kq == pytest.approx(2.87e-4, rel=1e-14)
    assert c.fb_amplitude == pytest.approx(0.05, rel=1e-15)


def test_members_follow_r7():
    sc = member(preset("paper"), {"Ps": 2.2e6, "m": 8.0})
    assert sc.params.Ps == 2.2e6 and sc.params.m == 8.0
    assert sc.initial_state()[3] == pytest.approx((2.2e6 + 0.5e5) / 2, rel=1e-15)


def test_draws_are_numpy_uniform_in_fixed_order():
    u = BUILTIN_SETS["practical"]
    lo = np.array([v[0] for v in PRACTICAL.values()])
    hi = np.array([v[1] for v in PRACTICAL.values()])
    want = lo + (hi - lo) * np.random.default_rng(7).random((5, 6))
    np.testing.assert_array_equal(draws(u, 5, 7), want)
    np.testing.assert_array_equal(draws(u, 3, 7), want[:3])       # a prefix of a longer draw
    members = sample(preset("paper"), u, 5, 7)
    assert [m.params.m for m in members] == list(want[:, 0])
    assert [m.fb_amplitude for m in members] == list(want[:, 5])
    assert not np.array_equal(draws(u, 5, 8), want)


def test_draws_cover_the_box_uniformly():
    """10^4 draws: inside the box, and each mean within 4 standard errors of the midpoint."""
    u = BUILTIN_SETS["practical"]
    d = draws(u, 10000, 0)
    assert np.all(d >= u.lower) and np.all(d <= u.upper)
    se = (u.upper - u.lower) / np.sqrt(12 * len(d))
    assert np.all(np.abs(d.mean(axis=0) - 0.5 * (u.lower + u.upper)) < 4 * se)


@pytest.mark.parametrize("n, seed", [(0, 0), (-1, 0), (2.5, 0), (3, -1), (3, 1.5), (True, 0)])
def test_draws_reject_bad_counts(n, seed):
    with pytest.raises(InputError):
        draws(BUILTIN_SETS["practical"], n, seed)


BAD_FILES = {
    "malformed": ("[ranges\nm = [1, 2]\n", ["not valid TOML"]),
    "unknown_field": ("[ranges]\nmass = [6, 8]\n", ["'mass'", "allowed", "beta", "fb_amplitude"]),
    "grid_field": ("[ranges]\nfs = [900, 1100]\n", ["'fs'", "sample grid"]),
    "reversed": ("[ranges]\nm = [8.0, 6.0]\n", ["'m'", "reversed"]),
    "empty": ("[ranges]\nm = [7.0, 7.0]\n", ["'m'", "empty"]),
    "empty_list": ("[ranges]\nm = []\n", ["'m'", "[lo, hi]"]),
    "three": ("[ranges]\nm = [1, 2, 3]\n", ["'m'", "[lo, hi]"]),
    "not_numeric": ('[ranges]\nm = ["a", 8]\n', ["'m'", "numbers"]),
    "bool": ("[ranges]\nm = [true, 8]\n", ["'m'", "numbers"]),
    "nan": ("[ranges]\nm = [nan, 8]\n", ["'m'", "finite"]),
    "no_ranges": ('name = "x"\n', ["[ranges]"]),
    "no_entries": ("[ranges]\n", ["no ranges"]),
    "unknown_top": ("stuff = 1\n[ranges]\nm = [6, 8]\n", ["'stuff'", "allowed", "ranges", "margins"]),
    "m_nonphysical": ("[ranges]\nm = [-1.0, 8.0]\n", ["corner", "m=-1", "'m'", "> 0"]),
    "Ps_below_Pr": ("[ranges]\nPs = [1e4, 2e6]\n", ["corner", "'Ps'", "Pr"]),
    "Pr_above_Ps": ("[ranges]\nPr = [1e4, 2.5e6]\nPs = [1.8e6, 2.2e6]\n", ["corner", "'Ps'", "Pr"]),
    "stroke_eaten": ("[ranges]\nV0 = [1e-5, 2e-4]\n[margins]\nstroke_margin = 100.0\n", ["corner", "stroke margin"]),
    "pressure_margin_big": ("[ranges]\nm = [6, 8]\n[margins]\npressure_margin = 0.7\n", ["pressure margin", "[0, 0.5)"]),
    "stroke_margin_negative": ("[ranges]\nm = [6, 8]\n[margins]\nstroke_margin = -1.0\n", ["stroke margin", ">= 0"]),
    "current_limit_zero": ("[ranges]\nm = [6, 8]\n[margins]\ncurrent_limit = 0.0\n", ["current limit", "> 0"]),
    "margin_text": ('[ranges]\nm = [6, 8]\n[margins]\nstroke_margin = "5 mm"\n', ["'stroke_margin'", "number"]),
    "moves_not_list": ("moves = 0.4\n[ranges]\nm = [6, 8]\n", ["'moves'", "[distance m, duration s]"]),
    "move_three": ("moves = [[0.4, 0.75, 1]]\n[ranges]\nm = [6, 8]\n", ["'moves'", "[distance m, duration s]"]),
    "move_text": ('moves = [["0.4", 0.75]]\n[ranges]\nm = [6, 8]\n', ["move", "two numbers"]),
    "move_zero": ("moves = [[0.0, 0.75]]\n[ranges]\nm = [6, 8]\n", ["move", "distance != 0"]),
    "move_duration": ("moves = [[0.4, -1.0]]\n[ranges]\nm = [6, 8]\n", ["move", "duration > 0"]),
    "move_beyond_stroke": ("moves = [[0.64, 0.75]]\n[ranges]\nm = [6, 8]\n[margins]\nstroke_margin = 10.0\n",
                           ["move [0.64, 0.75]", "stroke", "0.639718"]),
    "margin_unknown": ("[ranges]\nm = [6, 8]\n[margins]\nvolume_margin = 1.0\n",
                       ["'volume_margin'", "pressure_margin", "stroke_margin", "current_limit"]),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_files_raise_one_line(tmp_path, case):
    text, fragments = BAD_FILES[case]
    with pytest.raises(InputError) as exc:
        load_uncertainty(_write(tmp_path, text))
    msg = str(exc.value)
    assert "\n" not in msg.strip() or case == "malformed"
    for f in fragments:
        assert f in msg, msg


def test_missing_file_and_unknown_name(tmp_path):
    with pytest.raises(InputError, match="not found"):
        load_uncertainty(str(tmp_path / "nope.toml"))
    with pytest.raises(InputError, match="allowed: practical"):
        load_uncertainty("nope")


def test_physical_check_uses_the_given_scenario():
    """Ps down to 1.8e6 is physical for Table I's Pr but not for a scenario with Pr = 1.9e6."""
    u = BUILTIN_SETS["practical"]
    check_physical(preset("paper"), u)
    high_pr = member(preset("paper"), {"Pr": 1.9e6})
    with pytest.raises(InputError, match="'Ps'"):
        check_physical(high_pr, u)
