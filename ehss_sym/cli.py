"""``python -m ehss_sym.simulate``: one closed-loop run from the command line.

:func:`main` parses and validates every input (scenario, controller, gains, mode,
integrator, horizon, output targets) BEFORE simulating or writing anything, runs
:func:`ehss_sym.simulation.simulate`, prints :meth:`SimResult.summary` and writes the
JSON result and the plot atomically.

Exit status: 0 when the simulation ran, whatever its status (``ok``, ``left_domain``,
``invalid``, ``diverged``); 2 for bad input (one line ``simulate: error: ...`` on stderr,
nothing written); 1 for an internal failure (one line; a traceback and the captured
CasADi output only when the environment variable ``EHSS_DEBUG`` is set to a value other
than empty or ``0``).
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import time
import traceback
from pathlib import Path

from .errors import InputError
from .gains import CONTROLLERS, GAIN_NAMES, default_gains, gains_dict, parse_gains
from .controllers import MODES
from .integrators import DEFAULT_RTOL, DEFAULT_SUBSTEPS, INTEGRATORS, SIMULATE_INTEGRATOR
from .io import OneLineArgumentParser, atomic_target, captured_output, json_text, one_line, write_atomic
from .scenario import PRESETS, load_scenario

PROG = "simulate"
"""Name in the command's messages: ``simulate: error: ...``."""


def debug_enabled() -> bool:
    """True when ``EHSS_DEBUG`` is set to something other than empty or ``0``."""
    return os.environ.get("EHSS_DEBUG", "") not in ("", "0")


# --- argument types (argparse turns ArgumentTypeError into one error line) ---------------

def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer (allowed: integers >= 1)") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is < 1 (allowed: integers >= 1)")
    return value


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
    parser.add_argument("--substeps", type=_positive_int, default=DEFAULT_SUBSTEPS, metavar="N",
                        help=f"RK4 steps per sample, an integer >= 1 (rk only; default {DEFAULT_SUBSTEPS})")
    parser.add_argument("--rtol", type=_positive_float("number"), default=DEFAULT_RTOL, metavar="X",
                        help=f"CVODES relative tolerance, > 0 (cvodes only; default {DEFAULT_RTOL:g})")
    parser.add_argument("--horizon", type=_positive_float("number of seconds"), default=None, metavar="SECONDS",
                        help="simulated time T [s], a whole number of samples (default: the scenario's, "
                             "5 s for paper)")
    parser.add_argument("--json", default=None, metavar="PATH",
                        help="write the result as a JSON object to PATH ('-': stdout, and the summary "
                             "goes to stderr)")
    parser.add_argument("--plot", default=None, metavar="PATH.png",
                        help="save position, error, current and pressures to a PNG file")
    parser.add_argument("--quiet", action="store_true", help="do not print the summary")
    return parser


# --- validation of the output targets ------------------------------------------------------

def check_output_target(path: str, option: str, suffix: str | None = None) -> None:
    """Raise InputError unless ``path`` can receive a new file (directory exists, right suffix)."""
    if suffix is not None and not path.lower().endswith(suffix):
        raise InputError(f"{option} {path!r} must end in {suffix} (allowed: a {suffix} file in an existing "
                         "directory)")
    if path == "":
        raise InputError(f"{option} path is empty (allowed: a file in an existing directory)")
    target = Path(path)
    directory = target.parent
    if not directory.is_dir():
        raise InputError(f"{option} {path!r}: directory {str(directory)!r} does not exist (allowed: a file in "
                         "an existing directory)")
    if target.is_dir():
        raise InputError(f"{option} {path!r} is a directory (allowed: a file in an existing directory)")
    if not os.access(directory, os.W_OK | os.X_OK):
        raise InputError(f"{option} {path!r}: directory {str(directory)!r} is not writable")


def prepare(args: argparse.Namespace) -> dict:
    """Validate every input; return the keyword arguments of ``simulate``. Raises InputError."""
    if args.controller is None:
        raise InputError(f"argument --controller is required (allowed: {', '.join(CONTROLLERS)})")
    try:
        scenario = load_scenario(args.scenario)
    except OSError as exc:  # e.g. an unreadable file: still the user's input
        raise InputError(f"scenario file {args.scenario!r} cannot be read: {exc.strerror or exc}") from None
    if args.horizon is not None:
        try:
            scenario = scenario.with_horizon(args.horizon)
        except InputError as exc:
            raise InputError(f"--horizon: {exc}") from None
    if scenario.n_samples < 1:
        raise InputError(f"horizon = {scenario.horizon!r} s is shorter than one sample "
                         f"(allowed: whole multiples >= 1 of Ts = {scenario.Ts!r} s)")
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
    finally:
        if debug_enabled() and cap is not None and cap.text:
            sys.stderr.write(cap.text)
    record = result.as_dict()
    record["wall_time_s"] = wall
    text = json_text(record) if args.json is not None else None  # fails before anything is written

    summary_stream = sys.stderr if args.json == "-" else sys.stdout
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
        kwargs = prepare(args)
        run(args, kwargs)
    except InputError as exc:
        _error("error", exc)
        return 2
    except KeyboardInterrupt:
        _error("error", "interrupted")
        return 130
    except Exception as exc:  # noqa: BLE001 - the command's last line of defence
        if debug_enabled():
            traceback.print_exc(file=sys.stderr)
        first = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), "")
        hint = "" if debug_enabled() else " (set EHSS_DEBUG=1 for a traceback)"
        _error("internal error", f"{type(exc).__name__}: {first[:300]}{hint}")
        return 1
    return 0
