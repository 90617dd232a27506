"""Tuning command: improvement, reproducibility, infeasible starts, re-simulation, bad input.

The truths used: the exact MAE of a plain simulation (``ehss_sym.simulate``), the stroke bound by
numerical quadrature, and the files on disk.
"""
from __future__ import annotations

import json
import math
import os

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
from tuning.objective import TuningProblem
from tuning.search import Start, multistart

SHORT = ["--horizon", "0.5", "--starts", "2", "--max-iter", "15", "--no-compile", "--quiet"]
FILES = ("tuned_gains.json", "tuned_gains.csv", "tuned_gains.md", "tuned_gains.tex")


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
    exact = simulate(Scenario(horizon=0.5), "pd", tuned["gains"], integrator=settings["integrator"],
                     substeps=settings["substeps"])
    assert exact.status == "ok"
    assert exact.metrics.mae_mm == pytest.approx(tuned["mae_mm"], rel=1e-12)
    assert exact.metrics.mae_mm < 0.7 * simulate(Scenario(horizon=0.5), "pd", integrator="rk").metrics.mae_mm
    assert tuned["mae_mm"] < paper["mae_mm"]
    assert tuned["check"]["passed"] and tuned["check"]["rel_diff"] <= 1e-4


def test_same_seed_gives_identical_gains_and_tables(pd_run, tmp_path):
    """A second run with the same inputs and seed writes byte-identical tables and the same gains."""
    first, report = pd_run
    assert optimize.main(["--controller", "pd", "--out", str(tmp_path)] + SHORT) == 0
    for name in ("tuned_gains.csv", "tuned_gains.md", "tuned_gains.tex"):
        assert (tmp_path / name).read_text() == (first / name).read_text(), name
    again = json.loads((tmp_path / "tuned_gains.json").read_text())
    assert [s["gains"] for s in again["gain_sets"]] == [s["gains"] for s in report["gain_sets"]]


def test_report_has_the_required_fields(pd_run):
    """tuned_gains.json carries every field the issue lists, for paper and tuned sets."""
    out, report = pd_run
    for name in FILES:
        assert (out / name).is_file()
    for s in report["gain_sets"]:
        for key in ("controller", "label", "gains", "mae_mm", "steady_mae_mm", "lag_ms", "status",
                    "spectral_radius"):
            assert key in s
        assert set(s["gains"]) == set(GAIN_NAMES[s["controller"]])
    tuned = _set(report, "pd", "tuned")
    for key in ("start", "solver_status", "iterations"):
        assert key in tuned
    for key in ("scenario", "mode", "integrator", "horizon_s", "starts", "seed"):
        assert key in report["settings"]
    assert "versions" in report and "wall_time_s" in report
    assert len(report["starts"]["pd"]) == 2


def test_resimulating_the_tables_gains_with_the_command_reproduces_the_mae(pd_run, tmp_path, capsys):
    """``python -m ehss_sym.simulate --gains ...`` with the table's gains gives the table's MAE."""
    _, report = pd_run
    tuned = _set(report, "pd", "tuned")
    gains = ",".join(f"{k}={v!r}" for k, v in tuned["gains"].items())
    path = tmp_path / "r.json"
    assert sim_cli.main(["--controller", "pd", "--gains", gains, "--horizon", "0.5", "--json", str(path),
                         "--integrator", report["settings"]["integrator"],
                         "--substeps", str(report["settings"]["substeps"]), "--quiet"]) == 0
    assert json.loads(path.read_text())["mae_mm"] == pytest.approx(tuned["mae_mm"], rel=1e-9)


def test_a_start_that_leaves_the_domain_does_not_crash_and_is_not_the_answer():
    """Table II ends 'invalid' at 0.162 s; from there the search must not crash nor return it."""
    sc = resolve_scenario("paper", 0.3)
    assert simulate(sc, "adrc").status == "invalid"
    cfg = loop_config(sc, "adrc", "sampled", "rk", 4, 1e-8, 1e-10)
    paper = gains_vector(default_gains("adrc"))
    free = tuple(n for n in GAIN_NAMES["adrc"] if n != "b0")
    problem = TuningProblem(sc, cfg, free, tuple(paper), compiled=False)
    feasible_start = Start("w_o=100 w_c=2", [1.0, 1e6, 2000.0, 300.0, 3e4, 1e6, 4.0, 4.0])
    result = multistart(problem, [Start("paper", paper), feasible_start], 10, log=lambda m: None)
    rec_paper = result.records[0]
    assert rec_paper.start_status == "invalid"
    if not rec_paper.feasible:
        assert result.best is not rec_paper
    if result.best is not None:
        assert simulate(sc, "adrc", dict(zip(GAIN_NAMES["adrc"], result.best.gains))).status == "ok"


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

    monkeypatch.setattr(optimize, "multistart", interrupted)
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
    sc = Scenario(horizon=0.5)
    bound = 1e3 * stroke_bound_samples(sc)
    assert _set(report, "pd", "tuned")["mae_mm"] >= bound
    assert not any("below the stroke bound" in f for f in report["flags"])
    assert np.isfinite(report["stroke_bound_mm"])
