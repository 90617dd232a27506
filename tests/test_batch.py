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
