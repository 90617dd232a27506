"""PD (R10) and ADRC (R11, R12) samples and flows against hand computations."""
import math

import numpy as np
import pytest

from ehss_sym import ADRCGains, PDGains, Scenario, simulate
from ehss_sym.controllers import controller_flow, controller_step, initial_controller_state
from ehss_sym.gains import GAIN_NAMES

# Tolerance for single hand-computed samples: identical arithmetic in a different order, so a few ulps of the
# largest term (the ADRC currents ~1e3 are sums of terms ~1e3): 1e-12 relative.
RTOL = 1e-12

DISTINCT_ADRC = dict(b0=2.0, k1=9e5, k2=1800.0, beta1=250.0, beta2=2.5e4, beta3=8e5, Kp=2000.0, Kd=90.0)


def gvec(controller, values):
    return [values[name] for name in GAIN_NAMES[controller]]


def step(controller, c, y, yd, g, Ts):
    c_next, i = controller_step(controller)(c, y, yd, g, Ts)
    return np.array(c_next).ravel(), float(i)


def test_gain_names_order_matches_spec():
    """Independent truth: SPEC section 6 lists the gains in this order."""
    assert GAIN_NAMES["pd"] == ("Kp", "Kd")
    assert GAIN_NAMES["adrc"] == ("b0", "k1", "k2", "beta1", "beta2", "beta3", "Kp", "Kd")


def test_default_gains_are_paper_values_and_gao_parameterisation():
    """Independent truth: SPEC R10/R11 values, and the bandwidth parameterisation of the SPEC note:
    ESO (3 w_o, 3 w_o^2, w_o^3) with w_o = 100, law (w_c^2, 2 w_c) with w_c = 50, TD (w^2, 2 w) with w = 1000."""
    assert (PDGains().Kp, PDGains().Kd) == (2.0, 0.06)
    g = ADRCGains()
    wo, wc, wt = 100.0, 50.0, 1000.0
    assert (g.beta1, g.beta2, g.beta3) == (3 * wo, 3 * wo**2, wo**3)
    assert (g.Kp, g.Kd) == (wc**2, 2 * wc)
    assert (g.k1, g.k2) == (wt**2, 2 * wt)
    assert g.b0 == 1.0


def test_pd_sample_by_hand():
    """Independent truth: R10 by hand, e = 0.25 - 0.1 = 0.15, e_prev = 0.03:
    i = 3*0.15 + 0.05*(0.15 - 0.03)/1e-3 = 0.45 + 6 = 6.45 (and 0.45 + 3 = 3.45 at Ts = 2 ms)."""
    c, i = step("pd", [0.03], 0.1, 0.25, [3.0, 0.05], 1e-3)
    assert i == pytest.approx(6.45, rel=RTOL)
    assert c == pytest.approx([0.15], rel=RTOL)
    _, i2 = step("pd", [0.03], 0.1, 0.25, [3.0, 0.05], 2e-3)
    assert i2 == pytest.approx(3.45, rel=RTOL)


def test_pd_first_current_is_kp_times_e0():
    """Independent truth: R10's e_{-1} = e_0 makes the derivative term vanish at k = 0, so i_0 = Kp*e_0."""
    c0 = initial_controller_state("pd", "sampled", 0.02, 0.1)
    assert c0 == pytest.approx([0.08], rel=RTOL)
    _, i = step("pd", c0, 0.02, 0.1, [2.0, 0.06], 1e-3)
    assert i == pytest.approx(2.0 * 0.08, rel=RTOL)
    # through simulate: y0 = 0.1, yd(0) = 0, so i_0 = 2*(0 - 0.1) = -0.2 exactly
    r = simulate(Scenario(y0=0.1), controller="pd", horizon=0.01)
    assert r.current[0] == pytest.approx(-0.2, rel=RTOL)


def test_adrc_sample_by_hand_table2():
    """Independent truth: R11 by hand with Table II from c = (v1, v2, z1, z2, z3, i_prev) =
    (0.1, 2, 0.09, 1.5, -3, 0.4), y = 0.095, yd = 0.12, Ts = 1 ms:
    TD v1 = 0.102, v2 = 2 + 1e-3*(2e4 - 4e3) = 18; ESO e = -0.005, z1 = 0.093, z2 = 1.5 + 1e-3*(-3 + 150 + 0.4)
    = 1.6474, z3 = -3 + 5 = 2; law i = 2500*0.009 + 100*(18 - 1.6474) - 2 = 1655.76."""
    g = gvec("adrc", dict(b0=1.0, k1=1e6, k2=2000.0, beta1=300.0, beta2=3e4, beta3=1e6, Kp=2500.0, Kd=100.0))
    c, i = step("adrc", [0.1, 2.0, 0.09, 1.5, -3.0, 0.4], 0.095, 0.12, g, 1e-3)
    assert i == pytest.approx(1655.76, rel=RTOL)
    np.testing.assert_allclose(c, [0.102, 18.0, 0.093, 1.6474, 2.0, 1655.76], rtol=RTOL)


def test_adrc_sample_by_hand_distinct_gains_and_r12():
    """Independent truth: the same sample by hand with eight different gains (catches a gain-order swap):
    v2 = 2 + 1e-3*(18000 - 3600) = 16.4, z1 = 0.09275, z2 = 1.5 + 1e-3*(-3 + 125 + 0.8) = 1.6228,
    z3 = -3 + 4 = 1, i = 2000*0.00925 + 90*14.7772 - 1/2 = 1347.948 (R12: u0 - z3/b0, not (u0 - z3)/b0 = 673.724)."""
    c, i = step("adrc", [0.1, 2.0, 0.09, 1.5, -3.0, 0.4], 0.095, 0.12, gvec("adrc", DISTINCT_ADRC), 1e-3)
    assert i == pytest.approx(1347.948, rel=RTOL)
    np.testing.assert_allclose(c, [0.102, 16.4, 0.09275, 1.6228, 1.0, 1347.948], rtol=RTOL)
    assert abs(i - 673.724) > 600


def test_adrc_initial_state_and_first_current():
    """Independent truth: R11's initial state (v1 = yd(0), z1 = y(0), rest 0); by hand with y0 = 0.1, yd(0) = 0:
    TD and ESO do not move (v1 - yd = 0, e = z1 - y = 0), so i_0 = Kp*(0 - 0.1) = -250."""
    assert initial_controller_state("adrc", "sampled", 0.1, 0.3) == [0.3, 0.0, 0.1, 0.0, 0.0, 0.0]
    r = simulate(Scenario(y0=0.1), controller="adrc", horizon=0.01)
    assert r.current[0] == pytest.approx(-250.0, rel=RTOL)


def test_pd_flow_by_hand():
    """Independent truth: R9 continuous PD by hand, i = 3*(0.3 - 0.1) + 0.05*(0.5 - 0.2) = 0.615."""
    cdot, i = controller_flow("pd")([], [0.1, 0.2, 1e6, 1e6], 0.3, 0.5, [3.0, 0.05])
    assert float(i) == pytest.approx(0.615, rel=RTOL)
    assert cdot.numel() == 0


def test_adrc_flow_by_hand():
    """Independent truth: Eqs. 14, 16, 17 as ODEs by hand (distinct gains), c = (0.1, 2, 0.09, 1.5, -3), y = 0.095,
    yd = 0.12: i = 2000*0.01 + 90*0.5 + 3/2 = 66.5; cdot = (2, 9e5*0.02 - 3600 = 14400, 1.5 + 250*0.005 = 2.75,
    -3 + 2.5e4*0.005 + 2*66.5 = 255, 8e5*0.005 = 4000)."""
    cdot, i = controller_flow("adrc")([0.1, 2.0, 0.09, 1.5, -3.0], [0.095, 0.0, 1e6, 1e6], 0.12, 7.0,
                                      gvec("adrc", DISTINCT_ADRC))
    assert float(i) == pytest.approx(66.5, rel=RTOL)
    np.testing.assert_allclose(np.array(cdot).ravel(), [2.0, 14400.0, 2.75, 255.0, 4000.0], rtol=RTOL)


def test_pd_currents_of_a_whole_run_follow_r10(ref):
    """Independent truth: the conftest R10 recursion fed with the run's own samples y(t_k) reproduces every
    current i_k of a 5 s paper PD run (checks the controller wiring inside the closed loop: which y, which t_k,
    which Ts)."""
    r = simulate(controller="pd")
    law = ref.pd_law(2.0, 0.06)
    hand = np.array([law(r.y[k], ref.AMP * math.sin(2 * math.pi * k * 1e-3)) for k in range(len(r.current))])
    # |i| <= 1.7 A; rounding of e (~1e-16 m) amplified by Kd/Ts = 60: 1e-12 A leaves 100x margin
    np.testing.assert_allclose(r.current, hand, rtol=0, atol=1e-12)


def test_adrc_currents_and_states_of_a_run_follow_r11():
    """Independent truth: R11 written out below, fed with the run's own samples y(t_k), reproduces every current
    and every controller state of the Table II ADRC run (up to its stop)."""
    r = simulate(controller="adrc", integrator="cvodes")
    g = dict(b0=1.0, k1=1e6, k2=2000.0, beta1=300.0, beta2=3e4, beta3=1e6, Kp=2500.0, Kd=100.0)
    Ts = 1e-3
    v1 = v2 = z2 = z3 = i_prev = 0.0
    z1 = r.y[0]
    rows, cur = [[v1, v2, z1, z2, z3, i_prev]], []
    for k in range(len(r.current)):
        yd = math.pi / 4 * math.sin(2 * math.pi * k * Ts)
        v1, v2 = v1 + Ts * v2, v2 + Ts * (-g["k1"] * (v1 - yd) - g["k2"] * v2)
        e = z1 - r.y[k]
        z1, z2, z3 = (z1 + Ts * (z2 - g["beta1"] * e), z2 + Ts * (z3 - g["beta2"] * e + g["b0"] * i_prev),
                      z3 + Ts * (-g["beta3"] * e))
        i_prev = g["Kp"] * (v1 - z1) + g["Kd"] * (v2 - z2) - z3 / g["b0"]
        cur.append(i_prev)
        rows.append([v1, v2, z1, z2, z3, i_prev])
    cur, rows = np.array(cur), np.array(rows)
    assert len(cur) > 100   # the run lasted long enough for the check to mean something
    # |i| up to ~1e3 A; the TD/ESO recursion is stable, so rounding stays ~1e-13 relative: 1e-9 of max|i|
    np.testing.assert_allclose(r.current, cur, rtol=0, atol=1e-9 * np.max(np.abs(cur)))
    # controller_states[name][k] is the state at t_k, i.e. after the update of sample k-1
    for j, name in enumerate(("v1", "v2", "z1", "z2", "z3", "i_prev")):
        got = r.controller_states[name]
        want = rows[: len(got), j]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9 * max(np.max(np.abs(want)), 1e-12), err_msg=name)
