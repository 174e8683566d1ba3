"""Throughput of the integrators per angle-step and per layer-step, against hand-written code.

    python -m benchmarks throughput [--quick] [--out docs/benchmarks]

Four parts, each in one process (ratios are measured side by side, compile excluded):

1. **Naive RK4, JAX vs numba.** ``granjax.integrators.naive.advance`` under ``jax.vmap`` over a batch of
   B angles (one compiled program; K^-1 shared, so the products are matrix-matrix) against
   ``benchmarks.speed.numba_ref.naive_rk4_batch`` (the same algorithm, a hand-written loop, one
   pile after the other, single-threaded), for B x N x {float64, float32}. The same random
   start (theta ~ U(-phi_s, phi_s), theta' ~ -U(0, 1), angles spread over 20-30 deg), the
   same dt (0.01, or 0.8 x ``dt_stability_limit`` when smaller), the same number of steps.
   Reported: microseconds per angle-step (one pile advanced by one dt) and nanoseconds per
   layer-step (per angle-step / N); the minimum over the repetitions.
2. **The machine's limit.** Flops and sines of one naive step are counted by hand
   (``numba_ref.rhs_counts``: 8 N^2 + 73 N flops, 4 N sines); the machine's rates are measured
   with tiny loops (numba sine loop, numba in-cache dense product, numpy GEMM); the limit per
   angle-step is flops / rate + sines / sine rate.
   **1b. The driver path**: the same batch through ``granjax.internal.run_batch`` (what
   ``granjax sweep --method naive`` runs: chunks of ``RunSpec.chunk`` steps with the energy and
   blow-up checks, pieces of 10 chunks with the host checks and progress between them, the
   marks at the batch boundaries; one device, the ``vmap`` layout), its integration
   ``wall_s``, against the bare vmapped ``naive.advance`` and numba over the same number of
   steps, alternating in one process (float64; ``driver`` in the config: N, batches, steps).
3. **Accurate vs naive** (a few cases, float64): ``stickslip.advance`` from the same state
   (after a short stickslip transient), batch laid out as ``RunSpec.batching="auto"`` does
   (``lax.map``), against the vmapped naive method on the same state.
4. **Accurate vs ``solve_ivp``** with events (what a user would write by hand) for one grain,
   whose orbit is known exactly: the relative error of the mean velocity over a whole number
   of periods against ``granjax.exact.one_grain_mean_velocity``, and the wall time of each,
   over a range of tolerances / steps; the speed-up is read at equal accuracy (log-log
   interpolation of stickslip's time against its error).
"""

from __future__ import annotations

import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from granjax import internal, model
from granjax.params import Params, RunSpec, dt_stability_limit
from granjax.ramp import with_angle
from granjax.system import PileState, make_system

from ..accuracy.orbit import one_grain_orbit, orbit_start
from ..common import block, environment, fmt, log, write_outputs
from . import numba_ref

FULL = dict(batches=[1, 4, 16, 64, 256, 1024], Ns=[10, 50, 200], dtypes=["float64", "float32"],
            work_s=0.12, reps=3, max_steps=20000, min_steps=4, dt=0.01, seed=0, plain=True,
            profile=dict(N=50, B=64, n=300),
            driver=dict(N=50, batches=[1, 16, 64], steps=3000),
            accurate=dict(N=50, batches=[1, 16], phi=24.0, t_transient=20.0, t_time=10.0),
            orbit=dict(phi=24.0, periods=20, dts=[0.16, 0.08, 0.04, 0.02, 0.01],
                       rtols=[1e-3, 1e-5, 1e-7, 1e-9], methods=["RK45", "DOP853"]))
QUICK = dict(batches=[2], Ns=[10], dtypes=["float64"], work_s=0.005, reps=1,
             max_steps=200, min_steps=2, dt=0.01, seed=0,
             driver=dict(N=10, batches=[2], steps=200),
             accurate=dict(N=10, batches=[], phi=24.0, t_transient=0.2, t_time=0.1),
             orbit=dict(phi=24.0, periods=2, dts=[], rtols=[1e-4, 1e-6],
                        methods=["RK45"]))  # quick: no stickslip compile (test-time budget)
PHI_SPREAD = (20.0, 30.0)  # degrees: the batch's angles


# ------------------------------------------------------------------ states

def naive_state(theta, omega) -> PileState:
    """A ``PileState`` for the naive method only (P has shape (0, 0): naive never reads it,
    and a (B, N, N) zero array would cost B N^2 memory for nothing)."""
    dtype = theta.dtype
    n = theta.shape[-1]
    z, i = jnp.zeros((), dtype), jnp.zeros((), jnp.int32)
    return PileState(t=z, step=i, theta=theta, omega=omega, k=jnp.zeros(n, dtype),
                     held=jnp.zeros(n, bool), dissipated=z, P=jnp.zeros((0, 0), dtype),
                     acc=jnp.zeros(n, dtype), react=jnp.zeros(n, dtype), fresh=jnp.zeros(n, bool),
                     n_hops=i, n_catches=i, n_slips=i, n_iter=i, stalled=i)


def random_start(B: int, N: int, phi_s: float, seed: int, dtype):
    """theta ~ U(-phi_s, phi_s), theta' ~ -U(0, 1) (numpy, float64 then cast)."""
    rng = np.random.default_rng(seed)
    th = rng.uniform(-1.0, 1.0, (B, N)) * phi_s
    om = -rng.uniform(0.0, 1.0, (B, N))
    return th.astype(dtype), om.astype(dtype)


def batch_angles(B: int) -> np.ndarray:
    return np.radians(np.linspace(*PHI_SPREAD, B)) if B > 1 else np.radians([24.0])


def step_for(N: int, dt: float) -> float:
    lim = dt_stability_limit(Params.from_degrees(N=N, phi=PHI_SPREAD[1]), 1.0)
    return min(dt, 0.8 * lim)


def _advance_one(sys0, phi, st, n, dt):
    return internal.naive_advance(with_angle(sys0, phi), st, n, dt)


advance_naive_batch = jax.jit(jax.vmap(_advance_one, in_axes=(None, 0, 0, None, None)))
"""``advance_naive_batch(sys0, phis, states, n, dt)``: ``naive.advance`` vmapped over a batch of
(angle, state), the system shared (K^-1 once, matrix-matrix products); ``n`` (int32) and ``dt``
(an array of the state's dtype) are traced, so one compiled program per (system structure,
B, N, dtype) serves every step count, step and angle."""


def _advance_one_generic(sys0, phi, st, n, dt):
    """``naive.advance`` stepping with ``granjax.integrators.rk4_solvers.GenericRK4`` (diffrax's generic explicit
    RK machinery, stages in an inner loop, on the same tableau) instead of the unrolled
    ``ClassicalRK4``: what the library's naive step cost before it was unrolled."""
    return internal.naive_advance(with_angle(sys0, phi), st, n, dt, solver=internal.GenericRK4())


advance_generic_batch = jax.jit(jax.vmap(_advance_one_generic, in_axes=(None, 0, 0, None, None)))


def _advance_one_plain(sys0, phi, st, n, dt):
    """The naive method with the RK4 step written out (``granjax.integrators.rk4.rk4_step``, the same
    tableau, vector field ``naive.vector_field`` and wrap ``naive.wrap``) instead of
    ``diffrax.ClassicalRK4().step``, whose stages run in an inner ``eqxi.while_loop``
    (diffrax's ERK implementation): the measured cost of that loop. Returns (theta, omega,
    k, dissipated)."""
    sy = with_angle(sys0, phi)
    f = lambda y: internal.vector_field(None, y, sy)

    def body(_, c):
        th, om, k, D = c
        y0 = (th, om, D)
        th, om, D = internal.rk4_step(f, y0, f(y0), dt)
        th, k = internal.wrap(th, k, sy.phi_s)
        return th, om, k, D

    return lax.fori_loop(0, n, body, (st.theta, st.omega, st.k, st.dissipated))


advance_plain_batch = jax.jit(jax.vmap(_advance_one_plain, in_axes=(None, 0, 0, None, None)))


def jax_naive_fn(sys0, n_steps: int, dt):
    """(phis, states) -> advanced states: ``advance_naive_batch`` with n and dt fixed."""
    dtype = sys0.W.dtype
    n, h = jnp.int32(n_steps), jnp.asarray(dt, dtype)
    return lambda phis, st: advance_naive_batch(sys0, phis, st, n, h)


def _min_time(fn, reps):
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        block(fn())
        ts.append(time.perf_counter() - t0)
    return ts


# ------------------------------------------------------------------ part 1: JAX vs numba

def measure_naive(B: int, N: int, dtype_name: str, cfg: dict) -> dict:
    dtype = np.dtype(dtype_name)
    p = Params.from_degrees(N=N, phi=24.0)
    dt = step_for(N, cfg["dt"])
    phi_s = float(p.phi_s)
    sys0 = make_system(p, dtype=jnp.dtype(dtype), solve="dense")
    est = 2e-9 * numba_ref.rhs_counts(N)["flops"] + 1e-7  # rough s per angle-step
    n = int(np.clip(cfg["work_s"] / (B * est), cfg["min_steps"], cfg["max_steps"]))
    th, om = random_start(B, N, phi_s, cfg["seed"], dtype)
    phis = batch_angles(B).astype(dtype)

    st = jax.vmap(naive_state)(jnp.asarray(th), jnp.asarray(om))
    comp = jax_naive_fn(sys0, n, dt)
    jphis = jnp.asarray(phis)
    t0 = time.perf_counter()
    out = block(comp(jphis, st))  # compile (when not cached) and warm-up
    t_compile = time.perf_counter() - t0
    variants = dict(jax=lambda: comp(jphis, st))
    if cfg.get("plain", False):
        nn, hh = jnp.int32(n), jnp.asarray(dt, jnp.dtype(dtype))
        variants["jax_plain"] = lambda: advance_plain_batch(sys0, jphis, st, nn, hh)
        plain_out = block(variants["jax_plain"]())
    Kinv, W = np.asarray(sys0.Kinv), np.asarray(sys0.W)
    zk, zd = np.zeros((B, N), dtype), np.zeros(B, dtype)
    nb = lambda: numba_ref.naive_rk4_batch(th, om, zk, zd, Kinv, W, phis, phi_s, 1.0, n, dt)
    ref = nb()  # warm-up (compiles once per dtype)
    times = {k: [] for k in variants}
    t_nb = []
    for _ in range(cfg["reps"]):  # alternating
        for k, fn in variants.items():
            times[k] += _min_time(fn, 1)
        t_nb += _min_time(nb, 1)
    t_jax = times["jax"]
    finite = bool(np.all(np.isfinite(np.asarray(out.theta))) and np.all(np.isfinite(ref[0])))
    dev = float(np.max(np.abs(np.asarray(out.omega) - ref[1]))) if finite else None
    per = lambda ts: min(ts) / (B * n)
    r = dict(B=B, N=N, dtype=dtype_name, dt=dt, n_steps=n, compile_and_warmup_s=t_compile,
             jax_times_s=t_jax, numba_times_s=t_nb,
             jax_us_per_angle_step=1e6 * per(t_jax), numba_us_per_angle_step=1e6 * per(t_nb),
             jax_ns_per_layer_step=1e9 * per(t_jax) / N, numba_ns_per_layer_step=1e9 * per(t_nb) / N,
             numba_over_jax=min(t_nb) / min(t_jax), finite=finite, max_abs_omega_diff=dev)
    if "jax_plain" in times:
        tp = times["jax_plain"]
        r.update(jax_plain_times_s=tp, jax_plain_us_per_angle_step=1e6 * per(tp),
                 numba_over_jax_plain=min(t_nb) / min(tp),
                 plain_max_abs_omega_diff=float(np.max(np.abs(np.asarray(plain_out[1])
                                                              - np.asarray(out.omega)))) if finite else None)
    log(f"  naive B={B:5d} N={N:4d} {dtype_name}: jax {r['jax_us_per_angle_step']:.3g} us, "
        + (f"jax plain rk4_step {r['jax_plain_us_per_angle_step']:.3g} us, " if "jax_plain" in times else "") +
        f"numba {r['numba_us_per_angle_step']:.3g} us per angle-step (numba/jax {r['numba_over_jax']:.2f})")
    return r


# ------------------------------------------------------------------ part 1b: the driver path

def measure_driver(B: int, cfg: dict) -> dict:
    """The naive method through the driver (``internal.run_batch``, one device, ``vmap``
    layout: what ``granjax sweep --method naive`` runs) against the bare vmapped
    ``naive.advance`` and numba on a batch of the same B angles, N and step count (float64).
    The driver starts from its own random start (``fold_in(seed, r)``); the naive step does the
    same work whatever the state, so the per-step costs compare."""
    dc = cfg["driver"]
    N, n = dc["N"], int(dc["steps"])
    dtype = np.float64
    p = Params.from_degrees(N=N, phi=24.0)
    dt = step_for(N, cfg["dt"])
    phis = batch_angles(B)
    run = RunSpec(dt=dt, t_transient=0.0, t_average=n * dt, batches=1, method="naive",
                  seed=cfg["seed"])
    batched = Params(N=N, phi=phis, phi_s=p.phi_s, rho=p.rho, J=p.J)
    sys0 = make_system(p, solve="dense")
    th, om = random_start(B, N, float(p.phi_s), cfg["seed"], dtype)
    st = jax.vmap(naive_state)(jnp.asarray(th), jnp.asarray(om))
    bare = jax_naive_fn(sys0, n, dt)
    jphis = jnp.asarray(phis)
    Kinv, W = np.asarray(sys0.Kinv), np.asarray(sys0.W)
    zk, zd = np.zeros((B, N), dtype), np.zeros(B, dtype)
    nb = lambda: numba_ref.naive_rk4_batch(th, om, zk, zd, Kinv, W, phis, float(p.phi_s), 1.0, n, dt)
    driver_walls = []

    def drv():
        raw, wall, _ = internal.run_batch(batched, run, progress=False, devices=None)
        driver_walls.append(wall)
        return raw["theta"]
    block(bare(jphis, st)); nb(); drv()  # compile and warm up
    driver_walls.clear()
    t_bare, t_nb, t_drv = [], [], []
    for _ in range(max(cfg["reps"], 2)):
        t_bare += _min_time(lambda: bare(jphis, st), 1)
        t_nb += _min_time(nb, 1)
        t_drv += _min_time(drv, 1)
    per = lambda ts: 1e6 * min(ts) / (B * n)
    r = dict(B=B, N=N, dt=dt, n_steps=n, driver_wall_s=driver_walls, driver_call_s=t_drv,
             bare_times_s=t_bare, numba_times_s=t_nb, driver_us_per_angle_step=per(driver_walls),
             driver_call_us_per_angle_step=per(t_drv), bare_us_per_angle_step=per(t_bare),
             numba_us_per_angle_step=per(t_nb), numba_over_driver=min(t_nb) / min(driver_walls),
             driver_over_bare=min(driver_walls) / min(t_bare), load=os.getloadavg()[0])
    log(f"  driver B={B:4d} N={N}: driver {r['driver_us_per_angle_step']:.3g} us, bare "
        f"{r['bare_us_per_angle_step']:.3g} us, numba {r['numba_us_per_angle_step']:.3g} us per "
        f"angle-step (numba/driver {r['numba_over_driver']:.2f}, driver/bare "
        f"{r['driver_over_bare']:.2f})")
    return r


# ------------------------------------------------------------------ profile of the JAX step

def profile_naive(cfg: dict) -> dict:
    """Where the JAX naive step's time goes (float64): the compiled program's structure
    (while loops, dots, dynamic-update-slices, fusions in the optimised HLO) of
    ``naive.advance`` (diffrax solver ``ClassicalRK4``, stages unrolled), of the same with
    diffrax's generic ERK (``GenericRK4``, stages in a loop) and of the written-out step without
    a solver class, and the time per
    angle-step of the sines alone (4 N per step) and of the K^-1 products alone (4 per
    step), each in a loop of the same length, against the two full steps."""
    pc = cfg["profile"]
    N, B, n = pc["N"], pc["B"], pc["n"]
    p = Params.from_degrees(N=N, phi=24.0)
    sys0 = make_system(p, solve="dense")
    th, om = random_start(B, N, float(p.phi_s), cfg["seed"], np.float64)
    st = jax.vmap(naive_state)(jnp.asarray(th), jnp.asarray(om))
    phis = jnp.asarray(batch_angles(B))
    args = (sys0, phis, st, jnp.int32(n), jnp.float64(cfg["dt"]))
    hlo = {}
    for name, f in (("generic_erk", advance_generic_batch), ("diffrax_step", advance_naive_batch),
                    ("plain_step", advance_plain_batch)):
        txt = f.lower(*args).compile().as_text()
        hlo[name] = {k: txt.count(pat) for k, pat in (("while_loops", " while("), ("dots", " dot("),
                                                       ("dynamic_update_slices", "dynamic-update-slice("),
                                                       ("fusions", "fusion("))}
    Kinv = sys0.Kinv
    x = jnp.asarray(th)
    f_sin = jax.jit(lambda y, m: lax.fori_loop(0, 4 * m, lambda i, z: jnp.sin(z), y))
    f_mm = jax.jit(lambda y, m: lax.fori_loop(0, 4 * m, lambda i, z: z @ Kinv.T, y))
    fns = dict(generic_erk=lambda: advance_generic_batch(*args),
               diffrax_step=lambda: advance_naive_batch(*args),
               plain_step=lambda: advance_plain_batch(*args),
               sines_only=lambda: f_sin(x, jnp.int32(n)), products_only=lambda: f_mm(x, jnp.int32(n)))
    for f in fns.values():
        block(f())
    times = {k: [] for k in fns}
    for _ in range(max(cfg["reps"], 3)):
        for k, f in fns.items():
            times[k] += _min_time(f, 1)
    us = {k: 1e6 * min(v) / (B * n) for k, v in times.items()}
    log(f"  profile N={N} B={B}: " + ", ".join(f"{k} {v:.3g} us" for k, v in us.items()) + f"; HLO {hlo}")
    return dict(N=N, B=B, n_steps=n, hlo=hlo, us_per_angle_step=us, times_s=times)


# ------------------------------------------------------------------ part 2: machine limit

def machine_rates(quick: bool, dtypes=("float64", "float32")) -> dict:
    k = numba_ref.kernels()
    out = {}
    for name in dtypes:
        dt = np.dtype(name)
        x = np.linspace(-1.0, 1.0, 4096).astype(dt)
        tries = 1 if quick else 7  # the best of several tries: the machine is shared

        def best(fn):
            fn()
            ts = []
            for _ in range(tries):
                t0 = time.perf_counter(); fn(); ts.append(time.perf_counter() - t0)
            return min(ts)
        reps = 20 if quick else 100
        sin_rate = x.size * reps / best(lambda: k["sin_loop"](x, reps))
        A = np.random.default_rng(0).normal(size=(50, 50)).astype(dt)
        v, y = np.ones(50, dt), np.zeros(50, dt)
        reps = 200 if quick else 5000
        mv_rate = 2 * 50 * 50 * reps / best(lambda: k["matvec_loop"](A, v, y, reps))
        n = 256 if quick else 1024
        M = np.random.default_rng(1).normal(size=(n, n)).astype(dt)
        gemm = 2 * n ** 3 / best(lambda: M @ M)
        out[name] = dict(sin_per_s=sin_rate, matvec_flops_per_s=mv_rate,
                         gemm_flops_per_s=gemm, gemm_n=n, tries=tries)
        log(f"  rates {name}: sin {sin_rate:.3g}/s, numba matvec {mv_rate:.3g} flop/s, "
            f"numpy GEMM {gemm:.3g} flop/s")
    return out


def limit_us(N: int, rates: dict, which: str) -> float:
    c = numba_ref.rhs_counts(N)
    return 1e6 * (c["flops"] / rates[which] + c["sines"] / rates["sin_per_s"])


# ------------------------------------------------------------------ part 3: accurate vs naive

def measure_accurate(B: int, cfg: dict) -> dict:
    a = cfg["accurate"]
    N, dt = a["N"], cfg["dt"]
    p = Params.from_degrees(N=N, phi=a["phi"])
    run = RunSpec(dt=dt)
    sys = make_system(p)
    th, om = random_start(B, N, float(p.phi_s), cfg["seed"], np.float64)
    init = jax.jit(jax.vmap(lambda t, o: internal.stickslip_init_state(sys, t, o, jnp.zeros(N, bool))))
    st = init(jnp.asarray(th), jnp.asarray(om))
    n_tr, n = run.n_steps(a["t_transient"]), run.n_steps(a["t_time"])

    # the step count is traced: one compilation for the transient and the timed window
    ss = jax.jit(lambda s, m: lax.map(lambda x: internal.stickslip_advance(
        sys, x, m, dt, run.v_catch, theta_catch=run.theta_catch), s))
    f = ss.lower(st, jnp.int32(n)).compile()
    st = block(f(st, jnp.int32(n_tr)))
    f_ss = lambda s: f(s, jnp.int32(n))
    nst = jax.vmap(naive_state)(st.theta, st.omega)
    phis = jnp.full((B,), float(p.phi))
    f_nv = jax_naive_fn(sys, n, dt)
    out = block(f_ss(st)); block(f_nv(phis, nst))
    t_ss, t_nv = [], []
    for _ in range(max(cfg["reps"], 2)):
        t_ss += _min_time(lambda: f_ss(st), 1)
        t_nv += _min_time(lambda: f_nv(phis, nst), 1)
    sub = float(np.mean(np.asarray(out.n_iter) - np.asarray(st.n_iter))) / n
    r = dict(B=B, N=N, dt=dt, phi=a["phi"], n_steps=n, t_transient=a["t_transient"],
             stickslip_times_s=t_ss, naive_times_s=t_nv,
             stickslip_us_per_angle_step=1e6 * min(t_ss) / (B * n),
             naive_us_per_angle_step=1e6 * min(t_nv) / (B * n),
             ratio=min(t_ss) / min(t_nv), sub_steps_per_step=sub,
             held_at_start=float(np.mean(np.asarray(st.held).sum(-1))))
    log(f"  accurate B={B} N={N}: stickslip/naive = {r['ratio']:.2f} ({sub:.2f} sub-steps per step)")
    return r


# ------------------------------------------------------------------ part 4: vs solve_ivp

def solve_ivp_pile(p: Params, theta0, omega0, k0, t_end: float, method: str, rtol: float):
    """The pile by hand with ``scipy.integrate.solve_ivp`` (what a user would write): integrate
    theta'' = K^-1 W g on the smooth piece, stop at the first trap point reached (2 N terminal
    events: theta_n = -phi_s going down, +phi_s going up), re-index that layer, restart.
    No held layers (valid while no layer is caught: check it). Returns (theta, omega, k at
    t_end, number of RHS evaluations, events)."""
    from scipy.integrate import solve_ivp

    N = p.N
    phi, phi_s, rho = float(p.phi), float(p.phi_s), float(p.rho)
    A = np.linalg.inv(np.asarray(model.chain_matrix(N, float(p.J)), np.float64)) \
        * np.arange(N, 0, -1, dtype=np.float64)[None, :]  # K^-1 W

    def rhs(t, y):
        th, om = y[:N], y[N:]
        return np.concatenate([om, A @ (np.sin(th - phi) - rho * np.abs(om) * om)])

    def event(n, side):
        def g(t, y):
            return y[n] - side * phi_s
        g.terminal, g.direction = True, float(side)
        return g
    events = [event(n, side) for n in range(N) for side in (-1, 1)]  # index 2 n + (side > 0)

    t, y = 0.0, np.concatenate([np.asarray(theta0, float), np.asarray(omega0, float)])
    k, nfev, n_ev = np.asarray(k0, float).copy(), 0, 0
    while t < t_end:
        sol = solve_ivp(rhs, (t, t_end), y, method=method, rtol=rtol, atol=rtol * 1e-2,
                        events=events)
        nfev += sol.nfev
        if sol.status == 1:  # the earliest event: re-index that layer
            hit = [(te[0], i) for i, te in enumerate(sol.t_events) if te.size]
            t, i = min(hit)
            y = np.array(sol.y_events[i][0])
            n, up = divmod(i, 2)
            y[n] = -phi_s if up else phi_s
            k[n] += -1.0 if up else 1.0
            n_ev += 1
        elif sol.status == 0:
            t, y = t_end, sol.y[:, -1]
        else:
            raise RuntimeError(f"solve_ivp failed: {sol.message}")
    return y[:N], y[N:], k, nfev, n_ev


def solve_ivp_orbit(p: Params, omega0: float, t_end: float, method: str, rtol: float):
    """One grain by hand with ``solve_ivp`` (``solve_ivp_pile`` at N = 1), started on the
    trap point +phi_s. Returns (mean downhill velocity over [0, t_end], RHS evaluations,
    events)."""
    phi_s = float(p.phi_s)
    th, _, k, nfev, events = solve_ivp_pile(p, [phi_s], [omega0], [0.0], t_end, method, rtol)
    x1 = 2 * math.sin(phi_s) * k[0] - math.sin(th[0])
    return (x1 + math.sin(phi_s)) / t_end, nfev, events


def measure_orbit(cfg: dict) -> dict:
    o = cfg["orbit"]
    p = Params.from_degrees(N=1, phi=o["phi"])
    T, v_exact, u0 = one_grain_orbit(p)
    t_end = o["periods"] * T
    om0 = -math.sqrt(u0)
    ss = []
    if o["dts"]:
        sys = make_system(p)
        st0 = orbit_start(sys, p, u0)
        x0 = float(model.displacement(st0.theta, st0.k, sys.phi_s)[0])
        # step count and step traced: one compilation for every dt
        f = jax.jit(lambda s, m, h: internal.stickslip_advance(sys, s, m, h, 1e-3)).lower(
            st0, jnp.int32(1), jnp.float64(0.1)).compile()
    for dt in o["dts"]:
        n = int(round(t_end / dt))
        h = t_end / n
        args = (st0, jnp.int32(n), jnp.float64(h))
        st1 = block(f(*args))
        ts = _min_time(lambda: f(*args), max(cfg["reps"], 2))
        v = (float(model.displacement(st1.theta, st1.k, sys.phi_s)[0]) - x0) / t_end
        ss.append(dict(dt=h, wall_s=min(ts), rel_err=abs(v - v_exact) / v_exact,
                       sub_steps=int(st1.n_iter)))
        log(f"  orbit stickslip dt={h:.4g}: err {ss[-1]['rel_err']:.2e}, {min(ts) * 1e3:.3g} ms")
    ivp = []
    solve_ivp_orbit(p, om0, T, "RK45", 1e-3)  # warm-up (scipy's first-call costs)
    for method in o["methods"]:
        for rtol in o["rtols"]:
            ts, res = [], None
            for _ in range(max(cfg["reps"] - 1, 1)):
                t0 = time.perf_counter()
                res = solve_ivp_orbit(p, om0, t_end, method, rtol)
                ts.append(time.perf_counter() - t0)
            v, nfev, events = res
            err = abs(v - v_exact) / v_exact
            row = dict(method=method, rtol=rtol, atol=rtol * 1e-2, wall_s=min(ts), rel_err=err,
                       nfev=nfev, events=events)
            row.update(equal_accuracy(ss, err, min(ts)))
            ivp.append(row)
            log(f"  orbit solve_ivp {method} rtol={rtol:g}: err {err:.2e}, {min(ts) * 1e3:.3g} ms, "
                f"speed-up at equal accuracy {fmt(row['speedup'])}")
    return dict(phi=o["phi"], periods=o["periods"], t_end=t_end, period=T, v_exact=v_exact,
                stickslip=ss, solve_ivp=ivp)


def equal_accuracy(ss: list, err: float, wall: float) -> dict:
    """stickslip's wall time at relative error ``err``: log-log interpolation between the
    measured points (a point outside their range is extrapolated along the end segment and
    flagged)."""
    pts = sorted(((r["rel_err"], r["wall_s"]) for r in ss if r["rel_err"] > 0), reverse=True)
    if len(pts) < 2:
        return dict(stickslip_wall_at_err=None, speedup=None, extrapolated=None)
    le = np.log([e for e, _ in pts]); lt = np.log([t for _, t in pts])
    i = int(np.clip(np.searchsorted(-le, -math.log(err)) - 1, 0, len(pts) - 2))
    s = (lt[i + 1] - lt[i]) / (le[i + 1] - le[i])
    t_ss = math.exp(lt[i] + s * (math.log(err) - le[i]))
    outside = not (le[-1] <= math.log(err) <= le[0])
    return dict(stickslip_wall_at_err=t_ss, speedup=wall / t_ss, extrapolated=outside)


# ------------------------------------------------------------------ driver

def run(quick: bool, out: str, overrides: dict | None = None) -> dict:
    cfg = dict(QUICK if quick else FULL)
    cfg.update({k: v for k, v in (overrides or {}).items() if v is not None})
    if not numba_ref.available():
        raise RuntimeError("the throughput benchmark needs numba: pip install -e '.[bench]'")
    env = environment()
    name = "throughput_quick" if quick else "throughput"
    log(f"throughput: {cfg}")
    res = dict(config=cfg, rates=machine_rates(quick, cfg["dtypes"]), naive=[], accurate=[], orbit=None)
    for dtype in cfg["dtypes"]:
        for N in cfg["Ns"]:
            for B in cfg["batches"]:
                res["naive"].append(measure_naive(B, N, dtype, cfg))
    res["profile"] = profile_naive(cfg) if cfg.get("profile") else None
    res["driver"] = [measure_driver(B, cfg) for B in cfg["driver"]["batches"]] \
        if cfg.get("driver") else []
    for B in cfg["accurate"]["batches"]:
        res["accurate"].append(measure_accurate(B, cfg))
    res["orbit"] = measure_orbit(cfg)
    paths = write_outputs(out, name, env, res, _markdown(res, quick))
    if not quick:
        _plot(res, f"{out}/{name}.png")
    log(f"throughput: wrote {paths[0]} and {paths[1]}")
    return res


def _markdown(res: dict, quick: bool) -> str:
    cfg, rates = res["config"], res["rates"]
    L = [f"# Throughput: JAX naive vs numba, accurate vs naive, accurate vs solve_ivp"
         f"{' (quick smoke run: not a measurement)' if quick else ''}", "", "@@ENV@@", "",
         "All times are wall-clock minima over the repetitions, compile excluded, the two codes "
         "timed alternately in one process. An angle-step is one pile advanced by one dt; a "
         "layer-step is an angle-step / N. numba/JAX > 1: JAX is faster. Reference case "
         "(rho = 1, phi_s = 40 deg, J = 0.5), angles spread over 20-30 deg, random start.", "",
         "## Machine rates and the flop-and-sine limit", "",
         "| dtype | sines / s (numba loop) | flop / s, numba dense product N = 50 | flop / s, numpy GEMM |",
         "|---|---|---|---|"]
    for k, r in rates.items():
        L.append(f"| {k} | {r['sin_per_s']:.3g} | {r['matvec_flops_per_s']:.3g} | "
                 f"{r['gemm_flops_per_s']:.3g} (n = {r['gemm_n']}) |")
    L += ["", "One naive step of one pile: 8 N^2 + 73 N flops and 4 N sines "
          "(`benchmarks/speed/numba_ref.py: rhs_counts`). Limit = flops / rate + sines / sine rate; "
          "'limit (GEMM)' uses the numpy GEMM rate (the machine's best flop rate), 'limit (loop)' "
          "the in-cache scalar product loop.", "",
          "## Naive RK4: JAX (vmapped) vs numba", "",
          "'JAX' is `granjax.integrators.naive.advance`: the diffrax solver `granjax.integrators.rk4_solvers.ClassicalRK4` "
          "(an `AbstractSolver` whose `step` unrolls the four stages); 'JAX plain' is the same "
          "vector field, tableau and wrap with `granjax.integrators.rk4.rk4_step` called directly, without "
          "the solver class (`_advance_one_plain`): the two should cost the same.", "",
          "| dtype | N | B | dt | steps | JAX us / angle-step | JAX plain us / angle-step | "
          "numba us / angle-step | numba / JAX | numba / JAX plain | "
          "JAX ns / layer-step | numba ns / layer-step | limit (GEMM) us | limit (loop) us | "
          "JAX / limit (GEMM) | numba / limit (GEMM) |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["naive"]:
        rt = rates[r["dtype"]]
        lg, ll = limit_us(r["N"], rt, "gemm_flops_per_s"), limit_us(r["N"], rt, "matvec_flops_per_s")
        L.append(f"| {r['dtype']} | {r['N']} | {r['B']} | {r['dt']:.4g} | {r['n_steps']} | "
                 f"{r['jax_us_per_angle_step']:.3g} | {fmt(r.get('jax_plain_us_per_angle_step'))} | "
                 f"{r['numba_us_per_angle_step']:.3g} | "
                 f"**{r['numba_over_jax']:.2f}** | {fmt(r.get('numba_over_jax_plain'), '.2f')} | "
                 f"{r['jax_ns_per_layer_step']:.3g} | "
                 f"{r['numba_ns_per_layer_step']:.3g} | {lg:.3g} | {ll:.3g} | "
                 f"{r['jax_us_per_angle_step'] / lg:.1f} | {r['numba_us_per_angle_step'] / lg:.1f} |")
    pr = res.get("profile")
    if pr:
        u, h = pr["us_per_angle_step"], pr["hlo"]
        cols = ("generic_erk", "diffrax_step", "plain_step")
        row = lambda key: " | ".join(str(h[c][key]) for c in cols)
        L += ["", f"### Where the JAX step's time goes (float64, N = {pr['N']}, B = {pr['B']})", "",
              "| | diffrax generic ERK (`GenericRK4`, stage loop) | `naive.advance` (`ClassicalRK4`, "
              "unrolled) | `rk4_step` without a solver class | sines only (4 N per step) | "
              "K^-1 products only (4 per step) |", "|---|---|---|---|---|---|",
              "| us / angle-step | " + " | ".join(f"{u[c]:.3g}" for c in cols)
              + f" | {u['sines_only']:.3g} | {u['products_only']:.3g} |",
              f"| while loops in the optimised HLO | {row('while_loops')} | | |",
              f"| dots | {row('dots')} | | |",
              f"| dynamic-update-slices | {row('dynamic_update_slices')} | | |",
              f"| fusions | {row('fusions')} | | |", "",
              "diffrax's generic explicit RK step runs its stages in an inner `eqxi.while_loop` "
              "(stage buffers written by dynamic-update-slice), so XLA cannot fuse across stages. "
              "That is why `granjax.integrators.rk4_solvers.ClassicalRK4` is its own `diffrax.AbstractSolver` with the "
              "stages unrolled (same tableau, same numbers to round-off: `tests/test_rk4.py`)."]
    if res.get("driver"):
        L += ["", "### The driver path (what `granjax sweep --method naive` runs), float64", "",
              "`internal.run_batch` on one device, `vmap` layout, from its own random start, "
              "integration `wall_s` (chunks with the energy and blow-up checks, pieces of 10 "
              "chunks with the host checks between them, the marks); 'bare' is the vmapped "
              "`naive.advance` of the table above over the same steps, numba the same; "
              "alternating in one process. `load`: the 1-minute load average at the end.", "",
              "| N | B | steps | driver us / angle-step | bare us / angle-step | "
              "numba us / angle-step | numba / driver | driver / bare | load |",
              "|---|---|---|---|---|---|---|---|---|"]
        for r in res["driver"]:
            L.append(f"| {r['N']} | {r['B']} | {r['n_steps']} | {r['driver_us_per_angle_step']:.3g} | "
                     f"{r['bare_us_per_angle_step']:.3g} | {r['numba_us_per_angle_step']:.3g} | "
                     f"**{r['numba_over_driver']:.2f}** | {r['driver_over_bare']:.2f} | "
                     f"{r['load']:.1f} |")
    nf = [r for r in res["naive"] if not r["finite"]]
    L += ["", f"Runs with a non-finite end state: {len(nf)} "
          "(the random start at a coarse step can blow up; timings are kept, noted here)."
          if nf else "", "",
          "## Accurate (stickslip) vs naive, same state, float64", "",
          "| N | B | layout | stickslip us / angle-step | naive us / angle-step | ratio | "
          "sub-steps / step | held layers at start |", "|---|---|---|---|---|---|---|---|"]
    for r in res["accurate"]:
        L.append(f"| {r['N']} | {r['B']} | lax.map vs vmap | {r['stickslip_us_per_angle_step']:.3g} | "
                 f"{r['naive_us_per_angle_step']:.3g} | **{r['ratio']:.2f}** | "
                 f"{r['sub_steps_per_step']:.2f} | {r['held_at_start']:.1f} |")
    o = res["orbit"]
    L += ["", f"Bare integrators (`stickslip.advance`, `naive.advance`) after a stickslip "
          f"transient of {cfg['accurate']['t_transient']:g} time units at phi = "
          f"{cfg['accurate']['phi']:g} deg; the driver path is in `cost.md`.", "",
          "## Accurate vs scipy solve_ivp with events (one grain, exact orbit)", "",
          f"phi = {o['phi']:g} deg, {o['periods']} periods ({o['t_end']:.4g} time units), start "
          f"on the exact orbit; error = |v - v_exact| / v_exact, v_exact = {o['v_exact']:.10f}.", "",
          "| stickslip dt | rel. error | wall (ms) | sub-steps |", "|---|---|---|---|"]
    for r in o["stickslip"]:
        L.append(f"| {r['dt']:.4g} | {r['rel_err']:.2e} | {1e3 * r['wall_s']:.3g} | {r['sub_steps']} |")
    L += ["", "| solve_ivp | rtol (atol = rtol/100) | rel. error | wall (ms) | RHS evals | events | "
          "stickslip wall at that error (ms) | speed-up | extrapolated |",
          "|---|---|---|---|---|---|---|---|---|"]
    for r in o["solve_ivp"]:
        L.append(f"| {r['method']} | {r['rtol']:g} | {r['rel_err']:.2e} | {1e3 * r['wall_s']:.3g} | "
                 f"{r['nfev']} | {r['events']} | {fmt(1e3 * r['stickslip_wall_at_err'] if r['stickslip_wall_at_err'] else None)} | "
                 f"**{fmt(r['speedup'])}** | {r['extrapolated']} |")
    L += ["", f"Raw numbers: `{'throughput_quick' if quick else 'throughput'}.json`"
          + ("" if quick else "; plot: `throughput.png`") + ".", ""]
    return "\n".join(L)


def _plot(res: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    dtypes = res["config"]["dtypes"]
    fig, axes = plt.subplots(1, len(dtypes), figsize=(6 * len(dtypes), 4.2), sharey=True)
    axes = np.atleast_1d(axes)
    for ax, dt in zip(axes, dtypes):
        for i, N in enumerate(res["config"]["Ns"]):
            rows = [r for r in res["naive"] if r["dtype"] == dt and r["N"] == N]
            B = [r["B"] for r in rows]
            c = f"C{i}"
            ax.loglog(B, [r["jax_ns_per_layer_step"] for r in rows], "o-", color=c, label=f"JAX N={N}")
            ax.loglog(B, [r["numba_ns_per_layer_step"] for r in rows], "s--", color=c, label=f"numba N={N}")
            lim = 1e3 * limit_us(N, res["rates"][dt], "gemm_flops_per_s") / N
            ax.axhline(lim, color=c, lw=0.8, ls=":")
        ax.set_xlabel("batch size B (angles)")
        ax.set_title(f"naive RK4, {dt} (dotted: flop-and-sine limit)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("ns per layer-step")
    axes[0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
