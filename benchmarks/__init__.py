"""Benchmarks of granjax (run as ``python -m benchmarks {cost,dtconv,all} [--quick]``).

* ``cost``: wall time per unit simulated time of the accurate ``stickslip`` integrator against
  the ``naive`` diffrax fixed-step RK4 baseline, on the same prepared flowing state, single
  runs and a ``jax.vmap`` batch of replicas.
* ``dtconv``: the bulk thickness H_b at phi = 20 deg from independent replicas at two steps
  dt (stickslip, optionally naive), and whether the two agree within their error bars.

Each benchmark writes ``<out>/<name>.md`` (a table for people) and ``<out>/<name>.json``
(raw numbers), both with the machine, the library versions, the command line and the date.
``--quick`` runs a smoke version (tiny sizes, seconds) and writes ``<name>_quick.md/.json``
so that a CI smoke run never overwrites the full results.

float64 is switched on by the entry point (``benchmarks.__main__``) before any array exists.
"""

__all__ = ["cost", "dtconv", "common"]  # orbit.py (python -m benchmarks.orbit) is separate
