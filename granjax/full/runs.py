"""Runs of the full model (Eqs. (3)-(6)) on the shared driver (``granjax.drivers``, with the
integrator ``FullModel``): ``simulate_full`` / ``sweep_full`` (batches: the user's edge, with
``devices=`` and ``checkpoint=`` as ``granjax.simulate``), ``steady_point_full`` (one pile at a
time: the staircases of ``granjax.full.compare``), ``FullResult`` and the
``python -m granjax.full`` command line.

Angles: ``Params`` in radians, ``sweep_full`` takes degrees; times in (d/g)^1/2; energies in
m g d.
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .. import drivers, model
from ..drivers import SimulationError, initial_arrays
from ..integrators.events import THETA_CATCH, V_CATCH
from ..observables import summarize
from ..params import Params, RunSpec
from ..programs import stored_jit
from ..provenance import jsonable
from ..results import Result, SweepResult
from .equations import energy_scale
from .integrator import ENERGY_TOL, FullModel, dt_limit_full

__all__ = ["full_run", "run_full", "run_full_batch", "simulate_full", "sweep_full",
           "FullResult", "steady_point_full", "initial_arrays", "main"]


def full_run(run: RunSpec | None = None, energy_tol: float | None = None) -> RunSpec:
    """``run`` with the full model's integrator as its method: ``RunSpec(method=FullModel(...))``
    with the catch tolerances of ``run`` (``v_catch``, ``theta_catch``) and ``energy_tol``.

    Args:
        run: the run's settings, ``method`` and ``model`` at their defaults (``"stickslip"``,
            ``"trap"``), or already a ``FullModel`` as ``method``.
        energy_tol: step control (``FullModel.energy_tol``); ``None``: ``ENERGY_TOL``, or
            the tolerance of a ``FullModel`` given as ``run.method``.
    Returns:
        The ``RunSpec`` the shared driver runs.
    Raises:
        ValueError: for another method or model.
    """
    run = run or RunSpec()
    if isinstance(run.method, FullModel) and run.model == "trap":
        if energy_tol is None:
            return run
        return dataclasses.replace(run, method=dataclasses.replace(run.method,
                                                                   energy_tol=energy_tol))
    if run.model != "trap" or run.method != "stickslip":
        raise ValueError(f"model = {run.model!r}, method = {run.method!r}: the full model has "
                         "traps and its own event-driven integrator; leave model and method at "
                         "their defaults")
    integ = FullModel(v_catch=run.v_catch, theta_catch=run.theta_catch,
                      energy_tol=ENERGY_TOL if energy_tol is None else energy_tol)
    return dataclasses.replace(run, method=integ, v_catch=V_CATCH, theta_catch=THETA_CATCH)


def _check(params: Params, run: RunSpec):
    lim = dt_limit_full(params)
    if run.dt > lim:
        raise ValueError(f"dt = {run.dt:g} is above the estimated stability limit {lim:.4g} of "
                         f"the full model for N = {params.N}, J = {float(params.J):g}; allowed "
                         f"range (0, {lim:.4g}]")


def _laid_out(run: RunSpec, n_params: int) -> RunSpec:
    """``batching="auto"`` resolved for ``n_params`` parameter sets: a batch of one pile runs
    unbatched (a vmapped event branch runs at every sub-step; unbatched it runs only at
    events: 3-4x cheaper, docs/full_model.md section 7), larger ones as
    ``FullModel.default_layout``."""
    if run.batching != "auto" or n_params * run.replicas != 1:
        return run
    return dataclasses.replace(run, batching="map")


def run_full(params: Params, key, run: RunSpec, energy_tol=None) -> dict:
    """Traceable run of one replica (``granjax.drivers.run_pile`` with ``FullModel``):
    transient, then the averaging window in batches.

    Args:
        params: ``Params`` (radians).
        key: JAX PRNG key of the start.
        run: the run's settings (see ``full_run``).
        energy_tol: step control (``FullModel.energy_tol``).
    Returns:
        dict of arrays: the raw keys of ``granjax.run_pile`` (``marks`` (B + 1, N), ``k0``,
        ``k1``, energies, counters, end state) plus ``catch_dissipated``, ``min_event_loss``,
        ``max_drift`` (absolute, m g d) and ``n_rejected``.
    """
    return drivers.run_pile(params, key, full_run(run, energy_tol))


def run_full_batch(params: Params, run: RunSpec, *, progress: bool | None = None,
                   label: str = "full", energy_tol: float | None = None, devices=None,
                   checkpoint=None):
    """Every parameter set of a batched ``Params`` (leaves of shape (A,)) times
    ``run.replicas``, one compiled computation (``granjax.drivers.run_batch`` with
    ``FullModel``), laid out as ``run.batching`` says; ``"auto"``: vmapped
    (``FullModel.default_layout``), a batch of one pile (A R = 1) unbatched (cheaper:
    docs/full_model.md section 7).

    Args:
        params: ``Params``, leaves scalar or (A,), radians.
        run: the run's settings (see ``full_run``).
        progress: show a progress bar (default: on a terminal, for long runs).
        label: the progress bar's label.
        energy_tol: step control (``FullModel.energy_tol``).
        devices, checkpoint: as ``granjax.drivers.run_batch`` (several devices; a folder
            to resume from).
    Returns:
        (raw, wall_s, compile_s): raw arrays with a leading (A, R) shape (the keys of
        ``run_full``), integration and compilation time in seconds.
    Raises:
        ValueError: a bad method/model, or dt above ``dt_limit_full``.
        SimulationError: a run blew up or stalled.
    """
    run = full_run(run, energy_tol)
    _check(params, run)
    # phi always batched: A angles x R replicas and A' x R' with A R = A' R' share one program
    phi = np.atleast_1d(np.asarray(params.phi, dtype=float))
    run = _laid_out(run, phi.size)
    return drivers.run_batch(params.replace(phi=phi), run, progress=progress, label=label,
                             devices=devices, checkpoint=checkpoint)


# ---------------------------------------------------------------- one pile at a time

@stored_jit
def _start_one(params: Params, key, static, dyn) -> drivers.Carry:
    run = drivers.traced_run(static, dyn)
    return drivers.start(drivers.system_of(params, run), key, run)


@stored_jit
def _advance_one(params: Params, carry: drivers.Carry, n_steps, static, dyn) -> drivers.Carry:
    run = drivers.traced_run(static, dyn)
    return drivers.advance(drivers.system_of(params, run), carry, n_steps, run)


@stored_jit
def _rebase_one(params: Params, carry: drivers.Carry, static, dyn) -> drivers.Carry:
    """Continue ``carry`` at the angle of ``params``: the held set settled again under the new
    trap bounds (a held layer the new angle no longer holds slips), the energy (which depends
    on phi) re-referenced, the per-point counters and extrema reset."""
    run = drivers.traced_run(static, dyn)
    sys = drivers.system_of(params, run)
    integ = run.integrator
    st = integ.after_angle_change(sys, carry.st)
    e = integ.energy(sys, st)
    z, iz = jnp.zeros_like(st.dissipated), jnp.zeros_like(st.n_shocks)
    st = eqx.tree_at(lambda s: (s.dissipated, s.catch_loss, s.min_loss, s.e_seg, s.max_drift,
                                s.n_shocks, s.n_catches, s.n_slips, s.n_iter, s.n_rejected),
                     st, (z, z, jnp.full_like(z, jnp.inf), e, z, iz, iz, iz, iz, iz))
    return drivers.Carry(st=st, e_prev=e, max_rise=jnp.full_like(e, -jnp.inf), bad=carry.bad)


def steady_point_full(params: Params, run: RunSpec, *, carries: list | None = None,
                      energy_tol: float | None = None, bar=None) -> dict:
    """``run.replicas`` replicas of the full model at the fixed angle ``params.phi``, one pile
    at a time (no ``vmap``: on a CPU a vmapped event branch runs for every member at every
    sub-step; one pile at a time the event code runs only at events, measured 3.2-3.4x cheaper
    per time unit, docs/full_model.md section 7): ``run.t_transient``, then
    ``drivers.batch_lengths(run)`` batches. Replica r starts from ``drivers.start`` with key
    ``fold_in(PRNGKey(run.seed), r)`` (the start of ``granjax.simulate`` and
    ``granjax.ramp.steady``), or continues from ``carries[r]`` (a descending staircase: the
    previous angle's end state, settled again under the new bounds). The diagnostics count
    the averaging window only.

    Args:
        params: one parameter set (scalar phi), radians.
        run: the run's settings (see ``full_run``).
        carries: ``run.replicas`` end states of a previous call (its ``carries``), or None.
        energy_tol: step control (``FullModel.energy_tol``).
        bar: a ``granjax.progress.Progress`` to update (grid steps), or None.
    Returns:
        dict: the statistics of ``observables.summarize`` (replica-mean profile ``v_mean``,
        H_b, Gamma_s, ... with standard errors over replicas), plus ``hops_batches`` (R, B, N)
        net hops per batch, ``held_end`` (R, N), ``carries`` (the final states, list of
        ``granjax.drivers.Carry``), ``durations`` (B,) and per replica (R,) ``shocks``,
        ``catches``, ``slips``, ``dissipated`` (m g d), ``budget`` (E_start - E_end -
        dissipated, relative to ``energy_scale(N)``), ``min_event_loss``, ``max_drift``
        (relative), ``sub_steps_per_step``, ``rejected``.
    Raises:
        ValueError: batched phi, a wrong number of carries, a bad method or dt.
        SimulationError: a run blew up or stalled.
    """
    if np.ndim(params.phi) != 0:
        raise ValueError("steady_point_full takes one parameter set (scalar phi)")
    run = full_run(run, energy_tol)
    _check(params, run)
    if carries is not None and len(carries) != run.replicas:
        raise ValueError(f"carries has {len(carries)} states for run.replicas = {run.replicas}")
    static, dyn = drivers.split_run(run)
    moving = drivers.steps_static(static)  # the static part of the stepping programs
    tp = drivers.traced_params(params)
    scale = energy_scale(params.N)
    piece = max(run.chunk * 10, 1)

    def go(c, n):
        while n > 0:
            m = min(piece, n)
            c = _advance_one(tp, c, jnp.asarray(m), moving, dyn)
            jax.block_until_ready(c.e_prev)
            if bar is not None:
                bar.update(m)
            drivers.raise_if_bad(c, 1, 1, params, run, partial=True)
            n -= m
        return c

    marks, hops, held_end, ends, diag = [], [], [], [], []
    for r in range(run.replicas):
        if carries is None:
            c = _start_one(tp, drivers.replica_start_input(run, r, params.N), static, dyn)
        else:
            c = carries[r]
        c = _rebase_one(tp, c, moving, dyn)
        c = go(c, run.n_steps(run.t_transient))
        c = _rebase_one(tp, c, moving, dyn)  # diagnostics of the averaging window only
        e0 = c.e_prev
        m = [np.asarray(model.displacement(c.st.theta, c.st.k, params.phi_s))]
        k_prev, h = np.asarray(c.st.k), []
        for nb in drivers.batch_lengths(run):
            c = go(c, nb)
            m.append(np.asarray(model.displacement(c.st.theta, c.st.k, params.phi_s)))
            h.append(np.asarray(c.st.k) - k_prev)
            k_prev = np.asarray(c.st.k)
        st = c.st
        steps = max(run.n_steps(run.t_average), 1)
        diag.append(dict(
            shocks=int(st.n_shocks), catches=int(st.n_catches), slips=int(st.n_slips),
            dissipated=float(st.dissipated),
            budget=float(e0 - c.e_prev - st.dissipated) / scale,
            min_event_loss=float(st.min_loss), max_drift=float(st.max_drift) / scale,
            sub_steps_per_step=int(st.n_iter) / steps, rejected=int(st.n_rejected)))
        marks.append(np.stack(m))
        hops.append(np.stack(h))
        held_end.append(np.asarray(st.held))
        ends.append(c)
    durs = np.array(drivers.batch_lengths(run), float) * run.dt
    out = summarize(np.stack(marks), durs)
    out.update(hops_batches=np.stack(hops), held_end=np.stack(held_end), carries=ends,
               durations=durs)
    for k in diag[0]:
        out[k] = np.array([d[k] for d in diag])
    return out


# ---------------------------------------------------------------- the user's edge

class FullResult(Result):
    """``granjax.Result`` of the full model: the same JSON keys, plus ``shocks`` (re-indexing
    shocks), ``shock_dissipated`` (energy lost at shocks and catches, >= 0),
    ``catch_dissipated`` (the catches' part), ``min_shock_loss`` (smallest loss of one event),
    ``max_energy_drift_between_shocks`` (largest |E - E_after_last_event| between events,
    relative to ``energy_scale(N)``), ``rejected_steps``, ``energy_scale``."""

    def to_json(self) -> dict:
        """The CLI's JSON object (``granjax.Result.to_json`` plus the keys above).

        Returns:
            dict of JSON values (lists and floats; NaN as None).
        """
        out = super().to_json()
        raw = self.raw
        N = self.params["N"]
        out.update(
            shocks=int(np.sum(raw["n_hops"])),
            shock_dissipated=jsonable(np.sum(raw["dissipated"])),
            catch_dissipated=jsonable(np.sum(raw["catch_dissipated"])),
            min_shock_loss=jsonable(np.min(raw["min_event_loss"])),
            max_energy_drift_between_shocks=jsonable(np.max(raw["max_drift"]) / energy_scale(N)),
            rejected_steps=int(np.sum(raw["n_rejected"])),
            energy_scale=energy_scale(N))
        return out


def _result(params_echo, run, raw_a, wall, comp) -> FullResult:
    run_echo = drivers.run_echo(run)
    run_echo.update(model="full", method="event-driven")
    return FullResult(params=params_echo, run=run_echo, stats=drivers.stats_of(raw_a, run),
                      raw=raw_a, wall_s=wall, compile_s=comp)


def simulate_full(params: Params, run: RunSpec | None = None, *,
                  progress: bool | None = None, energy_tol: float | None = None,
                  devices=None, checkpoint=None) -> FullResult:
    """Simulate the full model (Eqs. (3)-(6)) for one parameter set; ``run.replicas``
    replicas, on the shared driver (``FullModel``). ``params.rho`` is not used (the full model
    dissipates only at shocks).

    Args:
        params: one parameter set (scalar phi), radians (``Params.from_degrees`` at the edge).
        run: the run's settings; ``method``/``model`` left at their defaults (or
            ``method=FullModel(...)``), see ``full_run``.
        progress: show a progress bar (default: on a terminal, for long runs).
        energy_tol: step control, largest energy error of one step relative to
            ``energy_scale(N)`` (default ``ENERGY_TOL``).
        devices: ``None`` (one device), ``"all"``, a count or devices: the replicas split over
            them (``granjax.drivers.run_batch``).
        checkpoint: a folder: resumable (``granjax.drivers.run_batch``).
    Returns:
        ``FullResult`` (``to_json()``: the keys of ``granjax.simulate(...).to_json()`` plus
        shocks, shock_dissipated, catch_dissipated, min_shock_loss,
        max_energy_drift_between_shocks, rejected_steps, energy_scale).
    Raises:
        ValueError: bad input. SimulationError: a run blew up or stalled.
    """
    if np.ndim(params.phi) != 0:
        raise ValueError("simulate_full takes one parameter set; use sweep_full for several angles")
    run = _laid_out(full_run(run, energy_tol), 1)
    raw, wall, comp = run_full_batch(params, run, progress=progress, devices=devices,
                                     checkpoint=checkpoint)
    return _result(drivers.param_echo(params), run, {k: v[0] for k, v in raw.items()}, wall, comp)


def sweep_full(params: Params, phis_deg, run: RunSpec | None = None, *,
               progress: bool | None = None, energy_tol: float | None = None, devices=None,
               checkpoint=None) -> SweepResult:
    """The full model at each angle of ``phis_deg``, one compiled batch on the shared driver.

    Args:
        params: the other parameters (its phi ignored), radians.
        phis_deg: the incline angles, degrees, (A,).
        run, progress, energy_tol, devices, checkpoint: as ``simulate_full`` (angles x
            replicas split over the devices).
    Returns:
        ``granjax.SweepResult``: a named tuple (list of ``FullResult``, one per angle,
        wall_s, compile_s).
    Raises:
        ValueError: bad input. SimulationError: a run blew up or stalled.
    """
    phis = np.asarray(phis_deg, dtype=float).ravel()
    run = _laid_out(full_run(run, energy_tol), phis.size)
    batched = params.replace(phi=np.radians(phis))
    raw, wall, comp = run_full_batch(batched, run, progress=progress, label="sweep_full",
                                     devices=devices, checkpoint=checkpoint)
    return SweepResult([_result(drivers.param_echo(batched, a), run,
                                {k: v[a] for k, v in raw.items()}, wall, comp)
                        for a in range(phis.size)], wall, comp)


def main(argv=None) -> int:
    """``python -m granjax.full --N 20 --phi 24 ...``: one run of the full model, its JSON on
    stdout (the keys of ``granjax simulate --json`` plus the full model's own).

    Args:
        argv: the arguments (default ``sys.argv[1:]``).
    Returns:
        Exit status: 0, 2 for bad input, 1 when the run failed.
    """
    import argparse
    import json
    import sys as _sys
    ap = argparse.ArgumentParser(prog="python -m granjax.full", description=main.__doc__)
    ap.add_argument("--N", type=int, default=20)
    ap.add_argument("--phi", type=float, default=24.0, help="incline, deg")
    ap.add_argument("--phi-s", type=float, default=40.0, help="static angle, deg")
    ap.add_argument("--J", type=float, default=0.5)
    ap.add_argument("--dt", type=float, default=0.005)
    ap.add_argument("--t-transient", type=float, default=0.0)
    ap.add_argument("--t-average", type=float, default=50.0)
    ap.add_argument("--replicas", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", choices=("random", "rest"), default="random")
    ap.add_argument("--energy-tol", type=float, default=ENERGY_TOL,
                    help="step control: largest energy error of one step / energy_scale(N)")
    a = ap.parse_args(argv)
    drivers.enable_x64()
    try:
        p = Params.from_degrees(N=a.N, phi=a.phi, phi_s=a.phi_s, J=a.J)
        run = RunSpec(dt=a.dt, t_transient=a.t_transient, t_average=a.t_average,
                      replicas=a.replicas, seed=a.seed, start=a.start, batches=4)
        res = simulate_full(p, run, energy_tol=a.energy_tol)
    except ValueError as e:
        print(f"error: {e}", file=_sys.stderr)
        return 2
    except SimulationError as e:
        print(f"error: {e}", file=_sys.stderr)
        return 1
    print(json.dumps(res.to_json()))
    return 0
