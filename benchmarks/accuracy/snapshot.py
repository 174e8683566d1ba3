"""Short-horizon numbers of every driver path, for "a refactor keeps the numbers".

    python -m benchmarks snapshot OUT.npz          # before the change (e.g. after git stash)
    python -m benchmarks snapshot OUT2.npz         # after it
    python -m benchmarks snapshot --compare OUT.npz OUT2.npz

The pile is chaotic, so only short runs can be compared: every array here comes from a few
time units (N = 30 at 22 deg and N = 12 at 24 deg, random starts, dt = 0.01), long enough for
traps, catches and slips, short enough that round-off has not grown. Paths: ``simulate``
(stick-slip, naive, imex; transients and averages that leave remainder chunks), ``sweep``
(``lax.map`` and ``jax.vmap`` layouts), a slow ramp (``granjax.ramp.ramp``) and the
reproduction's batched steady points (``granjax.reproduce.stages.steady_points``). ``--compare``
prints, per array, ``identical`` or the largest absolute difference, and exits 1 unless all
are bit-identical (wall times excepted). Float64; the persistent compilation cache is off,
unless ``--cache DIR`` turns it on there (``granjax.cache.enable_compilation_cache``, with the
store of whole programs, ``granjax.programs``): run it twice on one fresh DIR to compare the
programs compiled through the store and those read back from it with the plain calls.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

SKIP = ("wall_s", "compile_s")  # timings: never equal between runs


def collect() -> dict:
    """Every path's arrays, by name (runs the simulations: ~1 minute, mostly compiling)."""
    import jax
    jax.config.update("jax_enable_x64", True)
    import granjax
    from granjax import ramp
    from granjax.reproduce import stages

    out = {}
    p = granjax.Params.from_degrees(N=30, phi=22.0)
    for method in ("stickslip", "naive", "imex"):
        run = granjax.RunSpec(t_transient=3.37, t_average=5.55, method=method, dt=0.01,
                              batches=3, chunk=50, replicas=2)
        r = granjax.simulate(p, run, progress=False)
        for k in ("H_b", "Gamma_s", "v_mean"):
            out[f"simulate_{method}_{k}"] = np.asarray(r[k])
        for k in ("theta", "omega", "k1"):
            out[f"simulate_{method}_{k}"] = np.asarray(r.raw[k])
    for layout in ("map", "vmap"):
        run = granjax.RunSpec(t_transient=4.0, t_average=6.0, dt=0.01, batches=2, chunk=70,
                              batching=layout)
        res = granjax.sweep(p, [18.0, 24.0, 30.0], run, progress=False).results
        for k in ("H_b", "Gamma_s"):
            out[f"sweep_{layout}_{k}"] = np.asarray([x[k] for x in res])
        out[f"sweep_{layout}_theta"] = np.stack([x.raw["theta"] for x in res])
    q = granjax.Params.from_degrees(N=12, phi=24.0)
    run = granjax.RunSpec(t_transient=3.0, t_average=4.0, dt=0.01, batches=2, chunk=50,
                          replicas=2)
    r = ramp.ramp(q, run, phi_from_deg=24.0, phi_to_deg=23.0, rate=2e-3, window=2.0,
                  t_prepare=1.0, progress=False)
    for k, v in r.items():
        v = np.asarray(v)
        if v.dtype.kind in "fiub" and k not in SKIP:
            out[f"ramp_{k}"] = v
    groups = [(q, None), (granjax.Params.from_degrees(N=12, phi=20.0), None)]
    for i, pt in enumerate(stages.steady_points(groups, run, devices=1)):
        out[f"steady_{i}_H_b"] = np.asarray(pt["H_b"])
        out[f"steady_{i}_theta_end"] = np.asarray(pt["theta_end"])
    return out


def compare(a: dict, b: dict) -> tuple[bool, list[str]]:
    """(all bit-identical, one line per array) for two snapshots (dicts of arrays); an array
    in only one of them counts as a difference."""
    lines, same = [], True
    for k in sorted(set(a) | set(b)):
        if k not in a or k not in b:
            lines.append(f"{k}: only in {'the first' if k in a else 'the second'}")
            same = False
            continue
        x, y = np.asarray(a[k]), np.asarray(b[k])
        if x.shape != y.shape:
            lines.append(f"{k}: shapes {x.shape} and {y.shape}")
            same = False
        elif np.array_equal(x, y, equal_nan=x.dtype.kind in "fc"):
            lines.append(f"{k}: identical")
        else:
            diff = np.nanmax(np.abs(x.astype(float) - y.astype(float)))
            lines.append(f"{k}: differs, max |a - b| = {diff:.3g}")
            same = False
    return same, lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks snapshot", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", nargs="?", help="write the snapshot here (.npz)")
    ap.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two snapshots")
    ap.add_argument("--cache", metavar="DIR", help="run with granjax's compilation cache and "
                    "program store on, under DIR (default: off)")
    a = ap.parse_args(argv)
    if a.compare:
        same, lines = compare(*(dict(np.load(f)) for f in a.compare))
        print("\n".join(lines))
        print("bit-identical" if same else "DIFFERENT")
        return 0 if same else 1
    if not a.out:
        ap.error("give OUT.npz, or --compare A B")
    if a.cache:
        from granjax import cache, programs
        cache.enable_compilation_cache(a.cache)
    else:
        os.environ.setdefault("GRANJAX_NO_CACHE", "1")
    snap = collect()
    if a.cache:
        print(f"program store: {programs.stats()}")
    np.savez(a.out, **snap)
    print(f"wrote {len(snap)} arrays to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
