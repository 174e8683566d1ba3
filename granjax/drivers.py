"""Drivers: one configuration, a batch (angles x parameters x replicas; ``lax.map`` or ``vmap``,
see ``RunSpec.batching``), long runs in
chunks so that memory stays flat.

Layers of the API:

* ``run_pile(params, key, run)``: a pure, traceable function of the parameters (jit, vmap,
  grad): returns the per-replica marks and energies. Lengths are static Python ints.
* ``simulate(params, run)`` / ``sweep(params, phis_deg, run)``: the user's edge (degrees in,
  numpy out), one compilation per shape, a progress bar for long runs, blow-ups raised as
  ``SimulationError`` with a hint, never returned as NaN.
* ``devices=`` (``"all"``, a count): the batch split over several devices
  (``granjax.sharding``); ``checkpoint=DIR``: resumable long runs (``granjax.checkpoint``).
  See ``docs/big_sweeps.md``.

Angles: ``Params`` holds radians; ``sweep`` takes degrees. Times in (d/g)^1/2.
"""

from __future__ import annotations

import math
import sys as _sys
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import checkpoint as _ckpt
from . import draws, model, resources, sharding
from .integrators import AbstractIntegrator, events
from .observables import summarize
from .params import Params, RunSpec, check_real, check_type, validate_finite
from .programs import stored_jit
from .progress import Compiling, Progress
from .results import Result, SweepResult
from .system import PileState, System

__all__ = ["SimulationError", "Result", "SweepResult", "initial_state", "start_inputs", "steps_static",
           "run_pile", "simulate", "sweep", "enable_x64", "check_inputs", "check_window"]


class SimulationError(RuntimeError):
    """A run became non-finite, too fast for its step, or stalled."""


def enable_x64() -> None:
    """Turn on float64 in JAX (``jax.config.update("jax_enable_x64", True)``).

    granjax never flips this flag by itself on import; the CLI calls this explicitly.
    float64 is the reference precision; float32 runs work but are not the reference."""
    jax.config.update("jax_enable_x64", True)


def default_dtype():
    return jnp.result_type(float)


# ------------------------------------------------------------------------ initial conditions

def initial_arrays(sys: System, key, run: RunSpec):
    """The initial (theta, omega, held) of ``run.start`` for one replica.

    ``random``: theta_n ~ U(-phi_s, phi_s), theta'_n ~ -omega0 U(0, 1) (downhill), nothing held.
    ``rest``: every layer in its trap (theta_n = -phi_s, theta'_n = 0), held (no-trap model:
    nothing can be held, so it starts at theta = -phi_s with zero velocity, free).

    Args:
        sys: the pile's constants; run: the run's settings.
        key: a JAX PRNG key ((2,) uint32), or the key's draws made on the host, (2, N) floats
            of the default dtype (``granjax.draws.start_draws``: U(-1, 1) and U(0, 1), the very
            numbers ``jax.random`` draws from the key; then no hash is compiled here).
    Returns:
        (theta, omega, held): (N,) rad, (N,) rad per time unit, (N,) bool.
    """
    N, dtype = sys.N, default_dtype()
    if run.start == "random":
        if jnp.issubdtype(jnp.result_type(key), jnp.floating):  # draws made on the host
            u_theta, u_omega = key[0], key[1]
        else:
            k1, k2 = jax.random.split(key)
            u_theta = jax.random.uniform(k1, (N,), dtype, -1.0, 1.0)
            u_omega = jax.random.uniform(k2, (N,), dtype)
        theta = u_theta * sys.phi_s
        omega = -run.omega0 * u_omega
        return theta, omega, jnp.zeros(N, bool)
    return -sys.phi_s * jnp.ones(N, dtype), jnp.zeros(N, dtype), jnp.full(N, sys.trap)


def start_inputs(run: RunSpec, keys, N: int):
    """What the start programs take for these (B, 2) uint32 keys (numpy): for a random start the
    draws made on the host ((B, 2, N), ``granjax.draws.start_draws``: the numbers
    ``jax.random`` would draw from each key, without compiling its hash), else (or when JAX's
    PRNG is not the threefry the host reproduces) the keys themselves."""
    if run.start == "random" and draws.matches_jax():
        return jnp.asarray(draws.start_draws(keys, N, default_dtype()))
    return jnp.asarray(keys, jnp.uint32)


def integrator_of(run: RunSpec, loop_kind: str | None = None) -> AbstractIntegrator:
    """``run.integrator`` in its program for the run's batch layout (``for_layout``: e.g. the
    masked stick-slip iteration under vmap), with its event loops of ``loop_kind`` when one is
    given (``"checkpointed"`` for reverse-mode autodiff)."""
    integ = run.integrator.for_layout(run.batch_layout)
    return integ if loop_kind is None else integ.with_loop(loop_kind)


def replica_start_input(run: RunSpec, replica: int, N: int):
    """What a one-pile start program takes for replica ``replica`` of ``run`` (its key
    fold_in(PRNGKey(seed), replica), as ``start_inputs`` turns it: the draws of a random start)."""
    return start_inputs(run, draws.replica_keys(run.seed, 1, first=replica), N)[0]


def initial_state(sys: System, key, run: RunSpec, loop_kind: str | None = None) -> PileState:
    """The integrator's state at t = 0 from ``initial_arrays``."""
    theta, omega, held = initial_arrays(sys, key, run)
    # a random start holds nothing and rests on no kink: held=None, no settle loop compiled
    return integrator_of(run, loop_kind).init(sys, theta, omega,
                                              None if run.start == "random" else held)


# ------------------------------------------------------------------------ chunked advance

class Carry(eqx.Module):
    """What the driver carries per run between chunks.

    Fields:
        st: the integrator's state (``PileState``, or the full model's).
        e_prev: energy after the last chunk (units m g d).
        max_rise: largest energy rise from one chunk to the next (<= 0 up to round-off).
        bad: non-finite, or |theta'| dt > phi_s (the step no longer resolves a cell).
    """

    st: PileState
    e_prev: jax.Array
    max_rise: jax.Array
    bad: jax.Array


def advance_chunk(sys: System, c: Carry, n, run: RunSpec, loop_kind: str | None = None) -> Carry:
    """One chunk of ``n`` grid steps by the run's integrator, then its end-of-chunk work and
    the checks (energy rise, non-finite or too fast)."""
    integ = integrator_of(run, loop_kind)
    st = integ.end_chunk(sys, integ.advance(sys, c.st, n, run.dt))
    e = integ.energy(sys, st)
    finite = jnp.all(jnp.isfinite(st.theta)) & jnp.all(jnp.isfinite(st.omega)) & jnp.isfinite(e)
    too_fast = jnp.max(jnp.abs(st.omega)) * run.dt > sys.phi_s
    return Carry(st=st, e_prev=e, max_rise=jnp.maximum(c.max_rise, e - c.e_prev),
                 bad=c.bad | ~finite | too_fast)


def advance(sys: System, c: Carry, n_steps, run: RunSpec, loop_kind: str | None = None) -> Carry:
    """Advance by n_steps grid steps in chunks of ``run.chunk`` with a check after each.
    n_steps may be traced (one compilation for every length) or a Python int (scan: reverse-
    mode differentiable with loop_kind='checkpointed').

    A traced n_steps runs one loop over its n_steps // chunk full chunks and then the remainder
    chunk (possibly of 0 steps: its end-of-chunk work and checks still run, as they always
    have), so the integrator is traced and compiled once, not once for the full chunks and
    again for the remainder; the chunks, and so the numbers, are unchanged.
    """
    if not isinstance(n_steps, int):
        n_steps = jnp.asarray(n_steps)
        full = n_steps // run.chunk

        def body(i, cc):
            n = jnp.where(i < full, run.chunk, n_steps - full * run.chunk)
            return advance_chunk(sys, cc, n, run, loop_kind)
        return lax.fori_loop(0, full + 1, body, c)
    full, rem = divmod(n_steps, run.chunk)
    if full:  # a static length: scan (reverse-mode differentiable); no empty loop traced
        c = lax.fori_loop(0, full, lambda i, cc: advance_chunk(sys, cc, run.chunk, run, loop_kind), c)
    return advance_chunk(sys, c, rem, run, loop_kind) if rem else c


def start(sys: System, key, run: RunSpec, loop_kind: str | None = None) -> Carry:
    """The carry of one run at t = 0."""
    integ = integrator_of(run, loop_kind)
    st = initial_state(sys, key, run, loop_kind)
    e = integ.energy(sys, st)
    return Carry(st=st, e_prev=e, max_rise=jnp.asarray(-jnp.inf, e.dtype), bad=jnp.array(False))


def marks_of_carry(sys: System, c: Carry):
    """The displacements x_n (N,) of the run's state (``granjax.model.displacement``)."""
    return sys.displacement(c.st.theta, c.st.k)


def system_of(params: Params, run: RunSpec) -> System:
    """The derived constants the run's integrator works with (built inside ``jit``)."""
    return run.integrator.make_system(params, run)


def batch_lengths(run: RunSpec) -> list[int]:
    """Steps in each batch of the averaging window (they differ by at most one)."""
    n = run.n_steps(run.t_average)
    B = min(run.batches, n) if n > 0 else 1
    return [n // B + (1 if b < n % B else 0) for b in range(B)]


def run_pile(params: Params, key, run: RunSpec, loop_kind: str | None = None) -> dict:
    """Traceable run of one replica: transient, then the averaging window in batches.

    A pure function of ``params`` (jit, vmap, ``jax.grad``); lengths are static Python ints.

    Args:
        params: one parameter set (radians); its float leaves may be traced.
        key: JAX PRNG key of the random start.
        run: how to run (durations, dt, start, method).
        loop_kind: the event loops' kind (``None``: the integrator's own, ``"lax"``;
            ``"checkpointed"`` for reverse-mode autodiff).

    Returns:
        dict of arrays: ``marks`` (B + 1, N) displacements (grain diameters) at the batch
        boundaries, ``k0``/``k1`` (N,) hop counts at the window's ends, ``energy_start``,
        ``energy_end``, ``dissipated`` (m g d), ``max_energy_rise``, ``bad``, ``stalled``, the
        counters, and the end state ``theta``, ``omega``, ``held``.
    """
    check_args(params, run)
    sys = system_of(params, run)
    c = start(sys, key, run, loop_kind)
    e0 = c.e_prev
    c = advance(sys, c, run.n_steps(run.t_transient), run, loop_kind)
    marks, k0 = [marks_of_carry(sys, c)], c.st.k
    for nb in batch_lengths(run):
        c = advance(sys, c, nb, run, loop_kind)
        marks.append(marks_of_carry(sys, c))
    return outputs(run, c, e0, jnp.stack(marks), k0)


def outputs(run: RunSpec, c: Carry, e0, marks, k0) -> dict:
    """The raw per-run arrays of a finished run: the displacement marks (B + 1, N), the hop
    counts at the window's ends, the energies, the flags and counters, the end state, and the
    integrator's own extra entries (``AbstractIntegrator.outputs``)."""
    st = c.st
    return dict(marks=marks, k0=k0, k1=st.k, energy_start=e0, energy_end=c.e_prev,
                dissipated=st.dissipated, max_energy_rise=c.max_rise, bad=c.bad,
                stalled=st.stalled, n_iter=st.n_iter, steps=st.step, t=st.t,
                theta=st.theta, omega=st.omega, held=st.held) | run.integrator.outputs(st)


# ------------------------------------------------------------------------ the user's edge


def batch_params(params: Params, A: int, R: int) -> Params:
    """Leaves that vary over the A parameter sets become (A * R,) arrays (each set repeated
    for its R replicas); the others stay scalars, shared by the whole batch (so K, K^-1 are
    built once and the products are matrix-matrix, not a batch of matrix-vector)."""
    def f(x):
        x = jnp.asarray(x, default_dtype())
        return jnp.repeat(jnp.broadcast_to(x, (A,)), R) if x.ndim else x
    return jax.tree_util.tree_map(f, params)


def batch_axes(params: Params):
    return jax.tree_util.tree_map(lambda x: 0 if jnp.ndim(x) else None, params)


def traced_params(params: Params) -> Params:
    """``params`` with every float leaf a JAX array: under ``eqx.filter_jit`` a Python float
    would be static (one compilation per angle)."""
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, default_dtype()), params)


def split_run(run: RunSpec):
    """(what fixes the compiled code, what is a traced value): changing the seed, a duration,
    dt, omega0 or an integrator's tolerances (v_catch, theta_catch) does not recompile. The
    layout is the resolved one (``RunSpec.batch_layout``): ``batching="auto"`` and the layout it
    stands for share their programs.

    Returns:
        (static, dyn): a hashable tuple, and (dt, omega0, integrator) with every float leaf a
        JAX array (the integrator's static fields stay static under ``eqx.filter_jit``).
    """
    static = (run.start, run.model, run.chunk, run.batch_layout)
    as_array = lambda x: jnp.asarray(x, default_dtype())
    integ = jax.tree_util.tree_map(as_array, run.integrator)
    return static, (as_array(run.dt), as_array(run.omega0), integ)


def steps_static(static):
    """``split_run``'s static part for the programs that advance piles (advance, ramp windows,
    the full model's steps): the start kind plays no part in them, so it is set to one value
    and a run from rest and one from a random start share these programs (the start programs
    keep the run's own)."""
    return ("random",) + tuple(static[1:])


def traced_run(static, dyn) -> RunSpec:
    """The ``RunSpec`` of ``split_run``'s parts, inside a traced function."""
    start, model_, chunk, batching = static
    dt, omega0, integ = dyn
    return RunSpec(dt=dt, omega0=omega0, start=start, method=integ, model=model_, chunk=chunk,
                   batching=batching)


def over_batch(fn, params: Params, xs, layout: str):
    """fn(p, x) for every run of the batch: the leaves of ``params`` with a leading axis and
    of ``xs`` are the batch; scalar leaves are shared. ``layout`` "vmap" or "map" (see
    ``RunSpec.batching``)."""
    if layout == "vmap":
        return jax.vmap(fn, in_axes=(batch_axes(params), 0))(params, xs)
    batched, shared = eqx.partition(params, lambda x: jnp.ndim(x) > 0)
    return lax.map(lambda a: fn(eqx.combine(a[0], shared), a[1]), (batched, xs))


@stored_jit
def start_batch(params: Params, keys, static, dyn):
    run = traced_run(static, dyn)

    def one(p, key):
        return start(system_of(p, run), key, run)
    return jax.vmap(one, in_axes=(batch_axes(params), 0))(params, keys)


@stored_jit
def advance_batch(params: Params, carry: Carry, n_steps, static, dyn, n_pieces=1):
    """Every run of the batch advanced by ``n_pieces`` pieces of ``n_steps`` grid steps each
    (``advance``): the numbers of as many calls, each piece ending with its remainder chunk.
    ``n_pieces`` traced (an int32 array): one program for any count; a Python int: unrolled."""
    run = traced_run(static, dyn)

    def one(p, c):
        sys = system_of(p, run)
        piece = lambda _, cc: advance(sys, cc, n_steps, run)
        if isinstance(n_pieces, int):
            for i in range(n_pieces):
                c = piece(i, c)
            return c
        return lax.fori_loop(0, n_pieces, piece, c)
    return over_batch(one, params, carry, run.batch_layout)


@stored_jit
def marks_batch(params: Params, carry: Carry):
    return jax.vmap(lambda p, c: model.displacement(c.st.theta, c.st.k, p.phi_s),
                    in_axes=(batch_axes(params), 0))(params, carry)


def check_args(params, run) -> None:
    """``TypeError`` (one line naming the argument) unless ``params`` is a ``Params`` and
    ``run`` a ``RunSpec``."""
    check_type("params", params, Params,
               "a granjax.Params (e.g. granjax.Params.from_degrees(N=20, phi=24.0))")
    check_type("run", run, RunSpec, "a granjax.RunSpec (e.g. granjax.RunSpec(t_average=100.0))")


def check_window(run: RunSpec) -> None:
    """Refuse an averaging window that holds no step, and say when ``run.batches`` is more than
    the window's steps (the batches are then one step each: ``batch_lengths``).

    Raises:
        ValueError: ``t_average`` rounds to zero steps (t_average = 0 included: a run with no
            window would report the statistics of a pile at rest, not "no data").
    Warns:
        UserWarning: ``batches`` larger than the steps of the window, naming both numbers.
    """
    n = run.n_steps(run.t_average)
    if n == 0:
        raise ValueError(f"t_average = {run.t_average:g} holds no averaging window (no step of "
                         f"dt = {run.dt:g}): there would be no data to average; give t_average "
                         f">= dt = {run.dt:g}")
    if run.batches > n:
        warnings.warn(f"batches = {run.batches} is more than the {n} steps of the averaging "
                      f"window (t_average = {run.t_average:g}, dt = {run.dt:g}): using {n} "
                      f"batches of one step each", stacklevel=4)


def check_inputs(params: Params, run: RunSpec, *, n_runs: int | None = None,
                 devices=sharding.DEFAULT_DEVICES):
    """What ``simulate`` and ``sweep`` check before compiling anything: the types
    (``TypeError``), float32 (a warning), that the batch fits in memory
    (``granjax.resources.check_fits``; ``n_runs``: the runs of the batch, default every
    parameter set times ``run.replicas``; ``devices`` as ``run_batch``'s), then dt against
    every parameter set's stability limit.

    Raises:
        TypeError: ``params`` or ``run`` of the wrong type. ValueError: dt above the
        stability limit; ``resources.ResourceError`` (a ``ValueError``): the batch does not
        fit (one line saying what would).
    """
    check_args(params, run)
    if jnp.result_type(float) != jnp.float64:
        warnings.warn("granjax is running in float32 (JAX's default). float64 is the reference "
                      "precision: call granjax.enable_x64() before creating arrays.", stacklevel=3)
    leaves = [np.asarray(getattr(params, n), dtype=float) for n in ("phi", "phi_s", "rho", "J")]
    if n_runs is None:
        n_runs = max(int(np.size(x)) for x in leaves) * run.replicas
    # memory first: the stability estimate itself builds N x N matrices (model.lambda_max)
    resources.check_fits(params, run, n_runs, devices)
    for phi, phi_s, rho, J in zip(*[np.atleast_1d(x).ravel() for x in np.broadcast_arrays(*leaves)]):
        run.check_stable(Params(N=params.N, phi=phi, phi_s=phi_s, rho=rho, J=J))


PIECE_CHUNKS = 10
"""Chunks per piece of ``run_batch``: between calls of one or more pieces (``CALL_S``) the host
checks for blow-ups, draws the progress and writes the checkpoint (after every piece).
Fixed: every piece ends with the integrator's end-of-chunk work (``advance`` runs a remainder
chunk, empty or not, and stick-slip refreshes P and settles there), so the pieces are part of
what fixes the numbers (pieces that doubled when fast changed a run at 16 deg:
notebooks/exploration.ipynb); how many go into one call does not."""

CALL_S = 0.25
"""``run_batch`` gives a call of the advance program more pieces (twice as many, up to
``MAX_PIECES_PER_CALL``) while one took less than this (seconds), and half as many after one
took more than four times this: the host's work between calls (blow-up checks, progress) and
XLA's fixed cost per call (0.5-0.8 ms per pile at N = 50 on CPU) are then paid once per several
pieces. The pieces themselves, and so the numbers, are unchanged; with a checkpoint every call
is one piece (the file is written after each)."""

MAX_PIECES_PER_CALL = 64
"""The most pieces ``run_batch`` gives one call (``CALL_S``)."""

CHECKPOINT_FILE = "batch.npz"
"""Name of a batch's checkpoint inside the folder given as ``checkpoint=`` (``--resume DIR``)."""


def batch_settings(params: Params, run: RunSpec, A: int, R: int, n_tr: int, lengths) -> dict:
    """What fixes a batch's numbers (a checkpoint must carry the same): every parameter set,
    the replicas and seed, dt, the durations in steps, the method, layout and precision."""
    return dict(kind="granjax.run_batch", params=[param_echo(params, a) for a in range(A)],
                replicas=R, run=run_echo(run) | dict(chunk=run.chunk),
                integrator=run.integrator.settings(), transient_steps=n_tr,
                batch_steps=list(lengths), dtype=str(np.dtype(default_dtype())))


def host_rows(tree, n: int):
    """The first ``n`` runs of every leaf, as numpy on this process."""
    return jax.tree_util.tree_map(lambda x: sharding.to_host(x)[:n], tree)


def runs_as_piles(run: RunSpec, mesh) -> bool:
    """Whether ``run_batch`` runs its batch as independent piles (``PileBatch``): the
    ``lax.map`` layout, on CPU devices of one process (``sharding.rows_on_host``)."""
    return run.batch_layout == "map" and sharding.rows_on_host(mesh)


def _with_rows(tree, n: int):
    """``tree``'s leaves as ``jax.ShapeDtypeStruct`` with their leading axis made (n,)."""
    return jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct((n,) + x.shape[1:], x.dtype),
                                  tree)


class BlockBatch:
    """A batch laid out as one array per leaf, split over the mesh's devices: every device runs
    the one-device program of its block (``sharding.over_devices``; padded to a multiple of the
    device count, the padding dropped from what the host reads). ``run_batch`` drives it, or a
    ``PileBatch`` (the same methods), through ``start``, ``advance``, ``marks``, ``host``,
    ``rows_like``, ``restore`` and ``close``."""

    def __init__(self, flat: Params, keys, n: int, mesh, static, dyn):
        self.n, self.mesh, self.static, self.dyn = n, mesh, static, dyn
        self.n_pad = sharding.padded_size(n, mesh)
        self.flat = sharding.put(sharding.pad_rows(flat, self.n_pad), mesh)
        self.keys = sharding.put(sharding.pad_rows(keys, self.n_pad), mesh)
        self.carry = None

    def start(self) -> None:
        self.carry = sharding.over_devices(lambda p, k, d: start_batch(p, k, self.static, d),
                                           self.mesh, self.flat, self.keys, self.dyn)

    def advance(self, m: int, k: int = 1) -> None:
        """Every run by ``k`` pieces of ``m`` grid steps (``advance_batch``)."""
        moving, kk = steps_static(self.static), jnp.asarray(k, jnp.int32)
        self.carry = sharding.over_devices(
            lambda p, c, nn, d: advance_batch(p, c, nn, moving, d, kk), self.mesh, self.flat,
            self.carry, jnp.asarray(m), self.dyn)
        jax.block_until_ready(self.carry.e_prev)

    def marks(self) -> np.ndarray:
        return sharding.to_host(sharding.over_devices(marks_batch, self.mesh, self.flat,
                                                      self.carry))[:self.n]

    def host(self, part=lambda c: c):
        """``part(carry)`` of every run, numpy with a leading (n,) axis."""
        return host_rows(part(self.carry), self.n)

    def rows_like(self):
        """The carry's leaves as ``jax.ShapeDtypeStruct`` with a leading (n,) axis."""
        return _with_rows(self.carry, self.n)

    def restore(self, tree) -> None:
        """Continue from ``tree`` (numpy leaves with a leading (n,) axis, e.g. a checkpoint)."""
        self.carry = sharding.put(sharding.pad_rows(tree, self.n_pad), self.mesh)

    def close(self) -> None:
        pass


class PileBatch:
    """A batch laid out as one carry per pile, each advanced by the program of a single pile,
    called from ``workers`` threads (each takes the next pile when it is free).

    For the ``lax.map`` layout on CPU (``runs_as_piles``), whose piles are independent and
    whose arithmetic per pile does not depend on the batch: the numbers are those of the batched
    program, bit for bit, and the programs are those of ``simulate`` of one pile, whatever the
    batch size and the number of cores: a sweep after a simulate of the same N and settings
    compiles nothing, nor does a sweep of another size. XLA:CPU runs a call on the calling
    thread and releases the GIL, so the threads use the host's cores (``sharding.pile_workers``:
    one per device, or per core on a single CPU device); the first call of each program is
    made alone (it compiles once before the others wait on it). Inside a thread-local JAX
    configuration context (e.g. ``with jax.enable_x64(True):``) the piles run on the calling
    thread only (``sharding.threads_share_config``)."""

    def __init__(self, flat: Params, keys, n: int, workers: int, static, dyn):
        self.n, self.static, self.dyn = n, static, dyn
        host = jax.tree_util.tree_map(np.asarray, flat)
        # every leaf of a pile's parameters a scalar, as in simulate's batch of one
        self.params = [jax.tree_util.tree_map(
            lambda x, f: f if x.ndim == 0 else jnp.asarray(x[i]), host, flat) for i in range(n)]
        keys = np.asarray(keys)
        self.keys = [jnp.asarray(keys[i:i + 1]) for i in range(n)]
        self.carries = None
        self._warm = set()
        use = min(workers, n)
        self._pool = ThreadPoolExecutor(max_workers=use) if use > 1 else None
        if self._pool is not None and not sharding.threads_share_config(self._pool):
            # other threads would trace under the global configuration, not this thread's
            self._pool.shutdown()
            self._pool = None

    def _each(self, what: str, f) -> list:
        """[f(i) for every pile], all ready; the first call of ``what`` made alone. A worker
        waits for its call to finish before it takes the next pile (the threads are what runs
        the piles at the same time); on one thread the calls are queued without waiting."""
        first = []
        if what not in self._warm:
            first = [jax.block_until_ready(f(0))]
            self._warm.add(what)
        todo = range(len(first), self.n)
        if self._pool is None:
            return jax.block_until_ready(first + [f(i) for i in todo])
        return first + list(self._pool.map(lambda i: jax.block_until_ready(f(i)), todo))

    def start(self) -> None:
        self.carries = self._each("start", lambda i: start_batch(self.params[i], self.keys[i],
                                                                 self.static, self.dyn))

    def advance(self, m: int, k: int = 1) -> None:
        """Every pile by ``k`` pieces of ``m`` grid steps (``advance_batch``)."""
        moving, mm, kk = steps_static(self.static), jnp.asarray(m), jnp.asarray(k, jnp.int32)
        self.carries = self._each("advance", lambda i: advance_batch(
            self.params[i], self.carries[i], mm, moving, self.dyn, kk))

    def marks(self) -> np.ndarray:
        return np.concatenate(self._each(
            "marks", lambda i: np.asarray(marks_batch(self.params[i], self.carries[i]))))

    def host(self, part=lambda c: c):
        """``part(carry)`` of every pile, numpy with a leading (n,) axis."""
        return jax.tree_util.tree_map(lambda *xs: np.concatenate([np.asarray(x) for x in xs]),
                                      *[part(c) for c in self.carries])

    def rows_like(self):
        """The carry's leaves as ``jax.ShapeDtypeStruct`` with a leading (n,) axis."""
        return _with_rows(self.carries[0], self.n)

    def restore(self, tree) -> None:
        """Continue from ``tree`` (numpy leaves with a leading (n,) axis, e.g. a checkpoint)."""
        self.carries = [jax.tree_util.tree_map(lambda x: jnp.asarray(x[i:i + 1]), tree)
                        for i in range(self.n)]

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)  # after Ctrl-C: no new pile starts


def run_batch(params: Params, run: RunSpec, *, progress: bool | None = None, label="simulate",
              devices=sharding.DEFAULT_DEVICES, checkpoint=None):
    """Run every parameter set of a batched ``Params`` (leaves of shape (A,)) with
    ``run.replicas`` replicas each, as one compiled computation (laid out as
    ``run.batching`` says). Returns the raw per-run arrays
    with a leading (A, R) shape, the wall time (integration only) and the compile time.

    ``devices``: ``"auto"`` (default: every visible device when there are several and the
    batch has two or more runs, else one), ``None`` (one device), ``"all"``, a count or a list
    of devices: the A * R runs are split over a 1-D mesh of them (``granjax.sharding``; padded
    to a multiple of the device count, the padded runs thrown away); every device runs the
    one-device program on its block, laid out as ``run.batching`` says. A run's numbers are
    bit-identical whatever the device count and the rest of the batch (``lax.map``; ``vmap``
    as measured in ``docs/big_sweeps.md``). On CPU, several devices need
    ``granjax.use_all_cores()`` before JAX starts (the CLI does it). On CPU in one process the
    ``lax.map`` layout runs its piles one per call instead (``PileBatch``: the program of one
    pile, from one thread per device), to the same numbers.

    ``checkpoint``: a folder. The state of every run is written to ``DIR/batch.npz`` after every
    piece of 10 chunks (atomically, ``granjax.checkpoint``) with the settings, package versions
    and git revision; when that file exists the run continues from it, to the numbers of an
    uninterrupted run (on any device count). A file written for other settings, or corrupted,
    raises ``CheckpointError`` before anything runs and is left untouched.

    The window is checked first (``check_window``; the dt and memory checks of
    ``check_inputs`` are the callers'). While the batch compiles, ``progress`` (default: stderr
    a terminal) shows a "compiling..." notice on stderr (``granjax.progress.Compiling``)."""
    check_args(params, run)
    check_window(run)
    A = int(np.size(np.asarray(params.phi)))
    R = run.replicas
    n = A * R
    mesh = sharding.make_mesh(devices, n)
    flat = batch_params(params, A, R)
    # replica r's key is fold_in(seed, r), the same for every parameter set
    keys = start_inputs(run, np.tile(draws.replica_keys(run.seed, R), (A, 1)), params.N)
    n_tr = run.n_steps(run.t_transient)
    lengths = batch_lengths(run)
    total = n_tr + sum(lengths)
    tty = _sys.stderr.isatty()
    show = progress if progress is not None else (tty and total * A * R > 2e5)
    notice = progress if progress is not None else tty  # the compile notice: any size
    static, dyn = split_run(run)
    ck = None if checkpoint is None else Path(checkpoint) / CHECKPOINT_FILE
    settings = batch_settings(params, run, A, R, n_tr, lengths)
    saved = (_ckpt.load(ck, settings, required=("done", "e0", "n_marks"))
             if ck is not None and ck.exists() else None)
    if runs_as_piles(run, mesh):
        batch = PileBatch(flat, keys, n, sharding.pile_workers(devices, mesh, n), static, dyn)
    else:
        batch = BlockBatch(flat, keys, n, mesh, static, dyn)
    try:
        return _run(batch, params, run, A, R, n_tr, lengths, total, show, notice, label, ck,
                    settings, saved)
    finally:
        batch.close()


def _run(batch, params, run, A, R, n_tr, lengths, total, show, notice, label, ck, settings,
         saved):
    """``run_batch``'s loop over the pieces, for either layout (``BlockBatch``, ``PileBatch``)."""
    from types import SimpleNamespace
    # Compile once (n_steps is a traced argument): time it on a zero-length advance.
    t0 = time.perf_counter()
    with Compiling(label, notice):
        batch.start()
        batch.advance(0)
        batch.marks()
    compile_s = time.perf_counter() - t0
    marks, k0, done = [], None, 0
    if saved is None:
        e0 = batch.host(lambda c: c.e_prev)
    else:
        template = batch.rows_like()
        batch.restore(_ckpt.tree_from_arrays(saved, template, path=ck))
        e0, done = saved["e0"], int(saved["done"])
        marks = [saved["marks"][:, i] for i in range(int(saved["n_marks"]))]
        k0 = saved.get("k0")

    def save():
        arrays = _ckpt.tree_arrays(batch.host())
        arrays["e0"] = e0
        if marks:
            arrays["marks"] = np.stack(marks, axis=1)
        if k0 is not None:
            arrays["k0"] = k0
        if sharding.is_main_process():
            _ckpt.save(ck, arrays, settings, done=done, n_marks=len(marks))

    def head():
        h = batch.host(lambda c: (c.bad, c.st.stalled, c.st.t))
        return SimpleNamespace(bad=h[0], st=SimpleNamespace(stalled=h[1], t=h[2]))

    bar = Progress(total, label, show)
    if done:
        bar.update(done)
    t0 = time.perf_counter()
    piece = max(run.chunk * PIECE_CHUNKS, 1)
    k = 1  # pieces per call: doubled while a call is short (``CALL_S``), one with a checkpoint
    try:
        end = 0
        for s, seg in enumerate([n_tr] + lengths):  # the transient, then the batches
            end += seg
            while done < end:  # pieces counted from the segment's start (as on a resume)
                m = min(piece, end - done)
                kk = 1 if ck is not None or m < piece else min(k, (end - done) // piece)
                t_call = time.perf_counter()
                batch.advance(m, kk)
                took = time.perf_counter() - t_call
                if took < CALL_S:
                    k = min(2 * k, MAX_PIECES_PER_CALL)
                elif took > 4 * CALL_S:  # the piles got slower: back towards CALL_S a call
                    k = max(k // 2, 1)
                done += m * kk
                bar.update(m * kk)
                raise_if_bad(head(), A, R, params, run, partial=True)
                if ck is not None:
                    save()
            if len(marks) == s:  # the marks are a function of the state at the boundary
                marks.append(batch.marks())
                if s == 0:
                    k0 = batch.host(lambda c: c.st.k)
    finally:
        bar.close()
    wall_s = time.perf_counter() - t0
    carry = batch.host()
    raw = outputs(run, carry, e0, np.stack(marks, axis=1), k0)
    raw = {k: np.asarray(v).reshape((A, R) + np.shape(v)[1:]) for k, v in raw.items()}
    raise_if_bad(carry, A, R, params, run, partial=False)
    return raw, wall_s, compile_s


def raise_if_bad(carry: Carry, A, R, params, run: RunSpec, partial: bool):
    bad = np.asarray(carry.bad).reshape(A, R)
    stalled = np.asarray(carry.st.stalled).reshape(A, R)
    if bad.any() or stalled.any():
        a, r = np.argwhere(bad | (stalled > 0))[0]
        phi = np.degrees(np.atleast_1d(np.asarray(params.phi, dtype=float)))
        phi_a = phi[a] if phi.size > 1 else phi[0]
        t = float(np.asarray(carry.st.t).reshape(A, R)[a, r])
        if bad[a, r]:
            raise SimulationError(
                f"the run at phi = {phi_a:g} deg (replica {r}) blew up near t = {t:g}: a state became "
                f"non-finite or |theta'| dt exceeded phi_s (dt = {run.dt:g}). Use a smaller --dt.")
        raise SimulationError(
            f"the run at phi = {phi_a:g} deg (replica {r}) stalled near t = {t:g}: more than "
            f"{events.MAX_ITER_PER_STEP} events per step. Use a smaller --dt, or a larger --v-catch / --theta-catch.")


def param_echo(params: Params, a: int | None = None) -> dict:
    g = lambda x: float(np.atleast_1d(np.asarray(x, dtype=float))[0 if a is None else a]) \
        if np.ndim(x) else float(x)
    return dict(N=params.N, phi=math.degrees(g(params.phi)), phi_s=math.degrees(g(params.phi_s)),
                rho=g(params.rho), J=g(params.J))


def run_echo(run: RunSpec) -> dict:
    """The run's settings as they were used (durations rounded to whole steps; the method by
    name, with the tolerances its integrator used), for the JSON and checkpoints."""
    integ = run.integrator
    return dict(dt=run.dt, t_transient=run.n_steps(run.t_transient) * run.dt,
                t_average=run.n_steps(run.t_average) * run.dt, start=run.start, seed=run.seed,
                replicas=run.replicas, method=integ.name, model=run.model,
                v_catch=float(getattr(integ, "v_catch", run.v_catch)),
                theta_catch=float(getattr(integ, "theta_catch", run.theta_catch)),
                omega0=run.omega0, batches=len(batch_lengths(run)), batching=run.batch_layout)


def result_run_echo(run: RunSpec) -> dict:
    """``run_echo`` plus the precision the run used (``dtype``: ``"float64"`` or
    ``"float32"``): what a ``Result`` records as its ``run``."""
    return run_echo(run) | dict(dtype=str(np.dtype(default_dtype())))


def stats_of(raw_a: dict, run: RunSpec) -> dict:
    durations = np.array(batch_lengths(run), float) * run.dt
    return summarize(raw_a["marks"], durations)


def simulate(params: Params, run: RunSpec | None = None, *, progress: bool | None = None,
             devices=sharding.DEFAULT_DEVICES, checkpoint=None) -> Result:
    """Simulate one parameter set (``run.replicas`` replicas, one compilation).

    Args:
        params: one parameter set, angles in radians (``Params.from_degrees`` at the edge).
        run: how to run (``RunSpec``; default ``RunSpec()``). Times in (d/g)^1/2.
        progress: draw a progress bar on stderr (``tqdm``; default: on a terminal, for long
            runs), and a "compiling..." notice while JAX compiles (default: on a terminal).
            ``False``: nothing on stderr.
        devices: ``"auto"`` (default: all visible devices for two or more replicas),
            ``None`` (one device), ``"all"`` or a count: the replicas split over them
            (``run_batch``; same numbers on any count). On CPU JAX shows one device unless
            ``granjax.use_all_cores()`` ran before JAX started.
        checkpoint: a folder: resumable (``run_batch``).

    Returns:
        ``Result``: a mapping of the statistics: ``v_mean`` (N,) mean velocity per layer,
        bottom first, (g d)^1/2; ``Q``, ``E``, ``H_b``, ``Gamma_b``, ``H_s``, ``Gamma_s`` with
        ``*_err`` standard errors; ``to_json()`` is the CLI's object (with ``dtype``, the
        precision), ``to_dataframe()`` one row.

    Raises:
        TypeError: ``params`` not a ``Params`` or ``run`` not a ``RunSpec`` (one line naming
        the argument). ValueError: bad input (one line naming the parameter), e.g.
        ``t_average`` = 0 (no averaging window: ``check_window``). ``SimulationError``: a run
        blew up or stalled (never returned as NaN).
    Warns:
        UserWarning: ``run.batches`` more than the steps of the averaging window (then one
        step per batch), naming both numbers.
    """
    run = RunSpec() if run is None else run
    check_args(params, run)
    if np.ndim(params.phi) != 0:
        raise ValueError("simulate takes one parameter set; use sweep for several angles")
    check_inputs(params, run, devices=devices)
    raw, wall, comp = run_batch(params, run, progress=progress, devices=devices,
                                checkpoint=checkpoint)
    raw0 = {k: v[0] for k, v in raw.items()}
    return Result(params=param_echo(params), run=result_run_echo(run), stats=stats_of(raw0, run),
                  raw=raw0, wall_s=wall, compile_s=comp)


def sweep(params: Params, phis_deg, run: RunSpec | None = None, *, progress: bool | None = None,
          devices=sharding.DEFAULT_DEVICES, checkpoint=None):
    """Simulate ``params`` at each angle of ``phis_deg`` as one compiled batch.

    Args:
        params: the other parameters (radians; its ``phi`` is replaced by each angle).
        phis_deg: the incline angles, degrees (any shape; flattened).
        run: how to run (``RunSpec``); ``run.replicas`` replicas per angle.
        progress, devices, checkpoint: as ``simulate`` (the angles x replicas split over the
            devices).

    Returns:
        ``SweepResult``: a named tuple ``(results, wall_s, compile_s)`` with one ``Result`` per
        angle, in the order given; ``to_dataframe()`` has one row per angle.

    Raises:
        TypeError, ValueError, SimulationError: as ``simulate`` (``phis_deg`` must be numbers).
    """
    run = RunSpec() if run is None else run
    check_args(params, run)
    check_real("phis_deg", phis_deg, "real numbers (the incline angles, degrees)")
    phis = np.asarray(phis_deg, dtype=float).ravel()
    if phis.size == 0:
        raise ValueError("phi-range is empty: no angle to simulate")
    validate_finite("phi", phis, -90.0, 90.0, lo_open=True, hi_open=True, unit=" deg")
    batched = Params(N=params.N, phi=np.radians(phis), phi_s=params.phi_s, rho=params.rho, J=params.J)
    check_inputs(batched, run, devices=devices)
    raw, wall, comp = run_batch(batched, run, progress=progress, label="sweep", devices=devices,
                                checkpoint=checkpoint)
    results = []
    for a in range(phis.size):
        raw_a = {k: v[a] for k, v in raw.items()}
        results.append(Result(params=param_echo(batched, a), run=result_run_echo(run),
                              stats=stats_of(raw_a, run), raw=raw_a, wall_s=wall, compile_s=comp))
    return SweepResult(results, wall, comp)
