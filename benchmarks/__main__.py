"""``python -m benchmarks {cost,dtconv,all} [--quick] [--out docs/benchmarks]``."""

from __future__ import annotations

import argparse
import sys

import jax

jax.config.update("jax_enable_x64", True)  # float64 is the reference precision: on before any array


def _floats(s: str) -> list[float]:
    return [float(x) for x in s.split(",") if x.strip()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks", description=__doc__)
    ap.add_argument("which", choices=["cost", "dtconv", "all"])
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
    a = ap.parse_args(argv)

    from . import cost, dtconv

    common = dict(N=a.N, seed=a.seed, t_transient=a.t_transient, v_catch=a.v_catch)
    if a.which in ("cost", "all"):
        cost.run(a.quick, a.out, dict(common, phis=a.phis, t_time=a.t_time, reps=a.reps,
                                      batch=a.batch, dt=a.dt))
    if a.which in ("dtconv", "all"):
        dtconv.run(a.quick, a.out, with_naive=a.with_naive,
                   overrides=dict(common, replicas=a.replicas, t_average=a.t_average, dts=a.dts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
