"""The symbolic plant ODE (SPEC section 1, R1-R5) against hand computations and a hand linearisation."""
import math

import casadi as ca
import numpy as np
import pytest

from ehss_sym import PlantParameters, Scenario
from ehss_sym.plant import parameter_vector, plant_ode

# Table I, typed by hand from SPEC.md
m, A1, A2, V0, beta, Ct = 7.0, 1.77e-4, 1.57e-4, 1.15e-4, 2e7, 8e-12
kqkc, Ps, Pr = 2.87e-4 * 1.38e-4, 2e6, 0.5e5

# Relative tolerance of the ODE comparisons: the hand formulas and CasADi evaluate the same arithmetic in a
# different order, so only a few ulps (~1e-15 relative per operation, ~10 operations) may differ.
RTOL = 1e-12


def xdot(x, i, t, scenario=None):
    p = parameter_vector(scenario or Scenario())
    return np.array(plant_ode()(x, i, t, p)).ravel()


def hand_rhs(x, i, t, fb=0.01, P=None):
    """SPEC section 1 written out term by term (R1: Eq. 11; R2: V2 = V0 - A1*y; R3: clip; R5)."""
    P = P or dict(m=m, A1=A1, A2=A2, V0=V0, beta=beta, Ct=Ct, kqkc=kqkc, Ps=Ps, Pr=Pr)
    y, v, P1, P2 = x
    V1 = P["V0"] + P["A1"] * y
    V2 = P["V0"] - P["A1"] * y
    s_pos = 1.0 if i >= 0 else 0.0          # s(i), s(0) = 1
    s_neg = 1.0 - s_pos                      # s(-i) for i != 0
    R1 = s_pos * math.sqrt(max(P["Ps"] - P1, 0)) + s_neg * math.sqrt(max(P1 - P["Pr"], 0))
    R2 = s_pos * math.sqrt(max(P2 - P["Pr"], 0)) + s_neg * math.sqrt(max(P["Ps"] - P2, 0))
    Q1, Q2 = P["kqkc"] * R1 * i, P["kqkc"] * R2 * i
    PL = P1 - P2
    return np.array([v,
                     (P1 * P["A1"] - P2 * P["A2"]) / P["m"] + fb * math.sin(10 * math.pi * t),
                     P["beta"] / V1 * (-P["A1"] * v - P["Ct"] * PL + Q1),
                     P["beta"] / V2 * (P["A2"] * v + P["Ct"] * PL - Q2)])


def test_ode_positive_current_fully_by_hand():
    """Independent truth: every intermediate of SPEC section 1 evaluated by hand for i = 0.5 > 0 at
    x = (0.1 m, 0.2 m/s, 1.2 MPa, 0.8 MPa), t = 0.05 s where f_b = 0.01*sin(pi/2) = 0.01 m/s^2."""
    x, i, t = (0.1, 0.2, 1.2e6, 0.8e6), 0.5, 0.05
    V1 = 1.15e-4 + 1.77e-4 * 0.1          # 1.327e-4 m^3
    V2 = 1.15e-4 - 1.77e-4 * 0.1          # 9.73e-5 m^3 (R2: A1, not A2)
    Q1 = 3.9606e-8 * math.sqrt(2e6 - 1.2e6) * 0.5    # s(i) = 1: sqrt(Ps - P1)
    Q2 = 3.9606e-8 * math.sqrt(0.8e6 - 5e4) * 0.5    # sqrt(P2 - Pr)
    vdot = (1.2e6 * 1.77e-4 - 0.8e6 * 1.57e-4) / 7 + 0.01    # (212.4 - 125.6)/7 + 0.01 = 12.41
    assert vdot == pytest.approx(12.41, rel=1e-14)
    P1dot = 2e7 / V1 * (-1.77e-4 * 0.2 - 8e-12 * 4e5 + Q1)
    P2dot = 2e7 / V2 * (1.57e-4 * 0.2 + 8e-12 * 4e5 - Q2)
    got = xdot(x, i, t)
    np.testing.assert_allclose(got, [0.2, vdot, P1dot, P2dot], rtol=RTOL)
    np.testing.assert_allclose(got, hand_rhs(x, i, t), rtol=RTOL)
    # sensitivity: R2 with A2 instead of A1 would change P2dot by ~2 % (far above RTOL)
    assert abs(2e7 / (1.15e-4 - 1.57e-4 * 0.1) * (1.57e-4 * 0.2 + 8e-12 * 4e5 - Q2) / P2dot - 1) > 1e-2


def test_ode_negative_current_uses_eq11_for_q2():
    """Independent truth: hand evaluation for i = -0.7 < 0; R1 says Q2 uses sqrt(Ps - P2) (Eq. 11), not Eq. 5's
    sqrt(Ps - P1). t = 0.025 s gives f_b = 0.01*sin(pi/4)."""
    x, i, t = (-0.2, -0.3, 0.6e6, 1.5e6), -0.7, 0.025
    V1, V2 = 1.15e-4 - 1.77e-4 * 0.2, 1.15e-4 + 1.77e-4 * 0.2
    Q1 = 3.9606e-8 * math.sqrt(0.6e6 - 5e4) * (-0.7)       # s(-i) = 1: sqrt(P1 - Pr)
    Q2 = 3.9606e-8 * math.sqrt(2e6 - 1.5e6) * (-0.7)       # R1: sqrt(Ps - P2)
    Q2_typo = 3.9606e-8 * math.sqrt(2e6 - 0.6e6) * (-0.7)  # Eq. 5's sqrt(Ps - P1)
    PL = 0.6e6 - 1.5e6
    vdot = (0.6e6 * 1.77e-4 - 1.5e6 * 1.57e-4) / 7 + 0.01 * math.sin(math.pi / 4)
    P1dot = 2e7 / V1 * (-1.77e-4 * -0.3 - 8e-12 * PL + Q1)
    P2dot = 2e7 / V2 * (1.57e-4 * -0.3 + 8e-12 * PL - Q2)
    P2dot_typo = 2e7 / V2 * (1.57e-4 * -0.3 + 8e-12 * PL - Q2_typo)
    got = xdot(x, i, t)
    np.testing.assert_allclose(got, [-0.3, vdot, P1dot, P2dot], rtol=RTOL)
    assert abs(got[3] - P2dot_typo) > 1e3 * RTOL * abs(P2dot_typo)   # the typo is distinguishable
    np.testing.assert_allclose(got, hand_rhs(x, i, t), rtol=RTOL)


def test_ode_inactive_radicand_negative_is_finite():
    """Independent truth: hand value for i = -0.4 with P1 = 2.3 MPa > Ps (inactive Ps - P1 < 0) and
    P2 = 0.03 MPa < Pr (inactive P2 - Pr < 0): the active roots are sqrt(P1 - Pr) = 1500 and sqrt(Ps - P2);
    a literal s(i)*sqrt(Ps - P1) would give 0*NaN = NaN."""
    x, i, t = (0.05, 0.1, 2.3e6, 0.03e6), -0.4, 0.1     # t = 0.1: sin(pi) ~ 1e-16, f_b ~ 0
    got = xdot(x, i, t)
    assert np.all(np.isfinite(got))
    Q1 = 3.9606e-8 * 1500.0 * (-0.4)
    Q2 = 3.9606e-8 * math.sqrt(1.97e6) * (-0.4)
    PL = 2.3e6 - 0.03e6
    expect = [0.1, (2.3e6 * 1.77e-4 - 0.03e6 * 1.57e-4) / 7 + 0.01 * math.sin(math.pi),
              2e7 / (1.15e-4 + 1.77e-4 * 0.05) * (-1.77e-4 * 0.1 - 8e-12 * PL + Q1),
              2e7 / (1.15e-4 - 1.77e-4 * 0.05) * (1.57e-4 * 0.1 + 8e-12 * PL - Q2)]
    np.testing.assert_allclose(got, expect, rtol=RTOL)


@pytest.mark.parametrize("i, P1, P2", [(0.3, 2.1e6, 0.04e6),    # i > 0: Ps - P1 < 0 and P2 - Pr < 0
                                       (-0.3, 0.04e6, 2.1e6)])  # i < 0: P1 - Pr < 0 and Ps - P2 < 0
def test_ode_active_radicand_negative_is_clipped_to_zero(i, P1, P2):
    """Independent truth: R3 by hand, both active radicands < 0 so Q1 = Q2 = 0; only piston motion (v = 0.1)
    and leakage remain: P1' = beta/V1*(-A1 v - Ct PL), P2' = beta/V2*(A2 v + Ct PL)."""
    x, t = (0.0, 0.1, P1, P2), 0.0
    PL = P1 - P2
    expect = [0.1, (P1 * 1.77e-4 - P2 * 1.57e-4) / 7,
              2e7 / 1.15e-4 * (-1.77e-4 * 0.1 - 8e-12 * PL),
              2e7 / 1.15e-4 * (1.57e-4 * 0.1 + 8e-12 * PL)]
    got = xdot(x, i, t)
    np.testing.assert_allclose(got, expect, rtol=RTOL)
    # the derivatives at a clipped radicand are finite too (plant.safe_sqrt: "derivative is 0, not NaN")
    xs, isym = ca.SX.sym("x", 4), ca.SX.sym("i")
    J = ca.Function("J", [xs, isym], [ca.jacobian(plant_ode()(xs, isym, t, parameter_vector(Scenario())),
                                                  ca.vertcat(xs, isym))])
    assert np.all(np.isfinite(np.array(J(x, i))))


def test_ode_uses_scenario_parameters():
    """Independent truth: the hand formulas with non-default m, beta, Ps, Ct and disturbance amplitude
    (guards against Table I values hard-wired in the ODE)."""
    params = PlantParameters(m=10.0, beta=1.5e7, Ps=2.5e6, Ct=2e-11)
    sc = Scenario(params=params, fb_amplitude=0.05)
    P = dict(m=10.0, A1=A1, A2=A2, V0=V0, beta=1.5e7, Ct=2e-11, kqkc=kqkc, Ps=2.5e6, Pr=Pr)
    x, i, t = (0.1, 0.2, 1.2e6, 0.8e6), 0.5, 0.05
    np.testing.assert_allclose(xdot(x, i, t, sc), hand_rhs(x, i, t, fb=0.05, P=P), rtol=RTOL)


def test_reference_rhs_of_conftest_agrees_with_hand_cases(ref):
    """Independent truth: the hand formulas above; this validates the conftest reference used by the loop tests."""
    for x, i, t in [((0.1, 0.2, 1.2e6, 0.8e6), 0.5, 0.05), ((-0.2, -0.3, 0.6e6, 1.5e6), -0.7, 0.025),
                    ((0.05, 0.1, 2.3e6, 0.03e6), -0.4, 0.1), ((0.0, 0.1, 2.1e6, 0.04e6), 0.3, 0.0)]:
        np.testing.assert_allclose(ref.rhs(t, x, i), hand_rhs(x, i, t), rtol=RTOL)


@pytest.fixture(scope="module")
def jacobian_at_r7():
    """CasADi Jacobian of plant_ode w.r.t. (x, i) at the R7 state, i = 0, t = 0, no disturbance."""
    xs, isym = ca.SX.sym("x", 4), ca.SX.sym("i")
    p = parameter_vector(Scenario(fb_amplitude=0.0))
    J = ca.Function("J", [xs, isym], [ca.jacobian(plant_ode()(xs, isym, 0.0, p), ca.vertcat(xs, isym))])
    P2 = (2e6 + 5e4) / 2
    P1 = P2 * 1.57e-4 / 1.77e-4
    return np.array(J([0.0, 0.0, P1, P2], 0.0)), P1, P2


def test_jacobian_at_r7_matches_hand_linearisation(jacobian_at_r7):
    """Independent truth: SPEC section 1 differentiated by hand at y = v = 0, R7 pressures, i = 0.
    dQ1/di = kq*kc*sqrt(Ps - P1) and dQ2/di = kq*kc*sqrt(P2 - Pr) because s(0) = 1 (Eq. 7)."""
    J, P1, P2 = jacobian_at_r7
    a = beta * Ct / V0                       # leakage rate 1.391 1/s
    B1 = -Ct * (P1 - P2)                     # bracket of P1' at v = 0, i = 0 (leakage only)
    B2 = Ct * (P1 - P2)
    hand = np.array([
        [0, 1, 0, 0, 0],
        [0, 0, A1 / m, -A2 / m, 0],
        [-beta * A1 / V0**2 * B1, -beta * A1 / V0, -a, a, beta / V0 * kqkc * math.sqrt(Ps - P1)],
        [beta * A1 / V0**2 * B2, beta * A2 / V0, a, -a, -beta / V0 * kqkc * math.sqrt(P2 - Pr)],
    ])
    # element-wise relative tolerance (same arithmetic, different order -> a few ulps); zeros must be exact
    np.testing.assert_allclose(J, hand, rtol=RTOL, atol=0)
    # s(0) = 1 matters: with s(0) = 0 the i column would use sqrt(P1 - Pr), 12 % different
    assert abs(J[2, 4] / (beta / V0 * kqkc * math.sqrt(P1 - Pr)) - 1) > 0.1


def test_hydraulic_eigenvalues_at_r7(jacobian_at_r7):
    """Independent truth: omega_h = sqrt(beta*(A1^2 + A2^2)/(V0*m)) = 37.293 rad/s (closed form). Leakage adds
    damping; first-order perturbation gives sigma = -(beta*Ct/V0)*(A1 + A2)^2/(2*(A1^2 + A2^2)) = -1.386 1/s and
    |imag| = sqrt(omega_h^2 - sigma^2) = 37.267 rad/s."""
    J, _, _ = jacobian_at_r7
    ev = np.linalg.eigvals(J[:, :4])
    pair = ev[np.argmax(np.abs(ev.imag))]
    omega_h = math.sqrt(beta * (A1**2 + A2**2) / (V0 * m))
    assert omega_h == pytest.approx(37.29, abs=0.01)
    # leakage shifts |imag| from omega_h by sigma^2/(2 omega_h^2) = 7e-4 relative: 2e-3 allows for it
    assert abs(abs(pair.imag) / omega_h - 1) < 2e-3
    sigma = -(beta * Ct / V0) * (A1 + A2)**2 / (2 * (A1**2 + A2**2))
    # perturbation estimate is accurate to O((a/omega_h)^2) = 1.4e-3 relative on sigma, tiny on imag
    assert pair.real == pytest.approx(sigma, rel=1e-2)
    assert abs(pair.imag) == pytest.approx(math.sqrt(omega_h**2 - sigma**2), rel=1e-4)
