"""The full model of Andreotti & Douady, Eqs. (3)-(6): configuration-dependent inertia between
shocks, explicit nonlocal shocks at re-indexing (docs/full_model.md has the derivation).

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

Rest (the same stick rule as ``granjax.stickslip``): a layer whose post-shock velocity points
out of its new cell (the limit of the instantaneous sequence of shocks is the projection onto
theta'_l = 0), or is below ``v_catch``, or turns back within an excursion
theta'^2 / (2 |theta''|) <= ``theta_catch``, is caught: the velocities are projected onto
theta'_l = 0 in the metric M (inelastic; counted as dissipated) and the layer is held at
theta = -phi_s. A shock keeps held layers at rest unless its impulse pulls one out of its trap
(``release_by_impulse``). A held layer touches both grains beneath; it is released forward (onto +phi_s,
k += 1) when the force the chain asks of it in the new cell's coordinate exceeds
sin(phi_s - phi), backward when, in the old cell's coordinate, it is below -sin(phi_s + phi)
(the same bounds as Eq. (7); the two coordinates differ here because M depends on theta_l).

Angles in radians, times in (d/g)^1/2, layers n = 1..N (array index 0 = bottom).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
from jax import lax

from .. import drivers, model
from ..drivers import Result, SimulationError
from ..progress import Progress
from ..provenance import jsonable
from ..params import Params, RunSpec
from ..integrators.rk4 import rk4_step
from ..integrators.events import (MAX_ITER_PER_STEP, SLIP_MARGIN, argmin_mask, crossing_candidates, first_crossing, horner, horner_d, pick, quintic, slip_time)
from ..params import THETA_CATCH, V_CATCH
from ..integrators.loops import while_loop
from ..system import System, make_system

__all__ = [
    "depth", "inertia", "cross_inertia", "inertial_force", "force", "printed_eq5_force",
    "kinetic_energy", "energy", "energy_scale", "acceleration", "shock", "release_by_impulse",
    "project_rest", "cross_matvec", "inertia_matvec",
    "positions", "cartesian_velocities", "spins", "subchain_angular_momenta",
    "restitution", "one_grain_full_mean_velocity", "one_grain_full_period",
    "one_grain_full_entry_speed", "one_grain_full_threshold",
"FullState", "init_state", "advance", "run_full",
    "run_full_batch", "simulate_full", "sweep_full", "FullResult", "dt_limit_full",
    "steady_point_full", "initial_arrays",
]

_BIG = 1e30  # "no bound" for the one-sided slip tests


# ============================================================================ the equations

def depth(N: int, dtype=None) -> jax.Array:
    """alpha_ij = N + 1 - max(i, j) (= L^T L, L the lower-triangular matrix of ones)."""
    return model.chain_matrix(N, 0.0).astype(dtype or jnp.result_type(float))


def _spin_part(N: int, J, dtype):
    """J (-1)^(i+j) alpha_ij = K - alpha (configuration independent)."""
    return model.chain_matrix(N, J).astype(dtype) - depth(N, dtype)


def cross_inertia(theta_rows, theta_cols, J) -> jax.Array:
    """X_ni = alpha_ni [cos(theta_rows_n - theta_cols_i) + (-1)^(n+i) J] = A(rows)^T A(cols),
    A the (3N x N) Jacobian of the grains' velocities and scaled spins."""
    N, dtype = theta_rows.shape[-1], theta_rows.dtype
    cr, sr, cc, sc = jnp.cos(theta_rows), jnp.sin(theta_rows), jnp.cos(theta_cols), jnp.sin(theta_cols)
    proj = jnp.outer(cr, cc) + jnp.outer(sr, sc)
    return depth(N, dtype) * proj + _spin_part(N, J, dtype)


def inertia(theta, J) -> jax.Array:
    """M(theta) of Eq. (3): symmetric positive definite, = K of Eq. (7) when all theta_i agree."""
    return cross_inertia(theta, theta, J)


def _depth_matvec(u) -> jax.Array:
    """alpha u = L^T L u in O(N) (a cumulative sum, then a reversed one)."""
    return model.revcumsum(jnp.cumsum(u, -1))


def cross_matvec(theta_rows, theta_cols, v, J) -> jax.Array:
    """X(rows, cols) v = ``cross_inertia(theta_rows, theta_cols, J) @ v`` in O(N), without
    forming the matrix: X = C_r alpha C_c + S_r alpha S_c + J D alpha D (C = diag(cos),
    S = diag(sin), D = diag((-1)^n))."""
    D = model.alternating(v.shape[-1], v.dtype)
    return (jnp.cos(theta_rows) * _depth_matvec(jnp.cos(theta_cols) * v)
            + jnp.sin(theta_rows) * _depth_matvec(jnp.sin(theta_cols) * v)
            + J * D * _depth_matvec(D * v))


def inertia_matvec(theta, v, J) -> jax.Array:
    """M(theta) v in O(N) (``inertia(theta, J) @ v`` without the matrix)."""
    return cross_matvec(theta, theta, v, J)


def inertial_force(theta, omega) -> jax.Array:
    """sum_i alpha_in sin(theta_i - theta_n) theta'_i^2 (from the Lagrangian of Eq. (3)), in
    O(N)."""
    c, s, w2 = jnp.cos(theta), jnp.sin(theta), omega * omega
    return c * _depth_matvec(s * w2) - s * _depth_matvec(c * w2)


def force(theta, omega, phi) -> jax.Array:
    """F(theta, theta') = (N+1-n) sin(theta_n - phi) + inertial force: M theta'' = F."""
    W = model.weights(theta.shape[-1], theta.dtype)
    return W * jnp.sin(theta - phi) + inertial_force(theta, omega)


def printed_eq5_force(theta, omega, phi) -> jax.Array:
    """The right-hand side of Eq. (5) as printed: sum_i alpha_in sin(theta_i - theta_n)
    theta'_i theta'_n + (N+1-n) sin(theta_n - phi). Kept only to show that it does not
    conserve T + U (tests/test_full.py)."""
    N, dtype = theta.shape[-1], theta.dtype
    a = depth(N, dtype)
    c, s = jnp.cos(theta), jnp.sin(theta)
    inert = omega * (c * (a @ (s * omega)) - s * (a @ (c * omega)))
    return model.weights(N, dtype) * jnp.sin(theta - phi) + inert


def kinetic_energy(theta, omega, J):
    """T = 1/2 theta'^T M(theta) theta' (Eq. (3)) = translation + spin of the whole chain:
    1/2 (|L C theta'|^2 + |L S theta'|^2 + J |L D theta'|^2) (M = A^T A), in O(N)."""
    D = model.alternating(omega.shape[-1], omega.dtype)
    sq = lambda u: jnp.sum(jnp.cumsum(u, -1) ** 2, -1)
    return 0.5 * (sq(jnp.cos(theta) * omega) + sq(jnp.sin(theta) * omega) + J * sq(D * omega))


def energy(theta, omega, k, phi, phi_s, J):
    """E = T + U with U = sum W_n [cos(theta_n - phi) - 2 sin(phi_s) sin(phi) k_n]: conserved
    between shocks, continuous across re-indexing, lowered by every shock and catch."""
    return kinetic_energy(theta, omega, J) + model.potential_energy(theta, k, phi, phi_s)


def energy_scale(N: int) -> float:
    """The scale drifts are quoted against: sum_n (N+1-n) = N (N+1) / 2, the pile's weight
    times a grain diameter (the size of the potential energy)."""
    return N * (N + 1) / 2.0


def _masked_solve(M, rhs, held):
    """Solve M_FF x_F = rhs_F on the free layers, x_H = 0 (Cholesky: M is SPD)."""
    free = ~held
    both = free[:, None] & free[None, :]
    Mm = jnp.where(both, M, jnp.eye(M.shape[0], dtype=M.dtype))
    x = jsl.cho_solve(jsl.cho_factor(Mm, lower=True), jnp.where(free, rhs, 0.0))
    return jnp.where(free, x, 0.0)


def acceleration(theta, omega, held, phi, J):
    """theta'' with the held layers at rest: M_FF theta''_F = F_F, theta''_H = 0."""
    return _masked_solve(inertia(theta, J), force(theta, omega, phi), held)


def reactions(theta, omega, acc, held, phi, phi_s, J):
    """Force per unit weight the chain asks of each held layer, in the old cell's coordinate
    (theta_n = -phi_s) and in the new cell's (+phi_s): ((M theta'')_n - inertial_n) / W_n.
    A held layer is released forward when r_new > sin(phi_s - phi), backward when
    r_old < -sin(phi_s + phi). Zero on free layers."""
    W = model.weights(theta.shape[-1], theta.dtype)
    th_old = jnp.where(held, -phi_s, theta)
    th_new = jnp.where(held, phi_s, theta)
    r_old = (inertia_matvec(th_old, acc, J) - inertial_force(th_old, omega)) / W
    r_new = (inertia_matvec(th_new, acc, J) - inertial_force(th_new, omega)) / W
    return jnp.where(held, r_old, 0.0), jnp.where(held, r_new, 0.0)


def shock(theta_pre, omega_pre, e, held, J):
    """The shock of the layer of one-hot mask ``e`` at its trap point (theta_l = -+phi_s).

    Returns (theta_post, omega_post, dk, loss): theta_l -> -theta_l (re-indexed onto the next
    grain beneath), dk = +1 forward (theta_l was -phi_s) / -1 backward, and the velocities from
    M(theta+) theta'+ = X(theta+, theta-) theta'- with the held layers kept at rest; loss =
    T- - T+ >= 0."""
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
    Returns (theta_post, omega_post, held, dk, n_released)."""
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
    velocities of a plastic catch. Returns (omega, energy removed >= 0)."""
    new = _masked_solve(inertia(theta, J), inertia_matvec(theta, omega, J), held)
    loss = kinetic_energy(theta, omega, J) - kinetic_energy(theta, new, J)
    return new, loss


# ---------------------------------------------------------------- Cartesian bookkeeping (checks)

def positions(theta):
    """Centres G_n (N, 2) of one chain, (downhill x, normal z), G_0 = 0 (the bottom grain)."""
    u = jnp.stack([-jnp.sin(theta), jnp.cos(theta)], -1)
    return jnp.cumsum(u, 0)


def cartesian_velocities(theta, omega):
    """v_n = sum_(i<=n) theta'_i e(theta_i) (N, 2), Eq. (1)."""
    e = jnp.stack([-jnp.cos(theta), -jnp.sin(theta)], -1)
    return jnp.cumsum(omega[:, None] * e, 0)


def spins(omega):
    """Omega_n = 2 sum_(i<=n) (-1)^(i+n) theta'_i (Eq. (2)), counter-clockwise in (x, z)."""
    D = model.alternating(omega.shape[-1], omega.dtype)
    return 2.0 * D * jnp.cumsum(D * omega)


def subchain_angular_momenta(theta_chain, v, Omega, J):
    """H_n: angular momentum of grains {n..N} of the chain with angles ``theta_chain`` about
    their contact point I_n = G_(n-1) + u(theta_n)/2, for grain velocities v (N, 2) and spins
    Omega (N,) (grain mass 1, moment of inertia J/4 about the centre, so that the spin energy
    is the J part of Eq. (3))."""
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
    = 1 - 2 sin^2(phi_s) / (1 + J) (M = 1 + J for one grain)."""
    return (J + np.cos(2.0 * phi_s)) / (1.0 + J)


def _one_grain_full_entry(phi, phi_s, J):
    """(e, w_in^2, w_out^2): speeds^2 entering (+phi_s) and leaving (-phi_s) a cell on the
    periodic flowing orbit: energy gain 2 sin(phi_s) sin(phi) per cell, w_in = e w_out."""
    e = restitution(phi_s, J)
    w_out2 = 4.0 * np.sin(phi_s) * np.sin(phi) / ((1.0 + J) * (1.0 - e * e))
    return e, e * e * w_out2, w_out2


def one_grain_full_entry_speed(phi, phi_s, J):
    """|theta'| of one grain just after a shock (at +phi_s) on the flowing orbit."""
    return math.sqrt(_one_grain_full_entry(float(phi), float(phi_s), float(J))[1])


def one_grain_full_mean_velocity(phi, phi_s, J):
    """Mean downhill velocity of one grain in the full model on its flowing orbit:
    2 sin(phi_s) / period (``one_grain_full_period``)."""
    return 2.0 * math.sin(float(phi_s)) / one_grain_full_period(phi, phi_s, J)


def one_grain_full_period(phi, phi_s, J):
    """Time one grain of the full model takes to cross a cell on its flowing orbit:
    int dtheta / |theta'|, (1+J)/2 theta'^2 + cos(theta - phi) conserved in a cell
    (numpy/scipy quadrature; NaN where no flowing orbit exists)."""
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
    longer clears the top of the bump, (1+J)/2 w_in^2 = 1 - cos(phi_s - phi)."""
    from scipy.optimize import brentq
    phi_s, J = float(phi_s), float(J)
    def g(phi):
        _, w_in2, _ = _one_grain_full_entry(phi, phi_s, J)
        return 0.5 * (1.0 + J) * w_in2 - (1.0 - math.cos(phi_s - phi))
    return brentq(g, 1e-9, phi_s, xtol=1e-15, rtol=1e-15)


# ============================================================================ the integrator

class FullState(eqx.Module):
    """State of one pile in the full model (see ``granjax.system.PileState`` for the shared
    meaning of t, step, theta (wrapped; held layers at -phi_s), omega, k, held, fresh, acc).

    r_old, r_new: forces asked of the held layers (old / new cell coordinate).
    dissipated: energy lost at shocks and catches; catch_loss: the part lost at catches.
    min_loss: smallest energy loss of any shock or catch (>= 0 up to round-off).
    e_seg: energy right after the last event; max_drift: largest |E - e_seg| seen between
    events (the integration error of the conservative pieces).
    """

    t: jax.Array
    step: jax.Array
    theta: jax.Array
    omega: jax.Array
    k: jax.Array
    held: jax.Array
    fresh: jax.Array
    acc: jax.Array
    r_old: jax.Array
    r_new: jax.Array
    dissipated: jax.Array
    catch_loss: jax.Array
    min_loss: jax.Array
    e_seg: jax.Array
    max_drift: jax.Array
    n_shocks: jax.Array
    n_catches: jax.Array
    n_slips: jax.Array
    n_iter: jax.Array
    n_rejected: jax.Array
    h_cap: jax.Array
    stalled: jax.Array


def _E(sys: System, th, om, k):
    return energy(th, om, k, sys.phi, sys.phi_s, sys.J)


def _evaluate(sys: System, s: FullState) -> FullState:
    acc = acceleration(s.theta, s.omega, s.held, sys.phi, sys.J)
    r_old, r_new = reactions(s.theta, s.omega, acc, s.held, sys.phi, sys.phi_s, sys.J)
    return eqx.tree_at(lambda x: (x.acc, x.r_old, x.r_new), s, (acc, r_old, r_new))


def _violation(sys: System, s: FullState):
    """How far each held layer (not fresh) is outside its bounds, and which side it goes."""
    elig = s.held & ~s.fresh
    up = s.r_new - sys.upper
    lo = sys.lower - s.r_old
    v = jnp.where(elig, jnp.maximum(up, lo), -jnp.inf)
    return v, up >= lo


def _hold(sys: System, s: FullState, e) -> FullState:
    """Hold the layer of mask e (at its trap point, theta'_n = 0 already) at -phi_s."""
    m = e > 0
    up = pick(s.theta, e) > 0
    return eqx.tree_at(lambda x: (x.theta, x.k, x.held, x.fresh), s,
                       (jnp.where(m, -sys.phi_s, s.theta), s.k - e * jnp.where(up, 1.0, 0.0),
                        s.held | m, s.fresh | m))


def _catch(sys: System, s: FullState, e) -> FullState:
    """Plastic catch of the layer of mask e: project onto theta'_n = 0, then hold."""
    omega, loss = project_rest(s.theta, s.omega, s.held | (e > 0), sys.J)
    s = eqx.tree_at(lambda x: (x.omega, x.dissipated, x.catch_loss, x.min_loss, x.n_catches), s,
                    (omega, s.dissipated + loss, s.catch_loss + loss,
                     jnp.minimum(s.min_loss, loss), s.n_catches + 1))
    return _hold(sys, s, e)


def _catch_cluster(sys: System, s: FullState, v_catch, loop_kind) -> FullState:
    """After a catch, catch every other free layer resting on its trap point with
    |theta'| <= v_catch, one after the other (as ``stickslip._catch_cluster``)."""
    def cluster(x):
        on_kink = jnp.abs(jnp.abs(x.theta) - sys.phi_s) <= 1e-12
        return ~x.held & on_kink & (jnp.abs(x.omega) <= v_catch)

    def body(c):
        x, i = c
        return _catch(sys, x, argmin_mask(jnp.where(cluster(x), 0.0, 1.0))), i + 1

    s, _ = while_loop(lambda c: jnp.any(cluster(c[0])) & (c[1] < sys.N), body,
                           (s, jnp.array(0)), max_steps=sys.N, kind=loop_kind)
    return s


def _wrong_way(sys: System, s: FullState):
    """Free layers resting on their trap point with zero velocity that the chain pushes back
    across it (as ``stickslip._wrong_way``): they must be held again."""
    at_kink = ~s.held & (s.omega == 0.0) & (jnp.abs(s.theta) == sys.phi_s)
    out = jnp.where(s.theta > 0, s.acc, -s.acc)
    return jnp.where(at_kink & (out > 0), out, -jnp.inf)


def _settle(sys: System, s: FullState, loop_kind) -> FullState:
    """Release held layers whose force leaves the bounds (worst first) and hold again layers
    pushed back across their kink, until neither happens (at most 2N pivots)."""
    def cond(c):
        x, i = c
        v, _ = _violation(sys, x)
        return ((jnp.max(v) > SLIP_MARGIN) | (jnp.max(_wrong_way(sys, x)) > SLIP_MARGIN)) & \
            (i < 2 * sys.N)

    def body(c):
        x, i = c
        v, fwd = _violation(sys, x)
        release = jnp.max(v) > SLIP_MARGIN
        e = argmin_mask(-v)
        m = e > 0
        to_plus = pick(fwd.astype(x.theta.dtype), e) > 0.5
        rel = eqx.tree_at(lambda y: (y.theta, y.k, y.held, y.fresh, y.n_slips), x,
                          (jnp.where(m, jnp.where(to_plus, sys.phi_s, -sys.phi_s), x.theta),
                           x.k + e * jnp.where(to_plus, 1.0, 0.0), x.held & ~m, x.fresh & ~m,
                           x.n_slips + 1))
        hold = _hold(sys, x, argmin_mask(-_wrong_way(sys, x)))
        x = jax.tree_util.tree_map(lambda a, b: jnp.where(release, a, b), rel, hold)
        return _evaluate(sys, x), i + 1

    s, _ = while_loop(cond, body, (_evaluate(sys, s), jnp.array(0)),
                           max_steps=2 * sys.N, kind=loop_kind)
    return s


def _iterate(sys: System, st: FullState, dt, v_catch, theta_catch, loop_kind,
             energy_tol) -> FullState:
    """Advance towards the next grid time; stop at the first shock or slip inside the step.

    Step control: the trial step is at most ``h_cap``; a trial whose energy changes by more
    than ``energy_tol`` (absolute; the motion is conservative between events, so this is its
    local error) is rejected and ``h_cap`` halved (down to dt / 64); ``h_cap`` doubles again
    after a step whose energy error is 32 times below the tolerance (RK4: error ~ h^5)."""
    t_target = (st.step + 1).astype(st.t.dtype) * dt
    h_full = t_target - st.t
    reach = st.h_cap >= h_full * (1.0 - 1e-9)  # no slivers of a step
    h = jnp.where(reach, h_full, st.h_cap)
    held = st.held

    def f(y):
        th, om = y
        return om, acceleration(th, om, held, sys.phi, sys.J)

    th1, om1 = rk4_step(f, (st.theta, st.omega), (st.omega, st.acc), h)
    a1 = acceleration(th1, om1, held, sys.phi, sys.J)
    ro1, rn1 = reactions(th1, om1, a1, held, sys.phi, sys.phi_s, sys.J)
    c = quintic(st.theta, st.omega, st.acc, th1, om1, a1, h)
    elig = held & ~st.fresh
    maybe_cross, _, _, _ = crossing_candidates(c, sys.phi_s, ~held)
    maybe_slip = jnp.any(elig & ((rn1 > sys.upper) | (ro1 < sys.lower)))
    d_e = jnp.abs(_E(sys, th1, om1, st.k) - _E(sys, st.theta, st.omega, st.k))
    reject = (d_e > energy_tol) & (h > dt / 64)
    h_cap = jnp.where(reject, 0.5 * h,
                      jnp.minimum(jnp.where(d_e < energy_tol / 32, 2.0 * st.h_cap, st.h_cap),
                                  2.0 * dt))

    def drift(s, th, om):
        d = jnp.abs(_E(sys, th, om, s.k) - s.e_seg)
        return jnp.maximum(s.max_drift, d)

    def no_event(_):
        return eqx.tree_at(
            lambda s: (s.t, s.step, s.theta, s.omega, s.acc, s.r_old, s.r_new, s.fresh,
                       s.n_iter, s.max_drift),
            st, (jnp.where(reach, t_target, st.t + h), st.step + reach.astype(st.step.dtype),
                 th1, om1, a1, ro1, rn1, jnp.where(reach, False, st.fresh),
                 st.n_iter + 1, drift(st, th1, om1)))

    def event(crossing_found):
        tau_c, e_c = crossing_found
        t_up, e_up, _ = slip_time(st.r_new, rn1, -_BIG, sys.upper, elig)
        t_lo, e_lo, _ = slip_time(st.r_old, ro1, sys.lower, _BIG, elig)
        crossing = tau_c <= jnp.minimum(t_up, t_lo)
        tau = jnp.clip(jnp.minimum(tau_c, jnp.minimum(t_up, t_lo)), 0.0, 1.0)
        # The event time comes from the interpolant; the state there from an RK4 step of
        # length tau h (the interpolant's velocities are only O(h^5): too coarse for the
        # energy when the chain whips), then one Newton correction in time puts the crossing
        # layer on its trap point (a Taylor step of length ds ~ the interpolant's O(h^6) error).
        th_r, om_r = rk4_step(f, (st.theta, st.omega), (st.omega, st.acc), tau * h)
        a_r = acceleration(th_r, om_r, held, sys.phi, sys.J)
        b = jnp.where(pick(horner(c, tau), e_c) > 0, sys.phi_s, -sys.phi_s)
        w_l = pick(om_r, e_c)
        ds = -(pick(th_r, e_c) - b) / jnp.where(w_l != 0, w_l, 1.0)
        ds = jnp.where(crossing, jnp.clip(ds, -0.01 * h, 0.01 * h), 0.0)
        th_e = jnp.where(held, st.theta, th_r + ds * om_r + 0.5 * ds * ds * a_r)
        om_e = jnp.where(held, 0.0, om_r + ds * a_r)
        s = eqx.tree_at(lambda x: (x.t, x.theta, x.omega, x.n_iter, x.max_drift), st,
                        (st.t + tau * h + ds, th_e, om_e, st.n_iter + 1, drift(st, th_e, om_e)))

        def do_shock(x):
            e = e_c
            th_pre = jnp.where(e > 0, b, x.theta)
            thp, omp, dk, _ = shock(th_pre, x.omega, e, held, sys.J)
            # held layers the shock kicks out of their traps are released (impulsively)
            thp, omp, held2, dk2, n_rel = release_by_impulse(th_pre, x.omega, thp, omp, held,
                                                             sys.J, sys.phi_s)
            loss = kinetic_energy(th_pre, x.omega, sys.J) - kinetic_energy(thp, omp, sys.J)
            x = eqx.tree_at(lambda y: (y.theta, y.omega, y.k, y.held, y.fresh, y.dissipated,
                                       y.min_loss, y.n_shocks, y.n_slips), x,
                            (thp, omp, x.k + dk + dk2, held2, x.fresh & held2,
                             x.dissipated + loss, jnp.minimum(x.min_loss, loss),
                             x.n_shocks + 1, x.n_slips + n_rel))
            # where does the layer go now? out of its new cell (rebound: the limit of the
            # instantaneous shock sequence is rest), too slow, or turned back within theta_catch
            w = pick(omp, e)
            a = pick(acceleration(thp, omp, held2, sys.phi, sys.J), e)
            out = w * pick(thp, e) > 0
            small = (a * w < 0) & (w * w <= 2.0 * theta_catch * jnp.abs(a))
            caught = out | (jnp.abs(w) <= v_catch) | small
            return lax.cond(caught, lambda y: _catch_cluster(sys, _catch(sys, y, e), v_catch,
                                                               loop_kind),
                            lambda y: y, x)

        def do_slip(x):
            fwd = t_up <= t_lo
            e = jnp.where(fwd, e_up, e_lo)
            m = e > 0
            return eqx.tree_at(lambda y: (y.theta, y.k, y.held, y.fresh, y.n_slips), x,
                               (jnp.where(m, jnp.where(fwd, sys.phi_s, -sys.phi_s), x.theta),
                                x.k + e * jnp.where(fwd, 1.0, 0.0), x.held & ~m, x.fresh & ~m,
                                x.n_slips + 1))

        s = lax.cond(crossing, do_shock, do_slip, s)
        s = _settle(sys, s, loop_kind)
        return eqx.tree_at(lambda x: x.e_seg, s, _E(sys, s.theta, s.omega, s.k))

    def maybe_event(_):
        # a sample outside the cell or a force outside its bounds at the end of the step
        # implies an event in (0, 1]; the guard only protects against a degenerate bracket
        tau_c, e_c, _ = first_crossing(c, sys.phi_s, ~held)
        found = jnp.isfinite(tau_c) | maybe_slip
        return lax.cond(found, event, lambda _: no_event(None), (tau_c, e_c))

    def rejected(_):
        return eqx.tree_at(lambda s: (s.n_iter, s.n_rejected), st,
                           (st.n_iter + 1, st.n_rejected + 1))

    st = eqx.tree_at(lambda s: s.h_cap, st, h_cap)
    branch = jnp.where(reject, 0, jnp.where(maybe_cross | maybe_slip, 1, 2))
    return lax.switch(branch, [rejected, maybe_event, no_event], None)


def init_state(sys: System, theta, omega, held, loop_kind: str = "lax") -> FullState:
    """State at t = 0 (held layers at -phi_s with zero velocity), settled."""
    s = _unsettled(sys, theta, omega, held)
    s = _settle(sys, s, loop_kind)
    return eqx.tree_at(lambda x: x.e_seg, s, _E(sys, s.theta, s.omega, s.k))


def _unsettled(sys: System, theta, omega, held) -> FullState:
    """The state at t = 0 before ``_settle`` (which computes acc, r_old, r_new)."""
    dtype = theta.dtype
    z, iz = jnp.zeros((), dtype), jnp.zeros((), jnp.int32)
    zN = jnp.zeros(sys.N, dtype)
    omega = jnp.where(held, 0.0, omega)
    s = FullState(t=z, step=iz, theta=theta, omega=omega, k=zN, held=held,
                  fresh=jnp.zeros(sys.N, bool), acc=zN, r_old=zN, r_new=zN, dissipated=z,
                  catch_loss=z, min_loss=jnp.asarray(jnp.inf, dtype), e_seg=z, max_drift=z,
                  n_shocks=iz, n_catches=iz, n_slips=iz, n_iter=iz, n_rejected=iz,
                  h_cap=jnp.asarray(jnp.inf, dtype), stalled=iz)
    return s


def initial_arrays(sys: System, key, run: RunSpec):
    """(theta, omega, held) of ``drivers.initial_state`` (the start of ``granjax.simulate``:
    the same random numbers for the same key; ``random``: theta_n ~ U(-phi_s, phi_s),
    theta'_n ~ -omega0 U(0, 1); ``rest``: every layer held at -phi_s), without building the
    core's state (its settle and inverse would only add compilation)."""
    N, dtype = sys.N, jnp.result_type(float)
    if run.start == "random":
        k1, k2 = jax.random.split(key)
        theta = jax.random.uniform(k1, (N,), dtype, -1.0, 1.0) * sys.phi_s
        omega = -run.omega0 * jax.random.uniform(k2, (N,), dtype)
        return theta, omega, jnp.zeros(N, bool)
    return -sys.phi_s * jnp.ones(N, dtype), jnp.zeros(N, dtype), jnp.ones(N, bool)


ENERGY_TOL = 1e-12
"""Default step-control tolerance: largest energy error of one RK4 step, relative to
``energy_scale(N)``."""


def advance(sys: System, st: FullState, n_steps, dt, v_catch=V_CATCH, loop_kind: str = "lax", *,
            theta_catch=THETA_CATCH, energy_tol=None) -> FullState:
    """Advance by ``n_steps`` grid steps of ``dt``, shocks, catches and slips inside; a run
    needing more than ``MAX_ITER_PER_STEP`` sub-steps per grid step is stopped and flagged."""
    tol = (ENERGY_TOL if energy_tol is None else energy_tol) * energy_scale(sys.N)
    target = st.step + n_steps
    cap = st.n_iter + n_steps * MAX_ITER_PER_STEP
    max_steps = n_steps * MAX_ITER_PER_STEP if isinstance(n_steps, int) else None
    st = while_loop(lambda s: (s.step < target) & (s.n_iter < cap),
                         lambda s: _iterate(sys, s, dt, v_catch, theta_catch, loop_kind, tol),
                         st, max_steps=max_steps, kind=loop_kind)
    return eqx.tree_at(lambda s: s.stalled, st, st.stalled + (st.step < target).astype(jnp.int32))


# ============================================================================ drivers

class _Carry(eqx.Module):
    st: FullState
    e0: jax.Array
    e_prev: jax.Array
    max_rise: jax.Array
    bad: jax.Array


def _start(sys: System, key, run: RunSpec) -> _Carry:
    # the same initial condition as granjax.simulate (same seed -> same start)
    st = init_state(sys, *initial_arrays(sys, key, run))
    e = _E(sys, st.theta, st.omega, st.k)
    return _Carry(st=st, e0=e, e_prev=e, max_rise=jnp.asarray(-jnp.inf, e.dtype),
                  bad=jnp.array(False))


def _chunk(sys: System, c: _Carry, n, run: RunSpec, energy_tol) -> _Carry:
    st = advance(sys, c.st, n, run.dt, run.v_catch, theta_catch=run.theta_catch,
                 energy_tol=energy_tol)
    e = _E(sys, st.theta, st.omega, st.k)
    finite = jnp.all(jnp.isfinite(st.theta)) & jnp.all(jnp.isfinite(st.omega)) & jnp.isfinite(e)
    too_fast = jnp.max(jnp.abs(st.omega)) * run.dt > sys.phi_s
    return _Carry(st=st, e0=c.e0, e_prev=e, max_rise=jnp.maximum(c.max_rise, e - c.e_prev),
                  bad=c.bad | ~finite | too_fast)


def _advance(sys: System, c: _Carry, n_steps, run: RunSpec, energy_tol=None) -> _Carry:
    """``n_steps`` grid steps in chunks of ``run.chunk`` and a last one of the remainder (the
    energy and blow-up checks after each). One traced chunk length: the integrator appears
    once in the compiled program (a separate remainder call doubled its compile time)."""
    full, rem = n_steps // run.chunk, n_steps % run.chunk
    body = lambda i, cc: _chunk(sys, cc, jnp.where(i < full, run.chunk, rem), run, energy_tol)
    return lax.fori_loop(0, full + 1, body, c)


def _outputs(c: _Carry, marks, k0) -> dict:
    st = c.st
    return dict(marks=marks, k0=k0, k1=st.k, energy_start=c.e0, energy_end=c.e_prev,
                dissipated=st.dissipated, catch_dissipated=st.catch_loss,
                min_event_loss=st.min_loss, max_drift=st.max_drift,
                max_energy_rise=c.max_rise, bad=c.bad, stalled=st.stalled,
                n_hops=st.n_shocks, n_catches=st.n_catches, n_slips=st.n_slips,
                n_iter=st.n_iter, n_rejected=st.n_rejected, steps=st.step, t=st.t, theta=st.theta, omega=st.omega,
                held=st.held)


def run_full(params: Params, key, run: RunSpec, energy_tol=None) -> dict:
    """Traceable run of one replica (jit/vmap over angles): transient, then the averaging
    window in batches. Same raw keys as ``granjax.run_pile`` plus catch_dissipated,
    min_event_loss and max_drift (absolute)."""
    sys = make_system(params, dtype=jnp.result_type(float))
    c = _start(sys, key, run)
    c = _advance(sys, c, run.n_steps(run.t_transient), run, energy_tol)
    marks, k0 = [model.displacement(c.st.theta, c.st.k, sys.phi_s)], c.st.k
    for nb in drivers.batch_lengths(run):
        c = _advance(sys, c, nb, run, energy_tol)
        marks.append(model.displacement(c.st.theta, c.st.k, sys.phi_s))
    return _outputs(c, jnp.stack(marks), k0)


@eqx.filter_jit
def _start_batch(params, keys, static, dyn):
    run = drivers.traced_run(static, dyn)
    one = lambda p, key: _start(make_system(p, dtype=jnp.result_type(float)), key, run)
    return jax.vmap(one, in_axes=(drivers.batch_axes(params), 0))(params, keys)


@eqx.filter_jit
def _advance_batch(params, carry, n_steps, static, dyn, energy_tol):
    run = drivers.traced_run(static, dyn)
    one = lambda p, c: _advance(make_system(p, dtype=jnp.result_type(float)), c, n_steps, run,
                                energy_tol)
    return jax.vmap(one, in_axes=(drivers.batch_axes(params), 0))(params, carry)


@eqx.filter_jit
def _marks_batch(params, carry):
    return jax.vmap(lambda p, c: model.displacement(c.st.theta, c.st.k, p.phi_s),
                    in_axes=(drivers.batch_axes(params), 0))(params, carry)


def dt_limit_full(params: Params) -> float:
    """Estimated largest stable RK4 step: 2.83 / sqrt(lambda_max), lambda_max the largest
    eigenvalue of M(theta)^-1 W over the cell's corners (all theta_i = +-phi_s alternated or
    equal), with a 10 % margin. No friction term: the full model has none between shocks."""
    N, J, phi_s = params.N, float(params.J), float(params.phi_s)
    W = np.arange(N, 0, -1, dtype=float)
    lam = 0.0
    for th in (np.zeros(N), phi_s * np.where(np.arange(N) % 2 == 0, -1.0, 1.0)):
        M = np.asarray(inertia(jnp.asarray(th, jnp.float64), J), dtype=float)
        Ws = np.sqrt(W)
        lam = max(lam, float(np.linalg.eigvalsh(Ws[:, None] * np.linalg.inv(M) * Ws[None, :]).max()))
    return 0.9 * 2.83 / math.sqrt(lam)


def _check(params: Params, run: RunSpec):
    if run.model != "trap" or run.method != "stickslip":
        raise ValueError(f"model = {run.model!r}, method = {run.method!r}: the full model has "
                         "traps and its own event-driven integrator; leave model and method at "
                         "their defaults")
    lim = dt_limit_full(params)
    if run.dt > lim:
        raise ValueError(f"dt = {run.dt:g} is above the estimated stability limit {lim:.4g} of "
                         f"the full model for N = {params.N}, J = {float(params.J):g}; allowed "
                         f"range (0, {lim:.4g}]")


def run_full_batch(params: Params, run: RunSpec, *, progress: bool | None = None,
                   label: str = "full", energy_tol: float | None = None):
    """Every parameter set of a batched ``Params`` (leaves of shape (A,)) times
    ``run.replicas``, one vmapped computation (as ``granjax.drivers.run_batch``); a batch of
    one pile (A R = 1) runs unbatched (cheaper: docs/full_model.md section 7)."""
    _check(params, run)
    A = int(np.size(np.asarray(params.phi)))
    R = run.replicas
    flat = drivers.batch_params(params, A, R)
    # phi always batched: A angles x R replicas and A' x R' with A R = A' R' share one program
    flat = eqx.tree_at(lambda q: q.phi, flat, jnp.broadcast_to(jnp.asarray(flat.phi), (A * R,)))
    base = jax.random.PRNGKey(run.seed)
    keys = jnp.stack([jax.random.fold_in(base, r) for r in range(R)] * A)
    n_tr = run.n_steps(run.t_transient)
    lengths = drivers.batch_lengths(run)
    total = n_tr + sum(lengths)
    import sys as _sys
    show = progress if progress is not None else (_sys.stderr.isatty() and total * A * R > 2e5)
    static, dyn = drivers.split_run(run)

    t0 = time.perf_counter()
    if A * R == 1:
        # one pile: run it without vmap (a vmapped event branch runs at every sub-step;
        # unbatched it runs only at events: 3-4x cheaper, docs/full_model.md section 7)
        one = _traced(jax.tree_util.tree_map(lambda x: x[0] if jnp.ndim(x) else x, flat))
        lead = lambda c: jax.tree_util.tree_map(lambda x: x[None], c)
        first = lambda c: jax.tree_util.tree_map(lambda x: x[0], c)
        start_b = lambda: lead(_start_one(one, keys[0], static, dyn))
        advance_b = lambda c, n: lead(_advance_one(one, first(c), n, static, dyn, energy_tol))
        marks_b = lambda c: model.displacement(c.st.theta, c.st.k, one.phi_s)
    else:
        start_b = lambda: _start_batch(flat, keys, static, dyn)
        advance_b = lambda c, n: _advance_batch(flat, c, n, static, dyn, energy_tol)
        marks_b = lambda c: _marks_batch(flat, c)
    carry = start_b()
    carry = advance_b(carry, jnp.asarray(0))
    jax.block_until_ready(marks_b(carry))
    compile_s = time.perf_counter() - t0

    bar = Progress(total, label, show)
    t0 = time.perf_counter()
    piece = max(run.chunk * 10, 1)

    def go(c, n):
        while n > 0:
            m = min(piece, n)
            c = advance_b(c, jnp.asarray(m))
            jax.block_until_ready(c.e_prev)
            bar.update(m)
            _raise_if_bad(c, params, run)
            n -= m
        return c

    try:
        carry = go(carry, n_tr)
        marks, k0 = [marks_b(carry)], carry.st.k
        for nb in lengths:
            carry = go(carry, nb)
            marks.append(marks_b(carry))
        jax.block_until_ready(marks)
    finally:
        bar.close()
    wall_s = time.perf_counter() - t0
    raw = _outputs(carry, jnp.stack(marks, axis=1), k0)
    raw = {k: np.asarray(v).reshape((A, R) + np.shape(v)[1:]) for k, v in raw.items()}
    _raise_if_bad(carry, params, run)
    return raw, wall_s, compile_s


def _raise_if_bad(carry: _Carry, params: Params, run: RunSpec):
    bad, stalled = np.asarray(carry.bad), np.asarray(carry.st.stalled)
    if bad.any() or stalled.any():
        i = int(np.argwhere(bad | (stalled > 0))[0][0])
        t = float(np.asarray(carry.st.t).ravel()[i])
        what = ("blew up (non-finite state or |theta'| dt > phi_s); use a smaller --dt" if bad.ravel()[i]
                else f"stalled (more than {MAX_ITER_PER_STEP} events per step); use a smaller "
                     "--dt or larger --v-catch / --theta-catch")
        raise SimulationError(f"the full-model run (batch member {i}) {what}, near t = {t:g}")


# ---------------------------------------------------------------- one pile at a time

@eqx.filter_jit
def _start_one(params: Params, key, static, dyn) -> _Carry:
    run = drivers.traced_run(static, dyn)
    return _start(make_system(params, dtype=jnp.result_type(float)), key, run)


@eqx.filter_jit
def _fresh_one(params: Params, key, static, dyn) -> _Carry:
    """The start of ``_start_one`` before settling: ``_rebase_one`` settles it (one compiled
    settle instead of two)."""
    run = drivers.traced_run(static, dyn)
    sys = make_system(params, dtype=jnp.result_type(float))
    st = _unsettled(sys, *initial_arrays(sys, key, run))
    z = jnp.zeros((), st.t.dtype)
    return _Carry(st=st, e0=z, e_prev=z, max_rise=z, bad=jnp.array(False))


@eqx.filter_jit
def _advance_one(params: Params, carry: _Carry, n_steps, static, dyn, energy_tol) -> _Carry:
    run = drivers.traced_run(static, dyn)
    return _advance(make_system(params, dtype=jnp.result_type(float)), carry, n_steps, run,
                    energy_tol)


@eqx.filter_jit
def _rebase_one(params: Params, carry: _Carry) -> _Carry:
    """Continue ``carry`` at the angle of ``params``: the held set settled again under the new
    trap bounds (a held layer the new angle no longer holds slips), the energy (which depends
    on phi) re-referenced, the per-point counters and extrema reset."""
    sys = make_system(params, dtype=jnp.result_type(float))
    st = _settle(sys, carry.st, "lax")
    e = _E(sys, st.theta, st.omega, st.k)
    z, iz = jnp.zeros_like(st.dissipated), jnp.zeros_like(st.n_shocks)
    st = eqx.tree_at(lambda s: (s.dissipated, s.catch_loss, s.min_loss, s.e_seg, s.max_drift,
                                s.n_shocks, s.n_catches, s.n_slips, s.n_iter, s.n_rejected),
                     st, (z, z, jnp.full_like(z, jnp.inf), e, z, iz, iz, iz, iz, iz))
    return _Carry(st=st, e0=e, e_prev=e, max_rise=jnp.full_like(e, -jnp.inf), bad=carry.bad)


def _traced(params: Params) -> Params:
    """Float leaves as arrays (a Python float would be static under ``filter_jit``: one
    compilation per angle)."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.result_type(float)), params)


def steady_point_full(params: Params, run: RunSpec, *, carries: list | None = None,
                      energy_tol: float | None = None, bar=None) -> dict:
    """``run.replicas`` replicas of the full model at the fixed angle ``params.phi``, one pile
    at a time (no ``vmap``: on a CPU a vmapped event branch runs for every member at every
    sub-step; one pile at a time the event code runs only at events, measured 3.2-3.4x cheaper
    per time unit, docs/full_model.md section 7): ``run.t_transient``, then
    ``drivers.batch_lengths(run)`` batches. Replica r starts from
    ``drivers.initial_state`` with key ``fold_in(PRNGKey(run.seed), r)`` (the start of
    ``granjax.simulate`` and ``granjax.ramp.steady``), or continues from ``carries[r]`` (a
    descending staircase: the previous angle's end state, settled again under the new bounds).

    Returns the statistics of ``observables.summarize`` (replica-mean profile ``v_mean``,
    H_b, Gamma_s, ... with standard errors over replicas), plus ``hops_batches`` (R, B, N) net
    hops per batch, ``held_end`` (R, N), ``carries`` (the final states) and per replica
    ``shocks``, ``catches``, ``slips``, ``dissipated``, ``budget`` (E_start - E_end -
    dissipated, relative to ``energy_scale(N)``), ``min_event_loss``, ``max_drift`` (relative),
    ``sub_steps_per_step``, ``rejected``."""
    from ..observables import summarize
    if np.ndim(params.phi) != 0:
        raise ValueError("steady_point_full takes one parameter set (scalar phi)")
    _check(params, run)
    if carries is not None and len(carries) != run.replicas:
        raise ValueError(f"carries has {len(carries)} states for run.replicas = {run.replicas}")
    static, dyn = drivers.split_run(run)
    tp = _traced(params)
    scale = energy_scale(params.N)
    piece = max(run.chunk * 10, 1)
    base = jax.random.PRNGKey(run.seed)

    def go(c, n):
        while n > 0:
            m = min(piece, n)
            c = _advance_one(tp, c, jnp.asarray(m), static, dyn, energy_tol)
            jax.block_until_ready(c.e_prev)
            if bar is not None:
                bar.update(m)
            _raise_if_bad(jax.tree_util.tree_map(lambda x: x[None], c), params, run)
            n -= m
        return c

    marks, hops, held_end, ends, diag = [], [], [], [], []
    for r in range(run.replicas):
        c = (_fresh_one(tp, jax.random.fold_in(base, r), static, dyn) if carries is None
             else carries[r])
        c = _rebase_one(tp, c)
        c = go(c, run.n_steps(run.t_transient))
        c = _rebase_one(tp, c)  # diagnostics of the averaging window only
        m = [np.asarray(model.displacement(c.st.theta, c.st.k, params.phi_s))]
        k_prev, h = np.asarray(c.st.k), []
        for nb in drivers.batch_lengths(run):
            c = go(c, nb)
            m.append(np.asarray(model.displacement(c.st.theta, c.st.k, params.phi_s)))
            h.append(np.asarray(c.st.k) - k_prev)
            k_prev = np.asarray(c.st.k)
        st = c.st
        steps = max(run.n_steps(run.t_average), 1)
        diag.append(dict(
            shocks=int(st.n_shocks), catches=int(st.n_catches), slips=int(st.n_slips),
            dissipated=float(st.dissipated),
            budget=float(c.e0 - c.e_prev - st.dissipated) / scale,
            min_event_loss=float(st.min_loss), max_drift=float(st.max_drift) / scale,
            sub_steps_per_step=int(st.n_iter) / steps, rejected=int(st.n_rejected)))
        marks.append(np.stack(m))
        hops.append(np.stack(h))
        held_end.append(np.asarray(st.held))
        ends.append(c)
    durs = np.array(drivers.batch_lengths(run), float) * run.dt
    out = summarize(np.stack(marks), durs)
    out.update(hops_batches=np.stack(hops), held_end=np.stack(held_end), carries=ends,
               durations=durs)
    for k in diag[0]:
        out[k] = np.array([d[k] for d in diag])
    return out


class FullResult(Result):
    """``granjax.Result`` of the full model: the same JSON keys, plus ``shocks`` (re-indexing
    shocks), ``shock_dissipated`` (energy lost at shocks and catches, >= 0),
    ``catch_dissipated`` (the catches' part), ``min_shock_loss`` (smallest loss of one event),
    ``max_energy_drift_between_shocks`` (largest |E - E_after_last_event| between events,
    relative to ``energy_scale(N)``), ``energy_scale``."""

    def to_json(self) -> dict:
        out = super().to_json()
        raw = self.raw
        N = self.params["N"]
        out.update(
            shocks=int(np.sum(raw["n_hops"])),
            shock_dissipated=jsonable(np.sum(raw["dissipated"])),
            catch_dissipated=jsonable(np.sum(raw["catch_dissipated"])),
            min_shock_loss=jsonable(np.min(raw["min_event_loss"])),
            max_energy_drift_between_shocks=jsonable(np.max(raw["max_drift"]) / energy_scale(N)),
            rejected_steps=int(np.sum(raw["n_rejected"])),
            energy_scale=energy_scale(N))
        return out


def _result(params_echo, run, raw_a, wall, comp) -> FullResult:
    run_echo = drivers.run_echo(run)
    run_echo.update(model="full", method="event-driven")
    return FullResult(params=params_echo, run=run_echo, stats=drivers.stats_of(raw_a, run),
                      raw=raw_a, wall_s=wall, compile_s=comp)


def simulate_full(params: Params, run: RunSpec | None = None, *,
                  progress: bool | None = None, energy_tol: float | None = None) -> FullResult:
    """Simulate the full model (Eqs. (3)-(6)) for one parameter set; ``run.replicas``
    replicas. ``params`` in radians (``Params.from_degrees`` at the edge); ``params.rho`` is
    not used (the full model dissipates only at shocks). ``run.method``/``run.model`` must be
    left at their defaults. Returns a ``FullResult`` (``to_json()``: the keys of
    ``granjax.simulate(...).to_json()`` plus shocks, shock_dissipated,
    max_energy_drift_between_shocks, ...)."""
    run = run or RunSpec()
    if np.ndim(params.phi) != 0:
        raise ValueError("simulate_full takes one parameter set; use sweep_full for several angles")
    raw, wall, comp = run_full_batch(params, run, progress=progress, energy_tol=energy_tol)
    return _result(drivers.param_echo(params), run, {k: v[0] for k, v in raw.items()}, wall, comp)


def sweep_full(params: Params, phis_deg, run: RunSpec | None = None, *,
               progress: bool | None = None, energy_tol: float | None = None):
    """The full model at each angle of ``phis_deg`` (degrees), one vmapped batch.
    Returns (list of ``FullResult``, wall_s, compile_s)."""
    run = run or RunSpec()
    phis = np.asarray(phis_deg, dtype=float).ravel()
    batched = Params(N=params.N, phi=np.radians(phis), phi_s=params.phi_s, rho=params.rho,
                     J=params.J)
    raw, wall, comp = run_full_batch(batched, run, progress=progress, label="sweep_full",
                                     energy_tol=energy_tol)
    return [_result(drivers.param_echo(batched, a), run, {k: v[a] for k, v in raw.items()},
                    wall, comp) for a in range(phis.size)], wall, comp


def main(argv=None) -> int:
    """``python -m granjax.full --N 20 --phi 24 ...``: one run of the full model, its JSON on
    stdout (the keys of ``granjax simulate --json`` plus the full model's own)."""
    import argparse
    import json
    import sys as _sys
    ap = argparse.ArgumentParser(prog="python -m granjax.full", description=main.__doc__)
    ap.add_argument("--N", type=int, default=20)
    ap.add_argument("--phi", type=float, default=24.0, help="incline, deg")
    ap.add_argument("--phi-s", type=float, default=40.0, help="static angle, deg")
    ap.add_argument("--J", type=float, default=0.5)
    ap.add_argument("--dt", type=float, default=0.005)
    ap.add_argument("--t-transient", type=float, default=0.0)
    ap.add_argument("--t-average", type=float, default=50.0)
    ap.add_argument("--replicas", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", choices=("random", "rest"), default="random")
    ap.add_argument("--energy-tol", type=float, default=ENERGY_TOL,
                    help="step control: largest energy error of one step / energy_scale(N)")
    a = ap.parse_args(argv)
    drivers.enable_x64()
    try:
        p = Params.from_degrees(N=a.N, phi=a.phi, phi_s=a.phi_s, J=a.J)
        run = RunSpec(dt=a.dt, t_transient=a.t_transient, t_average=a.t_average,
                      replicas=a.replicas, seed=a.seed, start=a.start, batches=4)
        res = simulate_full(p, run, energy_tol=a.energy_tol)
    except ValueError as e:
        print(f"error: {e}", file=_sys.stderr)
        return 2
    except SimulationError as e:
        print(f"error: {e}", file=_sys.stderr)
        return 1
    print(json.dumps(res.to_json()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
