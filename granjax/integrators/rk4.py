"""Classical fixed-step Runge-Kutta 4 as a diffrax solver, and the same tableau as a plain
step function for the stick-slip integrator.

Classical RK4: 4 stages, order 4, no embedded error estimate (fixed steps only), not FSAL.
Its absolute stability region reaches -2.785 on the real axis and +-2.828 i on the imaginary
axis. One tableau serves both users, so the coefficients live in one place.

Why not ``diffrax.AbstractERK``. diffrax's generic explicit Runge-Kutta step runs its stages
in an inner ``eqxi.while_loop`` that writes each stage into a buffer (dynamic-update-slice),
so XLA cannot fuse across stages: on the N = 50 pile that loop doubled the cost of a step and
made the vmapped naive method slower than a hand-written numba loop
(``docs/benchmarks/throughput.md``, "Where the JAX step's time goes"). ``ClassicalRK4`` below
is a ``diffrax.AbstractSolver`` in diffrax's own shape (``init``/``step``/``func``, usable in
``diffrax.diffeqsolve`` with ``diffrax.ConstantStepSize``), whose ``step`` unrolls the four
stages of ``RK4_TABLEAU`` at trace time.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import ClassVar

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
from diffrax import AbstractERK, ButcherTableau, ThirdOrderHermitePolynomialInterpolation

__all__ = ["RK4_TABLEAU", "ClassicalRK4", "GenericRK4", "rk4_step", "rk4_stages"]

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


def _combine(y0, h, coeffs, ks):
    """y0 + h sum_j coeffs_j k_j over pytrees (zero coefficients skipped at trace time)."""
    terms = [(float(a), k) for a, k in zip(coeffs, ks) if a != 0.0]
    return jax.tree_util.tree_map(lambda y, *kk: y + h * sum(a * k for (a, _), k in zip(terms, kk)),
                                  y0, *[k for _, k in terms])


def rk4_stages(f, t0, y0, k1, h):
    """One step of ``RK4_TABLEAU`` for y' = f(t, y) of length h, given k1 = f(t0, y0).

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
    a, b, c = RK4_TABLEAU.a_lower, RK4_TABLEAU.b_sol, RK4_TABLEAU.c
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


class ClassicalRK4(diffrax.AbstractSolver):
    """The classical 4th-order Runge-Kutta method (Kutta 1901), for ``diffrax.ODETerm``.

    Explicit, 4 stages, order 4, fixed step only (no error estimate: use
    ``diffrax.ConstantStepSize``), not FSAL. Stages unrolled (see the module docstring). Dense
    output by 3rd-order Hermite interpolation between f(t0, y0) and the last stage (diffrax's
    convention for its explicit RK solvers). Used by granjax's ``naive`` method.
    """

    term_structure: ClassVar = diffrax.ODETerm
    interpolation_cls: ClassVar[
        Callable[..., ThirdOrderHermitePolynomialInterpolation]
    ] = ThirdOrderHermitePolynomialInterpolation.from_k

    def order(self, terms):
        """Order of the method.

        Args:
            terms: the ``diffrax.ODETerm`` (unused).
        Returns:
            4.
        """
        del terms
        return 4

    def init(self, terms, t0, t1, y0, args):
        """Solver state at the start of a solve: none (the method keeps nothing between steps).

        Args:
            terms: the ``diffrax.ODETerm`` (unused).
            t0: start time (unused).
            t1: end time (unused).
            y0: initial state (unused).
            args: the term's ``args`` (unused).
        Returns:
            None.
        """
        del terms, t0, t1, y0, args
        return None

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        """One step from t0 to t1 (``diffrax.AbstractSolver.step``).

        Args:
            terms: the ``diffrax.ODETerm`` whose vector field ``vf(t, y, args)`` is integrated.
            t0: start of the step.
            t1: end of the step (h = t1 - t0; may be traced).
            y0: state at t0 (a pytree of arrays).
            args: passed to the vector field (for granjax: the ``System``).
            solver_state: unused (None).
            made_jump: unused.
        Returns:
            (y1, y_error, dense_info, solver_state, result): the state at t1; None (no error
            estimate); ``dict(y0, y1, k)`` with k the stacked stage increments h k_i, for the
            Hermite interpolation; None; ``diffrax.RESULTS.successful``.
        """
        del solver_state, made_jump
        h = t1 - t0
        f = lambda t, y: terms.vf(t, y, args)
        y1, ks = rk4_stages(f, t0, y0, f(t0, y0), h)
        k = jax.tree_util.tree_map(lambda *kk: h * jnp.stack(kk), *ks)
        return y1, None, dict(y0=y0, y1=y1, k=k), None, diffrax.RESULTS.successful

    def func(self, terms, t0, y0, args):
        """The vector field at (t0, y0) (``diffrax.AbstractSolver.func``).

        Args:
            terms: the ``diffrax.ODETerm``.
            t0: time.
            y0: state (a pytree of arrays).
            args: passed to the vector field.
        Returns:
            ``terms.vf(t0, y0, args)``, of the structure of y0.
        """
        return terms.vf(t0, y0, args)


class GenericRK4(AbstractERK):
    """``RK4_TABLEAU`` through diffrax's generic explicit Runge-Kutta machinery (stages in an
    inner loop): the same numbers as ``ClassicalRK4`` to round-off, about twice its cost per
    step on the N = 50 pile. Kept as the reference that the tests and the throughput
    benchmark compare ``ClassicalRK4`` against; not used by the simulator."""

    tableau: ClassVar[ButcherTableau] = RK4_TABLEAU
    interpolation_cls: ClassVar = ClassicalRK4.interpolation_cls
    order = ClassicalRK4.order
