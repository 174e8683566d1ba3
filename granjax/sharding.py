"""A batch of runs laid over several devices (``jax.sharding``), one host or several.

The flattened batch (angles x parameter sets x replicas, ``A * R`` runs) is cut along its only
axis into equal blocks over a 1-D ``Mesh`` of the devices (axis ``"runs"``, ``NamedSharding``),
padded to a multiple of the device count by repeating the last run (the padded runs are
computed and thrown away). Every device then runs, on its block, the very program a one-device
run uses (``lax.map`` by default, see ``RunSpec.batching``): one thread per device calls it
(``over_devices``: the devices run at the same time) and the outputs are assembled into
arrays split over the mesh. So with the default layout a replica's numbers are bit-identical
whatever the device count and the rest of the batch (``tests/test_sharding.py``). On CPU
devices every block runs the first device's executable from its own thread (``run_device``),
so a block shape compiles once however many devices; other devices (GPUs) compile once each.
One SPMD program (``shard_map``) would compile once everywhere, but XLA's SPMD pipeline
rounds a rare event path differently from the one-device program (measured: a 3e-15
difference near t = 500 in 1 of 8 replicas at N = 20, then chaotic growth; docs/big_sweeps.md),
so it is not used.

Devices:

* ``"auto"`` (the default of ``granjax.simulate``, ``granjax.sweep`` and the CLI): every device
  of ``jax.devices()`` when there is more than one and the batch has two or more runs (at most
  one device per run); otherwise no mesh.
* ``None``: no mesh (the plain single-device path of ``granjax.drivers``).
* ``"all"``: every device of ``jax.devices()`` (on several hosts: every host's devices, after
  ``jax.distributed.initialize()``).
* an int ``n``: the first ``n`` devices; a list of ``jax.Device``: those.

Several CPU devices on one machine: JAX shows one CPU device unless it is told otherwise
*before it initialises* (``jax_num_cpu_devices``, or
``XLA_FLAGS=--xla_force_host_platform_device_count=4``). granjax never sets it on import. The
CLI (``granjax simulate``, ``sweep``, ``reproduce``) asks for one CPU device per usable core at
start-up (``request_devices("auto")``; ``--devices N`` asks for N), so its batches use every
core by default. In Python, call ``granjax.use_all_cores()`` before any JAX computation (then
``devices="auto"`` uses them); ``request_devices(n)`` refuses clearly when JAX is already
initialised with fewer devices. See ``docs/big_sweeps.md`` (also for the multi-host recipe).

How many: ``request_devices`` asks for at most ``max_cpu_devices()`` emulated CPU devices, two
per usable core (``os.sched_getaffinity``): emulated devices share the cores (beyond one per
core they only take turns; before ``run_device`` each compiled its own copy of the program:
16 emulated devices on 2 cores, 85 s compiling and 3 GB, measured by a tester). Real devices (GPUs, or CPU
devices the environment already set up through XLA_FLAGS) are limited only by their count.
"""

from __future__ import annotations

import os
import re
import warnings
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from .programs import program_config

__all__ = ["AXIS", "device_list", "make_mesh", "pile_workers", "request_devices", "use_all_cores", "padded_size",
           "pad_rows", "put", "to_host", "over_devices", "run_device", "rows_on_host",
           "is_main_process", "usable_cores", "threads_share_config",
           "max_cpu_devices", "CPU_DEVICES_PER_CORE", "DEFAULT_DEVICES"]

AXIS = "runs"
_FLAG = "--xla_force_host_platform_device_count"

DEFAULT_DEVICES = "auto"
"""The ``devices`` of ``granjax.simulate``, ``granjax.sweep`` and ``run_batch`` when not given:
every visible device for a batch of two or more runs (``device_list``)."""

CPU_DEVICES_PER_CORE = 2
"""``request_devices`` asks for at most this many emulated CPU devices per usable core."""


def usable_cores() -> int:
    """The cores this process may run on (``os.sched_getaffinity``; ``os.cpu_count()``)."""
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(os.cpu_count() or 1, 1)


def max_cpu_devices() -> int:
    """The most emulated CPU devices ``request_devices`` asks for:
    ``CPU_DEVICES_PER_CORE`` per usable core."""
    return CPU_DEVICES_PER_CORE * usable_cores()


def _ask_cpu_devices(n: int) -> bool:
    """Ask JAX for ``n`` CPU devices through its public ``jax_num_cpu_devices`` option; False
    when that is too late (JAX refuses it once its backends are initialised)."""
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError:
        return False
    return True


def parse_devices(value) -> int | str | None:
    """``None``, ``"auto"``, ``"all"`` or a positive int (from a CLI string or a Python value);
    ``ValueError`` naming ``devices`` otherwise."""
    if value is None or value in ("all", "auto"):
        return value
    try:
        n = int(value)
        if isinstance(value, bool) or n != float(value) or n < 1:
            raise ValueError
    except (TypeError, ValueError):
        raise ValueError(f"devices = {value!r} must be 'auto', 'all' or an integer >= 1") from None
    return n


def use_all_cores() -> int:
    """Make one CPU device per usable core (``usable_cores``), so that a batch of two or more
    runs (``granjax.simulate``/``sweep`` with their default ``devices="auto"``) runs on every
    core. Call it before any JAX computation (JAX fixes its CPU device count when it
    initialises; granjax never does this on import). Does nothing when XLA_FLAGS already sets
    a count or the machine has one core. The numbers do not change: every run is bit-identical
    whatever the device count (``docs/big_sweeps.md``).

    Returns:
        The number of CPU devices asked for (1: nothing asked).
    Warns:
        UserWarning: JAX was already initialised (the call came too late: one device is used).
    """
    n = usable_cores()
    if n < 2 or _FLAG in os.environ.get("XLA_FLAGS", ""):
        return 1
    if not _ask_cpu_devices(n):
        warnings.warn(f"granjax.use_all_cores() came after JAX initialised: it keeps "
                      f"{len(jax.devices())} device(s). Call it before any JAX computation, or "
                      f"start Python with XLA_FLAGS={_FLAG}={n}", stacklevel=2)
        return 1
    return n


def request_devices(value) -> None:
    """Make ``value`` devices (``"all"``, an int, ``None``) available, for a CLI process: when
    JAX has not initialised yet, asks for ``n`` CPU devices (``jax_num_cpu_devices``; unless
    XLA_FLAGS already sets a count; GPUs are not affected). When JAX is already running with
    fewer devices, raises ``ValueError`` saying to set XLA_FLAGS before starting Python; a count
    above ``max_cpu_devices()`` that the visible devices cannot give is refused (``ValueError``
    naming the cores and the visible devices) before any device is emulated. ``"auto"``: one
    CPU device per usable core when JAX has not initialised yet (``use_all_cores``, without its
    warning); never an error."""
    n = parse_devices(value)
    if n == "auto":
        if usable_cores() > 1 and _FLAG not in os.environ.get("XLA_FLAGS", ""):
            _ask_cpu_devices(usable_cores())
        return
    if not isinstance(n, int) or n == 1:
        return
    if n > max_cpu_devices():  # more than emulated CPU devices may be: only real ones will do
        devs = jax.devices()
        if len(devs) >= n:
            return
        cores = usable_cores()
        raise ValueError(
            f"devices = {n}: this machine has {cores} core{'s' if cores != 1 else ''} and "
            f"{len(devs)} visible {devs[0].platform} device{'s' if len(devs) != 1 else ''}; at "
            f"most {max_cpu_devices()} emulated CPU devices ({CPU_DEVICES_PER_CORE} per core: "
            f"more only take turns on the cores), or the "
            f"{len(devs)} visible one{'s' if len(devs) != 1 else ''} (--devices all)")
    if _FLAG not in os.environ.get("XLA_FLAGS", ""):
        _ask_cpu_devices(n)
    have = len(jax.devices())
    if have < n:
        set_by = re.search(_FLAG + r"=(\d+)", os.environ.get("XLA_FLAGS", ""))
        hint = (f"XLA_FLAGS sets {set_by.group(0)}" if set_by else
                "JAX was already initialised in this process")
        raise ValueError(f"devices = {n} but only {have} device(s) are visible ({hint}); on "
                         f"CPU start Python with XLA_FLAGS={_FLAG}={n}, or use --devices all")


def device_list(value, n_runs: int | None = None) -> list | None:
    """The devices ``value`` names (see the module docstring); ``None`` for no mesh.
    ``n_runs``: the runs of the batch (``"auto"`` uses a mesh only for two or more, of at most
    ``n_runs`` devices; ``None``: unknown, as many as there are)."""
    if value is None:
        return None
    if isinstance(value, (list, tuple)) and value and not isinstance(value[0], (int, str)):
        return list(value)
    n = parse_devices(value)
    devs = jax.devices()
    if n == "auto":
        use = len(devs) if n_runs is None else min(len(devs), int(n_runs))
        return devs[:use] if use > 1 else None
    if n == "all":
        return devs
    if n > len(devs):
        raise ValueError(f"devices = {n} but only {len(devs)} device(s) are visible; on CPU set "
                         f"XLA_FLAGS={_FLAG}={n} before JAX starts (or --devices {n} on the "
                         f"command line), or use devices='all'")
    return devs[:n]


def pile_workers(devices, mesh: Mesh | None, n_runs: int) -> int:
    """Threads for a batch run one pile per call on CPU (``granjax.drivers.PileBatch``): one per
    device of the mesh; with ``devices="auto"`` and a single visible device, one per usable
    core (XLA:CPU runs calls made from several threads at the same time, on one device too);
    never more than the runs."""
    if mesh is not None:
        return min(mesh.size, n_runs)
    if isinstance(devices, str) and parse_devices(devices) == "auto":
        return max(min(usable_cores(), n_runs), 1)
    return 1


def make_mesh(devices, n_runs: int | None = None) -> Mesh | None:
    """1-D mesh (axis ``"runs"``) of ``device_list(devices, n_runs)``; ``None`` for no mesh."""
    devs = device_list(devices, n_runs)
    return None if devs is None else Mesh(np.array(devs), (AXIS,))


def padded_size(n: int, mesh: Mesh | None) -> int:
    """``n`` rounded up to a multiple of the mesh's device count."""
    d = 1 if mesh is None else mesh.size
    return -(-n // d) * d


def pad_rows(tree, n_pad: int):
    """Leaves with a leading axis of length n < n_pad get its last row repeated (as numpy, on
    the way to ``put``); 0-d leaves and full-length ones are left alone."""
    def f(x):
        if np.ndim(x) == 0 or np.shape(x)[0] == n_pad:
            return x
        x = np.asarray(x)
        return np.concatenate([x, np.repeat(x[-1:], n_pad - x.shape[0], axis=0)])
    return jax.tree_util.tree_map(f, tree)


def _spec(x):
    return P(AXIS) if np.ndim(x) else P()


def put(tree, mesh: Mesh | None):
    """Place the leaves on the mesh: leading axis split over ``"runs"``, 0-d leaves replicated.
    Works across hosts (``make_array_from_callback``: every process holds the whole value)."""
    if mesh is None:
        return tree

    def f(x):
        x = np.asarray(x)
        sh = NamedSharding(mesh, _spec(x))
        return jax.make_array_from_callback(x.shape, sh, lambda idx: x[idx])
    return jax.tree_util.tree_map(f, tree)


def to_host(x) -> np.ndarray:
    """The whole array as numpy on this process (gathered from every host when several)."""
    if jax.process_count() > 1 and isinstance(x, jax.Array) and not x.is_fully_addressable:
        from jax.experimental import multihost_utils
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def is_main_process() -> bool:
    """Process 0 writes checkpoints and prints results."""
    return jax.process_index() == 0


def run_device(devs):
    """Which device runs the block of each device ``d`` of ``devs``: on CPU devices of one
    process, the first of them for every block; otherwise ``d`` itself.

    Why: JAX compiles a program once per device it runs on (the device assignment is part of
    the executable and of the persistent cache's key on CPU), but emulated CPU devices are one
    host's cores seen through one runtime, and XLA:CPU runs a call on the calling thread, so
    threads calling the first device's executable run at the same time as well (measured: two
    threads on one CPU device and on two CPU devices take the same wall time). The blocks
    then share one compilation, and every block still runs the one-device program.

    Args:
        devs: the process's devices of a mesh.

    Returns:
        callable: device -> device.
    """
    if devs and _all_cpu(devs):
        first = devs[0]
        return lambda d: first
    return lambda d: d


def _all_cpu(devs) -> bool:
    return all(d.platform == "cpu" for d in devs)


def _move(x, device):
    """``x`` on ``device`` (no copy when it is already there)."""
    return x if device in x.devices() else jax.device_put(x, device)


def rows_on_host(mesh: Mesh | None) -> bool:
    """Whether ``over_devices(..., rows_per_call=k)`` may cut the batch into calls of ``k``
    rows: one process whose devices (the mesh's, or JAX's default one) are CPU devices, where
    the rows travel through host memory for free."""
    if jax.process_count() > 1:
        return False
    return _all_cpu([jax.devices()[0]] if mesh is None else list(mesh.devices.ravel()))


def _over_rows(fn, mesh: Mesh | None, params, xs, shared, k: int):
    """``over_devices`` in calls of ``k`` rows (``rows_on_host``): every device's block is cut
    into consecutive calls of ``fn`` on ``k`` rows (host slices; 0-d leaves of ``params``
    shared), from one thread per device, and the outputs put together again."""
    hp = jax.tree_util.tree_map(np.asarray, params)
    hx = jax.tree_util.tree_map(np.asarray, xs)
    n = jax.tree_util.tree_leaves(hx)[0].shape[0]
    D = 1 if mesh is None else mesh.size
    per = n // D

    def block(i):
        outs = []
        for a in range(i * per, (i + 1) * per, k):
            b = min(a + k, (i + 1) * per)
            outs.append(fn(jax.tree_util.tree_map(lambda x: x if x.ndim == 0 else x[a:b], hp),
                           jax.tree_util.tree_map(lambda x: x[a:b], hx), *shared))
        return jax.tree_util.tree_map(lambda *ys: np.concatenate([np.asarray(y) for y in ys]),
                                      *outs)
    if mesh is None:
        return jax.tree_util.tree_map(jnp.asarray, block(0))
    devs = list(mesh.devices.ravel())
    return _assemble(mesh, _in_threads(
        lambda i: jax.tree_util.tree_flatten(jax.device_put(block(i), devs[i])), range(D)))


def threads_share_config(pool: ThreadPoolExecutor | None = None) -> bool:
    """Whether the threads of ``pool`` (default: a new thread) see this thread's JAX
    configuration (``programs.program_config``). A configuration context (``with
    jax.enable_x64(True):``) is thread-local: a program called from another thread would be
    traced under the global configuration instead, so the callers that use threads stay on this
    one when this is False. Pass the pool that will do the work: it then answers without a
    thread of its own."""
    if pool is None:
        with ThreadPoolExecutor(max_workers=1) as one:
            return threads_share_config(one)
    return pool.submit(program_config).result() == program_config()


def _in_threads(f, items) -> list:
    """``[f(x) for x in items]``, one thread per item: XLA:CPU runs a call on the calling
    thread (it releases the GIL), so threads are what makes CPU devices run at the same time;
    on GPUs calls return at once. On this thread alone when the others would not see its JAX
    configuration (``threads_share_config``)."""
    items = list(items)
    if len(items) == 1:
        return [f(items[0])]
    with ThreadPoolExecutor(max_workers=len(items)) as pool:
        if threads_share_config(pool):
            return list(pool.map(f, items))
    return [f(x) for x in items]


def _assemble(mesh: Mesh, outs: list):
    """One pytree of arrays split over ``mesh`` (leading run axis) from this process's
    devices' outputs, each ``(leaves, treedef)`` already on its device, in mesh order."""
    sh = NamedSharding(mesh, P(AXIS))
    leaves = []
    for i, first in enumerate(outs[0][0]):
        shape = (first.shape[0] * mesh.size,) + first.shape[1:]
        leaves.append(jax.make_array_from_single_device_arrays(shape, sh, [o[0][i] for o in outs]))
    return outs[0][1].unflatten(leaves)


def over_devices(fn, mesh: Mesh | None, params, xs, *shared, rows_per_call: int | None = None):
    """``fn(params, xs, *shared)`` (a one-device program, e.g. a jitted batch function) on each
    device's block of the batch: leaves of ``params`` and ``xs`` are arrays placed by ``put``
    (split over the mesh, or replicated for 0-d ones), ``shared`` is copied to every device.
    The calls are made from one thread per device, so the devices run concurrently; the outputs
    (leading run axis) are assembled into arrays split over the mesh. Every block runs the
    same program as a one-device run, so a run's numbers do not depend on the device count; on
    CPU devices every block runs on the first device's executable (``run_device``: one
    compilation for all of them), elsewhere on its own device (one compilation per device).
    ``mesh=None``: a plain call.

    ``rows_per_call=k`` (on CPU, one process: ``rows_on_host``; ignored elsewhere): each block
    is run as consecutive calls on ``k`` rows, so one compiled program of ``k`` rows serves
    every batch size and device count (with ``k = 1``: the program of a single pile, shared by
    all the reproduction's batches of the same N and settings). Only for programs whose rows
    are independent and whose arithmetic per row does not depend on the batch (the ``lax.map``
    layout: ``RunSpec.batching``), and for long calls: each call costs host-side dispatch and
    copies of the rows through host memory (``granjax.drivers.PileBatch``, which runs the
    drivers' sweeps one pile per call, keeps each pile's carry on its device instead)."""
    if rows_per_call is not None and rows_on_host(mesh):
        return _over_rows(fn, mesh, params, xs, shared, int(rows_per_call))
    if mesh is None:
        return fn(params, xs, *shared)
    me = jax.process_index()
    devs = [d for d in mesh.devices.ravel() if d.process_index == me]
    (lp, tp), (lx, tx) = jax.tree_util.tree_flatten(params), jax.tree_util.tree_flatten(xs)
    local = lambda x: {s.device: s.data for s in x.addressable_shards}
    bp, bx = [local(x) for x in lp], [local(x) for x in lx]
    runner = run_device(devs)

    def on(d):
        r = runner(d)
        out = fn(tp.unflatten([_move(b[d], r) for b in bp]),
                 tx.unflatten([_move(b[d], r) for b in bx]), *jax.device_put(shared, r))
        return jax.tree_util.tree_flatten(out if r == d else jax.device_put(out, d))
    return _assemble(mesh, _in_threads(on, devs))
