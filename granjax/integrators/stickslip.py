"""The accurate integrator: RK4 on smooth pieces, located trap crossings, held traps.

In the unwrapped angle the potential of Eq. (7) is continuous but V-shaped at every
re-indexing point theta = +-phi_s: the force jumps there, so the model is a nonsmooth
(Filippov) system with stick-slip. One *iteration* of this scheme advances the pile from its
time t towards the next grid time (step + 1) dt and stops at the first event inside:

1. A trial classical RK4 step of the smooth continuation (the force of the current cell, no
   wrapping inside the step; held layers frozen: theta''_H = 0, the free layers obey
   K_FF theta''_F = W_F g_F). k1 is the previous end-point evaluation, so a step costs
   4 right-hand sides.
2. Crossings of free layers through +-phi_s are located on the quintic Hermite interpolant
   of theta (theta, theta', theta'' at both ends: O(h^6) in theta, O(h^5) in theta'), by
   sampling, bisection and Newton; the last Newton step carries the gradient, so the event
   time is differentiable (implicit function theorem).
3. Slips of held layers: the force the chain asks of a held layer, r = (K theta'')_n / W_n,
   must stay inside the trap's bounds [-sin(phi_s + phi), sin(phi_s - phi)]; the time it
   leaves them is located by linear interpolation between the ends of the step.
4. At the earliest event the state is read off the interpolant and the event applied:
   * a crossing re-indexes the layer (theta -> -theta, k += +-1); the force jumps, the
     velocity does not;
   * a crossing of a layer oscillating about its trap with vanishing amplitude (|theta'| <=
     v_catch, or the force beyond the kink turns it back within an excursion
     theta'^2 / (2 |theta''|) <= theta_catch; never in the no-trap model) *catches* the layer:
     the velocities are projected
     onto theta'_n = 0 in the kinetic-energy metric (an inelastic event; the energy
     1/2 theta'_n^2 / P_nn it removes is added to the dissipated total) and n joins the held
     set. This is how a grain oscillating in its trap with vanishing amplitude comes to rest
     instead of chattering (each bounce takes a time ~ |theta'| / |theta''|);
   * a slip releases the held layer on the side its force points to.
   Then the small complementarity problem of the held set is settled: while some held layer's
   force lies outside its bounds (by more than ``SLIP_MARGIN``), the worst one is released.
5. The constrained inverse P = (K_FF)^-1 is kept by rank-one updates when a layer is caught
   or released (O(N^2)) and refreshed from scratch once per chunk.

A pile at rest below phi_s therefore stays exactly at rest (P = 0, theta'' = 0 exactly).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jax import lax

from .. import model
from ..system import PileState, System, constrained_inverse
from . import heldset
from .events import (
    MAX_ITER_PER_STEP,
    SLIP_MARGIN,
    THETA_CATCH,
    V_CATCH,
    crossing_candidates,
    first_crossing,
    horner,
    horner_d,
    pick,
    quintic,
    safe_positive,
    slip_time,
)
from .loops import while_loop
from .rk4 import rk4_step

__all__ = ["init_state", "advance", "refresh", "settle", "iterate", "acceleration", "reaction",
           "violation", "rank_one", "SLIP_MARGIN", "MAX_ITER_PER_STEP", "THETA_CATCH", "V_CATCH"]


# ---------------------------------------------------------------- right-hand side

def acceleration(sys: System, P, theta, omega):
    """theta'' with the held layers at rest: P W g (P zero on held rows/columns).

    Args:
        sys: the derived constants (``granjax.system.System``).
        P: (N, N) constrained inverse (K_FF)^-1 on the free layers, zero on the rows and
            columns of the held ones (``system.constrained_inverse``, ``PileState.P``).
        theta: (N,) angles, rad (the force of the current cell, no wrapping).
        omega: (N,) theta', rad per time unit.
    Returns:
        (N,) theta'', rad per time unit^2; exactly 0 on the held layers.
    """
    return P @ (sys.W * sys.force(theta, omega))


def reaction(sys: System, acc, held):
    """Force per unit weight that the chain asks of each held layer: (K theta'')_n / W_n.

    Args:
        sys: the derived constants.
        acc: (N,) theta'' of the pile (``acceleration``), rad per time unit^2.
        held: (N,) bool, the held layers.
    Returns:
        (N,) force per unit weight (units of m g per grain), to be compared with the trap
        bounds [``sys.lower``, ``sys.upper``]; 0 on the free layers.
    """
    # dense K @ acc: on CPU one small matvec is much cheaper than the four cumulative sums of
    # the O(N) product (XLA lowers cumsum to a slow reduce-window)
    return jnp.where(held, (sys.K @ acc) / sys.W, 0.0)


# ---------------------------------------------------------------- held-set updates (the
# interpolants and the event search are in events.py)

def rank_one(P, a, b, zero):
    """P + a b^T with the rows and columns of ``zero`` set to exactly 0 (one pass over P).

    Args:
        P: (N, N) matrix.
        a, b: (N,) vectors.
        zero: (N,) bool, rows and columns to clear (e.g. a layer just held).
    Returns:
        (N, N) matrix.
    """
    return jnp.where(zero[:, None] | zero[None, :], 0.0, P + a[:, None] * b[None, :])


def _catch_P(P, e):
    """Add layer n (mask e) to the held set: P <- P - P e_n e_n^T P / P_nn, row/column n
    zeroed."""
    col = P @ e
    P = P - jnp.outer(col, col) / safe_positive(e @ col)
    keep = 1.0 - e
    return P * (keep[:, None] * keep[None, :])


def _release_P(P, K, e):
    """Remove layer n (mask e) from the held set (block inverse with the Schur complement)."""
    kn = K @ e
    Pb = P @ kn
    s = e @ kn - kn @ Pb
    u = Pb - e
    return P + jnp.outer(u, u) / safe_positive(s)


def _release(sys: System, st: PileState, e, to_plus):
    """Release held layer n (mask e) onto the +phi_s side (forward, k += 1) or the -phi_s
    side (``heldset.release``), P updated."""
    return eqx.tree_at(lambda s: s.P, heldset.release(st, e, to_plus, sys.phi_s),
                       _release_P(st.P, sys.K, e))


def violation(sys: System, react, held):
    """How far each held layer's force lies outside its trap bounds [``sys.lower``, ``sys.upper``].

    Args:
        sys: the derived constants.
        react: (N,) force per unit weight asked of each layer (``reaction``).
        held: (N,) bool, the layers to check (callers pass the held layers eligible for release,
            ``held & ~fresh``).
    Returns:
        (N,) max(react - upper, lower - react) per unit weight: > 0 outside the bounds, <= 0
        inside; -inf on the layers not checked.
    """
    v = jnp.maximum(react - sys.upper, sys.lower - react)
    return jnp.where(held, v, -jnp.inf)


def _hold_at_kink(sys: System, s: PileState, e) -> PileState:
    """Hold the free layer of mask e, resting on its trap point with zero velocity
    (``heldset.hold_at_kink``), P updated."""
    return eqx.tree_at(lambda x: x.P, heldset.hold_at_kink(s, e, sys.phi_s), _catch_P(s.P, e))


def _catch_one(sys: System, s: PileState, e) -> PileState:
    """Catch the free layer of mask e: inelastic projection onto theta'_n = 0 in the
    kinetic-energy metric (the energy 1/2 theta'_n^2 / P_nn it removes counts as dissipated),
    then hold it."""
    w = pick(s.omega, e)
    col = s.P @ e
    pnn = safe_positive(e @ col)
    s = eqx.tree_at(lambda x: (x.omega, x.dissipated, x.n_catches), s,
                    (jnp.where(e > 0, 0.0, s.omega - col * (w / pnn)),
                     s.dissipated + 0.5 * w * w / pnn, s.n_catches + 1))
    return _hold_at_kink(sys, s, e)


def _catch_cluster(sys: System, st: PileState, v_catch, loop_kind: str,
                   active=None) -> PileState:
    """After a catch, also catch every other free layer resting on its trap point with
    |theta'| <= v_catch (``heldset.catch_cluster``; ``active``: its masked form)."""
    return heldset.catch_cluster(st, sys.phi_s, v_catch, lambda s, e: _catch_one(sys, s, e),
                                 sys.N, loop_kind, active=active)


def _evaluate(sys: System, s: PileState) -> PileState:
    """theta'' and the forces on the held layers of ``s`` (its P, held set, angles and
    velocities): the settle's evaluation."""
    acc = acceleration(sys, s.P, s.theta, s.omega)
    return eqx.tree_at(lambda x: (x.acc, x.react), s, (acc, reaction(sys, acc, s.held)))


def _settle(sys: System, st: PileState, loop_kind: str, active=None) -> PileState:
    """Recompute theta'' and the held forces and settle the held set's complementarity
    problem (``heldset.settle``): release held layers whose force is outside the trap bounds,
    and hold again layers just released (resting on their kink, zero velocity) that the chain
    now pushes back across it, the worst first, until neither happens (at most 2N pivots).
    Layers caught or held again during the current grid step (``fresh``) are not released
    before the next one: a force sitting on its bound would otherwise be caught and released
    without end at one instant."""
    evaluate = lambda s: _evaluate(sys, s)

    def viol(s):
        return violation(sys, s.react, s.held & ~s.fresh), s.react > sys.upper

    return heldset.settle(st, sys.phi_s, viol, lambda s, e, up: _release(sys, s, e, up),
                          lambda s, e: _hold_at_kink(sys, s, e), evaluate, sys.N, loop_kind,
                          active=active)


# ---------------------------------------------------------------- one iteration

def _where(has, a, b):
    """a where the event happens, b elsewhere; ``has`` is the Python True of the branching step
    (then a itself: no select, the same program as before) or a traced bool (masked step)."""
    return a if has is True else jnp.where(has, a, b)


def iterate(sys: System, st: PileState, dt, v_catch, loop_kind: str,
            theta_catch, target, cap, masked: bool = False, active=None) -> PileState:
    """One iteration of the scheme (module docstring, steps 1-4) towards the next grid time.

    A trial RK4 step from ``st.t`` to (st.step + 1) dt with the held layers frozen; without a
    crossing or a slip in it, the state at that grid time (step + 1, ``fresh`` cleared). Else
    the state at the earliest event, read off the quintic interpolant, with the event applied
    (re-indexing, or a catch followed by its cluster, or a slip), P updated by one rank-one
    change and the held set settled; ``step`` then stays and the caller iterates again.

    Two programs compute the same iteration. ``masked=False`` branches (``lax.cond``) on
    whether the trial step holds an event: the event work runs only when needed, the cheapest
    for one pile. ``masked=True`` has no branch: every call does the same work, the event
    applied as masked arithmetic (the rank-one update of P with weight zero, no layer
    re-indexed, the settle and catch-cluster loops not entered) where nothing happens. Under
    ``jax.vmap`` a branch on a batched condition runs both ways for every member, and its
    nested loops and selects over P cost more than the event itself; the masked step is the
    one to batch (``StickSlip.for_layout``). The two agree to round-off.

    Args:
        sys: the derived constants.
        st: the state; ``st.acc``, ``st.react`` and ``st.P`` must belong to it (as left by
            ``init_state``, ``refresh``, ``settle`` or a previous iteration). Held layers sit at
            -phi_s with zero velocity.
        dt: grid step, time units (scalar; may be traced).
        v_catch: catch velocity, rad per time unit (scalar; may be traced).
        loop_kind: kind of the inner while loops (static str, ``loops.LOOP_KINDS``).
        theta_catch: catch excursion, rad (scalar; may be traced).
        target: int32 scalar, the grid step at which the caller's loop stops; a stalled run has
            its ``step`` set to it.
        cap: int32 scalar, the largest ``n_iter``: an event that reaches it stops the run
            (``stalled`` + 1).
        masked: static bool, the branch-free program (above).
        active: None, or (masked only) a bool scalar: where False the state is returned
            unchanged (P untouched: its update has weight zero), so that a batch can iterate
            all its members together until every one reached its target (``advance``).
    Returns:
        The ``PileState`` after the iteration (``n_iter`` + 1).
    """
    t_target = (st.step + 1).astype(st.t.dtype) * dt
    h = t_target - st.t
    P = st.P
    rate = lambda om: model.dissipation_rate(om, sys.rho)
    # d/dt of the dissipation rate, for the quintic interpolant of the dissipated energy
    rate_d = lambda om, a: 3.0 * sys.rho * jnp.sum(sys.W * jnp.abs(om) * om * a)

    def f(y):
        th, om, _ = y
        return om, acceleration(sys, P, th, om), rate(om)

    y0 = (st.theta, st.omega, st.dissipated)
    th1, om1, D1 = rk4_step(f, y0, (st.omega, st.acc, rate(st.omega)), h)
    a1 = acceleration(sys, P, th1, om1)
    r1 = reaction(sys, a1, st.held)
    c = quintic(st.theta, st.omega, st.acc, th1, om1, a1, h)
    eligible = st.held & ~st.fresh

    def no_event(_):
        return eqx.tree_at(
            lambda s: (s.t, s.step, s.theta, s.omega, s.dissipated, s.acc, s.react, s.fresh,
                       s.n_iter),
            st, (t_target, st.step + 1, th1, om1, D1, a1, r1, jnp.zeros_like(st.fresh),
                 st.n_iter + 1))

    def event(tau, tau_c, n_c, b_c, tau_s, n_s, s_plus, has):
        # has: Python True (branching step: this runs only when there is an event) or a traced
        # bool (masked step: where it is False, every update below has weight zero and the
        # state is that of ``no_event``)
        tt = jnp.clip(tau, 0.0, 1.0)
        if has is not True:
            tt = jnp.where(has, tt, 1.0)
        th_e = jnp.where(st.held, st.theta, _where(has, horner(c, tt), th1))
        om_e = jnp.where(st.held, 0.0, _where(has, horner_d(c, tt) / h, om1))
        cD = quintic(st.dissipated, rate(st.omega), rate_d(st.omega, st.acc), D1, rate(om1),
                      rate_d(om1, a1), h)
        s = eqx.tree_at(lambda x: (x.t, x.theta, x.omega, x.dissipated, x.n_iter), st,
                        (_where(has, st.t + tt * h, t_target), th_e, om_e,
                         _where(has, horner(cD, tt), D1), st.n_iter + 1))
        # --- a free layer reaches its trap point b = +-phi_s (crossing), or a held layer's
        # force leaves the bounds (slip). All variants are built with masks and one rank-one
        # update of P, then settled once: no nested branches, which under vmap would all run.
        crossing = tau_c <= tau_s
        e = jnp.where(crossing, n_c, n_s)  # one-hot mask of the layer concerned
        if has is not True:
            e = jnp.where(has, e, 0.0)  # no layer concerned: every update below is zero
        m = e > 0
        b = b_c
        w = pick(om_e, e)
        # Re-index, then look where the layer goes: if the force beyond the kink turns it back
        # within an excursion w^2 / (2 |theta''|) <= theta_catch (or it is slower than
        # v_catch), it oscillates about its trap with vanishing amplitude: catch it instead.
        kn = sys.K @ e
        if has is True:
            col = s.P @ e  # row/column n of the symmetric P
            Pb = s.P @ kn
        else:
            # one product with P: a crossing needs P e, a slip P K e (P is per member, so each
            # product reads all of it)
            col = Pb = s.P @ jnp.where(crossing, e, kn)
        pnn = safe_positive(e @ col)
        th_hop = jnp.where(m, -b, th_e)
        a = col @ (sys.W * sys.force(th_hop, om_e))  # theta''_n after re-indexing
        small = (a * w < 0) & (w * w <= 2.0 * theta_catch * jnp.abs(a))
        caught = crossing & sys.trap & ((jnp.abs(w) <= v_catch) | small)
        hop = crossing & ~caught
        slip = ~crossing
        if has is not True:
            caught, hop, slip = caught & has, hop & has, slip & has
        to_plus = s_plus

        schur = safe_positive(e @ kn - kn @ Pb)
        # catch: P - P e e^T P / P_nn with row/column n zeroed; release: P + u u^T / schur
        u = jnp.where(slip, Pb - e, col)
        coef = jnp.where(slip, 1.0 / schur, jnp.where(caught, -1.0 / pnn, 0.0))
        keep = jnp.where(caught, 1.0 - e, 1.0)
        if has is True:
            P = (s.P + coef * jnp.outer(u, u)) * (keep[:, None] * keep[None, :])
        else:
            P = rank_one(s.P, coef * u, u, caught & m)

        theta = jnp.where(m & hop, -b, jnp.where(m & caught, -sys.phi_s,
                          jnp.where(m & slip, jnp.where(to_plus, sys.phi_s, -sys.phi_s), th_e)))
        dk = jnp.where(hop, jnp.where(b < 0, 1.0, -1.0),
                       jnp.where(caught, jnp.where(b > 0, -1.0, 0.0),
                                 jnp.where(to_plus, 1.0, 0.0)))
        omega = jnp.where(caught, jnp.where(m, 0.0, om_e - col * (w / pnn)), om_e)
        held = jnp.where(caught, s.held | m, jnp.where(slip, s.held & ~m, s.held))
        fresh = jnp.where(caught, s.fresh | m, jnp.where(slip, s.fresh & ~m, s.fresh))
        new = eqx.tree_at(
            lambda x: (x.theta, x.omega, x.k, x.held, x.fresh, x.P, x.dissipated, x.n_hops,
                       x.n_catches, x.n_slips), s,
            (theta, omega, s.k + e * dk, held, _where(has, fresh, jnp.zeros_like(fresh)), P,
             s.dissipated + jnp.where(caught, 0.5 * w * w / pnn, 0.0),
             s.n_hops + hop.astype(s.n_hops.dtype), s.n_catches + caught.astype(s.n_hops.dtype),
             s.n_slips + slip.astype(s.n_hops.dtype)))
        if has is True:
            new = lax.cond(caught, lambda x: _catch_cluster(sys, x, v_catch, loop_kind),
                           lambda x: x, new)
            new = _settle(sys, new, loop_kind)
        else:
            new = _catch_cluster(sys, new, v_catch, loop_kind, active=caught)
            new = _settle(sys, new, loop_kind, active=has)
            # without an event the end of the trial step is already evaluated
            new = eqx.tree_at(lambda x: (x.acc, x.react, x.step), new,
                              (jnp.where(has, new.acc, a1), jnp.where(has, new.react, r1),
                               jnp.where(has, new.step, st.step + 1)))
        # Only an event can stall time. A stalled run ends here: step jumps to the target so
        # the loop stops (t stays where it stalled) and ``stalled`` flags it. Checked in this
        # branch rather than in the loop's condition: there, on XLA:CPU, it made every
        # sub-step ~1.4x dearer (measured).
        over = new.n_iter >= cap
        if has is not True:
            over = over & has
        return eqx.tree_at(lambda x: (x.step, x.stalled), new,
                           (jnp.where(over, target, new.step),
                            new.stalled + over.astype(new.stalled.dtype)))

    def first_event(has):
        # a sample outside the cell, or a force outside the bounds at the end, implies an
        # event in (0, 1]: no second check needed
        tau_c, n_c, b_c = first_crossing(c, sys.phi_s, ~st.held, masked=has is not True)
        tau_s, n_s, s_plus = slip_time(st.react, r1, sys.lower, sys.upper, eligible)
        tau = jnp.minimum(tau_c, tau_s)
        if has is True:
            return event(tau, tau_c, n_c, b_c, tau_s, n_s, s_plus, True)
        found = tau <= 1.0
        return event(tau, tau_c, n_c, b_c, tau_s, n_s, s_plus,
                     found if has is None else found & has)

    if masked:
        if active is None:
            return first_event(None)
        new = first_event(active)
        # an inactive member keeps its state (P unchanged already: no layer concerned)
        return jax.tree_util.tree_map(lambda a, b: a if a is new.P else jnp.where(active, a, b),
                                      new, st)
    maybe_cross, _, _, _ = crossing_candidates(c, sys.phi_s, ~st.held)
    # a held layer slips when its force leaves the bounds during the step, or at once when it
    # is already outside them: a layer caught in the previous grid step and kept by the
    # ``fresh`` rule (before, it stayed held until some later event's settle, an O(1) delay
    # that made trajectories converge at first order only: docs/benchmarks/workprec.md)
    maybe_slip = jnp.any(eligible & ((r1 > sys.upper) | (r1 < sys.lower)
                                     | (violation(sys, st.react, eligible) > SLIP_MARGIN)))
    return lax.cond(maybe_cross | maybe_slip, lambda _: first_event(True), no_event, None)


# ---------------------------------------------------------------- public

def settle(sys: System, st: PileState, loop_kind: str = "lax") -> PileState:
    """Recompute theta'' and the held forces and settle the held set under ``sys`` (e.g. after
    the angle, hence the trap bounds, changed; P does not depend on the angle).

    Args:
        sys: the derived constants (possibly at a new angle).
        st: the state; ``st.P`` must match its held set. Held layers sit at -phi_s with zero
            velocity.
        loop_kind: kind of the settle loop (static str, ``loops.LOOP_KINDS``).
    Returns:
        ``PileState`` with acc, react, the held set (and P, by rank-one updates) consistent:
        no eligible held layer's force outside its bounds by more than ``SLIP_MARGIN``.
    """
    return _settle(sys, st, loop_kind)


def refresh(sys: System, st: PileState, loop_kind: str = "lax") -> PileState:
    """Recompute P from scratch (bounds the drift of the rank-one updates) and settle.

    Args:
        sys: the derived constants.
        st: the state (its held layers at -phi_s with zero velocity).
        loop_kind: kind of the settle loop (static str, ``loops.LOOP_KINDS``).
    Returns:
        ``PileState`` with P = ``system.constrained_inverse(sys.K, st.held)``, then settled.
    """
    st = eqx.tree_at(lambda s: s.P, st, constrained_inverse(sys.K, st.held))
    return _settle(sys, st, loop_kind)


def init_state(sys: System, theta, omega, held, loop_kind: str = "lax") -> PileState:
    """State at t = 0 from wrapped angles, velocities and the held mask (held layers must sit
    at -phi_s with zero velocity); k = 0; settles the held set.

    Args:
        sys: the derived constants.
        theta: (N,) wrapped angles in [-phi_s, phi_s], rad (its dtype is the state's).
        omega: (N,) theta', rad per time unit (set to 0 on the held layers).
        held: (N,) bool, layers at rest in their trap; or ``None``: nothing held and nothing
            to settle (a random start: no layer rests on its kink), so the state is evaluated
            without the settle loop, which is then not compiled (the start program of a random
            start is ~3x smaller). The numbers are those of an all-False mask: with nothing
            held and no layer resting at -phi_s with zero velocity the settle pivots nothing.
        loop_kind: kind of the settle loop (static str, ``loops.LOOP_KINDS``).
    Returns:
        ``PileState`` at t = 0, step 0, counters 0, P, acc and react computed; the settle may
        release held layers whose force is outside the trap bounds (e.g. above phi_s).
    """
    dtype = theta.dtype
    N = sys.N
    zero = jnp.zeros((), dtype)
    izero = jnp.zeros((), jnp.int32)
    free = held is None
    held = jnp.zeros(N, bool) if free else held
    st = PileState(t=zero, step=izero, theta=theta, omega=jnp.where(held, 0.0, omega),
                   k=jnp.zeros(N, dtype), held=held, dissipated=zero,
                   P=jnp.zeros((N, N), dtype), acc=jnp.zeros(N, dtype), react=jnp.zeros(N, dtype),
                   fresh=jnp.zeros(N, bool), n_hops=izero, n_catches=izero, n_slips=izero,
                   n_iter=izero, stalled=izero)
    if not free:
        return refresh(sys, st, loop_kind)
    # refresh without the settle loop: its first evaluation is all it would do
    return _evaluate(sys, eqx.tree_at(lambda s: s.P, st, constrained_inverse(sys.K, held)))


def advance(sys: System, st: PileState, n_steps: int, dt, v_catch=V_CATCH, loop_kind: str = "lax",
            *, theta_catch=THETA_CATCH, masked: bool = False):
    """Advance by ``n_steps`` grid steps of ``dt`` (events handled inside).

    A layer reaching its trap point re-indexes, unless it is oscillating about the trap with
    vanishing amplitude: |theta'| <= ``v_catch`` (rad per time unit), or the force beyond the
    kink turns it back within an excursion theta'^2 / (2 |theta''|) <= ``theta_catch`` (rad);
    then it is caught (comes to rest; the energy removed counts as dissipated). A run needing
    more than ``MAX_ITER_PER_STEP`` sub-steps per grid
    step on average is stopped and flagged (``stalled`` counts it); time is never skipped
    silently.

    Args:
        sys: the derived constants.
        st: the state (from ``init_state`` or an earlier ``advance`` with the same dt).
        n_steps: number of grid steps, a Python int (0 returns ``st``; it bounds the loop, as
            reverse-mode loops need) or a traced integer (``loop_kind="lax"`` only).
        dt: grid step, time units (d/g)^1/2 (scalar; may be traced).
        v_catch: catch velocity, rad per time unit (may be traced).
        loop_kind: kind of the while loops (static str, ``loops.LOOP_KINDS``).
        theta_catch: catch excursion, rad (keyword only; may be traced).
        masked: static bool (keyword only): the branch-free iteration, the fast one under
            ``jax.vmap`` (``iterate``).
    Returns:
        ``PileState`` at grid step ``st.step + n_steps`` (t = step dt); for a stalled run,
        ``step`` is that target, t where it stalled and ``stalled`` > 0.
    Raises:
        ValueError: for a traced ``n_steps`` with ``loop_kind`` ``"checkpointed"`` or
            ``"bounded"`` (equinox's loop then has no ``max_steps``).
    """
    if isinstance(n_steps, int) and n_steps == 0:
        return st
    if masked and loop_kind == "lax":
        return _advance_masked(sys, st, jnp.asarray(n_steps, jnp.int32), dt, v_catch, theta_catch)
    target = st.step + n_steps
    cap = st.n_iter + n_steps * MAX_ITER_PER_STEP

    def cond(s):
        return s.step < target

    def body(s):
        return iterate(sys, s, dt, v_catch, loop_kind, theta_catch, target, cap, masked)

    # past the cap only steps without an event can follow: at most n_steps more iterations
    max_steps = n_steps * (MAX_ITER_PER_STEP + 1) if isinstance(n_steps, int) else None
    st = while_loop(cond, body, st, max_steps=max_steps, kind=loop_kind)
    return eqx.tree_at(lambda s: s.stalled, st, st.stalled + (st.step < target).astype(jnp.int32))


@jax.custom_batching.custom_vmap
def _advance_masked(sys, st, n_steps, dt, v_catch, theta_catch):
    """``advance`` with the masked iteration, for one pile (forward mode only)."""
    target = st.step + n_steps
    cap = st.n_iter + n_steps * MAX_ITER_PER_STEP
    st = lax.while_loop(lambda s: s.step < target,
                        lambda s: iterate(sys, s, dt, v_catch, "lax", theta_catch, target, cap,
                                          masked=True), st)
    return eqx.tree_at(lambda s: s.stalled, st, st.stalled + (st.step < target).astype(jnp.int32))


@_advance_masked.def_vmap
def _advance_masked_batch(axis_size, in_batched, sys, st, n_steps, dt, v_catch, theta_catch):
    """The batched ``advance``: one loop for the whole batch, running until every member reached
    its target; each iteration is the masked iteration of every member, an inactive member
    (already at its target) left unchanged by its weights, not by a select over the whole
    state (``lax.while_loop`` under ``vmap`` selects every leaf, P included, every iteration)."""
    axes = jax.tree_util.tree_map(lambda b: 0 if b else None, in_batched)
    st = jax.tree_util.tree_map(
        lambda x, b: x if b else jnp.broadcast_to(x, (axis_size,) + jnp.shape(x)), st, in_batched[1])
    n = n_steps if in_batched[2] else jnp.broadcast_to(n_steps, (axis_size,))
    target = st.step + n
    cap = st.n_iter + n * MAX_ITER_PER_STEP
    one = lambda sy, s, tg, cp, d, vc, tc: iterate(sy, s, d, vc, "lax", tc, tg, cp, masked=True,
                                                   active=s.step < tg)
    step = jax.vmap(one, in_axes=(axes[0], 0, 0, 0, axes[3], axes[4], axes[5]))
    st = lax.while_loop(lambda s: jnp.any(s.step < target),
                        lambda s: step(sys, s, target, cap, dt, v_catch, theta_catch), st)
    st = eqx.tree_at(lambda s: s.stalled, st, st.stalled + (st.step < target).astype(jnp.int32))
    return st, jax.tree_util.tree_map(lambda _: True, st)
