"""What reproduces the paper's numbers? A documented grid of hypotheses (issue 9, section 2).

Each hypothesis is a labelled scenario (plus a control mode) saying what it changes against SPEC.md
and why an author might have simulated it. None of them is the paper's model: every row is labelled
NOT the paper's model (``paper`` itself is the reference row). Both controllers run with the paper's
gains (PD Kp = 2, Kd = 0.06; Table II) with CVODES; each row records MAE and lag against the paper's
four figures (PD 12.58 mm, 2 ms; ADRC 12.37 mm, 1 ms), whether the runs stay physical, and a distance

    d = mean over the four figures of |log10(measured / paper)|,

with a missing figure (the run stopped before the last period, so no lag) counted as a factor 100
(|log10| = 2) and a lag below 0.05 ms taken as 0.05 ms. Rows are ranked by d.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

from ehss_sym.gains import ADRCGains, PDGains
from ehss_sym.scenario import preset, with_overrides
from ehss_sym.simulation import simulate

PAPER_FIGURES = {"pd_mae_mm": 12.58, "pd_lag_ms": 2.0, "adrc_mae_mm": 12.37, "adrc_lag_ms": 1.0}
MISSING_LOG10 = 2.0
"""|log10(measured/paper)| charged for a figure the run cannot give (a stopped run has no lag)."""
LAG_FLOOR_MS = 0.05
RTOL = 1e-10
MAE_RTOL = 0.10
LAG_ATOL_MS = 0.5


@dataclass(frozen=True)
class Hypothesis:
    """One guess about what the authors simulated."""

    name: str
    what: str
    """What changes against SPEC.md."""
    why: str
    """Why it is plausible."""
    overrides: dict = field(default_factory=dict)
    """Scenario keys by SPEC name (``ehss_sym.scenario.with_overrides``)."""
    base: str = "paper"
    """Preset it starts from."""
    mode: str = "sampled"
    """Control mode (R9)."""
    pd_gain_scale: float = 1.0
    """Factor on the paper's PD gains (1000: Kp = 2 A/mm, Kd = 0.06 A s/mm, position read in mm)."""


P = preset("paper").params
HYPOTHESES: tuple[Hypothesis, ...] = (
    Hypothesis("paper", "nothing: SPEC.md as written", "the reference row"),
    Hypothesis("continuous", "continuous-time control instead of 1 kHz sampling", "Simulink models are often "
               "continuous", mode="continuous"),
    Hypothesis("current-mA", "the controller's output read as mA by the valve (kc x 1e-3)",
               "servo-valve currents are usually given in mA", {"kc": P.kc * 1e-3}),
    Hypothesis("current-kA", "the valve's current read 1000x larger (kc x 1e3)", "the reverse unit slip",
               {"kc": P.kc * 1e3}),
    Hypothesis("kq-x10", "flow gain kq x 10", "a misplaced power of ten in Table I", {"kq": P.kq * 10}),
    Hypothesis("kq-x0.1", "flow gain kq / 10", "a misplaced power of ten in Table I", {"kq": P.kq * 0.1}),
    Hypothesis("beta-x100", "bulk modulus 2e9 Pa instead of 2e7", "2e7 Pa is 100x below mineral oil (~1.4e9-2e9)",
               {"beta": P.beta * 100}),
    Hypothesis("pressures-x10", "Ps = 20 MPa, Pr = 0.5 MPa (MPa read as 10x)", "20 MPa is a usual supply pressure",
               {"Ps": P.Ps * 10, "Pr": P.Pr * 10}),
    Hypothesis("V0-x10", "V0 x 10 (stroke 6.5 m)", "a volume unit slip", {"V0": P.V0 * 10}),
    Hypothesis("long-stroke", "V0 = 2.3e-4 m^3 (stroke 1.30 m covers the reference)",
               "the reference's pi/4 m exceeds the printed stroke", base="long-stroke"),
    Hypothesis("reduced", "the reduced model Eq. 15 (y'' = i + f_b) as the plant", "the ESO's own model",
               base="reduced"),
    Hypothesis("reduced-continuous", "reduced model and continuous control", "both of the above",
               base="reduced", mode="continuous"),
    Hypothesis("no-disturbance", "f_b = 0", "a different disturbance", {"fb_amplitude": 0.0}),
    Hypothesis("disturbance-x100", "f_b x 100 (1 m/s^2)", "a different disturbance", {"fb_amplitude": 1.0}),
    Hypothesis("beta-x100+long-stroke", "beta x 100 and V0 = 2.3e-4", "oil bulk modulus and a stroke that fits",
               {"beta": P.beta * 100}, base="long-stroke"),
    Hypothesis("beta-x100+kq-x10", "beta x 100 and kq x 10", "two Table I slips", {"beta": P.beta * 100,
                                                                                  "kq": P.kq * 10}),
    Hypothesis("current-kA+beta-x100", "kc x 1e3 and beta x 100", "two slips", {"kc": P.kc * 1e3,
                                                                               "beta": P.beta * 100}),
    Hypothesis("pd-gains-per-mm", "PD gains per mm (Kp = 2000 A/m, Kd = 60 A s/m)",
               "a position in mm in the PD law (the paper's figures are in mm)", pd_gain_scale=1000.0),
    Hypothesis("pd-gains-per-mm+reduced", "PD gains per mm on the reduced model", "both of the above",
               base="reduced", pd_gain_scale=1000.0),
    Hypothesis("pd-gains-per-mm+long-stroke", "PD gains per mm, V0 = 2.3e-4", "gain units and a stroke that fits",
               base="long-stroke", pd_gain_scale=1000.0),
    Hypothesis("positions-in-mm+long-stroke", "both controllers read y in mm (= the valve sees 1000x the current, "
               "kc x 1e3), V0 = 2.3e-4", "the paper's figures are in mm; a linear controller fed mm outputs 1000x",
               {"kc": P.kc * 1e3}, base="long-stroke"),
    Hypothesis("positions-in-mm+reduced", "both controllers in mm on the reduced model (reduced b0 = 1000)",
               "Eq. 15 with a mm position", {"reduced_b0": 1000.0}, base="reduced"),
    Hypothesis("pd-gains-per-mm+beta-x100+long-stroke", "PD gains per mm, beta x 100, V0 = 2.3e-4",
               "three slips", {"beta": P.beta * 100}, base="long-stroke", pd_gain_scale=1000.0),
    Hypothesis("amplitude-0.6", "reference amplitude 0.6 m (inside the stroke)", "a reference that the printed "
               "stroke allows", {"yd_amplitude": 0.6}),
)


def scenario_of(h: Hypothesis, horizon: float | None = None):
    sc = with_overrides(preset(h.base), h.overrides, name=h.name)
    return sc if horizon is None else sc.with_horizon(horizon)


def _log_dist(measured, paper: float) -> float:
    if measured is None:
        return MISSING_LOG10
    return abs(math.log10(max(measured, LAG_FLOOR_MS) / paper))


def run_hypothesis(h: Hypothesis, horizon: float | None = None) -> dict:
    """Both controllers with the paper's gains on ``h``; figures, physicality, distance."""
    sc = scenario_of(h, horizon)
    out = {"name": h.name, "what": h.what, "why": h.why, "mode": h.mode, "base": h.base,
           "pd_gain_scale": h.pd_gain_scale,
           "overrides": dict(h.overrides), "label": "reference row (SPEC.md)" if h.name == "paper"
           else f"'{h.name}' is NOT the paper's model"}
    runs = {}
    pd = PDGains(Kp=PDGains().Kp * h.pd_gain_scale, Kd=PDGains().Kd * h.pd_gain_scale)
    for ctrl, g in (("pd", pd), ("adrc", ADRCGains())):
        r = simulate(sc, ctrl, g, h.mode, rtol=RTOL, atol=RTOL)
        m = r.metrics
        runs[ctrl] = {"status": r.status, "mae_mm": m.mae_mm, "lag_ms": m.lag_ms, "stop_time_s": r.domain.stop_time_s,
                      "physical": r.status == "ok"}
    out["runs"] = runs
    figs = {"pd_mae_mm": runs["pd"]["mae_mm"], "pd_lag_ms": runs["pd"]["lag_ms"],
            "adrc_mae_mm": runs["adrc"]["mae_mm"], "adrc_lag_ms": runs["adrc"]["lag_ms"]}
    # a stopped run's MAE covers only the samples before the stop: it is not a figure of the horizon
    for ctrl in ("pd", "adrc"):
        if runs[ctrl]["stop_time_s"] is not None:
            figs[f"{ctrl}_mae_mm"] = None
    out["figures"] = figs
    out["distance"] = sum(_log_dist(figs[k], PAPER_FIGURES[k]) for k in PAPER_FIGURES) / len(PAPER_FIGURES)
    out["physical"] = all(r["physical"] for r in runs.values())
    out["reproduced"] = {k: figs[k] is not None and (abs(figs[k] - PAPER_FIGURES[k]) <= MAE_RTOL * PAPER_FIGURES[k]
                                                     if "mae" in k else abs(figs[k] - PAPER_FIGURES[k]) <= LAG_ATOL_MS)
                         for k in PAPER_FIGURES}
    return out


def run_grid(hypotheses=HYPOTHESES, horizon: float | None = None, log=print) -> list[dict]:
    """Every hypothesis, ranked by distance (ties by name)."""
    rows = []
    for h in hypotheses:
        log(f"  hypothesis {h.name}")
        rows.append(run_hypothesis(h, horizon))
    rows.sort(key=lambda r: (r["distance"], r["name"]))
    for k, r in enumerate(rows, 1):
        r["rank"] = k
    return rows


def verdict(rows: list[dict]) -> tuple[str, str]:
    """explained: one physical hypothesis reproduces all four figures. partly explained: some hypothesis
    reproduces one controller's MAE and lag, or each controller's MAE is reproduced by some hypothesis
    (physical or not: the reason says which). unexplained: otherwise."""
    for r in rows:
        if r["physical"] and all(r["reproduced"].values()):
            return "explained", f"'{r['name']}' reproduces all four figures and stays physical"

    def phys(r):
        return "physical" if r["physical"] else "NOT physical: " + "/".join(x["status"] for x in r["runs"].values())

    parts = []
    for ctrl in ("pd", "adrc"):
        full = [r for r in rows if r["reproduced"][f"{ctrl}_mae_mm"] and r["reproduced"][f"{ctrl}_lag_ms"]]
        mae = [r for r in rows if r["reproduced"][f"{ctrl}_mae_mm"]]
        if full:
            b = full[0]
            parts.append((2, f"{ctrl.upper()} MAE and lag by '{b['name']}' ({b['figures'][f'{ctrl}_mae_mm']:.2f} mm, "
                             f"{b['figures'][f'{ctrl}_lag_ms']:.2f} ms, {phys(b)})"))
        elif mae:
            b = mae[0]
            lag = b["figures"][f"{ctrl}_lag_ms"]
            parts.append((1, f"{ctrl.upper()} MAE only by '{b['name']}' ({b['figures'][f'{ctrl}_mae_mm']:.2f} mm, lag "
                             f"{'n/a' if lag is None else f'{lag:.2f} ms'}, {phys(b)})"))
        else:
            parts.append((0, f"{ctrl.upper()}: no hypothesis reproduces its MAE"))
    why = "; ".join(p[1] for p in parts) + "; no single physical hypothesis reproduces all four"
    scores = [p[0] for p in parts]
    if max(scores) == 2 or min(scores) >= 1:
        return "partly explained", why
    if max(scores) == 1 and not any(r["physical"] for r in rows if any(r["reproduced"].values())):
        why += " (the closest is not physical)"
    return "unexplained", why
