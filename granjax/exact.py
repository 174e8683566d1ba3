"""Exact (closed-form or quadrature) results used as ground truth for the simulators.

Two models are covered:

1. **One grain on the fixed rough bottom** (Eq. (7) of Andreotti & Douady, PRE 63, 031305,
   2001, with N = 1)::

       (1 + J) theta'' = sin(theta - phi) - rho |theta'| theta'

   Downhill flow has theta' < 0: the grain goes from theta = +phi_s down to -phi_s, then
   re-indexes onto the next grain of the bottom (theta jumps back to +phi_s, theta' unchanged).
   On the flowing orbit theta' < 0 throughout, so |theta'| theta' = -theta'^2 and
   u(theta) = theta'^2 obeys the *linear* ODE (d/dtheta of theta'^2 is 2 theta'')::

       du/dtheta = b sin(theta - phi) + c u,      b = 2 / (1 + J),   c = rho b.

   Particular solution u_p = alpha sin(theta - phi) + beta cos(theta - phi) with
   beta = -b / (1 + c^2) and alpha = c beta (match the cos and sin coefficients).
   General solution u = A exp(c theta) + u_p; the re-indexing keeps theta', hence
   u(+phi_s) = u(-phi_s), which fixes
   A = (u_p(-phi_s) - u_p(phi_s)) / (2 sinh(c phi_s))
     = -sin(phi_s) (alpha cos(phi) + beta sin(phi)) / sinh(c phi_s).
   So, with beta < 0,::

       u(theta) = |beta| [ sin(phi_s) (c cos(phi) + sin(phi)) exp(c theta) / sinh(c phi_s)
                           - cos(theta - phi) - c sin(theta - phi) ].

   The orbit is attracting: a perturbation of u is a multiple of exp(c theta), which shrinks
   by exp(-2 c phi_s) per period (theta decreases by 2 phi_s).

2. **The averaged (no-trap) model** of the paper's conclusion: sin(theta_n - phi) replaced by
   its mean over theta in [-phi_s, phi_s], gbar = -sin(phi_s) sin(phi) / phi_s. Its steady
   state has the same theta' in every layer and a strictly linear velocity profile.

Conventions (for every function here):

* Angles are in **radians** (phi: incline, phi_s: static angle; 0 < phi_s < pi/2, and
  the one-grain results are meant for -pi/2 < phi < pi/2).
* Units: grain diameter d, mass m and gravity g are 1; times in (d/g)^1/2, velocities in
  grain diameters per time unit, angular velocities (theta') in rad per time unit.
* rho > 0 is the quadratic-friction coefficient, J > -1 (physically J >= 0) the moment of
  inertia of a grain about its diameter, in m d^2.
* Where no downhill orbit exists the JAX functions return NaN (never raise); use
  :func:`one_grain_flows` to test, or :func:`one_grain_mean_velocity_checked` to get a
  ``ValueError`` instead.

All JAX functions are pure, broadcast over their array arguments, are jit/vmap-able and
differentiable (``jax.grad``/``jax.jacfwd``) in phi, phi_s, rho and J. Float64 accuracy needs
``jax_enable_x64`` to be switched on by the caller; this module never changes JAX's config.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = [
    "DEFAULT_NODES",
    "one_grain_u",
    "one_grain_min_u",
    "one_grain_flows",
    "one_grain_threshold",
    "one_grain_period",
    "one_grain_mean_velocity",
    "one_grain_mean_angular_velocity",
    "one_grain_mean_velocity_checked",
    "averaged_gravity",
    "averaged_rate",
    "averaged_velocity_gradient",
    "averaged_profile",
]

#: Gauss-Legendre nodes per panel of :func:`one_grain_period` (two panels, split at the minimum
#: of u). With the sinh substitution below, 32 nodes give a relative error of a few 1e-16 in the
#: reference case from 1 degree above threshold up to 80 degrees (tests/test_exact.py), and
#: below 4e-15 over phi_s in [15, 70] deg, rho in [0.01, 10], J in [0, 3], phi up to 85 deg
#: (16 nodes would already give 2e-16 in the reference case, 2e-9 in the worst case tried).
DEFAULT_NODES = 32

# Grid used to locate the minimum of u before Newton refinement. u is smooth with only a couple
# of extrema per cell (its minimum lies just below theta = phi for phi < phi_s), so a modest
# grid picks the right basin; Newton then converges quadratically (u'' ~ b there).
_MIN_GRID = np.linspace(-1.0, 1.0, 65)
_NEWTON_STEPS = 8
_BISECTION_STEPS = 64  # halves [0, phi_s] down to below one ulp of phi_s


@functools.lru_cache(maxsize=None)
def _gauss_legendre(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Nodes and weights on [-1, 1] (numpy constants, computed once per n)."""
    if n < 1:
        raise ValueError(f"nodes must be a positive integer, got {n}")
    x, w = np.polynomial.legendre.leggauss(n)
    return x, w


_gauss_legendre(DEFAULT_NODES)  # computed once at import


def _as_float(*args):
    """Convert to JAX arrays of a common floating dtype (float64 when x64 is enabled)."""
    dtype = jnp.result_type(*args, 1.0)
    return tuple(jnp.asarray(a, dtype=dtype) for a in args)


# --------------------------------------------------------------------------------------------
# One grain: closed-form pieces (scalar implementations; public wrappers broadcast them)
# --------------------------------------------------------------------------------------------


def _coefficients(phi, phi_s, rho, J):
    """Return (b, c, beta, P) of u(theta) = P exp(c (theta - phi_s)) + beta (cos(x) + c sin(x)),
    x = theta - phi, i.e. P = A exp(c phi_s) with A of the module docstring."""
    b = 2.0 / (1.0 + J)
    c = rho * b
    beta = -b / (1.0 + c * c)
    # A = (u_p(-phi_s) - u_p(phi_s)) / (2 sinh(c phi_s)); the difference of u_p simplifies
    # to -2 sin(phi_s) beta (c cos(phi) + sin(phi)), which avoids subtracting near-equal terms.
    # exp(c theta) / sinh(c phi_s) is written as 2 exp(c (theta - phi_s)) / (1 - exp(-2 c phi_s))
    # so that large c phi_s cannot overflow (inf / inf) and small c keeps full precision.
    P = -2.0 * jnp.sin(phi_s) * beta * (c * jnp.cos(phi) + jnp.sin(phi)) / (-jnp.expm1(-2.0 * c * phi_s))
    return b, c, beta, P


def _u(theta, phi, phi_s, rho, J):
    _, c, beta, P = _coefficients(phi, phi_s, rho, J)
    x = theta - phi
    return P * jnp.exp(c * (theta - phi_s)) + beta * (jnp.cos(x) + c * jnp.sin(x))


def _du(theta, phi, phi_s, rho, J):
    """du/dtheta, from the ODE itself (exact on the closed form)."""
    b, c, _, _ = _coefficients(phi, phi_s, rho, J)
    return b * jnp.sin(theta - phi) + c * _u(theta, phi, phi_s, rho, J)


def _d2u(theta, phi, phi_s, rho, J):
    b, c, _, _ = _coefficients(phi, phi_s, rho, J)
    return b * jnp.cos(theta - phi) + c * _du(theta, phi, phi_s, rho, J)


def _threshold_function(phi, phi_s, rho, J):
    """F(phi) = 2 exp(-c phi_s) [sin(phi_s) (c cos phi + sin phi) exp(c phi) - sinh(c phi_s)].

    u(theta = phi) = |beta| F / (1 - exp(-2 c phi_s)), so F has the sign of u at the top of the
    bump. dF/dphi = 2 sin(phi_s) (1 + c^2) cos(phi) exp(c (phi - phi_s)) > 0 on (-pi/2, pi/2):
    F is strictly increasing there, which makes the threshold unique and bisection safe.
    The positive factor 2 exp(-c phi_s) only prevents overflow; F is finite at rho = 0.
    """
    c = 2.0 * rho / (1.0 + J)
    return (2.0 * jnp.sin(phi_s) * (c * jnp.cos(phi) + jnp.sin(phi)) * jnp.exp(c * (phi - phi_s))
            + jnp.expm1(-2.0 * c * phi_s))


def _threshold_function_dphi(phi, phi_s, rho, J):
    c = 2.0 * rho / (1.0 + J)
    return 2.0 * jnp.sin(phi_s) * (1.0 + c * c) * jnp.cos(phi) * jnp.exp(c * (phi - phi_s))


def _valid_params(phi_s, rho, J):
    return (rho > 0) & (1.0 + J > 0) & (phi_s > 0)


def _flows_scalar(phi, phi_s, rho, J):
    # min u > 0  <=>  u(theta = phi) > 0, for -pi/2 < phi < phi_s:
    #  - "=>" is trivial (theta = phi lies in the cell).
    #  - "<=": an interior minimum theta* of u has b sin(theta* - phi) = -c u(theta*); if
    #    u(theta*) <= 0 then theta* >= phi, and v = u exp(-c theta) has dv/dtheta =
    #    b sin(theta - phi) exp(-c theta) > 0 on (phi, theta*), so u(phi) <= u(theta*) <= 0.
    #    The minimum cannot sit at an endpoint with u <= 0 (u'(-phi_s) < 0 there).
    # For phi >= phi_s the trap is gone (sin(theta - phi) < 0 on the whole cell) and the same
    # argument shows u > 0 everywhere, so the grain always flows.
    above_trap = phi >= phi_s
    return _valid_params(phi_s, rho, J) & (above_trap | (_threshold_function(phi, phi_s, rho, J) > 0))


def _argmin_theta(phi, phi_s, rho, J):
    """Position of the minimum of u on [-phi_s, phi_s]: grid search, then Newton on u' = 0.

    Newton is only trusted where u'' > 0 (a minimum) and is clipped to the cell; the result is
    compared with the grid minimum and with the end point, and the lowest wins.
    """
    grid = phi_s * jnp.asarray(_MIN_GRID, dtype=jnp.result_type(phi_s))
    u_grid = _u(grid, phi, phi_s, rho, J)
    k = jnp.argmin(jnp.where(jnp.isnan(u_grid), jnp.inf, u_grid))
    theta0 = grid[k]

    def newton(_, theta):
        d1 = _du(theta, phi, phi_s, rho, J)
        d2 = _d2u(theta, phi, phi_s, rho, J)
        step = jnp.where(d2 > 0, d1 / jnp.where(d2 > 0, d2, 1.0), 0.0)
        return jnp.clip(theta - step, -phi_s, phi_s)

    theta = lax.fori_loop(0, _NEWTON_STEPS, newton, theta0)  # fixed count: jittable
    u_newton = _u(theta, phi, phi_s, rho, J)
    u_grid_min = _u(theta0, phi, phi_s, rho, J)
    theta = jnp.where(u_newton <= u_grid_min, theta, theta0)
    u_end = _u(phi_s, phi, phi_s, rho, J)
    return jnp.where(_u(theta, phi, phi_s, rho, J) <= u_end, theta, phi_s)


def _min_u_scalar(phi, phi_s, rho, J):
    theta_m = lax.stop_gradient(_argmin_theta(phi, phi_s, rho, J))
    # Envelope theorem: at an interior minimum u' = 0, so differentiating u at a frozen
    # theta_m gives the right derivative. The end-point value u(phi_s) = u(-phi_s) is kept
    # differentiable separately because there theta_m itself moves with phi_s.
    u_int = _u(theta_m, phi, phi_s, rho, J)
    u_end = _u(phi_s, phi, phi_s, rho, J)
    return jnp.minimum(u_int, u_end)


def _period_scalar(phi, phi_s, rho, J, x, w):
    """Period by two Gauss-Legendre panels split at the minimum theta_m of u.

    Near threshold 1/sqrt(u) has a sharp peak of width eps = sqrt(u_m / a) at theta_m
    (u ~ u_m + a (theta - theta_m)^2, a = u''(theta_m)/2), whose complex singularities at
    distance ~eps from the real axis would ruin plain Gauss-Legendre. The substitution
    theta = theta_m +- eps sinh(s) turns the peak into u ~ u_m cosh^2(s), i.e. a flat integrand
    eps cosh(s)/sqrt(u), and grades the nodes geometrically towards theta_m. Far above threshold
    eps exceeds the panel length and the map is nearly linear (plain Gauss-Legendre).
    The exact integral does not depend on theta_m or eps, so both are held constant for
    differentiation (stop_gradient): derivatives come from the integrand and the end points.
    """
    dtype = jnp.result_type(phi)
    x = jnp.asarray(x, dtype=dtype)
    w = jnp.asarray(w, dtype=dtype)
    flows = _flows_scalar(phi, phi_s, rho, J)
    # Replace parameters of non-flowing cases by a harmless flowing case so that no NaN/inf
    # is ever produced inside (NaN in an unselected jnp.where branch still poisons gradients).
    phi_ = jnp.where(flows, phi, 0.5)
    phi_s_ = jnp.where(flows, phi_s, 0.7)
    rho_ = jnp.where(flows, rho, 1.0)
    J_ = jnp.where(flows, J, 0.5)
    args = (phi_, phi_s_, rho_, J_)

    b, _, _, _ = _coefficients(*args)
    theta_m = lax.stop_gradient(_argmin_theta(*args))
    u_m = lax.stop_gradient(_u(theta_m, *args))
    curv = lax.stop_gradient(0.5 * _d2u(theta_m, *args))
    # At an end-point minimum u' != 0 and curv may be small or negative; there u_m is not
    # small either, so any O(1) width is fine: floor the curvature at a fraction of b/2.
    curv = jnp.maximum(curv, 0.05 * b)
    eps = jnp.sqrt(jnp.maximum(u_m, jnp.finfo(dtype).tiny) / curv)

    # Both panels at once: row 0 runs from theta_m down to -phi_s, row 1 up to +phi_s.
    sign = jnp.array([-1.0, 1.0], dtype=dtype)[:, None]
    length = jnp.stack([theta_m + phi_s_, phi_s_ - theta_m])[:, None]
    s_max = jnp.arcsinh(length / eps)
    s = 0.5 * s_max * (x + 1.0)
    theta = theta_m + sign * eps * jnp.sinh(s)
    u = _u(theta, *args)
    u = jnp.where(u > 0, u, 1.0)  # guard only; u > 0 on every node of a flowing orbit
    total = jnp.sum(0.5 * s_max * w * eps * jnp.cosh(s) / jnp.sqrt(u))
    return jnp.where(flows, total, jnp.nan)


def _bisect_threshold(phi_s, rho, J):
    """Root of the increasing function F on [0, phi_s] by fixed-count bisection (jittable)."""
    # F(0) has the sign of c sin(phi_s) - sinh(c phi_s) <= 0, and F(phi_s) > 0 (for phi >= phi_s
    # u > 0 on the whole cell, see _flows_scalar), so [0, phi_s] brackets the root.
    lo = jnp.zeros_like(phi_s)
    hi = phi_s

    def body(_, bracket):
        lo, hi = bracket
        mid = 0.5 * (lo + hi)
        positive = _threshold_function(mid, phi_s, rho, J) > 0
        return jnp.where(positive, lo, mid), jnp.where(positive, mid, hi)

    lo, hi = lax.fori_loop(0, _BISECTION_STEPS, body, (lo, hi))
    return 0.5 * (lo + hi)


def _threshold_scalar(phi_s, rho, J):
    valid = (rho >= 0) & (1.0 + J > 0) & (phi_s > 0)
    phi_s_ = jnp.where(valid, phi_s, 0.7)
    rho_ = jnp.where(valid, rho, 1.0)
    J_ = jnp.where(valid, J, 0.5)
    x0 = _bisect_threshold(*(lax.stop_gradient(a) for a in (phi_s_, rho_, J_)))
    x0 = lax.stop_gradient(x0)
    # One Newton step from the (already converged) bisection root: its value changes by
    # O(ulp), and its derivative is the implicit-function-theorem derivative
    # d phi_d1 / d p = -(dF/dp) / (dF/dphi), so the threshold is differentiable.
    fprime = lax.stop_gradient(_threshold_function_dphi(x0, phi_s_, rho_, J_))
    root = x0 - _threshold_function(x0, phi_s_, rho_, J_) / fprime
    return jnp.where(valid, root, jnp.nan)


# --------------------------------------------------------------------------------------------
# One grain: public API
# (jax.jit on the public functions only saves op-by-op dispatch when they are called eagerly;
# they stay composable with vmap, grad and an outer jit.)
# --------------------------------------------------------------------------------------------


@jax.jit
def one_grain_u(theta, phi, phi_s, rho, J):
    """u(theta) = theta'^2 on the periodic downhill orbit of one grain (Eq. (7), N = 1).

    The closed form of the module docstring. Jitted; every argument may be traced (``vmap``,
    ``grad``) and they broadcast against each other.

    Args:
        theta: angle of the grain on the bump beneath, rad, in [-phi_s, phi_s].
        phi: incline angle, rad.
        phi_s: static angle, rad (grain spacing 2 sin(phi_s)).
        rho: quadratic-friction coefficient, > 0.
        J: moment of inertia of the grain about its diameter, units m d^2.
    Returns:
        Array of the broadcast shape: theta'^2 in rad^2 per time unit^2 (time unit (d/g)^1/2).
        It is the closed form of the module docstring; it can be negative where no orbit exists
        (see :func:`one_grain_flows`) and is inf/NaN for rho = 0 (no periodic orbit without
        dissipation).
    """
    theta, phi, phi_s, rho, J = _as_float(theta, phi, phi_s, rho, J)
    return _u(theta, phi, phi_s, rho, J)


@jax.jit
def one_grain_min_u(phi, phi_s, rho, J):
    """Minimum over theta in [-phi_s, phi_s] of u = theta'^2 on the orbit (rad^2/time^2).

    Located by a 65-point grid and Newton refinement of u'(theta) = 0 (the minimum sits just
    below the top of the bump, theta = phi, for phi < phi_s). Positive iff the orbit exists
    (for rho > 0); exactly zero at the threshold, where the minimum is at theta = phi.
    Angles in radians; broadcasts; differentiable.

    Jitted; every argument may be traced.

    Args:
        phi: incline angle, rad.
        phi_s: static angle, rad, > 0.
        rho: quadratic-friction coefficient, > 0.
        J: moment of inertia of the grain, units m d^2, > -1.
    Returns:
        Array of the broadcast shape of the arguments: min u, rad^2 per time unit^2; for rho > 0,
        <= 0 where no orbit exists (phi at or below :func:`one_grain_threshold`).
    """
    phi, phi_s, rho, J = _as_float(phi, phi_s, rho, J)
    return jnp.vectorize(_min_u_scalar)(phi, phi_s, rho, J)


@jax.jit
def one_grain_flows(phi, phi_s, rho, J):
    """Boolean array: does the periodic downhill orbit of one grain exist?

    True iff rho > 0, J > -1, phi_s > 0 and min_theta u > 0. The test uses the exact
    equivalence min u > 0 <=> u(theta = phi) > 0 (for phi < phi_s; see the source comments),
    i.e. phi > :func:`one_grain_threshold`; for phi >= phi_s there is no trap and it flows.
    With rho = 0 there is no periodic orbit (the grain accelerates forever): False.
    Angles in radians; valid for -pi/2 < phi < pi/2.

    Jitted; every argument may be traced (the result is not differentiable: it is boolean).

    Args:
        phi: incline angle, rad, in (-pi/2, pi/2).
        phi_s: static angle, rad.
        rho: quadratic-friction coefficient.
        J: moment of inertia of the grain, units m d^2.
    Returns:
        Bool array of the broadcast shape of the arguments.
    """
    phi, phi_s, rho, J = _as_float(phi, phi_s, rho, J)
    return _flows_scalar(phi, phi_s, rho, J)


@jax.jit
def one_grain_threshold(phi_s, rho, J):
    """Flowing threshold phi_d1 (radians) of one grain on the fixed rough bottom.

    Physics: between phi_d1 and phi_s one grain is bistable. At rest in a trap it stays there
    up to phi_s (the trap disappears at phi = phi_s); once rolling, it keeps a periodic
    downhill orbit (reached from any fast enough start, since the orbit attracts) as long as
    the kinetic energy left after climbing the bump is positive. The orbit dies when its
    slowest point - the top of the bump, theta = phi - is reached with theta' = 0, i.e.
    min u = u(theta = phi) = 0. That gives the transcendental equation

        sin(phi_s) (c cos(phi) + sin(phi)) exp(c phi) = sinh(c phi_s),   c = 2 rho / (1 + J),

    whose left side increases with phi, so the root is unique. It is found by 64 bisection
    steps on [0, phi_s] (fixed count, jittable) and one Newton step that makes the result
    differentiable in phi_s, rho and J by the implicit-function theorem.
    Reference case (phi_s = 40 deg, rho = 1, J = 0.5): phi_d1 = 6.3878 deg (0.11149 rad).
    This is the one-grain angle, not the pile's phi_d ~ 16 deg (N = 50); it is consistent with
    the paper's footnote [9], where below 6.5 deg every initial condition of the pile stops.
    phi_d1 rises with rho and phi_s and falls with J (9.27 deg at J = 0, 11.84 deg at rho = 2).
    phi_d1 -> 0 as rho -> 0 (0 is returned for rho = 0); NaN for rho < 0, J <= -1 or
    phi_s <= 0.

    Jitted; every argument may be traced.

    Args:
        phi_s: static angle, rad, in (0, pi/2).
        rho: quadratic-friction coefficient, >= 0.
        J: moment of inertia of the grain, units m d^2, > -1.
    Returns:
        Array of the broadcast shape of the arguments: phi_d1 in rad, in [0, phi_s); NaN for
        invalid parameters (never raises).
    """
    phi_s, rho, J = _as_float(phi_s, rho, J)
    return jnp.vectorize(_threshold_scalar)(phi_s, rho, J)


@functools.partial(jax.jit, static_argnames=("nodes",))
def one_grain_period(phi, phi_s, rho, J, *, nodes: int = DEFAULT_NODES):
    """Period T = integral_{-phi_s}^{phi_s} dtheta / sqrt(u(theta)) of the one-grain orbit.

    Fixed Gauss-Legendre quadrature with ``nodes`` nodes on each of two panels split at the
    minimum of u, after a sinh substitution that resolves the peak of 1/sqrt(u) near
    threshold (see ``_period_scalar``). Relative error ~1e-16 (float64) in the reference case
    from 1 deg above threshold to 80 deg with the default 32 nodes; closer to threshold the
    error is set by rounding in u itself (~1e-13 at 0.01 deg above, ~3e-12 at 1e-4 deg).
    Angles in radians; returns time units (d/g)^1/2; NaN where no orbit exists
    (:func:`one_grain_flows` is False). T diverges logarithmically at the threshold.

    Jitted: phi, phi_s, rho and J may be traced; ``nodes`` is static (a new value compiles anew).

    Args:
        phi: incline angle, rad.
        phi_s: static angle, rad.
        rho: quadratic-friction coefficient, > 0.
        J: moment of inertia of the grain, units m d^2.
        nodes: Gauss-Legendre nodes per panel (keyword only, Python int >= 1, static).
    Returns:
        Array of the broadcast shape of phi, phi_s, rho and J: the period in time units
        (d/g)^1/2, i.e. the time to descend by one bottom grain; NaN where no orbit exists.
    Raises:
        ValueError: if ``nodes`` < 1.
    """
    x, w = _gauss_legendre(int(nodes))
    phi, phi_s, rho, J = _as_float(phi, phi_s, rho, J)
    impl = functools.partial(_period_scalar, x=x, w=w)
    return jnp.vectorize(impl)(phi, phi_s, rho, J)


@functools.partial(jax.jit, static_argnames=("nodes",))
def one_grain_mean_velocity(phi, phi_s, rho, J, *, nodes: int = DEFAULT_NODES):
    """Mean downhill translational velocity v = 2 sin(phi_s) / T of one grain.

    Each period the grain advances by one bottom grain, 2 sin(phi_s) grain diameters.
    Angles in radians; grain diameters per time unit (g d)^1/2; NaN where no orbit exists.

    Jitted: phi, phi_s, rho and J may be traced; ``nodes`` is static.

    Args:
        phi: incline angle, rad.
        phi_s: static angle, rad.
        rho: quadratic-friction coefficient, > 0.
        J: moment of inertia of the grain, units m d^2.
        nodes: Gauss-Legendre nodes per panel of :func:`one_grain_period` (keyword only, static).
    Returns:
        Array of the broadcast shape of phi, phi_s, rho and J: v > 0 in (g d)^1/2; NaN where no
        orbit exists.
    Raises:
        ValueError: if ``nodes`` < 1.
    """
    phi, phi_s, rho, J = _as_float(phi, phi_s, rho, J)
    return 2.0 * jnp.sin(phi_s) / one_grain_period(phi, phi_s, rho, J, nodes=nodes)


@functools.partial(jax.jit, static_argnames=("nodes",))
def one_grain_mean_angular_velocity(phi, phi_s, rho, J, *, nodes: int = DEFAULT_NODES):
    """Mean theta' = -2 phi_s / T over the orbit (rad per time unit; negative = downhill).

    Angles in radians; NaN where no orbit exists.

    Jitted: phi, phi_s, rho and J may be traced; ``nodes`` is static.

    Args:
        phi: incline angle, rad.
        phi_s: static angle, rad.
        rho: quadratic-friction coefficient, > 0.
        J: moment of inertia of the grain, units m d^2.
        nodes: Gauss-Legendre nodes per panel of :func:`one_grain_period` (keyword only, static).
    Returns:
        Array of the broadcast shape of phi, phi_s, rho and J: mean theta' < 0, rad per time
        unit (d/g)^-1/2; NaN where no orbit exists.
    Raises:
        ValueError: if ``nodes`` < 1.
    """
    phi, phi_s, rho, J = _as_float(phi, phi_s, rho, J)
    return -2.0 * phi_s / one_grain_period(phi, phi_s, rho, J, nodes=nodes)


def one_grain_mean_velocity_checked(phi, phi_s, rho, J, *, nodes: int = DEFAULT_NODES):
    """Like :func:`one_grain_mean_velocity` but raises ``ValueError`` instead of returning NaN.

    Python-level (needs concrete values, not for use under jit/vmap/grad). Angles in radians.
    Raises ValueError, naming phi and the threshold phi_d1 in degrees, when the orbit does
    not exist (phi below phi_d1), and for parameters without any periodic orbit
    (rho <= 0, J <= -1, phi_s <= 0) or non-finite input.

    Args:
        phi: incline angle, rad (concrete; numbers or arrays, broadcast together).
        phi_s: static angle, rad (concrete).
        rho: quadratic-friction coefficient (concrete).
        J: moment of inertia of the grain, units m d^2 (concrete).
        nodes: Gauss-Legendre nodes per panel of :func:`one_grain_period` (keyword only).
    Returns:
        As :func:`one_grain_mean_velocity`: array of the broadcast shape, the mean downhill
        velocity in (g d)^1/2, finite everywhere.
    Raises:
        ValueError: if an argument is not finite; if rho <= 0, J <= -1 or phi_s <= 0 somewhere;
            if phi is at or below the threshold phi_d1 somewhere (the message names the first
            such case, in degrees); if ``nodes`` < 1.
    """
    arrays = (np.asarray(a, dtype=float) for a in (phi, phi_s, rho, J))
    phi_np, phi_s_np, rho_np, J_np = np.broadcast_arrays(*arrays)
    if not all(np.all(np.isfinite(a)) for a in (phi_np, phi_s_np, rho_np, J_np)):
        raise ValueError("phi, phi_s, rho and J must be finite")
    bad_params = ~((rho_np > 0) & (1.0 + J_np > 0) & (phi_s_np > 0))
    if np.any(bad_params):
        i = np.flatnonzero(bad_params.ravel())[0]
        raise ValueError(
            "one grain has no periodic downhill orbit for "
            f"rho = {rho_np.ravel()[i]:g}, J = {J_np.ravel()[i]:g}, "
            f"phi_s = {math.degrees(phi_s_np.ravel()[i]):g} deg "
            "(needs rho > 0, J > -1, phi_s > 0)"
        )
    flows = np.asarray(one_grain_flows(phi, phi_s, rho, J))
    if not np.all(flows):
        i = np.flatnonzero(~np.broadcast_to(flows, phi_np.shape).ravel())[0]
        thr = float(one_grain_threshold(phi_s_np.ravel()[i], rho_np.ravel()[i], J_np.ravel()[i]))
        raise ValueError(
            f"one grain does not flow at phi = {math.degrees(phi_np.ravel()[i]):.6g} deg: it is "
            f"below the flowing threshold phi_d1 = {math.degrees(thr):.6g} deg "
            f"(phi_s = {math.degrees(phi_s_np.ravel()[i]):g} deg, rho = {rho_np.ravel()[i]:g}, "
            f"J = {J_np.ravel()[i]:g}); no periodic downhill orbit exists"
        )
    return one_grain_mean_velocity(phi, phi_s, rho, J, nodes=nodes)


# --------------------------------------------------------------------------------------------
# Averaged (no-trap) model of the paper's conclusion
# --------------------------------------------------------------------------------------------


@jax.jit
def averaged_gravity(phi, phi_s):
    """gbar = mean of sin(theta - phi) over theta in [-phi_s, phi_s] = -sin(phi_s) sin(phi) / phi_s.

    (1/(2 phi_s)) [-cos(theta - phi)] from -phi_s to phi_s = (cos(phi_s + phi) - cos(phi_s - phi))
    / (2 phi_s). Angles in radians; dimensionless (units of m g).

    Jitted; both arguments may be traced.

    Args:
        phi: incline angle, rad.
        phi_s: static angle, rad, > 0.
    Returns:
        Array of the broadcast shape: gbar, dimensionless (units of m g per grain); < 0 for
        downhill phi > 0.
    """
    phi, phi_s = _as_float(phi, phi_s)
    return -jnp.sin(phi_s) * jnp.sin(phi) / phi_s


@jax.jit
def averaged_rate(phi, phi_s, rho):
    """|theta'| of the steady state of the averaged model K theta'' = W (gbar - rho |theta'| theta').

    K is invertible and W diagonal positive, so steady states have gbar = rho |theta'_n| theta'_n
    in every layer: theta'_n = -sqrt(sin(phi_s) sin(phi) / (phi_s rho)) (downhill, phi > 0).
    Returns the magnitude, rad per time unit; 0 at phi = 0; NaN for phi < 0 (that flow would be
    uphill, not represented) or rho <= 0 (no steady state). Angles in radians.

    Jitted; every argument may be traced.

    Args:
        phi: incline angle, rad, >= 0.
        phi_s: static angle, rad, > 0.
        rho: quadratic-friction coefficient, > 0.
    Returns:
        Array of the broadcast shape: |theta'| >= 0 in rad per time unit (d/g)^-1/2, the same
        in every layer; NaN for phi < 0 or rho <= 0.
    """
    phi, phi_s, rho = _as_float(phi, phi_s, rho)
    rate2 = jnp.sin(phi_s) * jnp.sin(phi) / (phi_s * rho)
    return jnp.where(rho > 0, jnp.sqrt(rate2), jnp.nan)


@jax.jit
def averaged_velocity_gradient(phi, phi_s, rho):
    """Gamma = averaged_rate * sin(phi_s) / phi_s: relative downhill velocity of a layer over the
    one beneath (a layer advances 2 sin(phi_s) diameters per 2 phi_s of angle).

    Angles in radians; per time unit (d/g)^-1/2 (grain diameters per time unit per layer).

    Jitted; every argument may be traced.

    Args:
        phi: incline angle, rad, >= 0.
        phi_s: static angle, rad, > 0.
        rho: quadratic-friction coefficient, > 0.
    Returns:
        Array of the broadcast shape: Gamma >= 0, in (g d)^1/2 per layer; NaN where
        :func:`averaged_rate` is NaN.
    """
    phi, phi_s, rho = _as_float(phi, phi_s, rho)
    return averaged_rate(phi, phi_s, rho) * jnp.sin(phi_s) / phi_s


def averaged_profile(N: int, phi, phi_s, rho):
    """Mean downhill velocity v_n = n Gamma, n = 1..N, of the averaged model's steady state.

    Layer n = 1 rolls on the fixed bottom, n = N is the free surface; v_n is the sum of the
    relative velocities of layers 1..n, all equal to Gamma (:func:`averaged_velocity_gradient`).
    N is a Python int (it fixes the shape). Angles in radians. Returns an array of shape
    broadcast(phi, phi_s, rho).shape + (N,), grain diameters per time unit.

    Not jitted itself (N must be concrete); phi, phi_s and rho may be traced.

    Args:
        N: number of layers (Python int >= 1, static).
        phi: incline angle, rad, >= 0.
        phi_s: static angle, rad, > 0.
        rho: quadratic-friction coefficient, > 0.
    Returns:
        Array of shape broadcast(phi, phi_s, rho).shape + (N,): v_n in (g d)^1/2, index 0 the
        bottom layer (v_1 = Gamma), index N - 1 the surface (v_N = N Gamma).
    Raises:
        ValueError: if N < 1.
    """
    N = int(N)
    if N < 1:
        raise ValueError(f"N must be a positive integer, got {N}")
    gamma = averaged_velocity_gradient(phi, phi_s, rho)
    n = jnp.arange(1, N + 1, dtype=gamma.dtype)
    return gamma[..., None] * n
