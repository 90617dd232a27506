"""Fast-path kernels with substeps chosen per sample (sampled mode): step doubling on the plant.

Why: near Ps or Pr the valve term sqrt(Ps - P1) has an unbounded slope and, as a chamber empties,
beta/V grows without bound, so a fixed RK4 step that is accurate on most samples is far too coarse
on a few (Table II's ADRC needs 128 steps per sample near its stop for a 1e-6 MAE, a tuned PD 8).

Per sample k (``KernelSpec.substep_tol`` = tol set):

1. the controller reads y(t_k) and gives i_k (held over the sample), as in ``closedloop.loop_sample``;
2. RK4 over [t_k, t_k + Ts] with n and with 2n substeps; while
   err(x_n, x_2n) = max(|dy|/s, Ts |dv|/s, |dP1|/span, |dP2|/span) > tol (s = V0/A1,
   span = Ps - Pr), n doubles, up to n0 * 2^MAX_DOUBLINGS (n0 = ``cfg.substeps``). n starts at
   the previous sample's accepted n, one level lower when that sample's err was below
   tol/``COARSEN`` (RK4's error falls 16-fold per halving of h), never below n0;
3. the sample is advanced with the 2n-substep RK4 (the finer of the last pair), then the
   accumulators of the ``objective`` or ``metrics`` kind are updated as in ``ehss_sym.fastpath``.
   The metrics kernel stops refining once its run has stopped (its state is no longer used).

The discretisation is RK4 with a per-sample substep count: piecewise smooth in the gains. The
sensitivities are those of the accepted 2n-substep pass with the count held, i.e. the exact
derivative of the discretisation wherever the count does not switch (a switch is a jump of the
size of the local error, below tol). The coarse trial passes carry no sensitivities; the 2n pass
with sensitivities supplies x_2n itself. Output ``substeps``: total substeps of the accepted passes.

Compiled: a C driver (written here) around CasADi's code of small SX Functions (``ad_ctrl``,
``ad_trial``, ``ad_sub``, ``ad_acc``, ``ad_finish``; the metrics kernel's passes all start at
(x_k, i_k, t_k), so their first RK4 stage is evaluated once per sample by ``ad_k1`` and the first
substep of each pass is ``ad_trial1``, the same operations as ``ad_trial`` from that stage: 3 % fewer
instructions per sample at one coarse substep, the same bits); the virtual-machine fallback
runs the same Functions from a Python loop (a ``casadi.Callback``; slow, same numbers to rounding).
"""
from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np

from .controllers import controller_step
from .gains import GAIN_NAMES
from .plant import P_NAMES, plant_ode, reference

MAX_DOUBLINGS = 8
"""At most n0 * 2^(MAX_DOUBLINGS + 1) substeps in one sample."""
COARSEN = 32.0
"""Start the next sample one level coarser when err < tol / COARSEN (2x margin on RK4's 16)."""


def _rk4_substep(ode: ca.Function, x, i, t, h, p, k1=None):
    """One RK4 substep of the plant with i held; ``k1`` (the first stage, ode(x, i, t)) if known."""
    k1 = ode(x, i, t, p) if k1 is None else k1
    k2 = ode(x + h / 2 * k1, i, t + h / 2, p)
    k3 = ode(x + h / 2 * k2, i, t + h / 2, p)
    k4 = ode(x + h * k3, i, t + h, p)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


@lru_cache(maxsize=None)
def _rhs_jacobian(kind: str) -> ca.Function:
    """``rhs_jac(x, i, t, p) -> (xdot, d xdot / d(x, i))``: the 4x5 Jacobian has 15 structural nonzeros."""
    ode = plant_ode(kind)
    x, i, t, p = ca.SX.sym("x", 4), ca.SX.sym("i"), ca.SX.sym("t"), ca.SX.sym("p", len(P_NAMES))
    f = ode(x, i, t, p)
    out = ca.Function("rhs_jac", [x, i, t, p], [f, ca.jacobian(f, ca.vertcat(x, i))])
    assert not out.has_free()
    return out


def _rk4_substep_sens(kind: str, x, i, t, h, p, Sx, Si):
    """One RK4 substep and its forward sensitivities, stage by stage: with A_j = d f/d(x, i) at
    stage j, D_j = A_j [S_j; Si], S_{j+1} = Sx + c_j h D_j, Sx+ = Sx + h/6 (D1 + 2 D2 + 2 D3 + D4).
    This is forward-mode differentiation of ``_rk4_substep`` (the same derivative, ordered so that
    the sparse 4x5 A_j is formed once per stage and not once per gain direction)."""
    jac = _rhs_jacobian(kind)

    def stage(xs, ts, Ss):
        f, A = jac(xs, i, ts, p)
        return f, ca.mtimes(A, ca.vertcat(Ss, Si))

    k1, D1 = stage(x, t, Sx)
    k2, D2 = stage(x + h / 2 * k1, t + h / 2, Sx + h / 2 * D1)
    k3, D3 = stage(x + h / 2 * k2, t + h / 2, Sx + h / 2 * D2)
    k4, D4 = stage(x + h * k3, t + h, Sx + h * D3)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), Sx + h / 6 * (D1 + 2 * D2 + 2 * D3 + D4)


@lru_cache(maxsize=None)
def adaptive_functions(spec) -> dict:
    """The SX Functions and Z0 of an adaptive kernel (module docstring); ``spec`` is a structure key.

    Z = (X (nx), i (1), acc) followed by vec(S), S = dZ/dg[sens] (nzb x n_sens).
    """
    from . import fastpath as fp

    cfg = spec.cfg
    p_in, p = fp.kernel_parameters(spec)
    X0 = fp.initial_kernel_state(spec, p)
    nx = len(cfg.state_names)
    ng = len(GAIN_NAMES[cfg.controller])
    objective = spec.kind == "objective"
    na = fp.objective_acc_size(spec) if objective else fp.METRICS_ACC
    nzb = nx + 1 + na
    ns = len(spec.sens)
    nz = nzb * (1 + ns)
    Z = ca.SX.sym("Z", nz)
    Zb = Z[:nzb]
    S = ca.reshape(Z[nzb:], nzb, ns) if ns else None
    g, tk, ydn = ca.SX.sym("g", ng), ca.SX.sym("tk"), ca.SX.sym("yd_next")
    t, h = ca.SX.sym("t"), ca.SX.sym("h")
    ode = plant_ode(cfg.plant)
    pin = [p_in] if spec.param_input else []
    pname = ["p"] if spec.param_input else []
    opts = {"cse": True}

    def pack(zb, s):
        return ca.vertcat(zb, ca.vec(s)) if ns else zb

    # 1. controller: i_k and c_{k+1} (with their sensitivities)
    X, acc = Zb[:nx], Zb[nx + 1:]
    yd, _ = reference(tk, p)
    c_next, i = controller_step(cfg.controller)(X[4:], X[0], yd, g, cfg.Ts)
    zb1 = ca.vertcat(X[:4], c_next, i, acc)
    if ns:
        E = ca.SX.zeros(ng, ns)
        for j, k in enumerate(spec.sens):
            E[k, j] = 1
        d = ca.jtimes(ca.vertcat(c_next, i), ca.vertcat(X[4:], X[0], g), ca.vertcat(S[4:nx, :], S[0, :], E))
        S1 = ca.vertcat(S[:4, :], d, S[nx + 1:, :])
    ctrl = ca.Function("ad_ctrl", [Z, tk, g] + pin, [pack(zb1, S1 if ns else None)], ["Z", "tk", "g"] + pname,
                       ["Z1"], opts)
    # 2. one RK4 substep of the plant with i held (no sensitivities: the trial passes)
    xs, i_s = ca.SX.sym("x", 4), ca.SX.sym("i")
    trial = ca.Function("ad_trial", [xs, i_s, t, h] + pin, [_rk4_substep(ode, xs, i_s, t, h, p)],
                        ["x", "i", "t", "h"] + pname, ["x_next"], opts)
    # 2b. the same substep from its first stage: every pass of a sample starts at (x_k, i_k, t_k), so
    # the C drivers of the metrics kernels evaluate that stage once per sample (``ad_k1``)
    k1s = ca.SX.sym("k1", 4)
    first = ca.Function("ad_k1", [xs, i_s, t] + pin, [ode(xs, i_s, t, p)], ["x", "i", "t"] + pname, ["k1"], opts)
    trial1 = ca.Function("ad_trial1", [xs, i_s, t, h, k1s] + pin, [_rk4_substep(ode, xs, i_s, t, h, p, k1s)],
                         ["x", "i", "t", "h", "k1"] + pname, ["x_next"], opts)
    # 3. the same substep on Z with the sensitivities of x (the accepted pass)
    if ns:
        if spec.resolved_method == "plant_jacobian":  # > 3 gains (measured: PD 2 gains faster by jtimes)
            xn, Sx = _rk4_substep_sens(cfg.plant, Zb[:4], Zb[nx], t, h, p, S[:4, :], S[nx, :])
        else:
            xn = _rk4_substep(ode, Zb[:4], Zb[nx], t, h, p)
            Sx = ca.jtimes(xn, ca.vertcat(Zb[:4], Zb[nx]), ca.vertcat(S[:4, :], S[nx, :]))
        sub = ca.Function("ad_sub", [Z, t, h] + pin,
                          [pack(ca.vertcat(xn, Zb[4:]), ca.vertcat(Sx, S[4:, :]))], ["Z", "t", "h"] + pname,
                          ["Z_next"], opts)
    else:
        sub = None
    # 4. accumulators at t_{k+1}
    if objective:
        step = fp._objective_acc_step(spec, na)
        acc_n = step(acc, Zb[:4], Zb[nx], ydn, p)
        if ns:
            Sacc = ca.jtimes(acc_n, ca.vertcat(acc, Zb[:4], Zb[nx]), ca.vertcat(S[nx + 1:, :], S[:4, :], S[nx, :]))
            Sn = ca.vertcat(S[:nx + 1, :], Sacc)
    else:
        acc_n = fp.metrics_acc_step(spec, nx)(acc, Zb[:nx], Zb[nx], ydn, p)
    accf = ca.Function("ad_acc", [Z, ydn] + pin, [pack(ca.vertcat(Zb[:nx + 1], acc_n), Sn if ns else None)],
                       ["Z", "yd_next"] + pname, ["Z_next"], opts)
    # 5. outputs
    if objective:
        outs, names = fp.objective_outputs(spec, acc, S[nx + 1:, :] if ns else None, p)
    else:
        outs, names = [fp.metrics_outputs(acc, cfg.n_samples)], ["stats"]
    finish = ca.Function("ad_finish", [Z, g] + pin, outs, ["Z", "g"] + pname, names, opts)
    Z0 = X0 + [0.0] + (fp.objective_acc0(spec) if objective else fp.metrics_acc0(X0)) + [0.0] * (nzb * ns)
    s, Ps, Pr = fp._limits(spec, p)
    scales = ca.vertcat(s, Ps - Pr)
    if spec.param_input:
        init = ca.Function("ad_init", [p_in], [ca.vertcat(*[ca.SX(v) if isinstance(v, float) else v for v in Z0]),
                                               scales], ["p"], ["Z0", "scales"], opts)
    else:
        init = ca.Function("ad_init", [], [ca.DM(np.asarray(Z0, float)), ca.DM(scales)], [], ["Z0", "scales"])
    fns = {"ctrl": ctrl, "trial": trial, "k1": first, "trial1": trial1, "sub": sub, "acc": accf, "finish": finish,
           "init": init}
    for f in fns.values():
        assert f is None or not f.has_free()
    alive = nx + 1 + 3 if not objective else None  # the metrics kernel's 'alive' flag in Z
    return {"fns": fns, "nz": nz, "nx": nx, "ns": ns, "names": names, "alive": alive}


def _error(xa: np.ndarray, xb: np.ndarray, s: float, span: float, Ts: float) -> float:
    """err(x_n, x_2n) of the module docstring (NaN if a state is not finite)."""
    d = [abs(xb[0] - xa[0]) / s, Ts * abs(xb[1] - xa[1]) / s, abs(xb[2] - xa[2]) / span, abs(xb[3] - xa[3]) / span]
    err = 0.0
    for v in d:
        if not v <= err:
            err = v
    return err


def double_sample(coarse, fine, n0: int, lev: int, tol: float, err_of, dead: bool = False):
    """Step 2 of the module docstring for one sample, starting at level ``lev`` (n = n0 * 2^lev).

    ``coarse(n)`` -> x_n; ``fine(n)`` -> (x_n, what the accepted pass carries: x_n itself or Z with
    its sensitivities). Returns (that payload of the accepted 2n pass, 2n, the next sample's level)."""
    n = n0 << lev
    xa = coarse(n)
    while True:
        xb, payload = fine(2 * n)
        err = err_of(xa, xb)
        if dead or not err > tol or lev == MAX_DOUBLINGS:
            break
        xa, n, lev = xb, 2 * n, lev + 1
    return payload, 2 * n, (lev - 1 if lev > 0 and err * COARSEN < tol else lev)


def _substeps(step: ca.Function, x, i: float, tk: float, Ts: float, n: int, extra=()) -> np.ndarray:
    """n RK4 substeps of one sample, i held: ``step(x, i, t, h, *extra)`` (``ad_trial``'s signature)."""
    h = Ts / n
    for j in range(n):
        x = np.array(step(x, i, tk + j * h, h, *extra), float).ravel()
    return x


@lru_cache(maxsize=None)
def _plant_substep(kind: str) -> ca.Function:
    """``plant_substep(x, i, t, h, p) -> x_next``: one RK4 substep of the plant with i held (p an input)."""
    x, i, t, h = ca.SX.sym("x", 4), ca.SX.sym("i"), ca.SX.sym("t"), ca.SX.sym("h")
    p = ca.SX.sym("p", len(P_NAMES))
    f = ca.Function("plant_substep", [x, i, t, h, p], [_rk4_substep(plant_ode(kind), x, i, t, h, p)],
                    ["x", "i", "t", "h", "p"], ["x_next"], {"cse": True})
    assert not f.has_free()
    return f


def open_loop_states(scenario, current, tol: float, n0: int = 1) -> tuple[np.ndarray, int]:
    """The plant under held currents i_0..i_{N-1} with substeps chosen per sample as the kernels choose
    them (step doubling from n0, tolerance ``tol``): (states at t_0..t_N, (N+1) x 4; total substeps).

    The open-loop counterpart of the adaptive kernels (no controller), in Python: for checking the
    discretisation on a given input sequence, e.g. the optimal current of ``tuning.limit``."""
    from .plant import parameter_vector

    cur = np.asarray(current, float).ravel()
    if len(cur) != scenario.n_samples:
        raise ValueError(f"need {scenario.n_samples} currents for the scenario's horizon, got {len(cur)}")
    step, p, Ts = _plant_substep(scenario.plant), np.asarray(parameter_vector(scenario), float), scenario.Ts
    par = scenario.params
    s, span = par.stroke, par.Ps - par.Pr
    rows, lev, total = [np.asarray(scenario.initial_state(), float)], 0, 0
    for k, i in enumerate(cur):
        tk, x0 = k * Ts, rows[-1]

        def run(n):
            return _substeps(step, x0, i, tk, Ts, n, (p,))

        x, m, lev = double_sample(run, lambda n: (run(n),) * 2, n0, lev, tol,
                                  lambda xa, xb: _error(xa, xb, s, span, Ts))
        rows.append(x)
        total += m
    return np.vstack(rows), total


class AdaptiveVM(ca.Callback):
    """The adaptive kernel in CasADi's virtual machine: the C driver's loop, in Python."""

    def __init__(self, spec, name: str):
        ca.Callback.__init__(self)
        from .fastpath import reference_samples

        self.spec = spec
        self.parts = adaptive_functions(spec)
        self.yd = reference_samples(spec)
        self.nin = 2 if spec.param_input else 1
        self.construct(name, {})

    def get_n_in(self):
        return self.nin

    def get_n_out(self):
        return len(self.parts["names"]) + 1

    def get_name_in(self, k):
        return ["g", "p"][k]

    def get_name_out(self, k):
        names = self.parts["names"] + ["substeps"]
        return names[k]

    def get_sparsity_in(self, k):
        return ca.Sparsity.dense(self.parts["fns"]["ctrl"].size1_in(2) if k == 0 else len(P_NAMES), 1)

    def get_sparsity_out(self, k):
        fin = self.parts["fns"]["finish"]
        return fin.sparsity_out(k) if k < fin.n_out() else ca.Sparsity.dense(1, 1)

    def eval(self, arg):
        fns, nx = self.parts["fns"], self.parts["nx"]
        cfg = self.spec.cfg
        Ts, tol, n0 = cfg.Ts, self.spec.substep_tol, cfg.substeps
        g = arg[0]
        pp = [arg[1]] if self.spec.param_input else []
        Z, scales = fns["init"].call(pp)
        Z = np.array(Z, float).ravel()
        s, span = (float(v) for v in np.array(scales).ravel())
        total, lev0, alive = 0.0, 0, self.parts["alive"]
        for k in range(cfg.n_samples):
            tk = k * Ts
            Z = np.array(fns["ctrl"](Z, tk, g, *pp), float).ravel()
            x0, i = Z[:4], float(Z[nx])

            def run(n):
                return _substeps(fns["trial"], x0, i, tk, Ts, n, pp)

            def accepted(n, Zs):
                h = Ts / n
                for j in range(n):
                    Zs = np.array(fns["sub"](Zs, tk + j * h, h, *pp), float).ravel()
                return Zs

            dead = alive is not None and not Z[alive] > 0
            if fns["sub"] is None:
                def fine(n):
                    return (run(n),) * 2
            else:
                def fine(n):
                    Zc = accepted(n, Z)
                    return Zc[:4], Zc
            out, m, lev0 = double_sample(run, fine, n0, 0 if dead else lev0, tol,
                                         lambda xa, xb: _error(xa, xb, s, span, Ts), dead)
            total += m
            if fns["sub"] is None:
                Z[:4] = out
            else:
                Z = out
            Z = np.array(fns["acc"](Z, self.yd[k], *pp), float).ravel()
        return list(fns["finish"].call([ca.DM(Z), g] + pp)) + [ca.DM(total)]


_VMS: list = []  # Callbacks must outlive every Function that calls them


def vm_kernel(spec) -> ca.Function:
    """The adaptive kernel in the VM (a Callback wrapped in a plain Function of the same inputs)."""
    cb = AdaptiveVM(spec, spec.label + "_cb")
    _VMS.append(cb)
    ins = [ca.MX.sym(n, cb.sparsity_in(k)) for k, n in enumerate(cb.name_in())]
    f = ca.Function(spec.label, ins, cb.call(ins), cb.name_in(), cb.name_out())
    assert not f.has_free()
    return f


def kernel_source(spec) -> str:
    """C source of the compiled adaptive kernel: the five Functions (and for ``metrics`` the two of
    ``fastpath.EARLY_EXIT``) plus the loop driver."""
    from .fastpath import early_exit, metrics_tail_functions, reference_samples

    parts = adaptive_functions(spec)
    fns, nz, nx, ns = dict(parts["fns"]), parts["nz"], parts["nx"], parts["ns"]
    cfg = spec.cfg
    name = spec.label
    exit_early = early_exit(spec)
    if exit_early:  # fastpath.EARLY_EXIT: Z = (X, i, acc), the accumulators from nx + 1 on
        fns["frozen"], fns["tail"] = metrics_tail_functions(spec, nx + 1)
    cg = ca.CodeGenerator(name, {"with_header": False, "with_export": True})
    shared = not ns  # the metrics kernel's passes share their first stage (``ad_k1``, ``ad_trial1``)
    if not shared:
        fns["k1"] = fns["trial1"] = None
    order = [k for k in ("ctrl", "trial", "k1", "trial1", "sub", "acc", "finish", "init", "frozen", "tail")
             if fns.get(k) is not None]
    cname = {k: f"{name}_{k}" for k in order}
    for k in order:
        f = fns[k]
        cg.add(ca.Function(cname[k], f.sx_in(), f.call(f.sx_in()), f.name_in(), f.name_out(), {"cse": True}))
    fin = fns["finish"]
    nfin = fin.n_out()
    nout = nfin + 1
    nin = 2 if spec.param_input else 1
    yd = reference_samples(spec)
    sp = [f"static const casadi_int {name}_sp_in{k}[] = {{{_sparsity(fin.sparsity_in(1) if k == 0 else fin.sparsity_in(2))}}};"
          for k in range(nin)]
    sp += [f"static const casadi_int {name}_sp_out{k}[] = {{{_sparsity(fin.sparsity_out(k))}}};" for k in range(nfin)]
    sp.append(f"static const casadi_int {name}_sp_out{nfin}[] = {{1, 1, 0, 1, 0}};")
    out_names = ", ".join(f'"{n}"' for n in parts["names"] + ["substeps"])
    in_names = ", ".join(f'"{n}"' for n in ["g", "p"][:nin])
    work = "\n".join(f"  {cname[k]}_work(&a_, &r_, &i_, &w_); if (a_ > a) a = a_; if (r_ > r) r = r_; "
                     f"if (i_ > iw) iw = i_; if (w_ > w) w = w_;" for k in order)
    p_arg = "arg[1]" if spec.param_input else "0"
    if ns:  # the 2n pass with sensitivities from zb into zc/zd (zb stays for a retry); x_2n = its x
        second = f"""      sc[2] = {cfg.Ts!r} / (2 * n);
      src_ = zb; zr = zc;
      for (j = 0; j < 2 * n; ++j) {{
        sc[1] = sc[0] + (casadi_real)j * sc[2];
        a[0] = src_; a[1] = sc + 1; a[2] = sc + 2; a[3] = p; r[0] = zr;
        if ({cname['sub']}(a, r, iw, ws, 0)) return 1;
        src_ = zr; zr = (zr == zc) ? zd : zc;
      }}
      zr = (casadi_real*)src_;
      xb = zr;"""
        accept = "    if (zr == zc) zc = zb; else zd = zb;\n    zb = zr;"
    else:
        second = f"      if ({name}_run(2 * n, zb, zb + {nx}, sc[0], p, xb, xt, sc, a, r, iw, ws, k1b)) return 1;"
        accept = "    for (q = 0; q < 4; ++q) zb[q] = xb[q];"
    dead = f"!(zb[{parts['alive']}] > 0)" if parts["alive"] is not None else "0"
    if shared:  # the first stage at (x_k, i_k, t_k), once per sample, and the substeps that start from it
        k1_call = f"""
    a[0] = zb; a[1] = zb + {nx}; a[2] = sc; a[3] = p; r[0] = k1b;
    if ({cname['k1']}(a, r, iw, ws, 0)) return 1;"""
        first = f"""    if (j == 0 && k1) {{
      a[4] = k1;{" a[5] = p;" if spec.param_input else ""}
      if ({cname['trial1']}(a, r, iw, ws, 0)) return 1;
      tmp = cur; cur = nxt; nxt = tmp;
      continue;
    }}"""
    else:
        k1_call = first = ""
    if exit_early:  # the run has stopped and its plant is frozen: only the surrogate's terms are left
        check = f"""
    a[0] = za; a[1] = p; r[0] = &frz;
    if ({cname['frozen']}(a, r, iw, ws, 0)) return 1;
    if (frz != 0) break;"""
        tail = f"""
  for (++k; k < {cfg.n_samples}; ++k) {{
    a[0] = za; a[1] = {name}_YD + k; a[2] = p; r[0] = zb;
    if ({cname['tail']}(a, r, iw, ws, 0)) return 1;
    tmp = za; za = zb; zb = tmp;
    total += (casadi_real)(2 * {cfg.substeps});
  }}"""
    else:
        check = tail = ""
    return "\n".join([cg.dump(), "", *sp, f"""
static const casadi_int* {name}_sp_ins[{nin}] = {{{', '.join(f'{name}_sp_in{k}' for k in range(nin))}}};
static const casadi_int* {name}_sp_outs[{nout}] = {{{', '.join(f'{name}_sp_out{k}' for k in range(nout))}}};
static const char* {name}_names_in[{nin}] = {{{in_names}}};
static const char* {name}_names_out[{nout}] = {{{out_names}}};
static const casadi_real {name}_YD[{len(yd)}] = {{{', '.join(repr(float(v)) for v in yd)}}};
CASADI_SYMBOL_EXPORT casadi_int {name}_n_in(void) {{ return {nin}; }}
CASADI_SYMBOL_EXPORT casadi_int {name}_n_out(void) {{ return {nout}; }}
CASADI_SYMBOL_EXPORT const char* {name}_name_in(casadi_int i) {{ return i >= 0 && i < {nin} ? {name}_names_in[i] : 0; }}
CASADI_SYMBOL_EXPORT const char* {name}_name_out(casadi_int i) {{ return i >= 0 && i < {nout} ? {name}_names_out[i] : 0; }}
CASADI_SYMBOL_EXPORT const casadi_int* {name}_sparsity_in(casadi_int i) {{ return i >= 0 && i < {nin} ? {name}_sp_ins[i] : 0; }}
CASADI_SYMBOL_EXPORT const casadi_int* {name}_sparsity_out(casadi_int i) {{ return i >= 0 && i < {nout} ? {name}_sp_outs[i] : 0; }}
CASADI_SYMBOL_EXPORT int {name}_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w) {{
  casadi_int a = 0, r = 0, iw = 0, w = 0, a_, r_, i_, w_;
{work}
  if (sz_arg) *sz_arg = {nin} + a;
  if (sz_res) *sz_res = {nout} + r;
  if (sz_iw) *sz_iw = iw;
  if (sz_w) *sz_w = {4 * nz + 25} + w;
  return 0;
}}
static int {name}_run(casadi_int n, const casadi_real* x0, const casadi_real* i, casadi_real tk,
                      const casadi_real* p, casadi_real* xout, casadi_real* xt, casadi_real* sc,
                      const casadi_real** a, casadi_real** r, casadi_int* iw, casadi_real* ws, const casadi_real* k1) {{
  casadi_real *cur = xt, *nxt = xout, *tmp;
  casadi_int j, q;
  sc[4] = {cfg.Ts!r} / n;
  for (q = 0; q < 4; ++q) cur[q] = x0[q];
  for (j = 0; j < n; ++j) {{
    sc[3] = tk + (casadi_real)j * sc[4];
    a[0] = cur; a[1] = i; a[2] = sc + 3; a[3] = sc + 4;{" a[4] = p;" if spec.param_input else ""} r[0] = nxt;
{first}
    if ({cname['trial']}(a, r, iw, ws, 0)) return 1;
    tmp = cur; cur = nxt; nxt = tmp;
  }}
  if (cur != xout) for (q = 0; q < 4; ++q) xout[q] = cur[q];
  return 0;
}}
CASADI_SYMBOL_EXPORT int {name}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem) {{
  const casadi_real* g = arg[0];
  const casadi_real* p = {p_arg};
  const casadi_real** a = arg + {nin};
  casadi_real** r = res + {nout};
  casadi_real *za = w, *zb = w + {nz}, *zc = w + {2 * nz}, *zd = w + {3 * nz}, *zr = zc;
  casadi_real *xa = w + {4 * nz}, *xb = xa + 4, *xt = xb + 8, *sc = xt + 4;
  casadi_real *k1b = sc + 5, *ws = sc + 9, *tmp, err = 0, total = 0, frz = 0;
  const casadi_real* src_;
  casadi_int k, j, n, lev, lev0 = 0, q, dead;
  casadi_real scales[2]; /* s = V0/A1, span = Ps - Pr; sc = (tk, t, h, t_trial, h_trial) */
  (void)zd; (void)src_; (void)zr; (void)j; (void)tmp; (void)frz; (void)k1b;
  a[0] = p; r[0] = za; r[1] = scales;
  if ({cname['init']}(a, r, iw, ws, 0)) return 1;
  for (k = 0; k < {cfg.n_samples}; ++k) {{
    sc[0] = (casadi_real)k * {cfg.Ts!r};
    a[0] = za; a[1] = sc; a[2] = g; a[3] = p; r[0] = zb;
    if ({cname['ctrl']}(a, r, iw, ws, 0)) return 1;
    dead = {dead};
    lev = dead ? 0 : lev0;
    n = (casadi_int){cfg.substeps} << lev;{k1_call}
    if ({name}_run(n, zb, zb + {nx}, sc[0], p, xa, xt, sc, a, r, iw, ws, {"k1b" if shared else "0"})) return 1;
    for (;;) {{
      xb = xa + 4;
{second}
      err = 0;
      {{ casadi_real d;
      d = fabs(xb[0] - xa[0]) / scales[0]; if (!(d <= err)) err = d;
      d = {cfg.Ts!r} * fabs(xb[1] - xa[1]) / scales[0]; if (!(d <= err)) err = d;
      d = fabs(xb[2] - xa[2]) / scales[1]; if (!(d <= err)) err = d;
      d = fabs(xb[3] - xa[3]) / scales[1]; if (!(d <= err)) err = d; }}
      if (dead || !(err > {spec.substep_tol!r}) || lev == {MAX_DOUBLINGS}) break;
      for (q = 0; q < 4; ++q) xa[q] = xb[q];
      n *= 2; ++lev;
    }}
    lev0 = (lev > 0 && err * {COARSEN!r} < {spec.substep_tol!r}) ? lev - 1 : lev;
    total += (casadi_real)(2 * n);
{accept}
    a[0] = zb; a[1] = {name}_YD + k; a[2] = p; r[0] = za;
    if ({cname['acc']}(a, r, iw, ws, 0)) return 1;{check}
  }}{tail}
  a[0] = za; a[1] = g; a[2] = p;
  for (k = 0; k < {nfin}; ++k) r[k] = res[k];
  if ({cname['finish']}(a, r, iw, ws, 0)) return 1;
  if (res[{nfin}]) res[{nfin}][0] = total;
  return 0;
}}
"""])


def _sparsity(sp: ca.Sparsity) -> str:
    vals = [sp.size1(), sp.size2()] + list(sp.colind()) + list(sp.row())
    return ", ".join(str(int(v)) for v in vals)
