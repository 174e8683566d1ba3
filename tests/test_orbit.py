"""(c) One grain: the mean velocity against the exact periodic orbit, and the convergence
order of the stick-slip method (4) against the naive fixed-step RK4 (about 1)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax import exact, model, naive, stickslip
from granjax.params import Params
from granjax.system import make_system

DTS = [0.04, 0.02, 0.01, 0.005]
PERIODS = 20


def _orbit_error(method: str, phi_deg: float, dts=DTS):
    """Relative error of the mean velocity over PERIODS whole periods, started on the orbit."""
    p = Params.from_degrees(N=1, phi=phi_deg)
    sys = make_system(p)
    T = float(exact.one_grain_period(p.phi, p.phi_s, p.rho, p.J))
    v_exact = float(exact.one_grain_mean_velocity(p.phi, p.phi_s, p.rho, p.J))
    u0 = float(exact.one_grain_u(p.phi_s, p.phi, p.phi_s, p.rho, p.J))
    st0 = stickslip.init_state(sys, jnp.array([float(p.phi_s)]), jnp.array([-np.sqrt(u0)]),
                               jnp.zeros(1, bool))
    errs = []
    for dt in dts:
        n = int(round(PERIODS * T / dt))
        h = PERIODS * T / n  # the window is exactly PERIODS periods
        if method == "stickslip":
            st1 = jax.jit(lambda s: stickslip.advance(sys, s, n, h, 1e-3))(st0)
        else:
            st1 = jax.jit(lambda s: naive.advance(sys, s, n, h))(st0)
        dx = model.displacement(st1.theta, st1.k, sys.phi_s) - model.displacement(st0.theta, st0.k, sys.phi_s)
        errs.append(abs(float(dx[0]) / (PERIODS * T) - v_exact) / v_exact)
    errs = np.array(errs)
    order = np.polyfit(np.log(dts), np.log(errs), 1)[0]
    return errs, order


@pytest.mark.parametrize("phi_deg", [24.0, 35.0])
def test_stickslip_matches_exact_orbit_at_fourth_order(phi_deg):
    errs, order = _orbit_error("stickslip", phi_deg)
    assert errs[DTS.index(0.01)] <= 1e-8, errs
    assert order >= 3.0, (order, errs)


def test_naive_rk4_is_first_order_at_the_kink():
    errs, order = _orbit_error("naive", 24.0)
    # recorded beside the accurate method's order: the kink makes plain RK4 first order
    assert 0.5 < order < 1.5, (order, errs)
    assert errs[DTS.index(0.01)] > 1e-3
