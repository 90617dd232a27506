"""Many gain sets at once: MAE, surrogate, extremes and status without trajectories.

``batch_metrics(scenario, controller, gains)`` evaluates the fast-path ``metrics`` kernel
(``ehss_sym.fastpath``) over the columns of a gain matrix with ``Function.map``, split over
forked worker processes, one per core (``evaluate_batch``). Each run gives what ``simulate`` gives
for MAE and status (R8): ``invalid`` (|y| reached the stroke V0/A1: the MAE covers the samples
before) or ``diverged`` (a non-finite state) stop the sums; ``left_domain`` when a pressure
left [Pr, Ps] over the valid samples; else ``ok``. No NaN is returned as a number (None).
Only the fixed-step ``rk`` integrator is batched (CVODES cannot be expanded into the kernel).
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from .closedloop import LoopConfig
from .errors import InputError
from .fastpath import METRIC_NAMES, KernelSpec, kernel
from .gains import GAIN_NAMES, check_controller, gain_matrix, gains_vector
from .integrators import DEFAULT_SUBSTEPS
from .simulation import loop_config, resolve_scenario


def default_threads() -> int:
    """Cores available to this process (``sched_getaffinity``, else ``cpu_count``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class BatchResult:
    """One row per gain set (the input order)."""

    controller: str
    gains: np.ndarray
    """Gain sets, one per row, in the controller's gain order."""
    mae_mm: tuple[float | None, ...]
    """Exact MAE over the valid samples [mm] (None if there is none)."""
    surrogate_mm: tuple[float | None, ...]
    """Smooth MAE surrogate of the tuning objective over all N samples [mm] (None if non-finite)."""
    status: tuple[str, ...]
    """``ok``, ``left_domain``, ``invalid`` or ``diverged`` (R8)."""
    n_valid: tuple[int, ...]
    """Samples t_1.. used by the MAE (N for a finished run)."""
    extremes: np.ndarray
    """Rows: (y_max, y_min, P1_max, P1_min, P2_max, P2_min) over the valid samples and t_0 [m, Pa]."""

    def __len__(self) -> int:
        return len(self.status)

    def best_feasible(self, allow_pressure_excursions: bool = False) -> list[int]:
        """Indices of the runs with status ``ok`` (or ``left_domain`` if allowed), lowest MAE first."""
        ok = {"ok", "left_domain"} if allow_pressure_excursions else {"ok"}
        idx = [k for k, s in enumerate(self.status) if s in ok and self.mae_mm[k] is not None]
        return sorted(idx, key=lambda k: (self.mae_mm[k], k))


@lru_cache(maxsize=64)
def batch_function(spec: KernelSpec, n: int, compiled: bool = True) -> ca.Function:
    """``metrics`` kernel mapped serially over n gain columns (parallelism: ``evaluate_batch``)."""
    f = kernel(spec, compiled)
    return f if n == 1 else f.map(n, "serial")


_POOL: dict[int, object] = {}


def _pool(workers: int):
    """A persistent pool of forked worker processes (created on first use, reused)."""
    if workers not in _POOL:
        from .io import worker_pool  # Ctrl-C: workers are quiet and terminated, the parent says one line

        _POOL[workers] = worker_pool(workers, _POOL)
    return _POOL[workers]


def _eval_chunk(spec: KernelSpec, G: np.ndarray) -> np.ndarray:
    """Worker: the compiled kernel over the columns of G, serially (loaded from the disk cache)."""
    return np.array(batch_function(spec, G.shape[1], True)(G)).reshape(len(METRIC_NAMES), G.shape[1])


def evaluate_batch(spec: KernelSpec, G: np.ndarray, workers: int, compiled: bool = True) -> np.ndarray:
    """Metrics of the gain columns of G (ng x n) -> (n_metrics x n).

    With a compiled kernel and ``workers`` > 1 the columns are split over forked processes:
    CasADi's ``thread`` map of the external kernel measured no faster than serial here (2035 vs
    1814 runs/s on 2 cores), two processes measured 1.9x. Each run is independent, so the
    result does not depend on the split.
    """
    n = G.shape[1]
    if not compiled or workers < 2 or n < 2 * workers or not hasattr(os, "fork"):
        return np.array(batch_function(spec, n, compiled)(G)).reshape(len(METRIC_NAMES), n)
    kernel(spec, compiled)  # compile (or load) once in the parent: the workers find it on disk
    chunks = np.array_split(np.arange(n), workers)
    parts = _pool(workers).map(_eval_chunk, [spec] * workers, [G[:, c] for c in chunks])
    return np.hstack(list(parts))


def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def batch_metrics(scenario="paper", controller: str = "pd", gains=None, mode: str = "sampled",
                  substeps: int = DEFAULT_SUBSTEPS, horizon: float | None = None, threads: int | None = None,
                  compiled: bool = True, cfg: LoopConfig | None = None) -> BatchResult:
    """Evaluate many gain sets of ``controller`` (rows of ``gains``, or gains dataclasses) at once.

    ``threads``: default all cores. ``cfg`` overrides mode/substeps (it must be an ``rk`` loop of
    the scenario's horizon). The integrator is RK4 with ``substeps`` steps per sample.
    """
    # --- input validation (the same rules as simulate: ehss_sym.gains.gain_matrix) ---
    check_controller(controller)
    sc = resolve_scenario(scenario, horizon)
    G = gain_matrix(controller, gains)
    if threads is not None and (isinstance(threads, bool) or not isinstance(threads, (int, np.integer))
                                or threads < 1):
        raise InputError(f"threads must be an integer >= 1 or None (all cores), got {threads!r}")
    # --- end of input validation ---
    if cfg is None:
        cfg = loop_config(sc, controller, mode, "rk", substeps)
    spec = KernelSpec(sc, cfg, "metrics")
    threads = default_threads() if threads is None else max(1, int(threads))
    stats = evaluate_batch(spec, G.T, min(threads, len(G)), compiled)
    col = {name: stats[k] for k, name in enumerate(METRIC_NAMES)}
    par = sc.params
    mae, sur, status, n_valid = [], [], [], []
    for k in range(len(G)):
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
    ext = np.vstack([col[n] for n in ("y_max", "y_min", "P1_max", "P1_min", "P2_max", "P2_min")]).T
    return BatchResult(controller, G, tuple(mae), tuple(sur), tuple(status), tuple(n_valid), ext)
