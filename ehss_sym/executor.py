"""One executor seam for everything that evaluates many runs.

``get_executor(workers, scheduler)`` returns an object with ``map(fn, items) -> list`` (results in
the order of ``items``), ``submit(fn, item) -> future`` and ``wait_first(futures) -> the done ones``
(for work whose next tasks depend on what has finished: ``tuning.tuner.tune_many``) and ``workers``:
local forked worker processes by default, a Dask distributed cluster when a scheduler address is
given (``--scheduler tcp://HOST:PORT`` or ``$EHSS_DASK_SCHEDULER``; Dask is the optional extra ``[dask]``).

Callers chunk their work deterministically (a fixed chunk size, never one chunk per worker) and
seed per task, so results never depend on who ran them or how many workers there were. ``fn`` must
be a module-level function and ``items`` picklable (they travel to other processes or machines).

On Dask, a worker builds the compiled kernels it needs into its own cache (``$EHSS_CACHE_DIR`` or
``~/.cache/ehss_sym`` on that machine, keyed by source hash as locally) or falls back to CasADi's
virtual machine when it has no compiler; when a worker dies, Dask reruns its tasks elsewhere.
"""
from __future__ import annotations

import operator
import atexit
import os
import uuid

from .errors import InputError

SCHEDULER_ENV = "EHSS_DASK_SCHEDULER"
"""Environment variable naming a Dask scheduler address (``tcp://HOST:PORT``)."""
CONNECT_TIMEOUT_S = 20.0
"""How long to wait for a Dask scheduler before giving up [s]."""


def default_workers() -> int:
    """Cores available to this process (``sched_getaffinity``, else ``cpu_count``)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def _done_future(fn, item):
    """A finished ``concurrent.futures.Future`` of ``fn(item)``, run here and now."""
    import concurrent.futures

    f = concurrent.futures.Future()
    try:
        f.set_result(fn(item))
    except Exception as exc:  # noqa: BLE001 - handed to whoever asks for the result, as a pool would
        f.set_exception(exc)
    return f


def _wait_first(futures) -> set:
    """The done ones among ``concurrent.futures`` futures, waiting until at least one is."""
    import concurrent.futures

    return set(concurrent.futures.wait(futures, return_when=concurrent.futures.FIRST_COMPLETED).done)


class SerialExecutor:
    """Runs every task in this process, in order."""

    workers = 1

    def map(self, fn, items) -> list:
        return [fn(x) for x in items]

    def submit(self, fn, item):
        return _done_future(fn, item)

    def wait_first(self, futures) -> set:
        return _wait_first(futures)


_POOLS: dict[int, object] = {}


def _shutdown_pools() -> None:
    """At exit: shut the persistent pools down while the interpreter is whole (otherwise CPython's pool
    thread prints "Exception ignored in ... weakref_cb" during finalisation)."""
    for pool in list(_POOLS.values()):
        try:
            pool.shutdown(wait=True, cancel_futures=True)
        except Exception:  # noqa: BLE001 - best effort at exit
            pass
    _POOLS.clear()


atexit.register(_shutdown_pools)


def _in_worker() -> bool:
    """Whether this process is itself a pool worker: a task there never opens a pool of its own (a
    forked worker has no pool threads, and a nested pool would only oversubscribe the cores)."""
    import multiprocessing

    return multiprocessing.parent_process() is not None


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
        if self.workers < 2 or len(items) < 2 or not hasattr(os, "fork") or _in_worker():
            return [fn(x) for x in items]
        return list(self._pool().map(fn, items))

    def submit(self, fn, item):
        """``fn(item)`` on a worker (here, inside a worker or without ``fork``): a ``concurrent.futures.Future``."""
        if self.workers < 2 or not hasattr(os, "fork") or _in_worker():
            return _done_future(fn, item)
        return self._pool().submit(fn, item)

    def wait_first(self, futures) -> set:
        return _wait_first(futures)


class DaskExecutor:
    """Tasks on a Dask distributed cluster: one Dask task per item, gathered in order.

    ``client``: a ``distributed.Client`` (e.g. on a ``LocalCluster``) or a scheduler address.
    Tasks are impure (never deduplicated or cached across calls); a task lost with its worker is
    rerun by Dask on another one, and the results are the same numbers.
    """

    def __init__(self, client):
        try:
            from distributed import Client
        except ImportError:
            raise InputError("the Dask executor needs the optional extra: pip install -e '.[dask]'") from None
        if isinstance(client, Client):
            self.client = client
        else:
            try:
                self.client = Client(str(client), timeout=CONNECT_TIMEOUT_S, set_as_default=False)
            except (OSError, TimeoutError) as exc:
                raise InputError(f"cannot reach the Dask scheduler {client!r}: {str(exc).splitlines()[0]} "
                                 f"(allowed: a running scheduler's tcp://HOST:PORT)") from None

    @property
    def workers(self) -> int:
        """Worker threads on the cluster now (tasks that can run at once)."""
        info = self.client.scheduler_info()
        return max(1, sum(w.get("nthreads", 1) for w in info.get("workers", {}).values()))

    def map(self, fn, items) -> list:
        items = list(items)
        if not items:
            return []
        tag = uuid.uuid4().hex[:12]
        futures = self.client.map(fn, items, key=[f"ehss-{tag}-{k}" for k in range(len(items))], pure=False)
        return self.client.gather(futures)

    def submit(self, fn, item):
        """``fn(item)`` as one Dask task: a ``distributed.Future`` (``.result()`` as in concurrent.futures)."""
        return self.client.submit(fn, item, key=f"ehss-{uuid.uuid4().hex[:12]}", pure=False)

    def wait_first(self, futures) -> set:
        from distributed import as_completed  # on this client's loop (it need not be the default client)

        futures = list(futures)
        first = next(as_completed(futures, loop=self.client.loop))
        return {first} | {f for f in futures if f.done()}


_DASK: dict[str, DaskExecutor] = {}


def get_executor(workers: int | None = None, scheduler=None):
    """The executor for ``workers`` local processes (default: all cores), or a Dask cluster.

    ``scheduler``: a Dask scheduler address ``tcp://HOST:PORT`` (default ``$EHSS_DASK_SCHEDULER``)
    or a ``distributed.Client``; then ``workers`` is ignored (the cluster has its own).
    """
    scheduler = scheduler or os.environ.get(SCHEDULER_ENV) or None
    if scheduler is not None:
        if not isinstance(scheduler, str):
            return DaskExecutor(scheduler)
        if "://" not in scheduler:
            raise InputError(f"Dask scheduler address {scheduler!r} is not a URL (allowed: tcp://HOST:PORT)")
        if scheduler not in _DASK:
            _DASK[scheduler] = DaskExecutor(scheduler)
        return _DASK[scheduler]
    try:
        if isinstance(workers, bool):
            raise TypeError
        w = default_workers() if workers is None else operator.index(workers)
    except TypeError:
        raise InputError(f"workers must be an integer >= 1, got {workers!r}") from None
    if w < 1:
        raise InputError(f"workers must be >= 1, got {workers!r}")
    return SerialExecutor() if w == 1 else LocalExecutor(w)


def add_scheduler_argument(parser) -> None:
    """``--scheduler tcp://HOST:PORT`` on a command that sweeps (default ``$EHSS_DASK_SCHEDULER``)."""
    parser.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                        help=f"run the sweep on this Dask scheduler (default ${SCHEDULER_ENV}, else local "
                             "worker processes; needs pip install -e '.[dask]')")
