"""The sampled loop as python-control systems: plant, controllers, the loop broken at the valve, margins.

python-control (the ``[control]`` extra) is imported inside the functions only; without it they
raise :class:`~ehss_sym.errors.InputError` with a one-line message.

Linearisation (sampled mode, R9), all discrete with ``dt = Ts``:

- **plant** ``P``: valve current i -> position y. By default (``plant_method="rk"``) the EXACT
  linearisation of the project's own sample step (the RK4 ``plant_step`` of
  ``ehss_sym.integrators`` with the scenario's substeps, i held over the sample, as in the
  simulation): Phi = d x_{k+1}/d x_k, Gamma = d x_{k+1}/d i_k. Then the closed loop built from the
  exported systems has exactly the Jacobian behind ``ehss_sym.linearize.spectral_radius``.
  ``plant_method="zoh"``: the continuous Jacobians (df/dx, df/di of ``plant_ode``) discretised
  by a zero-order hold (``control.c2d(..., "zoh")``), the textbook route (differs from "rk" by the
  RK4 error, O(h^4)). States (y [m], v [m/s], P1 [MPa], P2 [MPa]): the pressures are scaled to MPa
  so the matrices are well conditioned (a similarity transform: transfer functions and poles are
  unchanged). The reduced plant (Eq. 15) keeps (y, v) only (its pressures are constant).
- **controller** ``K``: the project's controller step function (R10 PD, R11 ADRC)
  ``c_{k+1}, i_k = step(c_k, y_k, y_d(t_k))`` linearised exactly (it is linear in c, y, y_d);
  inputs (y_d, y), output i, direct feedthrough (the current of sample k uses y(t_k)).
- **loop broken at the valve input**: ``L = -K_y P`` (K_y the y -> i channel of K), so the closed
  loop is the negative-feedback loop 1/(1 + L) of python-control's conventions
  (``stability_margins``, ``nyquist_plot``).

Operating point (``operating_point``), always with the reference (of any kind) switched off, so
the margins do not depend on the reference: ``"initial"`` (default), the R7 force-balance state
with zero error and i = 0 at t = 0, the point of the project's spectral radius (the RK4 stages of
that first sample see the disturbance, as there); or ``"equilibrium"``, the fixed point of the
sampled loop without reference and disturbance (``ehss_sym.linearize.sample_equilibrium``),
where the valve feeds the leakage Ct (i != 0, so the
flow-pressure slope of the valve adds damping: the paper PD's phase margin is 70 deg there
against 91 deg at R7). At i = 0
the valve term is taken on its i >= 0 side (s(0) = 1, R3), as in ``ehss_sym.linearize``.

Margins (:func:`loop_margins`) come from ``control.stability_margins`` on L: gain margin [dB],
phase margin [deg], their frequencies, the stability margin sm = min |1 + L| (so the sensitivity
peak Ms = max |S| = 1/sm); the delay margin is the smallest PM_j/w_j over the gain crossovers j
(rad over rad/s), in seconds and in samples (a delay of d samples, z^-d, adds the phase
-w*Ts*d). A margin that does not exist (no phase crossover, no gain crossover, an unstable closed
loop for the delay margin) is None.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import casadi as ca
import numpy as np

from .errors import InputError
from .reference import SINE

PRESSURE_SCALE = 1e6
"""Pressures of the exported plant states are in MPa (Pa / PRESSURE_SCALE)."""
OPERATING_POINTS: tuple[str, ...] = ("initial", "equilibrium")
PLANT_METHODS: tuple[str, ...] = ("rk", "zoh")
MARGIN_METHODS: tuple[str, ...] = ("frd", "poly")
FRD_W_MIN = 1e-3
"""Lowest frequency of the margin grid [rad/s] (crossovers below it are not seen)."""
FRD_POINTS = 4000
"""Points of the log-spaced margin grid (the spline of python-control's FRD interpolates between them)."""
MARGIN_KEYS: tuple[str, ...] = ("gain_margin_db", "phase_margin_deg", "delay_margin_s", "delay_margin_samples",
                                "sensitivity_peak")
"""The margins of :func:`loop_margins` (each a float or None), e.g. for a gain set's ``margins`` record."""


def require_control():
    """The ``control`` module, or InputError with the one-line fix."""
    try:
        import control
    except ImportError:
        raise InputError("python-control is not installed: pip install 'ehss-sym[control]' "
                         "(or pip install control)") from None
    return control


@dataclass(frozen=True)
class LoopSystems:
    """The linearised sampled loop as python-control ``StateSpace`` objects (dt = Ts)."""

    plant: object
    """P: i -> y; states (y, v, P1 [MPa], P2 [MPa]) ((y, v) for the reduced plant)."""
    controller: object
    """K: (y_d, y) -> i; states those of the controller (``CONTROLLER_STATES``)."""
    loop: object
    """L = -K_y P: the loop broken at the valve input (negative-feedback convention)."""
    closed_loop: object
    """The loop closed around the valve input, v -> i: 1/(1 + L) realised with states (plant, controller)."""
    operating_point: np.ndarray
    """Loop state X* (SI units: y, v, P1, P2 [Pa], controller states) of the linearisation."""
    Ts: float
    """Sampling period [s]."""


def _operating_point(quiet, cfg, g, p, operating_point: str) -> np.ndarray:
    """X* of ``quiet`` (the scenario with y_d = 0 and no disturbance): R7 state, or the loop's fixed point."""
    from .simulation import initial_loop_state

    X0 = np.asarray(initial_loop_state(quiet, cfg), float)
    if operating_point == "initial":
        return X0
    from .linearize import sample_equilibrium

    return sample_equilibrium(cfg, X0, g, p)


def _plant_matrices(scenario, cfg, x0, p, method: str):
    """(Phi, Gamma) in SI units of the plant at (x0, i = 0, t = 0)."""
    from .integrators import make_step
    from .plant import plant_ode

    x, i = ca.SX.sym("x", 4), ca.SX.sym("i")
    if method == "rk":
        f = make_step(plant_ode(cfg.plant), "rk", cfg.Ts, cfg.substeps, name="plant_step")(x, i, 0.0, p)
    else:
        f = plant_ode(cfg.plant)(x, i, 0.0, p)
    jac = ca.Function("plant_jacobians", [x, i], [ca.jacobian(f, x), ca.jacobian(f, i)], ["x", "i"], ["A", "B"])
    assert not jac.has_free()
    A, B = (np.array(m) for m in jac(x0, 0.0))
    return A, B


def loop_systems(scenario, controller: str, gains=None, operating_point: str = "initial",
                 plant_method: str = "rk") -> LoopSystems:
    """Plant, controller, broken loop and closed loop of ``scenario`` as ``control.StateSpace`` (dt = Ts).

    gains: None (the paper's), a dict, a gains dataclass or a vector (as ``simulate``). See the module
    docstring for the linearisation; ``plant_method`` ``rk`` (default) or ``zoh``.
    """
    ct = require_control()
    from .controllers import controller_step
    from .gains import gains_vector
    from .plant import parameter_vector
    from .simulation import loop_config, resolve_gains, resolve_scenario

    if operating_point not in OPERATING_POINTS:
        raise InputError(f"unknown operating point {operating_point!r} (allowed: {', '.join(OPERATING_POINTS)})")
    if plant_method not in PLANT_METHODS:
        raise InputError(f"unknown plant method {plant_method!r} (allowed: {', '.join(PLANT_METHODS)})")
    sc = resolve_scenario(scenario)
    g = gains_vector(resolve_gains(controller, gains))
    # at rest: the reference (any kind) is off; the disturbance too for the (time-invariant) equilibrium
    quiet = replace(sc, reference=SINE, yd_amplitude=0.0,
                    fb_amplitude=0.0 if operating_point == "equilibrium" else sc.fb_amplitude)
    cfg = loop_config(quiet, controller, "sampled", "rk")
    p = parameter_vector(quiet)
    X = _operating_point(quiet, cfg, g, p, operating_point)
    Ts = cfg.Ts
    A, B = _plant_matrices(sc, cfg, X[:4], p, plant_method)
    keep = [0, 1] if cfg.plant == "reduced" else [0, 1, 2, 3]
    scale = np.array([1.0, 1.0, PRESSURE_SCALE, PRESSURE_SCALE])[keep]
    T = np.diag(1.0 / scale)  # x_exported = T x_SI
    A, B = T @ A[np.ix_(keep, keep)] @ np.linalg.inv(T), T @ B[keep, :]
    C = np.zeros((1, len(keep)))
    C[0, 0] = 1.0
    if plant_method == "rk":
        P = ct.ss(A, B, C, 0.0, Ts)
    else:
        P = ct.c2d(ct.ss(A, B, C, 0.0), Ts, "zoh")
    # controller: c+ = Ac c + Bc (yd, y), i = Cc c + Dc (yd, y)
    step = controller_step(controller)
    nc = step.size1_in(0)
    c, y, yd = ca.SX.sym("c", nc), ca.SX.sym("y"), ca.SX.sym("yd")
    c_next, i = step(c, y, yd, g, Ts)
    u = ca.vertcat(yd, y)
    jac = ca.Function("controller_jacobians", [c, u],
                      [ca.jacobian(c_next, c), ca.jacobian(c_next, u), ca.jacobian(i, c), ca.jacobian(i, u)])
    assert not jac.has_free()
    Ac, Bc, Cc, Dc = (np.array(m) for m in jac(X[4:], [0.0, X[0]]))
    K = ct.ss(Ac, Bc, Cc, Dc, Ts, inputs=["y_d", "y"], outputs=["i"], name="controller")
    P = ct.ss(P.A, P.B, P.C, P.D, Ts, inputs=["i"], outputs=["y"],
              states=[("y", "v", "P1", "P2")[k] for k in keep], name="plant")
    Ky = K[0, 1]
    L = ct.series(P, -Ky)
    L = ct.ss(L.A, L.B, L.C, L.D, Ts, inputs=["i_in"], outputs=["i_out"], name="loop")
    closed = ct.feedback(ct.ss(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)), 1.0, Ts), L, sign=-1)
    return LoopSystems(P, K, L, closed, X, Ts)


def frequency_grid(Ts: float, n_points: int = FRD_POINTS) -> np.ndarray:
    """Log-spaced frequencies [rad/s] from ``FRD_W_MIN`` to just below the Nyquist frequency pi/Ts."""
    return np.logspace(math.log10(FRD_W_MIN), math.log10(math.pi / Ts * (1 - 1e-6)), n_points)


def loop_response(L, w) -> np.ndarray:
    """L(exp(j w Ts)) on the frequencies ``w`` [rad/s], evaluated from the state space (no polynomials)."""
    z = np.exp(1j * np.asarray(w) * L.dt)
    A, B, C, D = (np.asarray(m) for m in (L.A, L.B, L.C, L.D))
    eye = np.eye(A.shape[0])
    return np.array([(C @ np.linalg.solve(zk * eye - A, B) + D)[0, 0] for zk in z])


def loop_margins(scenario, controller: str, gains=None, operating_point: str = "initial",
                 plant_method: str = "rk", method: str = "frd") -> dict:
    """Margins of the loop broken at the valve input (module docstring), as plain floats or None.

    Keys: ``gain_margin_db``, ``phase_margin_deg``, ``delay_margin_s``, ``delay_margin_samples``,
    ``sensitivity_peak`` (Ms = max |1/(1 + L)|), plus ``phase_crossover_rad_s``,
    ``gain_crossover_rad_s``, ``closed_loop_stable`` and ``spectral_radius`` (max |pole| of the
    closed loop, the project's stability figure at the same point).

    method: ``frd`` (default) hands python-control's ``stability_margins`` the frequency response of
    L evaluated from the state space on ``frequency_grid`` (as a smoothed ``FRD``): robust for the
    10-state ADRC loop, whose transfer-function polynomials (poles clustered at z = 1, states of
    very different scales) make the ``poly`` method unreliable (it gave Ms < 1 on Table II);
    ``poly``: python-control's polynomial method on the transfer function (exact for low orders).
    """
    ct = require_control()
    if method not in MARGIN_METHODS:
        raise InputError(f"unknown margin method {method!r} (allowed: {', '.join(MARGIN_METHODS)})")
    systems = loop_systems(scenario, controller, gains, operating_point, plant_method)
    L = systems.loop
    if method == "frd":
        w = frequency_grid(systems.Ts)
        L = ct.FRD(loop_response(L, w), w, smooth=True)
    gms, pms, sms, wpcs, wgcs, _ = (np.atleast_1d(np.asarray(a, float)) for a in
                                    ct.stability_margins(L, returnall=True, method="poly"))
    # the summary as python-control's returnall=False picks it: GM closest to 1, PM closest to 0
    gm_db = wpc = pm_deg = wgc = None
    finite_gm = [k for k in range(len(gms)) if np.isfinite(gms[k]) and gms[k] > 0]
    if finite_gm:
        k = min(finite_gm, key=lambda j: abs(math.log(gms[j])))
        gm_db, wpc = 20 * math.log10(gms[k]), float(wpcs[k])
    if len(pms):
        k = int(np.argmin(np.abs(pms)))
        pm_deg, wgc = float(pms[k]), float(wgcs[k])
    sm = float(np.min(sms)) if len(sms) else math.inf
    if method == "frd":  # python-control looks for interior minima of |1 + L| only: add the grid's ends
        sm = min(sm, float(np.min(np.abs(1 + np.asarray(L.frdata).ravel()))))
    poles = np.linalg.eigvals(systems.closed_loop.A)
    rho = float(np.max(np.abs(poles)))
    stable = rho < 1.0
    delay_s = None
    if stable and len(wgcs):
        cands = [math.radians(m) / w for m, w in zip(pms, wgcs) if w > 0 and np.isfinite(m)]
        if cands:
            delay_s = float(max(0.0, min(cands)))
    return {
        "gain_margin_db": gm_db,
        "phase_margin_deg": pm_deg,
        "delay_margin_s": delay_s,
        "delay_margin_samples": None if delay_s is None else delay_s / systems.Ts,
        "sensitivity_peak": None if not (math.isfinite(sm) and sm > 0) else 1.0 / sm,
        "phase_crossover_rad_s": wpc,
        "gain_crossover_rad_s": wgc,
        "closed_loop_stable": bool(stable),
        "spectral_radius": rho,
    }


def plot_loop_bode(scenario, gain_sets: dict, path=None, operating_point: str = "initial", n_points: int = 2000):
    """Bode (magnitude, phase) and Nyquist plots of L for each named gain set; saved atomically to ``path``.

    gain_sets: label -> (controller, gains). Returns the ``matplotlib.figure.Figure`` (built without
    pyplot, so a notebook's backend is left alone). Frequencies up to the Nyquist frequency pi/Ts.
    """
    ct = require_control()
    from matplotlib.figure import Figure

    from .io import atomic_target
    from .simulation import resolve_scenario

    sc = resolve_scenario(scenario)
    fig = Figure(figsize=(12, 6))
    grid = fig.add_gridspec(2, 2)
    ax_mag, ax_ph, ax_ny = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[1, 0]), fig.add_subplot(grid[:, 1])
    w = np.logspace(-1, math.log10(math.pi / sc.Ts), n_points)
    w[-1] = math.pi / sc.Ts * (1 - 1e-9)
    for label, (controller, gains) in gain_sets.items():
        L = loop_systems(sc, controller, gains, operating_point).loop
        resp = ct.frequency_response(L, w)
        H = np.asarray(resp.complex).ravel()
        m = loop_margins(sc, controller, gains, operating_point)
        txt = (f"{label}: GM {_fmt(m['gain_margin_db'], 'dB')}, PM {_fmt(m['phase_margin_deg'], 'deg')}, "
               f"Ms {_fmt(m['sensitivity_peak'], '')}")
        line, = ax_mag.semilogx(w, 20 * np.log10(np.abs(H)), label=txt)
        ax_ph.semilogx(w, np.degrees(np.unwrap(np.angle(H))), color=line.get_color())
        ax_ny.plot(H.real, H.imag, color=line.get_color(), label=label)
        ax_ny.plot(H.real, -H.imag, color=line.get_color(), ls=":", lw=0.8)
    ax_mag.axhline(0, color="k", lw=0.5)
    ax_mag.set_ylabel("|L| [dB]")
    ax_mag.legend(loc="lower left", fontsize=7)
    ax_ph.axhline(-180, color="k", lw=0.5)
    ax_ph.set_ylabel("phase of L [deg]")
    ax_ph.set_xlabel("frequency [rad/s]")
    ax_ny.plot([-1], [0], "r+", ms=12)
    t = np.linspace(0, 2 * np.pi, 200)
    ax_ny.plot(-1 + np.cos(t), np.sin(t), color="r", lw=0.4)
    ax_ny.set_xlim(-3, 1.5)
    ax_ny.set_ylim(-2.5, 2.5)
    ax_ny.set_aspect("equal")
    ax_ny.set_xlabel("Re L")
    ax_ny.set_ylabel("Im L")
    ax_ny.set_title("Nyquist (zoom around -1)")
    ax_ny.legend(loc="upper left", fontsize=7)
    ax_mag.set_title(f"loop broken at the valve input, '{sc.name}', Ts = {sc.Ts:g} s")
    fig.tight_layout()
    if path is not None:
        with atomic_target(path, suffix=".png") as tmp:
            fig.savefig(tmp, dpi=110)
    return fig


def _fmt(x, unit: str) -> str:
    return "none" if x is None else f"{x:.3g}{' ' + unit if unit else ''}"
