"""Quasi-Gaussian fluctuation-dissipation (FDT) estimate of d<H_b>/dphi (and d/drho) of the
chaotic N = 50 pile, optionally blended with the exact short-time tangent response, against
the 64-replica ensemble finite differences of docs/sensitivity_chaotic.md.

``python -m benchmarks.studies.fdt_response [--phi 20] [--wrt phi,rho] [--traj 16] [--length 6000]
[--transient 2000] [--sample 0.5] [--out runs/fdt] [--analyse-only]``

Results of the run at 18, 20 and 22 deg (negative): ``docs/benchmarks/fdt_response.md`` and
section 6 of ``docs/sensitivity_chaotic.md``. The samples (``fdt_<phi>.npz``) are ~230 MB per
angle at the defaults, so ``--out`` defaults to ``runs/fdt``, not to ``docs/``.

What it measures. For dx/dt = F(x; p), x = (theta_n, theta'_n) of every layer (theta wrapped in
its trap cell, the state the integrator carries), a parameter perturbation delta F = dF/dp acts
on the velocity equations only: delta F_omega = P W dg/dp (P the constrained inverse of the
current held set, held rows zero; ``jax.jvp`` of ``stickslip.acceleration`` w.r.t. phi or rho). The
linear response of a stationary mean <A> is

    d<A>/dp = int_0^inf R_A(t) dt,   R_A(t) = Cov(A(x(t)), B(x(0))),
    B = -div(rho_inv delta F) / rho_inv = delta F . s(x) - div delta F,   s = -grad log rho_inv,

and the quasi-Gaussian approximation replaces the invariant density by the Gaussian of the
sampled mean mu and covariance C: s = C^+ (x - mu) on the components that fluctuate (layers held
for the whole run are dropped). div delta F = 0 for phi (delta F depends on the angles only) and
-2 sum_n P_nn W_n |theta'_n| for rho. Regularisations compared (all from the same samples):
``corr_eps``: pseudo-inverse of the correlation matrix, relative eigenvalue cut-off eps;
``raw_eps``: the same on the covariance itself; ``tik``: (C + t mean(diag C) I)^-1;
``heldcut f``: only the layers held at most a fraction f of the time; ``omega_only`` /
``omega_diag``: a Gaussian of the velocities alone (full / independent); ``omega_diag_free``:
independent Gaussians of each layer's velocity fitted to its free samples only (score 0 while
held, where delta F = 0 anyway): the delta mass of the held state left out of the moments.

A = the H_b-weighted velocity profile: H_b = 4 Q^2 / (3 E) of the mean profile v_n = sum_{m<=n} u_m
(u_m = d x_m / dt, x_m the exact relative displacement of ``granjax.model.displacement``), so
dH_b/dp = sum_n w_n d<u_n>/dp with w_n = sum_{m>=n} dH_b/dv_m at the mean profile. The running
integral I(T) = int_0^T R(t) dt is computed exactly as Cov(X(t0 + T) - X(t0), B(t0)),
X = sum_n w_n x_n (displacements, so no quadrature error); R(t) is its slope. I(T) against T is
the step response of <H_b>; ``late`` = the mean of I(t) over [300, 600], the analogue of the FD
read over [300, 600]. Error bars: spread of the independent trajectories' own estimates.

Blended: I_blend(T) = S_exact(t_b) + I_FDT(T) - I_FDT(t_b), with S_exact(t_b) the exact
step response at lag t_b (``windowed_gradient``'s ``response``: the tangent's d<v>/dp over the
last lag interval before t_b, saltation included; I_FDT averaged over the same interval),
run from the trajectories' final states.

Checks: the t = 0 identity R(0) = E[grad A . delta F] (exact under the true density: Stein's
identity for the Gaussian), computed from the same samples with and without the Gaussian, and
I_FDT(t) = S_FDT(t) against the exact tangent step response S(t) for t <= 4 (``short``).

Writes ``fdt_<phi>.npz`` (the samples) and ``fdt_<phi>.json`` (the estimates) under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np

from ..common import command_line, environment, log

FD_REF = {  # docs/sensitivity_chaotic.md, 64 replicas, read over [300, 600]
    18.0: dict(phi=(37.9, 4.2), rho=(-0.56, 0.66)),
    20.0: dict(phi=(75.6, 3.9), rho=(-8.59, 1.3)),
    22.0: dict(phi=(107.0, 6.8), rho=(-14.7, 2.3)),
}
TCS = [0.5, 1, 2, 4, 10, 20, 50, 100, 200, 300, 400, 500, 600]


# ----------------------------------------------------------------------------- sampling

def sample(phi_deg, wrt, traj, length, transient, dt_sample, seed, out_dir):
    import equinox as eqx
    import jax
    import jax.numpy as jnp
    from jax import lax

    from granjax import internal
    from granjax.params import Params, RunSpec
    from granjax.sensitivity import shadowing as sh
    from granjax.sensitivity.table import as_float
    from granjax.system import make_system

    p = as_float(Params.from_degrees(N=50, phi=phi_deg))
    run = RunSpec(dt=0.01, t_transient=transient, t_average=0.0, replicas=traj, seed=seed)
    dyn = sh.dynamics(run)
    sub = int(round(dt_sample / run.dt))
    if not 1 <= sub <= dyn.chunk:
        raise ValueError(f"--sample {dt_sample:g} must lie between dt = {run.dt:g} and "
                         f"{dyn.chunk * run.dt:g} time units (one chunk of the integrator)")
    blk_t = 500.0
    n_blk = int(round(length / blk_t))
    n_per = int(round(blk_t / dt_sample))

    def dF(params, st):
        """delta F_omega for each p in wrt (jvp of the acceleration), and div delta F."""
        out = []
        for w in wrt:
            f = lambda v: internal.acceleration(make_system(params.replace(**{w: v})), st.P, st.theta, st.omega)
            out.append(jax.jvp(f, (getattr(params, w),), (jnp.ones_like(getattr(params, w)),))[1])
        sys_ = make_system(params)
        div_rho = -2.0 * jnp.sum(jnp.diagonal(st.P) * sys_.W * jnp.abs(st.omega))
        return jnp.stack(out), div_rho

    @eqx.filter_jit
    def block(params, c):
        sys_ = make_system(params)

        def body(cc, _):
            cc = internal.advance_chunk(sys_, cc, sub, dyn, "lax")
            st = cc.st
            d, dv = dF(params, st)
            return cc, (st.theta, st.omega, sys_.displacement(st.theta, st.k), d, dv, st.held)
        return lax.scan(body, c, None, length=n_per)

    t0 = time.perf_counter()
    states = sh.prepare_states(p, run, mothers=traj, per_mother=1, spacing=0.0, flowing=12)
    t_prep = time.perf_counter() - t0
    log(f"phi = {phi_deg} deg: {traj} states after {transient} time units ({t_prep:.0f} s)")
    TH, OM, X, DF, DV, HE = [], [], [], [], [], []
    t1 = time.perf_counter()
    finals = []
    for r, c in enumerate(states):
        parts = []
        for b in range(n_blk):
            c, o = block(p, c)
            sh.raise_if_bad(c, p, run, "fdt sampling")
            parts.append([np.asarray(a) for a in o])
        finals.append(c)
        cat = [np.concatenate([q[i] for q in parts]) for i in range(6)]
        TH.append(cat[0].astype(np.float32)); OM.append(cat[1].astype(np.float32)); X.append(cat[2])
        DF.append(cat[3].astype(np.float32)); DV.append(cat[4]); HE.append(cat[5])
        log(f"  trajectory {r + 1}/{traj}: {length:g} time units ({time.perf_counter() - t1:.0f} s)")
    t_samp = time.perf_counter() - t1
    path = Path(out_dir) / f"fdt_{phi_deg:g}.npz"
    np.savez(path, theta=np.stack(TH), omega=np.stack(OM), x=np.stack(X), dF=np.stack(DF),
             div_rho=np.stack(DV), held=np.stack(HE), wrt=np.array(wrt), dt_sample=dt_sample,
             phi=phi_deg, phi_s=float(p.phi_s), t_prep=t_prep, t_samp=t_samp, transient=transient)
    log(f"samples -> {path} ({t_samp:.0f} s sampling)")
    return finals, p, run, t_prep + t_samp


def windowed(finals, p, run, wrt, tau=4.0, n_sub=8, windows=8):
    """Exact short-time response (tangent, saltation included) from the final states."""
    from granjax.params import RunSpec
    from granjax.sensitivity import shadowing as sh
    r2 = RunSpec(dt=run.dt, t_transient=0.0, t_average=tau * windows, replicas=len(finals), seed=0)
    t0 = time.perf_counter()
    res = sh.windowed_gradient(p, r2, "H_b", tuple(wrt), tau=tau, n_sub=n_sub, states=finals)
    log(f"windowed tangent (tau = {tau:g}, {len(finals)} x {windows} windows): "
        f"{time.perf_counter() - t0:.0f} s")
    return dict(by_tau=res["diagnostics"]["by_tau"], value=res["value"], wall_s=time.perf_counter() - t0)


# ----------------------------------------------------------------------------- analysis

def _hb_weights(v):
    """(w, H_b) of a mean profile v: H_b by the project's one definition
    (``granjax.sensitivity.shadowing.flow_observable``) and w_n = sum_{m>=n} dH_b/dv_m by autodiff."""
    import jax

    from granjax.sensitivity.shadowing import flow_observable
    Hb, g = jax.value_and_grad(lambda u: flow_observable("H_b", u))(np.asarray(v, float))
    return np.flip(np.cumsum(np.flip(np.asarray(g)))), float(Hb)


def _xcorr_int(X, Bc, L):
    """I(l) = mean_i (X_{i+l} - X_i) Bc_i for l = 0..L (one trajectory), by FFT."""
    S = len(X)
    n = 1 << int(math.ceil(math.log2(2 * S)))
    fx, fb = np.fft.rfft(X, n), np.fft.rfft(Bc, n)
    cc = np.fft.irfft(fx * np.conj(fb), n)[: L + 1]  # sum_i X_{i+l} Bc_i
    cnt = S - np.arange(L + 1)
    cumXB = np.cumsum(X * Bc)  # sum_{i < S-l} X_i Bc_i
    first = cumXB[S - 1 - np.arange(L + 1)]
    return (cc - first) / cnt


def analyse(path, tmax=600.0, windowed_res=None, t_b=(2.0, 4.0)):
    d = np.load(path)
    th, om, x = d["theta"].astype(float), d["omega"].astype(float), d["x"]
    dF, divr, wrt = d["dF"].astype(float), d["div_rho"], [str(w) for w in d["wrt"]]
    ds = float(d["dt_sample"])
    phi = float(d["phi"])
    R, S, N = th.shape
    T_traj = (S - 1) * ds
    # mean profile and H_b weights (from the displacement increments: exact)
    v_r = np.cumsum((x[:, -1] - x[:, 0]) / T_traj, axis=-1)
    w, Hb = _hb_weights(v_r.mean(0))
    Hb_r = [_hb_weights(v)[1] for v in v_r]
    half = S // 2
    Hb_h = [_hb_weights(np.cumsum((x[:, e] - x[:, s]).mean(0) / ((e - s) * ds)))[1]
            for s, e in ((0, half), (half, S - 1))]
    X = x @ w  # (R, S)
    u = -np.cos(th) * om  # instantaneous d x_n / dt
    a = u @ w
    held_frac = d["held"].mean((0, 1))
    z_all = np.concatenate([th, om], -1)  # (R, S, 2N)
    sd = z_all.reshape(-1, 2 * N).std(0)
    act = sd > 1e-9
    n_act_om = int(act[N:].sum())
    L = int(round(tmax / ds))
    out = dict(phi=phi, trajectories=R, length=T_traj, dt_sample=ds, H_b=Hb,
               H_b_err=float(np.std(Hb_r, ddof=1) / math.sqrt(R)), H_b_halves=Hb_h,
               held_fraction=held_frac.tolist(), active_theta=int(act[:N].sum()),
               active_omega=n_act_om, t_prep=float(d["t_prep"]), t_samp=float(d["t_samp"]),
               tmax=tmax, results={})
    lags = np.arange(L + 1) * ds
    sel = (lags >= tmax / 2) & (lags <= tmax)
    ac = a - a.mean()

    def fdt(score, F, div, wname):
        """Running integral I(T) of R(t) = Cov(a(t), B(0)), B = dF . score_omega - div."""
        B = np.sum(F * score, -1) - div
        Bc = B - B.mean()
        R0 = float(np.mean(ac * Bc))
        R0_r = (ac * Bc).mean(1)
        R0_err = float(R0_r.std(ddof=1) / math.sqrt(R))
        I = np.stack([_xcorr_int(X[r], Bc[r], L) for r in range(R)])  # (R, L+1)
        Im, Ie = I.mean(0), I.std(0, ddof=1) / math.sqrt(R)
        late_r = I[:, sel].mean(1)
        row = dict(R0=R0, R0_err=R0_err, B_mean=float(B.mean()), B_std=float(B.std()),
                   I={f"{t:g}": [float(Im[int(round(t / ds))]), float(Ie[int(round(t / ds))])]
                      for t in TCS if t <= tmax},
                   late=[float(late_r.mean()), float(late_r.std(ddof=1) / math.sqrt(R))],
                   late_per_traj=late_r.tolist())
        for (t1, t2) in ((0, 2), (2, 10), (10, 50), (50, 100), (100, 200), (200, 300), (300, 600)):
            if t2 > tmax:
                continue
            i1, i2 = int(round(t1 / ds)), int(round(t2 / ds))
            slp = (I[:, i2] - I[:, i1]) / (t2 - t1)
            row.setdefault("R_mean_over", {})[f"{t1}-{t2}"] = [float(slp.mean()), float(slp.std(ddof=1) / math.sqrt(R))]
        if windowed_res is not None:
            # exact step response S(t) at short t: the tangent's d<v>/dp over the lag interval
            # (s_(j-1), s_j] (``response``; the first interval: ``grad``), against the FDT's
            # I(t) = S_FDT(t) averaged over the same interval (trapezoid of the samples)
            short = []
            S_ex = {}
            for j, b in enumerate(windowed_res["by_tau"]):
                src, srce = (b["response"], b["response_err"]) if "response" in b else (b["grad"], b["grad_err"])
                s1, s0 = b["lag"], (windowed_res["by_tau"][j - 1]["lag"] if j else 0.0)
                i0, i1 = int(round(s0 / ds)), int(round(s1 / ds))
                f_r = 0.5 * (I[:, i0] + I[:, i1])
                S_ex[s1] = (src[wname], srce[wname], f_r)
                short.append([s1, src[wname], srce[wname], float(f_r.mean()), float(f_r.std(ddof=1) / math.sqrt(R))])
            row["short"] = short
            for tb in t_b:
                if tb in S_ex:
                    ex, exe, f_r = S_ex[tb]
                    bl = late_r - f_r + ex
                    row[f"blend_tb{tb:g}"] = dict(
                        exact_S_tb=[ex, exe], fdt_S_tb=[float(f_r.mean()), float(f_r.std(ddof=1) / math.sqrt(R))],
                        late=[float(bl.mean()), float(math.hypot(bl.std(ddof=1) / math.sqrt(R), exe))])
        return row

    held = d["held"]
    flat = lambda q: q.reshape(-1, q.shape[-1])

    def gauss(mask_layers, mode, par):
        """Score on the omega components, (R, S, N), of a Gaussian of the (theta, omega) of the
        layers in mask_layers (and fluctuating). mode: corr (pseudo-inverse of the correlation
        matrix, relative cut-off par), raw (of the covariance), tik (C + par * mean(diag C) I),
        om (omega block only, correlation pseudo-inverse), diag (omega, independent),
        diagfree (omega, independent, moments of the free samples of each layer)."""
        sc = np.zeros(om.shape)
        if mode in ("diag", "diagfree"):
            for n in np.nonzero(mask_layers & act[N:])[0]:
                if mode == "diag":
                    m_, s2 = om[..., n].mean(), om[..., n].var()
                    sc[..., n] = (om[..., n] - m_) / s2
                else:
                    fr = ~held[..., n]
                    if fr.sum() < 10:
                        continue
                    m_, s2 = om[..., n][fr].mean(), om[..., n][fr].var()
                    sc[..., n] = np.where(fr, (om[..., n] - m_) / s2, 0.0)
            return sc, None
        if mode == "om":
            cm = np.concatenate([np.zeros(N, bool), mask_layers]) & act
        else:
            cm = np.concatenate([mask_layers, mask_layers]) & act
        zs = z_all[..., cm]
        mu, sg = flat(zs).mean(0), flat(zs).std(0)
        if mode in ("corr", "om"):
            zt = (zs - mu) / sg
            lam, V = np.linalg.eigh(np.cov(flat(zt), rowvar=False))
            keep = lam > par * lam.max()
            s_ = (zt @ ((V[:, keep] / lam[keep]) @ V[:, keep].T)) / sg
            kept = int(keep.sum())
        elif mode == "raw":
            lam, V = np.linalg.eigh(np.cov(flat(zs), rowvar=False))
            keep = lam > par * lam.max()
            s_ = (zs - mu) @ ((V[:, keep] / lam[keep]) @ V[:, keep].T)
            kept = int(keep.sum())
        else:  # tik
            C = np.cov(flat(zs), rowvar=False)
            s_ = (zs - mu) @ np.linalg.inv(C + par * np.mean(np.diag(C)) * np.eye(len(C)))
            kept = None
        full = np.zeros(z_all.shape)
        full[..., cm] = s_
        return full[..., N:], kept

    allm = np.ones(N, bool)
    variants = [(f"corr_eps{e:g}", allm, "corr", e) for e in (1e-1, 1e-2, 1e-4, 0.0)]
    variants += [(f"raw_eps{e:g}", allm, "raw", e) for e in (1e-1, 1e-2, 1e-3, 1e-4)]
    variants += [(f"tik{e:g}", allm, "tik", e) for e in (1e-2, 1e-1, 1.0)]
    variants += [(f"heldcut{f:g}", held_frac <= f, "corr", 0.0) for f in (0.02, 0.1, 0.3, 0.6, 0.9)]
    variants += [("omega_only", allm, "om", 0.0), ("omega_diag", allm, "diag", 0.0),
                 ("omega_diag_free", allm, "diagfree", 0.0),
                 ("omega_diag_free_heldcut0.3", held_frac <= 0.3, "diagfree", 0.0)]
    for k, wname in enumerate(wrt):
        F = dF[:, :, k]
        r0x = np.sum(-w * np.cos(th) * F, -1).mean(1)
        out["results"][wname] = dict(R0_exact=float(r0x.mean()),
                                     R0_exact_err=float(r0x.std(ddof=1) / math.sqrt(R)), variants={})
    for label, mask, mode, par in variants:
        sc, kept = gauss(mask, mode, par)
        for k, wname in enumerate(wrt):
            div = divr if wname == "rho" else np.zeros_like(divr)
            r = fdt(sc, dF[:, :, k], div, wname)
            r["kept"] = kept
            r["layers"] = int((mask & act[N:]).sum())
            out["results"][wname]["variants"][label] = r
    return out


def report(out, ref):
    L = []
    L.append(f"phi = {out['phi']:g} deg: {out['trajectories']} trajectories x {out['length']:g} "
             f"time units (sampled every {out['dt_sample']:g}); H_b = {out['H_b']:.2f} +- "
             f"{out['H_b_err']:.2f} (halves {out['H_b_halves'][0]:.2f}, {out['H_b_halves'][1]:.2f}); "
             f"active theta/omega components {out['active_theta']}/{out['active_omega']}")
    for wname, res in out["results"].items():
        fd, fde = ref.get(wname, (float("nan"), float("nan")))
        L.append(f"  d<H_b>/d{wname}: FD reference {fd:g} +- {fde:g};  exact R(0) = {res['R0_exact']:.4g}"
                 f" (per time unit); late = mean of I(t) over [tmax/2, tmax]")
        for label, r in res["variants"].items():
            late, le = r["late"]
            z = (late - fd) / math.hypot(le, fde)
            Is = "  ".join(f"I({t})={v[0]:.3g}+-{v[1]:.2g}" for t, v in r["I"].items()
                           if t in ("1", "4", "20", "100", "300", "600"))
            bl = ""
            if "blend_tb4" in r:
                b = r["blend_tb4"]
                zb = (b["late"][0] - fd) / math.hypot(b["late"][1], fde)
                bl = f" | blend(t_b=4) late {b['late'][0]:.3g}+-{b['late'][1]:.2g} z={zb:.2f} (exact S(3.75)={b['exact_S_tb'][0]:.3g}, FDT={b['fdt_S_tb'][0]:.3g})"
            L.append(f"    {label:26s} layers={r['layers']:>2} kept={r.get('kept', '-')!s:>4} R0={r['R0']:.4g} late[{out['tmax'] / 2:g},{out['tmax']:g}]={late:.4g}+-{le:.2g} "
                     f"z={z:.2f} | {Is}{bl}")
    return "\n".join(L)


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m benchmarks.studies.fdt_response",
                                 description=__doc__.split("\n")[0])
    ap.add_argument("--phi", type=float, default=20.0)
    ap.add_argument("--wrt", default="phi")
    ap.add_argument("--traj", type=int, default=16)
    ap.add_argument("--length", type=float, default=6000.0)
    ap.add_argument("--transient", type=float, default=2000.0)
    ap.add_argument("--sample", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tmax", type=float, default=600.0)
    ap.add_argument("--no-windowed", action="store_true")
    ap.add_argument("--analyse-only", action="store_true")
    ap.add_argument("--out", default="runs/fdt", help="samples, JSON and text report (default runs/fdt)")
    a = ap.parse_args(argv)
    import jax
    jax.config.update("jax_enable_x64", True)  # float64, the reference precision (sampling and H_b)
    wrt = [w for w in a.wrt.split(",") if w]
    os.makedirs(a.out, exist_ok=True)
    path = Path(a.out) / f"fdt_{a.phi:g}.npz"
    t0 = time.perf_counter()
    wres = None
    wpath = Path(a.out) / f"fdt_{a.phi:g}_windowed.json"
    if not a.analyse_only:
        finals, p, run, _ = sample(a.phi, wrt, a.traj, a.length, a.transient, a.sample, a.seed, a.out)
        if not a.no_windowed:
            wres = windowed(finals, p, run, wrt)
            wpath.write_text(json.dumps(wres))
    elif wpath.exists():
        wres = json.loads(wpath.read_text())
    out = analyse(path, a.tmax, wres)
    out["wall_s"] = time.perf_counter() - t0
    out["environment"] = environment("benchmarks.studies.fdt_response")
    out["command"] = command_line("benchmarks.studies.fdt_response")
    (Path(a.out) / f"fdt_{a.phi:g}.json").write_text(json.dumps(out, indent=1))
    txt = report(out, FD_REF.get(a.phi, {}))
    print(txt)
    (Path(a.out) / f"fdt_{a.phi:g}.txt").write_text(txt + "\n")


if __name__ == "__main__":
    main()
