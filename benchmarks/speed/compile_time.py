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

**Processes** (issue 15: what a user waits for): each entry point (``simulate`` stickslip and
naive at N = 50, a 16-angle sweep, ``granjax simulate`` on the command line, ``granjax
reproduce --quick``) in a new process twice, with one fresh persistent compilation cache
(``granjax.cache``, with its store of whole programs, ``granjax.programs``): the first process
compiles (its first call: *first*; the identical call again in that process: *cached call*),
the second finds every program on disk (*cached process*: its call, and the whole process with
Python and the imports).

**Anatomy**: in a fresh process without a cache, where the first call's compile time goes, per
compiled function: tracing (``jaxpr_trace_duration``), lowering to MLIR
(``jaxpr_to_mlir_module_duration``), XLA (``backend_compile_duration``), and the size of the
program XLA is given (HLO instructions before and after optimization, read from XLA's own dump,
``--xla_dump_to``).

    python -m benchmarks.speed.compile_time --sections processes,anatomy --out docs/benchmarks
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

import granjax
from granjax import cli, programs
from granjax import ramp as _ramp
from granjax.cache import enable_compilation_cache
from granjax.params import Params, RunSpec, dt_stability_limit

from ..common import environment, log, write_outputs

ROOT = Path(__file__).resolve().parents[2]

SECTIONS = ("inprocess", "processes", "anatomy")
FULL = dict(simulate_Ns=[10, 50, 200], sweep_N=50, sweep_batches=[1, 16, 256], ramp_Ns=[10, 50],
            methods=["stickslip", "naive"], t_run=0.5, sections=list(SECTIONS),
            entries=["simulate_stickslip", "simulate_naive", "sweep16", "cli_simulate",
                     "reproduce_quick"],
            anatomy=["simulate_stickslip", "simulate_naive", "sweep16"], N=50)
QUICK = dict(simulate_Ns=[5], sweep_N=5, sweep_batches=[], ramp_Ns=[], methods=["naive"],
             t_run=0.02, sections=list(SECTIONS), entries=["cli_simulate_tiny"],
             anatomy=["cli_simulate_tiny"], N=5)

# what each entry point of the process and anatomy sections runs (``_call``)
ENTRIES = {
    "simulate_stickslip": "granjax.simulate, stickslip",
    "simulate_naive": "granjax.simulate, naive",
    "sweep16": "granjax.sweep, 16 angles, stickslip",
    "cli_simulate": "granjax simulate --N 20 --t-transient 0 --t-average 1",
    "cli_simulate_tiny": "granjax simulate --N 3 --method naive --t-transient 0 --t-average 0.02",
    "reproduce_quick": "granjax reproduce --quick",
}
CLI_ARGV = {
    "cli_simulate": ["simulate", "--N", "20", "--t-transient", "0", "--t-average", "1", "--json",
                     "--no-progress"],
    "cli_simulate_tiny": ["simulate", "--N", "3", "--method", "naive", "--t-transient", "0",
                          "--t-average", "0.02", "--json", "--no-progress"],
}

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
        # chunks of 10 steps: a window of t_run holds whole chunks (granjax.ramp.check_ramp)
        r1 = RunSpec(dt=dt, method=method, chunk=10)
        pv, _ = _other_values(method, t, dt)
        p2 = _params(N, **pv)
        r2 = RunSpec(dt=0.8 * dt, method=method, seed=2, v_catch=2e-3, chunk=10)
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


# ------------------------------------------------------------------ processes and anatomy

def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _call(entry: str, N: int, t: float, tmp: str):
    """The function of no argument that one entry point's call is (in the child)."""
    if entry in CLI_ARGV:
        def call():
            rc = cli.main(CLI_ARGV[entry])
            if rc:
                raise RuntimeError(f"granjax {' '.join(CLI_ARGV[entry])}: exit {rc}")
        return call
    if entry == "reproduce_quick":
        counter = iter(range(100))

        def call():
            rc = cli.main(["reproduce", "--quick", "--out", f"{tmp}/rq{next(counter)}",
                           "--no-progress"])
            if rc:
                raise RuntimeError(f"granjax reproduce --quick: exit {rc}")
        return call
    dt = base_dt(N)
    if entry.startswith("simulate_"):
        p, r = _params(N), _run(entry.removeprefix("simulate_"), t, dt)
        return lambda: granjax.simulate(p, r, progress=False)
    if entry == "sweep16":
        p, r = _params(N), _run("stickslip", t, dt)
        return lambda: granjax.sweep(p, np.linspace(20.0, 30.0, 16), r, progress=False)
    raise ValueError(f"entry = {entry!r} must be one of {sorted(ENTRIES)}")


def _summed(events) -> dict:
    """Sums of the compile durations and counts of the cache events of one call."""
    out = dict(trace_s=0.0, lower_s=0.0, xla_s=0.0, compiles=0, cache_retrieval_s=0.0)
    for name, d, _ in events:
        if name.endswith("jaxpr_trace_duration"):
            out["trace_s"] += d
        elif name.endswith("jaxpr_to_mlir_module_duration"):
            out["lower_s"] += d
        elif name.endswith("backend_compile_duration"):
            out["xla_s"] += d
            out["compiles"] += 1
        elif name.endswith("cache_retrieval_time_sec"):
            out["cache_retrieval_s"] += d
    return out


def child(spec: dict) -> dict:
    """One process of the processes/anatomy sections: ``spec`` = entry, N, t_run, cache_dir
    (or None), spawned (the parent's time.time() at the start), anatomy (bool)."""
    import_s = time.time() - spec["spawned"]
    granjax.enable_x64()
    if spec.get("cache_dir") and spec["entry"] not in CLI_ARGV and spec["entry"] != "reproduce_quick":
        enable_compilation_cache(spec["cache_dir"])  # the CLI entries turn it on themselves
    events, counts = [], {}
    jax.monitoring.register_event_duration_secs_listener(
        lambda n, d, **kw: events.append((n, float(d), kw.get("fun_name", ""))))
    jax.monitoring.register_event_listener(
        lambda n, **kw: counts.__setitem__(n.rsplit("/", 1)[-1], counts.get(n.rsplit("/", 1)[-1], 0) + 1))
    with tempfile.TemporaryDirectory() as tmp:
        call = _call(spec["entry"], spec["N"], spec["t_run"], tmp)
        calls = []
        for _ in range(1 if spec.get("anatomy") else 2):
            events.clear()
            before, store0 = dict(counts), programs.stats()
            t0 = time.perf_counter()
            call()
            wall = time.perf_counter() - t0
            store1 = programs.stats()
            row = dict(wall_s=wall, **_summed(events),
                       cache_hits=counts.get("cache_hits", 0) - before.get("cache_hits", 0),
                       cache_writes=counts.get("cache_misses", 0) - before.get("cache_misses", 0),
                       store_hits=store1["hits"] - store0["hits"],
                       store_misses=store1["misses"] - store0["misses"])
            if spec.get("anatomy"):
                by = {}
                for name, d, fun in events:
                    key = re.sub(r"^jit\((.*)\)$", r"\1", fun) or "?"
                    kind = name.rsplit("/", 1)[-1].replace("_duration", "")
                    slot = by.setdefault(key, dict(jaxpr_trace=0.0, jaxpr_to_mlir_module=0.0,
                                                   backend_compile=0.0, compiles=0))
                    slot[kind] = slot.get(kind, 0.0) + d
                    slot["compiles"] += kind == "backend_compile"
                row["by_function"] = by
            calls.append(row)
    return dict(entry=spec["entry"], import_s=import_s, calls=calls, cpu_s=_cpu_s())


def _what(entry: str, cfg: dict) -> str:
    api = entry.startswith(("simulate_", "sweep"))
    return ENTRIES[entry] + (f", N = {cfg['N']}, {cfg['t_run']:g} + {cfg['t_run']:g} time units"
                             if api else "")


def _spawn(spec: dict, env_extra: dict | None = None, timeout: float = 3600) -> dict:
    """Run ``child(spec)`` in a new interpreter; its result, the process wall time and CPU."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_COMPILATION_CACHE",
                                                                    "JAX_PERSISTENT_CACHE"))}
    env.pop("GRANJAX_CACHE_DIR", None)
    env.pop("GRANJAX_NO_CACHE", None)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    if spec.get("cache_dir"):
        env["GRANJAX_CACHE_DIR"] = spec["cache_dir"]  # the CLI entries' cache
    else:
        env["GRANJAX_NO_CACHE"] = "1"
    env.update(env_extra or {})
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    spec = dict(spec, spawned=time.time())
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "benchmarks.speed.compile_time", "--child",
                        json.dumps(spec)], cwd=ROOT, env=env, capture_output=True, text=True,
                       timeout=timeout)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode:
        raise RuntimeError(f"compile child {spec['entry']} failed:\n{p.stderr[-3000:]}")
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("CHILD ")][-1]
    res = json.loads(line[len("CHILD "):])
    res.update(process_wall_s=wall, process_cpu_s=(after.ru_utime + after.ru_stime)
               - (before.ru_utime + before.ru_stime))
    return res


def processes(cfg: dict) -> list[dict]:
    rows = []
    for entry in cfg["entries"]:
        with tempfile.TemporaryDirectory(prefix="granjax-compile-bench-") as cache_dir:
            spec = dict(entry=entry, N=cfg["N"], t_run=cfg["t_run"], cache_dir=cache_dir)
            cold = _spawn(spec)
            warm = _spawn(spec)
            n_files = len([f for f in os.listdir(cache_dir) if f.endswith("-cache")])
        rows.append(dict(entry=entry, what=_what(entry, cfg), cold=cold, warm=warm,
                         cache_entries=n_files, loadavg=os.getloadavg()))
        c1, c2, w = cold["calls"][0], cold["calls"][1], warm["calls"][0]
        log(f"  {entry:20s} first {c1['wall_s']:.2f} s (trace {c1['trace_s']:.2f}, lower "
            f"{c1['lower_s']:.2f}, XLA {c1['xla_s']:.2f}), cached call {c2['wall_s']:.3f} s, "
            f"cached process: call {w['wall_s']:.2f} s (trace {w['trace_s']:.2f}, lower "
            f"{w['lower_s']:.2f}, XLA/retrieve {w['xla_s']:.2f}; {w['cache_hits']} hits, "
            f"{w['cache_writes']} writes), process {warm['process_wall_s']:.2f} s wall "
            f"{warm['process_cpu_s']:.2f} s CPU (cold process {cold['process_wall_s']:.2f} s)")
    return rows


def _hlo_sizes(dump: Path) -> dict:
    """HLO instructions per module of XLA's dump: {function: (before, after optimization)}."""
    sizes = {}
    for f in dump.glob("module_*.before_optimizations.txt"):
        m = re.match(r"module_\d+\.jit_(.+?)\.before_optimizations\.txt$", f.name)
        if not m:
            continue
        after = f.with_name(f.name.replace("before_optimizations", "cpu_after_optimizations"))
        if not after.exists():  # other backends: no prefix
            after = f.with_name(f.name.replace("before_optimizations", "after_optimizations"))
        count = lambda p: sum(1 for ln in p.read_text().splitlines() if " = " in ln) if p.exists() else 0
        b, a = sizes.get(m.group(1), (0, 0))
        sizes[m.group(1)] = (b + count(f), a + count(after))
    return sizes


def anatomy(cfg: dict) -> list[dict]:
    rows = []
    for entry in cfg["anatomy"]:
        with tempfile.TemporaryDirectory(prefix="granjax-hlo-") as dump:
            flags = f"--xla_dump_to={dump} --xla_dump_hlo_as_text"
            res = _spawn(dict(entry=entry, N=cfg["N"], t_run=cfg["t_run"], cache_dir=None,
                              anatomy=True), env_extra=dict(XLA_FLAGS=flags))
            hlo = _hlo_sizes(Path(dump))
        by = res["calls"][0]["by_function"]
        for fun, (b, a) in hlo.items():
            by.setdefault(fun, dict(jaxpr_trace=0.0, jaxpr_to_mlir_module=0.0,
                                    backend_compile=0.0, compiles=0))
            by[fun].update(hlo_before=b, hlo_after=a)
        rows.append(dict(entry=entry, what=_what(entry, cfg), call=res["calls"][0],
                         process_wall_s=res["process_wall_s"], process_cpu_s=res["process_cpu_s"],
                         import_s=res["import_s"], loadavg=os.getloadavg()))
        c = res["calls"][0]
        log(f"  anatomy {entry}: trace {c['trace_s']:.2f} s, lower {c['lower_s']:.2f} s, XLA "
            f"{c['xla_s']:.2f} s over {c['compiles']} compilations")
    return rows


def run(quick: bool, out: str, overrides: dict | None = None) -> dict:
    cfg = dict(QUICK if quick else FULL)
    cfg.update({k: v for k, v in (overrides or {}).items() if v is not None})
    granjax.enable_x64()
    _register()
    env = environment()
    name = "compile_quick" if quick else "compile"
    log(f"compile: {cfg}")
    rows = []
    if "inprocess" in cfg["sections"]:
        for method in cfg["methods"]:
            for N in cfg["simulate_Ns"]:
                rows.append(measure("simulate", N, 1, method, cfg))
            for B in cfg["sweep_batches"]:
                rows.append(measure("sweep", cfg["sweep_N"], B, method, cfg))
            for N in cfg["ramp_Ns"]:
                rows.append(measure("ramp", N, 1, method, cfg))
    res = dict(config=cfg, rows=rows, total_recompiles=sum(r["recompiles"] for r in rows))
    if "processes" in cfg["sections"]:
        res["processes"] = processes(cfg)
    if "anatomy" in cfg["sections"]:
        res["anatomy"] = anatomy(cfg)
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
         "end angles and rate): 0 compilations means nothing was recompiled. The rows run in this "
         "order in one process: since commit 2ca6c8f a stick-slip sweep runs the program of one "
         "pile (`drivers.PileBatch`), so the sweep rows after the simulate rows of the same N "
         "compile nothing but small eager helpers; the fresh-process sections below show a "
         "sweep's own first call.", "",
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
    L += _processes_markdown(res.get("processes")) + _anatomy_markdown(res.get("anatomy"))
    L += ["", f"Raw numbers: `{'compile_quick' if quick else 'compile'}.json`.", ""]
    return "\n".join(L)


def _processes_markdown(rows) -> list[str]:
    if not rows:
        return []
    L = ["", "## First call, cached call, cached process", "",
         "How to read it on a shared machine: the wall times stretch with the load average (last "
         "column); a process's CPU seconds do not, and on an idle 2-core box its wall time is close "
         "to them for what is single-threaded (imports, tracing, lowering, reading the cache). The "
         "drivers' programs are read whole from the program store (`granjax.programs`: no "
         "tracing, no lowering; 'store hits / misses'), the other programs (small eager ones, "
         "the random keys) are traced and lowered again and read from JAX's cache ('hits / "
         "writes'); what is left to wait for is that, reading the entries, and importing JAX and "
         "granjax. A cached process with writes or store misses > 0 compiled something the first "
         "did not (e.g. the source changed between the two).", "",
         "Each entry point in a new process, twice, with one fresh persistent compilation cache "
         "(`granjax.cache`). *first*: the first call of the first process (tracing, lowering, XLA); "
         "*cached call*: the same call again in that process; *cached process*: the call in the "
         "second process (the executables read from disk: 'retrieve' is JAX's backend-compile "
         "time, which on a hit of its cache is the read), and that whole process (Python, "
         "imports, the call) in wall and CPU seconds. Load average: the machine's at the row's end.", "",
         "| entry | first (s) | trace / lower / XLA (s) | cached call (s) | cached process: call (s) | "
         "trace / lower / retrieve (s) | hits / writes | store hits / misses | process wall (s) | "
         "process CPU (s) | first process wall / CPU (s) | load |",
         "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        c1, c2, w = r["cold"]["calls"][0], r["cold"]["calls"][1], r["warm"]["calls"][0]
        L.append(f"| {r['what']} | {c1['wall_s']:.2f} | {c1['trace_s']:.2f} / {c1['lower_s']:.2f} / "
                 f"{c1['xla_s']:.2f} | {c2['wall_s']:.3f} | {w['wall_s']:.2f} | {w['trace_s']:.2f} / "
                 f"{w['lower_s']:.2f} / {w['xla_s']:.2f} | {w['cache_hits']} / {w['cache_writes']} | "
                 f"{w.get('store_hits', 0)} / {w.get('store_misses', 0)} | "
                 f"{r['warm']['process_wall_s']:.2f} | {r['warm']['process_cpu_s']:.2f} | "
                 f"{r['cold']['process_wall_s']:.2f} / {r['cold']['process_cpu_s']:.2f} | "
                 f"{r['loadavg'][0]:.1f} |")
    return L


def _anatomy_markdown(rows) -> list[str]:
    if not rows:
        return []
    L = ["", "## Anatomy: where the first call's compile time goes", "",
         "A fresh process without a persistent cache; per compiled function (the jit name): "
         "tracing to a jaxpr, lowering to MLIR, XLA's compilation, and the HLO instructions XLA "
         "was given / kept after optimization (from `--xla_dump_to`). Functions under 0.05 s in "
         "all three are summed in 'other'.", ""]
    for r in rows:
        c = r["call"]
        L += [f"### {r['what']}", "",
              f"first call {c['wall_s']:.2f} s: trace {c['trace_s']:.2f} s, lower {c['lower_s']:.2f} s, "
              f"XLA {c['xla_s']:.2f} s in {c['compiles']} compilations; process {r['process_wall_s']:.1f} s "
              f"wall, {r['process_cpu_s']:.1f} s CPU (import {r['import_s']:.1f} s); load {r['loadavg'][0]:.1f}",
              "", "| function | trace (s) | lower (s) | XLA (s) | compilations | HLO ops before / after |",
              "|---|---|---|---|---|---|"]
        other = dict(t=0.0, l=0.0, x=0.0, n=0)
        items = sorted(c["by_function"].items(), key=lambda kv: -(kv[1]["jaxpr_trace"] + kv[1][
            "jaxpr_to_mlir_module"] + kv[1]["backend_compile"]))
        for fun, v in items:
            tot = v["jaxpr_trace"] + v["jaxpr_to_mlir_module"] + v["backend_compile"]
            if tot < 0.05:
                other["t"] += v["jaxpr_trace"]
                other["l"] += v["jaxpr_to_mlir_module"]
                other["x"] += v["backend_compile"]
                other["n"] += v["compiles"]
                continue
            hlo = f"{v['hlo_before']} / {v['hlo_after']}" if "hlo_before" in v else "-"
            L.append(f"| `{fun}` | {v['jaxpr_trace']:.2f} | {v['jaxpr_to_mlir_module']:.2f} | "
                     f"{v['backend_compile']:.2f} | {v['compiles']} | {hlo} |")
        L.append(f"| other | {other['t']:.2f} | {other['l']:.2f} | {other['x']:.2f} | {other['n']} | |")
        L.append("")
    return L


def main(argv=None) -> int:
    """``python -m benchmarks.speed.compile_time``: the sections chosen (``--sections``), or one
    child process (``--child SPEC``, internal)."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks.speed.compile_time")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", default="docs/benchmarks")
    ap.add_argument("--sections", default=",".join(SECTIONS),
                    help=f"comma-separated among {', '.join(SECTIONS)}")
    ap.add_argument("--entries", default=None, help=f"processes: among {', '.join(ENTRIES)}")
    ap.add_argument("--anatomy", default=None, help="anatomy: entries, comma-separated")
    ints = lambda s: [int(x) for x in s.split(",") if x]
    ap.add_argument("--simulate-Ns", dest="simulate_Ns", type=ints, default=None,
                    help="inprocess: the N of the simulate rows (comma-separated; '' for none)")
    ap.add_argument("--sweep-batches", dest="sweep_batches", type=ints, default=None)
    ap.add_argument("--ramp-Ns", dest="ramp_Ns", type=ints, default=None)
    a = ap.parse_args(argv)
    if a.child:
        print("CHILD " + json.dumps(child(json.loads(a.child))), flush=True)
        return 0
    split = lambda s: [x for x in s.split(",") if x] if s is not None else None
    run(a.quick, a.out, dict(sections=split(a.sections), entries=split(a.entries),
                             anatomy=split(a.anatomy), simulate_Ns=a.simulate_Ns,
                             sweep_batches=a.sweep_batches, ramp_Ns=a.ramp_Ns))
    return 0


if __name__ == "__main__":
    sys.exit(main())
