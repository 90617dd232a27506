"""ehss_sym.progress: a tqdm bar on a terminal, occasional plain lines otherwise, nothing when quiet."""
from __future__ import annotations

import io
import sys

import pytest

from ehss_sym.progress import NoProgress, PlainProgress, progress


class FakeClock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


class TTY(io.StringIO):
    def isatty(self):
        return True


def test_quiet_writes_nothing_and_still_iterates():
    out = io.StringIO()
    assert list(progress(range(5), "x", quiet=True, stream=out)) == [0, 1, 2, 3, 4]
    with progress(10, "x", quiet=True, stream=out) as bar:
        bar.update(10)
    assert out.getvalue() == "" and isinstance(bar, NoProgress)


def test_plain_lines_when_not_a_terminal_with_elapsed_and_estimate():
    """First update, then at most every interval (10 s of a fake clock), then the last: 3 lines for
    100 steps of 0.25 s with the interval reached once at step 41 (10.25 s)."""
    out, clock = io.StringIO(), FakeClock()
    bar = PlainProgress(total=100, desc="runs", stream=out, interval_s=10.0, clock=clock)
    for _ in range(100):
        clock.t += 0.25
        bar.update(1)
    bar.close()
    lines = out.getvalue().splitlines()
    assert lines[0] == "runs: 1/100 (1 %), 0.2 s elapsed, about 24.8 s left"
    assert lines[1] == "runs: 41/100 (41 %), 10.2 s elapsed, about 14.8 s left"
    assert lines[-1] == "runs: 100/100 (100 %), 25.0 s elapsed"
    assert len(lines) == 4  # 1, 41, 81, 100


def test_progress_picks_plain_off_a_terminal_and_tqdm_on_one():
    assert isinstance(progress(3, "a", stream=io.StringIO()), PlainProgress)
    pytest.importorskip("tqdm")
    out = TTY()
    for _ in progress(range(3), "bar", stream=out):
        pass
    text = out.getvalue()
    assert "bar" in text and "3/3" in text and "<" in text  # elapsed<remaining


def test_progress_without_tqdm_falls_back_to_plain_lines(monkeypatch):
    monkeypatch.setitem(sys.modules, "tqdm", None)
    out = TTY()
    assert list(progress([1, 2], "b", stream=out)) == [1, 2]
    assert out.getvalue().splitlines()[-1].startswith("b: 2/2 (100 %)")
