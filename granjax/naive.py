"""The design card's baseline: diffrax fixed-step classical RK4, angles wrapped after each step.

Each step is ``ClassicalRK4().step`` on y = (theta, theta', dissipated) with
theta'' = K^-1 W g(theta, theta'); afterwards every theta outside [-phi_s, phi_s] is
re-indexed (theta -> theta -+ 2 phi_s, k += +-1). It ignores the kink at the trap: a step that
straddles a crossing integrates the wrong force for part of the step (first-order error), and
a layer at rest in its trap chatters across the kink. Kept selectable for comparisons (see the
README's measurements); the default method is ``stickslip``.
"""

from __future__ import annotations

import diffrax
import equinox as eqx
import jax.numpy as jnp
from jax import lax

from . import model
from .rk4 import ClassicalRK4
from .system import PileState, System

__all__ = ["advance"]

_SOLVER = ClassicalRK4()


def _vector_field(t, y, sys: System):
    theta, omega, _ = y
    acc = sys.Kinv @ (sys.W * sys.force(theta, omega))
    return omega, acc, model.dissipation_rate(omega, sys.rho)


_TERM = diffrax.ODETerm(_vector_field)


def _wrap(theta, k, phi_s):
    """Re-index theta into [-phi_s, phi_s): theta = wrapped - 2 phi_s * hops."""
    hops = jnp.floor((phi_s - theta) / (2 * phi_s))  # > 0 when theta went below -phi_s
    return theta + 2 * phi_s * hops, k + hops


def advance(sys: System, st: PileState, n_steps: int, dt) -> PileState:
    def body(_, s):
        t0 = s.step.astype(s.t.dtype) * dt
        y0 = (s.theta, s.omega, s.dissipated)
        y1, _, _, _, _ = _SOLVER.step(_TERM, t0, t0 + dt, y0, sys, None, made_jump=False)
        theta, omega, D = y1
        theta, k = _wrap(theta, s.k, sys.phi_s)
        n_hops = s.n_hops + jnp.sum(jnp.abs(k - s.k)).astype(jnp.int32)
        s = eqx.tree_at(lambda x: (x.t, x.step, x.theta, x.omega, x.k, x.dissipated, x.n_hops,
                                   x.n_iter),
                        s, (t0 + dt, s.step + 1, theta, omega, k, D, n_hops, s.n_iter + 1))
        return s

    return lax.fori_loop(0, n_steps, body, st)
