"""The state of a pile and the constants derived from the parameters, as pytrees.

``PileState`` is what every integrator advances; ``System`` holds what the right-hand side
needs (built inside ``jit`` from ``Params`` so that gradients flow through K(J), phi, ...).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from . import model
from .params import Params

__all__ = ["System", "PileState", "make_system", "constrained_inverse", "spd_inverse"]


class System(eqx.Module):
    """Derived constants of Eq. (7) for one parameter set (radians, time units)."""

    N: int = eqx.field(static=True)
    trap: bool = eqx.field(static=True)  # False: the averaged (no-trap) model
    phi: jax.Array
    phi_s: jax.Array
    rho: jax.Array
    J: jax.Array
    K: jax.Array  # (N, N) inertia of Eq. (7) times W
    Kinv: jax.Array  # K^-1
    W: jax.Array  # (N,) N + 1 - n
    lower: jax.Array  # -sin(phi_s + phi)
    upper: jax.Array  # sin(phi_s - phi)

    def force(self, theta, omega):
        """g(theta, theta') per unit weight: Eq. (7) or the averaged model."""
        if self.trap:
            return model.force(theta, omega, self.phi, self.rho)
        return model.averaged_force(theta, omega, self.phi, self.phi_s, self.rho)

    def energy(self, theta, omega, k):
        return model.energy(theta, omega, k, self.phi, self.phi_s, self.J)

    def displacement(self, theta, k):
        return model.displacement(theta, k, self.phi_s)


def make_system(params: Params, trap: bool = True, dtype=None) -> System:
    dtype = dtype or jnp.result_type(float)
    N = params.N
    cast = lambda x: jnp.asarray(x, dtype)
    phi, phi_s, rho, J = cast(params.phi), cast(params.phi_s), cast(params.rho), cast(params.J)
    K = model.chain_matrix(N, J).astype(dtype)
    Kinv = constrained_inverse(K, jnp.zeros(N, bool))
    lower, upper = model.trap_bounds(phi, phi_s)
    return System(N=N, trap=trap, phi=phi, phi_s=phi_s, rho=rho, J=J, K=K, Kinv=Kinv,
                  W=model.weights(N, dtype), lower=lower, upper=upper)


def constrained_inverse(K: jax.Array, held: jax.Array) -> jax.Array:
    """P = (K_FF)^-1 on the free layers F, zero on held rows and columns (from scratch).

    With held layers at rest (theta''_H = 0) the free accelerations are P W g."""
    free = ~held
    both = free[:, None] & free[None, :]
    eye = jnp.eye(K.shape[0], dtype=K.dtype)
    P = spd_inverse(jnp.where(both, K, eye))
    P = 0.5 * (P + P.T)
    return jnp.where(both, P, 0.0)


def spd_inverse(A: jax.Array) -> jax.Array:
    """Inverse of a symmetric positive definite matrix by Gauss-Jordan elimination without
    pivoting (stable for SPD matrices, like Cholesky): N rank-one sweeps.

    Not ``jnp.linalg.inv`` or a Cholesky solve: on XLA:CPU (jax 0.10) their triangular solves
    take ~8-15 ms for a 50 x 50 matrix, these sweeps ~0.1 ms (measured)."""
    n = A.shape[0]
    idx = jnp.arange(n)

    def sweep(k, A):
        e = (idx == k).astype(A.dtype)
        row = lax.dynamic_index_in_dim(A, k, axis=0, keepdims=False)
        col = lax.dynamic_index_in_dim(A, k, axis=1, keepdims=False)
        r = (row * (1.0 - e) + e) / (row @ e)  # row k, pivot replaced by 1, over the pivot
        f = col * (1.0 - e)  # column k without the pivot
        keep = 1.0 - e
        B = A * keep[None, :] * keep[:, None] + jnp.outer(e, r)
        return B - jnp.outer(f, r)

    return lax.fori_loop(0, n, sweep, A)


class PileState(eqx.Module):
    """State of one pile.

    theta: wrapped angles in [-phi_s, phi_s] (held layers sit at -phi_s), radians.
    omega: theta', rad per time unit. k: net forward re-indexings (float, exact integers).
    held: layers at rest in their trap. dissipated: energy dissipated since the start.
    t: time; step: grid steps completed. P: constrained inverse (stick-slip only).
    acc, react: theta'' and (for held layers) the force the chain asks of the trap, at the
    current state (carried so that each RK4 step reuses the previous end-point evaluation).
    fresh: layers caught during the current grid step (not released by detection until the
    next one, which prevents catch/release cycles at one instant).
    Counters: hops (crossings passed), catches, slips, iterations (sub-steps), stalled.
    """

    t: jax.Array
    step: jax.Array
    theta: jax.Array
    omega: jax.Array
    k: jax.Array
    held: jax.Array
    dissipated: jax.Array
    P: jax.Array
    acc: jax.Array
    react: jax.Array
    fresh: jax.Array
    n_hops: jax.Array
    n_catches: jax.Array
    n_slips: jax.Array
    n_iter: jax.Array
    stalled: jax.Array
