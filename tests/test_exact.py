"""Tests of granjax.exact: the one-grain periodic orbit of Eq. (7) and the averaged model.

The references here are independent of the module's algebra where it matters: the period is
checked against scipy's adaptive quadrature of the brief's u formula (written separately in
NumPy) and against a direct time integration of the ODE, and the threshold against a root
of the numerically minimised u.
"""

import math
import warnings

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

scipy = pytest.importorskip("scipy")
from scipy.integrate import IntegrationWarning, quad, solve_ivp  # noqa: E402
from scipy.optimize import brentq, minimize_scalar  # noqa: E402

from granjax import exact  # noqa: E402

DEG = math.pi / 180.0
PHI_S, RHO, J = 40.0 * DEG, 1.0, 0.5  # reference case of the paper
THR = float(exact.one_grain_threshold(PHI_S, RHO, J))


# --- independent NumPy reference ------------------------------------------------------------


def u_numpy(theta, phi, phi_s=PHI_S, rho=RHO, J=J):
    """theta'^2 on the orbit, written directly from the derivation (not from the module)."""
    b = 2.0 / (1.0 + J)
    c = rho * b
    beta = -b / (1.0 + c * c)
    alpha = c * beta

    def u_p(t):
        return alpha * np.sin(t - phi) + beta * np.cos(t - phi)

    A = (u_p(-phi_s) - u_p(phi_s)) / (2.0 * np.sinh(c * phi_s))
    return A * np.exp(c * theta) + u_p(theta)


def argmin_numpy(phi, phi_s=PHI_S, rho=RHO, J=J):
    grid = np.linspace(-phi_s, phi_s, 2001)
    k = int(np.argmin(u_numpy(grid, phi, phi_s, rho, J)))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, grid.size - 1)]
    res = minimize_scalar(lambda t: u_numpy(t, phi, phi_s, rho, J), bounds=(lo, hi), method="bounded",
                          options={"xatol": 1e-13})
    return res.x, res.fun


def period_quad(phi, phi_s=PHI_S, rho=RHO, J=J):
    theta_m, _ = argmin_numpy(phi, phi_s, rho, J)
    pieces = [(-phi_s, theta_m), (theta_m, phi_s)]
    total = 0.0
    with warnings.catch_warnings():
        # quad may warn that 1e-14 is near roundoff; the value is still converged to it.
        warnings.simplefilter("ignore", IntegrationWarning)
        for a, b in pieces:
            if b > a:
                val, _ = quad(lambda t: 1.0 / np.sqrt(u_numpy(t, phi, phi_s, rho, J)), a, b,
                              epsabs=1e-16, epsrel=1e-14, limit=500)
                total += val
    return total


def rhs(_, y, phi, phi_s=PHI_S, rho=RHO, J=J):
    theta, w = y
    return [w, (math.sin(theta - phi) - rho * abs(w) * w) / (1.0 + J)]


def hit_bottom(_, y, phi, phi_s, rho, J):
    return y[0] + phi_s


hit_bottom.terminal = True
hit_bottom.direction = -1


def stopped(_, y, phi, phi_s, rho, J):
    return y[1]


stopped.terminal = True
stopped.direction = 1  # theta' crosses 0 upwards: the grain is caught and rolls back


def one_cell(phi, w0, phi_s=PHI_S, rho=RHO, J=J, rtol=1e-13, atol=1e-13):
    """Integrate one cell from theta = +phi_s with theta' = w0 < 0.

    Returns (duration, theta' at -phi_s) or (t, None) if the grain stops (trapped)."""
    sol = solve_ivp(rhs, (0.0, 1e3), [phi_s, w0], method="DOP853", rtol=rtol, atol=atol,
                    events=(hit_bottom, stopped), args=(phi, phi_s, rho, J))
    if sol.t_events[0].size:
        return sol.t_events[0][0], sol.y_events[0][0][1]
    return sol.t[-1], None


# --- period ---------------------------------------------------------------------------------

PHIS_DEG = [math.degrees(THR) + 1.0, math.degrees(THR) + 2.0, 10, 15, 20, 25, 30, 35, 39.9, 40, 40.1,
            45, 50, 60, 70, 80]


def test_reference_threshold_value():
    # The one-grain threshold of the reference case; also the paper's footnote [9] angle
    # ("for phi < 6.5 deg any initial condition relaxes towards equilibrium").
    assert math.degrees(THR) == pytest.approx(6.387834, abs=1e-6)


def test_period_matches_scipy_quad():
    phis = np.array(PHIS_DEG) * DEG
    T = np.asarray(jax.jit(exact.one_grain_period)(phis, PHI_S, RHO, J))
    ref = np.array([period_quad(p) for p in phis])
    rel = np.abs(T / ref - 1.0)
    assert rel.max() <= 1e-13, dict(zip(PHIS_DEG, rel))


def test_period_converged_in_nodes():
    phis = np.array(PHIS_DEG) * DEG
    T = np.asarray(exact.one_grain_period(phis, PHI_S, RHO, J))
    T_fine = np.asarray(exact.one_grain_period(phis, PHI_S, RHO, J, nodes=128))
    assert np.max(np.abs(T / T_fine - 1.0)) < 1e-14


@pytest.mark.parametrize("phi_deg", [math.degrees(THR) + 1.0, 20.0, 60.0])
def test_period_matches_time_integration(phi_deg):
    phi = phi_deg * DEG
    w0 = -math.sqrt(u_numpy(PHI_S, phi))
    T_ivp, w_end = one_cell(phi, w0)
    T = float(exact.one_grain_period(phi, PHI_S, RHO, J))
    assert T == pytest.approx(T_ivp, rel=1e-11)
    # re-indexing keeps theta': the orbit closes on itself
    assert w_end == pytest.approx(w0, rel=1e-11)
    v = float(exact.one_grain_mean_velocity(phi, PHI_S, RHO, J))
    assert v == pytest.approx(2.0 * math.sin(PHI_S) / T_ivp, rel=1e-11)
    omega = float(exact.one_grain_mean_angular_velocity(phi, PHI_S, RHO, J))
    assert omega == pytest.approx(-2.0 * PHI_S / T_ivp, rel=1e-11)


def test_u_satisfies_ode_and_periodicity():
    phi = 25.0 * DEG
    theta = jnp.linspace(-PHI_S, PHI_S, 7)
    du = jax.vmap(jax.grad(exact.one_grain_u), in_axes=(0, None, None, None, None))(theta, phi, PHI_S, RHO, J)
    u = exact.one_grain_u(theta, phi, PHI_S, RHO, J)
    expected = 2.0 / (1.0 + J) * (jnp.sin(theta - phi) + RHO * u)
    np.testing.assert_allclose(du, expected, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(u, u_numpy(np.asarray(theta), phi), rtol=1e-13)
    assert float(u[0]) == pytest.approx(float(u[-1]), rel=1e-14)


# --- threshold and existence ----------------------------------------------------------------


def test_threshold_is_where_min_u_vanishes():
    assert abs(float(exact.one_grain_min_u(THR, PHI_S, RHO, J))) < 1e-13
    theta_m, u_m = argmin_numpy(THR)
    assert abs(u_m) < 1e-13
    assert theta_m == pytest.approx(THR, abs=1e-6)  # slowest point is the top of the bump
    # independent root of the numerically minimised u
    root = brentq(lambda p: argmin_numpy(p)[1], THR - 2 * DEG, THR + 2 * DEG, xtol=1e-14)
    assert root == pytest.approx(THR, abs=1e-9)


def test_flows_just_above_not_just_below():
    assert bool(exact.one_grain_flows(THR + 1e-9, PHI_S, RHO, J))
    assert not bool(exact.one_grain_flows(THR - 1e-9, PHI_S, RHO, J))
    assert float(exact.one_grain_min_u(THR + 1e-6, PHI_S, RHO, J)) > 0
    assert float(exact.one_grain_min_u(THR - 1e-6, PHI_S, RHO, J)) < 0
    assert np.isnan(float(exact.one_grain_period(THR - 1e-6, PHI_S, RHO, J)))
    assert np.isfinite(float(exact.one_grain_period(THR + 1e-6, PHI_S, RHO, J)))
    assert not bool(exact.one_grain_flows(20 * DEG, PHI_S, 0.0, J))  # no orbit without dissipation


def test_flows_agrees_with_min_u_over_parameters():
    rng = np.random.default_rng(1)
    n = 300
    phi_s = rng.uniform(15, 70, n) * DEG
    rho = 10 ** rng.uniform(-2, 1, n)
    Jr = rng.uniform(0, 3, n)
    phi = rng.uniform(-10, 85, n) * DEG
    flows = np.asarray(exact.one_grain_flows(phi, phi_s, rho, Jr))
    min_u = np.asarray(exact.one_grain_min_u(phi, phi_s, rho, Jr))
    np.testing.assert_array_equal(flows, min_u > 0)
    thr = np.asarray(exact.one_grain_threshold(phi_s, rho, Jr))
    np.testing.assert_array_equal(flows, phi > thr)
    assert np.all((thr > 0) & (thr < phi_s))


@pytest.mark.parametrize("offset_deg, should_flow", [(0.3, True), (-0.3, False)])
def test_dynamics_trap_below_and_orbit_above_threshold(offset_deg, should_flow):
    """Start fast, re-index cell after cell: above threshold the grain settles on the orbit,
    below it is caught by a bump (theta' changes sign) within a few cells."""
    phi = THR + offset_deg * DEG
    w = -2.0 * math.sqrt(max(u_numpy(PHI_S, THR + 0.3 * DEG), 0.0))
    for _ in range(40):
        _, w_end = one_cell(phi, w, rtol=1e-10, atol=1e-12)
        if w_end is None:
            break
        w = w_end
    if should_flow:
        assert w_end is not None
        assert w == pytest.approx(-math.sqrt(u_numpy(PHI_S, phi)), rel=1e-8)
    else:
        assert w_end is None


# --- differentiability and vectorisation ----------------------------------------------------


def _central_fd(f, x, h):
    return (f(x + h) - f(x - h)) / (2.0 * h)


def _v_of_params(p):
    return exact.one_grain_mean_velocity(p[0], p[1], p[2], p[3])


# compiled once for the whole module (a fresh lambda per test would recompile each time)
_grad_v = jax.jit(jax.grad(_v_of_params))
_jacfwd_v = jax.jit(jax.jacfwd(_v_of_params))


@pytest.mark.parametrize("phi_deg", [math.degrees(THR) + 2.0, 25.0, 50.0])
def test_grad_mean_velocity_matches_finite_differences(phi_deg):
    x0 = np.array([phi_deg * DEG, PHI_S, RHO, J])
    grad = np.asarray(_grad_v(jnp.asarray(x0)))
    np.testing.assert_allclose(np.asarray(_jacfwd_v(jnp.asarray(x0))), grad, rtol=1e-12)
    for i, name in enumerate(["phi", "phi_s", "rho", "J"]):
        def f(xi, i=i):
            x = x0.copy()
            x[i] = xi
            return float(exact.one_grain_mean_velocity(*x))
        fd = _central_fd(f, x0[i], 1e-5 * max(abs(x0[i]), 0.1))
        assert grad[i] == pytest.approx(fd, rel=1e-7), name


def test_grad_threshold_matches_finite_differences():
    x0 = np.array([PHI_S, RHO, J])
    grad = np.asarray(jax.grad(lambda p: exact.one_grain_threshold(*p))(jnp.asarray(x0)))
    for i in range(3):
        def f(xi, i=i):
            x = x0.copy()
            x[i] = xi
            return float(exact.one_grain_threshold(*x))
        assert grad[i] == pytest.approx(_central_fd(f, x0[i], 1e-5), rel=1e-7), i
    # physics: the threshold rises with rho and phi_s and falls with J (paper, Sec. III)
    assert grad[0] > 0 and grad[1] > 0 and grad[2] < 0


def test_vmap_over_phi():
    phis = jnp.array([3.0, THR / DEG + 0.5, 12.0, 30.0, 45.0, 75.0]) * DEG
    vm = jax.jit(jax.vmap(exact.one_grain_mean_velocity, in_axes=(0, None, None, None)))(phis, PHI_S, RHO, J)
    loop = np.array([float(exact.one_grain_mean_velocity(p, PHI_S, RHO, J)) for p in phis])
    direct = exact.one_grain_mean_velocity(phis, PHI_S, RHO, J)
    np.testing.assert_allclose(vm, loop, rtol=1e-14)
    np.testing.assert_allclose(direct, loop, rtol=1e-14)
    assert np.isnan(loop[0]) and np.all(np.isfinite(loop[1:]))
    assert np.all(np.diff(loop[1:]) > 0)  # faster on steeper slopes
    # grads under vmap: finite where the orbit exists, equal to the per-point gradient
    params = jnp.stack([phis, *(jnp.full_like(phis, a) for a in (PHI_S, RHO, J))], axis=1)
    g = np.asarray(jax.vmap(_grad_v)(params))
    assert np.all(np.isfinite(g[1:])) and np.all(g[1:, 0] > 0)
    np.testing.assert_allclose(g[3], np.asarray(_grad_v(params[3])), rtol=1e-13)


def test_checked_raises_below_threshold():
    with pytest.raises(ValueError, match=r"phi = 5 deg.*phi_d1 = 6\.38783 deg"):
        exact.one_grain_mean_velocity_checked(5 * DEG, PHI_S, RHO, J)
    with pytest.raises(ValueError, match="rho"):
        exact.one_grain_mean_velocity_checked(20 * DEG, PHI_S, 0.0, J)
    v = exact.one_grain_mean_velocity_checked(20 * DEG, PHI_S, RHO, J)
    assert float(v) == pytest.approx(float(exact.one_grain_mean_velocity(20 * DEG, PHI_S, RHO, J)), rel=1e-15)


# --- averaged (no-trap) model ---------------------------------------------------------------


def test_averaged_gravity_is_the_cell_average():
    phi = 23.0 * DEG
    ref, _ = quad(lambda t: math.sin(t - phi), -PHI_S, PHI_S)
    assert float(exact.averaged_gravity(phi, PHI_S)) == pytest.approx(ref / (2 * PHI_S), rel=1e-13)


@pytest.mark.parametrize("phi_deg, rho", [(10.0, 1.0), (25.0, 1.0), (25.0, 2.0), (60.0, 0.3)])
def test_averaged_steady_state(phi_deg, rho):
    phi = phi_deg * DEG
    w = -float(exact.averaged_rate(phi, PHI_S, rho))  # downhill: theta' < 0
    gbar = float(exact.averaged_gravity(phi, PHI_S))
    assert gbar - rho * abs(w) * w == pytest.approx(0.0, abs=1e-15)
    # the whole chain K theta'' = W (gbar - rho |theta'| theta') is then at rest in acceleration
    N = 6
    n = np.arange(1, N + 1)
    K = (1 + (-1.0) ** (n[:, None] + n[None, :]) * J) * (N + 1 - np.maximum(n[:, None], n[None, :]))
    W = np.diag(N + 1 - n)
    acc = np.linalg.solve(K, W @ np.full(N, gbar - rho * abs(w) * w))
    np.testing.assert_allclose(acc, 0.0, atol=1e-14)
    prof = np.asarray(exact.averaged_profile(N, phi, PHI_S, rho))
    gamma = abs(w) * math.sin(PHI_S) / PHI_S
    np.testing.assert_allclose(prof, n * gamma, rtol=1e-14)
    assert float(exact.averaged_velocity_gradient(phi, PHI_S, rho)) == pytest.approx(gamma, rel=1e-14)


def test_averaged_profile_broadcasts():
    phis = jnp.array([10.0, 20.0, 30.0]) * DEG
    prof = exact.averaged_profile(50, phis, PHI_S, RHO)
    assert prof.shape == (3, 50)
    gamma = exact.averaged_velocity_gradient(phis, PHI_S, RHO)
    np.testing.assert_allclose(prof[:, -1], 50 * gamma, rtol=1e-14)


def test_one_grain_tends_to_averaged_model_for_weak_dissipation():
    # For rho -> 0, u ~ 1/rho is nearly constant over a cell and the one-grain velocity tends to
    # the averaged model's Gamma, with a relative correction O(rho).
    phi = 20.0 * DEG
    for rho in (1e-2, 1e-3):
        v = float(exact.one_grain_mean_velocity(phi, PHI_S, rho, J))
        gamma = float(exact.averaged_velocity_gradient(phi, PHI_S, rho))
        assert abs(v / gamma - 1.0) < 5 * rho


def test_module_does_not_touch_jax_config():
    import inspect

    assert "config.update" not in inspect.getsource(exact)
