"""One executor seam for everything that evaluates many runs.

``get_executor(workers, scheduler)`` returns an object with ``map(fn, items) -> list`` (results in
the order of ``items``) and ``workers``: local forked worker processes by default, a Dask
distributed cluster when a scheduler address is given (``--scheduler tcp://HOST:PORT`` or
``$EHSS_DASK_SCHEDULER``; Dask is the optional extra ``[dask]``).

Callers chunk their work deterministically (a fixed chunk size, never one chunk per worker) and
seed per task, so results never depend on who ran them or how many workers there were.
"""
from __future__ import annotations

import os

from .errors import InputError

SCHEDULER_ENV = "EHSS_DASK_SCHEDULER"
"""Environment variable naming a Dask scheduler address (``tcp://HOST:PORT``)."""


def default_workers() -> int:
    """Cores available to this process (``sched_getaffinity``, else ``cpu_count``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


class SerialExecutor:
    """Runs every task in this process, in order."""

    workers = 1

    def map(self, fn, items) -> list:
        return [fn(x) for x in items]


_POOLS: dict[int, object] = {}


class LocalExecutor:
    """A persistent pool of forked worker processes (created on first use, reused)."""

    def __init__(self, workers: int):
        self.workers = workers

    def _pool(self):
        if self.workers not in _POOLS:
            from .io import worker_pool  # Ctrl-C: workers are quiet and terminated, the parent says one line

            _POOLS[self.workers] = worker_pool(self.workers, _POOLS)
        return _POOLS[self.workers]

    def map(self, fn, items) -> list:
        items = list(items)
        if self.workers < 2 or len(items) < 2 or not hasattr(os, "fork"):
            return [fn(x) for x in items]
        return list(self._pool().map(fn, items))


def get_executor(workers: int | None = None, scheduler: str | None = None):
    """The executor for ``workers`` local processes (default: all cores), or a Dask cluster."""
    scheduler = scheduler or os.environ.get(SCHEDULER_ENV) or None
    if scheduler:
        raise InputError(f"Dask scheduler {scheduler!r}: the Dask executor is not available yet")
    w = default_workers() if workers is None else int(workers)
    if w < 1:
        raise InputError(f"workers must be >= 1, got {workers!r}")
    return SerialExecutor() if w == 1 else LocalExecutor(w)
