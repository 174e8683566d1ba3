"""Classical fixed-step Runge-Kutta 4 in diffrax's own shape, and the same tableau as a plain
step function for the stick-slip integrator.

Classical RK4: 4 stages, order 4, no embedded error estimate (fixed steps only), not FSAL.
Its absolute stability region reaches -2.785 on the real axis and +-2.828 i on the imaginary
axis. One tableau serves both users, so the coefficients live in one place.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import diffrax
import jax
import numpy as np
from diffrax._local_interpolation import ThirdOrderHermitePolynomialInterpolation
from diffrax._solver.runge_kutta import AbstractERK, ButcherTableau

__all__ = ["RK4_TABLEAU", "ClassicalRK4", "rk4_step"]

RK4_TABLEAU = ButcherTableau(
    a_lower=(
        np.array([1 / 2]),
        np.array([0.0, 1 / 2]),
        np.array([0.0, 0.0, 1.0]),
    ),
    b_sol=np.array([1 / 6, 1 / 3, 1 / 3, 1 / 6]),
    b_error=np.array([0.0, 0.0, 0.0, 0.0]),  # no embedded method: fixed steps only
    c=np.array([1 / 2, 1 / 2, 1.0]),
)


class ClassicalRK4(AbstractERK):
    """The classical 4th-order Runge-Kutta method (Kutta 1901).

    Explicit, 4 stages, order 4, fixed step only (no error estimate), not FSAL. Dense output
    by 3rd-order Hermite interpolation. Used by granjax's ``naive`` method with
    ``diffrax.ConstantStepSize``-style fixed steps.
    """

    tableau: ClassVar[ButcherTableau] = RK4_TABLEAU
    interpolation_cls: ClassVar[
        Callable[..., ThirdOrderHermitePolynomialInterpolation]
    ] = ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        del terms
        return 4


def rk4_step(f, y0, k1, h):
    """One classical RK4 step of y' = f(y) of length h, given k1 = f(y0) (carried, so the
    caller can reuse the end-point evaluation of the previous step). Returns y1.

    ``y0``, ``k1`` and the output are pytrees of matching structure. The coefficients are
    read from ``RK4_TABLEAU`` (the one the diffrax solver class uses)."""
    a, b, c = RK4_TABLEAU.a_lower, RK4_TABLEAU.b_sol, RK4_TABLEAU.c
    del c  # autonomous system: stage times are not needed
    ks = [k1]
    for row in a:
        yi = jax.tree_util.tree_map(
            lambda y, *kk: y + h * sum(float(aij) * kj for aij, kj in zip(row, kk) if aij != 0.0),
            y0, *ks)
        ks.append(f(yi))
    return jax.tree_util.tree_map(
        lambda y, *kk: y + h * sum(float(bi) * ki for bi, ki in zip(b, kk)), y0, *ks)
