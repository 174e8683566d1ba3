"""Every core by default: the CLI makes one CPU device per core, and the reproduction's stages
run their piles as batches (parameter sets together) with the numbers of one pile at a time."""

import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


def _env():
    env = dict(os.environ)
    env.pop("XLA_FLAGS", None)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["GRANJAX_NO_CACHE"] = "1"
    return env


def test_cli_sweep_uses_every_core_by_default_with_the_numbers_of_one_device():
    from granjax import sharding

    args = ["sweep", "--N", "4", "--phi-range", "20", "24", "4", "--dt", "0.01",
            "--t-transient", "2", "--t-average", "4", "--replicas", "2", "--batches", "2",
            "--json", "--no-progress"]
    out = {}
    for key, extra in (("auto", []), ("one", ["--devices", "1"])):
        r = subprocess.run([sys.executable, "-m", "granjax", *args, *extra], env=_env(),
                           capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr[-2000:]
        out[key] = json.loads(r.stdout)
    assert out["auto"]["devices_used"] == min(sharding.usable_cores(), 4)
    assert out["one"]["devices_used"] == 1
    for a, b in zip(out["auto"]["results"], out["one"]["results"]):
        assert a["v_mean"] == b["v_mean"] and a["H_b"] == b["H_b"]


def test_parameter_sets_run_together_give_each_set_its_numbers_alone(tmp_path):
    from granjax import reproduce as R

    cfg = R.tiny_config()
    plan = R.stages_for(["fig8"])  # sets ref and rho2
    together = R.Reproduction(cfg, tmp_path / "a", progress=False, log=io.StringIO(), plan=plan)
    ref = together.stage(("set", "ref"))
    assert ("set", "rho2") in together.cache  # run with ref, in one batch
    assert set(together.walls) == {"set_ref", "set_rho2"}
    alone = R.Reproduction(cfg, tmp_path / "b", progress=False, log=io.StringIO(), devices=None)
    for name, res in (("ref", ref), ("rho2", together.stage(("set", "rho2")))):
        one = alone.stage(("set", name))
        for k in ("phis", "H_b", "H_b_err", "Q", "E", "v", "v_err", "hops_last", "held_snap"):
            np.testing.assert_array_equal(res[k], one[k], err_msg=f"{name} {k}")


def test_ramp_seeds_run_together_give_each_its_ramp_alone_and_resume(tmp_path, monkeypatch):
    """The ramps stage runs its seeds as one batch (``stages.ramp_batch``): each seed's ramp
    equals ``ramp.ramp`` of that replica bit for bit, also after an interrupt and a resume."""
    import granjax
    from granjax import ramp
    from granjax.reproduce.stages import ramp_batch

    p = granjax.Params.from_degrees(N=4)
    run = granjax.RunSpec(dt=0.01, seed=1)
    kw = dict(phi_from_deg=30.0, phi_to_deg=22.0, rate=2e-3, window=5.0, t_prepare=3.0)
    alone = [ramp.ramp(p, run, replica=r, **kw) for r in (0, 1, 2)]
    ck = tmp_path / "batch.npz"
    real, saves = ramp.save_state, {"n": 0}

    def interrupted(*a, **k):
        real(*a, **k)
        saves["n"] += 1
        if saves["n"] == 3:  # the preparation and two ramp windows done
            raise KeyboardInterrupt
    monkeypatch.setattr(ramp, "save_state", interrupted)
    with pytest.raises(KeyboardInterrupt):
        ramp_batch(p, run, [0, 1, 2], checkpoint=ck, **kw)
    monkeypatch.setattr(ramp, "save_state", real)
    together = ramp_batch(p, run, [0, 1, 2], checkpoint=ck, resume=True, **kw)
    assert len(alone[0]["phi_deg"]) == 14 and saves["n"] == 3
    for r, (a, b) in enumerate(zip(alone, together)):
        assert set(a) == set(b)
        for k in a:
            if k != "wall_s":
                np.testing.assert_array_equal(np.asarray(a[k]), np.asarray(b[k]), err_msg=f"{r} {k}")
    assert not np.array_equal(alone[0]["v"], alone[1]["v"])  # (the seeds do differ)


def test_a_blow_up_in_a_batch_names_the_pile():
    """A batched stage that blows up raises ``SimulationError`` naming the first bad pile's
    angle (``stages._batch_window``), never a silent NaN; a step far beyond the limit."""
    import granjax
    from granjax.drivers import SimulationError
    from granjax.reproduce.stages import steady_points

    run = granjax.RunSpec(dt=3.0, t_transient=30, t_average=60, batches=1, method="naive",
                          chunk=10)
    groups = [(granjax.Params.from_degrees(N=4, phi=phi), None) for phi in (20.0, 30.0)]
    with pytest.raises(SimulationError, match=r"phi = 20 deg \(replica 0\) blew up"):
        steady_points(groups, run, devices=None)
