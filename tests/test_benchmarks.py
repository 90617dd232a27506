"""The benchmark's accuracy cases: which files become cases, and the open-loop row against CVODES."""
from __future__ import annotations

import json

import numpy as np

from benchmarks.__main__ import OPEN_LOOP, load_cases, open_loop_row
from ehss_sym.simulation import resolve_scenario


def test_verified_limit_currents_of_the_right_length_become_open_loop_cases(tmp_path):
    lim = tmp_path / "limit.json"
    lim.write_text(json.dumps({"scenario": "paper", "profiles": {
        "paper": {"status": "verified", "current": [0.5] * 10},
        "practical": {"status": "not_verified", "current": [0.5] * 10},
        "short": {"status": "verified", "current": [0.5] * 9}}}))
    cases = load_cases(tmp_path / "missing.json", lim, 10)
    assert [c[0] for c in cases] == ["bench_pd", "bench_adrc", "limit_paper"]
    assert cases[-1][1] == OPEN_LOOP and cases[-1][2] == [0.5] * 10
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"scenario": "long-stroke", "profiles": {"paper": {"status": "verified",
                                                                                    "current": [0.5] * 10}}}))
    assert [c[0] for c in load_cases(tmp_path / "missing.json", other, 10)] == ["bench_pd", "bench_adrc"]


def test_open_loop_row_converges_to_cvodes_with_the_steps():
    """A held current moving the piston +-0.15 m: RK4's MAE difference to CVODES (rtol 1e-12) falls from
    about 7e-10 at one step per sample to the reference's own level (about 4e-12) at 8; step doubling at
    1e-8 is below 1e-10; CVODES at rtol 1e-10 is within 1e-9 of the reference."""
    sc = resolve_scenario("paper", 0.2)
    t = np.arange(sc.n_samples) * sc.Ts
    cur = 6.0 * np.sin(2 * np.pi * 3.0 * t) + 2.0 * np.sign(np.sin(2 * np.pi * 7.0 * t))
    row = open_loop_row(sc, cur)
    d = row["rel_diff"]
    assert row["status"] == "ok" and row["valid_samples"] == sc.n_samples
    assert d["rk1"] > 1e-10 and d["rk8"] < 1e-11
    assert d["adaptive_1e-08"] < 1e-10
    assert row["cvodes_1e-10_rel_diff"] < 1e-9
