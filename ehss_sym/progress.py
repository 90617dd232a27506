"""One progress helper for long runs (tuning, verify, Monte Carlo, limit).

``progress(iterable_or_total, desc, quiet)`` shows

- on a terminal: a tqdm bar with elapsed time and an estimate of the time left (tqdm optional);
- when the stream is not a terminal (a log file, CI): a plain line now and then,
  ``desc: 40/200 (20 %), 12.3 s elapsed, about 49 s left``, at most every ``interval_s`` seconds,
  plus the first and the last;
- nothing with ``quiet``.

It writes to stderr by default, so stdout stays clean for results (``--json -``). Use it as an
iterable wrapper (``for x in progress(items, "starts", quiet)``) or, with a total, as a context
manager with ``update(n)``::

    with progress(200, "runs", quiet) as bar:
        for chunk in chunks:
            ...
            bar.update(len(chunk))
"""
from __future__ import annotations

import sys
import time

PLAIN_INTERVAL_S = 10.0
"""Seconds between two plain progress lines (not a terminal)."""


def _is_tty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def _fmt_s(seconds: float) -> str:
    return f"{seconds:.1f} s" if seconds < 100 else f"{seconds / 60:.1f} min"


class PlainProgress:
    """Occasional plain lines ``desc: k/n (p %), elapsed, about ... left`` (see module docstring)."""

    def __init__(self, iterable=None, total: int | None = None, desc: str = "", stream=None,
                 interval_s: float = PLAIN_INTERVAL_S, clock=time.monotonic):
        self.iterable, self.total, self.desc = iterable, total, desc
        self.stream = sys.stderr if stream is None else stream
        self.interval_s, self.clock = interval_s, clock
        self.n = 0
        self.start = clock()
        self._last = None

    def line(self) -> str:
        elapsed = self.clock() - self.start
        text = f"{self.desc}: {self.n}" if self.desc else f"{self.n}"
        if self.total:
            text += f"/{self.total} ({100.0 * self.n / self.total:.0f} %)"
        text += f", {_fmt_s(elapsed)} elapsed"
        if self.total and 0 < self.n < self.total:
            text += f", about {_fmt_s(elapsed * (self.total - self.n) / self.n)} left"
        return text

    def _say(self) -> None:
        print(self.line(), file=self.stream, flush=True)
        self._last = self.clock()

    def update(self, n: int = 1) -> None:
        self.n += n
        done = self.total is not None and self.n >= self.total
        if self._last is None or done or self.clock() - self._last >= self.interval_s:
            self._say()

    def close(self) -> None:
        if self._last is None or (self.total is None and self.n):
            self._say()

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update(1)
        self.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class NoProgress:
    """Silent stand-in (``quiet``): iterates and ignores updates."""

    def __init__(self, iterable=None):
        self.iterable = iterable
        self.n = 0

    def update(self, n: int = 1) -> None:
        self.n += n

    def close(self) -> None:
        pass

    def __iter__(self):
        return iter(self.iterable)

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass


def progress(iterable_or_total, desc: str = "", quiet: bool = False, stream=None, total: int | None = None):
    """A progress display for ``iterable_or_total`` (an iterable, or the number of steps for ``update``).

    tqdm bar on a terminal (if tqdm is installed), plain occasional lines otherwise, nothing when
    ``quiet``. ``stream`` defaults to stderr; ``total`` gives the length of an iterable without one.
    """
    if isinstance(iterable_or_total, int) and not isinstance(iterable_or_total, bool):
        iterable, total = None, iterable_or_total
    else:
        iterable = iterable_or_total
        if total is None and hasattr(iterable, "__len__"):
            total = len(iterable)
    if quiet:
        return NoProgress(iterable)
    stream = sys.stderr if stream is None else stream
    if _is_tty(stream):
        try:
            from tqdm import tqdm
        except ImportError:
            tqdm = None
        if tqdm is not None:
            return tqdm(iterable, total=total, desc=desc, file=stream, dynamic_ncols=True,
                        bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}]" if total else None)
    return PlainProgress(iterable, total, desc, stream)


__all__ = ["NoProgress", "PlainProgress", "PrintLog", "progress"]


class PrintLog:
    """A command's log lines to stdout or stderr (``None``: quiet, as with ``--quiet``); picklable, so
    worker processes print too."""

    def __init__(self, stream: str | None = "stdout"):
        self.stream = stream

    def __call__(self, msg: str) -> None:
        if self.stream is not None:
            print(msg, file=sys.stderr if self.stream == "stderr" else sys.stdout, flush=True)
