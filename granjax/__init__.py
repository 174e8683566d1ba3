"""granjax: the layered granular pile of Andreotti & Douady (Phys. Rev. E 63, 031305, 2001) in JAX.

Importing granjax changes no global JAX setting. float64 is the reference precision: call
``granjax.enable_x64()`` (or ``jax.config.update("jax_enable_x64", True)``) first.

Quick start::

    import granjax
    granjax.enable_x64()
    p = granjax.Params.from_degrees(N=20, phi=24.0)          # angles in degrees at the edge
    res = granjax.simulate(p, granjax.RunSpec(t_transient=100, t_average=200))
    print(res["H_b"], res["H_b_err"], res["v_mean"])
"""

__version__ = "0.1.0"

from .params import Params, RunSpec, REFERENCE, dt_stability_limit, imex_stability_limit  # noqa: E402
from .drivers import SimulationError, Result, simulate, sweep, run_pile, enable_x64  # noqa: E402
from . import exact, model
from . import sensitivity  # noqa: E402

__all__ = ["Params", "RunSpec", "REFERENCE", "dt_stability_limit", "imex_stability_limit", "SimulationError", "Result",
           "simulate", "sweep", "run_pile", "enable_x64", "exact", "model", "sensitivity",
           "__version__"]
