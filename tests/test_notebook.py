"""The example notebook runs on the emulator, and shows sweeps and decompositions as HTML."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import pytest

NOTEBOOK = Path(__file__).resolve().parents[1] / "examples" / "emulator.ipynb"


@pytest.mark.slow
def test_example_notebook_runs_and_shows_the_layers(tmp_path, monkeypatch):
    import nbformat
    from nbclient import NotebookClient

    # The kernel is this interpreter (the test environment), whatever "python3" is registered as.
    spec = tmp_path / "kernels" / "mpitof-test"
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "mpitof test", "language": "python",
    }))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = NotebookClient(nb, timeout=120, kernel_name="mpitof-test", resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    html = {}
    for index, cell in enumerate(nb.cells):
        for output in cell.get("outputs", []):
            assert output.get("output_type") != "error", output
            data = output.get("data", {})
            if "text/html" in data:
                html[index] = data["text/html"]
    shown = "\n".join(html.values())
    # The solved sweep names the paper's three layers by depth and carries thumbnails.
    for depth in ("0.30 m", "3.68 m", "8.07 m"):
        assert f"{depth}</th>" in shown
    assert "calibration " in shown and "data:image/png;base64," in shown
    assert "<b>mpitof Decomposition</b>" in shown and "<b>mpitof SolveSummary</b>" in shown
    images = sum("image/png" in o.get("data", {}) for c in nb.cells for o in c.get("outputs", []))
    assert images == 2  # Fig. 3 and Fig. 4


def test_sweep_html_without_a_decomposition_and_without_matplotlib(tmp_path, monkeypatch):
    from mpitof import notebook
    from mpitof.calibration.capture import capture_target

    sweep = capture_target("emulator://flat?width=16&height=12&model=ideal", [1, 2, 3], 47_000.0, path=tmp_path / "s.h5")
    text = sweep._repr_html_()
    assert "3 frames x 4 buckets x 12 x 16 pixels" in text and "not solved" in text
    assert "emulator scene flat" in text and re.search(r"base64,[A-Za-z0-9+/=]{100,}", text)
    monkeypatch.setitem(sys.modules, "mpitof.plots", None)  # as if matplotlib were missing
    text = notebook.sweep_html(sweep)
    assert "base64" not in text and "matplotlib is not installed" in text and "47 ms" in text
