"""Streaming observables: what a scene keeps instead of a trajectory.

A run keeps, per replica, the exact relative displacements x_n = 2 sin(phi_s) k_n - sin(theta_n)
at the start of the averaging window and at each batch boundary ((batches + 1) x N numbers),
the hop counts at the window's start, and energy checks (start, previous check, largest rise).
Memory does not depend on the run's length. Everything below turns those into the paper's
quantities (Eq. (8) and Sec. III B), with standard errors.

Mean velocity of layer n: v_n = sum_{i <= n} (x_i(t1) - x_i(t0)) / (t1 - t0), downhill, in
(g d)^1/2, layer 1 on the fixed bottom.
"""

from __future__ import annotations

import numpy as np

__all__ = ["profile_from_marks", "flow_measures", "sem", "summarize"]

_TINY = 1e-300  # below it E, Q or Gamma_s counts as zero: the pile is at rest


def profile_from_marks(x0, x1, duration):
    """Mean velocity profile from the displacements at the ends of a window.

    Args:
        x0: relative displacements x_n (..., N) at the window's start, in grain diameters d.
        x1: the same at the window's end.
        duration: the window's length (broadcast against (..., N)), in (d/g)^1/2.

    Returns:
        v (..., N), v_n = sum_{i <= n} (x1_i - x0_i) / duration, in (g d)^1/2, bottom first.
    """
    return np.cumsum((np.asarray(x1) - np.asarray(x0)) / duration, axis=-1)


def flow_measures(v, xp=np):
    """Flow measures of a mean velocity profile (Eq. (8) and Sec. III B), NumPy or JAX.

    The one definition of the flow measures: ``granjax.sensitivity.flow_measures`` is this
    function with ``xp = jax.numpy`` (traceable and differentiable: under ``jax.grad`` a pile at
    rest has H_b = 0 with zero gradient).

    Q = sum v_n, E = sum v_n^2, H_b = 4 Q^2 / (3 E), Gamma_b = 9 E^2 / (8 Q^3) (Eq. (8));
    Gamma_s = v_N - v_(N-1) (v_0 = 0 is the fixed bottom), H_s = v_N / Gamma_s.
    A pile that does not move (E = 0) has H = Gamma = 0 by definition, never NaN.

    Args:
        v: mean velocity profile (..., N), bottom layer first, in (g d)^1/2.
        xp: the array module, ``numpy`` (default; ``v`` is converted to float64) or
            ``jax.numpy`` (``v`` kept in its dtype, traceable).

    Returns:
        dict of arrays of shape (...): ``Q`` (d (g d)^1/2), ``E`` (g d), ``H_b`` and ``H_s``
        (grain diameters), ``Gamma_b`` and ``Gamma_s`` ((g/d)^1/2).
    """
    v = np.asarray(v, dtype=float) if xp is np else xp.asarray(v)
    Q = xp.sum(v, -1)
    E = xp.sum(v * v, -1)
    vN = v[..., -1]
    vNm1 = v[..., -2] if v.shape[-1] > 1 else xp.zeros_like(vN)
    Gs = vN - vNm1
    moving = E > _TINY
    with np.errstate(divide="ignore", invalid="ignore"):
        Hb = xp.where(moving, 4.0 * Q * Q / (3.0 * xp.where(moving, E, 1.0)), 0.0)
        Qs = xp.where(xp.abs(Q) > _TINY, Q, 1.0)
        Gb = xp.where(moving & (xp.abs(Q) > _TINY), 9 * E**2 / (8 * Qs**3), 0.0)
        Hs = xp.where(xp.abs(Gs) > _TINY, vN / xp.where(xp.abs(Gs) > _TINY, Gs, 1.0), 0.0)
    return dict(Q=Q, E=E, H_b=Hb, Gamma_b=Gb, H_s=Hs, Gamma_s=Gs)


def sem(samples, axis=0):
    """Standard error of the mean of ``samples`` along ``axis``: std (ddof = 1) / sqrt(n).

    Args:
        samples: array-like (..., n, ...) with n samples along ``axis`` (any units).
        axis: the axis of the samples.

    Returns:
        the standard errors, in the units of ``samples``, with ``axis`` removed (a NumPy
        scalar for 1-d ``samples``); NaN where there are fewer than two samples.
    """
    samples = np.asarray(samples, dtype=float)
    n = samples.shape[axis]
    if n < 2:
        return np.full(np.delete(samples.shape, axis), np.nan) if samples.ndim > 1 else np.nan
    return samples.std(axis=axis, ddof=1) / np.sqrt(n)


def summarize(marks, durations):
    """Statistics of one parameter set from its replicas.

    Standard errors come from the spread of the R replicas (R >= 2) or, for a single replica,
    from the B batch means (B >= 2; batches should be longer than the flow's correlation time).

    Args:
        marks: (R, B + 1, N) displacements at the batch boundaries of R replicas, in grain
            diameters d.
        durations: (B,) lengths of the batches, in (d/g)^1/2.

    Returns:
        dict: ``v_mean`` (N,) the replica-mean profile ((g d)^1/2) and ``v_mean_err`` (N,);
        the ``flow_measures`` of ``v_mean`` as floats (Q, E, H_b, Gamma_b, H_s, Gamma_s) and
        their standard errors ``<name>_err`` (NaN where no estimate exists);
        ``error_source``; ``replicas`` {name: (R,)} the measures of each replica's profile;
        ``v_replicas`` (R, N).
    """
    marks = np.asarray(marks, dtype=float)
    durations = np.asarray(durations, dtype=float)
    R, B1, N = marks.shape
    total = durations.sum()
    if total <= 0:
        v_rep = np.zeros((R, N))
        v_batch = np.zeros((R, max(B1 - 1, 1), N))
    else:
        v_rep = profile_from_marks(marks[:, 0], marks[:, -1], total)  # (R, N)
        v_batch = profile_from_marks(marks[:, :-1], marks[:, 1:], durations[None, :, None])
    v_mean = v_rep.mean(0)
    out = {"v_mean": v_mean}
    meas = flow_measures(v_mean)
    out.update({k: float(val) for k, val in meas.items()})
    per_rep = flow_measures(v_rep)
    if R >= 2:
        out["v_mean_err"] = sem(v_rep, 0)
        errs = {k: float(sem(per_rep[k])) for k in per_rep}
        out["error_source"] = f"{R} replicas"
    elif v_batch.shape[1] >= 2 and total > 0:
        out["v_mean_err"] = sem(v_batch[0], 0)
        per_batch = flow_measures(v_batch[0])
        errs = {k: float(sem(per_batch[k])) for k in per_batch}
        out["error_source"] = f"{v_batch.shape[1]} batch means"
    else:
        out["v_mean_err"] = np.full(N, np.nan)
        errs = {k: float("nan") for k in per_rep}
        out["error_source"] = "none (one replica, one batch)"
    for k, e in errs.items():
        out[k + "_err"] = e
    out["replicas"] = {k: per_rep[k] for k in ("H_b", "Gamma_b", "H_s", "Gamma_s", "Q", "E")}
    out["v_replicas"] = v_rep
    return out
