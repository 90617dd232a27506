"""Shared independent reference for the tests: SPEC section 1 written out in plain
Python/numpy and a sampled closed loop driven by scipy's solve_ivp.

Nothing here imports ehss_sym: the numbers below are typed from SPEC.md (Table I,
Table II) and the equations from SPEC sections 1 and 3, so the tests can compare
the package against a second implementation.
"""
from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.integrate import solve_ivp

# Table I (SI), typed from SPEC.md section 1.
TABLE1 = dict(m=7.0, A1=1.77e-4, A2=1.57e-4, V0=1.15e-4, beta=2e7, Ct=8e-12,
              kq=2.87e-4, kc=1.38e-4, Ps=2e6, Pr=0.5e5)
# Table II, typed from SPEC.md section 3.
TABLE2 = dict(b0=1.0, k1=1e6, k2=2000.0, beta1=300.0, beta2=3e4, beta3=1e6, Kp=2500.0, Kd=100.0)
TS = 1e-3
AMP = math.pi / 4
# Per-component absolute tolerances for (y [m], v [m/s], P1 [Pa], P2 [Pa]) with rtol 1e-11:
# |y| ~ 0.5 m, |v| ~ 5 m/s, P ~ 1e6 Pa, so rtol dominates everywhere except near zero.
ATOL = (1e-14, 1e-13, 1e-6, 1e-6)


def ref_rhs(t, x, i, P=TABLE1, fb_amp=0.01):
    """SPEC section 1 with R1 (Eq. 11), R2, R3, R4, R5, written independently."""
    y, v, P1, P2 = x
    A1, A2, V0, beta, Ct = P["A1"], P["A2"], P["V0"], P["beta"], P["Ct"]
    Ps, Pr, kqkc = P["Ps"], P["Pr"], P["kq"] * P["kc"]
    V1, V2 = V0 + A1 * y, V0 - A1 * y                      # R2
    if i >= 0:                                             # s(0) = 1 (Eq. 7)
        r1, r2 = Ps - P1, P2 - Pr
    else:
        r1, r2 = P1 - Pr, Ps - P2                          # R1: Eq. 11
    Q1 = kqkc * math.sqrt(max(r1, 0.0)) * i               # R3
    Q2 = kqkc * math.sqrt(max(r2, 0.0)) * i
    PL = P1 - P2
    return [v,
            (P1 * A1 - P2 * A2) / P["m"] + fb_amp * math.sin(10 * math.pi * t),   # R4, R5
            beta / V1 * (-A1 * v - Ct * PL + Q1),
            beta / V2 * (A2 * v + Ct * PL - Q2)]


def r7_state(P=TABLE1):
    """R7: y = v = 0, P2 = (Ps + Pr)/2, P1 = P2*A2/A1."""
    P2 = 0.5 * (P["Ps"] + P["Pr"])
    return [0.0, 0.0, P2 * P["A2"] / P["A1"], P2]


def pd_law(Kp, Kd, Ts=TS):
    """R10 as a closure: e_{-1} = e_0."""
    state = {}

    def law(y, yd):
        e = yd - y
        e_prev = state.get("e", e)
        state["e"] = e
        return Kp * e + Kd * (e - e_prev) / Ts
    return law


def adrc_law(Ts=TS, **gains):
    """R11/R12 as a closure (forward Euler, TD, ESO with i_{k-1}, law with updated states)."""
    g = dict(TABLE2, **gains)
    s = dict(v1=0.0, v2=0.0, z1=0.0, z2=0.0, z3=0.0, i=0.0)

    def law(y, yd):
        v1 = s["v1"] + Ts * s["v2"]
        v2 = s["v2"] + Ts * (-g["k1"] * (s["v1"] - yd) - g["k2"] * s["v2"])
        e = s["z1"] - y
        z1 = s["z1"] + Ts * (s["z2"] - g["beta1"] * e)
        z2 = s["z2"] + Ts * (s["z3"] - g["beta2"] * e + g["b0"] * s["i"])
        z3 = s["z3"] + Ts * (-g["beta3"] * e)
        i = g["Kp"] * (v1 - z1) + g["Kd"] * (v2 - z2) - z3 / g["b0"]
        s.update(v1=v1, v2=v2, z1=z1, z2=z2, z3=z3, i=i)
        return i
    return law


def ref_sampled_loop(law, n, Ts=TS, amp=AMP, P=TABLE1, fb_amp=0.01, method="DOP853", rtol=1e-11, atol=ATOL,
                     stroke_event=False, event_fraction=1 - 1e-6):
    """R9 sampled loop: controller at t_k = k*Ts reads y(t_k), current held over [t_k, t_k+1),
    solve_ivp restarted every sample. Returns (X[(n+1) x 4] or shorter, i[n], t_cross or None).

    With ``stroke_event`` the run stops when |y| reaches event_fraction*V0/A1 (the exact wall is a
    singularity of P' ~ 1/V, which some solvers cannot step onto; 1e-6 of the stroke is covered in
    < 1e-7 s at the speeds seen here).
    """
    x = np.array(r7_state(P), float)
    limit = event_fraction * P["V0"] / P["A1"]
    X, cur = [x.copy()], []

    def hit(t, x, i, P, fb_amp):
        return limit - abs(x[0])
    hit.terminal = True
    for k in range(n):
        tk = k * Ts
        i = law(x[0], amp * math.sin(2 * math.pi * tk))
        cur.append(i)
        sol = solve_ivp(ref_rhs, (tk, tk + Ts), x, method=method, rtol=rtol, atol=np.array(atol),
                        args=(i, P, fb_amp), events=hit if stroke_event else None)
        if stroke_event and sol.t_events[0].size:
            return np.array(X), np.array(cur), float(sol.t_events[0][0])
        assert sol.success, sol.message
        x = sol.y[:, -1]
        X.append(x.copy())
    return np.array(X), np.array(cur), None


@pytest.fixture(scope="session")
def ref():
    """The independent reference implementation (see module docstring)."""
    return SimpleNamespace(TABLE1=TABLE1, TABLE2=TABLE2, TS=TS, AMP=AMP, ATOL=ATOL, rhs=ref_rhs, r7_state=r7_state,
                           pd_law=pd_law, adrc_law=adrc_law, sampled_loop=ref_sampled_loop)
