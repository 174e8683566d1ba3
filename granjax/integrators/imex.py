"""A fixed-step integrator of Eq. (7) with the quadratic friction treated linearly implicitly.

Why: the explicit RK4 step of ``granjax.integrators.naive`` is limited by the friction, not by the
gravity/trap dynamics: the friction Jacobian -K^-1 W diag(2 rho |theta'|) has eigenvalues up to
2 rho |theta'| lambda_max(K^-1 W) ~ 2.7 rho |theta'| N, so dt < ~1.2 / (rho N) (measured in
``docs/benchmarks/scaling.md``). This module removes that limit and keeps everything else of the
naive scheme (fixed step, trap handling by re-indexing with ``naive.wrap`` after each step).

**Scheme (Strang splitting).** One step of length h is

    G_{h/2}  o  F_h  o  G_{h/2},      then re-index theta (``naive.wrap``),

* G_tau, the conservative part theta' = omega, K omega' = W sin(theta - phi) (for the averaged
  model, W times its constant force): one drift-kick-drift Stormer-Verlet step (symplectic,
  second order, one K^-1 product, ``System.Kinv``: dense or ``ChainInverse``),
* F_h, the friction sub-flow theta' = 0, K omega' = -rho W |omega| omega: the
  **linearly implicit midpoint rule with a lagged coefficient**,

      K (omega_1 - omega_0) = -h rho W diag(c) omega_m,   omega_m = (omega_0 + omega_1) / 2,
      c = |p|,  p the predictor  (K + h/2 rho W diag|omega_0|) p = K omega_0

  (p is a lagged backward-Euler step of h/2: p = omega(h/2) + O(h^2), so the local error
  of F_h is O(h^3)). Both are solves with K + diag(d), d >= 0:
  (K + diag(h/2 rho W c)) omega_m = K omega_0. With each sub-step second order, the Strang
  composition is second order (measured: ``tests/test_imex.py``, on a trajectory without
  crossings; through a crossing it is first order, like every scheme that ignores the kink).
  Cost per step: two K^-1 products, two O(N) shifted solves, one K product, two sines per layer
  (the other ordering, F_{h/2} G_h F_{h/2}, needs four shifted solves and was less accurate
  at N = 1000 in a trial: 2.5e-2 against 9.5e-3 in displacement after 0.5 time units at
  dt = 6e-4).

Why this choice and not an IMEX Runge-Kutta pair or a Rosenbrock/W-method:

1. **The friction never adds energy, for any step and any c >= 0**: multiplying the update by
   omega_m^T,  T_1 - T_0 = 1/2 (omega_1 - omega_0)^T K (omega_1 + omega_0)
   = -h rho sum_n W_n c_n omega_m,n^2 <= 0  (T = 1/2 omega^T K omega, K symmetric). This is an
   identity of the discrete map (not an estimate), so the dissipated energy of the sub-step is
   accumulated exactly as ``h rho sum W c omega_m^2`` (= T_0 - T_1 up to the round-off of the
   solve), the discrete counterpart of the ``rho sum W |theta'|^3`` that ``naive`` integrates.
   A Rosenbrock method has no such identity; an algebraically stable implicit RK method has it
   but needs a nonlinear (Newton) solve.
2. **No sign reversal in the stiff limit** (scalar analysis, a = h rho W / K per layer):
   omega_1 / omega_0 = (1 - s) / (1 + s) with s = (a |omega_0| / 2) / (1 + a |omega_0| / 2) in
   [0, 1), so the factor lies in (0, 1] and tends to 0 as a |omega_0| -> infinity, like the exact
   1 / (1 + a |omega_0|): the predictor turns the implicit midpoint rule (which alone would ring,
   factor -> -1) into a strongly damping scheme, with two linear solves and no Newton loop.
3. The only Jacobian treated implicitly is the friction's, which is the stiff one: the gravity
   linearisation K^-1 W diag(cos(theta - phi)) has *positive* eigenvalues (the top of a bump is
   unstable), and an implicit treatment would make the step matrix singular at h ~ 1/sqrt(lambda).

What still limits the step: the kink of the trap (first-order error per crossing, as in naive),
the explicit Verlet step of the gravity part (h sqrt(lambda_max) of order 1), and the driver's
rule |theta'| dt < phi_s (a step may not skip a cell). Measured (``docs/benchmarks/implicit.md``,
from a flowing start at 24 deg): stable up to 0.76-0.86 x 2 / sqrt(lambda_max), i.e. 6x (N = 50)
to 38x (N = 1000) the explicit RK4 step; but at RK4's own accuracy RK4 stays 2-6x cheaper, and
the gain (up to ~25x at N = 1000) is there only for looser accuracy targets (see that page).

**The O(N) solve with K + diag(d)** (``shifted_solve``). With M = L^T L (L the lower-triangular
matrix of ones), T = M^-1 tridiagonal (diagonal 1, 2, ..., 2, off-diagonals -1;
``system.chain_solve_tridiagonal(N, 0)``), D = diag((-1)^n), K = M + J D M D (J >= 0). Introduce
s = M x and p = sqrt(J) M D x. Then (K + diag d) x = b is the symmetric system

    d_n x_n + s_n + sqrt(J) D_n p_n = b_n,     x - T s = 0,     sqrt(J) D x - T p = 0,

in which every coupling between layers goes through T: ordered per layer as (x_n, s_n, p_n) it is
**block tridiagonal with 3 x 3 blocks** B_n = [[d_n, u_n^T], [u_n, -T_nn I_2]],
u_n = (1, sqrt(J) D_n), and off-diagonal blocks E = diag(0, 1, 1) (= -T_{n,n+1} on s and p).
Block Gaussian elimination from the bottom (block Thomas, one ``lax.scan`` each way, O(N)) keeps
the first row of each pivot and replaces its (s, p) block by -S_n, with

    S_0 = T_00 I,   S_n = T_nn I - R_{n-1},   R = S^-1 - w w^T / sigma,   w = S^-1 u,
    sigma = d + u^T w   (the pivot's Schur complement onto x).

R = (S + u u^T / d)^-1 (d > 0) is PSD and R <= S^-1, so by induction S_n >= I (T_nn >= 1 and
T_nn - 1 >= 1 from n = 1): every pivot is invertible and well conditioned, sigma >= d, and the
2 x 2 inverses are written out (no LAPACK call in the loop). d_n = 0 is allowed (d = 0 solves
K x = b). Agrees with the dense solve to ~1e-14 relative at N = 50 and ~1e-12 at N = 1000
(``tests/test_imex.py`` asserts 1e-12 at N = 7, 50, J = 0, 0.5). ``shifted_solve_dense``
(Gauss-Jordan inverse of K + diag(d), O(N^3)) is the check;
it is not used as a small-N fallback because it was never measured faster (one solve, 2-core
CPU, ``python -m benchmarks.speed.implicit``: a tie at N = 7, 8.1 against 8.2 us, then 16.3 against
8.7 us at N = 20 and 106 against 14.1 us at N = 50).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from .. import model
from ..system import PileState, System, chain_solve_tridiagonal, spd_inverse
from .naive import fixed_steps, wrap

__all__ = ["advance", "step", "friction_substep", "verlet_substep", "shifted_solve",
           "shifted_solve_dense"]


def _shifted_solve_1d(b, d, J):
    """One vector: the block Thomas recursion of the module docstring. The scan carries and
    emits one packed array per step (a tuple of scalars made the XLA:CPU loop ~15x slower at
    N = 1000, measured)."""
    N = b.shape[-1]
    dtype = b.dtype
    _, tdiag, _ = chain_solve_tridiagonal(N, 0.0, dtype)  # T = M^-1: diag (1, 2, ..., 2), off -1
    sj = jnp.sqrt(jnp.asarray(J, dtype)) * model.alternating(N, dtype)  # u_n = (1, sj_n)

    def down(c, inp):
        # c: R_{n-1} (r11, r12, r22; symmetric) and the (s, p) part q of this right-hand side
        r11, r12, r22, q1, q2 = c[0], c[1], c[2], c[3], c[4]
        t, u2, dn, bn = inp[0], inp[1], inp[2], inp[3]
        a, o, e = t - r11, -r12, t - r22  # S_n = T_nn I - R_{n-1}
        det = a * e - o * o
        s11, s12, s22 = e / det, -o / det, a / det  # S_n^-1
        w1, w2 = s11 + s12 * u2, s12 + s22 * u2  # w = S^-1 u
        sigma = dn + w1 + u2 * w2
        z1, z2 = s11 * q1 + s12 * q2, s12 * q1 + s22 * q2  # z = S^-1 q
        xi = (bn + z1 + u2 * z2) / sigma
        nxt = jnp.stack([s11 - w1 * w1 / sigma, s12 - w1 * w2 / sigma, s22 - w2 * w2 / sigma,
                         z1 - w1 * xi, z2 - w2 * xi])
        return nxt, jnp.stack([s11, s12, s22, w1, w2, sigma, q1, q2])

    _, f = lax.scan(down, jnp.zeros(5, dtype), jnp.stack([tdiag, sj, d, b], -1))

    def up(c, inp):
        p1, p2 = c[0], c[1]  # (s, p) of layer n + 1
        s11, s12, s22, w1, w2, sigma, q1, q2, u2, bn = (inp[i] for i in range(10))
        e1, e2 = q1 - p1, q2 - p2
        z1, z2 = s11 * e1 + s12 * e2, s12 * e1 + s22 * e2
        x = (bn + z1 + u2 * z2) / sigma
        return jnp.stack([w1 * x - z1, w2 * x - z2]), x

    _, x = lax.scan(up, jnp.zeros(2, dtype), jnp.concatenate([f, sj[:, None], b[:, None]], -1),
                    reverse=True)
    return x


def shifted_solve(b: jax.Array, d: jax.Array, J) -> jax.Array:
    """(K + diag(d))^-1 b in O(N) along the last axis (leading axes: a batch), d >= 0, J >= 0.
    Block tridiagonal elimination derived in the module docstring.

    d_n = +inf is allowed and holds layer n (x_n = 0; sigma = inf, so its row drops out of the
    recursion exactly): the result is then the constrained solve (K_FF + diag d_F)^-1 b_F on the
    free layers F, i.e. ``system.constrained_inverse(K + diag(d), held) @ b`` in O(N) (checked in
    ``tests/test_imex.py``; not differentiable with respect to an infinite d).

    Args:
        b: (..., N) right-hand side, layer 1 first (may be traced).
        d: (..., N) diagonal shift >= 0 (+inf allowed), broadcast against b (may be traced).
        J: moment of inertia of a grain, units m d^2, >= 0 (scalar; may be traced).
    Returns:
        (..., N) solution x of (K + diag(d)) x = b, K = ``model.chain_matrix(N, J)``.
    """
    f = jnp.vectorize(lambda bb, dd: _shifted_solve_1d(bb, dd, J), signature="(n),(n)->(n)")
    return f(b, d)


def shifted_solve_dense(K: jax.Array, b: jax.Array, d: jax.Array) -> jax.Array:
    """(K + diag(d))^-1 b by ``system.spd_inverse`` of the dense matrix (O(N^3); one vector).

    Args:
        K: (N, N) symmetric positive definite matrix (``model.chain_matrix``).
        b: (N,) right-hand side.
        d: (N,) diagonal shift >= 0 (finite).
    Returns:
        (N,) solution x of (K + diag(d)) x = b.
    """
    return spd_inverse(K + jnp.diag(d)) @ b


def friction_substep(sys: System, omega, tau):
    """F_tau: (omega_1, dissipated) for K omega' = -rho W |omega| omega over tau (theta fixed).
    Two O(N) solves with K + diag(d), d = tau/2 rho W c >= 0.

    Lagged implicit midpoint with a backward-Euler predictor (module docstring); the returned
    dissipation tau rho sum W |p| omega_m^2 >= 0 equals T(omega_0) - T(omega_1) exactly in exact
    arithmetic.

    Args:
        sys: the derived constants (``granjax.system.System``).
        omega: (N,) theta' at the start, rad per time unit.
        tau: length of the sub-step, time units (scalar; may be traced).
    Returns:
        (omega_1, dissipated): (N,) theta' at the end, rad per time unit, and the scalar energy
        dissipated in the sub-step, >= 0, units m g d.
    """
    Kw = model.k_matvec(omega, sys.J)
    half = 0.5 * tau * sys.rho * sys.W  # d = tau/2 rho W c
    p = shifted_solve(Kw, half * jnp.abs(omega), sys.J)
    d = half * jnp.abs(p)
    mid = shifted_solve(Kw, d, sys.J)
    return 2.0 * mid - omega, 2.0 * jnp.sum(d * mid * mid)


def _gravity_acc(sys: System, theta):
    """theta'' of the conservative part: K^-1 W g(theta, 0) (g without its friction term)."""
    return sys.Kinv @ (sys.W * sys.force(theta, jnp.zeros_like(theta)))


def verlet_substep(sys: System, theta, omega, h):
    """G_h: drift-kick-drift Stormer-Verlet for theta' = omega, K omega' = W g(theta, 0).

    g is ``sys.force`` without friction (Eq. (7)'s sin(theta - phi), or the averaged model's
    constant), evaluated at the unwrapped angle: no re-indexing inside.

    Args:
        sys: the derived constants.
        theta: (N,) angles, rad.
        omega: (N,) theta', rad per time unit.
        h: length of the sub-step, time units (scalar; may be traced).
    Returns:
        (theta, omega): (N,) angles (unwrapped, rad) and (N,) theta' (rad per time unit) at the
        end of the sub-step.
    """
    th = theta + 0.5 * h * omega
    om = omega + h * _gravity_acc(sys, th)
    return th + 0.5 * h * om, om


def step(sys: System, theta, omega, dt):
    """One step G_{dt/2} F_dt G_{dt/2} (no re-indexing): (theta, omega, dissipated).

    Args:
        sys: the derived constants.
        theta: (N,) wrapped angles, rad.
        omega: (N,) theta', rad per time unit.
        dt: step, time units (scalar; may be traced).
    Returns:
        (theta, omega, dissipated): (N,) angles at the end, rad, not re-indexed (they may lie
        outside [-phi_s, phi_s]); (N,) theta', rad per time unit; the scalar energy dissipated
        by the friction sub-step, units m g d.
    """
    theta, omega = verlet_substep(sys, theta, omega, 0.5 * dt)
    omega, diss = friction_substep(sys, omega, dt)
    theta, omega = verlet_substep(sys, theta, omega, 0.5 * dt)
    return theta, omega, diss


def advance(sys: System, st: PileState, n_steps: int, dt) -> PileState:
    """``n_steps`` steps of length ``dt`` (time units), re-indexing theta after each step with
    ``naive.wrap`` (the trap handling of ``granjax.integrators.naive``), the dissipated energy
    accumulated in ``st.dissipated``. Same signature and state fields as ``naive.advance``.

    Every layer moves: the held mask is ignored (the wrapping methods start with nothing held).

    Args:
        sys: the derived constants.
        st: the state (``PileState``).
        n_steps: number of steps, a Python int or a traced integer (``lax.fori_loop`` bound).
        dt: step, time units (scalar; may be traced).
    Returns:
        ``PileState`` with t, step, theta (in (-phi_s, phi_s]), omega, k, dissipated (m g d),
        ``n_hops`` and ``n_iter`` advanced; the other fields as in ``st``.
    """
    def one_step(theta, omega, k, dissipated):
        theta, omega, diss = step(sys, theta, omega, dt)
        theta, k = wrap(theta, k, sys.phi_s)
        return theta, omega, k, dissipated + diss

    return fixed_steps(st, n_steps, dt, one_step)
