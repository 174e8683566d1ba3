"""Scaling across devices: one sweep per device count, its wall time and whether the numbers
stay bit-identical.

    XLA_FLAGS=--xla_force_host_platform_device_count=4 \\
        python -m benchmarks.speed.devices [--N 20] [--replicas 8] [--t 800] [--devices none,1,2,4]

One sweep (phi = 24 deg, ``granjax.sweep(..., devices=...)``) per device count, best of
``--repeat`` integration wall times, CPU time / wall, load average, and how far each run's
final angles lie from the first configuration's (0.0: bit-identical). Prints one JSON line per
configuration (nothing is written). On CPU start it with
``XLA_FLAGS=--xla_force_host_platform_device_count=4``: JAX shows one CPU device otherwise.
"""

from __future__ import annotations

import argparse
import json
import os
import resource

import jax
import numpy as np

import granjax
from granjax import internal


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.speed.devices", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--N", type=int, default=20)
    ap.add_argument("--replicas", type=int, default=8)
    ap.add_argument("--t", type=float, default=800.0, help="averaging time (transient: t/10)")
    ap.add_argument("--devices", default="none,1,2,4")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)

    p = granjax.Params.from_degrees(N=a.N, phi=24.0)
    run = granjax.RunSpec(dt=0.01, t_transient=a.t / 10, t_average=a.t, replicas=a.replicas,
                          batches=4)
    cpu = lambda: sum(resource.getrusage(resource.RUSAGE_SELF)[:2])
    rows, seen = [], {}
    for d in a.devices.split(","):
        dev = None if d == "none" else internal.parse_devices(d)
        best = None
        for i in range(a.repeat):  # the first call compiles: its CPU time is not counted
            c0 = cpu()
            res, wall, comp = granjax.sweep(p, [24.0], run, devices=dev)
            if (i > 0 or a.repeat == 1) and (best is None or wall < best[0]):
                best = (wall, (cpu() - c0) / wall)
        theta, H = res[0].raw["theta"], res[0].stats
        ref = next(iter(seen.values()), theta)
        rows.append(dict(devices=d, wall_s=round(best[0], 3), cpu_over_wall=round(best[1], 2),
                         load=round(os.getloadavg()[0], 2),
                         max_dtheta=[float(x) for x in np.max(np.abs(theta - ref), axis=1)],
                         identical_to=[k for k, v in seen.items() if np.array_equal(v, theta)],
                         H_b=round(float(H["H_b"]), 4), H_b_err=round(float(H["H_b_err"]), 4)))
        seen[d] = theta
        print(json.dumps(rows[-1]), flush=True)
    return rows


if __name__ == "__main__":
    main()
