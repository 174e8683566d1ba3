"""The store of whole compiled programs (granjax.programs, issue 15): a program read back from
disk gives the numbers of the plain ``eqx.filter_jit`` call bit for bit, its key separates
what must be separate (static values, shapes, dtypes), traced calls are left to
``eqx.filter_jit``, and a damaged entry is replaced, never run.

The session's store (tests/conftest.py turns the cache on) is swapped for a fresh one here, and
the programs held in memory are forgotten around each test, so every call below really
compiles or really reads its entry.
"""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax
from granjax import programs

jax.config.update("jax_enable_x64", True)


@pytest.fixture
def store(tmp_path, monkeypatch):
    monkeypatch.delenv(programs.ENV_OFF, raising=False)  # the store is what these tests check
    before = programs.store_dir()
    programs.forget()
    where = programs.enable(tmp_path / "programs")
    yield where
    programs.forget()
    if before is None:
        programs.disable()
    else:
        programs.enable(before)


@programs.stored_jit
def _scaled(x, factor, shift):
    """x * factor + shift: factor is static (a Python number), x and shift are arrays."""
    return {"y": jnp.sin(x) * factor + shift, "n": x.shape[0]}


def _same(a, b) -> bool:
    """Bit for bit (NaN equal to NaN) for numbers, key by key for dicts, == for the rest."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    a, b = np.asarray(a), np.asarray(b)
    if a.dtype.kind in "fciub" and b.dtype.kind in "fciub":
        return (a.shape == b.shape and a.dtype == b.dtype
                and np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"))
    return bool(np.all(a == b))


def _delta(before):
    now = programs.stats()
    return {k: now[k] - before[k] for k in now}


def test_a_program_read_back_gives_the_plain_numbers(store):
    """simulate (start, advance, marks) of the naive and the stick-slip method: plain calls,
    then compiled through the store (written), then read back from disk: the same bits."""
    p = granjax.Params.from_degrees(N=4, phi=24.0)
    for method in ("naive", "stickslip"):
        run = granjax.RunSpec(t_transient=0.3, t_average=0.4, dt=0.01, method=method, batches=2,
                              replicas=2)
        programs.disable()
        plain = granjax.simulate(p, run, devices=None)
        programs.enable(store / method)  # an empty store: every program compiled and written
        programs.forget()
        s0 = programs.stats()
        written = granjax.simulate(p, run, devices=None)
        assert _delta(s0)["misses"] == 3 and _delta(s0)["writes"] == 3, programs.stats()
        programs.forget()
        s1 = programs.stats()
        read = granjax.simulate(p, run, devices=None)
        assert _delta(s1)["hits"] == 3 and _delta(s1)["misses"] == 0, programs.stats()
        for key in plain.raw:  # every per-replica array of the driver: marks, hops, state
            want = np.asarray(plain.raw[key])
            assert _same(written.raw[key], want) and _same(read.raw[key], want), key
        for key in plain.stats:
            assert _same(read.stats[key], plain.stats[key]), key
        assert len(plain.raw) >= 10 and "marks" in plain.raw


def test_the_key_separates_static_values_shapes_and_dtypes(store):
    x = jnp.linspace(0.0, 1.0, 5)
    s0 = programs.stats()
    a = _scaled(x, 2.0, jnp.asarray(1.0))
    b = _scaled(x, 3.0, jnp.asarray(1.0))  # another static value: another program
    c = _scaled(jnp.linspace(0.0, 1.0, 7), 2.0, jnp.asarray(1.0))  # another shape
    d = _scaled(x.astype(jnp.float32), 2.0, jnp.asarray(1.0))  # another dtype
    again = _scaled(x, 2.0, jnp.asarray(5.0))  # only an array's value changed: the same program
    assert _delta(s0)["misses"] == 4 and len(list(store.glob("*.program"))) == 4
    np.testing.assert_array_equal(a["y"], _scaled.jitted(x, 2.0, jnp.asarray(1.0))["y"])
    np.testing.assert_array_equal(b["y"], _scaled.jitted(x, 3.0, jnp.asarray(1.0))["y"])
    assert c["y"].shape == (7,) and c["n"] == 7 and a["n"] == 5  # static outputs kept
    assert d["y"].dtype == jnp.float32
    np.testing.assert_array_equal(again["y"], _scaled.jitted(x, 2.0, jnp.asarray(5.0))["y"])
    programs.forget()
    s1 = programs.stats()
    np.testing.assert_array_equal(_scaled(x, 3.0, jnp.asarray(1.0))["y"], b["y"])
    assert _delta(s1)["hits"] == 1 and _delta(s1)["misses"] == 0


def test_traced_calls_and_unnamed_statics_go_to_filter_jit(store):
    x = jnp.linspace(0.0, 1.0, 5)
    s0 = programs.stats()
    under_jit = jax.jit(lambda v: _scaled(v, 2.0, jnp.asarray(1.0))["y"])(x)
    grad = jax.grad(lambda v: jnp.sum(_scaled(v, 2.0, jnp.asarray(1.0))["y"]))(x)
    batched = jax.vmap(lambda v: _scaled(v, 2.0, jnp.asarray(1.0))["y"])(x[:, None])
    assert _delta(s0)["direct"] == 3 and _delta(s0)["misses"] == 0
    assert not list(store.glob("*.program"))
    np.testing.assert_allclose(under_jit, np.sin(np.asarray(x)) * 2.0 + 1.0, rtol=1e-15)
    np.testing.assert_allclose(grad, np.cos(np.asarray(x)) * 2.0, rtol=1e-15)
    assert batched.shape == (5, 1)


def test_a_static_without_a_stable_repr_is_not_stored(store):
    class Opaque:  # its repr names its address: no key can be built from it
        pass

    @programs.stored_jit
    def f(x, tag):
        return x + 1.0

    class WithFunction(eqx.Module):  # a static field whose repr names an address
        x: jax.Array
        fn: object = eqx.field(static=True)

    @programs.stored_jit
    def g(m):
        return m.fn(m.x)

    s0 = programs.stats()
    np.testing.assert_allclose(f(jnp.ones(3), Opaque()), 2.0 * np.ones(3))
    np.testing.assert_allclose(g(WithFunction(jnp.ones(3), lambda v: 3.0 * v)), 3.0 * np.ones(3))
    assert _delta(s0)["direct"] == 2 and not list(store.glob("*.program"))


def test_a_damaged_entry_is_replaced_not_run(store):
    x = jnp.linspace(0.0, 1.0, 5)
    want = _scaled(x, 2.0, jnp.asarray(1.0))["y"]
    (entry,) = store.glob("*.program")
    entry.write_bytes(entry.read_bytes()[: entry.stat().st_size // 2])  # truncated
    programs.forget()
    s0 = programs.stats()
    with pytest.warns(UserWarning, match="unreadable"):
        got = _scaled(x, 2.0, jnp.asarray(1.0))["y"]
    np.testing.assert_array_equal(got, want)
    assert _delta(s0)["misses"] == 1 and _delta(s0)["writes"] == 1
    programs.forget()
    s1 = programs.stats()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(_scaled(x, 2.0, jnp.asarray(1.0))["y"], want)
    assert _delta(s1)["hits"] == 1


def test_the_environment_turns_the_store_off(monkeypatch, tmp_path):
    before = programs.store_dir()
    try:
        for value, off in (("1", True), ("yes", True), ("", False), ("0", False)):
            monkeypatch.setenv(programs.ENV_OFF, value)
            assert programs.disabled_by_env() is off
            got = programs.enable(tmp_path / "p")
            assert (got is None) is off and (programs.store_dir() is None) is off
    finally:
        monkeypatch.delenv(programs.ENV_OFF)
        programs.enable(before) if before is not None else programs.disable()


def test_the_store_keeps_its_programs_out_of_jax_cache(store):
    """XLA:CPU cannot serialize again an executable JAX's cache loaded (the copy fails at
    dispatch), so the store's programs are never written to JAX's cache: with the cache on,
    compiling one through the store adds no entry of its outer program there."""
    where = jax.config.jax_compilation_cache_dir
    if not where:
        pytest.skip("the session runs without a compilation cache (GRANJAX_NO_CACHE)")
    from pathlib import Path
    listing = lambda: {p.name for p in Path(where).glob("jit_flat-*")}
    before = listing()
    _scaled(jnp.linspace(0.0, 1.0, 11), 2.0, jnp.asarray(1.0))
    assert listing() == before
    assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0  # restored


# a Cholesky factorisation (LAPACK, a custom call whose kernels jaxlib sets up when it lowers
# one; the full model's start has one): read back in a new process, where nothing was lowered
LAPACK_PROGRAM = """
import json, sys
import jax
import jax.numpy as jnp
jax.config.update("jax_enable_x64", True)
from granjax import cache, programs
cache.enable_compilation_cache(sys.argv[1])

@programs.stored_jit
def factor(a, shift):
    return jnp.linalg.cholesky(a + shift * jnp.eye(a.shape[0]))

a = jnp.asarray([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]])
out = factor(a, jnp.asarray(0.25))
print(json.dumps({"L": [[float(v) for v in row] for row in out], **programs.stats()}))
"""


def test_a_program_with_lapack_calls_runs_in_a_new_process(tmp_path):
    import json
    import os
    import subprocess
    import sys
    from pathlib import Path
    root = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("XLA_FLAGS", None)
    env.pop(programs.ENV_OFF, None)

    def once():
        p = subprocess.run([sys.executable, "-c", LAPACK_PROGRAM, str(tmp_path / "cache")], cwd=root,
                           env=env, text=True, capture_output=True, timeout=600)
        assert p.returncode == 0, (p.returncode, p.stderr[-2000:])  # -11: a segfault
        return json.loads(p.stdout.strip().splitlines()[-1])
    first, second = once(), once()
    assert first["misses"] == 1 and first["writes"] == 1, first
    assert second["hits"] == 1 and second["misses"] == 0, second
    assert second["L"] == first["L"]
    L = np.asarray(first["L"])
    a = np.asarray([[4.0, 1.0, 0.5], [1.0, 3.0, 0.2], [0.5, 0.2, 2.0]]) + 0.25 * np.eye(3)
    np.testing.assert_allclose(L @ L.T, a, rtol=1e-14)
