"""Shared helpers: machine/version record, timing, writing the markdown and JSON outputs, and
the few state helpers more than one benchmark uses."""

from __future__ import annotations

import argparse
import datetime as _dt
import hashlib
import json
import math
import os
import platform
import shlex
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from granjax.provenance import jsonable


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.lower().startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        mod = __import__(dist)
        return getattr(mod, "__version__", "unknown")


def _git() -> dict:
    root = Path(__file__).resolve().parent.parent
    def run(*args):
        try:
            return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True,
                                  timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""
    commit = run("rev-parse", "HEAD")
    dirty = run("status", "--porcelain", "--", "granjax")
    # the integrators change while benchmarks are written: fingerprint the sources measured
    h = hashlib.sha256()
    for f in sorted((root / "granjax").glob("*.py")):
        h.update(f.name.encode() + b"\0" + f.read_bytes())
    return dict(commit=commit or "unknown", granjax_dirty=bool(dirty),
                granjax_sha256=h.hexdigest()[:16])


def loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def started_as() -> str | None:
    """The benchmarks module this process was started as with ``python -m`` (``benchmarks``
    for the registry, ``python -m benchmarks NAME``; ``benchmarks.studies.nilss`` for
    ``python -m benchmarks.studies.nilss``), or None when it was started otherwise (pytest, a
    script)."""
    spec = getattr(sys.modules.get("__main__"), "__spec__", None)
    name = getattr(spec, "name", None) or ""
    if name.split(".")[0] != "benchmarks":
        return None
    return name.removesuffix(".__main__")


def command_line(module: str = "benchmarks") -> str:
    """The command of this process as typed from the repository root, ``python -m MODULE ARGS``:
    MODULE is ``started_as()``, or ``module`` when the process was not started as a benchmarks
    module; ARGS are the process's arguments, quoted."""
    return f"python -m {started_as() or module} " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def environment(module: str = "benchmarks") -> dict:
    """Machine, versions, command (``command_line(module)``), date: recorded in every output."""
    dev = jax.devices()[0]
    return dict(
        cpu_model=_cpu_model(),
        cpu_count=os.cpu_count(),
        platform=platform.platform(),
        python=platform.python_version(),
        jax_backend=dev.platform,
        jax_device=str(dev.device_kind),
        jax=_version("jax"), jaxlib=_version("jaxlib"), diffrax=_version("diffrax"),
        equinox=_version("equinox"), numpy=np.__version__,
        x64=bool(jax.config.jax_enable_x64),
        command=command_line(module),
        date=_dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M:%S UTC"),
        git=_git(),
        loadavg_start=loadavg(),
    )


def env_markdown(env: dict) -> str:
    g = env.get("git", {})
    return "\n".join([
        f"- command: `{env['command']}`",
        f"- date: {env['date']}",
        f"- machine: {env['cpu_model']}, {env['cpu_count']} cores, {env['platform']}, "
        f"JAX backend `{env['jax_backend']}` ({env['jax_device']})",
        f"- versions: python {env['python']}, jax {env['jax']}, jaxlib {env['jaxlib']}, "
        f"diffrax {env['diffrax']}, equinox {env['equinox']}, numpy {env['numpy']}; "
        f"float64 {'on' if env['x64'] else 'OFF'}",
        f"- granjax commit: `{g.get('commit', '?')[:12]}`"
        + (" (granjax/ had uncommitted changes)" if g.get("granjax_dirty") else "")
        + f"; sha256 of granjax/*.py: `{g.get('granjax_sha256', '?')}`",
        f"- load average (1, 5, 15 min) at start: {env.get('loadavg_start')}, "
        f"at end: {env.get('loadavg_end')} (the machine is shared: timings are noisy)",
    ])


def write_outputs(out_dir: str | Path, name: str, env: dict, payload: dict, markdown: str) -> tuple[Path, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    env = dict(env, loadavg_end=loadavg())
    md_path, js_path = out / f"{name}.md", out / f"{name}.json"
    md_path.write_text(markdown.replace("@@ENV@@", env_markdown(env)))
    js_path.write_text(json.dumps(jsonable(dict(environment=env, **payload)), indent=1) + "\n")
    return md_path, js_path


def block(x):
    return jax.block_until_ready(x)


def to_naive(st):
    """The same ``PileState`` for the naive (and imex) method: nothing held, P zero (those
    methods never read P)."""
    return eqx.tree_at(lambda s: (s.held, s.P), st, (jnp.zeros_like(st.held), jnp.zeros_like(st.P)))


def time_compiled(fn, args, reps: int) -> list[float]:
    """Wall times of ``reps`` calls of an already compiled and warmed-up function."""
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        block(fn(*args))
        times.append(time.perf_counter() - t0)
    return times


def compile_and_warm(jitted, args):
    """AOT-compile ``jitted`` for ``args`` (compile time returned separately), then run it once
    (the warm-up run: its time is returned too, never used as a measurement)."""
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = block(compiled(*args))
    t_warm = time.perf_counter() - t0
    return compiled, out, t_compile, t_warm


def study_parser(prog: str, doc: str, quick_help: str) -> argparse.ArgumentParser:
    """The options every study shares: --quick (smoke version), --out, --render JSON."""
    ap = argparse.ArgumentParser(prog=prog, description=doc,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help=f"smoke version ({quick_help})")
    ap.add_argument("--out", default="docs/benchmarks", help="output folder (default: docs/benchmarks)")
    ap.add_argument("--render", default=None, metavar="JSON",
                    help="re-write the markdown and plot of a finished run from its JSON (no simulation)")
    return ap


def log(msg: str) -> None:
    stamp = time.strftime("%H:%M:%S")
    print(f"[{stamp}] {msg}", file=sys.stderr, flush=True)


def fmt(x, spec=".3g") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "n/a"
    return format(x, spec)
