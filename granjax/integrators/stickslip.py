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
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
from jax import lax

from .. import model
from .rk4 import rk4_step
from ..system import PileState, System, constrained_inverse

__all__ = ["init_state", "advance", "refresh", "settle", "SLIP_MARGIN", "MAX_ITER_PER_STEP"]

SLIP_MARGIN = 1e-12
"""A held layer is released by the complementarity check when its force is outside the trap
bounds by more than this (per unit weight): rounding alone never releases it."""

GRAZE_TOL = 1e-9
"""Largest excursion (rad) beyond a trap point that, when the layer is back inside by the end
of the step, is ignored (energy error below W_n * 1.2e-9 per occurrence)."""

THETA_CATCH = 1e-3
"""Default excursion (rad) below which an oscillation about a trap counts as vanished."""

MAX_ITER_PER_STEP = 64
"""Sub-steps (events + 1) allowed per grid step, on average over one call of ``advance`` (a
chunk): an event beyond that budget stops the run and flags it as stalled (reported, never
silently skipped)."""

_N_SAMPLES = 8
_N_BISECT = 3
_N_NEWTON = 3


# ---------------------------------------------------------------- right-hand side

def _acc(sys: System, P, theta, omega):
    """theta'' with the held layers at rest: P W g (P zero on held rows/columns)."""
    return P @ (sys.W * sys.force(theta, omega))


def _reaction(sys: System, acc, held):
    """Force per unit weight that the chain asks of each held layer: (K theta'')_n / W_n."""
    # dense K @ acc: on CPU one small matvec is much cheaper than the four cumulative sums of
    # the O(N) product (XLA lowers cumsum to a slow reduce-window)
    return jnp.where(held, (sys.K @ acc) / sys.W, 0.0)


# ---------------------------------------------------------------- interpolants

def _quintic(th0, om0, a0, th1, om1, a1, h):
    """Coefficients c[0..5] (in tau = s/h in [0, 1]) of the quintic Hermite interpolant."""
    w0, w1 = h * om0, h * om1
    q0, q1 = h * h * a0, h * h * a1
    d = th1 - th0
    c3 = 10 * d - 6 * w0 - 4 * w1 - 1.5 * q0 + 0.5 * q1
    c4 = -15 * d + 8 * w0 + 7 * w1 + 1.5 * q0 - q1
    c5 = 6 * d - 3 * w0 - 3 * w1 - 0.5 * q0 + 0.5 * q1
    return jnp.stack([th0, w0, 0.5 * q0, c3, c4, c5])


def _horner(c, tau):
    p = c[5]
    for j in range(4, -1, -1):
        p = p * tau + c[j]
    return p


def _horner_d(c, tau):
    p = 5 * c[5]
    for j in range(4, 0, -1):
        p = p * tau + j * c[j]
    return p


def _crossing_candidates(c, phi_s, free):
    """Sample the interpolants at tau = j/m: which free layers leave [-phi_s, phi_s] in the
    step, and a linear estimate of when. Returns (any, estimated tau per layer, bracket lo)."""
    m = _N_SAMPLES
    taus = jnp.arange(0, m + 1, dtype=c.dtype) / m
    vals = _horner(c[:, None, :], taus[:, None])  # (m + 1, N); row 0 is theta0
    # A grazing excursion (out by at most GRAZE_TOL and back inside by the end of the step) is
    # no crossing: a layer resting on its trap point with a round-off velocity would otherwise
    # be caught, released and caught again at one instant, each catch kicking its neighbours.
    excursion = jnp.max(jnp.abs(vals[1:]), axis=0) - phi_s
    grazing = (excursion <= GRAZE_TOL) & (jnp.abs(vals[-1]) <= phi_s)
    out = (jnp.abs(vals[1:]) > phi_s) & (free & ~grazing)[None, :]
    has = jnp.any(out, axis=0)
    j = jnp.argmax(out, axis=0)  # first sample outside: tau in (j/m, (j+1)/m]
    rows = jnp.arange(m + 1)[:, None]
    v_in = jnp.sum(jnp.where(rows == j[None], vals, 0.0), 0)  # masks, not gathers: cheap
    v_out = jnp.sum(jnp.where(rows == j[None] + 1, vals, 0.0), 0)  # under vmap on CPU
    b = jnp.where(v_out > 0, phi_s, -phi_s)
    frac = jnp.clip((b - v_in) / jnp.where(v_out != v_in, v_out - v_in, 1.0), 0.0, 1.0)
    est = jnp.where(has, (j + frac) / m, jnp.inf)
    return jnp.any(has), est, j.astype(c.dtype) / m, b


def _first_crossing(c, phi_s, free):
    """Earliest tau in (0, 1] where a free layer's interpolant leaves [-phi_s, phi_s].

    Every candidate is refined on its own bracket (bisection, then Newton) before the
    earliest is chosen: a layer sitting on its trap point after re-indexing can bounce back
    out late in its first sample interval, so coarse estimates cannot order the events.
    The event time's gradient comes from the implicit function theorem.
    Returns (tau, layer, boundary) with tau = inf when no layer leaves."""
    _, est, lo, b = _crossing_candidates(c, phi_s, free)
    has = jnp.isfinite(est)
    hi = lo + 1.0 / _N_SAMPLES
    cs = lax.stop_gradient(c)
    for _ in range(_N_BISECT):  # keep |p(lo)| <= phi_s < |p(hi)|
        mid = 0.5 * (lo + hi)
        o = jnp.abs(_horner(cs, mid)) > phi_s
        hi = jnp.where(o, mid, hi)
        lo = jnp.where(o, lo, mid)
    tau = hi
    bs = lax.stop_gradient(b)
    for _ in range(_N_NEWTON):
        d = _horner_d(cs, tau)
        step = (_horner(cs, tau) - bs) / jnp.where(d != 0, d, 1.0)
        tau = jnp.clip(tau - step, lo, hi)
    tau = jnp.where(has, lax.stop_gradient(tau), jnp.inf)
    e = _argmin_mask(tau)
    tau_n = jnp.min(tau)
    b_n = _pick(b, e)
    # Gradient of the event time by the implicit function theorem, d tau = -d p / p': a
    # Newton correction whose value is removed, so the located time itself is unchanged.
    found = jnp.isfinite(tau_n)
    t_safe = jnp.where(found, tau_n, 0.0)  # no inf inside the (discarded) branch: NaN-free grads
    d = _horner_d(cs @ e, t_safe)
    corr = -(_horner(c @ e, t_safe) - b_n) / jnp.where(d != 0, d, 1.0)
    corr = jnp.where(found, corr, 0.0)
    return tau_n + (corr - lax.stop_gradient(corr)), e, b_n


def _slip_time(r0, r1, lower, upper, eligible):
    """Earliest tau where a held layer's force leaves [lower, upper] (linear in tau); 0 for
    an eligible layer whose force is already outside them at the start (by more than
    ``SLIP_MARGIN``: a layer caught in the previous grid step, kept by the ``fresh`` rule)."""
    def first(v0, v1):
        crosses = (v0 < 0) & (v1 > 0)
        t = jnp.where(crosses, v0 / jnp.where(crosses, v0 - v1, -1.0), 0.0)
        return jnp.where(eligible & ((v1 > 0) | (v0 > SLIP_MARGIN)), t, jnp.inf)
    t_up = first(r0 - upper, r1 - upper)
    t_lo = first(lower - r0, lower - r1)
    t = jnp.minimum(t_up, t_lo)
    e = _argmin_mask(t)
    return jnp.min(t), e, _pick(jnp.where(t_up <= t_lo, 1.0, 0.0), e) > 0.5


# ---------------------------------------------------------------- held-set updates

def _safe(x):
    # Branches not taken under where/select still run: keep their divisions finite so that
    # neither values nor gradients pick up NaN.
    return jnp.where(x > 0, x, 1.0)


def _argmin_mask(x):
    """One-hot (float) mask of the first minimum of x. Layers are selected by masks rather
    than by indexing: a batched index becomes a gather/scatter under vmap, slow on CPU."""
    return (jnp.arange(x.shape[-1]) == jnp.argmin(x)).astype(jnp.result_type(float))


def _pick(x, e):
    """x_n for the layer of the one-hot mask e (inf/NaN elsewhere in x are ignored)."""
    return jnp.sum(jnp.where(e > 0, x, 0.0))


def _while_if_needed(cond, body, init, max_steps: int, loop_kind: str):
    """``while_loop(cond, body, init)``, entered only when ``cond(init)`` holds.

    Most events leave nothing to settle and no neighbour to catch, and on XLA:CPU a while loop
    costs far more than this one test (measured: unguarded, the settle loop made a flowing
    N = 50 run ~1.4x slower at 24 deg)."""
    loop = lambda c: eqxi.while_loop(cond, body, c, max_steps=max_steps, kind=loop_kind)
    return lax.cond(cond(init), loop, lambda c: c, init)


def _catch_P(P, e):
    """Add layer n (mask e) to the held set: P <- P - P e_n e_n^T P / P_nn, row/column n
    zeroed."""
    col = P @ e
    P = P - jnp.outer(col, col) / _safe(e @ col)
    keep = 1.0 - e
    return P * (keep[:, None] * keep[None, :])


def _release_P(P, K, e):
    """Remove layer n (mask e) from the held set (block inverse with the Schur complement)."""
    kn = K @ e
    Pb = P @ kn
    s = e @ kn - kn @ Pb
    u = Pb - e
    return P + jnp.outer(u, u) / _safe(s)


def _release(sys: System, st: PileState, e, to_plus):
    """Release held layer n (mask e) onto the +phi_s side (forward, k += 1) or the -phi_s
    side."""
    m = e > 0
    return eqx.tree_at(
        lambda s: (s.P, s.held, s.fresh, s.theta, s.k, s.n_slips), st,
        (_release_P(st.P, sys.K, e), st.held & ~m, st.fresh & ~m,
         jnp.where(m, jnp.where(to_plus, sys.phi_s, -sys.phi_s), st.theta),
         st.k + e * jnp.where(to_plus, 1.0, 0.0), st.n_slips + 1))


def _violation(sys: System, react, held):
    v = jnp.maximum(react - sys.upper, sys.lower - react)
    return jnp.where(held, v, -jnp.inf)


def _hold_at_kink(sys: System, s: PileState, e) -> PileState:
    """Hold the free layer of mask e, resting on its trap point with zero velocity: canonical
    position -phi_s (one hop less if it rests on +phi_s), held, fresh, P updated."""
    m = e > 0
    up = _pick(s.theta, e) > 0
    return eqx.tree_at(lambda x: (x.theta, x.k, x.held, x.fresh, x.P), s,
                       (jnp.where(m, -sys.phi_s, s.theta), s.k - e * jnp.where(up, 1.0, 0.0),
                        s.held | m, s.fresh | m, _catch_P(s.P, e)))


def _catch_cluster(sys: System, st: PileState, v_catch, loop_kind: str) -> PileState:
    """After a catch, also catch every other free layer resting on its trap point with
    |theta'| <= v_catch (one after the other, each an inelastic projection whose energy counts
    as dissipated). The complementarity problem then releases, with zero velocity, those the
    chain pushes out. Caught one at a time, neighbours on their kinks would kick each other
    back across them at a single instant without end."""
    def cluster(s):
        on_kink = jnp.abs(jnp.abs(s.theta) - sys.phi_s) <= 1e-12
        return ~s.held & on_kink & (jnp.abs(s.omega) <= v_catch)

    def body(carry):
        s, i = carry
        e = _argmin_mask(jnp.where(cluster(s), 0.0, 1.0))
        w = _pick(s.omega, e)
        col = s.P @ e
        pnn = _safe(e @ col)
        # inelastic projection onto theta'_n = 0 in the kinetic-energy metric, then hold
        s = eqx.tree_at(lambda x: (x.omega, x.dissipated, x.n_catches), s,
                        (jnp.where(e > 0, 0.0, s.omega - col * (w / pnn)),
                         s.dissipated + 0.5 * w * w / pnn, s.n_catches + 1))
        return _hold_at_kink(sys, s, e), i + 1

    return _while_if_needed(lambda c: jnp.any(cluster(c[0])) & (c[1] < sys.N), body,
                            (st, jnp.array(0)), sys.N, loop_kind)[0]


def _wrong_way(sys: System, s: PileState):
    """How hard a free layer resting on its trap point with zero velocity is pushed back
    across the kink (theta''_n pointing out of its cell); -inf where that is not the case.
    Such a layer, released together with its neighbours, must be held again."""
    at_kink = ~s.held & (s.omega == 0.0) & (jnp.abs(s.theta) == sys.phi_s)
    out = jnp.where(s.theta > 0, s.acc, -s.acc)
    return jnp.where(at_kink & (out > 0), out, -jnp.inf)


def _settle(sys: System, st: PileState, loop_kind: str) -> PileState:
    """Recompute theta'' and the held forces and settle the held set's complementarity
    problem: release held layers whose force is outside the trap bounds, and hold again layers
    just released (resting on their kink, zero velocity) that the chain now pushes back across
    it, the worst first, until neither happens (at most 2N pivots). Layers caught or held again
    during the current grid step (``fresh``) are not released before the next one: a force
    sitting on its bound would otherwise be caught and released without end at one instant."""
    def evaluate(s):
        acc = _acc(sys, s.P, s.theta, s.omega)
        return eqx.tree_at(lambda x: (x.acc, x.react), s, (acc, _reaction(sys, acc, s.held)))

    def cond(carry):
        s, i = carry
        bad = (jnp.max(_violation(sys, s.react, s.held & ~s.fresh)) > SLIP_MARGIN) | \
            (jnp.max(_wrong_way(sys, s)) > SLIP_MARGIN)
        return bad & (i < 2 * sys.N)

    def body(carry):
        s, i = carry
        v = _violation(sys, s.react, s.held & ~s.fresh)
        ww = _wrong_way(sys, s)
        release = jnp.max(v) > SLIP_MARGIN
        e_rel = _argmin_mask(-v)
        released = _release(sys, s, e_rel, _pick(s.react, e_rel) > sys.upper)
        # held again, and fresh: not released by slip detection before the next grid step
        # (else a force sitting on its bound would be released and re-held at one instant)
        held = _hold_at_kink(sys, s, _argmin_mask(-ww))
        s = jax.tree_util.tree_map(lambda x, y: jnp.where(release, x, y), released, held)
        return evaluate(s), i + 1

    return _while_if_needed(cond, body, (evaluate(st), jnp.array(0)), 2 * sys.N, loop_kind)[0]


# ---------------------------------------------------------------- one iteration

def _iterate(sys: System, st: PileState, dt, v_catch, loop_kind: str,
             theta_catch, target, cap) -> PileState:
    t_target = (st.step + 1).astype(st.t.dtype) * dt
    h = t_target - st.t
    P = st.P
    rate = lambda om: model.dissipation_rate(om, sys.rho)
    # d/dt of the dissipation rate, for the quintic interpolant of the dissipated energy
    rate_d = lambda om, a: 3.0 * sys.rho * jnp.sum(sys.W * jnp.abs(om) * om * a)

    def f(y):
        th, om, _ = y
        return om, _acc(sys, P, th, om), rate(om)

    y0 = (st.theta, st.omega, st.dissipated)
    th1, om1, D1 = rk4_step(f, y0, (st.omega, st.acc, rate(st.omega)), h)
    a1 = _acc(sys, P, th1, om1)
    r1 = _reaction(sys, a1, st.held)
    c = _quintic(st.theta, st.omega, st.acc, th1, om1, a1, h)
    eligible = st.held & ~st.fresh
    maybe_cross, _, _, _ = _crossing_candidates(c, sys.phi_s, ~st.held)
    # a held layer slips when its force leaves the bounds during the step, or at once when it
    # is already outside them: a layer caught in the previous grid step and kept by the
    # ``fresh`` rule (before, it stayed held until some later event's settle, an O(1) delay
    # that made trajectories converge at first order only: docs/benchmarks/workprec.md)
    maybe_slip = jnp.any(eligible & ((r1 > sys.upper) | (r1 < sys.lower)
                                     | (_violation(sys, st.react, eligible) > SLIP_MARGIN)))

    def no_event(_):
        return eqx.tree_at(
            lambda s: (s.t, s.step, s.theta, s.omega, s.dissipated, s.acc, s.react, s.fresh,
                       s.n_iter),
            st, (t_target, st.step + 1, th1, om1, D1, a1, r1, jnp.zeros_like(st.fresh),
                 st.n_iter + 1))

    def event(tau, tau_c, n_c, b_c, tau_s, n_s, s_plus):
        tt = jnp.clip(tau, 0.0, 1.0)
        th_e = jnp.where(st.held, st.theta, _horner(c, tt))
        om_e = jnp.where(st.held, 0.0, _horner_d(c, tt) / h)
        cD = _quintic(st.dissipated, rate(st.omega), rate_d(st.omega, st.acc), D1, rate(om1),
                      rate_d(om1, a1), h)
        s = eqx.tree_at(lambda x: (x.t, x.theta, x.omega, x.dissipated, x.n_iter), st,
                        (st.t + tt * h, th_e, om_e, _horner(cD, tt), st.n_iter + 1))
        # --- a free layer reaches its trap point b = +-phi_s (crossing), or a held layer's
        # force leaves the bounds (slip). All variants are built with masks and one rank-one
        # update of P, then settled once: no nested branches, which under vmap would all run.
        crossing = tau_c <= tau_s
        e = jnp.where(crossing, n_c, n_s)  # one-hot mask of the layer concerned
        m = e > 0
        b = b_c
        w = _pick(om_e, e)
        # Re-index, then look where the layer goes: if the force beyond the kink turns it back
        # within an excursion w^2 / (2 |theta''|) <= theta_catch (or it is slower than
        # v_catch), it oscillates about its trap with vanishing amplitude: catch it instead.
        col = s.P @ e  # row/column n of the symmetric P
        pnn = _safe(e @ col)
        th_hop = jnp.where(m, -b, th_e)
        a = col @ (sys.W * sys.force(th_hop, om_e))  # theta''_n after re-indexing
        small = (a * w < 0) & (w * w <= 2.0 * theta_catch * jnp.abs(a))
        caught = crossing & sys.trap & ((jnp.abs(w) <= v_catch) | small)
        hop = crossing & ~caught
        slip = ~crossing
        to_plus = s_plus

        kn = sys.K @ e
        Pb = s.P @ kn
        schur = _safe(e @ kn - kn @ Pb)
        # catch: P - P e e^T P / P_nn with row/column n zeroed; release: P + u u^T / schur
        u = jnp.where(slip, Pb - e, col)
        coef = jnp.where(slip, 1.0 / schur, jnp.where(caught, -1.0 / pnn, 0.0))
        keep = jnp.where(caught, 1.0 - e, 1.0)
        P = (s.P + coef * jnp.outer(u, u)) * (keep[:, None] * keep[None, :])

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
            (theta, omega, s.k + e * dk, held, fresh, P,
             s.dissipated + jnp.where(caught, 0.5 * w * w / pnn, 0.0),
             s.n_hops + hop.astype(s.n_hops.dtype), s.n_catches + caught.astype(s.n_hops.dtype),
             s.n_slips + slip.astype(s.n_hops.dtype)))
        new = lax.cond(caught, lambda x: _catch_cluster(sys, x, v_catch, loop_kind),
                       lambda x: x, new)
        new = _settle(sys, new, loop_kind)
        # Only an event can stall time. A stalled run ends here: step jumps to the target so
        # the loop stops (t stays where it stalled) and ``stalled`` flags it. Checked in this
        # branch rather than in the loop's condition: there, on XLA:CPU, it made every
        # sub-step ~1.4x dearer (measured).
        over = new.n_iter >= cap
        return eqx.tree_at(lambda x: (x.step, x.stalled), new,
                           (jnp.where(over, target, new.step),
                            new.stalled + over.astype(new.stalled.dtype)))

    def first_event(_):
        # a sample outside the cell, or a force outside the bounds at the end, implies an
        # event in (0, 1]: no second check needed
        tau_c, n_c, b_c = _first_crossing(c, sys.phi_s, ~st.held)
        tau_s, n_s, s_plus = _slip_time(st.react, r1, sys.lower, sys.upper, eligible)
        return event(jnp.minimum(tau_c, tau_s), tau_c, n_c, b_c, tau_s, n_s, s_plus)

    return lax.cond(maybe_cross | maybe_slip, first_event, no_event, None)


# ---------------------------------------------------------------- public

def settle(sys: System, st: PileState, loop_kind: str = "lax") -> PileState:
    """Recompute theta'' and the held forces and settle the held set under ``sys`` (e.g. after
    the angle, hence the trap bounds, changed; P does not depend on the angle)."""
    return _settle(sys, st, loop_kind)


def refresh(sys: System, st: PileState, loop_kind: str = "lax") -> PileState:
    """Recompute P from scratch (bounds the drift of the rank-one updates) and settle."""
    st = eqx.tree_at(lambda s: s.P, st, constrained_inverse(sys.K, st.held))
    return _settle(sys, st, loop_kind)


def init_state(sys: System, theta, omega, held, loop_kind: str = "lax") -> PileState:
    """State at t = 0 from wrapped angles, velocities and the held mask (held layers must sit
    at -phi_s with zero velocity); k = 0; settles the held set."""
    dtype = theta.dtype
    N = sys.N
    zero = jnp.zeros((), dtype)
    izero = jnp.zeros((), jnp.int32)
    st = PileState(t=zero, step=izero, theta=theta, omega=jnp.where(held, 0.0, omega),
                   k=jnp.zeros(N, dtype), held=held, dissipated=zero,
                   P=jnp.zeros((N, N), dtype), acc=jnp.zeros(N, dtype), react=jnp.zeros(N, dtype),
                   fresh=jnp.zeros(N, bool), n_hops=izero, n_catches=izero, n_slips=izero,
                   n_iter=izero, stalled=izero)
    return refresh(sys, st, loop_kind)


def advance(sys: System, st: PileState, n_steps: int, dt, v_catch=1e-3, loop_kind: str = "lax",
            *, theta_catch=THETA_CATCH):
    """Advance by ``n_steps`` grid steps of ``dt`` (events handled inside).

    A layer reaching its trap point re-indexes, unless it is oscillating about the trap with
    vanishing amplitude: |theta'| <= ``v_catch`` (rad per time unit), or the force beyond the
    kink turns it back within an excursion theta'^2 / (2 |theta''|) <= ``theta_catch`` (rad);
    then it is caught (comes to rest; the energy removed counts as dissipated). A run needing more than ``MAX_ITER_PER_STEP`` sub-steps per grid
    step on average is stopped and flagged (``stalled`` counts it); time is never skipped
    silently."""
    if isinstance(n_steps, int) and n_steps == 0:
        return st
    target = st.step + n_steps
    cap = st.n_iter + n_steps * MAX_ITER_PER_STEP

    def cond(s):
        return s.step < target

    def body(s):
        return _iterate(sys, s, dt, v_catch, loop_kind, theta_catch, target, cap)

    # past the cap only steps without an event can follow: at most n_steps more iterations
    max_steps = n_steps * (MAX_ITER_PER_STEP + 1) if isinstance(n_steps, int) else None
    st = eqxi.while_loop(cond, body, st, max_steps=max_steps, kind=loop_kind)
    return eqx.tree_at(lambda s: s.stalled, st, st.stalled + (st.step < target).astype(jnp.int32))
