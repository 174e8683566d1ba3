"""Memory of gradients through long runs: reverse mode (checkpointed) against forward mode.

    python -m benchmarks.speed.grad_memory [--T 100,1000,10000] [--modes reverse,forward,driver]
                                           [--out docs/benchmarks]

For each mode and run length T (time units) a fresh Python process compiles the gradient of
one grain's whole-period mean velocity (``granjax.sensitivity.mean_observable``, N = 1, the
reference case at phi = 24 deg, dt = 0.01) with respect to (phi, rho, J, phi_s), then runs it
once. It reports

* ``run peak``: the process's peak resident memory during the run alone, above its resident
  memory just before (Linux: the peak is reset through /proc/self/clear_refs after compiling);
* ``temp``: XLA's compiled temporary buffers (``memory_analysis()``), what the program
  allocates besides its inputs and outputs;
* the wall time of the run and the gradient of phi (the same in every mode).

Modes: ``reverse``: ``jax.grad`` through the event loop as an ``equinox`` checkpointed while
loop with a fixed number of checkpoints (``granjax.sensitivity.CHECKPOINTS``); ``forward``:
``jax.jacfwd`` (4 tangents carried along, nothing stored); ``driver``: ``jax.grad`` through
``granjax.drivers.run_pile(..., loop_kind="checkpointed")``, a fixed window (chunks in a
``fori_loop``, i.e. a scan whose residuals are stored per chunk). Writes
``grad_memory.md`` and ``grad_memory.json`` in ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path


def _status_kb(field: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def _reset_peak() -> bool:
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def child(mode: str, T: float, dt: float, checkpoints: int) -> dict:
    """One measurement (run in a fresh process)."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from granjax import Params, RunSpec, run_pile
    from granjax import sensitivity as G

    p = Params.from_degrees(N=1, phi=24.0)
    p = Params(N=1, **{w: jnp.asarray(float(getattr(p, w))) for w in ("phi", "phi_s", "rho", "J")})
    run = RunSpec(dt=dt, t_transient=50.0, t_average=T, batches=1)
    a = {w: getattr(p, w) for w in G.PARAMETERS}
    if mode == "reverse":
        f = jax.grad(lambda a: G.mean_observable(p.replace(**a), run, "v_top",
                                                 loop_kind="checkpointed",
                                                 checkpoints=checkpoints))
    elif mode == "forward":
        f = jax.jacfwd(lambda a: G.mean_observable(p.replace(**a), run, "v_top", loop_kind="lax"))
    elif mode == "driver":
        def v(a):
            out = run_pile(p.replace(**a), jax.random.PRNGKey(0),
                           RunSpec(dt=dt, t_transient=50.0, t_average=T, batches=1,
                                   omega0=2.0), loop_kind="checkpointed")
            return jnp.sum(out["marks"][-1] - out["marks"][0]) / T
        f = jax.grad(v)
    else:
        raise ValueError(mode)
    t0 = time.perf_counter()
    compiled = jax.jit(f).lower(a).compile()
    compile_s = time.perf_counter() - t0
    ma = compiled.memory_analysis()
    temp = int(getattr(ma, "temp_size_in_bytes", -1)) if ma is not None else -1
    rss0 = _status_kb("VmRSS")
    reset = _reset_peak()
    t0 = time.perf_counter()
    g = jax.block_until_ready(compiled(a))
    wall = time.perf_counter() - t0
    hwm = _status_kb("VmHWM")
    return dict(mode=mode, T=T, dt=dt, run_peak_mb=(hwm - rss0) / 1024 if reset else None,
                rss_before_mb=rss0 / 1024, temp_mb=temp / 2**20 if temp >= 0 else None,
                wall_s=wall, compile_s=compile_s, dv_dphi=float(g["phi"]),
                peak_reset=reset, checkpoints=checkpoints if mode == "reverse" else None)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.speed.grad_memory", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--T", default="100,1000,10000", help="run lengths, time units")
    ap.add_argument("--modes", default="reverse,forward,driver")
    ap.add_argument("--dt", type=float, default=0.01)
    ap.add_argument("--out", default="docs/benchmarks")
    ap.add_argument("--checkpoints", type=int, default=None,
                    help="reverse mode's checkpoints (default granjax.sensitivity.CHECKPOINTS)")
    ap.add_argument("--append", action="store_true",
                    help="add these rows to those already in OUT/grad_memory.json (e.g. the "
                         "driver mode at fewer lengths)")
    ap.add_argument("--child", nargs=2, metavar=("MODE", "T"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.child:
        from granjax.sensitivity import CHECKPOINTS
        print(json.dumps(child(a.child[0], float(a.child[1]), a.dt, a.checkpoints or CHECKPOINTS)))
        return 0
    Ts = [float(x) for x in a.T.split(",") if x.strip()]
    modes = [m.strip() for m in a.modes.split(",") if m.strip()]
    root = Path(__file__).resolve().parents[2]
    env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    rows = []
    for mode in modes:
        for T in Ts:
            cmd = [sys.executable, "-m", "benchmarks.speed.grad_memory", "--child", mode, f"{T:g}",
                   "--dt", f"{a.dt:g}"] + (["--checkpoints", str(a.checkpoints)]
                                           if a.checkpoints else [])
            r = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True)
            if r.returncode != 0:
                print(r.stderr, file=sys.stderr)
                raise SystemExit(f"child {mode} T = {T:g} failed")
            row = json.loads(r.stdout.strip().splitlines()[-1])
            row["load"] = os.getloadavg()[0]
            rows.append(row)
            print(f"{mode:8s} T = {T:7g}: run peak {row['run_peak_mb']:.1f} MB, temp "
                  f"{row['temp_mb']:.2f} MB, run {row['wall_s']:.2f} s, compile "
                  f"{row['compile_s']:.1f} s, dv/dphi = {row['dv_dphi']:.10f}", flush=True)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    commands = [f"python -m benchmarks.speed.grad_memory --T {a.T} --modes {a.modes} --dt {a.dt:g}"
                + (f" --checkpoints {a.checkpoints}" if a.checkpoints else "")]
    if a.append and (out / "grad_memory.json").exists():
        old = json.loads((out / "grad_memory.json").read_text())
        new_keys = {(r["mode"], r["T"]) for r in rows}
        rows = [r for r in old["rows"] if (r["mode"], r["T"]) not in new_keys] + rows
        commands = old["commands"] + [c + " --append" for c in commands]
    (out / "grad_memory.json").write_text(
        json.dumps(dict(commands=commands, rows=rows), indent=1) + "\n")
    lines = [
        "# Memory of gradients through long runs",
        "",
        " then ".join(f"`{c}`" for c in commands) + " "
        f"({platform.machine()}, {os.cpu_count()} cores, float64). One grain (N = 1), phi = "
        "24 deg, reference case; gradient of the whole-period mean velocity with respect to "
        "(phi, rho, J, phi_s); a fresh process per row. `run peak`: peak resident memory "
        "during the run above the resident memory before it (compilation excluded); `temp`: "
        "XLA's compiled temporary buffers. Load average (1 min) when each row ended in the "
        "last column: the box is shared, so wall times are indicative only. The `driver` rows "
        "differentiate another quantity (a fixed window from a random start, omega0 = 2, "
        "through `granjax.drivers.run_pile`): only their memory is comparable.",
        "",
        "| mode | T | run peak (MB) | temp (MB) | run (s) | compile (s) | dv/dphi | load |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        name = r["mode"] + (f" ({r['checkpoints']} checkpoints)" if r.get("checkpoints") else "")
        lines.append(f"| {name} | {r['T']:g} | {r['run_peak_mb']:.1f} | {r['temp_mb']:.2f} | "
                     f"{r['wall_s']:.2f} | {r['compile_s']:.1f} | {r['dv_dphi']:.10f} | "
                     f"{r['load']:.1f} |")
    (out / "grad_memory.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {out / 'grad_memory.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
