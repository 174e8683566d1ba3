"""Gradients of long-time averages of the chaotic pile: ensembles of windowed tangents.

Why not the plain gradient. The flowing pile is chaotic: a tangent (``jax.jvp``) carried
through a whole run grows like exp(lambda t) (lambda = the largest Lyapunov exponent, measured
by ``lyapunov`` below), so d<A>_T/dp of one trajectory of length T is dominated by a term
~ exp(lambda T) / T of random sign, although the derivative of the *ensemble* (or infinitely
long) average is finite. ``benchmarks/studies/sensitivity_chaos.py`` plots both.

The estimator (``windowed_gradient``). After a transient, the averaging time of each replica
is cut into M consecutive windows of length tau. In each window the trajectory goes on as in
an ordinary run (the primal is not restarted) but the tangent of the parameters is restarted
from zero at the window's start and carried by forward mode (event times differentiated by the
implicit function theorem, so the saltation terms at the traps are included). For a window
starting at x0 on the attractor, its tangent at lag s is the response at time s of the state
to a parameter step switched on at the window's start; averaged over windows, the derivative
of the window's mean displacement rate,

    D(tau) = < delta x(tau) > / tau ,        delta x = d(x(t0 + tau) - x(t0))/dp,

is the linear-response integral (1/tau) int_0^tau R(s) ds with R(s) -> d<v>/dp as s grows
(x_n = 2 sin(phi_s) k_n - sin(theta_n) are the exact relative displacements of
``granjax.model.displacement``; the mean velocity profile is v = cumsum(x increments)/time).
Two biases, both measured rather than assumed:

* short windows miss the part of the response slower than tau (bias ~ tau_c / tau for a
  response time tau_c): ``diagnostics["by_tau"]`` gives the estimate for every lag s_j <= tau
  from the same tangents (the tangent at lag s_j of a window of length tau *is* the tangent of
  a window of length s_j), so the tau-dependence comes for free;
* long windows are unbiased but their variance grows like exp(2 lambda tau).
  ``diagnostics["tangent_growth"]`` reports the typical tangent size per lag.

The flow measure O (H_b, Q, v_top, Gamma_s) is a smooth function of the mean profile v (for
a moving pile), so dO/dp = grad_v O(v) . dv/dp by the chain rule; H_b = 4 Q^2 / (3 E) here is
``granjax.observables.flow_measures``'s (Eq. (8), Q = sum v_n, E = sum v_n^2), evaluated with
``jax.numpy`` (``flow_observable``, from ``granjax.sensitivity.table``). Error bars: the spread
over replicas of each replica's own estimate (its windows averaged; the chain rule linearised
at the ensemble-mean profile), or for one replica the spread of batch means of its windows.

Measured at N = 50, 18-22 deg (docs/sensitivity_chaotic.md): the windowed estimate agrees with
the finite differences at equal horizon, but the flowing depth responds to phi over hundreds of
time units while the tangent is usable for ~5 (lambda ~ 0.7 per time unit), so it misses ~98 % of
the stationary d<H_b>/dphi there. ``fd_gradient`` (central differences of the ensemble mean with
common random numbers, read over the second half of a long horizon) is the valid, costlier
estimator for that case; both return the same dict.

Units: derivatives per radian for angles (phi, phi_s), per unit of rho and J; velocities in
(g d)^1/2, times in (d/g)^1/2, H in grain diameters.
"""

from __future__ import annotations

import math
import sys as _sys
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ..drivers import Carry, SimulationError, advance, advance_chunk, check_inputs, default_dtype, start
from ..integrators import stickslip
from ..observables import sem
from ..params import Params, RunSpec, validate_finite
from ..system import make_system
from .table import (
    ENSEMBLE_OBSERVABLES,
    PARAMETERS,
    as_float,
    check_observable,
    check_wrt,
    flow_observable,
    observable_fns,
    with_values,
)

__all__ = ["PARAMETERS", "DEFAULT_STEPS", "flow_observable", "windowed_gradient",
           "fd_gradient", "prepare_states", "finite_difference", "trajectory_gradient", "lyapunov",
           "segment", "dynamics", "raise_if_bad", "whole_steps"]
# The observables these estimators support are ``granjax.sensitivity.ENSEMBLE_OBSERVABLES``
# (H_b, Q, v_top, Gamma_s); the parameters ``PARAMETERS`` (radians for phi and phi_s); the
# traceable measures (``flow_observable``) are ``granjax.sensitivity.table``'s.


# ------------------------------------------------------------------ traced building blocks

@eqx.filter_jit
def _initial(params: Params, key, run: RunSpec) -> Carry:
    """The start of ``run`` (no transient)."""
    return start(make_system(params, trap=run.model == "trap", dtype=default_dtype()), key, run,
                 "lax")


@eqx.filter_jit
def _prepare(params: Params, key, n_steps, run: RunSpec) -> Carry:
    """Random (or rest) start of ``run``, then ``n_steps`` grid steps: the state a replica of
    ``simulate`` has at the end of its transient."""
    sys = make_system(params, trap=run.model == "trap", dtype=default_dtype())
    return _run_steps(sys, start(sys, key, run, "lax"), n_steps, run)


def _run_steps(sys, c: Carry, n_steps, run: RunSpec) -> Carry:
    """``n_steps`` (traced) grid steps as checked chunks of ``run.chunk``, the last one shorter
    (one loop body: compiled once for every length)."""
    n_chunks = (n_steps + run.chunk - 1) // run.chunk

    def body(i, cc):
        return advance_chunk(sys, cc, jnp.minimum(run.chunk, n_steps - i * run.chunk), run, "lax")
    return lax.fori_loop(0, n_chunks, body, c)


def _pieces(n: int, chunk: int) -> int:
    """Smallest m >= n / chunk dividing n: n steps as m equal chunks of at most ``chunk``."""
    m = max(1, -(-n // chunk))
    while n % m:
        m += 1
    return m


def segment(params: Params, c: Carry, n_sub: int, sub_steps: int, run: RunSpec):
    """Advance ``c`` by n_sub pieces of ``sub_steps`` grid steps under ``params``, traceable.

    The quantities of the carry that depend on the parameters (the constrained inverse P, the
    accelerations, the held forces) are recomputed from ``params`` first, so that a tangent
    started here (``jax.jvp`` with respect to ``params``) sees them move with the parameters.
    Every loop is compiled once for any length (checked chunks of at most ``run.chunk``).

    Args:
        params: ``Params`` (radians for the angles; traced values allowed).
        c: the driver's ``Carry`` of N layers (e.g. from ``prepare_states``).
        n_sub: number of pieces (Python int).
        sub_steps: grid steps of dt per piece (Python int).
        run: ``RunSpec`` whose integration settings are used (``dynamics(run)``: dt, method,
            model, catch tolerances, chunk).

    Returns:
        (carry after n_sub * sub_steps steps, displacements (n_sub + 1, N) of the N layers at
        the n_sub + 1 piece boundaries, start included, in grain diameters d).
    """
    sys = make_system(params, trap=run.model == "trap", dtype=default_dtype())
    if run.method == "stickslip":
        c = eqx.tree_at(lambda x: x.st, c, stickslip.refresh(sys, c.st, "lax"))
    x0 = sys.displacement(c.st.theta, c.st.k)

    m = _pieces(sub_steps, run.chunk)

    def piece(cc, _):  # sub_steps grid steps as m checked chunks (loops: compiled once)
        cc = lax.fori_loop(0, m, lambda i, x: advance_chunk(sys, x, sub_steps // m, run, "lax"), cc)
        return cc, sys.displacement(cc.st.theta, cc.st.k)

    c, xs = lax.scan(piece, c, None, length=n_sub)
    return c, jnp.concatenate([x0[None], xs])


@eqx.filter_jit
def _window(params: Params, c: Carry, wrt, n_sub: int, sub_steps: int, run: RunSpec):
    """One window of n_sub * sub_steps grid steps from ``c``; the tangent w.r.t. ``wrt``
    starts from zero at the window's start (forward mode, one tangent per parameter, the
    primal shared). Returns (carry, marks (n_sub + 1, N), tangents (len(wrt), n_sub + 1, N)).
    Compiled once per (N, wrt, n_sub, sub_steps): the number of windows is a Python loop."""
    p0 = as_float(params)
    vals0 = jnp.stack([getattr(p0, w) for w in wrt])
    eye = jnp.eye(len(wrt), dtype=vals0.dtype)
    f = lambda vals: segment(with_values(p0, wrt, vals), c, n_sub, sub_steps, run)
    primal, tang = jax.vmap(lambda e: jax.jvp(f, (vals0,), (e,)), out_axes=(None, 0))(eye)
    return primal[0], primal[1], tang[1]


def dynamics(run: RunSpec) -> RunSpec:
    """``run`` with only what the integration reads, for use as a static argument.

    Durations, replicas and seed are reset, so that the compiled functions (``run`` is a
    static argument of ``eqx.filter_jit``) are shared by runs of any length.

    Args:
        run: ``RunSpec``.

    Returns:
        a ``RunSpec`` with ``run``'s dt, method, model, start, catch tolerances (v_catch,
        theta_catch), omega0, chunk and batching; t_transient = t_average = 0, seed 0,
        one replica, one batch.
    """
    return RunSpec(dt=run.dt, t_transient=0.0, t_average=0.0, start=run.start, seed=0,
                   replicas=1, method=run.method, model=run.model, omega0=run.omega0,
                   v_catch=run.v_catch, theta_catch=run.theta_catch, batches=1, chunk=run.chunk,
                   batching=run.batching)


def raise_if_bad(c: Carry, params: Params, run: RunSpec, what: str) -> None:
    """Raise if the run that ended in ``c`` blew up or stalled.

    Args:
        c: the driver's ``Carry`` at the end of a run (concrete, not traced).
        params: ``Params`` of the run (radians; phi is named in the message, in degrees).
        run: ``RunSpec`` of the run (its dt is named in the message).
        what: the stage's name, the message's prefix (e.g. "transient").

    Returns:
        None. Raises ``SimulationError`` (with a smaller-dt hint) if the energy check
        flagged the run or more than ``stickslip.MAX_ITER_PER_STEP`` events fell in one step.
    """
    bad, stalled, t = bool(np.asarray(c.bad)), int(np.asarray(c.st.stalled)), float(np.asarray(c.st.t))
    if bad:
        raise SimulationError(f"{what}: the run at phi = {math.degrees(float(params.phi)):g} deg blew up "
                              f"near t = {t:g} (dt = {run.dt:g}). Use a smaller dt.")
    if stalled:
        raise SimulationError(f"{what}: the run stalled near t = {t:g}: more than "
                              f"{stickslip.MAX_ITER_PER_STEP} events per step. Use a smaller dt.")


def _batch_means(x, n_batches: int = 10):
    """Means of up to ``n_batches`` contiguous batches of x along axis 0."""
    x = np.asarray(x, float)
    B = max(1, min(n_batches, x.shape[0]))
    return np.stack([b.mean(0) for b in np.array_split(x, B, axis=0)])


def whole_steps(run: RunSpec, duration: float, name: str) -> int:
    """A duration as a whole number of grid steps.

    Args:
        run: ``RunSpec`` (its dt, in (d/g)^1/2).
        duration: time, in (d/g)^1/2.
        name: the duration's name in the error message.

    Returns:
        the number of steps n, n dt = duration (to 1e-9 relative). Raises ``ValueError`` if
        ``duration`` is not a multiple of dt.
    """
    n = run.n_steps(duration)
    if abs(n * run.dt - duration) > 1e-9 * max(1.0, duration):
        raise ValueError(f"{name} = {duration:g} must be a whole number of steps dt = {run.dt:g}")
    return n


# ------------------------------------------------------------------ the estimator

def windowed_gradient(params: Params, run: RunSpec, observable: str = "H_b", wrt=("phi",), *,
                      key=None, tau: float = 10.0, n_sub: int = 10, spinup: float = 0.0,
                      states=None, return_states: bool = False, extra_observables=(),
                      progress: bool = False) -> dict:
    """Ensemble of windowed tangent gradients of a flow measure's long-time average.

    Args:
        params: ``Params`` (radians), one parameter set.
        run: ``RunSpec``: ``dt``, ``t_transient`` (discarded, no tangent), ``t_average`` (cut into
            M = floor(t_average / tau) windows; a remainder shorter than tau is not run),
            ``replicas`` (independent random starts, replica r seeded by ``fold_in(key, r)`` as
            in ``simulate``), ``seed`` (when ``key`` is None), ``method`` (``"stickslip"``;
            ``"naive"`` runs, but its tangent has no saltation term at the traps), ``model``.
        observable: one of ``ENSEMBLE_OBSERVABLES``: "H_b", "Q", "v_top", "Gamma_s".
        wrt: names from ``PARAMETERS`` ("phi", "rho", "J", "phi_s"); angles per radian.
        key: a ``jax.random`` key (default ``PRNGKey(run.seed)``).
        tau: window length (time units), a multiple of n_sub * dt. The tangent is restarted
            from zero at each window's start.
        n_sub: lags per window at which the tangent is recorded (diagnostics ``by_tau``).
        spinup: the first ``spinup`` time units of each window's tangent are not used (estimate
            = (delta x(tau) - delta x(spinup)) / (tau - spinup)); 0 by default. Must be a lag.
        states: optional list of prepared carries (one per replica, e.g. from an earlier call's
            ``diagnostics["states"]``): the transient is then skipped and these are continued.
        return_states: put the final state of every replica in ``diagnostics["states"]`` (to
            continue the run; not JSON-serialisable). Off by default.
        extra_observables: more names from ``ENSEMBLE_OBSERVABLES``, estimated from the same tangents
            (no extra simulation): ``diagnostics["others"][name]`` holds their value, grad,
            grad_err and by_tau.
        progress: print one line per replica on stderr.

    Returns:
        a dict: ``value`` (observable of the ensemble-mean profile over all windows, in
        ``UNITS[observable]``), ``value_err``, ``grad`` {name: float} (per radian for the
        angles, per unit for rho and J), ``grad_err`` {name: float} (one standard error),
        ``method`` ("windowed-tangent"), ``error_source``, ``observable``, ``wrt``, ``units``,
        ``v_mean`` (N,) ((g d)^1/2), ``dv_dp`` {name: (N,)} (lists) and ``diagnostics`` (tau,
        lags, ``by_tau``, ``tangent_growth``, replicas, windows, wall time; ``states`` if
        asked). Everything but ``states`` is plain Python (JSON-ready).

    Bias: a window of length tau measures the response to the parameter change only up to lag
    tau (see the module docstring); check ``by_tau`` has levelled off before trusting ``grad``.
    """
    check_observable(observable, ENSEMBLE_OBSERVABLES)
    for o in extra_observables:
        check_observable(o, ENSEMBLE_OBSERVABLES)
    wrt = check_wrt(wrt)
    if np.ndim(params.phi) != 0:
        raise ValueError("windowed_gradient takes one parameter set (scalar phi)")
    validate_finite("tau", tau, 0.0, None, lo_open=True)
    if not isinstance(n_sub, (int, np.integer)) or isinstance(n_sub, bool) or n_sub < 1:
        raise ValueError(f"n_sub = {n_sub!r} must be an integer >= 1")
    n_tau = whole_steps(run, tau, "tau")
    if n_tau % n_sub:
        raise ValueError(f"tau = {tau:g} ({n_tau} steps) must be a multiple of n_sub * dt = "
                         f"{n_sub} x {run.dt:g}")
    sub_steps = n_tau // n_sub
    n_windows = int(run.n_steps(run.t_average) // n_tau)
    if n_windows < 1:
        raise ValueError(f"t_average = {run.t_average:g} is shorter than one window tau = {tau:g}")
    validate_finite("spinup", spinup, 0.0, tau, hi_open=True)
    j_spin = int(round(spinup / (sub_steps * run.dt)))
    if abs(j_spin * sub_steps * run.dt - spinup) > 1e-9 * max(1.0, tau):
        raise ValueError(f"spinup = {spinup:g} must be one of the lags k * tau / n_sub")
    if states is not None and len(states) != run.replicas:
        raise ValueError(f"states has {len(states)} entries for {run.replicas} replicas")
    check_inputs(params, run)
    p = as_float(params)
    key = jax.random.PRNGKey(run.seed) if key is None else key
    n_tr = jnp.asarray(run.n_steps(run.t_transient))
    dyn = dynamics(run)

    t0 = time.perf_counter()
    marks, tangs, finals = [], [], []
    for r in range(run.replicas):
        if states is not None:
            c = states[r]
        elif run.n_steps(run.t_transient) == 0:
            c = _initial(p, jax.random.fold_in(key, r), dyn)
        else:
            c = _prepare(p, jax.random.fold_in(key, r), n_tr, dyn)
        if states is None:
            raise_if_bad(c, params, run, "transient")
        m, tg = [], []
        for _ in range(n_windows):
            c, mw, tw = _window(p, c, wrt, n_sub, sub_steps, dyn)
            m.append(mw)
            tg.append(tw)
        raise_if_bad(c, params, run, "windows")
        m, tg = np.stack([np.asarray(x) for x in m]), np.stack([np.asarray(x) for x in tg])
        if not np.all(np.isfinite(tg)):
            raise SimulationError("the windowed tangent became non-finite: use a shorter tau")
        marks.append(m)
        tangs.append(tg)
        finals.append(c)
        if progress:
            _sys.stderr.write(f"windowed_gradient: replica {r + 1}/{run.replicas} "
                              f"({time.perf_counter() - t0:.1f} s)\n")
    wall = time.perf_counter() - t0
    marks = np.stack(marks)  # (R, M, n_sub + 1, N)
    tangs = np.stack(tangs)  # (R, M, P, n_sub + 1, N)
    out = _assemble(marks, tangs, observable, wrt, tau, n_sub, j_spin, run, wall)
    if extra_observables:
        out["diagnostics"]["others"] = {}
        for o in extra_observables:
            e = _assemble(marks, tangs, o, wrt, tau, n_sub, j_spin, run, wall)
            out["diagnostics"]["others"][o] = {k: e[k] for k in ("value", "value_err", "grad", "grad_err")}
            out["diagnostics"]["others"][o]["by_tau"] = e["diagnostics"]["by_tau"]
            out["diagnostics"]["others"][o]["per_replica_grad"] = e["diagnostics"]["per_replica_grad"]
    if return_states:
        out["diagnostics"]["states"] = finals
    return out


def _assemble(marks, tangs, observable, wrt, tau, n_sub, j_spin, run, wall):
    R, M, _, N = marks.shape
    lags = np.arange(n_sub + 1) * tau / n_sub
    T = M * tau
    # mean profile: total displacement over all windows / total time, per replica
    disp = (marks[:, :, -1] - marks[:, :, 0])  # (R, M, N)
    v_rep = np.cumsum(disp.sum(1) / T, axis=-1)  # (R, N)
    v_mean = v_rep.mean(0)
    obs, dobs = observable_fns(observable)
    value = float(obs(jnp.asarray(v_mean)))
    gO = np.asarray(dobs(jnp.asarray(v_mean)))  # (N,)
    per_rep_val = np.array([float(obs(jnp.asarray(v))) for v in v_rep])

    # derivative of the mean profile per window and lag: d v / dp = cumsum(delta x) / lag
    dtan = tangs - tangs[:, :, :, :1]  # increments from the window's start (start is 0 anyway)

    def estimate(a: int, b: int):
        """(R, M, P, N) per-window derivative of v from the tangent between lags a and b."""
        return np.cumsum((dtan[..., b, :] - dtan[..., a, :]) / (lags[b] - lags[a]), axis=-1)

    def reduce(dv, with_units=False):  # dv (R, M, P, N) -> grad (P,), err (P,), dv_mean (P, N)
        g_win = dv @ gO  # (R, M, P): linearised at the ensemble-mean profile
        if R >= 2:
            units = g_win.mean(1)  # (R, P)
        else:
            units = _batch_means(g_win[0])  # (B, P)
        res = (units.mean(0), sem(units, 0), dv.mean((0, 1)))
        return res + (units,) if with_units else res

    g, ge, dv_mean, g_units = reduce(estimate(j_spin, n_sub), with_units=True)
    by_tau = []
    for j in range(1, n_sub + 1):
        gj, gej, _ = reduce(estimate(0, j))
        row = dict(lag=float(lags[j]), grad={w: float(gj[i]) for i, w in enumerate(wrt)},
                   grad_err={w: float(gej[i]) for i, w in enumerate(wrt)})
        if j >= 2:  # the response at lag ~ s_j: tangent increment over the last lag interval
            rj, rej, _ = reduce(estimate(j - 1, j))
            row["response"] = {w: float(rj[i]) for i, w in enumerate(wrt)}
            row["response_err"] = {w: float(rej[i]) for i, w in enumerate(wrt)}
        by_tau.append(row)
    growth = np.sqrt(np.mean(tangs ** 2, axis=(0, 1, 4)))  # (P, n_sub + 1): rms tangent of x

    if R >= 2:
        value_err = float(sem(per_rep_val))
        err_source = f"{R} replicas"
    else:
        bm = _batch_means(disp[0])  # (B, N) mean window displacement per batch
        vals = [float(obs(jnp.asarray(np.cumsum(b / tau)))) for b in bm]
        value_err = float(sem(np.asarray(vals))) if len(vals) >= 2 else float("nan")
        err_source = f"{len(vals)} batch means of {M} windows (one replica)"
    units = {w: ("per radian" if w in ("phi", "phi_s") else "per unit") for w in wrt}
    return dict(
        value=value, value_err=value_err,
        grad={w: float(g[i]) for i, w in enumerate(wrt)},
        grad_err={w: float(ge[i]) for i, w in enumerate(wrt)},
        method="windowed-tangent", observable=observable, wrt=list(wrt), units=units,
        error_source=f"windowed tangent, tau = {tau:g}: " + err_source,
        v_mean=v_mean.tolist(), dv_dp={w: dv_mean[i].tolist() for i, w in enumerate(wrt)},
        diagnostics=dict(
            tau=float(tau), spinup=float(lags[j_spin]), n_sub=int(n_sub), lags=lags.tolist(),
            windows_per_replica=int(M), replicas=int(R), averaged_time_per_replica=float(T),
            t_transient=float(run.n_steps(run.t_transient) * run.dt), dt=float(run.dt),
            error_source=err_source, by_tau=by_tau,
            tangent_growth={w: growth[i].tolist() for i, w in enumerate(wrt)},
            per_replica_value=per_rep_val.tolist(),
            per_replica_grad={w: g_units[:, i].tolist() for i, w in enumerate(wrt)}, wall_s=wall))


# ------------------------------------------------------------------ ensembles and the reference

def _shallow_start(sys, key, run: RunSpec, flowing: int) -> Carry:
    """The top ``flowing`` layers random as in ``RunSpec.start = "random"``, the others held
    at rest in their traps (theta = -phi_s)."""
    N, dtype = sys.N, default_dtype()
    k1, k2 = jax.random.split(key)
    top = jnp.arange(N) >= N - flowing
    theta = jnp.where(top, jax.random.uniform(k1, (N,), dtype, -1.0, 1.0) * sys.phi_s, -sys.phi_s)
    omega = jnp.where(top, -run.omega0 * jax.random.uniform(k2, (N,), dtype), 0.0)
    st = stickslip.init_state(sys, theta, omega, ~top & sys.trap, "lax")
    e = sys.energy(st.theta, st.omega, st.k)
    return Carry(st=st, e_prev=e, max_rise=jnp.asarray(-jnp.inf, e.dtype), bad=jnp.array(False))


@eqx.filter_jit
def _prepare_shallow(params: Params, key, n_steps, flowing: int, run: RunSpec) -> Carry:
    sys = make_system(params, trap=run.model == "trap", dtype=default_dtype())
    return _run_steps(sys, _shallow_start(sys, key, run, flowing), n_steps, run)


@eqx.filter_jit
def _continue(params: Params, c: Carry, n_steps, run: RunSpec) -> Carry:
    sys = make_system(params, trap=run.model == "trap", dtype=default_dtype())
    return _run_steps(sys, c, n_steps, run)


def prepare_states(params: Params, run: RunSpec, *, mothers: int, per_mother: int,
                   spacing: float, key=None, flowing: int | None = None) -> list:
    """An ensemble of ``mothers * per_mother`` replica states on (or near) the attractor.

    Each mother starts at random (``run.start``) or, with ``flowing`` = H0, with only its top
    H0 layers random and the others held in their traps (a shallow start, which relaxes faster
    to the shallow flows of phi < phi_c than a pile moving over its whole depth), runs
    ``run.t_transient``, and then gives one state every ``spacing`` time units. Cheaper than
    ``mothers * per_mother`` independent transients; the states of one mother are correlated
    over the flow's slow times (check the per-replica values).

    Args:
        params: ``Params`` (radians), one parameter set.
        run: ``RunSpec`` (dt, t_transient in (d/g)^1/2, start, seed, integrator settings).
        mothers: number of independent starts (mother m seeded by ``fold_in(key, m)``).
        per_mother: states taken from each mother.
        spacing: time between two states of one mother, in (d/g)^1/2 (a multiple of dt;
            0: the state at the end of the transient, once per mother).
        key: a ``jax.random`` key (default ``PRNGKey(run.seed)``).
        flowing: H0, the number of top layers started at random (None: the whole pile).

    Returns:
        list of ``mothers * per_mother`` driver carries (``granjax.drivers.Carry``, N layers),
        mother by mother. Raises ``SimulationError`` if a run blows up or stalls.
    """
    key = jax.random.PRNGKey(run.seed) if key is None else key
    p = as_float(params)
    n_tr = jnp.asarray(run.n_steps(run.t_transient))
    n_sp = jnp.asarray(whole_steps(run, spacing, "spacing"))
    dyn = dynamics(run)
    out = []
    for m in range(mothers):
        km = jax.random.fold_in(key, m)
        c = (_prepare(p, km, n_tr, dyn) if flowing is None
             else _prepare_shallow(p, km, n_tr, int(flowing), dyn))
        for _ in range(per_mother):
            c = _continue(p, c, n_sp, dyn)
            raise_if_bad(c, params, run, "prepare_states")
            out.append(c)
    return out


@eqx.filter_jit
def _branch(params: Params, c: Carry, n_sub: int, sub_steps: int, run: RunSpec):
    return segment(as_float(params), c, n_sub, sub_steps, run)


def finite_difference(params: Params, states, run: RunSpec, observable: str = "H_b",
                      wrt: str = "phi", h: float = 0.0174533, *, T: float = 100.0,
                      n_sub: int = 100) -> dict:
    """Central finite difference of the ensemble mean with common random numbers.

    Every state of ``states`` is run for T at ``params`` with ``wrt`` -h and +h (the same
    state, the same step: the two branches differ by the parameter only). At each horizon
    t_j = j T / n_sub:

        FD(t_j) = [O(mean_r v_r^+(t_j)) - O(mean_r v_r^-(t_j))] / (2 h)

    with v_r^+-(t_j) the mean profile of replica r's branch over [0, t_j]. Standard error from
    the replicas' spread of grad_v O(v0) . (v_r^+ - v_r^-) / (2 h) (v0 the two branches' mean).
    This is the same quantity the windowed tangent estimates at tau = t_j, with a finite step
    instead of a tangent. ``fd_late``: the same over [t_j / 2, t_j] only (the late response).

    Args:
        params: ``Params`` (radians), one parameter set.
        states: list of R prepared carries (``prepare_states``).
        run: ``RunSpec`` (dt and the integrator settings; its durations are not used).
        observable: one of ``ENSEMBLE_OBSERVABLES``, or a tuple of them (the branches are then
            run once for all).
        wrt: one name from ``PARAMETERS``.
        h: the step, in radians for the angles, per unit for rho and J (default 1 deg).
        T: horizon, in (d/g)^1/2 (a multiple of n_sub * dt).
        n_sub: number of horizons t_j.

    Returns:
        a dict (for a tuple of observables: {name: dict}): ``times`` (n_sub,) in (d/g)^1/2,
        ``fd``, ``fd_err``, ``value`` (n_sub,) (FD, its standard error, the observable of the
        branches' mean) over [0, t_j], ``fd_late``, ``fd_late_err``, ``value_late`` (n_sub,)
        the same over [t_j / 2, t_j] (NaN at j = 1), ``value_late_err_last``, ``wrt``, ``h``,
        ``replicas``, ``observable``, and ``fd_replicas``, ``fd_late_replicas`` (R,) (the
        replicas' linearised differences at the last horizon, e.g. for error bars by groups
        of correlated replicas). Derivatives per radian (angles) or per unit (rho, J).
    """
    names = (observable,) if isinstance(observable, str) else tuple(observable)
    for o in names:
        check_observable(o, ENSEMBLE_OBSERVABLES)
    (w,) = check_wrt((wrt,))
    validate_finite("h", h, 0.0, None, lo_open=True)
    n = whole_steps(run, T, "T")
    if n % n_sub:
        raise ValueError(f"T = {T:g} ({n} steps) must be a multiple of n_sub = {n_sub}")
    p = as_float(params)
    x0 = getattr(p, w)
    branches = {}
    for sgn in (-1, 1):
        q = p.replace(**{w: x0 + sgn * h})
        ms = []
        for c in states:
            cc, m = _branch(q, c, n_sub, n // n_sub, dynamics(run))
            raise_if_bad(cc, q, run, "finite_difference")
            ms.append(np.asarray(m))
        branches[sgn] = np.stack(ms)  # (R, n_sub + 1, N)
    times = np.arange(1, n_sub + 1) * T / n_sub
    out = {o: _fd_from_branches(branches, o, w, h, T, n_sub, times) for o in names}
    return out[observable] if isinstance(observable, str) else out


def _fd_from_branches(branches, observable, w, h, T, n_sub, times):
    """``finite_difference``'s result for one observable from the branch marks {-1, +1}:
    arrays (R, n_sub + 1, N) of displacements at the horizons 0, T / n_sub, ..., T."""
    obs, dobs = observable_fns(observable)
    R = branches[1].shape[0]

    def over(a: int, b: int):
        """FD, its standard error and the value, for the profile averaged over [t_a, t_b]."""
        span = (b - a) * T / n_sub
        vp = np.cumsum((branches[1][:, b] - branches[1][:, a]) / span, axis=-1)
        vm = np.cumsum((branches[-1][:, b] - branches[-1][:, a]) / span, axis=-1)
        v0 = 0.5 * (vp.mean(0) + vm.mean(0))
        fd = (float(obs(jnp.asarray(vp.mean(0)))) - float(obs(jnp.asarray(vm.mean(0))))) / (2 * h)
        d = (vp - vm) @ np.asarray(dobs(jnp.asarray(v0))) / (2 * h)
        return fd, (float(sem(d)) if R >= 2 else float("nan")), float(obs(jnp.asarray(v0))), d

    whole = [over(0, j) for j in range(1, n_sub + 1)]
    d_last = whole[-1][3]
    whole = np.array([x[:3] for x in whole])
    # the second half of each horizon only: weights the late (slow) part of the response
    late = [over(j // 2, j) if j >= 2 else (np.nan,) * 3 + (None,) for j in range(1, n_sub + 1)]
    d_late_last = late[-1][3]
    late = np.array([x[:3] for x in late])
    # spread of the replicas' own values over the last late window [T/2, T] (branch mean)
    a, b = n_sub // 2, n_sub
    span = (b - a) * T / n_sub
    v_r = 0.5 * sum(np.cumsum((branches[g][:, b] - branches[g][:, a]) / span, axis=-1) for g in (-1, 1))
    last_err = float(sem([float(obs(jnp.asarray(v))) for v in v_r])) if R >= 2 and b > a else float("nan")
    return dict(times=times, fd=whole[:, 0], fd_err=whole[:, 1], value=whole[:, 2],
                fd_late=late[:, 0], fd_late_err=late[:, 1], value_late=late[:, 2],
                value_late_err_last=last_err, wrt=w, h=float(h), replicas=R, observable=observable,
                fd_replicas=np.asarray(d_last).tolist(),
                fd_late_replicas=(None if d_late_last is None else np.asarray(d_late_last).tolist()))


DEFAULT_STEPS = dict(phi=math.radians(1.0), phi_s=math.radians(1.0), rho=0.05, J=0.05)
"""Default FD steps of ``fd_gradient``: 1 deg for angles (radians here), 0.05 for rho and J.
Chosen for N = 50 at 18-22 deg (docs/sensitivity_chaotic.md: truncation 0.8-2 % of the value,
below the statistical error)."""


def fd_gradient(params: Params, run: RunSpec, observable: str = "H_b", wrt=("phi",), *,
                key=None, h: dict | None = None, states=None, flowing: int | None = None,
                n_sub: int = 10) -> dict:
    """Gradient of a flow measure's long-time average by central finite differences of the
    ensemble mean with common random numbers: the estimator that stays valid when the
    response is slower than the tangent's predictability time (the N = 50 pile at 18-22 deg).

    ``run.replicas`` independent replicas (random start, or with ``flowing`` = H0 the shallow
    start of ``prepare_states``), ``run.t_transient`` at ``params``; then each replica's state
    is run for ``run.t_average`` at p - h and p + h (the same state for both branches), and the
    derivative is read over the **second half** of that horizon (the first half lets the pile
    adjust to the new parameter: its response builds up over hundreds of time units at
    N = 50). Bias: O(h^2) truncation, plus the part of the response slower than
    t_average / 2 (read ``diagnostics["fd"][name]["fd_late"]`` against the horizon).

    Args:
        params: ``Params`` (radians), one parameter set.
        run: ``RunSpec`` (dt; t_transient and t_average in (d/g)^1/2, t_average a multiple of
            n_sub * dt; replicas; seed).
        observable: one of ``ENSEMBLE_OBSERVABLES``.
        wrt: names from ``PARAMETERS`` (a sequence or "phi,rho").
        key: a ``jax.random`` key (default ``PRNGKey(run.seed)``).
        h: {name: step} (default ``DEFAULT_STEPS``; radians for angles, per unit for rho, J).
        states: ``run.replicas`` prepared replica states instead of the transient.
        flowing: H0 of the shallow start (``prepare_states``; None: the whole pile random).
        n_sub: horizons recorded (even, >= 2).

    Returns:
        the dict of ``windowed_gradient``: ``value`` (over the second half, averaged over both
        branches, in ``UNITS[observable]``), ``value_err``, ``grad`` and ``grad_err``
        {name: float} (per radian for the angles, per unit for rho and J), ``method``
        ("ensemble-fd"), ``observable``, ``wrt``, ``units``, ``error_source`` and
        ``diagnostics`` (T, window, replicas, steps, the full FD against the horizon ``fd``,
        wall_s).
    """
    check_observable(observable, ENSEMBLE_OBSERVABLES)
    wrt = check_wrt(wrt)
    steps = dict(DEFAULT_STEPS, **(h or {}))
    for w in wrt:
        validate_finite(f"h[{w}]", steps[w], 0.0, None, lo_open=True)
    if not isinstance(n_sub, (int, np.integer)) or isinstance(n_sub, bool) or n_sub < 2 or n_sub % 2:
        raise ValueError(f"n_sub = {n_sub!r} must be an even integer >= 2")
    T = run.n_steps(run.t_average) * run.dt
    if run.n_steps(run.t_average) % n_sub:
        raise ValueError(f"t_average = {run.t_average:g} must be a multiple of n_sub * dt = "
                         f"{n_sub} x {run.dt:g}")
    t0 = time.perf_counter()
    if states is None:
        states = prepare_states(params, run, mothers=run.replicas, per_mother=1,
                                spacing=0.0, key=key, flowing=flowing)
    elif len(states) != run.replicas:
        raise ValueError(f"states has {len(states)} entries for {run.replicas} replicas")
    fds = {w: finite_difference(params, states, run, observable, w, steps[w], T=T, n_sub=n_sub)
           for w in wrt}
    first = fds[wrt[0]]
    units = {w: ("per radian" if w in ("phi", "phi_s") else "per unit") for w in wrt}
    R = len(states)
    return dict(
        value=float(first["value_late"][-1]), value_err=first["value_late_err_last"],
        grad={w: float(fds[w]["fd_late"][-1]) for w in wrt},
        grad_err={w: float(fds[w]["fd_late_err"][-1]) for w in wrt},
        method="ensemble-fd", observable=observable, wrt=list(wrt), units=units,
        error_source=f"{R} replicas (common random numbers, h = "
                     + ", ".join(f"{w}: {steps[w]:.4g}" for w in wrt) + ")",
        diagnostics=dict(T=T, window=[T / 2, T], replicas=R, steps={w: steps[w] for w in wrt},
                         fd={w: {k: (v.tolist() if isinstance(v, np.ndarray) else v)
                                 for k, v in fds[w].items()} for w in wrt},
                         wall_s=time.perf_counter() - t0))


# ------------------------------------------------------------------ the plain (invalid) gradient

def trajectory_gradient(params: Params, state: Carry, run: RunSpec, observable: str = "H_b",
                        wrt=("phi",), *, T: float = 100.0, n_sub: int = 10) -> dict:
    """The plain gradient d O(<v>_t)/dp of ONE trajectory, by forward mode through the whole
    averaging time, from a prepared ``state`` (tangent zero there), at the times
    t_j = j T / n_sub. For a chaotic flow this grows like exp(lambda t) / t: it is the quantity
    that is *not* a valid estimate of the ensemble derivative (kept to show it).

    Args:
        params: ``Params`` (radians), one parameter set.
        state: a prepared carry (``prepare_states``).
        run: ``RunSpec`` (dt and the integrator settings).
        observable: one of ``ENSEMBLE_OBSERVABLES``.
        wrt: names from ``PARAMETERS``.
        T: horizon, in (d/g)^1/2 (a multiple of n_sub * dt).
        n_sub: number of times t_j.

    Returns:
        dict(times (n_sub,) in (d/g)^1/2, value (n_sub,) in ``UNITS[observable]``,
        grad {name: (n_sub,)} (per radian for the angles, per unit for rho and J),
        state (the carry at T)).
    """
    check_observable(observable, ENSEMBLE_OBSERVABLES)
    wrt = check_wrt(wrt)
    n = whole_steps(run, T, "T")
    if n % n_sub:
        raise ValueError(f"T = {T:g} must be a multiple of n_sub * dt")
    c, marks, tang = _window(as_float(params), state, wrt, n_sub, n // n_sub, dynamics(run))
    raise_if_bad(c, params, run, "trajectory_gradient")
    marks, tang = np.asarray(marks), np.asarray(tang)
    times = np.arange(1, n_sub + 1) * T / n_sub
    obs, dobs = observable_fns(observable)
    vals, grads = [], {w: [] for w in wrt}
    for j, t in enumerate(times, start=1):
        v = jnp.asarray(np.cumsum((marks[j] - marks[0]) / t))
        vals.append(float(obs(v)))
        gO = np.asarray(dobs(v))
        for i, w in enumerate(wrt):
            grads[w].append(float(np.cumsum((tang[i, j] - tang[i, 0]) / t) @ gO))
    return dict(times=times, value=np.asarray(vals), grad={w: np.asarray(g) for w, g in grads.items()},
                state=c)


# ------------------------------------------------------------------ Lyapunov exponent

@eqx.filter_jit
def _state_jvp(params: Params, c: Carry, dth, dom, n_steps: int, run: RunSpec):
    """Advance ``c`` by n_steps with the tangent (dth, dom) of the free layers' angles and
    velocities; returns the new carry and the tangent at its end."""
    sys = make_system(as_float(params), trap=run.model == "trap", dtype=default_dtype())
    free = ~c.st.held

    def f(th, om):
        st = eqx.tree_at(lambda s: (s.theta, s.omega), c.st, (th, om))
        if run.method == "stickslip":
            st = stickslip.refresh(sys, st, "lax")
        cc = advance(sys, eqx.tree_at(lambda x: x.st, c, st), n_steps, run, "lax")
        return cc, (cc.st.theta, cc.st.omega)

    (cc, _), (_, (t_th, t_om)) = jax.jvp(f, (c.st.theta, c.st.omega),
                                         (jnp.where(free, dth, 0.0), jnp.where(free, dom, 0.0)))
    return cc, t_th, t_om


def lyapunov(params: Params, state: Carry, run: RunSpec, *, T: float = 50.0,
             renorm: float = 1.0, key=None) -> dict:
    """Largest Lyapunov exponent (per time unit) from the growth of a tangent of the state
    (Benettin: carried by ``jax.jvp`` through the stick-slip integrator, saltation at the traps
    included, renormalised every ``renorm`` time units), from a prepared ``state``.

    Args:
        params: ``Params`` (radians), one parameter set.
        state: a prepared carry (``prepare_states``).
        run: ``RunSpec`` (dt, seed, the integrator settings).
        T: duration, in (d/g)^1/2 (at least two renormalisation intervals).
        renorm: renormalisation interval, in (d/g)^1/2 (a multiple of dt).
        key: a ``jax.random`` key for the initial tangent (default ``PRNGKey(run.seed + 1)``).

    Returns:
        dict(lyapunov (float, mean log growth rate, per (d/g)^1/2), lyapunov_err (standard
        error of the per-segment rates / sqrt(segments); segments are correlated, so
        indicative), log_growth (segs,) (cumulative log of the tangent norm at each
        renormalisation), times (segs,) in (d/g)^1/2, state (the final carry)).
        Raises ``SimulationError`` if the run blows up or the tangent becomes zero or
        non-finite.
    """
    n = whole_steps(run, renorm, "renorm")
    segs = int(round(T / renorm))
    if segs < 2:
        raise ValueError(f"T = {T:g} must hold at least two renormalisation intervals of {renorm:g}")
    key = jax.random.PRNGKey(run.seed + 1) if key is None else key
    k1, k2 = jax.random.split(key)
    N = params.N
    dth = jax.random.normal(k1, (N,), default_dtype())
    dom = jax.random.normal(k2, (N,), default_dtype())
    p = as_float(params)
    c = state
    rates = []
    for _ in range(segs):
        nrm = jnp.sqrt(jnp.sum(dth ** 2 + dom ** 2))
        dth, dom = dth / nrm, dom / nrm
        c, dth, dom = _state_jvp(p, c, dth, dom, n, dynamics(run))
        raise_if_bad(c, params, run, "lyapunov")
        g = float(jnp.sqrt(jnp.sum(dth ** 2 + dom ** 2)))
        if not math.isfinite(g) or g == 0.0:
            raise SimulationError(f"the tangent became {'zero' if g == 0 else 'non-finite'}: "
                                  "use a shorter renorm")
        rates.append(math.log(g) / renorm)
    rates = np.asarray(rates)
    return dict(lyapunov=float(rates.mean()), lyapunov_err=float(sem(rates)),
                log_growth=np.cumsum(rates * renorm), times=np.arange(1, segs + 1) * renorm,
                state=c)
