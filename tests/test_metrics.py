"""Metrics of SPEC section 4 on synthetic arrays with closed-form answers."""
import math

import numpy as np
import pytest

from ehss_sym import simulate
from ehss_sym.metrics import compute_metrics, lag

TS = 1e-3
A = math.pi / 4
W = 2 * math.pi
STROKE = 1.15e-4 / 1.77e-4


def yd_of(t):
    return A * np.sin(W * t)


def last_period(n_total=5001, period=1000):
    return np.arange(n_total - period, n_total) * TS


# Over a whole period the correlation sum_k y_d(t_k - tau) y_d(t_k - l Ts) is exactly (n A^2/2) cos(w (l Ts - tau)),
# a cosine in l with phase step theta = w Ts = 6.3e-3 rad. A parabola through 3 samples of a cosine misplaces the
# peak by O(theta^2/24) of a sample ~ 2e-6 sample = 2e-9 s: tolerance 1e-8 s (far inside the brief's 0.05 ms).
LAG_TOL = 1e-8


@pytest.mark.parametrize("tau", [1.3e-3, 0.3e-3, 2.0e-3, 7.77e-3])
def test_lag_recovers_a_pure_delay(tau):
    """Independent truth: y(t) = y_d(t - tau) over the last whole period has lag tau by construction."""
    t = last_period()
    assert lag(t, yd_of(t - tau), yd_of, TS) == pytest.approx(tau, abs=LAG_TOL)


def test_lag_ignores_gain_and_offset():
    """Independent truth: y = 0.8*y_d(t - 1.3 ms) + 0.01; a constant has zero correlation with a whole period of
    the sinusoid and a gain only scales the correlation, so the lag is still 1.3 ms."""
    t = last_period()
    assert lag(t, 0.8 * yd_of(t - 1.3e-3) + 0.01, yd_of, TS) == pytest.approx(1.3e-3, abs=LAG_TOL)


def test_lag_is_never_negative():
    """Independent truth: SPEC 4 defines tau >= 0; a signal leading by 2 ms gives 0, and y = y_d gives 0."""
    t = last_period()
    assert lag(t, yd_of(t + 2e-3), yd_of, TS) == 0.0
    assert lag(t, yd_of(t), yd_of, TS) == pytest.approx(0.0, abs=LAG_TOL)


def metrics_for(y, yd=None, n_total=5001, stop_index=None, current=None, P1=None, P2=None):
    t = np.arange(n_total) * TS
    yd = yd_of(t) if yd is None else yd
    current = np.zeros(n_total - 1) if current is None else current
    P1 = np.full(n_total, 1e6) if P1 is None else P1
    P2 = np.full(n_total, 1e6) if P2 is None else P2
    return compute_metrics(t, y, yd, current, P1, P2, stop_index, 1000, yd_of, TS)


def test_mae_of_zero_output_closed_form():
    """Independent truth: for y = 0 over 5 whole periods of n = 1000 samples, sum_{k=1..n} |sin(2 pi k/n)| =
    2 cot(pi/n) (n even), so MAE = steady MAE = A*2*cot(pi/n)/n = 0.49999... m (close to 2A/pi = 0.5)."""
    n = 1000
    expect = A * 2 / math.tan(math.pi / n) / n
    m = metrics_for(np.zeros(5001))
    # mean of 5000 terms of size ~0.5: rounding ~1e-16*sqrt(5000) relative; 1e-12 is generous
    assert m.mae_m == pytest.approx(expect, rel=1e-12)
    assert m.steady_mae_m == pytest.approx(expect, rel=1e-12)
    assert m.max_abs_error_m == pytest.approx(A, rel=1e-12)    # |sin| = 1 at k = 250 (t = 0.25 s)
    assert m.mae_mm == pytest.approx(1e3 * expect, rel=1e-12)


def test_mae_sums_k_from_1_to_n_by_hand():
    """Independent truth: hand sum on 4 samples, errors at k = 1..3 are 0.5, 0.5, 1.0 -> MAE = 2/3; the error of
    5 at k = 0 must not count (SPEC 4: k = 1..N)."""
    yd = np.array([0.0, 1.0, 2.0, 3.0])
    y = np.array([5.0, 0.5, 2.5, 2.0])
    m = metrics_for(y, yd=yd, n_total=4)
    assert m.mae_m == pytest.approx(2.0 / 3.0, rel=1e-15)
    assert m.max_abs_error_m == 1.0
    assert m.steady_mae_m is None and m.lag_s is None        # no whole period in 3 samples


def test_steady_mae_uses_exactly_the_last_period():
    """Independent truth: error 0.01 m at k = 1..4000 and 0.05 m at k = 4001..5000 (the last whole period):
    MAE = (4000*0.01 + 1000*0.05)/5000 = 0.018 m and steady MAE = 0.05 m (a window shifted by one sample would
    give 0.04996)."""
    t = np.arange(5001) * TS
    err = np.where(np.arange(5001) > 4000, 0.05, 0.01)
    m = metrics_for(yd_of(t) - err)
    assert m.mae_m == pytest.approx(0.018, rel=1e-12)
    assert m.steady_mae_m == pytest.approx(0.05, rel=1e-12)


def test_compute_metrics_lag_of_a_delayed_run():
    """Independent truth: a whole synthetic run y(t) = y_d(t - 1.3 ms); its lag over the last period is 1.3 ms."""
    t = np.arange(5001) * TS
    m = metrics_for(yd_of(t - 1.3e-3))
    assert m.lag_s == pytest.approx(1.3e-3, abs=LAG_TOL)
    assert m.lag_ms == pytest.approx(1.3, abs=1e3 * LAG_TOL)


def test_stopped_run_uses_only_samples_before_the_stop():
    """Independent truth: R8, with stop_index = 3 only k = 1, 2 count (errors 0.1, 0.3 -> MAE 0.2), the currents
    i_0..i_2 and the pressures of samples 0..2; no steady MAE or lag for a run that did not finish."""
    n = 6
    yd = np.zeros(n)
    y = np.array([0.0, 0.1, -0.3, 9.0, np.nan, np.nan])
    cur = np.array([1.0, -2.0, 3.0, 100.0, 200.0])
    P1 = np.array([1.0e6, 1.1e6, 0.9e6, 9e9, np.nan, np.nan])
    P2 = np.array([1.0e6, 1.2e6, 0.8e6, -9e9, np.nan, np.nan])
    m = metrics_for(y, yd=yd, n_total=n, stop_index=3, current=cur, P1=P1, P2=P2)
    assert m.mae_m == pytest.approx(0.2, rel=1e-15) and m.max_abs_error_m == pytest.approx(0.3)
    assert m.max_abs_current == 3.0
    assert (m.p1_min_pa, m.p1_max_pa, m.p2_min_pa, m.p2_max_pa) == (0.9e6, 1.1e6, 0.8e6, 1.2e6)
    assert m.steady_mae_m is None and m.lag_s is None


def test_an_mae_that_overflows_in_millimetres_is_none():
    """|e| = 1e307 m: the MAE in metres is a float, 1e3 times it is not: mae_mm is None, never inf."""
    n = 3
    m = metrics_for(np.zeros(n), yd=np.full(n, 1e307), n_total=n, stop_index=None, current=np.zeros(n - 1),
                    P1=np.ones(n), P2=np.ones(n))
    assert m.mae_m == pytest.approx(1e307) and m.mae_mm is None


def test_a_run_stopped_at_its_first_sample_has_no_numbers():
    """stop_index = 0 (the state was outside the domain at t_0): no sample counts, so every metric is None
    (not NaN, and no reduction over an empty array)."""
    n = 4
    nan = np.full(n, np.nan)
    m = metrics_for(nan, yd=np.zeros(n), n_total=n, stop_index=0, current=np.ones(n - 1), P1=nan, P2=nan)
    assert (m.mae_m, m.max_abs_error_m, m.max_abs_current) == (None, None, None)
    assert (m.p1_min_pa, m.p1_max_pa, m.p2_min_pa, m.p2_max_pa) == (None, None, None, None)


def test_peak_clipping_lower_bound_on_mae():
    """Independent truth: SPEC 2 note, |y| < V0/A1 in a valid run, so |y_d - y| >= |y_d| - V0/A1 wherever
    |y_d| > V0/A1. Closed form over a period: (2 A cos(th) - s (pi - 2 th))/pi with sin(th) = s/A, = 34.149 mm
    (SPEC: 34.15 mm). A finished PD run must respect the sample-wise bound."""
    s = STROKE
    th = math.asin(s / A)
    bound = (2 * A * math.cos(th) - s * (math.pi - 2 * th)) / math.pi
    assert bound == pytest.approx(34.15e-3, abs=0.005e-3)
    r = simulate(controller="pd", gains=dict(Kp=20.0, Kd=0.5), horizon=2.0)
    assert r.status == "ok"
    sample_bound = np.mean(np.maximum(np.abs(r.y_d[1:]) - s, 0.0))
    # the sampled mean differs from the integral by 2e-5 relative here (kinks of max(., 0) where |y_d| = s): 1e-4
    assert sample_bound == pytest.approx(bound, rel=1e-4)
    assert r.metrics.mae_m >= sample_bound
    assert np.all(np.abs(r.y) < s)
