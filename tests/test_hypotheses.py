"""The grid of hypotheses about the paper's numbers (``tuning.hypotheses``)."""
from __future__ import annotations

import math

import pytest

from ehss_sym.simulation import simulate
from tuning import hypotheses as H


def test_every_hypothesis_is_labelled_and_builds():
    names = [h.name for h in H.HYPOTHESES]
    assert len(names) == len(set(names)) and "paper" in names
    assert len(H.HYPOTHESES) <= 40  # a grid of a few dozen runs at most
    for h in H.HYPOTHESES:
        sc = H.scenario_of(h, 0.01)
        assert sc.name == h.name and h.what and h.why
    sc = H.scenario_of(next(h for h in H.HYPOTHESES if h.name == "beta-x100"))
    assert sc.params.beta == pytest.approx(2e9)


def test_pd_gains_per_mm_equal_a_valve_1000x_more_sensitive():
    """PD is linear in its gains: gains x 1000 on the plant == the paper's gains with kc x 1000 (independent
    of the hypothesis code: two different scenario routes to one physical loop)."""
    a = H.run_hypothesis(next(h for h in H.HYPOTHESES if h.name == "pd-gains-per-mm+long-stroke"), 0.3)
    from ehss_sym.scenario import preset, with_overrides
    sc = with_overrides(preset("long-stroke"), {"kc": preset("paper").params.kc * 1e3}).with_horizon(0.3)
    r = simulate(sc, "pd", {"Kp": 2.0, "Kd": 0.06}, rtol=1e-10, atol=1e-10)
    assert a["runs"]["pd"]["mae_mm"] == pytest.approx(r.metrics.mae_mm, rel=1e-6)


def test_distance_is_zero_on_the_paper_figures_and_charges_missing_ones():
    assert H._log_dist(12.58, 12.58) == 0.0
    assert H._log_dist(125.8, 12.58) == pytest.approx(1.0)
    assert H._log_dist(None, 1.0) == H.MISSING_LOG10
    assert H._log_dist(0.0, 1.0) == pytest.approx(-math.log10(H.LAG_FLOOR_MS))


def _row(name, physical, reproduced):
    figs = dict(zip(H.PAPER_FIGURES, (12.6, 2.1, 12.4, 1.1)))
    runs = {"pd": {"status": "ok" if physical else "left_domain"}, "adrc": {"status": "ok"}}
    return {"name": name, "physical": physical, "reproduced": dict(zip(H.PAPER_FIGURES, reproduced)),
            "figures": figs, "runs": runs}


def test_verdict_follows_the_rows():
    assert H.verdict([_row("a", True, [True] * 4)])[0] == "explained"
    assert H.verdict([_row("a", False, [True] * 4), _row("b", True, [True, True, False, False])])[0] == \
        "partly explained"
    # each controller's MAE by a different hypothesis, one of them not physical: partly, and said so
    v, why = H.verdict([_row("a", False, [True, False, False, False]), _row("b", True, [False, False, True, False])])
    assert v == "partly explained" and "NOT physical" in why
    v, why = H.verdict([_row("a", False, [True, False, False, False])])
    assert v == "unexplained" and "not physical" in why
    assert H.verdict([_row("a", True, [False] * 4)])[0] == "unexplained"


def test_paper_row_reports_the_stop_as_missing_figures():
    r = H.run_hypothesis(H.HYPOTHESES[0], 0.3)
    assert r["runs"]["adrc"]["status"] == "invalid"
    assert r["figures"]["adrc_mae_mm"] is None and r["figures"]["adrc_lag_ms"] is None
    assert r["label"].startswith("reference row")
    other = H.run_hypothesis(next(h for h in H.HYPOTHESES if h.name == "reduced"), 0.3)
    assert "NOT the paper's model" in other["label"]


def test_report_sections_render_without_limit_and_claims_files(tmp_path):
    """Missing limit.json / claims_extra.json: the sections say which command to run, claims 'not checked'."""
    from tuning import report_extra as R

    hyp = {"rows": [dict(H.run_hypothesis(H.HYPOTHESES[0], 0.05), rank=1)], "verdict": "unexplained",
           "reason": "r", "distance": "d"}
    v = {"limit": R.limit_section(str(tmp_path), {}, 5.0), "hypotheses": hyp,
         "claims_extra": R.claims_extra_section(str(tmp_path))}
    text = "\n".join(R.render(v))
    assert "## The limit of the plant" in text and "python -m tuning.limit" in text
    assert "## What reproduces the paper" in text and "python -m tuning.claims_extra" in text
    rows = R.extra_claim_rows(v["claims_extra"], hyp)
    assert [r["verdict"] for r in rows[:3]] == ["not checked"] * 3 and rows[3]["verdict"] == "unexplained"


def test_limit_ratios_use_the_verified_limit(tmp_path):
    from tuning import report_extra as R

    lim = {"scenario": "paper", "horizon_s": 5.0, "profiles": {"paper": {"verified_mae_mm": 50.0, "mae_mm": 50.1,
           "status": "verified", "solver": {}, "margins": {}}}}
    (tmp_path / "limit.json").write_text(__import__("json").dumps(lim))
    sets = {"PD tuned": {"sampled": {"mae_mm": 112.0, "stop_time_s": None}},
            "Table II": {"sampled": {"mae_mm": 154.0, "stop_time_s": 0.164}}}
    out = R.limit_section(str(tmp_path), sets, 5.0)
    assert out["ratios"]["PD tuned"]["paper"] == pytest.approx(2.24)
    assert out["ratios"]["Table II"]["paper"] is None  # a stopped run has no MAE over the horizon
    assert R.limit_section(str(tmp_path), sets, 1.0)["ratios"]["PD tuned"]["paper"] is None
