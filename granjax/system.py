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

__all__ = ["System", "PileState", "make_system", "constrained_inverse", "spd_inverse",
           "chain_solve", "chain_solve_tridiagonal", "ChainInverse", "STRUCTURED_MIN_N"]


class System(eqx.Module):
    """Derived constants of Eq. (7) for one parameter set (radians, time units)."""

    N: int = eqx.field(static=True)
    trap: bool = eqx.field(static=True)  # False: the averaged (no-trap) model
    phi: jax.Array
    phi_s: jax.Array
    rho: jax.Array
    J: jax.Array
    K: jax.Array  # (N, N) inertia of Eq. (7) times W
    Kinv: jax.Array  # K^-1: dense, or ChainInverse (O(N)) for N >= STRUCTURED_MIN_N; use as Kinv @ v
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


STRUCTURED_MIN_N = 500
"""From this N on, ``make_system`` represents K^-1 by ``ChainInverse`` (O(N) per product)
instead of the dense matrix (O(N^2)): measured by ``python -m benchmarks scaling`` (naive RK4
step, 2-core CPU, load ~2: the structured solve is 1.8x faster for one pile at N = 500 and 5.2x
at N = 1000; for a vmapped batch of 16 the dense matrix-matrix product is as fast at N = 1000
(0.9x) and faster below; for one pile the dense product is faster below N = 500, e.g. 2.3x at
N = 200). Only ``Kinv @ v`` products use it (``granjax.integrators.naive``);
the stick-slip method uses the constrained inverse P."""


def make_system(params, trap: bool = True, dtype=None, solve: str = "auto") -> System:
    """The derived constants of ``params`` (built inside ``jit``, so gradients flow).

    ``solve``: how ``System.Kinv`` applies K^-1: ``"dense"`` (the N x N inverse),
    ``"structured"`` (``ChainInverse``: ``chain_solve``, O(N)) or ``"auto"`` (default:
    structured for N >= ``STRUCTURED_MIN_N``, chosen by measurement)."""
    if solve not in ("auto", "dense", "structured"):
        raise ValueError(f"solve = {solve!r} must be one of 'auto', 'dense', 'structured'")
    dtype = dtype or jnp.result_type(float)
    N = params.N
    cast = lambda x: jnp.asarray(x, dtype)
    phi, phi_s, rho, J = cast(params.phi), cast(params.phi_s), cast(params.rho), cast(params.J)
    K = model.chain_matrix(N, J).astype(dtype)
    if solve == "auto":
        solve = "structured" if N >= STRUCTURED_MIN_N else "dense"
    if solve == "structured":
        Kinv = ChainInverse(N=N, J=J)
    else:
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


# ------------------------------------------------------------------ structured O(N) solve

def _t_matvec(v: jax.Array) -> jax.Array:
    """T v for T = (L^T L)^-1 = Delta Delta^T (Delta = L^-1, the lower bidiagonal difference
    operator): tridiagonal, diagonal (1, 2, ..., 2), off-diagonals -1. Along the last axis."""
    zero = jnp.zeros(v.shape[:-1] + (1,), v.dtype)
    up = jnp.concatenate([v[..., 1:], zero], -1)
    down = jnp.concatenate([zero, v[..., :-1]], -1)
    diag = jnp.where(jnp.arange(v.shape[-1]) == 0, 1.0, 2.0).astype(v.dtype)
    return diag * v - up - down


def chain_solve_tridiagonal(N: int, J, dtype=None):
    """The tridiagonal S = T + J D T D of ``chain_solve`` as (lower, diagonal, upper) bands,
    the layout of ``lax.linalg.tridiagonal_solve`` (lower[0] = upper[-1] = 0).

    Diagonal (1 + J) (1, 2, ..., 2), off-diagonals J - 1 (D T D flips the sign of T's
    off-diagonals). S is symmetric positive definite for J >= 0 (a sum of two SPD matrices)."""
    dtype = dtype or jnp.result_type(float)
    J = jnp.asarray(J, dtype)
    diag = (1.0 + J) * jnp.where(jnp.arange(N) == 0, 1.0, 2.0).astype(dtype)
    off = (J - 1.0) * jnp.ones(N, dtype)
    return off.at[0].set(0.0), diag, off.at[-1].set(0.0)


def chain_solve(b: jax.Array, J) -> jax.Array:
    """K^-1 b in O(N) (along the last axis of ``b``; leading axes are a batch), without
    forming K^-1: the structured alternative to the dense product ``System.Kinv @ b``.

    K = M + J D M D with M = L^T L (L the lower-triangular matrix of ones, D = diag((-1)^n)),
    and M^-1 = T is tridiagonal (``_t_matvec``). Write a = M x, c = M D x: then
    a + J D c = b and T c = D x = D T a. Eliminating a = b - J D c gives

        (T + J D T D) c = D T b,        x = T (b - J D c),

    one tridiagonal SPD solve (LAPACK gtsv through ``lax.linalg.tridiagonal_solve``:
    differentiable, batched) and three O(N) band products. Agrees with the dense K^-1 b to
    ~1e-14 relative at N = 50 (``tests/test_bench_throughput_smoke.py``). Faster than the
    dense product only at large N (see ``docs/benchmarks/scaling.md``). For the free layers
    only (held layers at rest, ``constrained_inverse``) it does not apply as it stands."""
    N = b.shape[-1]
    D = model.alternating(N, b.dtype)
    lo, di, up = chain_solve_tridiagonal(N, J, b.dtype)
    r = D * _t_matvec(b)
    flat = r.reshape(-1, N).T  # (N, batch): the RHS columns of one gtsv call
    c = lax.linalg.tridiagonal_solve(lo, di, up, flat).T.reshape(r.shape)
    return _t_matvec(b - J * D * c)


class ChainInverse(eqx.Module):
    """K^-1 as an operator: ``op @ b`` is ``chain_solve(b, J)`` (O(N) per vector, no N x N
    matrix). A drop-in for the dense ``System.Kinv`` where only products ``Kinv @ v`` are
    taken (``granjax.integrators.naive``); ``dense()`` builds the matrix (for checks)."""

    N: int = eqx.field(static=True)
    J: jax.Array

    @property
    def shape(self):
        return (self.N, self.N)

    def __matmul__(self, b):
        if b.shape[0] != self.N:
            raise ValueError(f"ChainInverse of size {self.N} applied to a vector of length {b.shape[0]}")
        # operator @ (N,) or (N, m): solve along the first axis
        return chain_solve(b.T, self.J).T if b.ndim == 2 else chain_solve(b, self.J)

    def dense(self) -> jax.Array:
        return chain_solve(jnp.eye(self.N, dtype=jnp.result_type(self.J)), self.J).T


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
