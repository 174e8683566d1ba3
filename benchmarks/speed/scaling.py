"""Cost as N grows: the dense K^-1 product against the structured O(N) solve, and the stable dt.

    python -m benchmarks scaling [--quick] [--out docs/benchmarks]

For each N (reference case, phi = 24 deg):

1. **Cost of one naive RK4 step** (``granjax.integrators.naive.advance``, the library's code unchanged)
   with ``System.Kinv`` the dense inverse (one N x N product per right-hand side, O(N^2)) or
   the operator ``granjax.system.ChainInverse`` (``chain_solve``: one tridiagonal solve and
   three band products, O(N)), for one pile and for a vmapped batch of angles; the same
   random start, compile excluded, the two alternating, minimum over the repetitions.
2. **The stable dt**: ``granjax.params.dt_stability_limit`` (RK4 on the linearisation: the
   trap oscillations 2.83 / sqrt(lambda_max) and the quadratic friction
   2.78 / (2 rho |theta'|max lambda_max) with |theta'|max = 1), lambda_max of K^-1 W, and the
   **measured** largest dt (on a factor-of-sqrt(2) grid) at which the naive scheme runs
   ``t_probe`` time units from the random start without blowing up (non-finite, or
   |theta'| dt > phi_s).
3. **Cost per unit simulated time** = cost per step / dt, at the estimated limit.
"""

from __future__ import annotations

import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from granjax import model
from granjax.params import Params, dt_stability_limit
from granjax.system import ChainInverse, make_system

from ..common import block, environment, log, write_outputs
from .throughput import advance_naive_batch, batch_angles, naive_state, random_start

FULL = dict(Ns=[10, 20, 50, 100, 200, 500, 1000], batches=[1, 16], work_s=0.15, reps=3,
            max_steps=5000, min_steps=3, phi=24.0, seed=0, t_probe=5.0, probe_max_n=200)
QUICK = dict(Ns=[10], batches=[2], work_s=0.002, reps=1, max_steps=50, min_steps=2,
             phi=24.0, seed=0, t_probe=0.2, probe_max_n=20)


def systems(N: int, phi_deg: float):
    """(dense, structured) systems of the same parameters: only ``Kinv`` differs."""
    p = Params.from_degrees(N=N, phi=phi_deg)
    dense = make_system(p, solve="dense")
    struct = eqx.tree_at(lambda s: s.Kinv, dense, ChainInverse(N=N, J=dense.J))
    return p, dense, struct


# one jitted function for every (system, batch, N): the system is an argument, so the same
# compiled program serves the timing and the stability probe (and the throughput benchmark)
_ADVANCE = advance_naive_batch


def _fn(sys0):
    """vmap over (angle, state) of naive.advance with a traced step count and dt."""
    return lambda *a: _ADVANCE(sys0, *a)


def measure_step(N: int, B: int, cfg: dict) -> dict:
    p, dense, struct = systems(N, cfg["phi"])
    dt = 0.5 * dt_stability_limit(p, 1.0)
    th, om = random_start(B, N, float(p.phi_s), cfg["seed"], np.float64)
    st = jax.vmap(naive_state)(jnp.asarray(th), jnp.asarray(om))
    phis = jnp.asarray(batch_angles(B))
    est = 2e-9 * (8 * N * N if N <= 200 else 8 * N * 200) + 2e-6
    n = int(np.clip(cfg["work_s"] / (B * est), cfg["min_steps"], cfg["max_steps"]))
    args = (phis, st, jnp.int32(n), jnp.float64(dt))
    fns, comp, outs = {}, {}, {}
    for k, s in (("dense", dense), ("structured", struct)):
        t0 = time.perf_counter()
        fns[k] = _ADVANCE.lower(s, *args).compile()
        comp[k] = time.perf_counter() - t0
        fns[k] = (lambda c, s: lambda *a: c(s, *a))(fns[k], s)
        outs[k] = block(fns[k](*args))
    times = {k: [] for k in fns}
    for _ in range(cfg["reps"]):
        for k in fns:
            t0 = time.perf_counter()
            block(fns[k](*args))
            times[k].append(time.perf_counter() - t0)
    # the same trajectory? over a short horizon (the dynamics is chaotic: round-off
    # differences grow like exp(~2 t), so the long timed runs are not comparable)
    short = (phis, st, jnp.int32(min(n, 20)), jnp.float64(dt))
    dev = float(np.max(np.abs(np.asarray(fns["dense"](*short).omega)
                              - np.asarray(fns["structured"](*short).omega))))
    us = {k: 1e6 * min(v) / (B * n) for k, v in times.items()}
    r = dict(N=N, B=B, n_steps=n, dt=dt, times_s=times, compile_s=comp,
             dense_us_per_angle_step=us["dense"], structured_us_per_angle_step=us["structured"],
             dense_over_structured=us["dense"] / us["structured"], max_abs_omega_diff=dev)
    log(f"  N={N:5d} B={B:3d}: dense {us['dense']:.3g} us, structured {us['structured']:.3g} us "
        f"per angle-step (dense/structured {r['dense_over_structured']:.2f}); |d omega| {dev:.1e}")
    return r


def probe_stable_dt(N: int, cfg: dict) -> dict:
    """Largest dt on a sqrt(2) grid around the estimate at which the naive scheme survives
    ``t_probe`` time units from the random start (one pile, phi = cfg['phi'])."""
    p, _, struct = systems(N, cfg["phi"])
    est = dt_stability_limit(p, 1.0)
    th, om = random_start(1, N, float(p.phi_s), cfg["seed"], np.float64)
    st = jax.vmap(naive_state)(jnp.asarray(th), jnp.asarray(om))
    phis = jnp.asarray([float(p.phi)])
    f = _fn(struct if N >= 100 else systems(N, cfg["phi"])[1])
    phi_s = float(p.phi_s)

    def ok(dt):
        n = max(1, int(round(cfg["t_probe"] / dt)))
        m = min(n, cfg["probe_max_n"])  # advance in pieces, checking between them
        s, done = st, 0
        while done < n:
            k = min(m, n - done)
            s = block(f(phis, s, jnp.int32(k), jnp.float64(dt)))
            done += k
            w = np.asarray(s.omega)
            if not np.all(np.isfinite(w)) or np.max(np.abs(w)) * dt > phi_s:
                return False
        return True

    factors = [2.0 ** (j / 2) for j in range(-2, 9)]  # 0.5 ... 16 times the estimate
    tested, largest = [], None
    for fct in factors:
        dt = est * fct
        good = ok(dt)
        tested.append(dict(dt=dt, factor=fct, stable=good))
        if not good:
            break
        largest = dt
    return dict(N=N, estimate=est, largest_stable=largest, tested=tested)


def stability_rows(Ns, cfg, probe: bool) -> list:
    rows = []
    for N in Ns:
        p = Params.from_degrees(N=N, phi=cfg["phi"])
        lam = model.lambda_max(N, 0.5)
        row = dict(N=N, lambda_max=lam, lambda_over_N=lam / N, dt_oscillation=2.83 / math.sqrt(lam),
                   dt_friction=2.78 / (2.0 * float(p.rho) * 1.0 * lam),
                   dt_stability_limit=dt_stability_limit(p, 1.0))
        if probe:
            pr = probe_stable_dt(N, cfg)
            row.update(dt_measured=pr["largest_stable"], probe=pr["tested"])
            log(f"  N={N:5d}: dt limit {row['dt_stability_limit']:.3g} (oscillation "
                f"{row['dt_oscillation']:.3g}, friction {row['dt_friction']:.3g}), measured "
                f"{pr['largest_stable'] if pr['largest_stable'] is None else format(pr['largest_stable'], '.3g')}")
        rows.append(row)
    return rows


def run(quick: bool, out: str, overrides: dict | None = None) -> dict:
    cfg = dict(QUICK if quick else FULL)
    cfg.update({k: v for k, v in (overrides or {}).items() if v is not None})
    env = environment()
    name = "scaling_quick" if quick else "scaling"
    log(f"scaling: {cfg}")
    steps = [measure_step(N, B, cfg) for N in cfg["Ns"] for B in cfg["batches"]]
    stab = stability_rows(cfg["Ns"], cfg, probe=True)
    lim = {r["N"]: r["dt_stability_limit"] for r in stab}
    for r in steps:
        r["dense_s_per_time_unit"] = 1e-6 * r["dense_us_per_angle_step"] / lim[r["N"]]
        r["structured_s_per_time_unit"] = 1e-6 * r["structured_us_per_angle_step"] / lim[r["N"]]
    res = dict(config=cfg, steps=steps, stability=stab, default=_pick_default(steps))
    paths = write_outputs(out, name, env, res, _markdown(res, quick))
    if not quick:
        _plot(res, f"{out}/{name}.png")
    log(f"scaling: wrote {paths[0]} and {paths[1]}")
    return res


def _pick_default(steps) -> dict:
    """Per batch size, the smallest N from which the structured solve is faster at every
    measured N (None: never)."""
    out = {}
    for B in sorted({r["B"] for r in steps}):
        rows = sorted((r for r in steps if r["B"] == B), key=lambda r: r["N"])
        n0 = None
        for i, r in enumerate(rows):
            if all(q["dense_over_structured"] > 1.0 for q in rows[i:]):
                n0 = r["N"]
                break
        out[str(B)] = n0
    return out


def _markdown(res: dict, quick: bool) -> str:
    cfg = res["config"]
    L = [f"# Cost as N grows: dense K^-1 vs structured O(N) solve; stable dt"
         f"{' (quick smoke run: not a measurement)' if quick else ''}", "", "@@ENV@@", "",
         f"Naive RK4 (`granjax.integrators.naive.advance`, unchanged) with `System.Kinv` dense or "
         f"`ChainInverse` (`granjax.system.chain_solve`), reference case, phi = {cfg['phi']:g} deg "
         "(batch: angles over 20-30 deg), random start, dt = half the estimated limit for the "
         "timing; compile excluded, the two alternating, minimum of "
         f"{cfg['reps']} runs. Cost per unit simulated time = cost per step / "
         "`dt_stability_limit` (omega scale 1).", "",
         "## Cost per step and per unit simulated time", "",
         "| N | B | steps | dense us / angle-step | structured us / angle-step | dense / structured | "
         "dense s / t.u. | structured s / t.u. | max abs(omega) diff after 20 steps |",
         "|---|---|---|---|---|---|---|---|---|"]
    for r in res["steps"]:
        L.append(f"| {r['N']} | {r['B']} | {r['n_steps']} | {r['dense_us_per_angle_step']:.3g} | "
                 f"{r['structured_us_per_angle_step']:.3g} | **{r['dense_over_structured']:.2f}** | "
                 f"{r['dense_s_per_time_unit']:.3g} | {r['structured_s_per_time_unit']:.3g} | "
                 f"{r['max_abs_omega_diff']:.1e} |")
    L += ["", "Structured faster at every measured N from (per batch size): "
          + ", ".join(f"B = {b}: N >= {n}" if n is not None else f"B = {b}: never"
                      for b, n in res["default"].items()), "",
          "## Stable dt against N", "",
          "| N | lambda_max(K^-1 W) | lambda_max / N | oscillation limit 2.83/sqrt(lambda) | "
          "friction limit 2.78/(2 rho lambda) | `dt_stability_limit` | measured largest stable dt "
          f"({cfg['t_probe']:g} t.u. from the random start) | measured / estimate |",
          "|---|---|---|---|---|---|---|---|"]
    for r in res["stability"]:
        m = r.get("dt_measured")
        L.append(f"| {r['N']} | {r['lambda_max']:.4g} | {r['lambda_over_N']:.3f} | "
                 f"{r['dt_oscillation']:.3g} | {r['dt_friction']:.3g} | {r['dt_stability_limit']:.3g} | "
                 f"{'n/a' if m is None else format(m, '.3g')} | "
                 f"{'n/a' if m is None else format(m / r['dt_stability_limit'], '.2f')} |")
    st = res["stability"]
    if st:
        gains = ", ".join(f"{r['dt_oscillation'] / r['dt_stability_limit']:.0f}x (N = {r['N']})"
                          for r in st)
        L += ["", "The explicit limit is the friction's (about 1.2 / (rho N) for |theta'| = 1) at "
              "every N, and the measured blow-up step follows it (measured / estimate = 1 to 1.4). "
              "A step limited by the trap oscillations only (friction treated implicitly) could be "
              f"longer by at most {gains}. Not implemented here: a linearly implicit friction "
              "needs a solve with K + h c W diag(2 rho |theta'|) at each stage, which the "
              "tridiagonal reduction of `chain_solve` does not cover as it stands (the reduced "
              "system becomes block tridiagonal: a 2 x 2 block Thomas recursion, O(N))."]
    L += ["", f"Raw numbers: `{name_of(quick)}.json`" + ("" if quick else "; plot: `scaling.png`") + ".", ""]
    return "\n".join(L)


def name_of(quick):
    return "scaling_quick" if quick else "scaling"


def _plot(res: dict, path: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    for i, B in enumerate(sorted({r["B"] for r in res["steps"]})):
        rows = sorted((r for r in res["steps"] if r["B"] == B), key=lambda r: r["N"])
        N = [r["N"] for r in rows]
        a1.loglog(N, [r["dense_s_per_time_unit"] for r in rows], "o-", color=f"C{i}", label=f"dense, B={B}")
        a1.loglog(N, [r["structured_s_per_time_unit"] for r in rows], "s--", color=f"C{i}",
                  label=f"structured, B={B}")
    a1.set_xlabel("N"); a1.set_ylabel("wall s per angle per unit simulated time")
    a1.set_title("naive RK4 at the estimated stable dt"); a1.legend(fontsize=8)
    a1.grid(True, which="both", alpha=0.3)
    st = res["stability"]
    N = [r["N"] for r in st]
    a2.loglog(N, [r["dt_oscillation"] for r in st], "-", label="oscillation limit")
    a2.loglog(N, [r["dt_friction"] for r in st], "-", label="friction limit (|theta'| = 1)")
    a2.loglog(N, [r["dt_stability_limit"] for r in st], "k--", label="dt_stability_limit")
    meas = [(r["N"], r["dt_measured"]) for r in st if r.get("dt_measured")]
    if meas:
        a2.loglog(*zip(*meas), "ro", label="measured (random start)")
    a2.set_xlabel("N"); a2.set_ylabel("dt"); a2.set_title("stable step of explicit RK4")
    a2.legend(fontsize=8); a2.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
