"""Benchmarks of granjax, grouped by kind (``benchmarks/README.md``; results in
``docs/benchmarks/``).

* ``speed``: throughput, cost, scaling (in N and across devices), compile time, gradient
  memory, the semi-implicit scheme, the numba reference loop.
* ``accuracy``: the exact one-grain orbit, work-precision, step convergence, catch tolerances,
  the stress table, the Lyapunov exponent.
* ``studies``: sensitivities of the chaotic pile (windowed tangents, NILSS, FDT response).
* ``common``: the record of machine, versions and command, timing, writing the outputs.

One registry, ``benchmarks.__main__.BENCHMARKS``, names them: ``python -m benchmarks list``
prints it, ``python -m benchmarks NAME [flags]`` runs one, ``python -m benchmarks all
[--quick]`` the whole suite. Each module also runs alone as ``python -m benchmarks.KIND.NAME``.

Each suite benchmark writes ``<out>/<name>.md`` (a table for people) and ``<out>/<name>.json``
(raw numbers), both with the machine, the library versions, the command line and the date.
``--quick`` runs a smoke version (tiny sizes, seconds) and writes ``<name>_quick.md/.json``
so that a CI smoke run never overwrites the full results.

Internals of granjax are reached only through ``granjax.internal`` (no stability promise).
float64 is switched on by the entry points (``benchmarks.__main__``, each script's ``main``)
before any array exists.
"""

__all__ = ["speed", "accuracy", "studies", "common"]
