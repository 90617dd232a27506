"""The extra claims (``tuning.claims_extra``) and the load step of the scenario."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from ehss_sym.gains import ADRCGains
from ehss_sym.plant import P_NAMES, parameter_vector
from ehss_sym.scenario import Scenario, preset
from ehss_sym.simulation import simulate
from tuning import claims_extra as C
from tuning.ocp import simulate_open_loop

TUNED_ADRC = {"b0": 1.0, "k1": 1466666.7413861868, "k2": 2143.6675394230433, "beta1": 230.4745300382102,
              "beta2": 202346.03710495468, "beta3": 261931.34379713263, "Kp": 10.095885483485906,
              "Kd": 20.740124745234205}


def test_load_step_defaults_leave_the_parameter_vector_unchanged():
    assert P_NAMES[-2:] == ("load_accel", "load_time")
    p = parameter_vector(preset("paper"))
    assert p[-2:] == [0.0, 0.0] and len(p) == len(P_NAMES)


def test_load_step_on_the_reduced_plant_matches_the_closed_form():
    """No current, no f_b: y(t) = F/(2m) (t - t_load)^2 after the step, 0 before. Tolerance 1e-7 m (5e-6 of
    the final 22.5 mm): CVODES may step past the sample end at the discontinuity and interpolate back."""
    sc = Scenario(name="r", plant="reduced", fb_amplitude=0.0, horizon=0.2, load_force=14.0, load_time=0.05)
    run = simulate_open_loop(sc, np.zeros(sc.n_samples))
    t = run.t
    expect = np.where(t >= 0.05, 0.5 * (14.0 / sc.params.m) * (t - 0.05) ** 2, 0.0)
    np.testing.assert_allclose(run.X[:, 0], expect, atol=1e-7)


def test_gain_sets_take_every_tuned_label_present():
    tuned = {"gain_sets": [
        {"controller": "pd", "label": "paper", "gains": {"Kp": 2, "Kd": 0.06}},
        {"controller": "pd", "label": "tuned", "gains": {"Kp": 40, "Kd": 10}},
        {"controller": "pd", "label": "robust", "gains": {"Kp": 30, "Kd": 9}},
        {"controller": "adrc", "label": "tuned_b0", "gains": dict(TUNED_ADRC, b0=50.0)}]}
    sets = C.gain_sets(tuned)
    assert set(sets) == {"PD tuned", "PD robust", "ADRC tuned_b0"}
    assert sets["ADRC tuned_b0"][1].b0 == 50.0


def _r(cond, stop=None, inc=None, dev=None):
    row = {"condition": cond, "stop_time_s": stop, "mae_increase_mm": inc}
    if dev is not None or cond.startswith("load"):
        row["peak_deviation_mm"] = dev
    return row


def test_disturbance_verdict_counts_conditions():
    base = _r("f_b x 1", inc=0.0)
    pd = [base, _r("f_b x 10", inc=2.0), _r("load step", dev=5.0)]
    better = [base, _r("f_b x 10", inc=1.0), _r("load step", dev=4.0)]
    worse = [base, _r("f_b x 10", inc=3.0), _r("load step", stop=3.0, dev=None)]
    both_stop = [base, _r("f_b x 10", inc=2.001), _r("load step", stop=3.0, dev=None)]
    pd_stop = [base, _r("f_b x 10", inc=2.0), _r("load step", stop=3.0, dev=None)]
    v, why = C.disturbance_verdict({"PD tuned": pd_stop, "ADRC tuned": both_stop})
    assert v == "not checkable" and "both leave the domain" in why and "tie" in why
    assert C.disturbance_verdict({"PD tuned": pd, "ADRC tuned": better})[0] == "reproduced"
    assert C.disturbance_verdict({"PD tuned": pd, "ADRC tuned": worse})[0] == "not reproduced"
    mixed = [base, _r("f_b x 10", inc=1.0), _r("load step", dev=6.0)]
    assert C.disturbance_verdict({"PD tuned": pd, "ADRC tuned": mixed})[0] == "partly reproduced"
    assert C.disturbance_verdict({"PD tuned": pd})[0] == "not checkable"


def test_total_disturbance_acceleration_is_the_derivative_of_v():
    """y'' from Eq. 1 at the samples equals the central difference of the simulated v (independent route)."""
    r = simulate(preset("paper").with_horizon(0.3), "adrc", TUNED_ADRC, rtol=1e-10, atol=1e-10)
    acc, f = C.total_disturbance(r, 1.0)
    fd = (r.v[2:] - r.v[:-2]) / (2 * r.scenario.Ts)
    n = len(acc)
    scale = np.max(np.abs(acc))
    # skip the first 5 ms, where the pressures (hence y'') jump faster than a 1 ms difference resolves
    assert np.max(np.abs(fd[5: n - 1] - acc[6:n])) <= 5e-3 * scale  # O(Ts^2) truncation of the difference
    np.testing.assert_allclose(acc - f, r.current[:n])


def test_eso_tracking_reports_relative_errors():
    out = C.eso_tracking(ADRCGains(**TUNED_ADRC), 0.3)
    assert set(out["errors"]) == {"z1 - y", "z2 - v", "z3 - f"}
    assert out["errors"]["z1 - y"]["relative"] < 0.01  # the ESO's position estimate is close
    assert out["verdict"] in ("reproduced", "not reproduced")


def test_command_bad_input(tmp_path, capsys):
    assert C.main(["--out", str(tmp_path), "--quiet"]) == 2  # no tuned_gains.json there
    assert C.main(["--out", str(tmp_path / "nope"), "--quiet"]) == 2
    for h in ("-1", "nan", "0.0005", "1e9"):  # 1e9 s: 1e12 samples, refused before any simulation
        assert C.main(["--out", str(tmp_path), "--horizon", h, "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 6 and "--horizon" in err[2] and "whole number" in err[4] and "samples" in err[5], err
    assert list(tmp_path.iterdir()) == []
