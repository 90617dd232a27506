"""``python -m tuning.limit``: the best MAE any controller can reach on the plant (optimal control).

For each design profile (``paper``: the validity domain only; ``practical``: 5 % pressure and 5 mm
stroke margins; or the margins given by options) the open-loop optimal control problem of
``tuning.ocp`` is solved over the held currents from several warm starts (``--warm``: the
trajectories of gain sets of ``tuned_gains.json``, by default the tuned PD and the two nominal
ADRC sets; PD Kp = 47.7, Kd = 14.7 if none is there), and each optimal current is re-simulated with
CVODES at rtol 1e-10 on the exact plant. IPOPT does not converge on the paper scenario in the
default budget, and where it stops depends on the warm start (measured: 45.0 and 56.7 mm from two PD
sets 0.2 % apart), so the best verified answer over the warm starts is kept and every one is listed.
The reported limit is the re-simulated MAE; it counts (status ``verified``) only if that run stays
inside the domain and the margins and agrees with the NLP's MAE to 0.5 %. The warm starts run side by
side (``--workers``); the answer does not depend on how many. Writes ``limit.json`` and
``figures/limit.png`` to ``--out``.

Exit status: 0 done (whatever the verification says: the JSON says it); 2 bad input (one line,
nothing written); 1 internal failure; 130 interrupted.
"""
from __future__ import annotations

import json
import os
import sys
import time
from dataclasses import asdict, replace

import numpy as np

from ehss_sym.cli import MAX_TUNING_SAMPLES, _positive_float, _positive_int, check_run_size, debug_enabled
from ehss_sym.errors import InputError
from ehss_sym.gains import make_gains
from ehss_sym.io import OneLineArgumentParser, json_text, run_guarded, write_atomic
from ehss_sym.margins import PROFILES, DesignMargins
from ehss_sym.progress import PrintLog
from ehss_sym.provenance import versions
from ehss_sym.scenario import PRESETS, Scenario, load_scenario
from ehss_sym.simulation import simulate

from .limits import stroke_bound_samples
from .ocp import OCPResult, OCPSettings, simulate_open_loop, solve_limit

PROG = "limit"
AGREEMENT_RTOL = 5e-3
"""The NLP's MAE and the CVODES re-simulation must agree to 0.5 % for the limit to count."""
FALLBACK_PD = {"Kp": 47.7, "Kd": 14.7}
"""Warm-start PD gains when ``tuned_gains.json`` has no tuned PD set."""
DEFAULT_CURRENT_CAP = 100.0
"""|i| bound [A] of the NLP where the profile has no current limit: without it IPOPT wanders to
hundreds of A and fails; the tuned PD peaks at 73 A. The JSON says whether it is active."""
DEFAULT_MAX_ITER = 300
DEFAULT_ROUNDS = 2
DEFAULT_WARM = ("pd/tuned", "adrc/tuned", "adrc/tuned_b0")
"""Warm starts (``controller/label`` of tuned_gains.json) tried for every profile."""


def build_parser() -> OneLineArgumentParser:
    p = OneLineArgumentParser(prog=PROG, usage="python -m tuning.limit [options]", allow_abbrev=False,
                              description="The best MAE any controller can reach on the plant: open-loop optimal "
                                          "control of the held current, verified by CVODES; writes limit.json.",
                              epilog="exit status: 0 done; 2 bad input (one line, nothing written); 1 internal "
                                     "failure; 130 interrupted.")
    p.add_argument("--scenario", default="paper", metavar="NAME|FILE.toml",
                   help=f"a preset ({', '.join(sorted(PRESETS))}) or a TOML file (default: paper)")
    p.add_argument("--profile", choices=tuple(PROFILES) + ("both",), default="both",
                   help="design margins (default: both profiles); --*-margin/--current-limit override")
    p.add_argument("--pressure-margin", type=float, default=None, metavar="FRACTION")
    p.add_argument("--stroke-margin", type=float, default=None, metavar="MM")
    p.add_argument("--current-limit", type=_positive_float("number of A"), default=None, metavar="A")
    p.add_argument("--horizon", type=_positive_float("number of seconds"), default=None, metavar="SECONDS",
                   help="horizon [s], a whole number of samples (default: the scenario's)")
    p.add_argument("--max-iter", type=_positive_int, default=DEFAULT_MAX_ITER, metavar="N",
                   help=f"IPOPT iterations (default {DEFAULT_MAX_ITER})")
    p.add_argument("--rounds", type=_positive_int, default=DEFAULT_ROUNDS, metavar="N",
                   help=f"IPOPT runs, each continuing the last from its multipliers while not converged "
                        f"(default {DEFAULT_ROUNDS})")
    p.add_argument("--tuned", default=None, metavar="FILE",
                   help="tuned_gains.json for the warm start and the ratios (default: OUT/tuned_gains.json)")
    p.add_argument("--warm", default=",".join(DEFAULT_WARM), metavar="CTRL/LABEL,...",
                   help=f"gain sets of the tuned gains file whose trajectories warm-start IPOPT, the best verified "
                        f"answer kept (default {','.join(DEFAULT_WARM)}; missing ones are skipped)")
    p.add_argument("--workers", type=_positive_int, default=None, metavar="N",
                   help="warm starts solved side by side in N processes (default: all cores)")
    p.add_argument("--no-figure", action="store_true", help="do not draw figures/limit.png")
    p.add_argument("--out", default="results", metavar="DIR", help="output directory (default: results/)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def resolve_profiles(args) -> dict[str, DesignMargins]:
    names = tuple(PROFILES) if args.profile == "both" else (args.profile,)
    out = {}
    for name in names:
        m = PROFILES[name]
        over = {}
        if args.pressure_margin is not None:
            over["pressure"] = args.pressure_margin
        if args.stroke_margin is not None:
            over["stroke_mm"] = args.stroke_margin
        if args.current_limit is not None:
            over["current_limit"] = args.current_limit
        out[name if not over else f"{name}+custom"] = replace(m, **over) if over else m
    return out


def read_tuned(path: str | None) -> dict | None:
    if path is None or not os.path.isfile(path):
        return None
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except (OSError, ValueError) as exc:
        raise InputError(f"tuned gains file {path!r} cannot be read: {exc}") from None


def gain_set_entries(tuned: dict | None) -> list[dict]:
    """(controller, label, gains, mae_mm, status, horizon, substeps) of every gain set in a ``tuned_gains.json``."""
    if not tuned:
        return []
    return [{"controller": s["controller"], "label": s["label"], "gains": s["gains"], "mae_mm": s.get("mae_mm"),
             "status": s.get("status"), "horizon_s": tuned.get("settings", {}).get("horizon_s"),
             "substeps": s.get("substeps")}
            for s in tuned.get("gain_sets", [])]


def parse_warm(text: str) -> list[tuple[str, str]]:
    """``--warm``: comma-separated ``controller/label`` names."""
    out = []
    for item in (t.strip() for t in text.split(",")):
        ctrl, _, label = item.partition("/")
        if ctrl not in ("pd", "adrc") or not label:
            raise InputError(f"--warm: {item!r} is not CONTROLLER/LABEL with CONTROLLER pd or adrc "
                             "(e.g. pd/tuned,adrc/tuned_b0)")
        if (ctrl, label) in out:
            raise InputError(f"--warm: {item!r} given twice")
        out.append((ctrl, label))
    return out


def warm_starts(tuned: dict | None, names: list[tuple[str, str]]) -> list[dict]:
    """The named gain sets of ``tuned`` (controller, label, gains, and ``substeps``: the RK4 steps per sample
    their tuning numbers come from, if recorded) in the order given; the fallback PD if none of them is there."""
    sets = {(s["controller"], s["label"]): s for s in gain_set_entries(tuned)}
    found = [{"controller": c, "label": lab, "gains": dict(sets[(c, lab)]["gains"]),
              "substeps": sets[(c, lab)]["substeps"]} for c, lab in names if (c, lab) in sets]
    return found or [{"controller": "pd", "label": "fallback", "gains": dict(FALLBACK_PD)}]


def nlp_margins(m: DesignMargins) -> tuple[DesignMargins, bool]:
    """The margins the NLP uses: the profile's, with ``DEFAULT_CURRENT_CAP`` where it has no limit."""
    if m.current_limit is None:
        return replace(m, current_limit=DEFAULT_CURRENT_CAP), True
    return m, False


def judge(sc: Scenario, margins: DesignMargins, res: OCPResult):
    """CVODES re-simulation of ``res.current`` on the exact plant and the reasons it does not count."""
    check = simulate_open_loop(sc, res.current, margins)
    agree = None if check.mae_mm is None else abs(check.mae_mm - res.mae_mm) / res.mae_mm
    reasons = []
    if not check.margins_hold:
        reasons.append(f"re-simulation {check.domain.status}, margin violations {check.margin_violation}")
    if agree is None or agree > AGREEMENT_RTOL:
        reasons.append(f"NLP and CVODES MAE differ by {agree if agree is None else f'{agree:.3%}'}")
    return check, reasons


def round_entry(res: OCPResult, check, reasons: list) -> dict:
    return {"status": res.status, "iterations": res.iterations, "wall_time_s": round(res.wall_s, 2),
            "mae_mm": res.mae_mm, "verified_mae_mm": check.mae_mm, "verified": not reasons}


def solve_profile(sc: Scenario, margins: DesignMargins, start: dict, settings: OCPSettings, log,
                  rounds: int = 1) -> tuple[dict, OCPResult, object]:
    """From the trajectory of the gain set ``start`` (controller, label, gains): solve, then (up to
    ``rounds`` - 1 times, while IPOPT has not converged) continue from the last point with its
    multipliers; every round is re-simulated with CVODES and judged, and the best verified round is
    kept (else the lowest NLP MAE, reported ``not_verified``)."""
    m_nlp, capped = nlp_margins(margins)
    ctrl, gains = start["controller"], start["gains"]
    # the set's trajectory on the loop its numbers come from if that is finer (its `substeps`, e.g. RK4 x32 for
    # an answer of the tuner's per-sample stage): near the stroke end RK4 x8 is off CVODES by up to 0.4 of
    # Ps - Pr in pressure there, and the collocation NLP is warm-started from a trajectory, not from RK4's error
    warm_substeps = max(settings.substeps, start.get("substeps") or 0)
    warm = simulate(sc, ctrl, gains, integrator="rk", substeps=warm_substeps)
    if warm.domain.stop_index is not None:
        log(f"  warm start {ctrl} {start['label']} stops at {warm.domain.stop_time_s} s ({warm.status}); "
            "the rest is held")
    WX = np.column_stack([warm.y, warm.v, warm.P1, warm.P2])
    cur = np.zeros(sc.n_samples)
    cur[: len(warm.current)] = np.clip(warm.current, -m_nlp.current_limit, m_nlp.current_limit)
    res = solve_limit(sc, m_nlp, cur, WX, settings)
    check, reasons = judge(sc, margins, res)
    log(f"  IPOPT {res.status} after {res.iterations} iterations, {res.wall_s:.1f} s; NLP MAE {res.mae_mm:.4f} mm; "
        f"CVODES {check.mae_mm} mm, {'verified' if not reasons else 'not verified'}")
    rounds_log = [round_entry(res, check, reasons)]
    best = (res, check, reasons)
    total_iter, total_wall = res.iterations, res.wall_s
    for _ in range(rounds - 1):
        if res.success:
            break
        res = solve_limit(sc, m_nlp, res.current, settings=settings, warm_w=res.w, warm_lam=res.lam)
        check, reasons = judge(sc, margins, res)
        total_iter, total_wall = total_iter + res.iterations, total_wall + res.wall_s
        log(f"  next round (warm start with multipliers): IPOPT {res.status} after {res.iterations} iterations, "
            f"{res.wall_s:.1f} s; NLP MAE {res.mae_mm:.4f} mm; CVODES {check.mae_mm} mm, "
            f"{'verified' if not reasons else 'not verified'}")
        rounds_log.append(round_entry(res, check, reasons))
        # keep the best verified round (a later round may exploit the discretisation and fail the check)
        if (not reasons and (best[2] or check.mae_mm < best[1].mae_mm)) or (best[2] and reasons
                                                                              and res.mae_mm < best[0].mae_mm):
            best = (res, check, reasons)
    res, check, reasons = best
    res.iterations, res.wall_s = total_iter, total_wall
    agree = None if check.mae_mm is None else abs(check.mae_mm - res.mae_mm) / res.mae_mm
    status = "verified" if not reasons else "not_verified"
    log(f"  kept: NLP MAE {res.mae_mm:.4f} mm, CVODES {check.mae_mm} mm ({check.domain.status}); {status}")
    n_active = {k: len(v) for k, v in res.active.items()}
    entry = {
        "mae_mm": res.mae_mm,
        "verified_mae_mm": check.mae_mm,
        "status": status,
        "reason": "; ".join(reasons) or f"domain and margins hold; agreement {agree:.2e} <= {AGREEMENT_RTOL}",
        "relative_difference": agree,
        "verification": {"integrator": "cvodes", "rtol": 1e-10, "atol": 1e-10, "domain_status": check.domain.status,
                         "margin_violation": check.margin_violation},
        "solver": {"name": "ipopt", "status": res.status, "success": res.success, "iterations": res.iterations,
                   "wall_time_s": round(res.wall_s, 2), "hessian": settings.hessian, "rounds": rounds_log},
        "margins": margins.as_dict(),
        "nlp_current_cap_a": DEFAULT_CURRENT_CAP if capped else None,
        "current_cap_active_samples": n_active["current"],
        "active_samples": n_active,
        "horizon_s": sc.horizon,
        "fs": sc.fs,
        "max_abs_current_a": float(np.max(np.abs(res.current))),
        "warm_start": {"controller": ctrl, "label": start["label"], "gains": gains, "mae_mm": warm.metrics.mae_mm,
                       "status": warm.status, "substeps": warm_substeps},
        "current": [float(x) for x in res.current],
    }
    return entry, res, check


def _solve_item(item) -> tuple[dict, OCPResult, object]:
    """Executor task: one profile from one warm start (BLAS held to one thread: same numbers anywhere)."""
    from threadpoolctl import threadpool_limits

    sc, name, margins, start, settings, rounds, log = item
    say = log or (lambda msg: None)
    tag = f"[{name} from {start['controller']}/{start['label']}]"
    with threadpool_limits(limits=1):
        return solve_profile(sc, margins, start, settings, lambda msg: say(f"{tag} {msg.strip()}"), rounds)


def _rank(out) -> tuple:
    """Verified answers first, the lowest re-simulated MAE first; then the lowest NLP MAE."""
    entry = out[0]
    if entry["status"] == "verified":
        return (0, entry["verified_mae_mm"])
    return (1, entry["mae_mm"])


def _start_summary(entry: dict) -> dict:
    w = entry["warm_start"]
    return {"controller": w["controller"], "label": w["label"], "warm_mae_mm": w["mae_mm"], "warm_substeps": w["substeps"],
            "mae_mm": entry["mae_mm"], "verified_mae_mm": entry["verified_mae_mm"], "status": entry["status"],
            "ipopt_status": entry["solver"]["status"], "iterations": entry["solver"]["iterations"]}


def main(argv: list[str] | None = None) -> int:
    args, status = build_parser().parse_or_status(argv)
    if args is None:
        return status

    log = PrintLog(None if args.quiet else "stdout")

    def body() -> None:
        if not os.path.isdir(args.out):
            raise InputError(f"--out {args.out!r} is not an existing directory")
        if not os.access(args.out, os.W_OK | os.X_OK):
            raise InputError(f"--out {args.out!r} is not writable")
        sc = load_scenario(args.scenario)
        if args.horizon is not None:
            sc = sc.with_horizon(args.horizon)
        check_run_size(sc, "cvodes", 1, MAX_TUNING_SAMPLES, "an optimal-control run")
        profiles = resolve_profiles(args)
        for m in profiles.values():
            if sc.has_chambers:
                m.stroke_limit(sc.params)
        tuned = read_tuned(args.tuned or os.path.join(args.out, "tuned_gains.json"))
        starts = warm_starts(tuned, parse_warm(args.warm))
        for st in starts:
            make_gains(st["controller"], st["gains"])
        settings = OCPSettings(max_iter=args.max_iter)
        from ehss_sym.executor import get_executor

        executor = get_executor(args.workers)
        t0 = time.perf_counter()
        out_profiles, results = {}, {}
        items = [(name, k) for name in profiles for k in range(len(starts))]
        for name in profiles:
            log(f"profile '{name}' ({profiles[name].as_dict()}), scenario '{sc.name}', horizon {sc.horizon:g} s, "
                f"warm starts {', '.join(st['controller'] + '/' + st['label'] for st in starts)}")
        task_log = log if isinstance(log, PrintLog) and not args.quiet else None
        solved = executor.map(_solve_item, [(sc, n, profiles[n], starts[k], settings, args.rounds, task_log)
                                            for n, k in items])
        for name in profiles:
            tried = [out for (n, _), out in zip(items, solved) if n == name]
            entry, res, check = min(tried, key=_rank)
            entry["warm_starts"] = [_start_summary(e) for e, _, _ in tried]
            log(f"profile '{name}': kept the answer from {entry['warm_start']['controller']}/"
                f"{entry['warm_start']['label']}: CVODES {entry['verified_mae_mm']} mm, {entry['status']}")
            out_profiles[name] = entry
            results[name] = (res, check, profiles[name])
        sets = gain_set_entries(tuned)
        same = tuned is not None and tuned.get("settings", {}).get("horizon_s") == sc.horizon and \
            tuned.get("settings", {}).get("scenario") == sc.name
        for s in sets:
            # a run that stopped (invalid, diverged) has no MAE over the horizon: no ratio
            finished = s["status"] in ("ok", "left_domain")
            s["ratio_to_limit"] = {name: (s["mae_mm"] / e["verified_mae_mm"]
                                          if same and finished and s["mae_mm"] is not None and e["verified_mae_mm"]
                                          else None)
                                   for name, e in out_profiles.items()}
        report = {
            "scenario": sc.name,
            "horizon_s": sc.horizon,
            "fs": sc.fs,
            "command": "python -m tuning.limit" + " ".join([""] + list(sys.argv[1:] if argv is None else argv)),
            "stroke_bound_mm": 1e3 * stroke_bound_samples(sc) if sc.has_chambers else None,
            "settings": asdict(settings) | {"agreement_rtol": AGREEMENT_RTOL},
            "method": "Radau IIA direct collocation (3 points per 1 ms sample) of the plant with the valve switch "
                      "smoothed (tanh, width switch_a A) and the root smoothed (d = sqrt_smoothing_pa Pa); slack form "
                      "of the exact MAE; IPOPT with the exact Hessian; the optimal held current re-simulated with "
                      "CVODES (rtol 1e-10) on the exact plant, which removes both smoothings from the reported limit",
            "profiles": out_profiles,
            "gain_sets": sets,
            "gain_sets_comparable": same,
            "versions": versions(),
            "wall_time_s": round(time.perf_counter() - t0, 1),
        }
        data = json_text(report)
        if not args.no_figure:
            from .figures_limit import limit_figure

            fig_dir = os.path.join(args.out, "figures")
            os.makedirs(fig_dir, exist_ok=True)
            limit_figure(sc, results, tuned, os.path.join(fig_dir, "limit.png"))
        write_atomic(os.path.join(args.out, "limit.json"), data)
        log(f"wrote {os.path.join(args.out, 'limit.json')} in {report['wall_time_s']} s")

    return run_guarded(PROG, body, debug_enabled())


if __name__ == "__main__":
    raise SystemExit(main())
