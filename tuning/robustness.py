"""``python -m tuning.robustness``: seeded Monte Carlo of every gain set over an uncertain plant.

For every gain set of a ``tuned_gains.json`` (``gain_sets``: controller, label, gains), the
closed loop is run on ``--samples`` plants drawn uniformly from an uncertainty set
(``tuning.uncertainty``; default ``practical``). A run is **ok** when its status is ``ok``
(R8) AND the set's margins held over the whole horizon: both pressures within
[Pr + f (Ps - Pr), Ps - f (Ps - Pr)], max |y| <= V0/A1 - stroke margin, max |i| <= the current
limit (if any), each with the member's own Ps, Pr, V0, A1.

Outputs (``--out``, default ``results/``), written together after every run finished:

- ``robustness.json``: per gain set ``controller``, ``label``, ``samples``, ``fraction_ok``, the
  counts by status, ``mae_mm_p50/p95/max`` over the runs that finished the horizon, the smallest
  margins left, max |i|, and the worst sample (its drawn values);
- ``robustness.md``: the same as a table and a plain verdict per gain set;
- in both: every gain set on references the tuning never sees (``other_references``: moves that then
  hold still, a sine inside the stroke) on the nominal plant, judged the same way (``reference_checks``);
- ``robustness_runs.csv``: one row per run (drawn values, status, MAE, margins left, max |i|);
- ``figures/robustness.png``: the MAE distribution per gain set, failures marked.

Reproducible: the plants are drawn in this process (``tuning.uncertainty.draws``, one fixed
order), the runs are cut into chunks of ``CHUNK`` plants (independent of ``--workers``) and
evaluated through ``ehss_sym.executor.get_executor``; every run is deterministic, so the files are
byte-identical for any number of workers. No wall time goes into the files.

Evaluation: the fast path of ``ehss_sym.batch.batch_metrics`` (fixed-step RK4, ``--substeps`` per
sample, as the tuner uses, or a gain set's own finer ``substeps``: ``set_substeps``): one compiled kernel with the plant parameters as a runtime input for
all members (``plants=``), or per member when the set ranges over a field that kernel fixes (the
reference, the initial state); see ``evaluate_members``.

Exit status: 0 done (whatever the fraction ok); 2 bad input (one line, nothing written);
1 internal failure; 130 interrupted (nothing written).
"""
from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import time
from dataclasses import dataclass

import numpy as np

from ehss_sym import batch as ebatch
from ehss_sym import io as eio
from ehss_sym.cli import (MAX_SAMPLES, MAX_SUBSTEPS, _positive_float, _positive_int, check_run_size, debug_enabled,
                         int_in, substeps_type)
from ehss_sym.controllers import MODES
from ehss_sym.errors import InputError
from ehss_sym.executor import get_executor
from ehss_sym.fastpath import structural_scenario
from ehss_sym.gains import CONTROLLERS, gains_dict, gains_vector, make_gains
from ehss_sym.margins import DesignMargins
from ehss_sym.overrides import apply_overrides, parse_overrides
from ehss_sym.progress import PrintLog
from ehss_sym.provenance import versions
from ehss_sym.reference import SINE
from ehss_sym.scenario import PRESETS, Scenario, load_scenario
from ehss_sym.simulation import loop_config

from .uncertainty import BUILTIN_SETS, UncertaintySet, draws, load_uncertainty, member, move_scenario

PROG = "robustness"
DEFAULT_SAMPLES = 1000
MAX_PLANTS = 1_000_000
"""Plants drawn at most (``--samples``): every (gain set, plant) run is kept as a ``RunRecord`` and a row of
``robustness_runs.csv``, so 10^6 plants with the default run's seven gain sets is 7e6 of each. Larger
sweeps go through the batch API in blocks (``docs/SWEEPS.md``)."""
DEFAULT_SET = "practical"
DEFAULT_SUBSTEPS = 8
"""RK4 steps per sample when the gains file does not say (the tuner's ``TUNING_SUBSTEPS``)."""
TARGET_FRACTION_OK = 0.99
"""What a ``robust`` set must keep (issue: fraction_ok >= 0.99)."""
CHUNK = 25
"""Plants per task of the per-member path: fixed, so the split never depends on the workers."""
BLOCK = 200
"""Plants per progress step (and per ``batch_metrics`` call of the shared-kernel path)."""
OUTPUT_FILES: tuple[str, ...] = ("robustness.json", "robustness.md", "robustness_runs.csv", "figures/robustness.png")
"""Written together into ``--out`` (paths relative to it)."""
STATUS_ORDER: tuple[str, ...] = ("ok", "left_domain", "invalid", "diverged")
SEVERITY = {"diverged": 4, "invalid": 3, "left_domain": 2}
"""Worst-sample ranking: diverged > invalid > left_domain > margins violated (1) > ok (0), then MAE."""


# --------------------------------------------------------------------------- one run's record
@dataclass(frozen=True)
class RunRecord:
    """One (gain set, plant) run: status, MAE and the margins left."""

    status: str
    """``ok``, ``left_domain``, ``invalid`` or ``diverged`` (R8)."""
    mae_mm: float | None
    """MAE over the valid samples [mm] (None: no valid sample)."""
    n_valid: int
    """Samples t_1.. the MAE uses (N for a run that finished; fewer after an invalid/diverged stop)."""
    i_absmax: float | None
    """max |i_k| over the currents applied while the run was valid [A] (None: not finite)."""
    stroke_margin_mm: float | None
    """V0/A1 - max |y| over the valid samples [mm] (None for ``invalid``/``diverged`` runs)."""
    pressure_margin: float | None
    """min over P1, P2 and the run of the distance to [Pr, Ps], over Ps - Pr [-] (negative: left
    the domain; None for ``invalid``/``diverged``)."""
    ok: bool
    """Status ``ok`` and every margin of the set held."""

    @property
    def severity(self) -> int:
        return SEVERITY.get(self.status, 0 if self.ok else 1)


def run_record(row: tuple, params, margins: DesignMargins) -> RunRecord:
    """The record of one run from its batch row (``_rows``: status, MAE, n_valid, extremes (y_max,
    y_min, P1_max, P1_min, P2_max, P2_min over the valid samples), max |i|, stroke margin [m],
    pressure margin [Pa]) and the member's parameters. The margins are held when every extreme is
    within ``margins.pressure_bounds``/``stroke_limit`` of the member and max |i| within the limit."""
    status, mae_mm, n_valid, extremes, i_absmax, stroke_m, pressure_pa = row
    i_absmax = None if i_absmax is None else float(i_absmax)
    if status in ("invalid", "diverged"):
        return RunRecord(status, mae_mm, n_valid, i_absmax, None, None, False)
    held = (margins.excess(params, extremes, i_absmax) <= 0
            and (margins.current_limit is None or i_absmax is not None))
    return RunRecord(status, mae_mm, n_valid, i_absmax, 1e3 * stroke_m, pressure_pa / (params.Ps - params.Pr),
                     status == "ok" and held)


# --------------------------------------------------------------------------- evaluation
def plant_input_ok(scenario: Scenario, uset: UncertaintySet) -> bool:
    """True if every field of ``uset`` is a runtime input of the ``param_input`` kernel (plant
    parameters, ``reduced_b0``, ``fb_amplitude``, ``fb_frequency``): then one kernel serves every
    member. Checked field by field: moving it must leave ``fastpath.structural_scenario`` unchanged."""
    base = structural_scenario(scenario)
    return all(structural_scenario(member(scenario, {name: hi})) == base for name, _, hi in uset.ranges)


def _rows(r, idx) -> list[tuple]:
    """(status, mae_mm, n_valid, extremes, i_absmax, stroke_margin_m, pressure_margin_pa) of runs idx."""
    return [(r.status[j], r.mae_mm[j], int(r.n_valid[j]), tuple(float(v) for v in r.extremes[j]), r.i_absmax[j],
             r.stroke_margin_m[j], r.pressure_margin_pa[j]) for j in idx]


def evaluate_members(controller: str, G: np.ndarray, members: list[Scenario], mode: str, substeps: int,
                     scenario: Scenario | None = None, executor=None) -> list[list[tuple]]:
    """Raw results [member][gain set] (``_rows``) of every gain row of G on every member.

    With ``scenario`` (the nominal: every member differs from it only in runtime inputs of the
    kernel, ``plant_input_ok``): ONE ``batch_metrics(..., plants=...)`` call, the compiled
    ``param_input`` kernel over (gain set, member) pairs, its chunks mapped by ``executor``.
    Without: ``batch_metrics`` per member in CasADi's virtual machine (``compiled=False``: a C
    compile per plant would cost ~0.6 s, a VM run ~0.04 s for 5 s), serially; the caller maps
    chunks of members over the executor (``_task``).
    """
    ns = len(G)
    if scenario is not None:
        rows = np.repeat(G, len(members), axis=0)           # gain-set major: row s*n + k
        r = ebatch.batch_metrics(scenario, controller, rows, mode=mode, substeps=substeps,
                                 plants=list(members) * ns, executor=executor)
        n = len(members)
        return [_rows(r, [s * n + k for s in range(ns)]) for k in range(n)]
    out = []
    for sc in members:
        r = ebatch.batch_metrics(sc, controller, G, mode=mode, substeps=substeps, threads=1, compiled=False)
        out.append(_rows(r, range(ns)))
    return out


def _task(item) -> list[list[tuple]]:
    """Executor task of the per-member path: one chunk of members for one controller's gain sets."""
    controller, G, members, mode, substeps = item
    return evaluate_members(controller, G, members, mode, substeps)


# --------------------------------------------------------------------------- inputs
def load_gain_sets(path: str) -> tuple[dict, list[dict]]:
    """(the file's ``settings`` dict, its gain sets as [{controller, label, gains, substeps}]), validated."""
    where = f"--gains {path!r}"
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise InputError(f"{where}: file not found") from None
    except OSError as exc:
        raise InputError(f"{where}: cannot be read: {exc.strerror}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"{where}: not valid JSON: {exc}") from None
    if not isinstance(data, dict) or not isinstance(data.get("gain_sets"), list) or not data["gain_sets"]:
        raise InputError(f"{where}: needs a non-empty 'gain_sets' list (as tuning.optimize writes it)")
    settings = data.get("settings") if isinstance(data.get("settings"), dict) else {}
    sets, seen = [], set()
    for k, s in enumerate(data["gain_sets"]):
        at = f"{where}: gain_sets[{k}]"
        if not isinstance(s, dict):
            raise InputError(f"{at} must be an object with controller, label, gains")
        ctrl, label, gains = s.get("controller"), s.get("label"), s.get("gains")
        if ctrl not in CONTROLLERS:
            raise InputError(f"{at}: controller {ctrl!r} is not allowed (allowed: {', '.join(CONTROLLERS)})")
        if not isinstance(label, str) or not label:
            raise InputError(f"{at}: label must be a non-empty string, got {label!r}")
        if not isinstance(gains, dict):
            raise InputError(f"{at}: gains must be an object name -> value, got {gains!r}")
        try:
            g = make_gains(ctrl, gains)
        except (InputError, TypeError) as exc:
            raise InputError(f"{at}: {exc}") from None
        if (ctrl, label) in seen:
            raise InputError(f"{at}: ({ctrl}, {label}) appears twice")
        seen.add((ctrl, label))
        own = s.get("substeps")
        if own is not None and (isinstance(own, bool) or not isinstance(own, int) or not 1 <= own <= MAX_SUBSTEPS):
            raise InputError(f"{at}: substeps must be an integer 1 .. {MAX_SUBSTEPS} or absent, got {own!r}")
        sets.append({"controller": ctrl, "label": label, "gains": gains_dict(g), "substeps": own})
    return settings, sets


def build_parser() -> eio.OneLineArgumentParser:
    p = eio.OneLineArgumentParser(
        prog=PROG, usage="python -m tuning.robustness [options]", allow_abbrev=False,
        description="Seeded Monte Carlo of every gain set of a tuned_gains.json over plants drawn uniformly "
                    "from an uncertainty set; writes robustness.{json,md}, robustness_runs.csv and "
                    "figures/robustness.png.",
        epilog="exit status: 0 done; 2 bad input (one line, nothing written); 1 internal failure; "
               "130 interrupted (nothing written).")
    p.add_argument("--gains", default="results/tuned_gains.json", metavar="FILE",
                   help="tuned_gains.json whose gain_sets are checked (default: results/tuned_gains.json)")
    p.add_argument("--robust", default=DEFAULT_SET, metavar="NAME|FILE.toml",
                   help=f"uncertainty set: {', '.join(sorted(BUILTIN_SETS))} or a TOML file (default: {DEFAULT_SET})")
    p.add_argument("--scenario", default=None, metavar="NAME|FILE.toml",
                   help=f"nominal scenario: a preset ({', '.join(sorted(PRESETS))}) or a TOML file "
                        "(default: the gains file's settings.scenario, else paper)")
    p.add_argument("--set", dest="overrides", default="", metavar="NAME=VALUE[,...]",
                   help="override plant parameters or scenario fields of the nominal scenario by SPEC name")
    p.add_argument("--samples", type=int_in(1, MAX_PLANTS), default=DEFAULT_SAMPLES, metavar="N",
                   help=f"plants drawn (default {DEFAULT_SAMPLES}, at most {MAX_PLANTS})")
    p.add_argument("--seed", type=_nonnegative_int, default=0, help="seed of the draws (default 0)")
    p.add_argument("--horizon", type=_positive_float("number of seconds"), default=None, metavar="SECONDS",
                   help="simulated time [s], a whole number of samples (default: the scenario's)")
    p.add_argument("--substeps", type=substeps_type, default=None, metavar="N",
                   help=f"RK4 steps per sample (default: the gains file's, else {DEFAULT_SUBSTEPS}); a gain set "
                        "that records more (its 'substeps') is run with those")
    p.add_argument("--out", default="results", metavar="DIR", help="output directory (default: results/)")
    p.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                   help="worker processes (default: all cores); the results do not depend on it")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="Dask scheduler address (tcp://HOST:PORT; default $EHSS_DASK_SCHEDULER, else local)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def _nonnegative_int(text: str) -> int:
    import argparse

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer (allowed: an integer >= 0)") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed (allowed: an integer >= 0)")
    return value


def prepare(args) -> dict:
    """Every check of the inputs, before any run (bad input: InputError, nothing written)."""
    settings, sets = load_gain_sets(args.gains)
    scen_name = args.scenario or settings.get("scenario") or "paper"
    if not isinstance(scen_name, str):
        raise InputError(f"--gains {args.gains!r}: settings.scenario must be a name, got {scen_name!r}")
    try:
        scenario = load_scenario(scen_name)
    except InputError as exc:
        raise InputError(f"{exc} (from {'--scenario' if args.scenario else 'the gains file; use --scenario'})") \
            from None
    scenario = apply_overrides(scenario, parse_overrides(args.overrides))
    if args.horizon is not None:
        scenario = scenario.with_horizon(args.horizon)
    uset = load_uncertainty(args.robust, scenario)  # checked physical around this scenario
    mode = settings.get("mode", "sampled")
    if mode not in MODES:
        raise InputError(f"--gains {args.gains!r}: settings.mode {mode!r} is not allowed (allowed: {', '.join(MODES)})")
    substeps = args.substeps or settings.get("substeps") or DEFAULT_SUBSTEPS
    if isinstance(substeps, bool) or not isinstance(substeps, int) or substeps < 1:
        raise InputError(f"--gains {args.gains!r}: settings.substeps must be an integer >= 1, got {substeps!r}")
    for ctrl in {s["controller"] for s in sets}:
        loop_config(scenario, ctrl, mode, "rk", substeps)
    check_run_size(scenario, "rk", substeps, MAX_SAMPLES, "a Monte Carlo run")
    if not os.path.isdir(args.out):
        raise InputError(f"--out {args.out!r} is not an existing directory")
    if not os.access(args.out, os.W_OK | os.X_OK):
        raise InputError(f"--out {args.out!r} is not writable")
    if hasattr(eio, "check_output_set"):  # the shared writer's own checks, before the long run
        eio.check_output_set(args.out, {name: b"" for name in OUTPUT_FILES})
    executor = get_executor(args.workers, args.scheduler)
    return {"scenario": scenario, "uset": uset, "sets": sets, "mode": mode, "substeps": int(substeps),
            "executor": executor}


# --------------------------------------------------------------------------- the Monte Carlo
def monte_carlo(scenario: Scenario, uset: UncertaintySet, sets: list[dict], samples: int, seed: int,
                mode: str = "sampled", substeps: int = DEFAULT_SUBSTEPS, executor=None, log=None):
    """(values n x k, {(controller, label): [RunRecord per sample]}) for every gain set.

    The plants are ``draws(uset, samples, seed)`` around ``scenario``. Each controller's gain sets
    run on blocks of ``BLOCK`` plants (progress after each): through the ``param_input`` kernel when
    ``plant_input_ok``, else per member in chunks of ``CHUNK`` (``evaluate_members``). Every run is
    computed alone, so neither the blocks nor the executor change a number.
    """
    executor = executor or get_executor(1)
    values = draws(uset, samples, seed)
    members = [member(scenario, uset.values(row)) for row in values]
    shared = plant_input_ok(scenario, uset)
    records: dict[tuple[str, str], list[RunRecord]] = {}
    for ctrl, n, mine in loop_groups(sets, substeps):
        G = np.array([gains_vector(make_gains(ctrl, s["gains"])) for s in mine], float)
        done = []
        for a in range(0, samples, BLOCK):
            block = members[a:a + BLOCK]
            if shared:
                done.extend(evaluate_members(ctrl, G, block, mode, n, scenario, executor))
            else:
                items = [(ctrl, G, block[c:c + CHUNK], mode, n) for c in range(0, len(block), CHUNK)]
                for part in executor.map(_task, items):
                    done.extend(part)
            if log is not None:
                log(f"[{ctrl} RK4 x{n}] {len(done)}/{samples} plants x {len(mine)} gain set{'s' * (len(mine) > 1)}")
        for j, s in enumerate(mine):
            records[(ctrl, s["label"])] = [run_record(row[j], m.params, uset.margins) for row, m in zip(done, members)]
    return values, records


def _finer(entries: list[dict], substeps: int) -> str:
    """The markdown's note on the gain sets run with more RK4 steps than the rest (``set_substeps``)."""
    finer = [f"{e['controller']} {e['label']} with {e['substeps']}" for e in entries
             if e.get("substeps", substeps) > substeps]
    return f" ({', '.join(finer)}: the loop their tuning numbers come from)" if finer else ""


def set_substeps(s: dict, substeps: int) -> int:
    """RK4 steps per sample a gain set is run with: ``substeps``, or the set's own ``substeps`` if finer
    (``tuning.optimize`` records the loop each set's numbers come from; a set certified on RK4 x32 can
    leave the domain on x8 where x32 and CVODES agree it does not)."""
    own = s.get("substeps")
    return max(substeps, own) if isinstance(own, int) and not isinstance(own, bool) else substeps


def loop_groups(sets: list[dict], substeps: int) -> list[tuple[str, int, list[dict]]]:
    """(controller, RK4 steps per sample, gain sets) in controller order, then by steps (``set_substeps``)."""
    out = []
    for ctrl in CONTROLLERS:
        mine = [s for s in sets if s["controller"] == ctrl]
        for n in sorted({set_substeps(s, substeps) for s in mine}):
            out.append((ctrl, n, [s for s in mine if set_substeps(s, substeps) == n]))
    return out


# --------------------------------------------------------------------------- other references
MOVES: tuple[tuple[float, float], ...] = ((0.3, 1.0), (-0.3, 1.0), (0.5, 0.5))
"""Point-to-point moves of ``other_references``: (distance [m], duration [s]), quintic, from the initial
position at ``tuning.uncertainty.MOVE_START`` = 0.5 s, then held to the end of the horizon (3.5 s and more
of standing still on the paper scenario). None is the move of the ``practical`` set's robust tuning."""
INSIDE_AMPLITUDE = 0.6
"""Amplitude [m] of ``other_references``' sine inside the stroke (the claims' second scenario)."""


def other_references(scenario: Scenario) -> list[tuple[str, Scenario]]:
    """(name, scenario) of references the tuning never sees, on ``scenario``'s plant and horizon: the
    ``MOVES`` and the scenario's sine at ``INSIDE_AMPLITUDE``. The paper's sine (amplitude pi/4 m beyond
    the 0.65 m stroke) is all the tuner optimises over; a servo also has to move and stand still."""
    out = [(f"move {d:+g} m in {T:g} s, hold", move_scenario(scenario, d, T)) for d, T in MOVES]
    out.append((f"sine {INSIDE_AMPLITUDE:g} m", dataclasses.replace(scenario, reference=SINE,
                                                                    yd_amplitude=INSIDE_AMPLITUDE)))
    return out


def reference_checks(scenario: Scenario, sets: list[dict], margins: DesignMargins, mode: str = "sampled",
                     substeps: int = DEFAULT_SUBSTEPS) -> list[dict]:
    """Every gain set on each of ``other_references`` (nominal plant), judged as a Monte Carlo run is
    (``run_record``: status ok and ``margins`` held). One row per (reference, gain set)."""
    rows = []
    for name, sc in other_references(scenario):
        for ctrl, n, mine in loop_groups(sets, substeps):
            G = np.array([gains_vector(make_gains(ctrl, s["gains"])) for s in mine], float)
            for s, row in zip(mine, evaluate_members(ctrl, G, [sc], mode, n)[0]):
                rec = run_record(row, sc.params, margins)
                rows.append({"reference": name, "controller": ctrl, "label": s["label"], "status": rec.status,
                             "ok": rec.ok, "mae_mm": _num(rec.mae_mm), "stroke_margin_mm": _num(rec.stroke_margin_mm),
                             "pressure_margin": _num(rec.pressure_margin)})
    return rows


def worst_key(rec: RunRecord, k: int) -> tuple:
    """Ranking of the worst sample: severity (SEVERITY), then for a stopped run the earliest stop,
    else the largest MAE; ties: the lowest sample index."""
    stopped = rec.status in ("invalid", "diverged")
    return (rec.severity, -rec.n_valid if stopped else (rec.mae_mm or 0.0), -k)


def _num(x):
    return None if x is None or not math.isfinite(x) else float(x)


def summarise(s: dict, recs: list[RunRecord], values: np.ndarray, uset: UncertaintySet) -> dict:
    """The ``robustness.json`` entry of one gain set."""
    n = len(recs)
    counts = {st: sum(r.status == st for r in recs) for st in STATUS_ORDER}
    n_ok = sum(r.ok for r in recs)
    finished = np.array([r.mae_mm for r in recs if r.status in ("ok", "left_domain") and r.mae_mm is not None])
    p50, p95 = (np.percentile(finished, [50, 95]) if finished.size else (None, None))
    worst = max(range(n), key=lambda k: worst_key(recs[k], k))
    w = recs[worst]
    kept = [r for r in recs if r.stroke_margin_mm is not None]
    cur = [r.i_absmax for r in recs if r.i_absmax is not None]
    return {
        "controller": s["controller"], "label": s["label"], "gains": s["gains"], "samples": n,
        "fraction_ok": n_ok / n, "ok": n_ok,
        "counts": counts,
        "margins_violated": sum(r.status == "ok" and not r.ok for r in recs),
        "mae_runs": int(finished.size),
        "mae_mm_p50": _num(p50), "mae_mm_p95": _num(p95),
        "mae_mm_max": _num(float(finished.max())) if finished.size else None,
        "stroke_margin_mm_min": _num(min(r.stroke_margin_mm for r in kept)) if kept else None,
        "pressure_margin_min": _num(min(r.pressure_margin for r in kept)) if kept else None,
        "i_absmax_max": _num(max(cur)) if cur else None,
        "meets_target": n_ok / n >= TARGET_FRACTION_OK,
        "worst": {"sample": worst, "status": w.status, "ok": w.ok, "mae_mm": _num(w.mae_mm), "n_valid": w.n_valid,
                  "stroke_margin_mm": _num(w.stroke_margin_mm), "pressure_margin": _num(w.pressure_margin),
                  "i_absmax": _num(w.i_absmax), "values": uset.values(values[worst])},
    }


def build_report(args, prep, values, records, references: list[dict], gains_label: str | None = None) -> dict:
    """The report; ``references``: ``reference_checks``' rows; ``gains_label`` names the gains file in it
    instead of its path (``tuning.verify`` passes its gain sets through a temporary file whose name would
    change every run)."""
    sc, uset = prep["scenario"], prep["uset"]
    entries = [summarise(s, records[(s["controller"], s["label"])], values, uset) for s in prep["sets"]]
    for s, e in zip(prep["sets"], entries):
        e["substeps"] = set_substeps(s, prep["substeps"])
    for e in entries:
        mine = [r for r in references if (r["controller"], r["label"]) == (e["controller"], e["label"])]
        e["other_references"] = len(mine)
        e["other_references_ok"] = sum(r["ok"] for r in mine)
    return {
        "settings": {"gains_file": gains_label or args.gains, "scenario": sc.name, "uncertainty_set": uset.name,
                     "samples": args.samples, "seed": args.seed, "horizon_s": sc.horizon, "mode": prep["mode"],
                     "integrator": "rk", "substeps": prep["substeps"], "chunk": CHUNK,
                     "overrides": parse_overrides(args.overrides)},
        "uncertainty": uset.as_dict(),
        "scenario": sc.as_dict(),
        "target_fraction_ok": TARGET_FRACTION_OK,
        "ok_means": "status ok (R8) and every margin of the set held on the member",
        "mae_percentiles_over": "runs that finished the horizon (status ok or left_domain)",
        "gain_sets": entries,
        "other_references": {"plant": "nominal", "margins": "the uncertainty set's", "runs": references},
        "versions": versions(),
    }


# --------------------------------------------------------------------------- text outputs
def _f(x, fmt=".4g") -> str:
    return "n/a" if x is None else format(x, fmt)


def verdict(e: dict) -> str:
    """One plain sentence on a gain set's robustness."""
    p95 = "no run finished the horizon" if e["mae_mm_p95"] is None else f"MAE p95 {e['mae_mm_p95']:.4g} mm"
    head = f"`{e['controller']} {e['label']}`: {e['ok']} of {e['samples']} plants ok (fraction_ok {e['fraction_ok']:.3f}, {p95})"
    c = e["counts"]
    fails = ", ".join(f"{c[s]} {s}" for s in ("left_domain", "invalid", "diverged") if c[s])
    if e["margins_violated"]:
        fails = (fails + ", " if fails else "") + f"{e['margins_violated']} with status ok but a margin violated"
    if e["meets_target"]:
        return f"{head}: meets the {TARGET_FRACTION_OK} target" + (f" ({fails})." if fails else ".")
    return (f"{head}: does NOT meet the {TARGET_FRACTION_OK} target ({fails}); these gains are not usable "
            "on a plant known only to this set.")


def markdown_text(report: dict) -> str:
    s, u = report["settings"], report["uncertainty"]
    ranges = ", ".join(f"{k} in [{lo:g}, {hi:g}]" for k, (lo, hi) in u["ranges"].items())
    m = u["margins"]
    limit = "none" if m["current_limit_a"] is None else f"{m['current_limit_a']:g} A"
    lines = [
        f"# Robustness: Monte Carlo over the uncertainty set `{u['name']}`", "",
        f"{s['samples']} plants drawn uniformly (seed {s['seed']}) around scenario `{s['scenario']}`: {ranges}; "
        f"all other fields as the scenario. Margins: pressure {m['pressure_margin']:g} of Ps - Pr, "
        f"stroke {m['stroke_margin_mm']:g} mm, current limit {limit}. {s['mode']} mode, RK4 with "
        f"{s['substeps']} steps per sample{_finer(report['gain_sets'], s['substeps'])}, T = {s['horizon_s']:g} s. "
        f"Gains from `{s['gains_file']}`.", "",
        "A run is ok when its status is `ok` and every margin held. MAE percentiles are over the runs that "
        "finished the horizon (`ok` or `left_domain`).", "",
        "| controller | label | fraction ok | ok | left_domain | invalid | diverged | margins violated | "
        "MAE p50 [mm] | MAE p95 [mm] | MAE max [mm] | min stroke margin [mm] | min pressure margin | max abs(i) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for e in report["gain_sets"]:
        c = e["counts"]
        lines.append(f"| {e['controller']} | {e['label']} | {e['fraction_ok']:.3f} | {c['ok']} | {c['left_domain']} | "
                     f"{c['invalid']} | {c['diverged']} | {e['margins_violated']} | {_f(e['mae_mm_p50'])} | "
                     f"{_f(e['mae_mm_p95'])} | {_f(e['mae_mm_max'])} | {_f(e['stroke_margin_mm_min'])} | "
                     f"{_f(e['pressure_margin_min'])} | {_f(e['i_absmax_max'])} |")
    lines += ["", "## Verdict", ""]
    lines += [f"- {verdict(e)}" for e in report["gain_sets"]]
    lines += ["", "## Other references (nominal plant; none of them is tuned on)", "",
              "Each gain set on moves it was not tuned on, judged as a Monte Carlo run (status ok and the set's "
              "margins held); cells give the status and the MAE [mm]. The moves start at 0.5 s and hold to the "
              "end of the horizon. The nominal sets are tuned on the scenario's sine only; the robust sets also "
              "on the moves of their uncertainty set (`practical`: +0.4 m in 0.75 s), none of these.", ""]
    refs = report["other_references"]["runs"]
    names = list(dict.fromkeys(r["reference"] for r in refs))
    cells = {(r["reference"], r["controller"], r["label"]): r for r in refs}

    def cell(r):
        if r is None:
            return "n/a"
        what = "ok" if r["ok"] else ("margin violated" if r["status"] == "ok" else r["status"])
        return f"{what}, {_f(r['mae_mm'])}"

    lines += ["| controller | label | " + " | ".join(names) + " | ok |", "|---|---|" + "---|" * (len(names) + 1)]
    for e in report["gain_sets"]:
        row = " | ".join(cell(cells.get((n, e["controller"], e["label"]))) for n in names)
        lines.append(f"| {e['controller']} | {e['label']} | {row} | {e['other_references_ok']}/{e['other_references']} |")
    lines += ["", "## Worst sample per gain set", ""]
    for e in report["gain_sets"]:
        w = e["worst"]
        vals = ", ".join(f"{k}={v:.6g}" for k, v in w["values"].items())
        lines.append(f"- `{e['controller']} {e['label']}`: sample {w['sample']}, {w['status']}"
                     f"{'' if w['ok'] else ' (not ok)'}, MAE {_f(w['mae_mm'])} mm; {vals}")
    return "\n".join(lines) + "\n"


def runs_csv_text(report: dict, values: np.ndarray, records: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    fields = list(report["uncertainty"]["ranges"])
    w.writerow(["controller", "label", "sample", "status", "ok", "mae_mm", "n_valid", "i_absmax_a", "stroke_margin_mm",
                "pressure_margin"] + fields)

    def r(x):
        return "" if x is None else repr(float(x))

    for e in report["gain_sets"]:
        for k, rec in enumerate(records[(e["controller"], e["label"])]):
            w.writerow([e["controller"], e["label"], k, rec.status, int(rec.ok), r(rec.mae_mm), rec.n_valid, r(rec.i_absmax),
                        r(rec.stroke_margin_mm), r(rec.pressure_margin)] + [repr(float(v)) for v in values[k]])
    return buf.getvalue()


def figure_png(report: dict, records: dict) -> bytes:
    """PNG: MAE of every run per gain set (jittered strip over a box of the finished runs). Blue: ok;
    orange dot: status ok but a margin violated; purple +: left_domain; red x above the strips with a
    count: invalid/diverged runs (their MAE covers only the samples before the stop)."""
    from matplotlib.figure import Figure

    sets = report["gain_sets"]
    fig = Figure(figsize=(max(6.0, 1.6 * len(sets) + 2), 4.8))
    ax = fig.subplots()
    jitter = np.random.default_rng(0)  # fixed: the figure is reproducible
    finished = {(e["controller"], e["label"]): [r for r in records[(e["controller"], e["label"])]
                                               if r.status in ("ok", "left_domain") and r.mae_mm is not None]
                for e in sets}
    top = 1.08 * max([r.mae_mm for rs in finished.values() for r in rs], default=1.0)
    classes = (("ok", lambda r: r.ok, "tab:blue", ".", 4),
               ("ok status, margin violated", lambda r: r.status == "ok" and not r.ok, "tab:orange", ".", 4),
               ("left_domain", lambda r: r.status == "left_domain", "tab:purple", "+", 6))
    labelled = set()

    def label(name):
        if name in labelled:
            return None
        labelled.add(name)
        return name

    for x, e in enumerate(sets):
        fin = finished[(e["controller"], e["label"])]
        if fin:
            ax.boxplot([[r.mae_mm for r in fin]], positions=[x], widths=0.5, showfliers=False, manage_ticks=False,
                       medianprops={"color": "k"})
        for name, sel, colour, marker, size in classes:
            ys = [r.mae_mm for r in fin if sel(r)]
            if ys:
                ax.plot(x + 0.18 * jitter.uniform(-1, 1, len(ys)), ys, ls="", marker=marker, ms=size, alpha=0.6,
                        color=colour, label=label(name))
        n_fail = e["counts"]["invalid"] + e["counts"]["diverged"]
        if n_fail:
            ax.plot([x], [top], "rx", ms=9, label=label("invalid/diverged (count)"))
            ax.annotate(str(n_fail), (x, top), textcoords="offset points", xytext=(6, 4), color="r", fontsize=8)
    ax.set_xticks(range(len(sets)))
    ax.set_xticklabels([f"{e['controller']} {e['label']}\nok {e['fraction_ok']:.3f}" for e in sets], fontsize=8)
    ax.set_xlim(-0.6, len(sets) - 0.4)
    ax.set_ylabel("MAE [mm]")
    st = report["settings"]
    ax.set_title(f"Monte Carlo over '{report['uncertainty']['name']}': {st['samples']} plants, seed {st['seed']}")
    if labelled:
        ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return buf.getvalue()


# --------------------------------------------------------------------------- command
def main(argv: list[str] | None = None, gains_label: str | None = None) -> int:
    args, status = build_parser().parse_or_status(argv)
    if args is None:
        return status

    log = PrintLog(None if args.quiet else "stdout")

    def body() -> None:
        prep = prepare(args)
        t0 = time.perf_counter()
        n_sets = len(prep["sets"])
        log(f"robustness: {args.samples} plants from '{prep['uset'].name}' x {n_sets} gain set"
            f"{'s' * (n_sets > 1)}, seed {args.seed}, {prep['executor'].workers} worker(s)")
        values, records = monte_carlo(prep["scenario"], prep["uset"], prep["sets"], args.samples, args.seed,
                                      prep["mode"], prep["substeps"], prep["executor"], log)
        references = reference_checks(prep["scenario"], prep["sets"], prep["uset"].margins, prep["mode"],
                                      prep["substeps"])
        report = build_report(args, prep, values, records, references, gains_label)
        texts = (eio.json_text(report), markdown_text(report), runs_csv_text(report, values, records),
                 figure_png(report, records))
        files = dict(zip(OUTPUT_FILES, texts))
        paths = eio.write_output_set(args.out, files)
        if not args.quiet:
            for e in report["gain_sets"]:
                log(verdict(e))
            log(f"wrote {', '.join(paths)} ({time.perf_counter() - t0:.1f} s)")

    return eio.run_guarded(PROG, body, debug_enabled(), "interrupted, nothing written")


if __name__ == "__main__":
    raise SystemExit(main())
