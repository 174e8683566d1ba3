"""``python -m benchmarks NAME [flags]``: run one benchmark of the registry ``BENCHMARKS``.

``python -m benchmarks list`` prints the registry; ``python -m benchmarks all [--quick]`` runs
every benchmark of the suite, in the registry's order.

Two kinds of entries:

* the suite (cost, dtconv, lyapunov, workprec, stress, throughput, scaling, implicit,
  compile): they share the flags below (``--quick``: the smoke versions, ``<name>_quick.md``)
  and write ``<out>/<name>.md`` and ``.json`` (default ``docs/benchmarks``);
* the scripts (orbit, snapshot, catch_sensitivity, grad_memory, sensitivity_chaos, nilss, fdt_response,
  devices, batched, suite_profile): each takes its own flags (``python -m benchmarks NAME --help``), the same as
  ``python -m benchmarks.KIND.NAME``.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import sys
from typing import Callable

import jax

jax.config.update("jax_enable_x64", True)  # float64 is the reference precision: on before any array


@dataclasses.dataclass(frozen=True)
class Benchmark:
    """One entry of the registry.

    Fields:
        module: the module that holds it (``benchmarks.KIND.MODULE``).
        kind: ``"speed"``, ``"accuracy"`` or ``"studies"`` (the subpackage).
        doc: what it measures, one line.
        call: suite entries: ``call(module, args)`` runs it with the shared flags (``args``
            from ``parser()``), and ``all`` runs it; ``None``: a script, run as
            ``module.main(argv)`` with its own flags.
    """

    module: str
    kind: str
    doc: str
    call: Callable | None = None

    @property
    def suite(self) -> bool:
        return self.call is not None


def _floats(s: str) -> list[float]:
    return [float(x) for x in s.split(",") if x.strip()]


def _common(a) -> dict:
    return dict(N=a.N, seed=a.seed, t_transient=a.t_transient, v_catch=a.v_catch)


BENCHMARKS: dict[str, Benchmark] = {
    # the suite, in the order of ``all`` (lyapunov before workprec, which quotes its exponent)
    "cost": Benchmark(
        "benchmarks.speed.cost", "speed",
        "wall time per unit simulated time, accurate stickslip against the naive RK4, driver path",
        lambda m, a: m.run(a.quick, a.out, dict(_common(a), phis=a.phis, t_time=a.t_time,
                                                reps=a.reps, batch=a.batch, dt=a.dt))),
    "dtconv": Benchmark(
        "benchmarks.accuracy.dtconv", "accuracy",
        "H_b at phi = 20 deg from independent replicas at two steps dt",
        lambda m, a: m.run(a.quick, a.out, with_naive=a.with_naive,
                           overrides=dict(_common(a), replicas=a.replicas,
                                          t_average=a.t_average, dts=a.dts))),
    "lyapunov": Benchmark(
        "benchmarks.accuracy.lyapunov", "accuracy",
        "largest Lyapunov exponent (tangent growth) of both methods at N = 50",
        lambda m, a: m.run(a.quick, a.out, dict(N=a.N, seed=a.seed, replicas=a.replicas,
                                                t_transient=a.t_transient,
                                                segments=a.segments))),
    "workprec": Benchmark(
        "benchmarks.accuracy.workprec", "accuracy",
        "work-precision diagrams: one-grain exact orbit, N = 50 trajectory, N = 50 statistics",
        lambda m, a: m.run(a.quick, a.out, dict(seed=a.seed, parts=a.parts, replicas=a.replicas,
                                                t_transient=a.t_transient,
                                                t_average=a.t_average))),
    "stress": Benchmark(
        "benchmarks.accuracy.stress", "accuracy",
        "extreme parameters, N up to 1000, 1e5 time units, float32, dt beyond the limit, memory",
        lambda m, a: m.run(a.quick, a.out, dict(cases=a.cases, long_t=a.long_t))),
    "throughput": Benchmark(
        "benchmarks.speed.throughput", "speed",
        "per angle-step and layer-step, batch 1-1024, against numba and scipy solve_ivp",
        lambda m, a: m.run(a.quick, a.out, dict(seed=a.seed, reps=a.reps))),
    "scaling": Benchmark(
        "benchmarks.speed.scaling", "speed",
        "cost against N (dense K^-1 against the O(N) chain solve), stable dt",
        lambda m, a: m.run(a.quick, a.out, dict(reps=a.reps))),
    "implicit": Benchmark(
        "benchmarks.speed.implicit", "speed",
        "explicit RK4 against the semi-implicit friction scheme (imex), N = 50-1000",
        lambda m, a: m.run(a.quick, a.out, dict(reps=a.reps))),
    "compile": Benchmark(
        "benchmarks.speed.compile_time", "speed",
        "compile time of each entry point against N and batch; recompilations",
        lambda m, a: m.run(a.quick, a.out, {})),
    # the scripts (own flags; not in ``all``)
    "orbit": Benchmark(
        "benchmarks.accuracy.orbit", "accuracy",
        "one grain against its exact orbit: error and convergence order of each method"),
    "snapshot": Benchmark(
        "benchmarks.accuracy.snapshot", "accuracy",
        "short-horizon arrays of every driver path, and --compare A B: a refactor keeps the numbers"),
    "catch_sensitivity": Benchmark(
        "benchmarks.accuracy.catch_sensitivity", "accuracy",
        "how the statistics depend on the catch tolerances (theta_catch, v_catch)"),
    "grad_memory": Benchmark(
        "benchmarks.speed.grad_memory", "speed",
        "memory of gradients through long runs: reverse (checkpointed) against forward mode"),
    "batched": Benchmark(
        "benchmarks.speed.batched", "speed",
        "the accurate method batched by vmap: masked against branching, map and naive; anatomy"),
    "suite_profile": Benchmark(
        "benchmarks.speed.suite_profile", "speed",
        "where the test suite's time goes (a pytest plugin: per module, per compiled program)"),
    "devices": Benchmark(
        "benchmarks.speed.devices", "speed",
        "scaling across devices: one sweep per device count, wall time, bit-identical runs"),
    "sensitivity_chaos": Benchmark(
        "benchmarks.studies.sensitivity_chaos", "studies",
        "windowed tangent estimator against finite differences of the chaotic pile"),
    "nilss": Benchmark(
        "benchmarks.studies.nilss", "studies",
        "least-squares shadowing (NILSS) of the pile against ensemble finite differences"),
    "fdt_response": Benchmark(
        "benchmarks.studies.fdt_response", "studies",
        "quasi-Gaussian fluctuation-dissipation estimate of d<H_b>/dphi against finite differences"),
}
"""name -> benchmark: what ``python -m benchmarks NAME`` runs."""


def listing() -> str:
    """The registry as a table (``python -m benchmarks list``)."""
    w = max(map(len, BENCHMARKS))
    lines = [f"{'name':{w}}  {'kind':8}  {'in all':6}  module: what it measures"]
    for name, b in BENCHMARKS.items():
        lines.append(f"{name:{w}}  {b.kind:8}  {'yes' if b.suite else 'no':6}  {b.module}: {b.doc}")
    return "\n".join(lines)


def parser() -> argparse.ArgumentParser:
    """The flags shared by the suite's benchmarks."""
    suite = [n for n, b in BENCHMARKS.items() if b.suite]
    scripts = [n for n, b in BENCHMARKS.items() if not b.suite]
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=f"scripts (own flags, python -m benchmarks NAME --help): {', '.join(scripts)}")
    ap.add_argument("which", choices=[*suite, "all", "list"])
    ap.add_argument("--quick", action="store_true",
                    help="smoke version (tiny sizes, seconds); writes <name>_quick.md/.json")
    ap.add_argument("--out", default="docs/benchmarks", help="output folder (default docs/benchmarks)")
    ap.add_argument("--with-naive", action="store_true", help="dtconv: also run the naive method")
    ap.add_argument("--N", type=int, default=None, help="number of layers (both benchmarks)")
    ap.add_argument("--seed", type=int, default=None)
    ap.add_argument("--v-catch", type=float, default=None,
                    help="stickslip catch speed (default: RunSpec's default)")
    ap.add_argument("--t-transient", type=float, default=None, help="transient, time units (both)")
    g = ap.add_argument_group("cost")
    g.add_argument("--phis", type=_floats, default=None, help="angles in degrees, e.g. 20,24,30,45")
    g.add_argument("--t-time", type=float, default=None, help="timed window, time units")
    g.add_argument("--reps", type=int, default=None, help="timed repetitions (min is reported)")
    g.add_argument("--batch", type=int, default=None, help="replicas of the vmapped batch (1: none)")
    g.add_argument("--dt", type=float, default=None)
    g = ap.add_argument_group("dtconv")
    g.add_argument("--replicas", type=int, default=None)
    g.add_argument("--t-average", type=float, default=None, help="averaging window, time units")
    g.add_argument("--dts", type=_floats, default=None, help="steps to compare, e.g. 0.02,0.01")
    g = ap.add_argument_group("workprec, lyapunov, stress")
    g.add_argument("--parts", default=None,
                   help="workprec: which parts, e.g. orbit,traj,stats (default all)")
    g.add_argument("--segments", type=int, default=None,
                   help="lyapunov: renormalisation pieces per replica")
    g.add_argument("--cases", default=None, help="stress: which cases, comma-separated (default all)")
    g.add_argument("--long-t", type=float, default=None,
                   help="stress: length of the longest run, time units (default 1e5)")
    return ap


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    script = BENCHMARKS.get(argv[0]) if argv else None
    if script is not None and not script.suite:
        rc = importlib.import_module(script.module).main(argv[1:])
        return rc if isinstance(rc, int) else 0
    a = parser().parse_args(argv)
    if a.which == "list":
        print(listing())
        return 0
    for name, b in BENCHMARKS.items():
        if b.suite and a.which in (name, "all"):
            b.call(importlib.import_module(b.module), a)
    return 0


if __name__ == "__main__":
    sys.exit(main())
