"""The notebooks run without error at their reduced size and draw their figures."""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
FIGURES = (
    "funnels_on_road.png",
    "episode.html",
    "rollout.png",
    "cost_curve.png",
    "bound_vs_test.png",
)


def test_notebooks_have_no_committed_outputs():
    for path in NOTEBOOKS.glob("*.ipynb"):
        nb = nbformat.read(path, as_version=4)
        for cell in nb.cells:
            if cell.cell_type == "code":
                assert not cell.outputs and cell.execution_count is None, path.name


def _run_notebook(name: str, tmp_path, monkeypatch):
    """Executes ``notebooks/name`` at its reduced size, writing under ``tmp_path / "out"``;
    returns the executed notebook (a failing cell fails the test)."""
    monkeypatch.setenv("DRAKE_FUNNELS_NOTEBOOK_SMALL", "1")
    monkeypatch.setenv("DRAKE_FUNNELS_NOTEBOOK_OUT", str(tmp_path / "out"))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOKS)}}
    )
    try:
        client.execute()
    except Exception as err:  # nbclient raises CellExecutionError with the traceback
        pytest.fail(f"notebook failed: {err}")
    errors = [
        o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"
    ]
    assert not errors
    return nb


def test_highway_pac_bayes_notebook(tmp_path, monkeypatch):
    _run_notebook("highway_pac_bayes.ipynb", tmp_path, monkeypatch)
    assert os.environ["DRAKE_FUNNELS_NOTEBOOK_SMALL"] == "1"
    for name in FIGURES:
        assert (tmp_path / "out" / "figures" / name).stat().st_size > 1000, name


def test_drone_pac_bayes_notebook(tmp_path, monkeypatch):
    _run_notebook("drone_pac_bayes.ipynb", tmp_path, monkeypatch)
    figures = ("field.png", "depth.png", "funnels_top.png", "test_plan.png", "bound_vs_test.png")
    for name in figures:
        assert (tmp_path / "out" / "figures" / name).stat().st_size > 1000, name
    for name in ("summary.json", "funnels/certificate.json"):
        assert (tmp_path / "out" / name).is_file(), name
