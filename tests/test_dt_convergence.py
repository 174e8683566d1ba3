"""(e), short honest version: the bulk flow depth H_b at phi = 20 deg does not depend on dt.

The full check (N = 50, long transients and averages, 8 replicas) is a benchmark that CI
does not run: ``python -m benchmarks dtconv``. This version uses N = 20 and 4 replicas with
the same seeds at both steps; the notes' naive numbers moved by ~10 combined standard
errors between dt = 0.02 and 0.01 at N = 50."""

import numpy as np

from granjax.drivers import simulate
from granjax.params import Params, RunSpec


def test_H_b_agrees_between_dt_002_and_001():
    p = Params.from_degrees(N=20, phi=20.0)
    out = {}
    for dt in (0.02, 0.01):
        run = RunSpec(dt=dt, t_transient=200.0, t_average=300.0, replicas=4, seed=7)
        res = simulate(p, run)
        out[dt] = (res["H_b"], res["H_b_err"])
        assert 1.0 < res["H_b"] < 2 * 20  # H_b = 4Q^2/(3E) exceeds N for plug-like profiles
        assert np.isfinite(res["H_b_err"]) and res["H_b_err"] > 0
    (h1, e1), (h2, e2) = out[0.02], out[0.01]
    assert abs(h1 - h2) <= 3 * np.hypot(e1, e2), out
