"""The smooth design problem the local phase solves, over one plant or a set of plants.

For the gains at the unit-box point u (``tuning.space``) and each member plant m:

- J_m(u): the smooth MAE surrogate (1/N) sum_k sqrt(e_k^2 + eps^2) [mm] (``ehss_sym.fastpath``);
- c_m(u) <= 0: the design constraints on the path, each a Kreisselmeier-Steinhauser aggregate
  KS(q) = (1/rho) log sum_k exp(rho q_k) over the samples t_1..t_N of a normalised quantity q:
  y/s and -y/s (s = V0/A1), (P - Pr)/(Ps - Pr) and its negative for P1 and P2, and i, -i,
  against the margins of ``ehss_sym.margins.DesignMargins``. KS >= max_k q_k, so c_m <= 0 implies
  the hard path constraint at every sample; the over-estimate is at most log(N)/rho (the
  conservatism, measured on every solution and recorded as ``ks_gap``).

Nominal tuning has one member; robust tuning minimises t subject to J_m <= t and c_m <= 0 for the
active members (``tuning.local``). Derivatives are exact: forward sensitivities through the
discretised loop (the fast-path kernel), chained through g = exp(log lo + u log span).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from ehss_sym import lanes
from ehss_sym.batch import structure_groups
from ehss_sym.closedloop import LoopConfig
from ehss_sym.fastpath import PATH_STATES, KernelSpec, kernel, ks_quantities, path_kernel
from ehss_sym.gains import GAIN_NAMES
from ehss_sym.margins import DesignMargins
from ehss_sym.plant import parameter_vector
from ehss_sym.scenario import Scenario
from ehss_sym.simulation import member_config

from .space import SearchSpace

KS_RHO = 1e5
"""KS sharpness. The over-estimate KS - max is at most log(N)/rho = 8.5e-5 of the normalised range
(0.06 mm of stroke, 170 Pa) and measured 4.7e-6 at the tuned PD. Smaller values cost MAE: the
tuned loops' pressures approach Ps and Pr asymptotically (1.2e-4 of the range from the bound over
hundreds of samples), and at rho = 5000 the aggregate already counts that as a violation, which
pushed the PD optimum from 111.94 to 121 mm; at rho = 3e4 SLSQP hit its iteration limit, at 1e5
it converges (KKT 2e-9 in 84 iterations)."""
KEPT_OUTPUTS: tuple[str, ...] = ("J", "dJ", "ks", "dks", "qmax")
"""The objective kernel's outputs ``Values`` is made of (``_member_outputs``, ``DesignProblem.path_point``)."""
QUANTITIES: tuple[str, ...] = ("y_max", "y_min", "P1_max", "P1_min", "P2_max", "P2_min", "i_max", "i_min")
"""The 8 aggregated path quantities, in the kernel's order (``ks`` output)."""


def bounds_of(member: Scenario, margins: DesignMargins) -> np.ndarray:
    """Upper bound of each normalised quantity of ``QUANTITIES`` for ``member`` (inf: unconstrained)."""
    par = member.params
    s_lim = margins.stroke_limit(par) / par.stroke
    f = margins.pressure
    b = [s_lim, s_lim, 1 - f, -f, 1 - f, -f]
    lim = margins.current_limit
    b += [lim, lim] if lim is not None else [math.inf, math.inf]
    return np.array(b, float)


@dataclass(frozen=True)
class Values:
    """Per member: J [mm], dJ/du, c (normalised, <= 0 feasible), dc/du, hard maxima of the quantities.

    dJ and dc are None for values computed without derivatives (``member_values(..., derivatives=False)``)."""

    J: np.ndarray
    dJ: np.ndarray | None
    c: np.ndarray
    dc: np.ndarray | None
    qmax: np.ndarray
    ks: np.ndarray

    @property
    def finite(self) -> bool:
        return bool(all(np.all(np.isfinite(a)) for a in (self.J, self.dJ, self.c, self.dc) if a is not None))


@dataclass(frozen=True)
class DesignProblem:
    """Minimise the (worst-case) MAE surrogate over ``members`` inside the margins."""

    space: SearchSpace
    cfg: LoopConfig
    """Loop structure (controller, mode, rk substeps, N): the same for every member, each with its own plant
    kind and reference (``ehss_sym.simulation.member_config``)."""
    members: tuple[Scenario, ...]
    """Plants the constraints must hold for; members[0] is the nominal one."""
    margins: DesignMargins = field(default_factory=DesignMargins)
    ks_rho: float = KS_RHO
    compiled: bool = True
    executor: object = None
    """Evaluates the members in parallel when given (``ehss_sym.executor``); results do not depend on it."""
    sens_gains: tuple[str, ...] | None = None
    """Gains the kernels differentiate, a superset of ``space.free`` (None: the free gains). The values and
    the free gains' derivatives do not depend on it, bit for bit; a wider set lets problems that differ only
    in which gains are free share one compiled kernel (``tuning.tuner.TuneTask.problem``)."""

    @cached_property
    def active_rows(self) -> np.ndarray:
        """Indices of the constrained quantities (the current rows only with a current limit)."""
        return np.array([k for k in range(8) if k < 6 or self.margins.current_limit is not None])

    @cached_property
    def _structures(self) -> list[int]:
        """For each member, the index of the first member of its structure (``ehss_sym.batch.structure_groups``:
        members on another reference, e.g. a move that holds still, have their own kernel)."""
        first = [0] * len(self.members)
        for idx in structure_groups(self.members):
            for k in idx:
                first[k] = idx[0]
        return first

    @cached_property
    def _specs(self) -> dict[tuple[int, bool], KernelSpec]:
        """(first member of a structure, with derivatives) -> the objective kernel of that structure with
        sensitivities in the free gains (True), or without any (False)."""
        names = GAIN_NAMES[self.cfg.controller]
        sens = tuple(names.index(n) for n in self._sens_names)
        return {(m, d): KernelSpec(self.members[m], member_config(self.cfg, self.members[m]), "objective",
                                   sens if d else (), param_input=True, ks_rho=self.ks_rho).structure()
                for m in set(self._structures) for d in (True, False)}

    @cached_property
    def _sens_names(self) -> tuple[str, ...]:
        if self.sens_gains is None:
            return tuple(self.space.free)
        missing = [n for n in self.space.free if n not in self.sens_gains]
        if missing:
            raise ValueError(f"sens_gains must include every free gain; missing {', '.join(missing)}")
        return tuple(self.sens_gains)

    @cached_property
    def _columns(self) -> np.ndarray:
        """Columns of the kernels' sensitivities that belong to the free gains, in ``space.free`` order."""
        return np.array([self._sens_names.index(n) for n in self.space.free], int)

    def _spec(self, member: int, derivatives: bool) -> KernelSpec:
        return self._specs[(self._structures[member], derivatives)]

    def build(self, kinds=(True, False)) -> None:
        """Build (or load) the kernels of every structure in this process, so that worker processes find them
        in the disk cache: with and without sensitivities (``kinds``: which of the two, True with)."""
        for m in sorted(set(self._structures)):
            for derivatives in kinds:
                kernel(self._spec(m, derivatives), self.compiled)
                if self.compiled and len(self.members) > 1:  # several members: they run in lanes
                    lanes.lane_kernel(self._spec(m, derivatives))

    def _outputs(self, g, which, derivatives: bool) -> list[dict]:
        """Kernel outputs for the members ``which`` (in order), in worker processes when there are several.

        Members of one structure run LANES at a time in one call of the lane kernel (``ehss_sym.lanes``:
        each member's numbers are the scalar kernel's, bit for bit), in their order within the structure."""
        ex = self.executor
        by_spec: dict[KernelSpec, list[int]] = {}
        for pos, m in enumerate(which):
            by_spec.setdefault(self._spec(m, derivatives), []).append(pos)
        items, places = [], []
        for spec, positions in by_spec.items():
            for b in range(0, len(positions), lanes.LANES):
                block = positions[b:b + lanes.LANES]
                items.append((spec, self.compiled, g, [self._params[which[p]] for p in block]))
                places.append(block)
        if ex is not None and getattr(ex, "workers", 1) > 1 and len(items) > 1:
            for spec in by_spec:  # build (or load) once here: workers find it on disk
                kernel(spec, self.compiled)
                if self.compiled:
                    lanes.lane_kernel(spec)
            blocks = ex.map(_member_outputs, items)
        else:
            blocks = [_member_outputs(it) for it in items]
        out: list[dict] = [{}] * len(which)
        for block, outs in zip(places, blocks):
            for p, o in zip(block, outs):
                out[p] = o
        return out

    @cached_property
    def _params(self) -> list[np.ndarray]:
        return [np.asarray(parameter_vector(m), float) for m in self.members]

    @cached_property
    def _bounds(self) -> list[np.ndarray]:
        return [bounds_of(m, self.margins) for m in self.members]

    def _gains(self, u) -> tuple[np.ndarray, np.ndarray]:
        """The full gain vector at u and d g_free / d u (g = exp(log lo + u log span), ``tuning.space``)."""
        g = np.asarray(self.space.gains(u), float)
        names = GAIN_NAMES[self.cfg.controller]
        return g, np.array([g[names.index(n)] for n in self.space.free]) * self.space.log_span

    def member_values(self, u, which=None, derivatives: bool = True) -> Values:
        """Values at u for the members ``which`` (indices; default all), with dJ/du and dc/du or without.

        Without derivatives the kernel has no sensitivities: the same discretisation at about a third of
        the cost (``results/benchmarks.md``: MAE, KS and gradient over a forward run), which is what the
        SLSQP line search needs at its trial points."""
        which = range(len(self.members)) if which is None else which
        g, dg_du = self._gains(u)
        return self._values(list(which), self._outputs(g, list(which), derivatives), dg_du, derivatives)

    def _values(self, which: list[int], outs: list[dict], dg_du, derivatives: bool) -> Values:
        """``Values`` of the members ``which`` from their kernel outputs ``outs`` (chained to u by ``dg_du``)."""
        rows = self.active_rows
        J, dJ, c, dc, qmax, ks = [], [], [], [], [], []
        for m, out in zip(which, outs):
            # a trial point where the loop blows up gives inf/NaN here: Values.finite says so, no warning
            with np.errstate(over="ignore", invalid="ignore"):
                k = np.array(out["ks"]).ravel()
                b = self._bounds[m]
                scale = np.where(np.arange(8) >= 6, np.where(np.isfinite(b), b, 1.0), 1.0)
                J.append(float(np.asarray(out["J"]).ravel()[0]))
                c.append(((k - b) / scale)[rows])
                qmax.append(np.array(out["qmax"]).ravel())
                ks.append(k)
                if derivatives:
                    cols = self._columns
                    dJ.append(np.array(out["dJ"]).ravel()[cols] * dg_du)
                    dc.append((np.array(out["dks"]).reshape(8, -1)[:, cols] * dg_du / scale[:, None])[rows])
        d = (np.array(dJ), np.array(dc)) if derivatives else (None, None)
        return Values(np.array(J), d[0], np.array(c), d[1], np.array(qmax), np.array(ks))

    def path_values(self, u, member: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """The hard path constraints of one member sample by sample: c (6 x N) and dc/du (6 x N x n).

        Rows: the first six ``QUANTITIES`` (y, P1, P2 at t_1..t_N against their bounds, normalised as
        ``c``), each sample its own constraint c_k = q_k - bound <= 0. From the trajectory of the objective
        kernel's own fold with its forward sensitivities (``ehss_sym.fastpath.path_kernel``): the same
        discretisation as ``member_values``, whose KS aggregates and hard maxima summarise these rows."""
        return self.path_point(u, member)[1:]

    def path_point(self, u, member: int = 0) -> tuple[Values, np.ndarray, np.ndarray]:
        """``member_values(u, [member])`` and ``path_values(u, member)`` from one run of the kernel's fold (the
        same numbers bit for bit; the per-sample stage needs both at every point, and one run of RK4 x32 with
        8 gains' sensitivities is about 0.1 s)."""
        spec = self._spec(member, True)
        g, dg_du = self._gains(u)
        out = path_kernel(spec, self.compiled)(g=g, p=self._params[member])
        Z = np.array(out["Z"])
        # (values, then each gain's sensitivity) x (y, P1, P2) x N
        B = Z.reshape(1 + len(spec.sens), len(PATH_STATES), -1)
        par = self.members[member].params
        q = np.array(ks_quantities(B[0, 0], B[0, 1], B[0, 2], 0.0, par.stroke, par.Ps, par.Pr)[:6])
        # the quantities are affine in (y, P1, P2): their derivatives are the same maps without the offset Pr
        S = B[1 + self._columns]
        dq = np.array(ks_quantities(S[:, 0], S[:, 1], S[:, 2], 0.0, par.stroke, par.Ps - par.Pr, 0.0)[:6])
        c = q - self._bounds[member][:6, None]
        v = self._values([member], [{k: np.array(out[k]) for k in KEPT_OUTPUTS}], dg_du, True)
        return v, c, np.transpose(dq, (0, 2, 1)) * dg_du

    def ks_gap(self, values: Values) -> float:
        """Largest KS over-estimate (KS - hard max) over members and constrained quantities."""
        rows = self.active_rows
        return float(np.max(values.ks[:, rows] - values.qmax[:, rows]))


def _member_outputs(item) -> list[dict]:
    """Worker task: (spec, compiled, g, [p, ...]) -> per plant p the kernel's J, ks, qmax (and dJ, dks
    with sensitivities) as numpy arrays; several plants through the lane kernel when there is one."""
    spec, compiled, g, plants = item
    if compiled and len(plants) > 1:
        G = np.tile(np.asarray(g, float)[:, None], (1, len(plants)))
        outs = lanes.run_columns(spec, G, np.column_stack(plants))
        if outs is not None:
            return [{k: o[k] for k in KEPT_OUTPUTS if k in o} for o in outs]
    f = kernel(spec, compiled)
    return [{k: np.array(v[k]) for k in KEPT_OUTPUTS if k in v} for v in (f(g=g, p=p) for p in plants)]
