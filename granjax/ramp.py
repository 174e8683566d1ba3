"""Runs whose incline angle changes in time (the ramps of Sec. III C), one pile at a time.

The paper's hysteresis curves are quasi-static ramps: the pile is prepared at one angle, then
the angle changes at the slow rate phi' = +-1e-5 **rad** per time unit (Sec. III C:
"phi'(t) = -1e-5 rad g^1/2 d^-1/2"; 1e-5 rad = 5.7e-4 deg). Such a ramp lasts tens of
thousands of time units, so nothing of the trajectory is kept: the run is a ``lax.scan`` over
*windows*, each window a loop over *chunks* of ``run.chunk`` grid steps, and the only things
carried are the state of the pile and running sums; each window returns its averages (the
mean angle, the displacements at its ends, the hops, the fraction of time each layer was
held, the mean kinetic energy) and a snapshot of the state at its end.

The angle schedule is a staircase on the chunk grid: chunk j (time [j T_c, (j + 1) T_c),
T_c = chunk * dt) runs at phi_j = phi_0 + phi' (j + 1/2) T_c, so at every chunk's midpoint the
angle is exactly phi_0 + phi' t and it never differs from that line by more than
|phi'| T_c / 2 (5e-6 rad for the paper's rate with the default T_c = 1). Only the
phi-dependent fields of the ``System`` (phi and the trap bounds) are rebuilt per chunk; the
integrator (``granjax.integrators``) is used unchanged: before each chunk the held set is
settled again under the new bounds (``AbstractIntegrator.after_angle_change``), so a held layer whose trap no
longer holds it slips.

A run with phi' = 0 is a steady run at a fixed angle (``steady``): the engine of
``granjax.reproduce``. Unlike ``granjax.sweep`` it runs one pile at a time, without ``vmap``:
on a CPU a vmapped event branch runs for every member of the batch (the README's cost
section), so sequential single piles are cheaper per pile-time-unit for N <= 50 on the 2-core
box (measured there: 0.4 vs 1.3 ms per time unit at N = 20), and one compilation serves every
angle, parameter set, duration and seed of a given N.

Long ramps are restartable: ``ramp(..., checkpoint=path)`` writes the state and the windows
done so far after every call (atomically: a temporary file, then ``os.replace``), and
``resume=True`` continues from that file to the same numbers as an uninterrupted run.

Angles: degrees at the edge (``*_deg`` arguments), radians inside; rates in rad per time unit.

**Reading a ramp** (pure numpy functions of the window arrays, so that they can be tested on
windows written by hand; ``read_windows`` applies them all, for ``granjax ramp`` and
``granjax reproduce``):

* a layer *hops* in a window when it moved by >= ``MIN_HOPS`` = 2 traps net relative to the
  layer beneath (``|k_n(end) - k_n(start)| >= 2``; one hop is a relaxing layer falling into the
  next trap): ``hopping``, ``hopping_layers`` (their number per window);
* the *state* of a window (footnote [9] of the paper), from which layers hop (``STATE_KEYS``):
  ``rest`` (none), ``last_layer`` (only layer N), ``last_but_one`` (only layer N - 1),
  ``two_last_layers`` (N and N - 1, nothing beneath), ``deeper`` (any layer below N - 1);
* ``phi_d`` (a descending ramp only): the lowest window angle at which >= ``FLOW_LAYERS`` = 3
  layers still hop. When the last window of the ramp still has 3 hopping layers the flow has not
  stopped within the ramp: phi_d is not measured (None) and ``phi_d_below`` gives the bound
  (phi_d < that angle); the last window of a ramp is never taken for phi_d;
* ``phi_stop``: the lowest window angle at which any layer hops (None, with ``phi_stop_below``,
  when the last window still hops);
* ``state_ranges``: the runs of consecutive windows in one state, with their angle ranges;
* quantised depths: m linearly sheared surface layers over a static bulk (v_n = Gamma (n - N +
  m) for the top m layers) have H_b = 2 m (m + 1) / (2 m + 1) = 1.33, 2.40, 3.43, 4.44, ...
  and H_s = m exactly (``plateau_depth``; ``plateau_of`` finds windows on such a plateau:
  both H_b and H_s on the levels of one m).
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
import warnings
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from . import checkpoint, drivers, model
from .drivers import (
    Carry,
    advance_chunk,
    check_args,
    default_dtype,
    raise_if_bad,
    split_run,
    traced_params,
    traced_run,
)
from .observables import flow_measures, summarize
from .params import Params, RunSpec, validate_finite
from .programs import stored_jit
from .progress import Progress
from .results import RampResult
from .system import System

__all__ = ["with_angle", "chunk_angles", "start", "advance_windows", "run_window", "windows_batch", "steady",
           "steady_point", "ramp", "RAD_PER_DEG", "PAPER_RATE", "STATE_KEYS", "MIN_HOPS", "FLOW_LAYERS",
           "check_ramp", "hopping", "hopping_layers", "window_states", "ramp_direction", "phi_d_of",
           "phi_stop_of", "state_ranges", "read_windows", "plateau_depth", "plateau_of",
           "CHECKPOINT_FILE", "ramp_settings", "ramp_result", "save_state", "load_state"]

RAD_PER_DEG = math.pi / 180.0
PAPER_RATE = 1e-5
"""The paper's ramp rate, rad per time unit (Sec. III C)."""

CHECKPOINT_FILE = "ramp.npz"
"""The checkpoint of ``granjax ramp --resume DIR``: ``DIR/ramp.npz``."""

STATE_KEYS = ("rest", "last_layer", "last_but_one", "two_last_layers", "deeper")
"""Footnote [9]'s states of a window, by which layers hop (``window_states`` returns an index
into this tuple): none, only layer N, only layer N - 1, layers N and N - 1 only, any layer
below N - 1."""

MIN_HOPS = 2
"""Net hops (relative to the layer beneath) in a window that make a layer *hopping*."""

FLOW_LAYERS = 3
"""Hopping layers in a window that make the pile *flow* (phi_d)."""


# ------------------------------------------------------------------------ reading the windows

def _hops_array(hops) -> np.ndarray:
    h = np.asarray(hops)
    if h.ndim < 1 or h.shape[-1] < 1:
        raise ValueError(f"hops must have a last axis of N >= 1 layers, got shape {h.shape}")
    if h.dtype.kind not in "iub":
        if not np.all(np.isfinite(h)):
            raise ValueError("hops must be finite net hop counts (a NaN or infinity was given)")
        if not np.all(h == np.round(h)):
            raise ValueError("hops must be whole numbers of net hops per layer and window")
    return h


def _phi_hops(phi_deg, hops) -> tuple[np.ndarray, np.ndarray]:
    phi = np.asarray(phi_deg, float)
    h = _hops_array(hops)
    if phi.ndim != 1 or h.ndim != 2 or h.shape[0] != phi.shape[0]:
        raise ValueError(f"phi_deg (W,) and hops (W, N) must describe the same windows, got "
                         f"shapes {phi.shape} and {h.shape}")
    if not np.all(np.isfinite(phi)):
        raise ValueError("phi_deg must be finite window angles (a NaN or infinity was given)")
    return phi, h


def hopping(hops, min_hops: int = MIN_HOPS) -> np.ndarray:
    """Which layers hop in each window: moved by >= ``min_hops`` traps net relative to the
    layer beneath.

    Args:
        hops: (..., N) net hops of each layer in a window (``ramp(...)["hops"]``).
        min_hops: the threshold (default ``MIN_HOPS`` = 2).

    Returns:
        np.ndarray: (..., N) bool.

    Raises:
        ValueError: hops not whole finite numbers, or without a layer axis.
    """
    return np.abs(_hops_array(hops)) >= min_hops


def hopping_layers(hops, min_hops: int = MIN_HOPS) -> np.ndarray:
    """Number of hopping layers (``hopping``) in each window.

    Args:
        hops: (..., N) net hops per layer and window.
        min_hops: the threshold.

    Returns:
        np.ndarray: (...) int.
    """
    return hopping(hops, min_hops).sum(-1)


def window_states(hops, min_hops: int = MIN_HOPS) -> np.ndarray:
    """Footnote [9]'s state of each window (an index into ``STATE_KEYS``) from which layers
    hop: 0 rest (none), 1 last_layer (only N), 2 last_but_one (only N - 1), 3 two_last_layers
    (N and N - 1, none beneath), 4 deeper (any layer below N - 1 hops).

    Args:
        hops: (..., N) net hops per layer and window, bottom layer first.
        min_hops: the threshold of ``hopping``.

    Returns:
        np.ndarray: (...) int.
    """
    moved = hopping(hops, min_hops)
    N = moved.shape[-1]
    last = moved[..., -1]
    second = moved[..., -2] if N > 1 else np.zeros_like(last)
    deeper = moved[..., :-2].any(-1) if N > 2 else np.zeros_like(last)
    return np.where(deeper, 4, np.where(last & second, 3, np.where(second, 2,
                                                                    np.where(last, 1, 0))))


def ramp_direction(phi_deg, rate: float | None = None) -> str:
    """``"down"``, ``"up"`` or ``"flat"``: the sign of ``rate`` when given and non-zero, else
    the sign of the last window angle minus the first."""
    if rate is not None and float(rate) != 0.0:
        return "down" if float(rate) < 0 else "up"
    phi = np.asarray(phi_deg, float)
    if phi.size < 2 or phi[-1] == phi[0]:
        return "flat"
    return "down" if phi[-1] < phi[0] else "up"


def _lowest_angle(phi, mask) -> dict:
    """The lowest angle of the windows in ``mask``; not measured (value None) when the window
    at the lowest angle of the ramp is itself in the mask (the bound ``below``), or when no
    window is (``above``: the quantity lies above every window of the ramp)."""
    if not mask.any():
        return dict(value=None, below=None, above=float(phi.max()))
    if mask[int(np.argmin(phi))]:
        return dict(value=None, below=float(phi.min()), above=None)
    return dict(value=float(phi[mask].min()), below=None, above=None)


def phi_d_of(phi_deg, hops, *, direction: str | None = None, min_layers: int = FLOW_LAYERS,
             min_hops: int = MIN_HOPS) -> dict:
    """phi_d of a descending ramp: the lowest window angle at which >= ``min_layers`` layers
    still hop.

    Never the last window by default: when the window at the lowest angle still flows, the
    flow did not stop within the ramp and phi_d is not measured (``value`` None; ``below``:
    phi_d is below that angle). When no window flows, ``above`` is the highest window angle.

    Args:
        phi_deg: (W,) window angles (deg), in ramp order.
        hops: (W, N) net hops per layer and window.
        direction: ``"down"``, ``"up"`` or ``"flat"`` (default: ``ramp_direction(phi_deg)``);
            phi_d is defined on a descending ramp only (``value`` None otherwise, with
            ``note``).
        min_layers: hopping layers that make a flow (``FLOW_LAYERS``).
        min_hops: the threshold of ``hopping``.

    Returns:
        dict: value (deg or None), below, above (deg or None), note (str or None).

    Raises:
        ValueError: mismatched shapes, non-finite angles, hops not whole numbers.
    """
    phi, h = _phi_hops(phi_deg, hops)
    if phi.size == 0:
        raise ValueError("phi_d needs at least one window")
    direction = direction or ramp_direction(phi)
    if direction != "down":
        return dict(value=None, below=None, above=None,
                    note=f"phi_d is defined on a descending ramp (this one is {direction})")
    return dict(_lowest_angle(phi, hopping_layers(h, min_hops) >= min_layers), note=None)


def phi_stop_of(phi_deg, hops, *, min_hops: int = MIN_HOPS) -> dict:
    """phi_stop: the lowest window angle at which any layer hops (``value``; None with
    ``below`` when the window at the lowest angle still hops, None with ``above`` when no
    window hops).

    Args:
        phi_deg: (W,) window angles (deg).
        hops: (W, N) net hops per layer and window.
        min_hops: the threshold of ``hopping``.

    Returns:
        dict: value, below, above (deg or None).

    Raises:
        ValueError: as ``phi_d_of``.
    """
    phi, h = _phi_hops(phi_deg, hops)
    if phi.size == 0:
        raise ValueError("phi_stop needs at least one window")
    return _lowest_angle(phi, hopping_layers(h, min_hops) >= 1)


def state_ranges(phi_deg, states) -> dict:
    """Where each state of ``STATE_KEYS`` is met along a ramp.

    Args:
        phi_deg: (W,) window angles (deg), in ramp order.
        states: (W,) indices into ``STATE_KEYS`` (``window_states``).

    Returns:
        dict: ``segments``: the runs of consecutive windows in one state, in ramp order, each
        ``dict(state, phi_first, phi_last, windows)``; ``met``: ``{state: dict(lo, hi,
        windows)}`` (the lowest and highest angle and the number of windows of every state met,
        in ``STATE_KEYS`` order); ``not_met``: the states never met.

    Raises:
        ValueError: mismatched lengths, non-finite angles, an index outside ``STATE_KEYS``.
    """
    phi = np.asarray(phi_deg, float)
    st = np.asarray(states)
    if phi.ndim != 1 or st.shape != phi.shape:
        raise ValueError(f"phi_deg and states must be (W,) arrays of one length, got shapes "
                         f"{phi.shape} and {st.shape}")
    if not np.all(np.isfinite(phi)):
        raise ValueError("phi_deg must be finite window angles (a NaN or infinity was given)")
    if st.size and (st.min() < 0 or st.max() >= len(STATE_KEYS) or
                    not np.all(st == np.round(st))):
        raise ValueError(f"states must be indices 0..{len(STATE_KEYS) - 1} of STATE_KEYS")
    st = st.astype(int)
    segs = []
    i = 0
    while i < st.size:
        j = i
        while j + 1 < st.size and st[j + 1] == st[i]:
            j += 1
        segs.append(dict(state=STATE_KEYS[st[i]], phi_first=float(phi[i]),
                         phi_last=float(phi[j]), windows=j - i + 1))
        i = j + 1
    met = {}
    for k, name in enumerate(STATE_KEYS):
        sel = st == k
        if sel.any():
            met[name] = dict(lo=float(phi[sel].min()), hi=float(phi[sel].max()),
                             windows=int(sel.sum()))
    return dict(segments=segs, met=met, not_met=[s for s in STATE_KEYS if s not in met])


def plateau_depth(m) -> np.ndarray:
    """H_b of m linearly sheared surface layers over a static bulk: 2 m (m + 1) / (2 m + 1)
    (v_n = Gamma (n - N + m) for the top m layers, Eq. (8): Q = Gamma m (m + 1) / 2, E =
    Gamma^2 m (m + 1) (2 m + 1) / 6, H_b = 4 Q^2 / (3 E)); H_s = m for such a profile.

    Args:
        m: number of sheared layers, >= 1 (any shape).

    Returns:
        np.ndarray: H_b (grain diameters), the shape of ``m``.

    Raises:
        ValueError: m < 1.
    """
    m = np.asarray(m, float)
    if np.any(~np.isfinite(m)) or np.any(m < 1):
        raise ValueError("m (the number of sheared layers) must be >= 1")
    return 2.0 * m * (m + 1.0) / (2.0 * m + 1.0)


def plateau_of(H_b, H_s=None, tol: float = 0.02, m_max: int = 12) -> np.ndarray:
    """The m of the quantised depth ``plateau_depth(m)`` each depth lies on, 0 where none (NaN
    included): H_b within ``tol`` of 2 m (m + 1) / (2 m + 1) and, when ``H_s`` is given, H_s
    within ``tol`` of m (both hold for m exactly linear layers; the second keeps a deep
    profile whose H_b happens to fall near a level from counting).

    Args:
        H_b: depths (any shape).
        H_s: surface depths v_N / Gamma_s, the shape of ``H_b``, or None.
        tol: absolute tolerance (grain diameters); the levels are ~1 apart.
        m_max: largest m considered (the plateaus are a shallow-flow feature).

    Returns:
        np.ndarray: int, the shape of ``H_b``.
    """
    H = np.asarray(H_b, float)
    levels = plateau_depth(np.arange(1, m_max + 1))
    d = np.abs(np.nan_to_num(H, nan=-1e9)[..., None] - levels)
    k = np.argmin(d, -1)
    ok = np.take_along_axis(d, k[..., None], -1)[..., 0] <= tol
    if H_s is not None:
        ok &= np.abs(np.nan_to_num(np.asarray(H_s, float), nan=-1e9) - (k + 1)) <= tol
    return np.where(ok, k + 1, 0)


def read_windows(res, *, min_hops: int = MIN_HOPS, min_layers: int = FLOW_LAYERS) -> dict:
    """The reading of a ramp (a ``RampResult`` or a dict with ``phi_deg`` (W,), ``hops`` (W,
    N) and optionally ``rate``, ``t``, ``v``, ``H_b``, ``H_s``, ``Gamma_b``, ``Gamma_s``,
    ``Q``, ``E``): its windows as JSON-able dicts, phi_d, phi_stop and the states met.

    Args:
        res: the ramp.
        min_hops, min_layers: the thresholds of ``hopping`` and of a flow.

    Returns:
        dict: ``windows`` (one dict per window: phi (deg, the window's mean angle), t, H_b,
        H_s, Gamma_b, Gamma_s, Q, E, v_mean (N,), hops (N,), hopping_layers, state (a key of
        ``STATE_KEYS``), plateau (the m of a quantised depth, 0 if none)), ``direction``,
        ``phi_d``, ``phi_d_below``, ``phi_d_above``, ``phi_stop``, ``phi_stop_below``,
        ``phi_stop_above`` (deg or None), ``states`` (``state_ranges``).

    Raises:
        ValueError: as ``phi_d_of``.
    """
    phi, h = _phi_hops(res["phi_deg"], res["hops"])
    direction = ramp_direction(phi, res.get("rate"))
    nh = hopping_layers(h, min_hops)
    st = window_states(h, min_hops)
    W = phi.size

    def col(k):
        v = res.get(k)
        return None if v is None else np.asarray(v, float)

    cols = {k: col(k) for k in ("t", "H_b", "H_s", "Gamma_b", "Gamma_s", "Q", "E")}
    v = col("v")
    plat = plateau_of(cols["H_b"], cols["H_s"]) if cols["H_b"] is not None else np.zeros(W, int)
    windows = []
    for i in range(W):
        w = dict(phi=float(phi[i]))
        for k, c in cols.items():
            if c is not None:
                w[k] = float(c[i])
        if v is not None:
            w["v_mean"] = [float(x) for x in v[i]]
        w.update(hops=[int(x) for x in h[i]], hopping_layers=int(nh[i]),
                 state=STATE_KEYS[int(st[i])], plateau=int(plat[i]))
        windows.append(w)
    d = phi_d_of(phi, h, direction=direction, min_layers=min_layers, min_hops=min_hops) \
        if W else dict(value=None, below=None, above=None, note="no windows")
    s = phi_stop_of(phi, h, min_hops=min_hops) if W else dict(value=None, below=None, above=None)
    return dict(windows=windows, direction=direction, phi_d=d["value"], phi_d_below=d["below"],
                phi_d_above=d["above"], phi_d_note=d["note"], phi_stop=s["value"],
                phi_stop_below=s["below"], phi_stop_above=s["above"],
                states=state_ranges(phi, st))


def with_angle(sys: System, phi) -> System:
    """The same system at incline angle ``phi`` (radians): phi and the trap bounds rebuilt,
    everything else (K, K^-1, W: functions of N and J only) shared."""
    phi = jnp.asarray(phi, sys.phi.dtype)
    lower, upper = model.trap_bounds(phi, sys.phi_s)
    return eqx.tree_at(lambda s: (s.phi, s.lower, s.upper), sys, (phi, lower, upper))


def chunk_angles(phi0, rate, chunk_time, j):
    """Angle (radians) of chunk ``j``: phi0 + rate (j + 1/2) chunk_time (the schedule)."""
    return phi0 + rate * (j + 0.5) * chunk_time


# ------------------------------------------------------------------------ compiled pieces

@stored_jit
def _start_one(params: Params, key, static, dyn) -> Carry:
    run = traced_run(static, dyn)
    sys = drivers.system_of(params, run)
    return drivers.start(sys, key, run)


def run_window(sys0, c: Carry, j, phi0, rate, n_chunks, run: RunSpec):
    """One window of ``n_chunks`` chunks of one pile (traceable; ``n_chunks`` may be traced):
    before each chunk the angle of the schedule phi_j = phi0 + rate (j + 1/2) T_c (radians;
    ``chunk_angles``), the held set settled again at it, the energy; then
    ``drivers.advance_chunk``. The record keeps only the window's sums and end state.

    Args:
        sys0: the pile's derived constants (``drivers.system_of``; its angle is replaced).
        c: the carry at the window's start.
        j: the index of the window's first chunk (traced int).
        phi0, rate: the schedule (rad; rad per time unit; may be traced).
        n_chunks: chunks in the window.
        run: the run settings (``traced_run``).
    Returns:
        (carry, next chunk index, record): ``phi`` (the mean angle, rad), ``t0``, ``t1``, the
        displacements ``x0``, ``x1`` (N,), ``hops`` (N,), ``held_frac`` (N,), ``ke`` (mean
        kinetic energy), and the end state ``held``, ``omega``, ``theta``, ``k``.
    """
    dtype = default_dtype()
    T_c = run.chunk * run.dt
    integ = run.integrator

    def chunk(_, acc):
        c, j, s_phi, s_held, s_ke = acc
        phi = chunk_angles(phi0, rate, T_c, j.astype(dtype))
        sys = with_angle(sys0, phi)
        st = integ.after_angle_change(sys, c.st)
        c = Carry(st=st, e_prev=integ.energy(sys, st), max_rise=c.max_rise, bad=c.bad)
        c = advance_chunk(sys, c, run.chunk, run)
        return (c, j + 1, s_phi + phi, s_held + c.st.held.astype(dtype),
                s_ke + model.kinetic_energy(c.st.omega, sys.J))

    x0, k0, t0 = sys0.displacement(c.st.theta, c.st.k), c.st.k, c.st.t
    zero = jnp.zeros((), dtype)
    c, j, s_phi, s_held, s_ke = jax.lax.fori_loop(
        0, n_chunks, chunk, (c, j, zero, jnp.zeros(sys0.N, dtype), zero))
    n = jnp.maximum(n_chunks, 1).astype(dtype)
    rec = dict(phi=s_phi / n, t0=t0, t1=c.st.t, x0=x0, x1=sys0.displacement(c.st.theta, c.st.k),
               hops=c.st.k - k0, held_frac=s_held / n, ke=s_ke / n, held=c.st.held,
               omega=c.st.omega, theta=c.st.theta, k=c.st.k)
    return c, j, rec


@stored_jit
def windows_batch(params: Params, carry: Carry, j0, rate, n_chunks, static, dyn):
    """One window (``run_window``) of ``n_chunks`` chunks of every pile of a batch: the leading
    axis of ``params``' array leaves and of ``carry``, laid out as ``RunSpec.batching`` says
    (``drivers.over_batch``). Pile i follows the schedule phi0 + rate (j + 1/2) T_c with phi0 =
    its ``params.phi`` (rad; rate in rad per time unit, 0 for a steady window; its ``System`` is
    built at that angle, and ``run_window`` rebuilds the angle's fields at every chunk).
    ``j0``, ``rate`` and ``n_chunks`` are traced: one compilation per batch shape, N and
    settings. Returns (carry, records: leading pile axis)."""
    run = traced_run(static, dyn)

    def one(p, c):
        c, _, rec = run_window(drivers.system_of(p, run), c, j0, p.phi, rate, n_chunks, run)
        return c, rec
    return drivers.over_batch(one, params, carry, run.batch_layout)


# ------------------------------------------------------------------------ the user's edge

def _chunks(run: RunSpec, duration: float, what: str) -> int:
    """Whole chunks in ``duration`` (rounded; the run echoes the actual duration)."""
    validate_finite(what, duration, 0.0, None)
    return int(round(duration / (run.chunk * run.dt)))


def start(params: Params, run: RunSpec, replica: int = 0) -> Carry:
    """Initial carry of replica ``replica`` (key ``fold_in(PRNGKey(seed), replica)``, the
    same as ``granjax.simulate``), ``run.start`` random or rest."""
    check_args(params, run)
    if np.ndim(params.phi) != 0:
        raise ValueError("ramp runs take one parameter set (scalar phi)")
    static, dyn = split_run(run)
    return _start_one(traced_params(params), drivers.replica_start_input(run, replica, params.N),
                      static, dyn)


def advance_windows(params: Params, run: RunSpec, carry: Carry, *, n_windows: int,
                    window_chunks: int, phi0=None, rate: float = 0.0, j0: int = 0,
                    bar: Progress | None = None, on_window=None):
    """Advance ``carry`` by ``n_windows`` windows of ``window_chunks`` chunks (of
    ``run.chunk`` grid steps) with the angle schedule phi_j = phi0 + rate (j + 1/2) T_c
    (radians; rate in rad per time unit; phi0 defaults to ``params.phi``; chunk indices start
    at ``j0``). One compiled call per window (progress, blow-up checks, checkpoints between
    windows). Returns (carry, next chunk index, records: numpy arrays with a leading window
    axis). ``on_window(carry, j, records_so_far)`` is called after each window."""
    # one pile in the lax.map layout whatever run.batching says: the arithmetic of the pile
    # alone (under vmap a batch of one rounds differently for some integrators, e.g. imex)
    static, dyn = split_run(dataclasses.replace(run, batching="map"))
    static = drivers.steps_static(static)
    phi0 = float(params.phi) if phi0 is None else float(phi0)
    dt = jnp.asarray
    recs = []
    j = int(j0)
    # a batch of one pile, phi = phi0: the program of the reproduction's batches (one pile per
    # call, windows_batch), so a ramp and the steady points of the same N share it
    tp = jax.tree_util.tree_map(lambda x: np.asarray(x, default_dtype())[None],
                                params.replace(phi=phi0))
    one = lambda x: np.asarray(x)[None]
    for _ in range(int(n_windows)):
        carry, r = windows_batch(tp, jax.tree_util.tree_map(one, carry), dt(j),
                                 dt(rate, default_dtype()), dt(int(window_chunks)), static, dyn)
        jax.block_until_ready(carry.e_prev)
        carry = jax.tree_util.tree_map(lambda x: np.asarray(x)[0], carry)
        j += int(window_chunks)
        raise_if_bad(carry, 1, 1, params.replace(phi=np.float64(float(r["phi"][0]))), run,
                      partial=True)
        recs.append({k: np.asarray(v)[0] for k, v in r.items()})
        if bar is not None:
            bar.update(int(window_chunks) * run.chunk)
        if on_window is not None:
            on_window(carry, j, recs)
    return carry, j, _stack(recs, params.N)


def _stack(recs, N):
    if not recs:
        return {}
    return {k: np.stack([r[k] for r in recs]) for k in recs[0]}


def steady(params: Params, run: RunSpec, replica: int = 0, bar: Progress | None = None,
           carry: Carry | None = None):
    """One replica at the fixed angle ``params.phi``: ``run.t_transient`` then
    ``run.batches`` batches covering ``run.t_average`` (both rounded to whole chunks).
    Returns (marks (B + 1, N) at the batch boundaries, batch durations (B,), the final window
    records (snapshots of held/omega/theta at each batch end), the final carry).
    ``carry``: continue from this state (e.g. the end of the previous angle of a staircase)
    instead of a fresh ``run.start``. Raises ``ValueError`` when ``run.t_average`` holds no
    whole chunk; warns when ``run.batches`` is more than its chunks."""
    check_args(params, run)
    n_tr = _chunks(run, run.t_transient, "t_transient")
    n_av = _chunks(run, run.t_average, "t_average")
    T_c = run.chunk * run.dt
    if n_av == 0:
        raise ValueError(f"t_average = {run.t_average:g} holds no averaging window: the one-pile "
                         f"runs average over whole chunks of chunk * dt = {T_c:g}; give "
                         f"t_average >= {T_c:g}")
    if run.batches > n_av:
        warnings.warn(f"batches = {run.batches} is more than the {n_av} chunks of the averaging "
                      f"window (t_average = {run.t_average:g}, chunk * dt = {T_c:g}): using "
                      f"{n_av} batches of one chunk each", stacklevel=2)
    B = max(1, min(run.batches, n_av))
    per = max(1, n_av // B) if n_av else 0
    carry = start(params, run, replica) if carry is None else carry
    if n_tr:
        carry, j, _ = advance_windows(params, run, carry, n_windows=1, window_chunks=n_tr, bar=bar)
    else:
        j = 0
    carry, j, recs = advance_windows(params, run, carry, n_windows=B, window_chunks=per, j0=j,
                                     bar=bar)
    marks = np.concatenate([recs["x0"][:1], recs["x1"]], axis=0)
    durations = recs["t1"] - recs["t0"]
    return marks, durations, recs, carry


def steady_point(params: Params, run: RunSpec, bar: Progress | None = None,
                 carries: list | None = None) -> dict:
    """``run.replicas`` replicas at a fixed angle, one after the other; statistics as
    ``granjax.simulate`` (``observables.summarize``: replica-mean profile, flow measures with
    standard errors) plus ``snapshots``: held masks and |theta'| at every batch end of every
    replica (R, B, N); ``hops_batches``: net hops of each layer in each batch (R, B, N);
    ``carries``: the final state of each replica. ``carries``: start replica r from
    ``carries[r]`` instead of a fresh start (a staircase in angle)."""
    check_args(params, run)
    marks, snaps_h, snaps_w, hops, durs, ends = [], [], [], [], None, []
    for r in range(run.replicas):
        m, durs, recs, end = steady(params, run, r, bar, None if carries is None else carries[r])
        ends.append(end)
        marks.append(m)
        snaps_h.append(recs["held"])
        snaps_w.append(recs["omega"])
        hops.append(recs["hops"])
    stats = summarize(np.stack(marks), durs)
    stats["held_snap"] = np.stack(snaps_h)
    stats["omega_snap"] = np.stack(snaps_w)
    stats["hops_batches"] = np.stack(hops)
    stats["theta_end"] = recs["theta"][-1]
    stats["k_end"] = recs["k"][-1]
    stats["durations"] = durs
    stats["carries"] = ends
    return stats


def save_state(path: Path, carry, j, recs, settings: dict):
    """Checkpoint a ramp (one pile, or a batch: any carry pytree): the carry, the next chunk
    index ``j`` and the window records done so far (a list of dicts of arrays), with the
    settings that must match on resume (``granjax.checkpoint``, written atomically)."""
    arrays = checkpoint.tree_arrays(carry)
    arrays.update({f"rec_{k}": v for k, v in _stack(recs, None).items()})
    checkpoint.save(path, arrays, settings, j=j, n_recs=len(recs))


def load_state(path: Path, template, settings: dict):
    """(carry, j, records) of a ``save_state`` checkpoint; ``template``: a carry of the same
    structure. Refuses other settings (``granjax.checkpoint.load``)."""
    f = checkpoint.load(path, settings, required=("j", "n_recs"))
    carry = checkpoint.tree_from_arrays(f, template, path=path)
    n = int(f["n_recs"])
    keys = [k[4:] for k in f if k.startswith("rec_")]
    recs = [{k: f["rec_" + k][i] for k in keys} for i in range(n)]
    return jax.tree_util.tree_map(jnp.asarray, carry), int(f["j"]), recs


def check_ramp(params: Params, run: RunSpec, *, phi_from_deg: float, phi_to_deg: float,
               rate: float = PAPER_RATE, window: float = 1000.0,
               t_prepare: float = 1000.0) -> tuple[float, int, int, int]:
    """The checks of ``ramp``, before anything is compiled: types, finite angles in (-90, 90)
    deg, a rate > 0 (rad per time unit), a window holding at least one chunk, t_prepare >= 0,
    the step stable at both ends of the ramp (``|rate|`` is used: the sign of the ramp follows
    phi_to - phi_from).

    Returns:
        tuple: (signed rate, chunks per window, chunks of the preparation, windows).

    Raises:
        TypeError: params or run of the wrong type.
        ValueError: a bad value (the message starts with its name: ``rate = ...``).
    """
    check_args(params, run)
    validate_finite("phi_from", phi_from_deg, -90.0, 90.0, lo_open=True, hi_open=True, unit=" deg")
    validate_finite("phi_to", phi_to_deg, -90.0, 90.0, lo_open=True, hi_open=True, unit=" deg")
    validate_finite("rate", abs(rate), 0.0, None, lo_open=True, unit=" rad per time unit")
    validate_finite("window", window, 0.0, None, lo_open=True)
    rate = abs(float(rate))  # the sign follows phi_to - phi_from
    T_c = run.chunk * run.dt
    w_chunks = _chunks(run, window, "window")
    if w_chunks < 1:
        raise ValueError(f"window = {window:g} holds no chunk: windows are whole chunks of "
                         f"chunk * dt = {T_c:g} time units; give window >= {T_c:g}")
    n_prep = _chunks(run, t_prepare, "t_prepare")
    sign = 1.0 if phi_to_deg >= phi_from_deg else -1.0
    span = math.radians(abs(phi_to_deg - phi_from_deg))
    n_win = max(1, int(math.ceil(span / rate / (w_chunks * T_c) - 1e-9)))
    if n_win > 1_000_000:
        raise ValueError(f"rate = {rate:g} rad per time unit makes {n_win} windows of {window:g} "
                         f"from {phi_from_deg:g} to {phi_to_deg:g} deg; at most 1000000")
    for phi_end in (phi_from_deg, phi_from_deg + sign * math.degrees(rate * n_win * w_chunks * T_c)):
        run.check_stable(params.replace(phi=math.radians(max(min(phi_end, 89.9), -89.9))))
    return sign * rate, w_chunks, n_prep, n_win


def ramp(params: Params, run: RunSpec, *, phi_from_deg: float, phi_to_deg: float,
         rate: float = PAPER_RATE, window: float = 1000.0, t_prepare: float = 1000.0,
         replica: int = 0, checkpoint: str | os.PathLike | None = None, resume: bool = False,
         progress: bool = False, label: str = "ramp") -> RampResult:
    """Prepare a pile at ``phi_from_deg`` (``run.start``: random or rest) for ``t_prepare``,
    then change the angle at ``|rate|`` rad per time unit (the sign follows phi_to - phi_from)
    until ``phi_to_deg``, averaging over windows of ``window`` time units.

    Returns a ``RampResult`` (a dict of numpy arrays), one entry per ramp window: ``phi_deg``
    (mean angle), ``t`` (window
    midpoint time since the start of the ramp), ``v`` (N,) window-mean profile, ``H_b``,
    ``Gamma_b``, ``H_s``, ``Gamma_s``, ``Q``, ``E`` (Eq. (8) of that profile), ``hops`` (N,),
    ``held_frac`` (N,), ``ke``, and the echo of the settings; ``wall_s``. The state is not
    kept (only the last window's snapshot: ``theta_end``, ``omega_end``, ``held_end``)."""
    rate_s, w_chunks, n_prep, n_win = check_ramp(params, run, phi_from_deg=phi_from_deg,
                                                 phi_to_deg=phi_to_deg, rate=rate, window=window,
                                                 t_prepare=t_prepare)
    p0 = params.replace(phi=math.radians(phi_from_deg))
    T_c = run.chunk * run.dt
    settings = ramp_settings(params, run, phi_from_deg=phi_from_deg, phi_to_deg=phi_to_deg,
                             rate=rate_s, window_chunks=w_chunks, prepare_chunks=n_prep,
                             replica=replica)
    bar = Progress((n_prep + n_win * w_chunks) * run.chunk, label, progress)
    t_start = time.perf_counter()
    ck = Path(checkpoint) if checkpoint is not None else None
    try:
        carry = start(p0, run, replica)
        recs, j = [], 0
        if ck is not None and resume and ck.exists():
            carry, j, recs = load_state(ck, carry, settings)
            bar.update(j * run.chunk)
        if j < n_prep:  # preparation at the fixed angle phi_from (one window, not recorded)
            carry, j, _ = advance_windows(p0, run, carry, n_windows=1, window_chunks=n_prep - j,
                                          j0=j, bar=bar)
            if ck is not None:
                save_state(ck, carry, j, recs, settings)
        phi_ramp0 = math.radians(phi_from_deg) - rate_s * n_prep * T_c  # phi(t) line through
        # phi_from at the start of the ramp, on the global chunk index
        save = (lambda c, jj, rr: save_state(ck, c, jj, recs + rr, settings)) if ck else None
        remaining = n_win - len(recs)
        carry, j, new = advance_windows(p0, run, carry, n_windows=remaining, window_chunks=w_chunks,
                                        phi0=phi_ramp0, rate=rate_s, j0=j, bar=bar, on_window=save)
    finally:
        bar.close()
    allrecs = recs + ([{k: v[i] for k, v in new.items()} for i in range(remaining)] if new else [])
    return ramp_result(_stack(allrecs, params.N), rate=rate_s, window=w_chunks * T_c,
                       t_prepare=n_prep * T_c, wall_s=time.perf_counter() - t_start)


def ramp_settings(params: Params, run: RunSpec, *, phi_from_deg: float, phi_to_deg: float,
                  rate: float, window_chunks: int, prepare_chunks: int, replica) -> dict:
    """What a ramp's checkpoint must match on resume: the parameters, the schedule (signed
    rate in rad per time unit, window and preparation in chunks), the replica (an int, or the
    list of a batch) and the run's settings."""
    return dict(N=params.N, phi_s=float(params.phi_s), rho=float(params.rho), J=float(params.J),
                phi_from_deg=phi_from_deg, phi_to_deg=phi_to_deg, rate=rate,
                window_chunks=window_chunks, prepare_chunks=prepare_chunks, replica=replica,
                run=dict(dt=run.dt, start=run.start, seed=run.seed, method=run.method_name,
                         model=run.model, chunk=run.chunk, v_catch=run.v_catch,
                         theta_catch=run.theta_catch, omega0=run.omega0))


def ramp_result(R: dict, *, rate: float, window: float, t_prepare: float,
                wall_s: float) -> RampResult:
    """A ramp's ``RampResult`` from its window records ``R`` (``run_window``'s records of one
    pile, stacked: leading window axis), the signed rate (rad per time unit), the window and
    preparation lengths (time units) and the wall time."""
    v = np.cumsum((R["x1"] - R["x0"]) / (R["t1"] - R["t0"])[:, None], axis=-1)
    meas = flow_measures(v)
    out = dict(phi_deg=np.degrees(R["phi"]), t=0.5 * (R["t0"] + R["t1"]) - t_prepare, v=v,
               hops=R["hops"], held_frac=R["held_frac"], ke=R["ke"],
               theta_end=R["theta"][-1], omega_end=R["omega"][-1], held_end=R["held"][-1],
               rate=rate, window=window, t_prepare=t_prepare, wall_s=wall_s)
    out.update({k: np.asarray(val) for k, val in meas.items()})
    return RampResult(out)
