"""Validity domain and run status (SPEC section 2, R8)."""
import json
import math

import numpy as np
import pytest

from ehss_sym import Scenario, simulate
from ehss_sym.domain import check_domain

TS = 1e-3
STROKE = 1.15e-4 / 1.77e-4          # V0/A1 by hand, 0.649718 m
PR, PS = 0.5e5, 2e6
NAMES = ("y", "v", "P1", "P2")

# --------------------------------------------------------------------------------------------------------------
# (a) a chamber volume reaches zero: 'invalid', right chamber, right time
# --------------------------------------------------------------------------------------------------------------

RK_ADRC_REASON = ("default RK4 is inaccurate on the Table II ADRC loop (see test_closedloop): it puts the V2/V1 "
                  "crossing at 0.1620/0.1718 s, two samples before the true 0.16332/0.17386 s")
CROSSING_CASES = [
    # controller, gains, y_d amplitude, integrator options, reference solver, chamber
    pytest.param("adrc", None, math.pi / 4, dict(integrator="cvodes", rtol=1e-10, atol=1e-12), "LSODA", "V2",
                 id="adrc-table2-up-cvodes"),
    pytest.param("adrc", None, -math.pi / 4, dict(integrator="cvodes", rtol=1e-10, atol=1e-12), "LSODA", "V1",
                 id="adrc-table2-down-cvodes"),
    pytest.param("pd", dict(Kp=50.0, Kd=0.5), math.pi / 4, dict(integrator="rk"), "DOP853", "V2", id="pd-50-up-rk"),
    pytest.param("pd", dict(Kp=50.0, Kd=0.5), -math.pi / 4, dict(integrator="rk"), "DOP853", "V1",
                 id="pd-50-down-rk"),
    pytest.param("adrc", None, math.pi / 4, dict(), "LSODA", "V2", id="adrc-table2-up-default-cvodes"),
    pytest.param("adrc", None, math.pi / 4, dict(integrator="rk"), "LSODA", "V2", id="adrc-table2-up-rk",
                 marks=pytest.mark.xfail(strict=True, reason=RK_ADRC_REASON)),
]

_ref_cache = {}


def crossing_reference(ref, controller, gains, amp, method):
    """The conftest sampled loop run until |y| = (1 - 1e-6)*V0/A1 (event located by solve_ivp)."""
    key = (controller, tuple(sorted((gains or {}).items())), amp, method)
    if key not in _ref_cache:
        law = ref.pd_law(gains["Kp"], gains["Kd"]) if controller == "pd" else ref.adrc_law()
        X, cur, t_cross = ref.sampled_loop(law, 400, amp=amp, method=method, stroke_event=True)
        assert t_cross is not None
        # the event sits 1e-6*stroke = 6.5e-7 m before the wall; at |v| > 1 m/s that is < 1e-6 s, far below the
        # tolerances this time is used with (1 sample, 5e-5 s), so t_cross is taken as the wall crossing
        assert abs(X[-1, 1]) > 1.0
        _ref_cache[key] = (X, cur, t_cross)
    return _ref_cache[key]


@pytest.mark.parametrize("controller, gains, amp, opts, method, chamber", CROSSING_CASES)
def test_chamber_volume_zero_is_invalid_at_the_right_sample(ref, controller, gains, amp, opts, method, chamber):
    """Independent truth: the conftest loop with a solve_ivp event at the stroke gives the crossing time t*.
    The run must stop 'invalid' on the chamber that vanishes (V2 for y > 0, V1 for y < 0), at the first sample
    t_k >= t*, keep only the samples before it (matching the reference to 1e-6 m) and compute its MAE from them."""
    X, _, t_true = crossing_reference(ref, controller, gains, amp, method)
    k_true = math.ceil(t_true / TS)
    assert 1e-3 < k_true - t_true / TS < 1 - 1e-3        # well posed: t* is not on a sample boundary
    r = simulate(Scenario(yd_amplitude=amp), controller=controller, gains=gains, **opts)
    ev = r.domain.event
    assert r.status == "invalid"
    assert ev.kind == "chamber_volume" and ev.quantity == chamber
    assert ev.bound == pytest.approx(math.copysign(STROKE, amp), rel=1e-12)
    assert r.domain.stop_index == k_true and len(r.t) == k_true and len(r.current) == k_true
    assert r.domain.stop_time_s == pytest.approx(k_true * TS, abs=1e-12)
    assert (k_true - 1) * TS < ev.time_s <= k_true * TS + 1e-12
    # valid part of the run against the reference (measured <= 1.4e-9 m for these integrators)
    assert len(X) == k_true
    np.testing.assert_allclose(r.y, X[:, 0], rtol=0, atol=1e-6)
    # R8: no metric from samples past the stop -> MAE over k = 1..k_true-1 of the reference samples
    yd = amp * np.sin(2 * np.pi * np.arange(k_true) * TS)
    assert r.metrics.mae_m == pytest.approx(np.mean(np.abs(yd[1:] - X[1:, 0])), rel=1e-6)
    assert r.metrics.steady_mae_m is None and r.metrics.lag_s is None
    assert json.dumps(r.as_dict(), allow_nan=False)


@pytest.mark.parametrize("controller, gains, amp, opts, method, chamber", CROSSING_CASES[:4])
def test_chamber_crossing_time_is_interpolated(ref, controller, gains, amp, opts, method, chamber):
    """Independent truth: the solve_ivp event time t*. The DomainEvent documents an 'interpolated crossing of the
    stroke'; any first-order interpolation over one sample has an error <= a*Ts^2/(2|v|) with |a| <= Ps*A1/m =
    51 m/s^2 and |v| > 1.8 m/s at the wall here, i.e. < 1.5e-5 s: tolerance 5e-5 s (5 % of a sample)."""
    _, _, t_true = crossing_reference(ref, controller, gains, amp, method)
    r = simulate(Scenario(yd_amplitude=amp), controller=controller, gains=gains, **opts)
    assert abs(r.domain.event.time_s - t_true) < 5e-5


# --------------------------------------------------------------------------------------------------------------
# (b) a pressure leaves [Pr, Ps]: 'left_domain', the run goes on
# --------------------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("amp, name", [(0.3, "P2"), (-0.3, "P1")])
def test_pressure_excursion_reports_left_domain(ref, amp, name):
    """Independent truth: the conftest loop (PD Kp = 100, Kd = 1, |y_d| = 0.3 m, 1 s): the first sample where a
    pressure is outside [Pr, Ps], which pressure, and its extreme; also checked on the run's own arrays."""
    X, _, _ = ref.sampled_loop(ref.pd_law(100.0, 1.0), 1000, amp=amp)
    first = {}
    for col, pname in ((2, "P1"), (3, "P2")):
        out = (X[:, col] < PR) | (X[:, col] > PS)
        if out.any():
            first[pname] = int(np.argmax(out))
    assert first, "reference never leaves the domain: test set-up is wrong"
    k = min(first.values())
    assert min(first, key=first.get) == name
    P = X[:, 2 if name == "P1" else 3]
    above = P[k] > PS
    # well posed: the pressure is > 100 Pa from the bound at k-1 and k; CVODES at rtol 1e-10 is ~0.1 Pa off
    bound = PS if above else PR
    assert abs(P[k] - bound) > 100 and abs(P[k - 1] - bound) > 100
    extreme = P.max() if above else P.min()

    r = simulate(Scenario(yd_amplitude=amp), controller="pd", gains=dict(Kp=100.0, Kd=1.0), horizon=1.0,
                 integrator="cvodes", rtol=1e-10, atol=1e-12)
    ev = r.domain.pressure_event
    assert r.status == "left_domain" and r.domain.event == ev
    assert r.domain.stop_index is None and len(r.t) == 1001          # the run continues
    assert ev.kind == "pressure" and ev.quantity == name and ev.bound == bound
    assert ev.time_s == pytest.approx(k * TS, abs=1e-12)
    # extreme ~2e6 Pa, CVODES error <~1 Pa: 1e-6 relative
    assert ev.value == pytest.approx(extreme, rel=1e-6)
    # the same first sample seen on the returned arrays
    Pr_run = r.P1 if name == "P1" else r.P2
    assert int(np.argmax((Pr_run < PR) | (Pr_run > PS))) == k
    yd = amp * np.sin(2 * np.pi * np.arange(1001) * TS)
    assert r.metrics.mae_m == pytest.approx(np.mean(np.abs(yd[1:] - X[1:, 0])), rel=1e-6)


# --------------------------------------------------------------------------------------------------------------
# (c) check_domain on synthetic arrays
# --------------------------------------------------------------------------------------------------------------

def synthetic(n=8):
    t = np.arange(n) * TS
    X = np.zeros((n, 4))
    X[:, 0] = np.linspace(0.0, 0.1, n)
    X[:, 2], X[:, 3] = 1.0e6, 1.2e6
    return t, X


def test_check_domain_ok():
    """Independent truth: y well inside the stroke, pressures inside [Pr, Ps], P exactly on a bound is inside."""
    t, X = synthetic()
    X[3, 2], X[4, 3] = PR, PS
    rep = check_domain(t, X, NAMES, STROKE, PR, PS)
    assert rep.status == "ok" and rep.stop_index is None and rep.event is None and rep.pressure_event is None


def test_check_domain_nan_row_is_diverged():
    """Independent truth: a NaN in P2 at row 3 (t = 3 ms) -> 'diverged' at 3 ms, first unusable sample 3."""
    t, X = synthetic()
    X[3, 3] = np.nan
    X[5:, 0] = np.inf
    rep = check_domain(t, X, NAMES, STROKE, PR, PS)
    assert rep.status == "diverged" and rep.stop_index == 3
    assert rep.event.kind == "non_finite" and rep.event.quantity == "P2"
    assert rep.event.time_s == pytest.approx(3e-3) and rep.stop_time_s == pytest.approx(3e-3)


@pytest.mark.parametrize("sign, chamber", [(1.0, "V2"), (-1.0, "V1")])
def test_check_domain_stroke_crossing_is_invalid_with_interpolated_time(sign, chamber):
    """Independent truth: uniform motion y_k = 0.15*k m, v = 150 m/s (consistent samples, so interpolating y or
    extrapolating with v give the same answer): |y| = 0.60 at 4 ms and 0.75 at 5 ms, and by hand |y| = V0/A1 at
    t = 4e-3 + (0.649718 - 0.6)/0.15*1e-3 = 4.33145e-3 s. Chamber V2 for y > 0, V1 for y < 0."""
    t, X = synthetic()
    X[:, 0] = sign * 0.15 * np.arange(8)
    X[:, 1] = sign * 150.0
    X[6, 2] = PS + 1e5           # a pressure excursion after the stop must not be reported
    rep = check_domain(t, X, NAMES, STROKE, PR, PS)
    assert rep.status == "invalid" and rep.stop_index == 5 and rep.stop_time_s == pytest.approx(5e-3)
    ev = rep.event
    assert ev.kind == "chamber_volume" and ev.quantity == chamber
    assert ev.time_s == pytest.approx(4e-3 + (STROKE - 0.6) / 0.15 * 1e-3, rel=1e-12)
    assert ev.bound == pytest.approx(sign * STROKE) and ev.value == pytest.approx(sign * 0.75)
    assert rep.pressure_event is None


def test_check_domain_y_exactly_at_stroke_is_invalid():
    """Independent truth: SPEC 2, V <= 0 is invalid, so |y| = V0/A1 exactly already counts (crossing time t_k)."""
    t, X = synthetic()
    X[5, 0] = STROKE
    rep = check_domain(t, X, NAMES, STROKE, PR, PS)
    assert rep.status == "invalid" and rep.stop_index == 5
    assert rep.event.time_s == pytest.approx(5e-3, rel=1e-12)


def test_check_domain_pressure_excursion_first_time_and_extreme():
    """Independent truth: P1 > Ps from row 4 (extreme Ps + 3e5 at row 6), P2 < Pr from row 2 (extreme Pr - 2e4 at
    row 3): first excursion is P2 at 2 ms with value min(P2) = 3e4 Pa; the run is not stopped."""
    t, X = synthetic()
    X[4:, 2] = [PS + 1e5, PS + 2e5, PS + 3e5, PS + 1e4]
    X[2:4, 3] = [PR - 1e4, PR - 2e4]
    rep = check_domain(t, X, NAMES, STROKE, PR, PS)
    assert rep.status == "left_domain" and rep.stop_index is None and rep.stop_time_s is None
    ev = rep.pressure_event
    assert rep.event == ev and ev.kind == "pressure" and ev.quantity == "P2"
    assert ev.time_s == pytest.approx(2e-3) and ev.bound == PR and ev.value == pytest.approx(PR - 2e4)
    # without the P2 excursion the P1 one is first, with its maximum
    X[2:4, 3] = 1.2e6
    ev = check_domain(t, X, NAMES, STROKE, PR, PS).pressure_event
    assert ev.quantity == "P1" and ev.time_s == pytest.approx(4e-3) and ev.bound == PS
    assert ev.value == pytest.approx(PS + 3e5)


def test_check_domain_precedence_first_stop_wins():
    """Independent truth: R8, the run stops at the first of (non-finite, volume zero); a later event is ignored."""
    t, X = synthetic()
    X[2, 1] = np.nan
    X[4:, 0] = 0.7
    rep = check_domain(t, X, NAMES, STROKE, PR, PS)
    assert rep.status == "diverged" and rep.stop_index == 2
    t, X = synthetic()
    X[2:, 0] = 0.7
    X[4, 1] = np.nan
    rep = check_domain(t, X, NAMES, STROKE, PR, PS)
    assert rep.status == "invalid" and rep.stop_index == 2 and rep.event.quantity == "V2"


def test_check_domain_integrator_failure_is_diverged():
    """Independent truth: a failure while advancing from sample 3 means rows 0..3 exist and row 4 does not."""
    t, X = synthetic(4)
    rep = check_domain(t, X, NAMES, STROKE, PR, PS, failure=(3, "CV_TOO_MUCH_WORK"))
    assert rep.status == "diverged" and rep.stop_index == 4
    assert rep.event.kind == "integrator_failure" and rep.event.time_s == pytest.approx(3e-3)
    assert "CV_TOO_MUCH_WORK" in rep.event.message


# --------------------------------------------------------------------------------------------------------------
# (d) gains that blow up: 'diverged' or 'invalid', never a NaN
# --------------------------------------------------------------------------------------------------------------

BLOWUP_CASES = [
    ("pd", dict(Kd=1e3), "rk", {"invalid"}),                 # i = Kd*de/Ts ~ 5e3 A: chamber hit within 0.2 s
    ("pd", dict(Kd=1e3), "cvodes", {"invalid"}),
    ("pd", dict(Kd=1e300), "rk", {"diverged"}),              # i_1 = 1e300*e_1/Ts ~ 5e300 A overflows the state
    ("adrc", dict(Kd=1e5), "cvodes", {"diverged"}),          # CVODES gives up (CV_TOO_MUCH_WORK) in sample 1
    ("adrc", dict(Kd=1e200), "rk", {"diverged", "invalid"}),
]


@pytest.mark.parametrize("controller, gains, integrator, statuses", BLOWUP_CASES)
def test_blowing_up_gains_stop_cleanly_without_nan(controller, gains, integrator, statuses):
    """Independent truth: R8, such a run ends 'diverged' or 'invalid'; every number in as_dict() is finite
    (json.dumps with allow_nan=False), the arrays hold only the valid samples, and the MAE is the mean over
    samples 1..K-1 of those arrays."""
    r = simulate(controller=controller, gains=gains, integrator=integrator)
    assert r.status in statuses
    d = r.as_dict()
    json.dumps(d, allow_nan=False)
    for arr in (r.t, r.y, r.v, r.P1, r.P2, r.current, *r.controller_states.values()):
        assert np.all(np.isfinite(arr))
    K = r.domain.stop_index
    assert K is not None and len(r.t) == K and K < 5001
    assert r.metrics.mae_m == pytest.approx(np.mean(np.abs(r.y_d[1:] - r.y[1:])), rel=1e-12)
    if controller == "pd" and gains.get("Kd") == 1e300:
        # by hand: e_0 = 0, e_1 = yd(1 ms) - y(1 ms), i_1 = Kp e_1 + Kd (e_1 - e_0)/Ts
        e1 = math.pi / 4 * math.sin(2 * math.pi * 1e-3) - r.y[1]
        assert r.current[1] == pytest.approx(2.0 * e1 + 1e300 * e1 / 1e-3, rel=1e-12)
        assert r.domain.event.kind == "non_finite"


def test_integrator_failure_reports_a_stop_time():
    """Independent truth: R8 says a diverged run 'says when'. CVODES fails advancing from t_1 = 1 ms here, so
    samples 0 and 1 exist and the first unusable sample is t_2 = 2 ms: the stop time must be that number (as for
    every other stop, stop_time_s = t[stop_index]), also in as_dict() and the summary."""
    r = simulate(controller="adrc", gains=dict(Kd=1e5), integrator="cvodes", horizon=0.05)
    assert r.status == "diverged" and r.domain.event.kind == "integrator_failure"
    assert r.domain.event.time_s == pytest.approx(1e-3, abs=1e-12)
    assert r.domain.stop_index == 2 and len(r.t) == 2
    assert r.domain.stop_time_s == pytest.approx(2e-3, abs=1e-12)
    assert r.as_dict()["stop_time_s"] == pytest.approx(2e-3, abs=1e-12)
    assert "None" not in r.summary()


def test_domain_margins_of_a_run_that_stops_and_of_one_that_stays_inside():
    """Table II stops `invalid` when |y| reaches V0/A1: its last valid sample is within one sample's
    travel (|v| Ts) of the stroke, and V = A1 times that margin (R2). An `ok` run's pressure margin
    is positive (the issue's fields of ``simulate --json``)."""
    from ehss_sym import simulate

    r = simulate("paper", "adrc")
    assert r.status == "invalid"
    m = r.domain_margins()
    assert 0 < m["stroke_margin_m"] <= abs(r.v[-1]) * r.scenario.Ts * 1.5
    par = r.scenario.params  # Eq. 4: V1 = V0 + A1 y, V2 = V0 - A1 y at every valid sample
    v_min = min(np.min(par.V0 + par.A1 * r.y), np.min(par.V0 - par.A1 * r.y))
    assert m["min_chamber_volume_m3"] == pytest.approx(v_min, rel=1e-9)
    assert 0 < m["min_chamber_volume_m3"] < 1.5 * par.A1 * abs(r.v[-1]) * r.scenario.Ts
    ok = simulate("paper", "pd", integrator="rk")
    assert ok.status == "ok" and ok.domain_margins()["pressure_margin_pa"] > 0
    d = ok.as_dict()
    for key in ("max_abs_y_m", "stroke_margin_m", "min_chamber_volume_m3", "pressure_margin_pa"):
        assert key in d and d[key] is not None
