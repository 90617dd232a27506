"""The plant's limit by optimal control (``tuning.ocp``, ``python -m tuning.limit``)."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
from scipy.optimize import linprog

from ehss_sym.margins import DesignMargins, PROFILES
from ehss_sym.plant import parameter_vector, plant_ode
from ehss_sym.scenario import Scenario, preset
from ehss_sym.simulation import simulate
from tuning import limit
from tuning.ocp import (OCPSettings, collocation_residual, collocation_times, margin_violations, ocp_plant_ode, radau_coefficients,
                        simulate_open_loop, solve_limit)

TUNED_PD = {"Kp": 47.72335405343945, "Kd": 14.721888087817316}


def test_smoothed_plant_is_the_plant_when_smoothing_is_off():
    """With both smoothings at 0 the NLP's plant equals ``plant_ode`` inside the domain (both branches)."""
    sc = preset("paper")
    p = parameter_vector(sc)
    exact, mine = plant_ode("full"), ocp_plant_ode("full", 0.0, 0.0)
    rng = np.random.default_rng(1)
    for _ in range(40):
        x = [rng.uniform(-0.6, 0.6), rng.uniform(-5, 5), rng.uniform(6e4, 1.99e6), rng.uniform(6e4, 1.99e6)]
        i = rng.uniform(-50, 50)
        t = rng.uniform(0, 5)
        np.testing.assert_allclose(np.array(mine(x, i, t, p)).ravel(), np.array(exact(x, i, t, p)).ravel(),
                                   rtol=1e-12, atol=1e-9)


def test_smoothing_effect_is_small_away_from_the_bounds():
    """d = 1 Pa and a 1 mA switch change the right-hand side by < 1e-6 relative at |i| >= 1 A, r >= 1e4 Pa."""
    sc = preset("paper")
    p = parameter_vector(sc)
    exact, smooth = plant_ode("full"), ocp_plant_ode("full", 1.0, 1e-3)
    for i in (-20.0, -1.0, 1.0, 20.0):
        x = [0.1, 0.5, 1.2e6, 0.8e6]
        a, b = np.array(exact(x, i, 0.3, p)).ravel(), np.array(smooth(x, i, 0.3, p)).ravel()
        np.testing.assert_allclose(b, a, rtol=1e-6)


def test_radau_differentiation_matrix_is_exact_on_cubics():
    """C[r, j] differentiates every polynomial of degree <= d exactly at the Radau points."""
    tau, C = radau_coefficients(3)
    assert tau[-1] == pytest.approx(1.0) and tau[0] == 0.0
    for poly, dpoly in ((lambda s: s ** 3, lambda s: 3 * s ** 2), (lambda s: 2 - s + s ** 2, lambda s: -1 + 2 * s)):
        vals = poly(tau)
        for j in range(1, 4):
            assert sum(C[r, j] * vals[r] for r in range(4)) == pytest.approx(dpoly(tau[j]), abs=1e-12)


@pytest.mark.parametrize("intervals", [1, 2])
def test_collocation_residual_vanishes_on_the_exact_double_integrator(intervals):
    """For y'' = b0 i (constant i) the exact solution satisfies the Radau equations (degree 2 in t)."""
    sc = Scenario(name="r", plant="reduced", fb_amplitude=0.0)
    p = parameter_vector(sc)
    Ts, i = 1e-3, 3.0
    G = collocation_residual(ocp_plant_ode("reduced"), Ts, 3, intervals)

    def x(s):
        return [0.1 + 0.2 * s * Ts + 0.5 * i * (s * Ts) ** 2, 0.2 + i * s * Ts, 0.0, 0.0]
    z = np.column_stack([x(c) for c in collocation_times(3, intervals)])
    r = np.array(G(x(0), z, x(1), i, 0.0, p)).ravel()
    np.testing.assert_allclose(r, 0.0, atol=1e-13)  # round-off of O(1e-3) terms


def lp_best_mae(sc: Scenario, c: float) -> float:
    """Independent truth: y_k of the ZOH double integrator is linear in the currents, so the best MAE
    with |i| <= c is a linear programme (variables i, s; min mean s, -s <= y_d - y <= s)."""
    N, Ts, b0 = sc.n_samples, sc.Ts, sc.reduced_b0
    k = np.arange(1, N + 1)
    A = np.zeros((N, N))
    for row, kk in enumerate(k):
        j = np.arange(kk)
        A[row, :kk] = b0 * Ts ** 2 * ((kk - j) - 0.5)
    yd = sc.yd_amplitude * np.sin(2 * np.pi * sc.yd_frequency * k * Ts)
    cost = np.concatenate([np.zeros(N), np.full(N, 1.0 / N)])
    I = np.eye(N)
    A_ub = np.block([[-A, -I], [A, -I]])
    b_ub = np.concatenate([-yd, yd])
    bounds = [(-c, c)] * N + [(0, None)] * N
    res = linprog(cost, A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs")
    assert res.status == 0
    return 1e3 * res.fun


@pytest.mark.parametrize("method", ["collocation", "rk"])
def test_reduced_plant_limit_equals_the_linear_programme(method):
    """Reduced plant y'' = i (no disturbance), |i| <= 40 A, 60 ms: the NLP's optimum equals the LP's."""
    sc = Scenario(name="r", plant="reduced", fb_amplitude=0.0, horizon=0.06)
    c = 40.0
    truth = lp_best_mae(sc, c)
    res = solve_limit(sc, DesignMargins(current_limit=c), np.zeros(sc.n_samples),
                      settings=OCPSettings(method=method, tol=1e-10))
    # an LP in disguise: IPOPT may end at machine precision with a "too small" search direction
    assert res.status in ("Solve_Succeeded", "Search_Direction_Becomes_Too_Small"), res.status
    assert res.mae_mm == pytest.approx(truth, rel=1e-5)
    assert len(res.active["current"]) > 0  # the bound matters: the answer is not deadbeat tracking
    check = simulate_open_loop(sc, res.current, DesignMargins(current_limit=c * (1 + 1e-6)))
    assert check.mae_mm == pytest.approx(truth, rel=1e-5)


def test_open_loop_run_reproduces_the_closed_loop_run():
    """The held currents of a PD run, replayed open loop with CVODES, give the PD run's states."""
    sc = preset("paper").with_horizon(0.1)
    r = simulate(sc, "pd", TUNED_PD, rtol=1e-10, atol=1e-10)
    ol = simulate_open_loop(sc, r.current)
    np.testing.assert_allclose(ol.X[:, 0], r.y, atol=1e-8)
    assert ol.mae_mm == pytest.approx(r.metrics.mae_mm, rel=1e-7)
    assert ol.domain.status == r.status


def test_margin_violations_are_measured():
    sc = preset("paper")
    X = np.array([[0.0, 0, 1e6, 1e6], [0.7, 0, 2.1e6, 1e6]])
    v = margin_violations(sc, DesignMargins(current_limit=5.0), X, np.array([6.0]))
    assert v["pressure_pa"] == pytest.approx(1e5)
    assert v["stroke_m"] == pytest.approx(0.7 - sc.params.stroke)
    assert v["current_a"] == pytest.approx(1.0)


@pytest.mark.slow
def test_limit_is_not_above_the_gain_sets_on_a_short_horizon():
    """On 0.2 s (practical margins) the verified limit is below the MAE of every gain set feasible there."""
    sc = preset("paper").with_horizon(0.2)
    m = PROFILES["practical"]
    pd = simulate(sc, "pd", TUNED_PD, integrator="rk", substeps=8)
    WX = np.column_stack([pd.y, pd.v, pd.P1, pd.P2])
    res = solve_limit(sc, limit.nlp_margins(m)[0], pd.current, WX, OCPSettings(max_iter=150))
    check = simulate_open_loop(sc, res.current, m)
    assert check.mae_mm is not None and check.margins_hold
    assert abs(check.mae_mm - res.mae_mm) <= limit.AGREEMENT_RTOL * res.mae_mm
    with open(os.path.join(os.path.dirname(__file__), "..", "results", "tuned_gains.json"), encoding="utf-8") as fh:
        sets = json.load(fh)["gain_sets"]
    compared = 0
    for s in sets:
        r = simulate(sc, s["controller"], s["gains"], rtol=1e-10, atol=1e-10)
        X = np.column_stack([r.y, r.v, r.P1, r.P2])
        feasible = r.domain.stop_index is None and all(v == 0 for v in margin_violations(sc, m, X, r.current).values())
        if feasible:
            compared += 1
            assert check.mae_mm <= r.metrics.mae_mm, s["label"]
    assert compared >= 1


def test_command_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    assert limit.main(["--out", str(tmp_path), "--stroke-margin", "-1", "--quiet"]) == 2
    assert limit.main(["--out", str(tmp_path), "--profile", "nope", "--quiet"]) == 2
    assert limit.main(["--out", str(tmp_path / "missing"), "--quiet"]) == 2
    assert limit.main(["--out", str(tmp_path), "--horizon", "0.0005", "--quiet"]) == 2
    assert limit.main(["--out", str(tmp_path), "--horizon", "1e9", "--quiet"]) == 2  # 1e12 samples: no NLP built
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 5 and all(line.startswith("limit:") or "error" in line for line in err)
    assert "1000000000000 samples" in err[-1]
    assert list(tmp_path.iterdir()) == []


def test_command_writes_limit_json(tmp_path):
    """A 30 ms run of both profiles writes every key the issue lists."""
    assert limit.main(["--out", str(tmp_path), "--horizon", "0.03", "--max-iter", "60", "--quiet",
                       "--no-figure"]) == 0
    d = json.loads((tmp_path / "limit.json").read_text())
    assert set(d["profiles"]) == {"paper", "practical"}
    for e in d["profiles"].values():
        for key in ("mae_mm", "verified_mae_mm", "status", "solver", "margins", "horizon_s", "fs", "current"):
            assert key in e
        assert len(e["current"]) == 30 and e["fs"] == 1000.0
        assert set(e["solver"]) >= {"status", "iterations", "wall_time_s"}


def _tuned_file(tmp_path) -> str:
    """A tuned_gains.json with a PD and an ADRC set (the Table II ADRC: its run stops, the rest is held)."""
    sets = [{"controller": "pd", "label": "tuned", "gains": TUNED_PD, "mae_mm": None, "status": "ok"},
            {"controller": "adrc", "label": "tuned", "gains": {"b0": 1.0, "k1": 190.6, "k2": 12.59, "beta1": 11.3,
                                                               "beta2": 20.0, "beta3": 0.58, "Kp": 84620.0,
                                                               "Kd": 559.2},
             "mae_mm": None, "status": "ok"}]
    path = tmp_path / "tuned.json"
    path.write_text(json.dumps({"settings": {"scenario": "paper", "horizon_s": 5.0}, "gain_sets": sets}))
    return str(path)


def test_every_warm_start_is_solved_and_the_best_verified_one_is_kept_on_any_number_of_workers(tmp_path):
    """Two warm starts (PD and ADRC trajectories) on 30 ms: both are listed with their own warm-start MAE,
    the kept answer is the verified one with the lowest CVODES MAE, and 1 or 2 workers give the same file
    (wall times aside). The ADRC set records ``substeps`` 32 (a per-sample answer of the tuner): its
    trajectory is simulated on that loop, the PD one on the NLP settings' 8."""
    tuned = _tuned_file(tmp_path)
    doc = json.loads(open(tuned).read())
    doc["gain_sets"][1]["substeps"] = 32
    open(tuned, "w").write(json.dumps(doc))
    docs = []
    for workers in ("1", "2"):
        out = tmp_path / f"w{workers}"
        out.mkdir()
        assert limit.main(["--out", str(out), "--horizon", "0.03", "--max-iter", "60", "--quiet", "--no-figure",
                           "--tuned", tuned, "--warm", "pd/tuned,adrc/tuned,adrc/missing",
                           "--workers", workers]) == 0
        docs.append(json.loads((out / "limit.json").read_text()))
    for d in docs:
        for name, e in d["profiles"].items():
            starts = e["warm_starts"]
            assert [(w["controller"], w["label"]) for w in starts] == [("pd", "tuned"), ("adrc", "tuned")]
            # the warm-start trajectories' own MAE over the 30 ms, by plain simulate
            for w, ctrl, n in zip(starts, ("pd", "adrc"), (8, 32)):
                g = TUNED_PD if ctrl == "pd" else json.loads(open(tuned).read())["gain_sets"][1]["gains"]
                r = simulate(preset("paper").with_horizon(0.03), ctrl, g, integrator="rk", substeps=n)
                assert w["warm_substeps"] == n and w["warm_mae_mm"] == pytest.approx(r.metrics.mae_mm, rel=1e-9)
            verified = [w["verified_mae_mm"] for w in starts if w["status"] == "verified"]
            assert verified and e["status"] == "verified" and e["verified_mae_mm"] == min(verified), name

    def strip(x):
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if k not in ("wall_time_s", "command")}
        return [strip(v) for v in x] if isinstance(x, list) else x

    assert strip(docs[0]) == strip(docs[1])


@pytest.mark.parametrize("warm, word", [("pid/tuned", "--warm"), ("pd/tuned,adrc/tuned,pd/tuned", "given twice")])
def test_bad_warm_start_name_exits_2_and_writes_nothing(warm, word, tmp_path, capsys):
    assert limit.main(["--out", str(tmp_path), "--warm", warm, "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and word in err[0], err
    assert list(tmp_path.iterdir()) == []
