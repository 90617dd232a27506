"""The report's sections of issue 9: the plant's limit, what reproduces the paper, the extra claims.

``tuning.verify`` calls ``sections(...)`` from ``run()`` and ``render(...)`` from ``render_report()``;
the numbers come from ``limit.json`` (``python -m tuning.limit``), the hypothesis grid
(``tuning.hypotheses``, run here) and ``claims_extra.json`` (``python -m tuning.claims_extra``).
"""
from __future__ import annotations

import json
import os

from . import hypotheses

LIMIT_COMMAND = "python -m tuning.limit"
CLAIMS_COMMAND = "python -m tuning.claims_extra"


def _read(path: str) -> dict | None:
    if not os.path.isfile(path):
        return None
    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return None


def limit_section(out: str, gain_sets: dict, horizon: float) -> dict:
    """Each profile's verified limit and every gain set's MAE / limit ratio (same scenario and horizon)."""
    lim = _read(os.path.join(out, "limit.json"))
    if lim is None:
        return {"available": False, "command": LIMIT_COMMAND}
    same = lim.get("scenario") == "paper" and lim.get("horizon_s") == horizon
    profiles = {name: {k: e.get(k) for k in ("mae_mm", "verified_mae_mm", "status", "reason", "solver", "margins",
                                            "horizon_s", "nlp_current_cap_a", "current_cap_active_samples",
                                            "active_samples", "max_abs_current_a", "warm_starts")}
                for name, e in lim["profiles"].items()}
    ratios = {}
    for gname, g in gain_sets.items():
        s = g["sampled"]
        ratios[gname] = {name: (s["mae_mm"] / p["verified_mae_mm"]
                                if same and s["mae_mm"] is not None and s["stop_time_s"] is None
                                and p["verified_mae_mm"] else None)
                         for name, p in profiles.items()}
    return {"available": True, "command": lim.get("command", LIMIT_COMMAND), "comparable": same,
            "horizon_s": lim.get("horizon_s"), "stroke_bound_mm": lim.get("stroke_bound_mm"),
            "profiles": profiles, "ratios": ratios, "tuned_gain_ratios": lim.get("gain_sets", [])}


def hypotheses_section(horizon: float, log) -> dict:
    rows = hypotheses.run_grid(horizon=horizon, log=log)
    v, why = hypotheses.verdict(rows)
    return {"command": "python -m tuning.verify (tuning.hypotheses.run_grid)", "paper_figures": hypotheses.PAPER_FIGURES,
            "distance": "mean over the four figures of |log10(measured/paper)|; a missing figure counts 2",
            "rows": rows, "verdict": v, "reason": why}


def claims_extra_section(out: str) -> dict:
    c = _read(os.path.join(out, "claims_extra.json"))
    return {"available": False, "command": CLAIMS_COMMAND} if c is None else {"available": True} | c


def extra_claim_rows(extra: dict, hyp: dict) -> list[dict]:
    """Rows for the claims table (same keys as ``tuning.verify.claims``)."""
    rows = []
    if extra.get("available"):
        cmd = extra.get("command", CLAIMS_COMMAND)
        d, e, b = extra["disturbance"], extra["eso"], extra["adrc_beats_pd"]
        rows += [
            {"claim": "ADRC rejects disturbances better than PD", "paper": "yes (Fig. 6, Sec. IV)",
             "measured": "tuned sets, f_b x 1-1000 and load steps at 2.5 s; paper scenario"
                         + ("" if "inside" not in d else f" / inside (0.6 m): {d['inside']['verdict']}"),
             "verdict": d["verdict"], "reason": d["reason"] + ("" if "inside" not in d else
                                                               f"; inside: {d['inside']['reason']}"),
             "evidence": f"Disturbance rejection section; `{cmd}`"},
            {"claim": "Fig. 4: the ESO tracks the plant", "paper": "yes", "measured": e.get("reason", ""),
             "verdict": e["verdict"], "reason": "tuned ADRC on the paper scenario",
             "evidence": f"Disturbance rejection section; `{cmd}`"},
            {"claim": "ADRC beats PD (both tuned)", "paper": "yes", "measured": b["reason"], "verdict": b["verdict"],
             "reason": "paper scenario and a reference inside the stroke (0.6 m), each tuned by tuning.optimize",
             "evidence": f"`{cmd}`"},
        ]
    else:
        for claim in ("ADRC rejects disturbances better than PD", "Fig. 4: the ESO tracks the plant",
                      "ADRC beats PD (both tuned)"):
            rows.append({"claim": claim, "paper": "yes", "measured": "not run", "verdict": "not checked",
                         "reason": f"claims_extra.json missing: run `{CLAIMS_COMMAND}`", "evidence": ""})
    rows.append({"claim": "The paper's numbers come from its stated model", "paper": "PD 12.58 mm, ADRC 12.37 mm",
                 "measured": f"best hypothesis: {hyp['rows'][0]['name']}", "verdict": hyp["verdict"],
                 "reason": hyp["reason"], "evidence": "What reproduces the paper section"})
    return rows


def _f(x, spec=".4g") -> str:
    return "n/a" if x is None else format(x, spec)


def _warm_list(starts) -> str:
    """'pd/tuned 45.01 mm (verified), ...' from a profile's ``warm_starts``."""
    if not starts:
        return "the tuned PD loop"
    return ", ".join(f"{w['controller']}/{w['label']} {_f(w['verified_mae_mm'])} mm ({w['status']})" for w in starts)


def render(v: dict) -> list[str]:
    """Markdown lines of the three sections."""
    L = ["## The limit of the plant", ""]
    lim = v["limit"]
    if not lim["available"]:
        L += [f"`limit.json` not found: run `{LIMIT_COMMAND}`.", ""]
    else:
        unconverged = [n for n, p in lim["profiles"].items() if not p["solver"].get("success")]
        L += [f"Open-loop optimal control of the held current (`{lim['command']}`): the best MAE any controller "
              f"(even one that knows the reference and disturbance in advance) can reach on this plant inside the "
              f"domain and the profile's margins, re-simulated with CVODES. The stroke bound alone is "
              f"{_f(lim['stroke_bound_mm'])} mm.", ""]
        if unconverged:
            L += [f"IPOPT did not converge for {', '.join(unconverged)}: there the verified MAE is an upper bound on "
                  "the limit (a trajectory that stays inside the domain and the margins), not the limit itself, and "
                  "MAE / limit understates how far a controller is from it. The bound depends on the warm start "
                  "(the best verified one of those listed below is kept) and tightens with more rounds (`--rounds`).",
                  ""]
        L += [
              "| profile | margins | NLP MAE [mm] | verified MAE [mm] | status | IPOPT | iterations | wall [s] | max |i| [A] |",
              "|---|---|---|---|---|---|---|---|---|"]
        for name, p in lim["profiles"].items():
            s = p["solver"]
            L.append(f"| {name} | {p['margins']} | {_f(p['mae_mm'])} | {_f(p['verified_mae_mm'])} | {p['status']} "
                     f"| {s['status']} | {s['iterations']} | {s['wall_time_s']} | {_f(p['max_abs_current_a'])} |")
        L += [""] + [f"- {name}: {p['reason']}; NLP current cap {p['nlp_current_cap_a']} A "
                     f"(active at {p['current_cap_active_samples']} samples); warm starts: "
                     + _warm_list(p.get("warm_starts")) for name, p in lim["profiles"].items()]
        if lim["comparable"]:
            L += ["", "| gain set | " + " | ".join(f"MAE / limit ({n})" for n in lim["profiles"]) + " |",
                  "|---|" + "---|" * len(lim["profiles"])]
            for g, r in lim["ratios"].items():
                L.append(f"| {g} | " + " | ".join(_f(x, ".3f") for x in r.values()) + " |")
        else:
            L += ["", f"The limit's horizon ({lim['horizon_s']} s) differs from the report's: no ratios."]
        L += ["", "Figure: `figures/limit.png`.", ""]
    h = v["hypotheses"]
    L += ["## What reproduces the paper", "",
          f"Both controllers with the paper's gains (PD Kp = 2, Kd = 0.06; Table II), CVODES, on each hypothesis; "
          f"distance = {h['distance']}. Every row but `paper` is NOT the paper's model.", "",
          "| rank | hypothesis | what | PD MAE [mm] | PD lag [ms] | ADRC MAE [mm] | ADRC lag [ms] | PD / ADRC status "
          "| physical | distance |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in h["rows"]:
        f = r["figures"]
        L.append(f"| {r['rank']} | {r['name']} | {r['what']} | {_f(f['pd_mae_mm'])} | {_f(f['pd_lag_ms'])} | "
                 f"{_f(f['adrc_mae_mm'])} | {_f(f['adrc_lag_ms'])} | {r['runs']['pd']['status']} / "
                 f"{r['runs']['adrc']['status']} | {'yes' if r['physical'] else 'no'} | {r['distance']:.3f} |")
    L += ["", f"Paper: PD 12.58 mm, 2 ms; ADRC 12.37 mm, 1 ms. **Verdict: {h['verdict']}** - {h['reason']}.", ""]
    c = v["claims_extra"]
    L += ["## Disturbance rejection, ESO tracking, ADRC against PD", ""]
    if not c["available"]:
        L += [f"`claims_extra.json` not found: run `{CLAIMS_COMMAND}`.", ""]
        return L
    d = c["disturbance"]
    L += [f"From `{c['command']}`. Load steps at {d['load_time_s']} s as fractions of Ps A1 - Pr A2 = "
          f"{d['max_hydraulic_force_n']:.1f} N.", "",
          "| gain set | condition | status | MAE [mm] | MAE increase [mm] | peak deviation after step [mm] | "
          "peak error after step [mm] |", "|---|---|---|---|---|---|---|"]
    sweeps = [("paper", d)] + ([("inside (0.6 m, sets tuned there)", d["inside"])] if "inside" in d else [])
    for sname, sw in sweeps:
        for name, rows in sw["sets"].items():
            for r in rows:
                L.append(f"| {name} ({sname}) | {r['condition']} | {r['status']} | {_f(r['mae_mm'])} | "
                         f"{_f(r['mae_increase_mm'])} | {_f(r.get('peak_deviation_mm'))} | "
                         f"{_f(r.get('peak_error_after_step_mm'))} |")
    L += [""] + [f"Verdict (disturbance rejection, {sname}): **{sw['verdict']}** - {sw['reason']}." for sname, sw in sweeps]
    L += [""]
    e = c["eso"]
    if "errors" in e:
        L += ["| ESO error | RMS | RMS of the true signal | relative |", "|---|---|---|---|"]
        L += [f"| {k} | {_f(x['rms'])} | {_f(x['rms_of_true'])} | {_f(x['relative'])} |" for k, x in e["errors"].items()]
    L += ["", f"Verdict (Fig. 4): **{e['verdict']}** - {e['reason']}.", ""]
    b = c["adrc_beats_pd"]
    for sname, rows in b["scenarios"].items():
        L += [f"- {sname}: " + "; ".join(f"{n} {_f(r['mae_mm'])} mm ({r['status']})" for n, r in rows.items())]
    L += ["", f"Verdict (ADRC beats PD): **{b['verdict']}** - {b['reason']}.", ""]
    return L
