"""N = 50, both models on the same descending staircase, longer than `granjax reproduce`'s
full-mode full_compare stage (300 + 300 time units per angle instead of 50 + 50).

    PYTHONPATH=. python docs/full_model/n50_staircase.py OUT_DIR

Writes OUT_DIR/n50.json (per model: H_b, Gamma_s, v_top with standard errors, flowing flags,
phi_d bracket, phi_half, fit) and checkpoints each staircase in OUT_DIR/.state (rerun to
resume)."""

import json
import sys
import time
from pathlib import Path

import numpy as np

import granjax
from granjax import compare_full as C
from granjax.compare_full import one_grain_table

granjax.enable_x64()
out = Path(sys.argv[1])
out.mkdir(parents=True, exist_ok=True)
spec = {50: dict(phis=[30.0, 26.0, 22.0, 18.0], t_transient=300.0, t_average=300.0, replicas=2,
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
print("wrote", out / "n50.json", f"{time.perf_counter() - t0:.0f} s")
