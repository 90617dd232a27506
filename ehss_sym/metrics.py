"""Tracking metrics of SPEC section 4, computed on the valid samples only (R8)."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class Metrics:
    """Metrics of one run; None where a metric does not exist for the run (never NaN)."""

    mae_m: float | None
    """(1/K) sum_{k=1..K} |y_d(t_k) - y(t_k)| [m]; K = N for a finished run, else the valid samples."""
    steady_mae_m: float | None
    """MAE over the last whole reference period of the horizon [m] (None if the run stopped)."""
    lag_s: float | None
    """Delay of y behind y_d over the last whole period [s] (None if the run stopped)."""
    max_abs_error_m: float | None
    max_abs_current: float | None
    p1_min_pa: float | None
    p1_max_pa: float | None
    p2_min_pa: float | None
    p2_max_pa: float | None

    @property
    def mae_mm(self) -> float | None:
        return None if self.mae_m is None else _num(1e3 * self.mae_m)  # None if mm overflow (|y_d| ~ 1e308)

    @property
    def steady_mae_mm(self) -> float | None:
        return None if self.steady_mae_m is None else _num(1e3 * self.steady_mae_m)

    @property
    def lag_ms(self) -> float | None:
        return None if self.lag_s is None else _num(1e3 * self.lag_s)

    def as_dict(self) -> dict:
        out = asdict(self)
        out.update(mae_mm=self.mae_mm, steady_mae_mm=self.steady_mae_mm, lag_ms=self.lag_ms)
        return out


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def lag(t: np.ndarray, y: np.ndarray, reference, Ts: float) -> float:
    """Delay tau >= 0 [s] maximising sum_k y(t_k)*y_d(t_k - tau) over the given samples.

    The correlation is evaluated at whole-sample shifts l*Ts, l in [-L, L] with L half the
    window, and its peak is refined by a parabola through the three samples around it.
    ``reference(t)`` evaluates y_d at any time (it is analytic).
    """
    L = len(t) // 2
    shifts = np.arange(-L, L + 1)
    c = np.array([np.dot(y, reference(t - l * Ts)) for l in shifts])
    j = int(np.argmax(c))
    delta = 0.0
    if 0 < j < len(c) - 1:
        den = c[j - 1] - 2 * c[j] + c[j + 1]
        if den < 0:
            delta = 0.5 * (c[j - 1] - c[j + 1]) / den
    return max(0.0, (shifts[j] + delta) * Ts)


def compute_metrics(t, y, yd, current, P1, P2, stop_index, period_samples, reference, Ts) -> Metrics:
    """Metrics from the sample arrays (index 0 is t_0); samples from ``stop_index`` on are unused.

    ``current[k]`` is i_k, applied from t_k; it exists for k < N. ``period_samples`` None (a
    reference without a period): no steady-state MAE and no lag.
    """
    n_total = len(t)
    end = n_total if stop_index is None else stop_index
    err = np.abs(yd[1:end] - y[1:end])
    finished = stop_index is None
    steady = lag_s = None
    if finished and period_samples is not None and period_samples <= len(err):
        steady = _num(np.mean(err[-period_samples:]))
        window = slice(n_total - period_samples, n_total)
        lag_s = _num(lag(t[window], y[window], reference, Ts))
    cur = np.abs(current[: min(end, len(current))])
    return Metrics(
        mae_m=_num(np.mean(err)) if len(err) else None,
        steady_mae_m=steady,
        lag_s=lag_s,
        max_abs_error_m=_num(np.max(err)) if len(err) else None,
        max_abs_current=_num(np.max(cur)) if len(cur) else None,
        p1_min_pa=_num(np.min(P1[:end])) if end else None,
        p1_max_pa=_num(np.max(P1[:end])) if end else None,
        p2_min_pa=_num(np.min(P2[:end])) if end else None,
        p2_max_pa=_num(np.max(P2[:end])) if end else None,
    )
