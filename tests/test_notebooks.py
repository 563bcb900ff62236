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
_WHILE_LOOP_GRAD = "Reverse-mode differentiation does not work for lax.while_loop"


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


def solve_is_differentiable() -> tuple[bool, str]:
    """Whether ``jax.grad`` goes through :func:`jaxdetumble.solve` (notebook 03 needs it).

    Traced by ``eval_shape`` only (nothing is compiled). Only JAX's refusal to
    reverse-differentiate the solver's ``while_loop`` counts as "not differentiable"; any other
    error is a failure of the feature and is raised.
    """
    import jax

    import jaxdetumble as jd

    scenario = jd.load_scenario("paper")
    try:
        jax.eval_shape(jax.grad(lambda s: jd.solve(s, nodes=4).cost), scenario)
    except ValueError as e:
        if _WHILE_LOOP_GRAD in str(e):
            return False, "jaxdetumble.solve is not differentiable in this checkout (jax.grad " \
                          "refuses its while_loop); notebook 03 needs the implicit-gradient feature"
        raise
    return True, ""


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
    if path.name == "03_gradients.ipynb":
        ok, why = solve_is_differentiable()
        if not ok:
            pytest.skip(why)
    run_notebook(path, tmp_path, monkeypatch)
