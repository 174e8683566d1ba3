"""The full model of Andreotti & Douady, Eqs. (3)-(6): configuration-dependent inertia, no
friction between shocks, a plastic shock at every re-indexing (docs/full_model.md has the
derivation).

Modules:

* ``equations``: the physics (inertia M(theta), forces, energy, the shock law and the impulsive
  release of held layers, the catch projection, Cartesian bookkeeping, the one-grain closed
  forms);
* ``integrator``: ``FullState`` and the event-driven integrator, ``FullModel`` (an
  ``granjax.integrators.AbstractIntegrator``, run by the shared driver ``granjax.drivers``);
* ``runs``: ``simulate_full`` / ``sweep_full`` / ``steady_point_full``, ``FullResult``, the
  command line (``python -m granjax.full``);
* ``compare``: the full model against Eq. (7) (imported on demand: ``granjax.full.compare``).

Every public name of ``equations``, ``integrator`` and ``runs`` is available here
(``granjax.full.simulate_full``, ``granjax.full.inertia``, ...).
"""

from . import equations as equations
from . import integrator as integrator
from . import runs as runs
from .equations import *  # noqa: F401,F403
from .integrator import *  # noqa: F401,F403
from .runs import *  # noqa: F401,F403

__all__ = ["equations", "integrator", "runs", *equations.__all__, *integrator.__all__,
           *runs.__all__]
