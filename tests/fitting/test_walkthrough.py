"""The jupytext walkthrough (examples/fit_walkthrough.py) executes as a notebook, quick setting."""

from __future__ import annotations

from pathlib import Path

import jupytext
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[2]


def test_walkthrough_notebook_runs(tmp_path, monkeypatch):
    monkeypatch.setenv("WALKTHROUGH_QUICK", "1")
    monkeypatch.setenv("WALKTHROUGH_OUT", str(tmp_path))
    nb = jupytext.read(ROOT / "examples" / "fit_walkthrough.py")
    NotebookClient(nb, timeout=1200, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}).execute()
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "weakest-determined combination" in text and "k_drag" in text
    assert (tmp_path / "data" / "truth.json").is_file()
