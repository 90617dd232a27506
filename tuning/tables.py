"""The tuned-gains tables: ``tuned_gains.{json,csv,md,tex}`` from one tuning report.

Per controller: one column per gain set (``paper``, ``tuned``, ``tuned_b0``, ``robust``, those
present), one row per gain, then summary rows (MAE, worst-case MAE over the uncertainty set for
``robust``, lag, spectral radius, stability margins, MAE over the plant's limit, certificate,
agreement of the independent runs). Text is produced in memory; ``write_tables`` writes the four
files as one set. Wall times appear only in the JSON, so the same inputs and seed give
byte-identical CSV, Markdown and TeX.
"""
from __future__ import annotations

import csv
import io
import json
import os

from ehss_sym.io import json_text, write_output_set

LABELS = ("paper", "tuned", "tuned_b0", "robust")


def _margin(key):
    return lambda s: (s.get("margins") or {}).get(key)


def _cert(s):
    c = s.get("certificate")
    if not c:
        return None
    return f"converged{per_sample(c)} (KKT {c['optimality']:.1e} <= {c['tolerance']:.0e}{resolved_text(c)})" \
        if c["converged"] else ("NOT converged (KKT " + ("n/a" if c["optimality"] is None else f"{c['optimality']:.1e}")
                                + probe_text(c.get("probe")) + path_text(c.get("path")) + ")")


def per_sample(c) -> str:
    """' on the per-sample path constraints' for an answer certified there (``tuning.tuner._path_polish``: a
    converged certificate that carries its ``path`` measure), with the margin it was backed off by
    (``tuning.tuner.back_off_long``), else ''."""
    if not (c.get("converged") and c.get("path")):
        return ""
    b = c.get("back_off")
    return " on the per-sample path constraints" + ("" if not b else f" with the {b['margin']} margin tightened by "
                                                     f"{b['fraction']:g} of its range (backed off)")


def probe_text(p) -> str:
    """What an uncertified answer's descent probe found (``tuning.local.descent_probe``), as '; ...' text."""
    if not p or p.get("best_decrease_mm") is None:
        return ""
    text = f"; steepest feasible descent gains {p['best_decrease_mm']:.1e} mm"
    edge = p.get("edge")
    if edge in ("non-finite", "no descent"):
        text += f", at step {p['edge_step']:.0e} {'the loop blows up' if edge == 'non-finite' else 'it stops descending'}"
    elif edge:
        text += f", at step {p['edge_step']:.0e} {edge} crosses its bound"
    return text


def resolved_text(c) -> str:
    """A winner's certificate on the finer loop (``tuning.tuner.resolved_check``), if it was made."""
    r = c.get("resolved")
    if not r:
        return ""
    opt = "n/a" if r.get("optimality") is None else f"{r['optimality']:.1e}"
    return f"; per-sample on RK4 x{r['substeps']}: {opt}"


def path_text(p) -> str:
    """An uncertified answer's residual against the per-sample path constraints (``tuning.local.path_certificate``)."""
    if not p or p.get("optimality") is None:
        return ""
    return f"; per-sample path constraints: KKT {p['optimality']:.1e}, of it complementarity {p['gap']:.1e}"


def _agree(s):
    a = s.get("agreement")
    return None if not a else f"{a['within_0.5%']}/{a['runs']}"


def _ratio(s):
    return s.get("mae_over_limit")


SUMMARY_ROWS = (
    ("MAE [mm]", lambda s: s.get("mae_mm")),
    ("worst-case MAE over the set [mm]", lambda s: s.get("worst_mae_mm")),
    ("steady MAE [mm]", lambda s: s.get("steady_mae_mm")),
    ("lag [ms]", lambda s: s.get("lag_ms")),
    ("status", lambda s: s.get("status")),
    ("RK4 steps per sample", lambda s: s.get("substeps")),
    ("stop time [s]", lambda s: s.get("stop_time_s")),
    ("spectral radius", lambda s: s.get("spectral_radius")),
    ("gain margin [dB]", _margin("gain_margin_db")),
    ("phase margin [deg]", _margin("phase_margin_deg")),
    ("delay margin [s]", _margin("delay_margin_s")),
    ("sensitivity peak Ms", _margin("sensitivity_peak")),
    ("MAE / limit", _ratio),
    ("certificate", _cert),
    ("runs within 0.5 %", _agree),
    ("found by", lambda s: s.get("found_by")),
)
"""Summary rows; for a run that stopped (``invalid``/``diverged``) the MAE uses the samples before the stop."""


def _fmt(value) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, str):
        return value
    return f"{value:.6g}"


def attach_limit_ratios(report: dict, limit_path: str) -> None:
    """Add ``mae_over_limit`` to every gain set from a ``limit.json`` of the same scenario, if present."""
    if not os.path.isfile(limit_path):
        return
    try:
        with open(limit_path, encoding="utf-8") as fh:
            lim = json.load(fh)
        prof = lim["profiles"]["paper"]
        value = prof.get("verified_mae_mm")
        same = abs(float(prof.get("horizon_s", -1)) - report["settings"]["horizon_s"]) < 1e-12 \
            and lim.get("scenario", report["settings"]["scenario"]) == report["settings"]["scenario"]
    except (OSError, ValueError, KeyError, TypeError):
        return
    if not same or not value:
        return
    report["limit_mae_mm"] = value
    for s in report["gain_sets"]:
        m = s.get("worst_mae_mm") or s.get("mae_mm")
        s["mae_over_limit"] = None if m is None else m / value


def columns(report: dict, ctrl: str) -> list[tuple[str, dict]]:
    sets = {s["label"]: s for s in report["gain_sets"] if s["controller"] == ctrl}
    wanted = ["paper"] + [l for l in report["settings"].get("sets", ["tuned"]) if not (l == "tuned_b0" and ctrl != "adrc")]
    return [(l, sets.get(l)) for l in LABELS if l in wanted]


def table_rows(report: dict) -> list[list[str]]:
    """Rows ``[controller, row, <one value per gain set>]`` of the tables (strings)."""
    rows = []
    for ctrl in report["settings"]["controllers"]:
        cols = columns(report, ctrl)
        paper = cols[0][1]
        for name in paper["gains"]:
            rows.append([ctrl, name] + [_fmt(s["gains"][name]) if s else "not found" for _, s in cols])
        for label, get in SUMMARY_ROWS:
            rows.append([ctrl, label] + [_fmt(get(s)) if s else "not found" for _, s in cols])
    return rows


def csv_text(report: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    for ctrl in report["settings"]["controllers"]:
        w.writerow(["controller", "row"] + [l for l, _ in columns(report, ctrl)])
        w.writerows(r for r in table_rows(report) if r[0] == ctrl)
    return buf.getvalue()


def markdown_text(report: dict) -> str:
    s = report["settings"]
    lines = [f"# Tuned gains ({s['scenario']}, {s['mode']}, RK4 x{s['substeps']}, T = {s['horizon_s']:g} s, "
             f"{s['runs']} global runs per set, seed {s['seed']})", ""]
    lines.append(f"Stroke bound on the MAE (SPEC 2): {report['stroke_bound_mm']:.4f} mm."
                 + (f" Limit of the plant (optimal control, `results/limit.json`): {report['limit_mae_mm']:.4f} mm."
                    if report.get("limit_mae_mm") else ""))
    u = s.get("uncertainty_set")
    if u:
        moves = "; ".join(f"{d:+g} m in {T:g} s" for d, T in u.get("moves", []))
        lines.append(f"`robust`: {s['robust_objective']}-case MAE over the uncertainty set '{u['name']}' "
                     f"(its corners plus seeded samples" + (f", and the nominal plant and corners on a move that "
                                                           f"then holds still: {moves}" if moves else "")
                     + "), its margins holding on every member; its MAE row is the nominal plant's.")
    lines.append("")
    for ctrl in s["controllers"]:
        cols = columns(report, ctrl)
        lines += [f"## {ctrl.upper()}", "", "| | " + " | ".join(l for l, _ in cols) + " |",
                  "|---|" + "---|" * len(cols)]
        lines += ["| " + " | ".join(r[1:]) + " |" for r in table_rows(report) if r[0] == ctrl]
        lines.append("")
    for flag in report["flags"]:
        lines.append(f"- flag: {flag}")
    return "\n".join(lines).rstrip() + "\n"


def latex_text(report: dict) -> str:
    def esc(text: str) -> str:
        return text.replace("_", r"\_").replace("%", r"\%").replace("&", r"\&")

    lines = []
    for ctrl in report["settings"]["controllers"]:
        cols = columns(report, ctrl)
        lines += [r"\begin{tabular}{l" + "r" * len(cols) + "}", r"\hline",
                  f"{ctrl.upper()} & " + " & ".join(esc(l) for l, _ in cols) + r" \\", r"\hline"]
        lines += [" & ".join(esc(c) for c in r[1:]) + r" \\" for r in table_rows(report) if r[0] == ctrl]
        lines += [r"\hline", r"\end{tabular}", ""]
    return "\n".join(lines)


TABLE_FILES: tuple[str, ...] = ("tuned_gains.json", "tuned_gains.csv", "tuned_gains.md", "tuned_gains.tex")
"""The one output set of a tuning run (replaced together by ``write_tables``)."""


def table_texts(report: dict) -> dict[str, str]:
    """The four files' texts (name -> text), all built in memory."""
    texts = (json_text(report), csv_text(report), markdown_text(report), latex_text(report))
    return dict(zip(TABLE_FILES, texts))


def write_tables(report: dict, out_dir: str) -> list[str]:
    """Write the four files into ``out_dir`` as ONE set (``ehss_sym.io.write_output_set``): every text
    is built first, then all four are replaced together under the directory's lock."""
    return write_output_set(out_dir, table_texts(report))
