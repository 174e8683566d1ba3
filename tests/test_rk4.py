"""The RK4 solver class: diffrax's interface, order 4, and the same numbers as diffrax's
generic explicit Runge-Kutta step on the same tableau."""

import diffrax
import jax.numpy as jnp
import numpy as np

from granjax.integrators.rk4 import rk4_step
from granjax.integrators.rk4_solvers import ClassicalRK4, GenericRK4


def _solve(f, y0, n, solver=None):
    sol = diffrax.diffeqsolve(diffrax.ODETerm(f), solver or ClassicalRK4(), 0.0, 1.0, 1.0 / n, y0,
                              stepsize_controller=diffrax.ConstantStepSize(),
                              saveat=diffrax.SaveAt(t1=True))
    return np.asarray(sol.ys[-1])


def test_order_four_in_diffeqsolve_nonautonomous():
    # y' = cos(t) y, y(0) = 1: y = exp(sin t). Non-autonomous, so the stage times are checked too.
    f = lambda t, y, args: jnp.cos(t) * y
    errs = [abs(float(_solve(f, jnp.array(1.0), n)) - np.exp(np.sin(1.0))) for n in (8, 16, 32, 64)]
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all((orders > 3.8) & (orders < 4.3)), orders


def test_step_matches_diffrax_generic_erk():
    # a pytree state, two steps compared with diffrax's own AbstractERK on RK4_TABLEAU
    f = lambda t, y, args: (y[1], -jnp.sin(y[0]) - args * jnp.abs(y[1]) * y[1] + t)
    y0 = (jnp.array([0.3, -0.2]), jnp.array([0.1, 0.5]))
    term = diffrax.ODETerm(f)
    ya, _, dense_a, _, res = ClassicalRK4().step(term, 0.2, 0.27, y0, 0.7, None, made_jump=False)
    yb, _, dense_b, _, _ = GenericRK4().step(term, 0.2, 0.27, y0, 0.7, None, made_jump=False)
    assert res == diffrax.RESULTS.successful
    for a, b in zip(ya, yb):
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-16)
    for a, b in zip(dense_a["k"], dense_b["k"]):  # the stages (times h), for dense output
        np.testing.assert_allclose(a, b, rtol=1e-14, atol=1e-16)


def test_rk4_step_is_the_solver_step():
    # the plain autonomous step used by the stick-slip integrator = the solver's step
    f = lambda y: (y[1], -jnp.sin(y[0]))
    y0 = (jnp.array(0.4), jnp.array(-0.3))
    y1 = rk4_step(f, y0, f(y0), 0.05)
    y2, *_ = ClassicalRK4().step(diffrax.ODETerm(lambda t, y, a: f(y)), 0.0, 0.05, y0, None, None, False)
    for a, b in zip(y1, y2):
        np.testing.assert_allclose(a, b, rtol=1e-15, atol=0)
