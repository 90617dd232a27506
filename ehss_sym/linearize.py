"""Linearisation of the sampled closed loop: Jacobians, equilibria, spectral radius.

The spectral radius of d X_{k+1} / d X_k tells whether the loop is locally stable (< 1)
around a point. At the initial operating point (R7 force balance, zero error, i = 0) the valve
term is taken on the i >= 0 side (s(0) = 1, R3): the model is not differentiable at i = 0.
"""
from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from .closedloop import LoopConfig, loop_sample


@lru_cache(maxsize=None)
def sample_jacobian_function(cfg: LoopConfig) -> ca.Function:
    """``sample_jacobian(X, tk, g, p) -> J``: d X_{k+1} / d X_k of ``loop_sample``."""
    sample = loop_sample(cfg)
    X, tk = ca.MX.sym("X", sample.size1_in(0)), ca.MX.sym("tk")
    g, p = ca.MX.sym("g", sample.size1_in(2)), ca.MX.sym("p", sample.size1_in(3))
    f = ca.Function("sample_jacobian", [X, tk, g, p], [ca.jacobian(sample(X, tk, g, p)[0], X)],
                    ["X", "tk", "g", "p"], ["J"])
    assert not f.has_free()
    return f


def sample_jacobian(cfg: LoopConfig, X0, g, p, t0: float = 0.0) -> np.ndarray:
    """d X_{k+1} / d X_k of ``loop_sample`` at (X0, t0) for gains g and parameters p."""
    return np.array(sample_jacobian_function(cfg)(X0, t0, g, p))


def spectral_radius(cfg: LoopConfig, X0, g, p) -> float:
    """max |eig| of the sampled loop's Jacobian at X0, t = 0 (sampled mode).

    For the ``reduced`` plant (Eq. 15) the pressures are constant states (eigenvalue 1 by
    construction) and are left out.
    """
    if cfg.mode != "sampled":
        raise ValueError("the spectral radius is defined for the sampled loop")
    J = sample_jacobian(cfg, X0, g, p)
    if cfg.plant == "reduced":
        keep = [k for k in range(J.shape[0]) if k not in (2, 3)]
        J = J[np.ix_(keep, keep)]
    return float(np.max(np.abs(np.linalg.eigvals(J))))


def loop_spectral_radius(scenario, controller: str, gains, substeps: int | None = None) -> float:
    """Spectral radius of the sampled loop of ``scenario`` at its initial operating point (RK4).

    gains: None (the paper's), a dict, a gains dataclass or a vector, as ``simulate`` takes them.
    A reference other than the sine is switched off first, so the point stays the one above (zero
    error, i = 0) whatever y_d(0) is. The python-control view of the same loop (poles, margins) is
    ``ehss_sym.control_export``.
    """
    from dataclasses import replace

    from .gains import gains_vector
    from .plant import parameter_vector
    from .reference import SINE
    from .simulation import initial_loop_state, loop_config, resolve_gains

    if scenario.reference.kind != "sine":
        scenario = replace(scenario, reference=SINE, yd_amplitude=0.0)

    cfg = loop_config(scenario, controller, "sampled", "rk", *(() if substeps is None else (substeps,)))
    g = gains_vector(resolve_gains(controller, gains))
    return spectral_radius(cfg, initial_loop_state(scenario, cfg), list(g), parameter_vector(scenario))


@lru_cache(maxsize=None)
def sample_equilibrium_solver(cfg: LoopConfig) -> ca.Function:
    """``sample_equilibrium(X_guess, g, p) -> X``: Newton on X = loop_sample(X, 0, g, p)."""
    sample = loop_sample(cfg)
    X = ca.MX.sym("X", sample.size1_in(0))
    g, p = ca.MX.sym("g", sample.size1_in(2)), ca.MX.sym("p", sample.size1_in(3))
    residual = ca.Function("sample_residual", [X, g, p], [sample(X, 0.0, g, p)[0] - X])
    return ca.rootfinder("sample_equilibrium", "newton", residual, {"abstol": 1e-10, "max_iter": 100})


def sample_equilibrium(cfg: LoopConfig, X_guess, g, p) -> np.ndarray:
    """A fixed point X = loop_sample(X, 0, g, p) by Newton's method (time-invariant p only:
    zero reference and disturbance amplitudes)."""
    X = sample_equilibrium_solver(cfg)(np.asarray(X_guess, float), g, p)
    return np.array(X).ravel()
