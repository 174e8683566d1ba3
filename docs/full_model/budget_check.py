"""Energy budget of one 50-time-unit run (24 deg, dt = 0.005, default tolerance), the previous
granjax.full against the current one, in one process (docs/full_model.md section 4).

    git show dd50e19:granjax/full.py > /tmp/full_orig.py
    PYTHONPATH=. python docs/full_model/budget_check.py N [/tmp/full_orig.py]
"""
import sys, time, importlib.util
import jax, jax.numpy as jnp, numpy as np
jax.config.update("jax_enable_x64", True)
from granjax import full, drivers
from granjax.params import Params, RunSpec
spec = importlib.util.spec_from_file_location("granjax._full_orig", sys.argv[2] if len(sys.argv) > 2 else "/tmp/full_orig.py")
orig = importlib.util.module_from_spec(spec); sys.modules["granjax._full_orig"] = orig; spec.loader.exec_module(orig)
N = int(sys.argv[1]); p = Params.from_degrees(N=N, phi=24.0)
run = RunSpec(dt=0.005, t_transient=0, t_average=50, batches=4)
def rep(tag, raw):
    sc = full.energy_scale(N)
    b = (raw["energy_start"] - raw["energy_end"] - raw["dissipated"]).ravel()[0] / sc
    print(f"{tag:<22} shocks {int(raw['n_hops'].sum())} budget {b:.3g} drift {raw['max_drift'].max()/sc:.3g} minloss {raw['min_event_loss'].min():.3g}", flush=True)
raw, w, c = orig.run_full_batch(p, run, progress=False); rep("orig vmapped", raw)
raw, w, c = full.run_full_batch(p, run, progress=False); rep("new single", raw)
# new, vmapped batch of one
flat = drivers.batch_params(p, 1, 1); static, dyn = drivers.split_run(run)
cc = full._start_batch(flat, jax.random.PRNGKey(0)[None], static, dyn)
cc = full._advance_batch(flat, cc, jnp.asarray(run.n_steps(50.0)), static, dyn, None)
raw = full._outputs(cc, jnp.zeros((1, 2, N)), cc.st.k); raw = {k: np.asarray(v) for k, v in raw.items()}; rep("new vmapped", raw)
