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
# # 04 - Your own reference: tune for a recorded move, read its margins, check its robustness
#
# A scenario's reference need not be the paper's sine (`ehss_sym.reference`): a step, a smooth
# point-to-point move, a multisine, or a CSV file of (t [s], y_d [m]) rows, interpolated linearly.
# Here a "recorded" out-and-back move is written to a CSV file, a scenario TOML points to it
# (`reference = { kind = "file", path = "move.csv" }`, relative to the TOML's folder), PD is tuned
# for it over a short horizon, and the tuned loop's gain, phase and delay margins come from
# python-control (`ehss_sym.control_export`). Last, a small robustness check: margins and a
# simulation with the load mass 10 % off. `EHSS_FAST=1` (what the tests set) shortens everything.

# %%
import os
import tempfile
from dataclasses import replace
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from ehss_sym import simulate
from ehss_sym.control_export import loop_margins, plot_loop_bode
from ehss_sym.gains import GAIN_NAMES, default_gains, gains_from_vector, gains_vector
from ehss_sym.scenario import load_scenario
from ehss_sym.simulation import loop_config
from tuning.limits import stroke_bound_samples
from ehss_sym.margins import DesignMargins
from tuning.space import SearchSpace
from tuning.tuner import tune

# %matplotlib inline

FAST = os.environ.get("EHSS_FAST", "0") == "1"
HORIZON, RUNS, EVALS, MAX_ITER = (0.5, 1, 120, 60) if FAST else (2.0, 3, 400, 150)  # [s], runs, sims, SLSQP iterations
print(f"FAST = {FAST}")

# %% [markdown]
# ## A recorded move as a CSV file
#
# Out by 0.25 m and back, each a quintic move of a quarter of the horizon, sampled every 5 ms (the
# file's grid need not be the controller's 1 ms). Written to a temporary folder with the TOML file
# that uses it, so nothing is written next to the notebook.

# %%
folder = Path(tempfile.mkdtemp(prefix="ehss_nb04_"))
t_rec = np.arange(0.0, HORIZON + 1e-9, 0.005)


def quintic(tau):
    tau = np.clip(tau, 0.0, 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


q = HORIZON / 4
y_rec = 0.25 * (quintic((t_rec - 0.2 * q) / q) - quintic((t_rec - 2.2 * q) / q))
(folder / "move.csv").write_text("t,y_d\n" + "".join(f"{float(a)!r},{float(b)!r}\n" for a, b in zip(t_rec, y_rec)))
(folder / "move.toml").write_text(f'preset = "paper"\nhorizon = {HORIZON}\n'
                                  'reference = { kind = "file", path = "move.csv" }\n')
scenario = load_scenario(folder / "move.toml")
print(scenario.reference.as_dict())
assert scenario.reference.kind == "file" and len(scenario.reference.times) == len(t_rec)

# %% [markdown]
# ## Tune PD for it
#
# The tuner of `python -m tuning.optimize` (`tuning.tuner.tune`) on this scenario, RK4 at 8
# substeps: seeded global runs, then the certified local phase. The stroke bound is zero here (the
# move stays inside V0/A1), so the MAE could in principle go to zero.

# %%
cfg = loop_config(scenario, "pd", "sampled", "rk", 8)
space = SearchSpace.build("pd", GAIN_NAMES["pd"], gains_vector(default_gains("pd")))
result = tune("tuned", space, cfg, (scenario,), DesignMargins(), runs=RUNS, seed=0, max_evals=EVALS,
              max_iter=MAX_ITER)
for a in result.answers:
    print(f"run {a.run + 1}: MAE {a.mae_mm:8.3f} mm, {a.status}, {a.certificate.reason}")
answers = [a for a in result.answers if a.inside]
assert answers, result.flags
best = result.best or min(answers, key=lambda a: a.mae_mm)  # certified if it could be, else the best found
tuned = gains_from_vector("pd", best.gains)
paper_run = simulate(scenario, "pd", integrator="rk")
tuned_run = simulate(scenario, "pd", tuned, integrator="rk")
print(f"paper PD {paper_run.metrics.mae_mm:.3f} mm -> tuned {tuned} {tuned_run.metrics.mae_mm:.3f} mm")
assert stroke_bound_samples(scenario) == 0.0
assert tuned_run.status == "ok" and tuned_run.metrics.mae_mm < paper_run.metrics.mae_mm

fig, axes = plt.subplots(2, 1, figsize=(8, 5), sharex=True)
axes[0].plot(t_rec, y_rec, "k.", ms=3, label="file rows")
for name, r in (("paper PD", paper_run), ("tuned PD", tuned_run)):
    axes[0].plot(r.t, r.y, label=name)
    axes[1].plot(r.t, 1e3 * r.error, label=name)
axes[0].set_ylabel("y [m]")
axes[1].set_ylabel("error [mm]")
axes[1].set_xlabel("t [s]")
axes[0].legend()
fig.tight_layout()

# %% [markdown]
# ## Margins of the tuned loop (python-control)
#
# The sampled loop linearised at the R7 initial state, broken at the valve input: gain margin,
# phase margin, delay margin (seconds and samples) and the sensitivity peak Ms, None where a
# margin does not exist. `closed_loop_stable` agrees with the project's spectral radius.

# %%
margins = {name: loop_margins(scenario, "pd", g) for name, g in (("paper PD", None), ("tuned PD", tuned))}
for name, m in margins.items():
    print(name, {k: (round(v, 4) if isinstance(v, float) else v) for k, v in m.items()})
    assert m["closed_loop_stable"] == (m["spectral_radius"] < 1)
plot_loop_bode(scenario, {"paper PD": ("pd", None), "tuned PD": ("pd", tuned)})

# %% [markdown]
# Read the numbers before trusting the tuned set: a tuning for the MAE alone pushes the PD gains past
# the hydraulic resonance (about 38 rad/s), where the loop linearised at rest loses its phase and
# gain margins (negative values, spectral radius above 1) although the nonlinear run stays `ok`
# over this short horizon. Margins are the check an engineer would add as a constraint.
#
# ## Robustness: the mass 10 % off
#
# The tuned gains on plants with m - 10 % and m + 10 %: margins and a simulation of the same move.
# A status other than `ok` means the gains do not survive that plant (SPEC 2).

# %%
for factor in (0.9, 1.0, 1.1):
    sc = replace(scenario, params=replace(scenario.params, m=scenario.params.m * factor))
    r = simulate(sc, "pd", tuned, integrator="rk")
    m = loop_margins(sc, "pd", tuned)
    pm = "none" if m["phase_margin_deg"] is None else f"{m['phase_margin_deg']:.1f} deg"
    print(f"m = {sc.params.m:.2f} kg: {r.status}, MAE {r.metrics.mae_mm:.3f} mm, PM {pm}, "
          f"spectral radius {m['spectral_radius']:.6f}")
    assert r.metrics.mae_mm is not None and r.status in ("ok", "left_domain", "invalid", "diverged")
