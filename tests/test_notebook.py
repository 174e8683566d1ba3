"""The notebooks run top to bottom (their code cells, in order, headless)."""

import json
from pathlib import Path

import numpy as np
import matplotlib
import pytest

matplotlib.use("Agg")

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def _check_quickstart(ns):
    assert ns["res"]["H_b"] >= 0.0
    assert len(ns["results"]) == 4


def _check_exploration(ns):
    assert ns["res"]["H_b"] >= 0.0
    assert len(ns["results"]) == len(ns["phis"])
    assert set(ns["variants"]) == {"reference (rho = 1, J = 0.5)", "rho = 2", "J = 1"}
    for r in ns["up"], ns["down"]:
        assert np.all(np.isfinite(r["Gamma_s"])) and np.all(np.isfinite(r["H_b"]))
    assert np.all(np.diff(ns["up"]["phi_deg"]) > 0) and np.all(np.diff(ns["down"]["phi_deg"]) < 0)


CASES = {
    # notebook: (replacements making its settings smaller for the test, check of its namespace)
    "quickstart.ipynb": ({"t_transient=100, t_average=100": "t_transient=5, t_average=5"},
                         _check_quickstart),
    # already on CI settings (N = 20, a few hundred time units): run as committed
    "exploration.ipynb": ({}, _check_exploration),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_notebook_runs(name, monkeypatch):
    import matplotlib.pyplot as plt

    monkeypatch.setattr(plt, "show", lambda *a, **k: plt.close("all"))
    path = NOTEBOOKS / name
    nb = json.loads(path.read_text())
    cells = nb["cells"]
    code = [c["source"] if isinstance(c["source"], str) else "".join(c["source"])
            for c in cells if c["cell_type"] == "code"]
    assert code
    # committed without outputs
    assert all(not c.get("outputs") and c.get("execution_count") is None
               for c in cells if c["cell_type"] == "code")
    replacements, check = CASES[name]
    ns = {}
    for src in code:
        for old, new in replacements.items():
            src = src.replace(old, new)
        exec(compile(src, str(path), "exec"), ns)
    plt.close("all")
    check(ns)
