"""Every notebook executes headless from a fresh install; a failing cell fails the test."""

import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = sorted((Path(__file__).parent.parent / "notebooks").glob("*.ipynb"))


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    """One compilation-cache folder for the notebooks of this run (never the user's)."""
    return tmp_path_factory.mktemp("nb-cache")


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
@pytest.mark.slow
def test_notebook_executes(path, tmp_path, monkeypatch, cache_dir):
    monkeypatch.setenv("DIFFLIGHT_CACHE_DIR", str(cache_dir))
    monkeypatch.setenv("PYTHONPATH", str(NOTEBOOKS[0].parent.parent))  # this checkout's code
    monkeypatch.setenv("DIFFLIGHT_NB_SIZE", "32")
    monkeypatch.setenv("DIFFLIGHT_NB_QUICK", "1")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3",
                   resources={"metadata": {"path": str(tmp_path)}}).execute()


def test_a_failing_cell_fails(tmp_path):
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell("raise RuntimeError('boom')")])
    from nbclient.exceptions import CellExecutionError

    with pytest.raises(CellExecutionError, match="boom"):
        NotebookClient(nb, timeout=60, kernel_name="python3").execute()


def test_committed_notebooks_have_no_outputs():
    """Outputs are stripped before commit (see README, "Notebooks")."""
    for path in NOTEBOOKS:
        nb = nbformat.read(path, as_version=4)
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert not cell.outputs and cell.execution_count is None, path.name
    assert os.path.isdir(Path(__file__).parent.parent / "notebooks")
