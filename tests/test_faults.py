"""Faults and misuse (issue 11): every case that once broke a promise, kept as a regression test.

The promises (docs/GUARANTEES.md): bad input gives exit 2 and ONE line naming the problem and the
allowed values, checked before any work, nothing written; Ctrl-C and SIGTERM give exit 130 and one
line with nothing half-written; a command's outputs are one set, replaced together under a lock;
special files (devices, FIFOs, /dev/stdout) are written in place, never replaced; a damaged cached
kernel is rebuilt, never loaded; no NaN is ever a number. The truths: the file system (file types,
bytes, inodes), exit statuses and stderr line counts, and the same kernel in CasADi's VM.

Most commands run in-process (``main(argv)``); a few cases need a real process (signals to a
process group, ``/dev/stdout`` into a pipe).
"""
from __future__ import annotations

import json
import math
import os
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from ehss_sym import cli
from ehss_sym import io as eio
from ehss_sym import fastpath
from ehss_sym.batch import batch_metrics
from ehss_sym.errors import InputError
from ehss_sym.fastpath import STATS, KernelSpec, kernel, vm_kernel
from ehss_sym.simulation import loop_config, resolve_scenario, simulate

ROOT = Path(__file__).resolve().parents[1]
HAVE_CC = fastpath.find_compiler() is not None
FAST = ["--controller", "pd", "--horizon", "0.01", "--integrator", "rk"]


def run_cli(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_error_line(err: str, *words) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for w in words:
        assert w in lines[0], (w, lines[0])
    return lines[0]


def no_nan(text: str):
    def refuse(name):
        raise AssertionError(f"JSON holds {name}")
    return json.loads(text, parse_constant=refuse)


def env_for_subprocess(**extra) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg", **extra)
    env.pop("EHSS_DEBUG", None)
    return env


# ============================================================ 1. special files and read-only targets

def test_json_onto_dev_null_keeps_the_device(capsys):
    """`--json /dev/null` (as root this replaced the device node with a regular file)."""
    before = os.stat("/dev/null")
    code, out, err = run_cli(capsys, *FAST, "--json", "/dev/null", "--quiet")
    assert code == 0, err
    after = os.stat("/dev/null")
    assert stat.S_ISCHR(after.st_mode) and after.st_ino == before.st_ino and after.st_rdev == before.st_rdev


def test_json_into_a_fifo_is_written_in_place(tmp_path, capsys):
    """A FIFO receives the JSON through the pipe and stays a FIFO (it used to be replaced: its reader hung)."""
    fifo = tmp_path / "pipe.json"
    os.mkfifo(fifo)
    got = {}

    def reader():
        with open(fifo, "rb") as fh:
            got["data"] = fh.read()

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    code, _, err = run_cli(capsys, *FAST, "--json", fifo, "--quiet")
    t.join(30)
    assert code == 0, err
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert no_nan(got["data"].decode())["status"] == "ok"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pipe.json"]


def test_json_to_proc_self_fd_writes_the_descriptor(capsys):
    r, w = os.pipe()
    try:
        code, _, err = run_cli(capsys, *FAST, "--json", f"/proc/self/fd/{w}", "--quiet")
        os.close(w)
        w = None
        assert code == 0, err
        with os.fdopen(r, "rb") as fh:
            r = None
            assert no_nan(fh.read().decode())["status"] == "ok"
    finally:
        for fd in (r, w):
            if fd is not None:
                os.close(fd)


def test_json_to_dev_stdout_into_a_pipe(tmp_path):
    """`--json /dev/stdout | ...` used to exit 1 (FileNotFoundError); the summary goes to stderr."""
    proc = subprocess.run([sys.executable, "-m", "ehss_sym.simulate", *FAST, "--json", "/dev/stdout"],
                          capture_output=True, text=True, cwd=tmp_path, env=env_for_subprocess(), timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert no_nan(proc.stdout)["status"] == "ok"
    assert "status: ok" in proc.stderr
    assert list(tmp_path.iterdir()) == []


def test_read_only_result_is_refused_before_any_work(tmp_path, capsys, monkeypatch):
    """Decision: a 0444 result file is never replaced: exit 2, one line, the file unchanged."""
    import ehss_sym.simulation as simulation

    target = tmp_path / "keep.json"
    target.write_text("mine\n")
    os.chmod(target, 0o444)
    monkeypatch.setattr(simulation, "simulate", lambda **kw: pytest.fail("simulated despite bad output"))
    code, out, err = run_cli(capsys, *FAST, "--json", target)
    assert code == 2
    one_error_line(err, "read-only", "chmod")
    assert target.read_text() == "mine\n" and stat.S_IMODE(target.stat().st_mode) == 0o444


@pytest.mark.parametrize("kind", ["directory", "socket"])
def test_json_onto_a_directory_or_socket_is_refused(kind, tmp_path, capsys):
    import socket

    target = tmp_path / "x.json"
    sock = None
    if kind == "directory":
        target.mkdir()
    else:
        sock = socket.socket(socket.AF_UNIX)
        sock.bind(str(target))
    try:
        code, _, err = run_cli(capsys, *FAST, "--json", target)
        assert code == 2
        one_error_line(err, "--json", kind)
        assert target.exists()
    finally:
        if sock is not None:
            sock.close()


def test_symlinked_single_file_is_written_through(tmp_path, capsys):
    """Decision: `--json link` replaces the regular file the link points to; the link stays a link."""
    real, link = tmp_path / "real.json", tmp_path / "link.json"
    real.write_text("old\n")
    link.symlink_to(real)
    code, _, err = run_cli(capsys, *FAST, "--json", link, "--quiet")
    assert code == 0, err
    assert link.is_symlink() and no_nan(real.read_text())["status"] == "ok"


# ============================================================ output sets (items 1 and 6)

SET = {"a.txt": "new a\n", "b.json": '{"new": true}\n', "figures/c.png": b"\x89PNG new"}


def seed_old(out: Path) -> None:
    (out / "figures").mkdir(exist_ok=True)
    for name in SET:
        (out / name).write_bytes(b"old " + name.encode())


def assert_old(out: Path) -> None:
    for name in SET:
        assert (out / name).read_bytes() == b"old " + name.encode(), name


def assert_new(out: Path) -> None:
    for name, data in SET.items():
        assert (out / name).read_bytes() == (data.encode() if isinstance(data, str) else data), name


def assert_no_debris(out: Path) -> None:
    debris = [p for p in out.rglob("*") if p.name.startswith(".")]
    assert debris == [], debris


def test_output_set_replaces_everything_and_leaves_no_debris(tmp_path):
    seed_old(tmp_path)
    os.chmod(tmp_path / "a.txt", 0o640)
    paths = eio.write_output_set(tmp_path, SET)
    assert paths == [str(tmp_path / n) for n in SET]
    assert_new(tmp_path)
    assert stat.S_IMODE((tmp_path / "a.txt").stat().st_mode) == 0o640
    assert_no_debris(tmp_path)


@pytest.mark.parametrize("kind", ["symlink", "fifo", "directory", "read-only"])
def test_output_set_refuses_special_or_read_only_members_and_writes_nothing(kind, tmp_path):
    seed_old(tmp_path)
    victim = tmp_path / "b.json"
    victim.unlink()
    if kind == "symlink":
        (tmp_path / "elsewhere").write_text("target\n")
        victim.symlink_to(tmp_path / "elsewhere")
    elif kind == "fifo":
        os.mkfifo(victim)
    elif kind == "directory":
        victim.mkdir()
    else:
        victim.write_bytes(b"old b.json")
        os.chmod(victim, 0o444)
    with pytest.raises(InputError, match="never replaced"):
        eio.write_output_set(tmp_path, SET)
    for name in ("a.txt", "figures/c.png"):
        assert (tmp_path / name).read_bytes() == b"old " + name.encode()
    if kind == "symlink":
        assert victim.is_symlink() and (tmp_path / "elsewhere").read_text() == "target\n"
    assert_no_debris(tmp_path)


def test_failure_while_staging_leaves_the_old_set(tmp_path, monkeypatch):
    seed_old(tmp_path)
    real_fsync, calls = os.fsync, []

    def fsync(fd):
        calls.append(fd)
        if len(calls) == 2:
            raise OSError("disk full")
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    with pytest.raises(OSError, match="disk full"):
        eio.write_output_set(tmp_path, SET)
    monkeypatch.undo()
    assert_old(tmp_path)
    assert_no_debris(tmp_path)


def test_sigint_during_the_replace_phase_is_deferred_until_the_set_is_complete(tmp_path, monkeypatch):
    """A SIGINT arriving between two renames: every file is replaced, THEN KeyboardInterrupt."""
    seed_old(tmp_path)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # an ignored SIGINT stays ignored
    real_replace, n = os.replace, []

    def replace(src, dst):
        n.append(dst)
        if len(n) == 1:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)  # the handler would run here if it were not deferred
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(KeyboardInterrupt):
        eio.write_output_set(tmp_path, SET)
    monkeypatch.undo()
    assert len(n) == len(SET)
    assert_new(tmp_path)
    assert_no_debris(tmp_path)


def test_second_writer_waits_for_the_lock_or_refuses_in_one_line(tmp_path):
    """Decision: a concurrent writer into the same directory waits (up to wait_s), then InputError."""
    seed_old(tmp_path)
    with eio.output_lock(tmp_path):
        t0 = time.monotonic()
        with pytest.raises(InputError, match="another run is writing"):
            eio.write_output_set(tmp_path, SET, wait_s=0.3)
        assert time.monotonic() - t0 >= 0.3
    assert_old(tmp_path)

    def hold():
        with eio.output_lock(tmp_path):
            time.sleep(0.5)

    t = threading.Thread(target=hold)
    t.start()
    time.sleep(0.1)
    t0 = time.monotonic()
    eio.write_output_set(tmp_path, SET, wait_s=10)
    assert time.monotonic() - t0 >= 0.3  # it waited for the holder
    t.join()
    assert_new(tmp_path)


def _writer(out: str, tag: str, n: int) -> None:
    names = ("tuned_gains.json", "tuned_gains.csv", "tuned_gains.md", "tuned_gains.tex")
    for k in range(n):
        eio.write_output_set(out, {name: f"{tag} {k}\n" * 200 for name in names})


def test_two_concurrent_processes_never_leave_a_mixed_set(tmp_path):
    import multiprocessing

    ctx = multiprocessing.get_context("fork")
    procs = [ctx.Process(target=_writer, args=(str(tmp_path), tag, 40)) for tag in ("A", "B")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    contents = {p.read_text() for p in tmp_path.iterdir()}
    assert len(contents) == 1  # all four from the same write of the same process
    assert_no_debris(tmp_path)


def test_figure_bytes_is_a_png():
    from matplotlib.figure import Figure

    fig = Figure()
    fig.subplots().plot([0, 1], [1, 0])
    assert eio.figure_bytes(fig, dpi=50)[:8] == b"\x89PNG\r\n\x1a\n"


def test_stale_staging_directories_of_killed_runs_are_removed(tmp_path):
    stale = tmp_path / (eio.STAGE_PREFIX + "killed")
    fresh = tmp_path / (eio.STAGE_PREFIX + "running")
    for d in (stale, fresh):
        d.mkdir()
        (d / "x").write_text("half\n")
    old = time.time() - eio.STALE_S - 60
    os.utime(stale, (old, old))
    eio.write_output_set(tmp_path, {"r.txt": "x"})
    assert not stale.exists() and fresh.exists()


def test_tuned_tables_are_one_set(tmp_path, monkeypatch):
    """tables.write_tables goes through the one set writer (a second concurrent run waits)."""
    from tuning import tables

    calls = []
    monkeypatch.setattr(tables, "write_output_set", lambda out, files: calls.append((out, sorted(files))) or [])
    report = {"settings": {"controllers": [], "scenario": "paper", "mode": "sampled", "integrator": "rk",
                           "substeps": 8, "horizon_s": 1.0, "runs": 1, "seed": 0, "sets": ["tuned"]},
              "stroke_bound_mm": 34.1, "flags": [], "gain_sets": []}
    tables.write_tables(report, str(tmp_path))
    assert calls == [(str(tmp_path), sorted(tables.TABLE_FILES))]


# ============================================================ 2. the kernel cache

@pytest.fixture
def fresh_cache(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    monkeypatch.setenv(fastpath.CACHE_ENV, str(cache))
    monkeypatch.setattr(fastpath, "_SAID", set())
    kernel.cache_clear()
    yield cache
    kernel.cache_clear()


def small_spec(**params) -> KernelSpec:
    sc = resolve_scenario("paper", 0.01)
    if params:
        from ehss_sym.scenario import with_overrides

        sc = with_overrides(sc, params)
    return KernelSpec(sc, loop_config(sc, "pd", "sampled", "rk", 4), "metrics")


def stats_of(f, g=(2.0, 0.06)) -> np.ndarray:
    return np.array(f(list(g))).ravel()


def build_only(sp: KernelSpec) -> Path:
    """Compile into the cache WITHOUT loading: a library loaded in this process must never be damaged in
    place (the process would get SIGBUS itself, as the issue's later runs did)."""
    return fastpath.build_shared(sp.label, fastpath.kernel_source(sp))


def replace_bytes(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".new")
    tmp.write_bytes(data)
    os.replace(tmp, path)


needs_cc = pytest.mark.skipif(not HAVE_CC, reason="no C compiler: nothing is cached")


@needs_cc
def test_truncated_kernel_is_rebuilt_not_loaded(fresh_cache, capsys):
    """The issue's SIGBUS: a .so truncated to 4096 bytes. It is detected before loading and rebuilt."""
    sp = small_spec()
    ref = stats_of(vm_kernel(sp))
    so = build_only(sp)
    with open(so, "r+b") as fh:
        fh.truncate(4096)
    c0 = STATS.compiles
    np.testing.assert_allclose(stats_of(kernel(sp)), ref, rtol=1e-10, atol=1e-12)
    assert STATS.compiles == c0 + 1
    one_error_line(capsys.readouterr().err, "failed verification", "size")
    assert fastpath.verify_cached(so, fastpath.source_key(fastpath.kernel_source(sp), fastpath.find_compiler())) is None


def test_truncated_kernel_in_a_fresh_process_gives_no_sigbus(tmp_path):
    """End to end: fill a cache, truncate the .so, run again in a new process: exit 0, one line."""
    if not HAVE_CC:
        pytest.skip("no C compiler")
    env = env_for_subprocess(EHSS_CACHE_DIR=str(tmp_path / "cache"))
    code = ("from ehss_sym.batch import batch_metrics; "
            "r = batch_metrics('paper', 'pd', [[2.0, 0.06]], horizon=0.01, threads=1); print(r.mae_mm[0])")
    first = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stderr
    so = next((tmp_path / "cache").glob("*.so"))
    with open(so, "r+b") as fh:
        fh.truncate(4096)
    second = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stderr  # was -7 (SIGBUS, exit 135)
    assert second.stdout == first.stdout
    one_error_line(second.stderr, "failed verification")


@needs_cc
@pytest.mark.parametrize("copy_digest", [False, True])
def test_a_valid_kernel_of_another_key_is_not_used(fresh_cache, capsys, copy_digest):
    """Same label, other scenario (m = 8): its .so under this key's name gave 490.88 instead of 490.74 mm."""
    mine, other = small_spec(), small_spec(m=8.0)
    assert mine.label == other.label
    ref = stats_of(vm_kernel(mine))
    so_mine, so_other = build_only(mine), build_only(other)
    assert so_mine != so_other
    assert not np.allclose(stats_of(vm_kernel(other)), ref)
    replace_bytes(so_mine, so_other.read_bytes())
    if copy_digest:
        replace_bytes(fastpath.digest_path(so_mine), fastpath.digest_path(so_other).read_bytes())
    np.testing.assert_allclose(stats_of(kernel(mine)), ref, rtol=1e-10, atol=1e-12)
    one_error_line(capsys.readouterr().err, "failed verification")


@needs_cc
def test_a_kernel_that_verifies_but_does_not_load_is_named_and_rebuilt(fresh_cache, capsys):
    sp = small_spec()
    ref = stats_of(vm_kernel(sp))
    so = build_only(sp)
    key = fastpath.source_key(fastpath.kernel_source(sp), fastpath.find_compiler())
    junk = b"not an ELF file" * 100
    replace_bytes(so, junk)
    replace_bytes(fastpath.digest_path(so), f"sha256 {fastpath.kernel_digest(key, junk)} size {len(junk)} key {key}\n"
                  .encode())
    np.testing.assert_allclose(stats_of(kernel(sp)), ref, rtol=1e-10, atol=1e-12)
    one_error_line(capsys.readouterr().err, "loading cached kernel", "rebuilding")


@needs_cc
def test_stale_compile_temporaries_are_cleaned(fresh_cache):
    fresh_cache.mkdir(parents=True)
    old = time.time() - fastpath.STALE_TMP_S - 60
    stale = [fresh_cache / ".ehss_x-abc.c", fresh_cache / ".ehss_x-abc.so.tmp", fresh_cache / ".ehss_x-abc.sha256.tmp"]
    for p in stale:
        p.write_text("half")
        os.utime(p, (old, old))
    recent = fresh_cache / ".ehss_y-def.c"
    recent.write_text("another process is compiling this")
    kernel(small_spec())
    assert not any(p.exists() for p in stale) and recent.exists()


# ============================================================ 3. tuning with CVODES

def test_optimize_has_no_cvodes_tuning_integrator(tmp_path, capsys):
    """`--integrator cvodes` failed wherever gcc exists (CasADi cannot JIT a CVODES node). The tuner's
    global phase runs batches through the compiled RK4 kernels, so the option is gone: every winner is
    checked with CVODES at rtol 1e-10 instead. Asking for it is bad input: exit 2, one line."""
    from tuning import optimize

    code = optimize.main(["--integrator", "cvodes", "--controller", "pd", "--out", str(tmp_path), "--quiet"])
    assert code == 2
    one_error_line(capsys.readouterr().err, "optimize: error:", "--integrator")
    assert list(tmp_path.iterdir()) == []


# ============================================================ 5, 6. verify: where it writes, one set, interrupts

def stub_verify(monkeypatch, fig6=None):
    """verify.run's stages replaced by cheap stand-ins that write figures where they are told."""
    from tuning import verify

    def fake_fig(runs, path, *a, **k):
        Path(path).write_bytes(b"\x89PNG fake " + os.path.basename(path).encode())

    report = {"settings": {"scenario": "paper", "mode": "sampled", "integrator": "rk", "horizon_s": 1.0,
                           "controllers": ["pd", "adrc"]}, "gain_sets": []}
    monkeypatch.setattr(verify, "load_tuned", lambda *a: (report, {}))
    monkeypatch.setattr(verify, "gain_set_runs", lambda sc, sets: ({}, {}))
    monkeypatch.setattr(verify, "table2_runs", lambda sc: {})
    monkeypatch.setattr(verify, "b0_scan", lambda sc, b: [])
    monkeypatch.setattr(verify, "ziegler_nichols", lambda sc: {})
    monkeypatch.setattr(verify, "landscape_grid", lambda sc, a, b: {"w_o": [1.0], "w_c": [1.0], "mae_mm": [[1.0]],
                                                                   "status": [["ok"]]})
    monkeypatch.setattr(verify, "explanatory", lambda name, h: ({}, {}))
    monkeypatch.setattr(verify, "claims", lambda *a: [])
    monkeypatch.setattr(verify, "plant_input_gains", lambda sc: {})
    monkeypatch.setattr(verify, "run_robustness", lambda *a: (
        {"settings": {}, "gain_sets": [], "target_fraction_ok": 0.99},
        {name: b"new " + name.encode() for name in verify.ROBUSTNESS_FILES}))
    monkeypatch.setattr(verify.report_extra, "hypotheses_section", lambda *a: {})
    monkeypatch.setattr(verify.report_extra, "extra_claim_rows", lambda *a: [])
    monkeypatch.setattr(verify, "render_report", lambda v: "new report\n")
    for name in ("fig4_eso", "fig5_tracking"):
        monkeypatch.setattr(verify.figures, name, fake_fig)
    monkeypatch.setattr(verify.figures, "landscape", lambda w_o, w_c, mae, status, marks, path, title:
                        fake_fig(None, path))
    monkeypatch.setattr(verify.figures, "fig6_error", fig6 or fake_fig)
    return verify


def seed_results(out: Path) -> dict:
    from tuning import verify

    (out / "figures").mkdir(parents=True, exist_ok=True)
    old = {}
    for name in verify.OUTPUTS:
        (out / name).write_bytes(b"old " + name.encode())
        old[name] = b"old " + name.encode()
    return old


def test_quick_without_out_never_writes_over_results(tmp_path, monkeypatch, capsys):
    """The README's smoke test overwrote results/ with a 1 s, 2-start tuning."""
    verify = stub_verify(monkeypatch)
    monkeypatch.chdir(tmp_path)
    old = seed_results(tmp_path / "results")
    assert verify.main(["--quick"]) == 0
    out = capsys.readouterr().out
    for name, data in old.items():
        assert (tmp_path / "results" / name).read_bytes() == data
    where = Path(out.split("writing into ", 1)[1].split()[0])
    assert where != tmp_path / "results" and (where / "REPORT.md").read_text() == "new report\n"
    assert (where / "figures" / "fig4_eso.png").read_bytes().startswith(b"\x89PNG fake")


def test_interrupt_during_the_figure_stage_replaces_nothing(tmp_path, monkeypatch, capsys):
    """SIGINT in the figure stage left three figures new and REPORT.md/verification.json old."""
    def interrupted(*a, **k):
        raise KeyboardInterrupt

    verify = stub_verify(monkeypatch, fig6=interrupted)
    old = seed_results(tmp_path)
    assert verify.main(["--quick", "--quiet", "--out", str(tmp_path)]) == 130
    one_error_line(capsys.readouterr().err, "verify: error: interrupted")
    for name, data in old.items():
        assert (tmp_path / name).read_bytes() == data, name
    assert_no_debris(tmp_path)


def test_figure_stage_completes_into_one_new_set(tmp_path, monkeypatch, capsys):
    verify = stub_verify(monkeypatch)
    seed_results(tmp_path)
    assert verify.main(["--quick", "--quiet", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "REPORT.md").read_text() == "new report\n"
    for f in verify.FIGURES:
        assert (tmp_path / "figures" / f).read_bytes() == b"\x89PNG fake " + f.encode()
    assert_no_debris(tmp_path)


@pytest.mark.parametrize("code, words", [(130, ["interrupted"]), (2, ["tuning", "--horizon"]),
                                         (1, ["tuning failed"])])
def test_verify_tuning_stage_status_is_passed_on_in_one_line(code, words, tmp_path, monkeypatch, capsys):
    """SIGINT during verify's tuning stage exited 1 (RuntimeError: ... status 130)."""
    from tuning import verify

    def fake_optimize(argv):
        messages = {130: "interrupted, nothing written", 2: "--horizon: bad", 1: "internal error: boom"}
        print(f"optimize: error: {messages[code]}", file=sys.stderr)
        return code

    monkeypatch.setattr(verify.optimize, "main", fake_optimize)
    old = seed_results(tmp_path)
    assert verify.main(["--quick", "--quiet", "--out", str(tmp_path)]) == code
    one_error_line(capsys.readouterr().err, "verify:", *words)
    for name, data in old.items():
        assert (tmp_path / name).read_bytes() == data


@pytest.mark.parametrize("content", [b"\xff\xfe\x00garbage", b'{"settings": {"scenario": "pa', b'{"settings": {}}',
                                     b'{"settings": {}, "gain_sets": [{"controller": "pd", "label": "tuned", '
                                     b'"gains": {"Kp": "x"}}]}', b"[1, 2]"])
def test_verify_with_a_corrupt_tuned_gains_json_is_bad_input(content, tmp_path, monkeypatch, capsys):
    """UnicodeDecodeError, JSONDecodeError, KeyError before: now exit 2, one line, before any work."""
    from tuning import verify

    monkeypatch.setattr(verify, "run", lambda *a: pytest.fail("worked despite bad input"))
    (tmp_path / "tuned_gains.json").write_bytes(content)
    assert verify.main(["--quiet", "--out", str(tmp_path)]) == 2
    one_error_line(capsys.readouterr().err, "tuned_gains.json", "tuning.optimize")
    assert (tmp_path / "tuned_gains.json").read_bytes() == content


# ============================================================ 7. exit 1 where the input is bad or the run valid

def test_optimize_where_the_paper_gains_blow_up_reports_and_exits_0(tmp_path, capsys):
    """beta = 1e300: simulate says diverged; optimize died with LinAlgError."""
    from tuning import optimize

    sc = tmp_path / "stiff.toml"
    sc.write_text("beta = 1e300\n")
    out = tmp_path / "out"
    out.mkdir()
    r = cli.main(["--scenario", str(sc), "--controller", "pd", "--horizon", "0.1", "--integrator", "rk", "--quiet"])
    assert r == 0
    code = optimize.main(["--scenario", str(sc), "--controller", "pd", "--horizon", "0.1", "--starts", "2",
                          "--evals", "40", "--max-iter", "3", "--sets", "tuned", "--out", str(out), "--quiet"])
    assert code == 0, capsys.readouterr().err
    report = no_nan((out / "tuned_gains.json").read_text())
    paper = next(s for s in report["gain_sets"] if s["label"] == "paper")
    assert paper["status"] == "diverged" and paper["spectral_radius"] is None


@pytest.mark.parametrize("argv, words", [
    (["--seed", "-1"], ["--seed", ">= 0 and <= 4294967295"]),
    (["--seed", str(2**32)], ["--seed"]),
    (["--seed", "1.5"], ["--seed", "not an integer"]),
    (["--substeps", "99999999999999999999"], ["--substeps", "<= 1000"]),
    (["--max-iter", "0"], ["--max-iter"]),
    (["--max-iter", "10001"], ["--max-iter", "10000"]),
    (["--starts", "100000"], ["--starts"]),
    (["--horizon", "1e9"], ["samples", "at most"]),
    (["--horizon", "100", "--substeps", "1000"], ["RK4 steps"]),
])
def test_optimize_bad_numbers_exit_2_before_any_work(argv, words, tmp_path, capsys):
    from tuning import optimize

    t0 = time.perf_counter()
    assert optimize.main(argv + ["--out", str(tmp_path), "--quiet"]) == 2
    assert time.perf_counter() - t0 < 5
    one_error_line(capsys.readouterr().err, "optimize: error:", *words)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv, words", [(["--repeat", "0"], ["--repeat"]), (["--scipy-repeat", "-1"], ["--scipy"]),
                                         (["--repeat", "x"], ["--repeat"])])
def test_benchmarks_bad_numbers_exit_2(argv, words, capsys):
    from benchmarks.__main__ import main

    assert main(argv) == 2
    one_error_line(capsys.readouterr().err, "benchmarks: error:", *words)


def test_benchmarks_out_file_is_refused_before_any_work(tmp_path, monkeypatch, capsys):
    """`--out FILE` failed only after 48 s of timing."""
    import benchmarks.__main__ as bm

    monkeypatch.setattr(bm, "measure", lambda args: pytest.fail("measured despite a bad --out"))
    f = tmp_path / "file"
    f.write_text("x")
    assert bm.main(["--out", str(f)]) == 2
    one_error_line(capsys.readouterr().err, "--out", "not an existing directory")


def test_benchmarks_write_their_two_files_as_one_set(tmp_path, monkeypatch, capsys):
    import benchmarks.__main__ as bm

    monkeypatch.setattr(bm, "measure", lambda args: {"fake": 1})
    monkeypatch.setattr(bm, "markdown", lambda res: "# fake\n")
    assert bm.main(["--out", str(tmp_path)]) == 0
    assert json.loads((tmp_path / "benchmarks.json").read_text()) == {"fake": 1}
    assert (tmp_path / "benchmarks.md").read_text() == "# fake\n"


def test_sigterm_is_handled_like_ctrl_c_in_run_guarded(capsys):
    def body():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
        pytest.fail("SIGTERM was not turned into an interrupt")

    old = signal.getsignal(signal.SIGTERM)
    assert eio.run_guarded("tool", body) == 130
    one_error_line(capsys.readouterr().err, "tool: error: terminated (SIGTERM)")
    assert signal.getsignal(signal.SIGTERM) == old


@pytest.mark.parametrize("signum, message", [(signal.SIGTERM, "terminated (SIGTERM)"), (signal.SIGINT, "interrupted")])
def test_a_signal_during_a_cvodes_run_exits_130_and_writes_nothing(tmp_path, signum, message):
    """The signal arrives while CVODES integrates (a 150 s run takes about 10 s). CasADi checks for it
    inside the integrator and turns it into CV_LSETUP_FAIL; that must not pass for a failed sample (the
    run used to go on sample by sample, finish 'ok', write its JSON and exit 0)."""
    target = tmp_path / "r.json"
    proc = subprocess.Popen([sys.executable, "-m", "ehss_sym.simulate", "--controller", "pd", "--horizon", "150",
                             "--integrator", "cvodes", "--json", str(target)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env_for_subprocess(), cwd=tmp_path,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # not ignored, as in a shell
    time.sleep(4)
    proc.send_signal(signum)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err  # was 0 (or 143 with no message)
    one_error_line(err, f"simulate: error: {message}")
    assert list(tmp_path.iterdir()) == []


def _swallowed_interrupt():
    """What CasADi does with a Ctrl-C inside CVODES's right-hand side: our handler runs (and records it),
    CasADi catches the KeyboardInterrupt, CVODES takes it for a recoverable failure and steps on."""
    try:
        signal.raise_signal(signal.SIGINT)
    except KeyboardInterrupt:
        pass


def test_a_ctrl_c_that_cvodes_stepped_past_still_exits_130_and_writes_nothing(tmp_path, monkeypatch, capsys):
    """The subprocess test above failed once in CI with exit 0: the signal reached a check whose failure
    CVODES recovered from, the run finished 'ok' and wrote its JSON. Here the swallow is deterministic."""
    import ehss_sym.simulation as sim

    real = sim.simulate

    def absorbing(**kw):
        _swallowed_interrupt()
        return real(**kw)

    monkeypatch.setattr(sim, "simulate", absorbing)
    target = tmp_path / "r.json"
    code, _, err = run_cli(capsys, *FAST, "--json", target)
    assert code == 130, err
    one_error_line(err, "simulate: error: interrupted")
    assert list(tmp_path.iterdir()) == []
    code, out, err = run_cli(capsys, *FAST)  # no output file: still not a normal end
    assert code == 130 and "status" not in out, (out, err)


def test_a_single_file_write_after_a_swallowed_interrupt_replaces_nothing(tmp_path):
    target = tmp_path / "keep.txt"
    target.write_text("old")
    with eio.terminate_as_interrupt():
        _swallowed_interrupt()
        with pytest.raises(KeyboardInterrupt):
            eio.write_atomic(target, "new")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.txt"]
    with eio.terminate_as_interrupt():
        _swallowed_interrupt()
        with eio.terminate_as_interrupt():  # a nested body (verify's optimize.main) keeps the outer's
            pass
        with pytest.raises(KeyboardInterrupt):
            eio.reraise_interrupt()
    with eio.terminate_as_interrupt():  # swallowed and never re-raised inside: not carried past the body
        _swallowed_interrupt()
    eio.write_atomic(target, "new")
    assert target.read_text() == "new"


def _sigint_of_worker(_):
    return signal.getsignal(signal.SIGINT) == signal.SIG_IGN


def test_pool_workers_ignore_sigint():
    """Ctrl-C reaches the whole process group; workers ignore it, the parent reports one line."""
    from ehss_sym.executor import _POOLS, LocalExecutor

    n = 3  # a pool of its own (not the ones other tests keep)
    assert n not in _POOLS
    assert LocalExecutor(n).map(_sigint_of_worker, range(4)) == [True] * 4
    procs = list(_POOLS[n]._processes.values())
    eio.run_interrupt_cleanups()  # what run_guarded does on Ctrl-C: the workers are terminated, pools dropped
    for p in procs:
        p.join(10)
        assert p.exitcode in (-signal.SIGTERM, -signal.SIGKILL)
    assert n not in _POOLS


BATCH_SCRIPT = """
import sys
import numpy as np
from ehss_sym.batch import batch_metrics
from ehss_sym.io import run_guarded
batch_metrics("paper", "pd", np.ones((4, 2)), threads=2)  # compile first
G = np.column_stack([np.linspace(1, 50, 60000), np.linspace(0.01, 1, 60000)])
print("screening", flush=True)
sys.exit(run_guarded("screen", lambda: batch_metrics("paper", "pd", G, threads=2)))
"""


@pytest.mark.slow
def test_ctrl_c_during_batch_screening_is_one_line(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", BATCH_SCRIPT], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env_for_subprocess(EHSS_CACHE_DIR=str(tmp_path / "cache")),
                            start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert proc.stdout.readline().strip() == "screening"
    time.sleep(1.5)
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: the whole process group
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    one_error_line(err, "screen: error: interrupted")


# ============================================================ 8. Python API misuse

PD_BAD_ONE = [["a", 1], [None, 1], np.ones((2, 2)), [1.0], "Kp=2", 3.0, [True, 1.0], {"Kp": None}, {"Kq": 1.0},
              [-1.0, 0.06], [float("nan"), 0.06]]


@pytest.mark.parametrize("gains", PD_BAD_ONE, ids=[repr(g)[:20] for g in PD_BAD_ONE])
def test_simulate_misuse_raises_input_error_with_the_allowed_forms(gains):
    with pytest.raises(InputError) as exc:
        simulate(controller="pd", gains=gains, horizon=0.01, integrator="rk")
    msg = str(exc.value)
    assert "gain" in msg and ("allowed" in msg or "must be" in msg)


PD_BAD_MANY = [None, [[2.0, 0.06], [1.0]], "abc", [2.0, 0.06], [{"Kp": "x"}], [[2.0, -0.06]], np.ones((3, 3)),
               np.ones(2), [], np.array([["a", "b"]]), [None], {"Kp": 2.0}]


@pytest.mark.parametrize("gains", PD_BAD_MANY, ids=[repr(g)[:20] for g in PD_BAD_MANY])
def test_batch_misuse_raises_input_error_with_the_allowed_forms(gains):
    with pytest.raises(InputError) as exc:
        batch_metrics("paper", "pd", gains, horizon=0.01, threads=1)
    assert "gain" in str(exc.value)


def test_batch_rejects_the_negative_gains_simulate_rejects():
    with pytest.raises(InputError) as a:
        simulate(controller="pd", gains=[-2.0, 0.06], horizon=0.01, integrator="rk")
    with pytest.raises(InputError) as b:
        batch_metrics("paper", "pd", [[-2.0, 0.06]], horizon=0.01, threads=1)
    assert str(a.value) in str(b.value)


def test_batch_accepts_every_form_simulate_accepts():
    from ehss_sym.gains import PDGains

    rows = [{"Kp": 3.0}, PDGains(3.0, 0.06), (3.0, 0.06), np.array([3.0, 0.06]), [np.float32(3.0), 0.06]]
    res = batch_metrics("paper", "pd", rows, horizon=0.01, threads=1, compiled=False)
    assert len(set(res.mae_mm)) == 1
    one = simulate(controller="pd", gains={"Kp": 3.0}, horizon=0.01, integrator="rk")
    assert res.mae_mm[0] == pytest.approx(one.metrics.mae_mm, rel=1e-9)


# ============================================================ 9. unbounded inputs, BOM

@pytest.mark.parametrize("argv, words", [
    (["--substeps", "99999999999999999999"], ["--substeps", "<= 1000"]),
    (["--horizon", "1e9"], ["samples", "at most 200000"]),
    (["--rtol", "1e-30"], ["--rtol", "1e-15"]),
    (["--rtol", "1e-16"], ["--rtol"]),
    (["--rtol", "0.5"], ["--rtol", "0.01"]),
])
def test_simulate_unbounded_numbers_are_refused_at_once(argv, words, capsys):
    t0 = time.perf_counter()
    code, out, err = run_cli(capsys, "--controller", "pd", *argv)
    assert code == 2 and time.perf_counter() - t0 < 5
    one_error_line(err, *words)


def test_rtol_limit_is_the_measured_one():
    """RTOL_MIN is honoured by CVODES (a normal run) while 1e-17 fails at t = 0 (why it is the limit)."""
    ok = simulate(controller="pd", horizon=0.05, rtol=cli.RTOL_MIN)
    assert ok.status == "ok"
    bad = simulate(controller="pd", horizon=0.05, rtol=1e-17)
    assert bad.status == "diverged" and bad.domain.stop_index == 1  # the first step from t = 0
    assert "CV_TOO_MUCH_ACC" in bad.domain.event.message


@pytest.mark.parametrize("text", ["horizon = 1e9\n", "fs = 1e9\n"])
def test_huge_scenario_files_are_refused(text, tmp_path, capsys):
    f = tmp_path / "big.toml"
    f.write_text(text)
    code, _, err = run_cli(capsys, "--controller", "pd", "--scenario", f)
    assert code == 2
    one_error_line(err, "samples", "at most")


def test_toml_with_a_byte_order_mark_is_accepted(tmp_path, capsys):
    f = tmp_path / "bom.toml"
    f.write_bytes("\ufeffm = 8.0\n".encode("utf-8"))
    code, out, err = run_cli(capsys, *FAST, "--scenario", f, "--json", "-", "--quiet")
    assert code == 0, err
    assert no_nan(out)["scenario"]["params"]["m"] == 8.0


# ============================================================ property: the parser never breaks

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

KEYS = ["m", "beta", "V0", "Ps", "Pr", "Ct", "kq", "kc", "A1", "A2", "fs", "horizon", "y0", "v0", "P1_0", "P2_0",
        "yd_amplitude", "yd_frequency", "fb_amplitude", "plant", "preset", "reduced_b0", "mass", ""]
NUMBERS = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10**30, 10**30),
                    st.sampled_from([0, 1, -1, 1e-300, 1e300, 5e4, 2e6, 1000, 0.001, 7.0]))
VALUES = st.one_of(NUMBERS.map(lambda v: repr(v) if not isinstance(v, float) else
                               ("nan" if math.isnan(v) else "inf" if v == math.inf else "-inf" if v == -math.inf
                                else repr(v))),
                   st.sampled_from(['"paper"', '"reduced"', '"full"', '"x"', "true", "[1, 2]", "{a = 1}", ""]),
                   st.text(max_size=8))
LINES = st.lists(st.tuples(st.sampled_from(KEYS), VALUES).map(lambda kv: f"{kv[0]} = {kv[1]}"), max_size=4)
GAIN_ITEM = st.one_of(st.tuples(st.sampled_from(["Kp", "Kd", "b0", "x", ""]), VALUES).map(lambda kv: f"{kv[0]}={kv[1]}"),
                      st.text(max_size=6))
GAINS = st.one_of(st.none(), st.lists(GAIN_ITEM, max_size=3).map(",".join))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                 HealthCheck.too_slow])
@given(lines=LINES, gains=GAINS, bom=st.booleans())
def test_random_scenario_files_and_gain_strings_never_break_the_command(lines, gains, bom, tmp_path_factory, capsys):
    """Exit 2 with one line, or a run with a status; never a traceback, never NaN."""
    d = tmp_path_factory.mktemp("prop")
    f = d / "s.toml"
    f.write_bytes(("\ufeff" if bom else "").encode() + "\n".join(lines).encode("utf-8", "surrogatepass"))
    argv = ["--controller", "pd", "--scenario", str(f), "--horizon", "0.005", "--integrator", "rk", "--json", "-",
            "--quiet"] + ([] if gains is None else [f"--gains={gains}"])
    code, out, err = run_cli(capsys, *argv)
    assert code in (0, 2), err
    if code == 2:
        one_error_line(err, "simulate: error:")
        assert out == ""
    else:
        data = no_nan(out)
        assert data["status"] in ("ok", "left_domain", "invalid", "diverged")
        assert "Traceback" not in err
