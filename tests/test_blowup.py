"""Blow-ups are raised with a hint, never returned as NaN observables."""

import pytest

from granjax.drivers import SimulationError, run_batch, simulate
from granjax.params import Params, RunSpec


@pytest.mark.parametrize("method", ["stickslip", "naive"])
def test_blowup_is_raised_with_a_hint(method):
    # Far too fast a start for dt = 0.05 at N = 10 (friction stiffness 2 rho |w| lambda_max dt
    # ~ 40): the state runs away. run_batch skips the up-front dt check on purpose.
    p = Params.from_degrees(N=10, phi=30.0)
    run = RunSpec(dt=0.05, t_transient=0.0, t_average=20.0, omega0=40.0, method=method)
    with pytest.raises(SimulationError, match="smaller --dt"):
        run_batch(p, run)


def test_unstable_dt_is_refused_before_running():
    with pytest.raises(ValueError, match="^dt = .*stability limit"):
        simulate(Params.from_degrees(N=50), RunSpec(dt=0.1))
