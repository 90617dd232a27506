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
  kernel is rebuilt, never loaded. Builds lock their kernel (one lock file each) and publish by
  atomic rename (safe for concurrent processes); stale temporaries of killed builds are removed.
- fallback (no compiler, or ``compiled=False``): the same two Functions in CasADi's virtual
  machine, the loop as ``fold_step.mapaccum`` (said once on stderr, not an error).

Kernels (``kind``):

- ``objective``: Z = (X, sum_k sqrt(e_k^2 + eps^2), max y, min y, max P1, min P1, max P2, min P2,
  KS states m[8], S[8]) over the samples t_1..t_N, plus dZ/dg for the gains ``sens`` (forward
  sensitivities carried through the fold: S_{k+1} = dF/dZ S_k + dF/dg, one forward AD sweep per
  gain direction inside the SX step). Outputs ``J`` [mm], ``c`` (the six normalised domain
  constraints of ``tuning.objective``), ``ks`` and ``qmax`` (the Kreisselmeier-Steinhauser
  aggregate and the hard maximum of each of the 8 path quantities of ``KS_NAMES``, streamed as
  log-sum-exp with a running max so nothing overflows), ``dJ``, ``dc``, ``dks`` = d/dg[sens].
  Its shared object also exports ``{label}_path`` (``path_kernel``): the same fold, writing y, P1, P2
  and their sensitivities after every sample (the per-sample constraints of ``tuning.local.path_sqp``),
  then the same outputs.
- ``metrics``: Z = (X, sum sqrt(e^2 + eps^2), sum |e|, valid samples, alive, stop reason,
  extremes of y, P1, P2 over the valid samples, max |i|). Output ``stats`` (see ``METRIC_NAMES``):
  what ``ehss_sym.batch`` needs to give MAE and status as ``simulate`` does (R8), with no trajectory.
  Compiled, it stops stepping a run whose plant is frozen after a stop (``EARLY_EXIT``; same bits).

With ``KernelSpec.param_input`` the kernel takes the parameter vector p (``plant.P_NAMES``) as a
second input ``p`` instead of folding the scenario's numbers in: one kernel per structure
(``KernelSpec.structure``) serves every plant of an uncertainty set or a Monte Carlo sweep.
With ``KernelSpec.substep_tol`` the RK4 substeps of each sample are chosen by step doubling
(``ehss_sym.adaptive``: its own C driver and VM fallback, the same outputs plus ``substeps``).
"""
from __future__ import annotations

import hashlib
import math
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

from .closedloop import LoopConfig, loop_sample, sample_times
from .controllers import controller_step, initial_controller_state
from .errors import InputError
from .integrators import make_step
from .plant import P_NAMES, chamber_volumes, parameter_vector, plant_ode, reference, unpack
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
                                 "P1_max", "P1_min", "P2_max", "P2_min", "i_absmax")
"""Rows of the ``metrics`` kernel's output: smooth surrogate over all N samples [mm]; sum of |e| over
the valid samples [m]; their number; 0 finished, 1 chamber volume reached zero (|y| >= stroke),
2 non-finite state; extremes over the valid samples including t_0 [m, Pa]; max |i_k| over the
currents applied while the run was valid (i_0 .. i_{stop-1}, as ``simulate``'s ``max_abs_current``) [A]."""
KS_NAMES: tuple[str, ...] = ("y/s", "-y/s", "(P1-Pr)/span", "-(P1-Pr)/span", "(P2-Pr)/span", "-(P2-Pr)/span",
                             "i", "-i")
"""The 8 path quantities q of the ``objective`` kernel's ``ks``/``qmax`` outputs, s = V0/A1 [m],
span = Ps - Pr [Pa]; y, P1, P2 at t_1..t_N, i the currents i_0..i_{N-1} (i_k held over one sample)."""
KS_CUTOFF = 60.0
"""Terms exp(-KS_CUTOFF) = 8.7e-27 and below are dropped from the KS sums (``_ks_update``)."""
KS_RHO = 200.0
"""Default KS sharpness: KS - max q <= log(5000)/200 = 0.043 on a 5 s run at 1 kHz."""
SENS_METHODS: tuple[str, ...] = ("auto", "forward", "plant_jacobian")
JACOBIAN_ABOVE = 3
"""``auto`` takes the plant-Jacobian sensitivities for more gains than this (``KernelSpec.sens_method``)."""
CONSTRAINT_NAMES: tuple[str, ...] = ("y_max", "y_min", "P1_max", "P1_min", "P2_max", "P2_min")
EARLY_EXIT = True
"""Compiled ``metrics`` kernels (fixed or adaptive substeps) stop stepping a run once it has stopped and its plant
is frozen (finite, a chamber volume <= 0: the right-hand side is zero there, so the plant state stays the
same bit for bit). The remaining samples only add their sqrt(e^2 + eps^2) to the surrogate, through
``metrics_tail`` (the ``metrics_acc`` expression itself; an adaptive kernel also counts the 2 n0 substeps
a stopped sample takes), so every output is the same bit for bit.
Measured: 31 % of the samples of an ADRC global phase of ``tuning.optimize`` come after a stop (34 % of
its runs stop, at a tenth of the horizon on average); 7 % in the benchmark's batch of 1024 PD sets."""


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
    """Exclusive ``flock`` on the empty lock file ``.<kernel file>.lock`` next to it: one build of a
    kernel at a time, while different kernels build side by side (a lock on the whole directory
    serialised the tuner's kernel builds: 27 s for its nine, measured, on any number of workers). The
    lock files stay (a lock file removed while another process waits on it would let two builds in)."""

    def __init__(self, target: Path):
        self.path, self.fd = target.with_name(f".{target.name}.lock"), None

    def __enter__(self):
        try:
            import fcntl
        except ImportError:
            return self
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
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
    exclusive lock on their kernel (``_CacheLock``) and publish by atomic rename (digest file first, then the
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

    with _CacheLock(target):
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


LOADED: dict[str, Path] = {}
"""The shared object of every kernel ``load_kernel`` loaded in this process, by name (``path_kernel``
loads a second entry of the same object from it instead of generating the source again)."""


def load_kernel(name: str, source: str, compiler: str) -> ca.Function:
    """``ca.external`` of the verified cached kernel; a load failure is said in one line, the kernel
    is rebuilt once and loaded again (RuntimeError if that fails too). Its path goes to ``LOADED``."""
    path = build_shared(name, source, compiler)
    try:
        f = ca.external(name, str(path))
    except RuntimeError as exc:
        first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), "")
        _say_once(f"load-{name}", f"loading cached kernel {path.name} failed ({first[:160]}): rebuilding it")
        discard_cached(path)
        path = build_shared(name, source, compiler)
        f = ca.external(name, str(path))
    LOADED[name] = path
    return f


# ------------------------------------------------------------------------------------------ kernels
@dataclass(frozen=True)
class KernelSpec:
    """What fixes a kernel: scenario, loop structure, kind, the gains differentiated, the inputs."""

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
    param_input: bool = False
    """False: the scenario's numbers are folded into the kernel (input ``g`` only). True: the
    parameter vector p (ordered as ``ehss_sym.plant.P_NAMES``) is a second input ``p``, so one
    compiled kernel serves every plant of the same structure (``structure``). The reference stays
    baked in (it is part of the key): p's ``yd_amp``/``yd_freq`` entries are replaced by the
    scenario's. The initial pressures of rule R7 are computed from p."""
    ks_rho: float | None = KS_RHO
    """Sharpness rho of the Kreisselmeier-Steinhauser aggregates of the ``objective`` kind [-]:
    KS(q) = (1/rho) log sum_k exp(rho q_k) lies in [max q, max q + log(N)/rho]. None: no KS
    states and no ``ks``/``qmax``/``dks`` outputs (measured: the aggregates double the ADRC
    gradient at one RK4 step per sample, 1.57 -> 3.05 ms CPU, and add ~10 % at 8 steps)."""
    substep_tol: float | None = None
    """None: ``cfg.substeps`` RK4 steps in every sample. A number (sampled mode): the substeps of
    each sample are chosen by step doubling from ``cfg.substeps`` up until two resolutions agree
    to this tolerance (``ehss_sym.adaptive``); the kernel then also outputs ``substeps``."""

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
        rho = self.ks_rho
        if rho is not None and (isinstance(rho, bool) or not isinstance(rho, (int, float)) or not math.isfinite(rho)
                                or rho <= 0):
            raise InputError(f"ks_rho must be a finite number > 0 or None, got {rho!r}")
        tol = self.substep_tol
        if tol is not None:
            if isinstance(tol, bool) or not isinstance(tol, (int, float)) or not math.isfinite(tol) or tol <= 0:
                raise InputError(f"substep_tol must be a finite number > 0 or None, got {tol!r}")
            if self.cfg.mode != "sampled":
                raise InputError("substep_tol (substeps chosen per sample) needs the sampled mode")

    @property
    def resolved_method(self) -> str:
        if self.sens_method != "auto":
            return self.sens_method
        return "plant_jacobian" if self.cfg.mode == "sampled" and len(self.sens) > JACOBIAN_ABOVE else "forward"

    @property
    def label(self) -> str:
        c = self.cfg
        s = "".join(str(k) for k in self.sens)
        m = {"forward": "f", "plant_jacobian": "j"}[self.resolved_method]
        return (f"ehss_{self.kind}_{c.controller}_{c.mode[0]}{c.substeps}_{c.n_samples}" + (f"_d{s}{m}" if s else "")
                + ("_p" if self.param_input else "") + ("_noks" if self.ks_rho is None and self.kind == "objective" else "")
                + ("" if self.substep_tol is None else "_a" + format(self.substep_tol, ".3g").replace("-", "m")
                   .replace(".", "p").replace("+", "")))

    def structure(self) -> "KernelSpec":
        """The key of a ``param_input`` kernel: the scenario with every entry of p at a fixed value
        (plant parameters, reduced_b0, disturbance), so members of one structure share the kernel.
        Structure = horizon, fs, reference, plant kind, initial state, controller, mode, substeps."""
        if not self.param_input:
            return self
        return _structure_of(self)


@lru_cache(maxsize=1024)
def _structure_of(spec: KernelSpec) -> KernelSpec:
    """``spec.structure()``, built once per spec: the tuner's local phase asks for it at every member
    evaluation (measured: 9.6 s of a 227 s robust ADRC run rebuilt the same scenarios; a hash is 1.5 us)."""
    return replace(spec, scenario=structural_scenario(spec.scenario))


def structural_scenario(sc: Scenario) -> Scenario:
    """``sc`` with the entries of p that a ``param_input`` kernel takes at run time set to defaults."""
    base = Scenario()
    try:
        return replace(sc, name="structure", params=base.params, reduced_b0=base.reduced_b0,
                       fb_amplitude=base.fb_amplitude, fb_frequency=base.fb_frequency)
    except InputError:  # |y0| beyond the default stroke: keep this plant's parameters (no sharing)
        return replace(sc, name="structure", reduced_b0=base.reduced_b0, fb_amplitude=base.fb_amplitude,
                       fb_frequency=base.fb_frequency)


def _extreme_update(ext, values):
    """Running (max, min) pairs: strict comparisons, so the first extreme sample wins."""
    out = []
    for k, v in enumerate(values):
        hi, lo = ext[2 * k], ext[2 * k + 1]
        out += [ca.if_else(v > hi, v, hi), ca.if_else(v < lo, v, lo)]
    return ca.vertcat(*out)


def _limits(spec: KernelSpec, p):
    """(stroke V0/A1, Ps, Pr): the scenario's floats, or expressions of the input p (``param_input``)."""
    if spec.param_input:
        q = unpack(p)
        return q["V0"] / q["A1"], q["Ps"], q["Pr"]
    par = spec.scenario.params
    return par.stroke, par.Ps, par.Pr


def ks_quantities(y, P1, P2, i, s, Ps, Pr):
    """The 8 normalised path quantities of the KS aggregates (``KS_NAMES``)."""
    span = Ps - Pr
    return [y / s, -y / s, (P1 - Pr) / span, -(P1 - Pr) / span, (P2 - Pr) / span, -(P2 - Pr) / span, i, -i]


def _ks_update(m, S, q, rho):
    """Streaming log-sum-exp: m+ = max(m, q) and S+ = sum_k exp(rho (q_k - m+)), one exp per update:
    E = exp(-rho |q - m|) is exp(rho (m - q)) when q > m (then S+ = S E + 1) and exp(rho (q - m))
    otherwise (S+ = S + E). The exponent is <= 0 (no overflow); with m = -inf, S = 0 at the start,
    E = 0 and no infinity enters a product. KS = m + log(S)/rho, smooth in the q_k across the branch.
    E below exp(-KS_CUTOFF) is taken as 0: S >= 1 and S <= N, so that changes S by < N e^-60 < 1e-22
    relative, far below rounding, and keeps subnormal numbers (measured: they made the ADRC x1
    gradient 3.7x slower) out of the sensitivities."""
    up = q > m
    a = ca.fmax(-rho * ca.fabs(q - m), -KS_CUTOFF)
    E = ca.if_else(a > -KS_CUTOFF, ca.exp(a), 0)
    return ca.if_else(up, q, m), ca.if_else(up, S * E + 1, S + E)


def _objective_acc_step(spec: KernelSpec, n_acc: int) -> ca.Function:
    """``objective_acc(acc, xn, i, yd_next, p) -> acc_next``: surrogate sum, extremes, KS states.

    acc = (sum sqrt(e^2 + eps^2), y max/min, P1 max/min, P2 max/min, m[8], S[8]); xn the plant
    state at t_{k+1}, i the current i_k held over [t_k, t_{k+1}), e = yd(t_{k+1}) - y(t_{k+1})."""
    acc, xn, i = ca.SX.sym("acc", n_acc), ca.SX.sym("xn", 4), ca.SX.sym("i")
    ydn, p = ca.SX.sym("yd_next"), ca.SX.sym("p", len(P_NAMES))
    e = ydn - xn[0]
    parts = [acc[0] + ca.sqrt(e**2 + EPS_M**2), _extreme_update(acc[1:7], [xn[0], xn[2], xn[3]])]
    if spec.ks_rho is not None:
        s, Ps, Pr = _limits(spec, p)
        q = ks_quantities(xn[0], xn[2], xn[3], i, s, Ps, Pr)
        ms, Ss = [], []
        for j in range(len(KS_NAMES)):
            mj, Sj = _ks_update(acc[7 + j], acc[7 + len(KS_NAMES) + j], q[j], spec.ks_rho)
            ms.append(mj)
            Ss.append(Sj)
        parts += [ca.vertcat(*ms), ca.vertcat(*Ss)]
    f = ca.Function("objective_acc", [acc, xn, i, ydn, p], [ca.vertcat(*parts)],
                    ["acc", "xn", "i", "yd_next", "p"], ["acc_next"])
    assert not f.has_free()
    return f


def _plant_jacobian_sensitivity(cfg: LoopConfig, p, Z, S, E, g, tk, ydn, nx: int, acc_step: ca.Function):
    """S_next of the objective step by the chain rule through the sample's two parts (R9):
    controller (c, y, yd, g) -> (c_next, i), then the RK4 plant step (x, i) -> x_next, then the
    accumulators (acc, x_next, i) -> acc_next.

    The wiring is that of ``closedloop.loop_sample`` (sampled mode); the tests check it against
    the ``forward`` method.
    """
    ctrl = controller_step(cfg.controller)
    plant = make_step(plant_ode(cfg.plant), "rk", cfg.Ts, cfg.substeps, name="plant_step")
    x, c, acc = Z[:4], Z[4:nx], Z[nx:]
    Sx, Sc, Sacc = S[:4, :], S[4:nx, :], S[nx:, :]
    yd, _ = reference(tk, p, cfg.reference)
    c_next, i = ctrl(c, x[0], yd, g, cfg.Ts)
    dctrl = ca.jtimes(ca.vertcat(c_next, i), ca.vertcat(c, x[0], g), ca.vertcat(Sc, Sx[0, :], E))
    Sc_next, Si = dctrl[:nx - 4, :], dctrl[nx - 4:, :]
    xs, us, ts, ps = ca.SX.sym("x", 4), ca.SX.sym("u"), ca.SX.sym("t"), ca.SX.sym("p", len(P_NAMES))
    # numeric p (no param_input) is folded in before differentiating, as it always was
    xn_s = plant(xs, us, ts, p if isinstance(p, ca.DM) else ps)
    jac = ca.Function("plant_step_jac", [xs, us, ts, ps], [xn_s, ca.jacobian(xn_s, ca.vertcat(xs, us))])
    xn, Jxu = jac(x, i, tk, p)
    Sx_next = ca.mtimes(Jxu, ca.vertcat(Sx, Si))
    an, xn_sym, i_s = ca.SX.sym("acc", acc.numel()), ca.SX.sym("xn", 4), ca.SX.sym("i")
    yd_s = ca.SX.sym("yd_next")
    acc_next = acc_step(an, xn_sym, i_s, yd_s, ps)
    Sa_s, Sxn_s, Si_s = (ca.SX.sym("Sa", an.numel(), S.size2()), ca.SX.sym("Sxn", 4, S.size2()),
                         ca.SX.sym("Si", 1, S.size2()))
    # surrogate and extremes (no i) apart from the KS states, as before the KS states existed
    d_acc = [ca.jtimes(acc_next[:7], ca.vertcat(an[:7], xn_sym), ca.vertcat(Sa_s[:7, :], Sxn_s))]
    if acc.numel() > 7:
        d_acc.append(ca.jtimes(acc_next[7:], ca.vertcat(an[7:], xn_sym, i_s), ca.vertcat(Sa_s[7:, :], Sxn_s, Si_s)))
    dacc = ca.Function("acc_sens", [an, xn_sym, i_s, yd_s, ps, Sa_s, Sxn_s, Si_s], [ca.vertcat(*d_acc)])
    Sacc_next = dacc(acc, xn, i, ydn, p, Sacc, Sx_next, Si)
    return ca.vertcat(Sx_next, Sc_next, Sacc_next)


def _initial_plant_state(spec: KernelSpec, p) -> list:
    """(y0, v0, P1_0, P2_0) with rule R7 applied to p (``param_input``) or the scenario (floats)."""
    sc = spec.scenario
    if not spec.param_input:
        return list(sc.initial_state())
    q = unpack(p)
    P2 = 0.5 * (q["Ps"] + q["Pr"]) if sc.P2_0 is None else float(sc.P2_0)
    P1 = P2 * q["A2"] / q["A1"] if sc.P1_0 is None else float(sc.P1_0)
    return [float(sc.y0), float(sc.v0), P1, P2]


def kernel_parameters(spec: KernelSpec):
    """(p_in, p): the input symbol (None without ``param_input``) and the p the kernel computes with
    (the scenario's numbers as a DM, or p_in with the reference entries replaced by the scenario's)."""
    sc = spec.scenario
    if not spec.param_input:
        return None, ca.DM(parameter_vector(sc))
    p_in = ca.SX.sym("p", len(P_NAMES))
    ref = [P_NAMES.index("yd_amp"), P_NAMES.index("yd_freq")]
    p = ca.vertcat(*[ca.SX(sc.yd_amplitude) if k == ref[0] else ca.SX(sc.yd_frequency) if k == ref[1]
                     else p_in[k] for k in range(len(P_NAMES))])
    return p_in, p


def initial_kernel_state(spec: KernelSpec, p) -> list:
    """The loop state X0 (``simulation.initial_loop_state``), with R7 applied to p when it is an input."""
    sc, cfg = spec.scenario, spec.cfg
    yd0 = sc.yd_amplitude * math.sin(0.0)
    return _initial_plant_state(spec, p) + initial_controller_state(cfg.controller, cfg.mode, float(sc.y0), yd0)


def _all_finite(values):
    """1 if every one of ``values`` (SX) is finite, else 0 (an SX expression)."""
    finite = ca.SX(1)
    for v in values:
        finite = ca.logic_and(finite, ca.fabs(v) < np.inf)
    return finite


def metrics_acc_step(spec: KernelSpec, nx: int) -> ca.Function:
    """``metrics_acc(acc, Xn, i, yd_next, p) -> acc_next`` of the ``metrics`` kernel (``METRIC_NAMES``).

    acc = (sum sqrt(e^2 + eps^2), sum |e| over valid samples, their number, alive, stop reason,
    extremes of y, P1, P2 over valid samples, max |i| while alive); Xn the loop state at t_{k+1}."""
    acc, Xn, i = ca.SX.sym("acc", METRICS_ACC), ca.SX.sym("Xn", nx), ca.SX.sym("i")
    ydn, p = ca.SX.sym("yd_next"), ca.SX.sym("p", len(P_NAMES))
    Jsum, abs_sum, n_valid, alive, reason, ext, iabs = acc[0], acc[1], acc[2], acc[3], acc[4], acc[5:11], acc[11]
    e = ydn - Xn[0]
    finite = _all_finite(Xn[k] for k in range(nx))
    s = _limits(spec, p)[0]
    stroke = s if getattr(spec.scenario, "has_chambers", True) else np.inf  # the reduced plant has none
    good = ca.logic_and(alive > 0, ca.logic_and(finite, ca.fabs(Xn[0]) < stroke))
    stopping = ca.logic_and(alive > 0, ca.logic_not(good))
    new_ext = _extreme_update(ext, [Xn[0], Xn[2], Xn[3]])
    # i_k acts over [t_k, t_k+1): it counts while the run is alive at t_k (simulate's current[:stop])
    out = ca.vertcat(Jsum + ca.sqrt(e**2 + EPS_M**2), abs_sum + ca.if_else(good, ca.fabs(e), 0),
                     n_valid + ca.if_else(good, 1, 0), ca.if_else(good, 1, 0),
                     ca.if_else(stopping, ca.if_else(finite, 1, 2), reason),
                     ca.if_else(good, new_ext, ext),
                     ca.if_else(ca.logic_and(alive > 0, ca.fabs(i) > iabs), ca.fabs(i), iabs))
    f = ca.Function("metrics_acc", [acc, Xn, i, ydn, p], [out], ["acc", "Xn", "i", "yd_next", "p"], ["acc_next"])
    assert not f.has_free()
    return f


def early_exit(spec: KernelSpec) -> bool:
    """Whether the compiled kernel of ``spec`` has the early exit of ``EARLY_EXIT``."""
    return EARLY_EXIT and spec.kind == "metrics" and getattr(spec.scenario, "has_chambers", True)


def metrics_tail_functions(spec: KernelSpec, offset: int) -> tuple[ca.Function, ca.Function]:
    """(``metrics_frozen(Z) -> 1/0``, ``metrics_tail(Z, yd_next) -> Z_next``) of a ``metrics`` kernel whose
    Z holds the loop state X then, from ``offset`` on, the accumulators (both Functions take a last input
    p with ``param_input``): the run has stopped (alive = 0) and its plant is finite with a chamber
    volume <= 0, as ``plant_rhs`` decides; the tail adds one sample to the accumulators with the state
    held (``EARLY_EXIT``)."""
    spec = spec.structure()
    nx = len(spec.cfg.state_names)
    p_in, p = kernel_parameters(spec)
    q = unpack(p)
    Z, ydn = ca.SX.sym("Z", offset + METRICS_ACC), ca.SX.sym("yd_next")
    V1, V2 = chamber_volumes(Z[0], q["V0"], q["A1"])
    finite = _all_finite(Z[k] for k in range(4))
    frozen = ca.logic_and(ca.logic_not(Z[offset + 3] > 0),
                          ca.logic_and(finite, ca.logic_not(ca.logic_and(V1 > 0, V2 > 0))))
    tail = ca.vertcat(Z[:offset], metrics_acc_step(spec, nx)(Z[offset:], Z[:nx], 0, ydn, p))
    pin, pname = ([p_in], ["p"]) if spec.param_input else ([], [])
    f_frozen = ca.Function("metrics_frozen", [Z] + pin, [frozen], ["Z"] + pname, ["frozen"], {"cse": True})
    f_tail = ca.Function("metrics_tail", [Z, ydn] + pin, [tail], ["Z", "yd_next"] + pname, ["Z_next"], {"cse": True})
    assert not f_frozen.has_free() and not f_tail.has_free()
    return f_frozen, f_tail


def metrics_acc0(X0: list) -> list:
    """Initial accumulators of the ``metrics`` kernel (extremes start at the t_0 values)."""
    return [0.0, 0.0, 0.0, 1.0, 0.0] + [X0[0], X0[0], X0[2], X0[2], X0[3], X0[3]] + [0.0]


def metrics_outputs(acc, n_samples: int):
    """The ``stats`` column (``METRIC_NAMES``) from the final metrics accumulators."""
    return ca.vertcat(1e3 * acc[0] / n_samples, acc[1], acc[2], acc[4], acc[5:12])


def objective_acc0(spec: KernelSpec) -> list:
    """Initial accumulators of the ``objective`` kernel: sum 0, extremes +-inf, KS m = -inf, S = 0."""
    ks = [] if spec.ks_rho is None else [-math.inf] * len(KS_NAMES) + [0.0] * len(KS_NAMES)
    return [0.0] + [-math.inf, math.inf] * 3 + ks


def objective_acc_size(spec: KernelSpec) -> int:
    """Accumulators of the ``objective`` kernel: surrogate sum, 6 extremes[, 8 KS maxima m, 8 KS sums S]."""
    return 7 + (0 if spec.ks_rho is None else 2 * len(KS_NAMES))
METRICS_ACC = 12
"""Accumulators of the ``metrics`` kernel (``metrics_acc_step``)."""


def objective_outputs(spec: KernelSpec, acc, Sacc, p) -> tuple[list, list]:
    """(outputs, names) of the ``objective`` kernel from the final accumulators (and their
    sensitivities Sacc, n_acc x n_sens, or None): J, c[, ks, qmax][, dJ, dc[, dks]]."""
    s, Ps, Pr = _limits(spec, p)
    span = Ps - Pr
    nks = len(KS_NAMES)
    J = 1e3 * acc[0] / spec.cfg.n_samples
    hi_lo = acc[1:7]
    c = ca.vertcat((hi_lo[0] - s) / s, (-hi_lo[1] - s) / s, (hi_lo[2] - Ps) / span,
                   (Pr - hi_lo[3]) / span, (hi_lo[4] - Ps) / span, (Pr - hi_lo[5]) / span)
    if spec.ks_rho is None:
        outs, names = [J, c], ["J", "c"]
        if Sacc is not None:
            outs += [ca.jtimes(J, acc, Sacc), ca.jtimes(c, acc, Sacc)]
            names += ["dJ", "dc"]
        return outs, names
    m, Ssum = acc[7:7 + nks], acc[7 + nks:]
    ks = m + ca.log(Ssum) / spec.ks_rho
    outs, names = [J, c, ks, m], ["J", "c", "ks", "qmax"]
    if Sacc is not None:
        outs += [ca.jtimes(J, acc, Sacc), ca.jtimes(c, acc, Sacc), ca.jtimes(ks, acc, Sacc)]
        names += ["dJ", "dc", "dks"]
    return outs, names


@lru_cache(maxsize=None)
def kernel_functions(spec: KernelSpec) -> tuple[ca.Function, ca.Function, object]:
    """(``fold_step``, ``fold_finish``, Z0) of ``spec`` as SX Functions (see module docstring).

    Without ``param_input`` Z0 is a numpy vector and the Functions take (Z, tk, yd_next, g) and
    (Z, g); with it, Z0 is the Function ``fold_init(p) -> Z0`` and both take p as a last input.
    """
    spec = spec.structure()
    sc, cfg = spec.scenario, spec.cfg
    sample = loop_sample(cfg).expand()
    nx, ng = sample.size1_in(0), sample.size1_in(2)
    p_in, p = kernel_parameters(spec)
    X0 = initial_kernel_state(spec, p)
    g, tk, ydn = ca.SX.sym("g", ng), ca.SX.sym("tk"), ca.SX.sym("yd_next")
    if spec.kind == "objective":
        acc_step = _objective_acc_step(spec, objective_acc_size(spec))
        Z = ca.SX.sym("Z", nx + objective_acc_size(spec))
        X = Z[:nx]
        Xn, i = sample(X, tk, g, p)
        Zn = ca.vertcat(Xn, acc_step(Z[nx:], Xn[:4], i, ydn, p))
        Z0 = X0 + objective_acc0(spec)
        ns = len(spec.sens)
        if ns:
            S = ca.SX.sym("S", Z.numel(), ns)
            E = ca.SX.zeros(ng, ns)
            for j, k in enumerate(spec.sens):
                E[k, j] = 1
            if spec.resolved_method == "plant_jacobian":
                Sn = _plant_jacobian_sensitivity(cfg, p, Z, S, E, g, tk, ydn, nx, acc_step)
            else:
                Sn = ca.jtimes(Zn, ca.vertcat(Z, g), ca.vertcat(S, E))
            Zin, Zout = ca.vertcat(Z, ca.vec(S)), ca.vertcat(Zn, ca.vec(Sn))
            Z0 = Z0 + [0.0] * (Z.numel() * ns)
        else:
            Zin, Zout = Z, Zn
        Zf = ca.SX.sym("Z", Zin.numel())
        Zb = Zf[:Z.numel()]
        Sacc = ca.reshape(Zf[Z.numel():], Z.numel(), ns)[nx:, :] if ns else None
        outs, names = objective_outputs(spec, Zb[nx:], Sacc, p)
    else:
        Z = ca.SX.sym("Z", nx + METRICS_ACC)
        Xn, i = sample(Z[:nx], tk, g, p)
        Zn = ca.vertcat(Xn, metrics_acc_step(spec, nx)(Z[nx:], Xn, i, ydn, p))
        Z0 = X0 + metrics_acc0(X0)
        Zin, Zout = Z, Zn
        Zf = ca.SX.sym("Z", Z.numel())
        outs = [metrics_outputs(Zf[nx:], cfg.n_samples)]
        names = ["stats"]
    pin = [p_in] if spec.param_input else []
    pname = ["p"] if spec.param_input else []
    step = ca.Function("fold_step", [Zin, tk, ydn, g] + pin, [Zout], ["Z", "tk", "yd_next", "g"] + pname,
                       ["Z_next"], {"cse": True})
    finish = ca.Function("fold_finish", [Zf, g] + pin, outs, ["Z", "g"] + pname, names, {"cse": True})
    assert not step.has_free() and not finish.has_free()
    if spec.param_input:
        init = ca.Function("fold_init", [p_in], [ca.vertcat(*[ca.SX(v) if isinstance(v, float) else v for v in Z0])],
                           ["p"], ["Z0"], {"cse": True})
        assert not init.has_free()
        return step, finish, init
    return step, finish, np.asarray(Z0, float)


def reference_samples(spec: KernelSpec) -> np.ndarray:
    """y_d(t_k) for k = 1..N [m], as ``tuning.objective`` computes it (numpy)."""
    from .reference import reference_values

    return reference_values(spec.scenario, sample_times(spec.cfg)[1:])[0]


def vm_kernel(spec: KernelSpec) -> ca.Function:
    """The kernel in CasADi's virtual machine: ``fold_step.mapaccum`` over N, then ``fold_finish``
    (an adaptive kernel: ``ehss_sym.adaptive.vm_kernel``)."""
    spec = spec.structure()
    if spec.substep_tol is not None:
        from . import adaptive

        return adaptive.vm_kernel(spec)
    step, finish, Z0 = kernel_functions(spec)
    cfg = spec.cfg
    g = ca.MX.sym("g", step.size1_in(3))
    tk = ca.DM(sample_times(cfg)[:-1]).T
    yd = ca.DM(reference_samples(spec)).T
    if spec.param_input:
        p = ca.MX.sym("p", len(P_NAMES))
        Zall = step.mapaccum("all_samples", cfg.n_samples)(Z0(p), tk, yd, g, p)
        outs = finish.call([Zall[:, -1], g, p])
        f = ca.Function(spec.label, [g, p], outs, ["g", "p"], finish.name_out())
    else:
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
    """C source of the compiled kernel: CasADi's code of fold_step/fold_finish (and fold_init with
    ``param_input``) plus the loop driver."""
    spec = spec.structure()
    step, finish, Z0 = kernel_functions(spec)
    name = spec.label
    cfg = spec.cfg
    cg = ca.CodeGenerator(name, {"with_header": False, "with_export": True})
    step_n, fin_n, init_n = f"{name}_step", f"{name}_finish", f"{name}_init"
    frz_n, tail_n = f"{name}_frozen", f"{name}_tail"
    parts = [(step, step_n), (finish, fin_n)] + ([(Z0, init_n)] if spec.param_input else [])
    exit_early = early_exit(spec)
    if exit_early:
        parts += list(zip(metrics_tail_functions(spec, len(cfg.state_names)), (frz_n, tail_n)))
    for f, fname in parts:
        cg.add(ca.Function(fname, f.sx_in(), f.call(f.sx_in()), f.name_in(), f.name_out(), {"cse": True}))
    nz, nout = step.size1_in(0), finish.n_out()
    nin = 2 if spec.param_input else 1
    yd = reference_samples(spec)
    lines = [cg.dump(), "", f"/* ---- loop driver of {name}: N = {cfg.n_samples} samples, Ts = {cfg.Ts!r} s ---- */",
             f"static const casadi_real {name}_YD[{len(yd)}] = {{{', '.join(repr(float(v)) for v in yd)}}};",
             f"static const casadi_int {name}_sp_g[] = {{{_c_sparsity(finish.sparsity_in(1))}}};"]
    if spec.param_input:
        lines.append(f"static const casadi_int {name}_sp_p[] = {{{_c_sparsity(finish.sparsity_in(2))}}};")
        init_c = f"""  a[0] = p; r[0] = za;
  if ({init_n}(a, r, iw, ws, 0)) return 1;"""
        sp_in = f"i == 0 ? {name}_sp_g : i == 1 ? {name}_sp_p : 0"
        name_in = 'i == 0 ? "g" : i == 1 ? "p" : 0'
        p_decl, p_arg, p_fin = "  const casadi_real* p = arg[1];\n", " a[4] = p;", " a[2] = p;"
        p_frz, p_tail = " a[1] = p;", " a[2] = p;"
    else:
        lines.append(f"static const casadi_real {name}_Z0[{nz}] = {{{', '.join(_c_double(v) for v in Z0)}}};")
        init_c = f"  for (k = 0; k < {nz}; ++k) za[k] = {name}_Z0[k];"
        sp_in, name_in = f"i == 0 ? {name}_sp_g : 0", 'i == 0 ? "g" : 0'
        p_decl, p_arg, p_fin, p_frz, p_tail = "", "", "", "", ""
    work3 = "".join(f"""  {fn}_work(&a3, &r3, &i3, &w3);
  if (a3 > a1) a1 = a3;
  if (r3 > r1) r1 = r3;
  if (i3 > i1) i1 = i3;
  if (w3 > w1) w1 = w3;
""" for _, fn in parts[2:])
    if exit_early:  # the run has stopped and its plant is frozen: only the surrogate's terms are left
        check = f"""
    a[0] = za;{p_frz} r[0] = fz;
    if ({frz_n}(a, r, iw, ws, 0)) return 1;
    if (*fz != 0) break;"""
        tail = f"""
  for (++k; k < {cfg.n_samples}; ++k) {{
    a[0] = za; a[1] = {name}_YD + k;{p_tail} r[0] = zb;
    if ({tail_n}(a, r, iw, ws, 0)) return 1;
    tmp = za; za = zb; zb = tmp;
  }}"""
    else:
        check = tail = ""
    for k in range(nout):
        lines.append(f"static const casadi_int {name}_sp_out{k}[] = {{{_c_sparsity(finish.sparsity_out(k))}}};")
    out_sp = ", ".join(f"{name}_sp_out{k}" for k in range(nout))
    out_names = ", ".join(f'"{n}"' for n in finish.name_out())
    lines.append(f"""
static const casadi_int* {name}_sp_outs[{nout}] = {{{out_sp}}};
static const char* {name}_names_out[{nout}] = {{{out_names}}};
CASADI_SYMBOL_EXPORT casadi_int {name}_n_in(void) {{ return {nin}; }}
CASADI_SYMBOL_EXPORT casadi_int {name}_n_out(void) {{ return {nout}; }}
CASADI_SYMBOL_EXPORT const char* {name}_name_in(casadi_int i) {{ return {name_in}; }}
CASADI_SYMBOL_EXPORT const char* {name}_name_out(casadi_int i) {{ return i >= 0 && i < {nout} ? {name}_names_out[i] : 0; }}
CASADI_SYMBOL_EXPORT const casadi_int* {name}_sparsity_in(casadi_int i) {{ return {sp_in}; }}
CASADI_SYMBOL_EXPORT const casadi_int* {name}_sparsity_out(casadi_int i) {{ return i >= 0 && i < {nout} ? {name}_sp_outs[i] : 0; }}
CASADI_SYMBOL_EXPORT int {name}_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w) {{
  casadi_int a1, r1, i1, w1, a2, r2, i2, w2, a3, r3, i3, w3;
  (void)a3; (void)r3; (void)i3; (void)w3;
  {step_n}_work(&a1, &r1, &i1, &w1);
  {fin_n}_work(&a2, &r2, &i2, &w2);
{work3}  if (sz_arg) *sz_arg = {nin} + (a1 > a2 ? a1 : a2);
  if (sz_res) *sz_res = {nout} + (r1 > r2 ? r1 : r2);
  if (sz_iw) *sz_iw = i1 > i2 ? i1 : i2;
  if (sz_w) *sz_w = {2 * nz + 2} + (w1 > w2 ? w1 : w2);
  return 0;
}}
CASADI_SYMBOL_EXPORT int {name}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem) {{
  const casadi_real* g = arg[0];
{p_decl}  const casadi_real** a = arg + {nin};
  casadi_real** r = res + {nout};
  casadi_real *za = w, *zb = w + {nz}, *tk = w + {2 * nz}, *fz = w + {2 * nz + 1}, *ws = w + {2 * nz + 2}, *tmp;
  casadi_int k;
  (void)fz;
{init_c}
  for (k = 0; k < {cfg.n_samples}; ++k) {{
    *tk = (casadi_real)k * {cfg.Ts!r};
    a[0] = za; a[1] = tk; a[2] = {name}_YD + k; a[3] = g;{p_arg} r[0] = zb;
    if ({step_n}(a, r, iw, ws, 0)) return 1;
    tmp = za; za = zb; zb = tmp;{check}
  }}{tail}
  a[0] = za; a[1] = g;{p_fin}
  for (k = 0; k < {nout}; ++k) r[k] = res[k];
  return {fin_n}(a, r, iw, ws, 0);
}}
""")
    if spec.kind == "objective":
        lines.append(_path_driver(spec, name, nz, nin, nout, init_c, p_decl, p_arg, p_fin, sp_in, name_in))
    return "\n".join(lines)


PATH_STATES: tuple[int, ...] = (0, 2, 3)
"""Indices of y, P1 and P2 in the loop state X: the rows of ``path_kernel``'s output."""


def path_rows(spec: KernelSpec) -> list[int]:
    """Rows of Z that ``path_kernel`` returns: ``PATH_STATES`` of X, then of each sensitivity column."""
    step, _, _ = kernel_functions(spec.structure())
    nz = step.size1_in(0) // (1 + len(spec.sens))
    return [r + nz * j for j in range(1 + len(spec.sens)) for r in PATH_STATES]


def _path_driver(spec: KernelSpec, name: str, nz: int, nin: int, nout: int, init_c: str, p_decl: str,
                 p_arg: str, p_fin: str, sp_in: str, name_in: str) -> str:
    """C of ``{name}_path``: the same fold over the N samples, writing ``path_rows`` of Z after each one
    (no early exit: the trajectory of ``fold_step.mapaccum``, the virtual machine's ``path_kernel``), then
    the kernel's own outputs from the last Z (``{name}_finish``, as the main entry)."""
    rows = path_rows(spec)
    N = spec.cfg.n_samples
    return f"""
/* ---- path trajectory of {name}: rows {len(rows)} of Z after each of the {N} samples, then its outputs ---- */
static const casadi_int {name}_path_rows[{len(rows)}] = {{{', '.join(str(r) for r in rows)}}};
static const casadi_int {name}_sp_path[3] = {{{len(rows)}, {N}, 1}};
CASADI_SYMBOL_EXPORT casadi_int {name}_path_n_in(void) {{ return {nin}; }}
CASADI_SYMBOL_EXPORT casadi_int {name}_path_n_out(void) {{ return {1 + nout}; }}
CASADI_SYMBOL_EXPORT const char* {name}_path_name_in(casadi_int i) {{ return {name_in}; }}
CASADI_SYMBOL_EXPORT const char* {name}_path_name_out(casadi_int i) {{ return i == 0 ? "Z" : {name}_name_out(i - 1); }}
CASADI_SYMBOL_EXPORT const casadi_int* {name}_path_sparsity_in(casadi_int i) {{ return {sp_in}; }}
CASADI_SYMBOL_EXPORT const casadi_int* {name}_path_sparsity_out(casadi_int i) {{ return i == 0 ? {name}_sp_path : {name}_sparsity_out(i - 1); }}
CASADI_SYMBOL_EXPORT int {name}_path_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w) {{
  int ret = {name}_work(sz_arg, sz_res, sz_iw, sz_w);
  if (sz_res) *sz_res += 1;
  return ret;
}}
CASADI_SYMBOL_EXPORT int {name}_path(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem) {{
  const casadi_real* g = arg[0];
{p_decl}  const casadi_real** a = arg + {nin};
  casadi_real** r = res + {1 + nout};
  casadi_real *za = w, *zb = w + {nz}, *tk = w + {2 * nz}, *ws = w + {2 * nz + 2}, *tmp, *out = res[0];
  casadi_int k, j;
{init_c}
  for (k = 0; k < {N}; ++k) {{
    *tk = (casadi_real)k * {spec.cfg.Ts!r};
    a[0] = za; a[1] = tk; a[2] = {name}_YD + k; a[3] = g;{p_arg} r[0] = zb;
    if ({name}_step(a, r, iw, ws, 0)) return 1;
    tmp = za; za = zb; zb = tmp;
    if (out) for (j = 0; j < {len(rows)}; ++j) out[k * {len(rows)} + j] = za[{name}_path_rows[j]];
  }}
  a[0] = za; a[1] = g;{p_fin}
  for (k = 0; k < {nout}; ++k) r[k] = res[1 + k];
  return {name}_finish(a, r, iw, ws, 0);
}}
"""


def path_kernel(spec: KernelSpec, compiled: bool = True) -> ca.Function:
    """``(g[, p]) -> Z[path_rows, 1..N]`` and the kernel's own outputs (J, ks, ... as ``kernel``): y, P1, P2
    and their sensitivities after every sample, from the objective kernel's own fold
    (``DesignProblem.path_point``), so one run gives both. Compiled: the ``{label}_path`` entry of the
    kernel's shared object (no compile of its own); else ``fold_step.mapaccum`` in the virtual machine, the
    same numbers (measured bit for bit on RK4 x16: 0.04 s against 0.53 s for an ADRC run with 8 gains)."""
    return _path_kernel(spec.structure(), compiled)


@lru_cache(maxsize=16)
def _path_kernel(spec: KernelSpec, compiled: bool) -> ca.Function:
    if spec.kind != "objective" or spec.substep_tol is not None:
        raise ValueError(f"path_kernel needs a fixed-step objective kernel, not {spec.label}")
    if compiled:
        kernel(spec, True)  # built, verified and loaded once (a damaged cached one is rebuilt there)
        path = LOADED.get(spec.label)  # absent when the kernel itself fell back to the VM (said there)
        if path is not None:
            try:
                return ca.external(f"{spec.label}_path", str(path))
            except RuntimeError as exc:
                STATS.fallbacks += 1
                _say_once(f"path-{spec.label}", f"loading the path trajectory of {spec.label} failed "
                                                f"({str(exc)[:200]}); using CasADi's virtual machine")
    step, finish, init = kernel_functions(spec)
    ins = [ca.MX.sym("g", step.size1_in(3))] + ([ca.MX.sym("p", step.size1_in(4))] if spec.param_input else [])
    Z0 = init(ins[1]) if spec.param_input else ca.DM(init)
    tk = ca.DM(sample_times(spec.cfg)[:-1]).T
    Z = step.mapaccum("path", spec.cfg.n_samples)(Z0, tk, ca.DM(reference_samples(spec)).T, *ins)
    outs = finish(Z[:, -1], *ins)
    return ca.Function(f"{spec.label}_path", ins, [Z[path_rows(spec), :]] + list(outs), ["g", "p"][:len(ins)],
                       ["Z"] + finish.name_out())


def kernel(spec: KernelSpec, compiled: bool = True) -> ca.Function:
    """The kernel of ``spec`` as a Function of the gains ``g`` (and ``p`` with ``param_input``):
    compiled and cached, else the VM. Every member of one structure shares one kernel."""
    return _kernel(spec.structure(), compiled)


def clear_kernel_cache() -> None:
    """Forget the kernels loaded by this process (the disk cache stays)."""
    _kernel.cache_clear()
    LOADED.clear()


@lru_cache(maxsize=None)
def _kernel(spec: KernelSpec, compiled: bool) -> ca.Function:
    if compiled:
        compiler = find_compiler()
        if compiler is None:
            STATS.fallbacks += 1
            _say_once("no-compiler", "no C compiler found ($CC, gcc, cc): using CasADi's virtual machine "
                                     "(correct, about 10x slower)")
        else:
            if spec.substep_tol is None:
                source = kernel_source(spec)
            else:
                from . import adaptive

                source = adaptive.kernel_source(spec)
            try:
                return load_kernel(spec.label, source, compiler)
            except (RuntimeError, OSError) as exc:
                STATS.fallbacks += 1
                _say_once(f"failed-{spec.label}", f"compiling {spec.label} failed ({str(exc)[:200]}); "
                                                  "using CasADi's virtual machine")
    return vm_kernel(spec)


kernel.cache_clear = clear_kernel_cache  # the name callers used when ``kernel`` itself was lru_cached
