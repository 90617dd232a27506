"""The plant's limit: open-loop optimal control of the held current (issue 9, section 1).

Minimise the exact MAE of SPEC section 4 over the held currents i_0 .. i_{N-1} (zero-order hold
at fs, as the sampled loop):

- decision variables: the plant state x_k = (y, v, P1, P2) at every sample k = 0..N (x_0 fixed
  by R7), the currents i_k, slacks s_k >= |e_k| and, for collocation, the states at the Radau points;
- transcription (``OCPSettings.method``): ``collocation`` (default; Radau IIA, 3 points per sample,
  L-stable) or ``rk`` (direct multiple shooting with the project's RK4 step,
  ``ehss_sym.integrators.make_step``). RK4 is unstable where a chamber is nearly empty (beta/V times the
  valve's slope is large): on the paper scenario IPOPT then ends in a restoration failure;
- objective: (1/N) sum_k s_k [mm] (slack form of the exact MAE);
- constraints: the validity domain at every sample with the design margins (P1, P2 within the
  margin's pressure bounds, |y| <= stroke limit), |i| <= current limit, each tightened by a small
  numerical guard so that the CVODES re-simulation lands inside the untightened bounds.

The valve (Eq. 11) switches its radicands with the sign of i, and its root has an unbounded slope where
a pressure is pinned at Ps or Pr. Inside the NLP both are smoothed (``blended_valve_rhs``): the switch by
sigma(i) = (1 + tanh(i/w))/2 with w = 1 mA, the root by sqrt((r + sqrt(r^2 + d^2))/2) with d = 1 Pa.
Their effect is measured, and removed, by re-simulating the held current with CVODES on the exact
plant (``simulate_open_loop``). IPOPT runs with exact derivatives (CasADi AD, exact Hessian).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from ehss_sym.domain import DomainReport, check_domain
from ehss_sym.integrators import DEFAULT_ATOL, DEFAULT_RTOL, make_step
from ehss_sym.io import captured_output, reraise_interrupt
from ehss_sym.margins import DesignMargins
from ehss_sym.plant import (P_NAMES, STATE_NAMES, chamber_volumes, disturbance, friction_force, parameter_vector,
                            plant_ode, safe_sqrt, unpack)
from ehss_sym.scenario import Scenario

X_SCALE = np.array([0.1, 1.0, 1e6, 1e6])
"""Scale of the shooting states (y [m], v [m/s], P1, P2 [Pa]): the solver sees O(1) numbers."""
I_SCALE = 10.0
"""Scale of the currents [A] (tuned loops use tens of A)."""
S_SCALE = 0.01
"""Scale of the slacks [m]."""


@dataclass(frozen=True)
class OCPSettings:
    """Discretisation and solver settings of the limit NLP."""

    method: str = "collocation"
    """Transcription: ``collocation`` (Radau IIA, ``degree`` points per sample, L-stable) or ``rk``
    (multiple shooting with the project's RK4 step, ``substeps`` per sample). Measured: RK4 at 8 substeps
    is unstable where a chamber is nearly empty (beta/V large) and IPOPT fails (restoration failure)
    on the paper scenario; collocation is the default."""
    degree: int = 3
    """Radau collocation points per interval (``collocation`` only)."""
    intervals: int = 1
    """Collocation intervals per sample, all with the sample's held current (``collocation`` only)."""
    substeps: int = 8
    """RK4 steps per 1 ms sample (``rk`` only, as ``tuning.optimize``)."""
    sqrt_smoothing_pa: float = 1.0
    """d [Pa] of the smoothed root sqrt((r + sqrt(r^2 + d^2))/2); 0: the exact clipped root (R3)."""
    switch_a: float = 1e-3
    """Width [A] of the smoothed valve switch sigma(i) = (1 + tanh(i/width))/2; 0: the step s(i) of Eq. 7."""
    pressure_guard: float = 5e-3
    """Tightening of the pressure bounds inside the NLP, as a fraction of Ps - Pr (numerical guard)."""
    stroke_guard_mm: float = 0.05
    """Tightening of the stroke bound inside the NLP [mm] (numerical guard; RK4 needs V > 0)."""
    max_iter: int = 3000
    """IPOPT iteration limit."""
    tol: float = 1e-8
    """IPOPT tolerance."""
    hessian: str = "exact"
    """IPOPT's Hessian: ``exact`` (CasADi AD) or ``limited-memory`` (L-BFGS on the exact gradients)."""


def _smooth_sqrt(r, d: float):
    if d <= 0:
        return safe_sqrt(r)
    return ca.sqrt(0.5 * (r + ca.sqrt(r * r + d * d)))


def blended_valve_rhs(x, i, t, p, smoothing_pa: float = 0.0, switch_a: float = 0.0):
    """SPEC section 1 with the valve's switch and root smoothed, as an expression.

    Q1 = kq kc i (sigma(i) sqrt(Ps - P1) + (1 - sigma(i)) sqrt(P1 - Pr)),
    Q2 = kq kc i (sigma(i) sqrt(P2 - Pr) + (1 - sigma(i)) sqrt(Ps - P2)),
    sigma(i) = (1 + tanh(i/switch_a))/2 (the step s(i) for ``switch_a`` = 0) and the root
    sqrt((r + sqrt(r^2 + d^2))/2) with d = ``smoothing_pa`` (the clipped root of R3 for d = 0).
    With both at 0 this is ``plant_rhs`` inside the domain (a test checks it). No freezing outside
    the domain: the NLP's bounds keep every sample inside.
    """
    q = unpack(p)
    y, v, P1, P2 = x[0], x[1], x[2], x[3]
    V1, V2 = chamber_volumes(y, q["V0"], q["A1"])
    sq = lambda r: _smooth_sqrt(r, smoothing_pa)  # noqa: E731
    sig = (i >= 0) if switch_a <= 0 else 0.5 * (1 + ca.tanh(i / switch_a))
    kqkc = q["kq"] * q["kc"]
    Q1 = kqkc * i * (sig * sq(q["Ps"] - P1) + (1 - sig) * sq(P1 - q["Pr"]))
    Q2 = kqkc * i * (sig * sq(P2 - q["Pr"]) + (1 - sig) * sq(q["Ps"] - P2))
    PL = P1 - P2
    vdot = (P1 * q["A1"] - P2 * q["A2"] - friction_force(v)) / q["m"] + disturbance(t, p)
    P1dot = q["beta"] / V1 * (-q["A1"] * v - q["Ct"] * PL + Q1)
    P2dot = q["beta"] / V2 * (q["A2"] * v + q["Ct"] * PL - Q2)
    return ca.vertcat(v, vdot, P1dot, P2dot)


def reduced_ocp_rhs(x, i, t, p, smoothing_pa: float = 0.0, switch_a: float = 0.0):
    """The reduced model Eq. 15: y'' = b0 i + f_b(t) (no valve to smooth)."""
    q = unpack(p)
    return ca.vertcat(x[1], q["reduced_b0"] * i + disturbance(t, p), 0 * x[2], 0 * x[3])


def ocp_plant_ode(plant: str = "full", smoothing_pa: float = 0.0, switch_a: float = 0.0) -> ca.Function:
    """Named Function ``ocp_plant_ode(x[4], i, t, p) -> xdot[4]``: the NLP's (smoothed) plant."""
    x, i, t, p = ca.SX.sym("x", 4), ca.SX.sym("i"), ca.SX.sym("t"), ca.SX.sym("p", len(P_NAMES))
    rhs = {"full": blended_valve_rhs, "reduced": reduced_ocp_rhs}[plant]
    f = ca.Function("ocp_plant_ode", [x, i, t, p], [rhs(x, i, t, p, smoothing_pa, switch_a)],
                    ["x", "i", "t", "p"], ["xdot"])
    assert not f.has_free()
    return f


def radau_coefficients(degree: int) -> tuple[np.ndarray, np.ndarray]:
    """(tau, C): Radau IIA points tau_0 = 0 < tau_1 .. tau_d = 1 and C[r, j] = dL_r/dtau(tau_j), the
    derivative of the Lagrange basis through all d + 1 points (CasADi's ``collocation_points``)."""
    tau = np.array([0.0] + list(ca.collocation_points(degree, "radau")))
    C = np.zeros((degree + 1, degree + 1))
    for r in range(degree + 1):
        coeff = np.array([1.0])
        for q in range(degree + 1):
            if q != r:
                coeff = np.convolve(coeff, [1.0, -tau[q]]) / (tau[r] - tau[q])
        dpoly = np.polyder(coeff)
        C[r] = np.polyval(dpoly, tau)
    return tau, C


def collocation_residual(rhs: ca.Function, Ts: float, degree: int, intervals: int = 1) -> ca.Function:
    """Named ``colloc_residual(x0, z, x1, u, t0, p) -> r``: the Radau IIA equations of one sample.

    The sample is split into ``intervals`` intervals of Ts/intervals, each with ``degree`` Radau points;
    z holds the states at every point but the last (4 x (intervals*degree - 1)), x1 the state at the
    sample's end. r (4 intervals degree) = [sum_r C[r, j] X_r - h f(X_j, u, t_j)], zero on the solution.
    """
    tau, C = radau_coefficients(degree)
    nz = intervals * degree - 1
    x0, z, x1 = ca.SX.sym("x0", 4), ca.SX.sym("z", 4, nz), ca.SX.sym("x1", 4)
    u, t0, p = ca.SX.sym("u"), ca.SX.sym("t0"), ca.SX.sym("p", rhs.size1_in(3))
    pts = [x0] + [z[:, j] for j in range(nz)] + [x1]
    h = Ts / intervals
    res = []
    for q in range(intervals):
        local = pts[q * degree: q * degree + degree + 1]
        for j in range(1, degree + 1):
            xp = sum(C[r, j] * local[r] for r in range(degree + 1))
            res.append(xp - h * rhs(local[j], u, t0 + (q + tau[j]) * h, p))
    f = ca.Function("colloc_residual", [x0, z, x1, u, t0, p], [ca.vertcat(*res)],
                    ["x0", "z", "x1", "u", "t0", "p"], ["r"])
    assert not f.has_free()
    return f


def collocation_times(degree: int, intervals: int) -> np.ndarray:
    """Fractions of the sample at the interior points z (the order of ``collocation_residual``'s z)."""
    tau, _ = radau_coefficients(degree)
    return np.array([(q + tau[j]) / intervals for q in range(intervals) for j in range(1, degree + 1)])[:-1]


@dataclass
class OpenLoopRun:
    """An open-loop run of a held current sequence: states at t_0..t_N, domain status, metrics."""

    t: np.ndarray
    X: np.ndarray
    """(K+1) x 4 states (y, v, P1, P2) at t_0..t_K (K = N unless the run stopped)."""
    current: np.ndarray
    domain: DomainReport
    mae_mm: float | None
    """Exact MAE (1/K) sum_{k=1..K} |e_k| [mm] over the valid samples."""
    margins_hold: bool
    """The run finished and every sample satisfies the margins (pressure, stroke, current)."""
    margin_violation: dict = field(default_factory=dict)
    """Worst violation of each margin (Pa, m, A; 0 where it holds)."""


def reference_samples(scenario: Scenario, t: np.ndarray) -> np.ndarray:
    return scenario.yd_amplitude * np.sin(2 * np.pi * scenario.yd_frequency * t)


def margin_violations(scenario: Scenario, margins: DesignMargins, X: np.ndarray, current: np.ndarray) -> dict:
    """Worst violation of each design margin over the samples (0 where it holds)."""
    par = scenario.params
    lo, hi = margins.pressure_bounds(par)
    P = X[:, 2:4]
    out = {"pressure_pa": float(max(0.0, np.max(lo - P), np.max(P - hi)))}
    if scenario.has_chambers:
        out["stroke_m"] = float(max(0.0, np.max(np.abs(X[:, 0]) - margins.stroke_limit(par))))
    lim = margins.current_limit
    out["current_a"] = 0.0 if lim is None else float(max(0.0, np.max(np.abs(current)) - lim))
    return out


def _integrate_held(scenario: Scenario, cur: np.ndarray, integrator: str, substeps: int, rtol: float, atol: float):
    """States at t_0..t_K under the held currents with ``make_step`` (cvodes or rk), and the failure
    (sample, message) if the integrator failed at sample K (None otherwise)."""
    N = scenario.n_samples
    step = make_step(plant_ode(scenario.plant), integrator, scenario.Ts, substeps, rtol, atol, "plant_step")
    p = np.array(parameter_vector(scenario))
    t_all = np.arange(N + 1) * scenario.Ts
    x0 = np.array(scenario.initial_state())
    with captured_output():
        try:
            run = step.mapaccum("all_samples", N)
            Xs = run(x0=x0, u=cur.reshape(1, -1), t0=t_all[:-1].reshape(1, -1), p=np.tile(p, (N, 1)).T)["xf"]
            return np.vstack([x0, np.array(Xs).T]), None
        except RuntimeError:
            reraise_interrupt()  # CVODES's failure may be the user's Ctrl-C/SIGTERM
            rows = [x0]
            for k in range(N):
                try:
                    rows.append(np.array(step(rows[-1], cur[k], t_all[k], p)).ravel())
                except RuntimeError as exc:
                    reraise_interrupt()
                    return np.vstack(rows), (k, (str(exc).splitlines() or ["integrator failure"])[0][:200])
            return np.vstack(rows), None


def simulate_open_loop(scenario: Scenario, current, margins: DesignMargins | None = None,
                       rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL, integrator: str = "cvodes",
                       substeps: int = 8, substep_tol: float = 1e-8) -> OpenLoopRun:
    """Simulate the exact plant (``plant_ode``) under the held currents i_0..i_{N-1}.

    ``integrator`` ``cvodes`` (default, at ``rtol``/``atol``), ``rk`` (``substeps`` per sample) or
    ``adaptive`` (RK4 substeps chosen per sample by step doubling to ``substep_tol``, from ``substeps``:
    the fast path's ``KernelSpec.substep_tol``, ``ehss_sym.adaptive.open_loop_states``).
    A failure of the integrator is located sample by sample and reported as ``diverged`` (R8).
    """
    margins = DesignMargins() if margins is None else margins
    cur = np.asarray(current, float).ravel()
    N = scenario.n_samples
    if len(cur) != N:
        raise ValueError(f"need {N} currents for the scenario's horizon, got {len(cur)}")
    t_all = np.arange(N + 1) * scenario.Ts
    failure = None
    if integrator == "adaptive":
        from ehss_sym.adaptive import open_loop_states
        X, _ = open_loop_states(scenario, cur, substep_tol, substeps)
    else:
        X, failure = _integrate_held(scenario, cur, integrator, substeps, rtol, atol)
    par = scenario.params
    stroke = par.stroke if scenario.has_chambers else math.inf
    dom = check_domain(t_all[: len(X)], X, STATE_NAMES, stroke, par.Pr, par.Ps, failure, scenario.Ts)
    end = len(X) if dom.stop_index is None else dom.stop_index
    X, t = X[:end], t_all[:end]
    err = np.abs(reference_samples(scenario, t[1:]) - X[1:, 0])
    mae = float(1e3 * np.mean(err)) if len(err) and np.all(np.isfinite(err)) else None
    viol = margin_violations(scenario, margins, X, cur[: max(end - 1, 0)] if end <= N else cur)
    holds = dom.stop_index is None and dom.status in ("ok",) and all(v == 0.0 for v in viol.values())
    if not scenario.has_chambers:
        holds = dom.stop_index is None and viol["current_a"] == 0.0
    return OpenLoopRun(t, X, cur, dom, mae, holds, viol)


@dataclass
class OCPResult:
    """Solution of the limit NLP, as scipy's ``OptimizeResult`` names things."""

    current: np.ndarray
    """Held currents i_k, k = 0..N-1 [A]."""
    X: np.ndarray
    """Shooting states (N+1) x 4 at t_0..t_N (the NLP's, RK4 with the smoothed root)."""
    mae_mm: float
    """Exact MAE of the NLP's states, (1/N) sum |y_d(t_k) - y_k| [mm] (not the slack sum)."""
    objective: float
    success: bool
    status: str
    """IPOPT's ``return_status``."""
    iterations: int
    wall_s: float
    active: dict
    """Samples where a constraint is active ``stroke``, ``P_low``, ``P_high``,
    ``current`` (within 1e-4 of the stroke or of Ps - Pr, 1e-3 of the current bound)."""
    w: np.ndarray | None = None
    """The NLP's primal solution (scaled), for warm starts."""
    lam: tuple | None = None
    """(lam_x, lam_g): the multipliers, for a warm start of a next round."""


def _bounds(scenario: Scenario, margins: DesignMargins, settings: OCPSettings):
    par = scenario.params
    lo, hi = margins.pressure_bounds(par)
    guard = settings.pressure_guard * (par.Ps - par.Pr)
    if scenario.has_chambers:
        ymax = margins.stroke_limit(par) - 1e-3 * settings.stroke_guard_mm
        plo, phi = lo + guard, hi - guard
    else:
        ymax, plo, phi = math.inf, -math.inf, math.inf
    imax = math.inf if margins.current_limit is None else margins.current_limit
    return ymax, plo, phi, imax


def solve_limit(scenario: Scenario, margins: DesignMargins, warm_current, warm_X=None,
                settings: OCPSettings = OCPSettings(), warm_w=None, verbose: bool = False,
                warm_lam: tuple | None = None) -> OCPResult:
    """Solve the limit NLP on ``scenario`` (its horizon and fs) under ``margins``.

    ``warm_current`` (N) and ``warm_X`` ((N+1) x 4; default: the RK run of ``warm_current``) are
    the initial guess; ``warm_w`` a previous scaled solution of the same size (overrides both), and
    ``warm_lam`` its multipliers (IPOPT's warm-start mode, a small initial barrier parameter).
    """
    N, Ts = scenario.n_samples, scenario.Ts
    p = np.array(parameter_vector(scenario))
    rhs = ocp_plant_ode(scenario.plant, settings.sqrt_smoothing_pa, settings.switch_a)
    tk = np.arange(N + 1) * Ts
    yd = reference_samples(scenario, tk[1:])
    xs = X_SCALE if scenario.has_chambers else np.array([0.1, 1.0, 1.0, 1.0])
    nz = settings.intervals * settings.degree - 1 if settings.method == "collocation" else 0

    Xv = ca.MX.sym("X", 4, N + 1)
    Zv = ca.MX.sym("Z", 4, nz * N)
    Uv = ca.MX.sym("U", 1, N)
    Sv = ca.MX.sym("S", 1, N)
    X = ca.diag(ca.DM(xs)) @ Xv
    U = I_SCALE * Uv
    P = ca.repmat(ca.DM(p), 1, N)
    if settings.method == "collocation":
        G = collocation_residual(rhs, Ts, settings.degree, settings.intervals).map(N, "serial")
        Z = ca.diag(ca.DM(xs)) @ Zv
        # residuals scaled as the states (per unit of Ts)
        r = G(X[:, :N], Z, X[:, 1:], U, ca.DM(tk[:N]).T, P)
        g_dyn = ca.diag(ca.DM(np.tile(1.0 / xs, settings.degree * settings.intervals))) @ r
    else:
        step = make_step(rhs, "rk", Ts, settings.substeps, name="shoot_step")
        Xn = step.map(N, "serial")(X[:, :N], U, ca.DM(tk[:N]).T, P)
        g_dyn = ca.diag(ca.DM(1.0 / xs)) @ (Xn - X[:, 1:])
    e = ca.DM(yd).T - X[0, 1:]
    s = S_SCALE * Sv
    g_abs = ca.vertcat(s - e, s + e) / S_SCALE
    obj = 1e3 * ca.sum2(s) / N
    w = ca.vertcat(ca.vec(Xv), ca.vec(Zv), ca.vec(Uv), ca.vec(Sv))
    g = ca.vertcat(ca.vec(g_dyn), ca.vec(g_abs))
    nlp = {"x": w, "f": obj, "g": g}
    n_dyn = g_dyn.numel()

    ymax, plo, phi, imax = _bounds(scenario, margins, settings)
    x0 = np.array(scenario.initial_state())
    lbX = np.tile(np.array([-ymax, -np.inf, plo, plo])[:, None], (1, N + 1)) / xs[:, None]
    ubX = np.tile(np.array([ymax, np.inf, phi, phi])[:, None], (1, N + 1)) / xs[:, None]
    lbX[:, 0] = ubX[:, 0] = x0 / xs
    lbZ = np.tile(lbX[:, 1:2], (1, nz * N))
    ubZ = np.tile(ubX[:, 1:2], (1, nz * N))
    lbU, ubU = np.full((1, N), -imax / I_SCALE), np.full((1, N), imax / I_SCALE)
    lbS, ubS = np.zeros((1, N)), np.full((1, N), np.inf)
    lbx = np.concatenate([lbX.ravel("F"), lbZ.ravel("F"), lbU.ravel("F"), lbS.ravel("F")])
    ubx = np.concatenate([ubX.ravel("F"), ubZ.ravel("F"), ubU.ravel("F"), ubS.ravel("F")])
    lbg = np.concatenate([np.zeros(n_dyn), np.zeros(2 * N)])
    ubg = np.concatenate([np.zeros(n_dyn), np.full(2 * N, np.inf)])

    if warm_w is None:
        cur = np.asarray(warm_current, float).ravel()
        if warm_X is None:
            warm_X = simulate_open_loop(scenario, cur, integrator="rk", substeps=settings.substeps).X
        WX = np.asarray(warm_X, float)
        if len(WX) < N + 1:  # the warm run stopped: hold its last state
            WX = np.vstack([WX, np.tile(WX[-1], (N + 1 - len(WX), 1))])
        WX = np.clip(WX, np.array([-ymax, -np.inf, plo, plo]), np.array([ymax, np.inf, phi, phi]))
        WX[0] = x0
        WU = np.clip(cur, -imax, imax)
        WS = np.abs(yd - WX[1:, 0]) + 1e-4
        if nz:
            frac = collocation_times(settings.degree, settings.intervals)
            WZ = np.hstack([np.column_stack([WX[k] + c * (WX[k + 1] - WX[k]) for c in frac]) for k in range(N)])
        else:
            WZ = np.zeros((4, 0))
        warm_w = np.concatenate([(WX / xs).T.ravel("F"), (WZ / xs[:, None]).ravel("F"), (WU / I_SCALE).ravel("F"),
                                 (WS / S_SCALE)])
    opts = {"ipopt": {"max_iter": settings.max_iter, "tol": settings.tol, "print_level": 5 if verbose else 0,
                      "linear_solver": "mumps", "bound_push": 1e-8,
                      "bound_frac": 1e-8, "nlp_scaling_method": "gradient-based",
                      "hessian_approximation": settings.hessian},
            "print_time": False}
    extra = {}
    if warm_lam is not None:
        opts["ipopt"].update({"warm_start_init_point": "yes", "mu_init": 1e-6, "warm_start_bound_push": 1e-9,
                              "warm_start_mult_bound_push": 1e-9})
        extra = {"lam_x0": warm_lam[0], "lam_g0": warm_lam[1]}
    solver = ca.nlpsol("limit_nlp", "ipopt", nlp, opts)
    t0 = time.perf_counter()
    sol = solver(x0=warm_w, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg, **extra)
    wall = time.perf_counter() - t0
    st = solver.stats()
    wsol = np.array(sol["x"]).ravel()
    nX = 4 * (N + 1)
    Xo = wsol[:nX].reshape((N + 1, 4)) * xs
    current = wsol[nX + 4 * nz * N:nX + 4 * nz * N + N] * I_SCALE
    mae = float(1e3 * np.mean(np.abs(yd - Xo[1:, 0])))
    tol_act = 1e-4
    active = {"stroke": [], "P_low": [], "P_high": [], "current": []}
    if scenario.has_chambers:
        span = scenario.params.Ps - scenario.params.Pr
        active["stroke"] = np.nonzero(np.abs(Xo[:, 0]) >= ymax - tol_act * ymax)[0].tolist()
        active["P_low"] = np.nonzero(np.min(Xo[:, 2:4], axis=1) <= plo + tol_act * span)[0].tolist()
        active["P_high"] = np.nonzero(np.max(Xo[:, 2:4], axis=1) >= phi - tol_act * span)[0].tolist()
    if math.isfinite(imax):
        active["current"] = np.nonzero(np.abs(current) >= imax * (1 - 10 * tol_act))[0].tolist()
    return OCPResult(current, Xo, mae, float(sol["f"]), bool(st["success"]), str(st["return_status"]),
                     int(st["iter_count"]), wall, active, wsol,
                     (np.array(sol["lam_x"]).ravel(), np.array(sol["lam_g"]).ravel()))
