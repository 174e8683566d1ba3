"""Smoke tests of the throughput / scaling / compile benchmarks, and the two numerical facts
they rest on: the numba reference loop is the JAX naive integrator to round-off, and the
structured O(N) solve is the dense K^-1 product (these two are real checks, not timings)."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from benchmarks.speed import numba_ref
from benchmarks.speed.throughput import jax_naive_fn, naive_state, random_start
from granjax import Params, model
from granjax.system import ChainInverse, chain_solve, make_system

needs_numba = pytest.mark.skipif(not numba_ref.available(), reason="numba not installed")


_solve = jax.jit(chain_solve)


def _K(N, J):
    """K[n, i] = (1 + (-1)^(i+n) J) (N + 1 - max(i, n)), in numpy (no per-shape compiles)."""
    n = np.arange(1, N + 1)
    return (1.0 + np.where((n[:, None] + n[None, :]) % 2 == 0, 1.0, -1.0) * J) * \
        (N + 1 - np.maximum(n[:, None], n[None, :]))


@pytest.mark.parametrize("N", [1, 200])
def test_structured_solve_equals_dense(N):
    J = 0.5
    K = _K(N, J)
    np.testing.assert_array_equal(K, np.asarray(model.chain_matrix(N, J)))
    b = np.random.default_rng(N).normal(size=(3, N))
    x = np.asarray(_solve(jnp.asarray(b), J))
    x_ref = np.linalg.solve(K, b.T).T
    assert np.max(np.abs(x - x_ref)) <= 1e-12 * np.max(np.abs(x_ref))
    # residual of the structured solution itself (K from its definition)
    assert np.max(np.abs(x @ K.T - b)) <= 1e-12 * N * np.max(np.abs(b))


def test_structured_solve_other_J_and_gradient():
    """Other J (including 0 and > 1) and d/dJ against the dense solve's derivative."""
    N = 9
    b = jnp.asarray(np.random.default_rng(0).normal(size=N))
    for J in (0.0, 0.2, 1.7):
        x_ref = np.linalg.solve(_K(N, J), np.asarray(b))
        np.testing.assert_allclose(np.asarray(_solve(b, J)), x_ref, rtol=0, atol=1e-13)
    # d/dJ of |x|^2 with x = K^-1 b: -2 x^T K^-1 (dK/dJ) x, dK/dJ = K(J=1) - K(J=0)
    g = jax.jit(jax.grad(lambda J: jnp.sum(chain_solve(b, J) ** 2)))(0.5)
    K, dK = _K(N, 0.5), _K(N, 1.0) - _K(N, 0.0)
    x = np.linalg.solve(K, np.asarray(b))
    g_ref = -2.0 * x @ np.linalg.solve(K, dK @ x)
    assert abs(float(g) - g_ref) <= 1e-12 * abs(g_ref)


def test_chain_inverse_operator():
    """ChainInverse is K^-1 as an operator (the trajectory of naive.advance with it in place
    of the dense K^-1 is compared in test_quick_benchmarks_run, through scaling.run)."""
    N = 12
    op = ChainInverse(N=N, J=jnp.asarray(0.5))
    Kinv = np.linalg.inv(_K(N, 0.5))
    np.testing.assert_allclose(np.asarray(jax.jit(lambda o: o.dense())(op)), Kinv, rtol=0, atol=1e-13)
    b = np.random.default_rng(3).normal(size=(N, 2))
    np.testing.assert_allclose(np.asarray(jax.jit(lambda o, v: o @ v)(op, jnp.asarray(b))),
                               Kinv @ b, rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match="size 12"):
        op @ jnp.ones(5)


@needs_numba
def test_numba_naive_equals_jax():
    """Same start, 300 steps at dt = 0.01, a batch of three angles: equal to round-off
    (hops identical, angles/velocities to 1e-11)."""
    N, B, n, dt = 10, 2, 300, 0.01  # the shapes of the quick benchmarks: one compilation
    p = Params.from_degrees(N=N, phi=24.0)
    sys0 = make_system(p)
    phis = np.radians([20.0, 30.0])
    th, om = random_start(B, N, float(p.phi_s), 0, np.float64)
    st = jax.vmap(naive_state)(jnp.asarray(th), jnp.asarray(om))
    out = jax_naive_fn(sys0, n, dt)(jnp.asarray(phis), st)
    t1, w1, k1, d1, hops = numba_ref.naive_rk4_batch(
        th, om, np.zeros((B, N)), np.zeros(B), np.asarray(sys0.Kinv), np.asarray(sys0.W), phis,
        float(p.phi_s), 1.0, n, dt)
    assert hops == int(np.sum(np.asarray(out.n_hops))) > 0
    np.testing.assert_array_equal(k1, np.asarray(out.k))
    np.testing.assert_allclose(t1, np.asarray(out.theta), rtol=0, atol=1e-11)
    np.testing.assert_allclose(w1, np.asarray(out.omega), rtol=0, atol=1e-11)
    np.testing.assert_allclose(d1, np.asarray(out.dissipated), rtol=1e-11)


@needs_numba
def test_quick_benchmarks_run(tmp_path):
    from benchmarks.speed import compile_time, scaling, throughput

    r = throughput.run(True, str(tmp_path))
    assert all(x["numba_us_per_angle_step"] > 0 and x["jax_us_per_angle_step"] > 0 for x in r["naive"])
    assert all(x["finite"] and x["max_abs_omega_diff"] < 1e-10 for x in r["naive"])
    o = r["orbit"]
    assert all(0 < x["rel_err"] < 1e-2 and x["events"] > 0 for x in o["solve_ivp"])
    s = scaling.run(True, str(tmp_path))
    assert all(x["max_abs_omega_diff"] < 1e-10 for x in s["steps"])
    c = compile_time.run(True, str(tmp_path))
    assert c["total_recompiles"] == 0
    for name in ("throughput_quick", "scaling_quick", "compile_quick"):
        js = json.loads((tmp_path / f"{name}.json").read_text())
        assert js["environment"]["cpu_count"] >= 1
        assert (tmp_path / f"{name}.md").read_text().startswith("#")


def test_make_system_solve_choice():
    from granjax.system import STRUCTURED_MIN_N
    p = Params.from_degrees(N=STRUCTURED_MIN_N, phi=24.0)
    kinv = lambda p, **kw: jax.eval_shape(lambda: make_system(p, **kw)).Kinv  # no compilation
    assert isinstance(kinv(p), ChainInverse)
    assert not isinstance(kinv(p, solve="dense"), ChainInverse)
    assert not isinstance(kinv(Params.from_degrees(N=STRUCTURED_MIN_N - 1)), ChainInverse)
    assert isinstance(kinv(Params.from_degrees(N=10), solve="structured"), ChainInverse)
    with pytest.raises(ValueError, match="solve"):
        make_system(p, solve="lu")
