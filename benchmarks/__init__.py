"""Benchmarks of granjax (run as ``python -m benchmarks {cost,dtconv,workprec,lyapunov,stress,
throughput,scaling,implicit,compile,all} [--quick]``; summary in ``docs/benchmarks/README.md``).

* ``cost``: wall time per unit simulated time of the accurate ``stickslip`` integrator against
  the ``naive`` diffrax fixed-step RK4 baseline, on the same prepared flowing state.
* ``dtconv``: H_b at phi = 20 deg from independent replicas at two steps dt.
* ``workprec``: work-precision diagrams (error against wall time) on the one-grain exact orbit,
  the N = 50 trajectory over a short horizon, and N = 50 statistics against dt.
* ``lyapunov``: the largest Lyapunov exponent (tangent growth) of both methods at N = 50.
* ``stress``: the stress table (extreme parameters, N up to 1000, 1e5 time units, float32,
  dt beyond the stability limit, memory of long runs).
* ``throughput``: per angle-step and layer-step, batch 1-1024, N = 10/50/200, float64/32,
  against a numba loop (``numba_ref``) and scipy ``solve_ivp`` with events.
* ``scaling``: cost against N (dense K^-1 against the O(N) ``system.chain_solve``), stable dt.
* ``implicit``: explicit RK4 against the semi-implicit friction scheme ``granjax.imex`` for
  N = 50-1000: largest stable dt, cost per unit time at the usable dt, error there, cost at
  equal error (also ``python -m benchmarks.implicit`` with ``--Ns``, ``--replicas``, ``--render``).
* ``compile``: compile time of each entry point against N and batch; recompilations.

Separate scripts: ``python -m benchmarks.orbit``, ``benchmarks.catch_sensitivity``,
``benchmarks.grad_memory``, ``benchmarks.sensitivity_chaos``, ``benchmarks.nilss``
(least-squares shadowing of the pile against ensemble finite differences).

Each benchmark writes ``<out>/<name>.md`` (a table for people) and ``<out>/<name>.json``
(raw numbers), both with the machine, the library versions, the command line and the date.
``--quick`` runs a smoke version (tiny sizes, seconds) and writes ``<name>_quick.md/.json``
so that a CI smoke run never overwrites the full results.

float64 is switched on by the entry point (``benchmarks.__main__``) before any array exists.
"""

__all__ = ["cost", "dtconv", "workprec", "lyapunov", "stress", "throughput", "scaling",
           "implicit", "compile_time", "numba_ref", "common"]
