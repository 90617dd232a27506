"""Helpers shared by the project's commands (``simulate``, tuning): atomic output, JSON, argument errors.

- :func:`write_atomic` / :func:`atomic_target`: a result file is either the old one or the
  complete new one, never half-written (temporary file in the same directory, then
  ``os.replace``);
- :func:`write_json_atomic` / :func:`json_text`: strict JSON (no NaN/Infinity), ``-`` for stdout;
- :class:`OneLineArgumentParser`: argparse whose errors are ONE line on stderr, exit status 2;
- :func:`captured_output`: swallow what native code (CasADi, SUNDIALS) prints during a call;
- :func:`one_line`: squeeze a message onto a single line.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import sys
import tempfile
from pathlib import Path

__all__ = ["OneLineArgumentParser", "atomic_target", "captured_output", "json_text", "one_line",
           "write_atomic", "write_json_atomic"]


def one_line(message: object) -> str:
    """``message`` as a single line: line breaks and runs of blanks become single spaces."""
    return " ".join(str(message).split())


def _new_file_mode(target: str) -> int:
    """Permission bits for the replacement of ``target``: its own if it exists, else 0o666 & ~umask."""
    try:
        return os.stat(target).st_mode & 0o7777
    except OSError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


@contextlib.contextmanager
def atomic_target(path: str | os.PathLike, suffix: str | None = None):
    """Yield a temporary path next to ``path``; on normal exit it replaces ``path`` atomically.

    The temporary file lives in the same directory (so ``os.replace`` is atomic) and ends
    with ``suffix`` (default: the target's own suffix), so tools that pick a format from the
    file name (matplotlib's ``savefig``) see the right one. If the body raises, the
    temporary file is removed and ``path`` is left exactly as it was. A symbolic link is
    written through (its target is replaced, not the link).
    """
    target = os.path.realpath(os.fspath(path))
    directory = os.path.dirname(target) or "."
    suffix = (Path(target).suffix if suffix is None else suffix) or ".tmp"
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{os.path.basename(target)}.", suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, _new_file_mode(target))
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_atomic(path: str | os.PathLike, data: str | bytes) -> None:
    """Write ``data`` (text as UTF-8, or bytes) to ``path`` atomically.

    The data goes to a temporary file in the same directory, is flushed to disk, and the
    file then replaces ``path`` with ``os.replace``: readers see the old file or the whole
    new one, never a half-written one, and a failure leaves ``path`` untouched.
    """
    payload = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    with atomic_target(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(payload)
            fh.flush()
            os.fsync(fh.fileno())


def _json_default(obj):
    """numpy scalars and arrays as plain Python numbers and lists (NaN still rejected)."""
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"object of type {type(obj).__name__} is not JSON serializable")


def json_text(obj) -> str:
    """Strict JSON text of ``obj``: ``allow_nan=False``, indent 2, trailing newline.

    Raises ValueError if ``obj`` holds a NaN or an infinity (it never becomes ``NaN`` in
    the output), TypeError if it holds something JSON cannot represent.
    """
    return json.dumps(obj, allow_nan=False, indent=2, default=_json_default) + "\n"


def write_json_atomic(path: str | os.PathLike, obj) -> None:
    """Write ``obj`` as strict JSON (see :func:`json_text`) to ``path``; ``-`` means stdout.

    The text is fully serialised before anything is written, and a file is replaced
    atomically (:func:`write_atomic`), so a failure never leaves a partial or changed file.
    """
    text = json_text(obj)
    if os.fspath(path) == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        write_atomic(path, text)


class Captured:
    """What was printed inside :func:`captured_output` (``text`` is set on exit)."""

    text: str = ""


@contextlib.contextmanager
def captured_output():
    """Capture everything printed to stdout and stderr in the body, Python-level and native.

    CasADi prints its diagnostics (e.g. the argument dump after an integrator failure)
    through Python's ``sys.stderr``; SUNDIALS or other C code may write to file
    descriptors 1 and 2 directly. Both are redirected, so a command's stdout stays pure
    (e.g. JSON) and its stderr holds only its own one-line messages. The yielded object's
    ``text`` holds the captured output after the block (for a debug mode to replay).
    """
    cap = Captured()
    buf = io.StringIO()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    with tempfile.TemporaryFile() as sink:
        saved: list[tuple[int, int]] = []
        try:
            for fd in (1, 2):
                try:
                    saved.append((fd, os.dup(fd)))
                except OSError:  # descriptor closed: nothing to protect
                    continue
                os.dup2(sink.fileno(), fd)
            with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
                yield cap
        finally:
            for stream in (sys.stdout, sys.stderr):
                with contextlib.suppress(Exception):
                    stream.flush()
            for fd, copy in saved:
                os.dup2(copy, fd)
                os.close(copy)
            sink.seek(0)
            cap.text = buf.getvalue() + sink.read().decode("utf-8", errors="replace")


class OneLineArgumentParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are exactly one line on stderr.

    ``error()`` prints ``<prog>: error: <message>`` (no usage block; the message on one
    line) and exits with status 2, the convention of every command of the project for bad
    input. ``--help`` is unchanged.
    """

    def error(self, message: str):  # noqa: D401 - argparse API
        """Print ``<prog>: error: <message>`` to stderr and exit 2."""
        self.exit(2, f"{self.prog}: error: {one_line(message)}\n")

    def parse_or_status(self, argv) -> tuple[argparse.Namespace | None, int | None]:
        """(args, None), or (None, exit status) after ``--help`` (0) or a usage error (2, reported)."""
        try:
            return self.parse_args(argv), None
        except SystemExit as exc:
            return None, exc.code if isinstance(exc.code, int) else 2


def run_guarded(prog: str, body, debug: bool = False, interrupted: str = "interrupted") -> int:
    """Run ``body()`` as a command's main work and return its exit status.

    0 when it returns; 2 for :class:`ehss_sym.errors.InputError` (one line
    ``<prog>: error: ...``); 130 on Ctrl-C; 1 for anything else (one line, a traceback only
    with ``debug``).
    """
    import traceback

    from .errors import InputError

    try:
        body()
    except InputError as exc:
        print(f"{prog}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: error: {interrupted}", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the command's last line of defence
        if debug:
            traceback.print_exc(file=sys.stderr)
        print(f"{prog}: internal error: {type(exc).__name__}: {one_line(exc)[:300]}", file=sys.stderr)
        return 1
    return 0
