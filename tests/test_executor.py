"""The executor seam (``ehss_sym.executor``): local pool, serial, Dask on a LocalCluster.

Truth: the serial executor in this process (the same kernel over the same columns). Every other
executor, worker count and chunk size must give the same bytes. The Dask tests start a
``distributed.LocalCluster`` of 2 worker processes (slow: a few seconds to start) and kill one
worker in the middle of a sweep (Dask reruns its tasks; the result must still be complete and equal).
"""
from __future__ import annotations

import os
import signal
import sys
import threading
import time

import numpy as np
import pytest

from ehss_sym import executor as ex_mod
from ehss_sym.batch import _eval_chunk, batch_metrics, evaluate_batch
from ehss_sym.errors import InputError
from ehss_sym.executor import LocalExecutor, SerialExecutor, get_executor
from ehss_sym.fastpath import KernelSpec
from ehss_sym.plant import parameter_vector
from ehss_sym.scenario import preset, with_overrides
from ehss_sym.simulation import loop_config

distributed = pytest.importorskip("distributed")

PLANTS = [with_overrides(preset("paper"), d) for d in
          ({}, {"m": 7.7}, {"Ps": 1.8e6, "fb_amplitude": 0.1}, {"V0": 1.035e-4}, {"beta": 1.6e7})]


def _sweep(n: int, horizon: float = 0.2):
    """A fixed pseudo-random PD sweep over the plants: (spec, G, P)."""
    sc = preset("paper").with_horizon(horizon)
    rng = np.random.default_rng(11)
    G = np.vstack([10 ** rng.uniform(0, 2.5, n), 10 ** rng.uniform(-1, 1.5, n)])
    P = np.array([parameter_vector(PLANTS[k % len(PLANTS)]) for k in range(n)]).T
    return KernelSpec(sc, loop_config(sc, "pd", "sampled", "rk", 4), "metrics", param_input=True), G, P


def test_get_executor_kinds_and_bad_input(monkeypatch):
    monkeypatch.delenv(ex_mod.SCHEDULER_ENV, raising=False)
    assert isinstance(get_executor(1), SerialExecutor)
    assert isinstance(get_executor(2), LocalExecutor) and get_executor(2).workers == 2
    for bad in (0, -1, 1.5, "2", True):
        with pytest.raises(InputError, match="workers"):
            get_executor(bad)
    with pytest.raises(InputError, match="tcp://HOST:PORT"):
        get_executor(2, "localhost:8786")


def test_unreachable_scheduler_is_one_input_error(monkeypatch):
    """Nothing listens on the port: an InputError naming the address, after the (shortened) timeout."""
    monkeypatch.setattr(ex_mod, "CONNECT_TIMEOUT_S", 1.0)
    monkeypatch.setenv(ex_mod.SCHEDULER_ENV, "tcp://127.0.0.1:9")
    with pytest.raises(InputError, match="127.0.0.1:9"):
        get_executor(2)


@pytest.fixture(scope="module")
def cluster():
    """A LocalCluster of 2 worker processes, 1 thread each (shared by the Dask tests of this module)."""
    cl = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=40)
    client = distributed.Client(cl, set_as_default=False)
    yield client
    client.close()
    cl.close()


@pytest.mark.slow
def test_dask_local_cluster_gives_the_local_pool_bytes(cluster, monkeypatch):
    """Same sweep through the serial executor, the local pool (2 processes) and Dask (2 worker
    processes), with three chunk sizes: byte-identical; batch_metrics through Dask == local too."""
    spec, G, P = _sweep(37)
    ref = evaluate_batch(spec, G, P=P, executor=SerialExecutor(), chunk=37)
    dask_ex = get_executor(scheduler=cluster)
    assert dask_ex.workers == 2
    for chunk in (1, 8, 64):
        assert evaluate_batch(spec, G, P=P, executor=get_executor(2), chunk=chunk).tobytes() == ref.tobytes()
        assert evaluate_batch(spec, G, P=P, executor=dask_ex, chunk=chunk).tobytes() == ref.tobytes()
    a = batch_metrics("paper", "pd", [[45.0, 14.0]], horizon=0.5, plants=PLANTS, executor=dask_ex)
    b = batch_metrics("paper", "pd", [[45.0, 14.0]], horizon=0.5, plants=PLANTS, threads=2)
    assert (a.status, a.mae_mm, a.i_absmax, a.pressure_margin_pa, a.extremes.tobytes()) == \
        (b.status, b.mae_mm, b.i_absmax, b.pressure_margin_pa, b.extremes.tobytes())


def _slow_chunk(task):
    """A real chunk, slowed down so that a worker can be killed while tasks are in flight."""
    time.sleep(0.15)
    return _eval_chunk(task)


@pytest.mark.slow
def test_killing_a_worker_mid_sweep_still_gives_the_complete_identical_result(cluster):
    """40 tasks of 1 run, 0.15 s each, on 2 workers (~3 s); one worker is SIGKILLed after 0.8 s. Dask
    reruns the lost tasks (the nanny restarts the worker): all 40 results, equal to the serial ones."""
    import cloudpickle

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers cannot import the tests
    spec, G, P = _sweep(40)
    tasks = [(spec, G[:, k:k + 1], P[:, k:k + 1], True) for k in range(40)]
    ref = np.hstack([_eval_chunk(t) for t in tasks])
    dask_ex = get_executor(scheduler=cluster)
    pids = cluster.run(os.getpid)
    out = {}
    th = threading.Thread(target=lambda: out.setdefault("r", dask_ex.map(_slow_chunk, tasks)))
    th.start()
    time.sleep(0.8)
    victim = sorted(pids.values())[0]
    os.kill(victim, signal.SIGKILL)
    th.join(timeout=50)
    assert not th.is_alive(), "the sweep did not finish after the worker was killed"
    got = np.hstack(out["r"])
    assert got.shape == ref.shape and got.tobytes() == ref.tobytes()
    assert victim not in cluster.run(os.getpid).values()


def _square(x):
    return x * x


def _nested_sum(n):
    """A task that maps again: inside a pool worker the inner map must run in that worker."""
    return sum(LocalExecutor(2).map(_square, range(n)))


def test_a_task_that_maps_again_runs_its_map_in_its_worker():
    """The tuner's runs are pool tasks whose batches call the executor again: the nested map must
    not open a pool of its own (a forked worker has no pool threads: it hung) and gives the sums
    n(n-1)(2n-1)/6."""
    out = LocalExecutor(2).map(_nested_sum, [3, 4, 5])
    assert out == [n * (n - 1) * (2 * n - 1) // 6 for n in (3, 4, 5)]


def _fail(x):
    raise ValueError(f"bad {x}")


@pytest.mark.parametrize("make", [SerialExecutor, lambda: LocalExecutor(2)], ids=["serial", "pool"])
def test_submit_and_wait_first_give_each_tasks_result_or_its_error(make):
    """``submit`` / ``wait_first`` (``tuning.tuner._schedule``): every future's result is fn(item), 0..9
    squared; waiting returns at least one done future each time until all are; an error is raised by
    ``result()``, not lost."""
    ex = make()
    futures = {ex.submit(_square, k): k for k in range(10)}
    got, pending = {}, set(futures)
    while pending:
        done = ex.wait_first(pending)
        assert done and done <= pending
        for f in done:
            got[futures[f]] = f.result()
        pending -= done
    assert got == {k: k * k for k in range(10)}
    with pytest.raises(ValueError, match="bad 3"):
        ex.submit(_fail, 3).result()


def _nested_submit(n):
    """Inside a pool worker ``submit`` runs in that worker (no pool of its own), like ``map``."""
    f = LocalExecutor(2).submit(_square, n)
    return f.done(), f.result()


def test_submit_inside_a_worker_runs_there():
    assert LocalExecutor(2).map(_nested_submit, [3, 4]) == [(True, 9), (True, 16)]


@pytest.mark.slow
def test_dask_submit_and_wait_first(cluster):
    dask_ex = get_executor(scheduler=cluster)
    futures = {dask_ex.submit(_square, k): k for k in range(6)}
    done = set()
    while len(done) < len(futures):
        done |= dask_ex.wait_first(set(futures) - done)
    assert sorted(f.result() for f in futures) == sorted(k * k for k in range(6))


@pytest.mark.slow
def test_tuning_on_dask_gives_the_serial_answers(cluster):
    """``tuning.tuner.tune_many`` through Dask (runs and finishes as Dask tasks, ``_schedule``) against the
    serial executor in this process: the same gains, certificates and MAEs of a short PD set (2 runs)."""
    from ehss_sym.margins import DesignMargins
    from tuning import tuner
    from tuning.space import SearchSpace

    sc = preset("paper").with_horizon(0.3)
    space = SearchSpace.build("pd", ("Kp", "Kd"), [2.0, 0.06])

    def task():
        return tuner.TuneTask("tuned", space, loop_config(sc, "pd", "sampled", "rk", 4), (sc,), DesignMargins(), 2, 3,
                              40, 20)

    got = tuner.tune_many([task()], get_executor(scheduler=cluster))[0]
    want = tuner.tune_many([task()], SerialExecutor())[0]
    key = [(a.run, list(a.gains), a.mae_mm, a.certificate.optimality, a.certificate.reason) for a in want.answers]
    assert [(a.run, list(a.gains), a.mae_mm, a.certificate.optimality, a.certificate.reason) for a in got.answers] == key
    assert want.best is not None and list(got.best.gains) == list(want.best.gains) and got.agreement == want.agreement
