"""Linearisation of the sampled closed loop at the initial operating point.

The spectral radius of d X_{k+1} / d X_k at X_0, t = 0 tells whether the loop is locally
stable (< 1) around the point where every run starts (R7 force balance, zero error).
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from .closedloop import LoopConfig, loop_sample


def sample_jacobian(cfg: LoopConfig, X0, g, p, t0: float = 0.0) -> np.ndarray:
    """d X_{k+1} / d X_k of ``loop_sample`` at (X0, t0) for gains g and parameters p."""
    sample = loop_sample(cfg)
    X = ca.MX.sym("X", sample.size1_in(0))
    jac = ca.Function("sample_jacobian", [X], [ca.jacobian(sample(X, t0, g, p)[0], X)])
    return np.array(jac(X0))


def spectral_radius(cfg: LoopConfig, X0, g, p) -> float:
    """max |eig| of the sampled loop's Jacobian at the initial operating point (sampled mode)."""
    if cfg.mode != "sampled":
        raise ValueError("the spectral radius is defined for the sampled loop")
    return float(np.max(np.abs(np.linalg.eigvals(sample_jacobian(cfg, X0, g, p)))))
