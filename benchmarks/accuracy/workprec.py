"""Work-precision diagrams: error against wall time, each curve a method at several dt.

    python -m benchmarks workprec [--quick] [--parts orbit,traj,stats]
                                  [--replicas 8 --t-transient 500 --t-average 500]

Three parts, each a log-log diagram (PNG, matplotlib Agg) plus rows of ``workprec.md/.json``:

(a) ``orbit``: one grain (N = 1, reference case, phi = 24 deg) started on its exact periodic
    orbit; relative error of the mean downhill velocity over a whole number of periods against
    ``granjax.exact.one_grain_mean_velocity``, for ``naive`` (diffrax fixed-step RK4, wrapped
    angles) and ``stickslip`` (the accurate default) at several dt, and the high-accuracy
    reference (``stickslip`` at very small dt): here the exact orbit says how converged it is.
(b) ``traj``: N = 50, phi = 24 deg, one flowing state prepared by a stickslip transient
    (``benchmarks.accuracy.lyapunov.prepared_states``, replica 0), advanced by ``horizon`` time units
    through simulate's own compiled program (``lyapunov.driver_advance``: the driver's chunks,
    refreshes and checks) by each method at each dt. Error = largest
    |s_n - s_n^ref| over the layers (s = theta - 2 phi_s k, the unwrapped angle, radians) and
    largest |theta'_n - theta'_n^ref|, the reference being stickslip at ``dt_ref`` (its
    convergence is shown by the difference to 2 dt_ref). The horizon is short against the
    largest Lyapunov exponent (``benchmarks.accuracy.lyapunov``; the amplification e^(lambda T) is
    reported), so the errors are the integrators' and not chaos.
(c) ``stats``: N = 50, H_b and Gamma_s (Eq. (8), Sec. III B) at phi = 20 and 24 deg from
    ``replicas`` random starts per dt (the same seeds at every dt), a transient and an averaging
    window, with standard errors over the replicas, against dt; z = |X(dt) - X_ref| /
    sqrt(e^2 + e_ref^2) against the stickslip value at the smallest dt.

Wall times: compile excluded (one warm-up call), the minimum of ``reps`` calls for (a), (b);
for (c) ``simulate``'s integration wall time (per angle). Time in (d/g)^1/2, velocities in (g d)^1/2.
"""

from __future__ import annotations

import math
import time

import numpy as np

from granjax import SimulationError, model, simulate
from granjax.params import Params, RunSpec, dt_stability_limit
from granjax.system import make_system

from ..common import block, environment, fmt, log, to_naive, write_outputs
from ..speed.throughput import equal_accuracy, solve_ivp_pile
from . import lyapunov
from .orbit import one_grain_orbit, orbit_start

FULL = dict(
    parts="orbit,traj,stats", seed=0, reps=7,
    orbit=dict(phi=24.0, periods=20,
               dts=dict(stickslip=[0.08, 0.04, 0.02, 0.01, 0.005, 0.0025],
                        naive=[0.04, 0.02, 0.01, 0.005, 0.0025, 0.00125, 0.000625],
                        reference=[0.00125, 0.000625])),
    traj=dict(N=50, phis=[24.0, 35.0], t_transient=500.0, horizon=2.0, dt_ref=0.01 / 128,
              dts=dict(stickslip=[0.02, 0.01, 0.005, 0.0025, 0.00125, 0.000625],
                       naive=[0.02, 0.01, 0.005, 0.0025, 0.00125, 0.000625, 0.0003125]),
              ivp=dict(methods=["RK45", "DOP853"], rtols=[1e-4, 1e-6, 1e-8, 1e-10])),
    stats=dict(N=50, phis=[20.0, 24.0], replicas=8, t_transient=500.0, t_average=500.0,
               batches=10, dts=dict(stickslip=[0.02, 0.01, 0.005], naive=[0.02, 0.01, 0.005])),
)
QUICK = dict(  # N = 1 everywhere: one compilation of the driver path serves (a), (b), lyapunov
    parts="orbit,traj,stats", seed=0, reps=1,
    orbit=dict(phi=24.0, periods=2,
               dts=dict(stickslip=[0.04, 0.02], naive=[0.04, 0.02], reference=[0.005])),
    traj=dict(N=1, phis=[24.0], t_transient=1.0, horizon=0.5, dt_ref=0.0025,
              dts=dict(stickslip=[0.02, 0.01], naive=[0.02, 0.01]),
              ivp=dict(methods=["RK45"], rtols=[1e-6])),
    stats=dict(N=1, phis=[24.0], replicas=1, t_transient=2.0, t_average=4.0, batches=2,
               dts=dict(stickslip=[0.02, 0.01])),
)
Z_MAX = 3.0


def _timed(fn, args, reps: int):
    """(output, min wall s, compile+first call s) of a jitted fn (first call is the warm-up)."""
    t0 = time.perf_counter()
    out = block(fn(*args))
    first = time.perf_counter() - t0
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = block(fn(*args))
        ts.append(time.perf_counter() - t0)
    return out, min(ts), first


def _whole_steps(T: float, dt: float) -> tuple[int, float]:
    """The step nearest dt that divides T exactly: (n, T / n)."""
    n = max(1, int(round(T / dt)))
    return n, T / n


# ------------------------------------------------------------------ (a) one grain, exact orbit

def orbit_part(cfg: dict, reps: int) -> dict:
    o = cfg
    p = Params.from_degrees(N=1, phi=o["phi"])
    sys = make_system(p)
    T1, v_exact, u0 = one_grain_orbit(p)
    st0 = orbit_start(sys, p, u0)
    x0 = float(model.displacement(st0.theta, st0.k, sys.phi_s)[0])
    T = o["periods"] * T1
    c0 = lyapunov.carry_of(sys, st0)
    # the driver path with n and dt traced: one compilation per method (shared with traj)
    fn = lambda c, n, h, method: lyapunov.driver_advance(p, c, n, h, method).st
    rows = []
    for curve, dts in o["dts"].items():
        method = "stickslip" if curve == "reference" else curve
        for dt in dts:
            n, h = _whole_steps(T, dt)
            st1, wall, first = _timed(fn, (c0, n, h, method), reps)
            v = (float(model.displacement(st1.theta, st1.k, sys.phi_s)[0]) - x0) / T
            err = abs(v - v_exact) / v_exact
            rows.append(dict(curve=curve, method=method, dt=h, dt_nominal=dt, steps=n, wall_s=wall,
                             first_call_s=first, v=v, rel_err=err, sub_steps=int(st1.n_iter),
                             stalled=int(st1.stalled)))
            log(f"  orbit {curve} dt = {h:.4g}: rel. error {err:.2e}, wall {wall * 1e3:.2f} ms")
    # the floor of every wall time: one call of zero steps (dispatch, batch-of-one wrapping)
    floor = {m: _timed(fn, (c0, 0, 0.01, m), reps)[1] for m in ("stickslip", "naive")}
    orders = {}
    for curve in ("stickslip", "naive"):
        r = [x for x in rows if x["curve"] == curve]
        if len(r) >= 2:
            orders[curve] = float(np.polyfit(np.log([x["dt"] for x in r]),
                                             np.log([max(x["rel_err"], 1e-300) for x in r]), 1)[0])
    return dict(config=o, v_exact=v_exact, period=T1, window=T, rows=rows, orders=orders,
                zero_step_call_s=floor)


# ------------------------------------------------------------------ (b) N = 50 trajectory

def traj_part(cfg: dict, reps: int, seed: int, lyap: dict | None) -> dict:
    o = cfg
    params = Params.from_degrees(N=o["N"], phi=o["phi"])
    sys, states, tr_wall = lyapunov.prepared_states(params, RunSpec(seed=seed), 1, o["t_transient"])
    st0 = states[0]
    c0 = lyapunov.carry_of(sys, st0)
    c0_naive = lyapunov.carry_of(sys, to_naive(st0))
    lim = dt_stability_limit(params, RunSpec().omega0)
    fn = lambda c, n, h, method: lyapunov.driver_advance(params, c, n, h, method)

    def one(method, dt):
        n, h = _whole_steps(o["horizon"], dt)
        c, wall, first = _timed(fn, (c0 if method == "stickslip" else c0_naive, n, h, method), reps)
        st = c.st
        ok = bool(np.all(np.isfinite(np.asarray(st.theta)))) and not bool(c.bad) and not int(st.stalled)
        return dict(method=method, dt=h, steps=n, wall_s=wall, first_call_s=first, ok=ok,
                    s=np.asarray(lyapunov.unwrapped(sys, st)), omega=np.asarray(st.omega),
                    sub_steps=int(st.n_iter - st0.n_iter), held_end=int(np.sum(np.asarray(st.held))),
                    catches=int(st.n_catches - st0.n_catches), slips=int(st.n_slips - st0.n_slips),
                    crossings=int(st.n_hops - st0.n_hops))

    ref = one("stickslip", o["dt_ref"])
    ref2 = one("stickslip", 2 * o["dt_ref"])

    def errs(r):
        return dict(err_s=float(np.max(np.abs(r["s"] - ref["s"]))),
                    err_omega=float(np.max(np.abs(r["omega"] - ref["omega"]))))
    ref_conv = errs(ref2)
    rows = []
    for method, dts in o["dts"].items():
        for dt in dts:
            r = one(method, dt)
            r.update(errs(r) if r["ok"] else dict(err_s=float("nan"), err_omega=float("nan")))
            r.pop("s"), r.pop("omega")
            rows.append(r)
            log(f"  traj {method} dt = {dt:g}: max|ds| = {r['err_s']:.2e}, max|domega| = "
                f"{r['err_omega']:.2e}, wall {r['wall_s'] * 1e3:.1f} ms")
    ref_row = dict(method="reference", dt=ref["dt"], steps=ref["steps"], wall_s=ref["wall_s"],
                   sub_steps=ref["sub_steps"], err_vs_2dt_ref=ref_conv, crossings=ref["crossings"],
                   catches=ref["catches"], slips=ref["slips"],
                   held_start=int(np.sum(np.asarray(st0.held))), held_end=ref["held_end"],
                   ref2_wall_s=ref2["wall_s"])
    # the fixed cost of one call (dispatch, checks, batch-of-one wrapping): amortised in a long
    # run, but a large part of these 2-time-unit walls
    floor = _timed(fn, (c0, 0, 0.01, "stickslip"), reps)[1]
    ivp = _ivp_rows(params, st0, ref, rows, o, reps, floor) if o.get("ivp") else None
    lam = lyap.get("lam") if lyap else None
    return dict(config=o, rows=rows, reference=ref_row, transient_wall_s=tr_wall, solve_ivp=ivp,
                zero_step_call_s=floor,
                dt_stability_limit=lim, lyapunov=lam,
                amplification=math.exp(lam * o["horizon"]) if lam is not None else None)


def _ivp_rows(params, st0, ref, rows, o, reps, floor):
    """The same horizon by scipy ``solve_ivp`` with events (``throughput.solve_ivp_pile``, what
    a user would write), each tolerance's error against the same reference, and the stickslip
    wall time at that error (log-log interpolation). Only where no layer is held at the start
    and none is caught or released in the reference window (solve_ivp has no stick rule);
    otherwise a reason. ``speedup_net`` compares against the stickslip wall less ``floor`` (one
    call of zero steps), i.e. the per-time-unit cost of a long run."""
    if int(np.sum(np.asarray(st0.held))) or ref["catches"] or ref["slips"]:
        return dict(skipped="layers are held, caught or released in the window: solve_ivp by hand "
                            "has no stick rule, so the comparison would not be like for like")
    phi_s = float(params.phi_s)
    ss = [dict(rel_err=r["err_s"], wall_s=r["wall_s"]) for r in rows
          if r["method"] == "stickslip" and np.isfinite(r["err_s"])]
    ss_net = [dict(rel_err=r["rel_err"], wall_s=r["wall_s"] - floor) for r in ss if r["wall_s"] > floor]
    out = []
    args = (params, np.asarray(st0.theta), np.asarray(st0.omega), np.asarray(st0.k))
    solve_ivp_pile(*args, 0.1 * o["horizon"], o["ivp"]["methods"][0], 1e-3)  # warm-up (imports)
    for method in o["ivp"]["methods"]:
        for rtol in o["ivp"]["rtols"]:
            ts = []
            for _ in range(max(1, min(reps, 3))):
                t0 = time.perf_counter()
                th, om, k, nfev, ev = solve_ivp_pile(*args, o["horizon"], method, rtol)
                ts.append(time.perf_counter() - t0)
            err = float(np.max(np.abs(th - 2.0 * phi_s * k - ref["s"])))
            row = dict(method=method, rtol=rtol, err_s=err, err_omega=float(np.max(np.abs(om - ref["omega"]))),
                       wall_s=min(ts), nfev=nfev, events=ev)
            row.update(equal_accuracy(ss, err, min(ts)))
            row["speedup_net"] = equal_accuracy(ss_net, err, min(ts))["speedup"]
            out.append(row)
            log(f"  traj solve_ivp {method} rtol = {rtol:g}: max|ds| = {err:.2e}, wall {min(ts) * 1e3:.1f} ms, "
                f"stickslip faster x{fmt(row['speedup'])} at equal error")
    return out


# ------------------------------------------------------------------ (c) N = 50 statistics

def stats_part(cfg: dict, seed: int) -> dict:
    o = cfg
    params = Params.from_degrees(N=o["N"])
    rows = []
    for method, dts in o["dts"].items():
        for dt in dts:
            run = RunSpec(dt=dt, t_transient=o["t_transient"], t_average=o["t_average"],
                          replicas=o["replicas"], seed=seed, method=method, batches=o["batches"])
            log(f"  stats {method} dt = {dt:g}: {o['replicas']} replicas x {len(o['phis'])} angles, "
                f"{o['t_transient']:g} + {o['t_average']:g} t.u. ...")
            for phi in o["phis"]:
                try:
                    r = simulate(params.replace(phi=math.radians(phi)), run, progress=False)
                except SimulationError as e:
                    rows.append(dict(method=method, dt=dt, phi=phi, error=str(e)))
                    continue
                s = r.stats
                rows.append(dict(method=method, dt=dt, phi=phi, H_b=s["H_b"], H_b_err=s["H_b_err"],
                                 Gamma_s=s["Gamma_s"], Gamma_s_err=s["Gamma_s_err"],
                                 v_surface=float(s["v_mean"][-1]),
                                 v_surface_err=float(s["v_mean_err"][-1]),
                                 H_b_replicas=s["replicas"]["H_b"],
                                 Gamma_s_replicas=s["replicas"]["Gamma_s"],
                                 error_source=s["error_source"], wall_s=r.wall_s, compile_s=r.compile_s,
                                 sub_steps_per_step=float(np.sum(r.raw["n_iter"])) / (
                                     o["replicas"] * (run.n_steps(o["t_transient"]) + run.n_steps(o["t_average"])))))
                x = rows[-1]
                log(f"    {phi:g} deg: H_b = {x['H_b']:.3g} +- {fmt(x['H_b_err'], '.2g')}, Gamma_s = "
                    f"{x['Gamma_s']:.3g} +- {fmt(x['Gamma_s_err'], '.2g')}, wall {r.wall_s:.1f} s")
    # z against the stickslip value at its smallest dt
    for phi in o["phis"]:
        refs = [x for x in rows if x["method"] == "stickslip" and x["phi"] == phi and "error" not in x]
        if not refs:
            continue
        ref = min(refs, key=lambda x: x["dt"])
        for x in rows:
            if x["phi"] != phi or "error" in x:
                continue
            for q in ("H_b", "Gamma_s"):
                e = math.hypot(x[q + "_err"], ref[q + "_err"]) if x is not ref else float("nan")
                x["z_" + q] = abs(x[q] - ref[q]) / e if (x is not ref and e > 0) else None
    return dict(config=o, rows=rows)


# ------------------------------------------------------------------ plots, tables

def _plots(out, prefix, res):
    import matplotlib
    matplotlib.use("Agg")
    from pathlib import Path

    import matplotlib.pyplot as plt
    paths = []
    style = dict(stickslip=("C0", "o", "stickslip (default)"), naive=("C3", "s", "naive RK4"),
                 reference=("k", "*", "reference: stickslip, very small dt"))

    def annotate(ax, xs, ys, dts):
        for x, y, d in zip(xs, ys, dts):
            ax.annotate(f"{d:g}", (x, y), textcoords="offset points", xytext=(4, 3), fontsize=6)

    if "orbit" in res:
        o = res["orbit"]
        fig, ax = plt.subplots(figsize=(6, 4.5))
        for curve in ("naive", "stickslip", "reference"):
            r = [x for x in o["rows"] if x["curve"] == curve]
            if not r:
                continue
            c, m, lab = style[curve]
            xs, ys = [x["wall_s"] for x in r], [max(x["rel_err"], 1e-17) for x in r]
            ax.loglog(xs, ys, marker=m, color=c, label=lab)
            annotate(ax, xs, ys, [x["dt_nominal"] for x in r])
        ax.set_xlabel("wall time (s), compile excluded")
        ax.set_ylabel("relative error of the mean velocity")
        ax.set_title(f"(a) one grain vs exact orbit, phi = {o['config']['phi']:g} deg, "
                     f"{o['config']['periods']} periods (labels: dt)", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
        paths.append(Path(out) / f"{prefix}_orbit.png")
        fig.tight_layout(); fig.savefig(paths[-1], dpi=120); plt.close(fig)
    if "traj" in res:
      nt = len(res["traj"])
      fig, axss = plt.subplots(nt, 2, figsize=(10, 4.2 * nt), squeeze=False)
      for t, axs in zip(res["traj"], axss):
        for ax, q, lab_q in zip(axs, ("err_s", "err_omega"), ("max |s - s_ref| (rad)",
                                                              "max |theta' - theta'_ref| (rad / t.u.)")):
            for method in ("naive", "stickslip"):
                r = [x for x in t["rows"] if x["method"] == method and np.isfinite(x[q])]
                if not r:
                    continue
                c, m, lab = style[method]
                xs, ys = [x["wall_s"] for x in r], [max(x[q], 1e-17) for x in r]
                ax.loglog(xs, ys, marker=m, color=c, label=lab)
                annotate(ax, xs, ys, [x["dt"] for x in r])
            iv = t.get("solve_ivp")
            for j, meth in enumerate(("RK45", "DOP853")):
                r = [x for x in iv if x["method"] == meth] if isinstance(iv, list) else []
                if r:
                    ax.loglog([x["wall_s"] for x in r], [max(x[q], 1e-17) for x in r], marker="^",
                              color=("C2", "C4")[j], label=f"scipy solve_ivp {meth} (rtol 1e-4..1e-10)")
            rr = t["reference"]
            ax.loglog([rr["ref2_wall_s"]], [max(rr["err_vs_2dt_ref"][q], 1e-17)], "*", color="k",
                      ms=10, label=f"stickslip 2 dt_ref vs dt_ref = {rr['dt']:.3g}")
            ax.set_xlabel("wall time (s), compile excluded")
            ax.set_ylabel(lab_q)
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7)
        c = t["config"]
        amp = t.get("amplification")
        axs[0].set_title(f"(b) N = {c['N']}, phi = {c['phi']:g} deg, horizon {c['horizon']:g} t.u."
                         + (f" (e^(lambda T) = {amp:.2g})" if amp else "") + "; labels: dt", fontsize=9)
      if True:
        paths.append(Path(out) / f"{prefix}_traj.png")
        fig.tight_layout(); fig.savefig(paths[-1], dpi=120); plt.close(fig)
    if "stats" in res:
        s = res["stats"]
        fig, axs = plt.subplots(1, 2, figsize=(10, 4.2))
        phis = s["config"]["phis"]
        for ax, q in zip(axs, ("H_b", "Gamma_s")):
            for i, phi in enumerate(phis):
                for method, dx in (("stickslip", 1.0), ("naive", 1.04)):
                    r = [x for x in s["rows"] if x["method"] == method and x["phi"] == phi and "error" not in x]
                    if not r:
                        continue
                    ax.errorbar([x["dt"] * dx for x in r], [x[q] for x in r],
                                yerr=[x[q + "_err"] if np.isfinite(x[q + "_err"]) else 0 for x in r],
                                marker="o" if method == "stickslip" else "s", capsize=3,
                                ls="-" if method == "stickslip" else "--", color=f"C{i}",
                                label=f"{method}, {phi:g} deg")
            ax.set_xscale("log")
            ax.set_xlabel("dt (time units)")
            ax.set_ylabel(q)
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=7)
        c = s["config"]
        fig.suptitle(f"(c) N = {c['N']}: {c['replicas']} replicas x ({c['t_transient']:g} + "
                     f"{c['t_average']:g}) t.u. per point, +- standard error", fontsize=9)
        paths.append(Path(out) / f"{prefix}_stats.png")
        fig.tight_layout(); fig.savefig(paths[-1], dpi=120); plt.close(fig)
    return [str(p) for p in paths]


def _markdown(cfg, res, quick, lyap, partial) -> str:
    name = "workprec_quick" if quick else "workprec"
    L = [f"# Work-precision diagrams{' (quick smoke run: not a measurement)' if quick else ''}"
         f"{' (partial: still running)' if partial else ''}", "", "@@ENV@@", "",
         "Reference case (rho = 1, phi_s = 40 deg, J = 0.5), float64, RunSpec defaults for the catch "
         "tolerances (v_catch = theta_catch = 1e-3). Wall times: compile excluded, minimum of "
         f"{cfg['reps']} calls after a warm-up (parts a, b); `simulate`'s integration time per angle (part c). "
         "The machine is shared: absolute times are noisy, the curves' positions relative to each "
         "other are what counts.", ""]
    if "orbit" in res:
        o = res["orbit"]
        L += [f"## (a) One grain against its exact orbit (`{name}_orbit.png`)", "",
              f"phi = {o['config']['phi']:g} deg, {o['config']['periods']} periods ({o['window']:.4g} t.u.), "
              f"exact mean velocity {o['v_exact']:.12f}; dt adjusted to divide the window exactly. "
              "Fitted convergence order: "
              + ", ".join(f"{k} {v:.2f}" for k, v in o["orders"].items()) + ". A call of zero steps "
              "(the floor of these wall times: dispatch and the batch-of-one wrapping) takes "
              + ", ".join(f"{k} {v * 1e3:.2f} ms" for k, v in o["zero_step_call_s"].items()) + ".", "",
              "| curve | dt | rel. error of mean velocity | wall (ms) | sub-steps |", "|---|---|---|---|---|"]
        for r in o["rows"]:
            L.append(f"| {r['curve']} | {r['dt']:.5g} | {r['rel_err']:.2e} | {r['wall_s'] * 1e3:.2f} | {r['sub_steps']} |")
        L.append("")
    for t in res.get("traj", []):
        c, rr = t["config"], t["reference"]
        lam = t.get("lyapunov")
        L += [f"## (b) N = {c['N']} trajectory over a short horizon, phi = {c['phi']:g} deg (`{name}_traj.png`)", "",
              f"phi = {c['phi']:g} deg; one state prepared by a stickslip transient of {c['t_transient']:g} t.u. "
              f"(random start, seed {cfg['seed']}; {rr['held_start']} of {c['N']} layers held at the start), "
              f"then advanced {c['horizon']:g} t.u. by each method. Reference: stickslip at dt_ref = "
              f"{rr['dt']:.4g}; stickslip at 2 dt_ref differs from it by max|ds| = "
              f"{rr['err_vs_2dt_ref']['err_s']:.1e} rad, max|domega| = {rr['err_vs_2dt_ref']['err_omega']:.1e}. "
              + (f"Largest Lyapunov exponent of stickslip (`lyapunov.md`): lambda = {lam:.3f} per t.u., "
                 f"so chaos amplifies an error by at most about e^(lambda T) = {t['amplification']:.2g} "
                 "over the horizon." if lam is not None else "")
              + f" dt stability limit (N = {c['N']}): {t['dt_stability_limit']:.4g}.", "",
              "| method | dt | max abs(s - s_ref) (rad) | max abs(theta' - theta'_ref) | wall (ms) | sub-steps | "
              "crossings / catches / slips | held at end |",
              "|---|---|---|---|---|---|---|---|"]
        for r in t["rows"]:
            L.append(f"| {r['method']} | {r['dt']:.5g} | {fmt(r['err_s'], '.2e')} | {fmt(r['err_omega'], '.2e')} | "
                     f"{r['wall_s'] * 1e3:.1f} | {r['sub_steps']} | {r['crossings']} / {r['catches']} / "
                     f"{r['slips']} | {r['held_end']} |")
        L.append(f"| reference | {rr['dt']:.4g} | 0 | 0 | {rr['wall_s'] * 1e3:.1f} | {rr['sub_steps']} | "
                 f"{rr['crossings']} / {rr['catches']} / {rr['slips']} | {rr['held_end']} |")
        L.append("")
        iv = t.get("solve_ivp")
        if isinstance(iv, dict):
            L += [f"scipy `solve_ivp`: not compared here ({iv['skipped']}).", ""]
        elif iv:
            L += ["Against scipy `solve_ivp` with 2 N terminal events, re-indexing and restarting at each "
                  "(`benchmarks/speed/throughput.py: solve_ivp_pile`, atol = rtol / 100), from the same state to the "
                  "same reference; 'speed-up' = solve_ivp wall / stickslip wall at the same max abs(s - s_ref) "
                  "(log-log interpolation between the stickslip rows above; 'extrapolated' when outside them). "
                  f"'net': against the stickslip wall less one call of zero steps ({1e3 * t['zero_step_call_s']:.2f} ms: "
                  "dispatch, checks, the batch-of-one wrapping), i.e. what a long run costs per time unit.", "",
                  "| solve_ivp | rtol | max abs(s - s_ref) (rad) | max abs(theta' - theta'_ref) | wall (ms) | "
                  "RHS evals | events | stickslip wall at that error (ms) | speed-up | speed-up (net) | extrapolated |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
            for r in iv:
                L.append(f"| {r['method']} | {r['rtol']:g} | {r['err_s']:.2e} | {r['err_omega']:.2e} | "
                         f"{r['wall_s'] * 1e3:.1f} | {r['nfev']} | {r['events']} | "
                         f"{fmt(1e3 * r['stickslip_wall_at_err'] if r['stickslip_wall_at_err'] else None)} | "
                         f"**{fmt(r['speedup'])}** | {fmt(r.get('speedup_net'))} | {r['extrapolated']} |")
            L.append("")
    if "stats" in res:
        s = res["stats"]
        c = s["config"]
        L += [f"## (c) N = {c['N']} statistics against dt (`{name}_stats.png`)", "",
              f"{c['replicas']} replicas per point (random starts, the same seeds {cfg['seed']}.. at every dt), "
              f"transient {c['t_transient']:g} t.u., average {c['t_average']:g} t.u.; +- standard error over "
              f"replicas. z: distance to the stickslip value at the smallest dt in combined standard errors "
              f"(pass: z <= {Z_MAX:g}).", ""]
        if not quick and (c["replicas"] < 8 or c["t_transient"] < 2000 or c["t_average"] < 4000):
            L += ["Sized to the CPU budget of a shared 2-core machine; the full size (the transients of "
                  "`dtconv`) is `python -m benchmarks workprec --parts stats --replicas 8 --t-transient 2000 "
                  "--t-average 4000` (about 8x the compute of this run).", ""]
        L += ["| method | dt | phi (deg) | H_b | z(H_b) | Gamma_s | z(Gamma_s) | v_surface | sub-steps / step | wall (s) |",
              "|---|---|---|---|---|---|---|---|---|---|"]
        for r in s["rows"]:
            if "error" in r:
                L.append(f"| {r['method']} | {r['dt']:g} | {r['phi']:g} | failed: {r['error']} | | | | | | |")
                continue
            L.append(f"| {r['method']} | {r['dt']:g} | {r['phi']:g} | {r['H_b']:.3g} +- {fmt(r['H_b_err'], '.2g')} | "
                     f"{fmt(r.get('z_H_b'), '.2f')} | {r['Gamma_s']:.3g} +- {fmt(r['Gamma_s_err'], '.2g')} | "
                     f"{fmt(r.get('z_Gamma_s'), '.2f')} | {r['v_surface']:.3g} +- {fmt(r['v_surface_err'], '.2g')} | "
                     f"{r['sub_steps_per_step']:.3f} | {r['wall_s']:.1f} |")
        L.append("")
    L += _summary(res)
    L += [f"Raw numbers: `{name}.json`.", ""]
    return "\n".join(L)


def _order(rows, key, dt_max):
    """Log-log slope of rows[key] against dt over dt <= dt_max (None with < 2 points)."""
    r = [x for x in rows if x["dt"] <= dt_max * (1 + 1e-9) and np.isfinite(x[key]) and x[key] > 0]
    if len(r) < 2:
        return None
    return float(np.polyfit(np.log([x["dt"] for x in r]), np.log([x[key] for x in r]), 1)[0])


def _at(rows, dt, **match):
    for x in rows:
        if abs(x["dt"] - dt) <= 1e-3 * dt and all(x.get(k) == v for k, v in match.items()):
            return x
    return None


def _summary(res) -> list[str]:
    """The default step and why, read off this run's numbers (nothing hard-coded)."""
    L = ["## The default step: dt = 0.01", ""]
    if "orbit" in res:
        o = res["orbit"]
        a = _at(o["rows"], 0.01, curve="stickslip")
        b = _at(o["rows"], 0.01, curve="naive")
        if a and b:
            L.append(f"* (a) one grain at dt = 0.01: stickslip relative error {a['rel_err']:.1e} (order "
                     f"{o['orders'].get('stickslip', float('nan')):.2f}), naive {b['rel_err']:.1e} (order "
                     f"{o['orders'].get('naive', float('nan')):.2f}) in {b['wall_s'] / a['wall_s']:.2f} x the "
                     "stickslip wall time; at first order the naive method would need dt ~ "
                     f"{0.01 * a['rel_err'] / b['rel_err']:.0e} to match stickslip at dt = 0.01.")
    for t in res.get("traj", []):
        rows = [x for x in t["rows"] if x["method"] == "stickslip"]
        a = _at(rows, 0.01)
        b = _at([x for x in t["rows"] if x["method"] == "naive"], 0.01)
        h = _at(rows, 0.005)
        if a and b:
            o_lo = _order(rows, "err_s", 0.01)
            L.append(f"* (b) N = {t['config']['N']}, phi = {t['config']['phi']:g} deg, {t['config']['horizon']:g} t.u.: "
                     f"at dt = 0.01 stickslip max|ds| = {a['err_s']:.1e} rad, naive {b['err_s']:.1e} "
                     f"(x{b['err_s'] / a['err_s']:.0e}); "
                     + (f"dt = 0.005 gains x{a['err_s'] / h['err_s']:.1f} for x{h['wall_s'] / a['wall_s']:.1f} "
                        "the wall time; " if h else "")
                     + (f"fitted order of stickslip for dt <= 0.01: {o_lo:.1f} "
                        f"({a['catches']} catches, {a['slips']} slips in the window)." if o_lo is not None else ""))
    lo = [t for t in res.get("traj", []) if (_order([x for x in t["rows"] if x["method"] == "stickslip"],
                                                     "err_s", 0.01) or 4.0) < 2.0]
    if lo:
        L.append("* where layers are caught and released inside the horizon, the trajectory converges at "
                 "about first order only (the rows above): those events (decided with the tolerances "
                 "theta_catch, v_catch, a held set settled once per event) cost the scheme its order, while "
                 "a window without them shows the 4th order of RK4. The error stays orders of magnitude "
                 "below the naive method's and, in (c), below the statistical error bars.")
    if "stats" in res:
        rows = [x for x in res["stats"]["rows"] if "error" not in x]
        for phi in res["stats"]["config"]["phis"]:
            a = _at(rows, 0.01, method="stickslip", phi=phi)
            if a and a.get("z_H_b") is not None:
                L.append(f"* (c) phi = {phi:g} deg: stickslip at dt = 0.01 is z = {a['z_H_b']:.2f} (H_b) and "
                         f"{fmt(a.get('z_Gamma_s'), '.2f')} (Gamma_s) standard errors from the smallest dt.")
    if "traj" in res and res["traj"]:
        L.append(f"* the RK4 stability limit of the reference pile (N = {res['traj'][0]['config']['N']}, "
                 f"J = 0.5) is dt = {res['traj'][0]['dt_stability_limit']:.4g} (`dt_stability_limit`; "
                 "larger steps are refused).")
    if "traj" in res and res["traj"]:
        N = res["traj"][0]["config"]["N"]
        lim = res["traj"][0]["dt_stability_limit"]
        lim0 = dt_stability_limit(Params.from_degrees(N=N, J=0.0), RunSpec().omega0)
        cost = ""
        st = [x for x in res.get("stats", {}).get("rows", []) if x["method"] == "stickslip" and "error" not in x]
        w1, w2 = sum(x["wall_s"] for x in st if abs(x["dt"] - 0.01) < 1e-9), \
            sum(x["wall_s"] for x in st if abs(x["dt"] - 0.005) < 1e-9)
        if w1 > 0 and w2 > 0:
            cost = f" (dt = 0.005 took x{w2 / w1:.2f} the wall time in (c))"
        L += ["", f"So dt = 0.01 keeps the integrator's error small against the statistical error bars "
              f"of (c) (the z above), at a lower cost than dt = 0.005{cost}, and {lim / 0.01:.1f} x below the "
              f"stability limit of the reference pile. It is not a universal choice: the limit falls like "
              f"1/N and for J = 0 it is {lim0:.3g} at N = {N} (see `stress.md`); there `check_stable` "
              "refuses dt = 0.01 with a message naming dt and the limit.", ""]
    return L


def _load_lyapunov(out, quick):
    import json
    from pathlib import Path
    for name in (["lyapunov_quick", "lyapunov"] if quick else ["lyapunov"]):
        p = Path(out) / f"{name}.json"
        if p.exists():
            try:
                rows = json.loads(p.read_text())["results"]
                r = [x for x in rows if x["method"] == "stickslip"][0]
                return dict(lam=r["lam"], lam_err=r["lam_err"], source=str(p))
            except (KeyError, IndexError, ValueError):
                pass
    return None


def run(quick: bool, out: str, overrides: dict | None = None) -> dict:
    cfg = {k: (dict(v) if isinstance(v, dict) else v) for k, v in (QUICK if quick else FULL).items()}
    ov = {k: v for k, v in (overrides or {}).items() if v is not None}
    for k in ("seed", "parts", "reps"):
        if k in ov:
            cfg[k] = ov[k]
    for k in ("replicas", "t_transient", "t_average"):
        if k in ov:
            cfg["stats"][k] = ov[k]
    parts = [p.strip() for p in cfg["parts"].split(",") if p.strip()]
    bad = set(parts) - {"orbit", "traj", "stats"}
    if bad:
        raise ValueError(f"parts = {sorted(bad)}: must be among orbit, traj, stats")
    env = environment()
    name = "workprec_quick" if quick else "workprec"
    log(f"workprec: parts {parts}, {cfg}")
    lyap = _load_lyapunov(out, quick)
    res = {}

    def save(partial):
        plots = _plots(out, name, res)
        write_outputs(out, name, env, dict(config=cfg, lyapunov=lyap, plots=plots, partial=partial, **res),
                      _markdown(cfg, res, quick, lyap, partial))
        return plots

    from pathlib import Path
    Path(out).mkdir(parents=True, exist_ok=True)
    for i, part in enumerate(parts):
        log(f"workprec ({part}) ...")
        if part == "orbit":
            res["orbit"] = orbit_part(cfg["orbit"], cfg["reps"])
        elif part == "traj":
            res["traj"] = [traj_part(dict(cfg["traj"], phi=phi), cfg["reps"], cfg["seed"],
                                     lyap if phi == cfg["traj"]["phis"][0] else None)
                           for phi in cfg["traj"]["phis"]]
        else:
            res["stats"] = stats_part(cfg["stats"], cfg["seed"])
        plots = save(partial=i < len(parts) - 1)
    log(f"workprec: wrote {out}/{name}.md, .json and {plots}")
    return res
