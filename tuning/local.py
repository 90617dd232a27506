"""Local phase: SLSQP with exact derivatives, and the first-order certificate of its answer.

``local_solve`` minimises the surrogate of ``tuning.problem.DesignProblem`` from a global-phase
point: over one member min J(u) s.t. c(u) + BACKOFF <= 0, over several (robust) the epigraph form
min t s.t. J_m(u) <= t, c_m(u) + BACKOFF <= 0, always inside the unit box. Each SLSQP call is
confined to a trust box around the current point (the closed loop turns violent a short step
outside the feasible set); a call whose answer does not improve the merit (violation, then
objective) shrinks the box by 4, an answer on the trust-box edge moves and grows it. The
iteration limit counts SLSQP iterations over all calls and is never exceeded.

``certificate`` is computed from the derivatives alone, independently of SLSQP's own verdict: the
relative KKT residual max(||grad f + A^T lambda||_inf, sum_i lambda_i |c_i|) / max(1, |f|) in
unit-box coordinates, minimised over all multipliers lambda >= 0 of every constraint and bound by
one LP (``kkt_residual``). ``converged`` needs it below ``KKT_TOL``, feasibility within ``FEAS_TOL``
and no trust-box bound active.

Until this measure, the multipliers came from non-negative least squares over the constraints within
``ACTIVE_TOL`` of their bounds, with the largest lambda_i |c_i| as complementarity. That is an upper
bound that hangs on the cut: the second robust ADRC answer of the paper scenario (212.42 mm) read
7.8e-4 with the cut at 1e-4, 1.7e-4 at 3e-3, 6.8e-5 at 1e-2, because a member constraint 3e-4 from
its bound carries a multiplier. The LP reads 1.5e-5 there, with the gap summed (stricter than the
largest term).

``path_sqp`` refines an answer on the hard path constraints sample by sample (the domain itself), and
``path_certificate`` certifies a point there with one multiplier per sample: the tuner uses both for the
best nominal answer that the aggregates leave uncertified (``tuning.tuner._path_polish``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.optimize as so

from .problem import QUANTITIES, DesignProblem, Values

BACKOFF = 1e-4
"""Every constraint is solved as c + BACKOFF <= 0 (normalised: 195 Pa of pressure, 0.065 mm of stroke,
1e-4 of a current limit), the issue's 'back off into the interior'. The tuned loops' best points lie
at a fold of the dynamics (P1 reaches Pr with an unbounded slope, one step further the piston hits
the stroke): with 1e-6 the solution sat about 1e-12 from that cliff in log-gains and SLSQP's steps
fell over it (PD stopped at its iteration limit in 3 of 4 runs); at 1e-4 it stays 1e-8 away, and the
objective gives up about 1e-3 mm."""
KKT_TOL = 1e-4
"""Relative KKT residual of a converged answer. In unit-box coordinates: moving any gain by 1 % of its
log-box changes the Lagrangian by less than 1e-6 of the objective to first order, and the slack left
to the constraints that carry multipliers is worth less than 1e-4 of it; far below the 0.5 %
agreement asked of independent runs and the 1e-4 integrator check of the winner. Tighter is not
reachable reliably: the discretised loop is only piecewise smooth (the valve switches radicands when a
held current changes sign, R3), so the exact gradient jumps between neighbouring points; SLSQP's
certified answers on the paper scenario end between 0 and 2e-5 (``kkt_residual``)."""
FEAS_TOL = 1e-6
"""Largest value of a solved constraint c + BACKOFF of a converged answer (normalised): SLSQP meets its
constraints to about 1e-7 here, and 1e-6 keeps every answer 99 % of BACKOFF inside the true bound."""
ACTIVE_TOL = 1e-4
"""A constraint (or bound) within this of its limit is near-active for ``descent_probe``'s tangent space."""
TRUST0 = 0.02
"""Initial trust box half-width (fraction of the unit box)."""
CALL_ITER = 200
"""SLSQP iterations per call (one trust box). Each call starts SLSQP's quasi-Newton matrix afresh, so
short calls throw the curvature away: measured from the committed ADRC winner, 600 iterations in calls
of 25 ended at 110.39 mm, in calls of 200 at 109.78 mm; PD's third run went from its iteration limit
to converged (KKT 1e-8 in 133 iterations). In the default run (from the global answers) ADRC tuned
ended at 110.42 mm (110.39 with calls of 25) and tuned_b0 at 109.03 mm (109.88): neither is
certified either way."""


@dataclass
class Certificate:
    """First-order optimality of one answer (recorded as ``certificate`` in tuned_gains.json)."""

    converged: bool
    optimality: float
    """Relative KKT residual (module docstring)."""
    tolerance: float
    feasibility: float
    """Largest solved constraint value c + BACKOFF (normalised; <= FEAS_TOL feasible)."""
    active: list[str]
    """The constraints and bounds that carry a multiplier in ``kkt_residual``'s LP (at a point that is not
    converged these may include bounds far from the point: a multiplier bought at the price of its slack)."""
    method: str
    iterations: int
    reason: str
    """Named termination reason: ``converged``, ``kkt residual above tolerance``, ``infeasible``,
    ``iteration limit``, ``non-finite evaluation``."""
    probe: dict | None = None
    """For a feasible one-plant answer that is not converged: ``descent_probe``'s findings."""
    path: dict | None = None
    """For a feasible one-plant answer that is not converged: ``path_certificate``, the same measure against
    the hard path constraints sample by sample."""
    resolved: dict | None = None
    """For a nominal winner certified on the tuner's RK4 loop: ``path_certificate`` of the same point on RK4 x
    ``PATH_SUBSTEPS`` (``tuning.tuner.resolved_check``), where the tuner's loop does not resolve the pressure
    next to the stroke end; ``substeps``, ``optimality``, ``feasibility``, ``below_tolerance``."""
    back_off: dict | None = None
    """For an answer backed off into the interior (``tuning.tuner.back_off_long``): the margin tightened
    (``margin``, ``fraction`` of its range, the ``design_margins`` it certifies) and ``because``."""

    def as_dict(self) -> dict:
        def num(x):
            return float(x) if np.isfinite(x) else None  # no inf/NaN as a number in the JSON

        return {"converged": self.converged, "optimality": num(self.optimality), "tolerance": self.tolerance,
                "feasibility": num(self.feasibility), "active": self.active, "method": self.method,
                "iterations": self.iterations, "reason": self.reason, "probe": self.probe, "path": self.path,
                "resolved": self.resolved, "back_off": self.back_off}


class _Memo:
    """Values of the active members at the last u (SLSQP asks for f, g, and their derivatives apart).

    A new u is evaluated without derivatives; they are computed at that u only when SLSQP asks for
    them. Measured on the paper scenario: ADRC's line search tries about 3.4 points per iteration and
    asks for derivatives at one of them (341 points, 88 gradients in 100 iterations; PD 51 and 24 in 25),
    and the values alone cost about a third of values with derivatives."""

    def __init__(self, problem: DesignProblem, members):
        self.problem, self.members = problem, list(members)
        self.key, self.val, self.count, self.finite = None, None, 0, True

    def __call__(self, u, derivatives: bool = False) -> Values:
        key = tuple(np.asarray(u, float))
        if key != self.key:
            self.count += 1
            self.key, self.val = key, self._evaluate(u, derivatives)
        elif derivatives and self.val.dJ is None:
            self.val = self._evaluate(u, True)
        return self.val

    def _evaluate(self, u, derivatives: bool) -> Values:
        v = self.problem.member_values(np.asarray(u, float), self.members, derivatives)
        self.finite = v.finite
        if not v.finite:  # stand-in values (derivatives zero) that SLSQP steps back from
            nm, nc, n = len(self.members), len(self.problem.active_rows), len(u)
            v = Values(np.full(nm, 1e6), np.zeros((nm, n)), np.full((nm, nc), 10.0), np.zeros((nm, nc, n)),
                       v.qmax, v.ks)
        return v


def _split(x, n):
    return x[:n], (x[n] if len(x) > n else None)


def _problem_funcs(memo: _Memo, n: int, kind: str):
    """SLSQP callbacks over x = u (``single``, ``mean``) or x = (u, t) (``worst``, the epigraph)."""
    epigraph = kind == "worst"

    def f(x):
        u, t = _split(x, n)
        return t if epigraph else float(np.mean(memo(u).J))

    def df(x):
        u, t = _split(x, n)
        if epigraph:
            g = np.zeros(n + 1)
            g[n] = 1.0
            return g
        return np.mean(memo(u, derivatives=True).dJ, axis=0)

    def cons(x):  # SLSQP: >= 0
        u, t = _split(x, n)
        v = memo(u)
        parts = [-(v.c.ravel() + BACKOFF)]
        if epigraph:
            parts.append(t - v.J)
        return np.concatenate(parts)

    def dcons(x):
        u, t = _split(x, n)
        v = memo(u, derivatives=True)
        rows = -v.dc.reshape(-1, n)
        if epigraph:
            rows = np.hstack([rows, np.zeros((len(rows), 1))])
            ep = np.hstack([-v.dJ, np.ones((len(v.J), 1))])
            rows = np.vstack([rows, ep])
        return rows

    return f, df, cons, dcons


OBJECTIVES = ("single", "worst", "mean")
"""``single``: one member's J; ``worst``: max over the members (epigraph); ``mean``: their mean."""


def _objective_value(v: Values, kind: str) -> float:
    return float(np.max(v.J)) if kind == "worst" else float(np.mean(v.J))


def _merit(v: Values, kind: str) -> tuple[float, float]:
    """(violation, objective) of the solved problem; c + BACKOFF <= FEAS_TOL counts as feasible."""
    return max(0.0, float(np.max(v.c)) + BACKOFF - FEAS_TOL), _objective_value(v, kind)


def _better(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """Merit a is better than b: less violation, or both feasible and a lower objective."""
    return a[0] < b[0] or (a[0] == b[0] == 0.0 and a[1] < b[1])


@dataclass
class LocalResult:
    u: np.ndarray
    values: Values
    iterations: int
    evaluations: int
    solver_message: str
    certificate: Certificate


def local_solve(problem: DesignProblem, u0, members=(0,), max_iter: int = 150, kind: str | None = None,
                call_iter: int = CALL_ITER) -> LocalResult:
    """Minimise the surrogate over ``members`` (``kind``, default ``single``/``worst``) from u0, in SLSQP
    calls of at most ``call_iter`` iterations."""
    n = problem.space.n
    members = list(members)
    kind = kind or ("single" if len(members) == 1 else "worst")
    epigraph = kind == "worst"
    memo = _Memo(problem, members)
    u = np.clip(np.asarray(u0, float), 0.0, 1.0)
    v = memo(u)
    merit = _merit(v, kind)
    delta, total, message = TRUST0, 0, "not started"
    while total < max_iter and delta > 1e-7:
        lo, hi = np.maximum(u - delta, 0.0), np.minimum(u + delta, 1.0)
        x0 = np.append(u, np.max(v.J)) if epigraph else u
        bounds = list(zip(lo, hi)) + ([(None, None)] if epigraph else [])
        f, df, cons, dcons = _problem_funcs(memo, n, kind)
        res = so.minimize(f, x0, jac=df, method="SLSQP", bounds=bounds,
                          constraints=[{"type": "ineq", "fun": cons, "jac": dcons}],
                          options={"maxiter": max(1, min(call_iter, max_iter - total)), "ftol": 1e-14})
        total += max(int(res.nit), 1)
        message = str(res.message)
        cand = np.clip(np.asarray(res.x[:n], float), lo, hi)
        vc = memo(cand)
        mc = _merit(vc, kind)
        # a candidate where the loop blows up is never taken, whatever its stand-in values say
        better = memo.finite and _better(mc, merit)
        if better:
            interior = np.all((cand > lo + 1e-9 * delta) | (lo <= 0.0)) and np.all((cand < hi - 1e-9 * delta) | (hi >= 1.0))
            at_edge = bool(np.any(np.abs(cand - u) > 0.99 * delta)) or not interior
            u, v, merit = cand, vc, mc
            if at_edge:
                delta = min(2 * delta, 0.5)
                continue
        else:
            delta /= 4
        if merit[0] == 0.0:  # SLSQP's own verdict (success, or a failed line search) is not the test
            cert = certificate(problem, u, members, total, trust=(lo, hi) if better else None, kind=kind)
            if cert.converged:
                return LocalResult(u, v, total, memo.count, message, cert)
    cert = certificate(problem, u, members, total, kind=kind)
    if not cert.converged and total >= max_iter and cert.reason == "kkt residual above tolerance":
        cert.reason = "iteration limit"
    if not cert.converged and cert.feasibility <= FEAS_TOL and kind == "single":
        cert.probe = descent_probe(problem, u, members[0])
        if hasattr(problem, "path_point"):  # a DesignProblem (the tests' stand-in problems have no path)
            cert.path = path_certificate(problem, u, members[0])
    return LocalResult(u, v, total, memo.count, message, cert)


PROBE_STEPS = tuple(10.0 ** k for k in range(-9, -1))
"""Steps of ``descent_probe`` (unit-box 2-norm)."""


def descent_probe(problem: DesignProblem, u, member: int = 0) -> dict:
    """How much a feasible answer that is not certified could still gain along its steepest descent.

    The direction is -grad J projected onto the tangent space of the near-active constraints and bounds
    (the direction a first-order method would take). Along it the values are computed at the steps
    ``PROBE_STEPS``: ``best_decrease_mm`` is the largest fall of J at a step that stays feasible
    (c + BACKOFF <= FEAS_TOL, finite), ``edge_step`` the first step that is not feasible or does not
    descend (None: all do), and ``edge`` what happens there: ``non-finite`` (the loop blows up),
    ``no descent``, or the constraint violated most, with its value c + BACKOFF (normalised) at the answer
    (``edge_from``) and at the edge step (``edge_to``). On the paper scenario the ADRC answers' KKT
    residuals stay at 1e-2 .. 4 while this fall is at most a few 1e-3 mm: J falls at the predicted rate
    until one step further a constraint far from its bound at the answer is crossed (a jump of hundreds
    of mm, or of a tenth of the pressure span). It is a one-direction probe, evidence not proof: other
    directions are not tried."""
    u = np.asarray(u, float)
    v = problem.member_values(u, [member])
    if not v.finite:
        return {"direction": "projected steepest descent", "best_decrease_mm": None, "edge_step": None}
    n = len(u)
    rows = [v.dc[0, r] for r in range(v.c.shape[1]) if v.c[0, r] + BACKOFF >= -ACTIVE_TOL]
    rows += [np.eye(n)[k] for k in range(n) if u[k] <= 1e-9 or u[k] >= 1 - 1e-9]
    g = v.dJ[0]
    if rows:
        q, _ = np.linalg.qr(np.array(rows).T)
        g = g - q @ (q.T @ g)
    slope = float(np.linalg.norm(g))
    best, best_step, edge, why = 0.0, None, None, None
    if slope > 0:
        d = -g / slope
        for h in PROBE_STEPS:
            w = problem.member_values(np.clip(u + h * d, 0.0, 1.0), [member], derivatives=False)
            fall = float(v.J[0] - w.J[0]) if w.finite else -np.inf
            if not w.finite:
                edge, why = h, {"edge": "non-finite"}
                break
            r = int(np.argmax(w.c[0]))
            if float(w.c[0, r]) + BACKOFF > FEAS_TOL:
                edge, why = h, {"edge": QUANTITIES[problem.active_rows[r]],
                                "edge_from": float(v.c[0, r]) + BACKOFF, "edge_to": float(w.c[0, r]) + BACKOFF}
                break
            if fall <= 0:
                edge, why = h, {"edge": "no descent"}
                break
            if fall > best:
                best, best_step = fall, h
    return {"direction": "projected steepest descent", "slope_mm": slope, "best_decrease_mm": best,
            "best_step": best_step, "edge_step": edge, **(why or {})}


PATH_WINDOW = 1e-2
"""Samples whose path constraint lies within this of its bound (normalised) enter ``path_certificate``'s LP;
one further away could only carry a multiplier at a price of more than 1e-2 per unit (the gap term)."""


def path_certificate(problem: DesignProblem, u, member: int = 0, tolerance: float = KKT_TOL) -> dict:
    """The relative KKT residual of u against the hard path constraints, one per sample and quantity.

    The local phase solves the KS aggregates (``tuning.problem``); the domain itself is c_k <= 0 at every
    sample. Here every sample within ``PATH_WINDOW`` of its bound (``DesignProblem.path_values``, solved
    as c_k + BACKOFF <= 0 like the aggregates) gets its own multiplier in ``kkt_residual``'s LP, with the
    bounds of the box and the aggregate rows that have no path form (a current limit). The aggregate's
    gradient is sum_k w_k grad c_k (w its softmax weights), so any multiplier mu of an aggregate is the
    multipliers mu w_k here with the same stationarity: this residual differs from ``certificate``'s only
    where the samples' own multipliers do better than the aggregate's fixed weights (or pay more slack).
    Recorded for every feasible one-plant answer that is not converged, as evidence of where its residual
    comes from: on the paper scenario the ADRC ``tuned`` KS answer reads 1.2e-3 here against 1.8e-2, all of
    it complementarity (stationarity needs multipliers on stroke samples 5e-5 .. 4e-4 inside the solved bound),
    ``tuned_b0`` 2.1e-2 against 5.9e-2. ``gap`` is the complementarity part (relative), ``multipliers`` the
    largest ones with their sample time, ``feasibility`` the largest c_k + BACKOFF. It is the certificate of
    a point that ``path_sqp`` solved on these constraints (``tuning.tuner._path_polish``), not of a KS answer."""
    u = np.asarray(u, float)
    v, c, dc = problem.path_point(u, member)
    return _path_kkt(problem, u, v, c, dc, tolerance)


def _current_rows(problem: DesignProblem) -> list[int]:
    """Indices (into ``active_rows``) of the aggregate rows with no path form: the current, with a limit."""
    return [j for j, q in enumerate(problem.active_rows) if q >= 6]


def _path_worst(problem: DesignProblem, v: Values, c) -> float:
    """Largest c_k + BACKOFF over the path samples and the current's aggregate row (<= FEAS_TOL: feasible)."""
    return max([float(np.max(c))] + [float(v.c[0, j]) for j in _current_rows(problem)]) + BACKOFF


def _path_lp(problem: DesignProblem, u, v: Values, c, dc):
    """``kkt_residual``'s LP over the path samples within ``PATH_WINDOW`` of their bounds, the aggregate rows
    without a path form (a current limit) and the box: (residual, lambda, rows, slack, scale), each row
    (quantity, sample) for a sample, (quantity, None) for an aggregate, (bound name, None) for the box;
    None where the values are not finite."""
    if not (v.finite and np.all(np.isfinite(c)) and np.all(np.isfinite(dc))):
        return None
    cb = c + BACKOFF
    n = problem.space.n
    cols, slack, rows = [], [], []
    for r, k in zip(*np.nonzero(cb > -PATH_WINDOW)):
        cols.append(dc[r, k])
        slack.append(max(0.0, -float(cb[r, k])))
        rows.append((int(r), int(k)))
    for j in _current_rows(problem):  # the current: no sample-by-sample form, its aggregate row
        cols.append(v.dc[0, j])
        slack.append(abs(float(v.c[0, j]) + BACKOFF))
        rows.append((int(problem.active_rows[j]), None))
    box = _box_columns(u, problem.space.free, n)
    cols, slack, rows = cols + box[0], slack + box[1], rows + [(name, None) for name in box[2]]
    scale = max(1.0, abs(float(v.J[0])))
    opt, lam = kkt_residual(v.dJ[0], np.array(cols).T, np.array(slack), np.full(n, scale), scale)
    return opt, lam, rows, np.array(slack), scale


def _path_kkt(problem: DesignProblem, u, v: Values, c, dc, tolerance: float) -> dict:
    """``path_certificate`` from one member's values ``v`` and path rows (c, dc) at u."""
    lp = _path_lp(problem, u, v, c, dc)
    if lp is None:
        return {"optimality": None, "tolerance": tolerance, "below_tolerance": False, "window": PATH_WINDOW}
    opt, lam, rows, slack, scale = lp
    top = sorted(np.flatnonzero(lam > 0), key=lambda i: -lam[i])[:8]
    feas = _path_worst(problem, v, c)

    def label(row):
        what, k = row
        return (QUANTITIES[what] if isinstance(what, int) else what), (None if k is None else float((k + 1) * problem.cfg.Ts))

    return {"optimality": opt, "tolerance": tolerance, "below_tolerance": bool(opt <= tolerance and feas <= FEAS_TOL),
            "feasibility": feas, "window": PATH_WINDOW,
            "path_constraints": sum(1 for what, _ in rows if isinstance(what, int)),
            "gap": float(np.dot(lam, slack)) / scale,
            "multipliers": [{"constraint": label(rows[i])[0], "t_s": label(rows[i])[1], "multiplier": float(lam[i]),
                             "slack": float(slack[i])} for i in top]}


def _box_columns(u, names, width: int) -> tuple[list, list, list]:
    """(columns, slacks, labels) of the unit box's bounds written as c <= 0: -u_k <= 0 and u_k - 1 <= 0,
    each column of length ``width`` (n, or n + 1 with the epigraph variable)."""
    cols, slack, labels = [], [], []
    for k, name in enumerate(names):
        for side, lim, sign in (("lower", 0.0, -1.0), ("upper", 1.0, 1.0)):
            e = np.zeros(width)
            e[k] = sign
            cols.append(e)
            slack.append(abs(float(u[k]) - lim))
            labels.append(f"{name} {side} bound")
    return cols, slack, labels


def kkt_residual(grad, A, slack, row_scale, gap_scale: float) -> tuple[float, np.ndarray]:
    """The relative KKT residual of a point and its best multipliers (module docstring), by one LP.

    ``grad`` is the objective's gradient, the columns of ``A`` the gradients of every constraint and
    bound written as c <= 0, ``slack`` their |c| at the point. Returns
        r = min over lambda >= 0 of max(max_j |grad + A lambda|_j / row_scale_j, sum_i lambda_i slack_i / gap_scale)
    and the minimising lambda (HiGHS). The sum is the complementarity gap: the first-order fall of the
    objective that using up the slack of the constraints that carry multipliers could buy. No
    constraint is left out, so r does not hang on a cut between active and inactive constraints; one
    far from its bound can only carry a multiplier that its slack makes expensive."""
    N, m = A.shape
    # variables (lambda_1..m, r); minimise r
    cost = np.zeros(m + 1)
    cost[-1] = 1.0
    w = -np.asarray(row_scale, float)[:, None]
    rows = np.vstack([np.hstack([A, w]), np.hstack([-A, w]), np.append(slack, -gap_scale)[None, :]])
    rhs = np.concatenate([-grad, grad, [0.0]])
    res = so.linprog(cost, A_ub=rows, b_ub=rhs, bounds=[(0.0, None)] * (m + 1), method="highs")
    if res.status != 0:
        return float("inf"), np.zeros(m)
    return float(res.x[-1]), np.asarray(res.x[:m])


def certificate(problem: DesignProblem, u, members=(0,), iterations: int = 0, trust=None,
                tolerance: float = KKT_TOL, kind: str | None = None) -> Certificate:
    """First-order optimality of u (module docstring), from fresh exact derivatives."""
    members = list(members)
    n = problem.space.n
    v = problem.member_values(np.asarray(u, float), members)
    method = "SLSQP (exact forward-sensitivity gradients), KKT residual by LP over all multipliers"
    if not v.finite:
        return Certificate(False, float("inf"), tolerance, float("inf"), [], method, iterations,
                           "non-finite evaluation")
    kind = kind or ("single" if len(members) == 1 else "worst")
    epigraph = kind == "worst"
    t = _objective_value(v, kind)
    scale = max(1.0, abs(t))
    names = problem.active_rows
    cols, labels, slack = [], [], []
    for mi, m in enumerate(members):
        for r, q in enumerate(names):
            g = v.dc[mi, r]
            cols.append(np.append(g, 0.0) if epigraph else g)
            labels.append(f"{QUANTITIES[q]}[{m}]")
            slack.append(abs(float(v.c[mi, r]) + BACKOFF))
        if epigraph:
            cols.append(np.append(v.dJ[mi], -1.0))
            labels.append(f"J[{m}]")
            slack.append(abs(t - float(v.J[mi])))
    box = _box_columns(u, problem.space.free, n + 1 if epigraph else n)
    cols, slack, labels = cols + box[0], slack + box[1], labels + box[2]
    grad = np.append(np.zeros(n), 1.0) if epigraph else np.mean(v.dJ, axis=0)
    # stationarity in u is in mm per unit box, relative to the objective; in t (epigraph) it is 1 - sum lambda_J
    row_scale = np.append(np.full(n, scale), 1.0) if epigraph else np.full(n, scale)
    opt, lam = kkt_residual(grad, np.array(cols).T, np.array(slack), row_scale, scale)
    feas = float(np.max(v.c)) + BACKOFF
    active = [labels[i] for i in range(len(lam)) if lam[i] > 0]
    trust_active = False
    if trust is not None:
        lo, hi = trust
        trust_active = bool(np.any((np.abs(u - lo) <= 1e-9) & (lo > 0)) or np.any((np.abs(u - hi) <= 1e-9) & (hi < 1)))
    if feas > FEAS_TOL:
        reason = "infeasible"
    elif opt > tolerance or trust_active:
        reason = "kkt residual above tolerance"
    else:
        reason = "converged"
    return Certificate(reason == "converged", opt, tolerance, feas, active, method, iterations, reason)


PATH_SUBSTEPS = 32
"""RK4 steps per sample of ``path_sqp``'s working problem, and of the certificate and exact run of its point
(``tuning.tuner._path_polish``). The nominal answers ride the stroke end, where a chamber is almost empty and
the tuner's 8 steps leave RK4's stable range: at the paper scenario's winners RK4 x8 differs from CVODES by
0.2 .. 0.4 of Ps - Pr in pressure at single samples, x16 by 1.6e-4 .. 1.4e-3, x32 by 2e-6 .. 6e-5 (and by
8.3e-3 at the b0-free optimum the stage then reaches, which rides the stroke end closer still; flagged). Measured
from the ``tuned_b0`` KS answers of the default run (seed 0): run 2's (95.62 mm) is ``left_domain`` on x32 and
under CVODES (it lives on the RK4 x8 error), and from run 3's (97.41 mm, KKT 0.35) the SQP on x16 made 200
iterations to 94.03 mm, KKT 1e-2, at a point x8 takes out of the domain, while on x32 it converges in 120 to
93.92 mm (KKT 1.4e-5; CVODES ``ok``, 93.917 mm, and ``ok`` over 10 s). ADRC ``tuned``: on x16 13 iterations
to 102.5773 mm (KKT 1.7e-5), on x32 16 (KKT 3.0e-6), the same point. Before, the stage ran on 16 and its
point was certified and re-run on the tuner's 8, which is why ``tuned_b0`` could not be certified."""
PATH_SQP_ITER = 250
"""Iterations of ``path_sqp`` at most (and never more than the answer's ``--max-iter`` leaves). ``tuned_b0``
needs 120 .. 194 on RK4 x32 from run 3's KS answer (from the answers of two default runs; since the exact QP,
the screening and the restoration steps after a rejected trial: 174, 202, 166 and 167 on seeds 0-3), ADRC ``tuned``
13 .. 63 from the starts measured; at about 0.3 s an iteration on x32 the cap bounds what an answer that
does not settle costs to about 75 s."""
PEAK_WINDOW = 2e-3
"""Local maxima in time of a path quantity within this of its bound (normalised) are linearised by
``path_sqp``, each with its two neighbouring samples: the maximum of a peak moves between samples as the
gains change, and without the neighbours SLSQP and this method both stall there."""


@dataclass
class PathSQP:
    """``path_sqp``'s answer: the point, its surrogate J [mm], iterations, and how it ended."""

    u: np.ndarray
    J: float
    iterations: int
    optimality: float
    """Per-sample KKT residual on the working problem (``path_certificate``'s measure)."""
    reason: str
    violation: float = 0.0
    """Largest c_k + BACKOFF at the point (normalised; an ``infeasible start`` has it above FEAS_TOL)."""
    values: Values | None = None
    """``DesignProblem.member_values`` at the point (the SQP's last evaluation there)."""


SCREEN_ROUNDS = 5
"""QPs of one ``path_sqp`` iteration at most: after each, the samples outside the working rows that the step's
linearisation takes over their bounds join them. Measured from the ``tuned_b0`` answer of the paper scenario
(seed 0, RK4 x32): without it, 23 trial points of the first 40 iterations were rejected, 21 for a sample
outside the rows, and for 14 of those the linearisation at the point had predicted it (11 P2_max, 2 y_max, 1 P2_min, 3e-3 ..
0.42 below its bound there, over it after a step of 2e-5 .. 6e-3 of the unit box)."""


def _peak_rows(c: np.ndarray) -> list[tuple[int, int]]:
    """(quantity, sample) of the local maxima of c within ``PEAK_WINDOW`` of 0, with their neighbours."""
    pad = np.pad(c, ((0, 0), (1, 1)), constant_values=-np.inf)
    peak = (pad[:, 1:-1] >= pad[:, :-2]) & (pad[:, 1:-1] >= pad[:, 2:]) & (c > -PEAK_WINDOW)
    N = c.shape[1]
    return sorted({(r, j) for r, k in zip(*np.nonzero(peak)) for j in (k - 1, k, k + 1) if 0 <= j < N})


def _qp_step(grad, H, A, b, lo, hi):
    """argmin grad.d + d.H.d/2 s.t. A d <= b, lo <= d <= hi, H positive definite; zeros if infeasible.

    Exact in finitely many steps: with H = R R^T and w = R^T d + R^-1 grad the QP is the least-distance
    problem min |w| s.t. E w <= f (E = G R^-T, f = h + G H^-1 grad, G d <= h the constraints and the box),
    whose solution is w = -r[:n] / r[n] from the residual r = M z - e of one non-negative least squares
    problem, M = [-E^T; -f^T], e = (0, .., 0, 1) (Lawson and Hanson, Solving Least Squares Problems, ch. 23;
    ``scipy.optimize.nnls``); r[n] = 0 means the constraints are incompatible. This is the subproblem SLSQP
    solves inside its own line search. Calling SLSQP on the QP instead failed ('Positive directional
    derivative for linesearch', its start, zero, returned as the step) 40 times in the first 40 iterations
    of the per-sample stage from the ``tuned_b0`` answer of the paper scenario (seed 0) with the samples
    that the linearisation predicts violated added (``path_sqp``), which then stalled on zero steps at
    94.497 mm (KKT 6.0e-3); and it returns zero for a QP whose H is 1e6 I (the damping reaches 1e12)."""
    n = len(lo)
    scale = float(np.trace(H)) / n  # the same d for (grad, H) / scale; the damped H reaches 1e12
    G = np.vstack([A.reshape(-1, n), np.eye(n), -np.eye(n)])
    h = np.concatenate([np.asarray(b, float).ravel(), hi, -lo])
    R = _factor(0.5 * (H + H.T) / scale)
    r_grad = np.linalg.solve(R, np.asarray(grad, float) / scale)
    E = np.linalg.solve(R, G.T).T
    f = h + E @ r_grad
    M = np.vstack([-E.T, -f[None, :]])
    e = np.zeros(n + 1)
    e[-1] = 1.0
    z, _ = so.nnls(M, e, maxiter=50 * (n + len(h)))
    r = M @ z - e
    if abs(r[-1]) < 1e-12:
        return np.zeros(n)
    return np.clip(np.linalg.solve(R.T, -r[:n] / r[-1] - r_grad), lo, hi)


def _factor(H) -> np.ndarray:
    """R with R R^T = H: Cholesky's; for an H that rounding left not positive definite (the damped BFGS
    update of an ill-conditioned matrix: met once, in the paper scenario's seed-2 ``tuned_b0`` stage, where
    Cholesky raised and ended the run), Q sqrt(max(w, 1e-6 max w)) from H's eigenvalues w: a shift of the weak
    directions like the damping's. The least-distance form loses accuracy along directions of H much weaker
    than its largest (min d.diag(1, 1, 1e-9).d/2 + 0.1 d2 over the box [-0.5, 0.5] gives d2 = -0.40, not -0.5;
    at 1e-12 the sign is wrong): such a step is rejected like any poor one, and the damping mu that follows
    (H + mu I) restores the conditioning. Measured on the 145 QPs with a gradient of one per-sample stage (ADRC
    ``tuned_b0``'s box from the ``tuned`` winner, paper scenario, RK4 x32, 2026-12-22; each answer's relative
    stationarity over non-negative multipliers of its active rows, and its largest row violation): for cond(H)
    below 1e6 (98 QPs) exact to 8e-15 and 3e-13; 1e6 .. 1e10 (34) stationarity up to 1.3e-3, violation 3e-9;
    above 1e10 (13, up to 2.3e14) up to 1.9e-2 and 3.4e-4. The stage still converged (118 iterations)."""
    try:
        return np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        w, Q = np.linalg.eigh(H)
        return Q * np.sqrt(np.maximum(w, 1e-6 * max(float(np.max(np.abs(w))), 1e-300)))


def _bfgs_update(H, s, y):
    """Powell's damped BFGS update of H with the step s and the change y of the Lagrangian's gradient
    (stays positive definite when s.y <= 0)."""
    Hs = H @ s
    sHs = float(s @ Hs)
    if sHs <= 0:
        return H
    theta = 1.0 if s @ y >= 0.2 * sHs else 0.8 * sHs / (sHs - s @ y)
    r = theta * y + (1 - theta) * Hs
    return H - np.outer(Hs, Hs) / sHs + np.outer(r, r) / float(s @ r)


def path_sqp(problem: DesignProblem, u0, member: int = 0, max_iter: int = PATH_SQP_ITER,
             tolerance: float = KKT_TOL / 4, log=None, restore: bool = False) -> PathSQP:
    """Minimise J of one member subject to the hard path constraints c_k + BACKOFF <= 0 at every sample.

    Sequential QP: at u the peaks of the path quantities near their bounds (``_peak_rows``; with a
    current limit also its aggregate row) are linearised and the step d solves
    min grad J.d + d.(H + mu I).d/2 subject to them, inside the unit box (exactly: ``_qp_step``); the samples
    that this d's linearisation takes over their bounds join them and the QP is solved again
    (``SCREEN_ROUNDS``). H is a damped BFGS model of the
    Lagrangian's Hessian, its multipliers those of ``path_certificate``'s LP at each new point; mu grows
    fourfold on a rejected step and falls fourfold on a taken one. If u + d leaves a linearised constraint
    (their curvature along the step), a second-order correction, the least-norm d2 that puts the same
    linearisation back at the values of u + d, follows: without it a step along the curved stroke and
    pressure peaks is rejected at any length (SLSQP on the same per-sample rows stops with 'Positive
    directional derivative for linesearch' in any trust box). A trial point is taken if it is finite,
    every sample of every quantity meets c_k + BACKOFF <= FEAS_TOL and J falls (or, right after a rejected
    trial, it restores a sample that was over the QP's target: ``_restores``). Ends ``converged`` when
    the per-sample KKT residual falls below ``tolerance``, ``stalled`` when the damping passes 1e12, else
    ``iteration limit``. ``log(iteration, J, residual)`` is called every 10 iterations (progress).

    A start outside the constraints (some c_k + BACKOFF above FEAS_TOL) ends ``infeasible start`` at once,
    unless ``restore``: then the same QP steps are taken while a trial point at least halves the excess
    over the QP's target, whatever J does, and the stage goes on as above once the point is feasible (it is
    never ``converged`` outside). ``tuning.tuner.back_off_long`` uses it from a certified answer whose margin
    it has tightened.

    Measured on the paper scenario's ADRC ``tuned`` answer (102.7233 mm, per-sample KKT 1.2e-3) on RK4 x16:
    46 iterations to 102.5776 mm, KKT 1.3e-5 (36 s); from starts 1e-9 .. 1e-6 away 46 .. 63 iterations, all
    to 102.5772 .. 102.5776 mm. With H = sigma I instead of BFGS the same start took 32 iterations but one
    1e-7 away crawled (102.6055 mm, KKT 8e-4 after 60). Those figures are from before the exact QP and the
    screening. With them (before the QP's trace scaling and ``_restores``), from the ``tuned_b0`` KS answers of
    the paper scenario (seed 0, RK4 x32, 2026-12-22):
    run 3's polished answer (95.3956 mm) converges in 94 iterations to 94.3768 mm (KKT 1.1e-5; before: 206
    iterations to 94.466 mm, KKT 3.3e-3, and from there 263 more to 93.970 mm), one 1e-6 away stalls at
    94.0025 mm with KKT 4.2e-5 (certified: below ``KKT_TOL``; before: stalled at 94.527 mm, 2.9e-3), the
    default run's start from ``tuned`` (94.4454 mm) converges in 210 to 93.9516 mm (KKT 7.6e-6). Run 2's
    answer (95.64 mm) stalls at 95.619 mm either way (KKT 2.6e-3; before 1.0e-4): a step of 1e-5 of the unit
    box takes P2_max at one sample from 0.075 below its bound to 0.064 over it, a jump of the loop that no
    linearisation sees. With all of it, the default run's stage (seed 0) went from run 3's unpolished answer
    (95.3988 mm) to 93.9952 mm, KKT 1.9e-5, in 182 iterations, 7 of them restorations; seed 3's stalled (250
    iterations, 94.0691 mm, KKT 1.6e-2, 27 restorations), each taken at the first chance and followed by a
    descent step that put a sample over the target again. Taken only right after a rejected trial (the
    damping has grown), seed 0's stage goes to 93.9657 mm, KKT 1.2e-5, in 174 iterations (4 restorations),
    seed 3's to 93.9487 mm, KKT 8.1e-6, in 167 (4); with no restorations at all seed 3's stopped ``stalled`` at
    93.9487 mm (KKT 3.3e-5) in 150, but seed 0's stalled at 93.9920 mm, KKT 7.6e-4."""
    u = np.clip(np.asarray(u0, float), 0.0, 1.0)
    n = len(u)
    rows6 = _current_rows(problem)

    def evaluate(x):
        return problem.path_point(x, member)

    def linear(v, c, dc, sel):
        A = [dc[r, k] for r, k in sel] + [v.dc[0, j] for j in rows6]
        b = [c[r, k] + BACKOFF for r, k in sel] + [v.c[0, j] + BACKOFF for j in rows6]
        return np.array(A).reshape(-1, n), np.array(b)

    v, c, dc = evaluate(u)
    kkt, lam = _path_multipliers(problem, u, v, c, dc)
    worst = _path_worst(problem, v, c)
    if not (np.isfinite(kkt) and np.isfinite(worst)) or (worst > FEAS_TOL and not restore):
        return PathSQP(u, float(v.J[0]), 0, kkt, "infeasible start", worst, v)
    H, mu, it = 1e4 * np.eye(n), 0.0, 0
    rejected = False  # the last trial point was rejected: only then may a restoration step raise J
    while it < max_iter:
        if kkt <= tolerance and worst <= FEAS_TOL:
            return PathSQP(u, float(v.J[0]), it, kkt, "converged", worst, v)
        if mu > 1e12:
            return PathSQP(u, float(v.J[0]), it, kkt, "stalled", worst, v)
        it += 1
        if log is not None and it % 10 == 0:
            log(it, float(v.J[0]), kkt)
        sel = _peak_rows(c)
        lo, hi = -u, 1.0 - u
        for _ in range(SCREEN_ROUNDS):  # add the samples the step's linearisation takes over their bounds
            A, b = linear(v, c, dc, sel)
            d = _qp_step(v.dJ[0], H + mu * np.eye(n), A, 1e-7 - b, lo, hi)
            over = {(int(r), int(k)) for r, k in np.argwhere(c + BACKOFF + dc @ d > 1e-7)} - set(sel)
            if not over:
                break
            sel = sorted(set(sel) | over)
        x = u + d
        vx, cx, dcx = evaluate(x)
        if vx.finite and _path_worst(problem, vx, cx) > 2e-7:  # second-order correction onto the same linearisation
            _, bx = linear(vx, cx, dcx, sel)
            d2 = _qp_step(np.zeros(n), np.eye(n), A, 1e-7 - bx, lo - d, hi - d)
            x = np.clip(x + d2, 0.0, 1.0)
            vx, cx, dcx = evaluate(x)
        worst_x = _path_worst(problem, vx, cx) if vx.finite and np.all(np.isfinite(cx)) else np.inf
        if worst > FEAS_TOL:  # restoring (``restore``): a trial that halves the excess over the QP's target
            take = worst_x - 1e-7 <= (worst - 1e-7) / 2
        else:
            take = worst_x <= FEAS_TOL and (vx.J[0] < v.J[0] or (rejected and _restores(
                worst, worst_x, float(vx.J[0] - v.J[0]), float(v.dJ[0] @ (x - u)), float(v.J[0]))))
        if take:
            rejected = False
            kkt, lam = _path_multipliers(problem, x, vx, cx, dcx)

            def grad_l(vv, dd):
                return vv.dJ[0] + sum(m * dd[r, k] for (r, k), m in lam.items())

            H = _bfgs_update(H, x - u, grad_l(vx, dcx) - grad_l(v, dc))
            u, v, c, dc, worst = x, vx, cx, dcx, worst_x
            mu = mu / 4 if mu > 1e-6 else 0.0
        else:
            rejected = True
            mu = max(4 * mu, 1e-2 * float(np.trace(H)) / n)
    done = kkt <= tolerance and worst <= FEAS_TOL
    return PathSQP(u, float(v.J[0]), it, kkt, "converged" if done else "iteration limit", worst, v)


def _restores(worst: float, worst_x: float, rise: float, slope: float, J: float) -> bool:
    """A ``path_sqp`` trial point whose J rose by ``rise``, taken as a restoration step: the point (its largest
    c_k + BACKOFF ``worst``, ``_path_worst``) had a sample over the QP's target (above 1e-7, though within
    FEAS_TOL), the trial (``worst_x``) halves that excess at least, and J rose by no more than twice the step's
    first-order cost (grad J.d, ``slope``; plus 1e-12 of ``J``, the point's J); ``path_sqp`` asks only right
    after a rejected trial. Without it every QP step from
    such a point pays J to restore the sample and is rejected until the damping stalls the stage: measured on
    the paper scenario (seed 0, RK4 x32) ``tuned_b0``'s stage stalled so at 93.9920 mm, KKT 7.6e-4 (18 rejected
    steps, each 3.7e-5 .. 4.2e-5 mm up); restarted there with this rule, it converged in 70 iterations to
    93.9659 mm, KKT 4.1e-6."""
    excess = worst - 1e-7
    return bool(excess > 0 and worst_x - 1e-7 <= excess / 2 and rise <= 2 * max(slope, 0.0) + 1e-12 * abs(J))


def _path_multipliers(problem: DesignProblem, u, v: Values, c, dc) -> tuple[float, dict]:
    """``path_certificate``'s residual at u and its multipliers of the path samples, {(quantity, sample): lambda}."""
    lp = _path_lp(problem, u, v, c, dc)
    if lp is None:
        return float("inf"), {}
    opt, lam, rows, _, _ = lp
    return opt, {rows[i]: float(lam[i]) for i in range(len(rows)) if lam[i] > 0 and rows[i][1] is not None}
