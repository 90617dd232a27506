"""``python -m ehss_sym.simulate`` (``ehss_sym.cli.main``) and the shared helpers of ``ehss_sym.io``.

Most runs call ``main(argv)`` in-process (fast); one subprocess proves the module entry.
Never ``import ehss_sym.simulate`` here: it would shadow the API function ``ehss_sym.simulate``.
"""
from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from ehss_sym import cli
from ehss_sym import io as eio

REQUIRED_KEYS = {
    "status", "mae_m", "mae_mm", "steady_mae_mm", "lag_ms", "max_abs_error_m", "max_abs_current",
    "p1_min_pa", "p1_max_pa", "p2_min_pa", "p2_max_pa", "stop_time_s", "domain_event", "gains",
    "scenario", "mode", "integrator", "horizon_s", "wall_time_s",
}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _no_constants(name):
    raise AssertionError(f"JSON contains the non-standard constant {name}")


def load_strict(text: str) -> dict:
    """json.loads that fails on NaN / Infinity."""
    return json.loads(text, parse_constant=_no_constants)


def run(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


# --- bad input: exit 2, one line on stderr naming the problem, nothing written -----------------

TOML_CASES = {
    "malformed": ("m = = 3\n", ["not valid TOML"]),
    "unknown_key": ("mass = 7.0\n", ["'mass'", "allowed", "V0", "fs"]),
    "wrong_type": ('m = "heavy"\n', ["'m'", "number"]),
    "bool_type": ("m = true\n", ["'m'", "number"]),
    "nan": ("m = nan\n", ["'m'", "finite"]),
    "inf": ("horizon = inf\n", ["'horizon'", "finite"]),
    "m_zero": ("m = 0.0\n", ["'m'", "> 0"]),
    "m_negative": ("m = -7\n", ["'m'", "> 0"]),
    "V0_zero": ("V0 = 0.0\n", ["'V0'", "> 0"]),
    "Ps_below_Pr": ("Ps = 4e4\n", ["'Ps'", "Pr"]),
    "Ps_equal_Pr": ("Ps = 5e4\nPr = 5e4\n", ["'Ps'", "Pr"]),
    "fs_zero": ("fs = 0\n", ["'fs'", "> 0"]),
    "fs_negative": ("fs = -1000.0\n", ["'fs'", "> 0"]),
    "horizon_fraction": ("horizon = 0.0015\n", ["'horizon'", "whole number", "allowed"]),
    "preset_unknown": ('preset = "nope"\n', ["'nope'", "allowed", "paper"]),
    "preset_not_string": ("preset = 3\n", ["'preset'", "string"]),
}

BAD_ARGS = {
    "gain_unknown": (["--controller", "pd", "--gains", "Kx=1"], ["'Kx'", "allowed", "Kp", "Kd"]),
    "gain_unknown_adrc": (["--controller", "adrc", "--gains", "Kp=1,gamma=2"], ["'gamma'", "allowed", "beta1"]),
    "gain_adrc_name_for_pd": (["--controller", "pd", "--gains", "b0=1"], ["'b0'", "allowed", "Kp"]),
    "gain_not_pair": (["--controller", "pd", "--gains", "Kp"], ["'Kp'", "NAME=VALUE", "allowed"]),
    "gain_not_number": (["--controller", "pd", "--gains", "Kp=abc"], ["'Kp'", "'abc'", "not a number"]),
    "gain_empty_value": (["--controller", "pd", "--gains", "Kp="], ["'Kp'", "not a number"]),
    "gain_zero": (["--controller", "pd", "--gains", "Kp=0"], ["'Kp'", "> 0"]),
    "gain_negative": (["--controller", "adrc", "--gains", "beta3=-1e6"], ["'beta3'", "> 0"]),
    "gain_nan": (["--controller", "pd", "--gains", "Kd=nan"], ["'Kd'", "finite"]),
    "gain_inf": (["--controller", "pd", "--gains", "Kp=inf"], ["'Kp'", "finite"]),
    "gain_overflow": (["--controller", "pd", "--gains", "Kp=1e400"], ["'Kp'", "finite"]),
    "controller_unknown": (["--controller", "pid"], ["--controller", "'pid'", "pd", "adrc"]),
    "controller_missing": ([], ["--controller", "required", "pd", "adrc"]),
    "mode_unknown": (["--controller", "pd", "--mode", "hybrid"], ["--mode", "'hybrid'", "sampled", "continuous"]),
    "integrator_unknown": (["--controller", "pd", "--integrator", "euler"], ["--integrator", "'euler'", "rk",
                                                                             "cvodes"]),
    "horizon_zero": (["--controller", "pd", "--horizon", "0"], ["--horizon", "> 0", "allowed"]),
    "horizon_negative": (["--controller", "pd", "--horizon", "-1"], ["--horizon", "> 0"]),
    "horizon_nan": (["--controller", "pd", "--horizon", "nan"], ["--horizon", "finite"]),
    "horizon_inf": (["--controller", "pd", "--horizon", "inf"], ["--horizon", "finite"]),
    "horizon_text": (["--controller", "pd", "--horizon", "long"], ["--horizon", "'long'", "not a number"]),
    "horizon_fraction": (["--controller", "pd", "--horizon", "0.0015"], ["horizon", "whole number", "Ts"]),
    "horizon_below_one_sample": (["--controller", "pd", "--horizon", "1e-13"], ["horizon", "one sample"]),
    "substeps_zero": (["--controller", "pd", "--substeps", "0"], ["--substeps", ">= 1"]),
    "substeps_negative": (["--controller", "pd", "--substeps", "-3"], ["--substeps", ">= 1"]),
    "substeps_fraction": (["--controller", "pd", "--substeps", "1.5"], ["--substeps", "integer"]),
    "rtol_zero": (["--controller", "pd", "--integrator", "cvodes", "--rtol", "0"], ["--rtol", ">= 1e-15"]),
    "rtol_negative": (["--controller", "pd", "--rtol=-1e-6"], ["--rtol", ">= 1e-15"]),
    "rtol_nan": (["--controller", "pd", "--rtol", "nan"], ["--rtol", "finite"]),
    "scenario_unknown": (["--controller", "pd", "--scenario", "lab"], ["'lab'", "allowed", "paper"]),
    "scenario_missing_file": (["--controller", "pd", "--scenario", "{tmp}/absent.toml"], ["absent.toml",
                                                                                          "not found"]),
    "unknown_option": (["--controller", "pd", "--speed", "3"], ["unrecognized", "--speed"]),
}


def _assert_rejected(code, out, err, words, tmp_path, keep=()):
    assert code == 2, err
    assert out == ""
    assert err.endswith("\n") and len(err.splitlines()) == 1, err
    assert err.startswith("simulate: error: "), err
    for word in words:
        assert word in err, (word, err)
    assert "Traceback" not in err
    leftovers = sorted(p.name for p in tmp_path.iterdir() if p.name not in keep)
    assert leftovers == [], leftovers  # neither the targets nor temporary files


@pytest.mark.parametrize("case", sorted(BAD_ARGS))
def test_bad_argument_exits_2_one_line_nothing_written(case, tmp_path, capsys):
    argv, words = BAD_ARGS[case]
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    code, out, err = run(capsys, *argv, "--json", tmp_path / "out.json", "--plot", tmp_path / "out.png")
    _assert_rejected(code, out, err, words, tmp_path)


@pytest.mark.parametrize("case", sorted(TOML_CASES))
def test_bad_scenario_file_exits_2_one_line_nothing_written(case, tmp_path, capsys):
    text, words = TOML_CASES[case]
    scen = tmp_path / f"{case}.toml"
    scen.write_text(text)
    code, out, err = run(capsys, "--controller", "pd", "--scenario", scen,
                         "--json", tmp_path / "out.json", "--plot", tmp_path / "out.png")
    _assert_rejected(code, out, err, words, tmp_path, keep=(scen.name,))


@pytest.mark.parametrize("case", ["plot_not_png", "plot_dir_missing", "json_dir_missing", "json_is_dir",
                                  "plot_is_dir", "same_file", "plot_stdout"])
def test_bad_output_target_exits_2_nothing_written(case, tmp_path, capsys):
    json_t, plot_t = tmp_path / "out.json", tmp_path / "out.png"
    keep = ()
    words = {
        "plot_not_png": ["--plot", ".png", "allowed"],
        "plot_dir_missing": ["--plot", "does not exist"],
        "json_dir_missing": ["--json", "does not exist"],
        "json_is_dir": ["--json", "is a directory"],
        "plot_is_dir": ["--plot", "is a directory"],
        "same_file": ["--json", "--plot", "same file"],
        "plot_stdout": ["--plot", ".png"],
    }[case]
    if case == "plot_not_png":
        plot_t = tmp_path / "out.jpg"
    elif case == "plot_dir_missing":
        plot_t = tmp_path / "nodir" / "out.png"
    elif case == "json_dir_missing":
        json_t = tmp_path / "nodir" / "out.json"
    elif case == "json_is_dir":
        json_t = tmp_path / "adir"
        json_t.mkdir()
        keep = ("adir",)
    elif case == "plot_is_dir":
        plot_t = tmp_path / "adir.png"
        plot_t.mkdir()
        keep = ("adir.png",)
    elif case == "same_file":
        json_t = plot_t
    elif case == "plot_stdout":
        plot_t = "-"
    code, out, err = run(capsys, "--controller", "pd", "--horizon", "0.01", "--json", json_t, "--plot", plot_t)
    _assert_rejected(code, out, err, words, tmp_path, keep=keep)
    for d in keep:
        assert list((tmp_path / d).iterdir()) == []


# --- successful runs -------------------------------------------------------------------------

def test_pd_paper_gains_short_horizon_ok(tmp_path, capsys):
    target = tmp_path / "pd.json"
    code, out, err = run(capsys, "--controller", "pd", "--horizon", "0.2", "--json", target)
    assert code == 0, err
    assert err == ""
    assert "status: ok" in out and out.startswith("PD (Kp=2, Kd=0.06) on 'paper'")
    data = load_strict(target.read_text())
    assert target.read_text().endswith("}\n")
    assert REQUIRED_KEYS <= set(data)
    assert data["status"] == "ok"
    assert data["gains"] == {"Kp": 2.0, "Kd": 0.06}
    assert (data["mode"], data["integrator"], data["horizon_s"]) == ("sampled", "cvodes", 0.2)
    assert data["stop_time_s"] is None and data["domain_event"] is None
    assert data["wall_time_s"] > 0
    assert data["mae_mm"] == pytest.approx(1e3 * data["mae_m"])
    assert data["scenario"]["name"] == "paper" and data["scenario"]["horizon"] == 0.2


def test_adrc_table2_ends_invalid_but_exits_0(tmp_path, capsys):
    target = tmp_path / "adrc.json"
    code, out, err = run(capsys, "--controller", "adrc", "--horizon", "0.5", "--json", target)
    assert code == 0, err
    data = load_strict(target.read_text())
    assert REQUIRED_KEYS <= set(data)
    assert data["status"] == "invalid"
    assert data["domain_event"] is not None and data["domain_event"]["kind"] == "chamber_volume"
    assert data["domain_event"]["quantity"] in ("V1", "V2")
    assert data["stop_time_s"] is not None and 0 < data["stop_time_s"] < 0.5
    assert data["gains"]["Kp"] == 2500.0 and data["gains"]["beta3"] == 1e6
    assert "status: invalid" in out


def test_gains_option_overrides_only_named(tmp_path, capsys):
    target = tmp_path / "g.json"
    code, _, err = run(capsys, "--controller", "pd", "--gains", " Kp=3 , ", "--horizon", "0.05", "--json", target,
                       "--quiet")
    assert code == 0, err
    assert load_strict(target.read_text())["gains"] == {"Kp": 3.0, "Kd": 0.06}


def test_scenario_file_is_used(tmp_path, capsys):
    scen = tmp_path / "heavy.toml"
    scen.write_text('preset = "paper"\nm = 8\nfs = 500\nhorizon = 0.1\n')
    target = tmp_path / "s.json"
    code, _, err = run(capsys, "--controller", "pd", "--scenario", scen, "--json", target, "--quiet")
    assert code == 0, err
    sc = load_strict(target.read_text())["scenario"]
    assert sc["name"] == "heavy" and sc["params"]["m"] == 8.0 and sc["fs"] == 500.0 and sc["horizon"] == 0.1


@pytest.mark.parametrize("mode,integrator", [("continuous", "rk"), ("sampled", "cvodes"), ("continuous", "cvodes")])
def test_modes_and_integrators(mode, integrator, tmp_path, capsys):
    target = tmp_path / "m.json"
    code, _, err = run(capsys, "--controller", "adrc", "--mode", mode, "--integrator", integrator,
                       "--substeps", "2", "--rtol", "1e-6", "--horizon", "0.05", "--json", target, "--quiet")
    assert code == 0, err
    data = load_strict(target.read_text())
    assert (data["mode"], data["integrator"]) == (mode, integrator)
    assert data["substeps"] == (2 if integrator == "rk" else None)
    assert data["rtol"] == (1e-6 if integrator == "cvodes" else None)


def test_plot_writes_png_atomically(tmp_path, capsys):
    target = tmp_path / "run.png"
    code, _, err = run(capsys, "--controller", "pd", "--horizon", "0.1", "--plot", target, "--quiet")
    assert code == 0, err
    assert target.read_bytes()[:8] == PNG_MAGIC
    assert [p.name for p in tmp_path.iterdir()] == ["run.png"]  # no temporary file left


def test_quiet_prints_nothing(tmp_path, capsys):
    code, out, err = run(capsys, "--controller", "pd", "--horizon", "0.05", "--quiet", "--json", tmp_path / "q.json")
    assert code == 0
    assert out == "" and err == ""
    assert (tmp_path / "q.json").is_file()


def test_json_stdout_keeps_stdout_pure(capsys):
    code, out, err = run(capsys, "--controller", "pd", "--horizon", "0.05", "--json", "-")
    assert code == 0
    assert REQUIRED_KEYS <= set(load_strict(out))
    assert "status: ok" in err  # the summary moved to stderr
    code, out, err = run(capsys, "--controller", "pd", "--horizon", "0.05", "--json", "-", "--quiet")
    assert code == 0 and err == "" and load_strict(out)["status"] == "ok"


@pytest.fixture(scope="module")
def cvodes_failure(tmp_path_factory):
    """One CVODES failure (ADRC, tiny b0: CV_TOO_MUCH_WORK), shared because it takes a few seconds."""
    import contextlib
    import io

    target = tmp_path_factory.mktemp("diverged") / "d.json"
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(["--controller", "adrc", "--mode", "continuous", "--integrator", "cvodes",
                         "--gains", "b0=1e-6", "--horizon", "0.03", "--json", str(target)])
    return code, out.getvalue(), err.getvalue(), load_strict(target.read_text())


def test_diverged_run_exits_0_and_casadi_noise_is_captured(cvodes_failure):
    """A CVODES failure is a 'diverged' run; CasADi's argument dump must not leak out."""
    code, out, err, data = cvodes_failure
    assert code == 0, err
    assert err == ""
    assert "Input 0" not in out and "status: diverged" in out
    assert REQUIRED_KEYS <= set(data)
    assert data["status"] == "diverged"
    assert data["domain_event"]["kind"] == "integrator_failure"
    assert "CV_TOO_MUCH_WORK" in data["domain_event"]["message"]


def test_diverged_run_reports_stop_time(cvodes_failure):
    assert cvodes_failure[3]["stop_time_s"] is not None


def test_non_finite_state_is_diverged_exit_0(tmp_path, capsys):
    target = tmp_path / "nf.json"
    code, out, err = run(capsys, "--controller", "pd", "--gains", "Kp=1e300", "--horizon", "0.05", "--integrator", "rk",
                         "--json", target)
    assert code == 0, err
    data = load_strict(target.read_text())  # huge but finite numbers only, no NaN/Infinity
    assert data["status"] == "diverged" and data["domain_event"]["kind"] == "non_finite"
    assert data["stop_time_s"] is not None


def test_help_documents_integrators(capsys):
    code, out, _ = run(capsys, "--help")
    assert code == 0
    text = " ".join(out.split())
    assert "RK4" in text and "--substeps" in text and "SUNDIALS" in text and "--rtol" in text
    assert "exit status" in text


# --- internal failures -------------------------------------------------------------------------

def test_internal_failure_is_one_line_exit_1(tmp_path, capsys, monkeypatch):
    import ehss_sym.simulation as simulation

    def boom(**kwargs):
        raise RuntimeError("solver exploded\nsecond line of detail")

    monkeypatch.setattr(simulation, "simulate", boom)
    monkeypatch.delenv("EHSS_DEBUG", raising=False)
    code, out, err = run(capsys, "--controller", "pd", "--horizon", "0.01", "--json", tmp_path / "x.json")
    assert code == 1
    assert len(err.splitlines()) == 1 and "internal error" in err and "solver exploded" in err
    assert "Traceback" not in err and out == ""
    assert not (tmp_path / "x.json").exists()

    monkeypatch.setenv("EHSS_DEBUG", "1")
    code, out, err = run(capsys, "--controller", "pd", "--horizon", "0.01")
    assert code == 1 and "Traceback" in err


def test_failed_serialisation_leaves_existing_files_unchanged(tmp_path, capsys, monkeypatch):
    json_t, plot_t = tmp_path / "keep.json", tmp_path / "keep.png"
    json_t.write_text('{"old": true}\n')
    plot_t.write_bytes(b"old png")

    def failing_dumps(*args, **kwargs):
        raise ValueError("serialisation failed midway")

    monkeypatch.setattr(json, "dumps", failing_dumps)
    code, _, err = run(capsys, "--controller", "pd", "--horizon", "0.01", "--json", json_t, "--plot", plot_t)
    assert code == 1 and "serialisation failed midway" in err and len(err.splitlines()) == 1
    assert json_t.read_text() == '{"old": true}\n'
    assert plot_t.read_bytes() == b"old png"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.json", "keep.png"]


# --- ehss_sym.io -------------------------------------------------------------------------------

@pytest.mark.parametrize("failing", ["fsync", "replace"])
def test_write_atomic_failure_midway_keeps_target(tmp_path, monkeypatch, failing):
    target = tmp_path / "data.txt"
    target.write_text("old\n")

    def fail(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(os, failing, fail)
    with pytest.raises(OSError, match="disk full"):
        eio.write_atomic(target, "new content " * 1000)
    monkeypatch.undo()
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["data.txt"]


def test_write_atomic_text_bytes_and_modes(tmp_path):
    target = tmp_path / "a.bin"
    eio.write_atomic(target, b"\x00\x01")
    assert target.read_bytes() == b"\x00\x01"
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~umask  # not mkstemp's 0600
    os.chmod(target, 0o640)
    eio.write_atomic(target, "é\n")
    assert target.read_text(encoding="utf-8") == "é\n"
    assert stat.S_IMODE(target.stat().st_mode) == 0o640  # an existing file keeps its mode


def test_write_json_atomic_strict(tmp_path, capsys):
    target = tmp_path / "r.json"
    target.write_text("previous\n")
    with pytest.raises(ValueError):
        eio.write_json_atomic(target, {"x": float("nan")})
    assert target.read_text() == "previous\n"
    eio.write_json_atomic(target, {"x": 1.5, "y": None})
    assert target.read_text() == '{\n  "x": 1.5,\n  "y": null\n}\n'
    eio.write_json_atomic("-", [1])
    assert capsys.readouterr().out == "[\n  1\n]\n"
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


def test_one_line_argument_parser(capsys):
    parser = eio.OneLineArgumentParser(prog="tool")
    parser.add_argument("--n", type=int, required=True)
    with pytest.raises(SystemExit) as exc:
        parser.parse_args(["--n", "x"])
    assert exc.value.code == 2
    out, err = capsys.readouterr()
    assert out == "" and err == "tool: error: argument --n: invalid int value: 'x'\n"


def test_captured_output_swallows_python_and_fd_output(capfd):
    with eio.captured_output() as cap:
        print("to python stdout")
        print("to python stderr", file=sys.stderr)
        os.write(1, b"to fd 1\n")
        os.write(2, b"to fd 2\n")
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    for text in ("to python stdout", "to python stderr", "to fd 1", "to fd 2"):
        assert text in cap.text


# --- the module entry, once, in a real process -----------------------------------------------

def test_module_entry_subprocess_json_stdout(tmp_path):
    env = dict(os.environ, MPLBACKEND="Agg")
    env.pop("EHSS_DEBUG", None)
    proc = subprocess.run([sys.executable, "-m", "ehss_sym.simulate", "--controller", "pd", "--horizon", "0.2",
                           "--json", "-"], capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    data = load_strict(proc.stdout)
    assert REQUIRED_KEYS <= set(data) and data["status"] == "ok"
    assert "status: ok" in proc.stderr
    assert list(Path(tmp_path).iterdir()) == []


def test_set_overrides_match_a_scenario_file(tmp_path, capsys):
    """``--set m=8.4,Ps=1.8e6`` gives the same JSON numbers as a TOML file with those keys; an unknown
    name is bad input (exit 2, one line naming it)."""
    toml = tmp_path / "s.toml"
    toml.write_text("m = 8.4\nPs = 1.8e6\n")
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    common = ["--controller", "pd", "--horizon", "0.2", "--integrator", "rk", "--quiet"]
    assert cli.main(common + ["--set", "m=8.4,Ps=1.8e6", "--json", str(a)]) == 0
    assert cli.main(common + ["--scenario", str(toml), "--json", str(b)]) == 0
    ja, jb = json.loads(a.read_text()), json.loads(b.read_text())
    assert ja["mae_mm"] == jb["mae_mm"] and ja["scenario"]["params"] == jb["scenario"]["params"]
    assert ja["scenario"]["params"]["m"] == 8.4
    assert cli.main(common + ["--set", "mass=8"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "mass" in err[0]
