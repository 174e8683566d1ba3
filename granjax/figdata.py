"""The data of a figure on disk: DIR/fig/{data.npz, data.csv, meta.json} and its PNG.

Written by ``granjax reproduce`` (every figure) and ``granjax.full.compare`` (the figure
``full_compare``), read back by ``granjax plot`` / ``load_figure`` and redrawn by
``granjax.plots`` without any simulation. Every file is written atomically (a temporary file,
then ``os.replace``): an interrupted run leaves the previous version or none, never half a file.

    data.npz    every array the figure was drawn from (``np.savez``, no pickles)
    data.csv    the plotted points as a flat table (columns padded with empty cells)
    meta.json   parameters, settings, provenance and the figure's key numbers (JSON-safe:
                ``granjax.provenance.jsonable``, never NaN)
"""

from __future__ import annotations

import csv
import json
import os
from pathlib import Path

import numpy as np

from . import plots
from .provenance import jsonable

__all__ = ["pad_columns", "write_csv", "write_data", "write_figure", "load_figure", "redraw"]


def pad_columns(table: dict) -> dict:
    """Columns of a table made the same length: each is flattened and padded with NaN up to
    the longest (integer and boolean columns become float where padded).

    Args:
        table: ``{name: array-like}``, columns of any lengths.

    Returns:
        dict: ``{name: 1-D np.ndarray}``, all of the longest column's length, same order.
    """
    n = max((np.size(v) for v in table.values()), default=0)
    out = {}
    for k, v in table.items():
        v = np.asarray(v).ravel()
        if v.size < n:
            v = np.concatenate([v.astype(float) if v.dtype.kind in "iub" else v,
                                np.full(n - v.size, np.nan)])
        out[k] = v
    return out


def _cell(col, i):
    col = np.asarray(col).ravel()
    if i >= col.size:
        return ""
    x = col[i]
    if isinstance(x, (np.floating, float)):
        return "" if not np.isfinite(x) else repr(float(x))
    return x.item() if isinstance(x, np.generic) else x


def write_csv(d, table: dict) -> Path:
    """``d/data.csv`` from table columns, atomically: a header row of the column names, then
    one row per index (an empty cell past a column's end or for a non-finite float; floats
    written with ``repr``, i.e. exactly).

    Args:
        d: the figure's folder (exists).
        table: ``{column name: 1-D array-like}``.

    Returns:
        Path: ``d/data.csv``.
    """
    d = Path(d)
    cols = list(table)
    n = max((np.size(table[c]) for c in cols), default=0)
    with open(d / "data.csv.tmp", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for i in range(n):
            w.writerow([_cell(table[c], i) for c in cols])
    os.replace(d / "data.csv.tmp", d / "data.csv")
    return d / "data.csv"


def write_data(d, arrays: dict, meta: dict) -> None:
    """``d/data.npz`` and ``d/meta.json``, each atomically (a temporary file, then
    ``os.replace``).

    Args:
        d: the figure's folder (exists).
        arrays: ``{name: array-like}`` (strings allowed, no objects).
        meta: the figure's meta data; written through ``jsonable`` (non-finite floats as null).
    """
    d = Path(d)
    np.savez(d / "data.tmp.npz", **{k: np.asarray(v) for k, v in arrays.items()})
    os.replace(d / "data.tmp.npz", d / "data.npz")
    with open(d / "meta.json.tmp", "w") as f:
        json.dump(jsonable(meta), f, indent=1, allow_nan=False)
    os.replace(d / "meta.json.tmp", d / "meta.json")


def write_figure(out, fig: str, arrays: dict, table: dict, meta: dict) -> Path:
    """Write ``out/fig/{data.npz, data.csv, meta.json}`` (atomically each) and draw the PNG.

    Args:
        out: the output folder (created with ``fig`` under it if needed).
        fig: the figure's name (a key of ``granjax.plots.FIGURE_DRAWERS``).
        arrays: every array the figure is drawn from (-> data.npz).
        table: the plotted points, ``{column: 1-D array}`` (-> data.csv).
        meta: meta data; must hold ``figure`` = ``fig`` (-> meta.json).

    Returns:
        Path: the PNG, ``out/fig/fig.png``.
    """
    d = Path(out) / fig
    d.mkdir(parents=True, exist_ok=True)
    write_csv(d, table)
    write_data(d, arrays, meta)
    return redraw(d)


def load_figure(path) -> tuple[str, dict, dict]:
    """Read back a figure's data.

    Args:
        path: the figure's folder ``DIR/fig`` (or any file in it, e.g. its data.npz).

    Returns:
        tuple: (figure name, ``{name: np.ndarray}`` of data.npz, meta dict of meta.json).

    Raises:
        ValueError: the folder holds no data.npz and meta.json.
    """
    p = Path(path)
    if p.is_file():
        p = p.parent
    if not (p / "data.npz").is_file() or not (p / "meta.json").is_file():
        raise ValueError(f"path = {str(path)!r} holds no figure data (data.npz and meta.json)")
    meta = json.loads((p / "meta.json").read_text())
    with np.load(p / "data.npz", allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    return meta["figure"], arrays, meta


def redraw(path, png: str | os.PathLike | None = None) -> Path:
    """Draw a figure from its data alone (no simulation) with ``granjax.plots.draw_figure``.

    Args:
        path: the figure's folder ``DIR/fig`` (or a file in it).
        png: where to save the picture; default ``DIR/fig/fig.png``.

    Returns:
        Path: the PNG written.
    """
    fig, arrays, meta = load_figure(path)
    p = Path(path)
    p = p.parent if p.is_file() else p
    target = Path(png) if png else p / f"{fig}.png"
    plots.draw_figure(fig, arrays, meta, target)
    return target
