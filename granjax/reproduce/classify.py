"""Which layers move: the surface moving block of a snapshot, footnote [9]'s states of the top
layers, and where a sweep or a ramp still flows (phi_d).

A layer *kept moving* in a window when it hopped by >= 2 traps net relative to the layer
beneath (a single hop is a relaxing layer falling into the next trap); the pile *flows* where
at least 3 layers kept moving.
"""

from __future__ import annotations

import numpy as np

__all__ = ["STATES", "moving_block", "classify_top", "n_moving", "flowing", "phi_d",
           "ramp_stop"]

STATES = ("all at rest", "last layer only", "last but one only", "two last layers",
          "deeper flow")
"""Footnote [9]'s states, by which layers hop relative to the one beneath in a window."""


def moving_block(held) -> np.ndarray:
    """Number of contiguous free (moving) layers from the free surface down, per snapshot.

    Args:
        held: (..., N) bool, layer held in its trap (bottom layer first).

    Returns:
        np.ndarray: (...) int, the free layers on top of the highest held one (N if none is
        held).
    """
    held = np.asarray(held, bool)
    rev = held[..., ::-1]
    first = np.where(rev.any(-1), np.argmax(rev, -1), held.shape[-1])
    return first


def classify_top(hops) -> np.ndarray:
    """Footnote [9]'s state of each window from its net hops: which layers kept moving
    relative to the one beneath (>= 2 net hops in the window).

    Args:
        hops: (..., N) int, net hops of each layer relative to the one beneath in a window.

    Returns:
        np.ndarray: (...) int, an index of ``STATES``.
    """
    moved = np.abs(np.asarray(hops)) >= 2
    N = moved.shape[-1]
    last = moved[..., -1]
    second = moved[..., -2] if N > 1 else np.zeros_like(last)
    deeper = moved[..., :-2].any(-1) if N > 2 else np.zeros_like(last)
    state = np.where(deeper, 4, np.where(last & second, 3, np.where(second, 2,
                                                                    np.where(last, 1, 0))))
    return state


def n_moving(hops) -> np.ndarray:
    """Layers that kept moving relative to the one beneath in a window (>= 2 net hops).

    Args:
        hops: (..., N) int net hops per window.

    Returns:
        np.ndarray: (...) int.
    """
    return (np.abs(np.asarray(hops)) >= 2).sum(-1)


def flowing(r: dict, min_layers: int = 3) -> np.ndarray:
    """Per angle of a steady sweep: did the flow survive (at least ``min_layers`` layers kept
    moving in the last batch, in at least half of the replicas)?

    Args:
        r: a sweep of ``Reproduction`` (``r["hops_last"]``: (A, R, N) net hops of the last
            batch).
        min_layers: layers that must keep moving.

    Returns:
        np.ndarray: (A,) bool.
    """
    nm = n_moving(r["hops_last"])  # (A, R)
    return (nm >= min_layers).mean(-1) >= 0.5


def phi_d(r: dict) -> float:
    """The lowest angle of a steady sweep from which the flow survives (``flowing``) at every
    larger angle of the grid.

    Args:
        r: a sweep of ``Reproduction`` (``phis`` (A,) deg, increasing; ``hops_last``).

    Returns:
        float: the angle (deg); NaN if the flow survives nowhere or not at the largest angle.
    """
    f = flowing(r)
    if not f.any():
        return float("nan")
    i = len(f)
    while i > 0 and f[i - 1]:
        i -= 1
    return float(r["phis"][i]) if i < len(f) else float("nan")


def ramp_stop(d: dict) -> float:
    """The angle along a decreasing ramp below which at most 2 layers hop per window (the flow
    of the pile has stopped; footnote [9]'s top-layer states may survive).

    Args:
        d: a ramp (``granjax.ramp.ramp``: ``hops`` (W, N) per window, ``phi_deg`` (W,)).

    Returns:
        float: the angle of the last flowing window (deg); NaN if no window flows.
    """
    nm = n_moving(d["hops"])
    flow = nm >= 3
    if not flow.any():
        return float("nan")
    last = np.nonzero(flow)[0][-1]  # ramp goes down: the last flowing window
    return float(d["phi_deg"][last])
