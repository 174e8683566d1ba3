"""Classical fixed-step Runge-Kutta 4: the tableau and the step written out, shared by the
stick-slip integrator, the full model and (as a diffrax solver) the naive method.

Classical RK4: 4 stages, order 4, no embedded error estimate (fixed steps only), not FSAL.
Its absolute stability region reaches -2.785 on the real axis and +-2.828 i on the imaginary
axis. One tableau serves every user, so the coefficients live in one place: ``RK4_A``,
``RK4_B``, ``RK4_C`` here, and diffrax's ``ButcherTableau`` of the same numbers.

This module imports no diffrax: the stick-slip method never needs it, and importing diffrax
costs a CLI process about 0.6 s. The diffrax solver classes (``ClassicalRK4``, ``GenericRK4``,
``RK4_TABLEAU``) live in ``granjax.integrators.rk4_solvers``.
"""

from __future__ import annotations

import jax
import numpy as np

__all__ = ["RK4_A", "RK4_B", "RK4_C", "rk4_step", "rk4_stages"]

RK4_A = (np.array([1 / 2]), np.array([0.0, 1 / 2]), np.array([0.0, 0.0, 1.0]))
"""The strictly lower rows of the Butcher matrix (stage i from stages 1..i-1)."""
RK4_B = np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6])
"""The weights of the solution."""
RK4_C = np.array([1 / 2, 1 / 2, 1.0])
"""The nodes of stages 2-4."""


def _combine(y0, h, coeffs, ks):
    """y0 + h sum_j coeffs_j k_j over pytrees (zero coefficients skipped at trace time)."""
    terms = [(float(a), k) for a, k in zip(coeffs, ks) if a != 0.0]
    return jax.tree_util.tree_map(lambda y, *kk: y + h * sum(a * k for (a, _), k in zip(terms, kk)),
                                  y0, *[k for _, k in terms])


def rk4_stages(f, t0, y0, k1, h):
    """One step of the RK4 tableau (``RK4_A``, ``RK4_B``, ``RK4_C``) for y' = f(t, y) of length
    h, given k1 = f(t0, y0).

    Returns (y1, [k1, k2, k3, k4]) (stage derivatives, not multiplied by h). The stages are
    unrolled at trace time: no loop, nothing written into stage buffers.

    Args:
        f: ``f(t, y) -> dy/dt``, a pytree of the structure of y.
        t0: time at the start of the step (scalar).
        y0: state at the start of the step (a pytree of arrays).
        k1: f(t0, y0), of the structure of y0.
        h: length of the step (scalar; may be traced).
    Returns:
        (y1, ks): y1 the state at t0 + h (structure of y0) and the list of the four stage
        derivatives k1..k4.
    """
    a, b, c = RK4_A, RK4_B, RK4_C
    ks = [k1]
    for ci, row in zip(c, a):
        ks.append(f(t0 + float(ci) * h, _combine(y0, h, row, ks)))
    return _combine(y0, h, b, ks), ks


def rk4_step(f, y0, k1, h):
    """One classical RK4 step of the autonomous y' = f(y) of length h, given k1 = f(y0)
    (carried, so the caller can reuse the end-point evaluation of the previous step).
    Returns y1. ``y0``, ``k1`` and the output are pytrees of matching structure.

    Args:
        f: ``f(y) -> dy/dt``, a pytree of the structure of y.
        y0: state at the start of the step (a pytree of arrays).
        k1: f(y0).
        h: length of the step (scalar; may be traced).
    Returns:
        y1, the state after the step (structure of y0).
    """
    y1, _ = rk4_stages(lambda t, y: f(y), 0.0, y0, k1, h)
    return y1
