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

__all__ = ["CheckpointError", "save", "load", "read", "check_file", "corrupted", "tree_arrays", "tree_from_arrays"]

# Packages whose versions fix the arithmetic: a checkpoint written under other versions is
# refused (resuming could not promise the numbers of an uninterrupted run).
ARITHMETIC_PACKAGES = ("granjax", "jax", "jaxlib", "numpy", "equinox", "diffrax")


class CheckpointError(ValueError):
    """A checkpoint that cannot be used: corrupted, or written for another run."""


def _canonical(obj) -> str:
    return json.dumps(obj, sort_keys=True, default=str)


ZIP_MAGIC = b"PK\x03\x04"
"""How an ``.npz`` file (a zip archive) starts."""


def corrupted(path, why: str) -> str:
    """The one-line refusal of an unreadable checkpoint (``why``: what is wrong with it)."""
    return (f"the checkpoint {path} is corrupted or not a granjax checkpoint ({why}); delete it "
            f"or choose another --resume folder (it was left untouched)")


def check_file(path) -> None:
    """A quick look at the checkpoint file ``path`` before a run starts (the CLI's path
    checks): a readable file that starts as an ``.npz`` archive, whose zip directory is intact
    (a truncated file has none) and that holds a ``settings`` entry. ``CheckpointError``
    otherwise; the members' contents (and their CRCs) are checked by ``load``."""
    path = Path(path)
    _head(path)
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
    except (zipfile.BadZipFile, OSError, EOFError, ValueError) as e:
        raise CheckpointError(corrupted(path, "a truncated or damaged archive")) from e
    if "settings.npy" not in names:
        raise CheckpointError(corrupted(path, "it has no granjax settings"))


def _head(path: Path) -> None:
    try:
        if path.is_dir():
            raise CheckpointError(corrupted(path, "it is a folder"))
        with open(path, "rb") as f:
            head = f.read(4)
    except OSError as e:
        raise CheckpointError(corrupted(path, f"it cannot be read: {e.strerror or e}")) from e
    if head != ZIP_MAGIC:
        why = "the file is empty" if not head else "it is not an .npz archive"
        raise CheckpointError(corrupted(path, why))


def read(path) -> tuple[dict, dict, dict | None]:
    """(arrays, settings, provenance) of the checkpoint file ``path``, every member read (so
    CRC-checked); ``CheckpointError`` in granjax's words when it is not one (not a zip
    archive, truncated, a bad CRC, no settings, a pickled member). Nothing is written."""
    path = Path(path)
    _head(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            data = {k: f[k] for k in f.files}  # reads every member: CRC-checked
    except zipfile.BadZipFile as e:
        why = "" if "not a zip file" in str(e) else f": {e}"
        raise CheckpointError(corrupted(path, f"a truncated or damaged archive{why}")) from e
    except ValueError as e:  # numpy: a pickled member (never unpickled), or a malformed one
        why = "a member holds Python objects" if "pickle" in str(e) else "a malformed member"
        raise CheckpointError(corrupted(path, why)) from e
    except (OSError, EOFError, KeyError, zipfile.LargeZipFile) as e:
        raise CheckpointError(corrupted(path, f"a truncated or damaged archive: "
                                              f"{type(e).__name__}")) from e
    if "settings" not in data:
        raise CheckpointError(corrupted(path, "it has no granjax settings"))
    try:
        saved = json.loads(str(data.pop("settings")))
        prov = json.loads(str(data.pop("provenance"))) if "provenance" in data else None
    except (ValueError, TypeError) as e:
        raise CheckpointError(corrupted(path, "its settings are not readable")) from e
    if not isinstance(saved, dict) or not (prov is None or isinstance(prov, dict)):
        raise CheckpointError(corrupted(path, "its settings are not readable"))
    return data, saved, prov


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
    data, saved, prov = read(path)
    missing = [k for k in required if k not in data]
    if missing:
        raise CheckpointError(corrupted(path, f"it lacks {', '.join(missing)}"))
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
