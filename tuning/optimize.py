"""``python -m tuning.optimize``: tune PD and ADRC gains for the minimum MAE inside the domain.

For each controller: the paper's gains are simulated, a multi-start local search
(``tuning.search``) minimises the smooth MAE surrogate with exact CasADi gradients subject
to the validity domain, the best feasible result is re-simulated exactly and checked with
the other integrator, and ``tuned_gains.{json,csv,md,tex}`` are written to ``--out``.

Exit status: 0 done (even if no tuned gains were found: the report says so); 2 bad input
(one line, nothing written); 1 internal failure; 130 interrupted (nothing written).
"""
from __future__ import annotations

import platform
import sys
import time

import casadi
import numpy as np
import scipy

from ehss_sym.cli import (MAX_ITER, MAX_STARTS, MAX_SUBSTEPS, MAX_TUNING_SAMPLES, RTOL_MAX, RTOL_MIN, SEED_MAX,
                          check_run_size, debug_enabled, horizon_type, max_iter_type, rtol_type, seed_type,
                          starts_type, substeps_type)
from ehss_sym.closedloop import LoopConfig
from ehss_sym.controllers import MODES
from ehss_sym.errors import InputError
from ehss_sym.gains import CONTROLLERS, GAIN_NAMES, default_gains, gains_dict, gains_from_vector, gains_vector
from ehss_sym.integrators import DEFAULT_RTOL, INTEGRATORS
from ehss_sym.io import OneLineArgumentParser, check_output_set, json_text, run_guarded
from ehss_sym.linearize import loop_spectral_radius
from ehss_sym.scenario import PRESETS, Scenario, load_scenario
from ehss_sym.simulation import loop_config, simulate

from .limits import stroke_bound_closed_form
from .objective import EPS_M, TuningProblem
from .search import make_starts, multistart
from .tables import TABLE_FILES, markdown_text, write_tables

PROG = "optimize"
DEFAULT_STARTS = 6
DEFAULT_MAX_ITER = 150
TUNING_SUBSTEPS = 8
"""RK4 steps per sample while tuning. Tuned loops ride the pressure bounds, where the valve term's
sqrt has an unbounded derivative: with 4 substeps a longer search exploits the RK4 error (the
winner then fails the 1e-4 CVODES check) and PD stalls at 111.97-112.03 mm; with 8 every PD
start reaches 111.9377 mm (measured on the paper scenario)."""


def build_parser() -> OneLineArgumentParser:
    p = OneLineArgumentParser(
        prog=PROG, usage="python -m tuning.optimize [options]", allow_abbrev=False,
        description="Tune PD and ADRC gains for the minimum MAE inside the model's validity domain, with "
                    "exact CasADi gradients through the simulated closed loop; write tuned_gains.* tables.",
        epilog="exit status: 0 done; 2 bad input (one line, nothing written); 1 internal failure; "
               "130 interrupted (nothing written).")
    p.add_argument("--scenario", default="paper", metavar="NAME|FILE.toml",
                   help=f"a preset ({', '.join(sorted(PRESETS))}) or a TOML file (default: paper)")
    p.add_argument("--controller", choices=CONTROLLERS + ("both",), default="both", help="default: both")
    p.add_argument("--mode", choices=MODES, default="sampled", help="R9 (default: sampled)")
    p.add_argument("--integrator", choices=INTEGRATORS, default="rk",
                   help=f"integrator of the tuning runs: rk (RK4, --substeps per sample, default "
                        f"{TUNING_SUBSTEPS}) or cvodes (--rtol, default {DEFAULT_RTOL:g}); the winner is checked "
                        "with the other one at tight tolerance (default: rk)")
    p.add_argument("--substeps", type=substeps_type, default=TUNING_SUBSTEPS, metavar="N",
                   help=f"RK4 steps per sample, 1 .. {MAX_SUBSTEPS} (default {TUNING_SUBSTEPS})")
    p.add_argument("--rtol", type=rtol_type, default=DEFAULT_RTOL, metavar="X",
                   help=f"CVODES relative tolerance, {RTOL_MIN:g} .. {RTOL_MAX:g} (default {DEFAULT_RTOL:g})")
    p.add_argument("--horizon", type=horizon_type, default=None, metavar="SECONDS",
                   help=f"simulated time [s], a whole number of samples, at most {MAX_TUNING_SAMPLES} samples "
                        "(default: the scenario's)")
    p.add_argument("--starts", type=starts_type, default=DEFAULT_STARTS, metavar="N",
                   help=f"starts per controller: the paper's gains, a grid, then seeded random draws "
                        f"(1 .. {MAX_STARTS}; default {DEFAULT_STARTS})")
    p.add_argument("--seed", type=seed_type, default=0,
                   help=f"seed of the random starts, an integer 0 .. {SEED_MAX} (default 0)")
    p.add_argument("--max-iter", type=max_iter_type, default=DEFAULT_MAX_ITER, metavar="N",
                   help=f"SLSQP iterations per start, 1 .. {MAX_ITER} (default {DEFAULT_MAX_ITER})")
    p.add_argument("--free", default="", metavar="NAME[,NAME]",
                   help="also tune these gains (ADRC's b0 is fixed at Table II's value unless freed)")
    p.add_argument("--allow-pressure-excursions", action="store_true",
                   help="drop the pressure bounds [Pr, Ps] (never the chamber-volume one)")
    p.add_argument("--no-compile", action="store_true", help="use CasADi's virtual machine, no C compiler")
    p.add_argument("--out", default="results", metavar="DIR", help="output directory (default: results/)")
    p.add_argument("--json", default=None, metavar="-", help="'-': also print the report JSON on stdout")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def free_gains(controller: str, extra: list[str]) -> tuple[str, ...]:
    """Tuned gains: all but b0, plus the freed ones (controller order)."""
    names = GAIN_NAMES[controller]
    free = {n for n in names if n != "b0"} | {n for n in extra if n in names}
    return tuple(n for n in names if n in free)


def prepare(args) -> dict:
    scenario = load_scenario(args.scenario)
    if args.horizon is not None:
        scenario = scenario.with_horizon(args.horizon)
    check_run_size(scenario, args.integrator, args.substeps, MAX_TUNING_SAMPLES, "a tuning run")
    controllers = CONTROLLERS if args.controller == "both" else (args.controller,)
    extra = [n.strip() for n in args.free.split(",") if n.strip()]
    allowed = sorted({n for c in controllers for n in GAIN_NAMES[c]})
    for n in extra:
        if n not in allowed:
            raise InputError(f"--free: unknown gain {n!r} (allowed: {', '.join(allowed)})")
    if args.json not in (None, "-"):
        raise InputError(f"--json {args.json!r}: only '-' is allowed (the files go to --out)")
    check_output_set(args.out, TABLE_FILES, "--out")  # a directory; no special or read-only file in the set
    for c in controllers:  # validates substeps/rtol too
        loop_config(scenario, c, args.mode, args.integrator, args.substeps, args.rtol, 1e-10)
    return {"scenario": scenario, "controllers": controllers, "extra": extra}


def gain_set(scenario: Scenario, cfg: LoopConfig, label: str, gains: list[float]) -> dict:
    """One entry of ``gain_sets``: exact re-simulation and the sampled loop's spectral radius."""
    ctrl = cfg.controller
    g = gains_from_vector(ctrl, gains)
    r = simulate(scenario, ctrl, g, cfg.mode, cfg.integrator, substeps=cfg.substeps, rtol=cfg.rtol, atol=cfg.atol)
    rho = spectral_radius_or_none(scenario, ctrl, gains, cfg.substeps)
    return {"controller": ctrl, "label": label, "gains": gains_dict(g), "mae_mm": r.metrics.mae_mm,
            "steady_mae_mm": r.metrics.steady_mae_mm, "lag_ms": r.metrics.lag_ms, "status": r.status,
            "stop_time_s": r.domain.stop_time_s, "spectral_radius": rho}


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
    gain_sets, starts_out, flags = [], {}, []
    for ctrl in prep["controllers"]:
        cfg = loop_config(sc, ctrl, args.mode, args.integrator, args.substeps, args.rtol, 1e-10)
        paper = gains_vector(default_gains(ctrl))
        gain_sets.append(gain_set(sc, cfg, "paper", paper))
        free = free_gains(ctrl, prep["extra"])
        problem = TuningProblem(sc, cfg, free, tuple(paper), args.allow_pressure_excursions,
                                compiled=not args.no_compile)
        log(f"[{ctrl}] building the objective and its exact derivatives (free gains: {', '.join(free)})")
        problem.functions
        # rk problems screen a seeded pool of random draws in one batch (ehss_sym.batch)
        starts = make_starts(ctrl, paper, args.starts, args.seed,
                             problem=problem if args.integrator == "rk" else None)
        result = multistart(problem, starts, args.max_iter, log)
        starts_out[ctrl] = [r.as_dict(ctrl) for r in result.records]
        flags += [f"{ctrl}: {f}" for f in result.flags]
        if result.best is not None:
            entry = gain_set(sc, cfg, "tuned", result.best.gains)
            entry.update(start=result.best.start.label, solver_status=result.best.solver_status,
                         iterations=result.best.iterations, check=result.best.check,
                         feasible_starts=sum(r.feasible for r in result.records), free=list(free))
            gain_sets.append(entry)
    bound_mm = 1e3 * stroke_bound_closed_form(sc)
    for s in gain_sets:
        if s["label"] == "tuned" and s["mae_mm"] is not None and s["mae_mm"] < bound_mm * (1 - 1e-6):
            flags.append(f"{s['controller']}: tuned MAE {s['mae_mm']:.4f} mm is below the stroke bound "
                         f"{bound_mm:.4f} mm: a bug")
    return {
        "settings": {"scenario": sc.name, "controllers": list(prep["controllers"]), "mode": args.mode,
                     "integrator": args.integrator, "substeps": args.substeps if args.integrator == "rk" else None,
                     "rtol": args.rtol if args.integrator == "cvodes" else None, "horizon_s": sc.horizon,
                     "starts": args.starts, "seed": args.seed, "max_iter": args.max_iter,
                     "free_extra": prep["extra"], "allow_pressure_excursions": args.allow_pressure_excursions,
                     "smoothing_eps_m": EPS_M},
        "scenario": sc.as_dict(),
        "stroke_bound_mm": bound_mm,
        "gain_sets": gain_sets,
        "starts": starts_out,
        "flags": flags,
        "versions": {"python": platform.python_version(), "casadi": casadi.__version__,
                     "numpy": np.__version__, "scipy": scipy.__version__},
        "wall_time_s": round(time.perf_counter() - t_start, 2),
    }


def main(argv: list[str] | None = None) -> int:
    args, status = build_parser().parse_or_status(argv)
    if args is None:
        return status

    def log(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr if args.json == "-" else sys.stdout, flush=True)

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
