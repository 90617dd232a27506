"""Plant integrators over one sample, all with one signature, chosen by a string.

``plant_step(method, Ts, ...)`` returns a Function ``(x0, u, t0, p) -> (xf)`` that advances
``xdot = rhs(x, u, t, p)`` from t0 to t0 + Ts with u held constant:

- ``rk``:     fixed-step classical RK4 with ``substeps`` steps per sample (SX, cheap, exact AD);
- ``cvodes``: SUNDIALS CVODES through ``casadi.integrator`` (BDF, Newton) at ``rtol``/``atol``.

The fast-path kernels can also choose the RK4 substeps of each sample by step doubling
(``ehss_sym.adaptive``, ``KernelSpec.substep_tol``): near Ps, Pr or an emptying chamber a fixed
count is either too coarse or wasted on the other samples (``results/benchmarks.md``).
"""
from __future__ import annotations

import casadi as ca

INTEGRATORS: tuple[str, ...] = ("rk", "cvodes")
DEFAULT_INTEGRATOR = "rk"
"""Integrator of the tuning runs (fast; every tuned result is checked with CVODES)."""
SIMULATE_INTEGRATOR = "cvodes"
"""Integrator of single simulations: near Ps or Pr the valve term sqrt(Ps - P1) has an unbounded
derivative and RK4 at 4 substeps errs by mm (Table II ADRC: 7.5 mm at 0.15 s); CVODES does not."""
DEFAULT_SUBSTEPS = 4
"""RK4 steps per 1 ms sample by default (checked against CVODES in the tests)."""
DEFAULT_RTOL = 1e-10
"""CVODES relative tolerance. Runs that ride the pressure bounds (where the clipped sqrt has an
unbounded slope) need it: long-stroke Table II gives MAE 130.51 mm at (rtol, atol) = (1e-8, 1e-10),
129.4389 mm at (1e-10, 1e-10) and 129.4389 mm at (1e-12, 1e-12)."""
DEFAULT_ATOL = 1e-10


def check_integrator(method: str) -> str:
    from .errors import InputError

    if method not in INTEGRATORS:
        raise InputError(f"unknown integrator {method!r} (allowed: {', '.join(INTEGRATORS)})")
    return method


def cvodes_options(rtol: float, atol: float) -> dict:
    """Options of every CVODES integrator in the project (quiet, sensitivities error-controlled)."""
    return {
        "reltol": rtol,
        "abstol": atol,
        "max_num_steps": 100000,
        "fsens_err_con": True,
        "quad_err_con": True,
        "disable_internal_warnings": True,
        "show_eval_warnings": False,
    }


def rk4_step(rhs: ca.Function, Ts: float, substeps: int, name: str) -> ca.Function:
    """``name(x0, u, t0, p) -> xf``: ``substeps`` RK4 steps of ``rhs(x, u, t, p)`` over Ts."""
    nx, nu, npar = rhs.size1_in(0), rhs.size1_in(1), rhs.size1_in(3)
    x0, u, t0, p = ca.SX.sym("x0", nx), ca.SX.sym("u", nu), ca.SX.sym("t0"), ca.SX.sym("p", npar)
    h = Ts / substeps
    x, t = x0, t0
    for _ in range(substeps):
        k1 = rhs(x, u, t, p)
        k2 = rhs(x + h / 2 * k1, u, t + h / 2, p)
        k3 = rhs(x + h / 2 * k2, u, t + h / 2, p)
        k4 = rhs(x + h * k3, u, t + h, p)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        t = t + h
    f = ca.Function(name, [x0, u, t0, p], [x], ["x0", "u", "t0", "p"], ["xf"])
    assert not f.has_free()
    return f


def cvodes_step(rhs: ca.Function, Ts: float, rtol: float, atol: float, name: str) -> ca.Function:
    """``name(x0, u, t0, p) -> xf``: CVODES over [t0, t0 + Ts] with u and p as parameters."""
    nx, nu, npar = rhs.size1_in(0), rhs.size1_in(1), rhs.size1_in(3)
    x, tau = ca.SX.sym("x", nx), ca.SX.sym("tau")
    u, t0, p = ca.SX.sym("u", nu), ca.SX.sym("t0"), ca.SX.sym("p", npar)
    dae = {"x": x, "p": ca.vertcat(u, t0, p), "t": tau, "ode": rhs(x, u, t0 + tau, p)}
    intg = ca.integrator(f"{name}_cvodes", "cvodes", dae, 0.0, Ts, cvodes_options(rtol, atol))
    X0, U, T0, P = ca.MX.sym("x0", nx), ca.MX.sym("u", nu), ca.MX.sym("t0"), ca.MX.sym("p", npar)
    xf = intg(x0=X0, p=ca.vertcat(U, T0, P))["xf"]
    f = ca.Function(name, [X0, U, T0, P], [xf], ["x0", "u", "t0", "p"], ["xf"])
    assert not f.has_free()
    return f


def make_step(rhs: ca.Function, method: str, Ts: float, substeps: int = DEFAULT_SUBSTEPS,
              rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL, name: str = "plant_step") -> ca.Function:
    """The integrator ``method`` over one sample for ``rhs``; see the module docstring."""
    check_integrator(method)
    if method == "rk":
        return rk4_step(rhs, Ts, substeps, name)
    return cvodes_step(rhs, Ts, rtol, atol, name)
