"""Smoke runs of the work-precision, Lyapunov and stress benchmarks (``--quick``: N = 1, a few
time units; not measurements): each writes its files and its numbers are sane. One module-scoped
output folder, the three run in one process so that their compiled programs are shared."""

import json
import math

import pytest

from benchmarks.accuracy import lyapunov, stress, workprec


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    lyapunov.run(True, str(d))
    workprec.run(True, str(d))
    stress.run(True, str(d))
    return d


def _load(out, name):
    assert (out / f"{name}.md").stat().st_size > 0
    js = json.loads((out / f"{name}.json").read_text())
    assert js["environment"]["x64"] is True and js["environment"]["cpu_count"] >= 1
    return js


def test_lyapunov_quick(out):
    js = _load(out, "lyapunov_quick")
    (r,) = js["results"]
    # one grain: a limit cycle, whose largest exponent is 0; a short window leaves a
    # within-period wobble of the tangent's length, nothing like the N = 50 value (~0.9)
    assert math.isfinite(r["lam"]) and abs(r["lam"]) < 0.5
    assert r["fd_check"]["rel_diff"] < 1e-5  # the tangent is the derivative of the trajectory


def test_workprec_quick(out):
    js = _load(out, "workprec_quick")
    for part in ("orbit", "traj", "stats"):
        assert (out / f"workprec_quick_{part}.png").stat().st_size > 1000
    rows = {(r["curve"], r["dt_nominal"]): r for r in js["orbit"]["rows"]}
    # the accurate method beats the naive one by orders of magnitude on the exact orbit
    assert rows[("stickslip", 0.02)]["rel_err"] < 1e-7
    assert rows[("naive", 0.02)]["rel_err"] > 1e-3
    assert rows[("reference", 0.005)]["rel_err"] < rows[("stickslip", 0.02)]["rel_err"]
    for t in js["traj"]:
        for r in t["rows"]:
            assert math.isfinite(r["err_s"]) and r["wall_s"] > 0
    for r in js["stats"]["rows"]:
        assert r["H_b"] == pytest.approx(4.0 / 3.0, rel=1e-12)  # one layer: 4 v^2 / (3 v^2)
        assert 0.0 < r["Gamma_s"] < 2.0


def test_stress_quick(out):
    js = _load(out, "stress_quick")
    rows = js["rows"]
    assert rows and not [r["case"] for r in rows if r["verdict"] == "fail"]
    refused = [r for r in rows if r["case"] == "dt = 1.01 x limit"]
    assert refused and refused[0]["numbers"]["error"] == "ValueError"
    assert "| case |" in (out / "stress_quick.md").read_text()


def test_snapshot_compare_says_what_differs():
    # the comparison of `python -m benchmarks snapshot --compare` (the runs themselves are the
    # driver paths the other tests cover)
    import numpy as np

    from benchmarks.accuracy.snapshot import compare
    a = dict(x=np.array([1.0, np.nan]), k=np.array([1, 2]), only_a=np.zeros(1))
    same, lines = compare(a, dict(x=np.array([1.0, np.nan]), k=np.array([1, 2]), only_a=np.zeros(1)))
    assert same and all(ln.endswith("identical") for ln in lines)
    same, lines = compare(a, dict(x=np.array([1.0 + 2.0**-52, np.nan]), k=np.array([1, 2]),
                                  only_b=np.zeros(1)))
    assert not same
    assert [ln for ln in lines if ln.startswith("x:")] == ["x: differs, max |a - b| = 2.22e-16"]
    assert "only_a: only in the first" in lines and "only_b: only in the second" in lines
    assert compare(dict(x=np.zeros(2)), dict(x=np.zeros(3)))[1] == ["x: shapes (2,) and (3,)"]
