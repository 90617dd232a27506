"""``python -m tuning.claims_extra``: the paper's claims the report did not check yet (issue 9, section 3).

- **Disturbance rejection** (the paper's case for ADRC): every tuned gain set of both controllers
  (labels ``tuned``, ``robust``, ``tuned_b0`` of ``tuned_gains.json`` when present) under f_b x 1, 10,
  100, 1000 and under a load step at t = 2.5 s of ``LOAD_FRACTIONS`` of the maximum hydraulic force
  Ps A1 - Pr A2 (``Scenario.load_force``); the MAE increase over the nominal run and, for the steps,
  the peak deviation max_{t >= 2.5 s} |y - y_nominal| and the peak error after the step.
- **Fig. 4, the ESO tracks the plant**: for the tuned ADRC, z1 - y, z2 - v and z3 against the total
  disturbance f = y'' - b0 i computed from the simulated plant (y'' = (P1 A1 - P2 A2)/m + f_b).
- **ADRC beats PD**: tuned sets on the paper scenario, and sets tuned by ``tuning.optimize`` on a
  scenario whose reference stays inside the stroke (amplitude 0.6 m; tuned here unless given).

Writes ``claims_extra.json`` to ``--out``. Exit status: 0 done; 2 bad input; 1 internal failure.
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from dataclasses import replace

import numpy as np

from ehss_sym.cli import MAX_SAMPLES, _positive_float, check_run_size, debug_enabled
from ehss_sym.errors import InputError
from ehss_sym.gains import make_gains
from ehss_sym.io import OneLineArgumentParser, json_text, run_guarded, write_atomic
from ehss_sym.plant import disturbance, parameter_vector
from ehss_sym.progress import PrintLog
from ehss_sym.scenario import preset, with_overrides
from ehss_sym.simulation import simulate

PROG = "claims_extra"
RTOL = 1e-10
TUNED_LABELS = ("tuned", "robust", "tuned_b0")
"""Gain-set labels of ``tuned_gains.json`` used here (each when present)."""
FB_FACTORS = (1.0, 10.0, 100.0, 1000.0)
LOAD_FRACTIONS = (0.01, 0.05, 0.2)
"""Load steps as fractions of Ps A1 - Pr A2 (346 N on Table I: 0.05 is 17 N, 2.5 m/s^2 on 7 kg)."""
TIE_MM = 0.01
"""Cost differences below 0.01 mm count as ties (excluded from the verdict's count)."""
LOAD_TIME = 2.5
INSIDE_AMPLITUDE = 0.6
ESO_RTOL = 0.10
"""The ESO 'tracks' when each estimation error's RMS is below 10 % of the RMS of what it estimates."""


def gain_sets(tuned: dict, labels=TUNED_LABELS) -> dict[str, tuple[str, object]]:
    """'PD tuned', 'ADRC robust', ... -> (controller, gains) for the labels present in ``tuned``."""
    out = {}
    for s in tuned.get("gain_sets", []):
        if s["label"] in labels:
            out[f"{s['controller'].upper()} {s['label']}"] = (s["controller"], make_gains(s["controller"], s["gains"]))
    return out


def read_inside(path: str) -> dict:
    """The inside scenario's tuned sets: a ``tuned_gains.json``, or a previous ``claims_extra.json``."""
    d = read_json(path)
    if "gain_sets" in d:
        return d
    try:
        return {"gain_sets": d["adrc_beats_pd"]["inside_tuned_gains"]}
    except (KeyError, TypeError):
        raise InputError(f"{path!r} is neither a tuned_gains.json nor a claims_extra.json") from None


def read_json(path: str) -> dict:
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except FileNotFoundError:
        raise InputError(f"tuned gains file {path!r} not found (run python -m tuning.optimize)") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"tuned gains file {path!r} cannot be read: {exc}") from None


def _summary(r) -> dict:
    m = r.metrics
    return {"status": r.status, "mae_mm": m.mae_mm, "stop_time_s": r.domain.stop_time_s, "lag_ms": m.lag_ms,
            "max_abs_error_mm": None if m.max_abs_error_m is None else 1e3 * m.max_abs_error_m}


def disturbance_sweep(sets: dict, horizon: float = 5.0, log=print, base=None) -> dict:
    """MAE increase and peak error/deviation of every set under larger f_b and load steps (on ``base``,
    default the paper scenario)."""
    base_sc = (preset("paper") if base is None else base).with_horizon(horizon)
    par = base_sc.params
    f_max = par.Ps * par.A1 - par.Pr * par.A2
    conditions = [(f"f_b x {k:g}", replace(base_sc, fb_amplitude=base_sc.fb_amplitude * k), None) for k in FB_FACTORS]
    if horizon > LOAD_TIME:
        conditions += [(f"load step {100 * q:g} % ({q * f_max:.1f} N)",
                        replace(base_sc, load_force=q * f_max, load_time=LOAD_TIME), q) for q in LOAD_FRACTIONS]
    out = {"max_hydraulic_force_n": f_max, "load_time_s": LOAD_TIME, "sets": {}}
    for name, (ctrl, g) in sets.items():
        log(f"  disturbance sweep: {name}")
        nominal = simulate(base_sc, ctrl, g, rtol=RTOL, atol=RTOL)
        rows = []
        for label, sc, q in conditions:
            r = nominal if label == "f_b x 1" else simulate(sc, ctrl, g, rtol=RTOL, atol=RTOL)
            row = {"condition": label} | _summary(r)
            both = nominal.metrics.mae_mm is not None and r.metrics.mae_mm is not None
            row["mae_increase_mm"] = r.metrics.mae_mm - nominal.metrics.mae_mm if both else None
            if q is not None:
                k0 = int(round(LOAD_TIME * sc.fs))
                n = min(len(r.y), len(nominal.y))
                if n > k0:
                    row["peak_deviation_mm"] = float(1e3 * np.max(np.abs(r.y[k0:n] - nominal.y[k0:n])))
                    row["peak_error_after_step_mm"] = float(1e3 * np.max(np.abs(r.error[k0:n])))
                else:
                    row["peak_deviation_mm"] = row["peak_error_after_step_mm"] = None
            rows.append(row)
        out["sets"][name] = rows
    v, why = disturbance_verdict(out["sets"])
    out["verdict"], out["reason"] = v, why
    return out


def _score(row) -> float | None:
    """What a condition costs a set: the peak deviation for a load step, else the MAE increase;
    None when the run does not stay physical (``ok`` or ``left_domain`` to the end)."""
    if row["stop_time_s"] is not None:
        return None
    return row.get("peak_deviation_mm", row["mae_increase_mm"])


def disturbance_verdict(sets: dict) -> tuple[str, str]:
    """ADRC 'rejects disturbances better' if, for each label present for both controllers, its cost is
    lower in every condition other than the nominal one (a stopped run loses)."""
    wins = losses = ties = 0
    lines = []
    for label in TUNED_LABELS:
        pd, ad = sets.get(f"PD {label}"), sets.get(f"ADRC {label}")
        if pd is None or ad is None:
            continue
        for rp, ra in zip(pd[1:], ad[1:]):
            sp, sa = _score(rp), _score(ra)
            if (sp is None and sa is None) or (sp is not None and sa is not None and abs(sa - sp) < TIE_MM):
                ties += 1
                why = "both leave the domain" if sp is None else "tie"
                lines.append(f"{label} {rp['condition']}: {why}")
                continue
            better = (sa is not None) and (sp is None or sa < sp)
            wins += better
            losses += not better
            lines.append(f"{label} {rp['condition']}: ADRC {_fmt(sa)} vs PD {_fmt(sp)} mm")
    if wins + losses == 0:
        return "not checkable", ("no condition separates them" + (f" ({'; '.join(lines)})" if lines else
                                                                  ": no label with both a PD and an ADRC set"))
    v = "reproduced" if losses == 0 else ("not reproduced" if wins == 0 else "partly reproduced")
    return v, f"ADRC lower in {wins} of {wins + losses} separating conditions, {ties} ties ({'; '.join(lines)})"


def _fmt(x) -> str:
    return "stopped" if x is None else f"{x:.3g}"


def total_disturbance(r, b0: float) -> tuple[np.ndarray, np.ndarray]:
    """(y'', f = y'' - b0 i) at t_0..t_{K-1} of a run, y'' = (P1 A1 - P2 A2)/m + f_b (Eq. 1, R4, R5)."""
    sc = r.scenario
    par, p = sc.params, parameter_vector(sc)
    n = len(r.current)
    fb = np.array([float(disturbance(t, p)) for t in r.t[:n]])
    acc = (r.P1[:n] * par.A1 - r.P2[:n] * par.A2) / par.m + fb
    return acc, acc - b0 * r.current[:n]


def eso_tracking(ctrl_gains, horizon: float = 5.0) -> dict:
    """Estimation errors of the ESO on the tuned ADRC run (RMS, absolute and relative)."""
    sc = preset("paper").with_horizon(horizon)
    r = simulate(sc, "adrc", ctrl_gains, rtol=RTOL, atol=RTOL)
    s = r.controller_states
    n = len(r.current)
    _, f = total_disturbance(r, ctrl_gains.b0)
    pairs = {"z1 - y": (s["z1"][:n], r.y[:n]), "z2 - v": (s["z2"][:n], r.v[:n]), "z3 - f": (s["z3"][:n], f)}
    out = {"status": r.status, "b0": ctrl_gains.b0, "errors": {}}
    ok = r.status in ("ok", "left_domain") and r.domain.stop_index is None
    for name, (est, true) in pairs.items():
        rms_e = float(np.sqrt(np.mean((est - true) ** 2)))
        rms_t = float(np.sqrt(np.mean(true ** 2)))
        out["errors"][name] = {"rms": rms_e, "rms_of_true": rms_t, "relative": rms_e / rms_t if rms_t > 0 else None}
        ok = ok and rms_t > 0 and rms_e / rms_t <= ESO_RTOL
    rel = {k: e["relative"] for k, e in out["errors"].items()}
    out["verdict"] = "reproduced" if ok else "not reproduced"
    out["reason"] = ("relative RMS errors " + ", ".join(f"{k} {_fmt(v)}" for k, v in rel.items())
                     + f" (threshold {ESO_RTOL:.0%}); f = y'' - b0 i from the plant, not f_b")
    return out


def inside_scenario_file(directory: str) -> str:
    path = os.path.join(directory, "inside.toml")
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(f'preset = "paper"\nyd_amplitude = {INSIDE_AMPLITUDE}\n')
    return path


def tune_inside(log, quiet: bool) -> dict:
    """Tune both controllers on the amplitude-0.6 scenario with ``tuning.optimize`` (default settings, the
    nominal ``tuned`` sets only: the robust sets there would add about ten minutes)."""
    from . import optimize

    with tempfile.TemporaryDirectory(prefix="ehss_inside_") as tmp:
        toml = inside_scenario_file(tmp)
        log(f"  tuning both controllers on the amplitude-{INSIDE_AMPLITUDE} scenario (python -m tuning.optimize)")
        code = optimize.main(["--scenario", toml, "--out", tmp, "--sets", "tuned"] + (["--quiet"] if quiet else []))
        if code != 0:
            raise RuntimeError(f"tuning on the inside scenario failed with exit status {code}")
        with open(os.path.join(tmp, "tuned_gains.json"), encoding="utf-8") as fh:
            return json.load(fh)


def adrc_beats_pd(tuned: dict, inside_tuned: dict | None, horizon: float = 5.0) -> dict:
    """Tuned PD against tuned ADRC on the paper scenario and on the inside scenario."""
    scen = {"paper": (preset("paper").with_horizon(horizon), gain_sets(tuned))}
    if inside_tuned is not None:
        sc = with_overrides(preset("paper"), {"yd_amplitude": INSIDE_AMPLITUDE}, name="inside").with_horizon(horizon)
        scen["inside (amplitude 0.6 m)"] = (sc, gain_sets(inside_tuned))
    out = {"scenarios": {}}
    lines, wins, losses = [], 0, 0
    for sname, (sc, sets) in scen.items():
        rows = {name: _summary(simulate(sc, c, g, rtol=RTOL, atol=RTOL)) for name, (c, g) in sets.items()}
        out["scenarios"][sname] = rows
        for label in TUNED_LABELS:
            pd, ad = rows.get(f"PD {label}"), rows.get(f"ADRC {label}")
            if pd is None or ad is None or pd["mae_mm"] is None or ad["mae_mm"] is None:
                continue
            better = ad["mae_mm"] < pd["mae_mm"] and ad["stop_time_s"] is None
            wins += better
            losses += not better
            lines.append(f"{sname}, {label}: ADRC {ad['mae_mm']:.2f} vs PD {pd['mae_mm']:.2f} mm")
    if wins + losses == 0:
        out["verdict"], out["reason"] = "not checkable", "no pair of tuned sets"
    else:
        out["verdict"] = "reproduced" if losses == 0 else ("not reproduced" if wins == 0 else "partly reproduced")
        out["reason"] = f"ADRC lower in {wins} of {wins + losses} pairs ({'; '.join(lines)})"
    return out


def build_parser() -> OneLineArgumentParser:
    p = OneLineArgumentParser(prog=PROG, usage="python -m tuning.claims_extra [options]", allow_abbrev=False,
                              description="Disturbance rejection, ESO tracking (Fig. 4) and 'ADRC beats PD' with "
                                          "tuned gains; writes claims_extra.json.")
    p.add_argument("--tuned", default=None, metavar="FILE", help="tuned_gains.json (default: OUT/tuned_gains.json)")
    p.add_argument("--inside-tuned", default=None, metavar="FILE",
                   help="tuned_gains.json of the amplitude-0.6 scenario, or a claims_extra.json that holds its "
                        "tuned sets (default: tune it here)")
    p.add_argument("--horizon", type=_positive_float("number of seconds"), default=5.0, metavar="SECONDS",
                   help="simulated time [s], a whole number of samples (default 5)")
    p.add_argument("--out", default="results", metavar="DIR", help="output directory (default: results/)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def main(argv: list[str] | None = None) -> int:
    args, status = build_parser().parse_or_status(argv)
    if args is None:
        return status

    log = PrintLog(None if args.quiet else "stdout")

    def body() -> None:
        if not os.path.isdir(args.out):
            raise InputError(f"--out {args.out!r} is not an existing directory")
        check_run_size(preset("paper").with_horizon(args.horizon), "cvodes", 1, MAX_SAMPLES, "a claims run")
        t0 = time.perf_counter()
        tuned = read_json(args.tuned or os.path.join(args.out, "tuned_gains.json"))
        inside = read_inside(args.inside_tuned) if args.inside_tuned else tune_inside(log, args.quiet)
        sets = gain_sets(tuned)
        log("disturbance rejection")
        dist = disturbance_sweep(sets, args.horizon, log)
        inside_sc = with_overrides(preset("paper"), {"yd_amplitude": INSIDE_AMPLITUDE}, name="inside")
        dist["inside"] = disturbance_sweep(gain_sets(inside), args.horizon, log, inside_sc)
        log("ESO tracking")
        adrc = sets.get("ADRC tuned")
        eso = eso_tracking(adrc[1], args.horizon) if adrc else {"verdict": "not checkable",
                                                                  "reason": "no tuned ADRC set"}
        log("ADRC against PD")
        beats = adrc_beats_pd(tuned, inside, args.horizon)
        beats["inside_tuned_gains"] = [{k: s[k] for k in ("controller", "label", "gains", "mae_mm", "status")}
                                       for s in inside.get("gain_sets", [])]
        report = {"command": "python -m tuning.claims_extra" + " ".join([""] + list(sys.argv[1:] if argv is None else argv)),
                  "horizon_s": args.horizon, "labels_used": sorted(sets), "disturbance": dist, "eso": eso,
                  "adrc_beats_pd": beats, "wall_time_s": round(time.perf_counter() - t0, 1)}
        write_atomic(os.path.join(args.out, "claims_extra.json"), json_text(report))
        log(f"wrote {os.path.join(args.out, 'claims_extra.json')}")

    return run_guarded(PROG, body, debug_enabled())


if __name__ == "__main__":
    raise SystemExit(main())
