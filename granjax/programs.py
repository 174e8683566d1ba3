"""Compiled programs kept on disk whole, so that a new process skips tracing, lowering and XLA.

JAX's persistent compilation cache (``granjax.cache``) stores XLA's executables, but a process
that hits it has still traced every program to a jaxpr and lowered it to MLIR, since the cache
key is computed from the lowered program: about 1-2 s per CLI call of granjax's drivers
(docs/benchmarks/compile.md). This store keeps the executable of each driver program under a
key computed *before* tracing, from what fixes the program:

* the function (module and name) and the static part of its arguments (everything that is not
  an array: ``eqx.filter_jit`` treats it as static), written out with ``repr``;
* the tree structure of the arguments (``str`` of the treedef: the classes and their static
  fields) and every array leaf's shape, dtype and weak type;
* the source of every granjax module, the versions of python, jax, jaxlib, equinox, diffrax and
  numpy, every ``jax.config`` value but the cache's and logging options (``program_config``),
  ``XLA_FLAGS``, the backend and the device count, and the CPU
  (model and instruction-set flags: an executable is compiled for the machine's CPU).

A hit deserializes the executable (``jax.experimental.serialize_executable``) and calls it; a
miss compiles the program as ``eqx.filter_jit`` would (the same jaxpr, nested in one outer
``jax.jit`` of the flat array arguments: bit-identical numbers, ``tests/test_programs.py``) and
writes it. The numbers are those of the plain call; only the waiting changes.

When it is used: only while it is on (``granjax.cache.enable_compilation_cache`` turns it on
under ``<cache dir>/programs``, so the CLI and ``granjax reproduce`` use it by default;
``GRANJAX_NO_CACHE=1``/``--no-cache`` turn it off with the rest of the cache, and
``GRANJAX_NO_PROGRAM_STORE=1`` turns off this store alone), and only for a plain call from
Python of one process whose array arguments all live on the default device. Under an outer
trace (``jax.grad``, ``jax.vmap``, ``jax.jit`` of a caller), with arrays on other devices, with a
static part whose ``repr`` names an object's address, or when storing fails, the call goes to
``eqx.filter_jit`` as before.

Two things a program read back needs that tracing would have done (both found by measurement,
jax 0.10.2 on CPU): an executable that JAX's own cache loaded cannot be serialized again (the
copy fails at dispatch: "Function ... not found"), so these programs are kept out of JAX's
cache (its write threshold is raised while they compile) and a JAX-cache hit is never stored;
and a custom call's kernels are set up by the lowering that emits it, so a program with
LAPACK's (the full model's Cholesky factorisation: read back without it, the process crashed)
has LAPACK set up before it loads, and a program with any other custom call is not stored.

Concurrency: an entry is written to a temporary file and renamed into place (atomic on one file
system), with a sha256 of its executable checked on reading; a damaged entry is warned about
once and replaced. Threads of one process compile a program once (a lock per key). Entries are
trusted code, like JAX's cache: do not point the cache at a directory others can write to.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import platform
import re
import sys
import tempfile
import threading
import warnings
from pathlib import Path

import equinox as eqx
import jax
import numpy as np
from jax.experimental import serialize_executable as se

ENV_OFF = "GRANJAX_NO_PROGRAM_STORE"

__all__ = ["ENV_OFF", "enable", "disable", "forget", "store_dir", "stored_jit", "stats",
           "program_config",
           "disabled_by_env", "supported"]

_state = {"dir": None}
_stats = {"hits": 0, "misses": 0, "writes": 0, "direct": 0}
_memo: dict = {}  # key -> (compiled, out treedef): one load per process
_locks: dict = {}
_guard = threading.Lock()
_FORMAT = 2  # the layout of an entry; part of the key


def disabled_by_env() -> bool:
    """True when ``GRANJAX_NO_PROGRAM_STORE`` is set to anything but ``""``, ``0``, ``false``,
    ``no`` or ``off``."""
    value = os.environ.get(ENV_OFF, "").strip().lower()
    return value not in ("", "0", "false", "no", "off")


def enable(path: str | os.PathLike) -> Path | None:
    """Turn the store on for this process under ``path`` (created if missing), unless
    ``GRANJAX_NO_PROGRAM_STORE`` says no. ``granjax.cache.enable_compilation_cache`` calls it.

    Returns:
        The directory, or None when the environment keeps the store off."""
    if disabled_by_env() or not supported():
        return disable()
    where = Path(path).expanduser().absolute()
    where.mkdir(parents=True, exist_ok=True)
    _state["dir"] = where
    return where


@functools.cache
def supported() -> bool:
    """Whether this JAX has what the store uses (``jax.config.values``, and
    ``serialize_executable.deserialize_and_load`` with ``execution_devices``: jax 0.10 has
    both); without them the store stays off and every call goes to ``eqx.filter_jit``."""
    import inspect
    try:
        has_devices = "execution_devices" in inspect.signature(se.deserialize_and_load).parameters
    except (TypeError, ValueError):  # pragma: no cover
        return False
    return has_devices and isinstance(getattr(jax.config, "values", None), dict)


def disable() -> None:
    """Turn the store off for this process (the programs already loaded stay in memory)."""
    _state["dir"] = None
    return None


def forget() -> None:
    """Drop the programs this process holds in memory: the next call of each reads its entry
    from disk again, or compiles it (for tests, and after changing the store's directory)."""
    with _guard:
        _memo.clear()


def store_dir() -> Path | None:
    """The store's directory, or None while it is off."""
    return _state["dir"]


def stats() -> dict:
    """Counts in this process: ``hits`` (executables read from disk), ``misses`` (compiled
    here), ``writes`` (entries written), ``direct`` (calls that went to ``eqx.filter_jit``
    while the store was on)."""
    return dict(_stats)


# ---------------------------------------------------------------- the key

@functools.cache
def _source_digest() -> str:
    h = hashlib.sha256()
    root = Path(__file__).parent
    for f in sorted(root.rglob("*.py")):
        h.update(str(f.relative_to(root)).encode())
        h.update(f.read_bytes())
    return h.hexdigest()


@functools.cache
def _machine() -> str:
    """The CPU (model name and flags of the first processor) and the platform."""
    cpu = ""
    try:
        text = Path("/proc/cpuinfo").read_text()
        lines = [ln for ln in text.splitlines() if ln.startswith(("model name", "flags", "Features"))]
        cpu = "\n".join(lines[:2])
    except OSError:  # pragma: no cover - not Linux
        cpu = platform.processor()
    return f"{platform.machine()}\n{platform.system()}\n{cpu}"


@functools.cache
def _versions() -> str:
    from importlib.metadata import PackageNotFoundError, version
    out = [sys.version]
    for pkg in ("jax", "jaxlib", "equinox", "diffrax", "numpy"):
        try:
            out.append(f"{pkg}={version(pkg)}")
        except PackageNotFoundError:  # pragma: no cover
            out.append(f"{pkg}=?")
    return "\n".join(out)


_env_last: list = [None, None]  # (jax.config.values, the string of its program_config) last

_NOT_IN_PROGRAMS = ("jax_persistent_cache", "jax_compilation_cache", "jax_log_compiles",
                    "jax_explain_cache_misses", "jax_logging_level", "jax_debug_log_modules")
"""Prefixes of the ``jax.config`` options that change no program: the persistent cache's own
settings (``_compile`` raises one) and the logging ones."""


def program_config() -> dict:
    """The ``jax.config`` values that can change a compiled program (every option but those of
    ``_NOT_IN_PROGRAMS``), as this thread sees them: a configuration context (``with
    jax.enable_x64(True):``) is thread-local."""
    return {k: v for k, v in jax.config.values.items() if not k.startswith(_NOT_IN_PROGRAMS)}


def _environment() -> str:
    """What may change within a process: JAX's configuration, XLA_FLAGS, the devices. Written
    out again only when the configuration changed since the last call (a call of a stored
    program costs ~0.1 ms more than the plain one, not 0.3: measured)."""
    values = jax.config.values
    last = _env_last[:]  # this call's copy: another thread may replace the shared one meanwhile
    if values != last[0]:  # filtered only when something changed: this runs every call
        config = repr(sorted((k, repr(v)) for k, v in program_config().items()))
        dev = jax.devices()[0]
        last = [values, f"{config}\n{dev.platform}\n{getattr(dev, 'device_kind', '')}\n"
                        f"{jax.device_count()}\n{jax.process_count()}"]
        _env_last[:] = last
    return f"{last[1]}\n{os.environ.get('XLA_FLAGS', '')}"


def _is_plain(arrays) -> bool:
    """Every leaf an array of this process's default device (or host memory), none traced."""
    if jax.process_count() > 1:
        return False
    dev = jax.devices()[0]
    for x in arrays:
        if isinstance(x, jax.core.Tracer):
            return False
        if isinstance(x, jax.Array):
            if x.devices() != {dev}:
                return False
        elif not isinstance(x, (np.ndarray, np.generic)):
            return False
    return True


def _key(name: str, static_repr: str, treedef_str: str, arrays) -> str:
    h = hashlib.sha256()
    avals = [(tuple(np.shape(x)), str(x.dtype), bool(getattr(getattr(x, "aval", None), "weak_type", False)))
             for x in arrays]
    for part in (str(_FORMAT), name, static_repr, treedef_str, repr(avals), _source_digest(),
                 _versions(), _machine(), _environment()):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:40]


# ---------------------------------------------------------------- entries

def _load(path: Path, n_in: int):
    """(compiled, out treedef) of an entry, or None when it is missing or damaged (warned)."""
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as e:
        warnings.warn(f"program store: cannot read {path} ({e}); compiling", stacklevel=4)
        return None
    try:
        entry = pickle.loads(blob)
        exe = entry["executable"]
        if hashlib.sha256(exe).hexdigest() != entry["sha256"] or entry["n_in"] != n_in:
            raise ValueError("checksum or signature mismatch")
        if any(c.startswith("lapack_") for c in entry["custom_calls"]):
            _set_up_lapack()
        tu = jax.tree_util
        compiled = se.deserialize_and_load(exe, tu.tree_structure((tuple(range(n_in)), {})),
                                           tu.tree_structure(list(range(entry["n_out"]))),
                                           execution_devices=jax.devices()[:1])
        return compiled, tu.tree_structure(entry["skeleton"])
    except Exception as e:  # a damaged or foreign entry: compile again and replace it
        warnings.warn(f"program store: entry {path.name} is unreadable ({type(e).__name__}: {e}); "
                      f"compiling it again", stacklevel=4)
        return None


def _storable(calls) -> bool:
    """Whether a program with these custom-call targets may be stored: none, or LAPACK's only.
    A custom call's kernel is set up by the lowering that emits it; a program read from disk is
    not lowered, so its kernels must be set up another way (``_set_up_lapack``), and only
    LAPACK's are known here (read back without it, the full model's Cholesky factorisation
    crashed the process: measured)."""
    return all(c.startswith("lapack_") for c in calls)


@functools.cache
def _set_up_lapack() -> None:
    """Load LAPACK's kernels for the ``lapack_*`` custom calls of programs read from disk: jaxlib
    does it when it lowers a LAPACK call, so lower one (public API; no compilation)."""
    jax.jit(jax.numpy.linalg.cholesky).lower(np.eye(2))


def _write(path: Path, compiled, out_tree, n_in: int, calls) -> None:
    exe, _, _ = se.serialize(compiled)
    skeleton = jax.tree_util.tree_unflatten(out_tree, list(range(out_tree.num_leaves)))
    blob = pickle.dumps({"executable": exe, "sha256": hashlib.sha256(exe).hexdigest(),
                         "n_in": n_in,
                         "n_out": out_tree.num_leaves, "skeleton": skeleton,
                         "custom_calls": list(calls)},
                        protocol=pickle.HIGHEST_PROTOCOL)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _stats["writes"] += 1


_local = threading.local()  # JAX cache hits seen by this thread
_no_jax_writes = {"depth": 0, "saved": None}


def _on_event(event: str, **_) -> None:
    if event == "/jax/compilation_cache/cache_hits":
        _local.hits = getattr(_local, "hits", 0) + 1


@functools.cache
def _listen() -> None:
    jax.monitoring.register_event_listener(_on_event)


def _compile(jitted, static, treedef, arrays):
    """Compile ``jitted`` on the flat arrays (one outer jit); returns (compiled, out treedef,
    fresh, custom calls). ``custom calls``: the targets the program calls (``_storable``).
    ``fresh`` is False when JAX's persistent cache supplied the executable: XLA:CPU
    cannot serialize again an executable it loaded (measured, jax 0.10.2: the copy fails at
    dispatch with "Function ... not found"), so such a one is not stored. To keep it from
    happening, JAX's cache is not given these programs (its write threshold is raised while
    they compile): this store keeps them."""
    _listen()
    box = {}

    def flat(*leaves):
        out = jitted(*eqx.combine(jax.tree_util.tree_unflatten(treedef, leaves), static))
        leaves_out, box["tree"] = jax.tree_util.tree_flatten(out)
        return leaves_out
    lowered = jax.jit(flat).lower(*arrays)
    calls = sorted(set(re.findall(r"stablehlo\.custom_call @([\w.]+)", lowered.as_text())))
    before = getattr(_local, "hits", 0)
    with _guard:
        if _no_jax_writes["depth"] == 0:
            _no_jax_writes["saved"] = jax.config.jax_persistent_cache_min_compile_time_secs
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 1e30)
        _no_jax_writes["depth"] += 1
    try:
        compiled = lowered.compile()
    finally:
        with _guard:
            _no_jax_writes["depth"] -= 1
            if _no_jax_writes["depth"] == 0:
                jax.config.update("jax_persistent_cache_min_compile_time_secs",
                                  _no_jax_writes["saved"])
    return compiled, box["tree"], getattr(_local, "hits", 0) == before, calls


def _program(name, jitted, static, treedef, arrays, key):
    with _guard:
        lock = _locks.setdefault(key, threading.Lock())
    with lock:
        if key in _memo:
            return _memo[key]
        where = store_dir()
        path = None if where is None else where / f"{key}.program"
        found = None if path is None else _load(path, len(arrays))
        if found is not None:
            _stats["hits"] += 1
        else:
            compiled, out_tree, fresh, calls = _compile(jitted, static, treedef, arrays)
            found = (compiled, out_tree)
            _stats["misses"] += 1
            if path is not None and fresh and _storable(calls):
                try:
                    _write(path, compiled, out_tree, len(arrays), calls)
                except Exception as e:  # a program that cannot be serialized still runs
                    warnings.warn(f"program store: cannot store {name} ({type(e).__name__}: {e})",
                                  stacklevel=4)
        _memo[key] = found
        return found


def stored_jit(fn):
    """``eqx.filter_jit(fn)``, whose programs go through the store while it is on (module
    docstring). Positional arguments only; the result is that of ``eqx.filter_jit(fn)``."""
    jitted = eqx.filter_jit(fn)
    name = f"{fn.__module__}.{fn.__qualname__}"

    @functools.wraps(fn)
    def call(*args):
        if store_dir() is None:
            return jitted(*args)
        dynamic, static = eqx.partition(args, eqx.is_array)
        arrays, treedef = jax.tree_util.tree_flatten(dynamic)
        static_repr, tree_repr = repr(jax.tree_util.tree_flatten(static)), str(treedef)
        # an address in a repr (a function, a plain object) would make a key that no later
        # process can build: such calls are not stored
        if " at 0x" in static_repr or " at 0x" in tree_repr or not _is_plain(arrays):
            _stats["direct"] += 1
            return jitted(*args)
        key = _key(name, static_repr, tree_repr, arrays)
        compiled, out_tree = _program(name, jitted, static, treedef, arrays, key)
        return jax.tree_util.tree_unflatten(out_tree, compiled(*arrays))
    call.jitted = jitted
    return call
