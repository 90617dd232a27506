"""The tuning objective and constraints as CasADi Functions of the scaled free gains.

Decision variables theta are log-gains over the paper's values,
``gain = nominal * exp(theta)``, so theta = 0 is the paper's gain set and every gain stays
positive. From the closed loop of ``ehss_sym.closedloop`` (differentiated by CasADi AD,
never by finite differences):

- objective: the smooth MAE surrogate (1/N) sum_k sqrt(e_k^2 + eps^2) [mm], eps = ``EPS_M``;
  the reported MAE is always the exact one, recomputed by plain simulation;
- constraints ``c(theta) <= 0``: the extremes of P1 and P2 over the horizon within [Pr, Ps]
  (normalised by Ps - Pr; dropped with ``allow_pressure_excursions``) and |y| below the
  stroke V0/A1 (normalised by it), i.e. the validity domain of SPEC section 2.

With the ``rk`` integrator all of it comes from one fast-path kernel (``ehss_sym.fastpath``):
one pass over the horizon carrying the loop state, its sensitivities to the free gains and the
running sums and extremes, compiled to C and cached on disk.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import casadi as ca
import numpy as np

from ehss_sym.closedloop import LoopConfig, closed_loop, sample_times
from ehss_sym.fastpath import CONSTRAINT_NAMES, EPS_M as FAST_EPS_M, KernelSpec, kernel
from ehss_sym.gains import GAIN_NAMES, gains_vector
from ehss_sym.plant import parameter_vector
from ehss_sym.reference import reference_values
from ehss_sym.scenario import Scenario
from ehss_sym.simulation import initial_loop_state

EPS_M = FAST_EPS_M
"""Smoothing of |e| [m]: sqrt(e^2 + eps^2) - |e| <= eps = 0.1 mm per sample, small against MAEs of tens of mm
(defined once, in ``ehss_sym.fastpath``, whose kernel computes the surrogate)."""

# No CasADi JIT for the ``cvodes`` objective: its Function embeds a CVODES integrator node, which
# CasADi cannot code-generate ("Code generation not supported for CvodesInterface"), so
# ``jit=True`` made every ``--integrator cvodes`` run fail wherever gcc exists. The work is inside
# CVODES anyway; the ``rk`` fast path is the compiled one.


PRESSURE_CONSTRAINTS = ("P1_max", "P1_min", "P2_max", "P2_min")
STROKE_CONSTRAINTS = ("y_max", "y_min")


@dataclass(frozen=True)
class TuningProblem:
    """Objective and constraints of one tuning run (the gains not in ``free`` stay at ``fixed``)."""

    scenario: Scenario
    cfg: LoopConfig
    free: tuple[str, ...]
    """Names of the tuned gains, in the controller's gain order."""
    nominal: tuple[float, ...]
    """Gains at theta = 0 (every gain of the controller, in its order)."""
    allow_pressure_excursions: bool = False
    compiled: bool = True
    """Compile the objective and its derivatives to C when a compiler exists (cached on disk, see
    ``ehss_sym.fastpath``; the VM otherwise)."""

    def __post_init__(self) -> None:
        sc, cfg = self.scenario, self.cfg
        if cfg.n_samples != sc.n_samples or abs(cfg.Ts - sc.Ts) > 1e-15 or cfg.plant != sc.plant:
            raise ValueError(f"cfg (N={cfg.n_samples}, Ts={cfg.Ts}, plant={cfg.plant}) does not match the scenario "
                             f"(N={sc.n_samples}, Ts={sc.Ts}, plant={sc.plant}); build it with loop_config(scenario, ...)")
        unknown = [n for n in self.free if n not in self.names]
        if unknown or len(self.nominal) != len(self.names):
            raise ValueError(f"free gains {unknown} unknown or nominal of length {len(self.nominal)} "
                             f"(allowed names: {', '.join(self.names)})")

    @property
    def names(self) -> tuple[str, ...]:
        return GAIN_NAMES[self.cfg.controller]

    @property
    def constraint_names(self) -> tuple[str, ...]:
        return STROKE_CONSTRAINTS + (() if self.allow_pressure_excursions else PRESSURE_CONSTRAINTS)

    def gains_of(self, theta) -> list[float]:
        """All gains (controller order) for the scaled free gains theta."""
        g = list(self.nominal)
        for k, name in enumerate(self.free):
            j = self.names.index(name)
            g[j] = self.nominal[j] * float(np.exp(theta[k]))
        return g

    def theta_of(self, gains) -> np.ndarray:
        """Scaled free gains for a full gain vector or gains dataclass."""
        g = gains if isinstance(gains, (list, tuple, np.ndarray)) else gains_vector(gains)
        return np.array([np.log(g[self.names.index(n)] / self.nominal[self.names.index(n)]) for n in self.free])

    @property
    def fast(self) -> bool:
        """True when the fast path (``ehss_sym.fastpath``: one flat sample kernel with forward
        sensitivities, compiled C or the VM) serves this problem: every fixed-step ``rk`` loop."""
        return self.cfg.integrator == "rk"

    @cached_property
    def kernel_spec(self) -> KernelSpec:
        """The fast-path kernel: objective kind, sensitivities w.r.t. the free gains."""
        return KernelSpec(self.scenario, self.cfg, "objective", tuple(self.names.index(n) for n in self.free))

    def gains_expression(self, theta):
        """All gains (controller order) as an expression of theta: nominal * exp(theta) where free."""
        g_parts = []
        for j, name in enumerate(self.names):
            if name in self.free:
                g_parts.append(self.nominal[j] * ca.exp(theta[self.free.index(name)]))
            else:
                g_parts.append(ca.MX(self.nominal[j]))
        return ca.vertcat(*g_parts)

    @cached_property
    def functions(self) -> ca.Function:
        """``tuning_eval(theta) -> (J, c, dJ, dc)``: objective [mm], constraints and their derivatives.

        ``rk``: the fast-path kernel gives J, c and their derivatives in the gains (forward
        sensitivities carried through the fold, compiled and cached when ``compiled`` and a C
        compiler exists); the chain rule to theta (dg/dtheta = g) is applied here.
        ``cvodes``: CasADi AD through the ``closed_loop`` Function (CVODES sensitivities).
        """
        theta = ca.MX.sym("theta", len(self.free))
        g = self.gains_expression(theta)
        rows = [CONSTRAINT_NAMES.index(n) for n in self.constraint_names]
        if self.fast:
            out = kernel(self.kernel_spec, self.compiled)(g=g)
            g_free = ca.vertcat(*[g[self.names.index(n)] for n in self.free])
            dJ = out["dJ"].T * g_free
            dc = out["dc"][rows, :] * ca.repmat(g_free.T, len(rows), 1)
            f = ca.Function("tuning_eval", [theta], [out["J"], out["c"][rows], dJ, dc],
                            ["theta"], ["J", "c", "dJ", "dc"])
            assert not f.has_free()
            return f
        sc, cfg = self.scenario, self.cfg
        X0 = initial_loop_state(sc, cfg)
        X, _ = closed_loop(cfg)(X0, g, parameter_vector(sc))
        t = sample_times(cfg)[1:]
        yd = reference_values(sc, t)[0]
        e = ca.DM(yd).T - X[0, :]
        J = 1e3 * ca.sum2(ca.sqrt(e**2 + EPS_M**2)) / cfg.n_samples
        par = sc.params
        s, span = par.stroke, par.Ps - par.Pr
        cons = [(ca.mmax(X[0, :]) - s) / s, (-ca.mmin(X[0, :]) - s) / s,
                (ca.mmax(X[2, :]) - par.Ps) / span, (par.Pr - ca.mmin(X[2, :])) / span,
                (ca.mmax(X[3, :]) - par.Ps) / span, (par.Pr - ca.mmin(X[3, :])) / span]
        c = ca.vertcat(*[cons[k] for k in rows])
        f = ca.Function("tuning_eval", [theta], [J, c, ca.gradient(J, theta), ca.jacobian(c, theta)],
                        ["theta"], ["J", "c", "dJ", "dc"])
        assert not f.has_free()
        return f

    def evaluate(self, theta) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
        """(J, c, dJ, dc) as numpy; raises FloatingPointError when any is non-finite."""
        out = self.functions(theta=np.asarray(theta, float))
        J, c = float(out["J"]), np.array(out["c"]).ravel()
        dJ, dc = np.array(out["dJ"]).ravel(), np.array(out["dc"]).reshape(len(c), len(self.free))
        if not (np.isfinite(J) and np.all(np.isfinite(c)) and np.all(np.isfinite(dJ)) and np.all(np.isfinite(dc))):
            raise FloatingPointError("non-finite objective or constraint")
        return J, c, dJ, dc
