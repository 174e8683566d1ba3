"""Sensitivities of the flow measures to the parameters (phi, rho, J, phi_s) by autodiff.

Which gradient to trust when (see ``docs/sensitivities.md``):

* ``method="periodic"`` (N = 1, the default there): one grain on its periodic downhill orbit.
  The mean velocity is averaged over **whole periods**, between two forward trap crossings
  t_a < t_b: v = 2 sin(phi_s) (k_b - k_a) / (t_b - t_a). Its derivative is that of the two
  crossing times, which the stick-slip integrator differentiates by the implicit function
  theorem (``granjax.integrators.stickslip``): the saltation term of the kink is included. It
  agrees with the derivative of the closed-form orbit (``granjax.exact``) to ~1e-7 relative at
  dt = 0.01 (``tests/test_grad.py``). A fixed window [t0, t1] instead carries a phase term
  d x(t1)/dp whose size grows like t1 (the orbit's phase drifts with the period), so the
  derivative of a fixed-window average does **not** converge as the window grows; a smooth
  window (weights exp(-1/(s(1-s))), s the time through the window) suppresses it. All three are
  returned by ``one_grain_observables`` so they can be compared on the same run.
* ``method="trajectory"`` (any N): ``jax.jacfwd`` / ``jax.grad`` of the fixed-window average
  of one or several runs (``granjax.drivers.run_pile``). That is the exact derivative of a
  finite-time quantity of the discrete scheme. For the flowing pile (chaotic: tangents grow like
  exp(lambda t), lambda ~ 2 per time unit for the naive scheme) it is astronomically large for
  long windows and **is not the derivative of the long-time average**; trust it only over
  horizons shorter than a few 1/lambda, or for a pile that is not chaotic.
* ``method="fd"`` (a pile, the default for N > 1):
  ``granjax.sensitivity.shadowing.fd_gradient``, central finite differences of the ensemble mean
  with common random numbers (each replica's prepared state is run at p - h and at p + h), read
  over the second half of ``t_average``. It is the estimator of d<O>/dp that stays valid for the
  flowing pile, whose depth responds to a parameter over hundreds of time units
  (``docs/sensitivity_chaotic.md``: at N = 50, 20 deg it agrees with the slope of the
  reproduction's H_b(phi) fit). It needs long runs (t_average of several hundred time units) and
  several replicas for a useful error bar.
* ``method="windowed"``: ``granjax.sensitivity.shadowing.windowed_gradient``, an ensemble of
  windowed tangents of length tau. It is the response over a short horizon tau only: at N = 50
  and 18-22 deg it misses ~99 % of d<H_b>/dphi (the depth responds much more slowly than the
  tangent stays predictable), so it is **not** an estimate of the stationary gradient there.
* ``method="closed_form"`` (N = 1): the derivative of ``granjax.exact``'s orbit (no
  simulation), the reference the others are checked against.

A plain fixed-step RK4 run (``RunSpec(method="naive")``) differentiated through its steps
misses the saltation term at every crossing: its gradient of the one-grain mean velocity is
wrong by O(1) however small dt (``tests/test_grad.py`` measures it).

Modes: ``mode="forward"`` (``jax.jacfwd``, ``loop_kind="lax"``: cost ~ (1 + number of
parameters) runs, memory of one run) or ``"reverse"`` (``jax.jacrev``, ``loop_kind=
"checkpointed"``: the event loop is recursively checkpointed with a fixed number of checkpoints,
so memory does not grow with the run's length, ``benchmarks/speed/grad_memory.py``). With at most
four parameters forward mode is the cheaper one and the default.

Conventions: ``Params`` in radians; derivatives are per radian for phi and phi_s, per unit of
rho and J (m d^2). Velocities in (g d)^1/2, times in (d/g)^1/2, H_b in grain diameters (layers),
Gamma_s in (g/d)^1/2. Observables (Eq. (8) and Sec. III B): Q = sum v_n, E = sum v_n^2,
H_b = 4 Q^2 / (3 E), v_top = v_N, Gamma_s = v_N - v_(N-1) (v_0 = 0: the fixed bottom), and
``profile`` (v_1..v_N). A pile at rest has H_b = 0 with zero gradient (never NaN). The table
of observables, parameters and units is ``granjax.sensitivity.table``.
"""

from __future__ import annotations

import functools
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .. import exact
from ..drivers import SimulationError, batch_lengths, check_inputs, run_pile
from ..integrators import naive, stickslip
from ..integrators.loops import while_loop
from ..observables import sem
from ..params import Params, RunSpec
from ..system import make_system
from . import shadowing
from .table import (
    ENSEMBLE_OBSERVABLES,
    METHODS,
    PARAMETERS,
    UNITS,
    as_float,
    check_observable,
    check_wrt,
    flow_measures,
    observable_of,
)

__all__ = ["observables_of", "one_grain_observables", "one_grain_jacobian", "mean_observable",
           "gradient", "smooth_weight", "naive_step", "one_grain_table", "CHECKPOINTS"]

CHECKPOINTS = 1024
"""Checkpoints of the reverse-mode event loop (``granjax.integrators.loops.while_loop``: equinox's
recursive checkpointing): a fixed number, so memory does not grow with the run's length
(``CHECKPOINTS`` copies of the loop's carry, whose largest part is the N x N matrix P: roughly
1024 x 8 (N^2 + 12 N) bytes, i.e. well under 1 MB at N = 1 (measured 0.7 MB peak,
``benchmarks/speed/grad_memory.py``) and ~20 MB at N = 50 (estimate)). Up to (c + 1)(c + 2) / 2
~ 5e5 sub-steps (T ~ 5000 time units at dt = 0.01) the backward pass recomputes each step about
once; longer runs recompute more (time, not memory, grows)."""


def _keys(run: RunSpec, key=None):
    """Replica r's key: fold_in(key, r), key = PRNGKey(run.seed) by default (as ``simulate``)."""
    base = jax.random.PRNGKey(run.seed) if key is None else key
    return jnp.stack([jax.random.fold_in(base, r) for r in range(run.replicas)])


# ------------------------------------------------------------------ any N: fixed window

def observables_of(params: Params, run: RunSpec, key=None, *, loop_kind: str = "lax") -> dict:
    """Flow measures of one fixed-window run set, as differentiable functions of ``params``.

    Runs ``run.replicas`` replicas (keys as ``simulate``) through ``granjax.drivers.run_pile``
    (``lax.map`` over replicas), averages the mean profiles over replicas and returns
    ``flow_measures`` of that profile, plus ``v_replicas`` (R, N) and ``v_batches`` (R, B, N)
    (the batch-mean profiles, for error bars). Traceable: use under ``jax.jacfwd``
    (``loop_kind="lax"``), ``jax.grad`` / ``jax.jacrev`` (``loop_kind="checkpointed"``) and
    ``jax.vmap`` (over a leading axis of the parameters).

    This is the average over a *finite* window; for the chaotic pile its derivative grows like
    exp(lambda t_average) and is not the derivative of the long-time average (module docstring).

    Args:
        params: ``Params`` (radians; traced values allowed).
        run: ``RunSpec`` (dt, t_transient, t_average in (d/g)^1/2, replicas R, batches B,
            seed, integrator).
        key: a ``jax.random`` key (default ``PRNGKey(run.seed)``; replica r uses
            ``fold_in(key, r)``).
        loop_kind: "lax" (forward mode) or "checkpointed" (reverse mode).

    Returns:
        dict: the ``OBSERVABLES`` of the replica-mean profile (``flow_measures``: scalars,
        ``profile`` (N,)), ``v_replicas`` (R, N) and ``v_batches`` (R, B, N), velocities in
        (g d)^1/2.
    """
    lengths = np.asarray(batch_lengths(run), float) * run.dt
    total = float(lengths.sum())

    def one(k):
        out = run_pile(params, k, run, loop_kind=loop_kind)
        return out["marks"]

    marks = lax.map(one, _keys(run, key))  # (R, B + 1, N)
    if total > 0:
        v_rep = jnp.cumsum((marks[:, -1] - marks[:, 0]) / total, -1)
        v_bat = jnp.cumsum((marks[:, 1:] - marks[:, :-1]) / jnp.asarray(lengths)[None, :, None], -1)
    else:
        v_rep = jnp.zeros(marks.shape[::2])
        v_bat = jnp.zeros((marks.shape[0], 1, marks.shape[-1]))
    out = flow_measures(v_rep.mean(0))
    out.update(v_replicas=v_rep, v_batches=v_bat)
    return out


# ------------------------------------------------------------------ N = 1: whole periods

def smooth_weight(s):
    """C-infinity window on s in (0, 1): exp(-1 / (s (1 - s))), 0 outside (dimensionless).

    Every derivative vanishes at both ends, so the window's average of a periodic signal
    converges faster than any power of (period / window), and so does its parameter derivative
    (the phase term of a fixed window is suppressed).

    Args:
        s: the time through the window, (t - t0) / (t1 - t0) (dimensionless, any shape).

    Returns:
        the (unnormalised) weight, same shape as ``s``, dimensionless; traceable.
    """
    inside = (s > 0) & (s < 1)
    ss = jnp.where(inside, s, 0.5)
    return jnp.where(inside, jnp.exp(-1.0 / (ss * (1.0 - ss))), 0.0)


class _Rec(eqx.Module):
    """What the N = 1 event loop records beside the state (times in (d/g)^1/2)."""

    st: object
    x_grid: jax.Array  # x at the last grid time
    x_a: jax.Array  # x at the window's start (grid time n_tr dt)
    sw_dx: jax.Array  # sum of w * dx over the grid steps of the window
    sw: jax.Array  # sum of w * dt
    t_a: jax.Array  # first forward crossing at t >= t_tr
    k_a: jax.Array
    t_m: jax.Array  # first forward crossing at t >= t_tr + t_average / 2
    k_m: jax.Array
    t_b: jax.Array  # last forward crossing before the window's end
    k_b: jax.Array
    n_a: jax.Array  # 0: no crossing recorded yet; 1: t_a set
    n_m: jax.Array


def _one_grain_loop(sys, st, dyn, n_tr, n_end, v_catch, theta_catch, loop_kind, checkpoints):
    dt, t_tr, t_avg = dyn
    t_mid = t_tr + 0.5 * t_avg
    x0 = sys.displacement(st.theta, st.k)
    z = jnp.zeros((), x0.dtype)
    rec = _Rec(st=st, x_grid=x0, x_a=x0, sw_dx=jnp.zeros_like(x0), sw=z, t_a=z, k_a=z, t_m=z,
               k_m=z, t_b=z, k_b=z, n_a=jnp.array(0), n_m=jnp.array(0))
    cap = st.n_iter + n_end * stickslip.MAX_ITER_PER_STEP

    def cond(r):
        return r.st.step < n_end

    def body(r):
        old = r.st
        s = stickslip.iterate(sys, old, dt, v_catch, loop_kind, theta_catch, n_end, cap)
        x = sys.displacement(s.theta, s.k)
        # a forward crossing happened in this sub-step: s.t is its (differentiable) time and
        # theta = +phi_s, the same point of the orbit every period
        fwd = (jnp.sum(s.k) > jnp.sum(old.k)) & (s.t >= t_tr)
        first = fwd & (r.n_a == 0)
        later = fwd & (r.n_a > 0)
        mid = fwd & (r.n_m == 0) & (s.t >= t_mid)
        k = jnp.sum(s.k)
        # a grid step ended: the window's increments of x (fixed and smooth windows)
        stepped = s.step > old.step
        w = smooth_weight(((s.step.astype(dt.dtype) - 0.5) * dt - t_tr) / t_avg)
        w = jnp.where(stepped & (s.step > n_tr), w, 0.0)
        at_start = stepped & (s.step == n_tr)
        return _Rec(
            st=s, x_grid=jnp.where(stepped, x, r.x_grid), x_a=jnp.where(at_start, x, r.x_a),
            sw_dx=r.sw_dx + w * (x - r.x_grid), sw=r.sw + w * dt,
            t_a=jnp.where(first, s.t, r.t_a), k_a=jnp.where(first, k, r.k_a),
            t_m=jnp.where(mid, s.t, r.t_m), k_m=jnp.where(mid, k, r.k_m),
            t_b=jnp.where(later, s.t, r.t_b), k_b=jnp.where(later, k, r.k_b),
            n_a=r.n_a + fwd.astype(r.n_a.dtype), n_m=r.n_m + mid.astype(r.n_m.dtype))

    return while_loop(cond, body, rec, kind=loop_kind,
                           checkpoints=checkpoints if loop_kind == "checkpointed" else None,
                           max_steps=None)


def _one_grain_start(sys, key, omega0):
    """Launched start: theta = +phi_s (just after a crossing), theta' = -omega0 (1 + U(0, 1)).
    The initial condition carries no gradient (the orbit forgets it)."""
    th = lax.stop_gradient(sys.phi_s) * jnp.ones(1, sys.phi.dtype)
    om = -omega0 * (1.0 + jax.random.uniform(key, (1,), sys.phi.dtype))
    return lax.stop_gradient(th), lax.stop_gradient(om)


def _one_grain_replica(params: Params, key, dyn, n_tr, n_end, statics):
    loop_kind, checkpoints = statics
    dt, t_tr, t_avg, omega0, v_catch, theta_catch = dyn
    sys = make_system(params)
    th, om = _one_grain_start(sys, key, omega0)
    st = stickslip.init_state(sys, th, om, jnp.zeros(1, bool), loop_kind)
    r = _one_grain_loop(sys, st, (dt, t_tr, t_avg), n_tr, n_end, v_catch, theta_catch,
                        loop_kind, checkpoints)
    two_s = 2.0 * jnp.sin(sys.phi_s)
    ok = r.n_a >= 3  # at least two whole periods

    def rate(k1, k0, t1, t0):
        span = t1 - t0
        return jnp.where(span > 0, two_s * (k1 - k0) / jnp.where(span > 0, span, 1.0), jnp.nan)

    halves_ok = ok & (r.n_m > 0) & (r.k_m - r.k_a >= 1) & (r.k_b - r.k_m >= 1)
    v_per = jnp.where(ok, rate(r.k_b, r.k_a, r.t_b, r.t_a), jnp.nan)
    v_h1 = jnp.where(halves_ok, rate(r.k_m, r.k_a, r.t_m, r.t_a), jnp.nan)
    v_h2 = jnp.where(halves_ok, rate(r.k_b, r.k_m, r.t_b, r.t_m), jnp.nan)
    x1 = sys.displacement(r.st.theta, r.st.k)
    v_fix = jnp.sum(x1 - r.x_a) / t_avg
    v_smooth = jnp.sum(r.sw_dx) / jnp.where(r.sw > 0, r.sw, 1.0)
    return dict(v_periodic=v_per, v_half1=v_h1, v_half2=v_h2, v_fixed=v_fix, v_smooth=v_smooth,
                periods=jnp.where(ok, r.k_b - r.k_a, 0.0), hops=jnp.sum(r.st.k),
                catches=r.st.n_catches, stalled=r.st.stalled, t_a=r.t_a, t_b=r.t_b)


def naive_step(sys, theta, omega, k, dt):
    """One step of the naive scheme: ``granjax.integrators.naive.step`` (classical RK4 of
    theta'' = K^-1 W g(theta, theta') with the force of the current cell, then theta wrapped
    into [-phi_s, phi_s), k += hops), without the dissipated-energy component. Runs under
    ``jax.jvp`` / ``jax.jacfwd``.

    Args:
        sys: the pile's ``System`` (``granjax.system.make_system``), N layers.
        theta: angles (N,), radians.
        omega: angular velocities (N,), radians per (d/g)^1/2.
        k: trap indices (N,) (float; counts of the hops).
        dt: time step, in (d/g)^1/2.

    Returns:
        (theta (N,), omega (N,), k (N,)) after the step, in the same units.
    """
    th, om, k, _ = naive.step(sys, theta, omega, k, jnp.zeros((), theta.dtype), dt)
    return th, om, k


def _one_grain_replica_naive(params: Params, key, dyn, n_tr, n_end):
    """The baseline on the same case: fixed-step RK4 with angles wrapped after each step
    (``naive_step``). No crossing is located, so only the fixed and smooth windows exist."""
    dt, t_tr, t_avg, omega0, _, _ = dyn
    sys = make_system(params)
    th, om = _one_grain_start(sys, key, omega0)
    k = jnp.zeros_like(th)
    x0 = sys.displacement(th, k)

    def body(i, c):
        th, om, k, x_prev, x_a, sw_dx, sw = c
        th, om, k = naive_step(sys, th, om, k, dt)
        x = sys.displacement(th, k)
        w = jnp.where(i + 1 > n_tr, smooth_weight(((i + 0.5) * dt - t_tr) / t_avg), 0.0)
        return (th, om, k, x, jnp.where(i + 1 == n_tr, x, x_a), sw_dx + w * (x - x_prev),
                sw + w * dt)

    th, om, k, _, x_a, sw_dx, sw = lax.fori_loop(
        0, n_end, body, (th, om, k, x0, x0, jnp.zeros_like(x0), jnp.zeros((), x0.dtype)))
    nan = jnp.full((), jnp.nan, x0.dtype)
    x1 = sys.displacement(th, k)
    return dict(v_periodic=nan, v_half1=nan, v_half2=nan, v_fixed=jnp.sum(x1 - x_a) / t_avg,
                v_smooth=jnp.sum(sw_dx) / jnp.where(sw > 0, sw, 1.0), periods=jnp.zeros(()),
                hops=jnp.sum(k), catches=jnp.zeros((), jnp.int32),
                stalled=jnp.zeros((), jnp.int32), t_a=nan, t_b=nan)


def _check_one_grain_method(run: RunSpec) -> None:
    """The one-grain loops integrate with stickslip (event-located) or the naive step only."""
    if run.method not in ("stickslip", "naive"):
        raise ValueError(f"run.method = {run.method!r}: the one-grain gradients integrate with "
                         "'stickslip' or 'naive'")


def _one_grain_dyn(run: RunSpec):
    f = lambda x: jnp.asarray(x, jnp.result_type(float))
    n_tr, n_avg = run.n_steps(run.t_transient), run.n_steps(run.t_average)
    dyn = tuple(f(x) for x in (run.dt, n_tr * run.dt, n_avg * run.dt, run.omega0, run.v_catch,
                               run.theta_catch))
    return dyn, n_tr, n_tr + n_avg


def _lengths(run: RunSpec, n_tr: int, n_end: int):
    """The grid steps of the transient and of the whole run as traced integers."""
    return jnp.asarray(n_tr), jnp.asarray(n_end)


def one_grain_observables(params: Params, run: RunSpec, key=None, *, loop_kind: str = "lax",
                          checkpoints: int = CHECKPOINTS) -> dict:
    """One grain (N = 1) on its periodic orbit: the mean velocity three ways, traceable.

    Each replica starts at theta = +phi_s with theta' = -omega0 (1 + U(0, 1)) (no gradient:
    the orbit attracts, a perturbation shrinks by exp(-4 rho phi_s / (1 + J)) per period),
    is integrated by the stick-slip scheme for ``run.t_transient`` + ``run.t_average`` and
    gives, for the window [t_transient, t_transient + t_average]:

    * ``v_periodic``: 2 sin(phi_s) (k_b - k_a) / (t_b - t_a) between the first and the last
      forward crossing in the window (whole periods; NaN if fewer than two periods);
      ``v_half1``, ``v_half2``: the same over the periods of each half of the window;
    * ``v_fixed``: (x(t1) - x(t0)) / t_average (fixed window: carries the phase term);
    * ``v_smooth``: the ``smooth_weight``-weighted mean of the grid-step increments of x;
    * ``periods``, ``hops``, ``catches``, ``stalled``: counters.

    Each value is the mean over ``run.replicas`` replicas, and ``*_replicas`` holds them per
    replica. Velocities in (g d)^1/2. ``loop_kind``: "lax" (forward mode) or "checkpointed"
    (reverse mode, ``checkpoints`` fixed: memory flat in the run's length). The run settings
    (dt, durations, omega0, v_catch, theta_catch) are traced values: changing them does not
    recompile.

    With ``run.method == "naive"`` the same start is integrated by the naive scheme
    (``naive_step``: fixed-step RK4, angles wrapped; forward mode only): ``v_fixed`` and
    ``v_smooth`` exist, the whole-period entries are NaN (no crossing is located).

    Args:
        params: ``Params`` with N = 1 (radians; traced values allowed).
        run: ``RunSpec`` (dt, t_transient, t_average in (d/g)^1/2, replicas R, seed,
            omega0, v_catch, theta_catch; method "stickslip" or "naive").
        key: a ``jax.random`` key (default ``PRNGKey(run.seed)``).
        loop_kind: "lax" (forward mode) or "checkpointed" (reverse mode).
        checkpoints: checkpoints of the reverse-mode loop (``CHECKPOINTS``).

    Returns:
        dict of arrays: ``v_periodic``, ``v_half1``, ``v_half2``, ``v_fixed``, ``v_smooth``
        (scalars, replica means, (g d)^1/2), the same per replica as ``*_replicas`` (R,),
        and the counters ``periods``, ``hops``, ``catches``, ``stalled`` (sums over replicas).
    """
    if params.N != 1:
        raise ValueError(f"N = {params.N} : the periodic orbit (whole-period averages) is for "
                         "N = 1; use method 'trajectory' or 'windowed' for a pile")
    dyn, n_tr, n_end = _one_grain_dyn(run)
    _check_one_grain_method(run)
    statics = ("naive",) if run.method == "naive" else (loop_kind, checkpoints)
    return _one_grain_jit(params, _keys(run, key), dyn, *_lengths(run, n_tr, n_end), statics)


def _one_grain_all(params, keys, dyn, n_tr, n_end, statics):
    if statics[0] == "naive":
        per = lax.map(lambda k: _one_grain_replica_naive(params, k, dyn, n_tr, n_end), keys)
    else:
        per = lax.map(lambda k: _one_grain_replica(params, k, dyn, n_tr, n_end, statics), keys)
    out = {k: jnp.mean(v, 0) if k.startswith("v_") else jnp.sum(v, 0) for k, v in per.items()
           if k not in ("t_a", "t_b")}
    out.update({k + "_replicas": v for k, v in per.items() if k.startswith("v_")})
    return out


_one_grain_jit = eqx.filter_jit(_one_grain_all)


# ------------------------------------------------------------------ the public functions

def _auto_method(params: Params, method: str) -> str:
    if method not in METHODS:
        raise ValueError(f"method = {method!r} must be one of {', '.join(METHODS)}")
    if method == "auto":
        return "periodic" if params.N == 1 else "fd"
    if method in ("periodic", "closed_form") and params.N != 1:
        raise ValueError(f"method = {method!r} is for one grain (N = 1), not N = {params.N}; "
                         "use 'fd' (the chaotic pile) or 'trajectory' (short horizons)")
    return method


def _profile_periodic(out, key="v_periodic"):
    return out[key][None]  # N = 1: the profile is the grain's velocity


def mean_observable(params: Params, run: RunSpec, observable: str, key=None, *,
                    method: str = "auto", loop_kind: str = "lax",
                    checkpoints: int = CHECKPOINTS):
    """The observable of the mean profile as a differentiable function of ``params``.

    ``method``: "periodic" (N = 1, whole periods; "auto" picks it for N = 1),
    "trajectory" (fixed window, any N; "auto" does not pick it: pass it explicitly) or
    "closed_form" (N = 1, ``granjax.exact``). Use under ``jax.jacfwd`` with ``loop_kind="lax"``
    and under ``jax.grad`` with ``loop_kind="checkpointed"`` (``checkpoints``: see
    ``CHECKPOINTS``); ``jax.vmap`` over parameters works.
    Args:
        params: ``Params`` (radians; traced values allowed).
        run: ``RunSpec`` (dt, durations in (d/g)^1/2, replicas, seed, integrator).
        observable: one of ``OBSERVABLES``.
        key: a ``jax.random`` key (default ``PRNGKey(run.seed)``).
        method: "auto", "periodic", "trajectory" or "closed_form" (above).
        loop_kind: "lax" (forward mode) or "checkpointed" (reverse mode).
        checkpoints: checkpoints of the reverse-mode loop.

    Returns:
        the observable, a scalar (or (N,) for ``profile``), in ``UNITS[observable]``; its
        derivatives are per radian for phi and phi_s, per unit for rho and J.
    """
    check_observable(observable)
    m = _auto_method(params, method)
    if m == "windowed":
        raise ValueError("mean_observable has no 'windowed' variant (its estimator is not a "
                         "function to differentiate); call gradient(..., method='windowed') or "
                         "pass method='trajectory' explicitly")
    if m == "closed_form":
        v = exact.one_grain_mean_velocity(params.phi, params.phi_s, params.rho, params.J)
        return observable_of(observable, jnp.reshape(v, (1,)))
    if m == "periodic":
        return observable_of(observable, _profile_periodic(
            one_grain_observables(params, run, key, loop_kind=loop_kind,
                                  checkpoints=checkpoints)))
    return observables_of(params, run, key, loop_kind=loop_kind)[observable]


def gradient(params: Params, run: RunSpec, observable: str = "v_top", wrt=PARAMETERS, *,
             method: str = "auto", mode: str = "auto", key=None,
             checkpoints: int = CHECKPOINTS) -> dict:
    """Value and gradient of a flow measure with respect to ``wrt``, with error bars.

    Args:
        params: ``Params`` (radians), one parameter set.
        run: ``RunSpec`` (dt, durations in (d/g)^1/2, replicas, seed; ``run.method`` picks
            the integrator of method "trajectory").
        observable: one of ``OBSERVABLES`` (a scalar one, or ``profile``).
        wrt: names from ``PARAMETERS`` (a sequence or "phi,rho").
        method: "auto" (N = 1: "periodic"; a pile: "fd"), "periodic", "trajectory", "fd",
            "windowed" or "closed_form" (module docstring: which to trust when).
        mode: "forward" (``jax.jacfwd``), "reverse" (``jax.jacrev`` through the checkpointed
            loop) or "auto" (forward: at most four parameters, so it is the cheaper one;
            reverse for the naive integrator's trajectory gradient, its only mode).
        key: ``jax.random`` key (default ``PRNGKey(run.seed)``; replica r uses fold_in(key, r)).
        checkpoints: checkpoints of the reverse-mode loop (``CHECKPOINTS``).

    Returns:
        a dict of Python floats (lists for ``profile``): ``value`` (in ``UNITS[observable]``),
        ``grad`` {name: d value / d name} (per radian for phi and phi_s, per unit for rho
        and J), ``grad_err`` {name: one standard error, from the spread of the replicas
        (R >= 2) or of batch means / the two half windows (one replica); None where no
        estimate exists}, ``units``, ``method``, ``mode``, ``observable``, ``wrt``, ``wall_s``
        and method-specific entries. Raises ``ValueError`` for bad input or (periodic) a grain
        that does not flow, and ``SimulationError`` for a run or gradient that is not finite;
        never returns NaN silently.
    """
    check_observable(observable)
    wrt = check_wrt(wrt)
    if np.ndim(params.phi) != 0:
        raise ValueError("gradient takes one parameter set (scalar phi)")
    m = _auto_method(params, method)
    if mode not in ("auto", "forward", "reverse"):
        raise ValueError(f"mode = {mode!r} must be one of 'auto', 'forward', 'reverse'")
    naive_traj = m == "trajectory" and run.method == "naive"
    if naive_traj and mode == "forward":
        raise ValueError("mode = 'forward' is not available for the trajectory gradient of the "
                         "naive integrator (diffrax's RK4 step is reverse-mode only); use "
                         "mode 'reverse' or 'auto'")
    mode = ("reverse" if naive_traj else "forward") if mode == "auto" else mode
    t0 = time.perf_counter()
    if m in ("windowed", "fd"):
        res = _shadowing(m, params, run, observable, wrt, key)
    elif m == "closed_form":
        res = _closed_form(params, observable, wrt)
    else:
        check_inputs(params, run)
        if m == "periodic":
            res = _periodic(params, run, observable, wrt, mode, key, checkpoints)
        else:
            res = _trajectory(params, run, observable, wrt, mode, key)
    res.update(method=m, mode=mode if m in ("periodic", "trajectory") else None,
               observable=observable, wrt=list(wrt),
               units=dict(value=UNITS[observable], **{w: UNITS[w] for w in wrt}),
               wall_s=time.perf_counter() - t0)
    _check_finite(res, params)
    return res


def _check_finite(res, params):
    vals = [res["value"]] + [res["grad"][w] for w in res["grad"]]
    if not all(np.all(np.isfinite(np.asarray(v, float))) for v in vals):
        raise SimulationError(
            f"the gradient at phi = {math.degrees(float(params.phi)):g} deg is not finite "
            f"(value {res['value']}, grad {res['grad']}): the run blew up or the observable is "
            "not differentiable there; use a smaller --dt")


def _tolist(x):
    x = np.asarray(x, float)
    return float(x) if x.ndim == 0 else x.tolist()


def _err_or_none(x):
    x = np.asarray(x, float)
    if x.ndim == 0:
        return float(x) if np.isfinite(x) else None
    return [float(v) if np.isfinite(v) else None for v in x]


def _args_of(params: Params, wrt):
    p = as_float(params)
    return p, {w: getattr(p, w) for w in wrt}


def _value_and_jac(fn, args, mode):
    """(fn(args), its Jacobian) in one pass: the primal rides along as ``has_aux``."""
    jac, val = (jax.jacfwd if mode == "forward" else jax.jacrev)(
        lambda a: (lambda o: (o, o))(fn(a)), has_aux=True)(args)
    return val, jac


@eqx.filter_jit
def _one_grain_value_and_jac(p, keys, dyn, n_tr, n_end, statics, mode):
    args = {w: getattr(p, w) for w in PARAMETERS}

    def fn(a):
        out = _one_grain_all(p.replace(**a), keys, dyn, n_tr, n_end, statics)
        vel = {k: v for k, v in out.items() if k.startswith("v_")}
        return vel, out

    jac, val = (jax.jacfwd if mode == "forward" else jax.jacrev)(fn, has_aux=True)(args)
    return val, jac


def one_grain_jacobian(params: Params, run: RunSpec, key=None, *, mode: str = "forward",
                       checkpoints: int = CHECKPOINTS):
    """``one_grain_observables`` and the Jacobian of its velocities with respect to all four
    parameters, in one compiled pass. One compilation serves every run length, dt, seed and
    parameter value (they are traced); only N = 1, the number of replicas, the mode and
    ``checkpoints`` fix the compiled code.

    Args:
        params: ``Params`` with N = 1 (radians).
        run: ``RunSpec`` (as ``one_grain_observables``).
        key: a ``jax.random`` key (default ``PRNGKey(run.seed)``).
        mode: "forward" (``jax.jacfwd``) or "reverse" (``jax.jacrev`` through the
            checkpointed loop; not for the naive integrator).
        checkpoints: checkpoints of the reverse-mode loop.

    Returns:
        (values, jac): values the dict of ``one_grain_observables`` (numpy), jac[name][param]
        the derivative of each velocity entry ``v_*`` (scalars; ``*_replicas``: (R,)) with
        respect to each of ``PARAMETERS``, in (g d)^1/2 per radian for phi and phi_s, per
        unit for rho and J.
    """
    if params.N != 1:
        raise ValueError(f"N = {params.N} : the periodic orbit (whole-period averages) is for "
                         "N = 1; use method 'trajectory' or 'windowed' for a pile")
    if mode not in ("forward", "reverse"):
        raise ValueError(f"mode = {mode!r} must be 'forward' or 'reverse'")
    if run.method == "naive" and mode == "reverse":
        raise ValueError("mode = 'reverse' is not available for the naive one-grain loop (its "
                         "length is traced); use mode 'forward'")
    _check_one_grain_method(run)
    dyn, n_tr, n_end = _one_grain_dyn(run)
    statics = (("naive",) if run.method == "naive" else
               ("lax" if mode == "forward" else "checkpointed", checkpoints))
    val, jac = _one_grain_value_and_jac(as_float(params), _keys(run, key), dyn,
                                        *_lengths(run, n_tr, n_end), statics, mode)
    return (jax.tree_util.tree_map(np.asarray, val), jax.tree_util.tree_map(np.asarray, jac))


def _chain(observable, v, dv):
    """(observable of the N = 1 profile (v,), its derivative) from v and dv/dp, by the chain
    rule (``jax.jvp``); v, dv scalars or (R,) arrays (per replica)."""
    v = jnp.asarray(v, jnp.result_type(float))
    dv = jnp.broadcast_to(jnp.asarray(dv, v.dtype), v.shape)
    val, d = _chain_jvp(observable, v, dv)
    return np.asarray(val), np.asarray(d)


@functools.partial(jax.jit, static_argnums=0)
def _chain_jvp(observable, v, dv):
    # one small program per observable and shape: run eagerly, the jvp's ~15 operations were
    # each compiled on a process's first gradient (~0.5 s)
    f = lambda x: observable_of(observable, jnp.reshape(x, (1,)))
    g = lambda x, dx: jax.jvp(f, (x,), (dx,))
    return g(v, dv) if v.ndim == 0 else jax.vmap(g)(v, dv)


def _periodic(params, run, observable, wrt, mode, key, checkpoints):
    if run.method != "stickslip":
        raise ValueError(f"method = {run.method!r}: whole periods need located crossings, i.e. "
                         "the stickslip integrator (the naive one is differentiable only as "
                         "a 'trajectory' gradient, which misses the saltation term)")
    vals, jac = one_grain_jacobian(params, run, key, mode=mode, checkpoints=checkpoints)
    if (not np.isfinite(vals["v_periodic"]).all() or float(vals["periods"]) < 2 * run.replicas
            or int(vals["catches"]) > 0):
        thr = math.degrees(float(exact.one_grain_threshold(params.phi_s, params.rho, params.J)))
        raise ValueError(
            f"phi = {math.degrees(float(params.phi)):g} deg: the grain was caught in a trap or "
            f"made fewer than two whole periods in the window (t_average = {run.t_average:g}); "
            f"it does not flow (the one-grain threshold is phi_d1 = {thr:.4g} deg; below it, "
            "or with too slow a start, --omega0, there is no periodic orbit to follow) or the "
            "window is too short")
    value, _ = _chain(observable, vals["v_periodic"], 0.0)
    grad, err = {}, {}
    for w in wrt:
        _, grad[w] = _chain(observable, vals["v_periodic"], jac["v_periodic"][w])
        if run.replicas >= 2:
            _, dr = _chain(observable, vals["v_periodic_replicas"], jac["v_periodic_replicas"][w])
            err[w] = _err_or_none(sem(dr))
        else:
            _, d1 = _chain(observable, vals["v_half1"], jac["v_half1"][w])
            _, d2 = _chain(observable, vals["v_half2"], jac["v_half2"][w])
            err[w] = _err_or_none(0.5 * np.abs(d1 - d2))
    src = f"{run.replicas} replicas" if run.replicas >= 2 else "the two half windows"
    return dict(value=_tolist(value), grad={w: _tolist(g) for w, g in grad.items()},
                grad_err=err, error_source=src, periods=int(vals["periods"]),
                catches=int(vals["catches"]))


def _trajectory_outputs(a, p, run, key, observable, loop_kind):
    out = observables_of(p.replace(**a), run, key, loop_kind=loop_kind)
    obs = lambda v: flow_measures(v)[observable]
    return dict(value=out[observable], rep=obs(out["v_replicas"]), bat=obs(out["v_batches"][0]))


@eqx.filter_jit
def _trajectory_jac(args, p, run, key, observable, mode):
    loop_kind = "lax" if mode == "forward" else "checkpointed"
    fn = lambda a: _trajectory_outputs(a, p, run, key, observable, loop_kind)
    return _value_and_jac(fn, args, mode)


def _trajectory(params, run, observable, wrt, mode, key):
    p, args = _args_of(params, wrt)
    key = jax.random.PRNGKey(run.seed) if key is None else key
    vals, jac = _trajectory_jac(args, p, run, key, observable, mode)
    vals, jac = (jax.tree_util.tree_map(np.asarray, t) for t in (vals, jac))
    grad = {w: _tolist(jac["value"][w]) for w in wrt}
    n_bat = np.shape(vals["bat"])[0]
    if run.replicas >= 2:
        err = {w: _err_or_none(sem(jac["rep"][w])) for w in wrt}
        src = f"{run.replicas} replicas"
    elif n_bat >= 2:
        err = {w: _err_or_none(sem(jac["bat"][w])) for w in wrt}
        src = f"{n_bat} batch means"
    else:
        err = {w: None for w in wrt}
        src = "none (one replica, one batch)"
    return dict(value=_tolist(vals["value"]), grad=grad, grad_err=err, error_source=src,
                warning="trajectory gradient of a finite window: for a chaotic pile it is not "
                        "the gradient of the long-time average (docs/sensitivities.md)")


@jax.jit
def _closed_form_jac(x):
    """v of the closed-form orbit and dv/d(phi, phi_s, rho, J) (x in that order, radians)."""
    f = lambda y: exact.one_grain_mean_velocity(y[0], y[1], y[2], y[3])
    return f(x), jax.jacfwd(f)(x)


def _closed_form(params, observable, wrt):
    order = ("phi", "phi_s", "rho", "J")
    x = jnp.asarray([float(getattr(params, w)) for w in order], jnp.result_type(float))
    v, dv = (np.asarray(t) for t in _closed_form_jac(x))
    if not np.isfinite(v):
        raise ValueError(f"phi = {math.degrees(float(params.phi)):g} deg: one grain has no "
                         "periodic downhill orbit there (below the one-grain threshold phi_d1)")
    value, _ = _chain(observable, v, 0.0)
    grad = {w: _tolist(_chain(observable, v, dv[order.index(w)])[1]) for w in wrt}
    return dict(value=_tolist(value), grad=grad, grad_err={w: 0.0 for w in wrt},
                error_source="closed form (exact)")


def _shadowing(method, params, run, observable, wrt, key):
    """``granjax.sensitivity.shadowing.fd_gradient`` ("fd") or ``windowed_gradient``
    ("windowed")."""
    if observable not in ENSEMBLE_OBSERVABLES:
        raise ValueError(f"observable = {observable!r}: method {method!r} supports "
                         f"{', '.join(ENSEMBLE_OBSERVABLES)}")
    name = "fd_gradient" if method == "fd" else "windowed_gradient"
    estimator = getattr(shadowing, name, None)
    if estimator is None:  # a stripped installation (the CLI exits 2 with this message)
        raise NotImplementedError(
            f"method {method!r} needs granjax.sensitivity.shadowing.{name}, which is not "
            "available in this installation; use --method trajectory for a short horizon (not "
            "the gradient of the long-time average)")
    out = estimator(params, run, observable, list(wrt), key=key)
    res = dict(value=_tolist(out["value"]),
               grad={w: _tolist(out["grad"][w]) for w in wrt},
               grad_err={w: _err_or_none(out["grad_err"][w]) for w in wrt},
               error_source=out.get("error_source", f"granjax.sensitivity.shadowing.{name}"))
    if "value_err" in out:
        res["value_err"] = _err_or_none(out["value_err"])
    return res


# ------------------------------------------------------------------ the one-grain table

def one_grain_table(phi_deg: float = 24.0, Ts=(50.0, 100.0, 200.0, 400.0), dts=(0.01,),
                    naive_dts=(0.01, 0.001), t_transient: float = 50.0) -> str:
    """Markdown table: relative error of d v / d p against the closed-form orbit, for the
    whole-period, smooth-window and fixed-window averages (stick-slip, forward mode) and the
    naive scheme's smooth window, one grain at ``phi_deg`` (reference case otherwise).
    ``docs/sensitivities.md`` shows it, made by the command given there.

    Args:
        phi_deg: inclination, in degrees.
        Ts: averaging windows t_average, in (d/g)^1/2.
        dts: time steps of the stick-slip runs, in (d/g)^1/2.
        naive_dts: time steps of the naive runs, in (d/g)^1/2.
        t_transient: transient, in (d/g)^1/2.

    Returns:
        the Markdown table (str), one row per integrator, dt, T and average.
    """
    p = Params.from_degrees(N=1, phi=phi_deg)
    ref = _closed_form(p, "v_top", PARAMETERS)
    g_ex = ref["grad"]
    rows = ["| integrator | dt | T | average | rel. error of v | max rel. error of dv/dp "
            "(phi, rho, J, phi_s) |", "|---|---|---|---|---|---|"]
    for method, steps in (("stickslip", dts), ("naive", naive_dts)):
        for dt in steps:
            for T in Ts:
                run = RunSpec(dt=dt, t_transient=t_transient, t_average=T, method=method)
                vals, jac = one_grain_jacobian(p, run)
                keys = ("v_periodic", "v_smooth", "v_fixed") if method == "stickslip" else \
                    ("v_smooth", "v_fixed")
                for k in keys:
                    ev = abs(float(vals[k]) / ref["value"] - 1)
                    eg = max(abs(float(jac[k][w]) / g_ex[w] - 1) for w in PARAMETERS)
                    rows.append(f"| {method} | {dt:g} | {T:g} | {k[2:]} | {ev:.1e} | {eg:.1e} |")
    return "\n".join(rows)
