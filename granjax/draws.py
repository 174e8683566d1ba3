"""The random start's numbers computed on the host: JAX's threefry, bit for bit, in numpy.

A random start draws theta_n ~ U(-phi_s, phi_s) and theta'_n ~ -omega0 U(0, 1) from replica r's
key fold_in(PRNGKey(seed), r) (``granjax.drivers.initial_arrays``). Inside a compiled start
program those draws cost XLA about 0.4 s of compilation per program (three threefry hashes:
the split and two uniforms; ``docs/benchmarks/compile.md``), paid again for every N, batch size
and method. The batch drivers draw them here instead, with the same algorithm as
``jax.random`` (threefry-2x32, 20 rounds; ``jax_threefry_partitionable``, JAX's default: the
counter of element i is i), and pass them to the start program, which then only scales them.
The numbers are JAX's to the bit (``tests/test_draws.py`` compares them for many seeds, sizes
and both float widths); a traced start (``jax.grad`` through ``granjax.drivers.run_pile``)
still uses ``jax.random`` itself.

All integers are ``numpy.uint32`` (wrapping arithmetic); a key is a (2,) uint32 array, as
``jax.random.PRNGKey`` returns.
"""

from __future__ import annotations

import numpy as np

__all__ = ["threefry2x32", "prng_key", "fold_in", "split", "uniform", "replica_keys",
           "start_draws", "matches_jax"]

_ROTATIONS = ((13, 15, 26, 6), (17, 29, 16, 24))
_PARITY = np.uint32(0x1BD11BDA)


def _rotl(x, r: int):
    return (x << np.uint32(r)) | (x >> np.uint32(32 - r))


def threefry2x32(k1, k2, x1, x2):
    """The threefry-2x32 hash (20 rounds) of the counter pairs (x1, x2) under the key (k1, k2).

    Args:
        k1, k2: uint32 scalars or arrays (the key's two words), broadcast against the counters.
        x1, x2: uint32 arrays (the counters).
    Returns:
        (y1, y2): uint32 arrays of the broadcast shape.
    """
    with np.errstate(over="ignore"):
        k1, k2 = np.asarray(k1, np.uint32), np.asarray(k2, np.uint32)
        ks = (k1, k2, k1 ^ k2 ^ _PARITY)
        x = [np.asarray(x1, np.uint32) + ks[0], np.asarray(x2, np.uint32) + ks[1]]
        for i in range(5):
            for r in _ROTATIONS[i % 2]:
                x[0] = x[0] + x[1]
                x[1] = _rotl(x[1], r) ^ x[0]
            x[0] = x[0] + ks[(i + 1) % 3]
            x[1] = x[1] + ks[(i + 2) % 3] + np.uint32(i + 1)
        return x[0], x[1]


def prng_key(seed: int) -> np.ndarray:
    """``jax.random.PRNGKey(seed)`` for 0 <= seed < 2**32 (``RunSpec.seed``'s range): (0, seed)."""
    seed = int(seed)
    if not 0 <= seed < 2 ** 32:
        raise ValueError(f"seed = {seed} must be in [0, 2**32)")
    return np.array([0, seed], np.uint32)


def _hashed(keys, counters):
    """threefry2x32 of every (B, 2) key with the counters (0, c) for c in ``counters``: the one
    form JAX's fold_in, split and random bits use (the counter of element i is i).
    Returns (y1, y2), each (B, len(counters))."""
    keys = np.asarray(keys, np.uint32).reshape(-1, 2)
    c = np.asarray(counters, np.uint32).reshape(1, -1)
    return threefry2x32(keys[:, :1], keys[:, 1:], np.zeros_like(c), c)


def _keys_of(keys, counters) -> np.ndarray:
    """The new keys (B, len(counters), 2) that ``_hashed`` makes."""
    return np.stack(_hashed(keys, counters), axis=-1)


def fold_in(key, data: int) -> np.ndarray:
    """``jax.random.fold_in(key, data)`` for 0 <= data < 2**32."""
    return _keys_of(key, [data])[0, 0]


def split(key, num: int = 2) -> np.ndarray:
    """``jax.random.split(key, num)``: (num, 2) keys."""
    return _keys_of(key, np.arange(num))[0]


def uniform(key, n: int, dtype, minval: float = 0.0, maxval: float = 1.0) -> np.ndarray:
    """``jax.random.uniform(key, (n,), dtype, minval, maxval)`` (float32 or float64)."""
    return _uniform_rows(key, n, dtype, minval, maxval)[0]


def replica_keys(seed: int, replicas: int, first: int = 0) -> np.ndarray:
    """The keys fold_in(PRNGKey(seed), r) of replicas r = first .. first + replicas - 1:
    (replicas, 2)."""
    return _keys_of(prng_key(seed), np.arange(first, first + replicas))[0]


def _uniform_rows(keys, n: int, dtype, minval: float, maxval: float) -> np.ndarray:
    """``uniform`` for each of the (B, 2) keys at once: (B, n)."""
    dtype = np.dtype(dtype)
    y1, y2 = _hashed(keys, np.arange(n))
    if dtype == np.float64:
        bits = (y1.astype(np.uint64) << np.uint64(32)) | y2.astype(np.uint64)
        mant = (bits >> np.uint64(64 - 52)) | np.array(1.0, np.float64).view(np.uint64)
    elif dtype == np.float32:
        mant = ((y1 ^ y2) >> np.uint32(32 - 23)) | np.array(1.0, np.float32).view(np.uint32)
    else:
        raise TypeError(f"dtype = {dtype} must be float32 or float64")
    floats = mant.view(dtype) - dtype.type(1.0)
    lo, hi = dtype.type(minval), dtype.type(maxval)
    return np.maximum(lo, floats * (hi - lo) + lo)


def start_draws(keys, n: int, dtype) -> np.ndarray:
    """The draws of a random start for each key: ``(B, 2, n)``, row 0 U(-1, 1) (theta over
    phi_s), row 1 U(0, 1) (theta' over -omega0), from the key's split in two, as
    ``granjax.drivers.initial_arrays`` draws them.

    Args:
        keys: (B, 2) uint32 keys.
        n: the number of layers N.
        dtype: float32 or float64.
    """
    sub = _keys_of(keys, np.arange(2))  # split(key) of every key: (B, 2 subkeys, 2 words)
    return np.stack([_uniform_rows(sub[:, 0], n, dtype, -1.0, 1.0),
                     _uniform_rows(sub[:, 1], n, dtype, 0.0, 1.0)], axis=1)


def matches_jax() -> bool:
    """Whether JAX's keys are the threefry keys these functions reproduce
    (``jax_threefry_partitionable`` on and the default PRNG implementation threefry2x32). When
    not, the drivers draw inside the program with ``jax.random``."""
    import jax
    return bool(jax.config.jax_threefry_partitionable) and \
        jax.config.jax_default_prng_impl == "threefry2x32"
