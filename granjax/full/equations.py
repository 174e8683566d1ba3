"""The equations of the full model of Andreotti & Douady, Eqs. (3)-(6): configuration-dependent
inertia between shocks, explicit nonlocal shocks at re-indexing (docs/full_model.md has the
derivation). Pure jnp functions of one chain (no state, no integrator).

Kinematics (the exact projection of Eq. (1); x downhill, z along the normal): grain n sits at
G_n = G_(n-1) + u(theta_n), u(theta) = (-sin theta, cos theta), so its velocity is
v_n = sum_(i<=n) theta'_i e(theta_i), e = du/dtheta = (-cos theta, -sin theta); rolling without
sliding gives the spins Omega_n = 2 sum_(i<=n) (-1)^(i+n) theta'_i (Eq. (2)). With
alpha_ij = N + 1 - max(i, j):

    T = 1/2 theta'^T M(theta) theta',   M_ij = alpha_ij [cos(theta_i - theta_j) + (-1)^(i+j) J]
    U = + sum_n (N+1-n) [cos(theta_n - phi) - 2 sin(phi_s) sin(phi) k_n]

(U has the plus sign; the printed Eq. (4) has a minus). M(theta) = K - alpha o (1 - cos), with
K the constant inertia of Eq. (7) (``granjax.model.chain_matrix``): the two agree exactly when
all theta_i are equal. The Euler-Lagrange equations are

    M(theta) theta'' = F(theta, theta'),
    F_n = (N+1-n) sin(theta_n - phi) + sum_i alpha_in sin(theta_i - theta_n) theta'_i^2.

The printed Eq. (5) has theta'_i theta'_n in the inertial term instead of theta'_i^2; that
version does not conserve T + U (``printed_eq5_force`` keeps it for the check). There is no
friction between shocks: ``Params.rho`` is not used by this model.

Shock (layer l reaches -phi_s moving forward, or +phi_s moving backward; it re-indexes onto the
next grain of layer l - 1: theta_l -> -theta_l, k_l += +-1, positions unchanged): the grain
rolls without sliding on the new grain afterwards and the old contact carries no impulse, so the
new velocities are the projection of the old ones onto the new chain's velocities in the
kinetic-energy metric:

    M(theta+) theta'+ = X(theta+, theta-) theta'-,   X_ni = alpha_in [cos(theta_n+ - theta_i-) + (-1)^(i+n) J]

(the unnumbered equation before Eq. (6)): the generalized momenta of the post-shock chain, which
is also the angular momentum of each post-shock sub-chain {n..N} about its contact point, are
conserved. One linear solve. Written as Eq. (6):
M(theta+) (theta'+ - theta'-) = +2 sin(phi_s) alpha_ln sin(theta_n+) |theta'_l-| with
theta_l+ = +phi_s after a forward shock (the printed sign is minus). The kinetic energy lost,
1/2 |V- - V+|^2 in the mass metric, is >= 0 (Pythagoras).

Angles in radians, times in (d/g)^1/2, energies in m g d, layers n = 1..N (array index 0 =
bottom). Shapes: (N,) for per-layer arrays, (N, N) for matrices.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jax import lax

from .. import model
from ..integrators.events import argmin_mask, pick

__all__ = [
    "depth", "inertia", "cross_inertia", "inertial_force", "force", "printed_eq5_force",
    "kinetic_energy", "energy", "energy_scale", "acceleration", "reactions", "shock",
    "release_by_impulse", "project_rest", "cross_matvec", "inertia_matvec",
    "positions", "cartesian_velocities", "spins", "subchain_angular_momenta",
    "restitution", "one_grain_full_mean_velocity", "one_grain_full_period",
    "one_grain_full_entry_speed", "one_grain_full_threshold",
]


# ============================================================================ inertia

def depth(N: int, dtype=None, xp=jnp) -> jax.Array | np.ndarray:
    """alpha_ij = N + 1 - max(i, j) (= L^T L, L the lower-triangular matrix of ones).

    Args:
        N: number of layers.
        dtype: the array's dtype (default: the array module's default float).
        xp: the array module, ``jax.numpy`` (default) or ``numpy`` (host-side estimates).
    Returns:
        (N, N) matrix alpha.
    """
    return model.chain_matrix(N, 0.0, xp=xp).astype(dtype or xp.result_type(float))


def _spin_part(N: int, J, dtype, xp=jnp):
    """J (-1)^(i+j) alpha_ij = K - alpha (configuration independent)."""
    return model.chain_matrix(N, J, xp=xp).astype(dtype) - depth(N, dtype, xp)


def cross_inertia(theta_rows, theta_cols, J, xp=jnp) -> jax.Array | np.ndarray:
    """X_ni = alpha_ni [cos(theta_rows_n - theta_cols_i) + (-1)^(n+i) J] = A(rows)^T A(cols),
    A the (3N x N) Jacobian of the grains' velocities and scaled spins.

    Args:
        theta_rows, theta_cols: (N,) angles (rad) of the two chains.
        J: the grains' reduced moment of inertia (dimensionless).
        xp: the array module, ``jax.numpy`` (default) or ``numpy`` (host-side estimates:
            nothing compiled; cos and sin then numpy's, which may differ from XLA's in the last
            bit).
    Returns:
        (N, N) matrix X (m d^2).
    """
    N, dtype = theta_rows.shape[-1], theta_rows.dtype
    cr, sr, cc, sc = xp.cos(theta_rows), xp.sin(theta_rows), xp.cos(theta_cols), xp.sin(theta_cols)
    proj = xp.outer(cr, cc) + xp.outer(sr, sc)
    return depth(N, dtype, xp) * proj + _spin_part(N, J, dtype, xp)


def inertia(theta, J, xp=jnp) -> jax.Array | np.ndarray:
    """M(theta) of Eq. (3): symmetric positive definite, = K of Eq. (7) when all theta_i agree.

    Args:
        theta: (N,) angles, rad.
        J: reduced moment of inertia.
        xp: the array module, ``jax.numpy`` (default) or ``numpy`` (``cross_inertia``).
    Returns:
        (N, N) matrix M (m d^2).
    """
    return cross_inertia(theta, theta, J, xp)


def _depth_matvec(u) -> jax.Array:
    """alpha u = L^T L u in O(N) (a cumulative sum, then a reversed one)."""
    return model.revcumsum(jnp.cumsum(u, -1))


def cross_matvec(theta_rows, theta_cols, v, J) -> jax.Array:
    """X(rows, cols) v = ``cross_inertia(theta_rows, theta_cols, J) @ v`` in O(N), without
    forming the matrix: X = C_r alpha C_c + S_r alpha S_c + J D alpha D (C = diag(cos),
    S = diag(sin), D = diag((-1)^n)).

    Args:
        theta_rows, theta_cols: (N,) angles, rad.
        v: (N,) vector (e.g. theta', rad per time unit).
        J: reduced moment of inertia.
    Returns:
        (N,) product X v.
    """
    D = model.alternating(v.shape[-1], v.dtype)
    return (jnp.cos(theta_rows) * _depth_matvec(jnp.cos(theta_cols) * v)
            + jnp.sin(theta_rows) * _depth_matvec(jnp.sin(theta_cols) * v)
            + J * D * _depth_matvec(D * v))


def inertia_matvec(theta, v, J) -> jax.Array:
    """M(theta) v in O(N) (``inertia(theta, J) @ v`` without the matrix).

    Args:
        theta: (N,) angles, rad.
        v: (N,) vector.
        J: reduced moment of inertia.
    Returns:
        (N,) product M v.
    """
    return cross_matvec(theta, theta, v, J)


# ============================================================================ forces, energy

def inertial_force(theta, omega) -> jax.Array:
    """sum_i alpha_in sin(theta_i - theta_n) theta'_i^2 (from the Lagrangian of Eq. (3)), in
    O(N).

    Args:
        theta: (N,) angles, rad.
        omega: (N,) theta', rad per time unit.
    Returns:
        (N,) inertial force (m g d per rad).
    """
    c, s, w2 = jnp.cos(theta), jnp.sin(theta), omega * omega
    return c * _depth_matvec(s * w2) - s * _depth_matvec(c * w2)


def force(theta, omega, phi) -> jax.Array:
    """F(theta, theta') = (N+1-n) sin(theta_n - phi) + inertial force: M theta'' = F.

    Args:
        theta: (N,) angles, rad.
        omega: (N,) theta', rad per time unit.
        phi: incline angle, rad.
    Returns:
        (N,) generalized force F.
    """
    W = model.weights(theta.shape[-1], theta.dtype)
    return W * jnp.sin(theta - phi) + inertial_force(theta, omega)


def printed_eq5_force(theta, omega, phi) -> jax.Array:
    """The right-hand side of Eq. (5) as printed: sum_i alpha_in sin(theta_i - theta_n)
    theta'_i theta'_n + (N+1-n) sin(theta_n - phi). Kept only to show that it does not
    conserve T + U (tests/test_full.py).

    Args:
        theta: (N,) angles, rad.
        omega: (N,) theta', rad per time unit.
        phi: incline angle, rad.
    Returns:
        (N,) the printed force.
    """
    N, dtype = theta.shape[-1], theta.dtype
    a = depth(N, dtype)
    c, s = jnp.cos(theta), jnp.sin(theta)
    inert = omega * (c * (a @ (s * omega)) - s * (a @ (c * omega)))
    return model.weights(N, dtype) * jnp.sin(theta - phi) + inert


def kinetic_energy(theta, omega, J):
    """T = 1/2 theta'^T M(theta) theta' (Eq. (3)) = translation + spin of the whole chain:
    1/2 (|L C theta'|^2 + |L S theta'|^2 + J |L D theta'|^2) (M = A^T A), in O(N).

    Args:
        theta: (N,) angles, rad.
        omega: (N,) theta', rad per time unit.
        J: reduced moment of inertia.
    Returns:
        Scalar T, m g d.
    """
    D = model.alternating(omega.shape[-1], omega.dtype)
    sq = lambda u: jnp.sum(jnp.cumsum(u, -1) ** 2, -1)
    return 0.5 * (sq(jnp.cos(theta) * omega) + sq(jnp.sin(theta) * omega) + J * sq(D * omega))


def energy(theta, omega, k, phi, phi_s, J):
    """E = T + U with U = sum W_n [cos(theta_n - phi) - 2 sin(phi_s) sin(phi) k_n]: conserved
    between shocks, continuous across re-indexing, lowered by every shock and catch.

    Args:
        theta: (N,) wrapped angles, rad.
        omega: (N,) theta', rad per time unit.
        k: (N,) hop counts (floats).
        phi, phi_s: incline and static angles, rad.
        J: reduced moment of inertia.
    Returns:
        Scalar E, m g d.
    """
    return kinetic_energy(theta, omega, J) + model.potential_energy(theta, k, phi, phi_s)


def energy_scale(N: int) -> float:
    """The scale drifts are quoted against: sum_n (N+1-n) = N (N+1) / 2, the pile's weight
    times a grain diameter (the size of the potential energy).

    Args:
        N: number of layers.
    Returns:
        N (N + 1) / 2, m g d.
    """
    return N * (N + 1) / 2.0


# ============================================================================ held layers, shocks

def _masked_solve(M, rhs, held):
    """Solve M_FF x_F = rhs_F on the free layers, x_H = 0 (Cholesky: M is SPD)."""
    free = ~held
    both = free[:, None] & free[None, :]
    Mm = jnp.where(both, M, jnp.eye(M.shape[0], dtype=M.dtype))
    x = jsl.cho_solve(jsl.cho_factor(Mm, lower=True), jnp.where(free, rhs, 0.0))
    return jnp.where(free, x, 0.0)


def acceleration(theta, omega, held, phi, J):
    """theta'' with the held layers at rest: M_FF theta''_F = F_F, theta''_H = 0.

    Args:
        theta: (N,) angles, rad.
        omega: (N,) theta', rad per time unit.
        held: (N,) bool, layers at rest in their trap.
        phi: incline angle, rad.
        J: reduced moment of inertia.
    Returns:
        (N,) theta'', rad per time unit^2 (0 on held layers).
    """
    return _masked_solve(inertia(theta, J), force(theta, omega, phi), held)


def reactions(theta, omega, acc, held, phi, phi_s, J):
    """Force per unit weight the chain asks of each held layer, in the old cell's coordinate
    (theta_n = -phi_s) and in the new cell's (+phi_s): ((M theta'')_n - inertial_n) / W_n.
    A held layer is released forward when r_new > sin(phi_s - phi), backward when
    r_old < -sin(phi_s + phi).

    Args:
        theta: (N,) angles, rad.
        omega: (N,) theta', rad per time unit.
        acc: (N,) theta'' (``acceleration``).
        held: (N,) bool held mask.
        phi, phi_s: incline and static angles, rad (``phi`` unused: kept for the signature).
        J: reduced moment of inertia.
    Returns:
        (r_old, r_new): (N,) each, per unit weight; zero on free layers.
    """
    W = model.weights(theta.shape[-1], theta.dtype)
    th_old = jnp.where(held, -phi_s, theta)
    th_new = jnp.where(held, phi_s, theta)
    r_old = (inertia_matvec(th_old, acc, J) - inertial_force(th_old, omega)) / W
    r_new = (inertia_matvec(th_new, acc, J) - inertial_force(th_new, omega)) / W
    return jnp.where(held, r_old, 0.0), jnp.where(held, r_new, 0.0)


def shock(theta_pre, omega_pre, e, held, J):
    """The shock of the layer of one-hot mask ``e`` at its trap point (theta_l = -+phi_s):
    theta_l -> -theta_l (re-indexed onto the next grain beneath) and the velocities from
    M(theta+) theta'+ = X(theta+, theta-) theta'-, with the held layers kept at rest.

    Args:
        theta_pre: (N,) angles before the shock, rad (theta_l = -phi_s forward, +phi_s
            backward).
        omega_pre: (N,) theta' before, rad per time unit.
        e: (N,) one-hot float mask of the shocking layer.
        held: (N,) bool, layers kept at rest.
        J: reduced moment of inertia.
    Returns:
        (theta_post, omega_post, dk, loss): (N,) angles and velocities after; (N,) dk = +1
        forward (theta_l was -phi_s) / -1 backward on layer l, 0 elsewhere; scalar
        loss = T- - T+ >= 0 (m g d).
    """
    m = e > 0
    theta_post = jnp.where(m, -theta_pre, theta_pre)
    p = cross_matvec(theta_post, theta_pre, omega_pre, J)
    omega_post = _masked_solve(inertia(theta_post, J), p, held)
    loss = kinetic_energy(theta_pre, omega_pre, J) - kinetic_energy(theta_post, omega_post, J)
    dk = jnp.where(pick(theta_pre, e) < 0, 1.0, -1.0) * e
    return theta_post, omega_post, dk, loss


def release_by_impulse(theta_pre, omega_pre, theta_post, omega_post, held, J, phi_s,
                       max_releases=None):
    """Held layers that a shock kicks out of their trap (impulsive complementarity).

    ``shock`` keeps the held layers at rest. The impulse that takes on a held layer h, in the
    new cell's coordinate (theta_h = +phi_s) and in the old one's (-phi_s), is
    d = (X theta'-)_h - (M theta'+)_h; released alone, the layer would move with d / S (S > 0 its
    Schur complement). So h leaves forward (onto the next grain, k_h += 1) when d_new < 0 and
    backward when d_old > 0; otherwise the double contact holds it. The worst one is released
    and the shock solved again without it, until none is kicked out (at most N releases; each
    a projection onto a larger space, so the loss stays >= 0 and only decreases).

    Args:
        theta_pre, omega_pre: (N,) the state before the shock (rad, rad per time unit).
        theta_post, omega_post: (N,) ``shock``'s result with ``held`` at rest.
        held: (N,) bool held mask during the shock.
        J: reduced moment of inertia.
        phi_s: static angle, rad.
        max_releases: unused (at most N releases).
    Returns:
        (theta_post, omega_post, held, dk, n_released): (N,) angles and velocities with the
        released layers moving, (N,) held mask without them, (N,) their hops (+1 forward),
        scalar int count.
    """
    N = theta_pre.shape[-1]
    dtype = theta_pre.dtype

    def kicks(thp, omp, hl):
        def d(lab):
            th = jnp.where(hl, lab, thp)
            return cross_matvec(th, theta_pre, omega_pre, J) - inertia_matvec(th, omp, J)
        scale = 1e-12 * (1.0 + jnp.max(jnp.abs(inertia_matvec(thp, omp, J))))
        fwd = jnp.where(hl, -d(phi_s), -jnp.inf)
        bwd = jnp.where(hl, d(-phi_s), -jnp.inf)
        return jnp.maximum(fwd, bwd), fwd >= bwd, scale

    def cond(c):
        thp, omp, hl, dk, i = c
        v, _, scale = kicks(thp, omp, hl)
        return (jnp.max(v) > scale) & (i < N)

    def body(c):
        thp, omp, hl, dk, i = c
        v, fwd, _ = kicks(thp, omp, hl)
        e = argmin_mask(-v)
        m = e > 0
        go_fwd = pick(fwd.astype(dtype), e) > 0.5
        thp = jnp.where(m, jnp.where(go_fwd, phi_s, -phi_s), thp)
        dk = dk + e * jnp.where(go_fwd, 1.0, 0.0)
        hl = hl & ~m
        omp = _masked_solve(inertia(thp, J), cross_matvec(thp, theta_pre, omega_pre, J), hl)
        return thp, omp, hl, dk, i + 1

    init = (theta_post, omega_post, held, jnp.zeros(N, dtype), jnp.array(0))
    thp, omp, hl, dk, i = lax.while_loop(cond, body, init)
    return thp, omp, hl, dk, i


def project_rest(theta, omega, held, J):
    """Project theta' onto theta'_H = 0 (held set ``held``) in the metric M(theta): the
    velocities of a plastic catch.

    Args:
        theta: (N,) angles, rad.
        omega: (N,) theta', rad per time unit.
        held: (N,) bool, the layers brought to rest.
        J: reduced moment of inertia.
    Returns:
        (omega, loss): (N,) projected velocities (0 on ``held``), scalar energy removed >= 0.
    """
    new = _masked_solve(inertia(theta, J), inertia_matvec(theta, omega, J), held)
    loss = kinetic_energy(theta, omega, J) - kinetic_energy(theta, new, J)
    return new, loss


# ---------------------------------------------------------------- Cartesian bookkeeping (checks)

def positions(theta):
    """Centres G_n of one chain, (downhill x, normal z), G_0 = 0 (the bottom grain).

    Args:
        theta: (N,) angles, rad.
    Returns:
        (N, 2) centres, grain diameters.
    """
    u = jnp.stack([-jnp.sin(theta), jnp.cos(theta)], -1)
    return jnp.cumsum(u, 0)


def cartesian_velocities(theta, omega):
    """v_n = sum_(i<=n) theta'_i e(theta_i), Eq. (1).

    Args:
        theta: (N,) angles, rad.
        omega: (N,) theta', rad per time unit.
    Returns:
        (N, 2) velocities (x, z), (g d)^1/2.
    """
    e = jnp.stack([-jnp.cos(theta), -jnp.sin(theta)], -1)
    return jnp.cumsum(omega[:, None] * e, 0)


def spins(omega):
    """Omega_n = 2 sum_(i<=n) (-1)^(i+n) theta'_i (Eq. (2)), counter-clockwise in (x, z).

    Args:
        omega: (N,) theta', rad per time unit.
    Returns:
        (N,) spins, rad per time unit.
    """
    D = model.alternating(omega.shape[-1], omega.dtype)
    return 2.0 * D * jnp.cumsum(D * omega)


def subchain_angular_momenta(theta_chain, v, Omega, J):
    """H_n: angular momentum of grains {n..N} of the chain with angles ``theta_chain`` about
    their contact point I_n = G_(n-1) + u(theta_n)/2 (grain mass 1, moment of inertia J/4
    about the centre, so that the spin energy is the J part of Eq. (3)).

    Args:
        theta_chain: (N,) angles of the chain whose contact points are used, rad.
        v: (N, 2) grain velocities (``cartesian_velocities``).
        Omega: (N,) spins (``spins``).
        J: reduced moment of inertia.
    Returns:
        (N,) H_n, m d (g d)^1/2.
    """
    G = positions(theta_chain)
    u = jnp.stack([-jnp.sin(theta_chain), jnp.cos(theta_chain)], -1)
    I = G - 0.5 * u
    def H(n):
        r = G - I[n]
        ang = r[:, 0] * v[:, 1] - r[:, 1] * v[:, 0] + 0.25 * J * Omega
        return jnp.sum(jnp.where(jnp.arange(G.shape[0]) >= n, ang, 0.0))
    return jnp.stack([H(n) for n in range(G.shape[0])])


# ============================================================================ N = 1, exactly

def restitution(phi_s, J):
    """N = 1: theta'+ = e theta'- at a shock, e = (J + cos 2 phi_s) / (1 + J)
    = 1 - 2 sin^2(phi_s) / (1 + J) (M = 1 + J for one grain).

    Args:
        phi_s: static angle, rad.
        J: reduced moment of inertia.
    Returns:
        The restitution coefficient e (dimensionless).
    """
    return (J + np.cos(2.0 * phi_s)) / (1.0 + J)


def _one_grain_full_entry(phi, phi_s, J):
    """(e, w_in^2, w_out^2): speeds^2 entering (+phi_s) and leaving (-phi_s) a cell on the
    periodic flowing orbit: energy gain 2 sin(phi_s) sin(phi) per cell, w_in = e w_out."""
    e = restitution(phi_s, J)
    w_out2 = 4.0 * np.sin(phi_s) * np.sin(phi) / ((1.0 + J) * (1.0 - e * e))
    return e, e * e * w_out2, w_out2


def one_grain_full_entry_speed(phi, phi_s, J):
    """|theta'| of one grain just after a shock (at +phi_s) on the flowing orbit.

    Args:
        phi, phi_s: incline and static angles, rad.
        J: reduced moment of inertia.
    Returns:
        The entry speed, rad per time unit.
    """
    return math.sqrt(_one_grain_full_entry(float(phi), float(phi_s), float(J))[1])


def one_grain_full_mean_velocity(phi, phi_s, J):
    """Mean downhill velocity of one grain in the full model on its flowing orbit:
    2 sin(phi_s) / period (``one_grain_full_period``).

    Args:
        phi, phi_s: incline and static angles, rad.
        J: reduced moment of inertia.
    Returns:
        The mean velocity, (g d)^1/2 (NaN where no flowing orbit exists).
    """
    return 2.0 * math.sin(float(phi_s)) / one_grain_full_period(phi, phi_s, J)


def one_grain_full_period(phi, phi_s, J):
    """Time one grain of the full model takes to cross a cell on its flowing orbit:
    int dtheta / |theta'|, (1+J)/2 theta'^2 + cos(theta - phi) conserved in a cell
    (scipy quadrature).

    Args:
        phi, phi_s: incline and static angles, rad.
        J: reduced moment of inertia.
    Returns:
        The period, (d/g)^1/2; NaN where no flowing orbit exists.
    """
    from scipy.integrate import quad
    phi, phi_s, J = float(phi), float(phi_s), float(J)
    if not 0.0 < phi or phi >= math.pi / 2:
        return float("nan")
    _, w_in2, _ = _one_grain_full_entry(phi, phi_s, J)
    a = w_in2 + 2.0 * math.cos(phi_s - phi) / (1.0 + J)
    b = 2.0 / (1.0 + J)
    if a - b * (1.0 if phi < phi_s else math.cos(phi_s - phi)) <= 0.0:
        return float("nan")
    f = lambda th: 1.0 / math.sqrt(a - b * math.cos(th - phi))
    pts = [phi] if -phi_s < phi < phi_s else None
    period, _ = quad(f, -phi_s, phi_s, points=pts, epsabs=0.0, epsrel=1e-13, limit=200)
    return period


def one_grain_full_threshold(phi_s, J):
    """phi_d of one grain in the full model: the angle below which the flowing orbit no
    longer clears the top of the bump, (1+J)/2 w_in^2 = 1 - cos(phi_s - phi).

    Args:
        phi_s: static angle, rad.
        J: reduced moment of inertia.
    Returns:
        phi_d, rad.
    """
    from scipy.optimize import brentq
    phi_s, J = float(phi_s), float(J)
    def g(phi):
        _, w_in2, _ = _one_grain_full_entry(phi, phi_s, J)
        return 0.5 * (1.0 + J) * w_in2 - (1.0 - math.cos(phi_s - phi))
    return brentq(g, 1e-9, phi_s, xtol=1e-15, rtol=1e-15)
