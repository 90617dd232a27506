"""``python -m benchmarks``: measure the fast path and write results/benchmarks.{json,md}.

(a) one 5 s closed-loop run, PD and ADRC: fast path vs a plain scipy ``solve_ivp`` loop
    (``benchmarks.scipy_loop``, MAE checked equal), as a ratio;
(b) MAE plus exact gradient (PD 2 gains, ADRC 7 gains) over the forward run, and over central
    finite differences on the fast path (2 x n_gains forward runs);
(c) batch throughput (runs per second) for 64 and 1024 gain sets, all cores;
(d) compile time, cold (empty cache) and cached (a new process would only load the .so);
(e) wall time of the default ``python -m tuning.optimize``, cold cache and warm.
Every time is the median of repeated runs after a warm-up. Headline keys are at the issue's
reference configuration (one RK4 step per 1 ms sample); keys ending ``_substeps4`` are at the
default of single rk simulations (4 steps per sample; the tuning uses 8). Nothing here fails on a time.
"""
from __future__ import annotations

import json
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

from ehss_sym import fastpath
from ehss_sym.batch import batch_metrics, default_threads, evaluate_batch
from ehss_sym.fastpath import KernelSpec, kernel
from ehss_sym.simulation import loop_config, resolve_scenario

from . import scipy_loop

PD_GAINS = [47.55887950567462, 14.725616478520319]
"""A tuned PD set (status ok over 5 s, pressures near their bounds)."""
ADRC_GAINS = [1.0, 187202.0239074596, 2019.437519847624, 1469.6252989870054, 1435937.3528204472,
              2451127.931829386, 5.99013793348713, 23.617975975210257]
"""A tuned ADRC set (status ok over 5 s; Table II leaves the domain at 0.162 s, which would freeze the plant)."""
GAINS = {"pd": PD_GAINS, "adrc": ADRC_GAINS}
TARGETS = {"forward_speedup": 1000.0, "grad_over_forward_pd": 3.0, "grad_over_forward_adrc": 4.0,
           "batch_runs_per_s": 3000.0, "tune_default_wall_s": 60.0}


def median_time(fn, repeat: int, warmup: int = 1) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def cfg_of(sc, ctrl, substeps):
    return loop_config(sc, ctrl, "sampled", "rk", substeps, 1e-8, 1e-10)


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


def tune_wall(out: dict, log) -> None:
    with tempfile.TemporaryDirectory(prefix="ehss_bench_tune_") as d:
        env = dict(os.environ, **{fastpath.CACHE_ENV: os.path.join(d, "cache"), "MPLBACKEND": "Agg"})
        for label in ("cold", "warm"):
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

    def row(label, key, fmt, target=None, better="high"):
        v = f.get(key)
        v4 = f.get(key + "_substeps4")
        s = "n/a" if v is None else format(v, fmt)
        s4 = "n/a" if v4 is None else format(v4, fmt)
        t = "" if target is None else (f"{'>=' if better == 'high' else '<='} {target:g}")
        return f"| {label} | {s} | {s4} | {t} |"

    lines = [
        "# Benchmarks (`python -m benchmarks`)", "",
        f"Machine: {m['cpu']}, {m['cores']} cores; {m['platform']}; Python {m['python']}, CasADi {m['casadi']}, "
        f"NumPy {m['numpy']}, SciPy {m['scipy']}; {m['compiler']} `{m['flags']}`.", "",
        "Paper scenario, 5 s (5000 samples), sampled loop. Medians of repeated runs after a warm-up. "
        "Column 'RK4 x1': one RK4 step per sample (the issue's reference configuration); "
        "'RK4 x4': the default of single rk simulations (4 steps per sample; "
        "`python -m tuning.optimize` uses 8, see its timing below).", "",
        "| figure | RK4 x1 | RK4 x4 | target |", "|---|---|---|---|",
        row("scipy solve_ivp loop, PD [s]", "scipy_loop_s_pd", ".3f"),
        row("scipy solve_ivp loop, ADRC [s]", "scipy_loop_s_adrc", ".3f"),
        row("fast forward run, PD [ms]", "forward_fast_ms_pd", ".3f"),
        row("fast forward run, ADRC [ms]", "forward_fast_ms_adrc", ".3f"),
        row("forward speedup PD (scipy / fast)", "forward_speedup_pd", ".0f", TARGETS["forward_speedup"]),
        row("forward speedup ADRC", "forward_speedup_adrc", ".0f", TARGETS["forward_speedup"]),
        row("MAE rel. diff scipy vs fast, PD", "mae_rel_diff_pd", ".1e"),
        row("MAE rel. diff scipy vs fast, ADRC", "mae_rel_diff_adrc", ".1e"),
        row("MAE + gradient / forward, PD (2 gains)", "grad_over_forward_pd", ".2f", 3.0, "low"),
        row("MAE + gradient / forward, ADRC (7 gains)", "grad_over_forward_adrc", ".2f", 4.0, "low"),
        row("MAE + gradient / central FD, PD", "grad_over_fd_pd", ".2f"),
        row("MAE + gradient / central FD, ADRC", "grad_over_fd_adrc", ".2f"),
        row("SX instructions per sample, forward PD", "step_instructions_forward_pd", "d"),
        row("SX instructions per sample, gradient PD", "step_instructions_grad_pd", "d"),
        row("SX instructions per sample, forward ADRC", "step_instructions_forward_adrc", "d"),
        row("SX instructions per sample, gradient ADRC", "step_instructions_grad_adrc", "d"),
        row("batch of 64, runs/s", "batch_runs_per_s_64", ".0f", 3000),
        row("batch of 1024, runs/s", "batch_runs_per_s_1024", ".0f", 3000),
        "", "| figure | value | target |", "|---|---|---|",
        f"| compile, cold (ADRC gradient kernel) [s] | {f['compile_cold_s']:.2f} | |",
        f"| compile, cached [s] | {f['compile_cached_s']:.3f} | |",
        f"| default `python -m tuning.optimize`, cold cache [s] | {f.get('tune_default_wall_s', float('nan')):.1f} "
        f"| < 60 |",
        f"| default `python -m tuning.optimize`, warm cache [s] | "
        f"{f.get('tune_default_wall_warm_s', float('nan')):.1f} | |", "",
    ]
    return "\n".join(lines)


OUTPUTS = ("benchmarks.json", "benchmarks.md")
"""The one output set of the benchmarks (replaced together, ``ehss_sym.io.write_output_set``)."""


def build_parser():
    from ehss_sym.cli import MAX_REPEAT, int_in
    from ehss_sym.io import OneLineArgumentParser

    p = OneLineArgumentParser(prog="benchmarks", usage="python -m benchmarks [--out DIR] [--repeat N] "
                              "[--scipy-repeat N] [--no-tune]", description=__doc__.splitlines()[0],
                              allow_abbrev=False,
                              epilog="exit status: 0 done; 2 bad input (one line, checked before any work, nothing "
                                     "written); 1 internal failure; 130 interrupted (nothing written).")
    p.add_argument("--out", default="results", metavar="DIR",
                   help="output directory, must exist (default: results/)")
    p.add_argument("--repeat", type=int_in(1, MAX_REPEAT), default=21, metavar="N",
                   help=f"repeats of each fast timing (median), 1 .. {MAX_REPEAT} (default 21)")
    p.add_argument("--scipy-repeat", type=int_in(1, MAX_REPEAT), default=3, metavar="N",
                   help=f"repeats of each scipy loop timing (median), 1 .. {MAX_REPEAT} (default 3)")
    p.add_argument("--no-tune", action="store_true", help="skip (e), the tuning command")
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
    compile_times(sc, fig, log)
    if not args.no_tune:
        tune_wall(fig, log)
    res = {"machine": machine(), "figures": fig, "targets": TARGETS,
           "configuration": {"scenario": "paper", "horizon_s": sc.horizon, "samples": sc.n_samples,
                             "headline_substeps": 1, "suffix_substeps4": "rk simulation default, 4 RK4 steps per sample (tuning uses 8)",
                             "pd_gains": PD_GAINS, "adrc_gains": ADRC_GAINS,
                             "scipy_loop": f"RK45 rtol={scipy_loop.RTOL:g} atol={scipy_loop.ATOL}"}}
    return res


if __name__ == "__main__":
    raise SystemExit(main())
