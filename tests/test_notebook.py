# SPDX-License-Identifier: Apache-2.0
"""The worked notebook executes headless (nbclient) on the CPU, with its outputs produced afresh."""

from __future__ import annotations

from pathlib import Path

import pytest

NB = Path(__file__).resolve().parent.parent / "notebooks" / "column_collapse.ipynb"


def test_notebook_executes(tmp_path):
    """Runs every cell of notebooks/column_collapse.ipynb in a fresh kernel (timeout 240 s a cell); the stored
    notebook has its outputs cleared, and the executed one shows the velocity image and the energy figure."""
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(NB, as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), "store the notebook cleared"
    client = nbclient.NotebookClient(
        nb, timeout=240, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}
    )
    client.execute()
    images = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 2
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.outputs)
    assert "L_f =" in text and "energy balance error" in text
