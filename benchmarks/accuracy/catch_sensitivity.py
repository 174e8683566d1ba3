"""How the statistics depend on the catch tolerances (theta_catch, v_catch).

    python -m benchmarks.accuracy.catch_sensitivity

N = 20, phi = 20 deg, reference case, dt = 0.01, 8 replicas (seed 11), transient 1000 and
average 1000 time units per replica. Prints H_b, Gamma_s and the top-layer velocity with
standard errors (replicas), and the sub-steps per grid step (the cost driver); then the naive
method at dt = 0.01 and 0.001 for comparison.
"""

from __future__ import annotations

import argparse
import time

import jax

SETTINGS = [(1e-4, 1e-3), (3e-4, 1e-3), (1e-3, 1e-3), (0.0, 0.03)]


def main(argv=None):
    argparse.ArgumentParser(prog="python -m benchmarks.accuracy.catch_sensitivity", description=__doc__,
                            formatter_class=argparse.RawDescriptionHelpFormatter).parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    import granjax as g

    p = g.Params.from_degrees(N=20, phi=20.0)
    print("| theta_catch | v_catch | H_b | Gamma_s | v_N | sub-steps / step | wall (s) |")
    print("|---|---|---|---|---|---|---|")
    for tc, vc in SETTINGS:
        t = time.time()
        r = g.simulate(p, g.RunSpec(dt=0.01, t_transient=1000, t_average=1000, replicas=8, seed=11,
                                    theta_catch=tc, v_catch=vc))
        j = r.to_json()
        print(f"| {tc:g} | {vc:g} | {r['H_b']:.2f} +- {r['H_b_err']:.2f} | "
              f"{r['Gamma_s']:.3f} +- {r['Gamma_s_err']:.3f} | {j['v_mean'][-1]:.3f} +- "
              f"{j['v_mean_err'][-1]:.3f} | {j['sub_steps'] / j['steps'] / 8:.3f} | {time.time() - t:.0f} |",
              flush=True)


    print("\nnaive fixed-step RK4 on the same pile (4 replicas, seed 7, 500 + 500 time units):\n")
    print("| dt | H_b | v_N |")
    print("|---|---|---|")
    for dt in (0.01, 0.001):
        r = g.simulate(p, g.RunSpec(dt=dt, t_transient=500, t_average=500, replicas=4, seed=7,
                                    method="naive"))
        print(f"| {dt:g} | {r['H_b']:.2f} +- {r['H_b_err']:.2f} | {r['v_mean'][-1]:.3f} |", flush=True)


if __name__ == "__main__":
    main()
