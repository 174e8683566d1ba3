"""The full model (Eqs. (3)-(6), ``granjax.full``) against the simplified Eq. (7).

    python -m granjax.compare_full --quick --out DIR      # a few minutes on 2 cores
    python -m granjax.compare_full --out DIR               # longer runs (tens of minutes)

Writes DIR/compare_full.png (the figure), DIR/compare_full.npz (every array plotted) and
DIR/compare_full.json (the numbers: N = 1 exact comparison and effective rho, then for each N
the H_b(phi) of both models, phi_d and phi_c estimates, the runs' settings and costs).

N = 1 is exact on both sides (quadratures: ``granjax.full.one_grain_full_mean_velocity`` and
``granjax.exact.one_grain_mean_velocity``), checked against a simulation of the full model.
For N > 1 both models start from the same random states (same seeds) at each angle, discard
``t_transient`` and average over ``t_average``; the simplified model is run at the paper's
reference rho = 1 and at its estimate rho = sin^2(phi_s)/phi_s. Transients at low angles
last thousands of time units (README): the quick numbers are indicative, not converged.

phi_d (N > 1): the midpoint between the largest angle of the grid where the pile is at rest at
the end of the run and the next angle (where it flows). phi_half: the angle where H_b first
reaches N / 2 (the run-away of the flow depth; our operational phi_c). phi_c_fit: the fit
H_b = alpha sin(phi) / sin(phi - phi_c) of the paper's Figs. 9-10 over the angles where
1 < H_b < 0.8 N (null with fewer than three such angles or when the fit is ill-posed).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np

__all__ = ["compare", "one_grain_table", "fit_phi_c", "half_depth_angle", "estimate_phi_d", "main"]


def _rho_fit_velocity(v_target, phi, phi_s, J):
    """rho of Eq. (7) (N = 1) giving the mean velocity v_target at phi; NaN if none."""
    from scipy.optimize import brentq

    from . import exact
    if not np.isfinite(v_target):
        return float("nan")
    grid = np.geomspace(0.02, 20.0, 80)
    vals = np.array([float(exact.one_grain_mean_velocity(phi, phi_s, r, J)) for r in grid])
    d = np.where(np.isfinite(vals), vals - v_target, np.nan)
    for i in range(grid.size - 1):
        if np.isfinite(d[i]) and np.isfinite(d[i + 1]) and d[i] * d[i + 1] <= 0:
            f = lambda r: float(exact.one_grain_mean_velocity(phi, phi_s, r, J)) - v_target
            return brentq(f, grid[i], grid[i + 1], xtol=1e-14)
    return float("nan")


def one_grain_table(phi_s, J, phis_deg):
    """N = 1, exact: full-model mean velocity, Eq. (7) at rho = 1 and rho = sin^2/phi_s,
    the rho of Eq. (7) that matches the velocity at each angle, and both thresholds."""
    from scipy.optimize import brentq

    from . import exact, full
    rho_paper = math.sin(phi_s) ** 2 / phi_s
    phis = np.radians(np.asarray(phis_deg, float))
    v_full = np.array([full.one_grain_full_mean_velocity(p, phi_s, J) for p in phis])
    v_1 = np.array([float(exact.one_grain_mean_velocity(p, phi_s, 1.0, J)) for p in phis])
    v_p = np.array([float(exact.one_grain_mean_velocity(p, phi_s, rho_paper, J)) for p in phis])
    rho_v = np.array([_rho_fit_velocity(v, p, phi_s, J) for v, p in zip(v_full, phis)])
    phi_d_full = full.one_grain_full_threshold(phi_s, J)
    phi_d_1 = float(exact.one_grain_threshold(phi_s, 1.0, J))
    phi_d_p = float(exact.one_grain_threshold(phi_s, rho_paper, J))
    f = lambda r: float(exact.one_grain_threshold(phi_s, r, J)) - phi_d_full
    rho_d = brentq(f, 0.05, 50.0, xtol=1e-14)
    return dict(phi_deg=np.asarray(phis_deg, float), v_full=v_full, v_rho1=v_1,
                v_rho_paper=v_p, rho_fit_velocity=rho_v, rho_paper=rho_paper,
                restitution=full.restitution(phi_s, J),
                phi_d_full_deg=math.degrees(phi_d_full), phi_d_rho1_deg=math.degrees(phi_d_1),
                phi_d_rho_paper_deg=math.degrees(phi_d_p), rho_fit_phi_d=rho_d)


def estimate_phi_d(phis_deg, v_top, tol=1e-3):
    """Midpoint between the last angle at rest (v_N <= tol) and the next one; None if the
    grid does not bracket it."""
    phis = np.asarray(phis_deg, float)
    flows = np.asarray(v_top, float) > tol
    if flows.all() or not flows.any():
        return None
    i = int(np.max(np.nonzero(~flows)[0]))
    if i + 1 >= phis.size:
        return None
    return 0.5 * (phis[i] + phis[i + 1])


def half_depth_angle(phis_deg, H, N):
    """The angle where H_b first reaches N / 2 (linear interpolation on the grid): where the
    flow depth runs away towards the whole pile (None if the grid does not bracket it)."""
    phis, H = np.asarray(phis_deg, float), np.asarray(H, float)
    above = np.nonzero(H >= 0.5 * N)[0]
    if above.size == 0 or above[0] == 0:
        return None
    i = int(above[0])
    return float(phis[i - 1] + (0.5 * N - H[i - 1]) / (H[i] - H[i - 1]) * (phis[i] - phis[i - 1]))


def fit_phi_c(phis_deg, H, N):
    """Least-squares fit H = alpha sin(phi)/sin(phi - phi_c) over 1 < H < 0.8 N.
    Returns (phi_c_deg, alpha), or (None, None) when fewer than three angles qualify or the
    fit ends on a bound of phi_c (ill-posed)."""
    from scipy.optimize import curve_fit
    phis = np.asarray(phis_deg, float)
    H = np.asarray(H, float)
    sel = (H > 1.0) & (H < 0.8 * N)
    if sel.sum() < 3:
        return None, None
    x, y = np.radians(phis[sel]), H[sel]
    model = lambda p, a, c: a * np.sin(p) / np.sin(p - c)
    lo, hi = math.radians(1.0), x.min() - 1e-3
    if hi <= lo:
        return None, None
    try:
        (a, c), _ = curve_fit(model, x, y, p0=(2.5, 0.5 * (lo + hi)), bounds=([0.0, lo], [100.0, hi]))
    except (RuntimeError, ValueError):
        return None, None
    if min(c - lo, hi - c) < 1e-3:
        return None, None
    return math.degrees(c), float(a)


def _plan(quick: bool):
    """Angles (deg) and durations per N. t_tr/t_av: the full model; t7: Eq. (7)'s transient
    and window (cheap, so longer in the default plan: closer to its steady state)."""
    grid = [14, 16, 18, 20, 22, 24, 26, 28, 32]
    if quick:
        return dict(dt=0.01, one_grain_sim=dict(phis=[20.0, 30.0, 45.0], t=200.0),
                    piles={10: dict(phis=grid, t_tr=100.0, t_av=100.0, t7=100.0),
                           20: dict(phis=grid, t_tr=100.0, t_av=100.0, t7=100.0),
                           50: dict(phis=[18, 22, 26, 30], t_tr=50.0, t_av=50.0, t7=50.0)},
                    profile_phis=[20, 24, 28], energy_tol=1e-10)
    return dict(dt=0.01, one_grain_sim=dict(phis=[20.0, 30.0, 45.0], t=1000.0),
                piles={10: dict(phis=grid, t_tr=1000.0, t_av=1000.0, t7=2000.0),
                       20: dict(phis=grid, t_tr=500.0, t_av=500.0, t7=2000.0),
                       50: dict(phis=[18, 22, 26, 30], t_tr=200.0, t_av=200.0, t7=2000.0)},
                profile_phis=[20, 24, 28], energy_tol=1e-10)


def compare(quick: bool = True, out: str | Path = "compare_full_out", *, phi_s_deg: float = 40.0,
            J: float = 0.5, seed: int = 0, verbose: bool = True) -> dict:
    """Run the comparison, write the PNG, NPZ and JSON into ``out``; return the JSON dict."""
    from . import drivers, full
    from .params import Params, RunSpec
    drivers.enable_x64()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plan = _plan(quick)
    phi_s = math.radians(phi_s_deg)
    say = print if verbose else (lambda *a, **k: None)
    t_start = time.perf_counter()

    # ---- N = 1, exact
    g = one_grain_table(phi_s, J, np.arange(16.0, 61.0, 2.0))
    say(f"N = 1: phi_d full {g['phi_d_full_deg']:.3f} deg, Eq. (7) rho=1 {g['phi_d_rho1_deg']:.3f}, "
        f"rho=sin^2/phi_s {g['phi_d_rho_paper_deg']:.3f}; rho matching phi_d {g['rho_fit_phi_d']:.3f}")
    # ---- N = 1, simulated (checks the integrator against the quadrature)
    sim = plan["one_grain_sim"]
    # omega0 = 2: start fast enough to land on the flowing orbit (rest is also stable)
    run1 = RunSpec(dt=plan["dt"], t_transient=sim["t"], t_average=sim["t"], batches=4, seed=seed,
                   omega0=2.0)
    res1, _, _ = full.sweep_full(Params.from_degrees(N=1, phi=20.0, phi_s=phi_s_deg, J=J),
                                 sim["phis"], run1, energy_tol=plan["energy_tol"])
    v_sim1 = np.array([r["v_mean"][0] for r in res1])
    v_ex1 = np.array([full.one_grain_full_mean_velocity(math.radians(p), phi_s, J)
                      for p in sim["phis"]])
    say("N = 1 simulated / exact:", np.round(v_sim1 / v_ex1 - 1, 6))

    summary = dict(
        command=f"python -m granjax.compare_full {'--quick ' if quick else ''}--out {out}",
        phi_s_deg=phi_s_deg, J=J, seed=seed, dt=plan["dt"], energy_tol=plan["energy_tol"],
        one_grain=dict(
            restitution=g["restitution"], rho_paper=g["rho_paper"],
            phi_d_full_deg=g["phi_d_full_deg"], phi_d_rho1_deg=g["phi_d_rho1_deg"],
            phi_d_rho_paper_deg=g["phi_d_rho_paper_deg"], rho_fit_phi_d=g["rho_fit_phi_d"],
            table=[dict(phi_deg=float(p), v_full=_f(a), v_rho1=_f(b), v_rho_paper=_f(c),
                        rho_fit_velocity=_f(d))
                   for p, a, b, c, d in zip(g["phi_deg"], g["v_full"], g["v_rho1"],
                                            g["v_rho_paper"], g["rho_fit_velocity"])],
            simulated=dict(phi_deg=sim["phis"], v_sim=v_sim1.tolist(), v_exact=v_ex1.tolist(),
                           t_transient=sim["t"], t_average=sim["t"])),
        piles={})
    arrays = {f"n1_{k}": np.asarray(v, float) for k, v in g.items() if np.ndim(v) == 1}

    # ---- N > 1: both models, same seeds
    rho_paper = g["rho_paper"]
    for N, spec in plan["piles"].items():
        run = RunSpec(dt=plan["dt"], t_transient=spec["t_tr"], t_average=spec["t_av"], batches=4,
                      seed=seed)
        p = Params.from_degrees(N=N, phi=20.0, phi_s=phi_s_deg, J=J)
        t0 = time.perf_counter()
        rf, wf, cf = full.sweep_full(p, spec["phis"], run, energy_tol=plan["energy_tol"])
        say(f"N = {N}: full model {wf:.0f} s (+{cf:.0f} s compile)")
        models = {"full": rf}
        run7 = RunSpec(dt=plan["dt"], t_transient=spec["t7"], t_average=spec["t7"], batches=4,
                       seed=seed)
        for name, rho in (("rho1", 1.0), ("rho_paper", rho_paper)):
            rs, ws, cs = drivers.sweep(p.replace(rho=rho), spec["phis"], run7)
            models[name] = rs
            say(f"N = {N}: Eq. (7) {name} {ws:.1f} s (+{cs:.0f} s compile)")
        entry = dict(phis_deg=spec["phis"], t_transient=spec["t_tr"], t_average=spec["t_av"],
                     t_transient_eq7=spec["t7"], t_average_eq7=spec["t7"],
                     wall_full_s=wf)
        for name, rs in models.items():
            H = np.array([r["H_b"] for r in rs])
            vN = np.array([r["v_mean"][-1] for r in rs])
            Gs = np.array([r["Gamma_s"] for r in rs])
            prof = np.stack([np.asarray(r["v_mean"], float) for r in rs])
            phi_c, alpha = fit_phi_c(spec["phis"], H, N)
            entry[name] = dict(H_b=H.tolist(), v_top=vN.tolist(), Gamma_s=Gs.tolist(),
                               phi_d_deg=estimate_phi_d(spec["phis"], vN), phi_c_fit_deg=phi_c,
                               alpha=alpha, phi_half_deg=half_depth_angle(spec["phis"], H, N))
            arrays[f"N{N}_{name}_H_b"] = H
            arrays[f"N{N}_{name}_profiles"] = prof
            if name == "full":
                js = [r.to_json() for r in rs]
                entry[name].update(
                    shocks=[j["shocks"] for j in js],
                    shock_dissipated=[j["shock_dissipated"] for j in js],
                    min_shock_loss=min(j["min_shock_loss"] for j in js),
                    max_energy_drift_between_shocks=max(j["max_energy_drift_between_shocks"]
                                                        for j in js),
                    sub_steps_per_step=[j["sub_steps"] / max(j["steps"], 1) for j in js])
        arrays[f"N{N}_phis"] = np.asarray(spec["phis"], float)
        summary["piles"][str(N)] = entry
        say(f"N = {N}: H_b full {np.round(entry['full']['H_b'], 2).tolist()}")
        say(f"        H_b rho=1 {np.round(entry['rho1']['H_b'], 2).tolist()}")
        say(f"        H_b rho=sin^2/phi_s {np.round(entry['rho_paper']['H_b'], 2).tolist()}")
    summary["wall_s"] = time.perf_counter() - t_start

    np.savez(out / "compare_full.npz", **arrays)
    (out / "compare_full.json").write_text(json.dumps(summary, indent=1, default=_f))
    _figure(summary, arrays, plan, out / "compare_full.png")
    say(f"wrote {out}/compare_full.png, .npz, .json ({summary['wall_s']:.0f} s)")
    return summary


def _f(x):
    x = float(x)
    return x if math.isfinite(x) else None


def _figure(summary, arrays, plan, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    Ns = list(plan["piles"])
    fig, axes = plt.subplots(2, 1 + len(Ns), figsize=(4.2 * (1 + len(Ns)), 8.0))
    ax = axes[0, 0]
    ph = arrays["n1_phi_deg"]
    ax.plot(ph, arrays["n1_v_full"], "k-", label="full (exact)")
    ax.plot(ph, arrays["n1_v_rho1"], "b--", label="Eq. (7), rho = 1")
    ax.plot(ph, arrays["n1_v_rho_paper"], "r:", label="Eq. (7), rho = sin^2/phi_s")
    s = summary["one_grain"]["simulated"]
    ax.plot(s["phi_deg"], s["v_sim"], "ko", ms=4, label="full (simulated)")
    ax.set(xlabel="phi (deg)", ylabel="mean velocity, N = 1", title="one grain")
    ax.legend(fontsize=7)
    ax = axes[1, 0]
    ax.plot(ph, arrays["n1_rho_fit_velocity"], "k-", label="rho matching v (N = 1)")
    ax.axhline(summary["one_grain"]["rho_paper"], color="r", ls=":", label="sin^2(phi_s)/phi_s")
    ax.axhline(summary["one_grain"]["rho_fit_phi_d"], color="g", ls="--", label="rho matching phi_d")
    ax.set(xlabel="phi (deg)", ylabel="effective rho", title="effective rho of Eq. (7)")
    ax.legend(fontsize=7)
    styles = {"full": ("k", "o-", "full"), "rho1": ("b", "s--", "Eq. (7) rho = 1"),
              "rho_paper": ("r", "^:", "Eq. (7) rho = sin^2/phi_s")}
    for j, N in enumerate(Ns, start=1):
        phis = arrays[f"N{N}_phis"]
        ax = axes[0, j]
        for name, (c, fmt, lab) in styles.items():
            ax.plot(phis, arrays[f"N{N}_{name}_H_b"], fmt, color=c, ms=4, label=lab)
        ax.axhline(N, color="grey", lw=0.5)
        ax.set(xlabel="phi (deg)", ylabel="H_b", title=f"N = {N}: flow depth")
        ax.legend(fontsize=7)
        ax = axes[1, j]
        n = np.arange(1, N + 1)
        shown = sorted({int(np.argmin(np.abs(phis - x))) for x in plan["profile_phis"]})
        for i in shown:
            phi = phis[i]
            for name, (c, fmt, lab) in styles.items():
                if name == "rho_paper":
                    continue
                ax.plot(arrays[f"N{N}_{name}_profiles"][i], n, fmt[1:], color=c, lw=1,
                        label=lab if i == shown[0] else None)
                ax.annotate(f"{phi:g}", (arrays[f"N{N}_{name}_profiles"][i][-1], N), fontsize=6, color=c)
        ax.set(xlabel="v_n", ylabel="layer n",
               title=f"N = {N}: profiles at {', '.join(f'{phis[i]:g}' for i in shown)} deg")
        ax.legend(fontsize=7)
    fig.suptitle(f"full model (Eqs. 3-6) vs Eq. (7): phi_s = {summary['phi_s_deg']:g} deg, J = {summary['J']:g}"
                 f" -- {summary['command']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m granjax.compare_full", description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="short runs (a few minutes)")
    ap.add_argument("--out", default="compare_full_out", help="output folder")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    compare(quick=a.quick, out=a.out, seed=a.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
