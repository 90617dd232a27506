"""Verification pieces: Ziegler-Nichols, Table II structure, plant input gain, the report.

Truths used: nonlinear simulations (for the linearised Ku, Tu), closed forms of the P-loop
equilibrium and of the plant's third-order input gain, the bandwidth definitions of SPEC 3.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ehss_sym import Scenario, simulate
from ehss_sym.gains import ADRCGains, gains_vector
from tuning import verify
from tuning.bandwidth import adrc_from_bandwidths, bandwidths_of
from tuning.table2 import plant_input_gains
from tuning.zn import oscillation_growth, regulation_scenario, ultimate_gain, zn_pd_gains

SPEC_CLAIMS = ("ADRC MAE", "PD MAE", "ADRC lag", "PD lag", "PD gains from Ziegler-Nichols",
               "Table II gains make the loop stable and beat PD")


@pytest.fixture(scope="module")
def ug():
    return ultimate_gain(Scenario())


def test_p_loop_equilibrium_matches_closed_form(ug):
    """At rest the leakage is fed through the valve with i < 0: P1 - Pr = Ps - P2 (equal radicands,
    Q1 = Q2) and P1 A1 = P2 A2 (force balance); y_eq = -i_eq/Kp with i_eq = Ct PL/(kq kc sqrt(P1 - Pr))."""
    p = Scenario().params
    y, v, P1, P2, _ = ug.equilibrium
    P2_ref = (p.Ps + p.Pr) / (1 + p.A2 / p.A1)
    assert P2 == pytest.approx(P2_ref, rel=1e-9)
    assert P1 == pytest.approx(P2_ref * p.A2 / p.A1, rel=1e-9)
    assert abs(v) < 1e-12
    i_eq = p.Ct * (P1 - P2) / (p.kq * p.kc * math.sqrt(P1 - p.Pr))
    assert y == pytest.approx(-i_eq / ug.Ku, rel=1e-6)


@pytest.mark.slow
def test_ultimate_gain_agrees_with_nonlinear_runs(ug):
    """The linearised Ku: a nonlinear P-only run at 0.95 Ku settles, at 1.05 Ku grows; the
    oscillation period of the nonlinear run at Ku matches Tu to 1 %."""
    assert oscillation_growth(Scenario(), 0.95 * ug.Ku, ug) < 0.95
    assert oscillation_growth(Scenario(), 1.05 * ug.Ku, ug) > 1.05
    sc = regulation_scenario(Scenario())
    y, _, P1, P2, _ = ug.equilibrium
    from dataclasses import replace
    r = simulate(replace(sc, y0=y + 1e-4, P1_0=P1, P2_0=P2, horizon=3.0), "pd", {"Kp": ug.Ku, "Kd": 0.0},
                 integrator="rk")
    v = r.v[1000:]
    ups = np.nonzero((v[:-1] < 0) & (v[1:] >= 0))[0]
    frac = -v[ups] / (v[ups + 1] - v[ups])  # sub-sample zero crossings
    period = np.mean(np.diff(ups + frac)) * Scenario().Ts
    assert period == pytest.approx(ug.Tu, rel=0.01)


def test_zn_pd_rule():
    """Classic Ziegler-Nichols PD row: Kp = 0.8 Ku, Td = Tu/8 (Kd = Kp Td)."""
    assert zn_pd_gains(10.0, 0.2) == pytest.approx({"Kp": 8.0, "Kd": 8.0 * 0.2 / 8})


def test_table2_bandwidths_and_round_trip():
    """Table II is w_o = 100, w_c = 50, w_td = 1000 rad/s (SPEC 3), exactly in the family."""
    bw = bandwidths_of(ADRCGains())
    assert (bw["w_o"], bw["w_c"], bw["w_td"]) == pytest.approx((100.0, 50.0, 1000.0), rel=1e-15)
    assert bw["family_mismatch"] < 1e-15
    assert adrc_from_bandwidths(100.0, 50.0, 1000.0, 1.0) == ADRCGains()
    g = adrc_from_bandwidths(237.0, 3.3, 420.0, 2.5)
    back = bandwidths_of(g)
    assert (back["w_o"], back["w_c"], back["w_td"]) == pytest.approx((237.0, 3.3, 420.0), rel=1e-12)
    again = adrc_from_bandwidths(back["w_o"], back["w_c"], back["w_td"], g.b0)
    np.testing.assert_allclose(gains_vector(again), gains_vector(g), rtol=1e-12)


def test_plant_third_order_input_gain_closed_form():
    """y''' = b3 i + ...: b3 = beta kq kc/m (A1 sqrt(Ps - P1)/V0 + A2 sqrt(P2 - Pr)/V0) at R7, i -> 0+."""
    sc = Scenario()
    p = sc.params
    _, _, P1, P2 = sc.initial_state()
    b3 = p.beta * p.kq * p.kc / p.m * (p.A1 * math.sqrt(p.Ps - P1) + p.A2 * math.sqrt(P2 - p.Pr)) / p.V0
    g = plant_input_gains(sc)
    assert g["b3_m_per_s3_A"] == pytest.approx(b3, rel=1e-12)
    omega_h = math.sqrt(p.beta * (p.A1**2 + p.A2**2) / (p.V0 * p.m))
    assert g["max_accel_gain_at_rad_s"] == pytest.approx(omega_h, rel=0.01)


@pytest.mark.slow
def test_quick_verify_writes_a_verdict_for_every_claim(tmp_path):
    """``python -m tuning.verify --quick`` writes the report, the JSON and the figures, with a
    verdict for each claim of SPEC section 5."""
    assert verify.main(["--quick", "--quiet", "--out", str(tmp_path)]) == 0
    data = json.loads((tmp_path / "verification.json").read_text())
    claims = {c["claim"]: c for c in data["claims"]}
    assert set(claims) == set(SPEC_CLAIMS)
    assert all(c["verdict"] in ("reproduced", "not reproduced", "not checkable") for c in claims.values())
    report = (tmp_path / "REPORT.md").read_text()
    for name in SPEC_CLAIMS:
        assert name in report
    for fig in data["figures"]:
        assert (tmp_path / "figures" / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "NOT the paper's model" in report
    # every tuned set says how it ended, as tuned_gains.json has it
    tuned = json.loads((tmp_path / "tuned_gains.json").read_text())
    outcomes = {(r["controller"], r["label"]): r for r in data["tuning"]}
    for s in tuned["gain_sets"]:
        if s["label"] != "paper":
            r = outcomes[(s["controller"], s["label"])]
            assert r["converged"] == s["certificate"]["converged"]
            line = next(x for x in report.splitlines() if x.startswith(f"| {s['controller']} | {s['label']} | "))
            assert ("**NOT converged**" in line) != s["certificate"]["converged"]
    # the second run reuses the tuned gains written by the first (same settings)
    assert data["settings"]["tuned_settings"]["horizon_s"] == 1.0


def test_verify_bad_out_is_bad_input(tmp_path, capsys):
    """--out that does not exist: exit 2, one line, nothing created."""
    assert verify.main(["--quick", "--out", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--out" in err[0]
    assert not (tmp_path / "nope").exists()


def test_the_report_says_which_winner_came_from_the_tuned_start_and_not_from_a_run():
    """``tuning_lines`` on two hand-made rows: the one found by ``the tuned start`` says so in its agreement
    cell and in the paragraph after the table, and is not called "reached by one independent run"; the one
    found by run 2 (1 of 3 runs) is."""
    from tuning.verify import tuning_lines

    base = {"controller": "adrc", "mae_mm": 100.0, "worst_mae_mm": None, "converged": True, "optimality": 1e-6,
            "tolerance": 1e-4, "termination": "converged", "probe": None, "path": None, "path_pressure": None,
            "path_y": None, "path_at": None, "path_substeps": None}
    rows = [dict(base, label="tuned_b0", agreement={"runs": 3, "within_0.5%": 1}, found_by="run 2"),
            dict(base, label="robust", agreement={"runs": 2, "within_0.5%": 0}, found_by="the tuned start")]
    text = "\n".join(tuning_lines(rows))
    assert "| adrc | robust | 100.0 | converged, KKT 1.0e-06 <= 1e-04 | 0/2; found by the tuned start | n/a |" in text
    assert "| adrc | tuned_b0 | 100.0 | converged, KKT 1.0e-06 <= 1e-04 | 1/3 | n/a |" in text
    assert "Reached by one independent run only: adrc tuned_b0." in text
    assert "not by an independent run: adrc robust (" in text
