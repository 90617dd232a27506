"""Helpers shared by the project's commands: safe output, JSON, argument errors, signals.

- :func:`write_output_set`: ONE writer for a command's whole set of outputs (staged, then all
  targets replaced together under an exclusive lock on the output directory, SIGINT/SIGTERM
  deferred while replacing);
- :func:`write_atomic` / :func:`atomic_target`: one named file (``--json PATH``, ``--plot``):
  a regular file is replaced atomically; a character device, a FIFO or a ``/dev``, ``/proc``
  path (``/dev/stdout``, ``/dev/null``, ``/proc/self/fd/N``) is written in place; anything
  else is refused (:func:`output_kind`);
- :func:`write_json_atomic` / :func:`json_text`: strict JSON (no NaN/Infinity), ``-`` for stdout;
- :class:`OneLineArgumentParser`: argparse whose errors are ONE line on stderr, exit status 2;
- :func:`run_guarded`: a command's body with its exit status (0, 1, 2, 130; SIGTERM as SIGINT);
- :func:`captured_output`: swallow what native code (CasADi, SUNDIALS) prints during a call;
- :func:`worker_pool`: forked workers that ignore Ctrl-C and are terminated when the command is
  interrupted (the parent alone reports it, in one line);
- :func:`one_line`: squeeze a message onto a single line.

Decisions (docs/GUARANTEES.md):

- A read-only target (no write permission bit, e.g. mode 0444) is never replaced: the command
  refuses it as bad input (exit 2) before any work. Make it writable or remove it.
- A symbolic link named as a single file (``--json link``) is written through: the regular
  file it points to is replaced, the link stays. In an output set a symbolic link, directory,
  device or FIFO where a result file belongs is refused (exit 2).
- Two runs writing a set into one directory: the second WAITS for the lock (up to
  ``LOCK_WAIT_S`` seconds, then exit 2 with one line); each set is complete, the last one wins.
"""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import re
import shutil
import signal
import stat
import sys
import tempfile
import threading
import time
from pathlib import Path

from .errors import InputError

try:
    import fcntl
except ImportError:  # not POSIX: no lock (documented)
    fcntl = None

__all__ = ["LOCK_WAIT_S", "OneLineArgumentParser", "atomic_target", "captured_output", "check_output_set",
           "deferred_signals", "figure_bytes", "ignore_interrupts", "on_interrupt", "json_text", "one_line", "output_kind", "output_lock",
           "run_guarded", "run_interrupt_cleanups", "terminate_as_interrupt", "worker_pool", "write_atomic", "write_json_atomic", "write_output_set"]

LOCK_WAIT_S = 120.0
"""Seconds a command waits for another run to finish replacing its set in the same directory."""
STALE_S = 600.0
"""A staging directory older than this (seconds) is debris of a killed run and is removed."""
STAGE_PREFIX = ".ehss-stage-"
"""Name prefix of the staging directories of :func:`write_output_set`."""
_FD_PATH = re.compile(r"^/(?:dev/(?:stdout|stderr|fd/\d+)|proc/(?:self|thread-self|\d+)/fd/\d+)$")
"""Paths that name one of this process's file descriptors: written through the descriptor."""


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


def _read_only(path: str, st: os.stat_result) -> bool:
    """No write bit at all (e.g. 0444; root included), or no write access for this user."""
    return (st.st_mode & 0o222) == 0 or not os.access(path, os.W_OK)


def _kind_name(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "directory"), (stat.S_ISBLK, "block device"), (stat.S_ISSOCK, "socket"),
                       (stat.S_ISLNK, "symbolic link"), (stat.S_ISCHR, "character device"),
                       (stat.S_ISFIFO, "FIFO")):
        if test(mode):
            return name
    return "special file"


def _fd_of(path: str) -> int | None:
    """The descriptor named by ``/dev/stdout``, ``/dev/fd/N``, ``/proc/self/fd/N`` (own pid), else None."""
    text = os.path.abspath(path)
    if not _FD_PATH.match(text):
        return None
    if text == "/dev/stdout":
        return 1
    if text == "/dev/stderr":
        return 2
    parts = text.split("/")
    if parts[1] == "proc" and parts[2] not in ("self", "thread-self") and int(parts[2]) != os.getpid():
        return None
    return int(parts[-1])


def output_kind(path: str | os.PathLike, option: str = "output") -> str:
    """How a single output file ``path`` is written; raise InputError if it cannot be.

    Returns ``"new"`` (nothing there: created atomically), ``"regular"`` (a writable regular
    file, through symbolic links: replaced atomically) or ``"direct"`` (a character device such
    as ``/dev/null``, a FIFO, or a path naming a descriptor such as ``/dev/stdout`` or
    ``/proc/self/fd/N``: written in place, never replaced). Refused: directories, block
    devices, sockets, dangling links, read-only files (mode 0444; see the module docstring),
    a missing or unwritable directory.
    """
    text = os.fspath(path)
    if text == "":
        raise InputError(f"{option} path is empty (allowed: a file in an existing directory)")
    if _fd_of(text) is not None:
        try:
            os.fstat(_fd_of(text))
        except OSError:
            raise InputError(f"{option} {text!r}: that descriptor is not open") from None
        return "direct"
    try:
        st = os.stat(text)
    except FileNotFoundError:
        st = None
    except OSError as exc:
        raise InputError(f"{option} {text!r} cannot be examined: {exc.strerror or exc}") from None
    if st is None:
        if os.path.islink(text):
            raise InputError(f"{option} {text!r} is a dangling symbolic link (allowed: a file in an existing "
                             "directory)")
        directory = os.path.dirname(os.path.abspath(text))
        if not os.path.isdir(directory):
            raise InputError(f"{option} {text!r}: directory {directory!r} does not exist (allowed: a file in an "
                             "existing directory)")
        if not os.access(directory, os.W_OK | os.X_OK):
            raise InputError(f"{option} {text!r}: directory {directory!r} is not writable")
        return "new"
    if stat.S_ISCHR(st.st_mode) or stat.S_ISFIFO(st.st_mode):
        if not os.access(text, os.W_OK):
            raise InputError(f"{option} {text!r}: the {_kind_name(st.st_mode)} is not writable")
        return "direct"
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{option} {text!r} is a {_kind_name(st.st_mode)} (allowed: a regular file, a character "
                         "device such as /dev/null, a FIFO, or /dev/stdout)")
    if _read_only(text, st):
        raise InputError(f"{option} {text!r} is read-only and is never replaced (make it writable with chmod u+w, "
                         "or remove it)")
    directory = os.path.dirname(os.path.realpath(text))
    if not os.access(directory, os.W_OK | os.X_OK):
        raise InputError(f"{option} {text!r}: directory {directory!r} is not writable")
    return "regular"


def _write_direct(path: str, payload: bytes) -> None:
    """Write ``payload`` in place into a device, FIFO or descriptor path (no rename, no temporary)."""
    fd = _fd_of(path)
    if fd is None:
        with open(path, "wb") as fh:
            fh.write(payload)
        return
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    view = memoryview(payload)
    while view:
        view = view[os.write(fd, view):]


@contextlib.contextmanager
def atomic_target(path: str | os.PathLike, suffix: str | None = None):
    """Yield a temporary path for ``path``'s new content; on normal exit it becomes ``path``.

    A regular (or new) target: the temporary file lives in the same directory and replaces it
    with ``os.replace`` (atomic); it ends with ``suffix`` (default: the target's own suffix), so
    tools that pick a format from the file name (matplotlib's ``savefig``) see the right one. A
    symbolic link is written through (its target is replaced, not the link). A ``direct`` target
    (:func:`output_kind`: device, FIFO, ``/dev/stdout``) receives the bytes in place. If the body
    raises, the temporary file is removed and ``path`` is left exactly as it was.
    """
    kind = output_kind(path)
    text = os.fspath(path)
    suffix = (Path(text).suffix if suffix is None else suffix) or ".tmp"
    if kind == "direct":
        fd, tmp = tempfile.mkstemp(prefix=".ehss-direct-", suffix=suffix)
        os.close(fd)
        try:
            yield tmp
            reraise_interrupt()
            with open(tmp, "rb") as fh:
                data = fh.read()
            _write_direct(text, data)
        finally:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
        return
    target = os.path.realpath(text)
    directory = os.path.dirname(target) or "."
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f".{os.path.basename(target)}.", suffix=suffix)
    os.close(fd)
    try:
        yield tmp
        reraise_interrupt()  # a Ctrl-C/SIGTERM that a CasADi call swallowed: the target stays as it was
        os.chmod(tmp, _new_file_mode(target))
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def write_atomic(path: str | os.PathLike, data: str | bytes) -> None:
    """Write ``data`` (text as UTF-8, or bytes) to the single file ``path``.

    A regular file: to a temporary file in the same directory, flushed to disk, then
    ``os.replace`` (readers see the old file or the whole new one; a failure leaves ``path``
    untouched). A device, FIFO or ``/dev/stdout``: written in place (:func:`output_kind`).
    Raises InputError for a target that cannot be written (directory, read-only file, ...).
    """
    payload = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    if output_kind(path) == "direct":
        _write_direct(os.fspath(path), payload)
        return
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

    The text is fully serialised before anything is written, and a file is written with
    :func:`write_atomic`, so a failure never leaves a partial or changed regular file.
    """
    text = json_text(obj)
    if os.fspath(path) == "-":
        sys.stdout.write(text)
        sys.stdout.flush()
    else:
        write_atomic(path, text)


# --------------------------------------------------------------------------- output sets

def _set_paths(out_dir: str, names) -> list[tuple[str, str]]:
    """(name, target path) for each relative ``name``; InputError for absolute, ``..`` or repeated names."""
    seen, out = set(), []
    for name in names:
        if not isinstance(name, str) or not name or os.path.isabs(name):
            raise InputError(f"output name {name!r} must be a non-empty path relative to the output directory")
        norm = os.path.normpath(name)
        if norm == "." or norm.split(os.sep)[0] == ".." or norm in seen:
            raise InputError(f"output name {name!r} must name one file inside the output directory, once")
        seen.add(norm)
        out.append((norm, os.path.join(out_dir, norm)))
    return out


def check_output_set(out_dir: str | os.PathLike, names, option: str = "--out") -> None:
    """Raise InputError unless every ``names`` (relative paths) can be (re)placed in ``out_dir``.

    ``out_dir`` must be an existing, writable directory. Each target must be absent or a
    writable regular file: a symbolic link, directory, device or FIFO where a result belongs is
    refused, and so is a read-only (0444) result file. Intermediate directories (``figures/``)
    must be directories if they exist. Call it before the work; :func:`write_output_set`
    checks again just before replacing.
    """
    out = os.fspath(out_dir)
    if not os.path.isdir(out):
        raise InputError(f"{option} {out!r} is not an existing directory")
    if not os.access(out, os.W_OK | os.X_OK):
        raise InputError(f"{option} {out!r} is not writable")
    for name, path in _set_paths(out, names):
        parent = os.path.dirname(path)
        if os.path.lexists(parent) and not os.path.isdir(parent):
            raise InputError(f"{option}: {os.path.dirname(name)!r} in {out!r} is not a directory (allowed: a "
                             "directory or nothing)")
        if os.path.isdir(parent) and not os.access(parent, os.W_OK | os.X_OK):
            raise InputError(f"{option}: directory {parent!r} is not writable")
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            continue
        if not stat.S_ISREG(st.st_mode):
            raise InputError(f"{option}: {path!r} is a {_kind_name(st.st_mode)}, not a result file; it is never "
                             "replaced (allowed: a regular file or nothing; remove it or choose another --out)")
        if _read_only(path, st):
            raise InputError(f"{option}: {path!r} is read-only and is never replaced (make it writable with "
                             "chmod u+w, or remove it)")


@contextlib.contextmanager
def output_lock(out_dir: str | os.PathLike, wait_s: float = LOCK_WAIT_S):
    """Hold an exclusive ``flock`` on the directory ``out_dir`` (its own descriptor: no lock file).

    Waits up to ``wait_s`` seconds for another holder, then raises InputError (one line). No-op
    where ``fcntl`` does not exist.
    """
    if fcntl is None:
        yield
        return
    fd = os.open(os.fspath(out_dir), os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    try:
        deadline = time.monotonic() + wait_s
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    raise InputError(f"another run is writing its results into {os.fspath(out_dir)!r} (waited "
                                     f"{wait_s:g} s for it): try again when it has finished") from None
                time.sleep(0.05)
        yield
    finally:
        os.close(fd)


@contextlib.contextmanager
def deferred_signals(signums=(signal.SIGINT, signal.SIGTERM)):
    """Hold SIGINT and SIGTERM while the body runs; deliver the first one received afterwards.

    Only in the main thread (elsewhere Python cannot set handlers; the body then runs as is).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    pending: list[int] = []
    old = {}
    for s in signums:
        old[s] = signal.getsignal(s)
        signal.signal(s, lambda signum, frame: pending.append(signum))
    try:
        yield
    finally:
        for s, handler in old.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)
        if pending:
            signal.raise_signal(pending[0])  # to the restored handler, in this thread (os.kill may pick another)


def _clean_stale(directory: str) -> None:
    """Remove staging directories of killed runs (older than ``STALE_S``)."""
    now = time.time()
    with contextlib.suppress(OSError):
        for entry in os.scandir(directory):
            if entry.name.startswith(STAGE_PREFIX) and entry.is_dir(follow_symlinks=False):
                with contextlib.suppress(OSError):
                    if now - entry.stat(follow_symlinks=False).st_mtime > STALE_S:
                        shutil.rmtree(entry.path, ignore_errors=True)


def _fsync_dir(directory: str) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(directory, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_output_set(out_dir: str | os.PathLike, files: dict[str, str | bytes], *, lock: bool = True,
                     wait_s: float = LOCK_WAIT_S) -> list[str]:
    """Write a command's whole set of outputs into ``out_dir``; return the paths written.

    ``files`` maps a path relative to ``out_dir`` (``"REPORT.md"``, ``"figures/fig4.png"``) to
    its content (``str``: UTF-8 text; ``bytes``: as is; render figures to bytes first).

    1. Everything is encoded and checked (:func:`check_output_set`: a directory, symbolic
       link, device, FIFO or read-only file where a result belongs is refused with InputError;
       nothing is written).
    2. Every file is staged (written and flushed) in a temporary directory ``.ehss-stage-*``
       inside its target's directory (same file system, so each rename is atomic).
    3. Under an exclusive lock on ``out_dir`` (:func:`output_lock`; a concurrent writer waits
       up to ``wait_s`` s, then InputError) and with SIGINT/SIGTERM deferred, every target is
       replaced (``os.replace``); the signal, if any, is delivered after the last one.

    A failure or interrupt before step 3 leaves every old file as it was; the staging
    directory is always removed (a killed run's is removed by the next write after
    ``STALE_S``). Permission bits of replaced files are kept; new files get 0666 & ~umask.
    """
    out = os.fspath(out_dir)
    payloads = {name: (data.encode("utf-8") if isinstance(data, str) else bytes(data)) for name, data in files.items()}
    targets = _set_paths(out, payloads)
    check_output_set(out, payloads)
    stage_dirs: dict[str, str] = {}
    staged: list[tuple[str, str]] = []
    try:
        for (name, target), payload in zip(targets, payloads.values()):
            parent = os.path.dirname(target)
            if parent not in stage_dirs:
                os.makedirs(parent, exist_ok=True)
                _clean_stale(parent)
                stage_dirs[parent] = tempfile.mkdtemp(prefix=STAGE_PREFIX, dir=parent)
            tmp = os.path.join(stage_dirs[parent], os.path.basename(target))
            with open(tmp, "wb") as fh:
                fh.write(payload)
                fh.flush()
                os.fsync(fh.fileno())
            os.chmod(tmp, _new_file_mode(target))
            staged.append((tmp, target))
        reraise_interrupt()  # a Ctrl-C/SIGTERM that a CasADi call swallowed: nothing is replaced
        with output_lock(out, wait_s) if lock else contextlib.nullcontext():
            with deferred_signals():
                check_output_set(out, payloads)  # nothing became a special file meanwhile
                for tmp, target in staged:
                    os.replace(tmp, target)
                for parent in stage_dirs:
                    _fsync_dir(parent)
    finally:
        for d in stage_dirs.values():
            shutil.rmtree(d, ignore_errors=True)
    return [target for _, target in staged]


def figure_bytes(fig, fmt: str = "png", **savefig_kwargs) -> bytes:
    """A matplotlib figure rendered to bytes (for :func:`write_output_set`), e.g.
    ``files["figures/x.png"] = figure_bytes(fig, dpi=110)``."""
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, **savefig_kwargs)
    return buf.getvalue()


# --------------------------------------------------------------------------- captured output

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


# --------------------------------------------------------------------------- signals and exit status

class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where a command would see Ctrl-C (exit 130, nothing half-written)."""


_RAISED: list = []
"""The interrupt the handlers of :func:`terminate_as_interrupt` raised last (until it is reported)."""


def _raise(exc: KeyboardInterrupt):
    _RAISED[:] = [exc]
    raise exc


def _raise_terminated(signum, frame):
    _raise(Terminated("terminated (SIGTERM)"))


def _raise_interrupt(signum, frame):
    _raise(KeyboardInterrupt())


def reraise_interrupt() -> None:
    """Raise again the Ctrl-C or SIGTERM this command received, if any.

    CasADi checks for signals inside its calls (CVODES's linear-solver setup, for one) and turns the
    KeyboardInterrupt into its own failure: CVODES returns CV_LSETUP_FAIL, the caller gets a
    RuntimeError. Code that takes a RuntimeError for an integrator failure calls this first, and so
    does the commit of a command's outputs: an interrupted run stops (exit 130) and writes nothing,
    instead of reporting a 'diverged' run or finishing as if nothing had happened.
    """
    if _RAISED:
        raise _RAISED.pop()


@contextlib.contextmanager
def terminate_as_interrupt():
    """While the body runs, SIGTERM raises :class:`Terminated` (a KeyboardInterrupt) like SIGINT,
    and both are remembered for :func:`reraise_interrupt`.

    Main thread only; the previous handlers are restored afterwards. A SIGINT that is ignored (a
    background job, a worker process) stays ignored. The outermost one forgets the remembered
    interrupt on entry and on exit, so it never fails a later write outside (a notebook); a nested one
    (``verify`` running ``optimize.main``) leaves what the outer body has remembered alone.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    outermost = signal.getsignal(signal.SIGTERM) is not _raise_terminated
    if outermost:
        _RAISED.clear()
    old = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    signal.signal(signal.SIGTERM, _raise_terminated)
    if old[signal.SIGINT] is signal.default_int_handler:
        signal.signal(signal.SIGINT, _raise_interrupt)
    try:
        yield
    finally:
        if outermost:
            _RAISED.clear()
        for s, handler in old.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)


def ignore_interrupts() -> None:
    """Initializer of worker processes: ignore SIGINT (Ctrl-C reaches the whole process group;
    the parent alone reports it in one line) and take SIGTERM's default action."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)


_ON_INTERRUPT: list = []
"""Cleanups run by :func:`run_guarded` on Ctrl-C/SIGTERM before it reports (e.g. kill worker pools)."""


def on_interrupt(fn):
    """Register ``fn()`` to run when a command is interrupted (before its one-line message)."""
    _ON_INTERRUPT.append(fn)
    return fn


def run_interrupt_cleanups() -> None:
    """Run (and forget) the registered cleanups; their own failures are ignored."""
    while _ON_INTERRUPT:
        fn = _ON_INTERRUPT.pop()
        with contextlib.suppress(Exception):
            fn()


def _quiet_broken_pool_thread() -> None:
    """Silence one known race of CPython's pool manager thread: when the workers of a pool whose pending
    futures the interrupted ``map`` has already cancelled are killed, ``terminate_broken`` sets an
    exception on those cancelled futures and the thread dies with ``InvalidStateError`` (a traceback
    on stderr, not one line). Every other thread exception is reported as before."""
    import concurrent.futures
    import threading

    previous = threading.excepthook
    if getattr(previous, "_ehss_quiet", False):
        return

    def hook(args) -> None:
        if isinstance(args.exc_value, concurrent.futures.InvalidStateError):
            return
        previous(args)

    hook._ehss_quiet = True
    threading.excepthook = hook


def worker_pool(workers: int, registry: dict | None = None):
    """A ``ProcessPoolExecutor`` of ``workers`` forked processes that ignore SIGINT
    (:func:`ignore_interrupts`); on an interrupt of the command its workers are terminated at once
    (a chunk is one long C call that no signal would cut short) and it is dropped from ``registry``."""
    import concurrent.futures
    import multiprocessing

    pool = concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("fork"),
                                                  initializer=ignore_interrupts)

    def terminate() -> None:
        if registry is not None and registry.get(workers) is pool:
            del registry[workers]
        _quiet_broken_pool_thread()
        procs = list((getattr(pool, "_processes", None) or {}).values())
        for proc in procs:
            with contextlib.suppress(Exception):
                proc.terminate()
        for proc in procs:  # a worker stuck before its initializer (fork beside threads) gets SIGKILL
            with contextlib.suppress(Exception):
                proc.join(1.0)
                if proc.exitcode is None:
                    proc.kill()
        pool.shutdown(wait=True, cancel_futures=True)  # all workers are dead: returns at once

    on_interrupt(terminate)
    return pool


def interrupt_message(exc: BaseException, interrupted: str = "interrupted") -> str:
    """``interrupted`` for Ctrl-C, ``terminated (SIGTERM)`` plus the rest of it for SIGTERM."""
    if isinstance(exc, Terminated):
        rest = interrupted[len("interrupted"):] if interrupted.startswith("interrupted") else f" ({interrupted})"
        return "terminated (SIGTERM)" + rest
    return interrupted


def run_guarded(prog: str, body, debug: bool = False, interrupted: str = "interrupted") -> int:
    """Run ``body()`` as a command's main work and return its exit status.

    0 when it returns; 2 for :class:`ehss_sym.errors.InputError` (one line
    ``<prog>: error: ...``); 130 on Ctrl-C or SIGTERM (one line; SIGTERM is turned into
    :class:`Terminated` while the body runs); 1 for anything else (one line, a traceback only
    with ``debug``).
    """
    import traceback

    try:
        with terminate_as_interrupt():
            body()
            reraise_interrupt()
    except InputError as exc:
        print(f"{prog}: error: {one_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        _RAISED.clear()
        run_interrupt_cleanups()
        print(f"{prog}: error: {interrupt_message(exc, interrupted)}", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - the command's last line of defence
        if debug:
            traceback.print_exc(file=sys.stderr)
        print(f"{prog}: internal error: {type(exc).__name__}: {one_line(exc)[:300]}", file=sys.stderr)
        return 1
    return 0
