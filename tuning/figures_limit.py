"""Figure of ``python -m tuning.limit``: the optimal trajectory against the tuned PD and ADRC."""
from __future__ import annotations

import numpy as np

from ehss_sym.gains import make_gains
from ehss_sym.simulation import simulate

from .figures import _figure, _save


def limit_figure(sc, results: dict, tuned: dict | None, path) -> None:
    """Position, error and current of each profile's optimal held current (CVODES re-simulation),
    with the tuned PD and ADRC of ``tuned`` (if any); samples with an active constraint are marked."""
    fig, axes = _figure(3, 1, figsize=(10, 9))
    t_ref = np.arange(sc.n_samples + 1) * sc.Ts
    yd = sc.yd_amplitude * np.sin(2 * np.pi * sc.yd_frequency * t_ref)
    axes[0].plot(t_ref, yd, "k--", lw=0.8, label="y_d")
    for s in (sc.params.stroke, -sc.params.stroke):
        axes[0].axhline(s, color="r", lw=0.6, ls=":")
    for e in (tuned or {}).get("gain_sets", []):
        if e["label"] != "tuned":
            continue
        r = simulate(sc, e["controller"], make_gains(e["controller"], e["gains"]), rtol=1e-10, atol=1e-10)
        lab = f"{e['controller'].upper()} tuned, MAE {r.metrics.mae_mm:.1f} mm"
        axes[0].plot(r.t, r.y, lw=0.8, label=lab)
        axes[1].plot(r.t, 1e3 * r.error, lw=0.8, label=lab)
        axes[2].step(r.t[:len(r.current)], r.current, where="post", lw=0.6, label=lab)
    for name, (res, check, _m) in results.items():
        lab = f"optimal ({name}), MAE {check.mae_mm:.1f} mm" if check.mae_mm is not None else f"optimal ({name})"
        axes[0].plot(check.t, check.X[:, 0], lw=1.2, label=lab)
        err = 1e3 * (sc.yd_amplitude * np.sin(2 * np.pi * sc.yd_frequency * check.t) - check.X[:, 0])
        axes[1].plot(check.t, err, lw=1.2, label=lab)
        axes[2].step(t_ref[:-1], res.current, where="post", lw=1.0, label=lab)
        marks = {"stroke": "v", "P_low": "x", "P_high": "+", "current": "o"}
        for kind, mk in marks.items():
            idx = np.array(res.active[kind], int)
            idx = idx[idx < len(res.X)]
            if len(idx):
                axes[0].plot(t_ref[idx], res.X[idx, 0], mk, ms=3, ls="none", label=f"{name}: {kind} active")
    axes[0].set_ylabel("position [m]")
    axes[1].set_ylabel("error [mm]")
    axes[2].set_ylabel("current [A]")
    axes[2].set_xlabel("t [s]")
    for ax in axes:
        ax.legend(fontsize=6, loc="upper right")
    axes[0].set_title(f"The plant's limit on '{sc.name}' (open-loop optimal current, CVODES re-simulation)")
    fig.tight_layout()
    _save(fig, path)
