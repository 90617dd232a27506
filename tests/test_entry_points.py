"""The console scripts of pyproject.toml: each target exists, and behaves as its ``python -m`` form.

The shared virtual environment is not reinstalled from a worktree, so the scripts are exercised the
way the installed wrapper runs them (``sys.exit(func())`` with the command's argv), next to the
``python -m`` form; one test runs the installed ``ehss-simulate`` when it is on PATH.
"""
from __future__ import annotations

import importlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
EXPECTED = {
    "ehss-simulate": ("ehss_sym.cli:main", "ehss_sym.simulate"),
    "ehss-tune": ("tuning.optimize:main", "tuning.optimize"),
    "ehss-verify": ("tuning.verify:main", "tuning.verify"),
    "ehss-limit": ("tuning.limit:main", "tuning.limit"),
    "ehss-bench": ("benchmarks.__main__:main", "benchmarks"),
}
"""script -> (entry point, the module of its ``python -m`` form)."""


def _target(name: str):
    module, func = SCRIPTS[name].split(":")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:
            pytest.skip(f"{module} is not on this branch yet")
        raise
    return module, func, getattr(mod, func)


def _env() -> dict:
    return dict(os.environ, PYTHONPATH=str(ROOT), MPLBACKEND="Agg")


def _run(argv: list[str], cwd) -> subprocess.CompletedProcess:
    return subprocess.run(argv, capture_output=True, text=True, cwd=cwd, env=_env(), timeout=120)


def test_pyproject_declares_the_five_scripts():
    assert {k: v for k, v in SCRIPTS.items() if k in EXPECTED} == {k: v[0] for k, v in EXPECTED.items()}


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_script_target_is_a_main_returning_an_exit_status(name):
    _, _, func = _target(name)
    assert callable(func)
    with pytest.raises(SystemExit) as exc:  # --help: argparse prints the usage and exits 0
        status = func(["--help"])
        raise SystemExit(status)
    assert exc.value.code in (0, None)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_script_wrapper_gives_the_python_m_exit_code_and_message(name, tmp_path):
    """A bad option: the same exit status (2) and the same stderr through the wrapper as through -m."""
    module, func, _ = _target(name)
    wrapper = [sys.executable, "-c", f"import sys; from {module} import {func}; sys.exit({func}())"]
    bad = ["--no-such-option"]
    a = _run(wrapper + bad, tmp_path)
    b = _run([sys.executable, "-m", EXPECTED[name][1]] + bad, tmp_path)
    assert a.returncode == b.returncode == 2
    assert a.stderr == b.stderr
    assert not list(tmp_path.iterdir())  # nothing written


def test_simulate_script_target_runs_a_simulation(tmp_path):
    _, _, main = _target("ehss-simulate")
    out = tmp_path / "run.json"
    assert main(["--controller", "pd", "--horizon", "0.05", "--integrator", "rk", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["status"] == "ok"


@pytest.mark.skipif(shutil.which("ehss-simulate") is None, reason="ehss-simulate is not installed on PATH")
def test_installed_ehss_simulate_runs(tmp_path):
    out = tmp_path / "run.json"
    r = _run(["ehss-simulate", "--controller", "pd", "--horizon", "0.05", "--integrator", "rk", "--json", str(out)],
             tmp_path)
    assert r.returncode == 0, r.stderr
    assert json.loads(out.read_text())["status"] == "ok"
    bad = _run(["ehss-simulate", "--controller", "pid"], tmp_path)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
