"""Fast path of the closed loop: one flat sample kernel, compiled to C once, cached on disk.

The 5 s loop is never unrolled. One sample of the loop (``loop_sample``, expanded to SX, with
the scenario's numeric parameters folded in) is augmented with running accumulators and, for
the tuning objective, with its forward sensitivities, into one SX Function ``fold_step``
``(Z, tk, yd_next, g) -> Z_next``. A ``fold_finish`` Function maps the last Z to the outputs.

- compiled: CasADi generates the C of both; a 40-line C driver (written here) loops over the N
  samples in place (two Z buffers, no trajectory in memory) and exposes CasADi's external API;
  gcc builds it into a shared object cached under ``cache_dir()`` keyed by the SHA-256 of the
  source, compiler and flags, so a second process pays no compile. Beside each ``.so`` a digest
  file (size, SHA-256 over key and bytes) is checked before every load: a truncated or foreign
  kernel is rebuilt, never loaded. Builds lock the cache directory and publish by atomic rename
  (safe for concurrent processes); stale temporaries of killed builds are removed.
- fallback (no compiler, or ``compiled=False``): the same two Functions in CasADi's virtual
  machine, the loop as ``fold_step.mapaccum`` (said once on stderr, not an error).

Kernels (``kind``):

- ``objective``: Z = (X, sum_k sqrt(e_k^2 + eps^2), max y, min y, max P1, min P1, max P2, min P2)
  over the samples t_1..t_N, plus dZ/dg for the gains ``sens`` (forward sensitivities carried
  through the fold: S_{k+1} = dF/dZ S_k + dF/dg, one forward AD sweep per gain direction inside
  the SX step). Outputs ``J`` [mm], ``c`` (the six normalised domain constraints of
  ``tuning.objective``), ``dJ`` = dJ/dg[sens], ``dc`` = dc/dg[sens].
- ``metrics``: Z = (X, sum sqrt(e^2 + eps^2), sum |e|, valid samples, alive, stop reason,
  extremes of y, P1, P2 over the valid samples). Output ``stats`` (see ``METRIC_NAMES``): what
  ``ehss_sym.batch`` needs to give MAE and status as ``simulate`` does (R8), with no trajectory.
"""
from __future__ import annotations

import hashlib
import math
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from .closedloop import LoopConfig, loop_sample, sample_times
from .controllers import controller_step
from .errors import InputError
from .integrators import make_step
from .plant import parameter_vector, plant_ode, reference
from .scenario import Scenario

CACHE_ENV = "EHSS_CACHE_DIR"
"""Environment variable naming the cache directory of compiled kernels."""
COMPILER_ENV = "CC"
"""Environment variable naming the C compiler (default: gcc, then cc on PATH)."""
COMPILE_FLAGS: tuple[str, ...] = ("-O2", "-fno-math-errno", "-ffp-contract=off", "-fPIC", "-shared")
"""-O2 (-O3 and -march=native measured no faster here); no fused multiply-add contraction and no
fast-math, so the compiled kernel gives the virtual machine's numbers to rounding on every x86-64."""
EPS_M = 1e-4
"""Smoothing of |e| in the tuning surrogate [m] (the value of ``tuning.objective.EPS_M``)."""
KINDS: tuple[str, ...] = ("objective", "metrics")
METRIC_NAMES: tuple[str, ...] = ("J_mm", "abs_err_sum_m", "n_valid", "stop_reason", "y_max", "y_min",
                                 "P1_max", "P1_min", "P2_max", "P2_min")
"""Rows of the ``metrics`` kernel's output: smooth surrogate over all N samples [mm]; sum of |e| over
the valid samples [m]; their number; 0 finished, 1 chamber volume reached zero (|y| >= stroke),
2 non-finite state; extremes over the valid samples including t_0 [m, Pa]."""
SENS_METHODS: tuple[str, ...] = ("auto", "forward", "plant_jacobian")
CONSTRAINT_NAMES: tuple[str, ...] = ("y_max", "y_min", "P1_max", "P1_min", "P2_max", "P2_min")


@dataclass
class CompileStats:
    """Counters of this process (the tests read them): C compiles run, cache hits, VM fallbacks."""

    compiles: int = 0
    cache_hits: int = 0
    fallbacks: int = 0
    compile_s: float = 0.0


STATS = CompileStats()
_SAID = set()


def cache_dir() -> Path:
    """``$EHSS_CACHE_DIR`` if set, else ``~/.cache/ehss_sym`` (created on first use)."""
    env = os.environ.get(CACHE_ENV)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "ehss_sym"


def find_compiler() -> str | None:
    """Path of the C compiler: ``$CC``, else gcc, else cc on PATH; None if there is none."""
    env = os.environ.get(COMPILER_ENV)
    for name in ([env] if env else []) + ["gcc", "cc"]:
        path = shutil.which(name)
        if path:
            return path
    return None


@lru_cache(maxsize=None)
def _compiler_id(compiler: str) -> str:
    try:
        out = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        out = ""
    return out.splitlines()[0] if out else compiler


def _say_once(key: str, msg: str) -> None:
    if key not in _SAID:
        _SAID.add(key)
        print(f"ehss_sym.fastpath: {msg}", file=sys.stderr)


def source_key(source: str, compiler: str) -> str:
    """SHA-256 of the C source, compiler identity, flags and CasADi version (the cache key)."""
    h = hashlib.sha256()
    for part in (source, _compiler_id(compiler), " ".join(COMPILE_FLAGS), ca.__version__):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


STALE_TMP_S = 600.0
"""A compile temporary (``.*.c``, ``.*.so.tmp``, ``.*.sha256.tmp``) older than this [s] is debris of a
killed process and is removed by the next build in the cache directory."""
_TMP_SUFFIXES = (".c", ".so.tmp", ".sha256.tmp")


def digest_path(so_path: Path) -> Path:
    """The sidecar of a cached kernel: ``<name>.so.sha256`` (size, digest and cache key)."""
    return so_path.with_name(so_path.name + ".sha256")


def kernel_digest(key: str, data: bytes) -> str:
    """SHA-256 of the cache key and the shared object's bytes: a valid kernel stored under another
    key's name does not verify."""
    return hashlib.sha256(key.encode() + b"\0" + data).hexdigest()


def verify_cached(so_path: Path, key: str) -> str | None:
    """None if ``so_path`` is the intact kernel of ``key``, else why not (one phrase)."""
    side = digest_path(so_path)
    try:
        fields = dict(zip(*[iter(side.read_text(encoding="ascii").split())] * 2))
    except (OSError, UnicodeDecodeError):
        return "its digest file is missing or unreadable"
    try:
        size = so_path.stat().st_size
        if fields.get("key") != key:
            return "it belongs to another cache key"
        if str(size) != fields.get("size"):
            return f"its size is {size} bytes, {fields.get('size')} were written"
        if kernel_digest(key, so_path.read_bytes()) != fields.get("sha256"):
            return "its digest does not match"
    except OSError as exc:
        return f"it cannot be read ({exc.strerror or exc})"
    return None


def _clean_stale_temporaries(d: Path) -> None:
    """Remove compile temporaries of killed processes (older than ``STALE_TMP_S``)."""
    import time

    now = time.time()
    try:
        entries = list(os.scandir(d))
    except OSError:
        return
    for e in entries:
        if e.name.startswith(".") and e.name.endswith(_TMP_SUFFIXES):
            try:
                if e.is_file(follow_symlinks=False) and now - e.stat(follow_symlinks=False).st_mtime > STALE_TMP_S:
                    os.remove(e.path)
            except OSError:
                pass


class _CacheLock:
    """Exclusive ``flock`` on the cache directory itself (no lock file): one build at a time."""

    def __init__(self, d: Path):
        self.d, self.fd = d, None

    def __enter__(self):
        try:
            import fcntl
        except ImportError:
            return self
        self.fd = os.open(self.d, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        fcntl.flock(self.fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        if self.fd is not None:
            os.close(self.fd)  # releases the lock
        return False


def discard_cached(so_path: Path) -> None:
    """Remove a cached kernel and its digest file (missing ones are fine)."""
    for path in (so_path, digest_path(so_path)):
        try:
            os.remove(path)
        except FileNotFoundError:
            pass


def build_shared(name: str, source: str, compiler: str | None = None) -> Path:
    """The shared object of ``source`` in the cache, verified; compiled at most once per key.

    A cached ``.so`` is used only if its digest file (size, SHA-256 over key and bytes, the key)
    matches; a damaged or foreign one is said once on stderr, removed and rebuilt. Builds hold an
    exclusive lock on the cache directory and publish by atomic rename (digest file first, then the
    ``.so``); stale temporaries of killed builds are removed.
    """
    compiler = compiler or find_compiler()
    if compiler is None:
        raise FileNotFoundError("no C compiler (set $CC or install gcc)")
    key = source_key(source, compiler)
    d = cache_dir()
    d.mkdir(parents=True, exist_ok=True)
    target = d / f"{name}-{key[:24]}.so"
    if target.is_file() and verify_cached(target, key) is None:
        STATS.cache_hits += 1
        return target
    import time

    with _CacheLock(d):
        if target.exists():
            problem = verify_cached(target, key)
            if problem is None:  # built by another process while we waited
                STATS.cache_hits += 1
                return target
            _say_once(f"damaged-{target.name}", f"cached kernel {target.name} failed verification ({problem}): rebuilding it")
            discard_cached(target)
        _clean_stale_temporaries(d)
        t0 = time.perf_counter()
        fd, c_path = tempfile.mkstemp(prefix=f".{name}-", suffix=".c", dir=d)
        so_tmp = c_path[:-2] + ".so.tmp"
        side_tmp = c_path[:-2] + ".sha256.tmp"
        try:
            with os.fdopen(fd, "w") as fh:
                fh.write(source)
            proc = subprocess.run([compiler, *COMPILE_FLAGS, c_path, "-o", so_tmp, "-lm"], capture_output=True,
                                  text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"{compiler} failed on {name}: {proc.stderr.strip()[:500]}")
            data = Path(so_tmp).read_bytes()
            Path(side_tmp).write_text(f"sha256 {kernel_digest(key, data)} size {len(data)} key {key}\n",
                                      encoding="ascii")
            os.replace(side_tmp, digest_path(target))
            os.replace(so_tmp, target)
        finally:
            for path in (c_path, so_tmp, side_tmp):
                if os.path.exists(path):
                    os.remove(path)
    STATS.compiles += 1
    STATS.compile_s += time.perf_counter() - t0
    return target


def load_kernel(name: str, source: str, compiler: str) -> ca.Function:
    """``ca.external`` of the verified cached kernel; a load failure is said in one line, the kernel
    is rebuilt once and loaded again (RuntimeError if that fails too)."""
    path = build_shared(name, source, compiler)
    try:
        return ca.external(name, str(path))
    except RuntimeError as exc:
        first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), "")
        _say_once(f"load-{name}", f"loading cached kernel {path.name} failed ({first[:160]}): rebuilding it")
        discard_cached(path)
        return ca.external(name, str(build_shared(name, source, compiler)))


# ------------------------------------------------------------------------------------------ kernels
@dataclass(frozen=True)
class KernelSpec:
    """What fixes a kernel: scenario, loop structure, kind and the gains differentiated."""

    scenario: Scenario
    cfg: LoopConfig
    kind: str = "objective"
    """``objective`` or ``metrics`` (module docstring)."""
    sens: tuple[int, ...] = ()
    """Indices (controller gain order) of the gains with forward sensitivities (``objective`` only)."""
    sens_method: str = "auto"
    """``forward``: one forward AD direction per gain through the whole sample; ``plant_jacobian``
    (sampled mode): the 4x5 Jacobian of the RK4 plant step in (x, i) once per sample, then
    S_x+ = Jx S_x + Ji S_i, so the cost of the plant part does not grow with the number of gains;
    ``auto``: ``plant_jacobian`` for more than 3 gains in sampled mode (measured: PD 2 gains
    forward 2.7x the forward run, plant_jacobian 3.4x; ADRC 7 gains 7.7x against 4.3x)."""

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise InputError(f"kernel kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if self.cfg.integrator != "rk":
            raise InputError("the fast path needs the fixed-step 'rk' integrator (CVODES cannot be expanded)")
        if self.kind == "metrics" and self.sens:
            raise InputError("the metrics kernel carries no sensitivities")
        if self.sens_method not in SENS_METHODS:
            raise InputError(f"sens_method must be one of {', '.join(SENS_METHODS)}, got {self.sens_method!r}")
        if self.resolved_method == "plant_jacobian" and self.cfg.mode != "sampled":
            raise InputError("sens_method 'plant_jacobian' needs the sampled mode")

    @property
    def resolved_method(self) -> str:
        if self.sens_method != "auto":
            return self.sens_method
        return "plant_jacobian" if self.cfg.mode == "sampled" and len(self.sens) > 3 else "forward"

    @property
    def label(self) -> str:
        c = self.cfg
        s = "".join(str(k) for k in self.sens)
        m = {"forward": "f", "plant_jacobian": "j"}[self.resolved_method]
        return f"ehss_{self.kind}_{c.controller}_{c.mode[0]}{c.substeps}_{c.n_samples}" + (f"_d{s}{m}" if s else "")


def _extreme_update(ext, values):
    """Running (max, min) pairs: strict comparisons, so the first extreme sample wins."""
    out = []
    for k, v in enumerate(values):
        hi, lo = ext[2 * k], ext[2 * k + 1]
        out += [ca.if_else(v > hi, v, hi), ca.if_else(v < lo, v, lo)]
    return ca.vertcat(*out)


def _plant_jacobian_sensitivity(cfg: LoopConfig, p, Z, S, E, g, tk, ydn, nx: int):
    """S_next of the objective step by the chain rule through the sample's two parts (R9):
    controller (c, y, yd, g) -> (c_next, i), then the RK4 plant step (x, i) -> x_next.

    The wiring is that of ``closedloop.loop_sample`` (sampled mode); ``kernel_functions``
    checks numerically that the composition gives loop_sample's X_next.
    """
    ctrl = controller_step(cfg.controller)
    plant = make_step(plant_ode(cfg.plant), "rk", cfg.Ts, cfg.substeps, name="plant_step")
    x, c, acc = Z[:4], Z[4:nx], Z[nx:]
    Sx, Sc, Sacc = S[:4, :], S[4:nx, :], S[nx:, :]
    yd, _ = reference(tk, p)
    c_next, i = ctrl(c, x[0], yd, g, cfg.Ts)
    dctrl = ca.jtimes(ca.vertcat(c_next, i), ca.vertcat(c, x[0], g), ca.vertcat(Sc, Sx[0, :], E))
    Sc_next, Si = dctrl[:nx - 4, :], dctrl[nx - 4:, :]
    xs, us = ca.SX.sym("x", 4), ca.SX.sym("u")
    xn_s = plant(xs, us, tk, p)
    jac = ca.Function("plant_step_jac", [xs, us, tk], [xn_s, ca.jacobian(xn_s, ca.vertcat(xs, us))])
    xn, Jxu = jac(x, i, tk)
    Sx_next = ca.mtimes(Jxu, ca.vertcat(Sx, Si))
    an, xn_sym, yd_s = ca.SX.sym("acc", acc.numel()), ca.SX.sym("xn", 4), ca.SX.sym("yd_next")
    e = yd_s - xn_sym[0]
    acc_next = ca.vertcat(an[0] + ca.sqrt(e**2 + EPS_M**2),
                          _extreme_update(an[1:], [xn_sym[0], xn_sym[2], xn_sym[3]]))
    Sa_s, Sxn_s = ca.SX.sym("Sa", an.numel(), S.size2()), ca.SX.sym("Sxn", 4, S.size2())
    dacc = ca.Function("acc_sens", [an, xn_sym, yd_s, Sa_s, Sxn_s],
                       [ca.jtimes(acc_next, ca.vertcat(an, xn_sym), ca.vertcat(Sa_s, Sxn_s))])
    Sacc_next = dacc(acc, xn, ydn, Sacc, Sx_next)
    return ca.vertcat(Sx_next, Sc_next, Sacc_next)


@lru_cache(maxsize=None)
def kernel_functions(spec: KernelSpec) -> tuple[ca.Function, ca.Function, np.ndarray]:
    """(``fold_step``, ``fold_finish``, Z0) of ``spec`` as SX Functions (see module docstring)."""
    sc, cfg = spec.scenario, spec.cfg
    from .simulation import initial_loop_state

    sample = loop_sample(cfg).expand()
    nx, ng = sample.size1_in(0), sample.size1_in(2)
    p = ca.DM(parameter_vector(sc))
    par = sc.params
    X0 = np.asarray(initial_loop_state(sc, cfg), float)
    g, tk, ydn = ca.SX.sym("g", ng), ca.SX.sym("tk"), ca.SX.sym("yd_next")
    if spec.kind == "objective":
        Z = ca.SX.sym("Z", nx + 7)
        X, Jsum, ext = Z[:nx], Z[nx], Z[nx + 1:]
        Xn, _ = sample(X, tk, g, p)
        e = ydn - Xn[0]
        Zn = ca.vertcat(Xn, Jsum + ca.sqrt(e**2 + EPS_M**2), _extreme_update(ext, [Xn[0], Xn[2], Xn[3]]))
        Z0 = np.concatenate([X0, [0.0], [-np.inf, np.inf] * 3])
        ns = len(spec.sens)
        if ns:
            S = ca.SX.sym("S", Z.numel(), ns)
            E = ca.SX.zeros(ng, ns)
            for j, k in enumerate(spec.sens):
                E[k, j] = 1
            if spec.resolved_method == "plant_jacobian":
                Sn = _plant_jacobian_sensitivity(cfg, p, Z, S, E, g, tk, ydn, nx)
            else:
                Sn = ca.jtimes(Zn, ca.vertcat(Z, g), ca.vertcat(S, E))
            Zin, Zout = ca.vertcat(Z, ca.vec(S)), ca.vertcat(Zn, ca.vec(Sn))
            Z0 = np.concatenate([Z0, np.zeros(Z.numel() * ns)])
        else:
            Zin, Zout = Z, Zn
        s, span = par.stroke, par.Ps - par.Pr
        Zf = ca.SX.sym("Z", Zin.numel())
        Zb = Zf[:Z.numel()]
        J = 1e3 * Zb[nx] / cfg.n_samples
        hi_lo = Zb[nx + 1:]
        c = ca.vertcat((hi_lo[0] - s) / s, (-hi_lo[1] - s) / s, (hi_lo[2] - par.Ps) / span,
                       (par.Pr - hi_lo[3]) / span, (hi_lo[4] - par.Ps) / span, (par.Pr - hi_lo[5]) / span)
        outs, names = [J, c], ["J", "c"]
        if ns:
            Sf = ca.reshape(Zf[Z.numel():], Z.numel(), ns)
            outs += [ca.jtimes(J, Zb, Sf), ca.jtimes(c, Zb, Sf)]
            names += ["dJ", "dc"]
    else:
        Z = ca.SX.sym("Z", nx + 11)
        X, Jsum, abs_sum, n_valid, alive, reason, ext = (Z[:nx], Z[nx], Z[nx + 1], Z[nx + 2], Z[nx + 3],
                                                        Z[nx + 4], Z[nx + 5:])
        Xn, _ = sample(X, tk, g, p)
        e = ydn - Xn[0]
        finite = ca.SX(1)
        for k in range(nx):
            finite = ca.logic_and(finite, ca.fabs(Xn[k]) < np.inf)
        stroke = par.stroke if getattr(sc, "has_chambers", True) else np.inf  # the reduced plant has none
        good = ca.logic_and(alive > 0, ca.logic_and(finite, ca.fabs(Xn[0]) < stroke))
        stopping = ca.logic_and(alive > 0, ca.logic_not(good))
        new_ext = _extreme_update(ext, [Xn[0], Xn[2], Xn[3]])
        Zn = ca.vertcat(Xn, Jsum + ca.sqrt(e**2 + EPS_M**2), abs_sum + ca.if_else(good, ca.fabs(e), 0),
                        n_valid + ca.if_else(good, 1, 0), ca.if_else(good, 1, 0),
                        ca.if_else(stopping, ca.if_else(finite, 1, 2), reason),
                        ca.if_else(good, new_ext, ext))
        Z0 = np.concatenate([X0, [0.0, 0.0, 0.0, 1.0, 0.0], [X0[0], X0[0], X0[2], X0[2], X0[3], X0[3]]])
        Zin, Zout = Z, Zn
        Zf = ca.SX.sym("Z", Z.numel())
        outs = [ca.vertcat(1e3 * Zf[nx] / cfg.n_samples, Zf[nx + 1], Zf[nx + 2], Zf[nx + 4], Zf[nx + 5:])]
        names = ["stats"]
    step = ca.Function("fold_step", [Zin, tk, ydn, g], [Zout], ["Z", "tk", "yd_next", "g"], ["Z_next"],
                       {"cse": True})
    finish = ca.Function("fold_finish", [Zf, g], outs, ["Z", "g"], names, {"cse": True})
    assert not step.has_free() and not finish.has_free()
    return step, finish, Z0


def reference_samples(spec: KernelSpec) -> np.ndarray:
    """y_d(t_k) for k = 1..N [m], as ``tuning.objective`` computes it (numpy)."""
    sc = spec.scenario
    t = sample_times(spec.cfg)[1:]
    return sc.yd_amplitude * np.sin(2 * np.pi * sc.yd_frequency * t)


def vm_kernel(spec: KernelSpec) -> ca.Function:
    """The kernel in CasADi's virtual machine: ``fold_step.mapaccum`` over N, then ``fold_finish``."""
    step, finish, Z0 = kernel_functions(spec)
    cfg = spec.cfg
    g = ca.MX.sym("g", step.size1_in(3))
    tk = ca.DM(sample_times(cfg)[:-1]).T
    yd = ca.DM(reference_samples(spec)).T
    Zall = step.mapaccum("all_samples", cfg.n_samples)(ca.DM(Z0), tk, yd, g)
    outs = finish.call([Zall[:, -1], g])
    f = ca.Function(spec.label, [g], outs, ["g"], finish.name_out())
    assert not f.has_free()
    return f


def _c_double(x: float) -> str:
    if math.isinf(x):
        return "HUGE_VAL" if x > 0 else "(-HUGE_VAL)"
    return repr(float(x))


def _c_sparsity(sp: ca.Sparsity) -> str:
    vals = [sp.size1(), sp.size2()] + list(sp.colind()) + list(sp.row())
    return ", ".join(str(int(v)) for v in vals)


def kernel_source(spec: KernelSpec) -> str:
    """C source of the compiled kernel: CasADi's code of fold_step/fold_finish plus the loop driver."""
    step, finish, Z0 = kernel_functions(spec)
    name = spec.label
    cfg = spec.cfg
    cg = ca.CodeGenerator(name, {"with_header": False, "with_export": True})
    step_n, fin_n = f"{name}_step", f"{name}_finish"
    for f, fname in ((step, step_n), (finish, fin_n)):
        cg.add(ca.Function(fname, f.sx_in(), f.call(f.sx_in()), f.name_in(), f.name_out(), {"cse": True}))
    nz, nout = len(Z0), finish.n_out()
    yd = reference_samples(spec)
    lines = [cg.dump(), "", f"/* ---- loop driver of {name}: N = {cfg.n_samples} samples, Ts = {cfg.Ts!r} s ---- */",
             f"static const casadi_real {name}_YD[{len(yd)}] = {{{', '.join(repr(float(v)) for v in yd)}}};",
             f"static const casadi_real {name}_Z0[{nz}] = {{{', '.join(_c_double(v) for v in Z0)}}};",
             f"static const casadi_int {name}_sp_g[] = {{{_c_sparsity(finish.sparsity_in(1))}}};"]
    for k in range(nout):
        lines.append(f"static const casadi_int {name}_sp_out{k}[] = {{{_c_sparsity(finish.sparsity_out(k))}}};")
    out_sp = ", ".join(f"{name}_sp_out{k}" for k in range(nout))
    out_names = ", ".join(f'"{n}"' for n in finish.name_out())
    lines.append(f"""
static const casadi_int* {name}_sp_outs[{nout}] = {{{out_sp}}};
static const char* {name}_names_out[{nout}] = {{{out_names}}};
CASADI_SYMBOL_EXPORT casadi_int {name}_n_in(void) {{ return 1; }}
CASADI_SYMBOL_EXPORT casadi_int {name}_n_out(void) {{ return {nout}; }}
CASADI_SYMBOL_EXPORT const char* {name}_name_in(casadi_int i) {{ return i == 0 ? "g" : 0; }}
CASADI_SYMBOL_EXPORT const char* {name}_name_out(casadi_int i) {{ return i >= 0 && i < {nout} ? {name}_names_out[i] : 0; }}
CASADI_SYMBOL_EXPORT const casadi_int* {name}_sparsity_in(casadi_int i) {{ return i == 0 ? {name}_sp_g : 0; }}
CASADI_SYMBOL_EXPORT const casadi_int* {name}_sparsity_out(casadi_int i) {{ return i >= 0 && i < {nout} ? {name}_sp_outs[i] : 0; }}
CASADI_SYMBOL_EXPORT int {name}_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w) {{
  casadi_int a1, r1, i1, w1, a2, r2, i2, w2;
  {step_n}_work(&a1, &r1, &i1, &w1);
  {fin_n}_work(&a2, &r2, &i2, &w2);
  if (sz_arg) *sz_arg = 1 + (a1 > a2 ? a1 : a2);
  if (sz_res) *sz_res = {nout} + (r1 > r2 ? r1 : r2);
  if (sz_iw) *sz_iw = i1 > i2 ? i1 : i2;
  if (sz_w) *sz_w = {2 * nz + 1} + (w1 > w2 ? w1 : w2);
  return 0;
}}
CASADI_SYMBOL_EXPORT int {name}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem) {{
  const casadi_real* g = arg[0];
  const casadi_real** a = arg + 1;
  casadi_real** r = res + {nout};
  casadi_real *za = w, *zb = w + {nz}, *tk = w + {2 * nz}, *ws = w + {2 * nz + 1}, *tmp;
  casadi_int k;
  for (k = 0; k < {nz}; ++k) za[k] = {name}_Z0[k];
  for (k = 0; k < {cfg.n_samples}; ++k) {{
    *tk = (casadi_real)k * {cfg.Ts!r};
    a[0] = za; a[1] = tk; a[2] = {name}_YD + k; a[3] = g; r[0] = zb;
    if ({step_n}(a, r, iw, ws, 0)) return 1;
    tmp = za; za = zb; zb = tmp;
  }}
  a[0] = za; a[1] = g;
  for (k = 0; k < {nout}; ++k) r[k] = res[k];
  return {fin_n}(a, r, iw, ws, 0);
}}
""")
    return "\n".join(lines)


@lru_cache(maxsize=None)
def kernel(spec: KernelSpec, compiled: bool = True) -> ca.Function:
    """The kernel of ``spec`` as a Function of the gains ``g``: compiled and cached, else the VM."""
    if compiled:
        compiler = find_compiler()
        if compiler is None:
            STATS.fallbacks += 1
            _say_once("no-compiler", "no C compiler found ($CC, gcc, cc): using CasADi's virtual machine "
                                     "(correct, about 10x slower)")
        else:
            source = kernel_source(spec)
            try:
                return load_kernel(spec.label, source, compiler)
            except (RuntimeError, OSError) as exc:
                STATS.fallbacks += 1
                _say_once(f"failed-{spec.label}", f"compiling {spec.label} failed ({str(exc)[:200]}); "
                                                  "using CasADi's virtual machine")
    return vm_kernel(spec)
