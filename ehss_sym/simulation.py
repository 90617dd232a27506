"""``simulate(...)``: one closed-loop run with its validity status and metrics.

The Python API for notebooks and the engine of ``python -m ehss_sym.simulate``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .closedloop import LoopConfig, closed_loop, loop_sample, sample_times
from .controllers import initial_controller_state
from .domain import DomainReport, check_domain
from .errors import InputError
from .gains import check_controller, coerce_gains, gains_dict, gains_vector
from .io import captured_output, reraise_interrupt
from .integrators import DEFAULT_ATOL, DEFAULT_RTOL, DEFAULT_SUBSTEPS, SIMULATE_INTEGRATOR
from .metrics import Metrics, compute_metrics
from .plant import parameter_vector
from .reference import reference_values
from .scenario import Scenario, load_scenario


CONTROLLER_STATE_UNITS: dict[str, tuple[str, str]] = {
    "e_prev": ("_m", "m"), "v1": ("_m", "m"), "v2": ("_m_per_s", "m/s"), "z1": ("_m", "m"),
    "z2": ("_m_per_s", "m/s"), "z3": ("_m_per_s2", "m/s^2"), "i_prev": ("", "valve current i")}
"""Column suffix and unit of each controller state in ``SimResult.to_csv``."""


@dataclass
class SimResult:
    """One run: named arrays on the sample grid t_k = k*Ts (k = 0..N), status and metrics.

    Arrays past ``stop_index`` (an ``invalid``/``diverged`` stop) are cut off: every array
    holds only the valid samples. ``current[k]`` is i_k, held over [t_k, t_k+1).
    """

    scenario: Scenario
    controller: str
    gains: object
    mode: str
    integrator: str
    t: np.ndarray
    y: np.ndarray
    y_d: np.ndarray
    v: np.ndarray
    P1: np.ndarray
    P2: np.ndarray
    current: np.ndarray
    controller_states: dict[str, np.ndarray]
    domain: DomainReport
    metrics: Metrics
    substeps: int = DEFAULT_SUBSTEPS
    rtol: float = DEFAULT_RTOL
    extra: dict = field(default_factory=dict)

    @property
    def error(self) -> np.ndarray:
        """Tracking error e = y_d - y [m]."""
        return self.y_d - self.y

    @property
    def status(self) -> str:
        return self.domain.status

    @property
    def horizon_s(self) -> float:
        return self.scenario.horizon

    def domain_margins(self) -> dict:
        """How far the valid part of the run stayed from the validity domain (SPEC 2), in SI units:
        ``max_abs_y_m``; ``stroke_margin_m`` = V0/A1 - max |y|; ``min_chamber_volume_m3`` =
        V0 - A1 max |y| (R2); ``pressure_margin_pa`` = the smallest distance of P1, P2 to [Pr, Ps]
        (negative: outside by that much)."""
        par = self.scenario.params
        if len(self.y) == 0:
            return {"max_abs_y_m": None, "stroke_margin_m": None, "min_chamber_volume_m3": None,
                    "pressure_margin_pa": None}
        ymax = float(np.max(np.abs(self.y)))
        pm = min(float(np.min(self.P1)) - par.Pr, par.Ps - float(np.max(self.P1)),
                 float(np.min(self.P2)) - par.Pr, par.Ps - float(np.max(self.P2)))
        return {"max_abs_y_m": ymax, "stroke_margin_m": par.stroke - ymax,
                "min_chamber_volume_m3": par.V0 - par.A1 * ymax, "pressure_margin_pa": pm}

    def as_dict(self) -> dict:
        """The JSON object of ``python -m ehss_sym.simulate`` (no NaN anywhere)."""
        m = self.metrics
        return {
            "status": self.status,
            "mae_m": m.mae_m,
            "mae_mm": m.mae_mm,
            "steady_mae_mm": m.steady_mae_mm,
            "lag_ms": m.lag_ms,
            "max_abs_error_m": m.max_abs_error_m,
            "max_abs_current": m.max_abs_current,
            "p1_min_pa": m.p1_min_pa,
            "p1_max_pa": m.p1_max_pa,
            "p2_min_pa": m.p2_min_pa,
            "p2_max_pa": m.p2_max_pa,
            **self.domain_margins(),
            "stop_time_s": self.domain.stop_time_s,
            "domain_event": None if self.domain.event is None else self.domain.event.as_dict(),
            "pressure_event": None if self.domain.pressure_event is None else self.domain.pressure_event.as_dict(),
            "controller": self.controller,
            "gains": gains_dict(self.gains),
            "scenario": self.scenario.as_dict(),
            "mode": self.mode,
            "integrator": self.integrator,
            "substeps": self.substeps if self.integrator == "rk" else None,
            "rtol": self.rtol if self.integrator == "cvodes" else None,
            "horizon_s": self.horizon_s,
        }

    def columns(self) -> dict[str, tuple[str, np.ndarray]]:
        """Column name -> (unit, samples) of :meth:`to_csv`; ``current`` has one sample fewer (i_k, k < N)."""
        cols = {"t_s": ("s", self.t), "y_d_m": ("m", self.y_d), "y_m": ("m", self.y), "error_m": ("m", self.error),
                "v_m_per_s": ("m/s", self.v), "P1_Pa": ("Pa", self.P1), "P2_Pa": ("Pa", self.P2),
                "current": ("valve current i (Eq. 8-10, x_v = kc*i)", self.current)}
        for name, values in self.controller_states.items():
            suffix, unit = CONTROLLER_STATE_UNITS.get(name, ("", "-"))
            cols[name + suffix] = (unit, values)
        return cols

    def to_csv(self, path) -> None:
        """Write the run as CSV (atomically): one row per sample t_k, named columns with units.

        Columns: ``t_s`` [s], ``y_d_m``, ``y_m``, ``error_m`` [m], ``v_m_per_s`` [m/s], ``P1_Pa``,
        ``P2_Pa`` [Pa], ``current`` (i_k, held over [t_k, t_k+1); empty in the last row, where no
        current is applied), then the controller states (``v1_m``, ``v2_m_per_s``, ``z1_m``,
        ``z2_m_per_s``, ``z3_m_per_s2``, ``e_prev_m``, ``i_prev``). Numbers in ``repr`` precision
        (round-trip exact); never NaN.
        """
        from .io import write_atomic

        cols = self.columns()
        names = list(cols)
        lines = [",".join(names)]
        for k in range(len(self.t)):
            cells = []
            for name in names:
                values = cols[name][1]
                cells.append(repr(float(values[k])) if k < len(values) else "")
            lines.append(",".join(cells))
        write_atomic(path, "\n".join(lines) + "\n")

    def to_frame(self):
        """The columns of :meth:`to_csv` as a ``pandas.DataFrame`` (pandas is optional; InputError without it).

        The last row's ``current`` is ``pd.NA`` (nullable ``Float64``), never NaN. Units are in the
        column names and in ``DataFrame.attrs["units"]``.
        """
        try:
            import pandas as pd
        except ImportError:
            raise InputError("SimResult.to_frame needs pandas: pip install pandas (or use to_csv)") from None
        cols = self.columns()
        data = {}
        for name, (_, values) in cols.items():
            if len(values) == len(self.t):
                data[name] = np.asarray(values, float)
            else:
                data[name] = pd.array(list(map(float, values)) + [None] * (len(self.t) - len(values)), dtype="Float64")
        frame = pd.DataFrame(data)
        frame.attrs["units"] = {name: unit for name, (unit, _) in cols.items()}
        return frame

    def summary(self) -> str:
        """A few human-readable lines: status, MAE, lag, extremes."""
        m = self.metrics

        def f(x, fmt, unit=""):
            return "n/a" if x is None else format(x, fmt) + unit

        g = ", ".join(f"{k}={v:g}" for k, v in gains_dict(self.gains).items())
        lines = [
            f"{self.controller.upper()} ({g}) on '{self.scenario.name}', {self.mode} mode, {self.integrator}, "
            f"T = {self.horizon_s:g} s",
            f"status: {self.status}" + ("" if self.domain.event is None else f" - {self.domain.event.message}"),
            f"MAE {f(m.mae_mm, '.4f', ' mm')}, steady-state MAE {f(m.steady_mae_mm, '.4f', ' mm')}, "
            f"lag {f(m.lag_ms, '.3f', ' ms')}",
            f"max |error| {f(m.max_abs_error_m, '.6g')} m, max |current| {f(m.max_abs_current, '.6g')}, "
            f"P1 [{f(m.p1_min_pa, '.6g')}, {f(m.p1_max_pa, '.6g')}] Pa, "
            f"P2 [{f(m.p2_min_pa, '.6g')}, {f(m.p2_max_pa, '.6g')}] Pa",
        ]
        if self.domain.stop_index is not None and self.domain.event is not None:
            n = len(self.t) - 1
            lines.append(f"metrics use the {n} sample{'' if n == 1 else 's'} before the stop at "
                         f"{self.domain.stop_time_s:.4f} s")
        return "\n".join(lines)

    def __repr__(self) -> str:
        return f"<SimResult\n{self.summary()}\n>"

    def plot(self, path=None, axes=None):
        """Position vs reference, error, current and pressures; saves to ``path`` if given."""
        import matplotlib

        if path is not None and axes is None:
            matplotlib.use("Agg", force=False)
        import matplotlib.pyplot as plt

        if axes is None:
            fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
        else:
            fig = axes[0].figure
        axes[0].plot(self.t, self.y_d, "k--", label="y_d")
        axes[0].plot(self.t, self.y, label="y")
        stroke = self.scenario.params.stroke
        for s in (stroke, -stroke):
            axes[0].axhline(s, color="r", lw=0.6, ls=":")
        axes[0].set_ylabel("position [m]")
        axes[0].legend(loc="upper right")
        axes[1].plot(self.t, 1e3 * self.error)
        axes[1].set_ylabel("error [mm]")
        axes[2].step(self.t[: len(self.current)], self.current, where="post")
        axes[2].set_ylabel("current i")
        axes[3].plot(self.t, self.P1 / 1e6, label="P1")
        axes[3].plot(self.t, self.P2 / 1e6, label="P2")
        p = self.scenario.params
        for b in (p.Pr, p.Ps):
            axes[3].axhline(b / 1e6, color="r", lw=0.6, ls=":")
        axes[3].set_ylabel("pressure [MPa]")
        axes[3].set_xlabel("t [s]")
        axes[3].legend(loc="upper right")
        axes[0].set_title(f"{self.controller.upper()} - {self.status}")
        fig.tight_layout()
        if path is not None:
            fig.savefig(path, dpi=110)
            plt.close(fig)
        return fig


def resolve_scenario(scenario, horizon=None) -> Scenario:
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if horizon is not None:
        if isinstance(horizon, bool) or not isinstance(horizon, (int, float)) or not math.isfinite(horizon) \
                or horizon <= 0:
            raise InputError(f"horizon must be a finite number of seconds > 0, got {horizon!r}")
        sc = sc.with_horizon(horizon)
    return sc


def resolve_gains(controller: str, gains):
    """One gain set of ``controller`` from any allowed form (``ehss_sym.gains.coerce_gains``)."""
    return coerce_gains(controller, gains)


def loop_config(scenario: Scenario, controller: str, mode: str = "sampled", integrator: str = "rk",
                substeps: int = DEFAULT_SUBSTEPS, rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL) -> LoopConfig:
    """The closed-loop structure for ``scenario`` (its Ts, N and plant) and the given options."""
    return LoopConfig(controller, mode, integrator, scenario.Ts, scenario.n_samples, substeps, rtol, atol,
                      scenario.plant, None if scenario.reference.kind == "sine" else scenario.reference)


def member_config(cfg: LoopConfig, scenario: Scenario) -> LoopConfig:
    """``cfg`` (controller, mode, integrator, steps, tolerances) for ``scenario``'s plant kind and reference,
    as ``loop_config`` would give it; the sample grid stays ``cfg``'s (a member shares it)."""
    return replace(cfg, plant=scenario.plant, reference=None if scenario.reference.kind == "sine" else scenario.reference)


def initial_loop_state(scenario: Scenario, cfg: LoopConfig) -> list[float]:
    y0, v0, P1, P2 = scenario.initial_state()
    yd0 = float(reference_values(scenario, 0.0)[0])
    return [y0, v0, P1, P2] + initial_controller_state(cfg.controller, cfg.mode, y0, yd0)


def run_loop(cfg: LoopConfig, X0, g, p) -> tuple[np.ndarray, np.ndarray, tuple[int, str] | None]:
    """Evaluate the closed loop; on an integrator failure, step sample by sample to locate it.

    Returns X (N+1 x nx, row k at t_k), i (N,) and the failure (k, reason) or None. CasADi's
    dump of every nesting level's inputs after a CVODES failure is swallowed (the failure is
    reported as one line in the domain event).
    """
    if cfg.integrator != "cvodes":
        return _run_loop(cfg, X0, g, p)
    with captured_output():
        return _run_loop(cfg, X0, g, p)


def _run_loop(cfg: LoopConfig, X0, g, p):
    try:
        X, i = closed_loop(cfg)(X0, g, p)
        return np.vstack([np.asarray(X0, float), np.array(X).T]), np.array(i).ravel(), None
    except RuntimeError:
        reraise_interrupt()  # CVODES's failure may be the user's Ctrl-C/SIGTERM
    sample = loop_sample(cfg)
    tk = sample_times(cfg)
    rows, cur = [np.asarray(X0, float)], []
    for k in range(cfg.n_samples):
        try:
            Xn, ik = sample(rows[-1], tk[k], g, p)
        except RuntimeError as exc:
            reraise_interrupt()
            reason = next((ln.strip() for ln in str(exc).splitlines() if "CV_" in ln or "failed" in ln),
                          str(exc).splitlines()[0] if str(exc) else "unknown")
            return np.vstack(rows), np.array(cur), (k, reason[:200])
        rows.append(np.array(Xn).ravel())
        cur.append(float(ik))
    return np.vstack(rows), np.array(cur), None


def simulate(scenario="paper", controller: str = "pd", gains=None, mode: str = "sampled",
             integrator: str = SIMULATE_INTEGRATOR, horizon: float | None = None, substeps: int = DEFAULT_SUBSTEPS,
             rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL) -> SimResult:
    """Simulate the closed loop (SPEC sections 1-4) and return a :class:`SimResult`.

    scenario: a :class:`Scenario`, a preset name (``paper``) or a ``.toml`` file.
    controller: ``pd`` or ``adrc``; gains: None (the paper's), a dict name -> value
    (others at the paper's), a gains dataclass or a sequence in ``GAIN_NAMES`` order. mode: ``sampled`` or ``continuous``
    (R9). integrator: ``cvodes`` (default; ``rtol``, ``atol``) or ``rk`` (RK4, ``substeps`` per
    sample; fast, but loses accuracy where a pressure rides Ps or Pr, see ``docs/MODEL.md``). horizon: seconds, overriding the scenario's (whole number of samples).
    """
    check_controller(controller)
    sc = resolve_scenario(scenario, horizon)
    g_obj = resolve_gains(controller, gains)
    cfg = loop_config(sc, controller, mode, integrator, substeps, rtol, atol)
    X0 = initial_loop_state(sc, cfg)
    p = parameter_vector(sc)
    X, cur, failure = run_loop(cfg, X0, gains_vector(g_obj), p)
    t_all = sample_times(cfg)[: len(X)]
    par = sc.params
    # the reduced plant (Eq. 15) has no chambers: only the finiteness checks apply to it
    stroke = par.stroke if sc.has_chambers else math.inf
    dom = check_domain(t_all, X, cfg.state_names, stroke, par.Pr, par.Ps, failure, sc.Ts)
    end = len(X) if dom.stop_index is None else dom.stop_index
    t = t_all[:end]
    X = X[:end]
    cur = cur[: min(end, len(cur))]

    def yd_of(tt):
        return reference_values(sc, tt)[0]

    yd = yd_of(t)
    metrics = compute_metrics(t, X[:, 0], yd, cur, X[:, 2], X[:, 3], None if dom.stop_index is None else end,
                              sc.period_samples, yd_of, sc.Ts)
    states = {name: X[:, 4 + k] for k, name in enumerate(cfg.state_names[4:])}
    return SimResult(sc, controller, g_obj, mode, integrator, t, X[:, 0], yd, X[:, 1], X[:, 2], X[:, 3], cur,
                     states, dom, metrics, substeps, rtol)
