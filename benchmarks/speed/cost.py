"""Cost of the accurate ``stickslip`` integrator against the ``naive`` baseline.

Both are timed through the library's own driver path, ``drivers.advance`` (chunks of
``RunSpec.chunk`` steps with the energy and blow-up checks, and for stickslip the constrained
inverse recomputed after each chunk): the code ``simulate`` and
``sweep`` run, overheads included.

Protocol (per angle, one process, compilation excluded):

1. A random start (``drivers.start``, replica 0 of ``seed``) and a transient of
   ``t_transient`` time units with ``stickslip``; its wall time and counters are recorded.
2. The SAME prepared state is advanced by ``t_time`` time units by each method (for naive the
   held set is cleared, as ``initial_state`` does for that method; the angles and velocities
   are identical). Each function is AOT-compiled (compile time recorded), run once (warm-up),
   then timed ``reps`` times, the methods alternating; the minimum is the measurement (the
   median is recorded too).
3. Reported: seconds of wall time per unit simulated time of each, the ratio stickslip/naive
   (the project's target: <= 2 at N = 50 in a flowing run), the sub-steps (``n_iter``) per grid
   step of stickslip, crossings, catches and slips per unit time, and the decomposition
   ratio = (sub-steps per step) x (cost of one sub-step / cost of one naive step).
4. The same for a batch of ``batch`` replicas (independent seeds, ``fold_in(seed, r)``) laid
   out as ``RunSpec.batching="auto"`` does (stickslip: ``lax.map``, one replica after the
   other; naive: ``jax.vmap``), and stickslip under ``jax.vmap`` for comparison (there the
   while loop runs until the slowest replica is done and every event branch is evaluated for
   every replica at every sub-step).
5. The anatomy of one stickslip sub-step without an event (``anatomy``): the same
   arithmetic in a plain loop, piece by piece (trial RK4 step and end-point evaluation with
   P; the held layers' forces; the crossing and slip tests), against one naive step, on the
   first angle's prepared state. No branch depends on the values, so the values do not matter
   (the loop damps them slightly to keep them bounded).
"""

from __future__ import annotations

import statistics
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from granjax import internal, model
from granjax.params import Params, RunSpec, dt_stability_limit
from granjax.system import make_system

from ..common import compile_and_warm, environment, fmt, log, time_compiled, to_naive, write_outputs

FULL = dict(N=50, phis=[20.0, 24.0, 30.0, 45.0], dt=0.01, t_transient=200.0, t_time=100.0,
            reps=3, batch=16, seed=0)
QUICK = dict(N=10, phis=[24.0], dt=0.01, t_transient=2.0, t_time=1.0, reps=2, batch=2, seed=0)
TARGET_RATIO = 2.0


def _to_naive(c):
    """The same carry for the naive method: nothing held (naive ignores P)."""
    return eqx.tree_at(lambda x: x.st, c, to_naive(c.st))


def _catch_kw(run: RunSpec) -> dict:
    """Catch criteria beyond v_catch that this version of the library has (theta_catch)."""
    return {k: getattr(run, k) for k in ("theta_catch",) if hasattr(run, k)}


def _make_fns(params: Params, run: RunSpec, n_tr: int, n_time: int, batched: bool):
    """The library's own driver path (``drivers.advance``: chunks of ``run.chunk`` steps,
    energy and blow-up checks, P recomputed after each chunk), laid out
    over a batch as ``RunSpec.batching`` says: what ``simulate`` and ``sweep`` execute."""
    run_nv = RunSpec(dt=run.dt, method="naive", chunk=run.chunk)
    run_vm = RunSpec(dt=run.dt, v_catch=run.v_catch, theta_catch=run.theta_catch,
                     chunk=run.chunk, batching="vmap")

    def make(r: RunSpec, n: int, layout: str):
        one = lambda p, c: internal.advance(make_system(p, trap=True), c, n, r, "lax")
        if batched:
            return jax.jit(lambda c: internal.over_batch(one, params, c, layout))
        return jax.jit(lambda c: one(params, c))

    fns = dict(transient=make(run, n_tr, run.batch_layout),
               stickslip=make(run, n_time, run.batch_layout),
               naive=make(run_nv, n_time, run_nv.batch_layout))
    if batched and run.batch_layout != "vmap":
        fns["stickslip_vmap"] = make(run_vm, n_time, "vmap")
    return fns


def _delta(a, b, name):
    return np.asarray(getattr(b, name)) - np.asarray(getattr(a, name))


def _surface_velocity(sys, st0, st1, T):
    dx = np.asarray(sys.displacement(st1.theta, st1.k)) - np.asarray(sys.displacement(st0.theta, st0.k))
    return np.cumsum(dx, axis=-1)[..., -1] / T


def _check(c, what):
    st = c.st
    bad = ~np.all(np.isfinite(np.asarray(st.theta))) or ~np.all(np.isfinite(np.asarray(st.omega)))
    if bad or np.any(np.asarray(c.bad)) or np.any(np.asarray(st.stalled) > 0):
        raise RuntimeError(f"{what}: the state is non-finite or the run stalled")


def measure(phi_deg: float, cfg: dict, batched: bool) -> dict:
    N, dt, reps = cfg["N"], cfg["dt"], cfg["reps"]
    params = Params.from_degrees(N=N, phi=phi_deg)
    run = RunSpec(dt=dt, seed=cfg["seed"])
    if cfg.get("v_catch") is not None:
        run = RunSpec(dt=dt, seed=cfg["seed"], v_catch=cfg["v_catch"])
    cfg["v_catch_used"] = run.v_catch
    cfg["catch_kw_used"] = _catch_kw(run)
    run.check_stable(params)
    sys = make_system(params, trap=True)
    n_tr = max(1, run.n_steps(cfg["t_transient"]) // run.chunk) * run.chunk
    n_time = run.n_steps(cfg["t_time"])
    T_tr, T = n_tr * dt, n_time * dt
    B = cfg["batch"] if batched else 1
    base = jax.random.PRNGKey(cfg["seed"])
    start = lambda k: internal.start(sys, k, run, "lax")
    if batched:
        keys = jnp.stack([jax.random.fold_in(base, r) for r in range(B)])
        c0 = jax.vmap(start)(keys)
    else:
        c0 = start(jax.random.fold_in(base, 0))
    fns = _make_fns(params, run, n_tr, n_time, batched)

    # -- transient (stickslip), recorded
    _, c, comp_tr, wall_tr = compile_and_warm(fns["transient"], (c0,))
    st0, st = c0.st, c.st
    _check(c, f"transient at phi = {phi_deg}")
    transient = dict(
        t=T_tr, wall_s=wall_tr, compile_s=comp_tr,
        sub_steps_per_step=float(np.mean(_delta(st0, st, "n_iter"))) / n_tr,
        crossings_per_t=float(np.mean(_delta(st0, st, "n_hops"))) / T_tr,
        catches_per_t=float(np.mean(_delta(st0, st, "n_catches"))) / T_tr,
        held_at_end=np.asarray(st.held).sum(-1),
    )
    log(f"  transient {T_tr:g} t.u. (B = {B}): {wall_tr:.2f} s (+{comp_tr:.2f} s compile), "
        f"held at end {transient['held_at_end']}")
    c_nv = _to_naive(c)

    # -- timed advances of the same state, the methods alternating
    inputs = dict(stickslip=c, naive=c_nv, stickslip_vmap=c)
    compiled, outs, comps, warms, times = {}, {}, {}, {}, {}
    for k in [k for k in fns if k != "transient"]:
        compiled[k], outs[k], comps[k], warms[k] = compile_and_warm(fns[k], (inputs[k],))
        times[k] = []
    _check(outs["stickslip"], f"stickslip at phi = {phi_deg}")
    for _ in range(reps):
        for k in compiled:
            times[k] += time_compiled(compiled[k], (inputs[k],), 1)
    t_ss, t_nv = times["stickslip"], times["naive"]
    ss_s, nv_s = min(t_ss), min(t_nv)
    out_ss, out_nv, st_nv = outs["stickslip"].st, outs["naive"].st, c_nv.st

    iters = _delta(st, out_ss, "n_iter")  # (B,) or ()
    sub_per_step = iters / n_time
    # the batched while loop runs max over replicas iterations
    loop_iters = float(np.max(iters))
    res = dict(
        phi=phi_deg, N=N, dt=dt, v_catch=run.v_catch, **_catch_kw(run), batch=B, t_time=T, n_steps=n_time, reps=reps,
        dt_stability_limit=dt_stability_limit(params, run.omega0),
        transient=transient,
        stickslip=dict(times_s=t_ss, min_s=ss_s, median_s=statistics.median(t_ss),
                       compile_s=comps["stickslip"], warmup_s=warms["stickslip"], s_per_t=ss_s / T,
                       s_per_t_per_replica=ss_s / T / B),
        naive=dict(times_s=t_nv, min_s=nv_s, median_s=statistics.median(t_nv),
                   compile_s=comps["naive"], warmup_s=warms["naive"], s_per_t=nv_s / T,
                   s_per_t_per_replica=nv_s / T / B,
                   crossings_per_t=float(np.mean(_delta(st_nv, out_nv, "n_hops"))) / T),
        ratio=ss_s / nv_s,
        ratio_median=statistics.median(t_ss) / statistics.median(t_nv),
        target_met=bool(ss_s / nv_s <= TARGET_RATIO),
        sub_steps_per_step=float(np.mean(sub_per_step)),
        sub_steps_per_step_max=float(np.max(sub_per_step)),
        crossings_per_t=float(np.mean(_delta(st, out_ss, "n_hops"))) / T,
        catches_per_t=float(np.mean(_delta(st, out_ss, "n_catches"))) / T,
        slips_per_t=float(np.mean(_delta(st, out_ss, "n_slips"))) / T,
        held_at_start=float(np.mean(np.asarray(st.held).sum(-1))),
        held_at_end=float(np.mean(np.asarray(out_ss.held).sum(-1))),
        v_surface=float(np.mean(_surface_velocity(sys, st, out_ss, T))),
        max_omega_dt=float(np.max(np.abs(np.asarray(out_ss.omega)))) * dt,
    )
    # ratio = (loop iterations per step) x (cost of one iteration / cost of one naive step)
    res["us_per_sub_step"] = 1e6 * ss_s / (loop_iters if run.batch_layout == "vmap" or not batched
                                          else float(np.sum(iters)))
    res["us_per_naive_step"] = 1e6 * nv_s / n_time
    res["sub_step_cost_over_naive_step"] = res["us_per_sub_step"] / res["us_per_naive_step"]
    if not batched:
        res["anatomy"] = anatomy(params, st, dt, n_time, reps)
    if batched:
        res["vmap_efficiency_stickslip"] = None  # filled in by run() from the single runs
        res["vmap_efficiency_naive"] = None
        res["layout"] = dict(stickslip=run.batch_layout, naive=RunSpec(method="naive").batch_layout)
        if "stickslip_vmap" in times:
            tv = times["stickslip_vmap"]
            res["stickslip_vmap"] = dict(times_s=tv, min_s=min(tv), compile_s=comps["stickslip_vmap"],
                                         s_per_t=min(tv) / T, ratio_to_naive=min(tv) / nv_s)
    log(f"  {'batch' if batched else 'single'} phi = {phi_deg:g}: stickslip {ss_s / T:.4g} s/t.u., "
        f"naive {nv_s / T:.4g} s/t.u., ratio {ss_s / nv_s:.2f}, sub-steps/step "
        f"{res['sub_steps_per_step']:.2f} (times ss {[round(x, 3) for x in t_ss]}, "
        f"nv {[round(x, 4) for x in t_nv]})")
    return res


ANATOMY_PARTS = ("trial RK4 step + end evaluation (P W g)", "+ held layers' forces (K theta'')",
                 "+ crossing and slip tests (quintic, samples)")


def anatomy(params: Params, st, dt: float, n: int, reps: int) -> dict:
    """us per step of the no-event part of a stickslip sub-step, cumulatively by piece
    (``ANATOMY_PARTS``), and of one naive step, same state and process, alternating."""
    sys = make_system(params)
    P = st.P
    rate = lambda om: model.dissipation_rate(om, sys.rho)
    f = lambda y: (y[1], internal.acceleration(sys, P, y[0], y[1]), rate(y[1]))

    def loop(level):
        def body(_, c):
            th, om, D, acc, react = c
            th1, om1, D1 = internal.rk4_step(f, (th, om, D), (om, acc, rate(om)), dt)
            a1 = internal.acceleration(sys, P, th1, om1)
            r1 = internal.reaction(sys, a1, st.held) if level >= 1 else react
            if level >= 2:
                cq = internal.quintic(th, om, acc, th1, om1, a1, dt)
                hit, _, _, _ = internal.crossing_candidates(cq, sys.phi_s, ~st.held)
                hit = hit | jnp.any(st.held & ((r1 > sys.upper) | (r1 < sys.lower)
                                               | (internal.violation(sys, react, st.held) > 0)))
                th1 = th1 + jnp.where(hit, 1e-300, 0.0)  # keep the tests alive
            return 0.999 * th1, 0.999 * om1, D1, a1, r1
        c0 = (st.theta, st.omega, st.dissipated, st.acc, st.react)
        return jax.jit(lambda c: lax.fori_loop(0, n, body, c)), c0

    fns = {i: loop(i) for i in range(len(ANATOMY_PARTS))}
    nst = eqx.tree_at(lambda s: s.held, st, jnp.zeros_like(st.held))
    fns["naive"] = (jax.jit(lambda s: internal.naive_advance(sys, s, n, dt)), nst)
    times = {k: [] for k in fns}
    for fn, c in fns.values():
        jax.block_until_ready(fn(c))
    for _ in range(reps):
        for k, (fn, c) in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(c))
            times[k].append(time.perf_counter() - t0)
    us = {k: 1e6 * min(v) / n for k, v in times.items()}
    return dict(parts=list(ANATOMY_PARTS), us_per_step=[us[i] for i in range(len(ANATOMY_PARTS))],
                naive_us_per_step=us["naive"], steps=n, held=int(np.sum(np.asarray(st.held))))


def run(quick: bool, out: str, overrides: dict | None = None) -> dict:
    cfg = dict(QUICK if quick else FULL)
    cfg.update({k: v for k, v in (overrides or {}).items() if v is not None})
    env = environment()
    log(f"cost: {cfg}")
    single, batch = [], []
    name = "cost_quick" if quick else "cost"
    n_total = len(cfg["phis"]) * (2 if cfg["batch"] > 1 else 1)

    def save():  # after every measurement: a long run leaves its partial results behind
        partial = len(single) + len(batch) < n_total
        return write_outputs(out, name, env, dict(config=cfg, target_ratio=TARGET_RATIO, partial=partial,
                                                  single=single, batch=batch),
                             _markdown(cfg, single, batch, quick, partial))

    for phi in cfg["phis"]:
        single.append(measure(phi, cfg, batched=False))
        paths = save()
    if cfg["batch"] > 1:
        for phi, s in zip(cfg["phis"], single):
            b = measure(phi, cfg, batched=True)
            # batch wall time / (B x single wall time): < 1 means vmap pays off
            b["vmap_efficiency_stickslip"] = b["stickslip"]["min_s"] / (b["batch"] * s["stickslip"]["min_s"])
            b["vmap_efficiency_naive"] = b["naive"]["min_s"] / (b["batch"] * s["naive"]["min_s"])
            batch.append(b)
            paths = save()
    log(f"cost: wrote {paths[0]} and {paths[1]}")
    return dict(single=single, batch=batch)


def _markdown(cfg, single, batch, quick, partial=False) -> str:
    L = [f"# Cost: stickslip vs naive{' (quick smoke run: not a measurement)' if quick else ''}"
         f"{' (partial: still running)' if partial else ''}", "",
         "@@ENV@@", "",
         f"Setup: N = {cfg['N']}, reference case (rho = 1, phi_s = 40 deg, J = 0.5), dt = {cfg['dt']}, "
         f"v_catch = {cfg.get('v_catch_used', float('nan')):g}"
         + "".join(f", {k} = {v:g}" for k, v in cfg.get("catch_kw_used", {}).items())
         + f" (RunSpec defaults unless --v-catch). Random start (seed {cfg['seed']}), transient of {cfg['t_transient']:g} time "
         f"units with stickslip, then the same state advanced by {cfg['t_time']:g} time units with "
         f"each method; compile excluded, one warm-up run, then {cfg['reps']} timed runs per method "
         "(alternating), minimum reported. `s/t.u.` = wall seconds per unit simulated time.", "",
         f"Target: ratio stickslip/naive <= {TARGET_RATIO:g} at N = 50 in a flowing run.", "",
         "## Single runs", "",
         "| phi (deg) | stickslip s/t.u. | naive s/t.u. | ratio (min) | ratio (median) | target <= 2 met | "
         "sub-steps / step | crossings / t.u. | catches / t.u. | slips / t.u. | held layers at start | "
         "v_surface | us / sub-step | us / naive step |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in single:
        L.append(f"| {r['phi']:g} | {fmt(r['stickslip']['s_per_t'], '.4g')} | {fmt(r['naive']['s_per_t'], '.4g')} | "
                 f"**{r['ratio']:.2f}** | {r['ratio_median']:.2f} | {'yes' if r['target_met'] else 'NO'} | "
                 f"{r['sub_steps_per_step']:.3f} | {r['crossings_per_t']:.1f} | {r['catches_per_t']:.3g} | "
                 f"{r['slips_per_t']:.3g} | {r['held_at_start']:g} | {r['v_surface']:.3g} | "
                 f"{r['us_per_sub_step']:.1f} | {r['us_per_naive_step']:.1f} |")
    L += ["", "Decomposition: ratio = (sub-steps per grid step) x (cost of one stickslip sub-step / "
          "cost of one naive step); the last two columns give the second factor.", "",
          "| phi (deg) | stickslip compile (s) | naive compile (s) | transient wall (s) | transient sub-steps / step | "
          "transient crossings / t.u. | naive crossings / t.u. (timed window) |",
          "|---|---|---|---|---|---|---|"]
    for r in single:
        tr = r["transient"]
        L.append(f"| {r['phi']:g} | {r['stickslip']['compile_s']:.2f} | {r['naive']['compile_s']:.2f} | "
                 f"{tr['wall_s']:.2f} | {tr['sub_steps_per_step']:.3f} | {tr['crossings_per_t']:.1f} | "
                 f"{r['naive']['crossings_per_t']:.1f} |")
    an = [r for r in single if "anatomy" in r]
    if an:
        L += ["", "## Anatomy of a sub-step (single runs)", "",
              "us per step of the no-event part of a stickslip sub-step, the pieces added one after "
              "the other in a plain loop (`anatomy`: same arithmetic, no while loop, no branch), "
              "against one naive step on the same state in the same process; then the measured "
              "average sub-step of the run above (events, the while loop and its branches "
              "included). In brackets: over the naive step.", "",
              "| phi (deg) | held layers | " + " | ".join(an[0]["anatomy"]["parts"])
              + " | average sub-step (run above) | naive step |",
              "|---|---|" + "---|" * (len(an[0]["anatomy"]["parts"]) + 2)]
        for r in an:
            a = r["anatomy"]
            nv = a["naive_us_per_step"]
            L.append(f"| {r['phi']:g} | {a['held']} | "
                     + " | ".join(f"{u:.2f} ({u / nv:.2f})" for u in a["us_per_step"])
                     + f" | {r['us_per_sub_step']:.2f} ({r['us_per_sub_step'] / nv:.2f}) | {nv:.2f} |")
    if batch:
        B = batch[0]["batch"]
        lay = batch[0].get("layout", {})
        L += ["", f"## Batch of {B} replicas (stickslip laid out by `{lay.get('stickslip', 'vmap')}`, "
              f"naive by `{lay.get('naive', 'vmap')}`: `RunSpec.batching = \"auto\"`)", "",
              "Times are for the whole batch; per replica = divided by B. Batch efficiency = batch "
              "time / (B x single-run time): below 1, the batch is cheaper per replica than single runs. "
              "The last two columns: stickslip forced under `jax.vmap` (`batching = \"vmap\"`).", "",
              "| phi (deg) | stickslip s/t.u. (batch) | naive s/t.u. (batch) | ratio (min) | target <= 2 met | "
              "stickslip s/t.u. per replica | naive s/t.u. per replica | sub-steps / step (mean) | "
              "sub-steps / step (max replica) | batch efficiency stickslip | batch efficiency naive | "
              "stickslip under vmap s/t.u. (batch) | its ratio to naive |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in batch:
            vm = r.get("stickslip_vmap")
            vm_s = fmt(vm["s_per_t"], ".4g") if vm else "-"
            vm_r = f"{vm['ratio_to_naive']:.2f}" if vm else "-"
            L.append(f"| {r['phi']:g} | {r['stickslip']['s_per_t']:.4g} | {r['naive']['s_per_t']:.4g} | "
                     f"**{r['ratio']:.2f}** | {'yes' if r['target_met'] else 'NO'} | "
                     f"{r['stickslip']['s_per_t_per_replica']:.4g} | {r['naive']['s_per_t_per_replica']:.4g} | "
                     f"{r['sub_steps_per_step']:.3f} | {r['sub_steps_per_step_max']:.3f} | "
                     f"{r['vmap_efficiency_stickslip']:.2f} | {r['vmap_efficiency_naive']:.2f} | "
                     f"{vm_s} | {vm_r} |")
    L += ["", "Raw numbers (every repetition, compile and warm-up times, transient counters): "
          f"`{'cost_quick' if quick else 'cost'}.json`.", ""]
    return "\n".join(L)
