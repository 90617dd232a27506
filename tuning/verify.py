"""``python -m tuning.verify``: a verdict on the paper's claims, with the evidence.

Regenerates ``REPORT.md``, ``verification.json`` (every number of the report) and the figures
under ``figures/`` in ``--out`` (default ``results/``). It reuses ``tuned_gains.json`` there when
its settings match (scenario ``paper``, sampled, rk, the same horizon), otherwise it runs the
tuning itself (``tuning.optimize``, into a private directory) and adds ``tuned_gains.*`` to its
outputs. ``--quick`` uses a 1 s horizon and small grids (smoke tests) and, unless ``--out`` is
given, writes into a new temporary directory (never over ``results/``).

All outputs are ONE set (``ehss_sym.io.write_output_set``): figures are rendered to bytes, the
report and JSON built, and only then is everything replaced together under the directory's lock.
An interrupt (Ctrl-C or SIGTERM) at any stage exits 130 with one line and leaves the previous set
as it was. Exit status: 0 done; 2 bad input (one line, nothing written: includes a corrupt,
truncated or incomplete ``tuned_gains.json``); 1 internal failure; 130 interrupted.
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import os
import tempfile
import time

import numpy as np

from ehss_sym.batch import batch_metrics
from ehss_sym.cli import debug_enabled
from ehss_sym.errors import InputError
from ehss_sym.gains import ADRCGains, PDGains, gains_dict, make_gains
from ehss_sym.gains import CONTROLLERS
from ehss_sym.io import OneLineArgumentParser, Terminated, check_output_set, json_text, run_guarded, write_output_set
from ehss_sym.linearize import loop_spectral_radius
from ehss_sym.progress import PrintLog
from ehss_sym.provenance import versions
from ehss_sym.scenario import preset
from ehss_sym.simulation import simulate

from . import figures, optimize, report_extra
from .tables import TABLE_FILES, path_text, per_sample, probe_text
from .bandwidth import adrc_from_bandwidths, bandwidths_of
from .limits import stroke_bound_closed_form, stroke_bound_samples
from .robustness import OUTPUT_FILES as ROBUSTNESS_FILES
from .table2 import b0_scan, plant_input_gains, table2_runs
from .zn import oscillation_growth, ultimate_gain, zn_pd_gains

PROG = "verify"
PAPER = {"adrc_mae_mm": 12.37, "pd_mae_mm": 12.58, "adrc_lag_ms": 1.0, "pd_lag_ms": 2.0, "pd_Kp": 2.0, "pd_Kd": 0.06}
MAE_RTOL = 0.10
"""A measured MAE within 10 % of the paper's counts as reproduced."""
LAG_ATOL_MS = 0.5
"""A measured lag within half a sample (0.5 ms) of the paper's counts as reproduced."""
RTOL = 1e-10
"""CVODES tolerance of the report's runs: tuned loops ride the pressure bounds, where the default
1e-8 moves a pressure by ~10 Pa and can flip ``ok``/``left_domain`` (the tuning's trust check
uses the same 1e-10)."""
GAIN_RTOL = 0.20
"""Ziegler-Nichols gains within 20 % of the paper's count as reproduced."""
EXPLANATORY = ("reduced", "long-stroke")


def build_parser() -> OneLineArgumentParser:
    p = OneLineArgumentParser(prog=PROG, usage="python -m tuning.verify [--quick] [--out DIR] [--quiet]",
                              allow_abbrev=False,
                              description="Check the paper's claims on the model of SPEC.md and write the report.",
                              epilog="exit status: 0 done; 2 bad input (one line, nothing written); 1 internal "
                                     "failure; 130 interrupted (Ctrl-C or SIGTERM; nothing replaced).")
    p.add_argument("--quick", action="store_true",
                   help="1 s horizon, small grids (smoke test); without --out it writes into a new temporary "
                        "directory, never over results/")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output directory, must exist (default: results/; with --quick a new temporary one)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def _num(x):
    return None if x is None or (isinstance(x, float) and not math.isfinite(x)) else x


def run_summary(r) -> dict:
    m = r.metrics
    return {"status": r.status, "stop_time_s": r.domain.stop_time_s, "mae_mm": m.mae_mm,
            "steady_mae_mm": m.steady_mae_mm, "lag_ms": m.lag_ms, "max_abs_current": m.max_abs_current,
            "event": None if r.domain.event is None else r.domain.event.message}


def radius(sc, controller: str, gains) -> float:
    return loop_spectral_radius(sc, controller, gains)


def gain_set_runs(sc, sets: dict) -> tuple[dict, dict]:
    """Each named (controller, gains) in both modes with CVODES; returns (numbers, sampled results)."""
    numbers, results = {}, {}
    for name, (ctrl, g) in sets.items():
        entry = {"controller": ctrl, "gains": gains_dict(g), "spectral_radius": radius(sc, ctrl, g)}
        for mode in ("sampled", "continuous"):
            r = simulate(sc, ctrl, g, mode, rtol=RTOL, atol=RTOL)
            entry[mode] = run_summary(r)
            if mode == "sampled":
                results[name] = r
        numbers[name] = entry
    return numbers, results


FIGURES = ("fig4_eso.png", "fig5_tracking.png", "fig6_error.png", "landscape.png") + tuple(
    f"{name}_fig5_tracking.png" for name in EXPLANATORY)
"""The figures of the report (under ``figures/``)."""
BODE_FIGURE = "figures/loop_bode.png"
"""Bode and Nyquist plots of the loop broken at the valve, for the tuned gain sets (python-control)."""
OUTPUTS = ("REPORT.md", "verification.json") + tuple(f"figures/{f}" for f in FIGURES) + ROBUSTNESS_FILES + (BODE_FIGURE,)
"""verify's own output set (plus ``tuned_gains.*`` when it tuned)."""


def _bad_report(path: str, why: str) -> InputError:
    return InputError(f"{path!r} is not a usable tuning report ({why}): remove it or regenerate it with "
                      "python -m tuning.optimize --out DIR")


def read_tuning_report(path: str) -> dict:
    """The tuning report at ``path``, checked; InputError (one line) if it is corrupt, truncated or
    incomplete (not UTF-8, not JSON, missing ``settings``/``gain_sets``, malformed gain sets)."""
    try:
        with open(path, "rb") as fh:
            raw = fh.read()
    except OSError as exc:
        raise InputError(f"{path!r} cannot be read: {exc.strerror or exc}") from None
    try:
        report = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise _bad_report(path, "not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise _bad_report(path, f"not valid JSON: {exc.msg} at line {exc.lineno}") from None
    if not isinstance(report, dict) or not isinstance(report.get("settings"), dict) \
            or not isinstance(report.get("gain_sets"), list):
        raise _bad_report(path, "no 'settings' object or 'gain_sets' list")
    for k, entry in enumerate(report["gain_sets"]):
        if not isinstance(entry, dict) or entry.get("controller") not in CONTROLLERS \
                or not isinstance(entry.get("label"), str) or not isinstance(entry.get("gains"), dict):
            raise _bad_report(path, f"gain set {k} lacks a controller, label or gains")
        try:
            make_gains(entry["controller"], entry["gains"])
        except (InputError, TypeError) as exc:
            raise _bad_report(path, f"gain set {k}: {exc}") from None
    return report


def tuned_report_matches(report: dict, horizon: float) -> bool:
    """True when ``report`` was tuned with the settings verify needs (paper, sampled, rk, horizon, both)."""
    want = {"scenario": "paper", "mode": "sampled", "integrator": "rk", "horizon_s": horizon}
    settings = report["settings"]
    have = {k: settings.get(k) for k in want}
    controllers = settings.get("controllers")
    return have == want and isinstance(controllers, list) and set(map(str, controllers)) == {"pd", "adrc"}


def run_tuning(horizon: float, quick: bool, quiet: bool) -> tuple[dict, dict[str, bytes]]:
    """Run ``tuning.optimize`` into a private directory; return its report and its four files.

    Its one-line error becomes this command's (InputError, KeyboardInterrupt or RuntimeError), so
    verify prints one line and the right exit status (130 for an interrupt)."""
    with tempfile.TemporaryDirectory(prefix="ehss_verify_tune_") as d:
        argv = ["--out", d, "--horizon", str(horizon)] + (["--runs", "2", "--evals", "150", "--max-iter", "60",
                                                           "--sets", "tuned"] if quick else [])
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            code = optimize.main(argv + (["--quiet"] if quiet else []))
        message = next((ln for ln in err.getvalue().splitlines() if ln.startswith(optimize.PROG + ":")), "")
        detail = message.split(": ", 2)[-1] if message else f"exit status {code}"
        if code == 130:
            raise (Terminated if "SIGTERM" in message else KeyboardInterrupt)()
        if code == 2:
            raise InputError(f"tuning: {detail}")
        if code != 0:
            raise RuntimeError(f"tuning failed: {detail}")
        files = {name: open(os.path.join(d, name), "rb").read() for name in TABLE_FILES}
    return read_tuning_report_text(files["tuned_gains.json"]), files


def read_tuning_report_text(data: bytes) -> dict:
    return json.loads(data.decode("utf-8"))


def load_tuned(out: str, horizon: float, quick: bool, quiet: bool, log) -> tuple[dict, dict[str, bytes]]:
    """(tuning report, new tuned_gains files or {}): reuse ``out/tuned_gains.json`` if it matches."""
    path = os.path.join(out, "tuned_gains.json")
    if os.path.isfile(path):
        report = read_tuning_report(path)
        if tuned_report_matches(report, horizon):
            log(f"reusing {path}")
            return report, {}
        log(f"{path} has other settings than scenario paper, sampled, rk, T = {horizon:g} s, both: tuning again")
    return run_tuning(horizon, quick, quiet)


def run_robustness(tuned_report: dict, quick: bool, quiet: bool) -> tuple[dict, dict[str, bytes]]:
    """``python -m tuning.robustness`` on the tuning report's gain sets (1000 plants of the ``practical``
    set; 50 with ``--quick``), into a private directory; its report and its output files."""
    from . import robustness

    with tempfile.TemporaryDirectory(prefix="ehss_verify_mc_") as d:
        gains = os.path.join(d, "tuned_gains.json")
        with open(gains, "w", encoding="utf-8") as fh:
            json.dump(tuned_report, fh)
        out = os.path.join(d, "out")
        os.mkdir(out)
        argv = ["--gains", gains, "--out", out] + (["--samples", "50"] if quick else []) + (["--quiet"] if quiet else [])
        err = io.StringIO()
        with contextlib.redirect_stderr(err):
            code = robustness.main(argv, gains_label="tuned_gains.json (the gain sets of this verify run)")
        if code == 130:
            raise KeyboardInterrupt
        if code != 0:
            raise RuntimeError(f"robustness failed: {err.getvalue().strip()[-300:]}")
        files = {name: open(os.path.join(out, name), "rb").read() for name in ROBUSTNESS_FILES}
    return json.loads(files["robustness.json"].decode("utf-8")), files


def bode_png(sc, tuned_report: dict) -> bytes:
    """``figures/loop_bode.png``: the broken loop of every non-paper gain set (a note if python-control is
    missing)."""
    from ehss_sym.io import figure_bytes

    sets = {f"{s['controller']} {s['label']}": (s["controller"], s["gains"]) for s in tuned_report["gain_sets"]
            if s["label"] != "paper"}
    try:
        from ehss_sym.control_export import plot_loop_bode

        fig = plot_loop_bode(sc, sets)
    except (ImportError, InputError) as exc:
        from matplotlib.figure import Figure

        fig = Figure(figsize=(6, 1.5))
        fig.text(0.05, 0.5, f"no Bode figure: {exc}")
    return figure_bytes(fig)


def robustness_lines(rob: dict) -> list[str]:
    """The report's section on the Monte Carlo check of every tuned gain set."""
    s = rob["settings"]
    L = ["## Robustness: the gain sets on an uncertain plant", "",
         f"`python -m tuning.robustness`: {s['samples']} plants drawn uniformly (seed {s['seed']}) from the "
         f"uncertainty set '{s['uncertainty_set']}'; a run counts as ok when its status is ok and every margin of "
         f"the set held. Target for the `robust` sets: fraction ok >= {rob['target_fraction_ok']}.", "",
         "| controller | gain set | fraction ok | MAE p50 [mm] | MAE p95 [mm] | MAE max [mm] | verdict | "
         "other references ok |",
         "|---|---|---|---|---|---|---|---|"]
    for e in rob["gain_sets"]:
        if e["label"] == "robust":
            verdict = "meets the target" if e["fraction_ok"] >= rob["target_fraction_ok"] else "MISSES the target"
        else:
            verdict = "not usable on an uncertain plant" if e["fraction_ok"] < 0.9 else "holds on most plants"
        L.append(f"| {e['controller']} | {e['label']} | {e['fraction_ok']:.3f} | {_fmt(e.get('mae_mm_p50'))} | "
                 f"{_fmt(e.get('mae_mm_p95'))} | {_fmt(e.get('mae_mm_max'))} | {verdict} | "
                 f"{e.get('other_references_ok', 'n/a')}/{e.get('other_references', 'n/a')} |")
    L += ["", "The nominal `tuned` sets ride the domain's bounds on the exact Table I plant; they are not meant "
              "to survive a plant off by 10 %, and the table says so. 'Other references': the nominal plant "
              "under moves of 0.3-0.5 m that hold still afterwards and a sine inside the stroke, none of which "
              "the tuning sees (the nominal sets see the paper's sine only, the robust sets also their set's "
              "move of +0.4 m in 0.75 s); ok as in the Monte Carlo. A set tuned on the paper's sine alone need "
              "not carry over. Details: `robustness.md`.", ""]
    return L


def tuning_outcomes(report: dict) -> list[dict]:
    """How each tuned gain set of ``tuned_gains.json`` ended: certificate, agreement of the independent runs,
    the descent probe of an uncertified answer, and how far the tuner's RK4 run is from CVODES."""
    rows = []
    for s in report["gain_sets"]:
        if s["label"] == "paper":
            continue
        cert, dev = s.get("certificate") or {}, (s.get("check") or {}).get("path_deviation")
        rows.append({"controller": s["controller"], "label": s["label"], "mae_mm": s["mae_mm"],
                     "worst_mae_mm": s.get("worst_mae_mm"), "converged": cert.get("converged"),
                     "optimality": cert.get("optimality"), "tolerance": cert.get("tolerance"),
                     "termination": s.get("termination"), "agreement": s.get("agreement"),
                     "found_by": s.get("found_by"), "probe": cert.get("probe"), "path": cert.get("path"),
                     "back_off": cert.get("back_off"),
                     "path_pressure": None if not dev else max(dev["P1_over_span"], dev["P2_over_span"]),
                     "path_y": None if not dev else dev["y_over_stroke"],
                     "path_at": None if not dev else f"{dev['worst']} at {dev['worst_t_s']:.3f} s",
                     "path_substeps": (s.get("check") or {}).get("path_substeps")})
    return rows


def tuning_lines(rows: list[dict]) -> list[str]:
    """The report's section on how each tuning answer ended (``tuning_outcomes``)."""
    L = ["## Tuning: how each answer ended", "",
         "From `tuned_gains.json`. Certificate: relative KKT residual of the smooth problem against its tolerance; "
         "agreement: independent runs within 0.5 % of the winner; RK4 vs CVODES: the largest difference of the "
         "tuner's run of the winner from CVODES at rtol 1e-10 at any sample (P1, P2 over Ps - Pr; y over the stroke).",
         "", "| controller | gain set | MAE [mm] | certificate | agreement | RK4 vs CVODES: pressure, y |",
         "|---|---|---|---|---|---|"]
    for r in rows:
        mae = _fmt(r["mae_mm"], "#.4g") + ("" if r["worst_mae_mm"] is None else f" (worst {_fmt(r['worst_mae_mm'], '#.4g')})")
        if r["converged"]:
            cert = f"converged{per_sample(r)}, KKT {r['optimality']:.1e} <= {r['tolerance']:.0e}"
        else:
            opt = "n/a" if r["optimality"] is None else f"{r['optimality']:.1e}"
            cert = f"**NOT converged** ({r['termination']}), KKT {opt}" + probe_text(r["probe"]) + path_text(r["path"])
        a = r["agreement"]
        agree = "n/a" if not a else f"{a['within_0.5%']}/{a['runs']}"
        if _started(r):
            agree += f"; found by {r['found_by']}"
        path = "n/a" if r["path_pressure"] is None else \
            f"x{r['path_substeps']}: {r['path_pressure']:.1e}, {r['path_y']:.1e} ({r['path_at']})"
        L.append(f"| {r['controller']} | {r['label']} | {mae} | {cert} | {agree} | {path} |")
    L += ["", "A difference above 1e-3 of Ps - Pr means the tuner computed its pressure constraints on an unresolved "
              "trajectory near the stroke end (the answer still stands: its CVODES run stays in the domain). "
              "See `tuning.optimize.TUNING_SUBSTEPS` and issue 8's note."]
    once = [f"{r['controller']} {r['label']}" for r in rows if r["agreement"] and r["agreement"]["runs"] > 1
            and r["agreement"]["within_0.5%"] < 2 and not _started(r)]
    if once:
        L += ["", f"Reached by one independent run only: {', '.join(once)}. Their MAE is the best value found once, "
                  "an upper bound on what the gains can do, not yet a reproduced optimum."]
    started = [f"{r['controller']} {r['label']}" for r in rows if _started(r)]
    if started:
        L += ["", f"Found by a start from the `tuned` winner (`found_by`: its local phase, or for a nominal set "
                  f"its per-sample stage), not by an independent run: "
                  f"{', '.join(started)} (`tuning.optimize.FROM_TUNED`). Whether it holds on other seeds: "
                  "`results/seeds.md` (`python -m tuning.seeds`)."]
    return L + [""]


def _started(row: dict) -> bool:
    """The winner came from a start at another set's winner (``found_by`` ``the tuned start``), not a run."""
    return bool(row.get("found_by")) and not str(row["found_by"]).startswith("run ")


def tuned_gains(report: dict, controller: str):
    entry = next((s for s in report["gain_sets"] if s["controller"] == controller and s["label"] == "tuned"), None)
    return None if entry is None else make_gains(controller, entry["gains"])


def ziegler_nichols(sc) -> dict:
    ug = ultimate_gain(sc)
    zn = zn_pd_gains(ug.Ku, ug.Tu)
    r = simulate(sc, "pd", zn)
    return {"Ku": ug.Ku, "Tu_s": ug.Tu, "y_eq_m": ug.y_eq, "zn_gains": zn,
            "growth_at_0.95Ku": oscillation_growth(sc, 0.95 * ug.Ku, ug),
            "growth_at_1.05Ku": oscillation_growth(sc, 1.05 * ug.Ku, ug),
            "zn_run": run_summary(r), "zn_spectral_radius": radius(sc, "pd", PDGains(**zn))}


def landscape_grid(sc, w_o, w_c) -> dict:
    """MAE and status of the bandwidth family (w_td = 1000, b0 = 1) over the grid (rk, sampled),
    every grid point in one batch (``ehss_sym.batch``)."""
    points = [(wo, wc) for wo in w_o for wc in w_c]
    res = batch_metrics(sc, "adrc", [adrc_from_bandwidths(wo, wc) for wo, wc in points])
    n = len(w_c)
    return {"w_o": list(map(float, w_o)), "w_c": list(map(float, w_c)),
            "mae_mm": [list(res.mae_mm[a * n:(a + 1) * n]) for a in range(len(w_o))],
            "status": [list(res.status[a * n:(a + 1) * n]) for a in range(len(w_o))]}


def verdict_mae(paper: float, runs: list[dict]) -> tuple[str, str]:
    ok = [r for r in runs if r["status"] == "ok" and r["mae_mm"] is not None]
    if not ok:
        return "not reproduced", "the run does not stay in the model's domain (" + \
            "; ".join(f"{r['status']} at {r['stop_time_s']} s" for r in runs) + ")"
    if all(abs(r["mae_mm"] - paper) <= MAE_RTOL * paper for r in ok):
        return "reproduced", f"within {MAE_RTOL:.0%} of {paper} mm"
    return "not reproduced", "measured " + ", ".join(f"{r['mae_mm']:.2f} mm" for r in ok) + f" vs {paper} mm"


def verdict_lag(paper: float, runs: list[dict]) -> tuple[str, str]:
    ok = [r for r in runs if r["lag_ms"] is not None]
    if not ok:
        return "not reproduced", "no lag: the run stops before the last whole period (" + \
            "; ".join(f"{r['status']} at {r['stop_time_s']} s" for r in runs) + ")"
    if all(abs(r["lag_ms"] - paper) <= LAG_ATOL_MS for r in ok):
        return "reproduced", f"within {LAG_ATOL_MS} ms of {paper} ms"
    return "not reproduced", "measured " + ", ".join(f"{r['lag_ms']:.2f} ms" for r in ok) + f" vs {paper} ms"


def claims(sets: dict, zn: dict, table2: dict) -> list[dict]:
    pd, adrc = sets["PD paper"], sets["Table II"]
    pd_runs, adrc_runs = [pd["sampled"], pd["continuous"]], [adrc["sampled"], adrc["continuous"]]

    def measured(runs, key, unit):
        return "; ".join(f"{m}: {_fmt(r[key])} {unit} ({r['status']})" for m, r in zip(("sampled", "continuous"), runs))

    rows = []
    for claim, paper, check, runs, key, unit, evidence in (
            ("ADRC MAE", "adrc_mae_mm", verdict_mae, adrc_runs, "mae_mm", "mm", "Table II section; fig5_tracking.png"),
            ("PD MAE", "pd_mae_mm", verdict_mae, pd_runs, "mae_mm", "mm", "PD section; fig5_tracking.png, fig6_error.png"),
            ("ADRC lag", "adrc_lag_ms", verdict_lag, adrc_runs, "lag_ms", "ms", "Table II section"),
            ("PD lag", "pd_lag_ms", verdict_lag, pd_runs, "lag_ms", "ms", "PD section")):
        v, why = check(PAPER[paper], runs)
        rows.append({"claim": claim, "paper": f"{PAPER[paper]:g} {unit}", "measured": measured(runs, key, unit),
                     "verdict": v, "reason": why, "evidence": evidence})
    g = zn["zn_gains"]
    close = abs(g["Kp"] - PAPER["pd_Kp"]) <= GAIN_RTOL * PAPER["pd_Kp"] and \
        abs(g["Kd"] - PAPER["pd_Kd"]) <= GAIN_RTOL * PAPER["pd_Kd"]
    rows.append({"claim": "PD gains from Ziegler-Nichols", "paper": "Kp = 2, Kd = 0.06",
                 "measured": f"Ku = {zn['Ku']:.4g} A/m, Tu = {1e3 * zn['Tu_s']:.4g} ms -> Kp = {g['Kp']:.4g}, "
                             f"Kd = {g['Kd']:.4g}",
                 "verdict": "reproduced" if close else "not reproduced",
                 "reason": f"classic Z-N PD (Kp = 0.8 Ku, Kd = Kp Tu/8) on this model "
                           f"{'agrees' if close else 'disagrees'} with the paper's gains",
                 "evidence": "Ziegler-Nichols section"})
    stable = table2["spectral_radius"] < 1 and all(r["status"] == "ok" for r in adrc_runs)
    beats = stable and all(a["mae_mm"] < p["mae_mm"] for a, p in zip(adrc_runs, pd_runs))
    rows.append({"claim": "Table II gains make the loop stable and beat PD", "paper": "yes",
                 "measured": f"spectral radius {table2['spectral_radius']:.4f}; "
                             + measured(adrc_runs, "stop_time_s", "s stop"),
                 "verdict": "reproduced" if beats else "not reproduced",
                 "reason": "the sampled loop linearised at the start is " + ("stable" if table2["spectral_radius"] < 1
                                                                             else "unstable")
                           + ("" if stable else "; the nonlinear run leaves the domain"),
                 "evidence": "Table II section; fig4_eso.png"})
    return rows


def _fmt(x, spec=".4g") -> str:
    return "n/a" if x is None else format(x, spec)


def explanatory(name: str, horizon: float) -> dict:
    sc = preset(name).with_horizon(horizon)
    sets = {"PD paper": ("pd", PDGains()), "Table II": ("adrc", ADRCGains())}
    numbers, results = gain_set_runs(sc, sets)
    out = {"label": f"'{name}' is NOT the paper's model", "gain_sets": numbers}
    if sc.has_chambers:
        out["ziegler_nichols"] = ziegler_nichols(sc)
        out["stroke_bound_mm"] = 1e3 * stroke_bound_closed_form(sc)
    return out, results


def render_report(v: dict) -> str:
    s = v["settings"]
    L = ["# Verification of Yu et al. (2019) on the model of SPEC.md", ""]
    if s["quick"]:
        L += [f"**QUICK MODE: horizon {s['horizon_s']} s, small grids. Not the paper's set-up; smoke test only.**", ""]
    L += [f"Generated by `python -m tuning.verify{' --quick' if s['quick'] else ''}`; every number is in "
          "`verification.json`. Scenario `paper` (SPEC sections 1-4), CVODES unless stated.", "",
          "## Claims", "", "| claim | paper | measured (paper scenario) | verdict | reason | evidence |",
          "|---|---|---|---|---|---|"]
    L += [f"| {c['claim']} | {c['paper']} | {c['measured']} | **{c['verdict']}** | {c['reason']} | {c['evidence']} |"
          for c in v["claims"] + v.get("extra_claims", [])]
    L += ["", "## Gain sets on the paper scenario", "",
          "| gain set | spectral radius | sampled: status, MAE [mm], lag [ms] | continuous: status, MAE [mm], lag [ms] |",
          "|---|---|---|---|"]
    for name, e in v["gain_sets"].items():
        cell = [f"{e[m]['status']}{'' if e[m]['stop_time_s'] is None else ' at ' + _fmt(e[m]['stop_time_s']) + ' s'}, "
                f"{_fmt(e[m]['mae_mm'])}, {_fmt(e[m]['lag_ms'])}" for m in ("sampled", "continuous")]
        L.append(f"| {name} | {e['spectral_radius']:.5f} | {cell[0]} | {cell[1]} |")
    L += ["", "MAE of a run that stopped (`invalid`/`diverged`) uses only the samples before the stop.", ""]
    if v.get("tuning"):
        L += tuning_lines(v["tuning"])
    t2 = v["table2"]
    bw = t2["bandwidths"]
    L += ["## Table II", "",
          f"- Structure: Gao's bandwidth parameterisation with w_o = {bw['w_o']:g} rad/s (ESO 3w, 3w^2, w^3), "
          f"w_c = {bw['w_c']:g} rad/s (Kp = w_c^2, Kd = 2 w_c), TD critically damped at w_td = {bw['w_td']:g} rad/s "
          f"(largest relative mismatch with the family: {bw['family_mismatch']:.1e}).",
          f"- Stability: spectral radius of the sampled loop linearised at the initial operating point = "
          f"{t2['spectral_radius']:.5f} ({'stable' if t2['spectral_radius'] < 1 else 'unstable'}).",
          f"- Nonlinear runs: sampled {t2['sampled']['status']} ({t2['sampled']['event']}); continuous "
          f"{t2['continuous']['status']} ({t2['continuous']['event']}).",
          f"- b0 = 1 against the plant: the plant has relative degree 3 from i to y, so Eq. 15's b0 has no exact "
          f"counterpart. At the initial state: high-frequency gain of y''' b3 = {v['plant_gains']['b3_m_per_s3_A']:.4g} "
          f"m/(s^3 A); static velocity gain Kv = {v['plant_gains']['Kv_m_per_s_A']:.4g} m/(s A); the largest "
          f"|acceleration/current| is {v['plant_gains']['max_accel_gain_m_per_s2_A']:.4g} m/(s^2 A) at "
          f"{v['plant_gains']['max_accel_gain_at_rad_s']:.4g} rad/s, i.e. b0 = 1 is "
          f"{v['plant_gains']['max_accel_gain_m_per_s2_A']:.3g} times too small there.",
          "- b0 scan with Table II's other gains (sampled, CVODES):", "",
          "| b0 | spectral radius | status | stop [s] |", "|---|---|---|---|"]
    L += [f"| {r['b0']:.4g} | {r['spectral_radius']:.4f} | {r['status']} | {_fmt(r['stop_time_s'])} |"
          for r in v["b0_scan"]]
    stable_b0 = [r["b0"] for r in v["b0_scan"] if r["status"] == "ok" and r["spectral_radius"] < 1]
    L += ["", f"- b0 values that make Table II's other gains stable and valid: "
              f"{', '.join(f'{b:.4g}' for b in stable_b0) if stable_b0 else 'none in the scan'}.", ""]
    tuned = v["gain_sets"].get("ADRC tuned")
    if tuned:
        L += [f"- Tuned ADRC (b0 = 1 fixed): gains {', '.join(f'{k}={x:.4g}' for k, x in tuned['gains'].items())}; "
              f"sampled MAE {_fmt(tuned['sampled']['mae_mm'])} mm, lag {_fmt(tuned['sampled']['lag_ms'])} ms, "
              f"status {tuned['sampled']['status']}.", ""]
    zn = v["ziegler_nichols"]
    L += ["## PD and Ziegler-Nichols", "",
          f"- P-only control regulating y_d = 0 settles at y_eq = {1e3 * zn['y_eq_m']:.4g} mm (the valve feeds the "
          "leakage), where the sampled loop is linearised.",
          f"- Ultimate gain Ku = {zn['Ku']:.5g} A/m, period Tu = {1e3 * zn['Tu_s']:.5g} ms. Nonlinear check: velocity "
          f"amplitude ratio (last s / second s) {zn['growth_at_0.95Ku']:.3f} at 0.95 Ku (settles) and "
          f"{zn['growth_at_1.05Ku']:.3f} at 1.05 Ku (grows).",
          f"- Classic Z-N PD: Kp = {zn['zn_gains']['Kp']:.4g}, Kd = {zn['zn_gains']['Kd']:.4g}; the paper's "
          f"Kp = 2, Kd = 0.06. Z-N gains run: {zn['zn_run']['status']}, MAE {_fmt(zn['zn_run']['mae_mm'])} mm, "
          f"lag {_fmt(zn['zn_run']['lag_ms'])} ms.",
          "- Tuned PD: see the gain-set table.", "",
          "## Limits of the model", "",
          f"- The reference amplitude pi/4 m exceeds the stroke V0/A1 = {v['stroke_m']:.6g} m. Closed form of the "
          f"bound over whole periods: {v['stroke_bound_mm']:.5f} mm; on the sample grid: "
          f"{v['stroke_bound_samples_mm']:.5f} mm.",
          ] + [f"- {name}: MAE {_fmt(e['sampled']['mae_mm'])} mm = {e['sampled']['mae_mm'] / v['stroke_bound_samples_mm']:.2f}"
               f" x the bound ({e['sampled']['status']})" for name, e in v["gain_sets"].items()
               if e['sampled']['mae_mm'] is not None and e['sampled']['status'] == 'ok'] + [""]
    L += ["## Explanatory scenarios (NOT the paper's model)", ""]
    for name, e in v["explanatory"].items():
        L += [f"### {name}: {e['label']}", "", "| gain set | spectral radius | sampled | continuous |",
              "|---|---|---|---|"]
        for gname, g in e["gain_sets"].items():
            cells = [f"{g[m]['status']}, MAE {_fmt(g[m]['mae_mm'])} mm, lag {_fmt(g[m]['lag_ms'])} ms"
                     for m in ("sampled", "continuous")]
            L.append(f"| {gname} | {g['spectral_radius']:.5f} | {cells[0]} | {cells[1]} |")
        if "ziegler_nichols" in e:
            z = e["ziegler_nichols"]
            L += ["", f"Ziegler-Nichols: Ku = {z['Ku']:.5g}, Tu = {1e3 * z['Tu_s']:.5g} ms, PD Kp = "
                      f"{z['zn_gains']['Kp']:.4g}, Kd = {z['zn_gains']['Kd']:.4g}."]
        L += ["", f"Figure: `figures/{name}_fig5_tracking.png`.", ""]
    if "limit" in v:  # issue 9: the plant's limit, the hypotheses, the extra claims
        L += report_extra.render(v)
    if "robustness" in v:
        L += robustness_lines(v["robustness"])
    L += ["## Figures", ""] + [f"- `figures/{f}`" for f in v["figures"]] + [""]
    L += [f"Versions: {', '.join(f'{k} {x}' for k, x in v['versions'].items())}. Wall time {v['wall_time_s']} s.", ""]
    return "\n".join(L)


def run(args, log) -> dict:
    t0 = time.perf_counter()
    horizon = 1.0 if args.quick else preset("paper").horizon
    sc = preset("paper").with_horizon(horizon)
    tuned_report, tuned_files = load_tuned(args.out, horizon, args.quick, args.quiet, log)
    sets = {"PD paper": ("pd", PDGains()), "Table II": ("adrc", ADRCGains())}
    for ctrl, name in (("pd", "PD tuned"), ("adrc", "ADRC tuned")):
        g = tuned_gains(tuned_report, ctrl)
        if g is not None:
            sets[name] = (ctrl, g)
    log("simulating the gain sets in both modes")
    numbers, results = gain_set_runs(sc, sets)
    log("Table II analysis and b0 scan")
    t2 = table2_runs(sc)
    scan = b0_scan(sc, np.logspace(-2, 4, 7 if args.quick else 25))
    log("Ziegler-Nichols")
    zn = ziegler_nichols(sc)
    fig_tmp = tempfile.TemporaryDirectory(prefix="ehss_verify_figs_")  # rendered here, then read as bytes
    fig_dir = fig_tmp.name
    log("landscape over (w_o, w_c)")
    w_o = np.logspace(1, 3.5, 4 if args.quick else 16)
    w_c = np.logspace(-1, 2, 4 if args.quick else 16)
    land = landscape_grid(sc, w_o, w_c)
    marks = {"Table II": (100.0, 50.0)}
    if "ADRC tuned" in sets:
        bw = bandwidths_of(sets["ADRC tuned"][1])
        marks["tuned (w_o = beta1/3, w_c = sqrt(Kp))"] = (bw["w_o"], bw["w_c"])
    log("figures")
    figs = []
    adrc_runs = {k: results[k] for k in ("Table II", "ADRC tuned") if k in results}
    figures.fig4_eso(adrc_runs, os.path.join(fig_dir, "fig4_eso.png"))
    figures.fig5_tracking(results, os.path.join(fig_dir, "fig5_tracking.png"))
    figures.fig6_error(results, os.path.join(fig_dir, "fig6_error.png"))
    figures.landscape(np.array(land["w_o"]), np.array(land["w_c"]),
                      np.array([[np.nan if x is None else x for x in row] for row in land["mae_mm"]]),
                      land["status"], marks, os.path.join(fig_dir, "landscape.png"),
                      "ADRC bandwidth family (w_td = 1000, b0 = 1), rk, sampled")
    figs += ["fig4_eso.png", "fig5_tracking.png", "fig6_error.png", "landscape.png"]
    expl = {}
    for name in EXPLANATORY:
        log(f"explanatory scenario '{name}'")
        e, res = explanatory(name, horizon)
        figures.fig5_tracking(res, os.path.join(fig_dir, f"{name}_fig5_tracking.png"))
        figs.append(f"{name}_fig5_tracking.png")
        expl[name] = e
    v = {
        "settings": {"quick": args.quick, "horizon_s": horizon, "scenario": "paper",
                     "tuned_settings": tuned_report["settings"]},
        "paper_values": PAPER,
        "claims": claims(numbers, zn, t2),
        "gain_sets": numbers,
        "tuning": tuning_outcomes(tuned_report),
        "table2": t2,
        "plant_gains": plant_input_gains(sc),
        "b0_scan": scan,
        "ziegler_nichols": zn,
        "stroke_m": sc.params.stroke,
        "stroke_bound_mm": 1e3 * stroke_bound_closed_form(sc),
        "stroke_bound_samples_mm": 1e3 * stroke_bound_samples(sc),
        "landscape": land,
        "explanatory": expl,
        "figures": figs,
        "versions": versions(),
    }
    # issue 9: the plant's limit (limit.json), what reproduces the paper, the extra claims (claims_extra.json)
    log("hypotheses about the paper's numbers")
    v["limit"] = report_extra.limit_section(args.out, numbers, horizon)
    v["hypotheses"] = report_extra.hypotheses_section(horizon, lambda m: None)
    v["claims_extra"] = report_extra.claims_extra_section(args.out)
    v["extra_claims"] = report_extra.extra_claim_rows(v["claims_extra"], v["hypotheses"])
    log("Monte Carlo robustness of the gain sets (tuning.robustness)")
    rob, rob_files = run_robustness(tuned_report, args.quick, args.quiet)
    v["robustness"] = {"command": "python -m tuning.robustness", "settings": rob["settings"],
                       "gain_sets": [{k: e.get(k) for k in ("controller", "label", "samples", "fraction_ok",
                                                             "mae_mm_p50", "mae_mm_p95", "mae_mm_max",
                                                             "other_references", "other_references_ok")}
                                     for e in rob["gain_sets"]],
                       "target_fraction_ok": rob["target_fraction_ok"]}
    v["wall_time_s"] = round(time.perf_counter() - t0, 1)
    files: dict[str, bytes] = dict(tuned_files)
    files.update(rob_files)
    files[BODE_FIGURE] = bode_png(sc, tuned_report)
    with fig_tmp:
        for name in figs:
            with open(os.path.join(fig_dir, name), "rb") as fh:
                files[f"figures/{name}"] = fh.read()
    return v, files


def main(argv: list[str] | None = None) -> int:
    args, status = build_parser().parse_or_status(argv)
    if args is None:
        return status

    log = PrintLog(None if args.quiet else "stdout")

    def body() -> None:
        if args.out is None:
            args.out = tempfile.mkdtemp(prefix="ehss_verify_quick_") if args.quick else "results"
            if args.quick:
                log(f"--quick without --out: writing into {args.out}")
        check_output_set(args.out, OUTPUTS + TABLE_FILES, "--out")  # before any work
        tuned_path = os.path.join(args.out, "tuned_gains.json")
        if os.path.isfile(tuned_path):
            read_tuning_report(tuned_path)  # a corrupt one is bad input, found before any work
        v, files = run(args, log)
        files["REPORT.md"] = render_report(v)
        files["verification.json"] = json_text(v)
        write_output_set(args.out, files)
        log(f"wrote {os.path.join(args.out, 'REPORT.md')}, verification.json and {len(v['figures'])} figures"
            + (", tuned_gains.*" if "tuned_gains.json" in files else ""))

    return run_guarded(PROG, body, debug_enabled())


if __name__ == "__main__":
    raise SystemExit(main())
