"""The random start's draws made on the host (granjax.draws) are jax.random's to the bit: the
keys (PRNGKey, fold_in, split), the uniforms in float32 and float64, and the start they give
(``drivers.initial_arrays`` from the draws equals it from the key).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import granjax
from granjax import draws, drivers

SEEDS = (0, 1, 7, 12345, 2**31 + 5, 2**32 - 1)


@pytest.fixture(params=[True, False], ids=["x64", "x32"])
def x64(request):
    before = jax.config.jax_enable_x64
    jax.config.update("jax_enable_x64", request.param)
    yield request.param
    jax.config.update("jax_enable_x64", before)


def test_keys_are_jax_keys(x64):
    for seed in SEEDS:
        k = jax.random.PRNGKey(seed)
        assert np.array_equal(np.asarray(k), draws.prng_key(seed))
        for r in (0, 1, 5, 1000):
            assert np.array_equal(np.asarray(jax.random.fold_in(k, r)),
                                  draws.fold_in(draws.prng_key(seed), r))
        want = np.stack([np.asarray(jax.random.fold_in(k, r)) for r in range(3, 9)])
        assert np.array_equal(draws.replica_keys(seed, 6, first=3), want)
        kr = jax.random.fold_in(k, 3)
        assert np.array_equal(np.asarray(jax.random.split(kr)), draws.split(np.asarray(kr)))
        assert np.array_equal(np.asarray(jax.random.split(kr, 5)), draws.split(np.asarray(kr), 5))


def test_uniforms_are_jax_uniforms(x64):
    dtypes = [np.float32] + ([np.float64] if x64 else [])
    for seed in SEEDS:
        kr = jax.random.fold_in(jax.random.PRNGKey(seed), 2)
        for n in (1, 2, 3, 7, 50, 201):
            for dt in dtypes:
                for lo, hi in ((-1.0, 1.0), (0.0, 1.0), (2.5, 3.0)):
                    a = np.asarray(jax.random.uniform(kr, (n,), dt, lo, hi))
                    b = draws.uniform(np.asarray(kr), n, dt, lo, hi)
                    assert a.dtype == b.dtype and np.array_equal(a, b), (seed, n, dt, lo, hi)
    with pytest.raises(TypeError, match="float32 or float64"):
        draws.uniform(draws.prng_key(0), 3, np.float16)
    with pytest.raises(ValueError, match="2\\*\\*32"):
        draws.prng_key(2**32)


def test_the_start_from_host_draws_is_the_start_from_the_key(x64):
    assert draws.matches_jax()
    p = granjax.Params.from_degrees(N=9, phi=24.0)
    run = granjax.RunSpec(t_transient=0.1, t_average=0.1, omega0=0.7)
    sys = drivers.system_of(p, run)
    keys = draws.replica_keys(11, 4)
    host = drivers.start_inputs(run, keys, p.N)
    assert host.shape == (4, 2, 9) and host.dtype == drivers.default_dtype()
    for b in range(4):
        from_key = drivers.initial_arrays(sys, jnp.asarray(keys[b]), run)
        from_draws = drivers.initial_arrays(sys, host[b], run)
        for a, c in zip(from_key, from_draws):
            assert np.array_equal(np.asarray(a), np.asarray(c))
    # a start at rest draws nothing: the keys themselves are passed on
    rest = drivers.start_inputs(granjax.RunSpec(start="rest"), keys, p.N)
    assert rest.dtype == jnp.uint32 and np.array_equal(np.asarray(rest), keys)
