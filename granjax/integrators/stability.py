"""Estimated step limits of the explicit methods (for concrete parameters).

``dt_stability_limit``: explicit RK4 (the naive and stick-slip methods); ``imex_stability_limit``:
the semi-implicit ``imex`` method. Both read the largest eigenvalue of K^-1 W
(``granjax.model.lambda_max``). ``params`` is a ``granjax.Params`` (radians).
"""

from __future__ import annotations

import math

from .. import model

__all__ = ["dt_stability_limit", "imex_stability_limit"]


def dt_stability_limit(params, omega_scale: float = 1.0) -> float:
    """Estimated largest stable fixed step (time units) of explicit RK4 for Eq. (7).

    Two limits, from the linearisation of K theta'' = W g: the trap oscillations
    (eigenvalues +-i sqrt(lambda), lambda <= lambda_max of K^-1 W; RK4 is stable on the
    imaginary axis up to |h omega| < 2.83) and the quadratic friction (real eigenvalue
    -2 rho |theta'| lambda; RK4 is stable on the real axis up to 2.78). ``omega_scale`` is the
    largest |theta'| expected (rad per time unit); the averaged model's terminal rate is used
    when it is larger. Concrete parameters only.

    Args:
        params: a ``granjax.Params`` with concrete values (angles in radians).
        omega_scale: largest |theta'| expected, rad per time unit (default 1.0).
    Returns:
        Python float, the step limit in time units (d/g)^1/2: min(2.83 / sqrt(lambda_max),
        2.78 / (2 rho w lambda_max)) with w = max(omega_scale, averaged rate); the first alone
        for rho = 0.
    Raises:
        TypeError: (``jax.errors.ConcretizationTypeError``) when a field of ``params`` is
            traced (e.g. under ``jit`` or ``grad``).
    """
    lam = float(model.lambda_max(params.N, float(params.J)))
    rho = float(params.rho)
    phi, phi_s = float(params.phi), float(params.phi_s)
    w_avg = math.sqrt(max(math.sin(phi_s) * abs(math.sin(phi)) / phi_s, 0.0) / rho) if rho > 0 else 0.0
    w = max(omega_scale, w_avg)
    limit = 2.83 / math.sqrt(lam)
    if rho > 0:
        limit = min(limit, 2.78 / (2.0 * rho * w * lam))
    return limit


def imex_stability_limit(params) -> float:
    """Estimated largest stable step of ``granjax.integrators.imex`` (friction implicit):
    1.2 / sqrt(lambda_max) of K^-1 W, below the 1.52-1.72 / sqrt(lambda_max) measured from a
    flowing start at 24 deg for N = 50-1000 (``python -m benchmarks.speed.implicit``; the driver's
    |theta'| dt <= phi_s check still applies). Concrete parameters only.

    Args:
        params: a ``granjax.Params`` with concrete values (only N and J are read).
    Returns:
        Python float, the step limit in time units (d/g)^1/2.
    Raises:
        TypeError: (``jax.errors.ConcretizationTypeError``) when ``params.J`` is traced.
    """
    return 1.2 / math.sqrt(float(model.lambda_max(params.N, float(params.J))))

