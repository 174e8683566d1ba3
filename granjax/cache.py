"""The persistent compilation cache: compiled programs kept on disk between processes.

Every new process that runs a pile pays XLA compilation (seconds to tens of seconds); JAX's
persistent compilation cache stores each compiled executable on disk, keyed by the program, the
JAX/jaxlib version, the backend, the devices and the XLA flags, so that a second identical
process loads it instead of compiling it again.

* The CLI (``granjax ...``) and ``granjax reproduce`` turn it on by default
  (``setup_cache``), under ``$XDG_CACHE_HOME/granjax`` (default ``~/.cache/granjax``), or under
  ``$GRANJAX_CACHE_DIR`` when that is set. ``--no-cache`` or the environment variable
  ``GRANJAX_NO_CACHE=1`` turns it off.
* The Python API leaves JAX's settings alone (importing granjax flips no JAX flag): call
  ``granjax.cache.enable_compilation_cache()`` once, before the first run, to turn it on.
* With it goes the store of whole driver programs (``granjax.programs``, under
  ``<cache dir>/programs``): JAX's cache is keyed by the lowered program, so a hit still traces
  and lowers it (1-2 s per CLI call); the store keys the executables of the drivers' programs
  by what fixes them, before tracing, so a second process skips all three.
  ``GRANJAX_NO_PROGRAM_STORE=1`` turns the store off alone.

Only JAX's public configuration options are used: ``jax_compilation_cache_dir``,
``jax_persistent_cache_min_compile_time_secs`` (0: every program is kept, since a CLI run
compiles several programs of well under a second each and a second process should compile
nothing) and ``jax_persistent_cache_min_entry_size_bytes`` (-1: no size floor).

Concurrent processes (pytest-xdist workers, the processes of a sharded run, two CLI calls) may
share one directory. How JAX writes an entry (read in jax 0.10.2, ``jax/_src/lru_cache.py``;
without a size cap, ``jax_compilation_cache_max_size = -1``, its default and ours): one file per
key, ``<key>-cache``, written in place by one ``Path.write_bytes`` -- *not* through a temporary
file and an atomic rename, and without a lock (``filelock`` is taken only when a size cap is
set). The key hashes the program, the versions, the devices, the XLA flags and compile options
(these include the cache's own path, so a copied cache directory does not hit). What that means
for concurrent use:

* a process never runs a wrong program: an entry is zlib-compressed (checksummed), and a reader
  that meets a half-written, empty or truncated entry gets a decompression error, which JAX turns
  into a warning ("Error reading persistent compilation cache entry") and a fresh compile;
* two processes that compile the same program both write it. The serialized executables of two
  compilations are not byte-identical (measured: lengths differ by ~0.2 %), but each is written
  with one ``write`` call, which Linux does not interleave with another on a local file system,
  and zlib ignores bytes after the end of its stream: the file holds one whole entry;
* a writer killed in the middle leaves a truncated entry, which is then read, warned about and
  recompiled on every use: delete the directory (it only holds caches) to clean it;
* in the multi-process (``jax.distributed``) case only process 0 writes entries (JAX's rule).

So the cost of a race is at worst one more compile and a warning, never a wrong result. The cache
is trusted code: do not point it at a directory that others can write to.
"""

from __future__ import annotations

import argparse
import os
import warnings
from pathlib import Path

import jax

from . import programs

ENV_OFF = "GRANJAX_NO_CACHE"
ENV_DIR = "GRANJAX_CACHE_DIR"
PROGRAMS_SUBDIR = "programs"
"""The subdirectory of the cache that holds ``granjax.programs``' whole programs."""

_decided: list = []  # setup_cache's answer in this process, once it was given

__all__ = ["ENV_OFF", "ENV_DIR", "PROGRAMS_SUBDIR", "default_cache_dir", "cache_disabled_by_env",
           "add_cache_arguments", "enable_compilation_cache", "setup_cache"]


def default_cache_dir() -> Path:
    """Where the cache lives: ``$GRANJAX_CACHE_DIR`` when set, else
    ``$XDG_CACHE_HOME/granjax`` (``XDG_CACHE_HOME`` defaults to ``~/.cache``).

    Returns:
        The directory (not created here)."""
    explicit = os.environ.get(ENV_DIR)
    if explicit:
        return Path(explicit).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or str(Path("~") / ".cache")
    return Path(base).expanduser() / "granjax"


def cache_disabled_by_env() -> bool:
    """True when ``GRANJAX_NO_CACHE`` is set to anything but ``""``, ``0``, ``false``, ``no``
    or ``off``."""
    value = os.environ.get(ENV_OFF, "").strip().lower()
    return value not in ("", "0", "false", "no", "off")


def add_cache_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--no-cache`` to an argparse parser (dest ``no_cache``, default False); a parser
    that has it already is left as it is (``granjax.cli`` adds it to every subcommand).

    Args:
        parser: the parser (or sub-command parser) to extend."""
    try:
        parser.add_argument("--no-cache", dest="no_cache", action="store_true",
                            help="do not read or write the persistent compilation cache "
                                 "($XDG_CACHE_HOME/granjax, default ~/.cache/granjax; "
                                 f"${ENV_DIR} overrides; ${ENV_OFF}=1 does the same as this flag)")
    except argparse.ArgumentError:  # already there
        pass


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path:
    """Turn JAX's persistent compilation cache on for this process, under ``path``.

    The one call for users of the Python API (the CLI and ``granjax reproduce`` make it
    themselves). Call it before the first run: programs compiled before it are not stored. It
    sets ``jax_compilation_cache_dir``, ``jax_persistent_cache_min_compile_time_secs = 0`` and
    ``jax_persistent_cache_min_entry_size_bytes = -1`` (every program is kept); safe for
    concurrent processes sharing ``path`` (see the module's docstring). It also turns on the
    store of whole driver programs under ``path/programs`` (``granjax.programs``: a new process
    then skips tracing and lowering them too), unless ``GRANJAX_NO_PROGRAM_STORE=1``.

    Args:
        path: the cache directory (created if missing); default ``default_cache_dir()``.

    Returns:
        The directory, as an absolute path.

    Raises:
        OSError: the directory cannot be created."""
    where = (default_cache_dir() if path is None else Path(path).expanduser()).absolute()
    where.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    programs.enable(where / PROGRAMS_SUBDIR)
    return where


def setup_cache(args: argparse.Namespace | None = None) -> Path | None:
    """The applications' default: turn the cache on under ``default_cache_dir()`` unless
    ``args.no_cache`` (``--no-cache``) is true or ``GRANJAX_NO_CACHE=1`` is set. A cache
    directory JAX already has (``JAX_COMPILATION_CACHE_DIR``, an earlier
    ``enable_compilation_cache(path)``) is kept. The first answer in a process holds: a later
    call (``granjax.reproduce.run`` after the CLI's ``main``) returns it, except that
    ``--no-cache`` or ``GRANJAX_NO_CACHE=1`` always answers None.

    Off means off: a cache directory set through JAX's own ``JAX_COMPILATION_CACHE_DIR`` is not
    used either (``jax_enable_compilation_cache = False``). JAX decides whether a process uses the
    cache at its first compilation, so call this before anything compiles. A directory that
    cannot be created turns the cache off with one warning (the run goes on, compiling as
    without a cache).

    Args:
        args: parsed arguments from a parser given ``add_cache_arguments`` (or None: only
            the environment decides).

    Returns:
        The cache directory, or None when the cache stays off."""
    if getattr(args, "no_cache", False) or cache_disabled_by_env():
        if jax.config.jax_compilation_cache_dir:  # a JAX_COMPILATION_CACHE_DIR of the user's
            jax.config.update("jax_enable_compilation_cache", False)
        programs.disable()
        _decided[:] = [None]
        return None
    if _decided:  # decided earlier in this process (the CLI's main, then granjax.reproduce.run)
        return _decided[0]
    # a directory already given to JAX (JAX_COMPILATION_CACHE_DIR, or an earlier call) is kept
    where = jax.config.jax_compilation_cache_dir or default_cache_dir()
    try:
        where = enable_compilation_cache(where)
    except OSError as e:
        warnings.warn(f"the compilation cache is off: cannot create {where} "
                      f"({e.strerror or e}); set {ENV_DIR} or {ENV_OFF}=1", stacklevel=2)
        where = None
    _decided[:] = [where]
    return where
