"""``Result`` and ``SweepResult`` as containers: a mapping, a named tuple, JSON with the
precision, pandas DataFrames (one row per angle)."""

import json
import math
import sys

import numpy as np
import pytest

import granjax
from granjax import Params, Result, RunSpec, SweepResult, cli, results
from granjax.results import MEASURES

RUN = RunSpec(dt=0.01, t_transient=1.0, t_average=2.0, batches=2, seed=3)
TINY = ["--N", "3", "--t-transient", "1", "--t-average", "2", "--dt", "0.01"]


@pytest.fixture(scope="module")
def res():
    return granjax.simulate(Params.from_degrees(N=3, phi=24.0), RUN, progress=False)


@pytest.fixture(scope="module")
def swept():
    return granjax.sweep(Params.from_degrees(N=3), [20.0, 24.0], RUN, progress=False)


def test_result_is_a_read_only_mapping(res):
    assert "H_b" in res and "H_b_err" in res and "nonsense" not in res
    assert len(res) == len(res.stats) == len(list(res))
    assert set(res.keys()) == set(res.stats) and list(res) == list(res.stats)
    d = dict(res)
    assert d.keys() == res.stats.keys() and d["H_b"] == res["H_b"]
    assert res.get("nonsense", 7) == 7
    with pytest.raises(KeyError):
        res["nonsense"]
    with pytest.raises(TypeError):
        res["H_b"] = 1.0  # read-only
    assert res == res and res != granjax.simulate  # identity, never an array comparison
    assert {res: 1}[res] == 1  # hashable


def test_result_records_its_precision(res):
    assert res.dtype == "float64" == res.run["dtype"]
    j = res.to_json()
    assert j["dtype"] == "float64"
    # extended, nothing dropped: the statistics, counters, parameters and settings are there
    for k in ("v_mean", "Q", "H_b", "H_b_err", "hops", "steps", "N", "phi", "dt", "t_average",
              "method", "batches", "wall_s", "compile_s", "error_source"):
        assert k in j, k
    json.dumps(j, allow_nan=False)


def test_dtype_falls_back_to_the_raw_arrays():
    r = Result(params={}, run={}, stats={}, raw=dict(marks=np.zeros((3, 2), np.float32)))
    assert r.dtype == "float32"


def test_float32_run_says_so_in_its_json(capsys):
    rc = cli.main(["simulate", *TINY, "--phi", "24", "--float32", "--json", "--no-progress"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    j = json.loads(out)
    assert j["dtype"] == "float32"


def test_result_to_dataframe_is_one_row(res):
    df = res.to_dataframe()
    assert len(df) == 1
    row = df.iloc[0]
    for k in ("N", "phi", "phi_s", "rho", "J", "dt", "t_average", "method", "dtype"):
        assert k in df.columns, k
    for k in MEASURES:
        assert row[k] == pytest.approx(res[k]) and k + "_err" in df.columns
        assert row[k + "_err"] == pytest.approx(res[k + "_err"], nan_ok=True)
    assert row["phi"] == pytest.approx(24.0) and row["dtype"] == "float64"


def test_sweep_result_unpacks_and_exports(swept):
    assert isinstance(swept, SweepResult) and isinstance(swept, tuple)
    rs, wall_s, compile_s = swept  # the contract: a 3-tuple
    assert rs is swept.results and wall_s == swept.wall_s and compile_s == swept.compile_s
    assert len(rs) == 2 and all(isinstance(r, Result) for r in rs)
    assert all(r.dtype == "float64" for r in rs)
    js = swept.to_json()
    assert [j["phi"] for j in js] == pytest.approx([20.0, 24.0])
    assert all(j["dtype"] == "float64" for j in js)
    df = swept.to_dataframe()
    assert len(df) == 2 and list(df["phi"]) == pytest.approx([20.0, 24.0])
    for k in MEASURES:
        assert list(df[k]) == pytest.approx([r[k] for r in rs])
        assert k + "_err" in df.columns
    assert (df["N"] == 3).all() and (df["dtype"] == "float64").all()


def test_dataframe_without_pandas_names_the_extra(res, swept, monkeypatch):
    monkeypatch.setitem(sys.modules, "pandas", None)  # import pandas raises ImportError
    for f in (res.to_dataframe, swept.to_dataframe):
        with pytest.raises(ImportError, match=r"pip install 'granjax\[dataframe\]'"):
            f()
    assert "granjax[dataframe]" in results.DATAFRAME_HINT


def test_rows_keep_nan_as_no_estimate():
    # one replica, one batch: no error estimate; the row says NaN, the JSON null
    stats = {k: 1.0 for k in MEASURES} | {k + "_err": math.nan for k in MEASURES}
    stats |= dict(v_mean=np.ones(2), v_mean_err=np.full(2, np.nan),
                  error_source="none (one replica, one batch)")
    r = Result(params=dict(N=2, phi=24.0), run=dict(dtype="float64"), stats=stats, raw={})
    row = r.row()
    assert math.isnan(row["H_b_err"]) and row["H_b"] == 1.0 and row["dtype"] == "float64"


def test_porcelain_paths_keep_every_character():
    # " M path": the first status letter is a space; the first path once lost its first letter
    from granjax.provenance import porcelain_paths
    status = " M granjax/drivers.py\nM  README.md\nMM docs/cli.md\n"
    assert porcelain_paths(status) == ["granjax/drivers.py", "README.md", "docs/cli.md"]
    assert porcelain_paths("") == []
