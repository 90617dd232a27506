"""The reference the fast path is measured against: a plain Python sampled loop over solve_ivp.

Same model (SPEC section 1 with R1-R5, written out here in plain Python, read from the scenario's
parameter values), same conventions (R9: the controller runs at t_k = k*Ts and its current is held
over [t_k, t_k+1); R10/R11 controllers; MAE of SPEC 4 over t_1..t_N). SciPy's RK45 is restarted at
every sample, as a straightforward Python implementation would do.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

from ehss_sym.scenario import Scenario

RTOL = 1e-8
"""RK45 relative tolerance; with ATOL its MAE agrees with the fast path's RK4 (4 substeps) to ~1e-7."""
ATOL = (1e-10, 1e-9, 1e-3, 1e-3)
"""Absolute tolerances for (y [m], v [m/s], P1 [Pa], P2 [Pa])."""


def rhs(t, x, i, q):
    y, v, P1, P2 = x
    V1, V2 = q["V0"] + q["A1"] * y, q["V0"] - q["A1"] * y
    if V1 <= 0 or V2 <= 0:
        return [0.0, 0.0, 0.0, 0.0]
    if i >= 0:
        r1, r2 = q["Ps"] - P1, P2 - q["Pr"]
    else:
        r1, r2 = P1 - q["Pr"], q["Ps"] - P2
    kk = q["kq"] * q["kc"]
    Q1 = kk * math.sqrt(r1) * i if r1 > 0 else 0.0
    Q2 = kk * math.sqrt(r2) * i if r2 > 0 else 0.0
    PL = P1 - P2
    fb = q["fb_amp"] * math.sin(2 * math.pi * q["fb_freq"] * t)
    return [v, (P1 * q["A1"] - P2 * q["A2"]) / q["m"] + fb,
            q["beta"] / V1 * (-q["A1"] * v - q["Ct"] * PL + Q1),
            q["beta"] / V2 * (q["A2"] * v + q["Ct"] * PL - Q2)]


def run(scenario: Scenario, controller: str, gains: list[float], rtol: float = RTOL) -> float:
    """MAE [mm] of the sampled loop over the scenario's horizon (runs assumed to stay valid)."""
    par = scenario.params
    q = {n: float(getattr(par, n)) for n in ("m", "A1", "A2", "V0", "beta", "Ct", "kq", "kc", "Ps", "Pr")}
    sig = scenario.signal_vector()
    q.update(fb_amp=sig[2], fb_freq=sig[3])
    A, f, Ts, N = scenario.yd_amplitude, scenario.yd_frequency, scenario.Ts, scenario.n_samples
    x = np.array(scenario.initial_state(), float)
    atol = np.array(ATOL)
    if controller == "pd":
        Kp, Kd = gains
        e_prev = None
    else:
        b0, k1, k2, beta1, beta2, beta3, Kp, Kd = gains
        v1, v2, z1, z2, z3, i_prev = A * math.sin(0.0), 0.0, x[0], 0.0, 0.0, 0.0
    err = 0.0
    for k in range(N):
        tk = k * Ts
        yd = A * math.sin(2 * math.pi * f * tk)
        if controller == "pd":
            e = yd - x[0]
            e_prev = e if e_prev is None else e_prev
            i = Kp * e + Kd * (e - e_prev) / Ts
            e_prev = e
        else:
            v1, v2 = v1 + Ts * v2, v2 + Ts * (-k1 * (v1 - yd) - k2 * v2)
            eo = z1 - x[0]
            z1, z2, z3 = (z1 + Ts * (z2 - beta1 * eo), z2 + Ts * (z3 - beta2 * eo + b0 * i_prev),
                          z3 + Ts * (-beta3 * eo))
            i = Kp * (v1 - z1) + Kd * (v2 - z2) - z3 / b0
            i_prev = i
        sol = solve_ivp(rhs, (tk, tk + Ts), x, method="RK45", rtol=rtol, atol=atol, args=(i, q))
        x = sol.y[:, -1]
        err += abs(A * math.sin(2 * math.pi * f * (k + 1) * Ts) - x[0])
    return 1e3 * err / N
