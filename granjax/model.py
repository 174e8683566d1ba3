"""The simplified model, Eq. (7), written so that a computer can use it.

Multiplying Eq. (7) by (N + 1 - n) gives

    K theta'' = W g(theta, theta'),     g_n = sin(theta_n - phi) - rho |theta'_n| theta'_n,
    K[n, i] = (1 + (-1)^(i+n) J) (N + 1 - max(i, n)),     W = diag(N + 1 - n),

with layers n = 1..N (index 0 = bottom layer in arrays). K is constant, symmetric positive
definite: K = L^T L + J (L D)^T (L D), L the lower-triangular matrix of ones, D = diag((-1)^n),
so K v = revcumsum(cumsum(v)) + J D revcumsum(cumsum(D v)) costs O(N).

Conventions (checked against the paper, see README): the potential energy is
U = + sum_n (N+1-n) cos(theta_n - phi) (the printed Eq. (4) has the wrong sign); the top of a
bump is theta = phi; downhill flow has theta' < 0: a grain goes from +phi_s (just after
re-indexing) down to -phi_s, then re-indexes onto the next grain (theta jumps to +phi_s,
k_n += 1). The trap is the re-indexing point theta = +-phi_s itself: there the force jumps from
-sin(phi_s + phi) (the -phi_s side) to sin(phi_s - phi) (the +phi_s side), both pointing into
the kink when |phi| < phi_s. All angles in radians, times in (d/g)^1/2.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "chain_matrix", "weights", "alternating", "k_matvec", "kinetic_energy", "potential_energy",
    "energy", "dissipation_rate", "force", "averaged_force", "trap_bounds", "lambda_max",
    "displacement", "hop_drop", "revcumsum",
]


def weights(N: int, dtype=None) -> jax.Array:
    """W_n = N + 1 - n, the number of grains at and above layer n (n = 1..N).

    Args:
        N: number of layers (Python int, static: it fixes the shape).
        dtype: dtype of the result; None (default) gives the default float dtype (float64 when
            ``jax_enable_x64`` is on).
    Returns:
        (N,) array (N, N - 1, ..., 1): index 0 is layer 1 (on the bottom), index N - 1 the free
        surface.
    """
    return jnp.arange(N, 0, -1, dtype=dtype or jnp.result_type(float))


def alternating(N: int, dtype=None) -> jax.Array:
    """D_n = (-1)^n for n = 1..N.

    Args:
        N: number of layers (Python int, static: it fixes the shape).
        dtype: dtype of the result; None (default) gives the default float dtype.
    Returns:
        (N,) array (-1, +1, -1, ...): index 0 is layer 1, so it starts at -1.
    """
    return jnp.where(jnp.arange(1, N + 1) % 2 == 0, 1.0, -1.0).astype(dtype or jnp.result_type(float))


def chain_matrix(N: int, J, xp=jnp) -> jax.Array | np.ndarray:
    """K[n, i] = (1 + (-1)^(i+n) J) (N + 1 - max(i, n)): the constant inertia of Eq. (7).

    The inertia matrix of Eq. (7) with row n multiplied by W_n = N + 1 - n; symmetric positive
    definite for J >= 0 (K = L^T L + J (L D)^T (L D)). Dense: ``k_matvec`` applies it in O(N).

    Args:
        N: number of layers (Python int, static: it fixes the shape).
        J: moment of inertia of a grain about its diameter, units m d^2; a scalar, may be traced
            (K is differentiable in J).
        xp: the array module, ``jax.numpy`` (default) or ``numpy`` (host-side checks: float64,
            nothing traced or compiled; the same numbers in float64, the entries being exact
            products of small integers and 1 +- J).
    Returns:
        (N, N) float array (units m d^2, like J); row and column 0 belong to layer 1 (the bottom).
    """
    n = xp.arange(1, N + 1)
    sign = xp.where((n[:, None] + n[None, :]) % 2 == 0, 1.0, -1.0)
    depth = (N + 1 - xp.maximum(n[:, None], n[None, :])).astype(xp.result_type(float))
    return (1.0 + sign * J) * depth


def revcumsum(x):
    """Reverse cumulative sum along the last axis: out[..., i] = sum_{j >= i} x[..., j].

    With ``jnp.cumsum`` it gives the O(N) product L^T L v of ``k_matvec`` (L the lower-triangular
    matrix of ones: cumsum is L v, revcumsum is L^T v).

    Args:
        x: (..., N) array (may be traced; leading axes are a batch).
    Returns:
        (..., N) array of the shape and dtype of ``x``.
    """
    return jnp.flip(jnp.cumsum(jnp.flip(x, -1), -1), -1)


def k_matvec(v: jax.Array, J) -> jax.Array:
    """K v in O(N): L^T L v + J D L^T L D v (L = lower-triangular ones).

    Equal to ``chain_matrix(N, J) @ v`` up to round-off, without forming K.

    Args:
        v: (..., N) array along the layers (layer 1 first), e.g. theta'' in rad per time unit^2;
            leading axes are a batch. May be traced.
        J: moment of inertia of a grain, units m d^2 (scalar, may be traced).
    Returns:
        (..., N) array K v, of the shape and dtype of ``v``.
    """
    D = alternating(v.shape[-1], v.dtype)
    return revcumsum(jnp.cumsum(v, -1)) + J * D * revcumsum(jnp.cumsum(D * v, -1))


def kinetic_energy(omega: jax.Array, J) -> jax.Array:
    """T = 1/2 theta'^T K theta' = 1/2 (|L theta'|^2 + J |L D theta'|^2) (translation + spin).

    Args:
        omega: (..., N) theta', rad per time unit (time unit (d/g)^1/2); leading axes are a
            batch. May be traced.
        J: moment of inertia of a grain, units m d^2 (scalar, may be traced).
    Returns:
        (...) kinetic energy T of the pile, units m g d.
    """
    D = alternating(omega.shape[-1], omega.dtype)
    return 0.5 * (jnp.sum(jnp.cumsum(omega, -1) ** 2, -1) + J * jnp.sum(jnp.cumsum(D * omega, -1) ** 2, -1))


def hop_drop(phi, phi_s):
    """Height (per unit weight) a layer loses in one forward re-indexing: 2 sin(phi_s) sin(phi).

    Both arguments may be traced arrays; they broadcast.

    Args:
        phi: incline angle, rad.
        phi_s: static angle, rad (grains of a layer are 2 sin(phi_s) apart).
    Returns:
        Array of the broadcast shape: the drop in grain diameters d, i.e. the energy in m g d
        lost per unit weight (per grain above and at the layer).
    """
    return 2.0 * jnp.sin(phi_s) * jnp.sin(phi)


def potential_energy(theta, k, phi, phi_s):
    """U = sum_n W_n [cos(theta_n - phi) - 2 sin(phi_s) sin(phi) k_n], continuous across
    re-indexing (k_n = net forward re-indexings of layer n).

    The plus sign of the cos term is the corrected Eq. (4) (module docstring, README).

    All arguments may be traced; leading axes of theta and k are a batch.

    Args:
        theta: (..., N) wrapped angles, rad, in [-phi_s, phi_s] (layer 1 first).
        k: (..., N) net forward re-indexings of each layer (float holding integers).
        phi: incline angle, rad (scalar).
        phi_s: static angle, rad (scalar).
    Returns:
        (...) potential energy U, units m g d.
    """
    W = weights(theta.shape[-1], theta.dtype)
    return jnp.sum(W * (jnp.cos(theta - phi) - hop_drop(phi, phi_s) * k), -1)


def energy(theta, omega, k, phi, phi_s, J):
    """E = T + U - 2 sin(phi_s) sin(phi) sum (N+1-n) k_n. Never increases in the exact dynamics.

    (``potential_energy`` already contains the hop term.)

    All arguments may be traced; leading axes of the (..., N) arrays are a batch.

    Args:
        theta: (..., N) wrapped angles, rad, in [-phi_s, phi_s].
        omega: (..., N) theta', rad per time unit.
        k: (..., N) net forward re-indexings (float holding integers).
        phi: incline angle, rad (scalar).
        phi_s: static angle, rad (scalar).
        J: moment of inertia of a grain, units m d^2 (scalar).
    Returns:
        (...) total energy E = T + U, units m g d; continuous across re-indexing.
    """
    return kinetic_energy(omega, J) + potential_energy(theta, k, phi, phi_s)


def dissipation_rate(omega, rho):
    """rho sum_n (N+1-n) |theta'_n|^3 = -dE/dt of Eq. (7) (energy per time unit).

    Args:
        omega: (..., N) theta', rad per time unit; leading axes are a batch. May be traced.
        rho: quadratic-friction (restitution) coefficient, >= 0 (scalar, may be traced).
    Returns:
        (...) dissipation rate >= 0, units m g d per time unit (d/g)^1/2.
    """
    W = weights(omega.shape[-1], omega.dtype)
    return rho * jnp.sum(W * jnp.abs(omega) ** 3, -1)


def force(theta, omega, phi, rho):
    """g_n = sin(theta_n - phi) - rho |theta'_n| theta'_n (per unit weight of the layers above).

    The smooth force of the current cell: the kink at theta = +-phi_s is not seen here, the
    integrators handle the re-indexing. Elementwise.

    All arguments may be traced and broadcast.

    Args:
        theta: (..., N) angles, rad (wrapped in [-phi_s, phi_s] for the force of the current cell).
        omega: (..., N) theta', rad per time unit.
        phi: incline angle, rad (scalar).
        rho: quadratic-friction coefficient, >= 0 (scalar).
    Returns:
        (..., N) g, dimensionless (units of m g per grain): the right-hand side of Eq. (7)
        before the multiplication by W.
    """
    return jnp.sin(theta - phi) - rho * jnp.abs(omega) * omega


def averaged_force(theta, omega, phi, phi_s, rho):
    """No-trap model: sin(theta - phi) replaced by its mean over a cell, -sin(phi_s) sin(phi)/phi_s.

    All arguments may be traced and broadcast.

    Args:
        theta: (..., N) angles, rad; only their shape and dtype are used (no trap, no kink).
        omega: (..., N) theta', rad per time unit.
        phi: incline angle, rad (scalar).
        phi_s: static angle, rad (scalar), > 0.
        rho: quadratic-friction coefficient, >= 0 (scalar).
    Returns:
        (..., N) force per unit weight, dimensionless (units of m g per grain), like ``force``.
    """
    return -jnp.sin(phi_s) * jnp.sin(phi) / phi_s * jnp.ones_like(theta) - rho * jnp.abs(omega) * omega


def trap_bounds(phi, phi_s):
    """(lower, upper) = (-sin(phi_s + phi), sin(phi_s - phi)): the one-sided forces at a trap.
    A layer held at rest stays held while the force the chain asks of it lies inside.

    Both arguments may be traced arrays; they broadcast.

    Args:
        phi: incline angle, rad.
        phi_s: static angle, rad.
    Returns:
        (lower, upper): two arrays of the broadcast shape, per unit weight (units of m g per
        grain); lower < 0 < upper for |phi| < phi_s. A force above ``upper`` pushes the layer
        forward (onto +phi_s), below ``lower`` backward.
    """
    return -jnp.sin(phi_s + phi), jnp.sin(phi_s - phi)


def lambda_max(N: int, J) -> float:
    """Largest eigenvalue of K^-1 W (concrete; used for the stability estimate).

    Computed in numpy float64 (K itself too: nothing is compiled, where 15 eager JAX operations
    cost ~0.5 s of compilation in a fresh process; dense inverse and eigvalsh, O(N^3)), outside
    of any trace.

    Args:
        N: number of layers (Python int).
        J: moment of inertia of a grain, units m d^2; a concrete number (converted by ``float``).
    Returns:
        Python float, units of (time unit)^-2 = g/d: sqrt(lambda_max) is the fastest angular
        frequency of the linearised trap oscillations, in rad per time unit.
    Raises:
        TypeError: (``jax.errors.ConcretizationTypeError``) when ``J`` is a tracer, e.g. under
            ``jit`` or ``grad``.
    """
    K = chain_matrix(N, float(J), xp=np)
    W = np.arange(N, 0, -1, dtype=np.float64)
    # K^-1 W is similar to W^1/2 K^-1 W^1/2 (symmetric): use eigvalsh.
    Ws = np.sqrt(W)
    Kinv = np.linalg.inv(K)
    return float(np.linalg.eigvalsh(Ws[:, None] * Kinv * Ws[None, :]).max())


def displacement(theta, k, phi_s):
    """Downhill position of grain n relative to grain n-1: x_n = 2 sin(phi_s) k_n - sin(theta_n).

    Continuous in time (the exact projection of Eq. (1), no cos ~ 1), so the mean relative
    velocity over a window is its increment divided by the window's length.

    All arguments may be traced; leading axes are a batch.

    Args:
        theta: (..., N) wrapped angles, rad, in [-phi_s, phi_s].
        k: (..., N) net forward re-indexings (float holding integers).
        phi_s: static angle, rad (scalar).
    Returns:
        (..., N) relative positions x_n, in grain diameters d (layer 1 relative to the bottom);
        the velocity of layer n, in (g d)^1/2, is the rate of change of sum_{i <= n} x_i.
    """
    return 2.0 * jnp.sin(phi_s) * k - jnp.sin(theta)
