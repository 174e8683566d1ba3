"""Cost of the full model per time unit, before/after, in one process (docs/full_model.md sec. 7).

    git show dd50e19:granjax/full.py > /tmp/full_orig.py     # the version before the change
    PYTHONPATH=. python docs/full_model/cost_profile.py N PHI T_TRANSIENT T_MEASURED [/tmp/full_orig.py]

Five ways, each from the same random start (seed 0), T_TRANSIENT + T_MEASURED time units timed
(compile excluded), dt = 0.01, step-control tolerance 1e-10: the old granjax.full through a
vmapped batch of one (its old run_full_batch path) and one pile at a time (no vmap), the current
one on the shared driver (``granjax.full.run_full_batch``: ``FullModel`` on
``granjax.drivers.run_batch``) vmapped (``batching="vmap"``) and one pile at a time (the default
``lax.map`` layout), and Eq. (7)'s stickslip one pile at a time (granjax.ramp).
Prints wall s, ms per time unit, sub-steps per grid step, us per sub-step, shocks per time
unit (hops for Eq. (7)), the fraction of rejected trial steps, and ratios."""
import importlib.util
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)
import granjax  # noqa: E402
from granjax import drivers, full, ramp  # noqa: E402
from granjax.params import Params, RunSpec  # noqa: E402

spec = importlib.util.spec_from_file_location("granjax._full_orig", sys.argv[5] if len(sys.argv) > 5 else "/tmp/full_orig.py")
orig = importlib.util.module_from_spec(spec); sys.modules["granjax._full_orig"] = orig; spec.loader.exec_module(orig)

N = int(sys.argv[1]); phi = float(sys.argv[2]); Ttr = float(sys.argv[3]); T = float(sys.argv[4])
tol = 1e-10
p = Params.from_degrees(N=N, phi=phi)
os.system("uptime")


def orig_vm():  # the old path: a vmapped batch of one (the old run_full_batch)
    run = RunSpec(dt=0.01, t_transient=Ttr, t_average=T, batches=1, seed=0)
    flat = drivers.batch_params(p, 1, 1)
    static, dyn = orig.drivers.split_run(run)
    keys = jax.random.PRNGKey(0)[None]
    c = orig._start_batch(flat, keys, static, dyn)
    c = orig._advance_batch(flat, c, jnp.asarray(10), static, dyn, tol); jax.block_until_ready(c.e_prev)
    t0 = time.perf_counter()
    c = orig._advance_batch(flat, c, jnp.asarray(int((Ttr + T) / 0.01) - 10), static, dyn, tol)
    jax.block_until_ready(c.e_prev)
    f = lambda x: int(np.asarray(x).sum())
    return time.perf_counter() - t0, f(c.st.n_iter), f(c.st.n_shocks), f(c.st.n_rejected)


def orig_one():  # the old integrator unvmapped, same function body
    import equinox as eqx
    run = RunSpec(dt=0.01, t_transient=Ttr, t_average=T, batches=1, seed=0)
    tp = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), p)
    st = eqx.filter_jit(lambda pp, k: orig._start(granjax.system.make_system(pp, dtype=jnp.float64), k, run))
    ad = eqx.filter_jit(lambda pp, c, n: orig._advance(granjax.system.make_system(pp, dtype=jnp.float64), c, n, run, tol))
    c = st(tp, jax.random.PRNGKey(0)); c = ad(tp, c, jnp.asarray(10)); jax.block_until_ready(c.e_prev)
    t0 = time.perf_counter()
    c = ad(tp, c, jnp.asarray(int((Ttr + T) / 0.01) - 10)); jax.block_until_ready(c.e_prev)
    return time.perf_counter() - t0, int(c.st.n_iter), int(c.st.n_shocks), int(c.st.n_rejected)


def new(batching):  # the shared driver; wall_s excludes compilation
    run = RunSpec(dt=0.01, t_transient=Ttr, t_average=T, batches=1, seed=0, batching=batching)
    raw, w, _ = full.run_full_batch(p, run, progress=False, energy_tol=tol)
    f = lambda x: int(np.asarray(x).sum())
    return w, f(raw["n_iter"]), f(raw["n_hops"]), f(raw["n_rejected"])


def eq7():
    run = RunSpec(dt=0.01, t_transient=Ttr, t_average=T, batches=1, seed=0)
    ramp.steady_point(p, run)  # compile
    c = ramp.start(p, run, 0)
    t0 = time.perf_counter()
    c, j, _ = ramp.advance_windows(p, run, c, n_windows=1, window_chunks=int((Ttr + T) / (run.chunk * run.dt)))
    w = time.perf_counter() - t0
    return w, int(c.st.n_iter), int(c.st.n_hops) if hasattr(c.st, "n_hops") else -1, 0


rows = {}
for name, f in (("orig vmapped(1)", orig_vm), ("new vmapped(1)", lambda: new("vmap")),
                ("orig one pile", orig_one), ("new one pile", lambda: new("map")),
                ("Eq.(7) stickslip one pile", eq7)):
    w, it, sh, rej = f()
    rows[name] = w
    tu = Ttr + T
    print(f"N={N} {phi}deg {tu:g} tu from random start: {name:<26} {w:7.2f} s  {w/tu*1e3:8.2f} ms/tu  "
          f"substeps/step {it/(tu/0.01):.2f}  {w/it*1e6:7.1f} us/substep  shocks/tu {sh/tu:6.1f}  rejected {rej/it:.1%}", flush=True)
b = rows["orig vmapped(1)"]
print("ratios to orig vmapped:", {k: round(b / v, 2) for k, v in rows.items()})
os.system("uptime")
