"""Global phase: seeded screening of the box, then CMA-ES (``cma``) by ask/tell over batches.

Each independent run r (seed derived from the user's seed and r, never from a worker) draws
``screen`` points (at most half the run's budget) uniformly in the unit box (``tuning.space``),
evaluates them in one batch through the fast path (``ehss_sym.batch``), starts CMA-ES at the best
of them with an initial step of ``SIGMA0_BY_CONTROLLER`` (a fraction of the box), and asks for
populations that the same batch path evaluates; when CMA-ES stops before the budget is spent it
restarts from the next-best screened point with twice the population (IPOP-CMA-ES). The fitness of a gain set is its
exact MAE [mm] when the run finished inside the margins (SPEC 2's domain plus
``ehss_sym.margins``); a run that finished outside them costs PENALTY_MM plus the normalised
violation, a run that stopped early (chamber volume reached zero, non-finite state) costs
2 PENALTY_MM plus the fraction of the horizon it missed, so CMA-ES is pulled towards the
domain before it is pulled towards a low MAE. Over several members (robust global phase) the
fitness is the worst member's.

Why CMA-ES: 2-8 log-gains, a rugged landscape with unstable regions and cliffs (a run that reaches
the stroke stops), no derivative needed, and an ask/tell interface that lets one batch path
evaluate whole populations (STYLE: keep the evaluation outside the optimiser).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ehss_sym.batch import batch_metrics
from ehss_sym.margins import DesignMargins
from ehss_sym.scenario import Scenario

from .space import SearchSpace

PENALTY_MM = 1e4
"""Fitness offset of an infeasible run [mm] (larger than any MAE of a finished run)."""
SCREEN = 1024
"""Uniform draws screened per independent run before CMA-ES starts."""
SIGMA0 = 0.3
"""CMA-ES initial step, as a fraction of the unit box (PD, and the robust global phase)."""
SIGMA0_BY_CONTROLLER = {"pd": 0.3, "adrc": 0.05}
"""Initial step of the nominal global runs per controller. Measured on the paper scenario (4000 runs
per global run, seeds 0..7 except where noted, best exact MAE in mm):
- ADRC, sigma0 0.3: 111.1, 206.9, 126.9, 167.7 (seeds 0-3);
- 0.15: 178.5, 157.8, 103.7, 119.2 (seeds 0-3); 0.10: 127.5, 103.6, 115.1, 107.0, 114.2, 117.5, 119.1, 114.7;
- 0.07: 120.6, 115.1, 119.4, 126.8 (seeds 0-3);
- 0.05: 104.5, 118.1, 103.5, 106.2, 112.2, 114.7, 121.7, 106.8.
Most of the ADRC box is unstable, and the good basins are narrow: a wide first step throws CMA-ES's
covariance at the unstable volume. PD (2 gains) keeps 0.3, with which all its runs agree. The robust
global phase keeps 0.3: it was not measured with the smaller step."""
STALL_GENERATIONS = 30
STALL_RTOL = 1e-3
"""A CMA-ES run whose best has not improved by 0.1 % in 30 generations is restarted (IPOP)."""


def violation(res, k: int, members_params, margins: DesignMargins) -> float:
    """Normalised worst excess of run k over the margins (<= 0: inside), from a batch's extremes."""
    i_abs = getattr(res, "i_absmax", None)
    return margins.excess(members_params, res.extremes[k], None if i_abs is None else i_abs[k])


def fitness_of(res, k: int, member: Scenario, margins: DesignMargins) -> float:
    """Fitness [mm] of run k of a batch (module docstring)."""
    n_total = member.n_samples
    st, mae = res.status[k], res.mae_mm[k]
    if st in ("invalid", "diverged") or mae is None:
        return 2 * PENALTY_MM + PENALTY_MM * (1 - res.n_valid[k] / n_total)
    v = violation(res, k, member.params, margins)
    if v > 0:
        return PENALTY_MM + min(v, 10.0) * PENALTY_MM / 10 + mae
    return float(mae)


@dataclass
class Evaluator:
    """Batch fitness of unit-box points over the member plants (worst member)."""

    space: SearchSpace
    cfg: object
    members: tuple[Scenario, ...]
    margins: DesignMargins
    compiled: bool = True
    executor: object = None
    evaluations: int = 0

    def __call__(self, U) -> np.ndarray:
        U = np.atleast_2d(np.asarray(U, float))
        G = [self.space.gains(u) for u in U]
        worst = np.full(len(G), -math.inf)
        mae = np.full(len(G), -math.inf)
        for m in self.members:
            kw = {"plants": [m] * len(G)} if m is not self.members[0] else {}
            if self.executor is not None:
                kw["executor"] = self.executor
            res = batch_metrics(self.members[0], self.cfg.controller, G, cfg=self.cfg, compiled=self.compiled, **kw)
            f = np.array([fitness_of(res, k, m, self.margins) for k in range(len(G))])
            worst = np.maximum(worst, f)
        self.evaluations += len(G) * len(self.members)
        return worst


@dataclass
class GlobalRun:
    """What one independent global run found (CMA-ES's own termination reason included)."""

    run: int
    seed: int
    best_u: np.ndarray
    best_fitness: float
    generations: int
    evaluations: int
    stop: str
    """CMA-ES's termination condition(s), e.g. ``tolfun``, ``maxfevals``."""

    @property
    def feasible(self) -> bool:
        return self.best_fitness < PENALTY_MM


def run_seed(seed: int, run: int) -> int:
    """Seed of independent run ``run`` (a fixed function of the user's seed and the run index)."""
    return int(np.random.SeedSequence([seed, run]).generate_state(1)[0] % (2**31 - 2)) + 1


def screening_points(space: SearchSpace, rng: np.random.Generator, count: int) -> np.ndarray:
    """``count`` seeded unit-box points: uniform in the box; for ADRC half of them are members of Gao's
    bandwidth family (observer, controller and TD bandwidths log-uniform in 10^0.5..10^3.5 rad/s),
    each gain then scattered by a log-normal factor (sigma 0.7), because most of the ADRC box is
    unstable at fs = 1 kHz and the family is where stable loops are dense."""
    U = rng.uniform(0.0, 1.0, size=(count, space.n))
    if space.controller != "adrc":
        return U
    from .bandwidth import adrc_from_bandwidths
    from ehss_sym.gains import gains_vector

    b0 = space.fixed[0]
    for j in range(count // 2):
        w = 10 ** rng.uniform(0.5, 3.5, size=3)
        g = np.array(gains_vector(adrc_from_bandwidths(w[0], w[1], w[2], b0)), float)
        g = g * np.exp(rng.normal(0.0, 0.7, size=len(g)))
        g[0] = b0 * np.exp(rng.normal(0.0, 1.0)) if "b0" in space.free else b0
        U[2 * j + 1] = np.clip(space.unit(list(g)), 0.0, 1.0)
    return U


def global_run(ev: Evaluator, run: int, seed: int, max_evals: int, x0=None, log=None,
               screen: int = SCREEN, sigma0: float = SIGMA0) -> GlobalRun:
    """One screening + CMA-ES run (module docstring); ``x0`` (unit box) joins the screened points;
    ``sigma0``: CMA-ES's initial step (fraction of the unit box)."""
    import cma

    s = run_seed(seed, run)
    rng = np.random.default_rng(s)
    n = ev.space.n
    U0 = screening_points(ev.space, rng, max(1, min(screen, max_evals // 2)))  # at least half for CMA-ES
    if x0 is not None:
        U0 = np.vstack([np.clip(np.asarray(x0, float), 0, 1), U0])
    f0 = ev(U0)
    order = np.argsort(f0, kind="stable")
    k0 = int(order[0])
    best_u, best_f = U0[k0].copy(), float(f0[k0])
    evals, gen, stops, restarts = len(U0), 0, [], 0
    popsize = None
    x_start = best_u
    while evals < max_evals:
        opts = {"bounds": [0.0, 1.0], "seed": s + restarts, "verbose": -9, "verb_log": 0, "verb_disp": 0,
                "maxfevals": max_evals - evals, "tolfun": 1e-7, "tolx": 1e-6}
        if popsize is not None:
            opts["popsize"] = popsize
        es = cma.CMAEvolutionStrategy(x_start, sigma0, opts)
        popsize = es.popsize
        run_best, since = math.inf, 0
        while not es.stop():
            X = es.ask()
            F = ev(np.array(X))
            es.tell(X, list(F))
            gen += 1
            k = int(np.argmin(F))
            if F[k] < best_f:
                best_f, best_u = float(F[k]), np.array(X[k], float)
            since = 0 if F[k] < run_best * (1 - STALL_RTOL) else since + 1
            run_best = min(run_best, float(F[k]))
            if log is not None and gen % 25 == 0:
                log(gen, best_f)
            if since >= STALL_GENERATIONS:
                break
        evals += es.countevals
        stops.append("+".join(sorted(es.stop().keys())) or f"stalled {STALL_GENERATIONS} generations")
        # IPOP: restart with twice the population from the next-best screened point
        restarts += 1
        popsize *= 2
        x_start = U0[int(order[restarts % len(order)])]
    stop = f"{len(stops)} CMA-ES run(s) ({', '.join(stops)})"
    return GlobalRun(run, s, best_u, best_f, gen, evals, stop)
