"""``python -m tuning.seeds``: the seeds' winners compared per gain set, and its command line."""
from __future__ import annotations

import json

import pytest

from tuning import optimize, seeds

SHORT = ["--controller", "pd", "--horizon", "1", "--runs", "2", "--evals", "150", "--max-iter", "150",
         "--sets", "tuned", "--quiet"]


def _report(sets):
    """A stand-in ``tuning.optimize`` report: (controller, label, mae, worst, converged) per searched set;
    mae None: the search reported no winner."""
    gain_sets, searches = [], {}
    for ctrl, label, mae, worst, conv in sets:
        searches[f"{ctrl}/{label}"] = {}
        if mae is None:
            continue
        s = {"controller": ctrl, "label": label, "mae_mm": mae, "gains": {"Kp": 1.0},
             "certificate": {"converged": conv}, "agreement": {"runs": 3, "within_0.5%": 2},
             "termination": "converged" if conv else "iteration limit"}
        if worst is not None:
            s["worst_mae_mm"] = worst
        gain_sets.append(s)
    return {"gain_sets": [{"controller": "pd", "label": "paper", "mae_mm": 491.7}] + gain_sets,
            "searches": searches}


def test_compare_counts_the_seeds_within_half_a_percent_of_the_best_one():
    # hand-computed: best 100.0 (seed 0); 100.49 is within 0.5 %, 100.51 is not; seed 3 has no winner.
    # The robust set is judged by its worst-case MAE (60, 60.2, 60.1 -> all within 0.5 % of 60), not by
    # its nominal MAE, which differs by 20 % between the seeds.
    values = {0: (100.0, True, 50.0), 1: (100.49, False, 60.0), 2: (100.51, True, 55.0), 3: (None, False, 52.0)}
    worst = {0: 60.0, 1: 60.2, 2: 60.1, 3: 60.0}
    per_seed = [(s, seeds.winners(_report([("adrc", "tuned", v, None, c), ("adrc", "robust", m, worst[s], True)]), s))
                for s, (v, c, m) in values.items()]
    tuned, robust = seeds.compare(per_seed)
    assert (tuned["label"], tuned["best_mm"], tuned["best_seed"]) == ("tuned", 100.0, 0)
    assert (tuned["seeds_within_0.5%"], tuned["of"], tuned["certified"], tuned["agree"]) == (2, 4, 2, False)
    assert [w["value_mm"] for w in tuned["seeds"]] == [100.0, 100.49, 100.51, None]
    assert tuned["seeds"][3]["termination"] == "no winner"
    assert "2 of 4" in tuned["verdict"] and "100.0000 .. 100.5100" in tuned["verdict"]
    assert "1 seed(s) without a winner" in tuned["verdict"]
    assert robust["value"] == "worst-case MAE over the set" and robust["best_mm"] == 60.0
    assert (robust["seeds_within_0.5%"], robust["agree"], robust["certified"]) == (4, True, 4)
    assert robust["verdict"].startswith("the same value on every seed (4 of 4")
    md = seeds.markdown({"seeds": [0, 1, 2, 3], "command_per_seed": "x", "sets": [tuned, robust]})
    assert "| adrc | tuned | 100.0000 c (2/3) | 100.4900 (2/3) | 100.5100 c (2/3) | n/a | 2/4 | 2/4 |" in md


def test_a_set_without_a_winner_on_every_seed_is_said_so_with_its_own_flags():
    report = _report([("pd", "tuned", None, None, False)])
    report["flags"] = ["pd: tuned: no answer was inside the margins and trusted", "pd: tuned_x: other",
                       "adrc: tuned: not this one"]
    per_seed = [(s, seeds.winners(report, s)) for s in (0, 1)]
    (row,) = seeds.compare(per_seed)
    assert row["best_mm"] is None and row["seeds_within_0.5%"] == 0 and not row["agree"]
    assert row["verdict"] == "no seed found a gain set inside the margins"
    assert row["seeds"][1]["flags"] == ["pd: tuned: no answer was inside the margins and trusted"]


@pytest.mark.parametrize("argv, words", [
    (["--seeds", "1"], ["--seeds", "at least two"]),
    (["--seeds", "1,1"], ["--seeds", "twice"]),
    (["--seeds", "1,x"], ["--seeds", "'x'", "integer"]),
    (["--seeds", "1,4294967296"], ["--seeds", "outside"]),
    (["--seed", "3"], ["--seed", "--seeds"]),
    (["--json", "-"], ["--json"]),
    (["--controller", "pid"], ["--controller", "invalid choice"]),
])
def test_bad_input_is_one_line_exit_2_and_nothing_written(tmp_path, capsys, argv, words):
    assert seeds.main(argv + ["--out", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and all(w in err[0] for w in words), err
    assert list(tmp_path.iterdir()) == []


def test_each_seed_is_the_optimize_run_with_that_seed(tmp_path):
    """The seeds' rows are the winners of separate ``tuning.optimize --seed S`` runs with the same options."""
    assert seeds.main(SHORT + ["--seeds", "0,1", "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["seeds.json", "seeds.md"]
    report = json.loads((tmp_path / "seeds.json").read_text())
    (row,) = report["sets"]
    assert (row["controller"], row["label"], report["seeds"]) == ("pd", "tuned", [0, 1])
    for k, seed in enumerate((0, 1)):
        out = tmp_path / f"direct{seed}"
        out.mkdir()
        assert optimize.main(SHORT + ["--seed", str(seed), "--out", str(out)]) == 0
        direct = json.loads((out / "tuned_gains.json").read_text())
        (tuned,) = [s for s in direct["gain_sets"] if s["label"] == "tuned"]
        w = row["seeds"][k]
        assert (w["seed"], w["value_mm"], w["gains"]) == (seed, tuned["mae_mm"], tuned["gains"])
        assert w["converged"] == tuned["certificate"]["converged"]
    values = [w["value_mm"] for w in row["seeds"]]
    near = sum(v <= min(values) * 1.005 for v in values)
    assert row["seeds_within_0.5%"] == near and row["best_mm"] == min(values)


def test_rejections_name_the_part_of_the_trust_check_that_failed():
    ok = {"passed": True, "failed": []}
    long_bad = {"passed": False, "failed": ["CVODES over 10 s: invalid"]}
    members_bad = {"passed": False, "failed": ["a member re-run on RK4 x8 leaves the margins",
                                               "worst member MAE on RK4 x8 off by 0.0003"]}
    search = {"answers": [
        {"run": 0, "inside_margins": False, "status": "left_domain", "check": None},
        {"run": 1, "inside_margins": True, "check": long_bad},
        {"run": 2, "inside_margins": True, "check": ok},
        {"run": 3, "inside_margins": True, "check": members_bad, "start": None},
        {"run": 4, "inside_margins": True, "check": None},  # never checked: a better answer was taken
        {"run": 5, "inside_margins": True, "check": long_bad, "start": "tuned"},
        {"run": 5, "inside_margins": True, "check": long_bad, "start": "tuned", "direct": True},
    ]}
    assert seeds.rejections(search) == [
        "run 1: outside the margins (left_domain)",
        "run 2: trust check failed (CVODES over 10 s: invalid)",
        "run 4: trust check failed (a member re-run on RK4 x8 leaves the margins; worst member MAE on RK4 x8 "
        "off by 0.0003)",
        "the tuned start: trust check failed (CVODES over 10 s: invalid)",
        "the tuned start's per-sample stage: trust check failed (CVODES over 10 s: invalid)"]
    report = _report([("adrc", "robust", None, None, False)])
    report["searches"]["adrc/robust"] = search
    (row,) = seeds.compare([(s, seeds.winners(report, s)) for s in (3, 4)])
    md = seeds.markdown({"seeds": [3, 4], "command_per_seed": "x", "sets": [row]})
    assert "  - seed 3, no winner: run 1: outside the margins (left_domain); run 2: trust check failed" in md


@pytest.mark.parametrize("failure, code", [(KeyboardInterrupt, 130), (ValueError("boom"), 1)])
def test_an_interrupted_or_failed_second_seed_leaves_the_previous_files(tmp_path, monkeypatch, failure, code):
    """The seeds' files are written once, after the last seed: an interrupt (exit 130) or a failure (exit 1)
    in a later seed keeps the earlier ones byte for byte, and nothing else appears."""
    for name in seeds.FILES:
        (tmp_path / name).write_text(f"previous {name}\n")
    calls = []

    def run(args, prep, log):
        calls.append(args.seed)
        if len(calls) == 2:
            raise failure
        return {"gain_sets": [], "searches": {}, "settings": {}, "flags": []}

    monkeypatch.setattr(seeds, "run", run)
    assert seeds.main(SHORT + ["--seeds", "5,6,7", "--out", str(tmp_path)]) == code
    assert calls == [5, 6]
    for name in seeds.FILES:
        assert (tmp_path / name).read_text() == f"previous {name}\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(seeds.FILES)
