"""Classical RK4 as diffrax solvers: ``ClassicalRK4`` (the stages unrolled; the naive method's
solver) and ``GenericRK4`` (diffrax's generic explicit RK machinery on the same tableau).

Why not ``diffrax.AbstractERK``. diffrax's generic explicit Runge-Kutta step runs its stages
in an inner ``eqxi.while_loop`` that writes each stage into a buffer (dynamic-update-slice),
so XLA cannot fuse across stages: on the N = 50 pile that loop doubled the cost of a step and
made the vmapped naive method slower than a hand-written numba loop
(``docs/benchmarks/throughput.md``, "Where the JAX step's time goes"). ``ClassicalRK4`` below
is a ``diffrax.AbstractSolver`` in diffrax's own shape (``init``/``step``/``func``, usable in
``diffrax.diffeqsolve`` with ``diffrax.ConstantStepSize``), whose ``step`` unrolls the four
stages of the tableau at trace time (``granjax.integrators.rk4.rk4_stages``).

The only module of granjax that imports diffrax, and only when one of its names is first asked
for (``granjax.integrators.rk4_solvers.ClassicalRK4``, or the naive method's first step): the
classes are built then, by ``_build`` (a module ``__getattr__``, PEP 562), so importing granjax
(the stick-slip method, the CLI) never pays diffrax's import, about 0.6 s.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import ClassVar

import jax
import jax.numpy as jnp
import numpy as np

from .rk4 import RK4_A, RK4_B, RK4_C, rk4_stages

_NAMES = ("RK4_TABLEAU", "ClassicalRK4", "GenericRK4")  # built by _build on first use
__all__ = list(_NAMES)


def __getattr__(name):
    if name in _NAMES:
        return _build()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


@functools.cache
def _build() -> dict:
    """The solver classes and diffrax's tableau, built once, on first use (diffrax imported
    here)."""
    import diffrax
    from diffrax import AbstractERK, ButcherTableau, ThirdOrderHermitePolynomialInterpolation

    RK4_TABLEAU = ButcherTableau(
        a_lower=RK4_A,
        b_sol=RK4_B,
        b_error=np.zeros_like(RK4_B),  # no embedded method: fixed steps only
        c=RK4_C,
    )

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

    for cls in (ClassicalRK4, GenericRK4):
        cls.__qualname__ = cls.__name__
    return dict(RK4_TABLEAU=RK4_TABLEAU, ClassicalRK4=ClassicalRK4, GenericRK4=GenericRK4)
