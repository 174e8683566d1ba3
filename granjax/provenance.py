"""Where a result comes from: package versions, the git revision, and JSON-safe values.

One definition each, used by the CLI's JSON, checkpoints, ``granjax reproduce``'s meta.json
and the benchmarks. Standard library and numpy only at import (no JAX).
"""

from __future__ import annotations

import functools
import math
import platform
import subprocess
import tomllib
from importlib import metadata
from pathlib import Path

import numpy as np

__all__ = ["versions", "git_revision", "porcelain_paths", "provenance", "jsonable", "granjax_version"]

PACKAGES = ("granjax", "jax", "jaxlib", "numpy", "equinox", "diffrax", "matplotlib", "scipy")
"""Packages whose versions are recorded."""


def granjax_version() -> str:
    """The installed distribution's version (``importlib.metadata``); for a source tree that
    was never installed, its ``pyproject.toml``'s; else ``"unknown"``."""
    try:
        return metadata.version("granjax")
    except metadata.PackageNotFoundError:
        pass
    try:
        data = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
        if data.get("project", {}).get("name") == "granjax":
            return str(data["project"]["version"])
    except (OSError, ValueError, KeyError):
        pass
    return "unknown"


def versions() -> dict:
    """Python, platform and the versions of ``PACKAGES`` (None where one is not installed).

    Returns:
        dict: ``{"python": ..., "platform": ..., "granjax": ..., "jax": ..., ...}``.
    """
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    if out["granjax"] is None:
        out["granjax"] = granjax_version() + " (source tree)"
    return out


def porcelain_paths(status: str) -> list[str]:
    """The paths of ``git status --porcelain`` output: each line is two status letters, a space
    and the path (the leading space of " M path" is part of the status: never strip the text).

    Args:
        status: the command's stdout.
    Returns:
        list of str: the paths, in git's order.
    """
    return [line[3:] for line in status.splitlines() if line.strip()]


def git_revision() -> dict:
    """The git commit of the running code and whether tracked files were modified.

    Returns:
        dict: ``commit`` (hex string or None outside a checkout), ``dirty`` (bool or None),
        ``modified`` (paths of modified tracked files).
    """
    root = Path(__file__).resolve().parents[1]
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=10).stdout.strip()
        status = subprocess.run(["git", "-C", str(root), "status", "--porcelain",
                                 "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10).stdout
        modified = porcelain_paths(status)
        return dict(commit=rev or None, dirty=bool(modified), modified=modified)
    except (OSError, subprocess.SubprocessError):
        return dict(commit=None, dirty=None, modified=[])


@functools.lru_cache(maxsize=1)
def provenance() -> dict:
    """``dict(versions=versions(), git=git_revision())``, computed once per process: what
    makes a results file or a checkpoint traceable."""
    return dict(versions=versions(), git=git_revision())


def jsonable(x):
    """A JSON-safe copy of ``x``: dict keys as strings, tuples and arrays as lists, numpy and
    JAX scalars as Python numbers, non-finite floats as None (never NaN in a JSON file)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, np.generic):
        return jsonable(x.item())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if hasattr(x, "__array__") and not isinstance(x, (str, bytes)):  # numpy or JAX arrays
        return jsonable(np.asarray(x).tolist())
    return x
