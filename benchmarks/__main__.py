"""``python -m benchmarks {cost,dtconv,workprec,lyapunov,stress,throughput,scaling,implicit,compile,all}
[--quick] [--out docs/benchmarks]``."""

from __future__ import annotations

import argparse
import sys

import jax

jax.config.update("jax_enable_x64", True)  # float64 is the reference precision: on before any array


def _floats(s: str) -> list[float]:
    return [float(x) for x in s.split(",") if x.strip()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    ap.add_argument("which", choices=["cost", "dtconv", "workprec", "lyapunov", "stress",
                                       "throughput", "scaling", "implicit", "compile", "all"])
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
    a = ap.parse_args(argv)

    from . import cost, dtconv

    common = dict(N=a.N, seed=a.seed, t_transient=a.t_transient, v_catch=a.v_catch)
    if a.which in ("cost", "all"):
        cost.run(a.quick, a.out, dict(common, phis=a.phis, t_time=a.t_time, reps=a.reps,
                                      batch=a.batch, dt=a.dt))
    if a.which in ("dtconv", "all"):
        dtconv.run(a.quick, a.out, with_naive=a.with_naive,
                   overrides=dict(common, replicas=a.replicas, t_average=a.t_average, dts=a.dts))
    if a.which in ("lyapunov", "all"):  # before workprec, which quotes its exponent
        from . import lyapunov
        lyapunov.run(a.quick, a.out, dict(N=a.N, seed=a.seed, replicas=a.replicas,
                                          t_transient=a.t_transient, segments=a.segments))
    if a.which in ("workprec", "all"):
        from . import workprec
        workprec.run(a.quick, a.out, dict(seed=a.seed, parts=a.parts, replicas=a.replicas,
                                          t_transient=a.t_transient, t_average=a.t_average))
    if a.which in ("stress", "all"):
        from . import stress
        stress.run(a.quick, a.out, dict(cases=a.cases, long_t=a.long_t))
    if a.which in ("throughput", "all"):
        from . import throughput
        throughput.run(a.quick, a.out, dict(seed=a.seed, reps=a.reps))
    if a.which in ("scaling", "all"):
        from . import scaling
        scaling.run(a.quick, a.out, dict(reps=a.reps))
    if a.which in ("implicit", "all"):
        from . import implicit
        implicit.run(a.quick, a.out, dict(reps=a.reps),
                     command=" ".join(["python -m benchmarks", *(argv if argv is not None else sys.argv[1:])]))
    if a.which in ("compile", "all"):
        from . import compile_time
        compile_time.run(a.quick, a.out, {})
    return 0


if __name__ == "__main__":
    sys.exit(main())
