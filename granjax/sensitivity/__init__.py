"""Sensitivities of the flow measures to the parameters (phi, rho, J, phi_s).

Modules:

* ``table``: the observables with a gradient, the parameters, the methods and the units, and
  the traceable observables (``flow_measures``, ``observable_of``); the checks of names.
* ``autodiff``: ``gradient`` (every method; which to trust when: its docstring),
  ``mean_observable``, the one-grain periodic orbit (``one_grain_observables``,
  ``one_grain_jacobian``) and the fixed-window trajectory derivative (``observables_of``).
* ``shadowing``: the ensemble estimators of the chaotic pile, windowed tangents
  (``windowed_gradient``) and finite differences with common random numbers
  (``fd_gradient``), prepared states, the Lyapunov exponent.
* ``nilss``: non-intrusive least-squares shadowing (needs scipy; not imported here).

Everything in ``__all__`` below is available as ``granjax.sensitivity.NAME``.
"""

from .autodiff import (
                    CHECKPOINTS,
                    gradient,
                    mean_observable,
                    naive_step,
                    observables_of,
                    one_grain_jacobian,
                    one_grain_observables,
                    one_grain_table,
                    smooth_weight,
)
from .table import ENSEMBLE_OBSERVABLES, METHODS, OBSERVABLES, PARAMETERS, UNITS, flow_measures, observable_of

__all__ = ["OBSERVABLES", "PARAMETERS", "METHODS", "UNITS", "flow_measures", "observable_of",
           "observables_of", "one_grain_observables", "one_grain_jacobian", "mean_observable",
           "gradient", "smooth_weight", "naive_step", "one_grain_table", "CHECKPOINTS",
           "ENSEMBLE_OBSERVABLES"]
