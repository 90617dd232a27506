"""Figures of the verification report (PNG): the paper's Figs. 4-6 and the MAE landscape.

Each function takes simulation results (``SimResult``) or plain arrays and a path, draws one
figure and saves it atomically (``ehss_sym.io.atomic_target``). Figures are built with
``matplotlib.figure.Figure`` (no pyplot), so importing this module leaves the user's
backend (e.g. Jupyter's inline one) alone.
"""
from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from ehss_sym.io import atomic_target
from ehss_sym.plant import disturbance, parameter_vector


def _figure(nrows: int = 1, ncols: int = 1, figsize=(9, 4), squeeze: bool = True):
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, squeeze=squeeze)


def _save(fig, path) -> None:
    with atomic_target(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)


def _label(r, name: str) -> str:
    stop = "" if r.domain.stop_time_s is None else f", {r.status} at {r.domain.stop_time_s:.3f} s"
    return f"{name}{stop}"


def fig4_eso(runs: dict, path) -> None:
    """Fig. 4: ESO tracking, v1 vs z1, v2 vs z2, f_b vs z3, for each ADRC run in ``runs``."""
    fig, axes = _figure(3, len(runs), figsize=(5 * len(runs), 8), squeeze=False)
    for col, (name, r) in enumerate(runs.items()):
        s = r.controller_states
        fb = np.array([float(disturbance(t, parameter_vector(r.scenario))) for t in r.t])
        for row, (a, b, la, lb) in enumerate(((s["v1"], s["z1"], "v1", "z1"), (s["v2"], s["z2"], "v2", "z2"),
                                              (fb, s["z3"], "f_b", "z3"))):
            ax = axes[row][col]
            ax.plot(r.t, a, "k--", label=la)
            ax.plot(r.t, b, label=lb)
            ax.legend(loc="upper right")
            ax.set_xlabel("t [s]")
        axes[0][col].set_title(_label(r, name))
    fig.tight_layout()
    _save(fig, path)


def fig5_tracking(runs: dict, path, zoom=(0.2, 0.3)) -> None:
    """Fig. 5: position tracking of every run against y_d, full horizon and a zoom."""
    fig, axes = _figure(2, 1, figsize=(9, 7))
    first = next(iter(runs.values()))
    for ax in axes:
        ax.plot(first.t, first.y_d, "k--", label="y_d")
        for name, r in runs.items():
            ax.plot(r.t, r.y, label=_label(r, name))
        s = first.scenario.params.stroke
        if first.scenario.has_chambers:
            for b in (s, -s):
                ax.axhline(b, color="r", lw=0.6, ls=":")
        ax.set_ylabel("position [m]")
    axes[1].set_xlim(*zoom)
    axes[1].set_xlabel("t [s]")
    axes[0].legend(loc="lower left", fontsize=8)
    axes[0].set_title(f"position tracking ({first.scenario.name})")
    fig.tight_layout()
    _save(fig, path)


def fig6_error(runs: dict, path) -> None:
    """Fig. 6: tracking error e = y_d - y of every run [mm]."""
    fig, ax = _figure(figsize=(9, 4))
    for name, r in runs.items():
        ax.plot(r.t, 1e3 * r.error, label=_label(r, name))
    ax.set_xlabel("t [s]")
    ax.set_ylabel("error [mm]")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    _save(fig, path)


def landscape(w_o, w_c, mae_mm, status, marks: dict, path, title: str) -> None:
    """MAE over (w_o, w_c) of the runs that finished (``ok``; ``left_domain`` crossed with x);
    cells that stopped (``invalid``/``diverged``) are grey; ``marks`` name -> (w_o, w_c)."""
    fig, ax = _figure(figsize=(7, 5.5))
    st = np.array(status)
    finished = (st == "ok") | (st == "left_domain")
    mesh = ax.pcolormesh(w_o, w_c, np.where(finished, mae_mm, np.nan).T, shading="nearest", cmap="viridis")
    ax.pcolormesh(w_o, w_c, np.where(finished, np.nan, 1.0).T, shading="nearest", cmap="Greys", vmin=0, vmax=2)
    a, b = np.nonzero(st == "left_domain")
    ax.plot(np.asarray(w_o)[a], np.asarray(w_c)[b], "kx", ms=5, label="left_domain (pressure)")
    if len(a):
        ax.legend(loc="lower right", fontsize=8)
    fig.colorbar(mesh, ax=ax, label="MAE [mm] (grey: invalid or diverged)")
    for name, (a, b) in marks.items():
        ax.plot(a, b, "r*" if name.startswith("Table") else "wo", ms=12, mec="k")
        ax.annotate(name, (a, b), textcoords="offset points", xytext=(6, 6), color="k", fontsize=9)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("observer bandwidth w_o [rad/s]")
    ax.set_ylabel("controller bandwidth w_c [rad/s]")
    ax.set_title(title)
    fig.tight_layout()
    _save(fig, path)
