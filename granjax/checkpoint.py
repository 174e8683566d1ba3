"""Checkpoints of long runs (sweeps, ramps): one ``.npz`` file, written atomically.

A checkpoint holds named numpy arrays (the state of the runs, what was measured so far), the
``settings`` that fix the numbers (parameters, seeds, dt, durations, method: a JSON object) and
the ``provenance`` of the code that wrote it (package versions, git revision).

* **Atomic**: the file is written to a temporary file in the same folder, flushed to disk, then
  renamed over the old one (``os.replace``): a crash or Ctrl-C leaves either the previous
  checkpoint or the new one, never a torn file.
* **Checked on load**: a file that cannot be read (truncated, a bad CRC, missing entries) is
  refused as *corrupted*; one written with other settings, or by other versions of the packages
  that do the arithmetic (the numbers could then differ), is refused naming what differs. A
  different git revision only warns. Refusing never writes: the file is left as it was.

Used by ``granjax.drivers.run_batch`` (``sweep(..., checkpoint=DIR)``, ``granjax sweep --resume
DIR``) and ``granjax.ramp.ramp`` (``checkpoint=path, resume=True``).
"""

from __future__ import annotations

import json
import os
import warnings
import zipfile
from pathlib import Path

import numpy as np

from .provenance import provenance

__all__ = ["CheckpointError", "save", "load", "tree_arrays", "tree_from_arrays"]

# Packages whose versions fix the arithmetic: a checkpoint written under other versions is
# refused (resuming could not promise the numbers of an uninterrupted run).
ARITHMETIC_PACKAGES = ("granjax", "jax", "jaxlib", "numpy", "equinox", "diffrax")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: corrupted, or written for another run."""


def _canonical(obj) -> str:
    return json.dumps(obj, sort_keys=True, default=str)




def save(path, arrays: dict, settings: dict, **scalars) -> None:
    """Write ``arrays`` (name -> array), ``settings`` and the provenance to ``path`` atomically
    (temporary file in the same folder, fsync, ``os.replace``). ``scalars``: more named
    entries (stored as 0-d arrays)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    entries = {k: np.asarray(v) for k, v in arrays.items()}
    entries.update({k: np.asarray(v) for k, v in scalars.items()})
    try:
        with open(tmp, "wb") as f:
            np.savez(f, settings=np.asarray(_canonical(settings)),
                     provenance=np.asarray(_canonical(provenance())), **entries)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def _diff(saved: dict, expected: dict, prefix="") -> list[str]:
    out = []
    for k in sorted(set(saved) | set(expected)):
        a, b = saved.get(k, "<absent>"), expected.get(k, "<absent>")
        if isinstance(a, dict) and isinstance(b, dict):
            out += _diff(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: checkpoint {a!r}, this run {b!r}")
    return out


def load(path, settings: dict, required: tuple[str, ...] = ()) -> dict:
    """Read a checkpoint written by ``save`` and check it belongs to this run.

    Returns every entry as a numpy array (``settings`` and ``provenance`` as dicts). Raises
    ``CheckpointError`` when the file is corrupted or lacks one of ``required``, when its
    settings differ from ``settings`` (the message names each difference) or when it was
    written by other versions of ``ARITHMETIC_PACKAGES``; warns when only the git revision
    differs. Nothing is written."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}  # reads every member: CRC-checked
        saved = json.loads(str(data.pop("settings")))
        prov = json.loads(str(data.pop("provenance"))) if "provenance" in data else None
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, json.JSONDecodeError) as e:
        raise CheckpointError(f"checkpoint {path} is corrupted or not a granjax checkpoint "
                              f"({type(e).__name__}: {e}); remove it (nothing was overwritten)") from e
    missing = [k for k in required if k not in data]
    if missing:
        raise CheckpointError(f"checkpoint {path} is corrupted or incomplete (missing "
                              f"{', '.join(missing)}); remove it (nothing was overwritten)")
    diffs = _diff(saved, json.loads(_canonical(settings)))
    if diffs:
        raise CheckpointError(f"checkpoint {path} was written with other settings "
                              f"({'; '.join(diffs)}); remove it or run without --resume "
                              f"(nothing was overwritten)")
    if prov is not None:
        now = json.loads(_canonical(provenance()))
        vs = {k: prov["versions"].get(k) for k in ARITHMETIC_PACKAGES}
        vn = {k: now["versions"].get(k) for k in ARITHMETIC_PACKAGES}
        diffs = _diff(vs, vn)
        if diffs:
            raise CheckpointError(f"checkpoint {path} was written by other package versions "
                                  f"({'; '.join(diffs)}): a resumed run could not give the "
                                  f"numbers of an uninterrupted one; remove it or reinstall "
                                  f"those versions (nothing was overwritten)")
        g0, g1 = prov.get("git", {}), now.get("git", {})
        if (g0.get("commit"), g0.get("dirty")) != (g1.get("commit"), g1.get("dirty")):
            warnings.warn(f"checkpoint {path} was written at git revision {g0.get('commit')} "
                          f"(dirty: {g0.get('dirty')}); resuming at {g1.get('commit')} "
                          f"(dirty: {g1.get('dirty')})", stacklevel=2)
    data["settings"], data["provenance"] = saved, prov
    return data


def tree_arrays(tree, prefix: str = "leaf") -> dict:
    """The leaves of a pytree as numpy arrays named ``{prefix}{i}``."""
    import jax

    return {f"{prefix}{i}": np.asarray(x) for i, x in enumerate(jax.tree_util.tree_leaves(tree))}


def tree_from_arrays(data: dict, template, prefix: str = "leaf", path=None):
    """The pytree of ``template``'s structure whose leaves are ``data[f"{prefix}{i}"]`` (cast to
    the template's dtypes); ``CheckpointError`` when a leaf is missing or its shape differs."""
    import jax

    leaves, treedef = jax.tree_util.tree_flatten(template)
    new = []
    for i, x in enumerate(leaves):
        name = f"{prefix}{i}"
        if name not in data or np.shape(data[name]) != np.shape(x):
            got = np.shape(data[name]) if name in data else "absent"
            raise CheckpointError(f"checkpoint {path} does not match this run (state {name}: "
                                  f"shape {got}, expected {np.shape(x)}); remove it "
                                  f"(nothing was overwritten)")
        new.append(np.asarray(data[name], dtype=x.dtype if hasattr(x, "dtype") else np.asarray(x).dtype))
    return jax.tree_util.tree_unflatten(treedef, new)
