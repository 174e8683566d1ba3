"""The notebooks run top to bottom (their code cells, in order, headless)."""

import json
from pathlib import Path

import matplotlib
import numpy as np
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


def _check_sensitivity(ns):
    from granjax import sensitivity

    # one grain: the simulated gradient is the exact one (closed form) to 1e-6
    for f, g in zip(ns["phis1"], ns["dv1"]):
        ex = sensitivity.gradient(ns["ref"].replace(phi=np.radians(f)), ns["run1"], "v_top",
                                  ["phi"], method="closed_form")["grad"]["phi"]
        assert g == pytest.approx(ex, rel=1e-6)
    assert np.all(np.diff(ns["dv_exact"]) < 0)  # dv/dphi decreases with phi here
    # the pile: every number shown is finite, the estimator has error bars
    for k in ("H", "H_err", "dH", "dH_err", "slope", "slope_err"):
        assert np.all(np.isfinite(ns[k])) and len(ns[k]) == len(ns["phis"]), k
    assert np.all(ns["dH_err"] > 0) and all(g["method"] == "fd" for g in ns["grads"])


CASES = {
    # notebook: (replacements making its settings smaller for the test, check of its namespace)
    "quickstart.ipynb": ({"t_transient=100, t_average=100": "t_transient=5, t_average=5"},
                         _check_quickstart),
    # already on CI settings (N = 20, a few hundred time units): run as committed
    "exploration.ipynb": ({}, _check_exploration),
    "sensitivity.ipynb": ({"t_transient=300, t_average=400, replicas=4":
                           "t_transient=50, t_average=100, replicas=2",
                           "[20.0, 24.0, 28.0, 32.0, 36.0]": "[20.0, 28.0, 36.0]",
                           "np.linspace(19.0, 37.0, 60)": "np.linspace(19.0, 37.0, 10)"},
                          _check_sensitivity),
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
