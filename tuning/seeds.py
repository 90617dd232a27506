"""``python -m tuning.seeds``: does the tuner's answer depend on its seed?

``tuning.optimize`` counts, per gain set, how many of its independent global runs end within 0.5 % of the
winner (``agreement``). Those runs share the user's seed. This command repeats the whole default run
(every option of ``tuning.optimize`` is accepted and means the same) once per seed of ``--seeds`` and
compares the winners of the seeds, per gain set:

- the value of each seed's winner (the MAE [mm]; for a ``robust`` set its worst-case MAE over the
  uncertainty set, the value it minimises), whether it is certified ``converged``, and its own runs'
  agreement;
- how many seeds reach the best seed's value within ``tuning.tuner.AGREE_RTOL`` (0.5 %), and the range.

A set whose seeds agree has a result; one whose seeds do not has a number that depends on the draw, and
the verdict says so. Writes ``seeds.json`` and ``seeds.md`` to ``--out`` as one set (nothing else).

Exit status: 0 done; 2 bad input (one line, nothing written); 1 internal failure; 130 interrupted.
"""
from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass

from ehss_sym.cli import SEED_MAX, debug_enabled
from ehss_sym.errors import InputError
from ehss_sym.io import check_output_set, json_text, run_guarded, write_output_set
from ehss_sym.progress import PrintLog

from .optimize import build_parser as optimize_parser, prepare, run
from .tuner import AGREE_RTOL, answer_name

PROG = "seeds"
DEFAULT_SEEDS = "0,1,2,3"
FILES = ("seeds.json", "seeds.md")


def parse_seeds(text: str) -> tuple[int, ...]:
    """``--seeds``: at least two distinct integers 0 .. SEED_MAX, comma-separated."""
    parts = [s.strip() for s in str(text).split(",") if s.strip()]
    seeds = []
    for s in parts:
        try:
            v = int(s)
        except ValueError:
            raise InputError(f"--seeds: {s!r} is not an integer (allowed: integers 0 .. {SEED_MAX}, "
                             f"comma-separated)") from None
        if not 0 <= v <= SEED_MAX:
            raise InputError(f"--seeds: {v} is outside 0 .. {SEED_MAX}")
        if v in seeds:
            raise InputError(f"--seeds: {v} given twice")
        seeds.append(v)
    if len(seeds) < 2:
        raise InputError(f"--seeds: give at least two seeds to compare (got {text!r})")
    return tuple(seeds)


@dataclass(frozen=True)
class SeedWinner:
    """One seed's winner of one gain set, as ``tuned_gains.json`` gives it."""

    seed: int
    value_mm: float | None
    """The value the set minimises: the MAE, or for a robust set the worst-case MAE over the set [mm]."""
    mae_mm: float | None
    converged: bool
    runs: int
    within: int
    """The seed's own runs within 0.5 % of its winner."""
    termination: str | None
    gains: dict
    flags: tuple[str, ...] = ()
    """The report's flags on this set (e.g. why an answer failed the trust check)."""
    why: tuple[str, ...] = ()
    """Without a winner: why each answer was not taken (``rejections``)."""
    found_by: str | None = None
    """Which answer won: ``run N`` (a global run), ``the tuned start`` or ``the tuned start's per-sample stage``
    (``tuning.tuner.answer_name``)."""

    @classmethod
    def missing(cls, seed: int, flags=(), why=()) -> "SeedWinner":
        """A seed whose search reported no winner (none inside the margins and trusted)."""
        return cls(seed, None, None, False, 0, 0, "no winner", {}, tuple(flags), tuple(why))

    def as_dict(self) -> dict:
        return {"seed": self.seed, "value_mm": self.value_mm, "mae_mm": self.mae_mm, "converged": self.converged,
                "runs_within_0.5%": f"{self.within}/{self.runs}", "termination": self.termination,
                "gains": self.gains, "flags": list(self.flags), "why_no_winner": list(self.why),
                "found_by": self.found_by}


def rejections(search: dict) -> list[str]:
    """Why each answer of one ``searches`` entry of a report was not a winner: outside the margins, or the
    parts of its trust check that failed (``failed``, as ``tuning.tuner.trust_check`` records them)."""
    out = []
    for a in search.get("answers", []):
        run = answer_name(a["run"], a.get("start"), bool(a.get("direct")))
        c = a.get("check")
        if not a.get("inside_margins"):
            out.append(f"{run}: outside the margins ({a.get('status')})")
            continue
        if c is None or c.get("passed"):
            continue
        parts = c.get("failed") or []
        out.append(f"{run}: trust check failed ({'; '.join(parts) or 'see flags'})")
    return out


def winners(report: dict, seed: int) -> dict[tuple[str, str], SeedWinner]:
    """Every tuned gain set of one ``tuning.optimize`` report (its ``searches``) by (controller, label): its
    winner, or a ``SeedWinner`` without a value when the search reported none."""
    sets = {(s["controller"], s["label"]): s for s in report["gain_sets"]}
    out = {}
    for key in report["searches"]:
        ctrl, label = key.split("/")
        s = sets.get((ctrl, label))
        flags = [f for f in report.get("flags", ()) if f.startswith(f"{ctrl}: {label}: ")]
        if s is None:
            out[(ctrl, label)] = SeedWinner.missing(seed, flags, rejections(report["searches"][key]))
            continue
        value = s.get("worst_mae_mm") if label == "robust" else s.get("mae_mm")
        agree = s.get("agreement") or {}
        out[(ctrl, label)] = SeedWinner(
            seed, value, s.get("mae_mm"), bool((s.get("certificate") or {}).get("converged")),
            int(agree.get("runs", 0)), int(agree.get("within_0.5%", 0)), s.get("termination"), s["gains"],
            tuple(flags), found_by=s.get("found_by"))
    return out


def compare(per_seed: list[tuple[int, dict[tuple[str, str], SeedWinner]]]) -> list[dict]:
    """Per gain set: the seeds' winners, the best value, how many seeds are within AGREE_RTOL of it (a seed
    with no winner is not), how many are certified, and a verdict."""
    keys = []
    for _, w in per_seed:
        keys += [k for k in w if k not in keys]
    rows = []
    for ctrl, label in keys:
        ws = [w.get((ctrl, label)) or SeedWinner.missing(seed) for seed, w in per_seed]
        known = [w for w in ws if w.value_mm is not None]
        best = min(known, key=lambda w: w.value_mm) if known else None
        near = [w for w in known if w.value_mm <= best.value_mm * (1 + AGREE_RTOL)] if best else []
        n = len(ws)
        if best is None:
            verdict = "no seed found a gain set inside the margins"
        elif len(near) == n:
            verdict = f"the same value on every seed ({n} of {n} within {100 * AGREE_RTOL:g} % of the best)"
        else:
            lo, hi = min(w.value_mm for w in known), max(w.value_mm for w in known)
            verdict = (f"depends on the seed: {len(near)} of {n} within {100 * AGREE_RTOL:g} % of the best "
                       f"(seed {best.seed}'s {best.value_mm:.4f} mm); the winners range {lo:.4f} .. {hi:.4f} mm"
                       + ("" if len(known) == n else f", {n - len(known)} seed(s) without a winner"))
        rows.append({"controller": ctrl, "label": label,
                     "value": "worst-case MAE over the set" if label == "robust" else "MAE",
                     "seeds": [w.as_dict() for w in ws], "best_mm": None if best is None else best.value_mm,
                     "best_seed": None if best is None else best.seed, "seeds_within_0.5%": len(near),
                     "of": n, "certified": sum(w.converged for w in ws), "agree": best is not None and len(near) == n,
                     "verdict": verdict})
    return rows


def markdown(report: dict) -> str:
    """``seeds.md``: one row per gain set, one column per seed."""
    seeds = report["seeds"]
    lines = [f"# Does the answer depend on the seed? (`tuning.optimize`, seeds {', '.join(map(str, seeds))})", "",
             f"Each seed is a whole `{report['command_per_seed']}` run. A cell is that seed's winner: the MAE "
             "[mm] (for `robust`, the worst-case MAE over the uncertainty set), `c` when certified converged, "
             "and how many of the seed's global runs agree with it (`tuned start` when the winner came from the "
             "local phase started at the `tuned` winner, `tuned start's per-sample stage` from the per-sample "
             "stage started there, not from a global run). A set has a result when every "
             f"seed reaches the best value within {100 * AGREE_RTOL:g} %.", "",
             "| controller | label | " + " | ".join(f"seed {s}" for s in seeds)
             + f" | seeds within {100 * AGREE_RTOL:g} % | certified |",
             "|---|---|" + "---|" * len(seeds) + "---|---|"]
    for r in report["sets"]:
        cells = []
        for w in r["seeds"]:
            v = w["value_mm"]
            by = w.get("found_by") or ""
            by = f", {by.removeprefix('the ')}" if by.startswith("the ") else ""
            cells.append("n/a" if v is None
                         else f"{v:.4f}{' c' if w['converged'] else ''} ({w['runs_within_0.5%']}{by})")
        lines.append(f"| {r['controller']} | {r['label']} | " + " | ".join(cells)
                     + f" | {r['seeds_within_0.5%']}/{r['of']} | {r['certified']}/{r['of']} |")
    lines += ["", "## Verdict", ""]
    for r in report["sets"]:
        lines.append(f"- `{r['controller']} {r['label']}`: {r['verdict']}.")
        lines += [f"  - seed {w['seed']}, no winner: {'; '.join(w['why_no_winner']) or 'no answer'}."
                  for w in r["seeds"] if w["value_mm"] is None]
    return "\n".join(lines) + "\n"


def _without_seeds(argv: list[str]) -> list[str]:
    """``argv`` without its ``--seeds`` option and value (the command line of one seed's run)."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == "--seeds":
            skip = True
        elif not a.startswith("--seeds="):
            out.append(a)
    return out


def build_parser():
    """``tuning.optimize``'s parser (the same options, checked the same way) with ``--seeds`` for ``--seed``."""
    p = optimize_parser()
    p.prog = PROG
    p.usage = "python -m tuning.seeds [--seeds S,S,...] [options of tuning.optimize]"
    p.description = ("Run tuning.optimize once per seed and say, per gain set, whether the seeds' winners agree; "
                     f"write {' and '.join(FILES)} to --out.")
    p.add_argument("--seeds", default=DEFAULT_SEEDS, metavar="S,S,...",
                   help=f"seeds to compare, at least two (default {DEFAULT_SEEDS})")
    p.set_defaults(seed=None)
    for action in p._actions:  # refused here (body): not shown
        if action.dest in ("seed", "json"):
            action.help = argparse.SUPPRESS
    return p


def main(argv: list[str] | None = None) -> int:
    args, status = build_parser().parse_or_status(argv)
    if args is None:
        return status
    log = PrintLog(None if args.quiet else "stdout")

    def body() -> None:
        if args.seed is not None:
            raise InputError("--seed: this command runs several seeds; give them with --seeds")
        if args.json is not None:
            raise InputError("--json: not an option of tuning.seeds (it writes seeds.json to --out)")
        seeds = parse_seeds(args.seeds)
        check_output_set(args.out, FILES, "--out")  # before the first seed's minutes of work
        prep = prepare(args)
        t0 = time.perf_counter()
        per_seed, reports = [], []
        for k, seed in enumerate(seeds):
            log(f"[seeds] seed {seed} ({k + 1} of {len(seeds)})")
            args.seed = seed
            reports.append(run(args, prep, log))
            per_seed.append((seed, winners(reports[-1], seed)))
        settings = {key: v for key, v in reports[0]["settings"].items() if key != "seed"}
        argv_used = list(sys.argv[1:] if argv is None else argv)
        rest = _without_seeds(argv_used)
        out = {"command": " ".join(["python -m tuning.seeds"] + argv_used),
               "command_per_seed": " ".join(["python -m tuning.optimize"] + rest + ["--seed S"]),
               "seeds": list(seeds), "settings": settings, "agree_rtol": AGREE_RTOL, "sets": compare(per_seed),
               "wall_time_s": round(time.perf_counter() - t0, 1)}
        paths = write_output_set(args.out, {"seeds.json": json_text(out), "seeds.md": markdown(out)})
        if not args.quiet:
            log(markdown(out))
            log("wrote " + ", ".join(paths))

    return run_guarded(PROG, body, debug_enabled(), "interrupted, nothing written")


if __name__ == "__main__":
    raise SystemExit(main())
