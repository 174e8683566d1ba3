"""NILSS (non-intrusive least-squares shadowing, ``granjax.nilss``) for d<H_b>/dphi and
d<H_b>/drho of the chaotic pile, against central FD of the ensemble mean.

``python -m benchmarks.studies.nilss [--quick] [--out docs/benchmarks] [--phis 20,18,22] ...``

1. Validation on Lorenz-63 (d<z>/drho ~ 1.01) with the same code, several seeds.
2. Per angle (N = 50, reference case otherwise): an ensemble of states
   (``granjax.sensitivity.shadowing.prepare_states``: M mothers from a shallow start, ``t_transient``, then
   ``per_mother`` states ``spacing`` apart; the ensemble of ``docs/sensitivity_chaotic.md``).
3. The Lyapunov spectrum (``nilss.pile_spectrum``: QR iteration of ``spec_m`` tangents, the flow
   direction projected out) on a few states: how many exponents are positive, which fixes m.
4. NILSS along ``nilss_per_mother`` trajectories per mother (K segments of dT, m homogeneous
   tangents, one inhomogeneous tangent each for phi and rho); the estimate at every horizon
   in ``horizons`` from the same runs (prefixes); error bar = spread over trajectories /
   sqrt(count).
5. The reference: ``shadowing.fd_gradient`` on all states (common random numbers, steps 1 deg
   and 0.05), read over [T_fd / 2, T_fd].
6. (angle ``growth_phi``) the plain trajectory gradient against T (``trajectory_gradient``),
   plotted with the NILSS estimate against its horizon.

Writes ``nilss{,_quick}.md/.json`` and ``nilss_growth{,_quick}.png``.
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from granjax.observables import sem

from ..common import environment, fmt, log, study_parser, write_outputs
from .sensitivity_chaos import draw_growth, prepared_ensemble, trajectory_growth  # shared with that study

MODULE = "benchmarks.studies.nilss"
"""This study's own command is ``python -m MODULE``."""

FULL = dict(N=50, phis=[20.0, 18.0, 22.0], dt=0.01, mothers=8, per_mother=8, spacing=25.0,
            t_transient=1000.0, flowing=12, m=6, dT=1.0, n_samples=5, skip=5, K=500,
            horizons=[25, 50, 100, 200, 300, 400, 500], K_report=200, nilss_per_mother=2,
            spec_m=10, spec_K=500, spec_states=4, T_fd=600.0, fd_sub=10, fd_wrt=["phi", "rho"],
            h_phi_deg=1.0, h_rho=0.05, growth_phi=20.0, growth_states=8, growth_T=40.0,
            lorenz_K=1000, lorenz_seeds=8, seed=0)
QUICK = dict(N=8, phis=[26.0], dt=0.01, mothers=1, per_mother=2, spacing=5.0, t_transient=30.0,
             flowing=8, m=3, dT=1.0, n_samples=5, skip=1, K=20, horizons=[10, 20], K_report=20,
             nilss_per_mother=2, spec_m=3, spec_K=10, spec_states=1, T_fd=10.0, fd_sub=10,
             fd_wrt=["phi"], h_phi_deg=1.0, h_rho=0.05, growth_phi=26.0, growth_states=1,
             growth_T=10.0, lorenz_K=100, lorenz_seeds=1, seed=0)

M_MARGIN = 0.05
"""``m = 0`` (auto): m = 1 + the number of exponents of the measured spectrum above -M_MARGIN
(per time unit): the positive ones and the near-neutral ones, which the shadowing must also
treat as unstable (at 20 deg: 0.69, 0.43, 0.20, 0.08, -0.004, -0.09: m = 6)."""


def _lorenz(cfg, nilss):
    t0 = time.perf_counter()
    rs = [nilss.lorenz_gradient(28.0, K=cfg["lorenz_K"], m=1, seed=s, skip=5)
          for s in range(cfg["lorenz_seeds"])]
    g = np.array([r["grad"] for r in rs])
    out = dict(T=rs[0]["T"], grads=g.tolist(), mean=float(g.mean()),
               sem=float(g.std(ddof=1) / math.sqrt(len(g))) if len(g) > 1 else None,
               tangent=[r["tangent"] for r in rs], dilation=[r["dilation"] for r in rs],
               exponent=[r["exponents"][0] for r in rs], wall_s=time.perf_counter() - t0)
    log(f"  Lorenz: d<z>/drho = {out['mean']:.4f} over {len(g)} seeds ({out['wall_s']:.1f} s)")
    return out


def _spectrum(cfg, p, run, states, nilss, sh):
    if not cfg["spec_states"]:
        return None
    t0 = time.perf_counter()
    R = len(states)
    idx = [i * max(1, R // cfg["spec_states"]) for i in range(min(cfg["spec_states"], R))]
    ex, nact = [], []
    for i in idx:
        r = nilss.pile_spectrum(p, states[i], run, m=cfg["spec_m"], K=cfg["spec_K"], dT=cfg["dT"],
                                seed=cfg["seed"] + i)
        ex.append(r["exponents"])
        nact.append(float(np.mean(r["n_active"])) / 2)
    ex = np.stack(ex)
    out = dict(states=idx, T=cfg["spec_K"] * cfg["dT"], exponents=ex.tolist(),
               mean=ex.mean(0).tolist(),
               sem=(sem(ex).tolist() if len(idx) > 1 else [None] * ex.shape[1]),
               positive_per_state=(ex > 0).sum(1).tolist(), free_layers_mean=nact,
               wall_s=time.perf_counter() - t0)
    log(f"  spectrum ({len(idx)} states, T = {out['T']:g}): {np.round(ex.mean(0), 3).tolist()} "
        f"({out['wall_s']:.1f} s)")
    return out


def _angle(cfg, phi, nilss, sh, Params, RunSpec):
    p, run, states, out = prepared_ensemble(cfg, phi, cfg["T_fd"], sh, Params, RunSpec)
    out["spectrum"] = _spectrum(cfg, p, run, states, nilss, sh)

    m = cfg["m"]
    if m == 0:  # from the spectrum: every exponent above -M_MARGIN, plus one
        m = min(cfg["spec_m"], int(np.sum(np.asarray(out["spectrum"]["mean"]) > -M_MARGIN)) + 1)
        log(f"  m = {m} from the spectrum")
    out["m"] = m
    k = cfg["nilss_per_mother"]
    sel = [mo * cfg["per_mother"] + j * (cfg["per_mother"] // k)
           for mo in range(cfg["mothers"]) for j in range(k)]
    t0 = time.perf_counter()
    ng = nilss.pile_gradient(
        p, run, [states[i] for i in sel], "H_b", ("phi", "rho"), m=m, K=cfg["K"],
        dT=cfg["dT"], n_samples=cfg["n_samples"], seed=cfg["seed"], skip=cfg["skip"],
        horizons=cfg["horizons"],
        progress=lambda r, w: log(f"  NILSS trajectory {r + 1}/{len(sel)} ({w:.0f} s)"))
    ng.pop("states")
    ng["selected_states"] = sel
    out["nilss"] = ng
    log(f"  NILSS (m = {m}, T = {ng['T']:g}): dphi {ng['grad']['phi']:.3g} +- "
        f"{ng['grad_err']['phi']:.2g}, drho {ng['grad']['rho']:.3g} +- {ng['grad_err']['rho']:.2g} "
        f"({time.perf_counter() - t0:.0f} s)")

    out["m_scan"] = []
    for m in cfg.get("m_scan") or []:
        t0 = time.perf_counter()
        r = nilss.pile_gradient(p, run, [states[i] for i in sel], "H_b", ("phi", "rho"), m=m,
                                K=cfg["K"], dT=cfg["dT"], n_samples=cfg["n_samples"],
                                seed=cfg["seed"], skip=cfg["skip"], horizons=cfg["horizons"])
        r.pop("states")
        out["m_scan"].append(r)
        log(f"  NILSS m = {m}: dphi {r['grad']['phi']:.3g} +- {r['grad_err']['phi']:.2g} at T = "
            f"{r['T']:g} ({time.perf_counter() - t0:.0f} s)")
    out["fd"] = None
    if cfg["fd_wrt"]:
        t0 = time.perf_counter()
        fd = sh.fd_gradient(p, run, "H_b", tuple(cfg["fd_wrt"]),
                            h=dict(phi=math.radians(cfg["h_phi_deg"]), rho=cfg["h_rho"]),
                            states=states, n_sub=cfg["fd_sub"])
        out["fd"] = fd
        log(f"  FD over [{cfg['T_fd'] / 2:g}, {cfg['T_fd']:g}]: "
            + ", ".join(f"{w} {fd['grad'][w]:.3g} +- {fd['grad_err'][w]:.2g}" for w in cfg["fd_wrt"])
            + f" ({time.perf_counter() - t0:.0f} s)")
    return out, states, p, run


def _z(a, ea, b, eb):
    s = math.hypot(ea, eb)
    return (a - b) / s if s > 0 else float("nan")


def _plot(path, growth, a, cfg):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.2, 4.8))
    draw_growth(ax, growth, a["spectrum"]["mean"][0] if a.get("spectrum") else None, "lambda_1")
    by = a["nilss"]["by_horizon"]
    T = np.array([r["T"] for r in by])
    g = np.array([r["grad"]["phi"] for r in by])
    ge = np.array([r["grad_err"]["phi"] for r in by])
    per = np.array([r["per_trajectory"]["grad"]["phi"] for r in by])  # (H, R)
    ax.errorbar(T, np.abs(g), yerr=ge, fmt="-", color="C0", capsize=2,
                label=f"NILSS (m = {a['nilss']['m']}), |ensemble mean| +- 1 s.e. ({per.shape[1]} "
                      "trajectories; filled: > 0, open: < 0)")
    ax.plot(T[g > 0], g[g > 0], "o", color="C0", ms=5)
    ax.plot(T[g <= 0], -g[g <= 0], "o", mfc="white", mec="C0", ms=5)
    ax.semilogy(T, np.median(np.abs(per), 1), "s--", color="C0", ms=3, lw=0.8, alpha=0.7,
                label="NILSS, median |single-trajectory estimate|")
    ax.semilogy(T, np.abs(per).max(1), "v:", color="C0", ms=3, lw=0.8, alpha=0.7,
                label="NILSS, largest |single-trajectory estimate|")
    fd = a["fd"] or dict(diagnostics=dict(fd=dict(phi=dict(times=[], fd_late=[], fd_late_err=[]))))
    d = fd["diagnostics"]["fd"]["phi"]
    tf, f, fe = np.asarray(d["times"]), np.asarray(d["fd_late"], float), np.asarray(d["fd_late_err"], float)
    ok = np.isfinite(f)
    ax.plot(tf[ok], np.abs(f[ok]), color="C3", lw=1.5,
            label=f"central FD of the ensemble mean over [T/2, T] ({a['replicas']} replicas, CRN)")
    ax.fill_between(tf[ok], np.maximum(np.abs(f[ok]) - fe[ok], 1e-3), np.abs(f[ok]) + fe[ok],
                    color="C3", alpha=0.2)
    ax.set_xscale("log")
    ax.set_xlabel("averaging time T (time units)")
    ax.set_ylabel("|d H_b / d phi|  (per radian)")
    ax.set_title(f"N = {cfg['N']}, phi = {a['phi']:g} deg, dt = {cfg['dt']:g}")
    ax.set_ylim(1e-2, max(1e6, float(np.nanmax(np.abs(per))) * 3))
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _markdown(cfg, lor, angles, png, quick, total) -> str:
    L = ["# NILSS for d<H_b>/dphi and d<H_b>/drho of the chaotic pile" + (" (quick smoke run)" if quick else ""),
         "", "@@ENV@@", "",
         f"Configuration: `{cfg}`", "",
         "Code: `granjax/nilss.py` (Ni & Wang 2017: K segments of dT, m homogeneous tangents, QR at "
         "the segment ends with the flow direction projected out, a sparse KKT system for the "
         "coefficients, the time-dilation term). Units: per radian (phi), per unit (rho); "
         "exponents per time unit.", ""]
    L += ["## Lorenz-63 (validation)", "",
          f"d<z>/drho at rho = 28 over T = {lor['T']:g} ({len(lor['grads'])} seeds, 5 segments of "
          f"0.2 skipped at each end): **{lor['mean']:.4f}**"
          + (f" +- {lor['sem']:.4f}" if lor["sem"] else "")
          + f" (literature ~1.01); tangent part {np.mean(lor['tangent']):.3f}, time dilation "
          f"{np.mean(lor['dilation']):.3f}; leading exponent {np.mean(lor['exponent']):.3f} "
          "(literature 0.906).", ""]
    for a in angles:
        L += [f"## phi = {a['phi']:g} deg", ""]
        sp = a.get("spectrum")
        if sp:
            L += [f"Lyapunov spectrum ({len(sp['states'])} states, T = {sp['T']:g} each; flow direction "
                  f"projected out; mean +- s.e. over states; mean free layers "
                  f"{np.mean(sp['free_layers_mean']):.1f}):", "",
                  "| j | " + " | ".join(str(j + 1) for j in range(len(sp["mean"]))) + " |",
                  "|---|" + "---|" * len(sp["mean"]),
                  "| lambda_j | " + " | ".join(
                      fmt(x, ".3f") + (f" +- {fmt(e, '.3f')}" if e is not None else "")
                      for x, e in zip(sp["mean"], sp["sem"])) + " |", "",
                  f"Positive exponents per state: {sp['positive_per_state']}.", ""]
        ng = a["nilss"]
        fd = a["fd"] or dict(grad={}, grad_err={}, value=None, error_source="not run",
                             diagnostics=dict(window=[math.nan, math.nan], wall_s=0.0))
        L += [f"NILSS: m = {ng['m']}, dT = {ng['dT']:g}, {ng['trajectories']} trajectories "
              f"({cfg['nilss_per_mother']} per mother), {ng['skip']} segments skipped at each end; "
              f"wall {ng['wall_s']:.0f} s for all trajectories of T = {ng['K'] * ng['dT']:g}. "
              + (f"FD: {fd['error_source']}, read over [{fd['diagnostics']['window'][0]:g}, "
                 f"{fd['diagnostics']['window'][1]:g}], wall {fd['diagnostics']['wall_s']:.0f} s."
                 if a["fd"] else "No FD reference in this run."), "",
              "| T averaged (horizon minus the skipped ends) | NILSS d/dphi | median abs (single) | largest abs (single) | NILSS d/drho | "
              "z vs FD (phi) | z vs FD (rho) |",
              "|---|---|---|---|---|---|---|"]
        for r in ng["by_horizon"]:
            per = np.abs(r["per_trajectory"]["grad"]["phi"])
            zs = []
            for w in ("phi", "rho"):
                zs.append(fmt(_z(r["grad"][w], r["grad_err"][w], fd["grad"][w], fd["grad_err"][w]), ".1f")
                          if w in fd["grad"] else "")
            L.append(f"| {r['T']:g} | {fmt(r['grad']['phi'])} +- {fmt(r['grad_err']['phi'], '.2g')} | "
                     f"{fmt(float(np.median(per)))} | {fmt(float(per.max()))} | "
                     f"{fmt(r['grad']['rho'])} +- {fmt(r['grad_err']['rho'], '.2g')} | {zs[0]} | {zs[1]} |")
        L.append("")
        if a["fd"]:
            L += ["FD reference: " + ", ".join(
                f"d/d{w} = {fmt(fd['grad'][w])} +- {fmt(fd['grad_err'][w], '.2g')}" for w in fd["grad"])
                + f"; H_b = {fmt(fd['value'])}.", ""]
        rep = next((r for r in ng["by_horizon"] if r["K"] == cfg["K_report"]), ng["by_horizon"][-1])
        parts = rep["per_trajectory"]
        L += [f"At the reported horizon T = {rep['T']:g}: tangent part of d/dphi "
              f"{fmt(float(np.mean(parts['tangent']['phi'])))}, time dilation "
              f"{fmt(float(np.mean(parts['dilation']['phi'])))} (ensemble means); largest NILSS "
              f"coefficient per trajectory (median) {fmt(float(np.median(parts['a_max'])))}; "
              f"exponents of the NILSS runs (mean): "
              f"{np.round(np.mean(ng['exponents'], 0), 3).tolist() if ng['exponents'] else []}; "
              f"largest tangent component on a held layer before masking: {ng['masked_max']:.2g}.", ""]
        scans = ([ng] if a.get("m_scan") else []) + list(a.get("m_scan") or [])
        if scans:
            L += ["Dependence on m (the same trajectories): d/dphi at every horizon, ensemble mean "
                  "+- s.e. [largest single-trajectory |estimate|]; largest |v| of the inhomogeneous "
                  "tangent (after the projections) over the run:", "",
                  "| m | " + " | ".join(f"T = {r['T']:g}" for r in ng["by_horizon"]) + " | max abs(v) |",
                  "|---|" + "---|" * (len(ng["by_horizon"]) + 1)]
            for sc in sorted(scans, key=lambda x: x["m"]):
                cells = [f"{fmt(r['grad']['phi'])} +- {fmt(r['grad_err']['phi'], '.2g')} "
                         f"[{fmt(float(np.max(np.abs(r['per_trajectory']['grad']['phi']))), '.2g')}]"
                         for r in sc["by_horizon"]]
                L.append(f"| {sc['m']} | " + " | ".join(cells) + f" | {fmt(max(sc['vnorm_max']), '.2g')} |")
            L.append("")
    if png:
        L += [f"![growth]({png})", "",
              "Black: the plain gradient of one trajectory's H_b through the whole run (grey: single "
              "runs), dotted: exp(lambda_1 T). Blue: NILSS against its horizon (ensemble mean with "
              "error bar; median and largest single-trajectory estimate). Red: the central FD of the "
              "ensemble mean over [T/2, T].", ""]
    L += [f"Total wall time {total:.0f} s."]
    return "\n".join(L) + "\n"


def run(quick: bool, out_dir: str, overrides: dict | None = None, tag: str = "") -> dict:
    import jax
    jax.config.update("jax_enable_x64", True)
    from granjax.params import Params, RunSpec
    from granjax.sensitivity import nilss
    from granjax.sensitivity import shadowing as sh

    cfg = dict(QUICK if quick else FULL)
    cfg.update({k: v for k, v in (overrides or {}).items() if v is not None})
    env = environment(MODULE)
    suffix = ("_quick" if quick else "") + (f"_{tag}" if tag else "")
    name, png_name = f"nilss{suffix}", f"nilss_growth{suffix}.png"
    log(f"nilss: {cfg}")
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    t_start = time.perf_counter()
    lor = _lorenz(cfg, nilss)
    angles, png = [], None
    for phi in cfg["phis"]:
        a, states, p, run_ = _angle(cfg, phi, nilss, sh, Params, RunSpec)
        if cfg.get("growth_phi") is not None and abs(phi - cfg["growth_phi"]) < 1e-9:
            a["growth"] = trajectory_growth(cfg, states, p, run_, sh)
            _plot(Path(out_dir) / png_name, a["growth"], a, cfg)
            png = png_name
        angles.append(a)
        write_outputs(out_dir, name, env, dict(config=cfg, lorenz=lor, angles=angles, partial=True),
                      "partial run\n\n@@ENV@@\n")
    total = time.perf_counter() - t_start
    payload = dict(config=cfg, lorenz=lor, angles=angles, partial=False, total_s=total)
    write_outputs(out_dir, name, env, payload, _markdown(cfg, lor, angles, png, quick, total))
    log(f"nilss: done in {total:.0f} s")
    return payload


def render(json_path: str) -> None:
    """Re-write the markdown and the plot of a finished run from its JSON (no simulation)."""
    import json

    from ..common import env_markdown

    jp = Path(json_path)
    js = json.loads(jp.read_text())
    cfg, angles = js["config"], js["angles"]
    png = None
    for a in angles:
        if a.get("growth"):
            png = jp.stem.replace("nilss", "nilss_growth", 1) + ".png"
            _plot(jp.parent / png, a["growth"], a, cfg)
    md = _markdown(cfg, js["lorenz"], angles, png, "quick" in jp.stem, js.get("total_s") or 0.0)
    jp.with_suffix(".md").write_text(md.replace("@@ENV@@", env_markdown(js["environment"])))


def main(argv=None) -> int:
    ap = study_parser(f"python -m {MODULE}", __doc__, "N = 8, under a minute")
    ap.add_argument("--phis", type=lambda s: [float(x) for x in s.split(",")], default=None)
    ap.add_argument("--m", type=int, default=None, help="homogeneous tangents (0: from the spectrum)")
    ap.add_argument("--K", type=int, default=None, help="segments per NILSS trajectory")
    ap.add_argument("--mothers", type=int, default=None)
    ap.add_argument("--per-mother", type=int, default=None)
    ap.add_argument("--nilss-per-mother", type=int, default=None)
    ap.add_argument("--T-fd", type=float, default=None)
    ap.add_argument("--fd-wrt", type=lambda s: [w for w in s.split(",") if w], default=None,
                    help="parameters of the FD reference, e.g. phi,rho ('' : no FD)")
    ap.add_argument("--spec-states", type=int, default=None)
    ap.add_argument("--m-scan", type=lambda s: [int(x) for x in s.split(",") if x], default=None,
                    help="more values of m to run on the same trajectories, e.g. 4,8")
    ap.add_argument("--tag", default="", help="suffix of the output files (nilss_TAG.md/.json)")
    a = ap.parse_args(argv)
    if a.render:
        render(a.render)
        return 0
    run(a.quick, a.out, dict(phis=a.phis, m=a.m, K=a.K, mothers=a.mothers, per_mother=a.per_mother,
                             nilss_per_mother=a.nilss_per_mother, T_fd=a.T_fd, fd_wrt=a.fd_wrt,
                             spec_states=a.spec_states, m_scan=a.m_scan), tag=a.tag)
    return 0


if __name__ == "__main__":
    sys.exit(main())
