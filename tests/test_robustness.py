"""``python -m tuning.robustness``: reproducibility, counts against direct simulations, bad input.

The truth for the counts is ``ehss_sym.simulation.simulate`` (rk, the same substeps) on plants
re-drawn here with numpy's generator; status, MAE and the margins are judged from the simulated
arrays in this file, not by the package's own bookkeeping.
"""
from __future__ import annotations

import csv
import json
import os

import numpy as np
import pytest

from ehss_sym.simulation import simulate
from tuning import robustness

HORIZON = 0.3
SUBSTEPS = 8
SEED = 3
N = 6
# A set whose margins split the runs: with these gains at T = 0.3 s, `pd b` keeps a pressure margin of
# 0.046..0.069 and a stroke margin of 149..161 mm (measured), so 0.05 and 150 mm cut through both.
SET_TOML = """name = "split"
[ranges]
m = [6.0, 8.0]
Ps = [1.9e6, 2.1e6]
fb_amplitude = [0.0, 0.1]
[margins]
pressure_margin = 0.05
stroke_margin = 150.0
"""
RANGES = {"m": (6.0, 8.0), "Ps": (1.9e6, 2.1e6), "fb_amplitude": (0.0, 0.1)}
PRESSURE_MARGIN, STROKE_MARGIN_MM = 0.05, 150.0
# The same plants with only a current limit: `pd b` peaks at 10.72..10.96 A over them (measured).
CURRENT_TOML = SET_TOML.split("[margins]")[0] + "[margins]\ncurrent_limit = 10.8\n"
CURRENT_LIMIT = 10.8
GAIN_SETS = [
    {"controller": "pd", "label": "a", "gains": {"Kp": 10.0, "Kd": 0.5}},        # every margin held
    {"controller": "pd", "label": "b", "gains": {"Kp": 20.0, "Kd": 2.0}},        # split by the margins
    {"controller": "pd", "label": "tuned", "gains": {"Kp": 47.72335405343945, "Kd": 14.721888087817316}},
    {"controller": "adrc", "label": "paper", "gains": {"b0": 1.0, "k1": 1e6, "k2": 2000.0, "beta1": 300.0,
                                                      "beta2": 3e4, "beta3": 1e6, "Kp": 2500.0, "Kd": 100.0}},
]


@pytest.fixture()
def inputs(tmp_path):
    gains = tmp_path / "gains.json"
    gains.write_text(json.dumps({"settings": {"scenario": "paper", "mode": "sampled", "substeps": SUBSTEPS},
                                 "gain_sets": GAIN_SETS}))
    uset = tmp_path / "split.toml"
    uset.write_text(SET_TOML)
    return str(gains), str(uset)


def run(out, gains, uset, *extra):
    os.makedirs(out, exist_ok=True)
    argv = ["--gains", gains, "--robust", uset, "--samples", str(N), "--seed", str(SEED), "--horizon",
            str(HORIZON), "--out", str(out), "--quiet", *map(str, extra)]
    return robustness.main(argv)


def drawn_rows():
    """The plants' (m, Ps, fb_amplitude), re-drawn with numpy's documented generator."""
    lo = np.array([v[0] for v in RANGES.values()])
    hi = np.array([v[1] for v in RANGES.values()])
    return lo + (hi - lo) * np.random.default_rng(SEED).random((N, len(RANGES)))


def simulations(controller, gains, substeps=SUBSTEPS):
    """Direct ``simulate`` runs (rk, the same substeps) on the drawn plants."""
    from ehss_sym.scenario import preset, with_overrides

    return [simulate(with_overrides(preset("paper"), {"m": m, "Ps": Ps, "fb_amplitude": fb}), controller, gains,
                     integrator="rk", substeps=substeps, horizon=HORIZON) for m, Ps, fb in drawn_rows()]


def truth(controller, gains, pressure_margin=PRESSURE_MARGIN, stroke_margin_mm=STROKE_MARGIN_MM,
          current_limit=None):
    """(status, MAE, ok, max |i|) per drawn plant, the margins judged from the simulated arrays."""
    out = []
    for (m, Ps, fb), r in zip(drawn_rows(), simulations(controller, gains)):
        Pr = 0.5e5                                       # Table I
        span = Ps - Pr
        p_lo, p_hi = Pr + pressure_margin * span, Ps - pressure_margin * span
        stroke = 1.15e-4 / 1.77e-4                       # V0/A1, Table I
        i_max = float(np.abs(r.current).max())
        held = (r.P1.min() >= p_lo and r.P1.max() <= p_hi and r.P2.min() >= p_lo and r.P2.max() <= p_hi
                and np.abs(r.y).max() <= stroke - 1e-3 * stroke_margin_mm
                and (current_limit is None or i_max <= current_limit))
        out.append((r.status, r.metrics.mae_mm, bool(r.status == "ok" and held), i_max))
    return out


@pytest.mark.parametrize("margins", ["pressure_stroke", "current"])
def test_counts_match_direct_simulations(tmp_path, inputs, margins):
    gains, uset = inputs
    kw = {}
    if margins == "current":
        uset = str(tmp_path / "current.toml")
        open(uset, "w").write(CURRENT_TOML)
        kw = dict(pressure_margin=0.0, stroke_margin_mm=0.0, current_limit=CURRENT_LIMIT)
    assert run(tmp_path / "out", gains, uset, "--workers", 1) == 0
    report = json.loads((tmp_path / "out" / "robustness.json").read_text())
    with open(tmp_path / "out" / "robustness_runs.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    seen_ok = set()
    for s, e in zip(GAIN_SETS, report["gain_sets"]):
        assert (e["controller"], e["label"], e["samples"]) == (s["controller"], s["label"], N)
        want = truth(s["controller"], s["gains"], **kw)
        mine = [r for r in rows if (r["controller"], r["label"]) == (s["controller"], s["label"])]
        assert [r["status"] for r in mine] == [w[0] for w in want]
        assert [r["ok"] == "1" for r in mine] == [w[2] for w in want], s["label"]
        for r, w in zip(mine, want):
            # same RK4 discretisation: the batch kernel and simulate agree to rounding
            assert float(r["mae_mm"]) == pytest.approx(w[1], rel=1e-9)
            assert float(r["i_absmax_a"]) == pytest.approx(w[3], rel=1e-9)
        assert e["ok"] == sum(w[2] for w in want)
        assert e["fraction_ok"] == sum(w[2] for w in want) / N
        for st in ("ok", "left_domain", "invalid", "diverged"):
            assert e["counts"][st] == sum(w[0] == st for w in want)
        finished = [w[1] for w in want if w[0] in ("ok", "left_domain")]
        if finished:
            assert e["mae_mm_max"] == pytest.approx(max(finished), rel=1e-9)
            assert e["mae_mm_p50"] == pytest.approx(float(np.median(finished)), rel=1e-9)
        seen_ok.add(e["fraction_ok"])
    # the test can fail: the sets span all-ok, split, none-ok; the split one is strictly inside (0, 1)
    by_label = {e["label"]: e for e in report["gain_sets"]}
    assert by_label["a"]["fraction_ok"] == 1.0
    assert 0.0 < by_label["b"]["fraction_ok"] < 1.0 and by_label["b"]["margins_violated"] > 0
    assert by_label["tuned"]["fraction_ok"] == 0.0 and by_label["paper"]["counts"]["invalid"] == N
    if margins == "current":
        i_max = [float(r["i_absmax_a"]) for r in rows if r["label"] == "b"]
        assert min(i_max) < CURRENT_LIMIT < max(i_max)


def test_a_set_tuned_on_a_finer_loop_is_run_on_it(tmp_path, inputs):
    """A gain set carrying ``substeps`` 32 (tuning.optimize's per-sample answers) is run with 32 RK4 steps per
    sample, the others with the file's 8: its MAEs are direct ``simulate`` runs with 32, not with 8."""
    gains, uset = inputs
    fine = {"controller": "pd", "label": "fine", "gains": dict(GAIN_SETS[2]["gains"]), "substeps": 32}
    path = tmp_path / "fine.json"
    path.write_text(json.dumps({"settings": {"scenario": "paper", "mode": "sampled", "substeps": SUBSTEPS},
                                "gain_sets": GAIN_SETS[:2] + [fine]}))
    assert run(tmp_path / "out", str(path), uset, "--workers", 1) == 0
    report = json.loads((tmp_path / "out" / "robustness.json").read_text())
    assert [e["substeps"] for e in report["gain_sets"]] == [SUBSTEPS, SUBSTEPS, 32]
    with open(tmp_path / "out" / "robustness_runs.csv", newline="") as fh:
        mine = [float(r["mae_mm"]) for r in csv.DictReader(fh) if r["label"] == "fine"]
    x32 = [r.metrics.mae_mm for r in simulations("pd", fine["gains"], 32)]
    x8 = [r.metrics.mae_mm for r in simulations("pd", fine["gains"], SUBSTEPS)]
    np.testing.assert_allclose(mine, x32, rtol=1e-10)
    assert max(abs(a / b - 1) for a, b in zip(mine, x8)) > 1e-8  # the two loops are told apart (1e-7 here)
    assert "pd fine with 32" in (tmp_path / "out" / "robustness.md").read_text()


def test_worst_sample_is_the_largest_mae_or_a_failure(tmp_path, inputs):
    gains, uset = inputs
    assert run(tmp_path / "out", gains, uset, "--workers", 1) == 0
    report = json.loads((tmp_path / "out" / "robustness.json").read_text())
    rows = drawn_rows()
    a = report["gain_sets"][0]                          # all ok: the largest MAE
    maes = [w[1] for w in truth("pd", GAIN_SETS[0]["gains"])]
    assert a["worst"]["sample"] == int(np.argmax(maes))
    assert a["worst"]["values"] == dict(zip(RANGES, rows[a["worst"]["sample"]]))
    assert report["gain_sets"][3]["worst"]["status"] == "invalid"


def test_same_seed_same_bytes_any_workers(tmp_path, inputs):
    gains, uset = inputs
    extra = ("--samples", 2 * robustness.CHUNK + 3, "--horizon", 0.1)   # several chunks
    out1, out2, out3 = tmp_path / "w1", tmp_path / "w2", tmp_path / "s4"
    os.makedirs(out1), os.makedirs(out2), os.makedirs(out3)
    base = ["--gains", gains, "--robust", uset, "--seed", "5", "--quiet"]
    assert robustness.main(base + ["--out", str(out1), "--workers", "1"] + list(map(str, extra))) == 0
    assert robustness.main(base + ["--out", str(out2), "--workers", "2"] + list(map(str, extra))) == 0
    for name in ("robustness.json", "robustness.md", "robustness_runs.csv"):
        assert (out1 / name).read_bytes() == (out2 / name).read_bytes(), name
    assert (out1 / "figures" / "robustness.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    other = ["--gains", gains, "--robust", uset, "--seed", "4", "--quiet", "--out", str(out3), "--workers", "1"]
    assert robustness.main(other + list(map(str, extra))) == 0
    assert (out3 / "robustness.json").read_bytes() != (out1 / "robustness.json").read_bytes()


def test_default_set_is_practical(tmp_path, inputs):
    gains, _ = inputs
    out = tmp_path / "out"
    os.makedirs(out)
    assert robustness.main(["--gains", gains, "--samples", "2", "--horizon", "0.05", "--out", str(out), "--quiet",
                            "--workers", "1"]) == 0
    report = json.loads((out / "robustness.json").read_text())
    assert report["uncertainty"]["name"] == "practical"
    assert report["uncertainty"]["margins"]["stroke_margin_mm"] == 5.0
    md = (out / "robustness.md").read_text()
    assert "practical" in md and "| pd | a |" in md


BAD_SETS = {
    "unknown_field": ("[ranges]\nmass = [6, 8]\n", ["'mass'", "allowed"]),
    "reversed": ("[ranges]\nm = [8, 6]\n", ["'m'", "reversed"]),
    "empty": ("[ranges]\nm = [7, 7]\n", ["'m'", "empty"]),
    "nonphysical": ("[ranges]\nPs = [1e4, 2e6]\n", ["'Ps'", "Pr"]),
    "malformed": ("[ranges\n", ["not valid TOML"]),
    "pressure_margin": ("[ranges]\nm = [6, 8]\n[margins]\npressure_margin = 0.5\n", ["pressure margin"]),
    "stroke_margin": ("[ranges]\nm = [6, 8]\n[margins]\nstroke_margin = -5\n", ["stroke margin"]),
    "current_limit": ("[ranges]\nm = [6, 8]\n[margins]\ncurrent_limit = -1\n", ["current limit"]),
}


@pytest.mark.parametrize("case", sorted(BAD_SETS))
def test_bad_uncertainty_files_exit_2_nothing_written(tmp_path, capsys, inputs, case):
    gains, _ = inputs
    text, fragments = BAD_SETS[case]
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    out = tmp_path / "out"
    os.makedirs(out)
    code = robustness.main(["--gains", gains, "--robust", str(bad), "--samples", "2", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("robustness: error: "), err
    for f in fragments:
        assert f in err, err
    assert os.listdir(out) == []


@pytest.mark.parametrize("argv, fragment", [
    (["--robust", "nope"], "allowed: practical"),
    (["--robust", "missing.toml"], "not found"),
    (["--set", "mass=3"], "'mass'"),
    (["--set", "m=nan"], "finite"),
    (["--set", "Ps=1e4"], "'Ps'"),
    (["--samples", "0"], "--samples"),
    (["--seed", "-1"], "--seed"),
    (["--horizon", "0.0015"], "whole number"),
    (["--horizon", "1e9"], "samples"),  # 1e12 samples: refused before any allocation
    (["--substeps", "100000000"], "--substeps"),
    (["--samples", "1000000000000"], "--samples"),
    (["--scenario", "nope"], "'nope'"),
    (["--workers", "0"], "--workers"),
])
def test_bad_options_exit_2_nothing_written(tmp_path, capsys, inputs, argv, fragment):
    gains, _ = inputs
    out = tmp_path / "out"
    os.makedirs(out)
    code = robustness.main(["--gains", gains, "--out", str(out), "--samples", "2"] + argv)
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and fragment in err, err
    assert os.listdir(out) == []


@pytest.mark.parametrize("content, fragment", [
    (None, "not found"),
    ("{not json", "not valid JSON"),
    ('{"gain_sets": []}', "gain_sets"),
    ('{"gain_sets": [{"controller": "pid", "label": "x", "gains": {}}]}', "'pid'"),
    ('{"gain_sets": [{"controller": "pd", "label": "x", "gains": {"Kq": 1}}]}', "'Kq'"),
    ('{"gain_sets": [{"controller": "pd", "label": "x", "gains": {"Kp": -1}}]}', "'Kp'"),
    ('{"gain_sets": [{"controller": "pd", "label": "x", "gains": {"Kp": 1}, "substeps": 0}]}', "substeps"),
])
def test_bad_gains_file_exit_2(tmp_path, capsys, content, fragment):
    path = tmp_path / "g.json"
    if content is not None:
        path.write_text(content)
    out = tmp_path / "out"
    os.makedirs(out)
    code = robustness.main(["--gains", str(path), "--out", str(out), "--samples", "2"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and fragment in err, err
    assert os.listdir(out) == []


def test_shared_kernel_and_per_member_paths_agree():
    """The param_input kernel over all members (compiled) and batch_metrics per member (VM) agree."""
    from ehss_sym.scenario import preset
    from tuning.uncertainty import UncertaintySet, sample

    sc = preset("paper").with_horizon(0.2)
    u = UncertaintySet("r", tuple((k, lo, hi) for k, (lo, hi) in RANGES.items()))
    assert robustness.plant_input_ok(sc, u)
    assert not robustness.plant_input_ok(sc, UncertaintySet("ref", (("yd_amplitude", 0.5, 0.7),)))
    assert not robustness.plant_input_ok(sc, UncertaintySet("y0", (("m", 6.0, 8.0), ("y0", 0.0, 0.01))))
    members = sample(sc, u, 4, 1)
    G = np.array([[10.0, 0.5], [47.72335405343945, 14.721888087817316]])
    shared = robustness.evaluate_members("pd", G, members, "sampled", SUBSTEPS, scenario=sc)
    alone = robustness.evaluate_members("pd", G, members, "sampled", SUBSTEPS)
    for rs, ra in zip(shared, alone):
        for a, b in zip(rs, ra):
            assert a[0] == b[0] and a[2] == b[2]                      # status, n_valid
            np.testing.assert_allclose([a[1], a[4], a[5], a[6]], [b[1], b[4], b[5], b[6]], rtol=1e-12)


def test_reference_ranges_take_the_per_member_path(tmp_path, inputs):
    """A set over the reference amplitude (not a kernel input) runs member by member; still = simulate."""
    gains, _ = inputs
    uset = tmp_path / "ref.toml"
    uset.write_text("[ranges]\nyd_amplitude = [0.3, 0.7]\n")
    out = tmp_path / "out"
    os.makedirs(out)
    assert robustness.main(["--gains", gains, "--robust", str(uset), "--samples", "3", "--seed", "2", "--horizon",
                            "0.2", "--out", str(out), "--quiet", "--workers", "1"]) == 0
    with open(out / "robustness_runs.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["label"] == "b"]
    amps = 0.3 + (0.7 - 0.3) * np.random.default_rng(2).random((3, 1))[:, 0]
    from ehss_sym.scenario import preset, with_overrides

    for r, a in zip(rows, amps):
        assert float(r["yd_amplitude"]) == a
        sim = simulate(with_overrides(preset("paper"), {"yd_amplitude": a}), "pd", GAIN_SETS[1]["gains"],
                       integrator="rk", substeps=SUBSTEPS, horizon=0.2)
        assert r["status"] == sim.status
        assert float(r["mae_mm"]) == pytest.approx(sim.metrics.mae_mm, rel=1e-9)


def test_verify_runs_give_the_same_bytes_though_each_uses_its_own_temporary_gains_file():
    """tuning.verify hands its gain sets to the Monte Carlo through a fresh temporary file; the report names
    the gains, not that file's random path, so two runs write identical robustness files."""
    from tuning import verify

    report = {"settings": {"scenario": "paper", "mode": "sampled", "substeps": SUBSTEPS}, "gain_sets": GAIN_SETS[:2]}
    first, files1 = verify.run_robustness(report, quick=True, quiet=True)
    second, files2 = verify.run_robustness(report, quick=True, quiet=True)
    assert "/tmp" not in first["settings"]["gains_file"] and "ehss_verify_mc" not in files1["robustness.md"].decode()
    for name in ("robustness.json", "robustness.md", "robustness_runs.csv"):
        assert files1[name] == files2[name], name


MOVE_TOML = """preset = "paper"
horizon = {horizon}
reference = {{ kind = "point-to-point", distance = {d}, duration = {T}, time = 0.5 }}
"""


def test_other_references_match_direct_simulations_of_the_moves(tmp_path):
    """Each move row against ``simulate`` on a scenario written here as a TOML file (the moves of
    ``robustness.MOVES``, 1.5 s: every move ends and holds), judged from the simulated arrays; and the
    sine row at 0.6 m. Stroke margin 100 mm, pressure margin 0.05: the rows mix ok and failures."""
    import dataclasses

    from ehss_sym.margins import DesignMargins
    from ehss_sym.scenario import load_scenario, preset

    horizon = 1.5
    base = dataclasses.replace(preset("paper"), horizon=horizon)
    rows = robustness.reference_checks(base, GAIN_SETS, DesignMargins(0.05, 100.0), substeps=SUBSTEPS)
    assert len(rows) == len(GAIN_SETS) * (len(robustness.MOVES) + 1)
    truths = []
    for d, T in robustness.MOVES:
        path = tmp_path / f"move_{d}_{T}.toml"
        path.write_text(MOVE_TOML.format(horizon=horizon, d=d, T=T))
        truths.append((f"move {d:+g} m in {T:g} s, hold", load_scenario(str(path))))
    truths.append(("sine 0.6 m", dataclasses.replace(base, yd_amplitude=0.6)))
    Pr, Ps = 0.5e5, 2e6                                   # Table I
    lo, hi = Pr + 0.05 * (Ps - Pr), Ps - 0.05 * (Ps - Pr)
    stroke = 1.15e-4 / 1.77e-4 - 0.1
    for name, sc in truths:
        for s in GAIN_SETS:
            r = simulate(sc, s["controller"], s["gains"], integrator="rk", substeps=SUBSTEPS)
            held = (min(r.P1.min(), r.P2.min()) >= lo and max(r.P1.max(), r.P2.max()) <= hi
                    and np.abs(r.y).max() <= stroke)
            mine = [x for x in rows if (x["reference"], x["controller"], x["label"]) ==
                    (name, s["controller"], s["label"])]
            assert len(mine) == 1, (name, s["label"])
            assert mine[0]["status"] == r.status
            assert mine[0]["ok"] == bool(r.status == "ok" and held), (name, s["label"])
            assert mine[0]["mae_mm"] == pytest.approx(r.metrics.mae_mm, rel=1e-9)
    assert any(x["ok"] for x in rows) and not all(x["ok"] for x in rows)
