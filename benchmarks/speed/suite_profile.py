"""Where the test suite's time goes: a pytest plugin, and its summary.

    PYTHONPATH=. GRANJAX_SUITE_PROFILE=DIR python -m pytest -p benchmarks.speed.suite_profile
    python -m benchmarks suite_profile DIR          # the summary (markdown)

The plugin records, in every process of the run (the xdist workers), for each test (setup, call
and teardown together): its wall seconds; JAX's tracing, lowering and XLA compile seconds
(``jax.monitoring`` durations); the programs XLA compiled, by name, from JAX's compile log (the
log is turned on in these processes only; it changes no program: ``granjax.programs`` leaves the
logging options out of its key); and how many programs of the store (``granjax.programs``) it
compiled or read from disk. It writes ``DIR/suite_<worker>.json`` at the end, with the names
of the programs in the session's store. The summary adds them up per test module and per
program name, and estimates the store programs compiled more than once (compilations less
distinct programs stored: two workers compiling one at the same time).
Subprocesses (CLI calls, notebook kernels, the sharded children) are not profiled: their time
is their test's wall time.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import os
import re
import time
from pathlib import Path

ENV = "GRANJAX_SUITE_PROFILE"
"""The folder the plugin writes to (the plugin does nothing without it)."""

_KINDS = {"jaxpr_trace_duration": "trace", "jaxpr_to_mlir_module_duration": "lower",
          "backend_compile_duration": "xla"}
_now: dict = {"test": None}
_rows: dict = collections.defaultdict(lambda: dict(wall=0.0, trace=0.0, lower=0.0, xla=0.0,
                                                   compiled=[], store={}))


def _on_duration(name: str, secs: float, **_) -> None:
    kind = _KINDS.get(name.rsplit("/", 1)[-1])
    if kind and _now["test"] is not None:
        _rows[_now["test"]][kind] += secs


class _CompileLog(logging.Handler):
    """Keeps JAX's "Finished XLA compilation of NAME in S sec" lines."""

    def emit(self, record):
        m = re.match(r"Finished XLA compilation of (.*) in ([0-9.e+-]+) sec", record.getMessage())
        if m and _now["test"] is not None:
            _rows[_now["test"]]["compiled"].append((m.group(1), float(m.group(2))))


def pytest_configure(config):
    if not os.environ.get(ENV):
        return
    import jax
    jax.monitoring.register_event_duration_secs_listener(_on_duration)
    handler = _CompileLog(level=logging.DEBUG)
    for name in ("jax._src.dispatch", "jax._src.interpreters.pxla"):
        log = logging.getLogger(name)
        log.addHandler(handler)
        log.setLevel(logging.DEBUG)
    jax.config.update("jax_log_compiles", True)


def pytest_runtest_protocol(item, nextitem):
    if not os.environ.get(ENV):
        return
    from granjax import programs
    _now.update(test=item.nodeid, t0=time.perf_counter(), store=programs.stats())


def pytest_runtest_logfinish(nodeid, location):
    if _now.get("test") == nodeid and os.environ.get(ENV):
        from granjax import programs
        r, now = _rows[nodeid], programs.stats()
        r["wall"] += time.perf_counter() - _now["t0"]
        r["store"] = {k: now[k] - _now["store"].get(k, 0) for k in ("misses", "hits")}


def pytest_sessionfinish(session):
    where = os.environ.get(ENV)
    if not where:
        return
    Path(where).mkdir(parents=True, exist_ok=True)
    from granjax import programs
    worker = os.environ.get("PYTEST_XDIST_WORKER", "main")
    stored = programs.store_dir()  # the session's store: every worker writes to the same one
    names = sorted(p.name for p in stored.glob("*.program")) if stored else []
    (Path(where) / f"suite_{worker}.json").write_text(json.dumps(dict(tests=_rows, stored=names)))


def summarize(where: str, top: int = 25) -> str:
    """The markdown summary of the plugin's files in ``where``."""
    rows, stored = {}, set()
    for f in sorted(Path(where).glob("suite_*.json")):
        got = json.loads(f.read_text())
        stored |= set(got["stored"])
        for test, r in got["tests"].items():
            rows[(f.stem[6:], test)] = r
    if not rows:
        raise SystemExit(f"no suite_*.json under {where}: run the plugin first (module docstring)")
    tot = collections.Counter()
    per_mod = collections.defaultdict(collections.Counter)
    per_name = collections.defaultdict(lambda: [0, 0.0])
    for (_, test), r in rows.items():
        mod = test.split("::")[0]
        for k in ("wall", "trace", "lower", "xla"):
            tot[k] += r[k]
            per_mod[mod][k] += r[k]
        for k, v in r["store"].items():
            tot["store_" + k] += v
            per_mod[mod]["store_" + k] += v
        for name, s in r["compiled"]:
            per_name[name][0] += 1
            per_name[name][1] += s
    n_proc = len({w for w, _ in rows})
    L = [f"{len(rows)} tests in {n_proc} processes: {tot['wall']:.1f} s of test time (the "
         f"processes' sum), of which tracing {tot['trace']:.1f} s, lowering {tot['lower']:.1f} s "
         f"and XLA {tot['xla']:.1f} s in these processes (subprocesses not counted).",
         f"Store programs (`granjax.programs`): {tot['store_misses']} compiled, "
         f"{tot['store_hits']} read from disk, {len(stored)} distinct ones stored "
         f"(compiled more than once: about {tot['store_misses'] - len(stored)}).", "",
         "| module | wall (s) | trace (s) | lower (s) | XLA (s) | store programs compiled |",
         "|---|---|---|---|---|---|"]
    for mod, c in sorted(per_mod.items(), key=lambda x: -x[1]["wall"])[:top]:
        L.append(f"| `{mod}` | {c['wall']:.1f} | {c['trace']:.1f} | {c['lower']:.1f} | "
                 f"{c['xla']:.1f} | {c['store_misses']} |")
    L += ["", "| compiled program (JAX's name) | compilations | XLA (s) |", "|---|---|---|"]
    for name, (n, s) in sorted(per_name.items(), key=lambda x: -x[1][1])[:top]:
        L.append(f"| `{name}` | {n} | {s:.1f} |")
    return "\n".join(L) + "\n"


def main(argv=None) -> None:
    """``python -m benchmarks suite_profile DIR [--top K]``: print the summary of DIR."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks suite_profile", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("dir", help=f"the folder the plugin wrote to (${ENV})")
    ap.add_argument("--top", type=int, default=25, help="rows per table (default 25)")
    a = ap.parse_args(argv)
    print(summarize(a.dir, a.top))


if __name__ == "__main__":
    main()
