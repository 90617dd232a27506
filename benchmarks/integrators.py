"""``python -m benchmarks.integrators``: the other integrators issue 10 names, measured against RK4.

Why this exists: the accurate setting of ``python -m benchmarks`` costs about 8 RK4 steps per sample
(step doubling, ``ehss_sym.adaptive``), so the forward target (1000x the scipy loop, i.e. about 1.4
RK4 steps per sample) is out of reach with it. Before building another kernel, this measures whether
a higher-order explicit pair, an embedded error estimate or a linearly implicit method would do
better on the same cases. Writes ``results/integrators.{json,md}``.

(a) Whole runs, the same number of steps in every sample, on the closed-loop accuracy cases of
    ``python -m benchmarks`` (its ``load_cases``; the optimal currents of ``tuning.limit`` are left out):
    RK4, Dormand-Prince 5 (``DP5``, the 5th-order solution of the 5(4) pair, 6 stages) and ROS2
    (the 2-stage L-stable Rosenbrock method of Verwer, Spee, Blom and Hundsdorfer, SIAM J. Sci. Comput.
    20 (1999), gamma = 1 + 1/sqrt(2); 2 right-hand sides and one 4x4 Jacobian per step, its LU used
    twice). Relative MAE
    difference to CVODES (rtol = atol = ``REF_RTOL``), or ``stop`` where the run leaves the domain at
    another sample than CVODES.
(b) Error estimates, sample by sample along an accurate run (RK4 x64 in every sample, the same
    currents): the true local error of one RK4 step (against 256 steps from the same state), the
    embedded 3rd-order estimate of the same step (``EMBEDDED_B``: the 5th stage f(x_1) reused as the
    next step's first, so the estimate costs one right-hand side) and the step-doubling estimate
    (one step against two, what ``ehss_sym.adaptive`` uses). Counted: samples whose true error is
    above ``FLAG_TOL`` and how many of them each estimate flags; the worst true/estimate ratio.

Errors are in the norm of ``ehss_sym.adaptive``: max(|dy|/s, Ts |dv|/s, |dP1|/span, |dP2|/span).
Evaluated in CasADi's virtual machine (a ``mapaccum`` over the samples): this measures accuracy
and right-hand-side counts, not time. Nothing here is used by the tool.
"""
from __future__ import annotations

import json
import math
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from ehss_sym import simulate
from ehss_sym.controllers import controller_step
from ehss_sym.fastpath import KernelSpec, reference_samples
from ehss_sym.gains import GAIN_NAMES
from ehss_sym.plant import P_NAMES, parameter_vector, plant_ode, reference
from ehss_sym.simulation import initial_loop_state, resolve_scenario

from .__main__ import OPEN_LOOP, REF_RTOL, cfg_of, load_cases

RK4 = ((), (0.5,), (0.0, 0.5), (0.0, 0.0, 1.0)), (1 / 6, 1 / 3, 1 / 3, 1 / 6), (0.0, 0.5, 0.5, 1.0)
"""Classical RK4: (A rows below the diagonal, b, c)."""
DP5 = (((), (1 / 5,), (3 / 40, 9 / 40), (44 / 45, -56 / 15, 32 / 9),
        (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
        (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656)),
       (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
       (0.0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1.0))
"""Dormand-Prince: the 6 stages of its 5th-order solution (the 7th stage only serves the 4th-order estimate)."""
EMBEDDED_B = (1 / 6, 1 / 3, 1 / 3, 0.0, 1 / 6)
"""Weights of a 3rd-order solution on RK4's four stages plus k5 = f(t + h, x_1): x_1 - x^_1 = h/6 (k4 - k5)."""
ROS2_GAMMA = 1 + 1 / math.sqrt(2)
METHODS = ("rk4", "dp5", "ros2")
RHS_PER_STEP = {"rk4": 4, "dp5": 6, "ros2": 2}
"""Right-hand sides per step (ROS2 also forms and factors one 4x4 Jacobian per step)."""
STEPS = (1, 2, 4, 8)
FLAG_TOL = 5e-8
"""Local error a sample must meet: the step-doubling tolerance of the accurate setting in
``results/benchmarks.md`` (the loosest that keeps every case within 1e-6 of CVODES)."""
FLOOR_TOLS = (FLAG_TOL, FLAG_TOL / 15)
"""Tolerances of the 'fewest steps' floor: on x_n itself, and on the pass step doubling accepts (x_2n,
whose RK4 error is about |x_n - x_2n| / 15 where the error falls 16-fold per halving of h)."""
LEVELS = 6
"""Part (b) tries 1, 2, 4, .., 2^LEVELS RK4 steps per sample."""
FINE = 256
"""RK4 steps per sample of part (b)'s true solution."""


def _stages(f, x, i, t, h, tableau) -> list:
    """The stage derivatives k_j of an explicit Runge-Kutta step of x' = f(x, i, t), i held."""
    A, _, c = tableau
    ks = []
    for row, cj in zip(A, c):
        xs = x
        for a, k in zip(row, ks):
            if a:
                xs = xs + h * a * k
        ks.append(f(xs, i, t + cj * h))
    return ks


def explicit_step(f, x, i, t, h, tableau):
    """One explicit Runge-Kutta step of x' = f(x, i, t) with i held; ``tableau`` (A, b, c)."""
    return x + h * sum(bj * k for bj, k in zip(tableau[1], _stages(f, x, i, t, h, tableau)) if bj)


def ros2_step(f, jac, x, i, t, h):
    """One ROS2 step on the autonomous form (t a state with t' = 1): with (J, f_t) = ``jac(x, i, t)``
    and W = I - gamma h J, W k1 = f(x, t) + gamma h f_t, W k2 = f(x + h k1, t + h) - 2 k1 - gamma h f_t,
    x + h (3/2 k1 + 1/2 k2)."""
    J, ft = jac(x, i, t)
    W = ca.SX.eye(4) - ROS2_GAMMA * h * J
    k1 = ca.solve(W, f(x, i, t) + ROS2_GAMMA * h * ft)
    k2 = ca.solve(W, f(x + h * k1, i, t + h) - 2 * k1 - ROS2_GAMMA * h * ft)
    return x + h * (1.5 * k1 + 0.5 * k2)


def method_step(method: str, f, jac, x, i, t, h):
    if method == "ros2":
        return ros2_step(f, jac, x, i, t, h)
    return explicit_step(f, x, i, t, h, {"rk4": RK4, "dp5": DP5}[method])


@lru_cache(maxsize=None)
def _plant(kind: str):
    x, i, t, p = ca.SX.sym("x", 4), ca.SX.sym("i"), ca.SX.sym("t"), ca.SX.sym("p", len(P_NAMES))
    xdot = plant_ode(kind)(x, i, t, p)
    return (ca.Function("f", [x, i, t, p], [xdot]),
            ca.Function("J", [x, i, t, p], [ca.jacobian(xdot, x), ca.jacobian(xdot, t)]))


@lru_cache(maxsize=None)
def _loop_run(sc, ctrl: str, method: str, steps: int) -> ca.Function:
    """(X0, tk row, g columns) -> the loop states at t_1..t_N: one sample with ``steps`` steps of ``method``,
    folded over the horizon (``mapaccum``); built once per loop, the gains an input."""
    cfg = cfg_of(sc, ctrl, 1)
    p = ca.DM(parameter_vector(sc))
    fp, jp = _plant(sc.plant)

    def f(x, i, t):
        return fp(x, i, t, p)

    def jac(x, i, t):
        return jp(x, i, t, p)

    nz = len(initial_loop_state(sc, cfg))
    Z, tk = ca.SX.sym("Z", nz), ca.SX.sym("tk")
    g = ca.SX.sym("g", len(GAIN_NAMES[ctrl]))
    yd, _ = reference(tk, p)
    c_next, i = controller_step(ctrl)(Z[4:], Z[0], yd, g, cfg.Ts)
    x, h = Z[:4], cfg.Ts / steps
    for j in range(steps):
        x = method_step(method, f, jac, x, i, tk + j * h, h)
    return ca.Function("sample", [Z, tk, g], [ca.vertcat(x, c_next)]).mapaccum(sc.n_samples)


def closed_loop_run(sc, ctrl: str, gains, method: str, steps: int) -> np.ndarray:
    """States (y, v, P1, P2) at t_1..t_N of the sampled loop (R9) with ``steps`` steps of ``method``
    in every sample, as rows."""
    cfg = cfg_of(sc, ctrl, 1)
    X0 = np.asarray(initial_loop_state(sc, cfg), float)
    N = sc.n_samples
    out = _loop_run(sc, ctrl, method, steps)(X0, ca.DM(np.arange(N) * cfg.Ts).T, ca.repmat(ca.DM(gains), 1, N))
    return np.array(out, float)[:4].T


def run_mae(sc, states: np.ndarray, yd: np.ndarray) -> tuple[float | None, int]:
    """(MAE [mm] over the valid samples, their number): samples up to the first that is not finite or
    has a chamber volume <= 0 (SPEC section 2; the plant is frozen there anyway)."""
    par = sc.params
    y = states[:, 0]
    ok = np.all(np.isfinite(states), axis=1) & (par.V0 + par.A1 * y > 0) & (par.V0 - par.A1 * y > 0)
    n_valid = len(y) if ok.all() else int(np.argmin(ok))
    if n_valid == 0:
        return None, 0
    return 1e3 * float(np.mean(np.abs(y[:n_valid] - yd[:n_valid]))), n_valid


def whole_runs(sc, cases, log) -> dict:
    """(a): rows case -> {method_steps: rel diff or None (stop)}, plus the CVODES reference."""
    rows = {}
    for name, ctrl, g in cases:
        ref = simulate(sc, ctrl, g, integrator="cvodes", rtol=REF_RTOL, atol=REF_RTOL)
        n_ref, mae_ref = len(ref.t) - 1, ref.metrics.mae_mm
        yd = reference_samples(KernelSpec(sc, cfg_of(sc, ctrl, 1), "metrics"))
        row = {"status": ref.status, "cvodes_mae_mm": mae_ref, "valid_samples": n_ref, "rel_diff": {}}
        for method in METHODS:
            for n in STEPS:
                mae, n_valid = run_mae(sc, closed_loop_run(sc, ctrl, g, method, n), yd)
                ok = mae is not None and mae_ref is not None and n_valid == n_ref
                row["rel_diff"][f"{method}x{n}"] = abs(mae / mae_ref - 1) if ok else None
        rows[name] = row
        log(f"{name}: " + ", ".join(f"{k} {'stop' if v is None else format(v, '.1e')}" for k, v in row["rel_diff"].items()))
    return rows


def error_norm(d: np.ndarray, s: float, span: float, Ts: float) -> np.ndarray:
    """Rows of state differences -> the norm of ``ehss_sym.adaptive`` per row (inf if not finite)."""
    e = np.max(np.abs(d) / np.array([s, s / Ts, span, span]), axis=1)
    return np.where(np.isfinite(e), e, np.inf)


def embedded_step(f, x, i, t, h):
    """One RK4 step and its embedded 3rd-order companion (x_1, x^_1); k5 = f(t + h, x_1) is the extra stage."""
    ks = _stages(f, x, i, t, h, RK4)
    x1 = x + h * sum(bj * k for bj, k in zip(RK4[1], ks))
    ks.append(f(x1, i, t + h))
    return x1, x + h * sum(bj * k for bj, k in zip(EMBEDDED_B, ks) if bj)


@lru_cache(maxsize=None)
def _local_steps(kind: str, Ts: float):
    """Function (x, i, t, p) -> (the embedded 3rd-order solution of one RK4 step, then RK4 over the
    sample with n = 1, 2, 4, .., 2^``LEVELS``, then ``FINE`` steps)."""
    fp, _ = _plant(kind)
    x, i, t, p = ca.SX.sym("x", 4), ca.SX.sym("i"), ca.SX.sym("t"), ca.SX.sym("p", len(P_NAMES))

    def f(xs, ii, ts):
        return fp(xs, ii, ts, p)

    one = ca.Function("one", [x, i, t, p], [explicit_step(f, x, i, t, Ts / FINE, RK4)])

    def rk4(n):
        if n == FINE:  # through a Function per step: a smaller graph, the same operations
            xs = x
            for j in range(n):
                xs = one(xs, i, t + j * Ts / n, p)
            return xs
        xs, h = x, Ts / n
        for j in range(n):
            xs = explicit_step(f, xs, i, t + j * h, h, RK4)
        return xs

    x1, x3 = embedded_step(f, x, i, t, Ts)  # x1: the one-step RK4 of level 0
    outs = [x3, x1] + [rk4(2 ** k) for k in range(1, LEVELS + 1)] + [rk4(FINE)]
    return ca.Function("local", [x, i, t, p], outs)


def local_errors(sc, ctrl: str, gains) -> dict:
    """(b) for one case: along RK4 x64 (every sample), per sample the true error of one RK4 step, its
    two estimates, and the fewest RK4 steps (a power of 2) whose true error is within ``FLAG_TOL``."""
    run = simulate(sc, ctrl, gains, integrator="rk", substeps=64)
    X = np.column_stack([run.y, run.v, run.P1, run.P2])[: len(run.current)]
    n = len(X)
    if n == 0:
        return {"samples": 0}
    par = sc.params
    s, span = par.stroke, par.Ps - par.Pr
    outs = _local_steps(sc.plant, sc.Ts).map(n)(X.T, run.current[None, :n], run.t[None, :n],
                                                 ca.repmat(ca.DM(parameter_vector(sc)), 1, n))
    x3, *xs = (np.array(v, float).T for v in outs)
    xf, x1, x2 = xs[-1], xs[0], xs[1]
    true = [error_norm(xn - xf, s, span, sc.Ts) for xn in xs[:-1]]
    emb = error_norm(x1 - x3, s, span, sc.Ts)
    dbl = error_norm(x1 - x2, s, span, sc.Ts)
    big = true[0] > FLAG_TOL
    floor = {}
    for tol in FLOOR_TOLS:
        fewest = np.full(n, 2.0 ** (LEVELS + 1))  # unresolved at 2^LEVELS: counted as the next level
        for k in range(LEVELS, -1, -1):
            fewest = np.where(true[k] <= tol, 2.0 ** k, fewest)
        floor[f"{tol:.3g}"] = {"mean": float(np.mean(fewest)), "unresolved": int(np.sum(true[LEVELS] > tol))}

    def ratio(est):
        r = true[0][big & (est > 0)] / est[big & (est > 0)]
        return float(np.max(r)) if r.size else None

    return {"samples": n, "true_above_tol": int(big.sum()),
            "embedded_flags": int((big & (emb > FLAG_TOL)).sum()), "doubling_flags": int((big & (dbl > FLAG_TOL)).sum()),
            "embedded_worst_ratio": ratio(emb), "doubling_worst_ratio": ratio(dbl),
            "embedded_zero": int((big & ~(emb > 0)).sum()),
            "fewest_steps": floor,
            "true_max": float(np.max(true[0]))}


def measure(log) -> dict:
    sc = resolve_scenario("paper")
    cases = [c for c in load_cases(Path("results/tuned_gains.json")) if c[1] != OPEN_LOOP]
    whole = whole_runs(sc, cases, log)
    local = {}
    for name, ctrl, g in cases:
        local[name] = local_errors(sc, ctrl, g)
        log(f"{name}: local errors {local[name]}")
    return {"whole_runs": whole, "local_errors": local, "flag_tol": FLAG_TOL, "reference": f"cvodes rtol=atol={REF_RTOL:g}",
            "rhs_per_step": RHS_PER_STEP}


def markdown(res: dict) -> str:
    whole, local = res["whole_runs"], res["local_errors"]
    cols = [f"{m}x{n}" for m in METHODS for n in STEPS]
    lines = ["# Integrators measured against RK4 (`python -m benchmarks.integrators`)", "",
             "Why: see the module docstring of `benchmarks/integrators.py`. Right-hand sides per step: "
             + ", ".join(f"{m.upper()} {k}" for m, k in res["rhs_per_step"].items()) + " (ROS2 also one 4x4 "
             "Jacobian and its factorisation). Accuracy only (CasADi's virtual machine), not time.", "",
             f"## (a) Relative MAE difference to CVODES ({res['reference']}), same steps in every sample", "",
             "| case | status | " + " | ".join(cols) + " |", "|---|---|" + "---|" * len(cols)]
    for name, row in whole.items():
        cells = ["stop" if row["rel_diff"][c] is None else f"{row['rel_diff'][c]:.1e}" for c in cols]
        lines.append(f"| {name} | {row['status']} | " + " | ".join(cells) + " |")
    lines += ["", "`stop`: the run leaves the domain at another sample than CVODES (an unstable or too coarse step).",
              "", f"## (b) Error estimates of one RK4 step per sample, along RK4 x64 (true error: 256 steps)", "",
              f"| case | samples | true error > {res['flag_tol']:g} | flagged by the embedded estimate (estimate 0) | "
              "flagged by step doubling | worst true / embedded | worst true / doubling | largest true error | "
              + " | ".join(f"fewest RK4 steps within {t:.3g}, mean (unresolved at {2 ** LEVELS})" for t in FLOOR_TOLS) + " |",
              "|---|---|---|---|---|---|---|---|" + "---|" * len(FLOOR_TOLS)]

    def num(v):
        return "n/a" if v is None else f"{v:.1e}"

    for name, r in local.items():
        if not r["samples"]:
            continue
        lines.append(f"| {name} | {r['samples']} | {r['true_above_tol']} | {r['embedded_flags']} ({r['embedded_zero']}) | "
                     f"{r['doubling_flags']} | {num(r['embedded_worst_ratio'])} | {num(r['doubling_worst_ratio'])} | "
                     f"{r['true_max']:.1e} | " + " | ".join(f"{v['mean']:.2f} ({v['unresolved']})" for v in r["fewest_steps"].values())
                     + " |")
    lines += ["", "'fewest RK4 steps': for each sample the fewest of 1, 2, 4, .. steps whose true local error is within "
              f"the tolerance (unresolved samples counted at {2 ** (LEVELS + 1)}). A per-sample RK4 kernel that knew it for "
              f"free would still take this many steps per sample on average. {FLOOR_TOLS[1]:.3g} = {FLAG_TOL:g}/15 is what "
              "the accurate setting holds the pass it accepts to (`FLOOR_TOLS`)."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from ehss_sym.cli import debug_enabled
    from ehss_sym.io import OneLineArgumentParser, check_output_set, run_guarded, write_output_set

    p = OneLineArgumentParser(prog="benchmarks.integrators", usage="python -m benchmarks.integrators [--out DIR]",
                              description=__doc__.splitlines()[0], allow_abbrev=False)
    p.add_argument("--out", default="results", metavar="DIR", help="output directory, must exist (default: results/)")
    args, status = p.parse_or_status(argv)
    if args is None:
        return status
    outputs = ("integrators.json", "integrators.md")

    def body() -> None:
        check_output_set(args.out, outputs, "--out")
        res = measure(lambda msg: print(msg, flush=True))
        text = markdown(res)
        write_output_set(args.out, {"integrators.json": json.dumps(res, indent=2, sort_keys=True) + "\n",
                                    "integrators.md": text})
        print(text)

    return run_guarded("benchmarks.integrators", body, debug_enabled())


if __name__ == "__main__":
    raise SystemExit(main())
