"""Will a run fit? The memory a batch of runs needs, estimated before anything is compiled,
against the memory this machine has free; a refusal says, in one line, what would fit.

``check_fits(params, run, n_runs, devices)`` is called by ``granjax.drivers`` (through
``check_inputs``) and by the CLI before any compilation; ``estimate`` gives the same numbers
without refusing. The estimate, in bytes (8 per number in float64, 4 in float32)::

    need = COMPILE_BYTES x devices
         + runs x (STATE_COPIES x state + marks + PER_RUN_BYTES)
         + systems x system
         + TEMP_FACTORS[integrator] x N^2 numbers x runs_in_flight

* ``state``: one run's integrator state (theta, omega, k, held, acc, react, ... and the
  N x N constrained inverse P that every method of Eq. (7) carries), read from
  ``jax.eval_shape`` of the integrator's ``make_system`` and ``init`` (no array is made;
  cached per integrator class, N and dtype). ``STATE_COPIES``: the batch's state lives in the
  loop's input and output (2 for stick-slip; 3 for the others, whose vmapped start holds one
  more N x N temporary per run). ``marks``: the (B + 1) x N displacements kept on the host.
  ``PER_RUN_BYTES``: the PRNG key and other bookkeeping of a run.
* ``system``: K and K^-1 (N x N each; K^-1 is the O(N) ``ChainInverse`` from N = 500 on).
  K depends on N and J only: one copy when J is shared, else one per run in flight.
* the temporaries of the step, in N x N matrices per run in flight: 2 for stick-slip with
  ``lax.map`` (its rank-one updates and refresh of P), 4.5 with ``jax.vmap``, 1 for the
  integrators that do not update P (naive, imex, full). One stick-slip run at large N thus
  needs about 5 N x N matrices (N = 40000: 60 GiB).
* ``runs_in_flight``: runs computed at once: one per device with ``lax.map``, the whole
  (padded) batch with ``jax.vmap`` (``RunSpec.batching``).
* ``devices``: one compilation per device (``granjax.sharding``; CPU devices share one since
  ``sharding.run_device``, so on CPU this errs on the safe side).

The factors were measured (``docs/cli.md``, "How the memory estimate was calibrated"): the peak
resident memory (``VmHWM`` of ``/proc/self/status``) of a fresh process running 3 steps at
N = 3 ... 4000 with 1 ... 20000 replicas, minus its peak after a warm-up run at N = 3, on the
2-core CPU box (float64), checked against XLA's buffer assignment (``memory_analysis()`` of the
compiled start and advance programs). The estimate is within ~25 % of those measurements; a
run is refused only where the estimate exceeds the memory available.

Memory available: ``MemAvailable`` of ``/proc/meminfo`` (fallback ``os.sysconf``), capped by a
cgroup limit and by ``GRANJAX_MAX_MEMORY`` (e.g. ``8GiB``: the most granjax may plan to use);
on a GPU (or any non-CPU device) the device's free memory (``Device.memory_stats()``) for
what lives on the device, and the host's for the host side (not calibrated on a GPU).
"""

from __future__ import annotations

import dataclasses
import math
import os
import re

import jax
import jax.numpy as jnp
import numpy as np

from . import sharding

__all__ = ["ResourceError", "Estimate", "estimate", "check_fits", "available_memory",
           "device_memory", "parse_size", "format_size", "COMPILE_BYTES", "STATE_COPIES",
           "STATE_COPIES_OTHER", "TEMP_FACTORS", "TEMP_FACTOR_OTHER", "PER_RUN_BYTES"]

COMPILE_BYTES = 128 * 2**20
"""Memory of one device's compiled programs above the process's start (measured: 126 MiB
for one run at N = 300, where the arrays are small)."""

STATE_COPIES = {"stickslip": 2.0}
"""Copies of a run's state while a batch runs, by integrator name: the loop's carry in and
out (measured for stick-slip: 2.1 copies of P per run from 256 to 512 replicas at N = 300).
The others use ``STATE_COPIES_OTHER``."""

STATE_COPIES_OTHER = 3.0
"""... for the integrators whose start (vmapped over the whole batch) holds one more N x N
temporary per run (naive: XLA allocates 3 N x N temporaries per run for its start; measured
13 N x N for 4 replicas at N = 1000, K included)."""

TEMP_FACTORS = {"stickslip": (2.0, 4.5)}
"""The step's temporaries per run in flight, in N x N matrices, by integrator name, for the
``lax.map`` and the ``jax.vmap`` layouts. Stick-slip with ``lax.map`` (its rank-one updates
and refresh of P): 2.0, so that one run needs 5 N x N with its 2 copies of P and K (measured:
4.1 N x N at N = 4000, 3.6 at N = 3000, 5.3 at N = 2000; XLA's buffer assignment allocates
5 to 6 N x N, not all of them touched). With ``jax.vmap``: 4.5, scaled by XLA's buffer
assignment (6.5 temporaries per run vmapped against 3 for one run in the loop; not measured).
The others use ``TEMP_FACTOR_OTHER``."""

TEMP_FACTOR_OTHER = 1.0
"""... for the integrators whose step does not update an N x N matrix (naive, imex, full:
XLA's temporaries of the naive step are 0.06 N x N)."""

PER_RUN_BYTES = 32 * 2**10
"""Python- and host-side bookkeeping per run: its PRNG key (a Python list of keys stacked by
``jnp.stack``, whose compilation grows with the batch), the small arrays, the outputs
(measured 31 KiB per run from 10 to 20000 replicas at N = 3)."""

ENV = "GRANJAX_MAX_MEMORY"
"""Environment variable: the most memory granjax may plan to use (``8GiB``, ``500MB``, bytes)."""


class ResourceError(ValueError):
    """A run that cannot fit in this machine's memory (a ``ValueError``: bad input, exit code 2
    on the command line). The message is one line starting with the parameter to change."""


# ------------------------------------------------------------------------ sizes

_UNITS = {"": 1, "b": 1, "k": 10**3, "kb": 10**3, "kib": 2**10, "m": 10**6, "mb": 10**6,
          "mib": 2**20, "g": 10**9, "gb": 10**9, "gib": 2**30, "t": 10**12, "tb": 10**12,
          "tib": 2**40}


def parse_size(text: str) -> int:
    """Bytes of a size such as ``"8GiB"``, ``"500MB"``, ``"2g"`` or ``"123456"``."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([a-zA-Z]*)\s*", str(text))
    if not m or m.group(2).lower() not in _UNITS:
        raise ValueError(f"{ENV} = {text!r} must be a size such as 8GiB, 500MB or a number of "
                         f"bytes")
    return int(float(m.group(1)) * _UNITS[m.group(2).lower()])


def format_size(n: float) -> str:
    """``n`` bytes as ``"75 GiB"``, ``"1.5 GiB"``, ``"120 MiB"`` or ``"3 KiB"``."""
    for unit, scale in (("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale:
            x = n / scale
            return f"{x:.0f} {unit}" if x >= 10 else f"{x:.2g} {unit}"
    return f"{int(n)} B"


def _round_down(x: float, digits: int = 2) -> int:
    """``x`` rounded down to ``digits`` significant digits (52345 -> 52000)."""
    if x < 10 ** digits:
        return int(x)
    scale = 10 ** (int(math.log10(x)) + 1 - digits)
    return int(x // scale * scale)


# ------------------------------------------------------------------------ memory available

def _meminfo_available() -> int | None:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def _sysconf_available() -> int | None:
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def _read_int(path: str) -> int | None:
    try:
        with open(path) as f:
            text = f.read().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None


def _cgroup_available() -> int | None:
    """What the process's cgroup still allows (v2 ``memory.max - memory.current``, or v1's
    limit and usage); ``None`` without a limit."""
    for limit, usage in (("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
                         ("/sys/fs/cgroup/memory/memory.limit_in_bytes",
                          "/sys/fs/cgroup/memory/memory.usage_in_bytes")):
        lim = _read_int(limit)
        if lim is not None and lim < 2**60:
            return max(lim - (_read_int(usage) or 0), 0)
    return None


def available_memory() -> tuple[int, str]:
    """(bytes, where the number comes from) of the memory this process may still use:
    ``MemAvailable`` (fallback ``os.sysconf``), capped by a cgroup limit and by
    ``GRANJAX_MAX_MEMORY``. Raises ``ValueError`` for a malformed ``GRANJAX_MAX_MEMORY``."""
    found = []
    mem = _meminfo_available()
    if mem is not None:
        found.append((mem, "MemAvailable"))
    else:
        mem = _sysconf_available()
        if mem is not None:
            found.append((mem, "free physical memory"))
    cg = _cgroup_available()
    if cg is not None:
        found.append((cg, "the cgroup's limit"))
    if os.environ.get(ENV):
        found.append((parse_size(os.environ[ENV]), ENV))
    if not found:  # pragma: no cover - no way to tell: assume it fits
        return 2**62, "unknown"
    return min(found)


def device_memory(device) -> tuple[int, str] | None:
    """(free bytes, description) of a non-CPU device from ``memory_stats()``; ``None`` when
    the device does not report it (CPU devices share the host's memory)."""
    if device.platform == "cpu":
        return None
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 - backends that do not implement it
        return None
    if not stats or "bytes_limit" not in stats:
        return None
    return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0)), f"free on {device}"


# ------------------------------------------------------------------------ the estimate

@dataclasses.dataclass(frozen=True)
class Sizes:
    """One run's arrays as (coefficient in bytes, power of N) terms, so that they can be
    evaluated at another N (the refusal's "at most N ~ ..."); ``matrix``: the name of the
    largest N x N array of the state (``"P"``), or of the system (``"K"``)."""

    state: tuple[tuple[float, int], ...]
    system: tuple[tuple[float, int], ...]
    matrix_name: str
    matrix_in_state: bool
    integrator: str

    @staticmethod
    def at(terms, N: int) -> float:
        return float(sum(c * N ** k for c, k in terms))


_CACHE: dict = {}


def _terms(leaves, N: int):
    out = []
    for x in leaves:
        shape = tuple(int(d) for d in getattr(x, "shape", ()))
        k = sum(1 for d in shape if d == N) if N > 1 else 0
        rest = math.prod(d for d in shape if not (N > 1 and d == N))
        out.append((float(rest * np.dtype(x.dtype).itemsize), k))
    return out


def _leaf_name(path) -> str:
    last = path[-1] if path else None
    return str(getattr(last, "name", getattr(last, "key", "state"))) if last is not None else "state"


def sizes(params, run) -> Sizes:
    """The array sizes of one run of ``run.integrator`` at ``params.N`` (``jax.eval_shape``: no
    array is made; cached per integrator class, N and dtype)."""
    integ = run.integrator
    dtype = jnp.result_type(float)
    N = int(params.N)
    key = (type(integ), N, np.dtype(dtype).name)
    if key in _CACHE:
        return _CACHE[key]
    p1 = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct((), dtype), params)

    def one(p):
        sys = integ.make_system(p, run)
        st = integ.init(sys, jnp.zeros(N, dtype), jnp.zeros(N, dtype), jnp.zeros(N, bool))
        return sys, st

    sys_s, st_s = jax.eval_shape(one, p1)
    st_leaves = jax.tree_util.tree_flatten_with_path(st_s)[0]
    sys_leaves = jax.tree_util.tree_flatten_with_path(sys_s)[0]
    square = lambda leaves: [(_leaf_name(pth), x) for pth, x in leaves
                             if len(x.shape) == 2 and x.shape == (N, N)]
    in_state = square(st_leaves)
    name = in_state[0][0] if in_state else (square(sys_leaves) or [("K", None)])[0][0]
    out = Sizes(state=tuple(_terms([x for _, x in st_leaves], N)),
                system=tuple(_terms([x for _, x in sys_leaves], N)),
                matrix_name=name, matrix_in_state=bool(in_state),
                integrator=str(getattr(integ, "name", type(integ).__name__)))
    _CACHE[key] = out
    return out


@dataclasses.dataclass(frozen=True)
class Estimate:
    """The memory a batch needs and what is available, in bytes.

    Fields: ``N``, ``n_runs``, ``devices`` (count), ``platform``, ``layout`` (``"map"`` or
    ``"vmap"``), ``run_bytes`` (what one more run adds: its state's copies, marks and
    bookkeeping), ``matrix_bytes`` (its N x N matrix), ``matrix_name``, ``need_bytes`` and
    ``available_bytes`` of the pool that is shortest (``pool``: ``"memory"`` or
    ``"memory of <device>"``), ``available_from``.
    """

    N: int
    n_runs: int
    devices: int
    platform: str
    layout: str
    run_bytes: float
    matrix_bytes: float
    matrix_name: str
    need_bytes: float
    available_bytes: float
    available_from: str
    pool: str

    @property
    def fits(self) -> bool:
        return self.need_bytes <= self.available_bytes


def _copies(sz: Sizes) -> float:
    return STATE_COPIES.get(sz.integrator, STATE_COPIES_OTHER)


def _needs(sz: Sizes, N: int, n_runs: int, n_dev: int, layout: str, shared_J: bool,
           itemsize: int, marks_rows: int, on_host: bool):
    """(bytes on each device, bytes on the host) of ``n_runs`` runs at ``N``."""
    state = Sizes.at(sz.state, N)
    system = Sizes.at(sz.system, N)
    matrix = float(N * N * itemsize)
    per_dev = -(-n_runs // n_dev)
    in_flight = 1 if layout == "map" else per_dev
    systems = 1 if shared_J else in_flight
    temp = TEMP_FACTORS.get(sz.integrator, (TEMP_FACTOR_OTHER,) * 2)[layout == "vmap"] * matrix
    copies = _copies(sz)
    device = per_dev * (copies - 1) * state + systems * system + temp * in_flight
    host = n_runs * (state + marks_rows * N * itemsize + PER_RUN_BYTES) + COMPILE_BYTES
    if on_host:  # CPU devices share the host's memory: one pool
        return 0.0, host + n_dev * (device + COMPILE_BYTES) - COMPILE_BYTES
    return device, host


def _context(params, run, n_runs: int, devices):
    devs = sharding.device_list(devices) or jax.devices()[:1]
    n_dev = len(devs)
    on_host = devs[0].platform == "cpu"
    sz = sizes(params, run)
    itemsize = np.dtype(jnp.result_type(float)).itemsize
    J = np.asarray(params.J, dtype=float)
    shared_J = J.ndim == 0 or np.unique(J).size <= 1
    marks_rows = int(run.batches) + 1
    host_free = available_memory()
    dev_free = None if on_host else device_memory(devs[0])
    return dict(sz=sz, n_dev=n_dev, layout=run.batch_layout, shared_J=shared_J,
                itemsize=itemsize, marks_rows=marks_rows, on_host=on_host), devs, host_free, dev_free


def _pick(need_dev, need_host, host_free, dev_free, device):
    """The shortest pool: (need, available, from, pool name)."""
    pools = [(need_host, host_free[0], host_free[1], "memory")]
    if dev_free is not None:
        pools.append((need_dev, dev_free[0], dev_free[1], f"memory of {device}"))
    return max(pools, key=lambda p: p[0] / max(p[1], 1))


def estimate(params, run, n_runs: int, devices=None) -> Estimate:
    """The memory ``n_runs`` runs of ``params`` under ``run`` need on ``devices`` (as
    ``granjax.drivers.run_batch`` takes them) and the memory available (module docstring).
    Raises ``ValueError`` only for devices that are not there (``sharding.device_list``)."""
    ctx, devs, host_free, dev_free = _context(params, run, n_runs, devices)
    N = int(params.N)
    need_dev, need_host = _needs(N=N, n_runs=int(n_runs), **ctx)
    need, avail, src, pool = _pick(need_dev, need_host, host_free, dev_free, devs[0])
    sz, itemsize = ctx["sz"], ctx["itemsize"]
    run_bytes = (_copies(sz) * Sizes.at(sz.state, N) + ctx["marks_rows"] * N * itemsize
                 + PER_RUN_BYTES)
    return Estimate(N=N, n_runs=int(n_runs), devices=ctx["n_dev"], platform=devs[0].platform,
                    layout=ctx["layout"], run_bytes=run_bytes,
                    matrix_bytes=float(N * N * itemsize), matrix_name=sz.matrix_name,
                    need_bytes=need, available_bytes=avail, available_from=src, pool=pool)


def _fits(ctx, host_free, dev_free, device, N: int, n_runs: int, **over) -> bool:
    need_dev, need_host = _needs(N=N, n_runs=n_runs, **(ctx | over))
    need, avail, _, _ = _pick(need_dev, need_host, host_free, dev_free, device)
    return need <= avail


def _largest(ok, lo: int, hi: int) -> int:
    """The largest x in [lo, hi] with ok(x) (ok monotone decreasing); lo - 1 when none."""
    if not ok(lo):
        return lo - 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        lo, hi = (mid, hi) if ok(mid) else (lo, mid - 1)
    return lo


def check_fits(params, run, n_runs: int, devices=None) -> Estimate:
    """Refuse, before anything is compiled, a batch that cannot fit in memory.

    Args:
        params: ``granjax.Params`` (scalar leaves or batched ones, e.g. phi of shape (A,)).
        run: the ``RunSpec`` (its integrator, layout, batches and precision matter).
        n_runs: the batch's number of runs (angles x parameter sets x replicas).
        devices: as ``granjax.drivers.run_batch`` (``None``, ``"all"``, a count, devices).
    Returns:
        The ``Estimate`` when the batch fits.
    Raises:
        ResourceError: one line starting with what to change (``N = ...`` when one run alone
        does not fit, ``replicas = ...`` when the batch does not), saying what would fit.
        ValueError: more devices than are visible.
    """
    est = estimate(params, run, n_runs, devices)
    if est.fits:
        return est
    ctx, devs, host_free, dev_free = _context(params, run, n_runs, devices)
    ok = lambda N, n, **o: _fits(ctx, host_free, dev_free, devs[0], N, n, **o)
    N, n, R = est.N, est.n_runs, int(run.replicas)
    sets = max(n // max(R, 1), 1)
    avail = (f"{format_size(est.available_bytes)} are available"
             + (f" ({est.available_from})" if est.available_from != "MemAvailable" else "")
             + ("" if est.pool == "memory" else f" in the {est.pool}"))
    if ok(N, 1):  # one run fits: the batch is too large
        most = _largest(lambda m: ok(N, m), 1, n)
        per = f"~{format_size(est.run_bytes)} each"
        what = f"{n} runs" if sets == 1 else f"{n} runs ({sets} parameter sets x {R} replicas)"
        fit = f"at most ~{_round_down(most)} runs fit"
        if sets > 1:
            fit += (f" ({most // sets} replicas per set, or fewer sets)" if most >= sets else
                    f" (fewer than one replica per set: at most {most} sets of 1 replica)")
        hint = ""
        if est.layout == "vmap" and ok(N, 1, layout="map"):
            most_map = _largest(lambda m: ok(N, m, layout="map"), 1, n)
            hint = ("; --batching map (one run at a time) fits them all" if most_map >= n else
                    f"; ~{_round_down(most_map)} with --batching map (one run at a time)")
        raise ResourceError(f"replicas = {R}: the batch of {what} at N = {N} needs "
                            f"~{format_size(est.need_bytes)} ({per}), {avail}: {fit}{hint}")
    most_N = _largest(lambda m: ok(m, n), 1, N)
    one = f"for its {n} run" + ("s" if n > 1 else "")
    mat = f"the {N} x {N} matrix {est.matrix_name}"
    mat += "" if n == 1 else f" of each run: {format_size(est.matrix_bytes)}"
    if most_N >= 1:
        fit = f"at most N ~ {_round_down(most_N)} fits" + ("" if n == 1 else f" with {n} runs")
        if n > 1:
            fit += f" (N ~ {_round_down(_largest(lambda m: ok(m, 1), 1, N))} for one run)"
    else:
        fit = "not even N = 1 fits"
    raise ResourceError(f"N = {N} needs ~{format_size(est.need_bytes)} {one} ({mat}), "
                        f"{avail}: {fit}")
