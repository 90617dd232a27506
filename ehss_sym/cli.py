"""``python -m ehss_sym.simulate``: one closed-loop run from the command line.

:func:`main` parses and validates every input (scenario, controller, gains, mode,
integrator, horizon, output targets) BEFORE simulating or writing anything, runs
:func:`ehss_sym.simulation.simulate`, prints :meth:`SimResult.summary` and writes the
JSON result and the plot atomically.

Exit status: 0 when the simulation ran, whatever its status (``ok``, ``left_domain``,
``invalid``, ``diverged``); 2 for bad input (one line ``simulate: error: ...`` on stderr,
nothing written); 1 for an internal failure (one line; a traceback and the captured
CasADi output only when the environment variable ``EHSS_DEBUG`` is set to a value other
than empty or ``0``); 130 on Ctrl-C or SIGTERM (one line, nothing written).

The limits every command applies (``MAX_SUBSTEPS``, ``MAX_SAMPLES``, ``RTOL_MIN`` ...) and the
argparse types that enforce them live here, so all commands share them.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
import traceback

from .errors import InputError
from .gains import CONTROLLERS, GAIN_NAMES, default_gains, gains_dict, parse_gains
from .controllers import MODES
from .integrators import DEFAULT_RTOL, DEFAULT_SUBSTEPS, INTEGRATORS, SIMULATE_INTEGRATOR
from .io import (OneLineArgumentParser, atomic_target, captured_output, interrupt_message, json_text, one_line,
                 output_kind, reraise_interrupt, run_interrupt_cleanups, terminate_as_interrupt,
                 write_atomic)
from .scenario import PRESETS, load_scenario

PROG = "simulate"
"""Name in the command's messages: ``simulate: error: ...``."""


def debug_enabled() -> bool:
    """True when ``EHSS_DEBUG`` is set to something other than empty or ``0``."""
    return os.environ.get("EHSS_DEBUG", "") not in ("", "0")


# --- limits shared by every command (docs/GUARANTEES.md) ------------------------------------

MAX_SUBSTEPS = 1000
"""RK4 steps per sample at most: 1000 steps of a 1 ms sample is a 1 us step, far finer than any
accuracy the project needs (4 agree with CVODES to ~1e-6 relative away from the pressure bounds)."""
MAX_SAMPLES = 200_000
"""Samples N = T*fs of one simulation at most (200 s at 1 kHz). A run keeps every sample: measured
peak memory 748 MB for 500 s (5e5 samples, PD, rk), ~1.4 kB per sample, so the limit bounds one run
near 300 MB (``--horizon 1e9`` used to reach 6.8 GB before a MemoryError)."""
MAX_TUNING_SAMPLES = 100_000
"""Samples of a tuning run at most (100 s at 1 kHz): the compiled kernel embeds y_d(t_k) of every
sample in its C source, and every start simulates the horizon many times."""
MAX_RK_STEPS = 20_000_000
"""N x substeps at most for one rk run: 2e7 RK4 steps is ~20 s of CPU for one run (the paper's 5 s at
8 substeps is 4e4); a tuning evaluates its horizon hundreds of times."""
RTOL_MIN = 1e-15
"""Smallest CVODES relative tolerance accepted. Measured (paper scenario, atol 1e-10): 1e-16 still
runs, 1e-17 and below fail at t = 0 (CVODES: tolerance too small); anything below ~5 machine epsilons
(1.1e-15) cannot be honoured by double precision, so it is refused rather than reported as diverged."""
RTOL_MAX = 1e-2
"""Largest CVODES relative tolerance accepted (above 1 % the numbers mean nothing)."""
MAX_ITER = 10_000
"""Local-solver iterations per start at most (``--max-iter``)."""
MAX_STARTS = 1_000
"""Starts per controller at most (``--starts``)."""
SEED_MAX = 2**32 - 1
"""Seeds are integers 0 .. 2**32 - 1 (``--seed``)."""
MAX_REPEAT = 10_000
"""Repeats of a timing at most (``benchmarks --repeat``)."""


# --- argument types (argparse turns ArgumentTypeError into one error line) ---------------

def int_in(low: int, high: int, what: str = "integer"):
    """An argparse type: an integer ``low <= n <= high`` (messages name the allowed range)."""
    allowed = f"allowed: {what}s >= {low} and <= {high}"

    def parse(text: str) -> int:
        try:
            value = int(text.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer ({allowed})") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{text!r} is out of range ({allowed})")
        return value

    parse.__name__ = what
    return parse


def float_in(low: float, high: float, what: str = "number", low_open: bool = True):
    """An argparse type: a finite number in (low, high] (``low_open``) or [low, high]."""
    lo = f"> {low:g}" if low_open else f">= {low:g}"
    allowed = f"allowed: finite {what} {lo} and <= {high:g}"

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number ({allowed})") from None
        if not math.isfinite(value) or value > high or value < low or (low_open and value == low):
            raise argparse.ArgumentTypeError(f"{text!r} is not allowed ({allowed})")
        return value

    parse.__name__ = what
    return parse


def _positive_int(text: str) -> int:
    """An integer >= 1 (no upper limit; prefer :func:`int_in` with a documented one)."""
    return int_in(1, 10**18)(text)


def _positive_float(what: str):
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number (allowed: finite {what} > 0)") from None
        if not math.isfinite(value) or value <= 0:
            raise argparse.ArgumentTypeError(f"{text!r} is not allowed (allowed: finite {what} > 0)")
        return value

    parse.__name__ = what
    return parse


substeps_type = int_in(1, MAX_SUBSTEPS)
"""``--substeps``: 1 <= n <= MAX_SUBSTEPS."""
rtol_type = float_in(RTOL_MIN, RTOL_MAX, "number", low_open=False)
"""``--rtol``: RTOL_MIN .. RTOL_MAX."""
seed_type = int_in(0, SEED_MAX)
"""``--seed``: 0 .. SEED_MAX."""
max_iter_type = int_in(1, MAX_ITER)
starts_type = int_in(1, MAX_STARTS)
horizon_type = _positive_float("number of seconds")
"""``--horizon``: finite > 0; the sample count is bounded by :func:`check_run_size`."""


def check_run_size(scenario, integrator: str = "rk", substeps: int = 1, max_samples: int = MAX_SAMPLES,
                   what: str = "a run") -> None:
    """Raise InputError if ``scenario``'s horizon asks for more samples (or RK4 steps) than allowed."""
    n = scenario.n_samples
    if n > max_samples:
        raise InputError(f"horizon {scenario.horizon:g} s at fs = {scenario.fs:g} Hz is {n} samples; {what} allows "
                         f"at most {max_samples} (a shorter --horizon or a lower fs)")
    if integrator == "rk" and n * substeps > MAX_RK_STEPS:
        raise InputError(f"{n} samples x {substeps} substeps = {n * substeps} RK4 steps; at most {MAX_RK_STEPS} "
                         "are allowed (fewer --substeps or a shorter --horizon)")


def _gains_help() -> str:
    parts = []
    for c in CONTROLLERS:
        defaults = ",".join(f"{k}={v:g}" for k, v in gains_dict(default_gains(c)).items())
        parts.append(f"{c}: {', '.join(GAIN_NAMES[c])} (default {defaults})")
    return ("comma-separated gains, each finite and > 0; unnamed gains keep the paper's values "
            "(PD: Sec. IV; ADRC: Table II). " + "; ".join(parts))


def build_parser() -> OneLineArgumentParser:
    """The argument parser of ``python -m ehss_sym.simulate``."""
    parser = OneLineArgumentParser(
        prog=PROG,
        usage=f"python -m ehss_sym.simulate --controller {{{','.join(CONTROLLERS)}}} [options]",
        description="Simulate the electrohydraulic servo system in closed loop once (docs: SPEC.md, "
                    "docs/MODEL.md) and report its validity status and tracking metrics.",
        epilog="exit status: 0 the simulation ran (whatever its status: ok, left_domain, invalid, diverged); "
               "2 bad input (one line on stderr, nothing written); 1 internal failure "
               "(set EHSS_DEBUG=1 for a traceback).",
        allow_abbrev=False,
    )
    parser.add_argument("--scenario", default="paper", metavar="NAME|FILE.toml",
                        help=f"a preset ({', '.join(sorted(PRESETS))}) or a TOML file overriding a preset "
                             "by SPEC names, e.g. 'm = 8.0', 'fs = 500', 'preset = \"paper\"' (default: paper)")
    parser.add_argument("--set", dest="overrides", default=None, metavar="NAME=VALUE,...",
                        help="override scenario fields or plant parameters by SPEC name, e.g. m=8.4,beta=1.6e7 "
                             "(applied after --scenario)")
    parser.add_argument("--controller", choices=CONTROLLERS, default=None,
                        help="the position controller: pd (Eq. 13) or adrc (Eqs. 14, 16, 17) (required)")
    parser.add_argument("--gains", default=None, metavar="NAME=VALUE,...", help=_gains_help())
    parser.add_argument("--mode", choices=MODES, default="sampled",
                        help="sampled: controller at t_k = k*Ts with zero-order hold; continuous: controller "
                             "states as ODEs with the plant (R9) (default: sampled)")
    parser.add_argument("--integrator", choices=INTEGRATORS, default=SIMULATE_INTEGRATOR,
                        help="cvodes: SUNDIALS CVODES (BDF, adaptive) at relative tolerance --rtol (default "
                             f"{DEFAULT_RTOL:g}); rk: fixed-step classical RK4 with --substeps steps per sample "
                             f"(default {DEFAULT_SUBSTEPS}), about 5x faster but off by mm where a pressure "
                             f"rides Ps or Pr (default: {SIMULATE_INTEGRATOR})")
    parser.add_argument("--substeps", type=substeps_type, default=DEFAULT_SUBSTEPS, metavar="N",
                        help=f"RK4 steps per sample, an integer >= 1 and <= {MAX_SUBSTEPS} (rk only; default "
                             f"{DEFAULT_SUBSTEPS})")
    parser.add_argument("--rtol", type=rtol_type, default=DEFAULT_RTOL, metavar="X",
                        help=f"CVODES relative tolerance, {RTOL_MIN:g} .. {RTOL_MAX:g} (cvodes only; default "
                             f"{DEFAULT_RTOL:g})")
    parser.add_argument("--horizon", type=horizon_type, default=None, metavar="SECONDS",
                        help="simulated time T [s], a whole number of samples, at most "
                             f"{MAX_SAMPLES} samples (default: the scenario's, 5 s for paper)")
    parser.add_argument("--json", default=None, metavar="PATH",
                        help="write the result as a JSON object to PATH ('-' or /dev/stdout: stdout, and the "
                             "summary goes to stderr; a regular file is replaced atomically, a device or FIFO "
                             "is written in place, a read-only file is refused)")
    parser.add_argument("--plot", default=None, metavar="PATH.png",
                        help="save position, error, current and pressures to a PNG file")
    parser.add_argument("--quiet", action="store_true", help="do not print the summary")
    return parser


# --- validation of the output targets ------------------------------------------------------

def check_output_target(path: str, option: str, suffix: str | None = None) -> None:
    """Raise InputError unless ``path`` can receive the output (see ``ehss_sym.io.output_kind``):
    a new or writable regular file in an existing directory, a character device, a FIFO or
    ``/dev/stdout``; with the right ``suffix`` if one is required."""
    if path == "":
        raise InputError(f"{option} path is empty (allowed: a file in an existing directory)")
    if suffix is not None and not path.lower().endswith(suffix):
        raise InputError(f"{option} {path!r} must end in {suffix} (allowed: a {suffix} file in an existing "
                         "directory)")
    output_kind(path, option)


def prepare(args: argparse.Namespace) -> dict:
    """Validate every input; return the keyword arguments of ``simulate``. Raises InputError."""
    if args.controller is None:
        raise InputError(f"argument --controller is required (allowed: {', '.join(CONTROLLERS)})")
    try:
        scenario = load_scenario(args.scenario)
    except OSError as exc:  # e.g. an unreadable file: still the user's input
        raise InputError(f"scenario file {args.scenario!r} cannot be read: {exc.strerror or exc}") from None
    if args.overrides:
        from .overrides import apply_overrides, parse_overrides

        scenario = apply_overrides(scenario, parse_overrides(args.overrides))
    if args.horizon is not None:
        try:
            scenario = scenario.with_horizon(args.horizon)
        except InputError as exc:
            raise InputError(f"--horizon: {exc}") from None
    if scenario.n_samples < 1:
        raise InputError(f"horizon = {scenario.horizon!r} s is shorter than one sample "
                         f"(allowed: whole multiples >= 1 of Ts = {scenario.Ts!r} s)")
    check_run_size(scenario, args.integrator, args.substeps)
    gains = parse_gains(args.controller, args.gains)
    if args.json is not None and args.json != "-":
        check_output_target(args.json, "--json")
    if args.plot is not None:
        check_output_target(args.plot, "--plot", suffix=".png")
        if args.json not in (None, "-") and os.path.realpath(args.json) == os.path.realpath(args.plot):
            raise InputError(f"--json and --plot name the same file {args.plot!r} (allowed: two different files)")
    return dict(scenario=scenario, controller=args.controller, gains=gains, mode=args.mode,
                integrator=args.integrator, substeps=args.substeps, rtol=args.rtol)


def run(args: argparse.Namespace, kwargs: dict) -> None:
    """Simulate, then write the outputs (JSON text and plot are produced before any file is replaced)."""
    from .simulation import simulate

    cap = None
    try:
        with captured_output() as cap:  # CasADi's argument dumps after an integrator failure
            start = time.perf_counter()
            result = simulate(**kwargs)
            wall = time.perf_counter() - start
        reraise_interrupt()  # a Ctrl-C that CVODES absorbed as a recoverable failure and stepped past
    finally:
        if debug_enabled() and cap is not None and cap.text:
            sys.stderr.write(cap.text)
    record = result.as_dict()
    record["wall_time_s"] = wall
    text = json_text(record) if args.json is not None else None  # fails before anything is written

    summary_stream = sys.stderr if args.json is not None and json_to_stdout(args.json) else sys.stdout
    if args.plot is None:
        _write_json(args.json, text)
    else:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        with atomic_target(args.plot, suffix=".png") as tmp:
            fig = result.plot(path=tmp)
            plt.close(fig)
            _write_json(args.json, text)  # the PNG replaces its target only if this succeeded too
    if not args.quiet:
        summary_stream.write(result.summary() + "\n")
        summary_stream.flush()


def json_to_stdout(path: str) -> bool:
    """True when ``--json`` sends the JSON to standard output (``-``, ``/dev/stdout``, ``/dev/fd/1``)."""
    from .io import _fd_of

    return path == "-" or _fd_of(path) == 1


def _write_json(path: str | None, text: str | None) -> None:
    if path is None:
        return
    if path == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        write_atomic(path, text)


def _error(kind: str, message: object) -> None:
    sys.stderr.write(f"{PROG}: {kind}: {one_line(message)}\n")
    sys.stderr.flush()


def main(argv: list[str] | None = None) -> int:
    """Run ``python -m ehss_sym.simulate`` with ``argv`` (default ``sys.argv[1:]``); return the exit status."""
    args, status = build_parser().parse_or_status(argv)
    if args is None:
        return status
    try:
        with terminate_as_interrupt():  # SIGTERM is handled as Ctrl-C: exit 130, one line
            kwargs = prepare(args)
            run(args, kwargs)
    except InputError as exc:
        _error("error", exc)
        return 2
    except KeyboardInterrupt as exc:
        run_interrupt_cleanups()
        _error("error", interrupt_message(exc))
        return 130
    except Exception as exc:  # noqa: BLE001 - the command's last line of defence
        if debug_enabled():
            traceback.print_exc(file=sys.stderr)
        first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), "")
        hint = "" if debug_enabled() else " (set EHSS_DEBUG=1 for a traceback)"
        _error("internal error", f"{type(exc).__name__}: {first[:300]}{hint}")
        return 1
    return 0
