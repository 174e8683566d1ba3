"""Explicit RK4 (``granjax.naive``) against the semi-implicit friction scheme (``granjax.imex``)
as N grows: largest stable dt, cost per unit simulated time, and the error at that dt.

    python -m benchmarks.speed.implicit [--quick] [--out docs/benchmarks] [--Ns 50,200,500,1000]

For each N (reference case, phi = 24 deg, ``System`` as ``make_system`` builds it: dense K^-1
below N = 500, ``ChainInverse`` from 500):

1. **Flowing start**: ``replicas`` random starts (theta ~ U(-phi_s, phi_s), theta' ~ -U(0, 1),
   ``benchmarks.speed.throughput.random_start``), each advanced ``t_prep`` time units by RK4 at half
   its estimated limit.
2. **Largest stable dt** of each method from replica 0's flowing state: doubling from
   ``dt_stability_limit`` until a run of ``t_probe`` time units blows up (non-finite, or
   |theta'| dt > phi_s: a step skips a cell, the driver's rule), then ``bisect`` geometric
   bisections. The **usable dt** is ``usable`` (0.7) times the largest stable one, for both
   (at most ``t_acc`` / 4, so that the accuracy window holds a few steps).
3. **Cost per step**: the two ``advance`` functions (jitted, compile excluded) alternating,
   minimum over ``reps`` runs of ~``work_s`` seconds; cost per unit simulated time = cost per
   step / dt.
4. **Accuracy**: the mean velocity profile v_n over [0, ``t_acc``] from each flowing start
   (v_n = increment of the exact bookkeeping displacement of grain n over the window / t_acc,
   ``System.displacement`` summed over the layers beneath), against a reference = RK4 at
   ``ref_div`` times smaller than its usable dt. Error = max_n |v_n - v_ref,n|, mean over the
   replicas with its standard error. Each method on a dt ladder (halvings from its usable dt);
   the reference's own error is estimated by RK4 at twice the reference's step.
5. **Equal accuracy**: the error e* of RK4 at its usable dt (it cannot go coarser); the
   semi-implicit dt reaching e* by log-log interpolation on its ladder; the cost ratio
   RK4 / semi-implicit per unit simulated time at that error.
"""

from __future__ import annotations

import math
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from granjax import internal, model
from granjax.params import Params, dt_stability_limit
from granjax.system import make_system

from ..common import block, environment, fmt, log, study_parser, time_compiled, write_outputs
from .throughput import naive_state, random_start

FULL = dict(Ns=[50, 200, 500, 1000], phi=24.0, seed=0, replicas=3, t_prep=1.0, t_probe=5.0,
            bisect=4, usable=0.7, t_acc=1.0, ref_div=64, ladder_below=4, work_s=0.2, reps=3,
            solve_Ns=[7, 20, 50], targets=[3e-4, 1e-3, 3e-3, 1e-2, 3e-2])
QUICK = dict(Ns=[20], phi=24.0, seed=0, replicas=2, t_prep=0.1, t_probe=0.3, bisect=1,
             usable=0.7, t_acc=0.5, ref_div=4, ladder_below=1, work_s=0.01, reps=1,
             solve_Ns=[7], targets=[1e-2, 3e-2])
METHODS = {"rk4": jax.jit(internal.naive_advance), "imex": jax.jit(internal.imex_advance)}
DT_CAP = 2.0  # no step above this (|theta'| ~ 1 skips a cell far earlier)


def _run(method, sys_, st, dt, t):
    n = max(1, int(round(t / dt)))
    return block(METHODS[method](sys_, st, jnp.int32(n), jnp.float64(t / n))), t / n


def survives(method, sys_, st, dt, t, chunk=500) -> bool:
    """True if ``t`` time units at step dt stay finite with |theta'| dt <= phi_s (checked
    every ``chunk`` steps)."""
    n, done, s = max(1, int(round(t / dt))), 0, st
    phi_s = float(sys_.phi_s)
    while done < n:
        k = min(chunk, n - done)
        s = block(METHODS[method](sys_, s, jnp.int32(k), jnp.float64(dt)))
        done += k
        w = np.asarray(s.omega)
        if not np.all(np.isfinite(w)) or np.max(np.abs(w)) * dt > phi_s:
            return False
    return True


def largest_stable(method, sys_, st, est, cfg) -> dict:
    tested = []

    def ok(dt):
        good = survives(method, sys_, st, dt, cfg["t_probe"])
        tested.append(dict(dt=dt, stable=good))
        return good

    lo, hi = None, None
    dt = est
    if ok(dt):
        lo = dt
        while dt * 2 <= DT_CAP:
            dt *= 2
            if not ok(dt):
                hi = dt
                break
            lo = dt
    else:
        hi = dt
        while lo is None and dt > est / 64:
            dt /= 2
            if ok(dt):
                lo = dt
            else:
                hi = dt
    if lo is not None and hi is not None:
        for _ in range(cfg["bisect"]):
            mid = math.sqrt(lo * hi)
            if ok(mid):
                lo = mid
            else:
                hi = mid
    return dict(largest_stable=lo, first_unstable=hi, capped=hi is None, tested=tested)


def profile(sys_, s0, s1, t) -> np.ndarray:
    """Mean downhill velocity of each layer over a window of length t (exact bookkeeping)."""
    x0 = np.cumsum(np.asarray(sys_.displacement(s0.theta, s0.k)))
    x1 = np.cumsum(np.asarray(sys_.displacement(s1.theta, s1.k)))
    return (x1 - x0) / t


def cost_per_step(sys_, st, dt, cfg) -> dict:
    """Seconds per step of each method (alternating, compile excluded, minimum of reps)."""
    n = {}
    for m in METHODS:
        _run(m, sys_, st, dt, 20 * dt)  # compile + warm
        t0 = time.perf_counter()
        _run(m, sys_, st, dt, 20 * dt)
        per = (time.perf_counter() - t0) / 20
        n[m] = int(np.clip(cfg["work_s"] / max(per, 1e-7), 20, 200000))
    times = {m: [] for m in METHODS}
    for _ in range(cfg["reps"]):
        for m in METHODS:
            t0 = time.perf_counter()
            block(METHODS[m](sys_, st, jnp.int32(n[m]), jnp.float64(dt)))
            times[m].append((time.perf_counter() - t0) / n[m])
    return dict(n_steps=n, times_s=times, s_per_step={m: min(v) for m, v in times.items()})


def error_ladder(method, sys_, starts, refs, dt0, dt_min, cfg) -> list:
    """Error of ``method`` at dt0, dt0 / 2, ... down to dt_min (dt0 at most t_acc / 4)."""
    rows, dt = [], min(dt0, cfg["t_acc"] / 4)
    while True:
        errs = []
        for st, vref in zip(starts, refs):
            s, used = _run(method, sys_, st, dt, cfg["t_acc"])
            v = profile(sys_, st, s, cfg["t_acc"])
            errs.append(float(np.max(np.abs(v - vref)) / np.max(np.abs(vref)))
                        if np.all(np.isfinite(v)) else math.inf)
        e = np.asarray(errs)
        se = float(np.std(e, ddof=1) / math.sqrt(len(e))) if len(e) > 1 else None
        rows.append(dict(dt=used, err=float(np.mean(e)), err_se=se, errs=errs))
        if dt <= dt_min * 1.0001:
            return rows
        dt = max(dt / 2, dt_min)


def dt_at_error(rows, target):
    """Largest dt on the ladder (log-log interpolation between rungs) whose error is <= target."""
    rows = sorted(rows, key=lambda r: -r["dt"])
    for a, b in zip(rows, rows[1:]):
        if a["err"] <= target:
            return a["dt"]
        if b["err"] <= target < a["err"]:
            la, lb = math.log(a["err"]), math.log(b["err"])
            f = (math.log(target) - la) / (lb - la)
            return math.exp(math.log(a["dt"]) + f * (math.log(b["dt"]) - math.log(a["dt"])))
    return rows[-1]["dt"] if rows and rows[-1]["err"] <= target else None


def measure_N(N, cfg) -> dict:
    p = Params.from_degrees(N=N, phi=cfg["phi"])
    sys_ = make_system(p)
    est = dt_stability_limit(p, 1.0)
    starts = []
    for r in range(cfg["replicas"]):
        th, om = random_start(1, N, float(p.phi_s), cfg["seed"] + r, np.float64)
        st = naive_state(jnp.asarray(th[0]), jnp.asarray(om[0]))
        s, _ = _run("rk4", sys_, st, 0.5 * est, cfg["t_prep"])
        starts.append(naive_state(s.theta, s.omega))  # t = 0, k = 0 again
    stab = {m: largest_stable(m, sys_, starts[0], est, cfg) for m in METHODS}
    usable = {m: min(cfg["usable"] * (stab[m]["largest_stable"] or est / 64), cfg["t_acc"] / 4)
              for m in METHODS}
    log(f"  N={N}: estimate {est:.3g}; largest stable rk4 {fmt(stab['rk4']['largest_stable'])}, "
        f"imex {fmt(stab['imex']['largest_stable'])}{' (capped)' if stab['imex']['capped'] else ''}")
    cost = cost_per_step(sys_, starts[0], usable["rk4"], cfg)
    dt_ref = usable["rk4"] / cfg["ref_div"]
    refs, ref_check = [], []
    for st in starts:
        s, _ = _run("rk4", sys_, st, dt_ref, cfg["t_acc"])
        refs.append(profile(sys_, st, s, cfg["t_acc"]))
        s2, _ = _run("rk4", sys_, st, 2 * dt_ref, cfg["t_acc"])
        ref_check.append(float(np.max(np.abs(profile(sys_, st, s2, cfg["t_acc"]) - refs[-1]))
                               / np.max(np.abs(refs[-1]))))
    dt_min = usable["rk4"] / cfg["ladder_below"]
    ladders = {m: error_ladder(m, sys_, starts, refs, usable[m], dt_min, cfg) for m in METHODS}
    e_star = ladders["rk4"][0]["err"]
    dt_eq = dt_at_error(ladders["imex"], e_star)
    cps = {m: cost["s_per_step"][m] / usable[m] for m in METHODS}
    row = dict(N=N, estimate=est, stability=stab, usable_dt=usable, cost=cost,
               s_per_time_unit_at_usable=cps, dt_ref=dt_ref, ref_error_estimate=float(np.mean(ref_check)),
               ladders=ladders, err_at_usable={m: ladders[m][0]["err"] for m in METHODS},
               err_se_at_usable={m: ladders[m][0]["err_se"] for m in METHODS},
               equal_error_target=e_star, imex_dt_at_equal_error=dt_eq)
    row["gain_at_usable"] = cps["rk4"] / cps["imex"]
    row["gain_at_equal_error"] = (cps["rk4"] / (cost["s_per_step"]["imex"] / dt_eq)) if dt_eq else None
    row["v_ref_max"] = float(np.mean([np.max(np.abs(r)) for r in refs]))
    row["dt_verlet_estimate"] = 2.0 / math.sqrt(model.lambda_max(N, float(p.J)))
    row["targets"] = []
    for e in cfg["targets"]:
        dts = {m: dt_at_error(ladders[m], e) for m in METHODS}
        c = {m: (cost["s_per_step"][m] / dts[m] if dts[m] else None) for m in METHODS}
        row["targets"].append(dict(target=e, dt=dts, s_per_time_unit=c,
                                   gain=(c["rk4"] / c["imex"]) if c["rk4"] and c["imex"] else None))
    log(f"  N={N}: usable dt rk4 {usable['rk4']:.3g} imex {usable['imex']:.3g}; us/step rk4 "
        f"{1e6 * cost['s_per_step']['rk4']:.3g} imex {1e6 * cost['s_per_step']['imex']:.3g}; err rk4 "
        f"{e_star:.2e} imex {row['err_at_usable']['imex']:.2e}; gain at usable {row['gain_at_usable']:.2f}, "
        f"at equal error {fmt(row['gain_at_equal_error'], '.2f')}")
    return row


def solve_timings(Ns, reps=200) -> list:
    """One shifted solve (K + diag d)^-1 b: block-tridiagonal scan against the dense fallback
    (minimum over ``reps`` single calls, the two alternating)."""
    out = []
    for N in Ns:
        K = make_system(Params.from_degrees(N=N, phi=24.0), solve="dense").K
        args = (jnp.ones(N), jnp.linspace(0.0, 3.0, N))
        fs = {"structured": jax.jit(lambda b, d: internal.shifted_solve(b, d, 0.5)),
              "dense": jax.jit(lambda b, d, K=K: internal.shifted_solve_dense(K, b, d))}
        times = {k: [] for k in fs}
        for k, f in fs.items():
            block(f(*args))
        for _ in range(5):
            for k, f in fs.items():
                times[k] += time_compiled(f, args, reps // 5)
        best = {k: 1e6 * min(v) for k, v in times.items()}
        out.append(dict(N=N, structured_us=best["structured"], dense_us=best["dense"]))
        log(f"  solve N={N}: structured {best['structured']:.3g} us, dense {best['dense']:.3g} us")
    return out


def run(quick: bool, out: str, overrides: dict | None = None) -> dict:
    cfg = dict(QUICK if quick else FULL)
    cfg.update({k: v for k, v in (overrides or {}).items() if v is not None})
    env = environment()
    name = "implicit_quick" if quick else "implicit"
    log(f"implicit: {cfg}")
    solves = solve_timings(cfg["solve_Ns"], reps=20 if quick else 200)
    rows = [measure_N(N, cfg) for N in cfg["Ns"]]
    res = dict(config=cfg, solve=solves, rows=rows, default=_pick_default(rows))
    paths = write_outputs(out, name, env, res, _markdown(res, quick))
    _plot(res, f"{out}/{name}.png")
    log(f"implicit: wrote {paths[0]} and {paths[1]}")
    return res


def _pick_default(rows) -> dict:
    """Per N: the method with the lower cost per unit simulated time at RK4's accuracy (equal
    error; RK4 where the semi-implicit scheme does not reach that error on its ladder), and the
    smallest accepted relative error (of the ``targets``) from which the semi-implicit scheme is
    cheaper at every larger target (None: at none)."""
    out = {}
    for r in rows:
        from_err = None
        for i, t in enumerate(r["targets"]):
            if all((q["gain"] or 0.0) > 1.0 for q in r["targets"][i:]):
                from_err = t["target"]
                break
        out[str(r["N"])] = dict(at_equal_error="imex" if (r["gain_at_equal_error"] or 0.0) > 1.0 else "rk4",
                                imex_from_error=from_err)
    return out


def _markdown(res, quick) -> str:
    cfg = res["config"]
    L = [f"# Explicit RK4 against the semi-implicit friction scheme as N grows"
         f"{' (quick smoke run: not a measurement)' if quick else ''}", "", "@@ENV@@", "",
         f"`granjax.naive` (diffrax RK4, friction explicit) against `granjax.imex` (Strang "
         f"splitting: Verlet for gravity, linearly implicit midpoint friction with O(N) "
         f"block-tridiagonal solves), both re-indexing with `naive.wrap`. Reference case, "
         f"phi = {cfg['phi']:g} deg, {cfg['replicas']} flowing starts (random start + "
         f"{cfg['t_prep']:g} t.u. of RK4). Stable dt: doubling then {cfg['bisect']} bisections, "
         f"blow-up = non-finite or |theta'| dt > phi_s within {cfg['t_probe']:g} t.u. Usable dt = "
         f"{cfg['usable']:g} x largest stable. Error: max over layers of the mean-velocity "
         f"profile over {cfg['t_acc']:g} t.u. against RK4 at dt = usable / {cfg['ref_div']}, "
         f"relative to the profile's maximum (the surface), mean +- standard error over the "
         f"starts. Timings: "
         f"compile excluded, the two alternating, minimum of {cfg['reps']}.", "",
         "## Stable dt, cost and error at the usable dt", "",
         "| N | RK4 estimate | RK4 largest stable | 2/sqrt(lambda_max) | imex largest stable | dt ratio | RK4 us/step | "
         "imex us/step | RK4 s/t.u. | imex s/t.u. | RK4 error | imex error | cost ratio RK4/imex at usable dt |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        st, c = r["stability"], r["cost"]["s_per_step"]
        ls = {m: st[m]["largest_stable"] for m in st}
        cap = " (cap)" if st["imex"]["capped"] else ""
        ratio = ls["imex"] / ls["rk4"] if ls["imex"] and ls["rk4"] else None
        e, se = r["err_at_usable"], r["err_se_at_usable"]
        L.append(f"| {r['N']} | {r['estimate']:.3g} | {fmt(ls['rk4'])} | {r['dt_verlet_estimate']:.3g} | {fmt(ls['imex'])}{cap} | "
                 f"{fmt(ratio, '.1f')} | {1e6 * c['rk4']:.3g} | {1e6 * c['imex']:.3g} | "
                 f"{r['s_per_time_unit_at_usable']['rk4']:.3g} | {r['s_per_time_unit_at_usable']['imex']:.3g} | "
                 f"{e['rk4']:.2e} +- {fmt(se['rk4'], '.1e')} | {e['imex']:.2e} +- {fmt(se['imex'], '.1e')} | "
                 f"{r['gain_at_usable']:.2f} |")
    L += ["", "## At equal accuracy", "",
          "Target: RK4's error at its usable dt (RK4 cannot go coarser). The semi-implicit dt "
          "that reaches it is interpolated (log-log) on its dt ladder.", "",
          "| N | target relative error | reference's own error (RK4 at 2x its dt) | imex dt at the target | "
          "cost ratio RK4/imex at equal error | cheaper at equal error | imex cheaper from relative error |",
          "|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        dflt = res["default"][str(r["N"])]
        L.append(f"| {r['N']} | {r['equal_error_target']:.2e} | {r['ref_error_estimate']:.1e} | "
                 f"{fmt(r['imex_dt_at_equal_error'])} | **{fmt(r['gain_at_equal_error'], '.2f')}** | "
                 f"{dflt['at_equal_error']} | {fmt(dflt['imex_from_error'], 'g')} |")
    tg = [t["target"] for t in res["rows"][0]["targets"]] if res["rows"] else []
    L += ["", "## Cost ratio RK4 / imex at a given accepted error", "",
          "Per unit simulated time, each method at the largest dt of its ladder that meets the "
          "error (RK4 never above its usable dt: below its stability limit it cannot trade "
          "accuracy for cost). > 1: the semi-implicit scheme is cheaper. n/a: not reached on "
          "the ladder.", "",
          "| N | " + " | ".join(f"relative error {e:g}" for e in tg) + " |",
          "|---|" + "---|" * len(tg)]
    for r in res["rows"]:
        L.append(f"| {r['N']} | " + " | ".join(fmt(t["gain"], ".2f") for t in r["targets"]) + " |")
    L += ["", "## Error against dt (the ladders)", "",
          "| N | method | dt | relative error (mean +- s.e.) | s per t.u. at this dt |", "|---|---|---|---|---|"]
    for r in res["rows"]:
        for m, rows in r["ladders"].items():
            for q in rows:
                L.append(f"| {r['N']} | {m} | {q['dt']:.3g} | {q['err']:.2e} +- {fmt(q['err_se'], '.1e')} | "
                         f"{r['cost']['s_per_step'][m] / q['dt']:.3g} |")
    L += ["", "## One shifted solve (K + diag d)^-1 b: structured against dense", "",
          "| N | block-tridiagonal scan, us | dense (Gauss-Jordan inverse), us |", "|---|---|---|"]
    for s in res["solve"]:
        L.append(f"| {s['N']} | {s['structured_us']:.3g} | {s['dense_us']:.3g} |")
    L += ["", "## Conclusion", ""] + _conclusion(res)
    L += ["", f"Raw numbers: `{'implicit_quick' if quick else 'implicit'}.json`; plot: "
          f"`{'implicit_quick' if quick else 'implicit'}.png`.", ""]
    return "\n".join(L)


def _err_at_dt(ladder, dt):
    """The ladder's error at dt by log-log interpolation (None outside the ladder)."""
    pts = sorted((q["dt"], q["err"]) for q in ladder)
    for (d0, e0), (d1, e1) in zip(pts, pts[1:]):
        if d0 <= dt <= d1 and d1 > d0:
            f = (math.log(dt) - math.log(d0)) / (math.log(d1) - math.log(d0))
            return math.exp(math.log(e0) + f * (math.log(e1) - math.log(e0)))
    return None


def _conclusion(res) -> list:
    rows = res["rows"]
    if not rows:
        return []
    step_ratio = [r["cost"]["s_per_step"]["imex"] / r["cost"]["s_per_step"]["rk4"] for r in rows]
    eq_dt = []  # imex error / RK4 error at RK4's rungs
    for r in rows:
        for q in r["ladders"]["rk4"]:
            e = _err_at_dt(r["ladders"]["imex"], q["dt"])
            if e is not None:
                eq_dt.append(e / q["err"])
    best = max(((t["gain"] or 0.0, r["N"]) for r in rows for t in r["targets"]), default=(0.0, None))
    ls = [(r["N"], r["stability"]["imex"]["largest_stable"], r["stability"]["rk4"]["largest_stable"],
           r["dt_verlet_estimate"]) for r in rows]
    ratios = ", ".join(f"{a / b:.0f}x (N = {n})" for n, a, b, _ in ls if a and b)
    verlet = ", ".join(f"{a / v:.2f}" for n, a, b, v in ls if a)
    usable = ", ".join(f"{r['gain_at_usable']:.1f}x (N = {r['N']}; error {r['err_at_usable']['imex']:.1e} "
                       f"against {r['err_at_usable']['rk4']:.1e})" for r in rows)
    equal = ", ".join(f"{fmt(r['gain_at_equal_error'], '.2f')} (N = {r['N']})" for r in rows)
    dflt = "; ".join(f"N = {n}: {d['at_equal_error']} at RK4's accuracy, imex from a relative error of "
                     f"{fmt(d['imex_from_error'], 'g')}" for n, d in res["default"].items())
    return [
        f"* **Stability.** The semi-implicit step is stable at {ratios} the explicit RK4 step. Its own "
        f"limit is consistent with the explicit (Verlet) treatment of the gravity part, measured / "
        f"(2 / sqrt(lambda_max)) = {verlet}: it shrinks like N^-1/2 instead of N^-1.",
        f"* **Cost at each method's usable dt** (RK4 / imex per unit simulated time): {usable}. "
        f"A semi-implicit step costs {min(step_ratio):.1f}-{max(step_ratio):.1f}x an RK4 step (two O(N) "
        "shifted solves, two K^-1 products), so the gain is smaller than the dt ratio, and it "
        "comes with a larger error.",
        f"* **At equal accuracy** (RK4's error at its usable dt) RK4 is cheaper at every N: cost "
        f"ratio RK4 / imex = {equal}. Both schemes are first order through the kink crossings, "
        f"and at equal dt the split scheme's error is {fmt(min(eq_dt, default=None), '.1f')}-"
        f"{fmt(max(eq_dt, default=None), '.1f')}x RK4's (on RK4's rungs; suspect: the splitting "
        "error of the stiff friction against gravity), which with its dearer step outweighs the "
        "longer steps until the accepted error exceeds what RK4 delivers at its stability limit.",
        f"* **Recommended default, measured per N** ({dflt}). In words: keep the explicit RK4 "
        "(`naive`) wherever its stability-limited step already gives the accuracy wanted; use "
        "`imex` at large N when the accepted relative error in the flow profile over a time "
        "unit is at or above the threshold of its row (e.g. for statistics of a chaotic flow, "
        "whose own standard errors are ~1%: H_b = 5.00 +- 0.04 in the physics notes), where it "
        f"is up to {best[0]:.0f}x cheaper (N = {best[1]}).",
        "* Scope: both are kink-ignoring fixed-step schemes (the accurate default is `stickslip`, "
        "whose RK4 sub-step has the same friction limit); the errors are trajectory errors from a "
        "flowing start, not long-time statistics.",
    ]


def render(json_path: str, command: str | None = None) -> None:
    """Re-write the markdown and plot of a finished run from its JSON (no simulation)."""
    import json
    from pathlib import Path

    from ..common import env_markdown

    jp = Path(json_path)
    d = json.loads(jp.read_text())
    env = d.pop("environment")
    if command:
        env["command"] = command
    quick = jp.stem.endswith("_quick")
    jp.with_suffix(".md").write_text(_markdown(d, quick).replace("@@ENV@@", env_markdown(env)))
    _plot(d, str(jp.with_suffix(".png")))


def _plot(res, path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    rows = res["rows"]
    N = [r["N"] for r in rows]
    a1.loglog(N, [r["estimate"] for r in rows], "k--", label="RK4 estimate (friction limit)")
    a1.loglog(N, [r["dt_verlet_estimate"] for r in rows], "k:", label="2 / sqrt(lambda_max)")
    for m, mk in (("rk4", "o-"), ("imex", "s-")):
        a1.loglog(N, [r["stability"][m]["largest_stable"] or np.nan for r in rows], mk, label=f"{m}: largest stable")
    a1.set_xlabel("N"); a1.set_ylabel("dt"); a1.set_title("largest stable step (flowing start)")
    a1.grid(True, which="both", alpha=0.3); a1.legend(fontsize=8)
    for i, r in enumerate(rows):
        for m, mk in (("rk4", "o-"), ("imex", "s--")):
            lad = r["ladders"][m]
            a2.loglog([r["cost"]["s_per_step"][m] / q["dt"] for q in lad], [q["err"] for q in lad], mk,
                      color=f"C{i}", label=f"N={r['N']} {m}")
    a2.set_xlabel("wall s per unit simulated time"); a2.set_ylabel("relative error of the velocity profile")
    a2.set_title("work-precision"); a2.grid(True, which="both", alpha=0.3); a2.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = study_parser("python -m benchmarks.speed.implicit", __doc__, "N = 20, seconds")
    ap.add_argument("--Ns", type=lambda s: [int(x) for x in s.split(",")], default=None)
    ap.add_argument("--replicas", type=int, default=None)
    ap.add_argument("--reps", type=int, default=None)
    a = ap.parse_args(argv)
    if a.render:
        render(a.render)
        return 0
    jax.config.update("jax_enable_x64", True)
    run(a.quick, a.out, dict(Ns=a.Ns, replicas=a.replicas, reps=a.reps))
    return 0


if __name__ == "__main__":
    sys.exit(main())
