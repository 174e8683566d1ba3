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
"""

from __future__ import annotations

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
from .progress import Progress
from .results import RampResult
from .system import System

__all__ = ["with_angle", "chunk_angles", "start", "advance_windows", "steady", "steady_point",
           "ramp", "RAD_PER_DEG", "PAPER_RATE"]

RAD_PER_DEG = math.pi / 180.0
PAPER_RATE = 1e-5
"""The paper's ramp rate, rad per time unit (Sec. III C)."""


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

@eqx.filter_jit
def _start_one(params: Params, key, static, dyn) -> Carry:
    run = traced_run(static, dyn)
    sys = drivers.system_of(params, run)
    return drivers.start(sys, key, run)


@eqx.filter_jit
def _windows(params: Params, carry: Carry, j0, phi0, rate, n_chunks, static, dyn,
             n_windows: int):
    """``n_windows`` windows (a ``lax.scan``) of ``n_chunks`` chunks each (traced: no
    recompilation for other lengths). Returns the carry, the next chunk index and one record
    per window."""
    run = traced_run(static, dyn)
    sys0 = drivers.system_of(params, run)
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

    def window(state, _):
        c, j = state
        x0, k0, t0 = sys0.displacement(c.st.theta, c.st.k), c.st.k, c.st.t
        zero = jnp.zeros((), dtype)
        c, j, s_phi, s_held, s_ke = jax.lax.fori_loop(
            0, n_chunks, chunk, (c, j, zero, jnp.zeros(sys0.N, dtype), zero))
        n = jnp.maximum(n_chunks, 1).astype(dtype)
        rec = dict(phi=s_phi / n, t0=t0, t1=c.st.t, x0=x0, x1=sys0.displacement(c.st.theta, c.st.k),
                   hops=c.st.k - k0, held_frac=s_held / n, ke=s_ke / n, held=c.st.held,
                   omega=c.st.omega, theta=c.st.theta, k=c.st.k)
        return (c, j), rec

    (carry, j), recs = jax.lax.scan(window, (carry, j0), None, length=n_windows)
    return carry, j, recs


# ------------------------------------------------------------------------ the user's edge

def _key(run: RunSpec, replica: int):
    return jax.random.fold_in(jax.random.PRNGKey(run.seed), replica)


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
    return _start_one(traced_params(params), _key(run, replica), static, dyn)


def advance_windows(params: Params, run: RunSpec, carry: Carry, *, n_windows: int,
                    window_chunks: int, phi0=None, rate: float = 0.0, j0: int = 0,
                    bar: Progress | None = None, on_window=None):
    """Advance ``carry`` by ``n_windows`` windows of ``window_chunks`` chunks (of
    ``run.chunk`` grid steps) with the angle schedule phi_j = phi0 + rate (j + 1/2) T_c
    (radians; rate in rad per time unit; phi0 defaults to ``params.phi``; chunk indices start
    at ``j0``). One compiled call per window (progress, blow-up checks, checkpoints between
    windows). Returns (carry, next chunk index, records: numpy arrays with a leading window
    axis). ``on_window(carry, j, records_so_far)`` is called after each window."""
    static, dyn = split_run(run)
    phi0 = float(params.phi) if phi0 is None else float(phi0)
    dt = jnp.asarray
    recs = []
    j = int(j0)
    tp = traced_params(params)
    for _ in range(int(n_windows)):
        carry, jj, r = _windows(tp, carry, dt(j), dt(phi0, default_dtype()), dt(rate, default_dtype()),
                                dt(int(window_chunks)), static, dyn, 1)
        jax.block_until_ready(carry.e_prev)
        j = int(jj)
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


def _save_checkpoint(path: Path, carry, j, recs, settings: dict):
    arrays = checkpoint.tree_arrays(carry)
    arrays.update({f"rec_{k}": v for k, v in _stack(recs, None).items()})
    checkpoint.save(path, arrays, settings, j=j, n_recs=len(recs))


def _load_checkpoint(path: Path, template, settings: dict):
    f = checkpoint.load(path, settings, required=("j", "n_recs"))
    carry = checkpoint.tree_from_arrays(f, template, path=path)
    n = int(f["n_recs"])
    keys = [k[4:] for k in f if k.startswith("rec_")]
    recs = [{k: f["rec_" + k][i] for k in keys} for i in range(n)]
    return jax.tree_util.tree_map(jnp.asarray, carry), int(f["j"]), recs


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
    check_args(params, run)
    validate_finite("rate", abs(rate), 0.0, None, lo_open=True, unit=" rad per time unit")
    validate_finite("window", window, 0.0, None, lo_open=True)
    validate_finite("phi_from", phi_from_deg, -90.0, 90.0, lo_open=True, hi_open=True, unit=" deg")
    validate_finite("phi_to", phi_to_deg, -90.0, 90.0, lo_open=True, hi_open=True, unit=" deg")
    p0 = params.replace(phi=math.radians(phi_from_deg))
    sign = 1.0 if phi_to_deg >= phi_from_deg else -1.0
    rate_s = sign * abs(rate)
    T_c = run.chunk * run.dt
    w_chunks = max(1, _chunks(run, window, "window"))
    n_prep = _chunks(run, t_prepare, "t_prepare")
    span = math.radians(abs(phi_to_deg - phi_from_deg))
    n_win = max(1, int(math.ceil(span / abs(rate) / (w_chunks * T_c) - 1e-9)))
    for phi_end in (phi_from_deg, phi_from_deg + sign * math.degrees(abs(rate) * n_win * w_chunks * T_c)):
        run.check_stable(params.replace(phi=math.radians(phi_end)))
    settings = dict(N=params.N, phi_s=float(params.phi_s), rho=float(params.rho), J=float(params.J),
                    phi_from_deg=phi_from_deg, phi_to_deg=phi_to_deg, rate=rate_s,
                    window_chunks=w_chunks, prepare_chunks=n_prep, replica=replica,
                    run=dict(dt=run.dt, start=run.start, seed=run.seed, method=run.method_name,
                             model=run.model, chunk=run.chunk, v_catch=run.v_catch,
                             theta_catch=run.theta_catch, omega0=run.omega0))
    bar = Progress((n_prep + n_win * w_chunks) * run.chunk, label, progress)
    t_start = time.perf_counter()
    ck = Path(checkpoint) if checkpoint is not None else None
    try:
        carry = start(p0, run, replica)
        recs, j = [], 0
        if ck is not None and resume and ck.exists():
            carry, j, recs = _load_checkpoint(ck, carry, settings)
            bar.update(j * run.chunk)
        if j < n_prep:  # preparation at the fixed angle phi_from (one window, not recorded)
            carry, j, _ = advance_windows(p0, run, carry, n_windows=1, window_chunks=n_prep - j,
                                          j0=j, bar=bar)
            if ck is not None:
                _save_checkpoint(ck, carry, j, recs, settings)
        phi_ramp0 = math.radians(phi_from_deg) - rate_s * n_prep * T_c  # phi(t) line through
        # phi_from at the start of the ramp, on the global chunk index
        save = (lambda c, jj, rr: _save_checkpoint(ck, c, jj, recs + rr, settings)) if ck else None
        remaining = n_win - len(recs)
        carry, j, new = advance_windows(p0, run, carry, n_windows=remaining, window_chunks=w_chunks,
                                        phi0=phi_ramp0, rate=rate_s, j0=j, bar=bar, on_window=save)
    finally:
        bar.close()
    allrecs = recs + ([{k: v[i] for k, v in new.items()} for i in range(remaining)] if new else [])
    R = _stack(allrecs, params.N)
    v = np.cumsum((R["x1"] - R["x0"]) / (R["t1"] - R["t0"])[:, None], axis=-1)
    meas = flow_measures(v)
    t_ramp0 = n_prep * T_c
    out = dict(phi_deg=np.degrees(R["phi"]), t=0.5 * (R["t0"] + R["t1"]) - t_ramp0, v=v,
               hops=R["hops"], held_frac=R["held_frac"], ke=R["ke"],
               theta_end=R["theta"][-1], omega_end=R["omega"][-1], held_end=R["held"][-1],
               rate=rate_s, window=w_chunks * T_c, t_prepare=n_prep * T_c,
               wall_s=time.perf_counter() - t_start)
    out.update({k: np.asarray(val) for k, val in meas.items()})
    return RampResult(out)
