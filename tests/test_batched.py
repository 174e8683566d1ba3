"""The masked (branch-free) stick-slip iteration, the program for vmapped batches
(``StickSlip(masked=True)``, chosen by the driver under ``batching="vmap"``): the same numbers
as the branching one to round-off over short horizons, the same events, rest kept bit-exactly,
energy never rising, the one-grain orbit unchanged, and a batch whose members reach their
targets at different iterations."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax as gj
from granjax import drivers
from granjax.integrators import stickslip

N = 12
PHIS = [17.0, 21.0, 25.0, 29.0, 33.0]  # below and above phi_s's hysteresis, many events


def _batch(start="random", phis=PHIS, n_warm=150):
    p0 = gj.Params.from_degrees(N=N, phi=20.0)
    params = eqx.tree_at(lambda p: p.phi, p0, jnp.radians(jnp.asarray(phis)))
    axes = drivers.batch_axes(params)
    run = gj.RunSpec(dt=0.01, start=start)
    keys = jax.random.split(jax.random.PRNGKey(7), len(phis))

    def init(p, k):
        sys = drivers.system_of(p, run)
        return run.integrator.init(sys, *drivers.initial_arrays(sys, k, run))

    st = jax.jit(jax.vmap(init, in_axes=(axes, 0)))(params, keys)
    if n_warm:  # the branching program of the comparisons below: no program of its own
        st = _one_at_a_time(gj.StickSlip(), params, st, n_warm)
    return params, st


# The step count is a traced argument: one program per integrator and batch shape serves every
# horizon (the warm-up, the comparisons, the rest check)
@eqx.filter_jit
def _vmapped_advance(integ, params, st, n):
    def adv(p, s):
        return integ.advance(drivers.system_of(p, gj.RunSpec(dt=0.01)), s, n, 0.01)
    return jax.vmap(adv, in_axes=(drivers.batch_axes(params), 0))(params, st)


def _vmapped(integ, params, st, n):
    return _vmapped_advance(integ, params, st, jnp.asarray(n))


@eqx.filter_jit
def _map_advance(integ, params, st, n):
    batched, shared = eqx.partition(params, lambda x: jnp.ndim(x) > 0)

    def adv(a):
        p, s = eqx.combine(a[0], shared), a[1]
        return integ.advance(drivers.system_of(p, gj.RunSpec(dt=0.01)), s, n, 0.01)
    return jax.lax.map(adv, (batched, st))


def _one_at_a_time(integ, params, st, n):
    return _map_advance(integ, params, st, jnp.asarray(n))


@pytest.fixture(scope="module")
def flowing():
    params, st = _batch()
    n = 200  # 2 time units: chaos has not yet amplified round-off beyond 1e-12
    masked = _vmapped(gj.StickSlip(masked=True), params, st, n)
    branch = _one_at_a_time(gj.StickSlip(), params, st, n)
    return st, masked, branch


def test_masked_vmap_equals_branching_one_at_a_time(flowing):
    st, masked, branch = flowing
    events = np.asarray(branch.n_hops - st.n_hops + branch.n_catches - st.n_catches
                        + branch.n_slips - st.n_slips)
    assert events.min() > 0  # every member met events in the window (the test can see them)
    np.testing.assert_allclose(masked.theta, branch.theta, rtol=0, atol=1e-12)
    np.testing.assert_allclose(masked.omega, branch.omega, rtol=0, atol=1e-11)
    np.testing.assert_allclose(masked.dissipated, branch.dissipated, rtol=1e-12)
    for f in ("k", "held", "step", "n_hops", "n_catches", "n_slips", "n_iter", "stalled"):
        assert np.array_equal(getattr(masked, f), getattr(branch, f)), f
    np.testing.assert_allclose(masked.t, branch.t, rtol=0, atol=1e-12)


def test_members_reach_their_targets_at_different_iterations(flowing):
    st, masked, _ = flowing
    iters = np.asarray(masked.n_iter - st.n_iter)
    assert iters.max() > iters.min()  # the batch loop ran past some members' targets
    assert np.all(np.asarray(masked.step - st.step) == 200)  # and left them there


def test_masked_keeps_rest_bit_exactly():
    # five angles below phi_s as the flowing batch has: the same masked program
    params, st = _batch(start="rest", phis=[5.0, 9.0, 12.0, 15.0, 18.0], n_warm=0)
    out = _vmapped(gj.StickSlip(masked=True), params, st, 300)
    phi_s = float(gj.Params.from_degrees(N=N).phi_s)
    assert np.all(np.asarray(out.theta) == np.float64(-phi_s) * np.ones(1))
    assert np.all(np.asarray(out.omega) == 0.0)
    assert np.all(np.asarray(out.held))
    assert np.all(np.asarray(out.dissipated) == 0.0)
    assert np.all(np.asarray(out.k) == 0.0)


def test_driver_uses_masked_under_vmap_and_energy_never_rises():
    run = gj.RunSpec(dt=0.01, t_transient=1.0, t_average=2.3, replicas=2, batches=2, chunk=40,
                     batching="vmap")  # 230 steps: chunks of 40 and a traced remainder
    assert drivers.integrator_of(run).masked
    assert not drivers.integrator_of(gj.RunSpec(batching="map")).masked
    res = gj.sweep(gj.Params.from_degrees(N=N), [19.0, 27.0], run, progress=False)
    for r in res.results:
        assert np.all(r.raw["max_energy_rise"] <= 1e-10)
        assert np.all(r.raw["stalled"] == 0)
        assert np.all(np.isfinite(r.raw["theta"]))


def test_masked_one_grain_orbit_equals_branching():
    p = gj.Params.from_degrees(N=1, phi=30.0)
    params = eqx.tree_at(lambda q: q.phi, p, jnp.radians(jnp.asarray([30.0, 35.0])))
    axes = drivers.batch_axes(params)
    run = gj.RunSpec(dt=0.01)

    def init(q):
        sys = drivers.system_of(q, run)
        return run.integrator.init(sys, jnp.zeros(1), -jnp.ones(1) * 0.5, jnp.zeros(1, bool))
    st = jax.jit(jax.vmap(init, in_axes=(axes,)))(params)
    masked = _vmapped(gj.StickSlip(masked=True), params, st, 1000)
    branch = _one_at_a_time(gj.StickSlip(), params, st, 1000)
    assert np.all(np.asarray(branch.n_hops) >= 5)
    np.testing.assert_allclose(masked.theta, branch.theta, rtol=0, atol=1e-13)
    np.testing.assert_allclose(masked.omega, branch.omega, rtol=0, atol=1e-13)
    assert np.array_equal(masked.k, branch.k)


def test_masked_single_pile_without_vmap_equals_branching():
    p = gj.Params.from_degrees(N=N, phi=25.0)
    run = gj.RunSpec(dt=0.01)
    sys = drivers.system_of(p, run)
    st = run.integrator.init(sys, *drivers.initial_arrays(sys, jax.random.PRNGKey(1), run))
    a = jax.jit(lambda s: stickslip.advance(sys, s, 150, 0.01, masked=True))(st)
    b = jax.jit(lambda s: stickslip.advance(sys, s, 150, 0.01))(st)
    np.testing.assert_allclose(a.theta, b.theta, rtol=0, atol=1e-12)
    assert np.array_equal(a.k, b.k) and int(a.n_iter) == int(b.n_iter)
