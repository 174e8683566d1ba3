"""Energy budget of one 50-time-unit run (24 deg, dt = 0.005, default tolerance), the previous
granjax.full against the current one, in one process (docs/full_model.md section 4).

    git show dd50e19:granjax/full.py > /tmp/full_orig.py
    PYTHONPATH=. python docs/full_model/budget_check.py N [/tmp/full_orig.py]

The current model runs on the shared driver (``granjax.full.run_full_batch``: ``FullModel`` on
``granjax.drivers.run_batch``), one pile (``lax.map``, the default layout) and vmapped
(``batching="vmap"``); the old file keeps its own driver.
"""
import dataclasses
import importlib.util
import sys

import jax
import numpy as np

jax.config.update("jax_enable_x64", True)
from granjax import full  # noqa: E402
from granjax.params import Params, RunSpec  # noqa: E402

spec = importlib.util.spec_from_file_location("granjax._full_orig", sys.argv[2] if len(sys.argv) > 2 else "/tmp/full_orig.py")
orig = importlib.util.module_from_spec(spec); sys.modules["granjax._full_orig"] = orig; spec.loader.exec_module(orig)
N = int(sys.argv[1]); p = Params.from_degrees(N=N, phi=24.0)
run = RunSpec(dt=0.005, t_transient=0, t_average=50, batches=4)


def rep(tag, raw):
    sc = full.energy_scale(N)
    raw = {k: np.asarray(v) for k, v in raw.items()}
    b = (raw["energy_start"] - raw["energy_end"] - raw["dissipated"]).ravel()[0] / sc
    print(f"{tag:<22} shocks {int(raw['n_hops'].sum())} budget {b:.3g} drift {raw['max_drift'].max()/sc:.3g} minloss {raw['min_event_loss'].min():.3g}", flush=True)


raw, w, c = orig.run_full_batch(p, run, progress=False); rep("orig vmapped", raw)
raw, w, c = full.run_full_batch(p, run, progress=False); rep("new single", raw)
raw, w, c = full.run_full_batch(p, dataclasses.replace(run, batching="vmap"), progress=False); rep("new vmapped", raw)
