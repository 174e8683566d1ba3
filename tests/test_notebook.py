"""The quick-start notebook runs top to bottom (its code cells, in order, headless)."""

import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "quickstart.ipynb"


def test_quickstart_notebook_runs(monkeypatch):
    import matplotlib.pyplot as plt

    monkeypatch.setattr(plt, "show", lambda *a, **k: plt.close("all"))
    cells = json.loads(NOTEBOOK.read_text())["cells"]
    code = [c["source"] if isinstance(c["source"], str) else "".join(c["source"])
            for c in cells if c["cell_type"] == "code"]
    assert code
    ns = {}
    for src in code:
        # small settings for the test: shorter runs than the notebook's
        src = src.replace("t_transient=100, t_average=100", "t_transient=5, t_average=5")
        exec(compile(src, str(NOTEBOOK), "exec"), ns)
    assert ns["res"]["H_b"] >= 0.0
    assert len(ns["results"]) == 4
