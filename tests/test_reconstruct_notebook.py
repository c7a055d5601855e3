"""The quickstart notebook runs top to bottom (small random VGGT when no checkpoint is set)."""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
from nbclient import NotebookClient

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "quickstart.ipynb"


def test_reconstruct_quickstart_notebook_runs(tmp_path, monkeypatch):
    monkeypatch.delenv("JAXSPARSE_CHECKPOINT", raising=False)
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    client = NotebookClient(
        notebook, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    text = "\n".join(
        out.get("text", "") for cell in notebook.cells if cell.cell_type == "code" for out in cell.get("outputs", [])
    )
    assert "mean block sparsity" in text and "speed-up" in text
    assert (tmp_path / "quickstart_out" / "points.ply").exists()
    assert os.path.getsize(tmp_path / "quickstart_out" / "points.ply") > 1000
