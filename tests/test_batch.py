"""Batches of gain sets (``ehss_sym.batch``) against individual ``simulate`` runs.

Truth: ``simulate(..., integrator="rk")`` run by run (same RK4 loop, full trajectory, the domain check
of R8 and the metrics of SPEC 4). The MAE must agree to 1e-12 relative (same arithmetic, summed in a
different order), the status and the number of valid samples exactly. Horizons are short.
"""
from __future__ import annotations

import numpy as np
import pytest

from ehss_sym import simulate
from ehss_sym.batch import batch_metrics
from ehss_sym.errors import InputError
from ehss_sym.gains import GAIN_NAMES, gains_vector
from tuning.bandwidth import adrc_from_bandwidths

# ok, ok, invalid (too stiff), invalid (far too stiff)
PD_SETS = [[2.0, 0.06], [45.0, 14.0], [500.0, 0.01], [1e4, 1e3]]
# ADRC over 0.3 s: invalid (Table II-like), left_domain, left_domain
ADRC_SETS = [gains_vector(adrc_from_bandwidths(w_o, w_c)) for w_o, w_c in ((100, 50), (300, 2), (500, 1))]


def _check(controller, sets, horizon, **kw):
    res = batch_metrics("paper", controller, sets, horizon=horizon, **kw)
    assert len(res) == len(sets)
    for k, g in enumerate(sets):
        ref = simulate("paper", controller, dict(zip(GAIN_NAMES[controller], g)), integrator="rk", horizon=horizon)
        assert res.status[k] == ref.status, (k, g)
        assert res.n_valid[k] == len(ref.t) - 1
        assert res.mae_mm[k] == pytest.approx(ref.metrics.mae_mm, rel=1e-12), (k, g)
    return res


def test_pd_batch_matches_individual_simulations():
    res = _check("pd", PD_SETS, 1.0)
    assert res.status == ("ok", "ok", "invalid", "invalid")
    assert res.best_feasible() == [1, 0]


def test_adrc_batch_matches_individual_simulations():
    res = _check("adrc", ADRC_SETS, 0.3)
    assert set(res.status) == {"invalid", "left_domain"}


def test_thread_count_does_not_change_results():
    a = batch_metrics("paper", "pd", PD_SETS, horizon=0.2, threads=1)
    b = batch_metrics("paper", "pd", PD_SETS, horizon=0.2, threads=2)
    assert a.mae_mm == b.mae_mm and a.status == b.status
    np.testing.assert_array_equal(a.extremes, b.extremes)


def test_bad_gain_matrix_is_input_error():
    with pytest.raises(InputError):
        batch_metrics("paper", "pd", [[1.0, 2.0, 3.0]], horizon=0.01)
    with pytest.raises(InputError):
        batch_metrics("paper", "pd", [[np.nan, 1.0]], horizon=0.01)


# ------------------------------------------------------------------ plants, margins, chunking
from ehss_sym.scenario import preset, with_overrides  # noqa: E402

PLANTS = [with_overrides(preset("paper"), d) for d in
          ({}, {"m": 7.7}, {"Ps": 1.8e6, "fb_amplitude": 0.1}, {"V0": 1.035e-4}, {"beta": 1.6e7, "Ct": 1.6e-11})]


def _check_plants(res, gain_rows, horizon):
    """Each run against ``simulate`` on its own plant (rk): status, n_valid, MAE (1e-12), max |i| (1e-14)
    and the margins from the simulated arrays and that plant's own Ps, Pr, V0, A1."""
    for k, (m, g) in enumerate(zip(PLANTS, gain_rows)):
        ref = simulate(m, "pd", list(g), integrator="rk", horizon=horizon)
        par = m.params
        assert res.status[k] == ref.status, k
        assert res.n_valid[k] == len(ref.t) - 1
        assert res.mae_mm[k] == pytest.approx(ref.metrics.mae_mm, rel=1e-12)
        assert res.i_absmax[k] == pytest.approx(ref.metrics.max_abs_current, rel=1e-14)
        y_abs = np.max(np.abs(ref.y))
        assert res.stroke_margin_m[k] == pytest.approx(par.stroke - y_abs, rel=1e-12)
        assert res.min_chamber_volume_m3[k] == pytest.approx(par.V0 - par.A1 * y_abs, rel=1e-12)
        pm = min(ref.P1.min() - par.Pr, par.Ps - ref.P1.max(), ref.P2.min() - par.Pr, par.Ps - ref.P2.max())
        assert res.pressure_margin_pa[k] == pytest.approx(pm, rel=1e-9, abs=1e-6)


def test_one_gain_row_over_many_plants_matches_simulate_on_each_plant():
    """PD (45, 14) over 1 s: ok on the paper plant, left_domain with m + 10 % (a pressure over its own Ps)
    and with Ps = 1.8 MPa, invalid with V0 - 10 %: status uses each plant's own Ps, Pr, stroke."""
    res = batch_metrics("paper", "pd", [[45.0, 14.0]], horizon=1.0, plants=PLANTS)
    _check_plants(res, [[45.0, 14.0]] * len(PLANTS), 1.0)
    assert res.status[:4] == ("ok", "left_domain", "left_domain", "invalid")
    assert res.pressure_margin_pa[0] > 0 > res.pressure_margin_pa[1]


def test_one_gain_row_per_plant_matches_simulate():
    rows = [[45.0, 14.0], [2.0, 0.06], [500.0, 0.01], [20.0, 2.0], [45.0, 14.0]]
    res = batch_metrics("paper", "pd", rows, horizon=0.5, plants=PLANTS)
    _check_plants(res, rows, 0.5)


def test_nominal_batch_reports_current_and_margins():
    res = batch_metrics("paper", "pd", PD_SETS, horizon=0.5)
    for k, g in enumerate(PD_SETS):
        ref = simulate("paper", "pd", g, integrator="rk", horizon=0.5)
        assert res.i_absmax[k] == pytest.approx(ref.metrics.max_abs_current, rel=1e-14)
        assert res.stroke_margin_m[k] == pytest.approx(ref.scenario.params.stroke - np.max(np.abs(ref.y)), rel=1e-12)


def test_chunking_workers_and_executor_do_not_change_a_single_bit():
    from ehss_sym.batch import evaluate_batch
    from ehss_sym.executor import SerialExecutor, get_executor
    from ehss_sym.fastpath import KernelSpec
    from ehss_sym.plant import parameter_vector
    from ehss_sym.simulation import loop_config

    sc = preset("paper").with_horizon(0.2)
    rng = np.random.default_rng(3)
    G = np.vstack([10 ** rng.uniform(0, 2.5, 13), 10 ** rng.uniform(-1, 1.5, 13)])
    P = np.array([parameter_vector(PLANTS[k % len(PLANTS)]) for k in range(13)]).T
    spec = KernelSpec(sc, loop_config(sc, "pd", "sampled", "rk", 4), "metrics", param_input=True)
    a = evaluate_batch(spec, G, P=P, executor=SerialExecutor(), chunk=13)
    b = evaluate_batch(spec, G, P=P, executor=get_executor(2), chunk=1)
    c = evaluate_batch(spec, G, P=P, executor=get_executor(2), chunk=4)
    assert a.tobytes() == b.tobytes() == c.tobytes()


def test_bad_plants_are_input_errors():
    with pytest.raises(InputError, match="horizon"):  # the scenario's 5 s against a 0.2 s plant
        batch_metrics("paper", "pd", [[45.0, 14.0]], plants=[preset("paper").with_horizon(0.2)])
    with pytest.raises(InputError, match="fs"):
        batch_metrics("paper", "pd", [[45.0, 14.0]], horizon=0.1,
                      plants=[with_overrides(preset("paper"), {"fs": 500.0}).with_horizon(0.1)])
    with pytest.raises(InputError, match="gain rows"):
        batch_metrics("paper", "pd", [[45.0, 14.0]] * 2, horizon=0.1, plants=PLANTS[:3])


def test_plants_on_other_references_get_their_own_kernel_and_match_simulate():
    """Plants of one batch on three references (the sine, the sine at 0.5 m, a move that holds still),
    interleaved: each run equals ``simulate`` on its own scenario (rk), and the move's MAE is not the sine's."""
    from ehss_sym.batch import structure_groups
    from tuning.uncertainty import move_scenario

    sc = preset("paper").with_horizon(1.5)
    move = move_scenario(with_overrides(sc, {"m": 7.7}), 0.3, 0.5)
    amp = with_overrides(sc, {"yd_amplitude": 0.5, "Ps": 1.9e6})
    plants = [sc, move, amp, with_overrides(sc, {"beta": 1.6e7}), move]
    assert structure_groups(plants) == [[0, 3], [1, 4], [2]]
    rows = [[45.0, 14.0], [20.0, 2.0], [45.0, 14.0], [20.0, 2.0], [45.0, 14.0]]
    res = batch_metrics(sc, "pd", rows, plants=plants)
    for k, (m, g) in enumerate(zip(plants, rows)):
        ref = simulate(m, "pd", g, integrator="rk")
        assert res.status[k] == ref.status, k
        assert res.mae_mm[k] == pytest.approx(ref.metrics.mae_mm, rel=1e-12), k
    assert res.mae_mm[1] < 0.2 * res.mae_mm[3]


def test_adaptive_batch_over_plants_equals_the_adaptive_kernel_run_by_run():
    """substep_tol: each run of the batch (param_input, adaptive) equals the folded adaptive metrics
    kernel of its own plant (same bytes: the same C arithmetic with p folded or read)."""
    from ehss_sym.fastpath import METRIC_NAMES, KernelSpec, kernel
    from ehss_sym.simulation import loop_config

    res = batch_metrics("paper", "pd", [[45.0, 14.0]], horizon=0.3, plants=PLANTS, substeps=1, substep_tol=1e-7)
    for k, m in enumerate(PLANTS):
        sc = m.with_horizon(0.3)
        st = np.array(kernel(KernelSpec(sc, loop_config(sc, "pd", "sampled", "rk", 1), "metrics",
                                        substep_tol=1e-7))(g=[45.0, 14.0])["stats"]).ravel()
        n = int(st[METRIC_NAMES.index("n_valid")])
        assert res.n_valid[k] == n
        assert res.mae_mm[k] == pytest.approx(1e3 * st[1] / n, rel=1e-13)
