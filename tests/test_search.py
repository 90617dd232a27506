"""The optimiser machinery against problems with closed-form answers.

- ``local_solve`` + ``certificate`` on a convex quadratic with one linear constraint (the KKT
  point is solved by hand below), and on one whose optimum lies on a box bound;
- a point perturbed from the optimum is reported NOT converged, and the descent probe finds the fall
  along the constraint that a hand calculation gives, up to a cliff where the values stop being finite;
- the epigraph (worst-case) form on two quadratics whose minimax point is known;
- ``global_run`` (screening + CMA-ES) finds the global minimum of a multimodal function whose
  minimum is known (a Rastrigin-like bowl), the same way with the same seed.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from tuning.globalsearch import global_run
from tuning.local import BACKOFF, KKT_TOL, certificate, descent_probe, local_solve
from tuning.problem import Values


@dataclass(frozen=True)
class _Space:
    n: int
    free: tuple
    controller: str = "test"

    def gains(self, u):
        return list(u)


class QuadraticProblem:
    """J_m(u) = 100 + 50 |u - a_m|^2, constraint u_0 + u_1 <= b (written as (u0 + u1 - b) <= 0)."""

    def __init__(self, centres, b, always_derivatives=False):
        self.centres = [np.asarray(a, float) for a in centres]
        self.b = b
        self.space = _Space(len(self.centres[0]), tuple(f"x{k}" for k in range(len(self.centres[0]))))
        self.active_rows = np.array([0])
        self.always = always_derivatives
        self.calls = {True: 0, False: 0}

    def member_values(self, u, which=None, derivatives=True):
        derivatives = derivatives or self.always
        self.calls[derivatives] += 1
        which = range(len(self.centres)) if which is None else which
        u = np.asarray(u, float)
        J, dJ, c, dc = [], [], [], []
        for m in which:
            a = self.centres[m]
            J.append(100 + 50 * np.sum((u - a) ** 2))
            dJ.append(100 * (u - a))
            c.append([u[0] + u[1] - self.b])
            g = np.zeros((1, len(u)))
            g[0, :2] = 1.0
            dc.append(g)
        n = len(J)
        d = (np.array(dJ), np.array(dc)) if derivatives else (None, None)
        return Values(np.array(J), d[0], np.array(c), d[1], np.zeros((n, 8)), np.zeros((n, 8)))

    def ks_gap(self, values):
        return 0.0


def test_constrained_quadratic_reaches_the_hand_solved_kkt_point_and_is_certified():
    """min 50|u - (0.8, 0.6)|^2 s.t. u0 + u1 <= 1 - BACKOFF (the solved form): by hand, u* = (0.6, 0.4) - BACKOFF/2,
    lambda = 20 + 50 BACKOFF (grad J = -lambda (1, 1))."""
    prob = QuadraticProblem([(0.8, 0.6)], 1.0)
    res = local_solve(prob, [0.1, 0.1], [0], max_iter=100)
    assert res.certificate.converged, res.certificate
    assert res.certificate.reason == "converged"
    np.testing.assert_allclose(res.u, np.array([0.6, 0.4]) - BACKOFF / 2, atol=1e-7)
    assert res.certificate.optimality <= KKT_TOL
    assert res.iterations <= 100


def test_a_point_perturbed_from_the_optimum_is_not_converged():
    """0.01 along the constraint from u*: the tangential gradient 50*2*0.01*sqrt(2)/101 >> KKT_TOL."""
    prob = QuadraticProblem([(0.8, 0.6)], 1.0)
    cert = certificate(prob, np.array([0.61, 0.39]) - BACKOFF / 2, [0])
    assert not cert.converged
    assert cert.reason == "kkt residual above tolerance"
    assert cert.optimality > 10 * KKT_TOL
    infeasible = certificate(prob, np.array([0.61, 0.41]), [0])
    assert not infeasible.converged and infeasible.reason == "infeasible"


@pytest.mark.parametrize("delta", [1e-3, 1e-5])
def test_a_constraint_short_of_its_bound_carries_its_multiplier_at_the_price_of_its_slack(delta):
    """Point on the ray of the optimum where the constraint keeps a slack delta (c + BACKOFF = -delta):
    grad J = -g (1, 1), g = 20 + 50 (BACKOFF + delta). The best multiplier trades stationarity against
    the gap: max(g - lambda, lambda delta) is least at lambda = g / (1 + delta), so by hand the residual is
    g delta / ((1 + delta) J), J = 100 + 100 (0.2 + (BACKOFF + delta) / 2)^2 (the box bounds, 0.4 and more
    away, cost more). 1.9e-4 for delta = 1e-3: not converged; 1.9e-6 for 1e-5: converged."""
    prob = QuadraticProblem([(0.8, 0.6)], 1.0)
    s = (BACKOFF + delta) / 2
    cert = certificate(prob, np.array([0.6 - s, 0.4 - s]), [0])
    g = 20 + 100 * s
    J = 100 + 100 * (0.2 + s) ** 2
    assert cert.optimality == pytest.approx(g * delta / ((1 + delta) * J), rel=1e-6)
    assert cert.converged == (delta < KKT_TOL)
    assert len(cert.active) == 1 and cert.active[0].endswith("[0]")  # the constraint, no bound


def test_optimum_on_a_box_bound_is_certified_with_the_bound_active():
    """min 50|u - (1.3, 0.2)|^2 over the unit box, constraint inactive (b = 5): u* = (1, 0.2)."""
    prob = QuadraticProblem([(1.3, 0.2)], 5.0)
    res = local_solve(prob, [0.5, 0.5], [0], max_iter=100)
    np.testing.assert_allclose(res.u, [1.0, 0.2], atol=1e-6)
    assert res.certificate.converged
    assert "x0 upper bound" in res.certificate.active


def test_worst_case_epigraph_of_two_bowls_meets_in_the_middle():
    """max of two equal bowls centred at (0.2, 0.5) and (0.8, 0.5): the minimax point is (0.5, 0.5)."""
    prob = QuadraticProblem([(0.2, 0.5), (0.8, 0.5)], 5.0)
    res = local_solve(prob, [0.3, 0.3], [0, 1], max_iter=200)
    np.testing.assert_allclose(res.u, [0.5, 0.5], atol=1e-5)
    assert res.certificate.converged, res.certificate
    np.testing.assert_allclose(res.values.J, [104.5, 104.5], rtol=1e-8)


def test_derivatives_are_computed_only_where_slsqp_asks_and_change_nothing():
    """The memo evaluates trial points without derivatives: the iterates are those of a problem that always
    computes them, and fewer derivative evaluations are made than points visited."""
    lazy, eager = QuadraticProblem([(0.2, 0.5), (0.8, 0.5)], 0.9), QuadraticProblem([(0.2, 0.5), (0.8, 0.5)], 0.9, True)
    a = local_solve(lazy, [0.3, 0.1], [0, 1], max_iter=200)
    b = local_solve(eager, [0.3, 0.1], [0, 1], max_iter=200)
    assert a.certificate.converged and b.certificate.converged
    np.testing.assert_array_equal(a.u, b.u)
    assert a.iterations == b.iterations
    assert lazy.calls[False] > 0 and eager.calls[False] == 0
    # every new point is evaluated without derivatives; derivatives only where asked (and by the certificates)
    assert lazy.calls[False] == a.evaluations
    assert lazy.calls[True] < lazy.calls[False]


class CliffProblem(QuadraticProblem):
    """QuadraticProblem whose values are NaN for u0 < 0.6049 (a loop leaving the domain)."""

    def member_values(self, u, which=None, derivatives=True):
        v = super().member_values(u, which, derivatives)
        if u[0] < 0.6049:
            return Values(v.J * np.nan, v.dJ, v.c, v.dc, v.qmax, v.ks)
        return v


def test_descent_probe_finds_the_hand_computed_fall_along_the_constraint_and_stops_at_a_cliff():
    """From p = (0.61, 0.39) - BACKOFF/2 on the constraint u0 + u1 = 1 - BACKOFF, the probe's direction is
    d = (-1, 1)/sqrt(2), the tangential part of p - a is t0 = -0.02/sqrt(2), so J(p + h d) - J(p) =
    50 (2 t0 h + h^2): largest fall at the probe's step 1e-2 (< |t0|), 9.142e-3; with the cliff at
    u0 = 0.6049 the step 1e-2 (u0 = 0.6029) is the edge and the fall is that of 1e-3."""
    p = np.array([0.61, 0.39]) - BACKOFF / 2
    t0 = -0.02 / np.sqrt(2)
    fall = lambda h: -50 * (2 * t0 * h + h * h)  # noqa: E731
    smooth = descent_probe(QuadraticProblem([(0.8, 0.6)], 1.0), p)
    assert smooth["slope_mm"] == pytest.approx(100 * abs(t0), rel=1e-9)
    assert smooth["best_step"] == 1e-2 and smooth["edge_step"] is None
    assert smooth["best_decrease_mm"] == pytest.approx(fall(1e-2), rel=1e-6)
    cliff = descent_probe(CliffProblem([(0.8, 0.6)], 1.0), p)
    assert cliff["edge_step"] == 1e-2 and cliff["best_step"] == 1e-3
    assert cliff["best_decrease_mm"] == pytest.approx(fall(1e-3), rel=1e-6)


class WallProblem(QuadraticProblem):
    """QuadraticProblem with a second constraint 0.605 - u0 <= 0 (a wall the probe's direction runs into)."""

    def __init__(self, centres, b):
        super().__init__(centres, b)
        self.active_rows = np.array([0, 1])

    def member_values(self, u, which=None, derivatives=True):
        v = super().member_values(u, which, derivatives)
        c = np.hstack([v.c, np.full((len(v.J), 1), 0.605 - u[0])])
        dc = None if v.dc is None else np.concatenate([v.dc, np.tile([[[-1.0, 0.0]]], (len(v.J), 1, 1))], axis=1)
        return Values(v.J, v.dJ, c, dc, v.qmax, v.ks)


def test_descent_probe_names_the_constraint_it_runs_into():
    """From p = (0.61, 0.39) - BACKOFF/2 along d = (-1, 1)/sqrt(2) (the wall is 0.0049 away, not near-active):
    u0 = p0 - h/sqrt(2) meets 0.605 + BACKOFF first at the probe's step 1e-2, so the edge is the second
    constraint (row 1: named ``y_min``) with c + BACKOFF from 0.605 + BACKOFF - p0 to that minus 1e-2/sqrt(2)."""
    from tuning.problem import QUANTITIES

    p = np.array([0.61, 0.39]) - BACKOFF / 2
    probe = descent_probe(WallProblem([(0.8, 0.6)], 1.0), p)
    assert probe["edge_step"] == 1e-2 and probe["best_step"] == 1e-3
    assert probe["edge"] == QUANTITIES[1]
    assert probe["edge_from"] == pytest.approx(0.605 + BACKOFF - p[0], rel=1e-9)
    assert probe["edge_to"] == pytest.approx(0.605 + BACKOFF - p[0] + 1e-2 / np.sqrt(2), rel=1e-9)
    assert descent_probe(CliffProblem([(0.8, 0.6)], 1.0), p)["edge"] == "non-finite"


class _Rastrigin:
    """f(u) = 10 n + sum (x^2 - 10 cos(2 pi x)), x = 4 (u - 0.37): global minimum 0 at u = 0.37."""

    def __init__(self, n):
        self.space = _Space(n, ())
        self.evaluations = 0

    def __call__(self, U):
        U = np.atleast_2d(U)
        x = 4 * (U - 0.37)
        self.evaluations += len(U)
        return 10 * U.shape[1] + np.sum(x**2 - 10 * np.cos(2 * np.pi * x), axis=1)


def test_global_run_finds_the_known_global_minimum_and_repeats_with_the_seed():
    ev = _Rastrigin(3)
    runs = [global_run(ev, r, seed=7, max_evals=6000, screen=400) for r in range(3)]
    best = min(runs, key=lambda g: g.best_fitness)
    np.testing.assert_allclose(best.best_u, 0.37, atol=2e-3)
    assert best.best_fitness < 1e-3
    again = global_run(_Rastrigin(3), 0, seed=7, max_evals=6000, screen=400)
    assert again.best_fitness == runs[0].best_fitness
    np.testing.assert_array_equal(again.best_u, runs[0].best_u)
    assert runs[0].seed != runs[1].seed


class _PathShape:
    """The problem shape ``path_certificate`` and ``path_sqp`` read: two free gains, the six path rows
    constrained (no current limit), a 1 ms sample."""

    space = _Space(2, ("a", "b"))
    active_rows = np.arange(6)

    class cfg:
        Ts = 1e-3

    def path_point(self, u, member=0):
        return (self.member_values(u, [member]), *self.path_values(u, member))


class TwoSampleProblem(_PathShape):
    """J = u0 + u1 with two path samples of y_max: c_1 = 0.5 - u0, c_2 = 0.5 - u1 (solved as c + BACKOFF <= 0),
    the aggregate rows far from their bounds."""

    def member_values(self, u, which=None, derivatives=True):
        u = np.asarray(u, float)
        return Values(np.array([u.sum()]), np.array([[1.0, 1.0]]), np.full((1, 6), -1.0), np.zeros((1, 6, 2)),
                      np.zeros((1, 8)), np.zeros((1, 8)))

    def path_values(self, u, member=0):
        c = np.full((6, 2), -1.0)
        c[0] = [0.5 - u[0] - BACKOFF, 0.5 - u[1] - BACKOFF]
        dc = np.zeros((6, 2, 2))
        dc[0, 0] = [-1.0, 0.0]
        dc[0, 1] = [0.0, -1.0]
        return c, dc


def test_path_certificate_gives_each_sample_its_multiplier_as_solved_by_hand():
    """At u = (0.5, 0.5) both samples are on their bounds: grad J = (1, 1) = lambda_1 e_0 + lambda_2 e_1,
    lambda = (1, 1), no slack, residual 0. At u = (0.5, 0.505) sample 2 has slack 0.005: min over lambda_2 of
    max(|1 - lambda_2|, 0.005 lambda_2) / J, J = 1.005, is at lambda_2 = 1/1.005, residual 0.005 / 1.005^2."""
    from tuning.local import path_certificate

    at = path_certificate(TwoSampleProblem(), [0.5, 0.5])
    assert at["below_tolerance"] and at["optimality"] == pytest.approx(0.0, abs=1e-12)
    assert at["path_constraints"] == 2
    assert sorted((m["constraint"], m["t_s"], round(m["multiplier"], 9)) for m in at["multipliers"]) == \
        [("y_max", 1e-3, 1.0), ("y_max", 2e-3, 1.0)]
    off = path_certificate(TwoSampleProblem(), [0.5, 0.505])
    assert not off["below_tolerance"]
    assert off["optimality"] == pytest.approx(0.005 / 1.005**2, rel=1e-6)
    assert off["gap"] == pytest.approx(0.005 / 1.005**2, rel=1e-6)


class CirclePeakProblem(_PathShape):
    """J = 100 + 50 |u - a|^2, a = (0.9, 0.9), with one path quantity (y_max) over 9 samples that peaks at
    sample 4: c_k = w_k |u|^2 / R^2 - 1, w = 1 - 0.02 (k - 4)^2, R = 0.8 (c_k + BACKOFF <= 0 solved). Only
    the peak binds: the optimum is a's projection onto the circle |u| = rho = R sqrt(1 - BACKOFF), i.e.
    u* = rho (1, 1) / sqrt(2), J* = 100 + 50 |u* - a|^2, multiplier 100 (|a| - rho) R^2 / (2 rho). The
    constraint is curved, so a first-order step along it leaves it at any length (the case of the tuned
    loops' stroke and pressure peaks)."""

    a, R = np.array([0.9, 0.9]), 0.8
    w = 1 - 0.02 * (np.arange(9) - 4.0) ** 2

    def member_values(self, u, which=None, derivatives=True):
        u = np.asarray(u, float)
        J = 100 + 50 * np.sum((u - self.a) ** 2)
        c = np.full((1, 6), -1.0)
        c[0, 0] = np.max(self.w) * (u @ u) / self.R ** 2 - 1
        dc = np.zeros((1, 6, 2))
        dc[0, 0] = 2 * u / self.R ** 2
        return Values(np.array([J]), np.array([100 * (u - self.a)]), c, dc, np.zeros((1, 8)), np.zeros((1, 8)))

    def path_values(self, u, member=0):
        u = np.asarray(u, float)
        c = np.full((6, 9), -1.0)
        c[0] = self.w * (u @ u) / self.R ** 2 - 1
        dc = np.zeros((6, 9, 2))
        dc[0] = self.w[:, None] * 2 * u[None, :] / self.R ** 2
        return c, dc


def test_path_sqp_reaches_the_projection_onto_a_curved_peak_and_certifies_it():
    from tuning.local import PATH_SQP_ITER, path_certificate, path_sqp

    p = CirclePeakProblem()
    rho = p.R * np.sqrt(1 - BACKOFF)
    u_star = rho * np.ones(2) / np.sqrt(2)
    start = 0.6 * np.array([1.0, 0.2]) / np.linalg.norm([1.0, 0.2])  # feasible, away from the optimum
    r = path_sqp(p, start, max_iter=PATH_SQP_ITER, tolerance=KKT_TOL / 4)
    assert r.reason == "converged" and r.optimality <= KKT_TOL / 4
    np.testing.assert_allclose(r.u, u_star, atol=2e-4)
    assert r.J == pytest.approx(100 + 50 * np.sum((u_star - p.a) ** 2), rel=1e-6)
    cert = path_certificate(p, r.u)
    assert cert["below_tolerance"] and cert["feasibility"] <= 1e-6
    lam = 100 * (np.linalg.norm(p.a) - rho) * p.R ** 2 / (2 * rho)
    (peak,) = [m for m in cert["multipliers"] if m["t_s"] == pytest.approx(5e-3)]
    assert peak["multiplier"] == pytest.approx(lam, rel=1e-2)
    # a point off the optimum along the circle is not certified
    off = path_certificate(p, rho * np.array([np.cos(0.7), np.sin(0.7)]))
    assert not off["below_tolerance"]


def test_path_sqp_restores_an_infeasible_start_only_when_asked_and_reaches_the_same_projection():
    """From outside the circle (|u| = 0.85 > R: the peak sample over its bound, as a certified answer is once its
    margin is tightened) the stage refuses to start unless ``restore``; with it, it first halves the excess each
    step, then converges to the projection solved by hand (``CirclePeakProblem``)."""
    from tuning.local import FEAS_TOL, PATH_SQP_ITER, path_sqp

    p = CirclePeakProblem()
    u_star = p.R * np.sqrt(1 - BACKOFF) * np.ones(2) / np.sqrt(2)
    start = 0.85 * np.array([1.0, 0.8]) / np.linalg.norm([1.0, 0.8])
    refused = path_sqp(p, start, max_iter=PATH_SQP_ITER, tolerance=KKT_TOL / 4)
    assert refused.reason == "infeasible start" and refused.iterations == 0
    assert refused.violation == pytest.approx(0.85 ** 2 / p.R ** 2 - 1 + BACKOFF, rel=1e-12)
    r = path_sqp(p, start, max_iter=PATH_SQP_ITER, tolerance=KKT_TOL / 4, restore=True)
    assert r.reason == "converged" and r.optimality <= KKT_TOL / 4 and r.violation <= FEAS_TOL
    np.testing.assert_allclose(r.u, u_star, atol=2e-4)
    assert r.J == pytest.approx(100 + 50 * np.sum((u_star - p.a) ** 2), rel=1e-6)
    # a stage cut short while still outside is not reported converged, whatever its residual
    short = path_sqp(p, start, max_iter=0, tolerance=1e9, restore=True)
    assert short.reason == "iteration limit" and short.violation > FEAS_TOL


def test_the_sqp_subproblem_is_solved_exactly_against_closed_forms():
    """``_qp_step`` on QPs solved by hand: the projection of a onto a half-space n.d <= beta (min |d - a|^2 / 2:
    d = a - max(0, n.a - beta) n / |n|^2), also with the row repeated and the QP scaled by 1e6 and 1e10 (the
    per-sample stage's damped H reaches such scales; SLSQP returned its start, zero, there); a diagonal H
    with only the box binding
    (d = clip(-g / h)), also with an eigenvalue of -1e-18; and incompatible rows (u <= -1 and -u <= -1), which give no step."""
    from tuning.local import _qp_step

    a, nrm, beta = np.array([0.3, 0.2, -0.5]), np.array([1.0, 2.0, -1.0]), 0.05
    want = a - (nrm @ a - beta) * nrm / (nrm @ nrm)  # n.a = 1.2 > beta: the row binds
    box = (-np.ones(3), np.ones(3))
    np.testing.assert_allclose(_qp_step(-a, np.eye(3), nrm[None, :], np.array([beta]), *box), want, atol=1e-12)
    for scale in (1.0, 1e6, 1e10):
        d = _qp_step(-scale * a, scale * np.eye(3), np.vstack([nrm, nrm, nrm * (1 + 1e-12)]),
                     np.array([beta, beta, beta * (1 + 1e-12)]), *box)
        np.testing.assert_allclose(d, want, atol=1e-9)
    h, g = np.array([2.0, 4.0, 1.0]), np.array([-3.0, 0.4, 0.1])
    np.testing.assert_allclose(_qp_step(g, np.diag(h), np.zeros((0, 3)), np.zeros(0), -0.5 * np.ones(3),
                                        0.5 * np.ones(3)), np.clip(-g / h, -0.5, 0.5), atol=1e-12)
    # an H that rounding left with an eigenvalue of -1e-18 (Cholesky fails): the QP is linear along it, the box
    # takes the step to its bound there, as the exact answer of the (then non-convex) QP does
    np.testing.assert_allclose(_qp_step(np.array([-0.3, 0.2, 0.1]), np.diag([1.0, 1.0, -1e-18]), np.zeros((0, 3)),
                                        np.zeros(0), -0.5 * np.ones(3), 0.5 * np.ones(3)), [0.3, -0.2, -0.5], atol=1e-12)
    np.testing.assert_array_equal(_qp_step(np.array([1.0]), np.eye(1), np.array([[1.0], [-1.0]]),
                                           np.array([-1.0, -1.0]), -np.ones(1), np.ones(1)), np.zeros(1))


class SteepSampleProblem(_PathShape):
    """J = 100 + 50 |u - a|^2, a = (0.9, 0.9), one y_max sample c = s (u0 - 0.55), s = 40, solved as
    c + BACKOFF <= 0: the optimum is u* = (0.55 - BACKOFF / s, 0.9), multiplier 100 (0.9 - u0*) / s. From
    u0 = 0.3 the sample is 10 below its bound, far outside ``PEAK_WINDOW``: only the step's linearisation
    shows that the QP must hold it (the ``tuned_b0`` loops' pressure samples that a short step takes from
    0.4 below their bound to over it)."""

    a, s = np.array([0.9, 0.9]), 40.0

    def member_values(self, u, which=None, derivatives=True):
        u = np.asarray(u, float)
        return Values(np.array([100 + 50 * np.sum((u - self.a) ** 2)]), np.array([100 * (u - self.a)]),
                      np.full((1, 6), -1.0), np.zeros((1, 6, 2)), np.zeros((1, 8)), np.zeros((1, 8)))

    def path_values(self, u, member=0):
        c = np.full((6, 1), -1.0)
        c[0, 0] = self.s * (u[0] - 0.55)
        dc = np.zeros((6, 1, 2))
        dc[0, 0] = [self.s, 0.0]
        return c, dc


def test_path_sqp_holds_a_sample_that_only_the_steps_linearisation_shows():
    """Converged at the optimum solved by hand, in a few iterations: without the screening each trial step
    broke the sample and was rejected, and the damping crawled to it (37 iterations, and u1 2.3e-4 short of 0.9)."""
    from tuning.local import path_certificate, path_sqp

    p = SteepSampleProblem()
    u_star = np.array([0.55 - BACKOFF / p.s, 0.9])
    r = path_sqp(p, np.array([0.3, 0.3]), max_iter=60, tolerance=KKT_TOL / 4)
    assert r.reason == "converged"
    np.testing.assert_allclose(r.u, u_star, atol=1e-6)
    assert r.iterations <= 10
    (m,) = path_certificate(p, r.u)["multipliers"][:1]
    assert m["constraint"] == "y_max" and m["multiplier"] == pytest.approx(100 * (0.9 - u_star[0]) / p.s, rel=1e-3)


class RestoreProblem(_PathShape):
    """J = u0 + EPS (u1 - 0.55)^2 with one y_max sample c = 0.5 - u0 (solved as c + BACKOFF <= 0, written with the
    back-off as in ``TwoSampleProblem``). From u0 = 0.5 - 5e-7 the sample is 4e-7 over the QP's target of 1e-7
    (within FEAS_TOL, so feasible) while u1 = 0.45 leaves a residual above KKT_TOL / 4 (the gradient 2 EPS 0.1 =
    2e-4 in u1, against the upper bound's multiplier with its slack 0.55: 2e-4 0.55 / 1.55 = 7.1e-5, J < 1): every
    QP step pays 4e-7 of J to restore the sample for far less from u1 (the damped H starts at 1e4)."""

    EPS = 1e-3

    def member_values(self, u, which=None, derivatives=True):
        u = np.asarray(u, float)
        return Values(np.array([u[0] + self.EPS * (u[1] - 0.55) ** 2]), np.array([[1.0, 2 * self.EPS * (u[1] - 0.55)]]),
                      np.full((1, 6), -1.0), np.zeros((1, 6, 2)), np.zeros((1, 8)), np.zeros((1, 8)))

    def path_values(self, u, member=0):
        c = np.full((6, 1), -1.0)
        c[0, 0] = 0.5 - u[0] - BACKOFF
        dc = np.zeros((6, 1, 2))
        dc[0, 0] = [-1.0, 0.0]
        return c, dc


def test_path_sqp_takes_a_step_that_restores_a_sample_over_its_target_though_j_rises():
    """Converged at the optimum of the QP's target (u0 = 0.5 - 1e-7, u1 = 0.55); rejecting every step that
    raises J, the stage stalled at its start (the damping passed 1e12 on zero steps)."""
    from tuning.local import path_sqp

    r = path_sqp(RestoreProblem(), np.array([0.5 - 5e-7, 0.45]), max_iter=200, tolerance=KKT_TOL / 4)
    assert r.reason == "converged"
    assert r.u[0] == pytest.approx(0.5 - 1e-7, abs=2e-8) and r.u[1] == pytest.approx(0.55, abs=5e-3)


def test_path_sqp_takes_a_restoration_step_only_after_a_rejected_trial():
    """On ``RestoreProblem`` the first QP step restores the sample and raises J (by about 4e-7 - its small gain
    in u1): the stage rejects it once (the damping grows), and takes the restoration on the second iteration.
    Taken at the first chance, such steps alternated with descent steps that put a sample back over the
    target: seed 3's ``tuned_b0`` stage of the paper scenario crawled so (27 restorations, 250 iterations,
    KKT 1.6e-2)."""
    from tuning.local import path_sqp

    u0 = np.array([0.5 - 5e-7, 0.45])
    one = path_sqp(RestoreProblem(), u0, max_iter=1, tolerance=KKT_TOL / 4)
    assert one.reason == "iteration limit" and np.array_equal(one.u, u0)
    two = path_sqp(RestoreProblem(), u0, max_iter=2, tolerance=KKT_TOL / 4)
    assert two.u[0] >= 0.5 - 1e-7 - 1e-12  # the sample is back at the QP's target
    assert two.J > RestoreProblem().member_values(u0).J[0]
