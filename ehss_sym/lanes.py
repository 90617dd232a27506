"""SIMD lanes: a fast-path kernel over ``LANES`` runs at once.

Why: a batch runs the same straight-line code for every gain set (and a robust local phase for
every member plant), and one RK4 right-hand side is about a hundred scalar operations with no
branches (CasADi writes ``if_else`` as a select). Four runs side by side in the 4 x 64-bit lanes of
an AVX2 register do four of them per instruction.

What is laned: the ``metrics`` kernels, fixed-step and adaptive (``batch.evaluate_batch``: the
batch API, the tuner's global phase, Monte Carlo robustness), and the fixed-step ``objective``
kernels with or without sensitivities (``tuning.problem``: the members of a robust local phase).

How: CasADi's C for each SX Function of the kernel (``fold_step``, ``fold_finish``, ``fold_init``
and the two Functions of ``fastpath.EARLY_EXIT``) is rewritten statement by statement into GCC
vector code (``vector_size``, also understood by clang): ``aN=(aI*aJ)`` becomes the same
expression on vectors, a comparison becomes a lane mask turned into 1.0/0.0, ``c?x:y`` a bitwise
select, ``fabs`` a sign-bit clear, ``fmax`` a select (the C library's ``fmax`` on a tie or a NaN),
``sqrt`` a vector square root; ``sin``, ``exp``, ``log`` ... call the scalar libm once per
distinct argument (bit pattern) among the lanes: once in all for the disturbance of plants that
differ in its amplitude only, or for adaptive lanes on the same substep grid; ``sin`` also remembers
the arguments it has seen (``memo_sin``, by bit pattern), because an adaptive sample's passes and
lanes on neighbouring levels meet the same times again (measured on the accurate batch: 5-7 % of
the time, same bits). Values that do not
depend on the lane (the sample time, the reference, the constants and what is computed from them
alone) stay scalar, so ``sin(2 pi f t_k)`` of a fixed-step kernel is called once per sample and
not once per lane. Every lane performs the IEEE operations of the scalar
kernel in the same order (``-ffp-contract=off``: no fused multiply-add), so a lane's result is the
scalar kernel's, bit for bit (tested on runs that finish, stop and diverge).

An adaptive lane keeps its own substep count: a pass steps to the largest count of the lanes it
serves and holds each lane once its own count is reached (``adaptive_kernel_source``).

The early exit of the scalar kernel (``fastpath.EARLY_EXIT``) needs every lane of a block frozen:
until then a stopped lane keeps stepping its frozen plant, which gives the same numbers (the
metrics kernel's test of the exit shows it).

A statement the rewriter does not know raises ``LaneError``; ``lane_kernel`` then returns None and
the batch path uses the scalar kernel (said once).
"""
from __future__ import annotations

import os
import re
import sys
from functools import lru_cache
from pathlib import Path

import casadi as ca
import numpy as np

LANES = 4
"""Runs per vector: 4 doubles fill an AVX2 register. Measured (PD, RK4 x8, metrics, one core):
2 lanes without AVX2 1.45x the scalar kernel, 4 lanes with AVX2 2.2x, 8 lanes with AVX-512 2.1x,
8 lanes with AVX2 0.6x (register spills)."""


class LaneError(ValueError):
    """CasADi's C has a statement the lane rewriter does not translate."""


_V = r"a\d+"
_NUM = r"-?(?:\d+\.?\d*(?:e[-+]?\d+)?|casadi_inf)"
_FUN1 = {"sqrt": "v_sqrt", "sin": "v_sin", "cos": "v_cos", "exp": "v_exp", "log": "v_log", "tanh": "v_tanh",
         "casadi_fabs": "v_fabs", "casadi_sq": "v_sq", "casadi_sign": "v_sign"}
_FUN2 = {"casadi_fmax": "v_fmax", "casadi_fmin": "v_fmin"}
_SCALAR_FUN = {"casadi_fabs": "fabs", "casadi_sq": "v_sq1", "casadi_sign": "v_sign1", "casadi_fmax": "lib_fmax", "casadi_fmin": "lib_fmin"}

PRELUDE = r"""
#include <math.h>
#include <string.h>
typedef double vd __attribute__((vector_size(8 * LANES)));
typedef long long vl __attribute__((vector_size(8 * LANES)));
static inline vd LD(const double* p) { vd v; memcpy(&v, p, sizeof v); return v; }
static inline void ST(double* p, vd v) { memcpy(p, &v, sizeof v); }
static inline vd BC(double c) { vd v; int l; for (l = 0; l < LANES; ++l) v[l] = c; return v; }
#define ONEBITS ((vl){} + 0x3FF0000000000000LL)
#define VB(m) ((vd)((m) & ONEBITS))
static inline vd VSEL(vd c, vd x, vd y) { vl m = (c != 0); return (vd)(((vl)x & m) | ((vl)y & ~m)); }
static inline vd v_fabs(vd a) { return (vd)((vl)a & ((vl){} + 0x7FFFFFFFFFFFFFFFLL)); }
static inline vd v_sq(vd a) { return a * a; }
static inline double v_sq1(double a) { return a * a; }
static inline double v_sign1(double x) { return x < 0 ? -1 : x > 0 ? 1 : x; } /* CasADi's casadi_sign */
static inline vd v_sign(vd a) {
  vl neg = (a < 0), pos = (a > 0);
  return (vd)(((vl)BC(-1.) & neg) | ((vl)BC(1.) & pos) | ((vl)a & ~(neg | pos))); }
static double (*volatile lib_fmax)(double, double) = fmax; /* the library's, never GCC's inline one */
static double (*volatile lib_fmin)(double, double) = fmin;
static inline int all_lanes(vl m) { int l; for (l = 0; l < LANES; ++l) if (!m[l]) return 0; return 1; }
static inline vd v_fmax(vd a, vd b) {
  vd r; int l; vl gt = (a > b);
  if (all_lanes(gt | (a < b))) return (vd)(((vl)a & gt) | ((vl)b & ~gt));
  for (l = 0; l < LANES; ++l) r[l] = lib_fmax(a[l], b[l]);
  return r; }
static inline vd v_fmin(vd a, vd b) {
  vd r; int l; vl lt = (a < b);
  if (all_lanes(lt | (a > b))) return (vd)(((vl)a & lt) | ((vl)b & ~lt));
  for (l = 0; l < LANES; ++l) r[l] = lib_fmin(a[l], b[l]);
  return r; }
static inline vd v_sqrt(vd a) { vd r; int l; for (l = 0; l < LANES; ++l) r[l] = sqrt(a[l]); return r; }
#define LANE1(NAME, F) static inline vd NAME(vd a) { vd r; vl b = (vl)a; int l, m; \
  for (l = 0; l < LANES; ++l) { \
    for (m = 0; m < l && b[m] != b[l]; ++m) {} \
    r[l] = m < l ? r[m] : F(a[l]); } \
  return r; }
/* sin remembered by argument bit pattern (a pure function: the same bits in, the same bits out). The
   disturbance of adaptive lanes is evaluated at times that recur across a sample's passes (a fine pass
   halves the coarse step) and across lanes on neighbouring levels; per thread, so concurrent calls
   never share it. A zero entry is sin(+0) = +0, so the zeroed table needs no initialisation. */
#define MEMO_BITS 8
static __thread long long memo_key[1 << MEMO_BITS];
static __thread double memo_val[1 << MEMO_BITS];
static inline double memo_sin(double x) {
  long long b; unsigned long long h; double r;
  memcpy(&b, &x, sizeof b);
  h = ((unsigned long long)b * 0x9E3779B97F4A7C15ULL) >> (64 - MEMO_BITS);
  if (memo_key[h] == b) return memo_val[h];
  r = sin(x); memo_key[h] = b; memo_val[h] = r;
  return r; }
LANE1(v_sin, memo_sin)
LANE1(v_cos, cos)
LANE1(v_exp, exp)
LANE1(v_log, log)
LANE1(v_tanh, tanh)
"""
"""Vector helpers. ``v_fmax``/``v_fmin`` select when every lane's pair is ordered and distinct (then
any C library's ``fmax`` must give the larger); on a tie or a NaN they call the library's ``fmax``
per lane through a pointer, because the answer differs there: glibc 2.36's x86-64 ``fmax`` gives
fmax(-0, +0) = +0, GCC's inline expansion of the builtin -0 (both are allowed)."""


def _function_body(f: ca.Function) -> list[str]:
    """The statements of CasADi's C for the SX Function ``f`` (its ``casadi_f0`` body)."""
    cg = ca.CodeGenerator("lane_" + f.name(), {"with_header": False})
    cg.add(f)
    src = cg.dump()
    m = re.search(r"static int casadi_f0\(const casadi_real\*\* arg, casadi_real\*\* res, casadi_int\* iw, "
                  r"casadi_real\* w, int mem\) \{\n(.*?)\n\}\n", src, re.S)
    if m is None:
        raise LaneError(f"no casadi_f0 body in CasADi's C for {f.name()}")
    if re.search(r"\bcasadi_f[1-9]\b", src):
        raise LaneError(f"{f.name()} calls other generated functions")
    return [s.strip() for s in m[1].splitlines() if s.strip()]


def _literal(text: str) -> str:
    """A constant of CasADi's C in the lane C (``casadi_inf`` is CasADi's macro for INFINITY)."""
    return text.replace("casadi_inf", "INFINITY")


def translate(statements: list[str], uniform_args: tuple[int, ...] = ()) -> list[str]:
    """Lane C of CasADi's SX statements (module docstring). Inputs ``arg[i]`` hold nnz x LANES values,
    element j of lane l at ``arg[i][j * LANES + l]``, except the ``uniform_args``, which hold one
    value per element; outputs likewise. A temporary aN lives as the vector ``aN`` or, while its
    value does not depend on the lane, as the scalar ``sN``."""
    out: list[str] = []
    uniform: set[str] = set()

    def ref(v: str, vector: bool) -> str:  # operand v in a vector or scalar expression
        if v in uniform:
            s = "s" + v[1:]
            return f"BC({s})" if vector else s
        if not vector:
            raise AssertionError(v)
        return v

    def assign(dst: str, operands: list[str], vec_expr, sca_expr) -> None:
        vs = [o for o in operands if re.fullmatch(_V, o)]
        if all(o in uniform for o in vs):
            out.append(f"  s{dst[1:]}={sca_expr([ref(o, False) if o in vs else _literal(o) for o in operands])};")
            uniform.add(dst)
        else:
            out.append(f"  {dst}={vec_expr([ref(o, True) if o in vs else _literal(o) for o in operands])};")
            uniform.discard(dst)

    for s in statements:
        if s.startswith("casadi_real "):
            names = s[len("casadi_real "):].rstrip(";")
            out.append(f"  vd {names};")
            out.append("  double " + ", ".join("s" + n.strip()[1:] for n in names.split(",")) + ";")
            continue
        if s == "return 0;":
            continue
        m = re.fullmatch(rf"({_V})=arg\[(\d+)\]\? arg\[\2\]\[(\d+)\] : 0;", s)
        if m:
            i, j = int(m[2]), int(m[3])
            if i in uniform_args:
                out.append(f"  s{m[1][1:]}=arg[{i}][{j}];")
                uniform.add(m[1])
            else:
                out.append(f"  {m[1]}=LD(arg[{i}]+{j}*LANES);")
                uniform.discard(m[1])
            continue
        m = re.fullmatch(rf"if \(res\[(\d+)\]!=0\) res\[\1\]\[(\d+)\]=({_V});", s)
        if m:
            out.append(f"  if (res[{m[1]}]) ST(res[{m[1]}]+{m[2]}*LANES,{ref(m[3], True)});")
            continue
        m = re.fullmatch(rf"({_V})=({_NUM});", s)
        if m:
            out.append(f"  s{m[1][1:]}={_literal(m[2])};")
            uniform.add(m[1])
            continue
        m = re.fullmatch(rf"({_V})=\(({_V}|{_NUM})([-+*/])({_V})\);", s)
        if m:
            op = m[3]
            assign(m[1], [m[2], m[4]], lambda o: f"({o[0]}{op}{o[1]})", lambda o: f"({o[0]}{op}{o[1]})")
            continue
        m = re.fullmatch(rf"({_V})=\(({_V})(<|<=|==|!=)({_V})\);", s)
        if m:
            op = m[3]
            assign(m[1], [m[2], m[4]], lambda o: f"VB({o[0]}{op}{o[1]})", lambda o: f"({o[0]}{op}{o[1]})")
            continue
        m = re.fullmatch(rf"({_V})=\(({_V})(&&|\|\|)({_V})\);", s)
        if m:
            op = m[3]
            vop = "&" if op == "&&" else "|"
            assign(m[1], [m[2], m[4]], lambda o: f"VB(({o[0]}!=0){vop}({o[1]}!=0))", lambda o: f"({o[0]}{op}{o[1]})")
            continue
        m = re.fullmatch(rf"({_V})=\(([!-])({_V})\);", s)
        if m:
            op = m[2]
            assign(m[1], [m[3]], (lambda o: f"VB({o[0]}==0)") if op == "!" else (lambda o: f"(-{o[0]})"),
                   lambda o: f"({op}{o[0]})")
            continue
        m = re.fullmatch(rf"({_V})=\(({_V})\?({_V}):(0|{_V})\);", s)
        if m:
            ops = [m[2], m[3]] + ([] if m[4] == "0" else [m[4]])
            assign(m[1], ops, lambda o: f"VSEL({o[0]},{o[1]},{o[2] if len(o) > 2 else 'BC(0.)'})",
                   lambda o: f"({o[0]}?{o[1]}:{o[2] if len(o) > 2 else '0'})")
            continue
        m = re.fullmatch(rf"({_V})=([a-z_]+)\(({_V})\);", s)
        if m and m[2] in _FUN1:
            fn = m[2]
            assign(m[1], [m[3]], lambda o: f"{_FUN1[fn]}({o[0]})", lambda o: f"{_SCALAR_FUN.get(fn, fn)}({o[0]})")
            continue
        m = re.fullmatch(rf"({_V})=([a-z_]+)\(({_V}),({_V})\);", s)
        if m and m[2] in _FUN2:
            fn = m[2]
            assign(m[1], [m[3], m[4]], lambda o: f"{_FUN2[fn]}({o[0]},{o[1]})",
                   lambda o: f"{_SCALAR_FUN[fn]}({o[0]},{o[1]})")
            continue
        raise LaneError(f"cannot rewrite CasADi's statement {s!r} for lanes")
    return out


def lane_function(f: ca.Function, cname: str, uniform_args: tuple[int, ...] = ()) -> str:
    """``static void cname(const double* const* arg, double* const* res)``: ``f`` over LANES runs."""
    body = translate(_function_body(f), uniform_args)
    return "\n".join([f"static void {cname}(const double* const* arg, double* const* res) {{", *body, "}"])


@lru_cache(maxsize=1)
def has_avx2() -> bool:
    """Whether this x86-64 Linux CPU has AVX2 (then the lane code is compiled for it; read once)."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="ascii", errors="replace")
    except OSError:
        return False
    return sys.platform.startswith("linux") and re.search(r"^flags\s*:.*\bavx2\b", text, re.M) is not None


def applies(spec) -> bool:
    """Lanes serve the ``metrics`` kernels (the batch path), fixed-step or adaptive, and the fixed-step
    ``objective`` kernels (the members of a robust local phase)."""
    return spec.kind == "metrics" or spec.substep_tol is None


def _header(avx2: bool | None) -> list[str]:
    """The lane C's preamble: LANES, the AVX2 target where the CPU has it (``avx2`` None: ask it), the
    vector helpers and the export macro."""
    use = has_avx2() if avx2 is None else avx2
    head = ["#include <math.h>", f"#define LANES {LANES}"]
    if use:
        head.append('#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__)\n'
                    '#pragma GCC target("avx2")\n#endif')
    head += [PRELUDE, '#if defined(_WIN32)\n#define EXPORT __declspec(dllexport)\n#else\n'
                      '#define EXPORT __attribute__((visibility("default")))\n#endif']
    return head


def _external(name: str, ins: list[tuple[str, int]], outs: list[tuple[str, int]], wsize: int, body: str,
              nres: int = 2) -> str:
    """CasADi's external-Function interface for ``name``: dense inputs and outputs of n x LANES (column l
    = run l) around ``body``, which sees them transposed: ``X[k]`` (element j of lane l at
    ``X[k][j * LANES + l]``) for input k, ``Y[k]`` for output k, then ``w`` (wsize doubles) and
    ``a``/``r`` (5 argument and ``nres`` result pointers) for its own calls."""
    def sparsity(n: int) -> str:
        cols = ", ".join(str(n * c) for c in range(LANES + 1))
        rows = ", ".join(str(r) for _ in range(LANES) for r in range(n))
        return f"{{{n}, {LANES}, {cols}, {rows}}}"

    nin, nout = len(ins), len(outs)
    tot_in, tot_out = sum(n for _, n in ins), sum(n for _, n in outs)
    lines = [f"static const long long {name}_sp_i{k}[] = {sparsity(n)};" for k, (_, n) in enumerate(ins)]
    lines += [f"static const long long {name}_sp_o{k}[] = {sparsity(n)};" for k, (_, n) in enumerate(outs)]
    load = "\n".join(f"  X[{k}] = w + {sum(n for _, n in ins[:k])} * LANES; for (j = 0; j < {n}; ++j) for (l = 0; l < LANES; ++l) "
                     f"X[{k}][j * LANES + l] = arg[{k}] ? arg[{k}][l * {n} + j] : 0;" for k, (_, n) in enumerate(ins))
    point = "\n".join(f"  Y[{k}] = w + {tot_in + sum(n for _, n in outs[:k])} * LANES;" for k in range(nout))
    store = "\n".join(f"  if (res[{k}]) for (j = 0; j < {n}; ++j) for (l = 0; l < LANES; ++l) "
                      f"res[{k}][l * {n} + j] = Y[{k}][j * LANES + l];" for k, (_, n) in enumerate(outs))
    lines.append(f"""
static const char* {name}_ni[{nin}] = {{{", ".join(f'"{n}"' for n, _ in ins)}}};
static const char* {name}_no[{nout}] = {{{", ".join(f'"{n}"' for n, _ in outs)}}};
static const long long* {name}_spi[{nin}] = {{{", ".join(f"{name}_sp_i{k}" for k in range(nin))}}};
static const long long* {name}_spo[{nout}] = {{{", ".join(f"{name}_sp_o{k}" for k in range(nout))}}};
EXPORT long long {name}_n_in(void) {{ return {nin}; }}
EXPORT long long {name}_n_out(void) {{ return {nout}; }}
EXPORT const char* {name}_name_in(long long i) {{ return i >= 0 && i < {nin} ? {name}_ni[i] : 0; }}
EXPORT const char* {name}_name_out(long long i) {{ return i >= 0 && i < {nout} ? {name}_no[i] : 0; }}
EXPORT const long long* {name}_sparsity_in(long long i) {{ return i >= 0 && i < {nin} ? {name}_spi[i] : 0; }}
EXPORT const long long* {name}_sparsity_out(long long i) {{ return i >= 0 && i < {nout} ? {name}_spo[i] : 0; }}
EXPORT int {name}_work(long long* sz_arg, long long* sz_res, long long* sz_iw, long long* sz_w) {{
  if (sz_arg) *sz_arg = {nin} + 5;
  if (sz_res) *sz_res = {nout} + {nres};
  if (sz_iw) *sz_iw = 0;
  if (sz_w) *sz_w = {tot_in + tot_out} * LANES + {wsize};
  return 0;
}}
EXPORT int {name}(const double** arg, double** res, long long* iw, double* w0, int mem) {{
  const double** a = arg + {nin};
  double** r = res + {nout};
  double *X[{nin}], *Y[{nout}], *w = w0;
  int j, l;
  (void)iw; (void)mem; (void)a; (void)r;
{load}
{point}
  w = w0 + {tot_in + tot_out} * LANES;
  {{
{body}
  }}
{store}
  return 0;
}}""")
    return "\n".join(lines)


def function_source(f: ca.Function, name: str, avx2: bool | None = None) -> str:
    """C source of the SX Function ``f`` (dense inputs and outputs) over LANES runs, as a CasADi external
    ``name``: input k of n_k x LANES, column l = run l (for checking the rewriter against CasADi's C)."""
    if f.n_in() > 5 or f.n_out() > 2:
        raise LaneError("function_source takes at most 5 inputs and 2 outputs")
    ins = [(f.name_in(k), f.nnz_in(k)) for k in range(f.n_in())]
    outs = [(f.name_out(k), f.nnz_out(k)) for k in range(f.n_out())]
    calls = "\n".join([f"    a[{k}] = X[{k}];" for k in range(len(ins))] + [f"    r[{k}] = Y[{k}];" for k in range(len(outs))])
    body = calls + "\n    l_f(a, r);"
    return "\n".join([f"/* {name}: {f.name()} over {LANES} lanes (ehss_sym.lanes) */", *_header(avx2),
                      lane_function(f, "l_f"), _external(name, ins, outs, 0, body)])


def _early_exit_c(name: str, ps: str, n_samples: int, per_sample: str = "") -> tuple[str, str]:
    """(check after a sample, tail loop) of ``fastpath.EARLY_EXIT`` in a lane driver: once every lane
    is frozen, the remaining samples only update the accumulators (``l_frozen``, ``l_tail``)."""
    check = f"""
      a[0] = za; a[1] = {ps}; r[0] = fz; l_frozen(a, r);
      for (l = 0; l < LANES && fz[l] != 0; ++l) {{}}
      if (l == LANES) break;"""
    tail = f"""
    for (++k; k < {n_samples}; ++k) {{
      a[0] = za; a[1] = {name}_YD + k; a[2] = {ps}; r[0] = zb; l_tail(a, r);
      tmp = za; za = zb; zb = tmp;{per_sample}
    }}"""
    return check, tail


def kernel_source(spec, avx2: bool | None = None) -> str:
    """C source of the lane kernel of ``spec``: a CasADi external Function with the inputs and outputs of
    ``fastpath.kernel(spec)``, each n x LANES (column l = run l), computing for each column what that
    kernel computes (its loop driver, lane-wise): ``g [, p] -> stats`` (``metrics``) or
    ``g [, p] -> J, dJ, ks, ...`` (``objective``, with its sensitivities)."""
    from . import fastpath as fp

    if not applies(spec):
        raise LaneError("lanes serve the metrics kernels and the fixed-step objective kernels")
    spec = spec.structure()
    if spec.substep_tol is not None:
        return adaptive_kernel_source(spec, avx2)
    step, finish, Z0 = fp.kernel_functions(spec)
    cfg = spec.cfg
    name = spec.label + f"_l{LANES}"
    nz, ng = step.size1_in(0), step.size1_in(3)
    outs = [(finish.name_out(k), finish.nnz_out(k)) for k in range(finish.n_out())]
    parts = [lane_function(step, "l_step", (1, 2)), lane_function(finish, "l_finish")]
    ins = [("g", ng)]
    if spec.param_input:
        parts.append(lane_function(Z0, "l_init"))
        ins.append(("p", step.size1_in(4)))
    exit_early = fp.early_exit(spec)
    if exit_early:
        frozen, tail = fp.metrics_tail_functions(spec, len(cfg.state_names))
        parts += [lane_function(frozen, "l_frozen"), lane_function(tail, "l_tail", (1,))]
    yd = fp.reference_samples(spec)
    ps = "X[1]" if spec.param_input else "0"
    init = (f"    a[0] = {ps}; r[0] = za; l_init(a, r);" if spec.param_input else
            f"    for (j = 0; j < {nz}; ++j) for (l = 0; l < LANES; ++l) za[j * LANES + l] = {name}_Z0[j];")
    check, tail_c = _early_exit_c(name, ps, cfg.n_samples) if exit_early else ("", "")
    body = f"""    double *za = w, *zb = w + {nz} * LANES, *fz = w + {2 * nz} * LANES, *tk = fz + LANES, *tmp;
    int k;
    (void)fz; (void)tmp;
{init}
    for (k = 0; k < {cfg.n_samples}; ++k) {{
      *tk = (double)k * {cfg.Ts!r};
      a[0] = za; a[1] = tk; a[2] = {name}_YD + k; a[3] = X[0]; a[4] = {ps}; r[0] = zb; l_step(a, r);
      tmp = za; za = zb; zb = tmp;{check}
    }}{tail_c}
    a[0] = za; a[1] = X[0]; a[2] = {ps};{"".join(f" r[{k}] = Y[{k}];" for k in range(len(outs)))} l_finish(a, r);"""
    consts = [f"static const double {name}_YD[{len(yd)}] = {{{', '.join(repr(float(v)) for v in yd)}}};"]
    if not spec.param_input:
        consts.append(f"static const double {name}_Z0[{nz}] = {{{', '.join(fp._c_double(v) for v in Z0)}}};")
    return "\n".join([f"/* lane kernel {name}: {spec.label} over {LANES} runs per call (ehss_sym.lanes) */",
                      *_header(avx2), *parts, *consts,
                      _external(name, ins, outs, (2 * nz + 1) * LANES + 1, body, max(2, len(outs)))])


def adaptive_kernel_source(spec, avx2: bool | None = None) -> str:
    """C source of the lane kernel of an adaptive ``metrics`` kernel (``ehss_sym.adaptive``): the same
    interface as ``kernel_source`` plus the output ``substeps`` (1 x LANES). Each lane keeps its own
    substep count and level; a pass over the lanes steps to the largest count of the lanes it serves
    and holds each lane's state once its own count is reached, so a lane's steps, times and step
    sizes are its scalar kernel's, operation for operation."""
    from . import adaptive
    from . import fastpath as fp

    spec = spec.structure()
    parts = adaptive.adaptive_functions(spec)
    fns, nz, nx = parts["fns"], parts["nz"], parts["nx"]
    cfg = spec.cfg
    name = spec.label + f"_l{LANES}"
    ng, nst = fns["ctrl"].size1_in(2), fns["finish"].size1_out(0)
    code = [lane_function(fns["ctrl"], "l_ctrl", (1,)), lane_function(fns["trial"], "l_trial"),
            lane_function(fns["k1"], "l_k1", (2,)), lane_function(fns["trial1"], "l_trial1"),
            lane_function(fns["acc"], "l_acc", (1,)), lane_function(fns["finish"], "l_finish")]
    ins = [("g", ng)]
    ps = "0"
    if spec.param_input:
        code.append(lane_function(fns["init"], "l_init"))
        ins.append(("p", fns["ctrl"].size1_in(3)))
        ps = "X[1]"
        init = f"    a[0] = {ps}; r[0] = za; r[1] = sc; l_init(a, r);"
        consts = []
    else:
        Z0, scales = (np.asarray(v, float).ravel() for v in fns["init"].call([]))
        consts = [f"static const double {name}_Z0[{nz}] = {{{', '.join(fp._c_double(v) for v in Z0)}}};",
                  f"static const double {name}_SC[2] = {{{', '.join(fp._c_double(v) for v in scales)}}};"]
        init = (f"    for (j = 0; j < {nz}; ++j) for (l = 0; l < LANES; ++l) za[j * LANES + l] = {name}_Z0[j];\n"
                f"    for (j = 0; j < 2; ++j) for (l = 0; l < LANES; ++l) sc[j * LANES + l] = {name}_SC[j];")
    exit_early = fp.early_exit(spec)
    check = tail = ""
    if exit_early:  # a skipped sample counts the 2 n0 substeps it would have taken, as in the scalar kernel
        frozen, tail_f = fp.metrics_tail_functions(spec, nx + 1)
        code += [lane_function(frozen, "l_frozen"), lane_function(tail_f, "l_tail", (1,))]
        check, tail = _early_exit_c(name, ps, cfg.n_samples,
                                    f"\n      for (l = 0; l < LANES; ++l) total[l] += (double)(2 * {cfg.substeps});")
    yd = fp.reference_samples(spec)
    consts.append(f"static const double {name}_YD[{len(yd)}] = {{{', '.join(repr(float(v)) for v in yd)}}};")
    Ts, tol = cfg.Ts, spec.substep_tol
    code.append(f"""
/* n[l] RK4 substeps of the plant from zs (x = zs[0..3], i = zs[{nx}]) for the lanes with on[l], into out;
   k1: the first stage at (zs, tk), shared by every pass of the sample */
static void {name}_run(const long long* n, const int* on, const double* zs, double tk, const double* p, double* out,
                       double* cur, double* nxt, double* ib, double* tt, double* hh, const double* k1) {{
  const double* a[6]; double* r[1];
  long long j, top = 0;
  int l, q;
  for (l = 0; l < LANES; ++l) {{
    hh[l] = {Ts!r} / (on[l] ? n[l] : 1);
    if (on[l] && n[l] > top) top = n[l];
    ib[l] = zs[{nx} * LANES + l];
    for (q = 0; q < 4; ++q) cur[q * LANES + l] = zs[q * LANES + l];
  }}
  for (j = 0; j < top; ++j) {{
    for (l = 0; l < LANES; ++l) tt[l] = tk + (double)j * hh[l];
    a[0] = cur; a[1] = ib; a[2] = tt; a[3] = hh; r[0] = nxt;
    if (j == 0) {{ a[4] = k1; a[5] = p; l_trial1(a, r); }} else {{ a[4] = p; l_trial(a, r); }}
    for (l = 0; l < LANES; ++l) if (on[l] && j < n[l]) for (q = 0; q < 4; ++q) cur[q * LANES + l] = nxt[q * LANES + l];
  }}
  for (l = 0; l < LANES; ++l) if (on[l]) for (q = 0; q < 4; ++q) out[q * LANES + l] = cur[q * LANES + l];
}}""")
    body = f"""    double *za = w, *zb = za + {nz} * LANES, *xa = zb + {nz} * LANES, *xb = xa + 4 * LANES;
    double *cur = xb + 4 * LANES, *nxt = cur + 4 * LANES, *ib = nxt + 4 * LANES, *tt = ib + LANES;
    double *hh = tt + LANES, *fz = hh + LANES, *sc = fz + LANES, *tk = sc + 2 * LANES, *k1 = tk + 1, *tmp;
    double err[LANES], total[LANES], d;
    long long n[LANES], m[LANES];
    int lev[LANES], lev0[LANES], dead[LANES], pend[LANES], k, any, q;
    (void)fz; (void)tmp;
{init}
    for (l = 0; l < LANES; ++l) {{ total[l] = 0; lev0[l] = 0; }}
    for (k = 0; k < {cfg.n_samples}; ++k) {{
      *tk = (double)k * {Ts!r};
      a[0] = za; a[1] = tk; a[2] = X[0]; a[3] = {ps}; r[0] = zb; l_ctrl(a, r);
      for (l = 0; l < LANES; ++l) {{
        dead[l] = !(zb[{parts['alive']} * LANES + l] > 0);
        lev[l] = dead[l] ? 0 : lev0[l];
        n[l] = (long long){cfg.substeps} << lev[l];
        pend[l] = 1;
      }}
      a[0] = zb; a[1] = zb + {nx} * LANES; a[2] = tk; a[3] = {ps}; r[0] = k1; l_k1(a, r);
      {name}_run(n, pend, zb, *tk, {ps}, xa, cur, nxt, ib, tt, hh, k1);
      for (;;) {{
        for (l = 0; l < LANES; ++l) m[l] = 2 * n[l];
        {name}_run(m, pend, zb, *tk, {ps}, xb, cur, nxt, ib, tt, hh, k1);
        any = 0;
        for (l = 0; l < LANES; ++l) {{
          if (!pend[l]) continue;
          err[l] = 0;
          d = fabs(xb[l] - xa[l]) / sc[l]; if (!(d <= err[l])) err[l] = d;
          d = {Ts!r} * fabs(xb[LANES + l] - xa[LANES + l]) / sc[l]; if (!(d <= err[l])) err[l] = d;
          d = fabs(xb[2 * LANES + l] - xa[2 * LANES + l]) / sc[LANES + l]; if (!(d <= err[l])) err[l] = d;
          d = fabs(xb[3 * LANES + l] - xa[3 * LANES + l]) / sc[LANES + l]; if (!(d <= err[l])) err[l] = d;
          if (dead[l] || !(err[l] > {tol!r}) || lev[l] == {adaptive.MAX_DOUBLINGS}) {{ pend[l] = 0; continue; }}
          for (q = 0; q < 4; ++q) xa[q * LANES + l] = xb[q * LANES + l];
          n[l] *= 2; ++lev[l]; any = 1;
        }}
        if (!any) break;
      }}
      for (l = 0; l < LANES; ++l) {{
        lev0[l] = (lev[l] > 0 && err[l] * {adaptive.COARSEN!r} < {tol!r}) ? lev[l] - 1 : lev[l];
        total[l] += (double)(2 * n[l]);
        for (q = 0; q < 4; ++q) zb[q * LANES + l] = xb[q * LANES + l];
      }}
      a[0] = zb; a[1] = {name}_YD + k; a[2] = {ps}; r[0] = za; l_acc(a, r);{check}
    }}{tail}
    a[0] = za; a[1] = X[0]; a[2] = {ps}; r[0] = Y[0]; l_finish(a, r);
    for (l = 0; l < LANES; ++l) Y[1][l] = total[l];"""
    wsize = (2 * nz + 4 * 4 + 3 + 1 + 2 + 4) * LANES + 1
    return "\n".join([f"/* lane kernel {name}: {spec.label} over {LANES} runs per call (ehss_sym.lanes) */",
                      *_header(avx2), *code, *consts,
                      _external(name, ins, [("stats", nst), ("substeps", 1)], wsize, body)])


ENABLED = os.environ.get("EHSS_LANES", "1") != "0"
"""Whether the batch path uses lanes (``EHSS_LANES=0`` in the environment turns them off; the numbers
are the same either way)."""


@lru_cache(maxsize=None)
def _lane_kernel(spec) -> ca.Function | None:
    from . import fastpath as fp

    compiler = fp.find_compiler()
    if compiler is None:
        return None
    try:
        source = kernel_source(spec)
        return fp.load_kernel(spec.label + f"_l{LANES}", source, compiler)
    except (LaneError, RuntimeError, OSError) as exc:
        fp._say_once(f"lanes-{spec.label}", f"lane kernel for {spec.label} not available ({str(exc)[:200]}); "
                                            "batches use the scalar kernel (same numbers)")
        return None


def lane_kernel(spec) -> ca.Function | None:
    """The compiled lane kernel of ``spec`` (cached like the scalar kernels), or None when lanes do not
    apply, there is no compiler or CasADi's C has a statement the rewriter does not know."""
    if not (ENABLED and applies(spec)):
        return None
    return _lane_kernel(spec.structure())


def lane_map(spec, n: int) -> ca.Function | None:
    """The lane kernel of ``spec`` over n columns, with the scalar kernel's input and output names and
    each output n_k x n: blocks of LANES runs, the last block padded with copies of the last column
    (their results are dropped). None when there is no lane kernel (``lane_kernel``)."""
    lk = lane_kernel(spec)
    return None if lk is None else _lane_map(lk, n)


@lru_cache(maxsize=256)
def _lane_map(lk: ca.Function, n: int) -> ca.Function:
    blocks = -(-n // LANES)
    ins = [ca.MX.sym(nm, lk.size1_in(k), n) for k, nm in enumerate(lk.name_in())]
    padded = [ca.horzcat(x, ca.repmat(x[:, n - 1], 1, blocks * LANES - n)) if blocks * LANES > n else x for x in ins]
    outs = lk.map(blocks, "serial").call(padded)
    return ca.Function(f"{lk.name()}_x{n}", ins, [o[:, :n] for o in outs], lk.name_in(), lk.name_out())


def run_columns(spec, G: np.ndarray, P: np.ndarray | None = None) -> list[dict] | None:
    """The kernel of ``spec`` on each column of G (ng x n) [and P (np x n)] through ``lane_map``: one
    dict of numpy arrays per column, shaped as ``fastpath.kernel(spec)`` returns them. None when there
    is no lane kernel (then the caller runs the scalar one)."""
    n = G.shape[1]
    f = lane_map(spec, n)
    if f is None:
        return None
    from .fastpath import kernel

    scalar = kernel(spec)
    shapes = {scalar.name_out(k): scalar.size_out(k) for k in range(scalar.n_out())}
    res = f.call([G] + ([P] if spec.param_input else []))
    return [{k: np.array(v)[:, j].reshape(shapes[k], order="F") for k, v in zip(f.name_out(), res)}
            for j in range(n)]
