"""PD (Eq. 13, R10) and ADRC (Eqs. 14, 16, 17, R11, R12) as named CasADi Functions.

Both modes of R9 share one signature per mode, chosen by controller name:

- ``sampled``:    ``step(c, y, yd, g, Ts) -> (c_next, i)``, one update per sample;
- ``continuous``: ``flow(c, x, yd, yd_dot, g) -> (cdot, i)``, controller states as ODEs.

``c`` is the controller state (names in ``CONTROLLER_STATES``), ``g`` the gain vector
ordered as ``ehss_sym.gains.GAIN_NAMES``, y the measured position [m], yd (yd_dot)
the reference (and its derivative), x the plant state, i the valve current.
"""
from __future__ import annotations

from functools import lru_cache

import casadi as ca

from .gains import GAIN_NAMES, check_controller

CONTROLLER_STATES: dict[tuple[str, str], tuple[str, ...]] = {
    ("pd", "sampled"): ("e_prev",),
    ("pd", "continuous"): (),
    ("adrc", "sampled"): ("v1", "v2", "z1", "z2", "z3", "i_prev"),
    ("adrc", "continuous"): ("v1", "v2", "z1", "z2", "z3"),
}
MODES: tuple[str, ...] = ("sampled", "continuous")


def check_mode(mode: str) -> str:
    from .errors import InputError

    if mode not in MODES:
        raise InputError(f"unknown mode {mode!r} (allowed: {', '.join(MODES)})")
    return mode


def _gains(controller: str, g) -> dict:
    return {name: g[k] for k, name in enumerate(GAIN_NAMES[controller])}


def adrc_law(v1, v2, z1, z2, z3, q):
    """R12: Eq. 17 as printed, i = u0 - z3/b0 with u0 = Kp*(v1 - z1) + Kd*(v2 - z2)."""
    return q["Kp"] * (v1 - z1) + q["Kd"] * (v2 - z2) - z3 / q["b0"]


def _pd_step(c, y, yd, g, Ts):
    """R10: e_k = yd - y, i_k = Kp*e_k + Kd*(e_k - e_{k-1})/Ts; the state keeps e_k."""
    q = _gains("pd", g)
    e = yd - y
    return e, q["Kp"] * e + q["Kd"] * (e - c[0]) / Ts


def _adrc_step(c, y, yd, g, Ts):
    """R11: TD, then ESO with i_{k-1}, then the law with the updated states (forward Euler)."""
    q = _gains("adrc", g)
    v1, v2, z1, z2, z3, i_prev = (c[k] for k in range(6))
    v1n = v1 + Ts * v2
    v2n = v2 + Ts * (-q["k1"] * (v1 - yd) - q["k2"] * v2)
    e = z1 - y
    z1n = z1 + Ts * (z2 - q["beta1"] * e)
    z2n = z2 + Ts * (z3 - q["beta2"] * e + q["b0"] * i_prev)
    z3n = z3 + Ts * (-q["beta3"] * e)
    i = adrc_law(v1n, v2n, z1n, z2n, z3n, q)
    return ca.vertcat(v1n, v2n, z1n, z2n, z3n, i), i


def _pd_flow(c, x, yd, yd_dot, g):
    """R9 continuous PD: i = Kp*e + Kd*de/dt with de/dt = yd' - v; no controller state."""
    q = _gains("pd", g)
    return ca.SX(0, 1), q["Kp"] * (yd - x[0]) + q["Kd"] * (yd_dot - x[1])


def _adrc_flow(c, x, yd, yd_dot, g):
    """R9 continuous ADRC: Eqs. 14 and 16 as ODEs, current from Eq. 17 at the same instant."""
    q = _gains("adrc", g)
    v1, v2, z1, z2, z3 = (c[k] for k in range(5))
    i = adrc_law(v1, v2, z1, z2, z3, q)
    e = z1 - x[0]
    cdot = ca.vertcat(
        v2,
        -q["k1"] * (v1 - yd) - q["k2"] * v2,
        z2 - q["beta1"] * e,
        z3 - q["beta2"] * e + q["b0"] * i,
        -q["beta3"] * e,
    )
    return cdot, i


@lru_cache(maxsize=None)
def controller_step(controller: str) -> ca.Function:
    """Named Function ``<controller>_step(c, y, yd, g, Ts) -> (c_next, i)`` (sampled mode)."""
    check_controller(controller)
    c = ca.SX.sym("c", len(CONTROLLER_STATES[(controller, "sampled")]))
    y, yd, Ts = ca.SX.sym("y"), ca.SX.sym("yd"), ca.SX.sym("Ts")
    g = ca.SX.sym("g", len(GAIN_NAMES[controller]))
    body = {"pd": _pd_step, "adrc": _adrc_step}[controller]
    c_next, i = body(c, y, yd, g, Ts)
    f = ca.Function(f"{controller}_step", [c, y, yd, g, Ts], [c_next, i],
                    ["c", "y", "yd", "g", "Ts"], ["c_next", "i"])
    assert not f.has_free()
    return f


@lru_cache(maxsize=None)
def controller_flow(controller: str) -> ca.Function:
    """Named Function ``<controller>_flow(c, x, yd, yd_dot, g) -> (cdot, i)`` (continuous mode)."""
    check_controller(controller)
    c = ca.SX.sym("c", len(CONTROLLER_STATES[(controller, "continuous")]))
    x = ca.SX.sym("x", 4)
    yd, yd_dot = ca.SX.sym("yd"), ca.SX.sym("yd_dot")
    g = ca.SX.sym("g", len(GAIN_NAMES[controller]))
    body = {"pd": _pd_flow, "adrc": _adrc_flow}[controller]
    cdot, i = body(c, x, yd, yd_dot, g)
    f = ca.Function(f"{controller}_flow", [c, x, yd, yd_dot, g], [cdot, i],
                    ["c", "x", "yd", "yd_dot", "g"], ["cdot", "i"])
    assert not f.has_free()
    return f


def initial_controller_state(controller: str, mode: str, y0: float, yd0: float) -> list[float]:
    """Initial controller state: PD e_{-1} = e_0 (R10); ADRC v1 = yd(0), z1 = y(0), rest 0 (R11)."""
    if controller == "pd":
        return [yd0 - y0] if mode == "sampled" else []
    base = [yd0, 0.0, y0, 0.0, 0.0]
    return base + [0.0] if mode == "sampled" else base
