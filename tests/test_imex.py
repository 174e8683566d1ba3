"""The semi-implicit friction integrator (``granjax.imex``): its O(N) solve, its order, its
stability beyond the explicit limit, its energy property, and agreement with ``naive``."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from benchmarks.speed.throughput import naive_state
from granjax import Params, dt_stability_limit, model
from granjax.integrators import imex, naive
from granjax.system import constrained_inverse, make_system

_imex = jax.jit(imex.advance)
_naive = jax.jit(naive.advance)


def _K(N, J):
    n = np.arange(1, N + 1)
    return (1.0 + np.where((n[:, None] + n[None, :]) % 2 == 0, 1.0, -1.0) * J) * \
        (N + 1 - np.maximum(n[:, None], n[None, :]))


@pytest.mark.parametrize("N", [7, 50])
@pytest.mark.parametrize("J", [0.0, 0.5])
def test_shifted_solve_equals_dense(N, J):
    """(K + diag d)^-1 b: block-tridiagonal O(N) solve against numpy's dense solve and the
    library's dense fallback; zero, large and infinite shifts, a batch axis."""
    rng = np.random.default_rng(N)
    b = rng.normal(size=(2, N))
    d = rng.uniform(0.0, 50.0, size=(2, N))
    d[:, ::3] = 0.0  # d_n = 0 is allowed (a layer at rest)
    x = np.asarray(jax.jit(imex.shifted_solve)(jnp.asarray(b), jnp.asarray(d), J))
    for i in range(2):
        A = _K(N, J) + np.diag(d[i])
        x_ref = np.linalg.solve(A, b[i])
        assert np.max(np.abs(x[i] - x_ref)) <= 1e-12 * np.max(np.abs(x_ref))
        x_dense = np.asarray(imex.shifted_solve_dense(jnp.asarray(_K(N, J)), jnp.asarray(b[i]),
                                                      jnp.asarray(d[i])))
        assert np.max(np.abs(x_dense - x_ref)) <= 1e-10 * np.max(np.abs(x_ref))
    # d_n = +inf holds layer n (x_n = 0): the constrained inverse of the stick-slip method
    held = rng.uniform(size=N) < 0.4
    xh = np.asarray(imex.shifted_solve(jnp.asarray(b[0]), jnp.asarray(np.where(held, np.inf, d[0])), J))
    Pb = np.asarray(constrained_inverse(jnp.asarray(_K(N, J) + np.diag(d[0])), jnp.asarray(held)) @ b[0])
    assert np.all(xh[held] == 0.0)
    assert np.max(np.abs(xh - Pb)) <= 1e-12 * np.max(np.abs(Pb))
    # d = 0 is the plain K^-1 b
    x0 = np.asarray(imex.shifted_solve(jnp.asarray(b[0]), jnp.zeros(N), J))
    np.testing.assert_allclose(x0, np.linalg.solve(_K(N, J), b[0]), rtol=0,
                               atol=1e-12 * np.max(np.abs(x0)))


def test_second_order_on_a_smooth_trajectory():
    """No crossing (phi_s = 80 deg, 0.5 time units, every layer moving downhill throughout):
    the error against a 4th-order RK4 reference at dt = 1e-4 falls like dt^2."""
    N = 10
    sys = make_system(Params.from_degrees(N=N, phi=24.0, phi_s=80.0))
    rng = np.random.default_rng(1)
    st = naive_state(jnp.asarray(rng.uniform(-0.3, 0.3, N)),
                     jnp.asarray(-0.5 - 0.5 * rng.uniform(size=N)))
    T = 0.5
    ref = _naive(sys, st, int(round(T / 1e-4)), 1e-4)
    assert int(ref.n_hops) == 0 and float(jnp.max(ref.omega)) < -0.1  # smooth: no kink met
    errs = []
    for dt in (0.05, 0.025, 0.0125):
        s = _imex(sys, st, int(round(T / dt)), dt)
        assert int(s.n_hops) == 0
        errs.append(float(jnp.max(jnp.abs(s.omega - ref.omega)) + jnp.max(jnp.abs(s.theta - ref.theta))))
    orders = np.log2(np.array(errs[:-1]) / np.array(errs[1:]))
    assert np.all(orders > 1.9) and np.all(orders < 2.2), (errs, orders)


def _kinetic_history(sys, st, n, dt):
    """T after each of n steps (one step per scan iteration)."""
    def body(s, _):
        s = imex.advance(sys, s, 1, dt)
        return s, model.kinetic_energy(s.omega, sys.J)
    return lax.scan(body, st, None, length=n)


def test_stable_beyond_explicit_limit_and_friction_never_adds_energy():
    """N = 200 at dt = 0.03, 5.6x the explicit limit. (a) Friction only (averaged model at
    phi = 0: g = -rho |theta'| theta'): explicit RK4 blows up; the semi-implicit step keeps T
    non-increasing at every step, and T_0 - T equals the accumulated dissipation. (b) The trap
    model: explicit RK4 blows up, the semi-implicit run stays finite and slow, and loses energy."""
    N, dt, n = 200, 0.03, 100
    rng = np.random.default_rng(0)
    p0 = Params.from_degrees(N=N, phi=0.0)
    assert dt > 5 * dt_stability_limit(p0, 1.0)
    th = jnp.asarray(rng.uniform(-1.0, 1.0, N) * float(p0.phi_s))
    om = jnp.asarray(-rng.uniform(0.0, 1.0, N))
    st = naive_state(th, om)

    sys = make_system(p0, trap=False)  # no gravity at phi = 0
    assert not bool(jnp.all(jnp.isfinite(_naive(sys, st, n, dt).omega)))
    end, T = jax.jit(_kinetic_history, static_argnums=2)(sys, st, n, dt)
    T = np.concatenate([[float(model.kinetic_energy(om, sys.J))], np.asarray(T)])
    assert np.all(np.isfinite(T)) and T[-1] < 0.99 * T[0]
    assert np.all(np.diff(T) <= 1e-12 * T[0])
    assert abs((T[0] - T[-1]) - float(end.dissipated)) <= 1e-10 * T[0]

    sys = make_system(Params.from_degrees(N=N, phi=24.0))
    assert not bool(jnp.all(jnp.isfinite(_naive(sys, st, n, dt).omega)))
    s = _imex(sys, st, n, dt)
    assert bool(jnp.all(jnp.isfinite(s.omega)))
    assert float(jnp.max(jnp.abs(s.omega))) * dt < float(sys.phi_s)
    E0, E1 = (float(sys.energy(x.theta, x.omega, x.k)) for x in (st, s))
    assert E1 < E0 and float(s.dissipated) > 0.0


def test_agrees_with_naive_at_small_dt():
    """N = 20, 24 deg, through crossings: the two schemes converge to the same trajectory
    (first order: the kink), and their dissipated energies agree."""
    N, T = 20, 0.5
    sys = make_system(Params.from_degrees(N=N, phi=24.0))
    rng = np.random.default_rng(3)
    st = naive_state(jnp.asarray(rng.uniform(-1.0, 1.0, N) * float(sys.phi_s)),
                     jnp.asarray(-rng.uniform(0.0, 1.0, N)))
    ref = _naive(sys, st, int(round(T / 1e-4)), 1e-4)
    x_ref = np.asarray(sys.displacement(ref.theta, ref.k))
    assert int(ref.n_hops) > 0
    errs = []
    for dt in (4e-3, 1e-3):
        s = _imex(sys, st, int(round(T / dt)), dt)
        assert int(s.step) == int(round(T / dt)) and abs(float(s.t) - T) < 1e-12
        assert bool(jnp.all(jnp.abs(s.theta) <= sys.phi_s))
        errs.append(float(np.max(np.abs(np.asarray(sys.displacement(s.theta, s.k)) - x_ref))))
        assert abs(float(s.dissipated) - float(ref.dissipated)) <= 1e-3 * float(ref.dissipated)
    # measured 2.3e-3 and 9.3e-4 (naive's own error is the same to 2 %: the kink dominates)
    assert errs[-1] < 2e-3 and errs[0] / errs[1] > 2.0, errs


def test_benchmark_quick_smoke(tmp_path):
    """``python -m benchmarks.speed.implicit --quick`` runs and writes its page, raw numbers and plot."""
    from benchmarks.speed import implicit

    res = implicit.run(True, str(tmp_path))
    for ext in ("md", "json", "png"):
        assert (tmp_path / f"implicit_quick.{ext}").stat().st_size > 0
    (row,) = res["rows"]
    st = row["stability"]
    assert st["imex"]["largest_stable"] > st["rk4"]["largest_stable"]  # N = 20: 0.38 vs 0.096


def test_driver_runs_imex_beyond_the_explicit_limit():
    """``RunSpec(method="imex")`` through ``simulate``: a step the RK4 methods refuse is
    accepted and the run is finite; the one-grain loops of ``sensitivity``, which integrate
    with stickslip or naive only, refuse it instead of silently using stickslip."""
    from granjax import sensitivity
    from granjax.drivers import simulate
    from granjax.params import Params, RunSpec, dt_stability_limit, imex_stability_limit

    p = Params.from_degrees(N=100, phi=24.0)
    dt = 0.05
    assert dt > dt_stability_limit(p, RunSpec().omega0) and dt < imex_stability_limit(p)
    with pytest.raises(ValueError, match="stability limit"):
        RunSpec(dt=dt, method="naive").check_stable(p)
    run = RunSpec(dt=dt, method="imex", t_transient=20.0, t_average=20.0, replicas=2, batches=2)
    res = simulate(p, run, progress=False).to_json()
    assert np.isfinite(res["H_b"]) and 0.0 < res["H_b"] <= 2 * p.N
    assert all(np.isfinite(res["v_mean"]))
    with pytest.raises(ValueError, match="one-grain"):
        sensitivity.one_grain_observables(Params.from_degrees(N=1, phi=24.0),
                                          RunSpec(method="imex"))
