"""``python -m tuning.optimize``: tune PD and ADRC gains, certified, nominal and robust.

For each controller and each gain set asked for (``--sets``, default all):

- ``tuned``: the nominal plant, the design margins of the command line (default none: SPEC 2's
  validity domain only, the ``paper`` profile), the ADRC's b0 fixed at Table II's 1;
- ``tuned_b0`` (ADRC only): the same with b0 free;
- ``robust``: the worst-case (or ``--robust-objective mean``) MAE over an uncertainty set
  (``--robust``, default the built-in ``practical``) with its margins holding for every member of
  the check set (``tuning.uncertainty``: corners plus seeded samples, and the nominal plant and corners on
  each of the set's moves that then hold still).

ADRC's ``tuned_b0`` and ``robust`` also start a local phase from the ``tuned`` winner when the run tunes
that set (``FROM_TUNED``).

Each set is found by ``tuning.tuner.tune``: ``--runs`` independent global runs (seeded screening
and CMA-ES over log-gains through the compiled batch path), each refined by SLSQP with exact
derivatives and certified by its KKT residual; the winner is re-simulated with CVODES and over a
horizon twice as long. ``tuned_gains.{json,csv,md,tex}`` are written to ``--out`` as one set.

Exit status: 0 done (even if no certified gains were found: the report says so); 2 bad input
(one line, nothing written); 1 internal failure; 130 interrupted (nothing written).
"""
from __future__ import annotations

import os
import sys
import time
from dataclasses import replace

import numpy as np

from ehss_sym.cli import (MAX_SUBSTEPS, MAX_TUNING_SAMPLES, SEED_MAX, _positive_float, _positive_int,
                          check_run_size, debug_enabled, float_in, horizon_type, int_in, max_iter_type, seed_type,
                          starts_type, substeps_type)
from ehss_sym.controllers import MODES
from ehss_sym.errors import InputError
from ehss_sym.gains import CONTROLLERS, GAIN_NAMES, default_gains, gains_dict, gains_from_vector, gains_vector
from ehss_sym.io import OneLineArgumentParser, check_output_set, json_text, run_guarded
from ehss_sym.linearize import loop_spectral_radius
from ehss_sym.margins import DesignMargins
from ehss_sym.progress import PrintLog
from ehss_sym.provenance import versions
from ehss_sym.scenario import PRESETS, Scenario, load_scenario
from ehss_sym.simulation import loop_config, simulate

from .limits import stroke_bound_closed_form
from .objective import EPS_M
from .problem import KS_RHO
from .space import SearchSpace, parse_bounds
from .tables import TABLE_FILES, attach_limit_ratios, markdown_text, write_tables
from .tuner import TuneTask, tune_many
from .uncertainty import HOLD_MIN, fitting_moves

PROG = "optimize"
SETS = ("tuned", "tuned_b0", "robust")
DEFAULT_RUNS = 3
DEFAULT_MAX_ITER = {"pd": 200, "adrc": 600}
"""SLSQP iterations per answer, per controller: ADRC's 7-8 log-gains are badly scaled against each other
and SLSQP's quasi-Newton model needs several hundred iterations there (200 left every ADRC answer at
its limit, KKT 1e-3 .. 1, on the paper scenario)."""
DEFAULT_EVALS = {"pd": 600, "adrc": 8000}
"""CMA-ES budget per independent global run (runs, screening included), per controller. ADRC's global runs
reach the basin of the best ``tuned`` answer (102.58 mm on the paper scenario) more often with 8000 than with
4000. Measured, runs within 0.5 % of the winner: 3 / 2 / 1 of 3 on seeds 0 / 1 / 2 with 8000; 1 of 3 on
seed 0 with 4000. All three seeds report a certified answer: 102.577 / 102.578 / 102.577 mm. The global
phase is still a lottery per run: 6 of these 9 runs found the basin."""
ROBUST_EVALS_FACTOR = {"pd": 0.5, "adrc": 0.25}
"""The robust sets' global phase (nominal plant with the set's margins) gets this share of the budget: 300 and
2000 runs by default, the largest single item of work already (its scenario exchange over 194 plants)."""
ROBUST_RUNS = {"pd": 2, "adrc": 1}
"""Independent global runs of a robust set, at most (``--runs`` caps them)."""
FROM_TUNED = ("adrc/tuned_b0", "adrc/robust")
"""Gain sets (controller/label) that also start a local phase from their controller's ``tuned`` winner, when
the same run tunes it (``tuning.tuner.TuneTask.start_from``): a continuation from the nominal optimum.
Measured on the paper scenario (2026-12-21):

- ADRC ``robust``: its global runs end in different basins on different seeds (worst cases 213.8, 290.2 and
  243.2 mm on seeds 0-2 with two global runs each; on seed 3 both answers went ``invalid`` over twice the
  horizon). The exchange from the ``tuned`` winner (102.577 mm: a slow TD and observer, a stiff law) ends at
  213.817 mm, certified (KKT 2.4e-6) and trusted, on the check sets of seeds 1 and 3 alike, in about as much
  work as a second global run, which it replaces (``ROBUST_RUNS``).
- ADRC ``tuned_b0``: b0 = 1 is a point of its box, so the start from ``tuned`` begins where that set ended
  (102.58 mm, on the finer RK4 x32). On seed 2, whose three global runs ended at 97.3 .. 103.1 mm uncertified, it ends at
  93.947 mm, certified (KKT 6.1e-5, per-sample stage), against seed 0's 93.917 mm. A nominal set also runs the
  per-sample stage directly from that winner (``tuning.tuner.RunJob.direct``, 2026-12-22): on seed 0 it ends at
  93.8612 mm certified, below the 93.9657 mm of the set's other answers.
- PD ``robust``: its global runs reach 360.187 mm on every seed; the start from the ``tuned`` winner (which
  rides Ps) ended infeasible after 70 s of work, so PD has none."""
ROBUST_MAX_ITER = 150
"""SLSQP iterations per scenario-exchange round of a robust set (each round re-solves from the last)."""
ROBUST_SAMPLES = 64
"""Seeded uniform samples of the uncertainty set added to its corners in the robust check set."""
TUNING_SUBSTEPS = 8
"""RK4 steps per sample while tuning. Tuned loops ride the pressure bounds, where the valve term's
sqrt has an unbounded derivative, and the stroke end, where a chamber is almost empty: with 4
substeps a longer search exploits the RK4 error (the winner then fails the 1e-4 CVODES check); 8
pass that MAE check but not the pressures everywhere. The nominal winners of the paper scenario come
within 1.2e-4 of the stroke end, where 8 steps leave RK4's stable range in the emptying chamber: their
RK4 x8 runs differ from CVODES by 0.20 (PD, P1), 0.25 (ADRC, P2; 0.41 at its per-sample answer) and 0.34 (ADRC b0 free, P2) of Ps - Pr
at single samples (with 12 steps 6e-3 .. 1e-2, 16 4e-5 .. 3e-4, 32 1e-6 .. 4e-6; ``check.path_deviation``
of ``tuning.tuner.trust_check`` reports it, and such a winner is flagged). Measured with 16 for the default
run: the nominal ADRC answers fall to 102.60 mm (b0 = 1) and 94.96 mm (b0 free), neither certified (KKT
3.8e-3, 0.45), the b0-free one again 1.2e-3 of Ps - Pr off where it now meets the stroke end (the search
finds the edge of whatever resolution it is given), and the run took 350 s with its new kernels compiled
(217 s with 8, kernels cached); the nominal ADRC sets' work alone went from 62 and 64 s to 143 and 154 s, which
puts the default run over issue 8's 300 s, so 8 stays."""
ROBUST_SUBSTEPS = 2
"""RK4 steps per sample while tuning a robust set. Its margins keep every feasible loop away from the
pressure bounds and the stroke ends, where the RK4 error lives. Measured at the robust winners of the
previous tuning (made with 8), on the nominal plant and the 64 corners of 'practical': the MAE's largest
relative difference from CVODES (rtol 1e-10) was 1.4e-9 with 1 step, 3.9e-10 with 2, 4.2e-10 with 8
(the comparison's floor). 2 keeps a factor 2 for the stiffer loops the search passes through; the ADRC
kernels cost 2.3x (values) and 3.4x (with gradients) less than with 8. The answer is re-checked on every
member with ``--substeps`` (``tuning.tuner.trust_check``; the tables report those numbers)."""

_margin_fraction = float_in(0.0, 0.49, "fraction", low_open=False)
"""--pressure-margin: a fraction of Ps - Pr in [0, 0.49]."""
_nonneg_float = float_in(0.0, 1e3, "number of mm", low_open=False)
"""--stroke-margin [mm]: 0 .. 1000 (a margin past the stroke is refused by ``DesignMargins``)."""
MAX_EVALS = 10**6
"""Upper limit of --evals (simulations per global run)."""


def build_parser() -> OneLineArgumentParser:
    p = OneLineArgumentParser(
        prog=PROG, usage="python -m tuning.optimize [options]", allow_abbrev=False,
        description="Tune PD and ADRC gains for the minimum MAE inside the model's validity domain and the "
                    "design margins: global CMA-ES runs, a certified local phase with exact derivatives, nominal "
                    "and robust gain sets; write tuned_gains.* tables.",
        epilog="exit status: 0 done; 2 bad input (one line, nothing written); 1 internal failure; "
               "130 interrupted (nothing written).")
    p.add_argument("--scenario", default="paper", metavar="NAME|FILE.toml",
                   help=f"a preset ({', '.join(sorted(PRESETS))}) or a TOML file (default: paper)")
    p.add_argument("--set", dest="overrides", default=None, metavar="NAME=VALUE,...",
                   help="override scenario fields or plant parameters by SPEC name")
    p.add_argument("--controller", choices=CONTROLLERS + ("both",), default="both", help="default: both")
    p.add_argument("--sets", default=",".join(SETS), metavar="LABEL,...",
                   help=f"gain sets to tune, among {', '.join(SETS)} (default: all; tuned_b0 is ADRC only)")
    p.add_argument("--mode", choices=MODES, default="sampled", help="R9 (default: sampled)")
    p.add_argument("--substeps", type=substeps_type, default=TUNING_SUBSTEPS, metavar="N",
                   help=f"RK4 steps per sample while tuning (default {TUNING_SUBSTEPS}, at most {MAX_SUBSTEPS}); "
                        "the winner is checked with CVODES at rtol 1e-10")
    p.add_argument("--robust-substeps", type=substeps_type, default=ROBUST_SUBSTEPS, metavar="N",
                   help=f"RK4 steps per sample while tuning the robust sets (default {ROBUST_SUBSTEPS}); their "
                        "answer is re-checked on every member with --substeps")
    p.add_argument("--horizon", type=horizon_type, default=None, metavar="SECONDS",
                   help=f"simulated time [s], a whole number of samples, at most {MAX_TUNING_SAMPLES} samples "
                        "(default: the scenario's)")
    p.add_argument("--runs", "--starts", dest="runs", type=starts_type, default=DEFAULT_RUNS, metavar="N",
                   help=f"independent global runs per gain set (default {DEFAULT_RUNS}; the robust sets use "
                        f"min(N, {ROBUST_RUNS['pd']}) for PD, min(N, {ROBUST_RUNS['adrc']}) for ADRC; ADRC's "
                        "tuned_b0 and robust also start from its tuned winner)")
    p.add_argument("--evals", type=int_in(1, MAX_EVALS), default=None, metavar="N",
                   help="simulations per global run (default: PD 600, ADRC 8000; the robust sets get half of "
                        "it (PD) or a quarter (ADRC))")
    p.add_argument("--seed", type=seed_type, default=0,
                   help=f"seed of every randomised part, an integer 0 .. {SEED_MAX} (default 0)")
    p.add_argument("--max-iter", type=max_iter_type, default=None, metavar="N",
                   help=f"SLSQP iterations per answer, a hard limit (default: PD 200, ADRC 600; robust sets: per "
                        f"scenario-exchange round, default {ROBUST_MAX_ITER})")
    p.add_argument("--free", default="", metavar="NAME[,NAME]",
                   help="also tune these gains (ADRC's b0 is fixed at Table II's value unless freed)")
    p.add_argument("--bounds", default=None, metavar="NAME=LO:HI,...",
                   help="search box of named gains (absolute values, 0 < LO < HI; see tuning.space)")
    p.add_argument("--pressure-margin", type=_margin_fraction, default=None, metavar="FRACTION",
                   help="keep P1, P2 within [Pr + f (Ps-Pr), Ps - f (Ps-Pr)] (default 0)")
    p.add_argument("--stroke-margin", type=_nonneg_float, default=None, metavar="MM",
                   help="keep |y| <= V0/A1 - margin [mm] (default 0)")
    p.add_argument("--current-limit", type=_positive_float("current [A]"), default=None, metavar="AMPS",
                   help="keep max |i| <= limit (default: none)")
    p.add_argument("--robust", default="practical", metavar="NAME|FILE.toml",
                   help="uncertainty set of the robust gain sets (default: the built-in 'practical')")
    p.add_argument("--robust-objective", choices=("worst", "mean"), default="worst",
                   help="robust objective over the set: worst-case (default) or mean MAE")
    p.add_argument("--ks-rho", type=_positive_float("number"), default=KS_RHO, metavar="RHO",
                   help=f"sharpness of the KS path-constraint aggregate (default {KS_RHO:g})")
    p.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                   help="local worker processes of the batch evaluations (default: all cores)")
    p.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                   help="evaluate batches on a Dask cluster (also $EHSS_DASK_SCHEDULER)")
    p.add_argument("--no-compile", action="store_true", help="use CasADi's virtual machine, no C compiler")
    p.add_argument("--out", default="results", metavar="DIR", help="output directory (default: results/)")
    p.add_argument("--json", default=None, metavar="-", help="'-': also print the report JSON on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def free_gains(controller: str, extra) -> tuple[str, ...]:
    """Tuned gains: all but b0, plus the freed ones (controller order)."""
    names = GAIN_NAMES[controller]
    free = {n for n in names if n != "b0"} | {n for n in extra if n in names}
    return tuple(n for n in names if n in free)


def _margins(args, base: DesignMargins | None = None) -> DesignMargins:
    base = base or DesignMargins()
    return DesignMargins(
        pressure=base.pressure if args.pressure_margin is None else args.pressure_margin,
        stroke_mm=base.stroke_mm if args.stroke_margin is None else args.stroke_margin,
        current_limit=base.current_limit if args.current_limit is None else args.current_limit)


def prepare(args) -> dict:
    scenario = load_scenario(args.scenario)
    if args.overrides:
        from ehss_sym.overrides import apply_overrides, parse_overrides
        scenario = apply_overrides(scenario, parse_overrides(args.overrides))
    if args.horizon is not None:
        scenario = scenario.with_horizon(args.horizon)
    controllers = CONTROLLERS if args.controller == "both" else (args.controller,)
    extra = [n.strip() for n in args.free.split(",") if n.strip()]
    allowed = sorted({n for c in controllers for n in GAIN_NAMES[c]})
    for k, n in enumerate(extra):
        if n not in allowed:
            raise InputError(f"--free: unknown gain {n!r} (allowed: {', '.join(allowed)})")
        if n in extra[:k]:
            raise InputError(f"--free: {n!r} given twice")
    labels = [s.strip() for s in args.sets.split(",") if s.strip()]
    for k, s in enumerate(labels):
        if s not in SETS:
            raise InputError(f"--sets: unknown gain set {s!r} (allowed: {', '.join(SETS)})")
        if s in labels[:k]:
            raise InputError(f"--sets: {s!r} given twice")
    if not labels:
        raise InputError(f"--sets: name at least one gain set (allowed: {', '.join(SETS)})")
    check_run_size(scenario, "rk", args.substeps, MAX_TUNING_SAMPLES, "a tuning run")
    if args.json not in (None, "-"):
        raise InputError(f"--json {args.json!r}: only '-' is allowed (the files go to --out)")
    check_output_set(args.out, TABLE_FILES, "--out")  # a directory; no special or read-only file in the set
    margins = _margins(args)
    margins.stroke_limit(scenario.params)
    bounds = parse_bounds(args.bounds, controllers)
    uset = None
    if "robust" in labels:
        from .uncertainty import load_uncertainty
        uset = load_uncertainty(args.robust)
        _margins(args, uset.margins).stroke_limit(scenario.params)
    for c in controllers:
        loop_config(scenario, c, args.mode, "rk", args.substeps)
    from ehss_sym.executor import get_executor
    executor = get_executor(args.workers, args.scheduler)
    return {"scenario": scenario, "controllers": controllers, "extra": extra, "labels": labels,
            "margins": margins, "bounds": bounds, "uncertainty": uset, "executor": executor}


def gain_set(scenario: Scenario, cfg, label: str, gains: list[float], margins: DesignMargins) -> dict:
    """One entry of ``gain_sets``: exact re-simulation (RK4 with ``cfg.substeps`` per sample, recorded as
    ``substeps``), spectral radius and stability margins."""
    ctrl = cfg.controller
    g = gains_from_vector(ctrl, gains)
    r = simulate(scenario, ctrl, g, cfg.mode, "rk", substeps=cfg.substeps)
    rho = spectral_radius_or_none(scenario, ctrl, gains, cfg.substeps)
    entry = {"controller": ctrl, "label": label, "gains": gains_dict(g), "substeps": cfg.substeps,
             "mae_mm": r.metrics.mae_mm,
             "steady_mae_mm": r.metrics.steady_mae_mm, "lag_ms": r.metrics.lag_ms, "status": r.status,
             "stop_time_s": r.domain.stop_time_s, "spectral_radius": rho, "design_margins": margins.as_dict()}
    entry["margins"] = stability_margins(scenario, ctrl, gains)
    return entry


def stability_margins(scenario: Scenario, controller: str, gains) -> dict | None:
    """Gain/phase/delay margins and Ms of the loop broken at the valve (python-control), if available."""
    try:
        from ehss_sym.control_export import loop_margins
    except ImportError:
        return None
    try:
        return loop_margins(scenario, controller, gains)
    except (ImportError, InputError, ValueError, np.linalg.LinAlgError):
        return None


def _robust_members(scenario: Scenario, uset, seed: int):
    """The nominal plant, the set's corners, ``ROBUST_SAMPLES`` seeded draws, then its moves (nominal plant
    and corners on each move: ``tuning.uncertainty.move_members``)."""
    from .uncertainty import corners, move_members, sample
    check = corners(scenario, uset) + sample(scenario, uset, ROBUST_SAMPLES, seed) + move_members(scenario, uset)
    return (scenario,) + tuple(check)


def spectral_radius_or_none(scenario: Scenario, ctrl: str, gains, substeps: int) -> float | None:
    """The sampled loop's spectral radius, or None where the linearisation is not finite (e.g. the
    paper's gains on beta = 1e300: the Jacobian overflows; the run itself reports ``diverged``)."""
    try:
        rho = loop_spectral_radius(scenario, ctrl, gains, substeps)
    except (np.linalg.LinAlgError, RuntimeError, FloatingPointError):
        return None
    return rho if np.isfinite(rho) else None


def run(args, prep, log) -> dict:
    sc = prep["scenario"]
    t_start = time.perf_counter()
    gain_sets, searches, flags = {}, {}, []
    tasks = []
    for ctrl in prep["controllers"]:
        cfg = loop_config(sc, ctrl, args.mode, "rk", args.substeps)
        paper = gains_vector(default_gains(ctrl))
        gain_sets[ctrl] = [gain_set(sc, cfg, "paper", paper, DesignMargins())]
        evals = args.evals or DEFAULT_EVALS[ctrl]
        for label in prep["labels"]:
            if label == "tuned_b0" and ctrl != "adrc":
                continue
            free = free_gains(ctrl, prep["extra"] + (["b0"] if label == "tuned_b0" else []))
            space = SearchSpace.build(ctrl, free, paper, prep["bounds"][ctrl])
            robust = label == "robust"
            margins = _margins(args, prep["uncertainty"].margins) if robust else prep["margins"]
            members = _robust_members(sc, prep["uncertainty"], args.seed) if robust else (sc,)
            if robust:
                kept = fitting_moves(sc, prep["uncertainty"])
                for d, T in (mv for mv in prep["uncertainty"].moves if mv not in kept):
                    log(f"[{label} {ctrl}] move [{d:g} m, {T:g} s] of set {prep['uncertainty'].name!r} left out: it "
                        f"does not leave {HOLD_MIN:g} s of the {sc.horizon:g} s horizon to stand still")
            runs = min(args.runs, ROBUST_RUNS[ctrl]) if robust else args.runs
            ev = max(1, int(evals * ROBUST_EVALS_FACTOR[ctrl])) if robust else evals
            max_iter = args.max_iter or (ROBUST_MAX_ITER if robust else DEFAULT_MAX_ITER[ctrl])
            tune_cfg = loop_config(sc, ctrl, args.mode, "rk", args.robust_substeps) if robust else cfg
            start = f"{ctrl}/{label}" in FROM_TUNED and "tuned" in prep["labels"]
            log(f"[{label} {ctrl}] tuning {', '.join(space.free)} over {len(members)} plant(s), margins "
                f"{margins.as_dict()}: {runs} global run(s) of {ev} simulations"
                + ("" if not start else ", and a start from the tuned winner" if robust
                   else ", and two starts from the tuned winner (a local phase, the per-sample stage)"))
            tasks.append(TuneTask(label, space, tune_cfg, tuple(members), margins, runs, args.seed, ev, max_iter,
                                  args.robust_objective if robust else "single", compiled=not args.no_compile,
                                  ks_rho=args.ks_rho, check_cfg=cfg,
                                  start_from="tuned" if start else None))
    # every set's runs share the workers (one map); the sets' answers do not depend on it
    for task, res in zip(tasks, tune_many(tasks, prep["executor"], log)):
        ctrl, label, space, margins, members = task.cfg.controller, task.label, task.space, task.margins, task.members
        searches[f"{ctrl}/{label}"] = {
            "free": list(space.free), "bounds": space.as_dict(), "design_margins": margins.as_dict(),
            "members": len(members), "work_s": round(res.work_s, 2),
            "global_runs": [{"run": g.run + 1, "seed": g.seed, "best_fitness_mm": g.best_fitness,
                             "generations": g.generations, "evaluations": g.evaluations, "stop": g.stop}
                            for g in res.global_runs],
            "answers": [a.as_dict(ctrl) for a in res.answers]}
        flags += [f"{ctrl}: {f}" for f in res.flags]
        if res.best is None:
            continue
        b = res.best
        # an answer of the per-sample stage is exact on its own, finer loop (tuning.tuner._path_polish)
        loop = task.check_cfg if b.substeps is None else replace(task.check_cfg, substeps=b.substeps)
        entry = gain_set(sc, loop, label, b.gains, margins)
        cert = b.certificate.as_dict()
        entry.update(certificate={k: cert[k] for k in ("converged", "optimality", "tolerance", "method",
                                                       "iterations", "probe", "path", "resolved")
                                  if cert[k] is not None},
                     termination=cert["reason"], ks_gap=b.ks_gap, free=list(space.free),
                     agreement={"runs": len(res.global_runs), "within_0.5%": res.agreement}, found_by=b.name,
                     check=b.check)
        if label == "robust":
            worst = (b.check or {}).get("members_worst_mae_mm", b.worst_mae_mm)  # with --substeps, as mae_mm
            entry.update(worst_mae_mm=worst, nominal_mae_mm=entry["mae_mm"],
                         uncertainty_set=prep["uncertainty"].name, robust_objective=args.robust_objective,
                         check_members=len(members) - 1, active_members=len(b.active_members),
                         moves=[list(mv) for mv in fitting_moves(sc, prep["uncertainty"])])
        gain_sets[ctrl].append(entry)
    gain_sets = [s for ctrl in prep["controllers"] for s in gain_sets[ctrl]]
    bound_mm = 1e3 * stroke_bound_closed_form(sc)
    for s in gain_sets:
        if s["label"] != "paper" and s["mae_mm"] is not None and s["mae_mm"] < bound_mm * (1 - 1e-6):
            flags.append(f"{s['controller']}: {s['label']} MAE {s['mae_mm']:.4f} mm is below the stroke bound "
                         f"{bound_mm:.4f} mm: a bug")
    uset = prep["uncertainty"]
    report = {
        "settings": {"scenario": sc.name, "controllers": list(prep["controllers"]), "sets": prep["labels"],
                     "mode": args.mode, "integrator": "rk", "substeps": args.substeps,
                     "robust_substeps": args.robust_substeps, "horizon_s": sc.horizon,
                     "runs": args.runs, "evals": args.evals, "seed": args.seed, "max_iter": args.max_iter,
                     "free_extra": prep["extra"], "design_margins": prep["margins"].as_dict(),
                     "uncertainty_set": None if uset is None else uset.as_dict(),
                     "robust_objective": args.robust_objective, "ks_rho": args.ks_rho,
                     "smoothing_eps_m": EPS_M},
        "scenario": sc.as_dict(),
        "stroke_bound_mm": bound_mm,
        "gain_sets": gain_sets,
        "searches": searches,
        "flags": flags,
        "versions": versions(),
        "wall_time_s": round(time.perf_counter() - t_start, 2),
    }
    attach_limit_ratios(report, os.path.join(args.out, "limit.json"))
    return report


def main(argv: list[str] | None = None) -> int:
    args, status = build_parser().parse_or_status(argv)
    if args is None:
        return status

    # picklable, so the tuner's worker processes report their progress too
    log = PrintLog(None if args.quiet else "stderr" if args.json == "-" else "stdout")

    def body() -> None:
        prep = prepare(args)
        report = run(args, prep, log)
        json_text(report)  # fails before any file is replaced
        paths = write_tables(report, args.out)
        if not args.quiet:
            log(markdown_text(report))
            log("wrote " + ", ".join(paths))
        if args.json == "-":
            sys.stdout.write(json_text(report))

    return run_guarded(PROG, body, debug_enabled(), "interrupted, nothing written")


if __name__ == "__main__":
    raise SystemExit(main())
