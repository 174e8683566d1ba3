"""(a) A pile at rest in its traps stays exactly at rest below phi_s, and flows above."""

import numpy as np
import pytest

from granjax.drivers import sweep
from granjax.params import Params, RunSpec


@pytest.mark.parametrize("N", [1, 10, 50])
def test_rest_stays_exactly_at_rest(N):
    phis = [0.0, 14.0, 30.0, 39.5]
    # chunk = 50, as tests/test_energy.py, so that both share one program: 2000 chunk ends, each
    # recomputing P and settling the held set, and still nothing moves
    run = RunSpec(dt=0.01, t_transient=0.0, t_average=1000.0, start="rest", batches=2, chunk=50)
    results, _, _ = sweep(Params.from_degrees(N=N), phis, run)
    for res in results:
        raw = res.raw
        phi_s = np.radians(40.0)
        # bit-exact: nothing moved at all in 10^5 steps
        assert np.all(raw["theta"] == -phi_s), res.params
        assert np.all(raw["omega"] == 0.0)
        assert np.all(raw["held"])
        assert np.all(raw["k1"] == 0.0)
        assert np.all(raw["dissipated"] == 0.0)
        assert np.all(raw["energy_end"] == raw["energy_start"])
        assert np.all(np.asarray(res["v_mean"]) == 0.0)
        assert res["H_b"] == 0.0 and res["Gamma_s"] == 0.0
        assert int(raw["steps"][0]) == 100_000


@pytest.mark.parametrize("N", [1, 10])
def test_rest_flows_above_phi_s(N):
    # the rest run's settings but its duration: the programs of the test above (N = 1, 10)
    run = RunSpec(dt=0.01, t_transient=0.0, t_average=50.0, start="rest", batches=2, chunk=50)
    results, _, _ = sweep(Params.from_degrees(N=N), [40.5, 45.0], run)
    for res in results:
        v = np.asarray(res["v_mean"])
        assert np.all(v > 0.1), (res.params, v)
        assert not np.any(res.raw["held"])
