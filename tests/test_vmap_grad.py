"""vmap equals one-at-a-time; jax.grad and jax.jacfwd run through a simulation (event times
differentiated by the implicit function theorem) and agree with finite differences over a
short horizon (before chaos amplifies everything)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax.drivers import run_pile, simulate, sweep
from granjax.params import Params, RunSpec

SHORT = RunSpec(dt=0.01, t_transient=0.0, t_average=5.0, batches=1)  # 5 chunks of 100 steps


@pytest.mark.parametrize("batching", ["vmap", "map"])
@pytest.mark.parametrize("method", ["stickslip", "naive"])
def test_vmapped_sweep_equals_one_at_a_time(method, batching):
    run = dataclasses.replace(SHORT, method=method, batching=batching)
    phis = [18.0, 24.0, 30.0]
    batch, _, _ = sweep(Params.from_degrees(N=6), phis, run)
    for phi, rb in zip(phis, batch):
        r1 = simulate(Params.from_degrees(N=6, phi=phi), run)
        np.testing.assert_allclose(rb.raw["theta"], r1.raw["theta"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(rb.raw["omega"], r1.raw["omega"], rtol=0, atol=1e-12)
        np.testing.assert_allclose(rb["v_mean"], r1["v_mean"], rtol=1e-12, atol=1e-12)
        assert rb.raw["k1"].tolist() == r1.raw["k1"].tolist()


def _displacement_sum(phi, rho, kind):
    """The summed displacement of a short run, with (itself, its hop count) as aux: the value
    and the hop count come out of the differentiated programs, so no third program is
    compiled for them (the forward-mode program's primal is the plain run)."""
    p = Params(N=3, phi=phi, phi_s=jnp.radians(40.0), rho=rho, J=0.5)
    run = RunSpec(dt=0.01, t_transient=0.0, t_average=3.0, batches=1, chunk=50)
    out = run_pile(p, jax.random.PRNGKey(3), run, loop_kind=kind)
    s = jnp.sum(out["marks"][-1] - out["marks"][0])
    return s, (s, out["n_hops"])


def test_grad_through_a_simulation_matches_forward_mode_and_finite_differences():
    phi0, rho0 = jnp.radians(24.0), jnp.asarray(1.0)
    f_rev = jax.jit(jax.grad(lambda a, b: _displacement_sum(a, b, "checkpointed"), argnums=(0, 1),
                             has_aux=True))
    g_rev, (v_rev, _) = f_rev(phi0, rho0)
    f_fwd = jax.jit(jax.jacfwd(lambda a, b: _displacement_sum(a, b, "lax"), argnums=(0, 1),
                               has_aux=True))
    g_fwd, (v_fwd, n_hops) = f_fwd(phi0, rho0)
    f = lambda a, b: f_fwd(a, b)[1][0]  # the value of the "lax" run (the same compiled program)
    eps = 1e-6
    fd = ((f(phi0 + eps, rho0) - f(phi0 - eps, rho0)) / (2 * eps),
          (f(phi0, rho0 + eps) - f(phi0, rho0 - eps)) / (2 * eps))
    assert float(v_rev) == pytest.approx(float(v_fwd), rel=1e-12)  # both loops: one trajectory
    for gr, gf, gd in zip(g_rev, g_fwd, fd):
        assert np.isfinite(float(gr))
        assert float(gr) == pytest.approx(float(gf), rel=1e-10)
        assert float(gr) == pytest.approx(float(gd), rel=1e-6)
    # the run crossed traps, so the event-time terms were exercised
    assert int(n_hops) > 0
