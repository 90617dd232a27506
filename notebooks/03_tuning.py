# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 03 - Tuning: exact gradients, a short tuning run, the MAE landscape
#
# `tuning.objective.TuningProblem` turns the simulated closed loop into one CasADi Function of the
# scaled free gains theta (log-gains over the paper's values, gain = nominal*exp(theta)):
# the smooth MAE surrogate J [mm] and the validity-domain constraints c(theta) <= 0, with their
# exact derivatives by CasADi's AD through every sample. `tuning.tuner.tune` finds gains: independent
# global runs (seeded screening + CMA-ES through the compiled batch path), each refined by SLSQP with
# exact derivatives and certified by its KKT residual. The full run is `python -m tuning.optimize` (results in `results/`); here
# short horizons keep it to seconds. `EHSS_FAST=1` (what the tests set) shortens them further.

# %%
import json
import os
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from ehss_sym import PRESETS, make_gains, simulate
from ehss_sym.gains import GAIN_NAMES, default_gains, gains_from_vector, gains_vector
from ehss_sym.simulation import loop_config
from tuning.bandwidth import adrc_from_bandwidths, bandwidths_of
from tuning.limits import stroke_bound_samples
from ehss_sym.margins import DesignMargins
from tuning.objective import TuningProblem
from tuning.space import SearchSpace
from tuning.tuner import path_deviation, tune
from tuning.verify import landscape_grid

# tuning.verify imports tuning.figures, which selects the Agg backend: inline figures again in Jupyter
# %matplotlib inline

FAST = os.environ.get("EHSS_FAST", "0") == "1"
PD_GRAD_HORIZON = 0.3 if FAST else 1.0  # [s]
ADRC_GRAD_HORIZON = 0.1  # [s] bandwidth-family ADRCs leave the domain after ~0.1-0.2 s
TUNE_HORIZON, TUNE_RUNS, TUNE_EVALS, TUNE_ITER = (1.0, 2, 150, 150) if FAST else (1.0, 3, 600, 200)
LANDSCAPE_HORIZON, LANDSCAPE_N = (0.5, 3) if FAST else (5.0, 11)
TUNED_GAINS = Path.cwd().parent / "results" / "tuned_gains.json"  # run from notebooks/
print(f"FAST = {FAST}")


def problem(controller, horizon):
    """Every gain but b0 free, RK4 at 4 substeps (half the tuner's 8, to keep the notebook quick), interpreted (no C compile)."""
    sc = PRESETS["paper"].with_horizon(horizon)
    cfg = loop_config(sc, controller, "sampled", "rk", 4, 1e-8, 1e-10)
    free = tuple(n for n in GAIN_NAMES[controller] if n != "b0")
    return TuningProblem(sc, cfg, free, tuple(gains_vector(default_gains(controller))), compiled=False)


# %% [markdown]
# ## Exact gradients against finite differences
#
# At one point per controller, dJ/dtheta and dc/dtheta from AD against central differences
# (f(theta + h e_k) - f(theta - h e_k))/2h. Each point is a run that stays `ok` over its horizon, so
# no radicand is clipped and the extreme samples behind the max/min constraints are unique: FD
# converges to AD at order h^2 there, until rounding (~1e-16*|f|/h) takes over.

# %%
def central_differences(prob, theta, h):
    """Central differences of J and c in every direction of theta."""
    n, m = len(theta), len(prob.constraint_names)
    dJ, dc = np.zeros(n), np.zeros((m, n))
    for k in range(n):
        step = h * np.eye(n)[k]
        (Jp, cp, *_), (Jm, cm, *_) = prob.evaluate(theta + step), prob.evaluate(theta - step)
        dJ[k], dc[:, k] = (Jp - Jm) / (2 * h), (cp - cm) / (2 * h)
    return dJ, dc


def rel_error(ad, fd, floor=1e-3):
    """Largest |ad - fd| / max(|fd|, floor): J is in mm and c is normalised, so entries below 1e-3
    per unit log-gain are immaterial and are compared absolutely against the floor."""
    return float(np.max(np.abs(ad - fd) / np.maximum(np.abs(fd), floor)))


points = {"pd": (problem("pd", PD_GRAD_HORIZON), make_gains("pd", {"Kp": 20.0, "Kd": 2.0})),
          "adrc": (problem("adrc", ADRC_GRAD_HORIZON), adrc_from_bandwidths(300.0, 5.0))}
steps = np.logspace(-1, -7, 13)
fig, ax = plt.subplots(figsize=(7, 4))
for ctrl, (prob, g) in points.items():
    assert simulate(prob.scenario, ctrl, g, integrator="rk").status == "ok"
    theta = prob.theta_of(g)
    J, c, dJ, dc = prob.evaluate(theta)
    errors = []
    for h in steps:
        fdJ, fdc = central_differences(prob, theta, h)
        errors.append(max(rel_error(dJ, fdJ), rel_error(dc, fdc)))
    err = errors[int(np.argmin(abs(steps - 1e-4)))]
    print(f"{ctrl} over {prob.scenario.horizon:g} s at {gains_from_vector(ctrl, prob.gains_of(theta))}")
    print(f"   J = {J:.4f} mm, dJ/dtheta = {np.array2string(dJ, precision=5)}")
    print(f"   largest relative AD - FD difference at h = 1e-4: {err:.2e}")
    assert err < 1e-5, (ctrl, err)
    ax.loglog(steps, errors, "o-", label=f"{ctrl} ({len(prob.free)} gains)")
ax.loglog(steps, 1e-2 * steps**2 / steps[0] ** 2, "k:", label="slope h^2")
ax.set_xlabel("FD step h (in log-gain)")
ax.set_ylabel("max relative |AD - FD|")
ax.invert_xaxis()
ax.legend()
fig.tight_layout()

# %% [markdown]
# ## A short tuning run
#
# PD over a short horizon: `TUNE_RUNS` independent global runs, each refined by the certified local
# phase (`tuning.tuner.tune`). Each answer is re-simulated exactly (status by R8, inside the design
# margins, here none: the paper profile), and the winner is checked with CVODES at rtol 1e-10 and over
# twice the horizon (a certified answer that leaves a margin only over twice the horizon is backed off:
# that margin tightened a little, the answer re-solved on the per-sample constraints and re-checked,
# `tuning.tuner.back_off_long`). The certificate is the relative KKT residual of the smooth problem.

# %%
sc_tune = PRESETS["paper"].with_horizon(TUNE_HORIZON)
cfg_tune = loop_config(sc_tune, "pd", "sampled", "rk", 8)
paper_pd = gains_vector(default_gains("pd"))
space = SearchSpace.build("pd", ("Kp", "Kd"), paper_pd)
result = tune("tuned", space, cfg_tune, (sc_tune,), DesignMargins(), runs=TUNE_RUNS, seed=0,
              max_evals=TUNE_EVALS, max_iter=TUNE_ITER)
bound_mm = 1e3 * stroke_bound_samples(sc_tune)
for a in result.answers:
    print(f"run {a.run + 1}: MAE {a.mae_mm:8.3f} mm, {a.status}, {a.certificate.reason} "
          f"(KKT {a.certificate.optimality:.1e}), {a.iterations} SLSQP iterations")
best = result.best
assert best is not None, result.flags
tuned_pd = gains_from_vector("pd", best.gains)
print(f"best: {tuned_pd}; {result.agreement}/{len(result.global_runs)} runs within 0.5 %; check: {best.check}")
assert best.status == "ok" and best.check["passed"] and best.certificate.converged
paper_mae = simulate(sc_tune, "pd", integrator="rk").metrics.mae_mm
assert bound_mm < best.mae_mm < 0.8 * paper_mae
# the 5 s run of `python -m tuning.optimize`, for comparison
committed = json.loads(TUNED_GAINS.read_text(encoding="utf-8"))
print("results/tuned_gains.json:", {s["label"]: (s["gains"], round(s["mae_mm"], 3))
                                    for s in committed["gain_sets"] if s["controller"] == "pd"})

# %%
prob_sc = sc_tune
runs = {"paper": simulate(prob_sc, "pd"), "tuned here": simulate(prob_sc, "pd", tuned_pd)}
fig, ax = plt.subplots(figsize=(9, 4))
ax.plot(runs["paper"].t, runs["paper"].y_d, "k--", label="y_d")
for name, r in runs.items():
    ax.plot(r.t, r.y, label=f"PD {name}: MAE {r.metrics.mae_mm:.1f} mm ({r.status})")
for s in (prob_sc.params.stroke, -prob_sc.params.stroke):
    ax.axhline(s, color="r", ls=":", lw=1)
ax.set_xlabel("t [s]")
ax.set_ylabel("position [m]")
ax.legend(loc="lower left", fontsize=8)
fig.tight_layout()

# %% [markdown]
# ## The MAE landscape of the bandwidth family
#
# Gao's family (ESO (3 w_o, 3 w_o^2, w_o^3), law Kp = w_c^2, Kd = 2 w_c, TD at 1000 rad/s, b0 = 1)
# over a log grid of (w_o, w_c) with `tuning.verify.landscape_grid` (RK4, sampled). Table II is the
# member (100, 50), a grid point here. The colour is the MAE over the samples each run used: for an
# `invalid` run that is only the part before its stop, so only `ok` and `left_domain` cells are
# whole-horizon values. The tuned ADRC of `results/` is marked at w_o = beta1/3, w_c = sqrt(Kp),
# but it is not a family member.

# %%
w_o = np.geomspace(10.0, 1000.0, LANDSCAPE_N)  # odd N: contains 100
w_c = np.geomspace(0.5, 50.0, LANDSCAPE_N)  # ends at 50
sc = PRESETS["paper"].with_horizon(LANDSCAPE_HORIZON)
land = landscape_grid(sc, w_o, w_c)
mae = np.array([[np.nan if v is None else v for v in row] for row in land["mae_mm"]])
status = np.array(land["status"])
table2 = bandwidths_of(default_gains("adrc"))
a, b = int(np.argmin(abs(w_o - table2["w_o"]))), int(np.argmin(abs(w_c - table2["w_c"])))
counts = {str(s): int(np.sum(status == s)) for s in np.unique(status)}
print(f"{LANDSCAPE_N}x{LANDSCAPE_N} grid over {LANDSCAPE_HORIZON:g} s: {counts}")
print(f"Table II at (w_o, w_c) = ({w_o[a]:g}, {w_c[b]:g}): {status[a, b]}, MAE {mae[a, b]:.2f} mm")
finished = np.isin(status, ("ok", "left_domain"))
print(f"whole-horizon MAE of the finished runs: {np.nanmin(np.where(finished, mae, np.nan)):.1f} mm and up; "
      f"stroke bound {1e3 * stroke_bound_samples(sc):.2f} mm")
assert np.isclose(w_o[a], table2["w_o"]) and np.isclose(w_c[b], table2["w_c"]) and table2["family_mismatch"] < 1e-12
assert status[a, b] == "invalid"
assert np.all(mae[finished] >= 1e3 * stroke_bound_samples(sc))

# %%
tuned = make_gains("adrc", next(s["gains"] for s in committed["gain_sets"]
                                if s["controller"] == "adrc" and s["label"] == "tuned"))
bw = bandwidths_of(tuned)
fig, ax = plt.subplots(figsize=(8, 6))
mesh = ax.pcolormesh(w_o, w_c, mae.T, shading="nearest", cmap="viridis")
fig.colorbar(mesh, ax=ax, label="MAE over the samples used [mm]")
for s, marker in (("ok", "o"), ("left_domain", "s"), ("invalid", "x"), ("diverged", "+")):
    ia, ib = np.nonzero(status == s)
    if len(ia):
        ax.plot(w_o[ia], w_c[ib], marker, color="w", mec="k", ls="none", ms=7, label=s)
ax.plot(table2["w_o"], table2["w_c"], "r*", ms=18, mec="k", label="Table II")
ax.plot(bw["w_o"], bw["w_c"], "D", color="orange", mec="k", ms=9,
        label=f"tuned ADRC (not in the family, mismatch {bw['family_mismatch']:.1f})")
ax.set_xscale("log")
ax.set_yscale("log")
ax.set_xlabel("observer bandwidth w_o [rad/s]")
ax.set_ylabel("controller bandwidth w_c [rad/s]")
ax.set_title(f"ADRC bandwidth family on the paper scenario, {LANDSCAPE_HORIZON:g} s")
ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=3, fontsize=8)
fig.tight_layout()

# %% [markdown]
# ## How the committed answers ended, and where the tuner's RK4 is not resolved
#
# Each tuned set of `results/tuned_gains.json` with its certificate (for an uncertified one also the
# residual against the per-sample path constraints, `certificate.path`), the agreement of its independent
# runs and `check.path_deviation`: the largest difference of the tuner's RK4 run from CVODES (rtol 1e-10)
# at any sample, pressures over Ps - Pr. The nominal winners bring the piston within about 1e-4 of the
# stroke end; there the chamber is almost empty and 8 RK4 steps per sample no longer follow its pressure.
# Below: P2 of the nominal ADRC set around that moment, the tuner's RK4 x8 against RK4 x32 and CVODES
# (re-run here on the first 0.5 s).

# %%
for s in committed["gain_sets"]:
    if s["label"] == "paper":
        continue
    c, dev = s["certificate"], s["check"].get("path_deviation")
    path = "n/a (a run stopped)" if dev is None else \
        f"{max(dev['P1_over_span'], dev['P2_over_span']):.1e} of Ps - Pr ({dev['worst']} at {dev['worst_t_s']:.3f} s)"
    print(f"{s['controller']:4s} {s['label']:8s} MAE {s['mae_mm']:7.2f} mm, "
          f"{'converged' if c['converged'] else 'NOT converged'} (KKT {c['optimality']:.1e}"
          + ("" if not c.get("path") else f"; per sample {c['path']['optimality']:.1e}") + "), "
          f"{s['agreement']['within_0.5%']}/{s['agreement']['runs']} runs agree, "
          f"RK4 x{s['check']['path_substeps']} vs CVODES: {path}")
sc_end = PRESETS["paper"].with_horizon(0.5)
ends = {"RK4 x8 (the tuner's)": simulate(sc_end, "adrc", tuned, integrator="rk", substeps=8),
        "RK4 x32": simulate(sc_end, "adrc", tuned, integrator="rk", substeps=32),
        "CVODES rtol 1e-10": simulate(sc_end, "adrc", tuned, integrator="cvodes", rtol=1e-10, atol=1e-10)}
near = slice(255, 290)  # samples around t = 0.27 s
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
for name, r in ends.items():
    ax1.plot(r.t[near], 1e-6 * r.P2[near], ".-", label=name)
ax1.axhline(1e-6 * sc_end.params.Pr, color="r", ls=":", lw=1)
ax1.set_xlabel("t [s]")
ax1.set_ylabel("P2 [MPa]")
ax1.legend(fontsize=8)
r = ends["CVODES rtol 1e-10"]
ax2.semilogy(r.t[near], 1 - np.abs(r.y[near]) / sc_end.params.stroke, "k.-")
ax2.set_xlabel("t [s]")
ax2.set_ylabel("1 - |y| / stroke (CVODES)")
fig.tight_layout()
gap = {k: path_deviation(r, v, sc_end.params)["P2_over_span"] for k, v in ends.items()}
print({k: f"{v:.1e}" for k, v in gap.items()})
assert gap["RK4 x8 (the tuner's)"] > 0.1 > 1e-5 > gap["RK4 x32"]

# %% [markdown]
# ## Do the seeds agree?
#
# Each set's `agreement` above counts the runs of one seed. `python -m tuning.seeds` repeats the whole
# default run for seeds 0, 1, 2, 3 (`results/seeds.json`, `results/seeds.md`): a set has a result when
# every seed's winner is within 0.5 % of the best seed's. The count is redone here from the seeds'
# values (for `robust` the worst-case MAE over the uncertainty set).

# %%
study = json.loads((TUNED_GAINS.parent / "seeds.json").read_text(encoding="utf-8"))
for row in study["sets"]:
    values = [w["value_mm"] for w in row["seeds"]]
    known = [v for v in values if v is not None]
    assert row["seeds_within_0.5%"] == sum(v <= min(known) * 1.005 for v in known)
    cells = " / ".join("n/a" if v is None else f"{v:.2f}" for v in values)
    print(f"{row['controller']:4s} {row['label']:8s} {cells} mm: {row['verdict']}")
