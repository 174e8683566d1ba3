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


def test_a_stalled_run_stops_and_is_raised(monkeypatch, request):
    # With no budget for events (sub-steps beyond one per grid step), the first event stalls:
    # the run must stop there (time not advanced past it), be flagged, and be raised.
    import jax

    from granjax import programs
    from granjax.drivers import initial_state
    from granjax.integrators import stickslip
    from granjax.system import make_system

    monkeypatch.setattr(stickslip, "MAX_ITER_PER_STEP", 0)
    # the patched budget is baked into the programs compiled here but is in no key: keep them
    # out of the session's program store (which every worker reads) and drop them afterwards
    monkeypatch.setattr(programs, "store_dir", lambda: None)
    request.addfinalizer(jax.clear_caches)
    p = Params.from_degrees(N=7, phi=30.0)  # a size no other test compiles: traced anew
    run = RunSpec(dt=0.01, t_transient=0.0, t_average=5.0)
    sys = make_system(p)
    st0 = initial_state(sys, jax.random.PRNGKey(0), run)
    st = jax.jit(lambda s: stickslip.advance(sys, s, 500, run.dt))(st0)
    assert int(st.stalled) == 1
    assert int(st.n_hops) + int(st.n_catches) + int(st.n_slips) == 1  # stopped at the first event
    assert int(st.n_iter) - int(st0.n_iter) < 500
    assert float(st.t) < 5.0 - 1e-9  # time stopped where it stalled
    with pytest.raises(SimulationError, match="stalled"):
        simulate(p, run)
