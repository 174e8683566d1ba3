"""Checks of the integrators against exact solutions, shared by the tests and benchmarks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from . import exact, model
from .integrators import naive, stickslip
from .params import Params
from .system import make_system

__all__ = ["one_grain_orbit_errors"]


def one_grain_orbit_errors(method: str, phi_deg: float, dts, periods: int = 20,
                           phi_s_deg: float = 40.0, rho: float = 1.0, J: float = 0.5):
    """Relative error of one grain's mean downhill velocity against the exact orbit.

    Starts on the orbit (theta = +phi_s just after re-indexing, theta' = -sqrt(u(phi_s))) and
    integrates exactly ``periods`` periods with a step that divides the window (the nearest to
    each requested dt), so the error is the integrator's alone. Angles in degrees.
    Returns (errors per dt, the fitted log-log convergence order, exact velocity, period)."""
    p = Params.from_degrees(N=1, phi=phi_deg, phi_s=phi_s_deg, rho=rho, J=J)
    sys = make_system(p)
    T = float(exact.one_grain_period(p.phi, p.phi_s, p.rho, p.J))
    v_exact = float(exact.one_grain_mean_velocity(p.phi, p.phi_s, p.rho, p.J))
    if not np.isfinite(v_exact):
        raise ValueError(f"one grain does not flow at phi = {phi_deg:g} deg")
    u0 = float(exact.one_grain_u(p.phi_s, p.phi, p.phi_s, p.rho, p.J))
    st0 = stickslip.init_state(sys, jnp.array([float(p.phi_s)]), jnp.array([-np.sqrt(u0)]),
                               jnp.zeros(1, bool))
    x0 = model.displacement(st0.theta, st0.k, sys.phi_s)
    errs = []
    for dt in dts:
        n = int(round(periods * T / dt))
        h = periods * T / n
        if method == "stickslip":
            st1 = jax.jit(lambda s: stickslip.advance(sys, s, n, h, 1e-3))(st0)
        elif method == "naive":
            st1 = jax.jit(lambda s: naive.advance(sys, s, n, h))(st0)
        else:
            raise ValueError(f"method = {method!r} must be one of 'stickslip', 'naive'")
        dx = model.displacement(st1.theta, st1.k, sys.phi_s) - x0
        errs.append(abs(float(dx[0]) / (periods * T) - v_exact) / v_exact)
    errs = np.array(errs)
    order = float(np.polyfit(np.log(np.asarray(dts, float)), np.log(errs), 1)[0])
    return errs, order, v_exact, T
