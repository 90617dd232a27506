"""Symbolic plant: the valve-cylinder-load ODE of SPEC section 1 (Eqs. 1-11).

``plant_ode`` is a named CasADi Function ``(x, i, t, p) -> (xdot)`` with
x = (y, v, P1, P2) [m, m/s, Pa, Pa], i the valve current, t the time [s] and p the
parameter vector ordered as ``P_NAMES`` (plant parameters of Table I, then the
reference and disturbance signal parameters). The rules R1-R7 each live in one
named place below.
"""
from __future__ import annotations

from functools import lru_cache

import casadi as ca

from .parameters import PLANT_PARAM_NAMES
from .scenario import Scenario

STATE_NAMES: tuple[str, ...] = ("y", "v", "P1", "P2")
SIGNAL_PARAM_NAMES: tuple[str, ...] = ("yd_amp", "yd_freq", "fb_amp", "fb_freq")
LOAD_PARAM_NAMES: tuple[str, ...] = ("load_accel", "load_time")
"""Load step (not in the paper): a constant force F applied from t_load on, as the acceleration F/m."""
P_NAMES: tuple[str, ...] = PLANT_PARAM_NAMES + ("reduced_b0",) + SIGNAL_PARAM_NAMES + LOAD_PARAM_NAMES
"""Order of the symbolic parameter vector p."""


def parameter_vector(scenario: Scenario) -> list[float]:
    """Numeric p for ``scenario``, ordered as ``P_NAMES``."""
    return ([float(getattr(scenario.params, n)) for n in PLANT_PARAM_NAMES] + [float(scenario.reduced_b0)]
            + scenario.signal_vector() + [scenario.load_force / scenario.params.m, float(scenario.load_time)])


def unpack(p) -> dict:
    """Name -> element of a symbolic or numeric parameter vector ordered as ``P_NAMES``."""
    return {name: p[k] for k, name in enumerate(P_NAMES)}


def reference(t, p, spec=None):
    """Reference y_d(t) and its time derivative [m, m/s] as expressions of t.

    ``spec`` None or the sine: y_d = A sin(2 pi f t) (Eq. 12) with A, f read from p (``yd_amp``,
    ``yd_freq``); any other reference spec of ``ehss_sym.reference`` is baked from its numbers
    (``ehss_sym.reference.reference_expression``).
    """
    if spec is None or spec.kind == "sine":
        q = unpack(p)
        omega = 2 * ca.pi * q["yd_freq"]
        return q["yd_amp"] * ca.sin(omega * t), q["yd_amp"] * omega * ca.cos(omega * t)
    from .reference import reference_expression

    return reference_expression(spec, t, p)


def disturbance(t, p):
    """R5: f_b(t) = a sin(2 pi f t), an acceleration [m/s^2] added to v' (Eq. 18).

    Plus the optional load step (not in the paper; zero by default): F/m for t >= t_load.
    """
    q = unpack(p)
    return q["fb_amp"] * ca.sin(2 * ca.pi * q["fb_freq"] * t) + ca.if_else(t >= q["load_time"], q["load_accel"], 0)


def valve_radicands(i, P1, P2, Ps, Pr):
    """R1, R3: (R1, R2) of Eq. 11 with s(0) = 1 and each radicand clipped at zero.

    The active radicand is selected before the square root (a literal
    ``s(i)*sqrt(Ps - P1)`` gives 0*NaN when the inactive radicand is negative), and
    the root of a clipped radicand is an explicit zero, so derivatives stay finite.
    R1: the rod side for i < 0 uses Eq. 11's ``sqrt(Ps - P2)``, not Eq. 5's typo.
    """
    opening = i >= 0  # s(i), with s(0) = 1 (Eq. 7)
    r1 = ca.if_else(opening, Ps - P1, P1 - Pr)
    r2 = ca.if_else(opening, P2 - Pr, Ps - P2)
    return safe_sqrt(r1), safe_sqrt(r2)


def safe_sqrt(r):
    """sqrt(max(r, 0)) whose derivative is 0, not NaN, where r <= 0 (R3)."""
    return ca.if_else(r > 0, ca.sqrt(ca.fmax(r, 0)), 0)


def chamber_volumes(y, V0, A1):
    """R2: V1 = V0 + A1*y, V2 = V0 - A1*y as printed in Eq. 4 [m^3]."""
    return V0 + A1 * y, V0 - A1 * y


def friction_force(v):
    """R4: F_f = 0, and no gravity term (Eq. 1)."""
    return 0 * v


def plant_rhs(x, i, t, p):
    """Right-hand side of SPEC section 1 as an expression (Eqs. 1, 2, 4, 10, 11).

    Outside the model's validity domain (a chamber volume <= 0) the state is frozen
    (xdot = 0): no metric ever uses such samples (R8), and the integrators stay finite
    so the stop can be located.
    """
    q = unpack(p)
    y, v, P1, P2 = x[0], x[1], x[2], x[3]
    V1, V2 = chamber_volumes(y, q["V0"], q["A1"])
    R1, R2 = valve_radicands(i, P1, P2, q["Ps"], q["Pr"])
    Q1 = q["kq"] * q["kc"] * R1 * i  # Eq. 10
    Q2 = q["kq"] * q["kc"] * R2 * i
    PL = P1 - P2
    ydot = v
    vdot = (P1 * q["A1"] - P2 * q["A2"] - friction_force(v)) / q["m"] + disturbance(t, p)
    P1dot = q["beta"] / V1 * (-q["A1"] * v - q["Ct"] * PL + Q1)
    P2dot = q["beta"] / V2 * (q["A2"] * v + q["Ct"] * PL - Q2)
    inside = ca.logic_and(V1 > 0, V2 > 0)
    return ca.if_else(inside, ca.vertcat(ydot, vdot, P1dot, P2dot), ca.DM.zeros(4))


def reduced_rhs(x, i, t, p):
    """The paper's reduced model Eq. 15 as a plant: y' = v, v' = b0*i + f_b(t); P1, P2 constant.

    Not the paper's plant: the ``reduced`` scenario uses it to show what Eq. 15 alone gives.
    """
    q = unpack(p)
    return ca.vertcat(x[1], q["reduced_b0"] * i + disturbance(t, p), 0 * x[2], 0 * x[3])


@lru_cache(maxsize=None)
def plant_ode(kind: str = "full") -> ca.Function:
    """Named Function ``plant_ode(x[4], i, t, p) -> xdot[4]`` (SX); kind ``full`` or ``reduced``."""
    x = ca.SX.sym("x", 4)
    i = ca.SX.sym("i")
    t = ca.SX.sym("t")
    p = ca.SX.sym("p", len(P_NAMES))
    rhs = {"full": plant_rhs, "reduced": reduced_rhs}[kind]
    f = ca.Function("plant_ode", [x, i, t, p], [rhs(x, i, t, p)], ["x", "i", "t", "p"], ["xdot"])
    assert not f.has_free()
    return f
