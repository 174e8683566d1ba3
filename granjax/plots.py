"""Matplotlib views of results (imported lazily: granjax itself needs no display)."""

from __future__ import annotations

import numpy as np

__all__ = ["plot_profile", "plot_sweep"]


def plot_profile(result, ax=None, label=None):
    """Mean downhill velocity v_n ((g d)^1/2) against the layer index n (1 = bottom), with
    standard-error bars: the paper's Fig. 3 (right) / Fig. 4 view."""
    import matplotlib.pyplot as plt

    ax = ax or plt.gca()
    v = np.asarray(result["v_mean"], float)
    err = np.asarray(result["v_mean_err"], float)
    n = np.arange(1, v.size + 1)
    phi = result.params.get("phi")
    ax.errorbar(v, n, xerr=np.where(np.isfinite(err), err, 0.0), fmt="o-", ms=3,
                label=label or (f"phi = {phi:g} deg" if phi is not None else None))
    ax.set_xlabel("mean velocity v_n  [(g d)^1/2]")
    ax.set_ylabel("layer n (1 = bottom)")
    ax.legend()
    return ax


def plot_sweep(results, keys=("H_b", "H_s"), ax=None):
    """Flow depths (or any scalar measures) against phi (degrees), with error bars."""
    import matplotlib.pyplot as plt

    ax = ax or plt.gca()
    phis = np.array([r.params["phi"] for r in results])
    for k in keys:
        y = np.array([r[k] for r in results], float)
        e = np.array([r.stats.get(k + "_err", np.nan) for r in results], float)
        ax.errorbar(phis, y, yerr=np.where(np.isfinite(e), e, 0.0), fmt="o-", ms=3, label=k)
    ax.set_xlabel("phi [deg]")
    ax.set_ylabel(", ".join(keys))
    ax.legend()
    return ax
