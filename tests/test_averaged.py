"""(d) The no-trap averaged model: a strictly linear profile in closed form."""

import numpy as np
import pytest

from granjax import exact, model
from granjax.drivers import simulate
from granjax.params import Params, RunSpec


@pytest.mark.parametrize("N, phi_deg", [(1, 24.0), (10, 20.0), (50, 24.0)])
def test_averaged_model_gives_closed_form_linear_profile(N, phi_deg):
    p = Params.from_degrees(N=N, phi=phi_deg)
    rate = float(exact.averaged_rate(p.phi, p.phi_s, p.rho))
    period = 2 * float(p.phi_s) / rate  # every layer turns at the same rate in the steady state
    t_avg = 12 * period
    n = int(round(t_avg / 0.01))
    # transient: the slowest relaxation mode (rate 2 rho |w| lambda_min(K^-1 W)) must decay
    # to round-off, exp(-40)
    K = np.asarray(model.chain_matrix(N, float(p.J)))
    lam_min = np.linalg.eigvals(np.linalg.solve(K, np.diag(np.arange(N, 0, -1.0)))).real.min()
    t_tr = 40.0 / (2 * float(p.rho) * rate * lam_min)
    run = RunSpec(dt=t_avg / n, t_transient=t_tr, t_average=t_avg,
                  model="averaged", batches=3, omega0=0.5)
    res = simulate(p, run)
    v = np.asarray(res["v_mean"])
    expect = np.asarray(exact.averaged_profile(N, p.phi, p.phi_s, p.rho))
    np.testing.assert_allclose(v, expect, rtol=1e-10, atol=0)
    # strictly linear: constant gradient, H_b = 4 Q^2 / (3 E) of a linear profile
    assert np.ptp(np.diff(np.concatenate([[0.0], v]))) < 1e-10 * v[-1]
    assert res["Gamma_s"] == pytest.approx(v[0], rel=1e-10)
