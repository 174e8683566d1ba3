"""Gradients of <H_b> for the chaotic pile: the plain trajectory gradient, the windowed-tangent
estimator (``granjax.sensitivity.shadowing.windowed_gradient``) and central finite differences of the
ensemble mean with common random numbers.

``python -m benchmarks.studies.sensitivity_chaos [--quick] [--out docs/benchmarks] [--replicas R] ...``

For each angle (N = 50, phi in {18, 20, 22} deg, reference case otherwise):

1. An ensemble of R replica states (``granjax.sensitivity.shadowing.prepare_states``): M mothers start
   shallow (top 12 layers random, the rest held in their traps: the stationary flow at these
   angles is 5 to 15 layers deep, and a random start over the whole depth takes ~4000 time
   units to drain), run ``t_transient``, then give one state every ``spacing`` time units.
2. The largest Lyapunov exponent from the tangent growth (``lyapunov``, a few states).
3. The windowed-tangent estimate of d<H_b>/dphi and d<H_b>/drho from those states: windows of
   ``tau``, tangent recorded at every lag (``by_tau``).
4. The reference: every state run for ``T_fd`` at phi -+ h (and rho -+ h_rho), the same state
   for both branches (common random numbers); FD(t) of the ensemble-mean H_b at every horizon t.
   At matched horizon (t = tau) both measure the same linear-response integral
   (1/t) int_0^t R(s) ds, so they must agree; at long t the FD keeps the slow part of the
   response that a bounded-variance window cannot reach: that difference is the estimator's
   bias, measured.
5. (angle ``growth_phi``) the plain gradient d H_b(<v>_T)/dphi of single trajectories by
   forward mode through the whole window, against T: the growth plot.

Writes ``sensitivity_chaos{,_quick}.md/.json`` and ``sensitivity_growth{,_quick}.png``.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np

from ..common import environment, fmt, loadavg, log, study_parser, write_outputs

MODULE = "benchmarks.studies.sensitivity_chaos"
"""This study's own command is ``python -m MODULE``."""

FULL = dict(N=50, phis=[18.0, 20.0, 22.0], dt=0.01, mothers=8, per_mother=8, spacing=25.0,
            t_transient=1000.0, flowing=12, tau=10.0, n_sub=10, windows=4,
            T_fd=200.0, fd_sub=200, h_phi_deg=1.0, h_rho=0.05, h2_phi_at=20.0,
            lyap_states=4, lyap_T=50.0, growth_phi=20.0, growth_states=8, growth_T=60.0, seed=0)
QUICK = dict(N=8, phis=[24.0], dt=0.01, mothers=2, per_mother=2, spacing=5.0,
             t_transient=20.0, flowing=6, tau=2.0, n_sub=4, windows=2,
             T_fd=4.0, fd_sub=4, h_phi_deg=1.0, h_rho=0.05, h2_phi_at=None,
             lyap_states=1, lyap_T=4.0, growth_phi=24.0, growth_states=2, growth_T=4.0, seed=0)
LONG = dict(FULL, phis=[20.0], per_mother=4, T_fd=600.0, fd_sub=120, h_rho=None, h2_phi_at=None,
            windows=1, growth_phi=None, lyap_states=2)
"""``--long``: the FD of the ensemble mean at 20 deg out to T = 600 (32 states), to see how far
the slow part of the response reaches."""


def prepared_ensemble(cfg, phi_deg, t_average, sh, Params, RunSpec):
    """The ensemble of one angle: mothers x per_mother states near the stationary flow.

    Returns (params, run, states, out) with out = {phi, replicas, prepare_s}; shared by this
    study and `benchmarks.studies.nilss`, so both validate against the same kind of ensemble.
    """
    p = Params.from_degrees(N=cfg["N"], phi=phi_deg)
    R = cfg["mothers"] * cfg["per_mother"]
    run = RunSpec(dt=cfg["dt"], t_transient=cfg["t_transient"], t_average=t_average,
                  replicas=R, seed=cfg["seed"])
    out = dict(phi=phi_deg, replicas=R)
    t0 = time.perf_counter()
    states = sh.prepare_states(p, run, mothers=cfg["mothers"], per_mother=cfg["per_mother"],
                               spacing=cfg["spacing"], flowing=cfg["flowing"])
    out["prepare_s"] = time.perf_counter() - t0
    log(f"phi = {phi_deg:g} deg: {R} states in {out['prepare_s']:.1f} s (load {loadavg()})")
    return p, run, states, out


def _angle(cfg, phi_deg, sh, Params, RunSpec):
    p, run, states, out = prepared_ensemble(cfg, phi_deg, cfg["windows"] * cfg["tau"],
                                            sh, Params, RunSpec)
    R = out["replicas"]

    t0 = time.perf_counter()
    ly = [sh.lyapunov(p, states[i * (R // cfg['lyap_states'])], run, T=cfg["lyap_T"], renorm=1.0)
          for i in range(cfg["lyap_states"])]
    lam = np.array([x["lyapunov"] for x in ly])
    out["lyapunov"] = dict(per_state=lam.tolist(), mean=float(lam.mean()),
                           err=float(lam.std(ddof=1) / math.sqrt(len(lam))) if len(lam) > 1 else None,
                           T=cfg["lyap_T"], renorm=1.0, wall_s=time.perf_counter() - t0)
    log(f"  lyapunov {lam.mean():.3f} per time unit ({time.perf_counter() - t0:.1f} s)")

    t0 = time.perf_counter()
    wg = sh.windowed_gradient(p, run, "H_b", ("phi", "rho"), tau=cfg["tau"], n_sub=cfg["n_sub"],
                              states=states)
    d = wg["diagnostics"]
    out["windowed"] = dict(value=wg["value"], value_err=wg["value_err"], grad=wg["grad"],
                           grad_err=wg["grad_err"], by_tau=d["by_tau"],
                           tangent_growth=d["tangent_growth"], per_replica_value=d["per_replica_value"],
                           dv_dphi=wg["dv_dp"]["phi"], v_mean=wg["v_mean"],
                           wall_s=time.perf_counter() - t0)
    log(f"  windowed: H_b = {wg['value']:.3f} +- {wg['value_err']:.3f}, dphi {wg['grad']['phi']:.3g} "
        f"+- {wg['grad_err']['phi']:.2g}, drho {wg['grad']['rho']:.3g} +- {wg['grad_err']['rho']:.2g} "
        f"({out['windowed']['wall_s']:.1f} s)")

    fds = {}
    steps = [("phi", math.radians(cfg["h_phi_deg"]))]
    if cfg.get("h2_phi_at") is not None and abs(phi_deg - cfg["h2_phi_at"]) < 1e-9:
        steps.append(("phi", math.radians(2 * cfg["h_phi_deg"])))
    if cfg.get("h_rho") is not None:
        steps.append(("rho", cfg["h_rho"]))
    for w, h in steps:
        t0 = time.perf_counter()
        fd = sh.finite_difference(p, states, run, "H_b", w, h, T=cfg["T_fd"], n_sub=cfg["fd_sub"])
        key = f"{w}_h{h:.4g}"
        fds[key] = dict(wrt=w, h=h, times=fd["times"].tolist(), fd=fd["fd"].tolist(),
                        fd_err=fd["fd_err"].tolist(), fd_late=fd["fd_late"].tolist(),
                        fd_late_err=fd["fd_late_err"].tolist(), value=fd["value"].tolist(),
                        wall_s=time.perf_counter() - t0)
        log(f"  FD {w} h = {h:.4g}: FD(T = {cfg['T_fd']:g}) = {fd['fd'][-1]:.3g} +- {fd['fd_err'][-1]:.2g}, "
            f"late {fd['fd_late'][-1]:.3g} +- {fd['fd_late_err'][-1]:.2g} ({fds[key]['wall_s']:.1f} s)")
    out["fd"] = fds
    out["comparison"] = _compare(cfg, out)
    return out, states, p, run


def _z(a, ea, b, eb):
    c = math.sqrt(ea ** 2 + eb ** 2)
    return abs(a - b) / c if c > 0 else float("nan"), c


def _compare(cfg, out) -> list[dict]:
    """Windowed estimate at lag tau_j against the FD at the same horizon, and against the FD at
    the longest horizon (the bias)."""
    rows = []
    for key, fd in out["fd"].items():
        w = fd["wrt"]
        times = np.asarray(fd["times"])
        for row in out["windowed"]["by_tau"]:
            j = int(np.argmin(np.abs(times - row["lag"])))
            if abs(times[j] - row["lag"]) > 1e-9:
                continue
            g, ge = row["grad"][w], row["grad_err"][w]
            z, comb = _z(g, ge, fd["fd"][j], fd["fd_err"][j])
            zl, combl = _z(g, ge, fd["fd"][-1], fd["fd_err"][-1])
            rows.append(dict(fd=key, wrt=w, lag=row["lag"], windowed=g, windowed_err=ge,
                             fd_same=fd["fd"][j], fd_same_err=fd["fd_err"][j], z_same=z,
                             fd_long=fd["fd"][-1], fd_long_err=fd["fd_err"][-1],
                             T_long=float(times[-1]), z_long=zl))
    return rows


def trajectory_growth(cfg, states, p, run, sh):
    """|d H_b(<v>_T)/dphi| of single trajectories, tangent zero at their start, vs T."""
    T, n = cfg["growth_T"], int(round(cfg["growth_T"]))
    n = max(2, min(n, 60))
    R = len(states)
    idx = [i * max(1, R // cfg["growth_states"]) for i in range(min(cfg["growth_states"], R))]
    curves, vals = [], []
    t0 = time.perf_counter()
    for i in idx:
        tg = sh.trajectory_gradient(p, states[i], run, "H_b", ("phi",), T=T, n_sub=n)
        curves.append(np.abs(tg["grad"]["phi"]).tolist())
        vals.append(tg["value"].tolist())
    log(f"  growth: {len(idx)} trajectories of {T:g} ({time.perf_counter() - t0:.1f} s)")
    return dict(times=tg["times"].tolist(), abs_grad=curves, value=vals, wall_s=time.perf_counter() - t0)


def draw_growth(ax, growth, lam, lam_name="lambda"):
    """The plain trajectory gradient against T on ``ax``: single runs (grey), their median and
    (unless ``lam`` is None) exp(lam T) through the median at a third of the range. Shared by
    the NILSS benchmark."""
    t = np.asarray(growth["times"])
    G = np.asarray(growth["abs_grad"])
    for g in G:
        ax.semilogy(t, g, color="0.75", lw=0.8)
    ax.semilogy(t, np.median(G, 0), "k-", lw=2,
                label="plain gradient through the run, |dH_b/dphi| (median; grey: single runs)")
    if lam is not None:
        j = len(t) // 3
        ax.semilogy(t, np.median(G, 0)[j] * np.exp(lam * (t - t[j])), "k:", lw=1,
                    label=f"exp({lam_name} T), {lam_name} = {lam:.2f}")


def _plot(path, growth, angle_out, cfg):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.8))
    draw_growth(ax, growth, angle_out["lyapunov"]["mean"])
    by = angle_out["windowed"]["by_tau"]
    lag = np.array([r["lag"] for r in by])
    g = np.abs([r["grad"]["phi"] for r in by])
    ge = np.array([r["grad_err"]["phi"] for r in by])
    ax.errorbar(lag, g, yerr=ge, fmt="o", color="C0", ms=4, capsize=2,
                label="windowed tangent, |estimate| at window length tau (+- 1 s.e.)")
    fd = next(v for v in angle_out["fd"].values() if v["wrt"] == "phi")
    tf, f, fe = np.asarray(fd["times"]), np.asarray(fd["fd"]), np.asarray(fd["fd_err"])
    ax.plot(tf, np.abs(f), color="C3", lw=1.5, label="central FD of the ensemble mean over [0, T] (CRN)")
    ax.fill_between(tf, np.maximum(np.abs(f) - fe, 1e-3), np.abs(f) + fe, color="C3", alpha=0.2)
    ax.set_xlabel("averaging time T, or window length tau (time units)")
    ax.set_ylabel("|d H_b / d phi|  (per radian)")
    ax.set_xscale("log")
    ax.set_title(f"N = {cfg['N']}, phi = {angle_out['phi']:g} deg, dt = {cfg['dt']:g}")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _markdown(cfg, angles, growth, png, quick) -> str:
    L = [f"# Gradients of <H_b> for the chaotic pile{' (quick smoke run)' if quick else ''}", "",
         "@@ENV@@", "",
         f"Setup: N = {cfg['N']}, reference case (rho = 1, phi_s = 40 deg, J = 0.5), dt = {cfg['dt']:g}, "
         f"stick-slip. Ensemble per angle: {cfg['mothers']} mothers x {cfg['per_mother']} states "
         f"(shallow start: top {cfg['flowing']} layers random, transient {cfg['t_transient']:g}, "
         f"states {cfg['spacing']:g} apart). Windowed tangent: {cfg['windows']} windows of tau = "
         f"{cfg['tau']:g} per state, lags tau/{cfg['n_sub']}. FD: each state at phi -+ h "
         f"(h = {cfg['h_phi_deg']:g} deg)"
         + (f" and rho -+ {cfg['h_rho']:g}" if cfg.get("h_rho") is not None else "")
         + ", same state for both branches "
         f"(common random numbers), horizons up to T = {cfg['T_fd']:g}. Derivatives per radian "
         "(phi) and per unit rho; errors are one standard error over the replicas.", ""]
    L += ["## Lyapunov exponent and value", "",
          "| phi (deg) | H_b (windows) | largest Lyapunov exponent (per time unit) |", "|---|---|---|"]
    for a in angles:
        ly = a["lyapunov"]
        L.append(f"| {a['phi']:g} | {a['windowed']['value']:.3f} +- {fmt(a['windowed']['value_err'], '.2g')} | "
                 f"{ly['mean']:.3f} +- {fmt(ly['err'], '.2g')} ({len(ly['per_state'])} states, T = {ly['T']:g}) |")
    L += ["", "## Windowed tangent vs FD at the same horizon and at the longest horizon", "",
          "z = |difference| / combined standard error (pass: z <= 2).", "",
          "| phi | wrt | FD step h | tau | windowed | FD(T = tau) | z | FD(T_long) | z vs long |",
          "|---|---|---|---|---|---|---|---|---|"]
    for a in angles:
        for r in a["comparison"]:
            L.append(f"| {a['phi']:g} | {r['wrt']} | {a['fd'][r['fd']]['h']:.4g} | {r['lag']:g} | "
                     f"{r['windowed']:.3g} +- {r['windowed_err']:.2g} | {r['fd_same']:.3g} +- {r['fd_same_err']:.2g} | "
                     f"{r['z_same']:.2f} | {r['fd_long']:.3g} +- {r['fd_long_err']:.2g} (T = {r['T_long']:g}) | {r['z_long']:.2f} |")
    L += ["", "## FD of the ensemble mean against the horizon", "",
          "| phi | wrt | h | T | FD over [0, T] | FD over [T/2, T] |", "|---|---|---|---|---|---|"]
    for a in angles:
        for key, fd in a["fd"].items():
            times = np.asarray(fd["times"])
            for T in [1, 2, 5, 10, 20, 50, 100, 200, 300, 400, 600, 1000]:
                j = np.where(np.abs(times - T) < 1e-9)[0]
                if len(j):
                    j = j[0]
                    L.append(f"| {a['phi']:g} | {fd['wrt']} | {fd['h']:.4g} | {T:g} | {fd['fd'][j]:.3g} +- "
                             f"{fmt(fd['fd_err'][j], '.2g')} | {fmt(fd['fd_late'][j], '.3g')} +- "
                             f"{fmt(fd['fd_late_err'][j], '.2g')} |")
    if growth is not None:
        L += ["", f"## The plain gradient through a whole run (phi = {cfg['growth_phi']:g} deg)", "",
              f"![growth]({png})", "",
              f"{len(growth['abs_grad'])} trajectories from the ensemble's states, tangent zero at their "
              "start, H_b of each trajectory's own mean profile over [0, T].", "",
              "| T | median abs(dH_b/dphi) of single trajectories | min | max |", "|---|---|---|---|"]
        G = np.asarray(growth["abs_grad"])
        for j, T in enumerate(growth["times"]):
            if j in (0, 1, 4, 9, 19, 29, 39, 59) or j == len(growth["times"]) - 1:
                L.append(f"| {T:g} | {np.median(G[:, j]):.3g} | {G[:, j].min():.3g} | {G[:, j].max():.3g} |")
    L.append("")
    return "\n".join(L)


def run(quick: bool, out_dir: str, overrides: dict | None = None, long: bool = False) -> dict:
    import jax
    jax.config.update("jax_enable_x64", True)
    from granjax.params import Params, RunSpec
    from granjax.sensitivity import shadowing as sh

    cfg = dict(QUICK if quick else (LONG if long else FULL))
    cfg.update({k: v for k, v in (overrides or {}).items() if v is not None})
    env = environment(MODULE)
    name = "sensitivity_chaos_quick" if quick else ("sensitivity_chaos_long" if long else "sensitivity_chaos")
    png_name = "sensitivity_growth_quick.png" if quick else "sensitivity_growth.png"
    log(f"sensitivity_chaos: {cfg}")
    t_start = time.perf_counter()
    angles, growth = [], None
    for phi in cfg["phis"]:
        a, states, p, run_ = _angle(cfg, phi, sh, Params, RunSpec)
        angles.append(a)
        if cfg.get("growth_phi") is not None and abs(phi - cfg["growth_phi"]) < 1e-9:
            growth = trajectory_growth(cfg, states, p, run_, sh)
            growth_angle = a
        payload = dict(config=cfg, angles=angles, growth=growth, partial=True)
        write_outputs(out_dir, name, env, payload, "partial run\n\n@@ENV@@\n")
    from pathlib import Path
    png = Path(out_dir) / png_name
    if growth is not None:
        _plot(png, growth, growth_angle, cfg)
    total = time.perf_counter() - t_start
    payload = dict(config=cfg, angles=angles, growth=growth, partial=False, total_s=total)
    write_outputs(out_dir, name, env, payload, _markdown(cfg, angles, growth, png_name, quick)
                  + f"\nTotal wall time {total:.0f} s.\n")
    log(f"sensitivity_chaos: done in {total:.0f} s")
    return payload


OBS = dict(FULL, phis=[20.0], per_mother=4, T_fd=200.0, fd_sub=200, windows=4,
           observables=["H_b", "Gamma_s", "v_top", "Q"])
"""``--observables``: at 20 deg, the same comparison for every flow measure (32 states), with
error bars also from the 8 mothers' group means (the states of one mother are correlated)."""


def _group_sem(x, size):
    """Standard error from the means of consecutive groups of ``size`` replicas."""
    x = np.asarray(x, float)
    g = x[: len(x) // size * size].reshape(-1, size).mean(1)
    return float(g.std(ddof=1) / math.sqrt(len(g))) if len(g) > 1 else float("nan")


def run_observables(out_dir: str, overrides: dict | None = None) -> dict:
    import jax
    jax.config.update("jax_enable_x64", True)
    from granjax.params import Params, RunSpec
    from granjax.sensitivity import shadowing as sh

    cfg = dict(OBS)
    cfg.update({k: v for k, v in (overrides or {}).items() if v is not None})
    env = environment(MODULE)
    log(f"sensitivity_chaos --observables: {cfg}")
    t_start = time.perf_counter()
    phi = cfg["phis"][0]
    p = Params.from_degrees(N=cfg["N"], phi=phi)
    R = cfg["mothers"] * cfg["per_mother"]
    run_ = RunSpec(dt=cfg["dt"], t_transient=cfg["t_transient"],
                   t_average=cfg["windows"] * cfg["tau"], replicas=R, seed=cfg["seed"])
    states = sh.prepare_states(p, run_, mothers=cfg["mothers"], per_mother=cfg["per_mother"],
                               spacing=cfg["spacing"], flowing=cfg["flowing"])
    log(f"  {R} states ({time.perf_counter() - t_start:.0f} s, load {loadavg()})")
    obs = cfg["observables"]
    wg = sh.windowed_gradient(p, run_, obs[0], ("phi",), tau=cfg["tau"], n_sub=cfg["n_sub"],
                              states=states, extra_observables=tuple(obs[1:]))
    log(f"  windowed done ({time.perf_counter() - t_start:.0f} s)")
    fd = sh.finite_difference(p, states, run_, tuple(obs), "phi", math.radians(cfg["h_phi_deg"]),
                              T=cfg["T_fd"], n_sub=cfg["fd_sub"])
    log(f"  FD done ({time.perf_counter() - t_start:.0f} s)")
    rows = []
    for o in obs:
        w = wg if o == obs[0] else dict(wg["diagnostics"]["others"][o],
                                        diagnostics=dict(by_tau=wg["diagnostics"]["others"][o]["by_tau"]))
        f = fd[o]
        times = np.asarray(f["times"])
        for row in w["diagnostics"]["by_tau"]:
            if row["lag"] not in (2.0, 4.0):
                continue
            j = int(np.argmin(np.abs(times - row["lag"])))
            z, comb = _z(row["grad"]["phi"], row["grad_err"]["phi"], f["fd"][j], f["fd_err"][j])
            rows.append(dict(observable=o, lag=row["lag"], windowed=row["grad"]["phi"],
                             windowed_err=row["grad_err"]["phi"], fd_same=float(f["fd"][j]),
                             fd_same_err=float(f["fd_err"][j]), z_same=z))
        zl, _ = _z(w["grad"]["phi"], w["grad_err"]["phi"], float(f["fd_late"][-1]), float(f["fd_late_err"][-1]))
        per = wg["diagnostics"]["per_replica_grad"]["phi"] if o == obs[0] else w["per_replica_grad"]["phi"]
        rows.append(dict(observable=o, lag="late", value=float(f["value_late"][-1]),
                         fd_late=float(f["fd_late"][-1]), fd_late_err=float(f["fd_late_err"][-1]),
                         fd_late_err_mothers=_group_sem(f["fd_late_replicas"], cfg["per_mother"]),
                         fd_200=float(f["fd"][-1]), fd_200_err=float(f["fd_err"][-1]),
                         fd_200_err_mothers=_group_sem(f["fd_replicas"], cfg["per_mother"]),
                         windowed_tau=w["grad"]["phi"], windowed_tau_err=w["grad_err"]["phi"],
                         windowed_tau_err_mothers=_group_sem(per, cfg["per_mother"]), z_late=zl))
    total = time.perf_counter() - t_start
    payload = dict(config=cfg, rows=rows, fd={o: {k: v for k, v in fd[o].items()
                                                 if k not in ("fd_replicas", "fd_late_replicas")}
                                             for o in obs},
                   windowed=dict(value=wg["value"], grad=wg["grad"], grad_err=wg["grad_err"],
                                 by_tau=wg["diagnostics"]["by_tau"],
                                 others=wg["diagnostics"]["others"]), total_s=total)
    L = ["# Windowed tangent vs FD for every flow measure (phi = 20 deg)", "", "@@ENV@@", "",
         f"N = {cfg['N']}, {R} states ({cfg['mothers']} mothers x {cfg['per_mother']}, shallow start, "
         f"transient {cfg['t_transient']:g}, {cfg['spacing']:g} apart), {cfg['windows']} windows of "
         f"tau = {cfg['tau']:g} per state; FD at phi -+ {cfg['h_phi_deg']:g} deg, common random numbers, "
         f"T = {cfg['T_fd']:g}. d/dphi per radian; +- one standard error over the replicas "
         "(in brackets: from the mothers' group means).", "",
         "| observable | lag | windowed | FD(T = lag) | z |", "|---|---|---|---|---|"]
    for r in rows:
        if r["lag"] != "late":
            L.append(f"| {r['observable']} | {r['lag']:g} | {r['windowed']:.3g} +- {r['windowed_err']:.2g} | "
                     f"{r['fd_same']:.3g} +- {r['fd_same_err']:.2g} | {r['z_same']:.2f} |")
    L += ["", f"| observable | value | FD over [0, {cfg['T_fd']:g}] | FD over [{cfg['T_fd'] / 2:g}, "
          f"{cfg['T_fd']:g}] | windowed (tau = {cfg['tau']:g}) |", "|---|---|---|---|---|"]
    for r in rows:
        if r["lag"] == "late":
            L.append(f"| {r['observable']} | {r['value']:.4g} | {r['fd_200']:.3g} +- {r['fd_200_err']:.2g} "
                     f"({fmt(r['fd_200_err_mothers'], '.2g')}) | {r['fd_late']:.3g} +- {r['fd_late_err']:.2g} "
                     f"({fmt(r['fd_late_err_mothers'], '.2g')}) | {r['windowed_tau']:.3g} +- "
                     f"{r['windowed_tau_err']:.2g} ({fmt(r['windowed_tau_err_mothers'], '.2g')}) |")
    L += ["", f"Total wall time {total:.0f} s.", ""]
    write_outputs(out_dir, "sensitivity_chaos_obs", env, payload, "\n".join(L))
    log(f"sensitivity_chaos --observables: done in {total:.0f} s")
    return payload


def render(json_path: str, command: str | None = None) -> None:
    """Re-write the markdown and the plot of a finished run from its JSON (no simulation)."""
    import json
    from pathlib import Path

    from ..common import env_markdown
    jp = Path(json_path)
    d = json.loads(jp.read_text())
    env, cfg, angles, growth = d["environment"], d["config"], d["angles"], d["growth"]
    if command:
        env["command"] = command
    quick = jp.stem.endswith("_quick")
    png_name = "sensitivity_growth_quick.png" if quick else "sensitivity_growth.png"
    if growth is not None and not jp.stem.endswith("_long"):
        g_angle = next(a for a in angles if abs(a["phi"] - cfg["growth_phi"]) < 1e-9)
        _plot(jp.parent / png_name, growth, g_angle, cfg)
    total = d.get("total_s")
    md = _markdown(cfg, angles, growth, png_name, quick) + (
        f"\nTotal wall time {total:.0f} s.\n" if total is not None else
        "\nTotal wall time not recorded: the JSON is the one written after the last angle "
        "(marked partial), complete in its data.\n")
    md = md.replace("@@ENV@@", env_markdown(env) + f"\n- re-rendered from `{jp.name}` by `python -m "
                    f"{MODULE} --render {jp}` (no simulation)")
    jp.with_suffix(".md").write_text(md)


def main(argv=None) -> int:
    ap = study_parser(f"python -m {MODULE}", __doc__,
                      "N = 8, seconds of simulation")
    ap.add_argument("--command", default=None, help="with --render: the command that made the JSON")
    ap.add_argument("--observables", action="store_true",
                    help="only: every flow measure at 20 deg (32 states), mother-level error bars")
    ap.add_argument("--long", action="store_true", help="only the long-horizon FD at 20 deg (T = 600)")
    ap.add_argument("--phis", type=lambda s: [float(x) for x in s.split(",")], default=None,
                    help="angles in degrees, e.g. 18,20,22")
    ap.add_argument("--mothers", type=int, default=None)
    ap.add_argument("--per-mother", type=int, default=None, help="states per mother (replicas = mothers x this)")
    ap.add_argument("--t-transient", type=float, default=None)
    ap.add_argument("--T-fd", type=float, default=None, help="longest FD horizon (time units)")
    ap.add_argument("--fd-sub", type=int, default=None, help="FD horizons recorded (T_fd / fd_sub apart)")
    ap.add_argument("--tau", type=float, default=None)
    ap.add_argument("--windows", type=int, default=None)
    a = ap.parse_args(argv)
    if a.render:
        render(a.render, a.command)
        return 0
    if a.observables:
        run_observables(a.out, dict(phis=a.phis, mothers=a.mothers, per_mother=a.per_mother,
                                    t_transient=a.t_transient, T_fd=a.T_fd, fd_sub=a.fd_sub))
        return 0
    run(a.quick, a.out, dict(phis=a.phis, mothers=a.mothers, per_mother=a.per_mother,
                             t_transient=a.t_transient, T_fd=a.T_fd, fd_sub=a.fd_sub, tau=a.tau,
                             windows=a.windows), long=a.long)
    return 0


if __name__ == "__main__":
    sys.exit(main())
