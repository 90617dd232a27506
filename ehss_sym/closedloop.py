"""The closed loop over the horizon as one CasADi Function of (X0, g, p).

Loop state X = (y, v, P1, P2, controller states...). One sample k (R9):

- ``sampled``: the controller reads y(t_k), updates once (``controller_step``) and its
  current i_k is held while the plant integrator advances over [t_k, t_k + Ts];
- ``continuous``: plant and controller are one ODE (``loop_ode``) advanced over the sample.

``closed_loop(...)`` composes the sample over N samples with ``mapaccum`` and returns
``closed_loop(X0, g, p) -> (X, i)``: X[:, k] is the loop state at t_{k+1} (k = 0..N-1)
and i[k] the current at t_k. Gains g and parameters p stay symbolic inputs.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from .errors import InputError
from .controllers import CONTROLLER_STATES, check_mode, controller_flow, controller_step
from .gains import GAIN_NAMES, check_controller
from .integrators import DEFAULT_ATOL, DEFAULT_RTOL, DEFAULT_SUBSTEPS, check_integrator, make_step
from .plant import P_NAMES, STATE_NAMES, plant_ode, reference


@dataclass(frozen=True)
class LoopConfig:
    """Everything that fixes the structure of a closed-loop Function (hashable cache key)."""

    controller: str
    """``pd`` or ``adrc``."""
    mode: str = "sampled"
    """``sampled`` or ``continuous`` (R9)."""
    integrator: str = "rk"
    """``rk`` or ``cvodes``."""
    Ts: float = 1e-3
    """Sampling period [s]."""
    n_samples: int = 5000
    """Horizon N in samples."""
    substeps: int = DEFAULT_SUBSTEPS
    """RK4 steps per sample (``rk`` only)."""
    rtol: float = DEFAULT_RTOL
    """CVODES relative tolerance (``cvodes`` only)."""
    atol: float = DEFAULT_ATOL
    """CVODES absolute tolerance (``cvodes`` only)."""
    plant: str = "full"
    """``full`` (SPEC section 1) or ``reduced`` (Eq. 15; explanatory scenario only)."""
    reference: object = None
    """None or the sine: y_d of Eq. 12 read from p; else a reference spec of ``ehss_sym.reference``
    baked into the loop (``loop_config`` copies the scenario's)."""

    def __post_init__(self) -> None:
        check_controller(self.controller)
        check_mode(self.mode)
        check_integrator(self.integrator)
        if isinstance(self.substeps, bool) or not isinstance(self.substeps, int) or self.substeps < 1:
            raise InputError(f"substeps must be an integer >= 1, got {self.substeps!r}")
        for name in ("rtol", "atol"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                    or value <= 0:
                raise InputError(f"{name} must be a finite number > 0, got {value!r}")
        if not (self.Ts > 0 and math.isfinite(self.Ts)) or self.n_samples < 1:
            raise InputError(f"need Ts > 0 and at least one sample, got Ts={self.Ts!r}, N={self.n_samples!r}")

    @property
    def state_names(self) -> tuple[str, ...]:
        return STATE_NAMES + CONTROLLER_STATES[(self.controller, self.mode)]


@lru_cache(maxsize=None)
def loop_ode(controller: str, plant: str = "full", ref=None) -> ca.Function:
    """Continuous mode: ``loop_ode(X, g, t, p) -> Xdot`` of plant plus controller (R9)."""
    flow, ode = controller_flow(controller), plant_ode(plant)
    nc = len(CONTROLLER_STATES[(controller, "continuous")])
    X, g = ca.SX.sym("X", 4 + nc), ca.SX.sym("g", len(GAIN_NAMES[controller]))
    t, p = ca.SX.sym("t"), ca.SX.sym("p", len(P_NAMES))
    yd, yd_dot = reference(t, p, ref)
    cdot, i = flow(X[4:], X[:4], yd, yd_dot, g)
    f = ca.Function("loop_ode", [X, g, t, p], [ca.vertcat(ode(X[:4], i, t, p), cdot)],
                    ["x", "u", "t", "p"], ["xdot"])
    assert not f.has_free()
    return f


@lru_cache(maxsize=None)
def loop_sample(cfg: LoopConfig) -> ca.Function:
    """One sample ``loop_sample(X, tk, g, p) -> (X_next, i)`` of the loop (see module docstring)."""
    nx = len(cfg.state_names)
    ng = len(GAIN_NAMES[cfg.controller])
    X, tk = ca.MX.sym("X", nx), ca.MX.sym("tk")
    g, p = ca.MX.sym("g", ng), ca.MX.sym("p", len(P_NAMES))
    if cfg.mode == "sampled":
        step = make_step(plant_ode(cfg.plant), cfg.integrator, cfg.Ts, cfg.substeps, cfg.rtol, cfg.atol, "plant_step")
        yd, _ = reference(tk, p, cfg.reference)
        c_next, i = controller_step(cfg.controller)(X[4:], X[0], yd, g, cfg.Ts)
        x_next = step(X[:4], i, tk, p)
        X_next = ca.vertcat(x_next, c_next)
    else:
        step = make_step(loop_ode(cfg.controller, cfg.plant, cfg.reference), cfg.integrator, cfg.Ts, cfg.substeps,
                         cfg.rtol, cfg.atol, "loop_step")
        yd, yd_dot = reference(tk, p, cfg.reference)
        _, i = controller_flow(cfg.controller)(X[4:], X[:4], yd, yd_dot, g)
        X_next = step(X, g, tk, p)
    f = ca.Function("loop_sample", [X, tk, g, p], [X_next, i], ["X", "tk", "g", "p"], ["X_next", "i"])
    assert not f.has_free()
    return f


def sample_times(cfg: LoopConfig) -> np.ndarray:
    """t_k = k*Ts for k = 0..N (N + 1 points) [s]."""
    return np.arange(cfg.n_samples + 1) * cfg.Ts


@lru_cache(maxsize=None)
def closed_loop(cfg: LoopConfig) -> ca.Function:
    """``closed_loop(X0, g, p) -> (X[nx x N], i[1 x N])`` over the horizon (``mapaccum``)."""
    sample = loop_sample(cfg)
    all_samples = sample.mapaccum("all_samples", cfg.n_samples)
    nx = sample.size1_in(0)
    X0 = ca.MX.sym("X0", nx)
    g, p = ca.MX.sym("g", sample.size1_in(2)), ca.MX.sym("p", sample.size1_in(3))
    tk = ca.DM(sample_times(cfg)[:-1]).T
    out = all_samples(X=X0, tk=tk, g=g, p=p)
    f = ca.Function("closed_loop", [X0, g, p], [out["X_next"], out["i"]], ["X0", "g", "p"], ["X", "i"])
    assert not f.has_free()
    return f
