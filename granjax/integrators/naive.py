"""The design card's baseline: diffrax fixed-step classical RK4, angles wrapped after each step.

Each step is ``ClassicalRK4().step`` (``granjax.integrators.rk4_solvers``: a diffrax solver with
the stages unrolled, imported with diffrax when the method first steps) on
y = (theta, theta', dissipated) with
theta'' = K^-1 W g(theta, theta'); afterwards every theta outside [-phi_s, phi_s] is
re-indexed (theta -> theta -+ 2 phi_s, k += +-1). It ignores the kink at the trap: a step that
straddles a crossing integrates the wrong force for part of the step (first-order error), and
a layer at rest in its trap chatters across the kink. Kept selectable for comparisons (see the
README's measurements); the default method is ``stickslip``.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax.numpy as jnp
from jax import lax

from .. import model
from ..system import PileState, System
from . import rk4_solvers

__all__ = ["advance", "step", "fixed_steps", "wrap", "vector_field"]


@functools.cache
def _diffrax_parts():
    """(``ClassicalRK4()``, ``diffrax.ODETerm(vector_field)``), built on first use: importing
    diffrax is left to the first naive step, so a stick-slip process never pays it."""
    import diffrax
    return rk4_solvers.ClassicalRK4(), diffrax.ODETerm(vector_field)


def vector_field(t, y, sys: System):
    """Right-hand side of the naive method, in diffrax's ``ODETerm`` signature: theta' = omega,
    omega' = K^-1 W g(theta, omega), dissipated' = rho sum_n W_n |omega_n|^3.

    The force is that of the current cell continued smoothly (``sys.force`` at the unwrapped
    angle): the kink of the trap is not seen, ``wrap`` re-indexes after the step.

    Args:
        t: time (unused: the system is autonomous).
        y: (theta, omega, dissipated): (N,) angles, rad; (N,) theta', rad per time unit; the
            scalar energy dissipated so far, m g d.
        sys: the derived constants (diffrax's ``args``).
    Returns:
        (omega, acc, rate): (N,) theta', rad per time unit; (N,) theta'', rad per time unit^2;
        the scalar dissipation rate, m g d per time unit.
    """
    theta, omega, _ = y
    acc = sys.Kinv @ (sys.W * sys.force(theta, omega))
    return omega, acc, model.dissipation_rate(omega, sys.rho)


def wrap(theta, k, phi_s):
    """Re-index theta into (-phi_s, phi_s]: theta = wrapped - 2 phi_s * hops.

    A layer below -phi_s (downhill, past its trap point) moves on by whole cells, hops > 0, k
    grows; one above +phi_s goes back, hops < 0. theta = -phi_s itself maps to +phi_s (one hop).

    Args:
        theta: angles, rad, any shape (e.g. (N,)); may be traced.
        k: net forward re-indexings, float, same shape.
        phi_s: static angle, rad (scalar).
    Returns:
        (theta, k): the angles in (-phi_s, phi_s] (to rounding) and k + hops (floats holding
        integers), of the shape of ``theta``.
    """
    hops = jnp.floor((phi_s - theta) / (2 * phi_s))  # > 0 when theta went below -phi_s
    return theta + 2 * phi_s * hops, k + hops


def step(sys: System, theta, omega, k, dissipated, dt, solver=None):
    """One naive step: ``solver.step`` (default ``ClassicalRK4()``) of length dt on
    (theta, theta', dissipated), then theta re-indexed into (-phi_s, phi_s] (k += hops).
    Returns (theta, omega, k, dissipated). Pure jnp (the stages are unrolled), so it runs under
    ``jax.jvp``, ``jax.grad`` and ``vmap``.

    Args:
        sys: the derived constants (``granjax.system.System``).
        theta: (N,) wrapped angles, rad.
        omega: (N,) theta', rad per time unit.
        k: (N,) net forward re-indexings (float).
        dissipated: scalar energy dissipated so far, m g d.
        dt: step, time units (scalar; may be traced).
        solver: a diffrax solver for ``vector_field`` (static; ``None``: ``ClassicalRK4()``;
            ``GenericRK4()``).
    Returns:
        (theta, omega, k, dissipated) after the step: (N,) wrapped angles (rad), (N,) theta'
        (rad per time unit), (N,) hop counts, the scalar dissipated energy (m g d).
    """
    default, term = _diffrax_parts()
    solver = default if solver is None else solver
    y1, _, _, _, _ = solver.step(term, 0.0, dt, (theta, omega, dissipated), sys, None,
                                 made_jump=False)
    theta, omega, D = y1
    theta, k = wrap(theta, k, sys.phi_s)
    return theta, omega, k, D


def fixed_steps(st: PileState, n_steps: int, dt, one_step) -> PileState:
    """The fixed-step loop of the wrapping integrators (``naive``, ``granjax.integrators.imex``):
    ``n_steps`` times (theta, omega, k, dissipated) <- ``one_step`` of them (one step of
    length dt, re-indexing included), with time, step and hop counters kept.

    Args:
        st: the state (``PileState``).
        n_steps: number of steps, a Python int or a traced integer (``lax.fori_loop`` bound).
        dt: step, time units (scalar; may be traced); t after a step is (step + 1) dt.
        one_step: ``one_step(theta, omega, k, dissipated) -> (theta, omega, k, dissipated)``:
            (N,), (N,), (N,) arrays and a scalar, one step of length dt.
    Returns:
        ``PileState`` with t, step, theta, omega, k, dissipated, ``n_hops`` (+ the hops of
        every layer) and ``n_iter`` (+ n_steps) advanced; held, P, acc, react and the other
        counters as in ``st``.
    """
    def body(_, s):
        t0 = s.step.astype(s.t.dtype) * dt
        theta, omega, k, D = one_step(s.theta, s.omega, s.k, s.dissipated)
        n_hops = s.n_hops + jnp.sum(jnp.abs(k - s.k)).astype(jnp.int32)
        return eqx.tree_at(lambda x: (x.t, x.step, x.theta, x.omega, x.k, x.dissipated, x.n_hops,
                                      x.n_iter),
                           s, (t0 + dt, s.step + 1, theta, omega, k, D, n_hops, s.n_iter + 1))

    return lax.fori_loop(0, n_steps, body, st)


def advance(sys: System, st: PileState, n_steps: int, dt, solver=None) -> PileState:
    """``n_steps`` naive steps of ``dt`` with the diffrax solver ``solver`` (default
    ``ClassicalRK4()``; ``granjax.integrators.rk4_solvers.GenericRK4()`` gives the same numbers
    at about twice the cost, for the benchmarks).

    Every layer moves: the held mask is ignored (the wrapping methods start with nothing held).

    Args:
        sys: the derived constants.
        st: the state (``PileState``).
        n_steps: number of steps, a Python int or a traced integer.
        dt: step, time units (scalar; may be traced).
        solver: the diffrax solver of each step (static; ``None``: ``ClassicalRK4()``).
    Returns:
        ``PileState`` after n_steps steps (see ``fixed_steps``).
    """
    return fixed_steps(st, n_steps, dt, lambda th, om, k, D: step(sys, th, om, k, D, dt, solver))
