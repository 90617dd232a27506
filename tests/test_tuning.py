"""Tuning command: improvement, reproducibility, infeasible starts, re-simulation, bad input.

The truths used: the exact MAE of a plain simulation (``ehss_sym.simulate``), the stroke bound by
numerical quadrature, and the files on disk.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import quad

from ehss_sym import cli as sim_cli
from ehss_sym import simulate
from ehss_sym.gains import GAIN_NAMES, default_gains, gains_vector
from ehss_sym.scenario import Scenario
from ehss_sym.simulation import loop_config, resolve_scenario
from tuning import optimize
from tuning.limits import stroke_bound_closed_form, stroke_bound_samples
from ehss_sym.margins import DesignMargins
from tuning.local import KKT_TOL
from tuning.problem import DesignProblem
from tuning.space import SearchSpace

SHORT = ["--horizon", "1", "--runs", "2", "--evals", "150", "--max-iter", "150", "--sets", "tuned", "--quiet"]
FILES = ("tuned_gains.json", "tuned_gains.csv", "tuned_gains.md", "tuned_gains.tex")
WALL_KEYS = ("work_s", "wall_time_s")


def _strip_walls(obj):
    """The report without its wall times (the only entries allowed to differ between equal runs)."""
    if isinstance(obj, dict):
        return {k: _strip_walls(v) for k, v in obj.items() if k not in WALL_KEYS}
    if isinstance(obj, list):
        return [_strip_walls(v) for v in obj]
    return obj


@pytest.fixture(scope="module")
def pd_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pd_run")
    assert optimize.main(["--controller", "pd", "--out", str(out)] + SHORT) == 0
    return out, json.loads((out / "tuned_gains.json").read_text())


def _set(report, controller, label):
    return next(s for s in report["gain_sets"] if s["controller"] == controller and s["label"] == label)


def test_short_pd_tuning_lowers_the_exact_mae_inside_the_domain(pd_run):
    """Tuned gains, re-simulated by plain simulation, beat the paper's and stay 'ok' (SPEC 2)."""
    _, report = pd_run
    paper, tuned = _set(report, "pd", "paper"), _set(report, "pd", "tuned")
    settings = report["settings"]
    exact = simulate(Scenario(horizon=1.0), "pd", tuned["gains"], integrator="rk", substeps=settings["substeps"])
    assert exact.status == "ok"
    assert exact.metrics.mae_mm == pytest.approx(tuned["mae_mm"], rel=1e-12)
    assert exact.metrics.mae_mm < 0.7 * simulate(Scenario(horizon=1.0), "pd", integrator="rk").metrics.mae_mm
    assert tuned["mae_mm"] < paper["mae_mm"]
    assert tuned["check"]["passed"] and tuned["check"]["rel_diff"] <= 1e-4
    assert tuned["check"]["long_horizon_s"] == pytest.approx(2.0) and tuned["check"]["long_status"] == "ok"


def test_the_winner_is_certified_and_no_feasible_neighbour_is_better(pd_run):
    """The certificate says converged; independently, the exact surrogate at every feasible point of a small
    stencil around the winner (in log-gains) is not lower than the winner's to first order."""
    _, report = pd_run
    tuned = _set(report, "pd", "tuned")
    cert = tuned["certificate"]
    assert cert["converged"] and cert["optimality"] <= cert["tolerance"] == KKT_TOL
    assert set(cert) == {"converged", "optimality", "tolerance", "method", "iterations", "resolved"}
    assert cert["resolved"]["substeps"] == 32 and cert["iterations"] <= 150
    sc = Scenario(horizon=1.0)
    cfg = loop_config(sc, "pd", "sampled", "rk", report["settings"]["substeps"])
    space = SearchSpace.build("pd", ("Kp", "Kd"), [2.0, 0.06])
    prob = DesignProblem(space, cfg, (sc,), DesignMargins())
    u0 = space.unit([tuned["gains"]["Kp"], tuned["gains"]["Kd"]])
    J0 = float(prob.member_values(u0).J[0])
    h = 2e-4
    for du in ([h, 0], [-h, 0], [0, h], [0, -h], [h, h], [-h, -h], [h, -h], [-h, h]):
        v = prob.member_values(u0 + np.array(du))
        if np.max(v.c) <= 0:
            assert v.J[0] >= J0 - 1e-6 * J0, (du, v.J[0], J0)


def test_resolved_check_records_the_finer_loops_certificate_and_flags_a_point_that_fails_it(pd_run):
    """``tuner.resolved_check``: the winner's record is ``path_certificate`` on an RK4 x32 problem built here
    (the same point); 5 % off in Kp the point is not stationary there, and the check says so in a flag."""
    from tuning import tuner
    from tuning.local import Certificate, path_certificate

    _, report = pd_run
    tuned = _set(report, "pd", "tuned")
    sc = Scenario(horizon=1.0)
    space = SearchSpace.build("pd", ("Kp", "Kd"), [2.0, 0.06])
    task = tuner.TuneTask("tuned", space, loop_config(sc, "pd", "sampled", "rk", 8), (sc,), DesignMargins(), 2, 0,
                          10, 150)
    fine = DesignProblem(space, loop_config(sc, "pd", "sampled", "rk", 32), (sc,), DesignMargins())
    gains = [tuned["gains"]["Kp"], tuned["gains"]["Kd"]]
    want = path_certificate(fine, space.unit(gains))
    assert tuned["certificate"]["resolved"]["optimality"] == pytest.approx(want["optimality"], rel=1e-9)
    assert tuned["certificate"]["resolved"]["below_tolerance"] == want["below_tolerance"]
    off = tuner.Answer(0, [1.05 * gains[0], gains[1]], Certificate(True, 0.0, KKT_TOL, 0.0, [], "t", 1, "converged"),
                       None, "ok", True)
    flags = tuner.resolved_check(task, off)
    assert not off.certificate.resolved["below_tolerance"] and off.certificate.resolved["substeps"] == 32
    assert len(flags) == 1 and "not on the per-sample path constraints on RK4 x32" in flags[0]


def test_same_seed_gives_identical_gains_and_tables(pd_run, tmp_path):
    """A second run with the same inputs and seed writes byte-identical tables and the same report."""
    first, report = pd_run
    assert optimize.main(["--controller", "pd", "--out", str(tmp_path), "--workers", "1"] + SHORT) == 0
    for name in ("tuned_gains.csv", "tuned_gains.md", "tuned_gains.tex"):
        assert (tmp_path / name).read_text() == (first / name).read_text(), name
    again = json.loads((tmp_path / "tuned_gains.json").read_text())
    assert _strip_walls(again) == _strip_walls(report)


@pytest.mark.slow
def test_tables_do_not_depend_on_blas_threads_or_workers(pd_run, tmp_path):
    """Issue 11 item 4: the same run in a subprocess with 1 BLAS thread and 2 workers, and with 2 BLAS
    threads and 1 worker, writes the same tables byte for byte as the in-process run."""
    import subprocess
    import sys

    first, report = pd_run
    for threads, workers in (("1", "2"), ("2", "1")):
        out = tmp_path / f"t{threads}w{workers}"
        out.mkdir()
        env = dict(os.environ, OPENBLAS_NUM_THREADS=threads, OMP_NUM_THREADS=threads, MKL_NUM_THREADS=threads)
        proc = subprocess.run([sys.executable, "-m", "tuning.optimize", "--controller", "pd", "--out", str(out),
                               "--workers", workers] + SHORT, env=env, capture_output=True, text=True, timeout=600)
        assert proc.returncode == 0, proc.stderr
        for name in ("tuned_gains.csv", "tuned_gains.md", "tuned_gains.tex"):
            assert (out / name).read_bytes() == (first / name).read_bytes(), (threads, workers, name)
        again = json.loads((out / "tuned_gains.json").read_text())
        assert _strip_walls(again) == _strip_walls(report)


def test_report_has_the_required_fields(pd_run):
    """tuned_gains.json carries every field the issues list, for paper and tuned sets."""
    out, report = pd_run
    for name in FILES:
        assert (out / name).is_file()
    for s in report["gain_sets"]:
        for key in ("controller", "label", "gains", "mae_mm", "steady_mae_mm", "lag_ms", "status",
                    "spectral_radius", "margins", "design_margins"):
            assert key in s
        assert set(s["gains"]) == set(GAIN_NAMES[s["controller"]])
    tuned = _set(report, "pd", "tuned")
    for key in ("certificate", "termination", "agreement", "check", "free", "ks_gap"):
        assert key in tuned
    assert tuned["agreement"]["runs"] == 2 and 1 <= tuned["agreement"]["within_0.5%"] <= 2
    for key in ("scenario", "mode", "integrator", "horizon_s", "runs", "seed", "sets"):
        assert key in report["settings"]
    assert "versions" in report and "wall_time_s" in report
    import numpy
    import threadpoolctl
    blas = [i for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas" and "numpy" in i["filepath"]]
    assert report["versions"]["numpy"] == numpy.__version__
    assert not blas or f"{blas[0]['version']} {blas[0]['architecture']}" in report["versions"]["machine"]
    search = report["searches"]["pd/tuned"]
    assert len(search["global_runs"]) == 2 and all(g["stop"] for g in search["global_runs"])
    assert all(a["certificate"]["reason"] for a in search["answers"])


def test_the_machine_entry_names_numpys_blas_whichever_was_loaded_first(monkeypatch):
    """scipy's own OpenBLAS may be listed first (load order); the entry must not change with it, or the
    tables of two runs differ (it did: test_tables_do_not_depend_on_blas_threads_or_workers failed)."""
    import threadpoolctl

    from ehss_sym import provenance

    numpy_blas = {"user_api": "blas", "internal_api": "openblas", "version": "0.3.31", "architecture": "Zen",
                  "filepath": "/x/site-packages/numpy.libs/libscipy_openblas64_.so"}
    scipy_blas = {"user_api": "blas", "internal_api": "openblas", "version": "0.3.30", "architecture": "Haswell",
                  "filepath": "/x/site-packages/scipy.libs/libscipy_openblas.so"}
    for order in ([scipy_blas, numpy_blas], [numpy_blas, scipy_blas]):
        monkeypatch.setattr(threadpoolctl, "threadpool_info", lambda order=order: list(order))
        assert "BLAS openblas 0.3.31 Zen;" in provenance.machine()


def test_resimulating_the_tables_gains_with_the_command_reproduces_the_mae(pd_run, tmp_path, capsys):
    """``python -m ehss_sym.simulate --gains ...`` with the table's gains gives the table's MAE."""
    _, report = pd_run
    tuned = _set(report, "pd", "tuned")
    gains = ",".join(f"{k}={v!r}" for k, v in tuned["gains"].items())
    path = tmp_path / "r.json"
    assert sim_cli.main(["--controller", "pd", "--gains", gains, "--horizon", "1", "--json", str(path),
                         "--integrator", "rk", "--substeps", str(report["settings"]["substeps"]), "--quiet"]) == 0
    assert json.loads(path.read_text())["mae_mm"] == pytest.approx(tuned["mae_mm"], rel=1e-9)


def _inside_margins(member, gains, substeps: int, margins):
    """Plain ``simulate`` of the PD ``gains`` on ``member`` (rk); asserts status ok and y, P1, P2 inside
    ``margins`` on that member's own plant; returns the run."""
    r = simulate(member, "pd", gains, integrator="rk", substeps=substeps)
    assert r.status == "ok"
    par = member.params
    lo, hi = margins.pressure_bounds(par)
    assert np.max(np.abs(r.y)) <= margins.stroke_limit(par)
    assert lo <= np.min(r.P1) and np.max(r.P1) <= hi and lo <= np.min(r.P2) and np.max(r.P2) <= hi
    return r


def test_robust_set_holds_its_margins_on_every_member_and_costs_mae(tmp_path):
    """The robust PD of a 0.3 s run: every member of its check set, re-simulated by plain simulate (with
    the nominal sets' RK4 steps), stays 'ok' inside the practical margins and gives the reported worst
    case, which is not below its nominal MAE."""
    out = tmp_path / "r"
    out.mkdir()
    argv = ["--controller", "pd", "--horizon", "0.3", "--runs", "1", "--evals", "150", "--max-iter", "60",
            "--sets", "robust", "--out", str(out), "--quiet"]
    assert optimize.main(argv) == 0
    report = json.loads((out / "tuned_gains.json").read_text())
    rob = _set(report, "pd", "robust")
    assert rob["worst_mae_mm"] >= rob["mae_mm"]
    assert rob["certificate"]["converged"]
    from tuning.uncertainty import corners, load_uncertainty, sample
    sc = Scenario(horizon=0.3)
    uset = load_uncertainty("practical")
    members = corners(sc, uset) + sample(sc, uset, optimize.ROBUST_SAMPLES, 0)
    m = uset.margins
    worst = []
    for member in members:
        r = _inside_margins(member, rob["gains"], report["settings"]["substeps"], m)
        worst.append(r.metrics.mae_mm)
    assert max(worst) == pytest.approx(rob["worst_mae_mm"], rel=1e-9)
    # tuned with fewer RK4 steps, checked on every member with the nominal sets' steps
    assert report["settings"]["robust_substeps"] == optimize.ROBUST_SUBSTEPS < report["settings"]["substeps"]
    assert rob["check"]["members_substeps"] == report["settings"]["substeps"] and rob["check"]["members_inside"]


def test_robust_set_keeps_its_margins_on_the_moves_of_its_set(tmp_path):
    """A set with one range and a move that holds still: the robust PD, re-simulated by plain ``simulate`` on
    the nominal plant and both corners on that move (the reference the tuner's move members carry), stays
    ``ok`` inside the margins, and the report names the move."""
    from tuning.uncertainty import load_uncertainty, move_members

    path = tmp_path / "moves.toml"
    path.write_text("moves = [[0.3, 0.3]]\n[ranges]\nm = [5.6, 8.4]\n[margins]\npressure_margin = 0.05\n"
                    "stroke_margin = 5.0\n", encoding="utf-8")
    out = tmp_path / "r"
    out.mkdir()
    argv = ["--controller", "pd", "--horizon", "1.8", "--runs", "1", "--evals", "100", "--max-iter", "60",
            "--sets", "robust", "--robust", str(path), "--out", str(out), "--quiet"]
    assert optimize.main(argv) == 0
    report = json.loads((out / "tuned_gains.json").read_text())
    rob = _set(report, "pd", "robust")
    assert rob["moves"] == [[0.3, 0.3]] and rob["check_members"] == 2 + optimize.ROBUST_SAMPLES + 3
    uset = load_uncertainty(str(path))
    m = uset.margins
    for member in move_members(Scenario(horizon=1.8), uset):
        r = _inside_margins(member, rob["gains"], report["settings"]["substeps"], m)
        assert abs(r.y_d[-1] - 0.3) < 1e-12  # the move, held


def test_stroke_bound_matches_quadrature():
    """Closed form of SPEC 2's bound vs numerical quadrature over one period (1e-6 relative)."""
    sc = Scenario()
    A, s = sc.yd_amplitude, sc.params.stroke
    val, _ = quad(lambda t: max(0.0, abs(A * math.sin(2 * math.pi * t)) - s), 0, 1, points=[0.25, 0.5, 0.75],
                  limit=200, epsabs=1e-13)
    assert stroke_bound_closed_form(sc) == pytest.approx(val, rel=1e-6)
    assert 1e3 * stroke_bound_closed_form(sc) == pytest.approx(34.15, abs=0.005)  # SPEC 2's figure
    # the sampled version differs only by the 1 ms grid (a few 1e-5 relative)
    assert stroke_bound_samples(sc) == pytest.approx(val, rel=1e-4)


@pytest.mark.parametrize("argv, word", [
    (["--free", "bogus"], "bogus"),
    (["--starts", "0"], "--starts"),
    (["--runs", "0"], "--runs"),
    (["--seed", "-1"], "--seed"),
    (["--bounds", "Kp=5:1"], "--bounds"),
    (["--bounds", "Zz=1:2"], "--bounds"),
    (["--bounds", "Kp=1:2,Kd=1:2,Kp=3:4"], "'Kp' given twice"),
    (["--sets", "best"], "--sets"),
    (["--sets", "tuned,robust,tuned"], "'tuned' given twice"),
    (["--free", "b0,b0"], "'b0' given twice"),
    (["--pressure-margin", "0.7"], "--pressure-margin"),
    (["--stroke-margin", "-1"], "--stroke-margin"),
    (["--stroke-margin", "700"], "stroke"),
    (["--current-limit", "0"], "--current-limit"),
    (["--robust", "nope.toml"], "nope"),
    (["--substeps", "100000"], "--substeps"),
    (["--max-iter", "-1"], "--max-iter"),
    (["--horizon", "0.0015"], "whole number"),
    (["--horizon", "nan"], "--horizon"),
    (["--scenario", "missing.toml"], "not found"),
    (["--scenario", "nope"], "allowed"),
    (["--controller", "pid"], "--controller"),
    (["--json", "out.json"], "--json"),
    (["--substeps", "0"], "--substeps"),
])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(argv, word, tmp_path, capsys, monkeypatch):
    """Exit 2, exactly one stderr line naming the problem, and no file in --out."""
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    assert optimize.main(argv + ["--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and word in err[0], err
    assert list(out.iterdir()) == []


def test_missing_out_directory_is_bad_input(tmp_path, capsys):
    """--out that does not exist: exit 2, nothing created."""
    target = tmp_path / "nope"
    assert optimize.main(["--out", str(target), "--quiet"]) == 2
    assert "--out" in capsys.readouterr().err
    assert not target.exists()


def test_interrupted_run_leaves_previous_files(tmp_path, monkeypatch, capsys):
    """An interrupt during the search exits 130 and the earlier tables stay byte for byte."""
    for name in FILES:
        (tmp_path / name).write_text(f"previous {name}\n")

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(optimize, "tune_many", interrupted)
    assert optimize.main(["--controller", "pd", "--out", str(tmp_path)] + SHORT) == 130
    for name in FILES:
        assert (tmp_path / name).read_text() == f"previous {name}\n"
    assert sorted(os.listdir(tmp_path)) == sorted(FILES)


def test_failed_write_leaves_previous_files(tmp_path, monkeypatch):
    """If building the report text fails, no table is replaced."""
    for name in FILES:
        (tmp_path / name).write_text("old\n")

    def broken(report):
        raise ValueError("boom")

    monkeypatch.setattr(optimize, "json_text", broken)
    assert optimize.main(["--controller", "pd", "--out", str(tmp_path)] + SHORT) == 1
    assert all((tmp_path / n).read_text() == "old\n" for n in FILES)


def test_tuned_mae_never_below_the_stroke_bound(pd_run):
    """SPEC 2: a tuned MAE below the stroke bound would be a bug; the report checks it."""
    _, report = pd_run
    sc = Scenario(horizon=1.0)
    bound = 1e3 * stroke_bound_samples(sc)
    assert _set(report, "pd", "tuned")["mae_mm"] >= bound
    assert not any("below the stroke bound" in f for f in report["flags"])
    assert np.isfinite(report["stroke_bound_mm"])


def test_trust_check_reruns_every_member_with_the_check_loop_and_rejects_a_wrong_worst_case():
    """A robust answer tuned with 2 RK4 steps is re-run with 8 on every member: the worst MAE it reports
    is that of plain `simulate` runs of the members with 8 steps, and a claimed worst case 1 % off fails."""
    from tuning.tuner import trust_check
    from tuning.uncertainty import member

    sc = Scenario(horizon=0.3)
    members = (sc, member(sc, {"m": 8.4, "beta": 1.6e7}), member(sc, {"Ps": 1.8e6}))
    gains = [20.0, 1.0]
    margins = DesignMargins(0.05, 5.0)
    maes = [simulate(m, "pd", {"Kp": 20.0, "Kd": 1.0}, integrator="rk", substeps=8).metrics.mae_mm for m in members]
    cfg2, cfg8 = loop_config(sc, "pd", "sampled", "rk", 2), loop_config(sc, "pd", "sampled", "rk", 8)
    ok = trust_check(cfg2, sc, gains, maes[0], margins, cfg8, members, max(maes))
    assert ok["members_substeps"] == 8 and ok["members_inside"] and ok["long_rk_substeps"] == 8
    assert ok["members_worst_mae_mm"] == pytest.approx(max(maes), rel=1e-9)
    assert ok["passed"] and ok["failed"] == [], ok
    wrong = trust_check(cfg2, sc, gains, maes[0], margins, cfg8, members, 1.01 * max(maes))
    assert wrong["members_rel_diff"] == pytest.approx(1 - 1 / 1.01, rel=1e-6) and not wrong["passed"]
    assert wrong["failed"] == ["worst member MAE on RK4 x8 off by 0.0099"]  # 1 - 1/1.01


def test_trust_check_rejects_a_loop_that_cvodes_takes_out_of_the_domain_after_the_tuning_horizon():
    """PD Kp 46.42, Kd 1 on a 0.2 s paper run: CVODES keeps it ``ok`` for 0.2 s and its RK4 MAE agrees, but a
    direct CVODES run over 0.4 s ends ``invalid`` (at 0.27 s); the check must fail on that alone, and say so.
    Claimed 10 % high, the MAE fails too (off by 1 - 1/1.1); with a 600 mm stroke margin (|y| <= 49.7 mm,
    which the run exceeds) it is outside the margins."""
    from tuning.tuner import trust_check

    sc = Scenario(horizon=0.2)
    gains = {"Kp": 46.41588833612777, "Kd": 1.0}
    tight = {"integrator": "cvodes", "rtol": 1e-10, "atol": 1e-10}
    assert simulate(sc, "pd", gains, **tight).status == "ok"
    assert simulate(sc.with_horizon(0.4), "pd", gains, **tight).status == "invalid"
    mae = simulate(sc, "pd", gains, integrator="rk", substeps=8).metrics.mae_mm
    out = trust_check(loop_config(sc, "pd", "sampled", "rk", 8), sc, list(gains.values()), mae, DesignMargins())
    assert out["status"] == "ok" and out["inside_margins"] and out["rel_diff"] <= 1e-4
    assert out["long_horizon_s"] == pytest.approx(0.4) and out["long_status"] == "invalid"
    assert not out["passed"] and out["failed"] == ["CVODES over 0.4 s: invalid"]
    assert out["long_left"] == "stroke" and out["long_event"].startswith("chamber volume V2 reached zero")
    direct = simulate(sc, "pd", gains, **tight)
    margins = DesignMargins(0.0, 600.0)
    assert np.max(np.abs(direct.y)) > margins.stroke_limit(sc.params) > 0
    out = trust_check(loop_config(sc, "pd", "sampled", "rk", 8), sc, list(gains.values()), 1.1 * mae, margins)
    assert out["failed"] == ["CVODES MAE off by 0.091", "CVODES run ok, outside the margins",
                             "CVODES over 0.4 s: invalid"]


@pytest.mark.slow
def test_trust_check_judges_the_long_horizon_by_cvodes_not_by_an_unresolved_rk4():
    """ADRC gains from ``--controller adrc --sets tuned --seed 1`` (102.578 mm): over 10 s RK4 x8 blows up
    (``left_domain``, the chamber pressures after 5 s), RK4 x32 and CVODES keep them ``ok``; the check
    passes and records the RK4 x8 run."""
    from tuning.tuner import trust_check

    sc = Scenario()
    gains = {"b0": 1.0, "k1": 193.36589660384374, "k2": 12.676027665518957, "beta1": 11.542784414070276,
             "beta2": 20.13480769493219, "beta3": 0.06176386523350655, "Kp": 288398.992397128,
             "Kd": 2111.1048859659013}
    long_sc = sc.with_horizon(10.0)
    assert simulate(long_sc, "adrc", gains, integrator="rk", substeps=8).status == "left_domain"
    assert simulate(long_sc, "adrc", gains, integrator="rk", substeps=32).status == "ok"
    mae = simulate(sc, "adrc", gains, integrator="rk", substeps=8).metrics.mae_mm
    out = trust_check(loop_config(sc, "adrc", "sampled", "rk", 8), sc, list(gains.values()), mae, DesignMargins())
    assert out["long_status"] == "ok" and out["long_inside_margins"]
    assert out["long_rk_substeps"] == 8 and out["long_rk_status"] == "left_domain"
    assert out["passed"], out


def test_margin_excesses_by_kind_and_their_tightening_against_hand_values():
    """Table I: stroke s = V0/A1, span = Ps - Pr. A run 1 mm past a 5 mm stroke margin (y_max = s - 4 mm) with
    P2 50 kPa over Ps - 5 % of the span exceeds the stroke by 1e-3/s and the pressure by 5e4/span; the worst of
    them is ``excess``. Tightening adds the fraction of the range to the margin of that kind only."""
    par = Scenario().params
    s, span = par.stroke, par.Ps - par.Pr
    m = DesignMargins(0.05, 5.0, 10.0)
    hi = par.Ps - 0.05 * span
    ext = (s - 4e-3, -0.1, hi - 1.0, par.Pr + 0.05 * span + 1.0, hi + 5e4, par.Pr + 0.05 * span + 1.0)
    ex = m.excesses(par, ext, 9.0)
    assert ex["stroke"] == pytest.approx(1e-3 / s, rel=1e-9)
    assert ex["pressure"] == pytest.approx(5e4 / span, rel=1e-9)
    assert ex["current"] == pytest.approx(-0.1, rel=1e-12)
    assert m.excess(par, ext, 9.0) == max(ex.values()) and "current" not in m.excesses(par, ext)
    for kind, frac, want in (("stroke", 2e-4, (0.05, 5.0 + 0.2 * s, 10.0)), ("pressure", 2e-4, (0.05 + 2e-4, 5.0, 10.0)),
                             ("current", 0.01, (0.05, 5.0, 9.9))):
        t = m.tightened(kind, frac, par)
        assert (t.pressure, t.stroke_mm, t.current_limit) == pytest.approx(want, rel=1e-12)
    with pytest.raises(ValueError, match="no 'current' margin"):
        DesignMargins().tightened("current", 0.01, par)


def test_left_margin_names_the_margin_a_run_leaves():
    """The PD loop of ``test_trust_check_rejects_a_loop_that_cvodes_takes_out_of_the_domain_after_the_tuning_horizon``:
    over 0.4 s its chamber V2 empties (the stroke); over 0.2 s it is ``ok``, outside a 600 mm stroke margin
    (|y| <= 49.7 mm) and, with a 45 % pressure margin, outside that one only (its pressures cover more than the
    middle 10 % of [Pr, Ps], checked on the run itself)."""
    from tuning.tuner import left_margin

    sc = Scenario(horizon=0.2)
    gains = {"Kp": 46.41588833612777, "Kd": 1.0}
    tight = {"integrator": "cvodes", "rtol": 1e-10, "atol": 1e-10}
    long = simulate(sc.with_horizon(0.4), "pd", gains, **tight)
    assert long.status == "invalid" and long.domain.event.quantity == "V2"
    assert left_margin(long, DesignMargins(), sc.params) == "stroke"
    r = simulate(sc, "pd", gains, **tight)
    assert left_margin(r, DesignMargins(), sc.params) is None
    assert left_margin(r, DesignMargins(0.0, 600.0), sc.params) == "stroke"
    lo, hi = DesignMargins(0.45).pressure_bounds(sc.params)
    assert min(r.P1.min(), r.P2.min()) < lo or max(r.P1.max(), r.P2.max()) > hi
    assert left_margin(r, DesignMargins(0.45), sc.params) == "pressure"


def _certified_answer(run, gains, mae, iterations, substeps=None):
    """``_answer``'s certified stand-in with these gains, iterations and loop."""
    a, _ = _answer(run, mae, True)
    a.gains, a.iterations, a.substeps = list(gains), iterations, substeps
    return a


@pytest.mark.slow
def test_a_certified_answer_that_reaches_the_stroke_end_after_the_horizon_is_backed_off_and_holds():
    """ADRC ``tuned``'s run 3 answer of ``--seed 3`` (102.578 mm on RK4 x32, certified): CVODES keeps it ``ok``
    over the 5 s it was tuned on, 0.066 mm from the stroke end, and over 10 s its piston reaches the stroke end at
    5.246 s (a peak of the reference after the horizon). Backed off (stroke margin + 2e-4 of the stroke), the
    answer a direct CVODES run keeps ``ok`` over 10 s and 20 s, with its MAE within 1e-4 of the one reported;
    it costs under 0.1 % of MAE and is certified on the tightened problem, which its certificate names."""
    from tuning import tuner

    sc = Scenario()
    names = GAIN_NAMES["adrc"]
    g = dict(zip(names, (1.0, 193.45535004721236, 12.680393044428678, 11.548233094702512, 20.146375423443814,
                         0.010454004585511517, 288860.5309140516, 2113.6479521666693)))
    tight = {"integrator": "cvodes", "rtol": 1e-10, "atol": 1e-10}
    assert simulate(sc, "adrc", g, **tight).status == "ok"
    assert simulate(sc.with_horizon(10.0), "adrc", g, **tight).status == "invalid"
    free = tuple(n for n in names if n != "b0")
    space = SearchSpace.build("adrc", free, gains_vector(default_gains("adrc")))
    task = tuner.TuneTask("tuned", space, loop_config(sc, "adrc", "sampled", "rk", 8), (sc,), DesignMargins(),
                          3, 3, 10, 600, compiled=False)
    mae0 = simulate(sc, "adrc", g, integrator="rk", substeps=32).metrics.mae_mm
    a0 = _certified_answer(2, g.values(), mae0, 198, substeps=32)
    answers = [a0]
    flags = tuner.back_off_long(task, answers, None, lambda msg: None)
    new = answers[0]
    assert new is not a0 and new.run == 2 and new.certificate.converged and new.check["passed"]
    assert new.certificate.back_off["margin"] == "stroke" and new.certificate.back_off["fraction"] == 2e-4
    assert new.certificate.back_off["design_margins"]["stroke_margin_mm"] == pytest.approx(0.2 * sc.params.stroke)
    assert mae0 < new.mae_mm < 1.001 * mae0 and new.iterations <= 600
    gn = dict(zip(names, new.gains))
    for T in (10.0, 20.0):
        assert simulate(sc.with_horizon(T), "adrc", gn, **tight).status == "ok"
    assert simulate(sc, "adrc", gn, **tight).metrics.mae_mm == pytest.approx(new.mae_mm, rel=1e-4)
    assert "V2 reached zero" in flags[0] and flags[1].startswith("tuned: backed off: the stroke margin")


def test_an_answer_whose_later_exit_the_tuning_horizon_does_not_hold_is_not_backed_off():
    """The PD loop of ``test_left_margin_names_the_margin_a_run_leaves``, tuned on 0.2 s: CVODES keeps it 156 mm
    from the stroke end over those 0.2 s, so no tightening of ``LONG_BACK_OFF`` (at most 2.1 mm) binds there; the
    answer stays as it is (failing its trust check), and the flags say why."""
    from tuning import tuner

    sc = Scenario(horizon=0.2)
    gains = {"Kp": 46.41588833612777, "Kd": 1.0}
    r = simulate(sc, "pd", gains, integrator="cvodes", rtol=1e-10, atol=1e-10)
    assert sc.params.stroke - np.max(np.abs(r.y)) > 0.15 > tuner.LONG_BACK_OFF[-1] * sc.params.stroke
    space = SearchSpace.build("pd", ("Kp", "Kd"), gains_vector(default_gains("pd")))
    task = tuner.TuneTask("tuned", space, loop_config(sc, "pd", "sampled", "rk", 8), (sc,), DesignMargins(), 1, 0,
                          10, 200, compiled=False)
    mae = simulate(sc, "pd", gains, integrator="rk", substeps=8).metrics.mae_mm
    a0 = _certified_answer(0, gains.values(), mae, 10)
    answers = [a0]
    flags = tuner.back_off_long(task, answers, None, lambda msg: None)
    assert answers == [a0] and not a0.check["passed"] and a0.check["long_left"] == "stroke"
    assert len(flags) == 2 and flags[1].startswith("tuned: not backed off: the answer already keeps 2.08 mm")


def test_path_deviation_finds_the_largest_normalised_difference_and_where_it_is():
    """Two hand-made runs on the paper plant (stroke s = V0/A1, span = Ps - Pr): the differences are y 0.001 s
    at t_1, P1 0.01 span at t_2, P2 0.02 span at t_0; a run that stopped early gives None."""
    from types import SimpleNamespace

    from tuning.tuner import path_deviation

    par = Scenario().params
    s, span = par.stroke, par.Ps - par.Pr
    t = np.array([0.0, 0.001, 0.002])
    base = dict(status="ok", t=t, y=np.zeros(3), P1=np.full(3, 1e6), P2=np.full(3, 1e6))
    a = SimpleNamespace(**base)
    b = SimpleNamespace(**{**base, "y": np.array([0.0, 1e-3 * s, 0.0]), "P1": np.array([1e6, 1e6, 1e6 - 0.01 * span]),
                           "P2": np.array([1e6 + 0.02 * span, 1e6, 1e6])})
    d = path_deviation(a, b, par)
    assert d["y_over_stroke"] == pytest.approx(1e-3, rel=1e-12)
    assert d["P1_over_span"] == pytest.approx(0.01, rel=1e-9) and d["P2_over_span"] == pytest.approx(0.02, rel=1e-9)
    assert d["worst"] == "P2" and d["worst_t_s"] == 0.0
    # a run that stopped holds only its valid samples (here the first two)
    stopped = SimpleNamespace(**{**base, "status": "invalid", **{k: base[k][:2] for k in ("t", "y", "P1", "P2")}})
    assert path_deviation(a, stopped, par) is None and path_deviation(stopped, a, par) is None
    # a longer run is compared on the samples of the shorter one
    longer = SimpleNamespace(**{k: (np.append(v, 5.0) if isinstance(v, np.ndarray) else v) for k, v in vars(b).items()})
    assert path_deviation(a, longer, par) == d


def test_rk4_x8_leaves_its_stable_range_where_the_tuned_adrc_nears_the_stroke_end():
    """The committed nominal ADRC answer (b0 = 1) comes within 1.2e-4 of the stroke at t = 0.27 s. Against
    CVODES at rtol 1e-10 (the second integrator), RK4 with 8 steps per sample is off by a quarter of Ps - Pr
    in P2 there while y agrees to 1e-5 of the stroke; with 32 steps P2 agrees to 1e-5. This is the cliff the
    local phase meets (issue 8's note): the tuner's P2 constraint is evaluated on an unresolved trajectory."""
    from tuning.tuner import path_deviation

    sc = Scenario(horizon=0.5)
    g = {"b0": 1.0, "k1": 190.63966339505438, "k2": 12.587796178986654, "beta1": 11.317696008039775,
         "beta2": 20.029149551135546, "beta3": 0.5810769001880969, "Kp": 84620.06925842704, "Kd": 559.2452645525757}
    cv = simulate(sc, "adrc", g, integrator="cvodes", rtol=1e-10, atol=1e-10)
    assert 1 - np.max(np.abs(cv.y)) / sc.params.stroke < 2e-4
    d8 = path_deviation(cv, simulate(sc, "adrc", g, integrator="rk", substeps=8), sc.params)
    d32 = path_deviation(cv, simulate(sc, "adrc", g, integrator="rk", substeps=32), sc.params)
    assert d8["P2_over_span"] > 0.1 and d8["worst"] == "P2" and 0.26 <= d8["worst_t_s"] <= 0.28
    assert d8["y_over_stroke"] < 1e-4
    assert d32["P2_over_span"] < 1e-5 and d32["y_over_stroke"] < 1e-7


def _answer(run, mae, certified, passes=True):
    from tuning.local import Certificate
    from tuning.tuner import Answer

    cert = Certificate(certified, 1e-6 if certified else 2e-2, KKT_TOL, 0.0, [], "test", 10,
                       "converged" if certified else "kkt residual above tolerance")
    return Answer(run, [1.0, 1.0], cert, mae, "ok", True), passes


@pytest.mark.parametrize("answers, winner, flag", [
    # a certified local optimum of another basin does not displace a better trusted answer
    ([(0, 141.06, True), (1, 102.59, False), (2, 113.41, False)], 1, "certified (KKT 1.0e-06) at 141.1 mm"),
    # a certified answer within the agreement tolerance (0.5 %) is preferred: the same value, proven
    ([(0, 102.80, True), (1, 102.59, False)], 0, None),
    # the best answer fails the trust check: the next one is reported, and the failure is said
    ([(0, 95.62, False, False), (1, 97.41, False)], 1, "failed the trust check"),
    # every answer certified: the lowest
    ([(0, 111.95, True), (1, 111.94, True)], 1, None),
])
def test_the_reported_answer_is_the_best_trusted_one_or_a_certified_one_as_good(answers, winner, flag, monkeypatch):
    """``tuner._winner`` on hand-made answers with a stand-in trust check (its own tests are above)."""
    from tuning import tuner

    made = [_answer(*a) for a in answers]
    verdict = {id(a): ok for a, ok in made}
    monkeypatch.setattr(tuner, "_trust", lambda task, a, ex: {"passed": verdict[id(a)]})
    task = type("Task", (), {"label": "tuned"})()
    best, flags = tuner._winner(task, [a for a, _ in made], None)
    assert best.run == winner
    assert best.certificate.converged or any("NOT certified" in f for f in flags)
    if flag:
        assert any(flag in f for f in flags), flags


def test_path_values_are_the_kernels_maxima_sample_by_sample_with_finite_difference_gradients():
    """Independent truths: the compiled kernel's streamed hard maxima (``qmax``) are the largest per-sample values,
    and central differences of those maxima (values only, another kernel) give the gradient of the sample
    where each maximum sits (the argmax does not move within +-h here)."""
    sc = Scenario(horizon=0.3)
    cfg = loop_config(sc, "pd", "sampled", "rk", 8)
    space = SearchSpace.build("pd", ("Kp", "Kd"), [2.0, 0.06])
    prob = DesignProblem(space, cfg, (sc,), DesignMargins())
    u = np.array(space.unit([30.0, 0.3]))
    c, dc = prob.path_values(u)
    v = prob.member_values(u, [0], derivatives=False)
    bounds = prob._bounds[0][:6]
    assert c.shape == (6, cfg.n_samples) and dc.shape == (6, cfg.n_samples, 2)
    np.testing.assert_allclose(c.max(axis=1), v.qmax[0][:6] - bounds, rtol=0, atol=1e-12)
    h = 1e-6
    for j in range(2):
        e = np.zeros(2)
        e[j] = h
        up, down = (prob.member_values(u + s * e, [0], False).qmax[0][:6] for s in (1, -1))
        fd = (up - down) / (2 * h)
        k = np.argmax(c, axis=1)
        np.testing.assert_allclose(dc[np.arange(6), k, j], fd, rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("reason, polished", [("iteration limit", True), ("kkt residual above tolerance", False)])
def test_the_ks_polish_runs_only_for_an_answer_whose_local_phase_ran_out_of_iterations(reason, polished, monkeypatch):
    """``tuner._finish`` on stand-in answers: the best uncertified answer inside the margins gets the KS polish
    (a second local phase with what its budget leaves, bar PATH_RESERVE) only if its local phase ended at the
    iteration limit; one that SLSQP ended itself goes to the per-sample stage with its whole remaining budget."""
    from tuning import tuner
    from tuning.globalsearch import GlobalRun

    sc = Scenario(horizon=0.01)
    space = SearchSpace.build("pd", ("Kp", "Kd"), [2.0, 0.06])
    task = tuner.TuneTask("tuned", space, loop_config(sc, "pd", "sampled", "rk", 8), (sc,), DesignMargins(), 2, 0,
                          10, 600)
    best, other = _answer(0, 95.4, False)[0], _answer(1, 111.6, False)[0]
    best.certificate.reason, best.iterations = reason, 188
    refined, polish_budget = [], []

    def refine(problem, g, members, margins, max_iter, *a):
        polish_budget.append(max_iter)
        refined.append(g.run)
        return _answer(g.run, 95.39, False)[0]

    monkeypatch.setattr(tuner, "_refine", refine)
    monkeypatch.setattr(tuner, "_path_polish", lambda task, answers, say: None)
    monkeypatch.setattr(tuner, "_winner", lambda task, answers, executor: (None, []))
    runs = [GlobalRun(r, 0, np.zeros(2), 0.0, 0, 0, "test") for r in (0, 1)]
    tuner._finish(task, [(runs[0], best, 0.0), (runs[1], other, 0.0)], None, lambda msg: None)
    assert refined == ([0] if polished else [])
    assert polish_budget == ([600 - 188 - tuner.PATH_RESERVE] if polished else [])


@pytest.mark.parametrize("case", ["taken", "outside", "higher", "certified", "no budget", "first infeasible"])
def test_path_polish_replaces_the_best_uncertified_answer_only_when_its_exact_run_is_better(case, monkeypatch):
    """``tuner._path_polish`` with stand-ins for the SQP, its certificate and the exact run: the refined point
    replaces the best answer inside the margins only if that answer is uncertified, budget is left, and the
    exact run of the point (on the SQP's own RK4 x PATH_SUBSTEPS, recorded as the answer's ``substeps``) is
    inside the margins with a MAE no higher; the SQP gets only what --max-iter leaves, and the new certificate
    is the per-sample one. A best answer that is infeasible on the finer loop is passed over for the next."""
    from tuning import tuner
    from tuning.local import PathSQP

    sc = Scenario(horizon=0.01)
    space = SearchSpace.build("pd", ("Kp", "Kd"), [2.0, 0.06])
    cfg = loop_config(sc, "pd", "sampled", "rk", 8)
    task = tuner.TuneTask("tuned", space, cfg, (sc,), DesignMargins(), 2, 0, 10, 100 if case != "no budget" else 10)
    best, other = _answer(0, 102.7, case == "certified")[0], _answer(1, 104.4, False)[0]
    best.gains, best.iterations = list(space.gains([0.3, 0.4])), 10
    other.gains, other.iterations = list(space.gains([0.5, 0.4])), 30
    seen, starts = {}, []

    def sqp(problem, u0, member=0, max_iter=0, tolerance=0, log=None):
        starts.append(np.round(u0, 12).tolist())
        seen["budget"], seen["substeps"] = max_iter, problem.cfg.substeps
        if case == "first infeasible" and len(starts) == 1:
            return PathSQP(np.asarray(u0), 102.7, 0, 1e-2, "infeasible start")
        u = np.array([0.31, 0.4])
        return PathSQP(u, 102.5, 7, 1e-6, "converged", values=problem.member_values(u, [0]))

    pc = {"optimality": 3e-6, "below_tolerance": True, "feasibility": 1e-7,
          "multipliers": [{"constraint": "y_max", "t_s": 0.005, "multiplier": 2.0, "slack": 0.0}]}
    mae, inside = {"outside": (102.5, False), "higher": (105.0, True)}.get(case, (102.5, True))
    exact_loops = []

    def exact(cfg_, *a, **k):
        exact_loops.append(cfg_.substeps)
        return [mae], [inside], ["ok"], None

    monkeypatch.setattr(tuner, "path_sqp", sqp)
    monkeypatch.setattr(tuner, "path_certificate", lambda problem, u: pc)
    monkeypatch.setattr(tuner, "exact_members", exact)
    answers = [other, best]
    tuner._path_polish(task, answers, lambda msg: None)
    if case in ("certified", "no budget"):
        assert answers == [other, best] and not seen
        return
    assert exact_loops == [tuner.PATH_SUBSTEPS] and seen["substeps"] == tuner.PATH_SUBSTEPS
    if case == "first infeasible":  # the next answer, with its own budget
        assert starts == [[0.3, 0.4], [0.5, 0.4]] and seen["budget"] == min(tuner.PATH_SQP_ITER, 100 - 30)
        assert answers[1] is best and answers[0] is not other and answers[0].run == 1
        assert answers[0].iterations == 37 and answers[0].substeps == tuner.PATH_SUBSTEPS
        return
    assert starts == [[0.3, 0.4]] and seen["budget"] == min(tuner.PATH_SQP_ITER, 100 - 10)
    if case != "taken":
        assert answers == [other, best]
        return
    new = answers[1]
    assert answers[0] is other and new is not best and new.run == 0 and new.mae_mm == 102.5
    assert new.substeps == tuner.PATH_SUBSTEPS and new.as_dict("pd")["substeps"] == tuner.PATH_SUBSTEPS
    np.testing.assert_allclose(new.gains, space.gains([0.31, 0.4]))
    assert new.certificate.converged and new.certificate.optimality == 3e-6 and new.certificate.path is pc
    assert new.certificate.method == tuner.PATH_METHOD and new.iterations == new.certificate.iterations == 17
    assert new.certificate.active == ["y_max at 0.005 s"]


class _Deferred:
    """An executor of ``workers`` slots whose tasks run only when waited for, oldest first, so the order in
    which ``tuner._schedule`` submits and what it has seen done by then are observable."""

    def __init__(self, workers: int):
        import concurrent.futures

        self.workers, self.pending, self.events, self.peak = workers, [], [], 0
        self._future = concurrent.futures.Future

    def submit(self, fn, item):
        f = self._future()
        self.pending.append((f, fn, item))
        self.peak = max(self.peak, len(self.pending))
        self.events.append(("submit", _event(item)))
        return f

    def wait_first(self, futures):
        f, fn, item = self.pending.pop(0)
        f.set_result(fn(item))
        self.events.append(("done", _event(item)))
        return {f}


def _event(item):
    kind, arg = item
    if kind == "run":
        return ("direct" if arg[0].direct else "run", arg[0].task.label, arg[0].run)
    if kind == "fine":
        return ("fine", arg.label, None)
    return ("finish", arg[0].label, None)


def test_schedule_finishes_a_set_once_its_runs_and_build_are_done_and_before_waiting_runs(monkeypatch):
    """``tuner._schedule`` on a stand-in executor of 2 slots (the items' work stubbed): never more than 2 items
    at once; a nominal set's x32 build only once one of its runs ends uncertified (``big``; ``small``'s runs
    all certify, ``rob`` is robust: none), and ahead of the runs still waiting; a set's finish only after all
    its runs and its build are done, and ahead of runs still waiting; each set's result built from its own
    runs in run order; the finishes' log lines handed to ``say``."""
    from types import SimpleNamespace

    from tuning import tuner

    def work(item):
        kind, arg = item
        if kind == "run":
            job = arg[0]
            answer = SimpleNamespace(inside=True, certificate=SimpleNamespace(converged=job.task.label != "big"))
            return (job.task.label, answer, job.run)
        if kind == "fine":
            return None
        task, outs, _ = arg
        return (task.label, [(o[0], o[2]) for o in outs]), [f"{task.label} finished"]

    monkeypatch.setattr(tuner, "_work_item", work)
    sc = Scenario(horizon=0.2)
    space = SearchSpace.build("pd", ("Kp", "Kd"), [2.0, 0.06])
    cfg = loop_config(sc, "pd", "sampled", "rk", 8)
    big = tuner.TuneTask("big", space, cfg, (sc,), DesignMargins(), 1, 0, 10 ** 6, 150)
    small = tuner.TuneTask("small", space, cfg, (sc,), DesignMargins(), 3, 0, 10, 150)
    rob = tuner.TuneTask("rob", space, cfg, (sc, sc), DesignMargins(), 2, 0, 10, 150)
    tasks = [small, rob, big]
    jobs = [(t, j) for t, task in enumerate(tasks) for j in task.jobs()]
    ex, said = _Deferred(2), []
    results = tuner._schedule(tasks, jobs, {}, ex, None, said.append)
    assert ex.peak == 2
    submitted = [e for what, e in ex.events if what == "submit"]
    assert [e for e in submitted if e[0] == "fine"] == [("fine", "big", None)]
    assert ex.events.index(("done", ("run", "big", 0))) < ex.events.index(("submit", ("fine", "big", None)))
    for i, task in enumerate(tasks):
        t_finish = ex.events.index(("submit", ("finish", task.label, None)))
        needs = [("run", task.label, r) for r in range(task.runs)] + ([("fine", "big", None)] if task is big else [])
        assert all(ex.events.index(("done", n)) < t_finish for n in needs), task.label
        assert results[i] == (task.label, [(task.label, r) for r in range(task.runs)])
    # big's single run is the longest, taken first; its build and finish go ahead of the runs still waiting
    runs = [e for e in submitted if e[0] == "run"]
    assert runs[0] == ("run", "big", 0)
    assert submitted.index(("finish", "big", None)) < submitted.index(runs[-1])
    assert sorted(said) == ["big finished", "rob finished", "small finished"]


def test_a_start_from_another_sets_winner_runs_after_that_finish_and_before_the_sets_own(monkeypatch):
    """``TuneTask.start_from`` in ``tuner._schedule`` (stand-in executor of 2 slots, work stubbed) and in
    ``tune_many``'s serial path: the starts from the ``tuned`` winner are submitted only after the ``tuned``
    finish is done, carry that winner's gains and the run index after the set's own runs, and each set's finish
    waits for them and gets them last: one local phase for the robust set (submitted first), that and the
    per-sample stage directly from the winner (``RunJob.direct``) for the nominal one; a source without a
    winner adds no start, and the finishes still come. A start naming no earlier set of the controller is
    refused."""
    from types import SimpleNamespace

    from tuning import tuner

    def work(item):
        kind, arg = item
        if kind == "run":
            job = arg[0]
            return (job.task.label, job.run, job.start, job.direct), None, 0.0
        task, outs, _ = arg
        best = None if task.label == "lost" else SimpleNamespace(gains=[7.0, 8.0])
        return SimpleNamespace(label=task.label, outs=outs, best=best), []

    monkeypatch.setattr(tuner, "_work_item", work)
    sc = Scenario(horizon=0.2)
    space = SearchSpace.build("pd", ("Kp", "Kd"), [2.0, 0.06])
    cfg = loop_config(sc, "pd", "sampled", "rk", 8)
    tuned = tuner.TuneTask("tuned", space, cfg, (sc,), DesignMargins(), 2, 0, 10, 150)
    rob = tuner.TuneTask("robust", space, cfg, (sc, sc), DesignMargins(), 2, 0, 10 ** 6, 150, start_from="tuned")
    free = tuner.TuneTask("free", space, cfg, (sc,), DesignMargins(), 1, 0, 10, 150, start_from="tuned")
    for source, start in ((tuned, (7.0, 8.0)), (replace(tuned, label="lost"), None)):
        tasks = [source, replace(free, start_from=source.label), replace(rob, start_from=source.label)]
        jobs = [(t, j) for t, task in enumerate(tasks) for j in task.jobs()]
        ex = _Deferred(2)
        results = tuner._schedule(tasks, jobs, tuner._start_sources(tasks), ex, None, lambda msg: None)
        own = [("robust", 0, None, False), ("robust", 1, None, False)]
        assert [o[0] for o in results[2].outs] == own + ([("robust", 2, start, False)] if start else [])
        assert [o[0] for o in results[1].outs] == [("free", 0, None, False)] + (
            [("free", 1, start, False), ("free", 1, start, True)] if start else [])
        events = ex.events
        finish_src = events.index(("done", ("finish", source.label, None)))
        finish_rob = events.index(("submit", ("finish", "robust", None)))
        finish_free = events.index(("submit", ("finish", "free", None)))
        assert finish_src < finish_rob and finish_src < finish_free
        starts = [("run", "robust", 2), ("run", "free", 1), ("direct", "free", 1)]
        if start:
            at = [events.index(("submit", e)) for e in starts]
            assert finish_src < at[0] < at[1] < at[2] and at[0] < finish_rob and at[2] < finish_free
        else:
            assert not any(("submit", e) in events for e in starts)
    with pytest.raises(ValueError, match="not an earlier set"):
        tuner._start_sources([rob, tuned])

    seen = []

    def serial_run(item, executor=None):
        seen.append((item[0].task.label, item[0].run, item[0].start, item[0].direct))
        return item[0].run

    monkeypatch.setattr(tuner, "run_job", serial_run)
    monkeypatch.setattr(tuner, "_finish", lambda task, outs, ex, say: SimpleNamespace(
        outs=outs, best=SimpleNamespace(gains=[3.0, 4.0]) if task.label == "tuned" else None))
    results = tuner.tune_many([tuned, rob, free], tuner.SerialExecutor())
    assert seen == [("tuned", 0, None, False), ("tuned", 1, None, False), ("robust", 0, None, False),
                    ("robust", 1, None, False), ("robust", 2, (3.0, 4.0), False), ("free", 0, None, False),
                    ("free", 1, (3.0, 4.0), False), ("free", 1, (3.0, 4.0), True)]
    assert results[1].outs == [0, 1, 2] and results[2].outs == [0, 1, 1]


@pytest.mark.slow
def test_a_start_from_the_tuned_winner_gives_the_same_answer_on_one_worker_and_two(tmp_path):
    """A short PD robust set started from its ``tuned`` set's winner (``TuneTask.start_from``), tuned with
    ``tune_many`` on the serial executor and on a pool of 2 (``_schedule``): the same answers bit for bit;
    the start is one more answer (run index after the global runs, ``start`` = ``tuned``), not a global run
    and not counted in the agreement; if it is inside the margins, plain ``simulate`` on every member of
    the check set keeps it ``ok`` inside them."""
    from ehss_sym.executor import SerialExecutor, get_executor
    from tuning import tuner
    from tuning.uncertainty import corners, load_uncertainty

    sc = Scenario(horizon=0.3)
    space = SearchSpace.build("pd", ("Kp", "Kd"), [2.0, 0.06])
    cfg = loop_config(sc, "pd", "sampled", "rk", 4)
    uset = load_uncertainty("practical")
    members = (sc,) + tuple(corners(sc, uset))
    tasks = [tuner.TuneTask("tuned", space, cfg, (sc,), DesignMargins(), 1, 0, 40, 20),
             tuner.TuneTask("robust", space, cfg, members, uset.margins, 1, 0, 40, 20, "worst", start_from="tuned"),
             tuner.TuneTask("again", space, cfg, (sc,), DesignMargins(), 1, 1, 40, 20, start_from="tuned")]
    want = tuner.tune_many(tasks, SerialExecutor())
    got = tuner.tune_many(tasks, get_executor(2))

    def key(res):
        return [(a.run, a.start, a.direct, list(a.gains), a.score, a.certificate.reason) for a in res.answers]

    assert [key(r) for r in got] == [key(r) for r in want]
    rob = want[1]
    assert len(rob.global_runs) == 1 and all(g.run == 0 for g in rob.global_runs)
    start = [a for a in rob.answers if a.start is not None]
    assert len(start) == 1 and start[0].start == "tuned" and start[0].run == 1 and start[0].name == "the tuned start"
    assert rob.agreement <= sum(1 for a in rob.answers if a.start is None)
    if start[0].inside:
        for member in members:
            _inside_margins(member, start[0].gains, 4, uset.margins)
    # a nominal set's start keeps its name through the finish's polish and per-sample stage
    assert [a.start for a in want[2].answers] == [None, "tuned"] and want[2].answers[1].run == 1


@pytest.mark.slow
def test_the_per_sample_stage_directly_from_the_tuned_winner_meets_the_ks_phase_from_there_and_competes():
    """A nominal set started from the ``tuned`` winner (``TuneTask.start_from``) also runs the per-sample stage
    directly from it (``RunJob.direct``, RK4 x32). On a 1 s PD loop at 0.3 m inside the practical margins,
    where the ``tuned`` set (another seed) ends uncertified at 52.9 mm, the two starts from its winner are
    two independent solvers on two discretisations: SLSQP on the KS aggregates of RK4 x4 and the SQP on the
    per-sample constraints of RK4 x32. Both end certified at one point: the same MAE to 1e-5 and the same
    gains to 1e-3. The direct answer is named for what it is, is not an independent run (not in the
    agreement), and plain ``simulate`` on RK4 x32 keeps it inside the margins with its reported MAE; the
    winner is one of the two starts, the lowest MAE of the set."""
    from ehss_sym.executor import SerialExecutor
    from tuning import tuner
    from tuning.uncertainty import load_uncertainty

    sc = Scenario(horizon=1.0, yd_amplitude=0.3)
    space = SearchSpace.build("pd", ("Kp", "Kd"), [2.0, 0.06])
    cfg = loop_config(sc, "pd", "sampled", "rk", 4)
    margins = load_uncertainty("practical").margins
    tasks = [tuner.TuneTask("tuned", space, cfg, (sc,), margins, 1, 0, 40, 20),
             tuner.TuneTask("again", space, cfg, (sc,), margins, 1, 1, 40, 20, start_from="tuned")]
    tuned, again = tuner.tune_many(tasks, SerialExecutor())
    assert tuned.best is not None and not tuned.best.certificate.converged
    ks, direct = again.answers[1:]
    assert (ks.start, ks.direct, ks.name, ks.substeps) == ("tuned", False, "the tuned start", None)
    assert (direct.start, direct.direct, direct.run, direct.substeps) == ("tuned", True, 1, 32)
    assert direct.name == "the tuned start's per-sample stage"
    assert ks.certificate.converged and direct.certificate.converged
    assert abs(direct.mae_mm - ks.mae_mm) <= 1e-5 * ks.mae_mm
    assert np.allclose(direct.gains, ks.gains, rtol=1e-3)
    assert direct.mae_mm < 0.75 * tuned.best.mae_mm
    r = _inside_margins(sc, direct.gains, 32, margins)
    assert abs(r.metrics.mae_mm - direct.mae_mm) <= 1e-9 * direct.mae_mm
    assert again.agreement <= 1  # both starts lie within 0.5 % of the winner: neither is counted
    assert again.best in (ks, direct) and again.best.score == min(a.score for a in again.answers)
    assert again.best.check["passed"]


def test_a_wider_set_of_differentiated_gains_changes_no_value_or_free_derivative():
    """``DesignProblem.sens_gains``: with b0 differentiated too (the kernel ADRC ``tuned`` shares with ``tuned_b0``),
    J, c, the per-sample constraints and their derivatives in the seven free gains equal those of the kernel
    without b0's column bit for bit; and central differences of J in b0 (values only) give the extra column
    the wide kernel carries. ``TuneTask.problem`` widens only nominal sets with more than 3 free gains."""
    from tuning import tuner

    sc = Scenario(horizon=0.2)
    cfg = loop_config(sc, "adrc", "sampled", "rk", 2)
    paper = gains_vector(default_gains("adrc"))
    free = GAIN_NAMES["adrc"][1:]
    space = SearchSpace.build("adrc", free, paper)
    narrow = DesignProblem(space, cfg, (sc,), DesignMargins())
    wide = DesignProblem(space, cfg, (sc,), DesignMargins(), sens_gains=GAIN_NAMES["adrc"])
    assert narrow._spec(0, True) != wide._spec(0, True)
    gains = [1.0, 193.354, 12.6758, 11.5441, 20.1111, 0.339851, 288994.0, 2115.59]
    u = np.array(space.unit(gains))
    a, b = narrow.member_values(u), wide.member_values(u)
    for name in ("J", "dJ", "c", "dc", "qmax", "ks"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for x, y in zip(narrow.path_values(u), wide.path_values(u)):
        np.testing.assert_array_equal(x, y)
    both_at_once = wide.path_point(u)  # one run of the fold: member_values and path_values, the same bits
    for name in ("J", "dJ", "c", "dc", "qmax", "ks"):
        np.testing.assert_array_equal(getattr(both_at_once[0], name), getattr(a, name), err_msg=name)
    for x, y in zip(both_at_once[1:], wide.path_values(u)):
        np.testing.assert_array_equal(x, y)
    # the wide kernel's b0 column (column 0, d/d b0 in gain units) against central differences in b0
    both = SearchSpace.build("adrc", GAIN_NAMES["adrc"], paper)
    full = DesignProblem(both, cfg, (sc,), DesignMargins())
    assert full._spec(0, True) == wide._spec(0, True)
    w = np.array(both.unit(gains))
    d_b0 = full.member_values(w).dJ[0][0]
    h = 1e-6
    e = np.zeros(both.n)
    e[0] = h
    fd = (full.member_values(w + e, derivatives=False).J[0] - full.member_values(w - e, derivatives=False).J[0]) / (2 * h)
    assert d_b0 == pytest.approx(fd, rel=1e-5)
    task = tuner.TuneTask("tuned", space, cfg, (sc,), DesignMargins(), 1, 0, 10, 10)
    assert task.problem().sens_gains == GAIN_NAMES["adrc"]
    with_b0 = replace(task, label="tuned_b0", space=both)
    assert task.problem()._specs == with_b0.problem()._specs  # one kernel for both sets, built once
    assert [k for k, _ in tuner._build_items([task, with_b0])] == ["problem", "batch"]
    assert replace(task, members=(sc, sc)).problem().sens_gains is None
    pd = tuner.TuneTask("tuned", SearchSpace.build("pd", ("Kp", "Kd"), [2.0, 0.06]), loop_config(sc, "pd"), (sc,),
                        DesignMargins(), 1, 0, 10, 10)
    assert pd.problem().sens_gains is None
    with pytest.raises(ValueError, match="missing b0"):
        DesignProblem(both, cfg, (sc,), DesignMargins(), sens_gains=free)._spec(0, True)


@pytest.mark.parametrize("reasons, rounds", [
    (["iteration limit", "iteration limit", "converged"], 3),  # out of iterations, nothing to add: go on
    (["kkt residual above tolerance"], 1),  # stopped for another reason: that is the answer
    (["iteration limit"] * 20, 12),  # never more than MAX_ROUNDS
])
def test_the_exchange_goes_on_after_a_round_that_ran_out_of_iterations(monkeypatch, reasons, rounds):
    """Scenario exchange with stand-in solves: every member stays inside and the worst is active, so no
    member joins; a round that ended at its iteration limit is followed by another on the same active set
    from its point, until a round ends otherwise or MAX_ROUNDS are done."""
    from types import SimpleNamespace

    from tuning import tuner
    from tuning.globalsearch import GlobalRun
    from tuning.local import Certificate, LocalResult
    from tuning.problem import Values

    assert tuner.MAX_ROUNDS == 12
    starts, actives = [], []

    def solve(problem, u, active, max_iter, kind, call_iter):
        k = len(starts)
        starts.append(float(u[0]))
        actives.append(list(active))
        reason = reasons[k]
        cert = Certificate(reason == "converged", 1e-6 if reason == "converged" else 1e-2, KKT_TOL, -1.0, [],
                           "stand-in", max_iter, reason)
        v = Values(np.array([10.0, 12.0]), None, np.zeros((2, 1)), None, np.zeros((2, 1)), np.zeros((2, 1)))
        return LocalResult(np.array([u[0] + 1.0]), v, max_iter, 1, "", cert)

    def exact(cfg, members, gains, margins, compiled, executor):
        return [10.0, 12.0, 11.0], [True] * 3, ["ok"] * 3, SimpleNamespace(status=["ok"] * 3)

    monkeypatch.setattr(tuner, "local_solve", solve)
    monkeypatch.setattr(tuner, "exact_members", exact)
    problem = SimpleNamespace(space=SimpleNamespace(gains=lambda u: [float(u[0])]),
                              cfg=SimpleNamespace(controller="pd"), ks_gap=lambda values: 0.0)
    g = GlobalRun(0, 1, np.array([0.0]), 12.0, 1, 1, "stand-in")
    g.stress = [0, 1]
    a = tuner._refine(problem, g, (object(),) * 3, DesignMargins(), 150, "worst", True, None, lambda m: None, "x")
    assert len(starts) == rounds and starts == [float(k) for k in range(rounds)]  # each from the last point
    assert actives == [[0, 1]] * rounds
    assert a.iterations == 150 * rounds and a.certificate.reason == reasons[rounds - 1]
    assert a.certificate.converged == (reasons[rounds - 1] == "converged") and a.worst_mae_mm == 12.0
