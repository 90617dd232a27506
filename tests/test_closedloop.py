"""Closed loop (R9-R11) against a second implementation: the conftest ODE written in plain Python, integrated by
scipy's solve_ivp restarted every sample with the current held."""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from ehss_sym import PlantParameters, Scenario, simulate
from ehss_sym.closedloop import LoopConfig, closed_loop, loop_sample
from ehss_sym.plant import parameter_vector

TS = 1e-3


def yd_grid(n, amp=math.pi / 4, Ts=TS):
    return amp * np.sin(2 * np.pi * np.arange(n + 1) * Ts)


def mae(y, yd):
    """SPEC section 4: (1/N) sum_{k=1..N} |yd(t_k) - y(t_k)|."""
    return float(np.mean(np.abs(yd[1:] - y[1:])))


def phase_lag(t, y, freq=1.0):
    """Delay of the fundamental of y behind sin(2 pi f t), from a least-squares fit y ~ a sin + b cos over a whole
    period: the SPEC's cross-correlation peak against the pure sinusoid y_d is exactly this delay."""
    w = 2 * np.pi * freq
    a, b = np.linalg.lstsq(np.c_[np.sin(w * t), np.cos(w * t)], y, rcond=None)[0]
    return math.atan2(-b, a) / w


@pytest.fixture(scope="module")
def ref_pd_1s(ref):
    X, cur, _ = ref.sampled_loop(ref.pd_law(2.0, 0.06), 1000)
    return X, cur


@pytest.fixture(scope="module")
def ref_pd_5s(ref):
    X, cur, _ = ref.sampled_loop(ref.pd_law(2.0, 0.06), 5000)
    return X, cur


# (integrator, options, tolerance on y [m]) -- the RK4 error at 4 substeps is ~1e-12 m here (see the order test:
# the error falls by 16x per halving, 3e-12 m at 4 substeps for stiffer gains); CVODES at rtol 1e-10 has a global
# error of a few times 1e-10 m on |y| < 0.8 m over 1000 restarts: 1e-8 m allows 10-100x accumulation.
INTEGRATOR_CASES = [("rk", {}, 1e-9), ("cvodes", dict(rtol=1e-10, atol=1e-12), 1e-8)]


@pytest.mark.parametrize("integrator, opts, ytol", INTEGRATOR_CASES)
def test_sampled_pd_1s_matches_scipy_reference(ref_pd_1s, integrator, opts, ytol):
    """Independent truth: the conftest sampled PD loop (DOP853, rtol 1e-11). MAE over k = 1..1000 to 1e-6
    relative (the brief's requirement; a missing disturbance already changes it by 4.4e-6), trajectory and
    currents sample by sample."""
    X, cur = ref_pd_1s
    r = simulate(controller="pd", horizon=1.0, integrator=integrator, **opts)
    assert r.status == "ok" and len(r.t) == 1001
    m_ref = mae(X[:, 0], yd_grid(1000))
    assert abs(r.metrics.mae_m / m_ref - 1) < 1e-6
    np.testing.assert_allclose(r.y, X[:, 0], rtol=0, atol=ytol)
    # currents: i = Kp e + Kd de/Ts, so a y error dy gives at most (Kp + 2 Kd/Ts) dy = 122 dy
    np.testing.assert_allclose(r.current, cur, rtol=0, atol=122 * ytol)
    # pressures ~1e6 Pa: CVODES rtol 1e-10 gives ~1e-4 Pa local, <= 1e-2 Pa global error; 1 Pa = 1e-6 relative
    np.testing.assert_allclose(r.P1, X[:, 2], rtol=0, atol=1.0)
    np.testing.assert_allclose(r.P2, X[:, 3], rtol=0, atol=1.0)


def test_paper_pd_5s_metrics_match_scipy_reference(ref_pd_5s):
    """Independent truth: the conftest reference over the paper's 5 s; MAE and steady MAE by the SPEC formulas on
    its samples, lag from a least-squares phase fit over the last period (rk default integrator)."""
    X, _ = ref_pd_5s
    r = simulate(controller="pd", integrator="rk")
    yd = yd_grid(5000)
    # RK4 y error ~1e-12 m against an MAE of 0.49 m: 1e-8 relative leaves 4 decades of margin
    assert r.metrics.mae_m == pytest.approx(mae(X[:, 0], yd), rel=1e-8)
    steady = float(np.mean(np.abs(yd[4001:] - X[4001:, 0])))   # last whole period: k = 4001..5000
    assert r.metrics.steady_mae_m == pytest.approx(steady, rel=1e-8)
    t = np.arange(5001) * TS
    # parabolic refinement of the cosine-shaped correlation has a bias O((w Ts)^2) of a sample ~ 4e-8 s: 1e-7 s
    assert abs(r.metrics.lag_s - phase_lag(t[4001:], X[4001:, 0])) < 1e-7
    assert r.metrics.max_abs_error_m == pytest.approx(np.max(np.abs(yd[1:] - X[1:, 0])), rel=1e-8)
    assert r.metrics.p1_max_pa == pytest.approx(np.max(X[:, 2]), rel=1e-8)


def test_paper_pd_5s_cvodes_and_rk_agree():
    """Independent truth: two different integrators of the same loop. RK4 (4 substeps) is ~1e-12 m from the exact
    solution (order test), so the difference is the CVODES global error at its default rtol = 1e-8, which for this
    stable loop stays O(10-100 rtol): MAE and steady MAE to 1e-6 relative, lag to 1e-6 s (1e-3 sample).
    Measured: MAE 7.8e-9, steady MAE 6.6e-9 relative, lag 1.9e-8 s."""
    a = simulate(controller="pd", integrator="rk")
    b = simulate(controller="pd", integrator="cvodes")
    assert a.status == b.status == "ok"
    assert a.metrics.mae_m == pytest.approx(b.metrics.mae_m, rel=1e-6)
    assert a.metrics.steady_mae_m == pytest.approx(b.metrics.steady_mae_m, rel=1e-6)
    assert abs(a.metrics.lag_s - b.metrics.lag_s) < 1e-6
    assert np.max(np.abs(a.y - b.y)) < 1e-6     # |y| < 0.8 m: 1e-6 m is ~100 rtol of y


def test_rk4_converges_with_order_four(ref):
    """Independent truth: the conftest reference at rtol 1e-13 (floor ~1e-13 m, below the RK4 errors 8e-10, 5e-11,
    3e-12 m at 1, 2, 4 substeps). Classical RK4 must show order ~4: error ratio ~16 per halving of the step.
    Measured orders 4.01, 4.005 on a 0.5 s PD run with Kp = 20, Kd = 0.5."""
    X, _, _ = ref.sampled_loop(ref.pd_law(20.0, 0.5), 500, rtol=1e-13, atol=(1e-16, 1e-15, 1e-8, 1e-8))
    errs = []
    for s in (1, 2, 4):
        r = simulate(controller="pd", gains=dict(Kp=20.0, Kd=0.5), horizon=0.5, integrator="rk", substeps=s)
        assert r.status == "ok"
        errs.append(np.max(np.abs(r.y - X[:, 0])))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 3.5) and np.all(orders < 4.5), (errs, orders)


def test_nondefault_plant_and_sampling_rate_match_reference(ref):
    """Independent truth: the conftest reference with m = 10 kg, beta = 1.5e7 Pa, Ps = 2.5 MPa and fs = 500 Hz
    (Ts = 2 ms enters the PD derivative and the hold). RK4 at h = 0.5 ms: error ~16x the 1 kHz case, ~1e-11 m;
    tolerance 1e-8 m."""
    P = dict(ref.TABLE1, m=10.0, beta=1.5e7, Ps=2.5e6)
    X, cur, _ = ref.sampled_loop(ref.pd_law(5.0, 0.1, Ts=2e-3), 250, Ts=2e-3, P=P)
    sc = Scenario(params=PlantParameters(m=10.0, beta=1.5e7, Ps=2.5e6), fs=500.0, horizon=0.5)
    r = simulate(sc, controller="pd", gains=dict(Kp=5.0, Kd=0.1), integrator="rk")
    assert len(r.t) == 251 and r.t[-1] == pytest.approx(0.5, abs=1e-12)
    np.testing.assert_allclose(r.y, X[:, 0], rtol=0, atol=1e-8)
    np.testing.assert_allclose(r.current, cur, rtol=0, atol=1e-8 * (5 + 2 * 0.1 / 2e-3))


@pytest.fixture(scope="module")
def ref_adrc_150ms(ref):
    # LSODA: the ADRC currents (~1e3 A) drive P1 to ~Ps where dQ/dP ~ i/sqrt(Ps - P1) makes the ODE stiff
    X, cur, _ = ref.sampled_loop(ref.adrc_law(), 150, method="LSODA")
    return X, cur


def test_sampled_adrc_matches_scipy_reference(ref_adrc_150ms):
    """Independent truth: the conftest sampled ADRC loop (R11, LSODA at rtol 1e-11; Radau agrees to 1e-9 m) over
    the first 150 ms of the Table II run. CVODES at rtol 1e-10: y to 1e-7 m (measured 1.3e-9 m), currents to 1e-6
    of max|i| (measured 7e-9)."""
    X, cur = ref_adrc_150ms
    r = simulate(controller="adrc", horizon=0.15, integrator="cvodes", rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(r.y, X[:, 0], rtol=0, atol=1e-7)
    np.testing.assert_allclose(r.current, cur, rtol=0, atol=1e-6 * np.max(np.abs(cur)))
    # the reference stays inside [Pr, Ps] (pressures tend to Ps from below), so the status must be ok
    assert X[:, 2:4].min() > 5e4 and X[:, 2:4].max() < 2e6
    assert r.status == "ok"


@pytest.mark.parametrize("mode", ["sampled", "continuous"])
def test_default_integrator_is_accurate_for_table2_adrc(ref, ref_adrc_150ms, mode):
    """Independent truth: the conftest references (sampled: R11 loop; continuous: Eqs. 14, 16, 17 as ODEs), whose
    pressures stay in [Pr, Ps]. The default integrator should match them to 1e-5 m (1 % of the paper's 12 mm MAE)
    and report the same status."""
    if mode == "sampled":
        X, _ = ref_adrc_150ms
    else:
        X = continuous_adrc_reference(ref, 0.15)
    assert X[:, 2:4].min() > 5e4 and X[:, 2:4].max() < 2e6
    # default integrator: cvodes, chosen because RK4 at 4 substeps is off by 7.5 mm (sampled) / 6.1 mm
    # (continuous) here and reports a spurious left_domain (P1 > Ps, P2 < 0)
    r = simulate(controller="adrc", horizon=0.15, mode=mode)
    assert np.max(np.abs(r.y - X[:, 0])) < 1e-5
    assert r.status == "ok"


def continuous_pd_reference(ref, T, Kp=2.0, Kd=0.06):
    def f(t, x):
        A, w = ref.AMP, 2 * math.pi
        i = Kp * (A * math.sin(w * t) - x[0]) + Kd * (A * w * math.cos(w * t) - x[1])
        return ref.rhs(t, x, i)
    n = int(round(T / TS))
    sol = solve_ivp(f, (0, T), ref.r7_state(), method="DOP853", rtol=1e-12, atol=np.array(ref.ATOL),
                    t_eval=np.arange(n + 1) * TS)
    assert sol.success
    return sol.y.T


def continuous_adrc_reference(ref, T):
    g = ref.TABLE2

    def f(t, X):
        v1, v2, z1, z2, z3 = X[4:]
        yd = ref.AMP * math.sin(2 * math.pi * t)
        i = g["Kp"] * (v1 - z1) + g["Kd"] * (v2 - z2) - z3 / g["b0"]
        e = z1 - X[0]
        return ref.rhs(t, X[:4], i) + [v2, -g["k1"] * (v1 - yd) - g["k2"] * v2, z2 - g["beta1"] * e,
                                       z3 - g["beta2"] * e + g["b0"] * i, -g["beta3"] * e]
    n = int(round(T / TS))
    sol = solve_ivp(f, (0, T), ref.r7_state() + [0.0] * 5, method="LSODA", rtol=1e-11,
                    atol=np.array(list(ref.ATOL) + [1e-14, 1e-12, 1e-14, 1e-12, 1e-10]), t_eval=np.arange(n + 1) * TS)
    assert sol.success
    return sol.y.T


@pytest.mark.parametrize("integrator, opts, ytol", INTEGRATOR_CASES)
def test_continuous_pd_matches_scipy_reference(ref, integrator, opts, ytol):
    """Independent truth: R9 continuous PD (i = Kp e + Kd (yd' - v)) integrated in one solve_ivp call (DOP853,
    rtol 1e-12) over 1 s. Tolerances as for the sampled loop (measured 1.3e-10 m rk, 2.3e-9 m cvodes)."""
    X = continuous_pd_reference(ref, 1.0)
    r = simulate(controller="pd", mode="continuous", horizon=1.0, integrator=integrator, **opts)
    np.testing.assert_allclose(r.y, X[:, 0], rtol=0, atol=ytol)
    assert abs(r.metrics.mae_m / mae(X[:, 0], yd_grid(1000)) - 1) < 1e-6


def test_continuous_adrc_matches_scipy_reference(ref):
    """Independent truth: Eqs. 14, 16, 17 as ODEs with the plant (LSODA, rtol 1e-11; Radau agrees) over 0.1 s.
    CVODES at rtol 1e-10: y to 1e-7 m (measured 2.9e-9), observer state z3 (~800) to 1e-6 relative (measured 2e-8)."""
    X = continuous_adrc_reference(ref, 0.1)
    r = simulate(controller="adrc", mode="continuous", horizon=0.1, integrator="cvodes", rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(r.y, X[:, 0], rtol=0, atol=1e-7)
    for j, name in enumerate(("v1", "v2", "z1", "z2", "z3")):
        want = X[:, 4 + j]
        np.testing.assert_allclose(r.controller_states[name], want, rtol=0, atol=1e-6 * np.max(np.abs(want)),
                                   err_msg=name)


@pytest.mark.parametrize("controller", ["pd", "adrc"])
def test_loop_sample_composes_to_closed_loop(controller):
    """Supplement (not independent of the package): stepping loop_sample by hand for 5 samples gives the
    mapaccum'd closed_loop columns (same Functions, so agreement to rounding, 1e-12 relative)."""
    sc = Scenario()
    cfg = LoopConfig(controller, "sampled", "rk", 1e-3, 5)
    g = [2.0, 0.06] if controller == "pd" else [1.0, 1e6, 2000.0, 300.0, 3e4, 1e6, 2500.0, 100.0]
    X0 = list(sc.initial_state()) + ([0.0] if controller == "pd" else [0.0] * 6)
    p = parameter_vector(sc)
    Xall, iall = closed_loop(cfg)(X0, g, p)
    Xall, iall = np.array(Xall), np.array(iall).ravel()
    x = np.array(X0)
    for k in range(5):
        xn, ik = loop_sample(cfg)(x, k * 1e-3, g, p)
        x = np.array(xn).ravel()
        np.testing.assert_allclose(x, Xall[:, k], rtol=1e-12, atol=1e-300)
        assert float(ik) == pytest.approx(iall[k], rel=1e-12, abs=1e-300)
