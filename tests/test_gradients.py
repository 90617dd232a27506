"""Exact derivatives of the tuning objective and constraints (``tuning.objective.TuningProblem``).

The derivatives under test are dJ and dc from ``TuningProblem.evaluate`` (CasADi AD through the
whole closed loop). The truths they are checked against are:

- central finite differences in theta of a forward-only re-evaluation of J and c. That
  re-evaluation is written out here from the formulas in the objective's docstring on top of the
  plain ``closed_loop`` simulation, so no derivative code is involved. It is checked against
  the project's J and c at every point first;
- for CVODES also (i) the same derivatives from the fixed-step RK4 loop with many substeps, which
  is a different integrator with exact AD and no sensitivity equations, and (ii) the Jacobian built
  one column at a time, one forward direction per Function, which is the request that
  casadi/casadi#4383 reports as correct;
- for the CVODES options, the analytic answer of the #4383 reproduction;
- for the JIT, the interpreted evaluation of the same Function.

Relative error, entry by entry: ``|ad - ref| / max(|ref|, floor)``. Each test states its floor. J is
in mm and c is normalised (by the stroke, or by Ps - Pr), so derivatives per unit log-gain are O(1)
to O(100). A floor stands for "an entry this small is immaterial", and entries below it are compared
absolutely against it.

Points are chosen where ``ehss_sym.simulate`` reports status ``ok`` at the same horizon, so the
loop stays inside the validity domain and no pressure radicand is clipped. Each test asserts that
status. The constraints are max/min over the samples, which is piecewise smooth. At every point
below the extreme sample is unique: FD with the chosen steps converges to AD at the expected order,
which it would not do across a switch of the arg-max.
"""
from __future__ import annotations

import shutil
from functools import lru_cache

import casadi as ca
import numpy as np
import pytest

from ehss_sym import simulate
from ehss_sym.closedloop import closed_loop, sample_times
from ehss_sym.gains import GAIN_NAMES, default_gains, gains_from_vector, gains_vector
from ehss_sym.integrators import cvodes_options
from ehss_sym.plant import parameter_vector
from ehss_sym.simulation import initial_loop_state, loop_config, resolve_scenario
from tuning.bandwidth import adrc_from_bandwidths
from tuning.objective import EPS_M, TuningProblem

# CVODES tolerances of every CVODES problem here (tighter than the project's default 1e-8/1e-10 so that
# the integration error, which limits FD accuracy, is small).
CV_RTOL, CV_ATOL = 1e-10, 1e-12

# Horizons. PD: 1 s with rk, so that y goes negative and the y_min row is active at all three points (over
# 0.3 s y >= 0 and y_min is a gain-independent constant); 0.3 s with CVODES for speed. ADRC: 0.1 s, because
# every bandwidth-family ADRC leaves the pressure domain or the stroke within about 0.1-0.2 s, and a
# gradient check needs a valid run.
PD_HORIZON_RK, PD_HORIZON_CV, ADRC_HORIZON = 1.0, 0.3, 0.1

PD_POINTS = {"paper": (2.0, 0.06), "Kp20_Kd2": (20.0, 2.0), "Kp45_Kd14": (45.0, 14.0)}
# ADRC points from Gao's family (w_o, w_c), TD at 1000 rad/s, b0 = 1. (100, 2) and (30, 3) leave [Pr, Ps]
# at 55 ms and 93 ms, so they are replaced by (300, 2) and (500, 1), which stay "ok" over 0.1 s.
ADRC_POINTS = {"wo300_wc5": (300.0, 5.0), "wo300_wc2": (300.0, 2.0), "wo500_wc1": (500.0, 1.0)}
# Table II (the paper's ADRC gains) is a valid run over 0.1 s only with CVODES (see
# test_adrc_table2_is_valid_with_cvodes_only), so it is a point of the CVODES test, not of the RK4 test.
ADRC_CV_POINTS = ("table2",) + tuple(ADRC_POINTS)

MEASURED: dict[str, float] = {}
"""Largest relative error of each comparison (``pytest -s`` prints them)."""


# ----------------------------------------------------------------------------------------------- helpers
@lru_cache(maxsize=None)
def problem(controller: str, integrator: str, horizon: float, substeps: int = 4) -> TuningProblem:
    """The tuning problem over every gain except b0, interpreted (no C compile)."""
    sc = resolve_scenario("paper", horizon)
    cfg = loop_config(sc, controller, "sampled", integrator, substeps, CV_RTOL, CV_ATOL)
    free = tuple(n for n in GAIN_NAMES[controller] if n != "b0")
    return TuningProblem(sc, cfg, free, tuple(gains_vector(default_gains(controller))), compiled=False)


def point_gains(controller: str, name: str):
    if controller == "pd":
        return gains_from_vector("pd", PD_POINTS[name])
    if name == "table2":
        return default_gains("adrc")
    return adrc_from_bandwidths(*ADRC_POINTS[name])


def forward_expressions(prob: TuningProblem, theta: ca.MX) -> tuple[ca.MX, ca.MX]:
    """J and c as written in the objective's docstring, on the plain closed-loop simulation.

    J = (1e3/N) sum_k sqrt(e_k^2 + eps^2) [mm] and c = ((max y - s)/s, (-min y - s)/s,
    (max P1 - Ps)/span, (Pr - min P1)/span, (max P2 - Ps)/span, (Pr - min P2)/span), over the
    samples t_1..t_N, with s = V0/A1 and span = Ps - Pr.
    """
    sc, cfg = prob.scenario, prob.cfg
    g = ca.vertcat(*[prob.nominal[j] * ca.exp(theta[prob.free.index(n)]) if n in prob.free else prob.nominal[j]
                     for j, n in enumerate(prob.names)])
    X, _ = closed_loop(cfg)(initial_loop_state(sc, cfg), g, parameter_vector(sc))
    t = sample_times(cfg)[1:]
    e = ca.DM(sc.yd_amplitude * np.sin(2 * np.pi * sc.yd_frequency * t)).T - X[0, :]
    J = 1e3 * ca.sum2(ca.sqrt(e**2 + EPS_M**2)) / cfg.n_samples
    par = sc.params
    s, span = par.stroke, par.Ps - par.Pr
    c = ca.vertcat((ca.mmax(X[0, :]) - s) / s, (-ca.mmin(X[0, :]) - s) / s,
                   (ca.mmax(X[2, :]) - par.Ps) / span, (par.Pr - ca.mmin(X[2, :])) / span,
                   (ca.mmax(X[3, :]) - par.Ps) / span, (par.Pr - ca.mmin(X[3, :])) / span)
    return J, c


@lru_cache(maxsize=None)
def forward_function(prob: TuningProblem) -> ca.Function:
    """theta -> (J, c) with no derivative anywhere (about 15x cheaper than the project's Function with CVODES)."""
    theta = ca.MX.sym("theta", len(prob.free))
    J, c = forward_expressions(prob, theta)
    return ca.Function("forward_Jc", [theta], [J, c])


def forward(prob: TuningProblem, theta) -> tuple[float, np.ndarray]:
    J, c = forward_function(prob)(np.asarray(theta, float))
    return float(J), np.array(c).ravel()


def central_fd(prob: TuningProblem, theta, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Central differences (f(theta + h e_k) - f(theta - h e_k)) / 2h of J and c, column k = e_k."""
    theta = np.asarray(theta, float)
    n = len(theta)
    dJ, dc = np.zeros(n), np.zeros((len(prob.constraint_names), n))
    for k in range(n):
        step = np.zeros(n)
        step[k] = h
        Jp, cp = forward(prob, theta + step)
        Jm, cm = forward(prob, theta - step)
        dJ[k], dc[:, k] = (Jp - Jm) / (2 * h), (cp - cm) / (2 * h)
    return dJ, dc


@lru_cache(maxsize=None)
def single_direction_functions(prob: TuningProblem) -> tuple[ca.Function, ...]:
    """One Function per theta direction k: theta -> (dJ/dtheta_k, dc/dtheta_k), one forward seed each."""
    theta = ca.MX.sym("theta", len(prob.free))
    J, c = forward_expressions(prob, theta)
    out = []
    for k in range(len(prob.free)):
        seed = ca.DM.zeros(len(prob.free))
        seed[k] = 1
        out.append(ca.Function(f"col{k}", [theta], [ca.jtimes(J, theta, seed), ca.jtimes(c, theta, seed)]))
    return tuple(out)


def rel_err(ad, ref, floor: float) -> np.ndarray:
    ad, ref = np.asarray(ad, float), np.asarray(ref, float)
    return np.abs(ad - ref) / np.maximum(np.abs(ref), floor)


def check(label: str, ad, ref, tol: float, floor: float, rows=None, cols=None) -> float:
    """Assert rel_err <= tol everywhere, naming the worst entry; record the largest error."""
    err = np.atleast_2d(rel_err(ad, ref, floor))
    worst = float(err.max())
    MEASURED[label] = max(worst, MEASURED.get(label, 0.0))
    i, k = np.unravel_index(int(err.argmax()), err.shape)
    ad2, ref2 = np.atleast_2d(ad), np.atleast_2d(ref)
    where = f"{rows[i] if rows else i} / {cols[k] if cols else k}"
    assert worst <= tol, (f"{label}: rel err {worst:.3e} > {tol:g} at {where}: ad {ad2[i, k]:.10e} vs "
                          f"ref {ref2[i, k]:.10e} (floor {floor:g})")
    return worst


def assert_valid_point(prob: TuningProblem, controller: str, gains) -> None:
    """The run at these gains, horizon and integrator stays in the domain (status ok)."""
    cfg = prob.cfg
    res = simulate(prob.scenario, controller, gains, integrator=cfg.integrator, substeps=cfg.substeps,
                   rtol=cfg.rtol, atol=cfg.atol)
    assert res.status == "ok", res.summary()


def evaluate_checked(prob: TuningProblem, theta):
    """The project's (J, c, dJ, dc), after checking that its J, c are the re-evaluated ones (to 1e-12)."""
    J, c, dJ, dc = prob.evaluate(theta)
    Jf, cf = forward(prob, theta)
    assert Jf == pytest.approx(J, rel=1e-12)
    np.testing.assert_allclose(cf, c, rtol=0, atol=1e-12)
    return J, c, dJ, dc


def report_measured() -> None:
    for k in sorted(MEASURED):
        print(f"MEASURED {k}: {MEASURED[k]:.2e}")


@pytest.fixture(scope="module", autouse=True)
def _print_measured():
    yield
    report_measured()


# ------------------------------------------------------------------------------------ RK4: exact vs FD
# RK4 on a fixed grid is a fixed sequence of smooth arithmetic, and AD differentiates exactly that. Central
# FD errors are then only truncation O(h^2 f''') and rounding O(eps_mach |f| / h). Measured max rel error
# (floor 1e-6) over dJ and dc, at the worst of the three points, for three values of h:
#   PD, 1 s:      h = 1e-4: 1.5e-5 | h = 1e-5: 2.8e-7 | h = 1e-6: 1.9e-5   (worst: Kp45_Kd14, P1_max)
#   ADRC, 0.1 s:  h = 1e-4: 2.9e-5 | h = 1e-5: 2.8e-6 | h = 1e-6: 5.5e-6   (worst: wo500_wc1, P2_min)
# The error falls as h^2 down to 1e-5 and rounding takes over below that. So h = 1e-5, with tolerance 1e-5
# (stricter than the issue's 1e-4, and 3.5x above the worst measured).
RK_H, RK_TOL, RK_FLOOR = 1e-5, 1e-5, 1e-6


@pytest.mark.parametrize("name", list(PD_POINTS))
def test_pd_rk_gradient_and_jacobian_match_central_fd(name):
    """Independent truth: central FD (h = 1e-5) of a forward-only re-evaluation of J and c, for PD with RK4
    (4 substeps, the project's default) over 1 s, at the paper's gains and two other points (all status ok)."""
    prob = problem("pd", "rk", PD_HORIZON_RK)
    gains = point_gains("pd", name)
    assert_valid_point(prob, "pd", gains)
    theta = prob.theta_of(gains)
    _, _, dJ, dc = evaluate_checked(prob, theta)
    fJ, fc = central_fd(prob, theta, RK_H)
    check(f"pd rk dJ vs FD [{name}]", dJ, fJ, RK_TOL, RK_FLOOR, cols=prob.free)
    check(f"pd rk dc vs FD [{name}]", dc, fc, RK_TOL, RK_FLOOR, rows=prob.constraint_names, cols=prob.free)
    assert np.abs(fc[1]).max() > 1e-3, "y_min row should be active over 1 s"


@pytest.mark.parametrize("name", list(ADRC_POINTS))
def test_adrc_rk_gradient_and_jacobian_match_central_fd(name):
    """Independent truth: central FD (h = 1e-5) of a forward-only re-evaluation of J and c, for ADRC (7 free
    gains, all but b0) with RK4 (4 substeps) over 0.1 s at three bandwidth-family points (status ok).
    The y_min row is identically zero: y >= 0 during the first half period of the reference."""
    prob = problem("adrc", "rk", ADRC_HORIZON)
    gains = point_gains("adrc", name)
    assert_valid_point(prob, "adrc", gains)
    theta = prob.theta_of(gains)
    _, _, dJ, dc = evaluate_checked(prob, theta)
    fJ, fc = central_fd(prob, theta, RK_H)
    check(f"adrc rk dJ vs FD [{name}]", dJ, fJ, RK_TOL, RK_FLOOR, cols=prob.free)
    check(f"adrc rk dc vs FD [{name}]", dc, fc, RK_TOL, RK_FLOOR, rows=prob.constraint_names, cols=prob.free)


def test_adrc_table2_is_valid_with_cvodes_only():
    """Independent truth: the domain check of ``simulate`` (SPEC R8), with either integrator. With Table II
    the TD's first step asks for ~500 A. P1 then rides Ps and P2 rides Pr, within ~1 Pa with CVODES. RK4
    overshoots: with 4 substeps P1 exceeds Ps by 42 kPa at t = 2 ms (still 4 kPa with 16 substeps, 4 Pa with
    256). So Table II is a valid point only for CVODES, and only the CVODES test has it.
    With RK4 the clipped valve flow sqrt(max(Ps - P1, 0)) (R3) is evaluated next to its infinite-slope
    point. AD is then exact only within ~1e-9 in theta, and useless as a gradient. Measured with 4
    substeps: on 0.01 s, dJ/dtheta_Kp = -0.355 (AD) while central FD gives +0.03 at h = 1e-5 and reaches
    -0.355 only at h <= 1e-8; on 0.1 s |dJ| ~ 1e39. If the RK4 run becomes valid, this test fails, and
    Table II should join ADRC_POINTS."""
    rk = simulate("paper", "adrc", None, horizon=ADRC_HORIZON, integrator="rk", substeps=4)
    assert rk.status != "ok"
    assert rk.domain.pressure_event is not None and rk.domain.pressure_event.time_s <= 0.003
    cv = simulate("paper", "adrc", None, horizon=ADRC_HORIZON, integrator="cvodes", rtol=CV_RTOL, atol=CV_ATOL)
    assert cv.status == "ok", cv.summary()


# ------------------------------------------------------------------------------- CVODES: several directions
# CVODES computes dc with several sensitivity directions at once (2 for PD, 7 for ADRC), and dJ by one
# adjoint. casadi/casadi#4383 reports wrong Jacobians (O(1) relative) for >= 3 joint parameter directions
# unless quad_err_con is set. It would be caught here three ways, column by column:
#  (a) FD. The FD error is the integrator's non-smooth error eps divided by h, plus truncation O(h^2). At
#      rtol 1e-10, eps ~ 1e-9 in c (normalised) and h = 3e-4 gives ~3e-6 absolute in dc. So the tolerance is
#      1e-3 relative with floor 1e-2 (1e-5 absolute on small entries). Measured max rel error against h
#      (floor 1e-2):
#        PD:     h = 1e-3: 6.4e-6 | 3e-4: 2.4e-6 | 1e-4: 2.6e-6
#        ADRC:   h = 1e-3: 3.8e-4 | 3e-4: 3.2e-4 | 1e-4: 8.9e-4   (worst: wo500_wc1, P1_max/P2_min rows)
#        Table II: h = 1e-2: 1.6e-4 | 3e-3: 5.0e-4 | 1e-3: 1.2e-3 | 3e-4: 2.1e-3 (dJ). Here P1 and P2 ride Ps and
#        Pr within ~1 Pa, where sqrt(Ps - P1) is steep, so the integration error varies more with theta
#        (eps ~ 1e-7 mm in J). That needs a larger step: h = 1e-2 for this point.
#  (b) RK4 with 64 substeps: exact AD of another integrator. Its own error falls ~20x per halving of the
#      step (PD Kp45_Kd14, worst entry: rk16 9e-7, rk32 4e-8, rk64 2e-9 absolute). The CVODES sensitivities
#      at rtol 1e-10 differ from those at rtol 1e-12 by <= 5e-8 absolute in dc (<= 5e-7 in dJ, mm). So:
#      tolerance 1e-4, floor 1e-3. Measured: PD 2.1e-6, ADRC 1.4e-5. This check needs a valid RK4 run, so it
#      is skipped at Table II, where RK4 (even with 256 substeps) overshoots Ps.
#  (c) The Jacobian one column at a time, one forward direction per Function (jtimes). #4383 reports this
#      request as correct. Both sides are error-controlled CVODES sensitivities at rtol 1e-10, so they agree
#      to the same ~5e-8: tolerance 1e-4, floor 1e-3. Measured: PD 5.6e-7, ADRC 5.7e-6.
# The defect does not show here: dropping quad_err_con, fsens_err_con or both (by patching cvodes_options)
# leaves (a)-(c) at the integrator-tolerance level, not O(1).
CV_H, CV_FD_TOL, CV_FD_FLOOR = 3e-4, 1e-3, 1e-2
CV_H_AT = {"table2": 1e-2}
RK_REF_SUBSTEPS, CV_RK_TOL, CV_RK_FLOOR = 64, 1e-4, 1e-3
CV_1D_TOL, CV_1D_FLOOR = 1e-4, 1e-3


def _cvodes_case(controller: str, horizon: float, name: str) -> None:
    prob = problem(controller, "cvodes", horizon)
    gains = point_gains(controller, name)
    assert_valid_point(prob, controller, gains)
    theta = prob.theta_of(gains)
    _, _, dJ, dc = evaluate_checked(prob, theta)
    rows, cols = prob.constraint_names, prob.free
    # (a) FD, column by column
    fJ, fc = central_fd(prob, theta, CV_H_AT.get(name, CV_H))
    for k, col in enumerate(cols):
        check(f"{controller} cvodes dJ vs FD [{name}]", dJ[k], fJ[k], CV_FD_TOL, CV_FD_FLOOR, cols=[col])
        check(f"{controller} cvodes dc vs FD [{name}]", dc[:, k:k + 1], fc[:, k:k + 1], CV_FD_TOL, CV_FD_FLOOR,
              rows=rows, cols=[col])
    # (b) RK4 with many substeps, where its run is valid too
    rk_ref = problem(controller, "rk", horizon, RK_REF_SUBSTEPS)
    rk_ok = simulate(prob.scenario, controller, gains, integrator="rk", substeps=RK_REF_SUBSTEPS).status == "ok"
    assert rk_ok or name == "table2"
    if rk_ok:
        _, _, rJ, rc = rk_ref.evaluate(theta)
        check(f"{controller} cvodes dJ vs rk{RK_REF_SUBSTEPS} [{name}]", dJ, rJ, CV_RK_TOL, CV_RK_FLOOR, cols=cols)
        check(f"{controller} cvodes dc vs rk{RK_REF_SUBSTEPS} [{name}]", dc, rc, CV_RK_TOL, CV_RK_FLOOR, rows=rows,
              cols=cols)
    # (c) one direction at a time
    for k, f in enumerate(single_direction_functions(prob)):
        sJ, sc_ = f(theta)
        check(f"{controller} cvodes dJ vs 1-direction [{name}]", dJ[k], float(sJ), CV_1D_TOL, CV_1D_FLOOR,
              cols=[cols[k]])
        check(f"{controller} cvodes dc vs 1-direction [{name}]", dc[:, k:k + 1], np.array(sc_), CV_1D_TOL, CV_1D_FLOOR,
              rows=rows, cols=[cols[k]])


@pytest.mark.parametrize("name", list(PD_POINTS))
def test_pd_cvodes_jacobian_columns_match_fd_rk_and_single_directions(name):
    """Independent truths: central FD (h = 3e-4) of a forward-only re-evaluation, the RK4 loop with 64
    substeps (exact AD, another integrator), and single-direction forward sensitivities. PD, CVODES at
    rtol 1e-10, atol 1e-12, over 0.3 s, at the paper's gains and two other points (status ok)."""
    _cvodes_case("pd", PD_HORIZON_CV, name)


@pytest.mark.parametrize("name", ADRC_CV_POINTS)
def test_adrc_cvodes_jacobian_columns_match_fd_rk_and_single_directions(name):
    """Independent truths as for PD, with 7 parameter directions (the case of casadi#4383: >= 3 directions
    requested jointly). ADRC, CVODES at rtol 1e-10, atol 1e-12, over 0.1 s, at Table II (valid with CVODES; no
    RK4 comparison there, see test_adrc_table2_is_valid_with_cvodes_only) and three bandwidth-family points."""
    _cvodes_case("adrc", ADRC_HORIZON, name)


def test_project_cvodes_options_pass_the_issue_4383_reproduction():
    """Independent truth: the analytic answer of casadi#4383's reproduction. For x' = a(1-t) + b t + c t,
    x(0) = 0, x(1) = (a + b + c)/2, so d x(1)/d(a, b, c) = (0.5, 0.5, 0.5). It is run with the project's own
    ``cvodes_options``. Without quad_err_con, CasADi 3.8.2 returns (0.768, 0.232, 0.232) here."""
    t, x = ca.SX.sym("t"), ca.SX.sym("x")
    p = ca.SX.sym("p", 3)
    ode = {"t": t, "x": x, "p": p, "ode": p[0] * (1 - t) + p[1] * t + p[2] * t}
    F = ca.integrator("F", "cvodes", ode, 0.0, 1.0, cvodes_options(1e-12, 1e-12))
    P = ca.MX.sym("P", 3)
    xf = F(x0=0.0, p=P)["xf"]
    jac3 = np.array(ca.Function("j3", [P], [ca.jacobian(xf, P)])([1.0, 1.0, 1.0])).ravel()
    np.testing.assert_allclose(jac3, [0.5, 0.5, 0.5], rtol=1e-8)


# ------------------------------------------------------------------------------------------------- JIT
@pytest.mark.skipif(shutil.which("gcc") is None, reason="no gcc: the objective is never JIT-compiled")
def test_jit_compiled_function_matches_interpreted(tmp_path, monkeypatch):
    """Independent truth: the interpreted (compiled=False) evaluation of the same Function. The generated C
    must give the same J, c, dJ, dc to 1e-10 relative (floor 1e-10 for the exactly-zero y_min row). PD, RK4,
    0.3 s, at Kp = 20, Kd = 2. Runs in tmp_path in case the JIT writes into the cwd (the project now
    compiles in a private temporary directory; CasADi's default left jit_tmp* files there)."""
    monkeypatch.chdir(tmp_path)
    base = problem("pd", "rk", 0.3)
    jit = TuningProblem(base.scenario, base.cfg, base.free, base.nominal, compiled=True)
    theta = base.theta_of(point_gains("pd", "Kp20_Kd2"))
    a, b = base.evaluate(theta), jit.evaluate(theta)
    for label, x, y in zip(("J", "c", "dJ", "dc"), a, b):
        check(f"jit {label} vs interpreted", y, x, 1e-10, 1e-10)
