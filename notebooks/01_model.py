# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.7
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 01 - The plant: parameters, linearisation, open-loop response, validity domain
#
# The valve-cylinder-load plant of Yu et al. (2019), Eqs. 1-11 and Table I, as the project reads
# it (`SPEC.md` section 1; rules R1-R12 and where each lives: `docs/MODEL.md`). State
# x = (y, v, P1, P2) in m, m/s, Pa, Pa; input the valve current i.
#
# Every key fact shown here is an `assert`, so the notebook fails when it stops being true.
# `EHSS_FAST=1` (what the tests set) shortens the open-loop run.

# %%
import ast
import inspect
import math
import os
from dataclasses import fields, replace

import casadi as ca
import matplotlib.pyplot as plt
import numpy as np
from scipy.integrate import solve_ivp
from scipy.linalg import expm
from scipy.signal import find_peaks

from ehss_sym import PRESETS, PlantParameters
from ehss_sym.plant import STATE_NAMES, parameter_vector, plant_ode
from tuning.limits import stroke_bound_closed_form, stroke_bound_samples

FAST = os.environ.get("EHSS_FAST", "0") == "1"
OPEN_LOOP_HORIZON = 0.5 if FAST else 2.0  # [s]
scenario = PRESETS["paper"]
par = scenario.params
print(f"FAST = {FAST}, open-loop horizon {OPEN_LOOP_HORIZON} s")

# %% [markdown]
# ## Table I
#
# `PlantParameters` holds Table I in SI units; the docstring under each field gives the unit and
# the source. They are read from the class's source here, so this table is the code's own.

# %%
doc = {}
body = ast.parse(inspect.getsource(PlantParameters)).body[0].body
for node, nxt in zip(body, body[1:]):
    if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
        doc[node.target.id] = nxt.value.value
for f in fields(PlantParameters):
    print(f"{f.name:>5} = {getattr(par, f.name):<10.6g} {doc[f.name]}")

# %% [markdown]
# ## R6: Table I against Eq. 6 and Eq. 3
#
# The plant uses Table I's kq and kc (kq*kc = 3.9606e-8). Eq. 6, kq = Cd*w*sqrt(2/rho), and Eq. 3,
# A1 = pi*D1^2/4, A2 = pi*(D1^2 - D2^2)/4, are consistency checks, not inputs.

# %%
kq6 = par.kq_eq6()
A1_eq3, A2_eq3 = par.areas_eq3()
print(f"Eq. 6: kq = {kq6:.5g} m^2/s vs Table I {par.kq:.5g} ({100 * (kq6 / par.kq - 1):+.3f} %)")
print(f"Eq. 3: A1 = {A1_eq3:.5g} m^2 vs {par.A1:.5g} ({100 * (A1_eq3 / par.A1 - 1):+.3f} %), "
      f"A2 = {A2_eq3:.5g} m^2 vs {par.A2:.5g} ({100 * (A2_eq3 / par.A2 - 1):+.3f} %)")
# SPEC R6: Eq. 6 agrees with Table I to 0.06 %
assert abs(kq6 / par.kq - 1) < 6e-4, kq6
# Table I gives the areas to 3 digits: Eq. 3 lies within half a unit of the third digit
assert abs(A1_eq3 - par.A1) <= 0.005e-4 and abs(A2_eq3 - par.A2) <= 0.005e-4, (A1_eq3, A2_eq3)
assert math.isclose(par.kq * par.kc, 3.9606e-8, rel_tol=1e-12)

# %% [markdown]
# ## The plant ODE at the initial state (R7)
#
# `plant_ode(x, i, t, p) -> xdot` is a named CasADi Function of the state, the current, the time
# and the parameter vector (`ehss_sym.plant.P_NAMES`). R7 starts the load at rest in force balance:
# y = v = 0, P2 = (Ps + Pr)/2, P1 = P2*A2/A1. So y' = v' = 0 there, but the pressures are not at
# rest: with the valve closed (i = 0) the leakage Ct*(P1 - P2) flows from the rod side (higher
# pressure) to the head side, P1' = -beta/V0*Ct*(P1 - P2) > 0 and P2' = -P1'.

# %%
ode = plant_ode()
p = parameter_vector(scenario)
x0 = np.array(scenario.initial_state())
xdot0 = np.array(ode(x=x0, i=0.0, t=0.0, p=p)["xdot"]).ravel()
print(ode)
for name, value, rate in zip(STATE_NAMES, x0, xdot0):
    print(f"{name:>2} = {value:<12.6g} d/dt = {rate:.6g}")
leak_rate = -par.beta / par.V0 * par.Ct * (x0[2] - x0[3])
assert xdot0[0] == 0.0
# force balance: P1*A1 and P2*A2 are ~160 N each, so rounding leaves < 1e-12 m/s^2
assert abs(xdot0[1]) < 1e-12, xdot0[1]
assert math.isclose(xdot0[2], leak_rate, rel_tol=1e-12) and math.isclose(xdot0[3], -leak_rate, rel_tol=1e-12)

# %% [markdown]
# ## Jacobian and eigenvalues
#
# A = df/dx and B = df/di at the initial state. The model is not differentiable at i = 0 (the
# valve's radicands switch with the sign of i); CasADi takes the i >= 0 side (s(0) = 1, Eq. 7).
# The oil columns and the load form a lightly damped oscillator at the hydraulic natural frequency
# omega_h = sqrt(beta*(A1^2 + A2^2)/(V0*m)) (both chambers at V0). The remaining pair is a slow
# drift: y enters only through the chamber volumes.

# %%
x_sym, i_sym, t_sym = ca.SX.sym("x", 4), ca.SX.sym("i"), ca.SX.sym("t")
p_sym = ca.SX.sym("p", len(p))
xdot_sym = ode(x_sym, i_sym, t_sym, p_sym)
plant_linearisation = ca.Function("plant_linearisation", [x_sym, i_sym, t_sym, p_sym],
                                  [ca.jacobian(xdot_sym, x_sym), ca.jacobian(xdot_sym, i_sym)],
                                  ["x", "i", "t", "p"], ["A", "B"])
assert not plant_linearisation.has_free()
lin = plant_linearisation(x=x0, i=0.0, t=0.0, p=p)
A, B = np.array(lin["A"]), np.array(lin["B"])
eig = np.linalg.eigvals(A)
omega_h = math.sqrt(par.beta * (par.A1**2 + par.A2**2) / (par.V0 * par.m))
hydraulic = eig[np.argmax(np.abs(eig.imag))]
zeta = -hydraulic.real / abs(hydraulic)
np.set_printoptions(precision=5, linewidth=110)
print("A =\n", A, "\nB =", B.ravel())
print("eigenvalues:", np.sort_complex(eig))
print(f"omega_h = {omega_h:.4f} rad/s; hydraulic pair {hydraulic.real:.4f} +- {abs(hydraulic.imag):.4f}j rad/s "
      f"(damping ratio {zeta:.4f})")
assert abs(abs(hydraulic.imag) / omega_h - 1) < 0.01, (hydraulic, omega_h)
assert np.all(eig.real < 0)

# %% [markdown]
# ## Open-loop response to a small current step
#
# `plant_ode` integrated directly with CasADi's CVODES (not the project's sample integrators), from
# the R7 state with the disturbance switched off (f_b = 0), for i = 0 and a constant step
# i = +-di. SciPy's DOP853 on the same right-hand side is the cross-check. Because i = 0 already
# drifts (leakage, above), the step's own effect is the difference dx = x(i = di) - x(i = 0); the
# linearisation predicts it as dx(t) = int_0^t exp(A s) ds B di. For i > 0 it should agree to about
# 1 % (the pressures move a little); for i < 0 it should not, because B is the i >= 0 side.

# %%
scenario_nofb = replace(scenario, fb_amplitude=0.0)
p_nofb = parameter_vector(scenario_nofb)
grid = np.arange(int(round(OPEN_LOOP_HORIZON * 1000)) + 1) * 1e-3
open_loop = ca.integrator("open_loop", "cvodes",
                          {"x": x_sym, "p": i_sym, "t": t_sym, "ode": ode(x_sym, i_sym, t_sym, p_nofb)},
                          0.0, grid[1:], {"reltol": 1e-10, "abstol": 1e-10})
rhs_nofb = ca.Function("rhs_nofb", [t_sym, x_sym, i_sym], [ode(x_sym, i_sym, t_sym, p_nofb)],
                       ["t", "x", "i"], ["xdot"])


def run_open_loop(current):
    """(4 x len(grid)) states for a constant current, CVODES; and the max |y| difference to DOP853."""
    X = np.hstack([x0[:, None], np.array(open_loop(x0=x0, p=current)["xf"])])
    ref = solve_ivp(lambda t, x: np.array(rhs_nofb(t, x, current)).ravel(), (0.0, grid[-1]), x0,
                    method="DOP853", rtol=1e-11, atol=[1e-14, 1e-13, 1e-6, 1e-6], t_eval=grid)
    assert ref.success, ref.message
    return X, float(np.max(np.abs(ref.y[0] - X[0])))


di = 0.01
M = np.zeros((5, 5))
M[:4, :4], M[:4, 4] = A, B[:, 0]
step_lin = np.array([expm(M * t)[:4, 4] for t in grid]).T  # response to a unit step in i
X_zero, dy_zero = run_open_loop(0.0)
X_up, dy_up = run_open_loop(di)
X_down, dy_down = run_open_loop(-di)
d_up, d_down = X_up - X_zero, X_down - X_zero
err_up = np.max(np.abs(d_up[1] - di * step_lin[1])) / np.max(np.abs(di * step_lin[1]))
err_down = np.max(np.abs(d_down[1] + di * step_lin[1])) / np.max(np.abs(di * step_lin[1]))
peaks, _ = find_peaks(d_up[1])
omega_measured = 2 * math.pi / np.mean(np.diff(grid[peaks]))
print(f"CVODES vs DOP853, max |y| difference: {max(dy_zero, dy_up, dy_down):.2e} m")
print(f"linearised vs nonlinear step response (velocity): {100 * err_up:.2f} % for i = +{di}, "
      f"{100 * err_down:.2f} % for i = -{di}")
print(f"oscillation of the step response: {omega_measured:.3f} rad/s from {len(peaks)} peaks")
# both integrators run at rtol <= 1e-10 over mm-scale positions
assert max(dy_zero, dy_up, dy_down) < 1e-8
assert err_up < 0.02, err_up
assert err_down > 0.03, err_down  # the other side of i = 0 has other radicands (R1, R3)
# peak times are on the 1 ms grid: +-0.5 ms over at least 2 periods of ~170 ms
assert abs(omega_measured / abs(hydraulic.imag) - 1) < 0.01, omega_measured

# %%
fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
for X, label in ((X_zero, "i = 0"), (X_up, f"i = +{di}"), (X_down, f"i = -{di}")):
    axes[0].plot(grid, 1e3 * X[0], label=label)
axes[0].set_ylabel("y [mm]")
axes[0].set_title("open loop from the R7 state, f_b = 0 (leakage drifts even at i = 0)")
axes[0].legend()
axes[1].plot(grid, 1e3 * d_up[1], label=f"v(+{di}) - v(0), nonlinear")
axes[1].plot(grid, 1e3 * d_down[1], label=f"v(-{di}) - v(0), nonlinear")
axes[1].plot(grid, 1e3 * di * step_lin[1], "k--", label="linearised (i >= 0 side)")
axes[1].plot(grid, -1e3 * di * step_lin[1], "k:", label="linearised, sign flipped")
axes[1].set_ylabel("velocity change [mm/s]")
axes[1].set_xlabel("t [s]")
axes[1].legend(fontsize=8)
fig.tight_layout()

# %% [markdown]
# ## The validity domain (SPEC section 2)
#
# The model holds while both chamber volumes are positive: V1 = V0 + A1*y > 0 and V2 = V0 - A1*y > 0
# (R2), i.e. |y| < V0/A1, and the paper asks Pr < P1, P2 < Ps. The reference y_d = (pi/4) sin(2 pi t)
# (Eq. 12) has an amplitude above the stroke, so no controller can track it inside this model:
# wherever |y_d| > V0/A1 the error is at least |y_d| - V0/A1, which bounds the MAE from below
# (`tuning.limits`). The `long-stroke` preset (V0 doubled) is an explanatory scenario whose stroke
# covers the reference; it is not the paper's model.

# %%
stroke = par.stroke
amplitude = scenario.yd_amplitude
bound = stroke_bound_closed_form(scenario)
bound_grid = stroke_bound_samples(scenario)
print(f"stroke V0/A1 = {stroke:.4f} m, reference amplitude pi/4 = {amplitude:.4f} m")
print(f"MAE lower bound: {1e3 * bound:.3f} mm (whole periods), {1e3 * bound_grid:.3f} mm "
      f"(the {scenario.n_samples} samples of the {scenario.horizon:g} s horizon)")
print(f"long-stroke preset: stroke {PRESETS['long-stroke'].params.stroke:.4f} m")
assert math.isclose(stroke, 0.6497, abs_tol=5e-5)
assert amplitude > stroke
assert math.isclose(1e3 * bound, 34.15, abs_tol=0.005), bound  # SPEC section 2
# the sample mean differs from the integral by the 1 ms grid only
assert math.isclose(bound_grid, bound, rel_tol=1e-4)
assert PRESETS["long-stroke"].params.stroke > amplitude

# %%
t = np.linspace(0.0, 1.0, 1001)
yd = amplitude * np.sin(2 * math.pi * t)
fig, axes = plt.subplots(1, 2, figsize=(11, 4))
axes[0].plot(t, yd, "k", label="y_d = (pi/4) sin(2 pi t)")
axes[0].fill_between(t, np.clip(yd, stroke, None), stroke, where=yd > stroke, color="r", alpha=0.3,
                     label="out of reach")
axes[0].fill_between(t, np.clip(yd, None, -stroke), -stroke, where=yd < -stroke, color="r", alpha=0.3)
for s in (stroke, -stroke):
    axes[0].axhline(s, color="r", ls=":", lw=1)
axes[0].set_xlabel("t [s]")
axes[0].set_ylabel("position [m]")
axes[0].set_title(f"one reference period; MAE >= {1e3 * bound:.2f} mm")
axes[0].legend(loc="lower left", fontsize=8)
y = np.linspace(-0.8, 0.8, 401)
axes[1].plot(y, 1e6 * (par.V0 + par.A1 * y), label="V1 = V0 + A1 y")
axes[1].plot(y, 1e6 * (par.V0 - par.A1 * y), label="V2 = V0 - A1 y (R2)")
axes[1].axhline(0.0, color="k", lw=0.6)
for s in (stroke, -stroke):
    axes[1].axvline(s, color="r", ls=":", lw=1)
for a in (amplitude, -amplitude):
    axes[1].axvline(a, color="k", ls="--", lw=0.8)
axes[1].set_xlabel("y [m]")
axes[1].set_ylabel("chamber volume [cm^3]")
axes[1].set_title("the model holds for |y| < V0/A1 (red); +-pi/4 dashed")
axes[1].legend(fontsize=8)
fig.tight_layout()
