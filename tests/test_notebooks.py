"""The notebooks: committed without outputs, and each runs top to bottom at its small size.

Every notebook is executed in a fresh kernel (nbclient) with ``JAXDETUMBLE_NB_SIZE=small``, the
checkout on ``PYTHONPATH`` and its files written under the test's ``tmp_path``; a cell that
raises (the notebooks assert on their own results) fails the test with the cell's traceback.
"""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK_DIR = ROOT / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
EXPECTED = ["01_paper_reproduction.ipynb", "02_monte_carlo.ipynb", "03_gradients.ipynb"]
CELL_TIMEOUT_S = 600


def test_the_notebooks_are_there():
    assert [p.name for p in NOTEBOOKS] == EXPECTED


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_committed_without_outputs(path):
    """Outputs are stripped before committing (the repository holds sources, not results)."""
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    for i, cell in enumerate(nb.cells):
        if cell.cell_type == "code":
            assert not cell.outputs and cell.execution_count is None, (
                f"{path.name}: cell {i} has outputs; strip them before committing (e.g. "
                "jupyter nbconvert --clear-output --inplace notebooks/*.ipynb)")
        assert "attachments" not in cell or not cell.attachments, f"{path.name}: cell {i} attachments"


def run_notebook(path: Path, out: Path, monkeypatch) -> None:
    monkeypatch.setenv("JAXDETUMBLE_NB_SIZE", "small")
    monkeypatch.setenv("JAXDETUMBLE_NB_OUT", str(out))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(
        [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                            resources={"metadata": {"path": str(NOTEBOOK_DIR)}})
    client.execute()


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs(path, tmp_path, monkeypatch):
    run_notebook(path, tmp_path, monkeypatch)
