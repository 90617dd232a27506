"""Table II under the microscope: its structure, stability, b0 against the plant, a b0 scan.

Every function returns plain numbers (dicts) for ``tuning.verify``'s report.
"""
from __future__ import annotations

from dataclasses import replace

import casadi as ca
import numpy as np

from ehss_sym.gains import ADRCGains, gains_vector
from ehss_sym.linearize import loop_spectral_radius
from ehss_sym.plant import parameter_vector, plant_ode
from ehss_sym.scenario import Scenario
from ehss_sym.simulation import simulate

from .bandwidth import bandwidths_of


def plant_input_gains(scenario: Scenario) -> dict[str, float]:
    """How strongly the current acts on the plant at the R7 initial state (i -> 0+, s(0) = 1).

    The plant has relative degree 3 from i to y, so Eq. 15's b0 (i -> acceleration) has no
    exact counterpart. Reported: the high-frequency gain b3 = C A^2 B of y''' [m/(s^3 A)], the
    static velocity gain Kv = v/i [m/(s A)] of the (v, P1, P2) subsystem, and the largest
    |acceleration / i| over frequency [m/(s^2 A)] with the frequency where it occurs.
    """
    x0 = ca.DM(list(scenario.initial_state()))
    x, i = ca.SX.sym("x", 4), ca.SX.sym("i")
    f = plant_ode(scenario.plant)(x, i, 0.0, parameter_vector(scenario))
    jac = ca.Function("plant_linearisation", [x, i], [ca.jacobian(f, x), ca.jacobian(f, i)])
    A, B = (np.array(m) for m in jac(x0, 0.0))
    b3 = float((A @ A @ B)[0, 0])
    Ar, Br = A[1:, 1:], B[1:, :]
    Kv = float(-(np.linalg.solve(Ar, Br))[0, 0])
    w = np.logspace(-1, 4, 4000)
    acc = np.array([abs(wk * (np.linalg.solve(1j * wk * np.eye(3) - Ar, Br))[0, 0]) for wk in w])
    k = int(np.argmax(acc))
    return {"b3_m_per_s3_A": b3, "Kv_m_per_s_A": Kv, "max_accel_gain_m_per_s2_A": float(acc[k]),
            "max_accel_gain_at_rad_s": float(w[k])}


def table2_runs(scenario: Scenario) -> dict:
    """Table II in both modes (CVODES): status, stop time, MAE, lag; and the sampled loop's
    spectral radius at the initial operating point."""
    g = ADRCGains()
    out = {"gains": gains_vector(g), "bandwidths": bandwidths_of(g)}
    for mode in ("sampled", "continuous"):
        r = simulate(scenario, "adrc", g, mode)
        out[mode] = {"status": r.status, "stop_time_s": r.domain.stop_time_s, "mae_mm": r.metrics.mae_mm,
                     "lag_ms": r.metrics.lag_ms,
                     "event": None if r.domain.event is None else r.domain.event.message}
    out["spectral_radius"] = loop_spectral_radius(scenario, "adrc", g)
    return out


def b0_scan(scenario: Scenario, b0_values) -> list[dict]:
    """Table II's other gains with each b0: spectral radius (sampled, initial point) and the
    nonlinear run's status (CVODES, sampled)."""
    rows = []
    for b0 in b0_values:
        g = replace(ADRCGains(), b0=float(b0))
        r = simulate(scenario, "adrc", g)
        rows.append({"b0": float(b0), "spectral_radius": loop_spectral_radius(scenario, "adrc", g),
                     "status": r.status, "stop_time_s": r.domain.stop_time_s, "mae_mm": r.metrics.mae_mm})
    return rows
