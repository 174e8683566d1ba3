"""Compile time of the entry points, its growth with N and batch size, and no recompilation
when only values change.

    python -m benchmarks compile [--quick] [--out docs/benchmarks]

Every compilation JAX performs is counted through ``jax.monitoring`` (the events
``/jax/core/compile/backend_compile_duration``, one per XLA compilation, i.e. one per jit
cache miss, eager one-op programs included; and the tracing/lowering durations). For each
entry point and size, in one fresh-cache-per-shape process:

* ``first_s``: wall time of the first call (tracing + lowering + XLA compilation + a tiny run
  of ``t_run`` time units), ``second_s``: the same call again (cached), so
  ``first_s - second_s`` is the compile overhead; ``xla_compile_s`` and ``trace_lower_s``:
  the sums of the monitoring durations during the first call; ``compiles``: their number.
* **Value changes**: the call repeated with other values of everything that is not a shape
  (phi, phi_s, rho, J, seed, dt, durations, v_catch, theta_catch, omega0; for a sweep
  other angles; for a ramp other end angles and rate): ``recompiles`` counts the
  compilations during that call (0 expected).

Entry points: ``granjax.simulate`` (stickslip, naive), ``granjax.sweep`` (B angles: the
batch size), ``granjax.ramp.ramp``.
"""

from __future__ import annotations

import time

import jax
import numpy as np

import granjax
from granjax import ramp as _ramp
from granjax.params import Params, RunSpec, dt_stability_limit

from ..common import environment, log, write_outputs

FULL = dict(simulate_Ns=[10, 50, 200], sweep_N=50, sweep_batches=[1, 16, 256], ramp_Ns=[10, 50],
            methods=["stickslip", "naive"], t_run=0.5)
QUICK = dict(simulate_Ns=[5], sweep_N=5, sweep_batches=[], ramp_Ns=[], methods=["naive"],
             t_run=0.02)

_COUNTS: list | None = None


def _listener(name, duration, **kw):
    if _COUNTS is not None and name.startswith("/jax/core/compile/"):
        _COUNTS.append((name, float(duration), kw.get("fun_name", "")))


_REGISTERED = False


def _register():
    global _REGISTERED
    if not _REGISTERED:
        jax.monitoring.register_event_duration_secs_listener(_listener)
        _REGISTERED = True


def counted(fn):
    """Run ``fn()``; return (wall s, number of XLA compilations, XLA compile s, trace+lower
    s, names of the compiled functions)."""
    global _COUNTS
    _COUNTS = []
    t0 = time.perf_counter()
    try:
        fn()
        wall = time.perf_counter() - t0
        ev = list(_COUNTS)
    finally:
        _COUNTS = None
    comp = [e for e in ev if e[0].endswith("backend_compile_duration")]
    other = [e for e in ev if not e[0].endswith("backend_compile_duration")]
    by_fun = {}
    for e in comp:
        by_fun[e[2]] = by_fun.get(e[2], 0.0) + e[1]
    return dict(wall_s=wall, compiles=len(comp), xla_compile_s=sum(e[1] for e in comp),
                trace_lower_s=sum(e[1] for e in other),
                compiled=sorted({e[2] for e in comp}), xla_compile_s_by_function=by_fun)


def base_dt(N: int) -> float:
    """0.01, or half the estimated stability limit when that is smaller (large N)."""
    return min(0.01, 0.5 * dt_stability_limit(Params.from_degrees(N=N, phi=33.0), 1.0))


def _run(method: str, t: float, dt: float, **kw) -> RunSpec:
    return RunSpec(dt=dt, t_transient=t, t_average=t, method=method, batches=2, **kw)


def _params(N, phi=24.0, **kw):
    return Params.from_degrees(N=N, phi=phi, **kw)


def _other_values(method, t, dt):
    """A run and parameters differing from the first call in values only."""
    return (dict(phi=27.0, phi_s=38.0, rho=1.2, J=0.4),
            _run(method, 1.5 * t, 0.8 * dt, seed=3, v_catch=2e-3, theta_catch=5e-4, omega0=0.7))


def measure(entry: str, N: int, B: int, method: str, cfg: dict) -> dict:
    t, dt = cfg["t_run"], base_dt(N)
    if entry == "simulate":
        call = lambda p, r: granjax.simulate(p, r, progress=False)
        p1, r1 = _params(N), _run(method, t, dt)
        pv, r2 = _other_values(method, t, dt)
        p2 = _params(N, **pv)
        first = lambda: call(p1, r1)
        again = lambda: call(p1, r1)
        other = lambda: call(p2, r2)
    elif entry == "sweep":
        base = _params(N)
        phis1 = np.linspace(20.0, 30.0, B)
        phis2 = np.linspace(22.0, 33.0, B)
        pv, r2 = _other_values(method, t, dt)
        p2 = _params(N, **pv)
        first = lambda: granjax.sweep(base, phis1, _run(method, t, dt), progress=False)
        again = first
        other = lambda: granjax.sweep(p2, phis2, r2, progress=False)
    elif entry == "ramp":
        base = _params(N)
        kw = dict(phi_from_deg=24.0, phi_to_deg=24.5, rate=1e-2, window=t, t_prepare=t)
        r1 = RunSpec(dt=dt, method=method)
        pv, _ = _other_values(method, t, dt)
        p2 = _params(N, **pv)
        r2 = RunSpec(dt=0.8 * dt, method=method, seed=2, v_catch=2e-3)
        first = lambda: _ramp.ramp(base, r1, **kw)
        again = first
        other = lambda: _ramp.ramp(p2, r2, phi_from_deg=26.0, phi_to_deg=25.5, rate=2e-2,
                                   window=1.5 * t, t_prepare=1.5 * t)
    else:
        raise ValueError(f"entry = {entry!r} must be one of 'simulate', 'sweep', 'ramp'")
    c1 = counted(first)
    c2 = counted(again)
    c3 = counted(other)
    r = dict(entry=entry, method=method, N=N, B=B, first=c1, second=c2, values_changed=c3,
             compile_overhead_s=c1["wall_s"] - c2["wall_s"], recompiles=c3["compiles"],
             recompiled=c3["compiled"])
    log(f"  {entry:8s} {method:9s} N={N:4d} B={B:4d}: first {c1['wall_s']:.2f} s "
        f"({c1['compiles']} compilations, XLA {c1['xla_compile_s']:.2f} s, trace+lower "
        f"{c1['trace_lower_s']:.2f} s), again {c2['wall_s']:.3f} s; values changed: "
        f"{c3['compiles']} compilations")
    return r


def run(quick: bool, out: str, overrides: dict | None = None) -> dict:
    cfg = dict(QUICK if quick else FULL)
    cfg.update({k: v for k, v in (overrides or {}).items() if v is not None})
    granjax.enable_x64()
    _register()
    env = environment()
    name = "compile_quick" if quick else "compile"
    log(f"compile: {cfg}")
    rows = []
    for method in cfg["methods"]:
        for N in cfg["simulate_Ns"]:
            rows.append(measure("simulate", N, 1, method, cfg))
        for B in cfg["sweep_batches"]:
            rows.append(measure("sweep", cfg["sweep_N"], B, method, cfg))
        for N in cfg["ramp_Ns"]:
            rows.append(measure("ramp", N, 1, method, cfg))
    res = dict(config=cfg, rows=rows, total_recompiles=sum(r["recompiles"] for r in rows))
    paths = write_outputs(out, name, env, res, _markdown(res, quick))
    log(f"compile: wrote {paths[0]} and {paths[1]}")
    return res


def _markdown(res: dict, quick: bool) -> str:
    cfg = res["config"]
    L = [f"# Compile time of the entry points{' (quick smoke run: not a measurement)' if quick else ''}",
         "", "@@ENV@@", "",
         f"Each call runs {cfg['t_run']:g} + {cfg['t_run']:g} time units (transient + average; dt = "
         "0.01, or half the stability limit at large N; ramp: one window). 'first' = wall time of the first call, 'again' = the identical call (cached); "
         "XLA compile and trace+lower times are sums of `jax.monitoring` durations during the "
         "first call; 'compilations' counts XLA compilations (jit cache misses, small eager "
         "programs included). 'values changed' repeats the call with other phi, phi_s, rho, J, "
         "seed, dt, durations, v_catch, theta_catch, omega0 (sweep: other angles; ramp: other "
         "end angles and rate): 0 compilations means nothing was recompiled.", "",
         "| entry | method | N | batch | first (s) | again (s) | first - again (s) | XLA compile (s) | "
         "trace + lower (s) | compilations | compilations, values changed |",
         "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in res["rows"]:
        c1 = r["first"]
        L.append(f"| {r['entry']} | {r['method']} | {r['N']} | {r['B']} | {c1['wall_s']:.2f} | "
                 f"{r['second']['wall_s']:.3f} | {r['compile_overhead_s']:.2f} | "
                 f"{c1['xla_compile_s']:.2f} | {c1['trace_lower_s']:.2f} | {c1['compiles']} | "
                 f"**{r['recompiles']}** |")
    L += ["", "XLA compile time by compiled function (first call; s):", ""]
    for r in res["rows"]:
        by = r["first"].get("xla_compile_s_by_function", {})
        top = sorted(by.items(), key=lambda kv: -kv[1])[:3]
        L.append(f"- {r['entry']} {r['method']} N = {r['N']}, B = {r['B']}: "
                 + ", ".join(f"`{k}` {v:.2f}" for k, v in top))
    rec = [r for r in res["rows"] if r["recompiles"]]
    L += ["", f"Total compilations when only values changed: **{res['total_recompiles']}**."]
    for r in rec:
        L.append(f"- {r['entry']} {r['method']} N = {r['N']}, B = {r['B']}: recompiled "
                 + ", ".join(f"`{n}`" for n in r["recompiled"]))
    L += ["", f"Raw numbers: `{'compile_quick' if quick else 'compile'}.json`.", ""]
    return "\n".join(L)
