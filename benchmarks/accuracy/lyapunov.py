"""Largest Lyapunov exponent of the stick-slip integrator (and of the naive baseline).

    python -m benchmarks lyapunov [--quick] [--N 50] [--replicas 4] [--t-transient 500]

Method: tangent (forward-mode, ``jax.jvp``) growth with renormalisation (Benettin). For each
replica (random start ``fold_in(seed, r)``, transient of ``t_transient`` time units with
stickslip through the driver path) a random unit tangent on the free layers' (theta, theta') is
carried through ``segments`` pieces of ``tau`` time units; each piece is what the driver runs
(``stickslip.refresh`` then ``stickslip.advance`` of ``tau / dt`` grid steps), differentiated by
``jax.jvp`` with respect to the angles and velocities at its start. The event times inside are
differentiated by the implicit function theorem (``granjax.stickslip``), so the tangent gets the
saltation at every re-indexing; a catch projects it (held layers have theta''_H = 0 and zero
tangent). After each piece the tangent's Euclidean norm in (unwrapped angle s = theta - 2 phi_s k,
theta') is recorded and the tangent rescaled to 1:

    lambda = (1 / (segments - skip) tau) sum_{j >= skip} log |v_j|        (per time unit)

The first ``skip`` pieces (the tangent aligning with the leading direction) are dropped. Value
+- spread: mean over replicas +- standard error of the replica estimates (each replica also
gives block means). A check of the tangent itself: over one piece it is compared with the
central finite difference of two trajectories (eps = 1e-7).

Units: time in (d/g)^1/2, lambda per time unit. Angles in degrees at the edge.
"""

from __future__ import annotations

import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from granjax import SimulationError, internal
from granjax.params import Params, RunSpec
from granjax.system import make_system

from ..common import block, environment, fmt, log, to_naive, write_outputs

FULL = dict(N=50, phi=24.0, dt=0.01, replicas=4, t_transient=500.0, segments=400, tau=1.0,
            skip=20, seed=0, blocks=4, naive=True, dt_check=0.005, one_grain=True)
QUICK = dict(N=1, phi=24.0, dt=0.01, replicas=1, t_transient=2.0, segments=4, tau=0.5,
             skip=1, seed=0, blocks=2, naive=False, dt_check=None, one_grain=False)
FD_EPS = 1e-7


def unwrapped(sys, st):
    """Unwrapped angle s = theta - 2 phi_s k (continuous across re-indexing), radians."""
    return st.theta - 2.0 * sys.phi_s * st.k


def _piece_fn(sys, st, th, om, n_steps, dt, method: str):
    """(s, theta') after ``n_steps`` grid steps of ``dt`` from ``st`` with (theta, theta')
    replaced by (th, om), and the new state: one driver chunk (refresh, then advance)."""
    s = eqx.tree_at(lambda x: (x.theta, x.omega), st, (th, om))
    run = RunSpec()
    if method == "stickslip":
        s = internal.stickslip_refresh(sys, s)  # acc, react, P from the (perturbed) start
        s = internal.stickslip_advance(sys, s, n_steps, dt, run.v_catch, "lax", theta_catch=run.theta_catch)
    else:
        s = internal.naive_advance(sys, s, n_steps, dt)  # unrolled RK4 stages: jvp-able
    return (unwrapped(sys, s), s.omega), s


@eqx.filter_jit
def jvp_piece(sys, st, v, n_steps, dt, method: str = "stickslip"):
    """One piece and its tangent: ((s, theta'), (ds, dtheta'), new state) for the tangent
    ``v`` = (dtheta, dtheta') (2, N) at the start. ``n_steps`` and ``dt`` are traced: one
    compilation per (N, method)."""
    return jax.jvp(lambda a, b: _piece_fn(sys, st, a, b, n_steps, dt, method),
                   (st.theta, st.omega), (v[0], v[1]), has_aux=True)


def driver_advance(params: Params, c, n_steps, dt, method: str = "stickslip"):
    """Advance one carry by ``n_steps`` grid steps of ``dt`` with simulate's own compiled
    program (``drivers.advance_batch`` on a batch of one: chunks, refresh, checks; dt and
    n_steps traced), so the benchmarks share its compilation with ``simulate``/``sweep``."""
    static, dyn = internal.split_run(RunSpec(dt=dt, method=method))
    cb = jax.tree_util.tree_map(lambda x: x[None], c)
    out = internal.advance_batch(internal.batch_params(params, 1, 1), cb, jnp.asarray(n_steps),
                                 static, dyn)
    return jax.tree_util.tree_map(lambda x: x[0], out)


def carry_of(sys, st):
    """A driver carry (energy check reset) around a state."""
    e = sys.energy(st.theta, st.omega, st.k)
    return internal.Carry(st=st, e_prev=e, max_rise=jnp.asarray(-jnp.inf, e.dtype),
                          bad=jnp.array(False))


def tangent_run(sys, st, v, n_steps: int, dt: float, segments: int, method: str = "stickslip"):
    """Carry the unit tangent ``v`` through ``segments`` pieces, renormalising after each.
    Returns (log growth per piece, final state)."""
    logs = np.empty(segments)
    n, h = jnp.asarray(n_steps), jnp.asarray(dt)
    for j in range(segments):
        _, (dth, dom), st = jvp_piece(sys, st, v, n, h, method)
        free = ~st.held
        dv = jnp.stack([jnp.where(free, dth, 0.0), jnp.where(free, dom, 0.0)])
        nrm = float(jnp.linalg.norm(dv))
        if not (np.isfinite(nrm) and nrm > 0):
            raise SimulationError(f"{method}: tangent norm {nrm} after piece {j}")
        logs[j] = math.log(nrm)
        v = dv / nrm
    return logs, st


def tangent_fd_check(sys, st, v, n_steps: int, dt: float, method: str = "stickslip") -> dict:
    """Tangent over one piece against the central finite difference (eps = FD_EPS) of two
    trajectories (the primal outputs of the same compiled piece)."""
    n, h = jnp.asarray(n_steps), jnp.asarray(dt)
    _, t, _ = jvp_piece(sys, st, v, n, h, method)
    z = jnp.zeros_like(v)
    shift = lambda e: eqx.tree_at(lambda x: (x.theta, x.omega), st,
                                  (st.theta + e * v[0], st.omega + e * v[1]))
    yp = jvp_piece(sys, shift(FD_EPS), z, n, h, method)[0]
    ym = jvp_piece(sys, shift(-FD_EPS), z, n, h, method)[0]
    fd = np.concatenate([(np.asarray(a) - np.asarray(b)) / (2 * FD_EPS) for a, b in zip(yp, ym)])
    tj = np.concatenate([np.asarray(x) for x in t])
    return dict(tangent_norm=float(np.linalg.norm(tj)), fd_norm=float(np.linalg.norm(fd)),
                rel_diff=float(np.linalg.norm(tj - fd) / max(np.linalg.norm(fd), 1e-300)))


def prepared_states(params: Params, run: RunSpec, replicas: int, t_transient: float):
    """Replica r: random start ``fold_in(seed, r)`` and a transient with the driver path
    (stickslip, ``run.dt``). Returns (system, list of states with the clock reset to 0,
    transient wall time)."""
    sys = make_system(params)
    base = jax.random.PRNGKey(run.seed)
    n_tr = run.n_steps(t_transient)
    out, t0 = [], time.perf_counter()
    for r in range(replicas):
        c = internal.start(sys, jax.random.fold_in(base, r), run, "lax")
        c = driver_advance(params, c, n_tr, run.dt, "stickslip")
        if bool(c.bad) or int(c.st.stalled):
            raise SimulationError(f"transient of replica {r} blew up or stalled")
        out.append(_restart_clock(c.st))
    return sys, out, time.perf_counter() - t0


def _restart_clock(st):
    """t = 0, step = 0: the integrators compute the grid time as step * dt, so a state is
    advanced with another dt only after its clock is reset."""
    return eqx.tree_at(lambda s: (s.t, s.step), st, (jnp.zeros_like(st.t), jnp.zeros_like(st.step)))


def estimate(logs, tau: float, skip: int, blocks: int) -> dict:
    """lambda of one replica from its log growths, with block means (per time unit)."""
    x = np.asarray(logs, float)[skip:]
    lam = float(x.mean() / tau) if x.size else float("nan")
    nb = max(1, min(blocks, x.size))
    bl = [float(b.mean() / tau) for b in np.array_split(x, nb)] if x.size else []
    running = np.cumsum(np.asarray(logs, float)) / (tau * np.arange(1, len(logs) + 1))
    return dict(lam=lam, blocks=bl, running=running.tolist())


def measure(cfg: dict, method: str = "stickslip", dt: float | None = None, states=None) -> dict:
    """Largest exponent of ``method`` at cfg's pile; ``states`` (from ``prepared_states``) reused."""
    params = Params.from_degrees(N=cfg["N"], phi=cfg["phi"])
    dt = dt or cfg["dt"]
    run = RunSpec(dt=dt, seed=cfg["seed"], **({} if cfg.get("v_catch") is None else dict(v_catch=cfg["v_catch"])))
    run.check_stable(params)
    if states is None:
        states = prepared_states(params, RunSpec(dt=cfg["dt"], seed=cfg["seed"]), cfg["replicas"],
                                 cfg["t_transient"])
    sys, sts, tr_wall = states
    n = run.n_steps(cfg["tau"])
    if abs(n * dt - cfg["tau"]) > 1e-9:
        raise ValueError(f"tau = {cfg['tau']:g} is not a whole number of steps of dt = {dt:g}")
    reps, t_wall = [], 0.0
    z = jnp.zeros((2, sys.N), sts[0].theta.dtype)
    block(jvp_piece(sys, to_naive(sts[0]) if method == "naive" else sts[0], z, jnp.asarray(n),
                    jnp.asarray(dt), method))  # compile and warm up outside the timing
    for r, st in enumerate(sts):
        if method == "naive":
            st = to_naive(st)
        key = jax.random.fold_in(jax.random.PRNGKey(cfg["seed"] + 1000), r)
        v = jax.random.normal(key, (2, sys.N), st.theta.dtype)
        v = jnp.where(st.held[None], 0.0, v)
        v = v / jnp.linalg.norm(v)
        t0 = time.perf_counter()
        logs, st1 = tangent_run(sys, st, v, n, dt, cfg["segments"], method)
        t_wall += time.perf_counter() - t0
        e = estimate(logs, cfg["tau"], cfg["skip"], cfg["blocks"])
        e.update(replica=r, held_at_start=int(np.sum(np.asarray(st.held))),
                 held_at_end=int(np.sum(np.asarray(st1.held))), stalled=int(st1.stalled))
        reps.append(e)
        log(f"  lyapunov {method} dt = {dt:g} replica {r}: lambda = {e['lam']:.4f} "
            f"(blocks {[round(b, 3) for b in e['blocks']]})")
    lams = np.array([e["lam"] for e in reps])
    R = len(lams)
    s0 = to_naive(sts[0]) if method == "naive" else sts[0]
    v0 = jax.random.normal(jax.random.PRNGKey(7), (2, sys.N), s0.theta.dtype)
    chk = tangent_fd_check(sys, s0, jnp.where(s0.held[None], 0.0, v0), n, dt, method)
    return dict(method=method, dt=dt, replicas=reps, lam=float(lams.mean()),
                lam_err=float(lams.std(ddof=1) / math.sqrt(R)) if R > 1 else float("nan"),
                lam_min=float(lams.min()), lam_max=float(lams.max()),
                T_per_replica=(cfg["segments"] - cfg["skip"]) * cfg["tau"], wall_s=t_wall,
                transient_wall_s=tr_wall, fd_check=chk)


def run(quick: bool, out: str, overrides: dict | None = None) -> dict:
    cfg = dict(QUICK if quick else FULL)
    cfg.update({k: v for k, v in (overrides or {}).items() if v is not None})
    env = environment()
    log(f"lyapunov: {cfg}")
    params = Params.from_degrees(N=cfg["N"], phi=cfg["phi"])
    states = prepared_states(params, RunSpec(dt=cfg["dt"], seed=cfg["seed"]), cfg["replicas"],
                             cfg["t_transient"])
    rows = [measure(cfg, "stickslip", cfg["dt"], states)]
    if cfg.get("dt_check"):
        rows.append(measure(cfg, "stickslip", cfg["dt_check"], states))
    if cfg.get("naive"):
        rows.append(measure(cfg, "naive", cfg["dt"], states))
    if cfg.get("one_grain"):  # validation: a limit cycle (N = 1) has largest exponent 0
        c1 = dict(cfg, N=1, replicas=2, t_transient=50.0)
        rows.append(dict(measure(c1, "stickslip", cfg["dt"]), validation="N = 1 limit cycle: exact value 0"))
    name = "lyapunov_quick" if quick else "lyapunov"
    paths = write_outputs(out, name, env, dict(config=cfg, results=rows), _markdown(cfg, rows, quick))
    log(f"lyapunov: wrote {paths[0]} and {paths[1]}")
    return dict(config=cfg, results=rows)


def _markdown(cfg, rows, quick) -> str:
    L = [f"# Largest Lyapunov exponent{' (quick smoke run: not a measurement)' if quick else ''}", "",
         "@@ENV@@", "",
         f"Setup: N = {cfg['N']}, phi = {cfg['phi']:g} deg, reference case (rho = 1, phi_s = 40 deg, "
         f"J = 0.5), RunSpec defaults (v_catch, theta_catch). {cfg['replicas']} replicas (random starts, "
         f"seed {cfg['seed']}), transient {cfg['t_transient']:g} t.u. with stickslip at dt = {cfg['dt']:g}; "
         f"then a tangent (jax.jvp) carried through {cfg['segments']} pieces of {cfg['tau']:g} t.u., "
         f"renormalised after each; the first {cfg['skip']} pieces dropped. lambda per time unit: "
         "mean over replicas +- standard error of the replica values. The naive rows start from the "
         "same states (held set cleared). Validation row: one grain (N = 1), whose flow is a "
         "limit cycle, so that its largest exponent is exactly 0.", "",
         "| method | dt | lambda (1/t.u.) | replica values | block means (per replica) | "
         "tangent vs finite difference (rel.) | T per replica (t.u.) | wall (s) |",
         "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        L.append(f"| {r['method']}{' (N = 1, ' + r['validation'] + ')' if 'validation' in r else ''} | {r['dt']:g} | **{r['lam']:.3f} +- {fmt(r['lam_err'], '.2g')}** | "
                 + ", ".join(f"{e['lam']:.3f}" for e in r["replicas"]) + " | "
                 + "; ".join("[" + ", ".join(f"{b:.2f}" for b in e["blocks"]) + "]" for e in r["replicas"])
                 + f" | {r['fd_check']['rel_diff']:.1e} | {r['T_per_replica']:g} | {r['wall_s']:.1f} |")
    if any(r["method"] == "naive" for r in rows):
        L += ["", "The naive rows' finite-difference check fails by construction: the naive map is "
              "discontinuous at the kink (a layer chattering across its trap point takes the force of "
              "one cell or the other depending on which side a step ends), so two trajectories 1e-7 "
              "apart differ by O(dt^2) jumps and their difference is no derivative. Its tangent exponent "
              "is that of the smooth pieces (the tangent is `jax.jvp` of `naive.advance` itself)."]
    L += ["", "Raw numbers (running estimates per replica): "
          f"`{'lyapunov_quick' if quick else 'lyapunov'}.json`.", ""]
    return "\n".join(L)
