"""(b) Energy: never rises between checks, and the budget E_start - E_end = dissipated closes.

The residual of the budget is the RK4 truncation error of the smooth pieces; the stiffest
piece is the quadratic friction (rate 2 rho |theta'| lambda_max(K^-1 W) ~ 120 per time unit
at N = 50 for |theta'| ~ 1), so N = 50 is checked at dt = 0.005 and N = 10 at dt = 0.01."""

import pytest

from granjax.drivers import simulate
from granjax.params import Params, RunSpec


@pytest.mark.parametrize("N, phi, dt, t_avg", [(10, 30.0, 0.01, 200.0), (50, 24.0, 0.005, 40.0),
                                             (10, 45.0, 0.01, 50.0)])
def test_energy_never_rises_and_budget_closes(N, phi, dt, t_avg):
    run = RunSpec(dt=dt, t_transient=0.0, t_average=t_avg, batches=2, chunk=50)
    res = simulate(Params.from_degrees(N=N, phi=phi), run)
    raw = res.raw
    D = float(raw["dissipated"][0])
    assert D > 1.0  # a flowing run
    assert float(raw["max_energy_rise"][0]) <= 1e-9 * D
    budget = float(raw["energy_start"][0] - raw["energy_end"][0])
    assert abs(budget - D) <= 1e-6 * D, (budget, D, (budget - D) / D)
    assert int(raw["n_hops"][0]) > 0


def test_catch_energy_is_counted_as_dissipated():
    """A slowly moving pile whose layers get caught: the inelastic catches are in the budget."""
    run = RunSpec(dt=0.01, t_transient=0.0, t_average=100.0, batches=2, omega0=0.3, v_catch=0.05)
    res = simulate(Params.from_degrees(N=10, phi=10.0), run)
    raw = res.raw
    assert int(raw["n_catches"][0]) > 0
    D = float(raw["dissipated"][0])
    budget = float(raw["energy_start"][0] - raw["energy_end"][0])
    assert abs(budget - D) <= 1e-6 * D, (budget, D)
