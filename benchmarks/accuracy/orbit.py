"""One grain against its exact periodic orbit: error and convergence order of each method.

    python -m benchmarks.accuracy.orbit [--phi 24] [--periods 20]

Starts on the exact orbit (theta = +phi_s, theta' = -sqrt(u(phi_s))), integrates a whole
number of periods with a step that divides the window exactly, and compares the mean
downhill velocity with ``granjax.exact.one_grain_mean_velocity``. Prints a markdown table.

Also the check shared by the tests (``tests/test_orbit.py``) and the other benchmarks:
``one_grain_orbit_errors``, and the exact orbit's numbers and start (``one_grain_orbit``,
``orbit_start``).
"""

from __future__ import annotations

import argparse
import math
import platform

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from granjax import exact, internal, model
from granjax.params import Params
from granjax.system import make_system

METHODS = ("stickslip", "naive")
"""The methods ``one_grain_orbit_errors`` integrates with."""


def one_grain_orbit(p: Params) -> tuple[float, float, float]:
    """The exact periodic orbit of one grain (``p.N == 1``): (period, mean downhill velocity,
    u = theta'^2 at the trap point +phi_s). ``ValueError`` when the grain does not flow."""
    T = float(exact.one_grain_period(p.phi, p.phi_s, p.rho, p.J))
    v_exact = float(exact.one_grain_mean_velocity(p.phi, p.phi_s, p.rho, p.J))
    if not np.isfinite(v_exact):
        raise ValueError(f"one grain does not flow at phi = {math.degrees(float(p.phi)):g} deg")
    u0 = float(exact.one_grain_u(p.phi_s, p.phi, p.phi_s, p.rho, p.J))
    return T, v_exact, u0


def orbit_start(sys, p: Params, u0: float):
    """The stick-slip ``PileState`` of one grain on its exact orbit: theta = +phi_s just after
    re-indexing, theta' = -sqrt(u0), nothing held."""
    return internal.stickslip_init_state(sys, jnp.array([float(p.phi_s)]), jnp.array([-math.sqrt(u0)]),
                                         jnp.zeros(1, bool))


# the step count, the step and the angle are traced: one program per method serves every dt
# and angle (a closure over them made one program per call: 4 per angle)
_ADVANCE = dict(
    stickslip=eqx.filter_jit(lambda sys, s, n, h: internal.stickslip_advance(sys, s, n, h, 1e-3)),
    naive=eqx.filter_jit(lambda sys, s, n, h: internal.naive_advance(sys, s, n, h)))


def one_grain_orbit_errors(method: str, phi_deg: float, dts, periods: int = 20,
                           phi_s_deg: float = 40.0, rho: float = 1.0, J: float = 0.5):
    """Relative error of one grain's mean downhill velocity against the exact orbit.

    Starts on the orbit (theta = +phi_s just after re-indexing, theta' = -sqrt(u(phi_s))) and
    integrates exactly ``periods`` periods with a step that divides the window (the nearest to
    each requested dt), so the error is the integrator's alone. Angles in degrees.
    Returns (errors per dt, the fitted log-log convergence order, exact velocity, period)."""
    if method not in _ADVANCE:
        raise ValueError(f"method = {method!r} must be one of 'stickslip', 'naive'")
    p = Params.from_degrees(N=1, phi=phi_deg, phi_s=phi_s_deg, rho=rho, J=J)
    sys = make_system(p)
    T, v_exact, u0 = one_grain_orbit(p)
    st0 = orbit_start(sys, p, u0)
    x0 = model.displacement(st0.theta, st0.k, sys.phi_s)
    errs = []
    for dt in dts:
        n = int(round(periods * T / dt))
        h = periods * T / n
        st1 = _ADVANCE[method](sys, st0, jnp.asarray(n, jnp.int32), jnp.asarray(h, st0.theta.dtype))
        dx = model.displacement(st1.theta, st1.k, sys.phi_s) - x0
        errs.append(abs(float(dx[0]) / (periods * T) - v_exact) / v_exact)
    errs = np.array(errs)
    order = float(np.polyfit(np.log(np.asarray(dts, float)), np.log(errs), 1)[0])
    return errs, order, v_exact, T


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.accuracy.orbit")
    ap.add_argument("--phi", type=float, default=24.0)
    ap.add_argument("--periods", type=int, default=20)
    a = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    dts = [0.04, 0.02, 0.01, 0.005]
    print(f"One grain, phi = {a.phi} deg, reference case (rho = 1, phi_s = 40 deg, J = 0.5), "
          f"{a.periods} periods; {platform.processor() or platform.machine()}, jax {jax.__version__}\n")
    print("| method | " + " | ".join(f"dt = {d:g}" for d in dts) + " | order |")
    print("|---|" + "---|" * (len(dts) + 1))
    for method in METHODS:
        errs, order, v, T = one_grain_orbit_errors(method, a.phi, dts, a.periods)
        print(f"| {method} | " + " | ".join(f"{e:.2e}" for e in errs) + f" | {order:.2f} |")
    print(f"\nexact mean velocity {v:.12f} (g d)^1/2, period {T:.12f} (d/g)^1/2")


if __name__ == "__main__":
    main()
