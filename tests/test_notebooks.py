"""The notebooks in notebooks/: paired .py/.ipynb in sync, committed without outputs, and every one
executed headless in its fast mode (EHSS_FAST=1, MPLBACKEND=Agg), so they cannot rot.

The source of truth is each jupytext percent-format ``.py``; it is executed from memory (nothing is
written back to the repository) in a ``python3`` kernel whose working directory is ``notebooks/``.
Each notebook's own ``assert`` statements are the checks of its content. The kernel must run this
interpreter: a stale user-level ``python3`` kernel spec would silently test another installation.
"""
from __future__ import annotations

import sys
from pathlib import Path

import jupytext
import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
SOURCES = sorted(NOTEBOOKS.glob("*.py"))
KERNEL = "python3"
CELL_TIMEOUT_S = 300
FIX = f"install it with `python -m ipykernel install --user --name {KERNEL}` from this environment"


def _cells(nb) -> list[tuple[str, str]]:
    return [(c.cell_type, c.source) for c in nb.cells]


def _client(nb) -> NotebookClient:
    return NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name=KERNEL,
                          resources={"metadata": {"path": str(NOTEBOOKS)}})


@pytest.fixture
def fast_env(monkeypatch):
    """The kernel inherits this process's environment."""
    monkeypatch.setenv("EHSS_FAST", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")


def test_every_notebook_is_a_pair():
    assert [p.stem for p in SOURCES] == ["01_model", "02_controllers", "03_tuning", "04_own_reference"]
    assert sorted(p.stem for p in NOTEBOOKS.glob("*.ipynb")) == [p.stem for p in SOURCES]


@pytest.mark.parametrize("source", SOURCES, ids=lambda p: p.stem)
def test_ipynb_in_sync_with_py_and_without_outputs(source):
    """Same cells (type and source) in both files; the .ipynb holds no outputs, so it stays small and
    deterministic. Fix a mismatch with `jupytext --sync notebooks/<name>.py`."""
    py = jupytext.read(source)
    ipynb = jupytext.read(source.with_suffix(".ipynb"))
    assert _cells(ipynb) == _cells(py), f"{source.name} and its .ipynb differ: run `jupytext --sync {source}`"
    assert py.metadata["jupytext"]["formats"] == "ipynb,py:percent"
    assert py.metadata["kernelspec"]["name"] == KERNEL
    raw = nbformat.read(source.with_suffix(".ipynb"), as_version=4)
    for cell in raw.cells:
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, \
                f"{source.with_suffix('.ipynb').name} has outputs: clear them (`jupytext --sync` writes none)"


def test_python3_kernel_runs_this_interpreter(fast_env):
    """Fails, not skips, when the kernel is missing or belongs to another environment."""
    from jupyter_client.kernelspec import KernelSpecManager, NoSuchKernel

    try:
        KernelSpecManager().get_kernel_spec(KERNEL)
    except NoSuchKernel:
        pytest.fail(f"no Jupyter kernel named {KERNEL!r}: {FIX}")
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("import sys; print(sys.prefix)")])
    _client(nb).execute()
    prefix = nb.cells[0].outputs[0]["text"].strip()
    assert Path(prefix) == Path(sys.prefix), f"kernel {KERNEL!r} runs {prefix}, not {sys.prefix}: {FIX}"


# about 2.5-4 s each (kernel start included): under the ~5 s of the `slow` marker
@pytest.mark.parametrize("source", SOURCES, ids=lambda p: p.stem)
def test_notebook_executes_in_fast_mode(source, fast_env):
    """Execute the .py in memory; any failing cell (an assert of the notebook) fails the test."""
    before = sorted(p.name for p in NOTEBOOKS.iterdir())
    nb = jupytext.read(source)
    _client(nb).execute()
    errors = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"]
    assert not errors, errors
    printed = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "FAST = True" in printed, "the notebook did not run in its fast mode (EHSS_FAST=1)"
    assert sorted(p.name for p in NOTEBOOKS.iterdir()) == before, "the notebook wrote files into notebooks/"
