"""Ziegler-Nichols for the PD loop: ultimate gain Ku and period Tu of P-only control.

P-only control (PD with Kd = 0) of the sampled loop, regulating y_d = 0 without disturbance.
Its equilibrium is not R7's initial state: the leakage Ct*PL must be fed by the valve, so the
loop settles at i_eq < 0 with y_eq = -i_eq/Kp and P1 + P2 = Ps + Pr. Ku is the Kp at which the
oscillatory eigenvalue pair of the sampled loop linearised there reaches the unit circle
(bisection), Tu = 2*pi*Ts/|arg(lambda)|; a nonlinear run started near the equilibrium
confirms it (``oscillation_growth``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ehss_sym.linearize import sample_equilibrium, sample_jacobian
from ehss_sym.plant import parameter_vector
from ehss_sym.scenario import Scenario
from ehss_sym.simulation import initial_loop_state, loop_config, simulate


@dataclass(frozen=True)
class UltimateGain:
    """Result of the ultimate-gain search."""

    Ku: float
    """Ultimate proportional gain [A/m]."""
    Tu: float
    """Ultimate period [s]."""
    y_eq: float
    """Equilibrium position of the P loop at Ku [m]."""
    equilibrium: tuple[float, ...]
    """Loop state (y, v, P1, P2, e_prev) at the equilibrium for Ku."""


def regulation_scenario(scenario: Scenario) -> Scenario:
    """``scenario`` with y_d = 0 and no disturbance (the Z-N experiment)."""
    return replace(scenario, name=f"{scenario.name}-regulation", yd_amplitude=0.0, fb_amplitude=0.0)


def _oscillatory_pair(scenario: Scenario, Kp: float):
    sc = regulation_scenario(scenario)
    cfg = loop_config(sc, "pd")
    p = parameter_vector(sc)
    guess = np.array(initial_loop_state(sc, cfg), float)
    guess[0] = 0.02 / Kp  # the leakage-feeding current is ~ -0.02 A on Table I
    guess[4] = -guess[0]
    X_eq = sample_equilibrium(cfg, guess, [Kp, 0.0], p)
    ev = np.linalg.eigvals(sample_jacobian(cfg, X_eq, [Kp, 0.0], p))
    k = int(np.argmax(np.abs(np.angle(ev))))
    return float(abs(ev[k])), float(abs(np.angle(ev[k]))), X_eq


def ultimate_gain(scenario: Scenario, lo: float = 1.0, hi: float = 100.0, rtol: float = 1e-9) -> UltimateGain:
    """Ku by bisection on |lambda| = 1 of the oscillatory pair between ``lo`` and ``hi`` [A/m]."""
    if _oscillatory_pair(scenario, lo)[0] >= 1 or _oscillatory_pair(scenario, hi)[0] <= 1:
        raise ValueError(f"no stability margin crossing between Kp = {lo} and {hi}")
    while hi - lo > rtol * hi:
        mid = math.sqrt(lo * hi)
        if _oscillatory_pair(scenario, mid)[0] < 1:
            lo = mid
        else:
            hi = mid
    Ku = 0.5 * (lo + hi)
    _, angle, X_eq = _oscillatory_pair(scenario, Ku)
    return UltimateGain(Ku, 2 * math.pi * scenario.Ts / angle, float(X_eq[0]), tuple(float(v) for v in X_eq))


def zn_pd_gains(Ku: float, Tu: float) -> dict[str, float]:
    """Classic Ziegler-Nichols PD: Kp = 0.8 Ku, Td = Tu/8, Kd = Kp*Td."""
    Kp = 0.8 * Ku
    return {"Kp": Kp, "Kd": Kp * Tu / 8}


def oscillation_growth(scenario: Scenario, Kp: float, ug: UltimateGain, horizon: float = 5.0,
                       offset: float = 1e-4) -> float:
    """Nonlinear P-only run from the Ku equilibrium plus ``offset`` [m] in y: the ratio of the
    velocity amplitude in the last second to that in the second second (> 1: growing)."""
    sc = regulation_scenario(scenario)
    y, v, P1, P2, _ = ug.equilibrium
    sc = replace(sc, y0=y + offset, v0=0.0, P1_0=P1, P2_0=P2, horizon=horizon)
    r = simulate(sc, "pd", {"Kp": Kp, "Kd": 0.0}, integrator="rk")
    n = sc.fs
    first = np.max(np.abs(r.v[int(n):int(2 * n)]))
    last = np.max(np.abs(r.v[-int(n):]))
    return float(last / first)
