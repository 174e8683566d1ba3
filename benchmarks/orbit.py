"""One grain against its exact periodic orbit: error and convergence order of each method.

    python -m benchmarks.orbit [--phi 24] [--periods 20]

Starts on the exact orbit (theta = +phi_s, theta' = -sqrt(u(phi_s))), integrates a whole
number of periods with a step that divides the window exactly, and compares the mean
downhill velocity with ``granjax.exact.one_grain_mean_velocity``. Prints a markdown table.
"""

from __future__ import annotations

import argparse
import platform

import jax

from granjax.verify import one_grain_orbit_errors


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.orbit")
    ap.add_argument("--phi", type=float, default=24.0)
    ap.add_argument("--periods", type=int, default=20)
    a = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    dts = [0.04, 0.02, 0.01, 0.005]
    print(f"One grain, phi = {a.phi} deg, reference case (rho = 1, phi_s = 40 deg, J = 0.5), "
          f"{a.periods} periods; {platform.processor() or platform.machine()}, jax {jax.__version__}\n")
    print("| method | " + " | ".join(f"dt = {d:g}" for d in dts) + " | order |")
    print("|---|" + "---|" * (len(dts) + 1))
    for method in ("stickslip", "naive"):
        errs, order, v, T = one_grain_orbit_errors(method, a.phi, dts, a.periods)
        print(f"| {method} | " + " | ".join(f"{e:.2e}" for e in errs) + f" | {order:.2f} |")
    print(f"\nexact mean velocity {v:.12f} (g d)^1/2, period {T:.12f} (d/g)^1/2")


if __name__ == "__main__":
    main()
