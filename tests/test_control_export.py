"""ehss_sym.control_export: the sampled loop as python-control systems and its margins, against the
project's own Jacobian and against closed forms on the reduced plant (Eq. 15)."""
from __future__ import annotations

import math
import sys
from dataclasses import replace

import numpy as np
import pytest

pytest.importorskip("control")

from ehss_sym import PRESETS  # noqa: E402
from ehss_sym.control_export import loop_margins, loop_systems, plot_loop_bode  # noqa: E402
from ehss_sym.errors import InputError  # noqa: E402
from ehss_sym.linearize import loop_spectral_radius, sample_jacobian  # noqa: E402
from ehss_sym.plant import parameter_vector  # noqa: E402
from ehss_sym.simulation import initial_loop_state, loop_config  # noqa: E402

TS = 1e-3
REDUCED = replace(PRESETS["reduced"], fb_amplitude=0.0)


def _match(a: np.ndarray, b: np.ndarray) -> float:
    """Largest distance from an element of a to its nearest element of b, relative to max(1, |a|)."""
    return max(float(np.min(np.abs(b - x))) / max(1.0, abs(x)) for x in a)


@pytest.mark.parametrize("scenario, controller, gains", [
    ("paper", "pd", None), ("paper", "adrc", None), ("paper", "pd", {"Kp": 20.0, "Kd": 0.5}),
    ("long-stroke", "adrc", {"Kp": 900.0, "Kd": 60.0}), ("reduced", "pd", {"Kp": 100.0, "Kd": 10.0})])
def test_closed_loop_poles_equal_the_eigenvalues_behind_the_spectral_radius(scenario, controller, gains):
    """The loop closed by python-control from the exported plant and controller has the eigenvalues of
    d X_{k+1}/d X_k of ``loop_sample`` (the plant is the exact linearisation of the RK4 sample step;
    the pressure scaling to MPa is a similarity transform). Tolerance 1e-9 relative: the Jacobian of
    the pressures spans 1e-8..1e8 in SI units, so eigenvalues carry ~1e-12..1e-10 of rounding."""
    sc = PRESETS[scenario]
    exported = loop_systems(sc, controller, gains)
    poles = np.linalg.eigvals(exported.closed_loop.A)
    cfg = loop_config(sc, controller, "sampled", "rk")
    from ehss_sym.gains import gains_vector
    from ehss_sym.simulation import resolve_gains

    J = sample_jacobian(cfg, initial_loop_state(sc, cfg), gains_vector(resolve_gains(controller, gains)),
                        parameter_vector(sc))
    if sc.plant == "reduced":  # the constant pressures (eigenvalue 1) are not exported
        keep = [k for k in range(J.shape[0]) if k not in (2, 3)]
        J = J[np.ix_(keep, keep)]
    eig = np.linalg.eigvals(J)
    assert len(poles) == len(eig)
    # ADRC has a defective (Jordan) eigenvalue 0 of multiplicity 3 (TD and law states): rounding moves
    # its copies by up to (eps*|J|)^(1/3) ~ 1e-5 (measured 2e-8), so the cluster is compared by count
    small = 1e-4
    assert np.sum(abs(poles) < small) == np.sum(abs(eig) < small)
    big_p, big_e = poles[abs(poles) >= small], eig[abs(eig) >= small]
    assert _match(big_p, big_e) < 1e-9 and _match(big_e, big_p) < 1e-9
    assert max(abs(poles)) == pytest.approx(loop_spectral_radius(sc, controller, gains), rel=1e-12)
    assert exported.plant.dt == exported.controller.dt == exported.loop.dt == TS


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # python-control's poly route on the double pole at z = 1
@pytest.mark.parametrize("method", ["frd", "poly"])
def test_pure_gain_on_the_reduced_plant_matches_the_closed_form(method):
    """i = -Kp y on y'' = b0 i (PD with Kd = 0, reference 0), current held over Ts:
    P(z) = b0 Ts^2/2 (z + 1)/(z - 1)^2, L = Kp P. On z = exp(j theta), with c = cos(theta/2),
    s = sin(theta/2): z + 1 = 2c e^{j theta/2}, (z - 1)^2 = -4 s^2 e^{j theta}, so
    L = -k (c/s^2) e^{-j theta/2}, k = Kp b0 Ts^2/4: |L| = k c/s^2, phase = 180 - theta/2 [rad -> deg].
    Gain crossover |L| = 1: k sqrt(1 - s^2) = s^2, s^2 = (-k^2 + sqrt(k^4 + 4 k^2))/2, theta_c = 2 asin(s),
    w_c = theta_c/Ts and the phase margin is PM = -theta_c/2 (negative: the sampled P loop on a double
    integrator is unstable for every Kp > 0, its poles solve z^2 + (2k - 2) z + 1 + 2k = 0, |z|^2 = 1 + 2k).
    The phase never reaches -180 deg for theta in (0, pi]: no gain margin; unstable: no delay margin.
    |1 + L|^2 = (1 - k c^2/s^2)^2 + k^2 c^2/s^2, minimised numerically on the explicit formula -> Ms."""
    Kp, b0 = 100.0, 1.0
    k = Kp * b0 * TS**2 / 4
    s2 = (-k**2 + math.sqrt(k**4 + 4 * k**2)) / 2
    theta_c = 2 * math.asin(math.sqrt(s2))
    th = np.linspace(1e-5, math.pi, 2_000_001)
    c, s = np.cos(th / 2), np.sin(th / 2)
    dist = np.sqrt((1 - k * c**2 / s**2) ** 2 + k**2 * c**2 / s**2)
    ms = 1 / dist.min()
    m = loop_margins(REDUCED, "pd", {"Kp": Kp, "Kd": 0.0}, method=method)
    assert m["phase_margin_deg"] == pytest.approx(-math.degrees(theta_c / 2), rel=1e-6)
    assert m["gain_crossover_rad_s"] == pytest.approx(theta_c / TS, rel=1e-6)
    assert m["closed_loop_stable"] is False and m["delay_margin_s"] is None and m["delay_margin_samples"] is None
    assert m["spectral_radius"] == pytest.approx(math.sqrt(1 + 2 * k), rel=1e-12)
    if method == "frd":  # the polynomial route finds a spurious crossing at w -> 0 where the phase is -180
        assert m["gain_margin_db"] is None
        assert m["sensitivity_peak"] == pytest.approx(ms, rel=1e-4)


def _reduced_pd_loop(theta, Kp, Kd, b0=1.0):
    """L(e^{j theta}) of sampled PD (R10) on y'' = b0 i: K(z) = Kp + Kd (1 - z^-1)/Ts, P as above."""
    z = np.exp(1j * theta)
    return (Kp + Kd * (1 - 1 / z) / TS) * b0 * TS**2 / 2 * (z + 1) / (z - 1) ** 2


def test_pd_margins_on_the_reduced_plant_match_the_explicit_loop():
    """Margins of L(e^{j theta}) written out by hand (above), crossovers found by brentq on that formula:
    gain margin -20 log10 |L| where Im L = 0 (Re L < 0), phase margin arg L + 180 where |L| = 1, delay
    margin PM[rad]/w_c, Ms = 1/min |1 + L|. rtol 1e-6: the FRD spline of python-control on 4000
    log-spaced frequencies (phase and crossovers measured 1e-9..1e-7 off)."""
    from scipy.optimize import brentq, minimize_scalar

    Kp, Kd = 100.0, 10.0
    th = np.linspace(1e-6, math.pi - 1e-9, 200001)
    L = _reduced_pd_loop(th, Kp, Kd)
    i = int(np.nonzero(np.diff(np.sign(np.abs(L) - 1)))[0][0])
    tc = brentq(lambda t: abs(_reduced_pd_loop(t, Kp, Kd)) - 1, th[i], th[i + 1], xtol=1e-15)
    pm = math.degrees(np.angle(_reduced_pd_loop(tc, Kp, Kd))) % 360 - 180
    j = [n for n in np.nonzero(np.diff(np.sign(L.imag)))[0] if L.real[n] < 0][0]
    tp = brentq(lambda t: _reduced_pd_loop(t, Kp, Kd).imag, th[j], th[j + 1], xtol=1e-15)
    gm_db = -20 * math.log10(abs(_reduced_pd_loop(tp, Kp, Kd)))
    n = int(np.argmin(np.abs(1 + L)))
    res = minimize_scalar(lambda t: abs(1 + _reduced_pd_loop(t, Kp, Kd)), bracket=(th[n - 1], th[n], th[n + 1]),
                          tol=1e-12)
    m = loop_margins(REDUCED, "pd", {"Kp": Kp, "Kd": Kd})
    assert m["closed_loop_stable"] is True
    assert m["phase_margin_deg"] == pytest.approx(pm, rel=1e-6)
    assert m["gain_crossover_rad_s"] == pytest.approx(tc / TS, rel=1e-6)
    assert m["gain_margin_db"] == pytest.approx(gm_db, rel=1e-6)
    assert m["phase_crossover_rad_s"] == pytest.approx(tp / TS, rel=1e-6)
    assert m["delay_margin_s"] == pytest.approx(math.radians(pm) / (tc / TS), rel=1e-6)
    assert m["delay_margin_samples"] == pytest.approx(m["delay_margin_s"] / TS, rel=1e-12)
    assert m["sensitivity_peak"] == pytest.approx(1 / res.fun, rel=1e-6)


def test_zoh_and_rk_plants_give_the_same_margins_and_keys():
    """The ZOH discretisation of the continuous linearisation and the exact linearisation of the RK4
    sample step differ by the RK4 error only (measured 2e-5 relative on the paper PD's gain margin)."""
    a = loop_margins("paper", "pd")
    b = loop_margins("paper", "pd", plant_method="zoh")
    for key in ("gain_margin_db", "phase_margin_deg", "delay_margin_s", "sensitivity_peak"):
        assert b[key] == pytest.approx(a[key], rel=1e-3), key
    assert set(("gain_margin_db", "phase_margin_deg", "delay_margin_s", "delay_margin_samples",
                "sensitivity_peak")) <= set(a)
    assert a["closed_loop_stable"] is True and a["phase_margin_deg"] > 0


def test_equilibrium_operating_point_is_a_fixed_point():
    exported = loop_systems("paper", "pd", operating_point="equilibrium")
    X0 = np.asarray(initial_loop_state(PRESETS["paper"], loop_config(PRESETS["paper"], "pd")))
    assert abs(exported.operating_point[0]) < 1e-6 and np.any(exported.operating_point != X0)


def test_bad_options_and_missing_control_are_one_line_input_errors(monkeypatch):
    with pytest.raises(InputError, match="operating point"):
        loop_margins("paper", "pd", operating_point="middle")
    with pytest.raises(InputError, match="plant method"):
        loop_systems("paper", "pd", plant_method="tustin")
    monkeypatch.setitem(sys.modules, "control", None)  # import control -> ImportError
    with pytest.raises(InputError) as exc:
        loop_margins("paper", "pd")
    assert "pip install" in str(exc.value) and "\n" not in str(exc.value)


def test_plot_loop_bode_writes_a_png(tmp_path):
    path = tmp_path / "bode.png"
    fig = plot_loop_bode("paper", {"PD": ("pd", None), "ADRC": ("adrc", None)}, path)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len(fig.axes) == 3


def test_margins_do_not_depend_on_the_reference():
    """The loop is linearised at rest with the reference off: a step scenario gives the sine's margins."""
    from ehss_sym.reference import StepReference

    step = replace(PRESETS["paper"], reference=StepReference(0.3, 0.0))
    assert loop_margins(step, "adrc") == loop_margins("paper", "adrc")


def test_spectral_radius_is_taken_at_rest_for_any_reference():
    from ehss_sym.reference import StepReference

    step = replace(PRESETS["paper"], reference=StepReference(0.3, 0.0))
    assert loop_spectral_radius(step, "pd", {"Kp": 20.0}) == loop_spectral_radius(PRESETS["paper"], "pd", {"Kp": 20.0})
