"""The tuned-gains tables: ``tuned_gains.{json,csv,md,tex}`` from one tuning report.

Per controller: one row per gain (the paper's value beside the tuned one), then one summary
row per gain set (MAE, steady-state MAE, lag, spectral radius, status). Text is produced in
memory; ``write_tables`` replaces the files only after every text has been built.
"""
from __future__ import annotations

import csv
import io

from ehss_sym.io import json_text, write_output_set

SUMMARY_FIELDS = (("mae_mm", "MAE [mm]"), ("steady_mae_mm", "steady MAE [mm]"), ("lag_ms", "lag [ms]"),
                  ("spectral_radius", "spectral radius"), ("status", "status"), ("stop_time_s", "stop time [s]"))
"""Summary rows; for a run that stopped (``invalid``/``diverged``) the MAE uses the samples before the stop."""


def _fmt(value) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, str):
        return value
    return f"{value:.6g}"


def table_rows(report: dict) -> list[list[str]]:
    """Rows ``[controller, row, paper, tuned]`` of the tables (strings)."""
    rows = []
    for ctrl in report["settings"]["controllers"]:
        sets = {s["label"]: s for s in report["gain_sets"] if s["controller"] == ctrl}
        paper, tuned = sets.get("paper"), sets.get("tuned")
        for name, value in paper["gains"].items():
            rows.append([ctrl, name, _fmt(value), _fmt(tuned["gains"][name]) if tuned else "not found"])
        for key, label in SUMMARY_FIELDS:
            rows.append([ctrl, label, _fmt(paper[key]), _fmt(tuned[key]) if tuned else "not found"])
    return rows


def csv_text(report: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["controller", "row", "paper", "tuned"])
    w.writerows(table_rows(report))
    return buf.getvalue()


def markdown_text(report: dict) -> str:
    s = report["settings"]
    lines = [f"# Tuned gains ({s['scenario']}, {s['mode']}, {s['integrator']}, T = {s['horizon_s']:g} s, "
             f"{s['starts']} starts, seed {s['seed']})", ""]
    lines.append(f"Stroke bound on the MAE (SPEC 2): {report['stroke_bound_mm']:.4f} mm.")
    lines.append("")
    for ctrl in s["controllers"]:
        lines += [f"## {ctrl.upper()}", "", "| | paper | tuned |", "|---|---|---|"]
        lines += [f"| {r[1]} | {r[2]} | {r[3]} |" for r in table_rows(report) if r[0] == ctrl]
        lines.append("")
    for flag in report["flags"]:
        lines.append(f"- flag: {flag}")
    return "\n".join(lines).rstrip() + "\n"


def latex_text(report: dict) -> str:
    def esc(text: str) -> str:
        return text.replace("_", r"\_").replace("%", r"\%").replace("&", r"\&")

    lines = []
    for ctrl in report["settings"]["controllers"]:
        lines += [r"\begin{tabular}{lrr}", r"\hline", f"{ctrl.upper()} & paper & tuned \\\\", r"\hline"]
        lines += [f"{esc(r[1])} & {esc(r[2])} & {esc(r[3])} \\\\" for r in table_rows(report) if r[0] == ctrl]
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
