"""The stroke bound on the MAE (SPEC section 2), for the scenario's actual reference.

No run inside the validity domain has |y| >= s = V0/A1, so wherever |y_d| > s the error is at
least |y_d| - s. For the sine y_d = A sin(2 pi f t) over whole periods, with phi0 = asin(s/A):

    MAE >= (2 A cos(phi0) - s (pi - 2 phi0)) / pi        (A > s; else 0)

``stroke_bound_samples`` is the same bound on the sample grid k = 1..N of the MAE's definition,
computed from the reference samples themselves, so it holds for every reference kind
(``ehss_sym.reference``); for a reference other than the sine it is also what
``stroke_bound_closed_form`` returns (there is no closed form then).
"""
from __future__ import annotations

import math

import numpy as np

from ehss_sym.reference import reference_values
from ehss_sym.scenario import Scenario


def stroke_bound_closed_form(scenario: Scenario) -> float:
    """Lower bound on the MAE [m]: the closed form above for the sine, else the sample-grid bound."""
    if scenario.reference.kind != "sine":
        return stroke_bound_samples(scenario)
    A, s = abs(scenario.yd_amplitude), scenario.params.stroke
    if A <= s:
        return 0.0
    phi0 = math.asin(s / A)
    return (2 * A * math.cos(phi0) - s * (math.pi - 2 * phi0)) / math.pi


def stroke_bound_samples(scenario: Scenario) -> float:
    """The bound [m] as the mean over t_k, k = 1..N, of max(0, |y_d(t_k)| - s), y_d the scenario's reference."""
    t = np.arange(1, scenario.n_samples + 1) * scenario.Ts
    yd = reference_values(scenario, t)[0]
    return float(np.mean(np.maximum(0.0, np.abs(yd) - scenario.params.stroke)))
