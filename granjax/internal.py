"""The pieces inside granjax that the benchmarks use: one documented door, with NO stability
promise.

Like ``equinox.internal``: what is here is re-exported from the modules that define it, for
code that measures or checks the library from the inside (``benchmarks/``, some tests). Any of
it may change, move or go in any release without notice; user code should call the public API
instead (``granjax.simulate``, ``granjax.sweep``, ``granjax.run_pile``, the integrator classes
``granjax.StickSlip`` / ``NaiveRK4`` / ``IMEX``, ``granjax.system.make_system``,
``granjax.model``, ``granjax.exact``, ``granjax.sensitivity``).

Nothing in granjax imports this module (it is a leaf: it adds no import cycle), and it defines
nothing of its own: every name is the object of the module named below, so its docstring is
there (``help(granjax.internal.advance)``).

The driver (``granjax.drivers``), one run's chunked path and the batched programs of
``simulate`` / ``sweep``:

* ``Carry``: what the driver carries per run between chunks (state, energy check, bad flag).
* ``start(sys, key, run, loop_kind=None)``: the carry of one run at t = 0 (``key``: a PRNG key,
  or its draws made on the host, ``start_inputs``).
* ``advance_chunk(sys, carry, n, run, loop_kind=None)``: one chunk of ``n`` grid steps and
  its checks; ``advance(sys, carry, n_steps, run, loop_kind=None)``: ``n_steps`` in chunks.
* ``split_run(run)`` -> ``(static, dyn)`` and ``traced_run(static, dyn)`` -> ``RunSpec``: a
  run's settings cut into what fixes the compiled code and what is traced.
* ``batch_params(params, A, R)``, ``over_batch(fn, params, xs, layout)``,
  ``start_batch(params, keys, static, dyn)``, ``advance_batch(params, carry, n_steps, static,
  dyn)``: the batched programs (shared compilations with ``simulate``); ``start_batch``'s keys
  are (B, 2) PRNG keys or their draws, ``start_inputs(run, keys, N)`` (what ``run_batch``
  passes: for a random start the draws made on the host, ``granjax.draws``, so no hash is
  compiled).
* ``run_batch(params, run, ...)``: a whole batched run, raw per-run arrays.

The accurate stick-slip integrator (``granjax.integrators.stickslip``):

* ``acceleration(sys, P, theta, omega)``, ``reaction(sys, acc, held)``,
  ``violation(sys, react, held)``, ``iterate(...)``: theta'' with the held set, the held
  layers' forces, how far they are outside their trap bounds, one event-located sub-step
  (branching, or ``masked=True``: branch-free); ``rank_one(P, a, b, zero)``: the masked
  update of P.
* ``stickslip_init_state``, ``stickslip_advance``, ``stickslip_refresh``: the module's
  ``init_state``, ``advance`` and ``refresh``.

The event location (``granjax.integrators.events``): ``quintic`` (the Hermite quintic of a
step), ``crossing_candidates`` (which layers may cross a trap point within it),
``first_crossing`` (the earliest crossing, refined), ``slip_time`` (the earliest slip).
Also from the driver: ``initial_arrays(sys, key, run)`` (a replica's start), ``system_of(params,
run)`` (the run's ``System``), ``batch_axes(params)`` (vmap axes of a batched ``Params``).

The naive method (``granjax.integrators.naive``): ``vector_field`` (diffrax's ``f(t, y,
args)``), ``wrap`` (the re-indexing of angles), ``naive_advance`` (its ``advance``).

The semi-implicit method (``granjax.integrators.imex``): ``imex_advance`` (its ``advance``),
``shifted_solve`` (structured O(N)) and ``shifted_solve_dense`` (dense) solves of
(K + diag(d)) x = b.

The RK4 pieces: ``rk4_step`` (``granjax.integrators.rk4``: one classical step written out),
``GenericRK4`` (``granjax.integrators.rk4_solvers``: diffrax's generic explicit RK machinery on
the same tableau; importing ``granjax.internal`` imports diffrax).

Devices (``granjax.sharding``): ``parse_devices`` (``None``, ``"all"`` or a positive int from a
CLI string or a Python value).
"""

from __future__ import annotations

from .drivers import (
                      Carry,
                      advance,
                      advance_batch,
                      advance_chunk,
                      batch_axes,
                      batch_params,
                      initial_arrays,
                      over_batch,
                      run_batch,
                      split_run,
                      start,
                      start_batch,
                      start_inputs,
                      system_of,
                      traced_run,
)
from .integrators.events import crossing_candidates, first_crossing, quintic, slip_time
from .integrators.imex import advance as imex_advance
from .integrators.imex import shifted_solve, shifted_solve_dense
from .integrators.naive import advance as naive_advance
from .integrators.naive import vector_field, wrap
from .integrators.rk4 import rk4_step
from .integrators.rk4_solvers import GenericRK4
from .integrators.stickslip import acceleration, iterate, rank_one, reaction, violation
from .integrators.stickslip import advance as stickslip_advance
from .integrators.stickslip import init_state as stickslip_init_state
from .integrators.stickslip import refresh as stickslip_refresh
from .sharding import parse_devices

__all__ = [
    # drivers
    "Carry", "start", "advance_chunk", "advance", "split_run", "traced_run", "batch_params",
    "over_batch", "start_batch", "start_inputs", "advance_batch", "run_batch",
    # stick-slip, events
    "acceleration", "reaction", "violation", "iterate", "stickslip_init_state",
    "stickslip_advance", "stickslip_refresh", "rank_one", "quintic", "crossing_candidates",
    "first_crossing", "slip_time", "initial_arrays", "system_of", "batch_axes",
    # naive, imex, rk4
    "vector_field", "wrap", "naive_advance", "imex_advance", "shifted_solve",
    "shifted_solve_dense", "rk4_step", "GenericRK4",
    # sharding
    "parse_devices",
]
