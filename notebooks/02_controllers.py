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
# # 02 - Controllers: PD against ADRC, the ESO at work, sampled against continuous
#
# PD (Eq. 13, R10) with the paper's gains and ADRC (Eqs. 14, 16, 17, R11, R12) with Table II, on
# the paper's scenario (`SPEC.md` sections 1-4): what each run gives and whether it stays in the
# model's validity domain. Then the extended state observer (ESO) at work, and the two controller
# modes of R9. `EHSS_FAST=1` (what the tests set) shortens the horizons.

# %%
import json
import math
import os
from dataclasses import replace
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from scipy import signal

from ehss_sym import PRESETS, make_gains, simulate
from ehss_sym.gains import gains_vector
from ehss_sym.linearize import spectral_radius
from ehss_sym.plant import parameter_vector
from ehss_sym.simulation import initial_loop_state, loop_config
from tuning.bandwidth import adrc_from_bandwidths, bandwidths_of
from tuning.limits import stroke_bound_samples

FAST = os.environ.get("EHSS_FAST", "0") == "1"
HORIZON = 1.0 if FAST else 5.0  # [s] runs on the paper scenario
ESO_HORIZON = 1.5 if FAST else 5.0  # [s] ESO runs; fits use t >= SETTLED
SETTLED = 0.5  # [s] the ESO and loop transients (poles at -50 rad/s and faster) are gone by then
PAPER_MAE_MM = {"pd": 12.58, "adrc": 12.37}  # the paper's claims (SPEC section 5)
TUNED_GAINS = Path.cwd().parent / "results" / "tuned_gains.json"  # run from notebooks/
paper = PRESETS["paper"].with_horizon(HORIZON)
print(f"FAST = {FAST}, horizon {HORIZON} s")


def radius(scenario, controller, gains):
    """Spectral radius of the sampled loop linearised at the initial operating point (t = 0)."""
    cfg = loop_config(scenario, controller, "sampled", "rk", 4, 1e-8, 1e-10)
    return spectral_radius(cfg, initial_loop_state(scenario, cfg), gains_vector(gains), parameter_vector(scenario))


# %% [markdown]
# ## PD (paper gains) against ADRC (Table II) on the paper scenario
#
# Sampled mode at 1 kHz, CVODES (the defaults of `simulate`). `status` is R8's: `ok`, `left_domain`
# (a pressure left [Pr, Ps]), `invalid` (a chamber volume reached zero: the run stops) or
# `diverged`. No metric uses samples past a stop.

# %%
pd = simulate(paper, "pd")
adrc = simulate(paper, "adrc")
print(pd.summary(), "\n")
print(adrc.summary(), "\n")
bound_mm = 1e3 * stroke_bound_samples(paper)
for name, r in (("pd", pd), ("adrc", adrc)):
    print(f"{name}: MAE {r.metrics.mae_mm:.2f} mm (paper {PAPER_MAE_MM[name]} mm), status {r.status}, "
          f"spectral radius {radius(paper, name, r.gains):.5f}")
print(f"no run inside the domain can go below the stroke bound {bound_mm:.2f} mm")
assert pd.status == "ok" and pd.metrics.mae_mm > bound_mm
assert adrc.status == "invalid" and adrc.domain.event.kind == "chamber_volume"
assert 0.16 < adrc.domain.stop_time_s < 0.17, adrc.domain.stop_time_s
assert radius(paper, "adrc", adrc.gains) > 1  # Table II's sampled loop is unstable at the start

# %% [markdown]
# Neither matches the paper. PD's Kp = 2, Kd = 0.06 is far too soft for this plant: y lags the
# reference by about 0.2 s and the MAE is about 40 times the paper's. Table II's ADRC overshoots,
# drives the piston into the end of the stroke and the run is `invalid` at about 0.164 s: its
# MAE uses only the samples before that stop and is not comparable. The paper's 12 mm are in any
# case below the stroke bound, which no valid run of this model can beat.

# %%
fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
axes[0].plot(pd.t, pd.y_d, "k--", label="y_d")
for r, name in ((pd, "PD paper"), (adrc, "ADRC Table II")):
    stop = "" if r.domain.stop_time_s is None else f", {r.status} at {r.domain.stop_time_s:.3f} s"
    axes[0].plot(r.t, r.y, label=name + stop)
    axes[1].plot(r.t[: len(r.current)], r.current, label=name)
axes[0].plot(adrc.domain.stop_time_s, adrc.y[-1], "rx", ms=10)
for s in (paper.params.stroke, -paper.params.stroke):
    axes[0].axhline(s, color="r", ls=":", lw=1)
axes[0].set_xlim(0, min(HORIZON, 2.0))
axes[0].set_ylabel("position [m]")
axes[0].legend(loc="lower left", fontsize=8)
axes[1].set_ylabel("current i")
axes[1].set_xlabel("t [s]")
axes[1].set_yscale("symlog", linthresh=1.0)
fig.tight_layout()

# %% [markdown]
# Table II is Gao's bandwidth parameterisation (observer w_o = 100 rad/s, controller w_c = 50 rad/s,
# TD 1000 rad/s). Other members of that family do no better on this plant, e.g. w_o = 300, w_c = 5.
# The ADRC found by `python -m tuning.optimize` (`results/tuned_gains.json`, b0 = 1 fixed, in
# general not a family member) stays in the domain. It is simulated here with the integrator its
# numbers come from (the file's settings, and the set's own `substeps` where the tuner refined it on
# a finer loop): tuned gains ride the domain's bounds, where integrators at different tolerances can
# disagree by a few Pa about a pressure bound.

# %%
report = json.loads(TUNED_GAINS.read_text(encoding="utf-8"))
settings = report["settings"]
assert settings["scenario"] == "paper" and settings["horizon_s"] >= max(HORIZON, ESO_HORIZON), \
    f"{TUNED_GAINS} is not a tuning of the paper scenario over {HORIZON} s: run `python -m tuning.optimize`"
tuned_set = next(s for s in report["gain_sets"] if s["controller"] == "adrc" and s["label"] == "tuned")
tuned = make_gains("adrc", tuned_set["gains"])
tuned_integrator = {"integrator": settings["integrator"],
                    "substeps": tuned_set.get("substeps") or settings["substeps"] or 4,
                    "rtol": settings.get("rtol") or 1e-8}
family = adrc_from_bandwidths(300.0, 5.0)
runs = {"Table II": simulate(paper, "adrc"), "w_o = 300, w_c = 5": simulate(paper, "adrc", family),
        "tuned (results/)": simulate(paper, "adrc", tuned, settings["mode"], **tuned_integrator)}
for name, r in runs.items():
    bw = bandwidths_of(r.gains)
    stop = "" if r.domain.stop_time_s is None else f" at {r.domain.stop_time_s:.3f} s"
    print(f"{name:>20}: w_o {bw['w_o']:7.1f}, w_c {bw['w_c']:5.2f}, family mismatch {bw['family_mismatch']:.2g}; "
          f"spectral radius {radius(paper, 'adrc', r.gains):.5f}; {r.status}{stop}; MAE {r.metrics.mae_mm:.2f} mm")
assert bandwidths_of(runs["Table II"].gains)["family_mismatch"] < 1e-12
assert runs["w_o = 300, w_c = 5"].status == "invalid"
assert runs["tuned (results/)"].status == "ok" and runs["tuned (results/)"].metrics.mae_mm > bound_mm

# %% [markdown]
# ## The ESO at work
#
# The ESO (Eq. 16) treats the plant as the reduced model y'' = b0*i + f (Eq. 15) and estimates
# z1 ~ y, z2 ~ y' and z3 ~ f, the *total disturbance* f = y'' - b0*i. For a linear ESO the
# estimation error is driven by f alone, so in continuous time
# z3 = H(s) f with H(s) = beta3/(s^3 + beta1 s^2 + beta2 s + beta3); for Table II H(s) = (w_o/(s + w_o))^3.
# f is known from the simulated states: y'' = (P1*A1 - P2*A2)/m + f_b on the paper's plant
# (Eq. 2, R4, R5), and y'' = b0*i + f_b on the reduced one.
#
# ### On the `reduced` scenario (NOT the paper's model)
#
# The `reduced` preset replaces the plant by Eq. 15 itself (y'' = i + f_b): the model the ESO
# assumes, where Table II runs. Here f = f_b = 0.01 sin(10 pi t) exactly.

# %%
reduced = PRESETS["reduced"].with_horizon(ESO_HORIZON)


def total_disturbance(r):
    """f_k = y''(t_k) - b0*i_k [m/s^2] along a run, and f_b(t_k), for k = 0..len(current)-1."""
    sc, n = r.scenario, len(r.current)
    f_b = sc.fb_amplitude * np.sin(2 * math.pi * sc.fb_frequency * r.t[:n])
    if sc.has_chambers:
        p = sc.params
        accel = (r.P1[:n] * p.A1 - r.P2[:n] * p.A2) / p.m + f_b
    else:
        accel = sc.reduced_b0 * r.current + f_b
    return accel - r.gains.b0 * r.current, f_b


def eso_filter(g):
    """H(s) of the ESO from f to z3."""
    return signal.lti([g.beta3], [1.0, g.beta1, g.beta2, g.beta3])


def eso_panels(r, title):
    s, n = r.controller_states, len(r.current)
    f, f_b = total_disturbance(r)
    _, z3_pred, _ = signal.lsim(eso_filter(r.gains), f, r.t[:n])
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    axes[0].plot(r.t, r.y, "k", lw=2.5, alpha=0.3, label="y")
    axes[0].plot(r.t, s["v1"], "k--", label="v1 (TD)")
    axes[0].plot(r.t, s["z1"], label="z1")
    axes[1].plot(r.t, r.v, "k", lw=2.5, alpha=0.3, label="v = y'")
    axes[1].plot(r.t, s["v2"], "k--", label="v2 (TD)")
    axes[1].plot(r.t, s["z2"], label="z2")
    axes[2].plot(r.t[:n], f, "k", lw=2.5, alpha=0.3, label="f = y'' - b0 i")
    axes[2].plot(r.t[:n], f_b, "k--", label="f_b")
    axes[2].plot(r.t[:n], s["z3"][:n], label="z3")
    axes[2].plot(r.t[:n], z3_pred, ":", color="C3", label="H(s) f")
    for ax, unit in zip(axes, ("[m]", "[m/s]", "[m/s^2]")):
        ax.set_ylabel(unit)
        ax.legend(loc="upper right", fontsize=8)
    late = r.t[:n] >= SETTLED
    lo, hi = (fn(np.r_[f[late], f_b[late], s["z3"][:n][late]]) for fn in (np.min, np.max))
    axes[2].set_ylim(lo - 0.2 * (hi - lo), hi + 0.2 * (hi - lo))  # the start-up transient of z3 is off scale
    axes[2].set_xlabel("t [s]")
    axes[0].set_title(title)
    fig.tight_layout()


red = {mode: simulate(reduced, "adrc", mode=mode, rtol=1e-10, atol=1e-12) for mode in ("sampled", "continuous")}
print(red["sampled"].summary())
assert all(r.status == "ok" for r in red.values())
eso_panels(red["sampled"], "Table II ADRC on the reduced model y'' = i + f_b (NOT the paper's plant)")
for mode, r in red.items():
    keep = r.t[: len(r.current)] >= SETTLED
    f, f_b = total_disturbance(r)
    miss = np.max(np.abs(r.controller_states["z3"][: len(r.current)][keep] - f_b[keep]))
    print(f"{mode:>10}: max |z3 - f_b| = {miss:.4f} m/s^2 (f_b amplitude {reduced.fb_amplitude} m/s^2)")
    assert np.allclose(f, f_b, rtol=0, atol=1e-12)  # on Eq. 15 the total disturbance is f_b
    # sampled: the discretisation error dominates z3; continuous: only |1 - H| of f_b is missed
    assert miss > 10 * reduced.fb_amplitude if mode == "sampled" else miss < reduced.fb_amplitude, miss

# %% [markdown]
# z1 follows y closely, but z3 is not f_b: the sampled ESO (forward Euler, with the current held
# over each 1 ms sample) sees its own discretisation error as a disturbance, a 1 Hz signal like the
# motion and tens of times larger than f_b. Both loops are linear here, so superposition
# isolates the ESO's answer to f_b: z3(f_b on) - z3(f_b off) should be H(j 10 pi) f_b,
# |H| = 0.868 and -52.3 degrees at 5 Hz. The continuous-mode ESO gives that to integrator accuracy;
# the sampled one within about 1 % and 3 degrees (Euler at w_o*Ts = 0.1 and the one-sample input
# delay of R11).

# %%
w_b = 2 * math.pi * reduced.fb_frequency
H_b = (100.0 / (1j * w_b + 100.0)) ** 3  # Table II's w_o = 100 rad/s
no_fb = replace(reduced, fb_amplitude=0.0)
fig, ax = plt.subplots(figsize=(9, 3.5))
for mode, r in red.items():
    r0 = simulate(no_fb, "adrc", mode=mode, rtol=1e-10, atol=1e-12)
    dz3 = r.controller_states["z3"] - r0.controller_states["z3"]
    keep = r.t >= SETTLED
    basis = np.column_stack([np.sin(w_b * r.t[keep]), np.cos(w_b * r.t[keep])])
    (a, b), *_ = np.linalg.lstsq(basis, dz3[keep], rcond=None)
    gain, phase = math.hypot(a, b) / reduced.fb_amplitude, math.degrees(math.atan2(b, a))
    z1_err = np.max(np.abs(r.controller_states["z1"][keep] - r.y[keep]))
    print(f"{mode:>10}: z3 response to f_b {gain:.4f} at {phase:+.2f} deg (H: {abs(H_b):.4f} at "
          f"{math.degrees(np.angle(H_b)):+.2f} deg); max |z1 - y| {1e6 * z1_err:.2f} um")
    ax.plot(r.t, dz3, label=f"z3(f_b) - z3(0), {mode}")
    tol_gain, tol_deg = (1e-6, 1e-4) if mode == "continuous" else (0.02, 3.0)
    assert abs(gain / abs(H_b) - 1) < tol_gain and abs(phase - math.degrees(np.angle(H_b))) < tol_deg, (gain, phase)
    assert z1_err < 1e-4  # 0.1 mm: z1 tracks y
ax.plot(red["sampled"].t, reduced.fb_amplitude * np.abs(H_b) * np.sin(w_b * red["sampled"].t + np.angle(H_b)),
        "k:", label="|H| f_b shifted by arg H")
ax.set_xlabel("t [s]")
ax.set_ylabel("[m/s^2]")
ax.legend(loc="upper right", fontsize=8)
fig.tight_layout()

# %% [markdown]
# ### On the paper's plant, with the tuned ADRC
#
# The same relation holds on the full nonlinear plant: z3 = H(s) f with f = y'' - b0*i computed
# from the pressures. The total disturbance is now large (the whole difference between the
# hydraulics and y'' = i). The poles of the tuned ESO's H(s) are printed below: its slowest pole
# sets how much of f reaches z3, and so how much of it the law -z3/b0 cancels.

# %%
paper_eso = paper.with_horizon(ESO_HORIZON)
tuned_runs = {"sampled": simulate(paper_eso, "adrc", tuned, "sampled", **tuned_integrator),
              "continuous": simulate(paper_eso, "adrc", tuned, "continuous", rtol=1e-10, atol=1e-12)}
print(tuned_runs["sampled"].summary())
poles = np.roots([1.0, tuned.beta1, tuned.beta2, tuned.beta3])
print(f"poles of H(s): {np.round(poles, 2)} rad/s; the slowest, {poles.real.max():.3g} rad/s, "
      f"smooths f over about {-1 / poles.real.max():.2g} s")
eso_panels(tuned_runs["sampled"], "tuned ADRC on the paper's plant, sampled")
assert tuned_runs["sampled"].domain.stop_index is None, tuned_runs["sampled"].domain.event
for mode, r in tuned_runs.items():
    if r.domain.stop_index is not None:  # gains tuned for the sampled loop need not survive the other one
        print(f"{mode:>10}: {r.status} at t = {r.domain.stop_time_s:.4f} s: these gains were tuned for the "
              "sampled loop; its continuous realisation is another controller")
        continue
    n = len(r.current)
    f, _ = total_disturbance(r)
    _, pred, _ = signal.lsim(eso_filter(r.gains), f, r.t[:n])
    keep = r.t[:n] >= SETTLED
    rel = np.max(np.abs(r.controller_states["z3"][:n][keep] - pred[keep])) / np.max(np.abs(f[keep]))
    print(f"{mode:>10}: {r.status}, max |z3 - H f| = {100 * rel:.3f} % of max |f|")
    # continuous: exact up to the integrator and lsim's linear interpolation of f between 1 ms
    # samples. sampled: only close, since forward Euler at |p|*Ts ~ 1 for the fast observer poles
    # is a different observer
    assert rel < (1e-4 if mode == "continuous" else 0.1), rel
print(f"fast observer poles: |p|*Ts = {np.abs(poles).max() * paper.Ts:.2f}")

# %% [markdown]
# ## Sampled against continuous mode (R9)
#
# `sampled`: the controller runs at t_k = k*Ts with forward-Euler updates and its current is held
# over the sample. `continuous`: the controller's states are ODEs integrated with the plant (PD uses
# de/dt = y_d' - v). At 1 kHz the two should differ by the half-sample delay of the hold and the
# Euler error only.

# %%
cases = {"PD paper, paper scenario": (paper, "pd"), "Table II, reduced scenario": (reduced, "adrc"),
         "Table II, paper scenario": (paper, "adrc")}
for name, (sc, ctrl) in cases.items():
    rs, rc = (simulate(sc, ctrl, mode=m) for m in ("sampled", "continuous"))
    stop = [r.domain.stop_time_s for r in (rs, rc)]
    print(f"{name:>27}: sampled {rs.status} MAE {rs.metrics.mae_mm:.3f} mm, continuous {rc.status} MAE "
          f"{rc.metrics.mae_mm:.3f} mm" + ("" if stop[0] is None else f"; stops at {stop[0]:.4f} / {stop[1]:.4f} s"))
    assert rs.status == rc.status
    if rs.status == "invalid":
        assert abs(stop[0] - stop[1]) < 3e-3  # within 3 samples
    else:
        assert abs(rs.metrics.mae_mm / rc.metrics.mae_mm - 1) < 0.01
