"""The full model's event-driven integrator (Eqs. (3)-(6), the equations in
``granjax.full.equations``): RK4 between events with energy-based step control, located
shocks and slips, held traps.

Rest (the same stick rule as ``granjax.integrators.stickslip``): a layer whose post-shock
velocity points out of its new cell (the limit of the instantaneous sequence of shocks is the
projection onto theta'_l = 0), or is below ``v_catch``, or turns back within an excursion
theta'^2 / (2 |theta''|) <= ``theta_catch``, is caught: the velocities are projected onto
theta'_l = 0 in the metric M (inelastic; counted as dissipated) and the layer is held at
theta = -phi_s. A shock keeps held layers at rest unless its impulse pulls one out of its trap
(``release_by_impulse``). A held layer touches both grains beneath; it is released forward
(onto +phi_s, k += 1) when the force the chain asks of it in the new cell's coordinate exceeds
sin(phi_s - phi), backward when, in the old cell's coordinate, it is below -sin(phi_s + phi)
(the same bounds as Eq. (7); the two coordinates differ here because M depends on theta_l).
The held-set operations (hold, release, catch cluster, settle) are those of
``granjax.integrators.heldset``, shared with the stick-slip integrator of Eq. (7).

``FullModel`` puts this integrator behind ``granjax.integrators.AbstractIntegrator``, so that
the shared driver (``granjax.drivers``) runs it.

Angles in radians, times in (d/g)^1/2, energies in m g d, layers n = 1..N (array index 0 =
bottom).
"""

from __future__ import annotations

import math
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from ..integrators import heldset
from ..integrators.base import AbstractIntegrator
from ..integrators.events import (
    MAX_ITER_PER_STEP,
    THETA_CATCH,
    V_CATCH,
    crossing_candidates,
    first_crossing,
    horner,
    pick,
    quintic,
    slip_time,
)
from ..integrators.loops import while_loop
from ..integrators.rk4 import rk4_step
from ..system import System, make_system
from .equations import (
    acceleration,
    energy,
    energy_scale,
    inertia,
    kinetic_energy,
    project_rest,
    reactions,
    release_by_impulse,
    shock,
)

__all__ = ["FullState", "FullModel", "ENERGY_TOL", "init_state", "settle", "advance",
           "system_energy", "dt_limit_full"]

_BIG = 1e30  # "no bound" for the one-sided slip tests

ENERGY_TOL = 1e-12
"""Default step-control tolerance: largest energy error of one RK4 step, relative to
``energy_scale(N)``."""


class FullState(eqx.Module):
    """State of one pile in the full model (see ``granjax.system.PileState`` for the shared
    meaning of t, step, theta (wrapped; held layers at -phi_s), omega, k, held, fresh, acc).

    r_old, r_new: forces asked of the held layers (old / new cell coordinate).
    dissipated: energy lost at shocks and catches; catch_loss: the part lost at catches.
    min_loss: smallest energy loss of any shock or catch (>= 0 up to round-off).
    e_seg: energy right after the last event; max_drift: largest |E - e_seg| seen between
    events (the integration error of the conservative pieces).
    n_shocks (re-indexing shocks; the driver's ``n_hops``), n_catches, n_slips: event counts;
    n_iter: sub-steps; n_rejected: rejected trial steps; h_cap: the step control's cap;
    stalled: chunks stopped by the sub-step budget.
    """

    t: jax.Array
    step: jax.Array
    theta: jax.Array
    omega: jax.Array
    k: jax.Array
    held: jax.Array
    fresh: jax.Array
    acc: jax.Array
    r_old: jax.Array
    r_new: jax.Array
    dissipated: jax.Array
    catch_loss: jax.Array
    min_loss: jax.Array
    e_seg: jax.Array
    max_drift: jax.Array
    n_shocks: jax.Array
    n_catches: jax.Array
    n_slips: jax.Array
    n_iter: jax.Array
    n_rejected: jax.Array
    h_cap: jax.Array
    stalled: jax.Array


def system_energy(sys: System, theta, omega, k):
    """E = T + U (``equations.energy``) with the constants of ``sys``.

    Args:
        sys: ``granjax.system.make_system(params)``.
        theta: (N,) wrapped angles, rad.
        omega: (N,) theta', rad per time unit.
        k: (N,) hop counts.
    Returns:
        Scalar energy, m g d.
    """
    return energy(theta, omega, k, sys.phi, sys.phi_s, sys.J)


# ---------------------------------------------------------------- held-set updates

def _evaluate(sys: System, s: FullState) -> FullState:
    acc = acceleration(s.theta, s.omega, s.held, sys.phi, sys.J)
    r_old, r_new = reactions(s.theta, s.omega, acc, s.held, sys.phi, sys.phi_s, sys.J)
    return eqx.tree_at(lambda x: (x.acc, x.r_old, x.r_new), s, (acc, r_old, r_new))


def _violation(sys: System, s: FullState):
    """How far each held layer (not fresh) is outside its bounds, and which side it goes."""
    elig = s.held & ~s.fresh
    up = s.r_new - sys.upper
    lo = sys.lower - s.r_old
    v = jnp.where(elig, jnp.maximum(up, lo), -jnp.inf)
    return v, up >= lo


def _catch(sys: System, s: FullState, e) -> FullState:
    """Plastic catch of the layer of mask e: project onto theta'_n = 0, then hold."""
    omega, loss = project_rest(s.theta, s.omega, s.held | (e > 0), sys.J)
    s = eqx.tree_at(lambda x: (x.omega, x.dissipated, x.catch_loss, x.min_loss, x.n_catches), s,
                    (omega, s.dissipated + loss, s.catch_loss + loss,
                     jnp.minimum(s.min_loss, loss), s.n_catches + 1))
    return heldset.hold_at_kink(s, e, sys.phi_s)


def _catch_cluster(sys: System, s: FullState, v_catch, loop_kind) -> FullState:
    """After a catch, catch every other free layer resting on its trap point with
    |theta'| <= v_catch (``heldset.catch_cluster``)."""
    return heldset.catch_cluster(s, sys.phi_s, v_catch, lambda x, e: _catch(sys, x, e), sys.N,
                                 loop_kind)


def settle(sys: System, s: FullState, loop_kind: str = "lax") -> FullState:
    """Recompute theta'' and the held forces and settle the held set under ``sys``
    (``heldset.settle``: release held layers whose force leaves the bounds, worst first, and
    hold again layers pushed back across their kink, until neither happens; at most 2N
    pivots), e.g. after the angle, hence the trap bounds, changed.

    Args:
        sys: the system.
        s: the state.
        loop_kind: kind of while loop (``granjax.integrators.loops``).
    Returns:
        The settled state (acc, r_old, r_new recomputed).
    """
    return heldset.settle(s, sys.phi_s, lambda x: _violation(sys, x),
                          lambda x, e, up: heldset.release(x, e, up, sys.phi_s),
                          lambda x, e: heldset.hold_at_kink(x, e, sys.phi_s),
                          lambda x: _evaluate(sys, x), sys.N, loop_kind)


# ---------------------------------------------------------------- one iteration

def _iterate(sys: System, st: FullState, dt, v_catch, theta_catch, loop_kind,
             energy_tol) -> FullState:
    """Advance towards the next grid time; stop at the first shock or slip inside the step.

    Step control: the trial step is at most ``h_cap``; a trial whose energy changes by more
    than ``energy_tol`` (absolute; the motion is conservative between events, so this is its
    local error) is rejected and ``h_cap`` halved (down to dt / 64); ``h_cap`` doubles again
    after a step whose energy error is 32 times below the tolerance (RK4: error ~ h^5)."""
    t_target = (st.step + 1).astype(st.t.dtype) * dt
    h_full = t_target - st.t
    reach = st.h_cap >= h_full * (1.0 - 1e-9)  # no slivers of a step
    h = jnp.where(reach, h_full, st.h_cap)
    held = st.held

    def f(y):
        th, om = y
        return om, acceleration(th, om, held, sys.phi, sys.J)

    th1, om1 = rk4_step(f, (st.theta, st.omega), (st.omega, st.acc), h)
    a1 = acceleration(th1, om1, held, sys.phi, sys.J)
    ro1, rn1 = reactions(th1, om1, a1, held, sys.phi, sys.phi_s, sys.J)
    c = quintic(st.theta, st.omega, st.acc, th1, om1, a1, h)
    elig = held & ~st.fresh
    maybe_cross, _, _, _ = crossing_candidates(c, sys.phi_s, ~held)
    maybe_slip = jnp.any(elig & ((rn1 > sys.upper) | (ro1 < sys.lower)))
    d_e = jnp.abs(system_energy(sys, th1, om1, st.k) - system_energy(sys, st.theta, st.omega, st.k))
    reject = (d_e > energy_tol) & (h > dt / 64)
    h_cap = jnp.where(reject, 0.5 * h,
                      jnp.minimum(jnp.where(d_e < energy_tol / 32, 2.0 * st.h_cap, st.h_cap),
                                  2.0 * dt))

    def drift(s, th, om):
        d = jnp.abs(system_energy(sys, th, om, s.k) - s.e_seg)
        return jnp.maximum(s.max_drift, d)

    def no_event(_):
        return eqx.tree_at(
            lambda s: (s.t, s.step, s.theta, s.omega, s.acc, s.r_old, s.r_new, s.fresh,
                       s.n_iter, s.max_drift),
            st, (jnp.where(reach, t_target, st.t + h), st.step + reach.astype(st.step.dtype),
                 th1, om1, a1, ro1, rn1, jnp.where(reach, False, st.fresh),
                 st.n_iter + 1, drift(st, th1, om1)))

    def event(crossing_found):
        tau_c, e_c = crossing_found
        t_up, e_up, _ = slip_time(st.r_new, rn1, -_BIG, sys.upper, elig)
        t_lo, e_lo, _ = slip_time(st.r_old, ro1, sys.lower, _BIG, elig)
        crossing = tau_c <= jnp.minimum(t_up, t_lo)
        tau = jnp.clip(jnp.minimum(tau_c, jnp.minimum(t_up, t_lo)), 0.0, 1.0)
        # The event time comes from the interpolant; the state there from an RK4 step of
        # length tau h (the interpolant's velocities are only O(h^5): too coarse for the
        # energy when the chain whips), then one Newton correction in time puts the crossing
        # layer on its trap point (a Taylor step of length ds ~ the interpolant's O(h^6) error).
        th_r, om_r = rk4_step(f, (st.theta, st.omega), (st.omega, st.acc), tau * h)
        a_r = acceleration(th_r, om_r, held, sys.phi, sys.J)
        b = jnp.where(pick(horner(c, tau), e_c) > 0, sys.phi_s, -sys.phi_s)
        w_l = pick(om_r, e_c)
        ds = -(pick(th_r, e_c) - b) / jnp.where(w_l != 0, w_l, 1.0)
        ds = jnp.where(crossing, jnp.clip(ds, -0.01 * h, 0.01 * h), 0.0)
        th_e = jnp.where(held, st.theta, th_r + ds * om_r + 0.5 * ds * ds * a_r)
        om_e = jnp.where(held, 0.0, om_r + ds * a_r)
        s = eqx.tree_at(lambda x: (x.t, x.theta, x.omega, x.n_iter, x.max_drift), st,
                        (st.t + tau * h + ds, th_e, om_e, st.n_iter + 1, drift(st, th_e, om_e)))

        def do_shock(x):
            e = e_c
            th_pre = jnp.where(e > 0, b, x.theta)
            thp, omp, dk, _ = shock(th_pre, x.omega, e, held, sys.J)
            # held layers the shock kicks out of their traps are released (impulsively)
            thp, omp, held2, dk2, n_rel = release_by_impulse(th_pre, x.omega, thp, omp, held,
                                                             sys.J, sys.phi_s)
            loss = kinetic_energy(th_pre, x.omega, sys.J) - kinetic_energy(thp, omp, sys.J)
            x = eqx.tree_at(lambda y: (y.theta, y.omega, y.k, y.held, y.fresh, y.dissipated,
                                       y.min_loss, y.n_shocks, y.n_slips), x,
                            (thp, omp, x.k + dk + dk2, held2, x.fresh & held2,
                             x.dissipated + loss, jnp.minimum(x.min_loss, loss),
                             x.n_shocks + 1, x.n_slips + n_rel))
            # where does the layer go now? out of its new cell (rebound: the limit of the
            # instantaneous shock sequence is rest), too slow, or turned back within theta_catch
            w = pick(omp, e)
            a = pick(acceleration(thp, omp, held2, sys.phi, sys.J), e)
            out = w * pick(thp, e) > 0
            small = (a * w < 0) & (w * w <= 2.0 * theta_catch * jnp.abs(a))
            caught = out | (jnp.abs(w) <= v_catch) | small
            return lax.cond(caught, lambda y: _catch_cluster(sys, _catch(sys, y, e), v_catch,
                                                             loop_kind),
                            lambda y: y, x)

        def do_slip(x):
            fwd = t_up <= t_lo
            return heldset.release(x, jnp.where(fwd, e_up, e_lo), fwd, sys.phi_s)

        s = lax.cond(crossing, do_shock, do_slip, s)
        s = settle(sys, s, loop_kind)
        return eqx.tree_at(lambda x: x.e_seg, s, system_energy(sys, s.theta, s.omega, s.k))

    def maybe_event(_):
        # a sample outside the cell or a force outside its bounds at the end of the step
        # implies an event in (0, 1]; the guard only protects against a degenerate bracket
        tau_c, e_c, _ = first_crossing(c, sys.phi_s, ~held)
        found = jnp.isfinite(tau_c) | maybe_slip
        return lax.cond(found, event, lambda _: no_event(None), (tau_c, e_c))

    def rejected(_):
        return eqx.tree_at(lambda s: (s.n_iter, s.n_rejected), st,
                           (st.n_iter + 1, st.n_rejected + 1))

    st = eqx.tree_at(lambda s: s.h_cap, st, h_cap)
    branch = jnp.where(reject, 0, jnp.where(maybe_cross | maybe_slip, 1, 2))
    return lax.switch(branch, [rejected, maybe_event, no_event], None)


def init_state(sys: System, theta, omega, held, loop_kind: str = "lax") -> FullState:
    """State at t = 0 (held layers at -phi_s with zero velocity), settled.

    Args:
        sys: the system (``granjax.system.make_system``).
        theta: (N,) wrapped angles in [-phi_s, phi_s], rad.
        omega: (N,) theta', rad per time unit (set to 0 on held layers).
        held: (N,) bool, layers at rest in their trap.
        loop_kind: kind of while loop.
    Returns:
        ``FullState`` at t = 0, k = 0, counters zero.
    """
    s = _unsettled(sys, theta, omega, held)
    s = settle(sys, s, loop_kind)
    return eqx.tree_at(lambda x: x.e_seg, s, system_energy(sys, s.theta, s.omega, s.k))


def _unsettled(sys: System, theta, omega, held) -> FullState:
    """The state at t = 0 before ``settle`` (which computes acc, r_old, r_new)."""
    dtype = theta.dtype
    z, iz = jnp.zeros((), dtype), jnp.zeros((), jnp.int32)
    zN = jnp.zeros(sys.N, dtype)
    omega = jnp.where(held, 0.0, omega)
    s = FullState(t=z, step=iz, theta=theta, omega=omega, k=zN, held=held,
                  fresh=jnp.zeros(sys.N, bool), acc=zN, r_old=zN, r_new=zN, dissipated=z,
                  catch_loss=z, min_loss=jnp.asarray(jnp.inf, dtype), e_seg=z, max_drift=z,
                  n_shocks=iz, n_catches=iz, n_slips=iz, n_iter=iz, n_rejected=iz,
                  h_cap=jnp.asarray(jnp.inf, dtype), stalled=iz)
    return s


def advance(sys: System, st: FullState, n_steps, dt, v_catch=V_CATCH, loop_kind: str = "lax", *,
            theta_catch=THETA_CATCH, energy_tol=None) -> FullState:
    """Advance by ``n_steps`` grid steps of ``dt``, shocks, catches and slips inside; a run
    needing more than ``MAX_ITER_PER_STEP`` sub-steps per grid step is stopped and flagged.

    Args:
        sys: the system.
        st: the state.
        n_steps: grid steps, a Python int or a traced integer.
        dt: grid step, time units.
        v_catch: catch velocity, rad per time unit.
        loop_kind: kind of while loop.
        theta_catch: catch excursion, rad.
        energy_tol: step control: largest energy error of one RK4 step relative to
            ``energy_scale(N)`` (default ``ENERGY_TOL``; ``inf``: no step control).
    Returns:
        The state after the steps (``stalled`` incremented when the budget stopped it).
    """
    tol = (ENERGY_TOL if energy_tol is None else energy_tol) * energy_scale(sys.N)
    target = st.step + n_steps
    cap = st.n_iter + n_steps * MAX_ITER_PER_STEP
    max_steps = n_steps * MAX_ITER_PER_STEP if isinstance(n_steps, int) else None
    st = while_loop(lambda s: (s.step < target) & (s.n_iter < cap),
                    lambda s: _iterate(sys, s, dt, v_catch, theta_catch, loop_kind, tol),
                    st, max_steps=max_steps, kind=loop_kind)
    return eqx.tree_at(lambda s: s.stalled, st, st.stalled + (st.step < target).astype(jnp.int32))


def dt_limit_full(params) -> float:
    """Estimated largest stable RK4 step: 2.83 / sqrt(lambda_max), lambda_max the largest
    eigenvalue of M(theta)^-1 W over the cell's corners (all theta_i = +-phi_s alternated or
    equal), with a 10 % margin. No friction term: the full model has none between shocks.

    Args:
        params: concrete ``granjax.Params`` (N, J, phi_s used).
    Returns:
        The step limit, time units.
    """
    N, J, phi_s = params.N, float(params.J), float(params.phi_s)
    W = np.arange(N, 0, -1, dtype=float)
    lam = 0.0
    for th in (np.zeros(N), phi_s * np.where(np.arange(N) % 2 == 0, -1.0, 1.0)):
        M = inertia(th, J, xp=np)  # numpy on the host: nothing compiled (was ~20 eager ops)
        Ws = np.sqrt(W)
        lam = max(lam, float(np.linalg.eigvalsh(Ws[:, None] * np.linalg.inv(M) * Ws[None, :]).max()))
    return 0.9 * 2.83 / math.sqrt(lam)


class FullModel(AbstractIntegrator):
    """The full model's event-driven integrator (Eqs. (3)-(6)) behind the interface of
    ``granjax.integrators.AbstractIntegrator``: ``RunSpec(method=FullModel(...))`` runs the full
    model on the shared driver (``granjax.drivers``; ``granjax.full.simulate_full`` does this).

    RK4 between events under an energy-based step control, located shocks (re-indexing, one
    linear solve), catches and slips; no friction (``Params.rho`` unused). Batches are vmapped
    by default (``RunSpec(batching="map")`` runs one pile after the other: about 2x cheaper on
    a CPU, the same numbers to round-off); ``granjax.full.run_full_batch`` runs a batch of one
    pile unbatched.

    Fields:
        v_catch: a layer leaving a shock with |theta'| <= v_catch (rad per time unit) is
            caught (comes to rest in its trap).
        theta_catch: ... or when the force turns it back within an excursion
            theta'^2 / (2 |theta''|) <= theta_catch (rad).
        energy_tol: step control: largest energy error of one RK4 step, relative to
            ``energy_scale(N)`` (``inf``: none).
        loop: kind of the event loops (static, ``granjax.integrators.loops``).
    """

    name: ClassVar[str] = "full"
    default_layout: ClassVar[str] = "vmap"  # the full model's batches as before the shared driver
    v_catch: float | jax.Array = V_CATCH
    theta_catch: float | jax.Array = THETA_CATCH
    energy_tol: float | jax.Array = ENERGY_TOL
    loop: str = eqx.field(static=True, default="lax")

    def make_system(self, params, run) -> System:
        """The system of ``params`` (traps always on; ``run`` unused).

        Args:
            params: ``granjax.Params`` (radians).
            run: the ``RunSpec``.
        Returns:
            ``granjax.system.System`` in JAX's default float.
        """
        del run
        return make_system(params, dtype=jnp.result_type(float))

    def init(self, sys, theta, omega, held):
        """The settled state at t = 0 (``init_state``).

        Args:
            sys: the system (``make_system``).
            theta: (N,) wrapped angles, rad.
            omega: (N,) theta', rad per time unit.
            held: (N,) bool, layers at rest in their trap (``None``: none).
        Returns:
            ``FullState`` at t = 0.
        """
        held = jnp.zeros(sys.N, bool) if held is None else held  # None: a random start
        return init_state(sys, theta, omega, held, self.loop)

    def advance(self, sys, st, n_steps, dt):
        """``n_steps`` grid steps of ``dt`` (``advance`` with this object's tolerances).

        Args:
            sys: the system.
            st: ``FullState``.
            n_steps: grid steps (Python int or traced integer).
            dt: grid step, time units.
        Returns:
            ``FullState`` after the steps.
        """
        return advance(sys, st, n_steps, dt, self.v_catch, self.loop,
                       theta_catch=self.theta_catch, energy_tol=self.energy_tol)

    def after_angle_change(self, sys, st):
        """The held set settled again under the new trap bounds of ``sys`` (``settle``).

        Args:
            sys: the system at the new angle.
            st: ``FullState``.
        Returns:
            The settled ``FullState``.
        """
        return settle(sys, st, self.loop)

    def energy(self, sys, st):
        """E = T + U of the full model (not Eq. (7)'s).

        Args:
            sys: the system.
            st: ``FullState``.
        Returns:
            Scalar energy, m g d.
        """
        return system_energy(sys, st.theta, st.omega, st.k)

    def outputs(self, st) -> dict:
        """The raw keys of a full-model run beyond the driver's common ones.

        Args:
            st: the final ``FullState``.
        Returns:
            dict: ``n_hops`` (the re-indexing shocks), ``n_catches``, ``n_slips``,
            ``catch_dissipated`` (energy lost at catches), ``min_event_loss`` (smallest loss of
            one shock or catch), ``max_drift`` (largest |E - E_after_last_event| between
            events, absolute, m g d), ``n_rejected`` (rejected trial steps).
        """
        return dict(n_hops=st.n_shocks, n_catches=st.n_catches, n_slips=st.n_slips,
                    catch_dissipated=st.catch_loss, min_event_loss=st.min_loss,
                    max_drift=st.max_drift, n_rejected=st.n_rejected)

    def stability_limit(self, params, omega0):
        """``dt_limit_full(params)`` (no friction: ``omega0`` unused).

        Args:
            params: concrete ``Params``.
            omega0: unused.
        Returns:
            The largest stable dt, time units.
        """
        del omega0
        return dt_limit_full(params)
