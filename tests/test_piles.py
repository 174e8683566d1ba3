"""The ``lax.map`` layout on CPU runs its piles one per call (``drivers.PileBatch``): the same
numbers as the batched program (``drivers.BlockBatch``), bit for bit, and the program of one
pile serves every batch size, so a sweep after a simulate of the same N compiles nothing."""

import dataclasses

import jax
import numpy as np
import pytest

import granjax
from granjax import drivers

N = 11  # an N no other test module uses: the programs below are this module's own (test_blowup
# compiles N = 7 with a patched event budget)
PHIS, REPLICAS, CHUNK = [20.0, 26.0, 45.0], 2, 5
"""The two tests that compare layouts run these 6 piles in chunks of 5 steps (pieces of 50), so
that they share two programs: the one-pile program and the 6-pile batched one."""


def _run(phis, run, monkeypatch, piles: bool):
    monkeypatch.setattr(drivers, "runs_as_piles", lambda run_, mesh: piles)
    p = granjax.Params.from_degrees(N=N, phi=phis)
    raw, _, _ = drivers.run_batch(p, run, progress=False)
    return raw


@pytest.mark.parametrize("start", ["random", "rest"])
def test_piles_give_the_numbers_of_the_batched_program(monkeypatch, start):
    run = granjax.RunSpec(t_transient=1.0, t_average=2.0, batches=2, replicas=REPLICAS,
                          start=start, batching="map", chunk=CHUNK)
    a = _run(PHIS, run, monkeypatch, piles=True)
    b = _run(PHIS, run, monkeypatch, piles=False)
    assert a.keys() == b.keys()
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    events = a["n_hops"].sum() + a["n_catches"].sum() + a["n_slips"].sum()
    assert events > 0  # the piles moved: the comparison is not only of piles at rest


DRIVER_PROGRAMS = ("start_batch", "advance_batch", "marks_batch", "jit(flat)")
"""How the drivers' programs are named in JAX's compile log (``jit(flat)``: compiled by the program
store, ``granjax.programs``, when the session's cache is on)."""


def test_a_sweep_after_a_simulate_of_the_same_N_compiles_nothing(caplog):
    """Nor does it with ``batching="map"`` spelled out (``drivers.split_run`` keys the programs by
    the resolved layout)."""
    p = granjax.Params.from_degrees(N=N, phi=24.0, phi_s=38.0)
    run = granjax.RunSpec(t_transient=0.5, t_average=0.5, batches=1)  # its own programs

    def compiled(f):
        caplog.clear()
        with jax.log_compiles(True), caplog.at_level("DEBUG"):
            out = f()
        lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("Compiling ")]
        return out, [ln.split(" with ")[0] for ln in lines if any(d in ln for d in DRIVER_PROGRAMS)]

    one, first = compiled(lambda: granjax.simulate(p, run, progress=False))
    assert first, "the simulate compiled none of the drivers' programs: nothing to share"
    # batching="map", the layout "auto" stands for with this method: the same programs
    as_map = dataclasses.replace(run, batching="map")
    res, again = compiled(lambda: granjax.sweep(p, [18.0, 24.0, 30.0], as_map, progress=False))
    assert not again, f"the sweep compiled {again}"
    res5, again = compiled(lambda: granjax.sweep(p, [18.0, 20.0, 22.0, 24.0, 26.0], run,
                                                 progress=False))
    assert not again, f"a sweep of another size compiled {again}"
    # and the pile at 24 deg has the same numbers alone and in either sweep
    assert np.array_equal(res.results[1].raw["theta"], one.raw["theta"])
    assert np.array_equal(res5.results[3].raw["theta"], one.raw["theta"])


def test_threads_are_used_only_where_they_see_the_callers_configuration():
    from granjax import sharding
    assert sharding.threads_share_config()
    with jax.log_compiles(True):  # logging changes no program: threads may run them
        assert sharding.threads_share_config()
    with jax.enable_x64(not jax.config.jax_enable_x64):  # a thread-local context: they may not
        assert not sharding.threads_share_config()
        assert sharding.pile_workers("auto", None, 4) >= 1
    assert sharding.pile_workers(None, None, 4) == 1
    assert sharding.pile_workers("auto", None, 1) == 1
    assert sharding.pile_workers("auto", None, 64) == min(sharding.usable_cores(), 64)


@pytest.mark.parametrize("method, piles", [("stickslip", True), ("stickslip", False),
                                           ("naive", False)])
def test_pieces_per_call_change_no_number(monkeypatch, method, piles):
    # chunk = 5: pieces of 50 steps, 17 of them in 8.2 time units, the last one short
    run = granjax.RunSpec(t_transient=2.0, t_average=6.2, batches=3, chunk=CHUNK, method=method,
                          replicas=REPLICAS, batching="map" if method == "stickslip" else "vmap")
    monkeypatch.setattr(drivers, "CALL_S", 0.0)  # one piece per call
    one = _run(PHIS, run, monkeypatch, piles)
    calls = []
    advance = drivers.advance_batch

    def counted(*args):
        calls.append(int(args[5]))
        return advance(*args)
    monkeypatch.setattr(drivers, "advance_batch", counted)
    monkeypatch.setattr(drivers, "CALL_S", 1e9)  # twice as many pieces after every call
    grouped = _run(PHIS, run, monkeypatch, piles)
    assert max(calls) >= 4, calls  # some call ran several pieces
    for k in one:
        assert np.array_equal(one[k], grouped[k]), k
