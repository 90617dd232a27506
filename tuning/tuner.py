"""One gain set, tuned: global phase, local phase, certificate, exact checks, and the winner.

``tune`` runs ``runs`` independent global runs (``tuning.globalsearch``), refines each one's best
point with the certified local phase (``tuning.local``; two thirds of ``max_iter``, and if no answer
is certified the best one is polished with the rest and then refined on the hard per-sample path
constraints (``_path_polish``) within what is left, so no answer exceeds ``max_iter``), re-simulates every answer exactly (the
``metrics`` kernel: exact MAE, status, margins) and picks the winner (``_winner``): the lowest exact
MAE among the answers that are inside the margins and pass the trust checks (the other integrator
at tight tolerance; a horizon twice as long), replaced by a certified ``converged`` one if that lies
within ``AGREE_RTOL`` of it. It also counts how many independent runs reached the winner's value
within ``AGREE_RTOL``.

Each independent run, its global phase and the local phase from its best point, is one task of the
executor (``ehss_sym.executor``), and so is each set's finish (polish, per-sample stage, checks and
winner, once its runs are in: ``tune_many``): they go to the workers side by side, each one serial
inside (a CMA-ES population of 9-16 is too small a batch to split), and each run is seeded by
(seed, run) alone, so the answers are the same numbers on any number of workers. With one worker the
runs and finishes go one after the other and the batches use the executor instead.

Robust tuning (``members`` = the nominal plant plus the check set of ``tuning.uncertainty``) uses
scenario exchange: the local phase starts with the nominal plant alone; after each solve every
member of the check set is re-simulated exactly in one batch, and the members that leave the
margins or whose MAE exceeds the current worst case join the active set; it stops when no member
of the check set does (then the worst case over the check set is the one the solver certified). A
round that adds no member but ended at its iteration limit is followed by another on the same active
set (at most MAX_ROUNDS in all). Measured on the paper scenario, ``--seed 2``: the robust ADRC
answer used to stop there, at 275.9 mm worst case and not certified; with the rounds that follow it
ends at 243.2 mm (``results/seeds.md``).

A set can also start one local phase from another set's winner (``TuneTask.start_from``; ADRC's
``tuned_b0`` and ``robust`` from the ``tuned`` winner, ``tuning.optimize.FROM_TUNED``): a continuation from
the nominal optimum, run once that set's finish is in. A nominal set also runs the per-sample stage directly
from there (``RunJob.direct``), beside that local phase. Their answers compete for the winner like the others,
are named ``the tuned start`` and ``the tuned start's per-sample stage`` (``answer_name``), and are not counted
among the independent runs that agree.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from ehss_sym import lanes
from ehss_sym.batch import batch_metrics, structure_groups
from ehss_sym.executor import SerialExecutor
from ehss_sym.fastpath import JACOBIAN_ABOVE
from ehss_sym.gains import GAIN_NAMES, gains_dict, gains_from_vector
from ehss_sym.margins import DesignMargins
from ehss_sym.progress import PrintLog
from ehss_sym.simulation import simulate

from .globalsearch import (PENALTY_MM, SIGMA0, SIGMA0_BY_CONTROLLER, Evaluator, GlobalRun, fitness_of,
                           global_run, violation)
from .local import FEAS_TOL, KKT_TOL, PATH_SQP_ITER, PATH_SUBSTEPS, Certificate, local_solve, path_certificate, path_sqp
from .problem import KS_RHO, DesignProblem
from .space import SearchSpace

AGREE_RTOL = 5e-3
"""Independent runs agree when their exact MAEs are within 0.5 % of the winner's."""
TRUST_RTOL = 1e-4
"""MAE agreement required between the tuning integrator (RK4) and CVODES at rtol 1e-10."""
LONG_FACTOR = 2.0
"""The winner is re-simulated over this many tuning horizons and must stay inside the margins."""
MAX_ROUNDS = 12
"""Scenario-exchange rounds of robust tuning, each a local phase of at most ``max_iter`` iterations (a round
on the same active set, after one that ran out of iterations, counts). Measured on 2026-12-22, paper
scenario: ADRC ``robust``'s start from the ``tuned`` winner ended in round 8, 8 and 6 on seeds 0, 2 and 3
(certified, every member inside), and on seed 1 the limit of 8 stopped it with 25 active members and
193/194 inside, so that seed had no winner. The exchange ends as soon as no member is added and the round
did not run out of iterations, so a run that ends by round 8 is the same with 12 (seed 0's default run:
the same bits)."""
ROBUST_CALL_ITER = 25
"""SLSQP iterations per call in the exchange rounds (``tuning.local.CALL_ITER`` is 200 for one plant).
Measured on the ADRC robust set: with calls of 200 (and 240 iterations shared by the rounds) both
answers went ``invalid`` within twice the horizon on the nominal plant and failed the trust check;
with calls of 25 and 150 iterations per round the answers pass it (and the Monte Carlo check)."""
NEW_PER_ROUND = 3
"""Members added to the active set per exchange round (the worst ones first)."""
PATH_RESERVE = 100
"""Iterations of an answer's ``--max-iter`` that the KS polish leaves to the per-sample stage (``_path_polish``).
The polish (SLSQP on the KS aggregates again, from the best answer inside the margins) runs only for an answer
whose local phase ran out of iterations: one that SLSQP ended itself (its trust box below 1e-7) it does not
move. Measured on the paper scenario, seed 0: ``tuned_b0``'s run 3 ended its local phase so after 188
iterations (95.3988 mm, KS residual 0.118), and the polish spent 206 more for 95.3956 mm (0.117), which left
the per-sample stage 206 of the 600, and it stopped at its limit uncertified.
Measured on the paper scenario's ADRC ``tuned`` (seed 0): run 3's answer ends the local phase after 400 of
its 600; with the polish taking all 200 left (KS residual 4.3e-3 -> 7.7e-4, the MAE unchanged at 102.5869 mm)
the per-sample stage on RK4 x32 had 15 and stopped at KKT 3.4e-4, not certified."""
LONG_BACK_OFF = (2e-4, 8e-4, 3.2e-3)
"""Tightenings tried in turn (``back_off_long``) of the margin that the best certified nominal answer leaves over
the trust check's long horizon, as fractions of its normalising range (V0/A1: 0.13, 0.52, 2.1 mm of stroke on
Table I; Ps - Pr: 390, 1560, 6240 Pa). The first is twice ``tuning.local.BACKOFF``. Measured on the paper
scenario, ``--seed 3``: ADRC ``tuned``'s run 3 answer (102.5779 mm, certified) keeps 0.066 mm of stroke over the
5 s it is tuned on, and its piston reaches the stroke end at 5.246 s, a peak the 5 s do not hold; tightened by
0.13 mm the per-sample stage restores and converges in 1 iteration to 102.6480 mm (KKT 5.1e-6), which keeps
0.195 mm over the 5 s and 0.107 mm over 10 s and 20 s (CVODES)."""
PATH_FLAG = 1e-3
"""A winner whose tuning discretisation's y, P1 or P2 differs from CVODES's by more than this (normalised by the
stroke or by Ps - Pr, at any sample; ``path_deviation``) is flagged. Not rejected: the trust check's CVODES run
decides the domain and margins. Measured with 8 RK4 steps per sample: the nominal answers of the paper scenario
reach 0.20 .. 0.41 of Ps - Pr where the piston comes within 1.2e-4 of the stroke end (8 steps leave RK4's
stable range in the emptying chamber; 32 steps and CVODES agree to 4e-6), the robust sets (5 mm from the stroke
end) 2e-8 (``tuning.optimize.TUNING_SUBSTEPS``)."""


@dataclass
class Answer:
    """One refined answer (from one global run)."""

    run: int
    gains: list[float]
    certificate: Certificate
    mae_mm: float | None
    """Exact MAE on the nominal plant [mm] (tuning integrator)."""
    status: str
    inside: bool
    """Nominal run ``ok`` and inside the margins (every member for robust answers)."""
    worst_mae_mm: float | None = None
    """Worst exact MAE over the check set (robust answers) [mm]."""
    worst_member: int | None = None
    active_members: list[int] = field(default_factory=list)
    iterations: int = 0
    ks_gap: float | None = None
    check: dict | None = None
    substeps: int | None = None
    """RK4 steps per sample of ``mae_mm`` and ``status`` when not the task's (``_path_polish``'s answers)."""
    start: str | None = None
    """The label of the set whose winner started this answer's local phase (``TuneTask.start_from``); None
    for an answer of an independent global run."""
    direct: bool = False
    """True for the answer of the per-sample stage run directly from that winner (``RunJob.direct``), with no
    local phase on the KS aggregates before it."""

    @property
    def name(self) -> str:
        """How the flags and reports name the answer (``answer_name``)."""
        return answer_name(self.run, self.start, self.direct)

    @property
    def score(self) -> float:
        return self.worst_mae_mm if self.worst_mae_mm is not None else (self.mae_mm or float("inf"))

    def as_dict(self, controller: str) -> dict:
        return {"run": self.run, "gains": gains_dict(gains_from_vector(controller, self.gains)),
                "certificate": self.certificate.as_dict(), "mae_mm": self.mae_mm, "status": self.status,
                "inside_margins": self.inside, "worst_mae_mm": self.worst_mae_mm,
                "worst_member": self.worst_member, "active_members": self.active_members,
                "ks_gap": self.ks_gap, "check": self.check, "substeps": self.substeps, "start": self.start,
                "direct": self.direct}


def answer_name(run: int, start: str | None, direct: bool = False) -> str:
    """``run N`` (an independent run, ``run`` counted from 0), ``the tuned start`` (the local phase from the
    ``tuned`` winner) or ``the tuned start's per-sample stage`` (that stage run directly from it)."""
    if start is None:
        return f"run {run + 1}"
    return f"the {start} start" + ("'s per-sample stage" if direct else "")


@dataclass
class TuneResult:
    label: str
    controller: str
    space: SearchSpace
    margins: DesignMargins
    best: Answer | None
    answers: list[Answer]
    global_runs: list[GlobalRun]
    agreement: int
    """Independent runs whose answer is within AGREE_RTOL of the winner's value."""
    flags: list[str]
    work_s: float
    """Seconds of work on this set: its runs (summed over the workers that ran them, since the sets'
    runs share the workers) plus its polish and checks."""


def exact_members(cfg, members, gains, margins: DesignMargins, compiled=True, executor=None):
    """Exact MAE [mm] and (inside margins, status) of one gain set on every member plant."""
    kw = {"executor": executor} if executor is not None else {}
    if len(members) > 1:
        kw["plants"] = list(members)
    res = batch_metrics(members[0], cfg.controller, [gains] * len(members), cfg=cfg, compiled=compiled, **kw)
    maes, inside, status = [], [], []
    for k, m in enumerate(members):
        f = fitness_of(res, k, m, margins)
        ok = f < PENALTY_MM and res.status[k] == "ok"
        maes.append(res.mae_mm[k])
        inside.append(ok)
        status.append(res.status[k])
    return maes, inside, status, res


def _sim_excesses(r, margins: DesignMargins, params) -> dict[str, float]:
    """``DesignMargins.excesses`` of a SimResult's samples (a finished run: not empty)."""
    ext = (np.max(r.y), np.min(r.y), np.max(r.P1), np.min(r.P1), np.max(r.P2), np.min(r.P2))
    return margins.excesses(params, ext, float(np.max(np.abs(r.current))) if len(r.current) else None)


def _sim_inside(r, margins: DesignMargins, params) -> tuple[bool, float]:
    """Whether a SimResult stayed inside the margins, and its worst normalised excess."""
    if r.status != "ok":
        return False, float("inf")
    worst = max(_sim_excesses(r, margins, params).values())
    return worst <= 0, worst


def left_margin(r, margins: DesignMargins, params) -> str | None:
    """The kind of margin (``stroke``, ``pressure``, ``current``) a SimResult leaves: for a run that ends ``ok``
    the one exceeded most (None: inside all), else the one its stopping event crosses (a chamber emptying:
    ``stroke``; a pressure leaving [Pr, Ps]: ``pressure``; None for a non-finite state or a solver failure)."""
    if r.status == "ok":
        ex = _sim_excesses(r, margins, params)
        kind = max(ex, key=ex.get)
        return kind if ex[kind] > 0 else None
    event = r.domain.event
    return None if event is None else {"chamber_volume": "stroke", "pressure": "pressure"}.get(event.kind)


def path_deviation(fine, coarse, params) -> dict | None:
    """Largest difference over the samples of ``fine`` between two runs of one loop (e.g. CVODES and the
    tuner's RK4): y over the stroke V0/A1 and P1, P2 over Ps - Pr, with the signal and time where the largest
    one is. ``coarse`` may run longer (its first samples are compared: a run over a longer horizon). None
    when ``fine`` stopped early or ``coarse`` stopped within ``fine``'s samples (its arrays are then shorter)."""
    n = len(fine.y)
    if fine.status != "ok" or len(coarse.y) < n:
        return None
    span = params.Ps - params.Pr
    dev = {"y": np.abs(fine.y - coarse.y[:n]) / params.stroke, "P1": np.abs(fine.P1 - coarse.P1[:n]) / span,
           "P2": np.abs(fine.P2 - coarse.P2[:n]) / span}
    worst = max(dev, key=lambda k: float(np.max(dev[k])))
    k = int(np.argmax(dev[worst]))
    return {"y_over_stroke": float(np.max(dev["y"])), "P1_over_span": float(np.max(dev["P1"])),
            "P2_over_span": float(np.max(dev["P2"])), "worst": worst, "worst_t_s": float(fine.t[k])}


def trust_check(cfg, scenario, gains, mae_mm: float, margins: DesignMargins, check_cfg=None, members=(),
                worst_mae_mm: float | None = None, compiled: bool = True, executor=None) -> dict:
    """CVODES at rtol 1e-10 agrees to TRUST_RTOL and stays inside, over the tuning horizon and over
    LONG_FACTOR times it; ``failed`` names each part that does not hold (empty: ``passed``). Also recorded,
    not tested: ``path_deviation`` of the tuning discretisation (``cfg``) from that CVODES run, and the
    long horizon on ``check_cfg``'s RK4 (``long_rk_*``).

    The long horizon is judged by CVODES, not by the tuner's RK4: on the paper scenario with
    ``--controller adrc --sets tuned --seed 1`` the certified 102.578 mm answer ran 10 s on RK4 x8 to
    ``left_domain`` (P2 19.5 MPa below Pr after 5 s, a numerical blow-up of the stiff chamber pressures),
    where CVODES, RK4 x16 and x32 all keep it ``ok`` (P2 at least 531 kPa above Pr there), and the tool
    reported an uncertified answer instead.

    ``check_cfg``: the loop of the long RK4 run and of the members (default ``cfg``). With ``members``
    (a robust answer, tuned with fewer RK4 steps than ``check_cfg``'s) every member is also re-run with
    ``check_cfg``: all must stay inside the margins and the worst MAE must agree with ``worst_mae_mm``
    to TRUST_RTOL."""
    ctrl = cfg.controller
    check_cfg = check_cfg or cfg
    g = gains_from_vector(ctrl, gains)
    r = simulate(scenario, ctrl, g, cfg.mode, "cvodes", rtol=1e-10, atol=1e-10)
    m = r.metrics.mae_mm
    rel = None if m is None or mae_mm is None else abs(m - mae_mm) / abs(mae_mm)
    inside, excess = _sim_inside(r, margins, scenario.params)
    long_sc = scenario.with_horizon(round(LONG_FACTOR * scenario.horizon * scenario.fs) / scenario.fs)
    rl = simulate(long_sc, ctrl, g, check_cfg.mode, "cvodes", rtol=1e-10, atol=1e-10)
    long_inside, _ = _sim_inside(rl, margins, scenario.params)
    rk = simulate(long_sc, ctrl, g, check_cfg.mode, "rk", substeps=check_cfg.substeps)
    failed = []
    if rel is None or rel > TRUST_RTOL:
        failed.append(f"CVODES MAE off by {'n/a' if rel is None else format(rel, '.2g')}")
    if not inside:
        failed.append(f"CVODES run {r.status}" + (", outside the margins" if r.status == "ok" else ""))
    if not long_inside:
        failed.append(f"CVODES over {long_sc.horizon:g} s: {rl.status}"
                      + (", outside the margins" if rl.status == "ok" else ""))
    # the long RK4 run's first samples are the tuning loop's own run when the two loops agree (bit for bit)
    rt = rk if check_cfg == cfg else simulate(scenario, ctrl, g, cfg.mode, "rk", substeps=cfg.substeps)
    out = {"integrator": "cvodes rtol=1e-10", "mae_mm": m, "status": r.status, "rel_diff": rel,
           "inside_margins": inside, "worst_excess": excess if np.isfinite(excess) else None,
           "path_substeps": cfg.substeps, "path_deviation": path_deviation(r, rt, scenario.params),
           "long_horizon_s": long_sc.horizon, "long_status": rl.status,
           "long_inside_margins": long_inside, "long_mae_mm": rl.metrics.mae_mm,
           "long_left": None if long_inside else left_margin(rl, margins, scenario.params),
           "long_event": None if rl.domain.event is None else rl.domain.event.message,
           "long_rk_substeps": check_cfg.substeps, "long_rk_status": rk.status,
           "long_rk_inside_margins": _sim_inside(rk, margins, scenario.params)[0]}
    if len(members) > 1:
        maes, ins, _, _ = exact_members(check_cfg, members, gains, margins, compiled, executor)
        worst = max((x for x in maes if x is not None), default=None)
        known = worst is not None and worst_mae_mm is not None and None not in maes
        wrel = abs(worst - worst_mae_mm) / worst_mae_mm if known else None
        out.update(members_substeps=check_cfg.substeps, members_worst_mae_mm=worst, members_rel_diff=wrel,
                   members_inside=bool(all(ins)))
        if not all(ins):
            failed.append(f"a member re-run on RK4 x{check_cfg.substeps} leaves the margins")
        if wrel is None or wrel > TRUST_RTOL:
            failed.append(f"worst member MAE on RK4 x{check_cfg.substeps} off by "
                          f"{'n/a' if wrel is None else format(wrel, '.2g')}")
    out.update(failed=failed, passed=not failed)
    return out


@dataclass(frozen=True)
class TuneTask:
    """What to tune for one gain set (``tune``'s arguments): ``members[0]`` is the nominal plant; with
    several members the set is tuned robustly over them (module docstring)."""

    label: str
    space: SearchSpace
    cfg: object
    members: tuple
    margins: DesignMargins
    runs: int
    seed: int
    max_evals: int
    max_iter: int
    objective: str = "single"
    global_members: tuple | None = None
    compiled: bool = True
    ks_rho: float = KS_RHO
    x0: object = None
    check_cfg: object = None
    """The loop of the trust check's long horizon and (robust sets) member re-runs; default ``cfg``."""
    start_from: str | None = None
    """Label of another set of this controller, earlier in the same ``tune_many`` call, whose winner also
    starts a local phase of this set (after that set's finish; none if it has no winner). Its answer
    competes for the winner but is not an independent run: ``TuneResult.agreement`` does not count it.
    ``tuning.optimize`` gives ADRC's ``tuned_b0`` and ``robust`` ``tuned`` (``tuning.optimize.FROM_TUNED``)."""

    @property
    def robust(self) -> bool:
        return len(self.members) > 1

    @property
    def run_members(self) -> tuple:
        """Plants of a nominal run's global phase (default: the nominal plant)."""
        return tuple(self.global_members) if self.global_members else tuple(self.members[:1])

    @property
    def run_iter(self) -> int:
        """SLSQP iterations of a run's local phase: a third of ``max_iter`` is kept for the polish of a
        nominal set; a robust run has ``max_iter`` per exchange round."""
        return self.max_iter if self.robust else max(1, (2 * self.max_iter) // 3)

    def jobs(self) -> list["RunJob"]:
        """The independent runs (the starts from ``start_from``'s winner are not: ``start_jobs``)."""
        return [RunJob(self, r) for r in range(self.runs)]

    def start_jobs(self, source: "TuneResult | None") -> list["RunJob"]:
        """The local phase from ``source``'s winner (the result of set ``start_from``) and, for a nominal set,
        the per-sample stage directly from it (``RunJob.direct``); none without a winner."""
        if self.start_from is None or source is None or source.best is None:
            return []
        start = tuple(source.best.gains)
        return [RunJob(self, self.runs, start)] + ([] if self.robust else [RunJob(self, self.runs, start, True)])

    def problem(self, cfg=None, members=None, executor=None, compiled: bool | None = None) -> DesignProblem:
        """The set's ``DesignProblem`` on ``cfg`` (default the tuner's loop) over ``members`` (default all),
        on compiled kernels or the virtual machine as ``compiled`` says (default the set's ``compiled``).

        A nominal set with more free gains than ``ehss_sym.fastpath.JACOBIAN_ABOVE`` (so its kernels take the
        plant-Jacobian sensitivities) has kernels that differentiate every gain of
        its controller, so ADRC ``tuned`` and ``tuned_b0`` share them (one RK4 x32 gradient kernel is 40 s of
        gcc here). With the plant-Jacobian sensitivities an extra direction costs next to nothing: measured on
        RK4 x32, 98.7 ms a call with b0's column against 104.2 ms without, the other columns equal bit for bit."""
        members = self.members if members is None else members
        wide = not self.robust and self.space.n > JACOBIAN_ABOVE
        return DesignProblem(self.space, self.cfg if cfg is None else cfg, members, self.margins, self.ks_rho,
                             self.compiled if compiled is None else compiled, executor,
                             GAIN_NAMES[self.cfg.controller] if wide else None)


def tune(label: str, space: SearchSpace, cfg, members, margins: DesignMargins, *, runs: int, seed: int,
         max_evals: int, max_iter: int, objective: str = "single", global_members=None, compiled: bool = True,
         executor=None, ks_rho: float = KS_RHO, x0=None, log=None) -> TuneResult:
    """Tune one gain set (module docstring); ``tune_many`` with one ``TuneTask``."""
    task = TuneTask(label, space, cfg, tuple(members), margins, runs, seed, max_evals, max_iter, objective,
                    global_members, compiled, ks_rho, x0)
    return tune_many([task], executor, log)[0]


def tune_many(tasks, executor=None, log=None) -> list[TuneResult]:
    """Tune several gain sets. With several workers: the kernels of every set are built first (side by
    side, the C compiles being independent, so no run compiles one twice), then every item of work goes
    to the workers as soon as what it needs is done (``_schedule``): all sets' independent runs, the
    per-sample stage's kernels (RK4 x PATH_SUBSTEPS) of a nominal set that may need them, and each set's
    finish (``_finish``: polish, per-sample stage, checks, winner) once its runs are in. So a set's
    finish overlaps the other sets' runs instead of following all of them in the parent: on the paper
    scenario that had been 95 s of one core with the other idle (measured 2026-12-21, warm), and, cold,
    about 75 s more building the x32 kernels there. With one worker everything runs here in turn. Each item
    is serial inside and seeded by (seed, run) alone, so the answers are the same numbers in any order, on
    any number of workers. BLAS is held to one thread:
    SciPy's SLSQP calls BLAS, whose rounding depends on its thread count (measured: other gains with
    OPENBLAS_NUM_THREADS=1 and 2)."""
    from threadpoolctl import threadpool_limits

    say = log or (lambda msg: None)
    jobs = [(t, j) for t, task in enumerate(tasks) for j in task.jobs()]
    sources = _start_sources(tasks)
    with threadpool_limits(limits=1):
        if len(jobs) > 1 and getattr(executor, "workers", 1) > 1:
            executor.map(_prebuild, _build_items(tasks))
            return _schedule(tasks, jobs, sources, executor, log if isinstance(log, PrintLog) else None, say)
        results: list[TuneResult] = []
        for i, task in enumerate(tasks):  # a start's source set comes earlier (_start_sources)
            outs = [run_job((j, say), executor) for j in task.jobs()]
            starts = task.start_jobs(results[sources[i]]) if i in sources else []
            outs += [run_job((start, say), executor) for start in starts]
            results.append(_finish(task, outs, executor, say))
        return results


def _start_sources(tasks) -> dict[int, int]:
    """Index of the set named by each task's ``start_from`` (the same controller, earlier in ``tasks``)."""
    sources = {}
    for i, t in enumerate(tasks):
        if t.start_from is None:
            continue
        k = next((k for k in range(i) if tasks[k].label == t.start_from
                  and tasks[k].cfg.controller == t.cfg.controller), None)
        if k is None:
            raise ValueError(f"set {t.label!r} starts from {t.start_from!r}, which is not an earlier set of "
                             f"controller {t.cfg.controller}")
        sources[i] = k
    return sources


def _schedule(tasks, jobs, sources, executor, task_log, say) -> list[TuneResult]:
    """``tune_many`` on several workers: at most ``workers`` items at a time, the next one taken from the
    x32 builds, then the finishes that are ready, then the starts from another set's winner (``sources``:
    task -> the task it starts from; queued when that set's finish is in, a robust set's first, its exchange
    rounds being the longest of them), then the runs
    (longest first). A nominal set's x32 kernels are built as soon as one of its runs ends with an answer
    inside the margins that is not certified (only then can its finish run the per-sample stage: a set
    whose runs all certify, PD on the paper scenario, never builds them). A set's finish is ready when its runs and that build are
    done; it runs in a worker with the serial executor (its member batches in that worker) and hands
    back its log lines when ``task_log`` cannot print them there."""
    builds: list = []
    runs = [("run", k) for k in sorted(range(len(jobs)), key=lambda k: (-_job_weight(jobs[k][1]), k))]
    finishes: list = []
    starts: list = []
    jobs = list(jobs)
    left = [sum(1 for t, _ in jobs if t == i) + (i in sources) for i in range(len(tasks))]
    unbuilt: set = set()
    asked: set = set()
    outs: list = [None] * len(jobs)
    results: list = [None] * len(tasks)
    running: dict = {}

    def ready(i: int) -> None:
        if left[i] == 0 and i not in unbuilt:
            runs_of = [o for (t, _), o in zip(jobs, outs) if t == i]
            finishes.append(("finish", (tasks[i], runs_of, task_log), i))

    while builds or finishes or starts or runs or running:
        while len(running) < executor.workers and (builds or finishes or starts or runs):
            if builds:
                kind, i = builds.pop(0)
                arg = tasks[i]
            elif finishes:
                kind, arg, i = finishes.pop(0)
            elif starts:
                kind, i = starts.pop(0)
                arg = (jobs[i][1], task_log)
            else:
                kind, i = runs.pop(0)
                arg = (jobs[i][1], task_log)
            running[executor.submit(_work_item, (kind, arg))] = (kind, i)
        for f in sorted(executor.wait_first(list(running)), key=lambda f: running[f]):
            kind, i = running.pop(f)
            out = f.result()
            if kind == "run":
                outs[i] = out
                t, a = jobs[i][0], out[1]
                if (a is not None and a.inside and not a.certificate.converged and not tasks[t].robust
                        and tasks[t].compiled and t not in asked):
                    asked.add(t)
                    unbuilt.add(t)
                    builds.append(("fine", t))
                left[t] -= 1
                ready(t)
            elif kind == "fine":
                unbuilt.discard(i)
                ready(i)
            else:
                results[i], lines = out
                for line in lines:
                    say(line)
                for d in sorted((d for d, k in sources.items() if k == i), key=lambda d: (not tasks[d].robust, d)):
                    new = tasks[d].start_jobs(results[i])
                    left[d] += len(new) - 1
                    if not new:  # no winner to start from: the set goes on without
                        ready(d)
                    for start in new:
                        jobs.append((d, start))
                        outs.append(None)
                        starts.append(("run", len(jobs) - 1))
    return results


def _work_item(item):
    """Executor task of ``_schedule``: ("run", (RunJob, log)) -> ``run_job``; ("fine", task) -> ``_prebuild``
    of the task's per-sample-stage kernels; ("finish", (task, its runs' outputs, log)) ->
    (``_finish``'s result, the log lines it could not print)."""
    from threadpoolctl import threadpool_limits

    kind, arg = item
    if kind == "run":
        return run_job(arg)
    with threadpool_limits(limits=1):
        if kind == "fine":
            return _prebuild(item)
        task, outs, log = arg
        lines: list[str] = []
        result = _finish(task, outs, SerialExecutor(), log or lines.append)
        return result, lines


def _job_weight(job: "RunJob") -> float:
    """Rough cost of a run, for the order of ``_schedule`` only (never for a result): its simulations and
    local iterations, and for a nominal set a share of its finish's (the iterations its runs leave to the
    polish and the per-sample stage), which can only start after the set's last run."""
    t = job.task
    n = len(t.members)
    finish = 0 if t.robust else 50 * (t.max_iter - t.run_iter) * t.space.n / t.runs
    return t.max_evals * (1 + min(n - 1, GLOBAL_STRESS)) + 50 * t.run_iter * min(n, 10) * t.space.n + finish


def _finish(task: TuneTask, outs, executor, say) -> TuneResult:
    """Polish, trust checks and the winner of one set from its runs' (global run, answer, seconds)."""
    t0 = time.perf_counter()
    label, space, cfg, members, margins = task.label, task.space, task.cfg, task.members, task.margins
    objective, compiled, max_iter = task.objective, task.compiled, task.max_iter
    ctrl = cfg.controller
    robust = task.robust
    granted = [g for g, _, _ in outs if g.run < task.runs]  # the independent global runs
    answers = [a for _, a, _ in outs if a is not None]
    busy = sum(sec for _, _, sec in outs)
    problem = task.problem(executor=executor if robust else None)
    local = [a for a in answers if not a.direct]  # the answers of a local phase on the KS aggregates
    if not robust and local and not any(a.inside and a.certificate.converged for a in local):
        inside = sorted((a for a in local if a.inside), key=lambda a: a.score)
        stopped = bool(inside) and inside[0].certificate.reason == "iteration limit"
        left = max_iter - inside[0].iterations - PATH_RESERVE if stopped else 0
        if left > 0:  # polish the best answer with what is left of its iteration budget, bar PATH_RESERVE
            a0 = inside[0]
            g = GlobalRun(a0.run, -1, space.unit(a0.gains), a0.score, 0, 0, "polish")
            a = _refine(problem, g, members, margins, left, objective, compiled, executor, say, label + " polish")
            if a.score <= a0.score * (1 + 1e-9):
                a.run, a.start = a0.run, a0.start
                a.iterations += a0.iterations
                a.certificate.iterations = a.iterations
                answers[answers.index(a0)] = a
    back = []
    if not robust and answers:
        _path_polish(task, answers, say)
        back = back_off_long(task, answers, executor, say)
    best, flags = _winner(task, answers, executor)
    flags = back + flags
    if best is not None and not robust and best.substeps is None and best.certificate.converged:
        flags += resolved_check(task, best)
    agree = 0
    if best is not None:
        agree = sum(1 for a in answers if a.inside and a.start is None
                    and abs(a.score - best.score) <= AGREE_RTOL * best.score)
        check = best.check or {}
        dev = check.get("path_deviation")
        if dev and max(dev["y_over_stroke"], dev["P1_over_span"], dev["P2_over_span"]) > PATH_FLAG:
            flags.append(f"{label}: the tuner's RK4 x{check['path_substeps']} run of the winner differs from CVODES by "
                         f"{max(dev['P1_over_span'], dev['P2_over_span']):.2g} of Ps - Pr in pressure and "
                         f"{dev['y_over_stroke']:.2g} of the stroke in y ({dev['worst']} at t = {dev['worst_t_s']:.3f} s): "
                         f"its path constraints there were computed on an unresolved trajectory (CVODES keeps it "
                         f"inside the domain and margins)")
        if check.get("long_inside_margins") and check.get("long_rk_inside_margins") is False:
            flags.append(f"{label}: over {check['long_horizon_s']:g} s the tuner's RK4 x{check['long_rk_substeps']} "
                         f"run of the winner ends {check['long_rk_status']} or outside the margins where CVODES "
                         f"keeps it inside: a defect of that discretisation, not of the gains")
    return TuneResult(label, ctrl, space, margins, best, answers, granted, agree, flags,
                      busy + time.perf_counter() - t0)


def _fine_problem(task: TuneTask, compiled: bool) -> DesignProblem:
    """The nominal plant's problem of ``task`` on RK4 x PATH_SUBSTEPS (the per-sample stage's loop)."""
    return task.problem(replace(task.cfg, substeps=PATH_SUBSTEPS), task.members[:1], compiled=compiled)


def resolved_check(task: TuneTask, a: Answer) -> list[str]:
    """A nominal winner certified on the tuner's loop, certified again on RK4 x PATH_SUBSTEPS (one point: the
    virtual machine, no kernel to compile): ``certificate.resolved``, and a flag if it is not below the
    tolerance there. The tuner's RK4 x8 is off CVODES by 0.2 of Ps - Pr in P1 at PD ``tuned``'s answer of the
    paper scenario (``PATH_FLAG``); on x32 that answer's per-sample residual is 2.2e-5 (y_min at 0.765 s
    carries the multiplier), so its certificate does not rest on the unresolved samples."""
    pc = path_certificate(_fine_problem(task, compiled=False), task.space.unit(a.gains))
    a.certificate.resolved = {"substeps": PATH_SUBSTEPS, "optimality": pc["optimality"],
                              "feasibility": pc.get("feasibility"), "below_tolerance": bool(pc["below_tolerance"])}
    if pc["below_tolerance"]:
        return []
    opt = "not finite" if pc["optimality"] is None else f"{pc['optimality']:.2e}"
    return [f"{task.label}: the winner is certified on RK4 x{task.cfg.substeps} but not on the per-sample path "
            f"constraints on RK4 x{PATH_SUBSTEPS} (KKT {opt}, feasibility {pc.get('feasibility')})"]


PATH_METHOD = (f"SQP with second-order correction on the per-sample path constraints, KKT residual by LP over "
               f"per-sample multipliers, both on RK4 x{PATH_SUBSTEPS}")


def _path_polish(task: TuneTask, answers: list[Answer], say) -> None:
    """The best nominal answer of a KS local phase inside the margins, if not certified, refined on the hard
    path constraints (a ``RunJob.direct`` answer is already that stage's, and does not stop this one).

    ``tuning.local.path_sqp`` runs on RK4 x PATH_SUBSTEPS, with what is left of the answer's iteration
    budget (at most PATH_SQP_ITER), from the best uncertified answer that is feasible there (an answer the
    tuner's RK4 x8 keeps inside can violate the per-sample constraints, with their back-off, on the finer
    loop: ``infeasible start``, and the next one is tried; on the paper scenario, seed 0, ``tuned_b0``'s
    run 2 is even ``left_domain`` there and under CVODES). A restoration step (the least-norm step onto
    the linearised constraints) was tried for such a start, measured on seed 2's ``tuned_b0`` run 2
    (97.31 mm, violation 3.8e-5): it jumped to 116.8 mm, and the SQP from there stalled at 98.15 mm. Its point is certified on that same discretisation by ``path_certificate``
    (per-sample multipliers) and replaces the answer if its exact run there (``Answer.substeps``) is
    inside the margins and its MAE is not higher. The certificate says which problem it certifies
    (``method``: the hard per-sample constraints on RK4 x PATH_SUBSTEPS, not the KS aggregates on the
    tuner's RK4 x8, which does not resolve the emptying chamber at these answers: ``PATH_FLAG``)."""
    space = task.space
    fine = None
    for a0 in sorted((a for a in answers if a.inside and not a.direct), key=lambda a: a.score):
        if a0.certificate.converged:
            return
        left = min(PATH_SQP_ITER, task.max_iter - a0.iterations)  # --max-iter stays a hard limit per answer
        if left <= 0:
            continue
        if fine is None:
            fine = _fine_problem(task, task.compiled)
        r = _path_stage(task, fine, space.unit(a0.gains), left, f"{a0.name}'s answer", say,
                        f" (KS residual {a0.certificate.optimality:.2e})")
        if r is None:
            continue
        _path_answer(task, fine, answers, a0, r, say)
        return


def _path_stage(task: TuneTask, fine: DesignProblem, u, n: int, src: str, say, note: str = ""):
    """``path_sqp`` on ``fine`` from unit point ``u`` (``src`` names it in the log), at most ``n`` iterations, its
    progress said; None, said in one line, for a start that violates a per-sample constraint there."""
    tag = f"[{task.label} {task.cfg.controller}]"
    say(f"{tag} per-sample SQP from {src}{note}: up to {n} iterations on RK4 x{PATH_SUBSTEPS}")
    r = path_sqp(fine, u, max_iter=n,
                 log=lambda it, J, kkt: say(f"{tag} per-sample SQP iteration {it}: J {J:.4f} mm, KKT {kkt:.2e}"))
    if r.reason == "infeasible start":
        say(f"{tag} {src} is not feasible on RK4 x{PATH_SUBSTEPS} (a per-sample constraint with its back-off is "
            f"violated by {r.violation:.1e}): not a start")
        return None
    return r


def _path_answer(task: TuneTask, fine: DesignProblem, answers: list[Answer], a0: Answer, r, say) -> None:
    """``_path_polish``'s point ``r`` (from answer ``a0``), certified and re-run on ``fine``'s loop; it
    replaces ``a0`` if inside the margins there with a MAE no higher."""
    a = _path_result(task, fine, r, say, a0)
    if a is not None and a.mae_mm <= a0.mae_mm:
        answers[answers.index(a0)] = a


def _path_result(task: TuneTask, fine: DesignProblem, r, say, origin: Answer | None, back_off: dict | None = None):
    """The Answer of ``path_sqp``'s point ``r`` on ``fine`` (certified there by ``path_certificate``, re-run
    exactly on its loop), or None if it is not finite or not inside the task's margins there. It keeps the
    name and adds to the iterations of ``origin``, the answer the stage started from; None: a ``RunJob.direct``
    stage from the ``start_from`` winner."""
    if origin is None:
        run, start, iterations, direct, where = task.runs, task.start_from, 0, True, f"the {task.start_from} winner"
    else:
        run, start, iterations, direct = origin.run, origin.start, origin.iterations, origin.direct
        where = f"{origin.name}'s answer"
    pc = path_certificate(fine, r.u)
    if pc["optimality"] is None:  # not finite
        return None
    gains = task.space.gains(r.u)
    maes, inside_now, status, _ = exact_members(fine.cfg, task.members[:1], gains, task.margins, task.compiled)
    say(f"[{task.label} {task.cfg.controller}] per-sample SQP from {where}: {r.iterations} "
        f"iterations, {r.reason} (KKT {pc['optimality']:.2e} on RK4 x{PATH_SUBSTEPS}), exact MAE {_f(maes[0])} mm "
        f"there, {status[0]}")
    if not (inside_now[0] and maes[0] is not None):
        return None
    converged = bool(pc["below_tolerance"])
    cert = Certificate(converged, pc["optimality"], KKT_TOL, pc["feasibility"],
                       [m["constraint"] if m["t_s"] is None else f"{m['constraint']} at {m['t_s']:.3f} s"
                        for m in pc["multipliers"]],
                       PATH_METHOD, iterations + r.iterations,
                       "converged" if converged else f"per-sample kkt residual above tolerance ({r.reason})",
                       path=pc, back_off=back_off)
    return Answer(run, gains, cert, maes[0], status[0], True, active_members=[0],
                  iterations=iterations + r.iterations, ks_gap=fine.ks_gap(r.values),
                  substeps=fine.cfg.substeps, start=start, direct=direct)


def back_off_long(task: TuneTask, answers: list[Answer], executor, say) -> list[str]:
    """The best certified nominal answer, if the trust check rejects it only for leaving a margin over the long
    horizon, backed off into the interior: the margin it leaves is tightened by each of ``LONG_BACK_OFF`` in
    turn (``DesignMargins.tightened``), and the per-sample stage (``path_sqp`` with ``restore``: from the
    answer, now outside the tightened margin, it first takes the steps that halve the excess) solves the
    tightened problem within what is left of the answer's iteration budget. The first point certified there that
    passes the trust check against the task's own margins replaces the answer; its certificate's ``back_off``
    says which margin was tightened, by how much and why. A tightening that the answer already meets over the
    tuning horizon is skipped (it would not move the answer: what leaves the margin later is not held there).
    The long horizon is a check, not part of the problem: so the backed-off answer is the certified optimum of a
    slightly tighter problem, not of the one asked (the issue's "back a failing winner off into the interior
    ... and re-check"). Returns the flags."""
    if task.robust:
        return []
    cands = sorted((a for a in answers if a.inside and a.certificate.converged), key=lambda a: a.score)
    if not cands:
        return []
    a0 = cands[0]
    if a0.check is None:
        a0.check = _trust(task, a0, executor)
    check = a0.check
    kind = check.get("long_left")
    if kind is None or check["long_inside_margins"] or len(check["failed"]) != 1:
        return []  # passed, or failed on more than the long horizon (which then is one entry of ``failed``)
    label, ctrl, params = task.label, task.cfg.controller, task.members[0].params
    long_s, event = f"{check['long_horizon_s']:g} s", check["long_event"] or check["long_status"]
    flags = [f"{label}: {a0.name}'s answer ({a0.score:.6g} mm, certified) failed the trust check over {long_s}: {event}"]
    left = task.max_iter - a0.iterations  # --max-iter stays a hard limit per answer
    if left <= 0:
        return flags + [f"{label}: not backed off: no iterations of --max-iter are left to its answer"]
    fine, u0, tried = _fine_problem(task, task.compiled), task.space.unit(a0.gains), 0
    for frac in LONG_BACK_OFF:
        margins = task.margins.tightened(kind, frac, params)
        tight = replace(fine, margins=margins)
        if left <= 0 or path_certificate(tight, u0)["feasibility"] <= FEAS_TOL:
            continue  # budget spent, or a tightening the answer already meets over the tuning horizon
        tried += 1
        say(f"[{label} {ctrl}] {a0.name}'s answer leaves the {kind} margin over {long_s}: per-sample SQP with it "
            f"tightened by {frac:g} of its range, up to {min(PATH_SQP_ITER, left)} iterations")
        r = path_sqp(tight, u0, max_iter=min(PATH_SQP_ITER, left), restore=True)
        left -= r.iterations
        why = {"margin": kind, "fraction": frac, "design_margins": margins.as_dict(),
               "because": f"{a0.name}'s certified answer ({a0.score:.6g} mm) over {long_s}: {event}"}
        a = _path_result(task, tight, r, say, a0, why) if r.reason == "converged" else None
        if a is None or not a.certificate.converged:
            continue
        a.check = _trust(task, a, executor)
        if a.check["passed"]:
            answers[answers.index(a0)] = a
            return flags + [f"{label}: backed off: the {kind} margin tightened by {frac:g} of its range "
                            f"({_tightening(kind, frac, params)}), certified there (KKT {a.certificate.optimality:.1e}) "
                            f"at {a.score:.6g} mm, {a.score - a0.score:+.3g} mm, and it passes the trust check"]
    if not tried:
        return flags + [f"{label}: not backed off: the answer already keeps {_tightening(kind, LONG_BACK_OFF[-1], params)}"
                        f" inside the {kind} margin over the tuning horizon, so no tightening there moves it; what "
                        f"leaves the margin later is not held by the tuning horizon"]
    return flags + [f"{label}: backing off the {kind} margin by up to {LONG_BACK_OFF[-1]:g} of its range gave no "
                    f"certified answer that passes the trust check"]


def _tightening(kind: str, frac: float, params) -> str:
    """A tightening of ``DesignMargins.tightened`` in the margin's own units."""
    if kind == "stroke":
        return f"{1e3 * frac * params.stroke:.3g} mm of stroke"
    if kind == "pressure":
        return f"{frac * (params.Ps - params.Pr):.3g} Pa"
    return f"{frac:g} of the current limit"


def _winner(task: TuneTask, answers: list[Answer], executor) -> tuple[Answer | None, list[str]]:
    """The reported answer (module docstring) and what the flags say about the choice.

    The best trusted answer ``top`` (lowest exact MAE, inside the margins, passing the trust checks)
    is reported unless a certified trusted answer lies within ``AGREE_RTOL`` of it: then the best such
    one is (the same value to the agreement tolerance, and a proven stationary point). A certified
    answer further above ``top`` is named in a flag, not reported: on the paper scenario with
    ``--evals 8000 --seed 2`` the ADRC runs ended at 102.59 mm (not certified) and 141.06 mm
    (certified, KKT 2e-6), and preferring any certified answer reported 141.06 mm, a verdict against
    ADRC that its own best run refutes."""
    label, flags = task.label, []
    inside = sorted((a for a in answers if a.inside), key=lambda a: a.score)

    def trusted(a: Answer) -> bool:
        if a.check is None:
            a.check = _trust(task, a, executor)
            if not a.check["passed"]:
                flags.append(f"{label}: {a.name}'s answer failed the trust check: {a.check}")
        return bool(a.check["passed"])

    top = next((a for a in inside if trusted(a)), None)
    if top is None:
        flags.append(f"{label}: no answer was inside the margins and trusted")
        return None, flags
    near = (a for a in inside if a.certificate.converged and a.score <= top.score * (1 + AGREE_RTOL))
    best = next((a for a in near if trusted(a)), None)
    if best is not None:
        return best, flags
    worse = [a for a in inside if a.certificate.converged and a.score > top.score * (1 + AGREE_RTOL)]
    if not worse:
        flags.append(f"{label}: no answer was certified converged, inside the margins and trusted "
                     f"({sum(not a.certificate.converged for a in inside)} inside but not certified)")
    flags.append(f"{label}: reported {top.name}'s answer, NOT certified ({top.certificate.reason}, "
                 f"KKT {top.certificate.optimality:.2e})")
    if worse:
        flags.append(f"{label}: {worse[0].name}'s answer is certified (KKT {worse[0].certificate.optimality:.1e}) "
                     f"at {worse[0].score:.4g} mm, {100 * (worse[0].score / top.score - 1):.1f} % above the "
                     f"reported one: a local optimum of another basin, not reported")
    return top, flags


def _trust(task: TuneTask, a: Answer, executor) -> dict:
    """``trust_check`` of answer ``a`` against the loop its exact numbers come from (``Answer.substeps``)."""
    cfg, check_cfg = task.cfg, task.check_cfg
    if a.substeps is not None:  # a nominal answer of _path_polish: its own loop, for the long run too
        cfg = check_cfg = replace(task.cfg, substeps=a.substeps)
    return trust_check(cfg, task.members[0], a.gains, a.mae_mm, task.margins, check_cfg, task.members,
                       a.worst_mae_mm, task.compiled, executor)


@dataclass(frozen=True)
class RunJob:
    """Independent run ``run`` of ``task``: its global phase and the local phase from its best point; or,
    with ``start`` (gains, controller order), the local phase from there (``TuneTask.start_jobs``)."""

    task: TuneTask
    run: int
    start: tuple | None = None
    direct: bool = False
    """With ``start`` (a nominal set): the per-sample stage (``tuning.local.path_sqp`` on RK4 x PATH_SUBSTEPS)
    directly from there instead of the local phase on the KS aggregates. The ``tuned`` winner is certified
    on those constraints, so for ``tuned_b0`` it is a feasible start with b0 = 1 for them. Measured on the
    paper scenario, 2026-12-22, from each seed's ``tuned`` winner: 93.8612 mm certified (KKT 1.1e-5, 118
    iterations, 26 s) on seed 0, where the KS phase from the same point ended at 101.35 mm (not certified)
    and the set's best other answer at 93.9657 mm; 94.4556 (certified), 94.6090 (stalled) and 93.9699 mm
    (certified) on seeds 1 to 3, above their best other answers (93.9775, 93.9227, 93.9485 mm)."""


def _build_items(tasks) -> list[tuple[str, TuneTask]]:
    """The kernels the tasks use, as items of ``_prebuild``: each task's two objective kernels (once for sets
    that share them, as ADRC ``tuned`` and ``tuned_b0`` do), the batch kernels of each distinct loop once
    (sets of one controller share them), and for a robust set the batch kernels of its trust check's member
    re-runs (``check_cfg``; otherwise built by its finish at the end, one after the other)."""
    items, seen = [], set()
    for t in tasks:
        specs = frozenset(t.problem()._specs.values())
        if specs not in seen:
            seen.add(specs)
            items.append(("problem", t))
        key = (t.cfg, t.robust)
        if key not in seen:
            seen.add(key)
            items.append(("batch", t))
        if t.robust and t.check_cfg is not None and t.check_cfg != t.cfg and (t.check_cfg, "check") not in seen:
            seen.add((t.check_cfg, "check"))
            items.append(("check", t))
    return items


def _prebuild(item: tuple[str, TuneTask]) -> None:
    """Executor task: build (or load) one item of ``_build_items`` into the disk cache, or ("fine", task):
    the per-sample stage's kernels of ``_schedule`` (with derivatives for the SQP, metrics for its exact run)."""
    what, t = item
    if what == "problem":
        t.problem().build()
        return
    if what == "fine":
        fine = _fine_problem(t, compiled=True)
        fine.build(kinds=(True,))
        exact_members(fine.cfg, t.members[:1], t.space.gains(np.full(t.space.n, 0.5)), t.margins)
        return
    u = np.full((lanes.LANES, t.space.n), 0.5)  # one block of lanes: the lane kernels are built too
    firsts = [idx[0] + 1 for idx in structure_groups(t.members[1:])]  # one member of each structure
    members = t.members[:1] + tuple(t.members[k] for k in firsts)
    if what == "check":  # exact_members' kernels: every member structure as a plant input, in lanes
        exact_members(t.check_cfg, t.members[:1] + members * lanes.LANES, t.space.gains(u[0]), t.margins, t.compiled)
        return
    Evaluator(t.space, t.cfg, members, t.margins, t.compiled)(u)


def run_job(item, executor=None) -> tuple[GlobalRun, "Answer | None", float]:
    """Executor task: (RunJob, log) -> (its global run, its refined answer or None if infeasible, the
    seconds it took).
    Seeded by (seed, run) only, so the numbers do not depend on the worker that runs it; BLAS is held
    to one thread (``tune``)."""
    from threadpoolctl import threadpool_limits

    job, log = item
    t, r = job.task, job.run
    t0 = time.perf_counter()
    say = log or (lambda msg: None)
    ctrl, label = t.cfg.controller, t.label
    with threadpool_limits(limits=1):
        def glog(gen, f):
            say(f"[{label} {ctrl}] global run {r + 1}/{t.runs} generation {gen}: best fitness {f:.4f} mm")
        if job.direct:
            return _direct_job(job, say, t0)
        if job.start is not None:
            g = _start_point(t, job, executor)
            say(f"[{label} {ctrl}] run {r + 1}: the local phase starts from the {t.start_from} winner "
                f"({'feasible' if g.feasible else 'infeasible'} on this set's plants)")
        else:
            if t.robust:
                g = _robust_global(t.space, t.cfg, t.members, t.margins, r, t.seed, t.max_evals, t.compiled,
                                   executor, glog)
            else:
                ev = Evaluator(t.space, t.cfg, t.run_members, t.margins, t.compiled, executor)
                g = global_run(ev, r, t.seed, t.max_evals, x0=t.x0 if r == 0 else None, log=glog,
                               sigma0=SIGMA0_BY_CONTROLLER.get(ctrl, SIGMA0))
            say(f"[{label} {ctrl}] global run {r + 1}/{t.runs}: {g.generations} generations, {g.evaluations} "
                f"runs, best {g.best_fitness:.4f} mm ({'feasible' if g.feasible else 'infeasible'}), CMA-ES stop: "
                f"{g.stop}")
            if not g.feasible:
                return g, None, time.perf_counter() - t0
        problem = t.problem(executor=executor if t.robust else None)
        a = _refine(problem, g, t.members, t.margins, t.run_iter, t.objective, t.compiled, executor, say, label)
        a.start = None if job.start is None else t.start_from
    return g, a, time.perf_counter() - t0


def _direct_job(job: "RunJob", say, t0: float) -> tuple[GlobalRun, "Answer | None", float]:
    """``run_job`` of a ``RunJob.direct``: the per-sample stage from the start's point (clipped into the box),
    within ``--max-iter`` (at most PATH_SQP_ITER iterations); no answer if it is not feasible there."""
    t = job.task
    u = np.clip(t.space.unit(list(job.start)), 0.0, 1.0)
    g = GlobalRun(job.run, -1, u, float("nan"), 0, 0, f"start: the {t.start_from} winner, per-sample stage")
    fine = _fine_problem(t, t.compiled)
    r = _path_stage(t, fine, u, min(PATH_SQP_ITER, t.max_iter), f"the {t.start_from} winner", say)
    a = None if r is None else _path_result(t, fine, r, say, None)
    return g, a, time.perf_counter() - t0


GLOBAL_STRESS = 8
"""Members of the robust global phase besides the nominal plant: the worst ones for its first stage."""


def _stress(cfg, members, margins, u, space, compiled, executor) -> tuple[list[int], float]:
    """The GLOBAL_STRESS members of the check set on which unit point ``u`` fares worst (by the global
    phase's fitness), and its worst fitness over all members [mm]."""
    _, _, _, res = exact_members(cfg, members, space.gains(u), margins, compiled, executor)
    fit = [fitness_of(res, k, members[k], margins) for k in range(len(members))]
    return sorted(range(1, len(members)), key=lambda k: (-fit[k], k))[:GLOBAL_STRESS], max(fit)


def _start_point(t: TuneTask, job: "RunJob", executor) -> GlobalRun:
    """The pseudo global run of a start from another set's winner: that point (clipped into this set's box)
    and, for a robust set, the members it fares worst on as the first active set (as ``_robust_global``)."""
    u = np.clip(t.space.unit(list(job.start)), 0.0, 1.0)
    stress, worst = _stress(t.cfg, t.members, t.margins, u, t.space, t.compiled, executor)
    g = GlobalRun(job.run, -1, u, worst, 0, 0, f"start: the {t.start_from} winner")
    if t.robust:
        g.stress = [0] + stress
    return g


def _robust_global(space, cfg, members, margins, r, seed, max_evals, compiled, executor, glog) -> GlobalRun:
    """Robust global run: half the budget on the nominal plant with the set's margins; then the
    GLOBAL_STRESS members of the check set on which that answer fares worst join, and CMA-ES goes on
    from it over all of them (worst member's fitness) with the other half."""
    ev0 = Evaluator(space, cfg, members[:1], margins, compiled, executor)
    g0 = global_run(ev0, r, seed, max(1, max_evals // 2), log=glog)
    stress, _ = _stress(cfg, members, margins, g0.best_u, space, compiled, executor)
    ev = Evaluator(space, cfg, (members[0],) + tuple(members[k] for k in stress), margins, compiled, executor)
    g = global_run(ev, r, seed, max(1, max_evals // 2), x0=g0.best_u, log=glog, screen=64)
    g.stress = [0] + list(stress)
    g.evaluations += g0.evaluations
    g.stop = f"nominal stage: {g0.stop}; stress stage: {g.stop}"
    return g


def _refine(problem, g: GlobalRun, members, margins, max_iter, objective, compiled, executor, say, label) -> Answer:
    """Local phase from one global answer; with several members, scenario exchange (module docstring)."""
    space, cfg = problem.space, problem.cfg
    ctrl = cfg.controller
    u = g.best_u
    if len(members) == 1:
        lr = local_solve(problem, u, [0], max_iter, "single")
        gains = space.gains(lr.u)
        maes, inside, status, _ = exact_members(cfg, members, gains, margins, compiled, executor)
        say(f"[{label} {ctrl}] run {g.run + 1} local: {lr.iterations} SLSQP iterations, "
            f"{lr.certificate.reason} (KKT {lr.certificate.optimality:.2e}), exact MAE {_f(maes[0])} mm, "
            f"{status[0]}{'' if inside[0] else ' (outside the margins)'}")
        return Answer(g.run, gains, lr.certificate, maes[0], status[0], inside[0], iterations=lr.iterations,
                      active_members=[0], ks_gap=problem.ks_gap(lr.values))
    kind = "worst" if objective == "worst" else "mean"
    active = list(getattr(g, "stress", [0]))
    if kind == "mean":
        active = sorted(set(active) | set(range(min(len(members), 9))))
    total = 0
    lr = None
    for rnd in range(MAX_ROUNDS):
        lr = local_solve(problem, u, active, max_iter, kind, call_iter=ROBUST_CALL_ITER)
        total += lr.iterations
        u = lr.u
        gains = space.gains(u)
        maes, inside, status, res = exact_members(cfg, members, gains, margins, compiled, executor)
        t = float(np.max(lr.values.J)) if kind == "worst" else None
        worst = max(range(len(members)), key=lambda k: (maes[k] is not None, maes[k] or 0.0))
        bad = [k for k in range(len(members)) if not inside[k] and k not in active]
        bad.sort(key=lambda k: -violation(res, k, members[k].params, margins) if res.status[k] == "ok" else -1e9)
        new = bad[:NEW_PER_ROUND]
        if kind == "worst" and worst not in active and maes[worst] is not None and t is not None \
                and maes[worst] > t * (1 + 1e-3) and len(new) < NEW_PER_ROUND:
            new.append(worst)
        say(f"[{label} {ctrl}] run {g.run + 1} exchange round {rnd + 1}: {len(active)} active members, "
            f"{lr.certificate.reason} (KKT {lr.certificate.optimality:.2e}), worst exact MAE "
            f"{_f(maes[worst])} mm, {sum(inside)}/{len(members)} members inside the margins")
        if not new:
            if lr.certificate.reason != "iteration limit":
                break
            continue  # nothing to add, but the solve ran out of iterations: the same active set again
        active += new
    cert = lr.certificate
    cert.iterations = total
    if not all(inside):
        cert.converged = False
        cert.reason = "infeasible: a member of the check set leaves the margins"
    return Answer(g.run, gains, cert, maes[0], status[0], all(inside), worst_mae_mm=maes[worst], worst_member=worst,
                  active_members=list(active), iterations=total, ks_gap=problem.ks_gap(lr.values))


def _f(x) -> str:
    return "n/a" if x is None else f"{x:.4f}"
