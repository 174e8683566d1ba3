"""The constant matrices of Eq. (7), the energy and the O(N) products."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax import model


@pytest.mark.parametrize("N", [1, 2, 7, 50])
@pytest.mark.parametrize("J", [0.0, 0.5, 2.0])
def test_chain_matrix_structure(N, J):
    K = np.asarray(model.chain_matrix(N, J))
    n = np.arange(1, N + 1)
    expect = (1 + (-1.0) ** (n[:, None] + n[None, :]) * J) * (N + 1 - np.maximum(n[:, None], n[None, :]))
    np.testing.assert_allclose(K, expect, rtol=0, atol=0)
    # K = L^T L + J (L D)^T (L D): symmetric positive definite
    L = np.tril(np.ones((N, N)))
    D = np.diag((-1.0) ** n)
    np.testing.assert_allclose(K, L.T @ L + J * (L @ D).T @ (L @ D), atol=1e-12)
    assert np.linalg.eigvalsh(K).min() > 0
    # the O(N) product and the kinetic energy agree with the dense ones
    v = np.random.default_rng(N).normal(size=N)
    np.testing.assert_allclose(model.k_matvec(jnp.asarray(v), J), K @ v, rtol=1e-12, atol=1e-10)
    assert float(model.kinetic_energy(jnp.asarray(v), J)) == pytest.approx(0.5 * v @ K @ v, rel=1e-12)


def test_eq7_rows_are_M_times_weights():
    # M_{n,i} = [1 + (-1)^(i+n) J] [N + 1 - max(i, n)] / (N + 1 - n) (the paper's Eq. (7))
    N, J = 6, 0.5
    n = np.arange(1, N + 1)
    M = ((1 + (-1.0) ** (n[:, None] + n[None, :]) * J) * (N + 1 - np.maximum(n[:, None], n[None, :]))
         / (N + 1 - n)[:, None])
    np.testing.assert_allclose(np.asarray(model.chain_matrix(N, J)), M * np.asarray(model.weights(N))[:, None],
                               atol=1e-12)


def test_energy_is_continuous_across_reindexing():
    phi, phi_s = np.radians(24.0), np.radians(40.0)
    th = jnp.array([-phi_s, 0.1])
    k = jnp.array([3.0, 0.0])
    om = jnp.array([-0.3, 0.2])
    e_before = model.energy(th, om, k, phi, phi_s, 0.5)
    e_after = model.energy(th.at[0].set(phi_s), om, k.at[0].add(1.0), phi, phi_s, 0.5)
    assert float(e_before) == pytest.approx(float(e_after), abs=1e-13)
    # and so is the displacement bookkeeping
    x0 = model.displacement(th, k, phi_s)
    x1 = model.displacement(th.at[0].set(phi_s), k.at[0].add(1.0), phi_s)
    np.testing.assert_allclose(x0, x1, atol=1e-14)


def test_energy_rate_is_minus_dissipation():
    """d(T + U)/dt = -rho sum W |theta'|^3 along Eq. (7) (the + sign of U is the right one)."""
    N, J, rho = 5, 0.5, 1.3
    phi, phi_s = np.radians(24.0), np.radians(40.0)
    K = model.chain_matrix(N, J)
    W = model.weights(N)
    key = jax.random.PRNGKey(1)
    th = jax.random.uniform(key, (N,), minval=-phi_s, maxval=phi_s)
    om = jax.random.normal(jax.random.PRNGKey(2), (N,))
    acc = jnp.linalg.solve(K, W * model.force(th, om, phi, rho))
    k = jnp.zeros(N)
    dE = jax.jvp(lambda t, o: model.energy(t, o, k, phi, phi_s, J), (th, om), (om, acc))[1]
    assert float(dE) == pytest.approx(-float(model.dissipation_rate(om, rho)), rel=1e-12)


def test_trap_bounds_point_into_the_kink_below_phi_s():
    phi_s = np.radians(40.0)
    for phi_deg in [-30.0, 0.0, 24.0, 39.5]:
        lo, hi = model.trap_bounds(np.radians(phi_deg), phi_s)
        assert lo < 0 < hi
    lo, hi = model.trap_bounds(np.radians(41.0), phi_s)
    assert hi < 0
