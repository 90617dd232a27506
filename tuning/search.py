"""Multi-start local search for the gains that minimise the MAE inside the validity domain.

Local solver: SciPy's SLSQP with the exact gradients of ``tuning.objective``, run inside a
moving box trust region in log-gain space (``local_search``). Why: the problem has 2-7
variables and 2-6 aggregated constraints, which SLSQP handles directly; the box bounds every
step, which matters because the closed loop turns violent (V -> 0, pressures far off the
table) a short step outside the feasible set. Tried and rejected here: plain SLSQP (wandered
to 1e5 Pa-scale violations, ended at 129 mm for PD), IPOPT through nlpsol (NaN gradient
after 4 iterations) and trust-constr (its barrier stalled at 247 mm from a feasible start). A trial point whose evaluation is
non-finite is given a large objective and violated constraints, so the step is rejected.

Starts: the paper's gains, a small grid of the bandwidth family (ADRC) or of (Kp, Kd/Kp)
(PD), and seeded random draws, optionally pre-screened in one batch of many candidates
(``make_starts(..., problem=...)``). Every start is recorded; the winner is the feasible result
(exact re-simulation inside the domain) with the lowest exact MAE that also passes the
trust check (the other integrator at tight tolerance agrees).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.optimize as so

from ehss_sym.batch import batch_metrics
from ehss_sym.gains import GAIN_NAMES, gains_dict, gains_from_vector
from ehss_sym.simulation import simulate

from .bandwidth import adrc_from_bandwidths
from .objective import TuningProblem

THETA_BOUND = math.log(1e4)
"""Each free gain stays within [1e-4, 1e4] times the paper's value."""
INFEASIBLE_ITER = 40
"""A start still infeasible after this many SLSQP iterations is abandoned (it cannot win)."""
TRUST_RTOL = 1e-4
"""MAE agreement required between the tuning integrator and the check integrator."""


@dataclass
class Start:
    """One start of the multi-start search."""

    label: str
    """``paper``, ``grid ...`` or ``random k``."""
    gains: list[float]
    """All gains of the controller, in its order."""


@dataclass
class StartRecord:
    """What one local search did."""

    start: Start
    start_mae_mm: float | None
    start_status: str
    gains: list[float]
    solver_status: str
    iterations: int
    evaluations: int
    surrogate_mm: float | None
    mae_mm: float | None
    status: str
    feasible: bool
    wall_s: float
    check: dict | None = None

    def as_dict(self, controller: str) -> dict:
        return {
            "start": self.start.label,
            "start_gains": gains_dict(gains_from_vector(controller, self.start.gains)),
            "start_mae_mm": self.start_mae_mm,
            "start_status": self.start_status,
            "gains": gains_dict(gains_from_vector(controller, self.gains)),
            "solver_status": self.solver_status,
            "iterations": self.iterations,
            "evaluations": self.evaluations,
            "surrogate_mm": self.surrogate_mm,
            "mae_mm": self.mae_mm,
            "status": self.status,
            "feasible": self.feasible,
            "wall_s": round(self.wall_s, 3),
            "check": self.check,
        }


@dataclass
class SearchResult:
    controller: str
    records: list[StartRecord]
    best: StartRecord | None
    """The winning record (feasible and trusted), or None."""
    flags: list[str] = field(default_factory=list)


PRESCREEN_POOL = 256
"""Random candidates screened in one batch per random start slot group (``make_starts`` with a problem)."""


def _random_gains(controller: str, paper: list[float], rng: np.random.Generator) -> list[float]:
    """One seeded random draw: PD log-uniform (Kp, Kd/Kp); ADRC the bandwidth family, perturbed."""
    names = GAIN_NAMES[controller]
    if controller == "pd":
        kp = 10 ** rng.uniform(0, 2)
        return [kp, kp * 10 ** rng.uniform(-2, -0.3)]
    w_o, w_c, w_td = 10 ** rng.uniform(1.5, 3), 10 ** rng.uniform(0, 1.3), 10 ** rng.uniform(2, 3.5)
    base = gains_dict(adrc_from_bandwidths(w_o, w_c, w_td, paper[names.index("b0")]))
    return [v if n == "b0" else v * math.exp(rng.normal(0, 0.3)) for n, v in base.items()]


def make_starts(controller: str, paper: list[float], n_starts: int, seed: int, problem: TuningProblem | None = None,
                pool: int = PRESCREEN_POOL) -> list[Start]:
    """The paper's gains, then grid points, then seeded random draws: ``n_starts`` in all.

    With ``problem`` (an ``rk`` tuning problem) the random starts are screened: ``pool`` seeded
    draws are evaluated in one batch (``ehss_sym.batch``, all cores) and the feasible ones with
    the lowest exact MAE become the starts (then plain draws if too few are feasible). The same
    seed gives the same starts, whatever the number of threads.
    """
    starts = [Start("paper", list(paper))]
    names = GAIN_NAMES[controller]
    if controller == "pd":
        grid = [(kp, r) for kp in (10.0, 40.0) for r in (0.05, 0.25)]
        starts += [Start(f"grid Kp={kp:g} Kd/Kp={r:g}", [kp, kp * r]) for kp, r in grid]
    else:
        b0 = paper[names.index("b0")]
        grid = [(w_o, w_c) for w_o in (100.0, 300.0) for w_c in (2.0, 5.0)]
        starts += [Start(f"grid w_o={w_o:g} w_c={w_c:g}",
                         list(gains_dict(adrc_from_bandwidths(w_o, w_c, 1000.0, b0)).values())) for w_o, w_c in grid]
    rng = np.random.default_rng(seed)
    n_random = n_starts - len(starts)
    if n_random > 0 and problem is not None and problem.fast and pool > 0:
        draws = [_random_gains(controller, paper, rng) for _ in range(pool)]
        res = batch_metrics(problem.scenario, controller, draws, cfg=problem.cfg, compiled=problem.compiled)
        for j in res.best_feasible(problem.allow_pressure_excursions)[:n_random]:
            starts.append(Start(f"screened {len(starts) - 4} (draw {j + 1} of {pool}, MAE {res.mae_mm[j]:.4f} mm)",
                                draws[j]))
    k = 0
    while len(starts) < n_starts:
        k += 1
        starts.append(Start(f"random {k}", _random_gains(controller, paper, rng)))
    return starts[:n_starts]


class _Evaluator:
    """Memoised objective/constraints for SciPy, with a guard for non-finite trial points."""

    BIG = 1e6

    def __init__(self, problem: TuningProblem):
        self.problem = problem
        self.count = 0
        self._key = None
        self._val = None

    def __call__(self, theta):
        key = tuple(np.asarray(theta, float))
        if key != self._key:
            self.count += 1
            try:
                self._val = self.problem.evaluate(theta)
            except FloatingPointError:
                nc, nt = len(self.problem.constraint_names), len(theta)
                self._val = (self.BIG, np.full(nc, 10.0), np.zeros(nt), np.zeros((nc, nt)))
            self._key = key
        return self._val


def _merit(J: float, c: np.ndarray) -> tuple[float, float]:
    """Lexicographic merit: constraint violation first, then the objective."""
    return (max(0.0, float(np.max(c))), J)


def local_search(problem: TuningProblem, theta0: np.ndarray, max_iter: int, report=None):
    """SLSQP inside a moving box trust region from theta0.

    Each outer step runs SLSQP (exact gradients) within ``theta +- delta`` and accepts the
    result only if it lowers the merit (violation, then objective); the box grows after a
    success at its edge and shrinks by 4 after a failure. Returns (theta, solver status,
    SLSQP iterations in all, evaluations).
    """
    ev = _Evaluator(problem)
    theta = np.asarray(theta0, float)
    J, c, _, _ = ev(theta)
    merit = _merit(J, c)
    delta, total, outer = 0.5, 0, 0
    status = "maximum iterations reached"
    while total < max_iter:
        if merit[0] > 0.0 and total >= INFEASIBLE_ITER:
            status = f"abandoned: still outside the domain after {total} iterations"
            break
        outer += 1
        lo = np.maximum(theta - delta, -THETA_BOUND)
        hi = np.minimum(theta + delta, THETA_BOUND)
        res = so.minimize(lambda th: ev(th)[0], theta, jac=lambda th: ev(th)[2], method="SLSQP",
                          bounds=list(zip(lo, hi)),
                          constraints=[{"type": "ineq", "fun": lambda th: -ev(th)[1], "jac": lambda th: -ev(th)[3]}],
                          options={"maxiter": 20, "ftol": 1e-10})
        total += max(int(res.nit), 1)
        cand = np.clip(np.asarray(res.x, float), lo, hi)
        Jc, cc, _, _ = ev(cand)
        mc = _merit(Jc, cc)
        if merit[0] == 0.0 and mc[0] > 0.0 and mc[1] < merit[1]:
            # SLSQP ends slightly outside (its constraints hold only to its tolerance): back off
            # along the step towards the feasible current point
            for alpha in 0.5 ** np.arange(1, 8):
                trial = theta + alpha * (cand - theta)
                Jt, ct, _, _ = ev(trial)
                if _merit(Jt, ct)[0] == 0.0 and Jt < merit[1]:
                    cand, mc = trial, _merit(Jt, ct)
                    break
        improved = mc[0] < merit[0] or (mc[0] == merit[0] == 0.0 and mc[1] < merit[1])
        if improved:
            gain = merit[1] - mc[1]
            at_edge = np.any(np.abs(cand - theta) > 0.9 * delta)
            theta, merit = cand, mc
            delta = min(2 * delta, 2.0) if at_edge else delta
            if merit[0] == 0.0 and 0 <= gain <= 1e-9 * max(1.0, abs(merit[1])):
                status = "converged (objective change below 1e-9 relative)"
                break
        else:
            delta /= 4
        if report is not None:
            report(outer, merit[1], float(np.max(ev(theta)[1])))
        if delta < 1e-5:
            status = "converged (trust box below 1e-5)"
            break
    return theta, status, total, ev.count


def feasible_status(status: str, allow_pressure_excursions: bool) -> bool:
    return status == "ok" or (allow_pressure_excursions and status == "left_domain")


def trust_check(problem: TuningProblem, gains: list[float], mae_mm: float, status: str) -> dict:
    """Re-simulate with the other integrator at tight tolerance; MAE within TRUST_RTOL, same status."""
    cfg, sc = problem.cfg, problem.scenario
    g = gains_from_vector(cfg.controller, gains)
    if cfg.integrator == "rk":
        r = simulate(sc, cfg.controller, g, cfg.mode, "cvodes", rtol=1e-10, atol=1e-10)
        other = "cvodes rtol=1e-10"
    else:
        r = simulate(sc, cfg.controller, g, cfg.mode, "rk", substeps=32)
        other = "rk substeps=32"
    m = r.metrics.mae_mm
    rel = None if m is None or mae_mm is None else abs(m - mae_mm) / abs(mae_mm)
    ok = rel is not None and rel <= TRUST_RTOL and r.status == status
    return {"integrator": other, "mae_mm": m, "status": r.status, "rel_diff": rel, "passed": bool(ok)}


def multistart(problem: TuningProblem, starts: list[Start], max_iter: int, log=print) -> SearchResult:
    """Run ``local_search`` from every start, re-simulate each result, pick the winner."""
    cfg, sc = problem.cfg, problem.scenario
    ctrl = cfg.controller
    records = []
    for k, start in enumerate(starts, 1):
        t0 = time.perf_counter()
        r0 = simulate(sc, ctrl, gains_from_vector(ctrl, start.gains), cfg.mode, cfg.integrator,
                      substeps=cfg.substeps, rtol=cfg.rtol, atol=cfg.atol)
        log(f"[{ctrl}] start {k}/{len(starts)} ({start.label}): MAE {_fmt(r0.metrics.mae_mm)} mm, {r0.status}")

        def report(it, J, cmax, _k=k):
            if it % 5 == 0:
                log(f"[{ctrl}]   start {_k} iter {it}: surrogate {J:.4f} mm, max constraint {cmax:+.2e}")

        theta, msg, nit, nev = local_search(problem, problem.theta_of(start.gains), max_iter, report)
        gains = problem.gains_of(theta)
        r = simulate(sc, ctrl, gains_from_vector(ctrl, gains), cfg.mode, cfg.integrator, substeps=cfg.substeps,
                     rtol=cfg.rtol, atol=cfg.atol)
        try:
            J = problem.evaluate(theta)[0]
        except FloatingPointError:
            J = None
        feasible = feasible_status(r.status, problem.allow_pressure_excursions)
        rec = StartRecord(start, r0.metrics.mae_mm, r0.status, gains, msg, nit, nev, J, r.metrics.mae_mm, r.status,
                          feasible, time.perf_counter() - t0)
        records.append(rec)
        log(f"[{ctrl}] start {k}/{len(starts)} done: {nit} iterations, exact MAE {_fmt(rec.mae_mm)} mm, "
            f"{rec.status}{'' if feasible else ' (infeasible, not a candidate)'}, {rec.wall_s:.1f} s")
    flags = []
    best = None
    for rec in sorted((r for r in records if r.feasible), key=lambda r: r.mae_mm):
        rec.check = trust_check(problem, rec.gains, rec.mae_mm, rec.status)
        if rec.check["passed"]:
            best = rec
            break
        flags.append(f"start '{rec.start.label}' (MAE {rec.mae_mm:.4f} mm) failed the trust check: {rec.check}")
        log(f"[{ctrl}] {flags[-1]}")
    if best is None:
        flags.append("no start ended feasible and trusted: no tuned gains reported")
    return SearchResult(ctrl, records, best, flags)


def _fmt(x) -> str:
    return "n/a" if x is None else f"{x:.4f}"
