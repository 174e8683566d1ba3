"""Hand-written numba reference of the ``naive`` integrator (benchmark-only extra).

The same algorithm as ``granjax.naive`` step for step: classical RK4 (tableau of
``granjax.rk4``) on y = (theta, theta', dissipated) with

    theta'' = K^-1 W g(theta, theta'),   g_n = sin(theta_n - phi) - rho |theta'_n| theta'_n,
    dissipated' = rho sum_n W_n |theta'_n|^3,

then every angle outside [-phi_s, phi_s) re-indexed (theta += 2 phi_s hops, k += hops, hops =
floor((phi_s - theta) / (2 phi_s))). K^-1 is the dense inverse (``System.Kinv``), applied by an
explicit loop. Angles in radians, times in (d/g)^1/2. What a user would write by hand, in
numba: one pile after the other (outer loop over the batch), single-threaded, no fastmath
(IEEE semantics, so it agrees with JAX to round-off). The arithmetic is done in the dtype of
the arrays (float64 or float32: pass all arrays and scalars in the same dtype).

The accurate ``stickslip`` method (event location, held sets, rank-one updates) is not
ported: not in this benchmark's time budget.

numba is imported lazily (``kernels()``), so importing this module has no side effect and
does not need numba.
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["available", "kernels", "naive_rk4_batch", "rhs_counts"]


def available() -> bool:
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


@functools.lru_cache(maxsize=None)
def kernels():
    """The jitted kernels (compiled on first call per dtype signature)."""
    import numba

    @numba.njit(cache=False, fastmath=False)
    def rhs(theta, omega, Kinv, W, phi, rho, acc, wg):
        """acc = K^-1 (W g); returns the dissipation rate rho sum W |omega|^3."""
        N = theta.shape[0]
        diss = rho * 0.0
        for i in range(N):
            a = abs(omega[i])
            wg[i] = W[i] * (np.sin(theta[i] - phi) - rho * a * omega[i])
            diss += W[i] * a * a * a
        for i in range(N):
            s = wg[0] * 0.0
            for j in range(N):
                s += Kinv[i, j] * wg[j]
            acc[i] = s
        return rho * diss

    @numba.njit(cache=False, fastmath=False)
    def naive_rk4_batch(theta, omega, k, diss, Kinv, W, phis, phi_s, rho, n_steps, dt, coef):
        """Advance a batch (B, N) in place by ``n_steps`` RK4 steps of ``dt``; pile b has
        incline ``phis[b]``. ``coef`` = (1/2, 1/6, 1/3, 2) in the arrays' dtype. Returns the
        number of re-indexings (hops) over the batch."""
        B, N = theta.shape
        half, sixth, third, two = coef[0], coef[1], coef[2], coef[3]
        k1a = np.empty(N, theta.dtype); k2a = np.empty(N, theta.dtype)
        k3a = np.empty(N, theta.dtype); k4a = np.empty(N, theta.dtype)
        th = np.empty(N, theta.dtype); om = np.empty(N, theta.dtype)
        wg = np.empty(N, theta.dtype)
        hops_total = 0
        for b in range(B):
            phi = phis[b]
            t = theta[b]; w = omega[b]
            for _ in range(n_steps):
                d1 = rhs(t, w, Kinv, W, phi, rho, k1a, wg)
                for i in range(N):
                    th[i] = t[i] + dt * (half * w[i])
                    om[i] = w[i] + dt * (half * k1a[i])
                k2t = om.copy()
                d2 = rhs(th, om, Kinv, W, phi, rho, k2a, wg)
                for i in range(N):
                    th[i] = t[i] + dt * (half * k2t[i])
                    om[i] = w[i] + dt * (half * k2a[i])
                k3t = om.copy()
                d3 = rhs(th, om, Kinv, W, phi, rho, k3a, wg)
                for i in range(N):
                    th[i] = t[i] + dt * k3t[i]
                    om[i] = w[i] + dt * k3a[i]
                k4t = om.copy()
                d4 = rhs(th, om, Kinv, W, phi, rho, k4a, wg)
                for i in range(N):
                    tn = t[i] + dt * (sixth * w[i] + third * k2t[i] + third * k3t[i] + sixth * k4t[i])
                    w[i] = w[i] + dt * (sixth * k1a[i] + third * k2a[i] + third * k3a[i] + sixth * k4a[i])
                    hops = np.floor((phi_s - tn) / (two * phi_s))
                    t[i] = tn + two * phi_s * hops
                    k[b, i] += hops
                    hops_total += int(abs(hops))
                diss[b] = diss[b] + dt * (sixth * d1 + third * d2 + third * d3 + sixth * d4)
        return hops_total

    @numba.njit(cache=False, fastmath=False)
    def sin_loop(x, reps):
        """sum of sin(x) over ``reps`` passes (the machine's sine rate)."""
        s = x[0] * 0.0
        for _ in range(reps):
            for i in range(x.shape[0]):
                s += np.sin(x[i])
        return s

    @numba.njit(cache=False, fastmath=False)
    def matvec_loop(A, x, y, reps):
        """``reps`` dense products y = A x (the machine's in-cache multiply-add rate)."""
        N = A.shape[0]
        for _ in range(reps):
            for i in range(N):
                s = x[0] * 0.0
                for j in range(N):
                    s += A[i, j] * x[j]
                y[i] = s
            x[0] = y[N - 1] * x[0] * 0.0 + x[0]  # keep the loop from being hoisted
        return y

    return dict(naive_rk4_batch=naive_rk4_batch, sin_loop=sin_loop, matvec_loop=matvec_loop)


def naive_rk4_batch(theta, omega, k, diss, Kinv, W, phis, phi_s, rho, n_steps: int, dt):
    """Advance copies of the batch (theta, omega, k: (B, N); diss: (B,)) by ``n_steps`` naive
    RK4 steps; returns (theta, omega, k, diss, hops). All arrays in one dtype (float64 or
    float32); scalars are cast to it. Radians, time units."""
    dtype = np.asarray(theta).dtype
    cast = lambda x: np.ascontiguousarray(np.array(x, dtype=dtype))
    th, om, kk, dd = cast(theta), cast(omega), cast(k), cast(diss)
    coef = np.array([1 / 2, 1 / 6, 1 / 3, 2.0], dtype)
    hops = kernels()["naive_rk4_batch"](th, om, kk, dd, cast(Kinv), cast(W), cast(phis),
                                         dtype.type(phi_s), dtype.type(rho), int(n_steps),
                                         dtype.type(dt), coef)
    return th, om, kk, dd, hops


def rhs_counts(N: int) -> dict:
    """Floating-point operations and sines of one naive RK4 step of one pile of N layers, as
    written above (and in ``granjax.naive``), counted by hand:

    * one right-hand side: g (sub, sin, abs, 2 mul, sub: 5 flops + 1 sine per layer), W g
      (1), the dissipation rate (W |w|^3 and the sum: 4), K^-1 (W g) (2 N flops per layer):
      2 N^2 + 10 N flops, N sines;
    * four right-hand sides, three stage updates (theta and omega: 2 flops each, x 2 N
      layers x 3 = 12 N), the final combination (7 flops x 2 N = 14 N plus the dissipated
      total), the re-indexing (sub, div, mul, floor, mul, add, add: 7 N).
    Total 8 N^2 + 73 N flops and 4 N sines per step."""
    return dict(flops=8 * N * N + 73 * N, sines=4 * N)
