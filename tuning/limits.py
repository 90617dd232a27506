"""The stroke bound on the MAE (SPEC section 2).

No run inside the validity domain has |y| >= s = V0/A1, so wherever |y_d| > s the error is at
least |y_d| - s. For y_d = A sin(2 pi f t) over whole periods, with phi0 = asin(s/A):

    MAE >= (2 A cos(phi0) - s (pi - 2 phi0)) / pi        (A > s; else 0)

``stroke_bound_samples`` is the same bound on the sample grid k = 1..N of the MAE's definition.
"""
from __future__ import annotations

import math

import numpy as np

from ehss_sym.scenario import Scenario


def stroke_bound_closed_form(scenario: Scenario) -> float:
    """Lower bound on the MAE [m] over whole reference periods (closed form above)."""
    A, s = abs(scenario.yd_amplitude), scenario.params.stroke
    if A <= s:
        return 0.0
    phi0 = math.asin(s / A)
    return (2 * A * math.cos(phi0) - s * (math.pi - 2 * phi0)) / math.pi


def stroke_bound_samples(scenario: Scenario) -> float:
    """The same bound [m] as the mean over t_k, k = 1..N, of max(0, |y_d(t_k)| - s)."""
    t = np.arange(1, scenario.n_samples + 1) * scenario.Ts
    yd = scenario.yd_amplitude * np.sin(2 * np.pi * scenario.yd_frequency * t)
    return float(np.mean(np.maximum(0.0, np.abs(yd) - scenario.params.stroke)))
