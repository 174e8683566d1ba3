"""N = 50, both models on the same descending staircase, longer than `granjax reproduce`'s
full-mode full_compare stage (300 + 300 time units per angle instead of 50 + 50).

    PYTHONPATH=. python docs/full_model/n50_staircase.py OUT_DIR [PHI_DEG ...]

Angles default to 30 26 22 18 (the first run); giving more (e.g. 30 26 22 18 16 14 12 10)
runs the same staircase further down to bracket phi_d.

Writes OUT_DIR/n50.json (per model: H_b, Gamma_s, v_top with standard errors, flowing flags,
phi_d bracket, phi_half, fit), the figure OUT_DIR/n50.png (H_b, v_N and Gamma_s against phi
for the three models, the full model's phi_d bracket shaded) and checkpoints each staircase in
OUT_DIR/.state (rerun to resume).

    PYTHONPATH=. python docs/full_model/n50_staircase.py --plot JSON PNG

redraws the figure from a finished run's JSON (no simulation)."""

import json
import sys
import time
from pathlib import Path

import numpy as np

import granjax
from granjax.full import compare as C
from granjax.full.compare import one_grain_table

STYLES = {"full": ("k", "o", "-", "full model, Eqs. (5)-(6)"),
          "rho1": ("tab:blue", "s", "--", "Eq. (7), rho = 1"),
          "rho_paper": ("tab:red", "^", ":", "Eq. (7), rho = sin^2(phi_s)/phi_s")}


def plot(data: dict, path) -> None:
    """H_b, v_N and Gamma_s against phi for the three models (error bars: standard error over
    the replicas; open markers: every replica at rest), the full model's phi_d bracket shaded."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a, nums = data["arrays"], data["numbers"]["50"]
    phis = np.asarray(a["N50_phis"])
    fig, axs = plt.subplots(1, 3, figsize=(13, 4), layout="constrained")
    for name, (c, m, ls, lab) in STYLES.items():
        fl = np.asarray(a[f"N50_{name}_flowing"], bool)
        for ax, q in zip(axs, ("H_b", "v_top", "Gamma_s")):
            y, e = np.asarray(a[f"N50_{name}_{q}"]), np.asarray(a[f"N50_{name}_{q}_err"])
            ax.errorbar(phis, y, yerr=e, fmt=m, ls=ls, color=c, ms=4, lw=1, label=lab)
            ax.plot(phis[~fl], y[~fl], m, color=c, mfc="white", ms=7)
    d = nums["full"]
    for ax in axs:
        if d.get("phi_d_rest_deg") is not None and d.get("phi_d_flow_deg") is not None:
            ax.axvspan(d["phi_d_rest_deg"], d["phi_d_flow_deg"], color="0.85", zorder=0,
                       label="phi_d bracket, full model")
        ax.set_xlabel("incline angle phi [deg]")
    axs[0].axhline(50, color="0.6", lw=0.8, ls="--")
    axs[0].set(ylabel="flow depth H_b [d]", title="N = 50: H_b (open: at rest)")
    axs[1].set(ylabel="top-layer velocity v_N [(g d)^1/2]", yscale="symlog",
               title="v_N (symlog scale)")
    axs[2].set(ylabel="surface shear Gamma_s", title="Gamma_s (0: rigid block or rest)")
    axs[0].legend(fontsize=7)
    st = data["spec"]["50"]
    fig.suptitle(f"Descending staircase, {st['replicas']} replicas x {st['t_transient']:g} + "
                 f"{st['t_average']:g} time units per angle, dt = 0.01 "
                 "(docs/full_model/n50_staircase.py)", fontsize=9)
    fig.savefig(str(path), dpi=110)
    plt.close(fig)


if sys.argv[1:2] == ["--plot"]:
    plot(json.load(open(sys.argv[2])), sys.argv[3])
    sys.exit(0)
granjax.enable_x64()
out = Path(sys.argv[1])
out.mkdir(parents=True, exist_ok=True)
phis = [float(a) for a in sys.argv[2:]] or [30.0, 26.0, 22.0, 18.0]
spec = {50: dict(phis=phis, t_transient=300.0, t_average=300.0, replicas=2,
                 batches=3)}
g = one_grain_table(np.radians(40.0), 0.5, np.array([20.0, 30.0]))
t0 = time.perf_counter()
arrays, nums = C.compare_piles(spec, dt=0.01, seed=0, energy_tol=1e-10, rho_paper=g["rho_paper"],
                               say=print, checkpoint=out / ".state", resume=True)
keep = {k: np.asarray(v).tolist() for k, v in arrays.items()
        if any(k.endswith(s) for s in ("_H_b", "_H_b_err", "_Gamma_s", "_Gamma_s_err", "_v_top",
                                       "_v_top_err", "_flowing", "_phis", "_max_drift",
                                       "_sub_steps_per_step"))}
json.dump(dict(spec={str(k): v for k, v in spec.items()}, arrays=keep, numbers=nums,
               wall_s=time.perf_counter() - t0), open(out / "n50.json", "w"), indent=1, default=str)
plot(json.load(open(out / "n50.json")), out / "n50.png")
print("wrote", out / "n50.json", "and n50.png", f"{time.perf_counter() - t0:.0f} s")
