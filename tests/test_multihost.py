"""The multi-host path for real: two JAX processes on this machine (``jax.distributed``, CPU
collectives over gloo), one device each, run one sweep over the 2-device mesh; every process
gets the gathered results, only process 0 writes the checkpoint, and each replica's numbers
are bit-identical to a one-process run. (On a cluster the processes are on different hosts;
the code path is the same: docs/big_sweeps.md.)"""

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import granjax
from granjax import drivers

P = granjax.Params.from_degrees(N=5)
PHIS = [20.0, 26.0]
RUN = granjax.RunSpec(dt=0.01, t_transient=10, t_average=20, replicas=2, batches=2)

WORKER = textwrap.dedent("""
    import json, sys
    import jax
    pid, port, out, ck = int(sys.argv[1]), sys.argv[2], sys.argv[3], sys.argv[4]
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(coordinator_address=f"127.0.0.1:{port}", num_processes=2,
                               process_id=pid, initialization_timeout=120)
    import numpy as np
    import granjax
    granjax.enable_x64()
    p = granjax.Params.from_degrees(N=5)
    run = granjax.RunSpec(dt=0.01, t_transient=10, t_average=20, replicas=2, batches=2)
    res, _, _ = granjax.sweep(p, [20.0, 26.0], run, devices="all", checkpoint=ck)
    json.dump(dict(process_count=jax.process_count(), devices=len(jax.devices()),
                   theta=[np.asarray(r.raw["theta"]).tolist() for r in res],
                   omega=[np.asarray(r.raw["omega"]).tolist() for r in res],
                   H_b=[float(r["H_b"]) for r in res]), open(f"{out}/out{pid}.json", "w"))
""")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_give_the_one_process_numbers(tmp_path):
    worker = tmp_path / "worker.py"
    worker.write_text(WORKER)
    env = dict(os.environ, PYTHONPATH=str(Path(granjax.__file__).parents[1]),
               JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)  # one CPU device per process
    port = str(_free_port())
    ck = tmp_path / "ck"
    procs = [subprocess.Popen([sys.executable, str(worker), str(i), port, str(tmp_path), str(ck)],
                              env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for i in range(2)]
    logs = []
    for pr in procs:
        try:
            logs.append(pr.communicate(timeout=240)[0])
        except subprocess.TimeoutExpired:
            for q in procs:
                q.kill()
            pytest.fail("multi-process sweep timed out")
    for pr, log in zip(procs, logs):
        assert pr.returncode == 0, log[-3000:]

    ref, _, _ = drivers.sweep(P, PHIS, RUN)
    outs = [json.loads((tmp_path / f"out{i}.json").read_text()) for i in range(2)]
    for o in outs:
        assert o["process_count"] == 2 and o["devices"] == 2
        assert len(o["theta"]) == len(PHIS)  # per angle: (replicas, N)
        for r, th, om in zip(ref, o["theta"], o["omega"]):
            np.testing.assert_array_equal(np.asarray(th), np.asarray(r.raw["theta"]))
            np.testing.assert_array_equal(np.asarray(om), np.asarray(r.raw["omega"]))
        assert o["H_b"] == [float(r["H_b"]) for r in ref]
    # process 0 wrote the (shared-folder) checkpoint; nothing else was left there
    assert sorted(p.name for p in ck.iterdir()) == [drivers.CHECKPOINT_FILE]
