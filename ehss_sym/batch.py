"""Many gain sets at once: MAE, surrogate, extremes and status without trajectories.

``batch_metrics(scenario, controller, gains, plants=...)`` evaluates the fast-path ``metrics``
kernel (``ehss_sym.fastpath``) over the columns of a gain matrix (and, with ``plants``, of a
parameter matrix: the ``param_input`` kernel) with ``Function.map``, in chunks of a fixed size
mapped by the executor (``ehss_sym.executor``: local forked processes or Dask; ``evaluate_batch``).
A compiled kernel runs 4 columns per call in SIMD lanes (``ehss_sym.lanes``; the same numbers, bit
for bit). Each run gives what ``simulate`` gives for MAE and status (R8): ``invalid`` (|y| reached
the stroke V0/A1: the MAE covers the samples before) or ``diverged`` (a non-finite state) stop the
sums; ``left_domain`` when a pressure left [Pr, Ps] over the valid samples; else ``ok``. No NaN is
returned as a number (None).
Only the fixed-step ``rk`` integrator is batched (CVODES cannot be expanded into the kernel).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from . import lanes
from .closedloop import LoopConfig
from .errors import InputError
from .executor import default_workers, get_executor
from .fastpath import METRIC_NAMES, KernelSpec, kernel, structural_scenario
from .gains import GAIN_NAMES, check_controller, gain_matrix, gains_vector
from .integrators import DEFAULT_SUBSTEPS
from .plant import P_NAMES, parameter_vector
from .scenario import Scenario
from .simulation import loop_config, member_config, resolve_scenario


def default_threads() -> int:
    """Cores available to this process (``ehss_sym.executor.default_workers``)."""
    return default_workers()


@dataclass(frozen=True)
class BatchResult:
    """One row per run (the input order): a gain set, on its own plant when ``plants`` was given."""

    controller: str
    gains: np.ndarray
    """Gain sets, one per row, in the controller's gain order."""
    mae_mm: tuple[float | None, ...]
    """Exact MAE over the valid samples [mm] (None if there is none)."""
    surrogate_mm: tuple[float | None, ...]
    """Smooth MAE surrogate of the tuning objective over all N samples [mm] (None if non-finite)."""
    status: tuple[str, ...]
    """``ok``, ``left_domain``, ``invalid`` or ``diverged`` (R8), against each run's own Ps, Pr, stroke."""
    n_valid: tuple[int, ...]
    """Samples t_1.. used by the MAE (N for a finished run)."""
    extremes: np.ndarray
    """Rows: (y_max, y_min, P1_max, P1_min, P2_max, P2_min) over the valid samples and t_0 [m, Pa]."""
    i_absmax: tuple[float | None, ...] = ()
    """max |i_k| over the currents applied while the run was valid [A] (``simulate``'s max |current|)."""
    stroke_margin_m: tuple[float, ...] = ()
    """V0/A1 - max |y| over the valid samples [m] (> 0 before a stop: the stop sample is not valid)."""
    min_chamber_volume_m3: tuple[float, ...] = ()
    """V0 - A1 max |y| over the valid samples [m^3] (Eq. 4; the smaller of V1, V2 at its worst)."""
    pressure_margin_pa: tuple[float, ...] = ()
    """min(P1_min - Pr, Ps - P1_max, P2_min - Pr, Ps - P2_max) over the valid samples [Pa]; negative
    when a pressure left [Pr, Ps]."""

    def __len__(self) -> int:
        return len(self.status)

    def best_feasible(self, allow_pressure_excursions: bool = False) -> list[int]:
        """Indices of the runs with status ``ok`` (or ``left_domain`` if allowed), lowest MAE first."""
        ok = {"ok", "left_domain"} if allow_pressure_excursions else {"ok"}
        idx = [k for k, s in enumerate(self.status) if s in ok and self.mae_mm[k] is not None]
        return sorted(idx, key=lambda k: (self.mae_mm[k], k))


CHUNK_RUNS = 64
"""Runs per task sent to the executor: fixed, so the split never depends on the number of workers
(each run is computed alone by the same kernel, so the numbers do not depend on it either)."""


@lru_cache(maxsize=64)
def batch_function(spec: KernelSpec, n: int, compiled: bool = True) -> ca.Function:
    """The kernel of ``spec`` mapped serially over n columns (parallelism: ``evaluate_batch``)."""
    if compiled and n >= lanes.LANES:
        f = lanes.lane_map(spec, n)
        if f is not None:
            return f
    f = kernel(spec, compiled)
    return f if n == 1 else f.map(n, "serial")


def _eval_chunk(task) -> np.ndarray:
    """One task: the kernel over the columns of G (and of P with ``param_input``), serially.

    Module-level so that it pickles (forked workers, Dask workers); a worker loads the kernel from
    its disk cache, compiling it there first if needed (or falls back to the VM)."""
    spec, G, P, compiled = task
    f = batch_function(spec, G.shape[1], compiled)
    out = f.call({"g": G, "p": P} if spec.param_input else {"g": G})["stats"]
    return np.array(out).reshape(len(METRIC_NAMES), G.shape[1])


def evaluate_batch(spec: KernelSpec, G: np.ndarray, workers: int | None = None, compiled: bool = True,
                   P: np.ndarray | None = None, executor=None, chunk: int = CHUNK_RUNS) -> np.ndarray:
    """Metrics of the gain columns of G (ng x n) -> (n_metrics x n).

    ``P`` (n_p x n): one parameter column per run (``spec.param_input``). The columns are cut into
    tasks of ``chunk`` runs and mapped by ``executor`` (default ``get_executor(workers)``: forked
    local processes, or Dask when ``$EHSS_DASK_SCHEDULER`` is set). CasADi's ``thread`` map of the
    external kernel measured no faster than serial here (2035 vs 1814 runs/s on 2 cores), two
    processes measured 1.9x. The result does not depend on the executor, workers or chunk.
    """
    if spec.kind != "metrics":
        raise InputError("evaluate_batch needs a 'metrics' kernel")
    G = np.asarray(G, float)
    n = G.shape[1]
    if spec.param_input:
        if P is None or np.shape(P) != (len(P_NAMES), n):
            raise InputError(f"a param_input kernel needs P of shape ({len(P_NAMES)}, {n}), got "
                             f"{None if P is None else np.shape(P)}")
        P = np.asarray(P, float)
    ex = executor if executor is not None else get_executor(workers)
    kernel(spec, compiled)  # compile (or load) once here: local workers find it on disk
    if compiled and n >= lanes.LANES:
        lanes.lane_kernel(spec)  # likewise the lane kernel (None: the scalar one serves)
    bounds = list(range(0, n, max(1, int(chunk)))) + [n]
    tasks = [(spec, G[:, a:b], None if P is None else P[:, a:b], compiled) for a, b in zip(bounds[:-1], bounds[1:])]
    return np.hstack(ex.map(_eval_chunk, tasks))


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _grid_mismatch(a: Scenario, b: Scenario) -> str | None:
    """Name of the first sample-grid field (``fs``, ``horizon``) where plant b differs from scenario a."""
    for name in ("fs", "horizon"):
        if getattr(a, name) != getattr(b, name):
            return name
    return None


def structure_groups(members) -> list[list[int]]:
    """Indices of ``members`` grouped by structure (``fastpath.structural_scenario``), in order of first
    appearance: one ``param_input`` kernel serves each group."""
    groups: dict = {}
    for k, m in enumerate(members):
        groups.setdefault(structural_scenario(m), []).append(k)
    return list(groups.values())


def batch_metrics(scenario="paper", controller: str = "pd", gains=None, mode: str = "sampled",
                  substeps: int = DEFAULT_SUBSTEPS, horizon: float | None = None, threads: int | None = None,
                  compiled: bool = True, cfg: LoopConfig | None = None, plants=None,
                  executor=None, substep_tol: float | None = None) -> BatchResult:
    """Evaluate many gain sets of ``controller`` (rows of ``gains``, or gains dataclasses) at once.

    ``threads``: default all cores. ``cfg`` overrides mode/substeps (it must be an ``rk`` loop of
    the scenario's horizon). The integrator is RK4 with ``substeps`` steps per sample.
    ``plants``: Scenario objects on the sample grid of ``scenario`` (same fs and horizon), one per gain
    row, or one gain row for all of them; evaluated by the ``param_input`` kernel of each plant's
    structure (``structure_groups``: plants that differ only in plant parameters and disturbance share
    one compile; another reference, plant kind or initial state is another kernel).
    ``executor``: what maps the chunks (default ``ehss_sym.executor.get_executor(threads)``).
    ``substep_tol``: choose the substeps of each sample from ``substeps`` up by step doubling to
    this tolerance (``ehss_sym.adaptive``; sampled mode) instead of ``substeps`` in every sample.
    """
    # --- input validation (the same rules as simulate: ehss_sym.gains.gain_matrix) ---
    check_controller(controller)
    sc = resolve_scenario(scenario, horizon)
    G = gain_matrix(controller, gains)
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, (int, np.integer))
                                or threads < 1):
        raise InputError(f"threads must be an integer >= 1 or None (all cores), got {threads!r}")
    members = None
    if plants is not None:
        members = [resolve_scenario(m, horizon) for m in plants]
        if not members:
            raise InputError("plants must be a non-empty list of scenarios")
        for k, m in enumerate(members):
            bad = _grid_mismatch(sc, m)
            if bad is not None:
                raise InputError(f"plants[{k}] differs from the scenario in {bad!r} (every plant must share the "
                                 f"scenario's sample grid: fs and horizon)")
        if len(G) == 1:
            G = np.repeat(G, len(members), axis=0)
        elif len(G) != len(members):
            raise InputError(f"{len(G)} gain rows for {len(members)} plants (allowed: one row, or one per plant)")
    # --- end of input validation ---
    if cfg is None:
        cfg = loop_config(sc, controller, mode, "rk", substeps)
    if executor is None:
        threads = default_threads() if threads is None else max(1, int(threads))
        executor = get_executor(min(threads, len(G)))
    if members is None:
        spec = KernelSpec(sc, cfg, "metrics", substep_tol=substep_tol)
        stats = evaluate_batch(spec, G.T, compiled=compiled, executor=executor)
    else:
        stats = np.empty((len(METRIC_NAMES), len(G)))
        for idx in structure_groups(members):
            m0 = members[idx[0]]
            spec = KernelSpec(m0, member_config(cfg, m0), "metrics", param_input=True, substep_tol=substep_tol)
            P = np.array([parameter_vector(members[k]) for k in idx], float).T
            stats[:, idx] = evaluate_batch(spec, G[idx].T, compiled=compiled, P=P, executor=executor)
    col = {name: stats[k] for k, name in enumerate(METRIC_NAMES)}
    pars = [m.params for m in members] if members is not None else [sc.params] * len(G)
    mae, sur, status, n_valid, iabs, s_margin, v_min, p_margin = [], [], [], [], [], [], [], []
    for k in range(len(G)):
        par = pars[k]
        n = int(col["n_valid"][k])
        reason = int(col["stop_reason"][k])
        if reason == 2:
            s = "diverged"
        elif reason == 1:
            s = "invalid"
        elif (col["P1_min"][k] < par.Pr or col["P1_max"][k] > par.Ps or col["P2_min"][k] < par.Pr
              or col["P2_max"][k] > par.Ps):
            s = "left_domain"
        else:
            s = "ok"
        status.append(s)
        n_valid.append(n)
        mae.append(_num(1e3 * col["abs_err_sum_m"][k] / n) if n > 0 else None)
        sur.append(_num(col["J_mm"][k]))
        iabs.append(_num(col["i_absmax"][k]))
        y_abs = max(col["y_max"][k], -col["y_min"][k])
        s_margin.append(float(par.stroke - y_abs))
        v_min.append(float(par.V0 - par.A1 * y_abs))
        p_margin.append(float(min(col["P1_min"][k] - par.Pr, par.Ps - col["P1_max"][k],
                                  col["P2_min"][k] - par.Pr, par.Ps - col["P2_max"][k])))
    ext = np.vstack([col[n] for n in ("y_max", "y_min", "P1_max", "P1_min", "P2_max", "P2_min")]).T
    return BatchResult(controller, G, tuple(mae), tuple(sur), tuple(status), tuple(n_valid), ext, tuple(iabs),
                       tuple(s_margin), tuple(v_min), tuple(p_margin))
