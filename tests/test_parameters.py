"""Table I, Eq. 3, Eq. 6, R6 and R7 checked against hand computations."""
import math

import pytest

from ehss_sym import InputError, PlantParameters, Scenario
from ehss_sym.plant import P_NAMES, parameter_vector


def test_table1_defaults_match_spec():
    """Independent truth: Table I as typed from SPEC.md section 1."""
    table1 = dict(m=7, A1=1.77e-4, A2=1.57e-4, D1=0.015, D2=0.005, V0=1.15e-4, beta=2e7, Ct=8e-12, Cd=0.61,
                  w=9.59e-3, kq=2.87e-4, Ps=2e6, Pr=0.5e5, rho=830, kc=1.38e-4, g=9.81)
    p = PlantParameters()
    for name, value in table1.items():
        # exact decimal literals on both sides: only the last-bit rounding of the literal may differ
        assert getattr(p, name) == pytest.approx(value, rel=1e-15), name


def test_eq6_kq_consistent_with_table1():
    """Independent truth: Eq. 6 evaluated by hand, kq = Cd*w*sqrt(2/rho) = 2.8716e-4 (R6)."""
    kq_hand = 0.61 * 9.59e-3 * math.sqrt(2.0 / 830.0)
    # SPEC quotes 2.8716e-4 (5 significant digits): half a unit of the last digit is 0.5e-8
    assert abs(kq_hand - 2.8716e-4) <= 0.5e-8
    rel = abs(kq_hand - 2.87e-4) / 2.87e-4
    assert rel < 1e-3            # SPEC: "consistent with Table I to 0.06 %"
    assert rel == pytest.approx(5.5e-4, abs=0.5e-4)   # 0.055 % (hand: 2.87159/2.87 - 1)
    # the package's Eq. 6 helper is the same formula (double rounding only)
    assert PlantParameters().kq_eq6() == pytest.approx(kq_hand, rel=1e-14)


def test_eq3_areas_consistent_with_table1():
    """Independent truth: Eq. 3 by hand; Table I rounds A1, A2 to 3 significant digits."""
    A1 = math.pi * 0.015**2 / 4            # 1.76715e-4
    A2 = math.pi * (0.015**2 - 0.005**2) / 4  # pi*2e-4/4 = 1.570796e-4
    assert A2 == pytest.approx(math.pi * 0.5e-4, rel=1e-14)
    # Table I's 3-digit values are within half a unit of the 3rd digit (0.005e-4 m^2)
    assert abs(A1 - 1.77e-4) <= 0.005e-4
    assert abs(A2 - 1.57e-4) <= 0.005e-4
    a1, a2 = PlantParameters().areas_eq3()
    assert a1 == pytest.approx(A1, rel=1e-14) and a2 == pytest.approx(A2, rel=1e-14)


def test_kq_kc_product_and_table1_kq_used_in_plant_vector():
    """Independent truth: 2.87e-4*1.38e-4 = 3.9606e-8 by hand (2.87*1.38 = 3.9606); R6 says the plant uses
    Table I's kq, not Eq. 6's."""
    p = dict(zip(P_NAMES, parameter_vector(Scenario())))
    assert p["kq"] * p["kc"] == pytest.approx(3.9606e-8, rel=1e-12)   # exact decimal product, fp rounding only
    assert p["kq"] == 2.87e-4 and p["kc"] == 1.38e-4


def test_parameter_vector_values_by_name():
    """Independent truth: Table I and the paper scenario's signal values typed by hand, looked up by name."""
    expect = dict(m=7.0, A1=1.77e-4, A2=1.57e-4, V0=1.15e-4, beta=2e7, Ct=8e-12, kq=2.87e-4, kc=1.38e-4, Ps=2e6,
                  Pr=5e4, yd_amp=math.pi / 4, yd_freq=1.0, fb_amp=0.01, fb_freq=5.0, reduced_b0=1.0,  # reduced_b0: Eq. 15 with Table II b0
                  load_accel=0.0, load_time=0.0)  # no load step by default (issue 9)
    p = dict(zip(P_NAMES, parameter_vector(Scenario())))
    assert set(p) == set(expect)
    for name, value in expect.items():
        assert p[name] == value, name


def test_stroke_is_v0_over_a1():
    """Independent truth: V0/A1 = 1.15e-4/1.77e-4 = 0.649718 m (SPEC section 2: 0.6497 m)."""
    assert abs(1.15e-4 / 1.77e-4 - 0.6497) < 0.5e-4         # SPEC rounds to 4 digits
    assert PlantParameters().stroke == pytest.approx(0.6497175141242938, rel=1e-15)


def test_r7_initial_state_by_hand():
    """Independent truth: R7 by hand, P2 = (2e6 + 5e4)/2 = 1.025e6, P1 = 1.025e6*1.57/1.77 = 909180.79 Pa;
    the force balance P1*A1 - P2*A2 = 0 holds so the load starts at rest."""
    y, v, P1, P2 = Scenario().initial_state()
    assert (y, v) == (0.0, 0.0)
    assert P2 == 1.025e6
    assert P1 == pytest.approx(909180.790960452, rel=1e-12)
    # force balance to rounding: forces are ~161 N, so 1e-10 N is ~1e-12 relative
    assert abs(P1 * 1.77e-4 - P2 * 1.57e-4) < 1e-10


def test_sampling_and_horizon_of_paper_scenario():
    """Independent truth: SPEC section 3, fs = 1000 Hz, Ts = 1 ms, T = 5 s, N = 5000, period 1000 samples."""
    sc = Scenario()
    assert sc.Ts == 1e-3 and sc.n_samples == 5000 and sc.period_samples == 1000


@pytest.mark.parametrize("kwargs", [dict(m=0.0), dict(V0=-1.0), dict(Ps=1e4), dict(beta=float("nan"))])
def test_bad_parameters_raise_input_error(kwargs):
    """Independent truth: physically meaningless parameters (m <= 0, V0 < 0, Ps < Pr, NaN) are rejected."""
    with pytest.raises(InputError):
        PlantParameters(**kwargs)


def test_horizon_must_be_whole_number_of_samples():
    """Independent truth: SPEC 3, T must be a multiple of Ts; 1.0005 s at 1 kHz is 1000.5 samples."""
    with pytest.raises(InputError):
        Scenario(horizon=1.0005)
    with pytest.raises(InputError):
        Scenario(y0=0.65)   # |y0| >= V0/A1 = 0.6497 m: a chamber volume is already <= 0
