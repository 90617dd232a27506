"""``python -m benchmarks``: measure the fast path and write results/benchmarks.{json,md}.

(0) accuracy first: every case of ``results/tuned_gains.json`` (paper, tuned, robust, tuned_b0 sets;
    Table II runs up to its stop) and the optimal currents of ``results/limit.json`` (open loop) is run
    with CVODES at rtol 1e-10 and with each fast setting (RK4 with 1..128 steps per sample, and
    substeps chosen per sample by step doubling,
    ``ehss_sym.adaptive``); the *accurate* setting is the cheapest whose relative MAE difference is
    <= 1e-6 on every case. The ``*_accurate*`` figures are measured at it;
(a) one 5 s closed-loop run, PD and ADRC: fast path vs a plain scipy ``solve_ivp`` loop
    (``benchmarks.scipy_loop``, its own MAE difference to CVODES reported), as a ratio;
(b) MAE plus exact gradient (PD 2 gains, ADRC 7 gains) over the forward run, and over central
    finite differences on the fast path (2 x n_gains forward runs);
(c) batch throughput (runs per second) for 64 and 1024 gain sets, all cores (SIMD lanes of
    ``ehss_sym.lanes``; the accurate batch also without them, as a ratio), and through a Dask
    ``LocalCluster`` of as many worker processes against the local pool for 10^4 runs;
(d) compile time, cold (empty cache) and cached (a new process would only load the .so);
(e) wall time of the default ``python -m tuning.optimize``, cold cache and warm.
Every time is the median of repeated runs after a warm-up, ratios are of times measured in the same
run. Keys without suffix are at one RK4 step per sample (labelled with their error), ``_substeps4``
at 4 steps. Nothing here fails on a time.
"""
from __future__ import annotations

import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np
import scipy

from ehss_sym import fastpath, simulate
from ehss_sym.batch import CHUNK_RUNS, batch_metrics, default_threads, evaluate_batch
from ehss_sym.executor import get_executor
from ehss_sym.fastpath import METRIC_NAMES, KernelSpec, kernel
from ehss_sym.gains import GAIN_NAMES
from ehss_sym.lanes import LANES
from ehss_sym.simulation import loop_config, resolve_scenario

from . import scipy_loop

PD_GAINS = [47.55887950567462, 14.725616478520319]
"""A tuned PD set (status ok over 5 s, pressures near their bounds)."""
ADRC_GAINS = [1.0, 187202.0239074596, 2019.437519847624, 1469.6252989870054, 1435937.3528204472,
              2451127.931829386, 5.99013793348713, 23.617975975210257]
"""A tuned ADRC set (status ok over 5 s; Table II leaves the domain at 0.162 s, which would freeze the plant)."""
GAINS = {"pd": PD_GAINS, "adrc": ADRC_GAINS}
TARGETS = {"forward_speedup": 1000.0, "grad_over_forward_pd": 3.0, "grad_over_forward_adrc": 3.0,
           "batch_runs_per_s": 3000.0, "tune_default_wall_s": 150.0, "dask_over_pool": 0.7,
           "mae_rel_diff_accurate": 1e-6}
ACCURACY = 1e-6
"""Relative MAE difference to the CVODES reference that a setting must meet on every case."""
REF_RTOL = 1e-12
"""Tolerance (rtol = atol) of the CVODES reference. The issue names 1e-10, but CVODES at 1e-10 is itself
8e-7 off on the bound-riding ADRC set (measured: 1e-10 119.9398211, 1e-11 119.9397215, 1e-12
119.9397213 mm; RK4 x128 119.9397236), too close to the 1e-6 target to judge it; the table also
shows how far CVODES at 1e-10 is from this reference."""
UNIFORM = (1, 2, 4, 8, 16, 32, 64, 128)
"""RK4 steps per sample tried (through ``simulate``, the same discretisation as the kernels)."""
ADAPTIVE = (1e-6, 1e-7, 5e-8, 2e-8, 1e-8)
"""Step-doubling tolerances tried (``KernelSpec.substep_tol``, from 1 substep per sample)."""
MAX_COMPILED_UNIFORM = 32
"""Uniform settings above this are not compiled for timing (the unrolled C grows past 30k lines)."""


def median_time(fn, repeat: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def paired_cpu_times(fns, repeat: int, warmup: int = 1) -> list[float]:
    """Median CPU time (``time.process_time``) of each function, measured in alternation, so a load
    change on the shared machine hits all of them alike (single-process figures only)."""
    for _ in range(warmup):
        for fn in fns:
            fn()
    ts = [[] for _ in fns]
    for _ in range(repeat):
        for k, fn in enumerate(fns):
            t0 = time.process_time()
            fn()
            ts[k].append(time.process_time() - t0)
    return [statistics.median(t) for t in ts]


def cfg_of(sc, ctrl, substeps):
    return loop_config(sc, ctrl, "sampled", "rk", substeps, 1e-8, 1e-10)


OPEN_LOOP = "open loop"
"""The 'controller' of a case that is a held current sequence (``tuning.limit``'s optimal current)."""


def load_cases(path: Path, limit_path: Path | None = None, n_samples: int | None = None) -> list[tuple[str, str, list[float]]]:
    """(name, controller, gains): the two timing sets, every gain set of ``tuned_gains.json``, then the
    optimal current of each verified profile of ``limit.json`` (controller ``OPEN_LOOP``, 'gains' the
    current) when it has ``n_samples`` samples."""
    cases = [("bench_pd", "pd", PD_GAINS), ("bench_adrc", "adrc", ADRC_GAINS)]
    if path.is_file():
        for gs in json.loads(path.read_text())["gain_sets"]:
            c = gs["controller"]
            cases.append((f"{c}_{gs['label']}", c, [float(gs["gains"][n]) for n in GAIN_NAMES[c]]))
    if limit_path is not None and limit_path.is_file():
        lim = json.loads(limit_path.read_text())
        if lim.get("scenario") == "paper":
            for name, prof in lim.get("profiles", {}).items():
                cur = prof.get("current") or []
                if prof.get("status") == "verified" and len(cur) == n_samples:
                    cases.append((f"limit_{name}", OPEN_LOOP, [float(v) for v in cur]))
    return cases


def open_loop_row(sc, current) -> dict:
    """The accuracy row of an optimal current: CVODES, uniform RK4 and step doubling (from 1 substep, as
    the closed-loop ``adaptive_TOL`` settings) on the same input, each up to where it leaves the domain."""
    from tuning.ocp import simulate_open_loop

    ref = simulate_open_loop(sc, current, rtol=REF_RTOL, atol=REF_RTOL)
    c10 = simulate_open_loop(sc, current, rtol=1e-10, atol=1e-10)
    n_ref = len(ref.t) - 1

    def diff(run):
        return _rel_diff(run.mae_mm, len(run.t) - 1, ref)

    row = {"controller": OPEN_LOOP, "status": ref.domain.status, "cvodes_mae_mm": ref.mae_mm,
           "valid_samples": n_ref, "rel_diff": {}, "cvodes_1e-10_rel_diff": diff(c10)}
    for n in UNIFORM:
        row["rel_diff"][setting_name(n, None)] = diff(simulate_open_loop(sc, current, integrator="rk", substeps=n))
    for tol in ADAPTIVE:
        run = simulate_open_loop(sc, current, integrator="adaptive", substeps=1, substep_tol=tol)
        row["rel_diff"][setting_name(1, tol)] = diff(run)
    return row


def setting_name(substeps: int, tol: float | None) -> str:
    return f"rk{substeps}" if tol is None else f"adaptive_{tol:g}"


def _rel_diff(mae: float | None, n_valid: int, ref) -> float:
    """|MAE / MAE_cvodes - 1| (inf if the run has no MAE or stops at another sample than CVODES).
    ``ref`` a closed-loop ``simulate`` result or an open-loop run (``tuning.ocp.OpenLoopRun``)."""
    ref_mae = ref.mae_mm if hasattr(ref, "mae_mm") else ref.metrics.mae_mm
    if mae is None or ref_mae is None or n_valid != len(ref.t) - 1:
        return math.inf
    return abs(mae / ref_mae - 1)


def accuracy(sc, cases, log) -> dict:
    """Relative MAE difference to CVODES (``REF_RTOL``) of every case at every setting."""
    table = {}
    for name, ctrl, g in cases:
        if ctrl == OPEN_LOOP:
            table[name] = row = open_loop_row(sc, g)
            log(f"accuracy {name} ({row['status']}, open loop): "
                + ", ".join(f"{k} {v:.1e}" for k, v in row["rel_diff"].items()))
            continue
        ref = simulate(sc, ctrl, g, integrator="cvodes", rtol=REF_RTOL, atol=REF_RTOL)
        c10 = simulate(sc, ctrl, g, integrator="cvodes", rtol=1e-10, atol=1e-10)
        row = {"controller": ctrl, "status": ref.status, "cvodes_mae_mm": ref.metrics.mae_mm,
               "valid_samples": len(ref.t) - 1, "rel_diff": {},
               "cvodes_1e-10_rel_diff": _rel_diff(c10.metrics.mae_mm, len(c10.t) - 1, ref)}
        for n in UNIFORM:
            r = simulate(sc, ctrl, g, integrator="rk", substeps=n)
            row["rel_diff"][setting_name(n, None)] = _rel_diff(r.metrics.mae_mm, len(r.t) - 1, ref)
        for tol in ADAPTIVE:
            st = np.array(kernel(KernelSpec(sc, cfg_of(sc, ctrl, 1), "metrics", substep_tol=tol))(g=g)["stats"]).ravel()
            n_valid = int(st[METRIC_NAMES.index("n_valid")])
            mae = 1e3 * st[METRIC_NAMES.index("abs_err_sum_m")] / n_valid if n_valid else None
            row["rel_diff"][setting_name(1, tol)] = _rel_diff(mae, n_valid, ref)
        table[name] = row
        log(f"accuracy {name} ({ref.status}, {len(ref.t) - 1} samples): "
            + ", ".join(f"{k} {v:.1e}" for k, v in row["rel_diff"].items()))
    return table


def accurate_setting(sc, table: dict, repeat: int, out: dict, log) -> tuple[int, float | None]:
    """The cheapest setting meeting ``ACCURACY`` on every case: (substeps, substep_tol or None)."""
    settings = list(next(iter(table.values()))["rel_diff"])
    worst = {s: max(row["rel_diff"][s] for row in table.values()) for s in settings}
    out["accuracy_worst_rel_diff"] = {s: (v if math.isfinite(v) else None) for s, v in worst.items()}
    ok = [s for s in settings if worst[s] <= ACCURACY]
    cand = []
    first_uniform = next((n for n in UNIFORM if worst[setting_name(n, None)] <= ACCURACY), None)
    if first_uniform is not None and first_uniform <= MAX_COMPILED_UNIFORM:
        cand.append((first_uniform, None))
    loosest = next((t for t in ADAPTIVE if worst[setting_name(1, t)] <= ACCURACY), None)
    if loosest is not None:
        cand.append((1, loosest))
    out["accurate_settings_meeting_target"] = ok
    out["uniform_substeps_needed"] = first_uniform
    if not cand:  # the target is not met: time the most accurate step-doubling setting, and say which case fails
        tol = min(ADAPTIVE, key=lambda t: worst[setting_name(1, t)])
        cand.append((1, tol))
        failing = sorted(name for name, row in table.items() if min(row["rel_diff"].values()) > ACCURACY)
        out["accuracy_failing_cases"] = failing
        log(f"no setting meets {ACCURACY:g} on every case (not met on: {', '.join(failing) or 'no single case'}); "
            f"timing the most accurate one, {setting_name(1, tol)}")
    cost = {}
    for n, tol in cand:
        t = 0.0
        for ctrl, g in GAINS.items():
            f = kernel(KernelSpec(sc, cfg_of(sc, ctrl, n), "metrics", substep_tol=tol))
            t += paired_cpu_times([lambda: f(g=g)], repeat)[0]
        cost[setting_name(n, tol)] = t / 2
        log(f"candidate {setting_name(n, tol)}: mean forward {1e3 * t / 2:.3f} ms (worst diff "
            f"{worst[setting_name(n, tol)]:.1e})")
    out["candidate_forward_ms"] = {k: 1e3 * v for k, v in cost.items()}
    best = min(cand, key=lambda c: cost[setting_name(*c)])
    out["accurate_setting"] = setting_name(*best)
    out["mae_rel_diff_accurate_max"] = worst[setting_name(*best)]
    out["mae_rel_diff_x1_max"] = worst["rk1"] if math.isfinite(worst["rk1"]) else None
    return best


def forward_and_gradient_accurate(sc, setting, repeat: int, scipy_repeat: int, out: dict, log) -> None:
    """Forward run and MAE + exact gradient at the accurate setting, as CPU-time ratios measured in
    alternation: gradient vs forward, and the scipy loop vs the forward run (one scipy run, then
    five fast runs, ``scipy_repeat`` times; the median ratio)."""
    n, tol = setting
    for ctrl, g in GAINS.items():
        sens = tuple(k for k in range(len(g)) if not (ctrl == "adrc" and k == 0))
        fwd = kernel(KernelSpec(sc, cfg_of(sc, ctrl, n), "metrics", substep_tol=tol))
        grad = kernel(KernelSpec(sc, cfg_of(sc, ctrl, n), "objective", sens, ks_rho=None, substep_tol=tol))
        grad_ks = kernel(KernelSpec(sc, cfg_of(sc, ctrl, n), "objective", sens, substep_tol=tol))
        t_fwd, t_grad, t_ks = paired_cpu_times([lambda: fwd(g=g), lambda: grad(g=g), lambda: grad_ks(g=g)], repeat)
        out[f"grad_ks_over_forward_accurate_{ctrl}"] = t_ks / t_fwd
        ratios = []
        for _ in range(max(1, scipy_repeat)):
            t_sp, = paired_cpu_times([lambda: scipy_loop.run(sc, ctrl, g)], 1, warmup=0)
            t_f, = paired_cpu_times([lambda: fwd(g=g)], 5, warmup=0)
            ratios.append(t_sp / t_f)
        out[f"forward_fast_ms_accurate_{ctrl}"] = 1e3 * t_fwd
        out[f"grad_ms_accurate_{ctrl}"] = 1e3 * t_grad
        out[f"grad_over_forward_accurate_{ctrl}"] = t_grad / t_fwd
        out[f"forward_speedup_accurate_{ctrl}"] = statistics.median(ratios)
        if tol is not None:
            out[f"substeps_per_sample_accurate_{ctrl}"] = float(fwd(g=g)["substeps"]) / sc.n_samples
        log(f"{ctrl} accurate ({setting_name(n, tol)}): forward {1e3 * t_fwd:.3f} ms CPU "
            f"({out[f'forward_speedup_accurate_{ctrl}']:.0f}x scipy), MAE+grad {1e3 * t_grad:.3f} ms "
            f"({t_grad / t_fwd:.2f}x)")


def batch_gains(n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.column_stack([10 ** rng.uniform(0.3, 1.7, n), 10 ** rng.uniform(-1, 1, n)])


def batch_accurate(sc, setting, out: dict, log) -> None:
    n, tol = setting
    spec = KernelSpec(sc, cfg_of(sc, "pd", n), "metrics", substep_tol=tol)
    G = batch_gains(1024)
    t = median_time(lambda: evaluate_batch(spec, G.T, default_threads()), 3)
    out["batch_runs_per_s_accurate_1024"] = 1024 / t
    t_scalar = _without_lanes(lambda: median_time(lambda: evaluate_batch(spec, G.T, default_threads()), 3))
    out["batch_runs_per_s_accurate_1024_scalar"] = 1024 / t_scalar
    out["batch_lanes_over_scalar_accurate"] = t_scalar / t
    log(f"batch 1024 accurate ({setting_name(n, tol)}): {1024 / t:.0f} runs/s with lanes, "
        f"{1024 / t_scalar:.0f} without ({t_scalar / t:.2f}x)")


def _without_lanes(fn):
    """fn() with the batch path's SIMD lanes off (``ehss_sym.lanes``; the same numbers, the scalar kernel).
    The persistent worker pools are closed before and after, so that their forked workers see the switch."""
    from ehss_sym import batch, executor, lanes

    executor._shutdown_pools()
    lanes.ENABLED = False
    batch.batch_function.cache_clear()
    try:
        return fn()
    finally:
        executor._shutdown_pools()
        lanes.ENABLED = True
        batch.batch_function.cache_clear()


def dask_throughput(sc, setting, out: dict, log, runs: int = 10000) -> None:
    """Runs/s of one batch through a LocalCluster (worker processes = cores) and the local pool."""
    try:
        import distributed
    except ImportError:
        log("dask: not installed (pip install -e '.[dask]'), skipped")
        return
    n, tol = setting
    spec = KernelSpec(sc, cfg_of(sc, "pd", n), "metrics", substep_tol=tol)
    G = batch_gains(runs).T
    w = default_threads()
    t_pool = median_time(lambda: evaluate_batch(spec, G, executor=get_executor(w)), 1, warmup=0)
    with distributed.LocalCluster(n_workers=w, threads_per_worker=1, processes=True, dashboard_address=None,
                                  silence_logs=40) as cluster, distributed.Client(cluster) as client:
        ex = get_executor(scheduler=client)
        evaluate_batch(spec, G[:, :4 * w], executor=ex)  # workers import and load the kernel once
        t0 = time.perf_counter()
        a = evaluate_batch(spec, G, executor=ex)
        t_dask = time.perf_counter() - t0
        small = G[:, :512]
        # tasks of one lane block (LANES runs, the smallest chunk that still runs in lanes) against 64 runs
        t1 = median_time(lambda: evaluate_batch(spec, small, executor=ex, chunk=LANES), 1, warmup=0)
        t64 = median_time(lambda: evaluate_batch(spec, small, executor=ex), 1, warmup=0)
    b = evaluate_batch(spec, G, executor=get_executor(w))
    out["dask_identical_to_pool"] = a.tobytes() == b.tobytes()
    out["dask_local_runs_per_s"] = runs / t_dask
    out["pool_runs_per_s"] = runs / t_pool
    out["dask_over_pool"] = t_pool / t_dask
    out["dask_task_overhead_ms"] = 1e3 * (t1 - t64) / (512 / LANES - 512 / CHUNK_RUNS)
    out["dask_workers"] = w
    out["dask_batch_runs"] = runs
    log(f"dask LocalCluster ({w} workers) {runs} runs: {runs / t_dask:.0f} runs/s, local pool {runs / t_pool:.0f} "
        f"runs/s, ratio {t_pool / t_dask:.2f}; per-task overhead {out['dask_task_overhead_ms']:.2f} ms; "
        f"identical: {out['dask_identical_to_pool']}")


def forward_and_gradient(sc, substeps: int, repeat: int, scipy_repeat: int, out: dict, log) -> None:
    suffix = "" if substeps == 1 else f"_substeps{substeps}"
    for ctrl, g in GAINS.items():
        cfg = cfg_of(sc, ctrl, substeps)
        fwd = kernel(KernelSpec(sc, cfg, "metrics"))
        sens = tuple(k for k in range(len(g)) if not (ctrl == "adrc" and k == 0))
        grad = kernel(KernelSpec(sc, cfg, "objective", sens))
        stats = np.array(fwd(g)).ravel()
        mae_fast = 1e3 * stats[1] / stats[2]
        t_fwd = median_time(lambda: fwd(g), repeat)
        t_grad = median_time(lambda: grad(g), repeat)

        def fd():
            for k in sens:
                for s in (1, -1):
                    gg = list(g)
                    gg[k] *= np.exp(s * 1e-5)
                    fwd(gg)
        t_fd = median_time(fd, max(3, repeat // 5))
        out[f"forward_fast_s_{ctrl}{suffix}"] = t_fwd
        out[f"grad_s_{ctrl}{suffix}"] = t_grad
        out[f"grad_over_forward_{ctrl}{suffix}"] = t_grad / t_fwd
        out[f"grad_over_fd_{ctrl}{suffix}"] = t_grad / t_fd
        out[f"n_gains_{ctrl}"] = len(sens)
        step_f = fastpath.kernel_functions(KernelSpec(sc, cfg, "metrics"))[0]
        step_g = fastpath.kernel_functions(KernelSpec(sc, cfg, "objective", sens))[0]
        out[f"step_instructions_forward_{ctrl}{suffix}"] = step_f.n_instructions()
        out[f"step_instructions_grad_{ctrl}{suffix}"] = step_g.n_instructions()
        out[f"mae_mm_fast_{ctrl}{suffix}"] = mae_fast
        out[f"valid_samples_fast_{ctrl}{suffix}"] = int(stats[METRIC_NAMES.index("n_valid")])
        log(f"{ctrl} substeps={substeps}: forward {1e3 * t_fwd:.3f} ms, MAE+grad {1e3 * t_grad:.3f} ms "
            f"({t_grad / t_fwd:.2f}x), central FD {1e3 * t_fd:.2f} ms")
        if scipy_repeat:
            mae_sp = scipy_loop.run(sc, ctrl, g)
            t_sp = median_time(lambda: scipy_loop.run(sc, ctrl, g), scipy_repeat, warmup=0)
            out[f"scipy_loop_s_{ctrl}"] = t_sp
            out[f"mae_mm_scipy_{ctrl}"] = mae_sp
            out[f"mae_rel_diff_{ctrl}{suffix}"] = abs(mae_sp - mae_fast) / mae_fast
            out[f"forward_speedup_{ctrl}{suffix}"] = t_sp / t_fwd
            log(f"{ctrl}: scipy loop {t_sp:.3f} s (MAE {mae_sp:.6f} vs {mae_fast:.6f} mm), "
                f"speedup {t_sp / t_fwd:.0f}x")


def batch_throughput(sc, substeps: int, repeat: int, out: dict, log) -> None:
    suffix = "" if substeps == 1 else f"_substeps{substeps}"
    rng = np.random.default_rng(0)
    cfg = cfg_of(sc, "pd", substeps)
    for n in (64, 1024):
        G = np.column_stack([10 ** rng.uniform(0.3, 1.7, n), 10 ** rng.uniform(-1, 1, n)])
        spec = KernelSpec(sc, cfg, "metrics")
        t = median_time(lambda: evaluate_batch(spec, G.T, default_threads()), repeat if n == 64 else max(3, repeat // 4))
        t_all = median_time(lambda: batch_metrics(sc, "pd", G, cfg=cfg), 3)
        out[f"batch_runs_per_s_{n}{suffix}"] = n / t
        out[f"batch_api_runs_per_s_{n}{suffix}"] = n / t_all
        log(f"batch {n} substeps={substeps}: {n / t:.0f} runs/s ({n / t_all:.0f} through batch_metrics)")


def compile_times(sc, out: dict, log) -> None:
    with tempfile.TemporaryDirectory(prefix="ehss_bench_cache_") as d:
        old = os.environ.get(fastpath.CACHE_ENV)
        os.environ[fastpath.CACHE_ENV] = d
        try:
            spec = KernelSpec(sc, cfg_of(sc, "adrc", 4), "objective", tuple(range(1, 8)))
            kernel.cache_clear()
            fastpath.kernel_functions.cache_clear()
            t0 = time.perf_counter()
            kernel(spec)
            out["compile_cold_s"] = time.perf_counter() - t0
            kernel.cache_clear()
            fastpath.kernel_functions.cache_clear()
            t0 = time.perf_counter()
            kernel(spec)
            out["compile_cached_s"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            ca.external(spec.label, str(next(Path(d).glob("*.so"))))
            out["compile_cached_load_only_s"] = time.perf_counter() - t0
        finally:
            if old is None:
                del os.environ[fastpath.CACHE_ENV]
            else:
                os.environ[fastpath.CACHE_ENV] = old
            kernel.cache_clear()
    log(f"compile (ADRC gradient kernel): cold {out['compile_cold_s']:.2f} s, cached {out['compile_cached_s']:.3f} s "
        f"(of which loading the .so {out['compile_cached_load_only_s']:.4f} s; the rest builds the SX graph and "
        "its C text to hash it)")


def tune_wall(out: dict, log, warm: bool = True) -> None:
    with tempfile.TemporaryDirectory(prefix="ehss_bench_tune_") as d:
        env = dict(os.environ, **{fastpath.CACHE_ENV: os.path.join(d, "cache"), "MPLBACKEND": "Agg"})
        for label in ("cold", "warm") if warm else ("cold",):
            res = os.path.join(d, label)
            os.mkdir(res)
            t0 = time.perf_counter()
            proc = subprocess.run([sys.executable, "-m", "tuning.optimize", "--out", res, "--quiet"], env=env,
                                  capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if proc.returncode != 0:
                raise RuntimeError(f"tuning.optimize failed: {proc.stderr[-500:]}")
            rep = json.loads(Path(res, "tuned_gains.json").read_text())
            out["tune_default_wall_s" if label == "cold" else "tune_default_wall_warm_s"] = wall
            out[f"tune_default_mae_mm_{label}"] = {s["controller"]: s["mae_mm"] for s in rep["gain_sets"]
                                                   if s["label"] == "tuned"}
            log(f"python -m tuning.optimize ({label} cache): {wall:.1f} s")


def machine() -> dict:
    cpu = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    cc = fastpath.find_compiler()
    return {"cpu": cpu, "cores": default_threads(), "platform": platform.platform(),
            "python": platform.python_version(), "casadi": ca.__version__, "numpy": np.__version__,
            "scipy": scipy.__version__, "compiler": fastpath._compiler_id(cc) if cc else None,
            "flags": " ".join(fastpath.COMPILE_FLAGS)}


def markdown(res: dict) -> str:
    m = res["machine"]
    f = res["figures"]
    acc = res.get("accuracy", {})

    def fmt(v, spec):
        return "n/a" if v is None else ("inf" if isinstance(v, float) and math.isinf(v) else format(v, spec))

    def row(label, key, spec, target=None, better="high"):
        v, v4 = f.get(key), f.get(key + "_substeps4")
        t = "" if target is None else (f"{'>=' if better == 'high' else '<='} {target:g}")
        return f"| {label} | {fmt(v, spec)} | {fmt(v4, spec)} | {t} |"

    def met(key, target, better="high"):
        v = f.get(key)
        if v is None:
            return "not measured"
        return "met" if (v >= target if better == "high" else v <= target) else "**not met**"

    setting = f.get("accurate_setting", "n/a")
    lines = [
        "# Benchmarks (`python -m benchmarks`)", "",
        f"Machine: {m['cpu']}, {m['cores']} cores; {m['platform']}; Python {m['python']}, CasADi {m['casadi']}, "
        f"NumPy {m['numpy']}, SciPy {m['scipy']}; {m['compiler']} `{m['flags']}`. The machine is shared with "
        "other jobs while this runs: absolute times scatter by up to 2x between runs; the ratios are of "
        "times measured in the same run, minutes apart at most.", "",
        "Paper scenario, 5 s (5000 samples), sampled loop. Medians of repeated runs after a warm-up. "
        "The figures at matched accuracy of one process (forward, gradient, scipy loop) are CPU times "
        "(`time.process_time`) measured in alternation, so that the ratios hold under the load; batch "
        "and Dask figures are wall times on all cores (they suffer the load in full). The secondary "
        "table keeps the wall-time method of earlier runs.", "",
        f"## Accuracy: relative MAE difference to CVODES (rtol = atol = {REF_RTOL:g})", "",
        "Every gain set of `results/tuned_gains.json` and the two timing sets (`bench_*`), each run as "
        "`simulate` runs it (Table II's ADRC up to its stop). `rkN`: N RK4 steps in every sample; "
        "`adaptive_TOL`: substeps chosen per sample by step doubling from 1 (`ehss_sym.adaptive`). "
        "`stop`: the run stops at another sample than CVODES's. Column 'CVODES 1e-10': the issue's "
        "reference tolerance against this one (why the reference is tighter: `REF_RTOL` in "
        "`benchmarks/__main__.py`).", "",
    ]
    if acc:
        settings = list(next(iter(acc.values()))["rel_diff"])
        def d(v):
            return "stop" if v is None else format(v, ".1e")

        lines += ["| case | status | MAE [mm] | CVODES 1e-10 | " + " | ".join(settings) + " |",
                  "|---|---|---|---|" + "---|" * len(settings)]
        for name, r in acc.items():
            lines.append(f"| {name} | {r['status']} | {fmt(r['cvodes_mae_mm'], '.4f')} | "
                         f"{d(r['cvodes_1e-10_rel_diff'])} | " + " | ".join(d(r["rel_diff"][s]) for s in settings) + " |")
        worst = f.get("accuracy_worst_rel_diff", {})
        lines.append("| **worst** | | | | " + " | ".join(d(worst.get(s)) for s in settings) + " |")
    lines += [
        "", (f"Cheapest setting with worst difference <= {ACCURACY:g}: **{setting}** ("
             if not f.get("accuracy_failing_cases")
             else f"No setting has worst difference <= {ACCURACY:g} (on "
                  f"{', '.join(f['accuracy_failing_cases'])} none does); the most accurate, **{setting}**, is timed (")
        + (f"uniform RK4 needs {f['uniform_substeps_needed']} steps per sample"
           if f.get("uniform_substeps_needed") is not None else f"no uniform RK4 setting up to {UNIFORM[-1]} steps "
           "per sample meets it on every case") + "; mean forward time of the candidates, ms: "
        + ", ".join(f"{k} {v:.3f}" for k, v in f.get("candidate_forward_ms", {}).items()) + "). "
        "Cases `limit_*`: the optimal current of `tuning.limit` (each verified profile of `limit.json`) "
        "applied open loop, CVODES against uniform RK4 (`tuning.ocp.simulate_open_loop`) and the same step "
        "doubling (`ehss_sym.adaptive.open_loop_states`).", "",
        "## Targets at matched accuracy", "",
        "| figure | value | target | |", "|---|---|---|---|",
        f"| worst MAE rel. diff to CVODES (`mae_rel_diff_accurate_max`) | {fmt(f.get('mae_rel_diff_accurate_max'), '.1e')} "
        f"| <= {ACCURACY:g} | {met('mae_rel_diff_accurate_max', ACCURACY, 'low')} |",
        f"| forward run, PD [ms] | {fmt(f.get('forward_fast_ms_accurate_pd'), '.3f')} | | |",
        f"| forward run, ADRC [ms] | {fmt(f.get('forward_fast_ms_accurate_adrc'), '.3f')} | | |",
        f"| substeps per sample (adaptive), PD / ADRC | {fmt(f.get('substeps_per_sample_accurate_pd'), '.2f')} / "
        f"{fmt(f.get('substeps_per_sample_accurate_adrc'), '.2f')} | | |",
        f"| forward speedup PD (scipy loop / fast) | {fmt(f.get('forward_speedup_accurate_pd'), '.0f')} | >= 1000 | "
        f"{met('forward_speedup_accurate_pd', 1000)} |",
        f"| forward speedup ADRC | {fmt(f.get('forward_speedup_accurate_adrc'), '.0f')} | >= 1000 | "
        f"{met('forward_speedup_accurate_adrc', 1000)} |",
        f"| MAE + gradient / forward, PD (2 gains) | {fmt(f.get('grad_over_forward_accurate_pd'), '.2f')} | <= 3 | "
        f"{met('grad_over_forward_accurate_pd', 3, 'low')} |",
        f"| MAE + gradient / forward, ADRC (7 gains) | {fmt(f.get('grad_over_forward_accurate_adrc'), '.2f')} | <= 3 | "
        f"{met('grad_over_forward_accurate_adrc', 3, 'low')} |",
        f"| ... plus the 8 KS aggregates and their gradients (the tuner's kernel), PD / ADRC | "
        f"{fmt(f.get('grad_ks_over_forward_accurate_pd'), '.2f')} / {fmt(f.get('grad_ks_over_forward_accurate_adrc'), '.2f')} "
        "| | |",
        f"| batch of 1024 PD sets, runs/s | {fmt(f.get('batch_runs_per_s_accurate_1024'), '.0f')} | >= 3000 | "
        f"{met('batch_runs_per_s_accurate_1024', 3000)} |",
        f"| ... the same batch without SIMD lanes (`ehss_sym.lanes`), runs/s; lanes / scalar | "
        f"{fmt(f.get('batch_runs_per_s_accurate_1024_scalar'), '.0f')}; "
        f"{fmt(f.get('batch_lanes_over_scalar_accurate'), '.2f')} | | |",
        f"| Dask LocalCluster ({f.get('dask_workers', 'n/a')} workers), {f.get('dask_batch_runs', 'n/a')} runs, runs/s "
        f"| {fmt(f.get('dask_local_runs_per_s'), '.0f')} | | |",
        f"| Dask / local pool on the same batch (`dask_over_pool`) | {fmt(f.get('dask_over_pool'), '.2f')} | >= 0.7 | "
        f"{met('dask_over_pool', 0.7)} |",
        f"| Dask per-task overhead [ms] (chunk of {LANES} vs {CHUNK_RUNS} runs) | {fmt(f.get('dask_task_overhead_ms'), '.2f')} | | |",
        f"| default `python -m tuning.optimize`, cold cache [s] | {fmt(f.get('tune_default_wall_s'), '.1f')} | <= 150 | "
        f"{met('tune_default_wall_s', 150, 'low')} |",
        f"| default `python -m tuning.optimize`, warm cache [s] | {fmt(f.get('tune_default_wall_warm_s'), '.1f')} | | |",
        f"| scipy solve_ivp loop, PD / ADRC [s] | {fmt(f.get('scipy_loop_s_pd'), '.3f')} / "
        f"{fmt(f.get('scipy_loop_s_adrc'), '.3f')} | | |",
        f"| scipy loop's own MAE rel. diff to CVODES, PD / ADRC | {fmt(f.get('mae_rel_diff_scipy_pd'), '.1e')} / "
        f"{fmt(f.get('mae_rel_diff_scipy_adrc'), '.1e')} | | |",
        "", "## Secondary: fixed RK4 steps per sample (not at matched accuracy)", "",
        "Worst MAE rel. diff to CVODES over the cases above: RK4 x1 "
        f"{fmt(f.get('mae_rel_diff_x1_max'), '.1e') if f.get('mae_rel_diff_x1_max') is not None else 'stop (a case stops at another sample)'}, "
        f"RK4 x4 {fmt(f.get('accuracy_worst_rel_diff', {}).get('rk4'), '.1e') if f.get('accuracy_worst_rel_diff', {}).get('rk4') is not None else 'stop'}. "
        "'MAE rel. diff scipy vs fast' below is against the scipy loop (RK45 at rtol 1e-8), as before. A timed "
        "run that leaves the domain (fewer valid samples than the horizon's) is cheap after its stop "
        "(`fastpath.EARLY_EXIT`): its times and speedups are not comparable.", "",
        "| figure | RK4 x1 | RK4 x4 | target |", "|---|---|---|---|",
        row(f"valid samples of the timed run (of {res['configuration']['samples']}), PD", "valid_samples_fast_pd", "d"),
        row(f"valid samples of the timed run (of {res['configuration']['samples']}), ADRC", "valid_samples_fast_adrc", "d"),
        row("fast forward run, PD [ms]", "forward_fast_ms_pd", ".3f"),
        row("fast forward run, ADRC [ms]", "forward_fast_ms_adrc", ".3f"),
        row("forward speedup PD (scipy / fast)", "forward_speedup_pd", ".0f"),
        row("forward speedup ADRC", "forward_speedup_adrc", ".0f"),
        row("MAE rel. diff scipy vs fast, PD", "mae_rel_diff_pd", ".1e"),
        row("MAE rel. diff scipy vs fast, ADRC", "mae_rel_diff_adrc", ".1e"),
        row("MAE + gradient / forward, PD (2 gains)", "grad_over_forward_pd", ".2f"),
        row("MAE + gradient / forward, ADRC (7 gains)", "grad_over_forward_adrc", ".2f"),
        row("MAE + gradient / central FD, PD", "grad_over_fd_pd", ".2f"),
        row("MAE + gradient / central FD, ADRC", "grad_over_fd_adrc", ".2f"),
        row("SX instructions per sample, forward PD", "step_instructions_forward_pd", "d"),
        row("SX instructions per sample, gradient PD", "step_instructions_grad_pd", "d"),
        row("SX instructions per sample, forward ADRC", "step_instructions_forward_adrc", "d"),
        row("SX instructions per sample, gradient ADRC", "step_instructions_grad_adrc", "d"),
        row("batch of 64, runs/s", "batch_runs_per_s_64", ".0f"),
        row("batch of 1024, runs/s", "batch_runs_per_s_1024", ".0f"),
        "", "| figure | value |", "|---|---|",
        f"| compile, cold (ADRC gradient kernel, RK4 x4) [s] | {fmt(f.get('compile_cold_s'), '.2f')} |",
        f"| compile, cached [s] | {fmt(f.get('compile_cached_s'), '.3f')} |", "",
    ]
    return "\n".join(lines)


OUTPUTS = ("benchmarks.json", "benchmarks.md")
"""The one output set of the benchmarks (replaced together, ``ehss_sym.io.write_output_set``)."""


def build_parser():
    from ehss_sym.cli import MAX_REPEAT, int_in
    from ehss_sym.io import OneLineArgumentParser

    p = OneLineArgumentParser(prog="benchmarks", usage="python -m benchmarks [--out DIR] [--repeat N] "
                              "[--scipy-repeat N] [--gains FILE] [--limit FILE] [--no-tune] [--no-tune-warm] [--no-dask]", description=__doc__.splitlines()[0],
                              allow_abbrev=False,
                              epilog="exit status: 0 done; 2 bad input (one line, checked before any work, nothing "
                                     "written); 1 internal failure; 130 interrupted (nothing written).")
    p.add_argument("--out", default="results", metavar="DIR",
                   help="output directory, must exist (default: results/)")
    p.add_argument("--repeat", type=int_in(1, MAX_REPEAT), default=21, metavar="N",
                   help=f"repeats of each fast timing (median), 1 .. {MAX_REPEAT} (default 21)")
    p.add_argument("--scipy-repeat", type=int_in(1, MAX_REPEAT), default=3, metavar="N",
                   help=f"repeats of each scipy loop timing (median), 1 .. {MAX_REPEAT} (default 3)")
    p.add_argument("--gains", default="results/tuned_gains.json", metavar="FILE",
                   help="gain sets of the accuracy cases (default: results/tuned_gains.json)")
    p.add_argument("--limit", default="results/limit.json", metavar="FILE",
                   help="tuning.limit output whose optimal currents are accuracy cases (default: results/limit.json)")
    p.add_argument("--no-tune", action="store_true", help="skip (e), the tuning command")
    p.add_argument("--no-tune-warm", action="store_true",
                   help="time the tuning command with a cold kernel cache only (no second, warm run)")
    p.add_argument("--no-dask", action="store_true", help="skip the Dask LocalCluster figures")
    p.add_argument("--dask-runs", type=int_in(1, 10**7), default=10000, metavar="N",
                   help="runs of the Dask-vs-pool batch (default 10000)")
    return p


def main(argv=None) -> int:
    from ehss_sym.cli import debug_enabled
    from ehss_sym.io import check_output_set, run_guarded, write_output_set

    args, status = build_parser().parse_or_status(argv)
    if args is None:
        return status

    def body() -> None:
        check_output_set(args.out, OUTPUTS, "--out")  # before any work (48 s of timing otherwise)
        res = measure(args)
        text = markdown(res)
        write_output_set(args.out, {"benchmarks.json": json.dumps(res, indent=2, sort_keys=True) + "\n",
                                    "benchmarks.md": text})
        print(text)

    return run_guarded("benchmarks", body, debug_enabled())


def measure(args) -> dict:
    def log(msg):
        print(msg, flush=True)

    sc = resolve_scenario("paper")
    fig: dict = {}
    for substeps in (1, 4):
        forward_and_gradient(sc, substeps, args.repeat, args.scipy_repeat if substeps == 1 else 0, fig, log)
        batch_throughput(sc, substeps, args.repeat, fig, log)
    for ctrl in GAINS:  # the scipy loop is the same for both configurations
        fig[f"forward_speedup_{ctrl}_substeps4"] = fig[f"scipy_loop_s_{ctrl}"] / fig[f"forward_fast_s_{ctrl}_substeps4"]
        fig[f"mae_rel_diff_{ctrl}_substeps4"] = (abs(fig[f"mae_mm_scipy_{ctrl}"] - fig[f"mae_mm_fast_{ctrl}_substeps4"])
                                                / fig[f"mae_mm_fast_{ctrl}_substeps4"])
    for ctrl in GAINS:
        for sfx in ("", "_substeps4"):
            fig[f"forward_fast_ms_{ctrl}{sfx}"] = 1e3 * fig[f"forward_fast_s_{ctrl}{sfx}"]
    table = accuracy(sc, load_cases(Path(args.gains), Path(args.limit), sc.n_samples), log)
    for ctrl in GAINS:
        fig[f"mae_rel_diff_scipy_{ctrl}"] = abs(fig[f"mae_mm_scipy_{ctrl}"] / table[f"bench_{ctrl}"]["cvodes_mae_mm"] - 1)
    setting = accurate_setting(sc, table, args.repeat, fig, log)
    forward_and_gradient_accurate(sc, setting, args.repeat, args.scipy_repeat, fig, log)
    batch_accurate(sc, setting, fig, log)
    if not args.no_dask:
        dask_throughput(sc, setting, fig, log, args.dask_runs)
    compile_times(sc, fig, log)
    if not args.no_tune:
        tune_wall(fig, log, warm=not args.no_tune_warm)
    for row in table.values():
        row["rel_diff"] = {k: (v if math.isfinite(v) else None) for k, v in row["rel_diff"].items()}
        v = row["cvodes_1e-10_rel_diff"]
        row["cvodes_1e-10_rel_diff"] = v if math.isfinite(v) else None
    res = {"machine": machine(), "figures": fig, "targets": TARGETS, "accuracy": table,
           "configuration": {"scenario": "paper", "horizon_s": sc.horizon, "samples": sc.n_samples,
                             "accuracy_target": ACCURACY, "reference": f"cvodes rtol=atol={REF_RTOL:g}", "accurate_setting": fig["accurate_setting"],
                             "headline_substeps": 1,
                             "suffix_substeps4": "rk simulation default, 4 RK4 steps per sample",
                             "pd_gains": PD_GAINS, "adrc_gains": ADRC_GAINS,
                             "scipy_loop": f"RK45 rtol={scipy_loop.RTOL:g} atol={scipy_loop.ATOL}"}}
    return res


if __name__ == "__main__":
    raise SystemExit(main())
