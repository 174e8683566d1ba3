"""Event location and the pieces of the held-set machinery shared by the stick-slip integrator
of Eq. (7) (``granjax.integrators.stickslip``) and the full model's (``granjax.full``).

Between events both integrators take a classical RK4 step of the smooth piece; these functions
find where in that step the first event happens:

* ``quintic`` / ``horner`` / ``horner_d``: the quintic Hermite interpolant of theta over a step
  (theta, theta', theta'' at both ends: O(h^6) in theta, O(h^5) in theta'), in tau = s/h.
* ``crossing_candidates`` / ``first_crossing``: the earliest tau in (0, 1] at which a free
  layer's interpolant leaves its cell [-phi_s, phi_s] (sampling, bisection, Newton; the event
  time differentiable through the implicit function theorem).
* ``slip_time``: the earliest tau at which a held layer's force leaves its trap bounds.
* ``wrong_way`` / ``on_kink_cluster``: the layers that a settle must hold again, and those a
  catch takes with it.

Layers are selected by one-hot float masks (``argmin_mask``, ``pick``), not by indexing: a
batched index becomes a gather/scatter under ``vmap``, slow on CPU. All functions are pure jnp.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

__all__ = ["V_CATCH", "THETA_CATCH", "SLIP_MARGIN", "GRAZE_TOL", "MAX_ITER_PER_STEP", "N_SAMPLES", "N_BISECT",
           "N_NEWTON",
           "quintic", "horner", "horner_d", "crossing_candidates", "first_crossing", "slip_time",
           "safe_positive", "argmin_mask", "pick", "wrong_way", "on_kink_cluster"]

V_CATCH = 1e-3
"""Default catch velocity (rad per time unit) of the event-located integrators: a layer
reaching its trap point with |theta'| <= V_CATCH comes to rest there."""

THETA_CATCH = 1e-3
"""Default catch excursion (rad, 0.07 % of a cell at phi_s = 40 deg): a layer reaching its trap
point that the force beyond the kink turns back within theta'^2 / (2 |theta''|) <= THETA_CATCH
comes to rest there."""

SLIP_MARGIN = 1e-12
"""A held layer is released by the complementarity check when its force is outside the trap
bounds by more than this (per unit weight): rounding alone never releases it."""

GRAZE_TOL = 1e-9
"""Largest excursion (rad) beyond a trap point that, when the layer is back inside by the end
of the step, is ignored (energy error below W_n * 1.2e-9 per occurrence)."""

MAX_ITER_PER_STEP = 64
"""Sub-steps (events + 1) allowed per grid step, on average over one call of ``advance`` (a
chunk): an event beyond that budget stops the run and flags it as stalled (reported, never
silently skipped)."""

N_SAMPLES = 8
"""Samples of the interpolant per step in the crossing search."""
N_BISECT = 3
"""Bisections of a crossing's bracket before Newton."""
N_NEWTON = 3
"""Newton steps on a crossing's bracket."""


# ---------------------------------------------------------------- interpolants

def quintic(th0, om0, a0, th1, om1, a1, h):
    """Coefficients c[0..5] (in tau = s/h in [0, 1]) of the quintic Hermite interpolant."""
    w0, w1 = h * om0, h * om1
    q0, q1 = h * h * a0, h * h * a1
    d = th1 - th0
    c3 = 10 * d - 6 * w0 - 4 * w1 - 1.5 * q0 + 0.5 * q1
    c4 = -15 * d + 8 * w0 + 7 * w1 + 1.5 * q0 - q1
    c5 = 6 * d - 3 * w0 - 3 * w1 - 0.5 * q0 + 0.5 * q1
    return jnp.stack([th0, w0, 0.5 * q0, c3, c4, c5])


def horner(c, tau):
    p = c[5]
    for j in range(4, -1, -1):
        p = p * tau + c[j]
    return p


def horner_d(c, tau):
    p = 5 * c[5]
    for j in range(4, 0, -1):
        p = p * tau + j * c[j]
    return p


# ---------------------------------------------------------------- event location

def crossing_candidates(c, phi_s, free):
    """Sample the interpolants at tau = j/m: which free layers leave [-phi_s, phi_s] in the
    step, and a linear estimate of when. Returns (any, estimated tau per layer, bracket lo)."""
    m = N_SAMPLES
    taus = jnp.arange(0, m + 1, dtype=c.dtype) / m
    vals = horner(c[:, None, :], taus[:, None])  # (m + 1, N); row 0 is theta0
    # A grazing excursion (out by at most GRAZE_TOL and back inside by the end of the step) is
    # no crossing: a layer resting on its trap point with a round-off velocity would otherwise
    # be caught, released and caught again at one instant, each catch kicking its neighbours.
    excursion = jnp.max(jnp.abs(vals[1:]), axis=0) - phi_s
    grazing = (excursion <= GRAZE_TOL) & (jnp.abs(vals[-1]) <= phi_s)
    out = (jnp.abs(vals[1:]) > phi_s) & (free & ~grazing)[None, :]
    has = jnp.any(out, axis=0)
    j = jnp.argmax(out, axis=0)  # first sample outside: tau in (j/m, (j+1)/m]
    rows = jnp.arange(m + 1)[:, None]
    v_in = jnp.sum(jnp.where(rows == j[None], vals, 0.0), 0)  # masks, not gathers: cheap
    v_out = jnp.sum(jnp.where(rows == j[None] + 1, vals, 0.0), 0)  # under vmap on CPU
    b = jnp.where(v_out > 0, phi_s, -phi_s)
    frac = jnp.clip((b - v_in) / jnp.where(v_out != v_in, v_out - v_in, 1.0), 0.0, 1.0)
    est = jnp.where(has, (j + frac) / m, jnp.inf)
    return jnp.any(has), est, j.astype(c.dtype) / m, b


def first_crossing(c, phi_s, free):
    """Earliest tau in (0, 1] where a free layer's interpolant leaves [-phi_s, phi_s].

    Every candidate is refined on its own bracket (bisection, then Newton) before the
    earliest is chosen: a layer sitting on its trap point after re-indexing can bounce back
    out late in its first sample interval, so coarse estimates cannot order the events.
    The event time's gradient comes from the implicit function theorem.
    Returns (tau, layer, boundary) with tau = inf when no layer leaves."""
    _, est, lo, b = crossing_candidates(c, phi_s, free)
    has = jnp.isfinite(est)
    hi = lo + 1.0 / N_SAMPLES
    cs = lax.stop_gradient(c)
    for _ in range(N_BISECT):  # keep |p(lo)| <= phi_s < |p(hi)|
        mid = 0.5 * (lo + hi)
        o = jnp.abs(horner(cs, mid)) > phi_s
        hi = jnp.where(o, mid, hi)
        lo = jnp.where(o, lo, mid)
    tau = hi
    bs = lax.stop_gradient(b)
    for _ in range(N_NEWTON):
        d = horner_d(cs, tau)
        step = (horner(cs, tau) - bs) / jnp.where(d != 0, d, 1.0)
        tau = jnp.clip(tau - step, lo, hi)
    tau = jnp.where(has, lax.stop_gradient(tau), jnp.inf)
    e = argmin_mask(tau)
    tau_n = jnp.min(tau)
    b_n = pick(b, e)
    # Gradient of the event time by the implicit function theorem, d tau = -d p / p': a
    # Newton correction whose value is removed, so the located time itself is unchanged.
    found = jnp.isfinite(tau_n)
    t_safe = jnp.where(found, tau_n, 0.0)  # no inf inside the (discarded) branch: NaN-free grads
    d = horner_d(cs @ e, t_safe)
    corr = -(horner(c @ e, t_safe) - b_n) / jnp.where(d != 0, d, 1.0)
    corr = jnp.where(found, corr, 0.0)
    return tau_n + (corr - lax.stop_gradient(corr)), e, b_n


def slip_time(r0, r1, lower, upper, eligible):
    """Earliest tau where a held layer's force leaves [lower, upper] (linear in tau); 0 for
    an eligible layer whose force is already outside them at the start (by more than
    ``SLIP_MARGIN``: a layer caught in the previous grid step, kept by the ``fresh`` rule)."""
    def first(v0, v1):
        crosses = (v0 < 0) & (v1 > 0)
        t = jnp.where(crosses, v0 / jnp.where(crosses, v0 - v1, -1.0), 0.0)
        return jnp.where(eligible & ((v1 > 0) | (v0 > SLIP_MARGIN)), t, jnp.inf)
    t_up = first(r0 - upper, r1 - upper)
    t_lo = first(lower - r0, lower - r1)
    t = jnp.minimum(t_up, t_lo)
    e = argmin_mask(t)
    return jnp.min(t), e, pick(jnp.where(t_up <= t_lo, 1.0, 0.0), e) > 0.5


# ---------------------------------------------------------------- masks

def safe_positive(x):
    # Branches not taken under where/select still run: keep their divisions finite so that
    # neither values nor gradients pick up NaN.
    return jnp.where(x > 0, x, 1.0)


def argmin_mask(x):
    """One-hot (float) mask of the first minimum of x. Layers are selected by masks rather
    than by indexing: a batched index becomes a gather/scatter under vmap, slow on CPU."""
    return (jnp.arange(x.shape[-1]) == jnp.argmin(x)).astype(jnp.result_type(float))


def pick(x, e):
    """x_n for the layer of the one-hot mask e (inf/NaN elsewhere in x are ignored)."""
    return jnp.sum(jnp.where(e > 0, x, 0.0))


# ---------------------------------------------------------------- held-set pieces

def wrong_way(phi_s, held, theta, omega, acc):
    """How hard a free layer resting on its trap point with zero velocity is pushed back
    across the kink (theta''_n pointing out of its cell); -inf where that is not the case.
    Such a layer, released together with its neighbours, must be held again.

    Args:
        phi_s: static angle (rad).
        held, theta, omega, acc: (N,) held mask, wrapped angles, theta', theta''.
    Returns:
        (N,) outward acceleration, -inf where the layer is not such a case.
    """
    at_kink = ~held & (omega == 0.0) & (jnp.abs(theta) == phi_s)
    out = jnp.where(theta > 0, acc, -acc)
    return jnp.where(at_kink & (out > 0), out, -jnp.inf)


def on_kink_cluster(phi_s, held, theta, omega, v_catch):
    """(N,) mask of the free layers resting on their trap point (to 1e-12 rad) with
    |theta'| <= v_catch: those a catch takes with it (caught one by one, such neighbours kick
    each other back across their kinks at a single instant without end)."""
    on_kink = jnp.abs(jnp.abs(theta) - phi_s) <= 1e-12
    return ~held & on_kink & (jnp.abs(omega) <= v_catch)
