"""The full model, Eqs. (3)-(6) (granjax.full; derivation in docs/full_model.md).

(1) the equations: M(theta) = A^T A, = K of Eq. (7) when all angles agree; the acceleration
    is the Euler-Lagrange one of T - U (autodiff), and conserves T + U where the printed
    Eq. (5) does not;
(2) energy conservation without shocks (a chain that never reaches a neighbour) at 4th order;
(3) the shock law, N = 1, 2, 3: generalized momenta and the physical angular momenta of every
    sub-chain about its contact point conserved to round-off, Eq. (6) in its derived sign,
    energy loss >= 0;
(4) the integrator against the exact one-grain orbit of the full model;
(5) short random runs (vmapped over angles): every shock and catch loses energy, the budget
    closes, the drift between shocks is small, a slow pile comes to rest without chattering;
(6) the limits where the two models agree."""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax import exact, full, model
from granjax.params import Params, RunSpec
from granjax.system import make_system

PHI_S = math.radians(40.0)

# one compilation per N for every direct run below: the system and the tolerance are arguments
_go = eqx.filter_jit(lambda sys, s, n, dt, tol: full.advance(sys, s, n, dt, energy_tol=tol))


def _random_chain(N, seed, lim=0.69):
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    return (jax.random.uniform(k1, (N,), minval=-lim, maxval=lim),
            jax.random.normal(k2, (N,)))


# ------------------------------------------------------------------ (1) the equations

def test_inertia_is_AtA_and_equals_K_for_equal_angles():
    N, J = 6, 0.5
    th, _ = _random_chain(N, 0)
    M = np.asarray(full.inertia(th, J))
    # M = A^T A with A the Jacobian of the translations (L C, L S) and of the spins sqrt(J) L D
    L = np.tril(np.ones((N, N)))
    D = np.diag(np.asarray(model.alternating(N)))
    A = np.vstack([L @ np.diag(np.cos(th)), L @ np.diag(np.sin(th)), math.sqrt(J) * L @ D])
    assert np.abs(M - A.T @ A).max() <= 1e-13
    assert np.linalg.eigvalsh(M).min() > 0
    K = np.asarray(model.chain_matrix(N, J))
    assert np.abs(np.asarray(full.inertia(jnp.full(N, 0.3), J)) - K).max() <= 1e-13
    # the O(N) products (no matrix) are the dense ones
    th2, om = _random_chain(N, 3)
    assert np.abs(np.asarray(full.inertia_matvec(th, om, J)) - M @ np.asarray(om)).max() <= 1e-13
    X = np.asarray(full.cross_inertia(th, th2, J))
    assert np.abs(np.asarray(full.cross_matvec(th, th2, om, J)) - X @ np.asarray(om)).max() <= 1e-13
    # T = 1/2 sum |v_n|^2 + 1/2 (J/4) sum Omega_n^2 (Eqs. (1)-(3))
    th, om = _random_chain(N, 1)
    v, Om = full.cartesian_velocities(th, om), full.spins(om)
    T = 0.5 * float(jnp.sum(v * v)) + 0.125 * J * float(jnp.sum(Om * Om))
    assert abs(T - float(full.kinetic_energy(th, om, J))) <= 1e-13 * T
    M = np.asarray(full.inertia(th, J))
    assert abs(0.5 * float(om @ M @ om) - T) <= 1e-13 * T


def test_acceleration_is_euler_lagrange_and_printed_eq5_is_not():
    N, J, phi = 5, 0.5, math.radians(24.0)
    th, om = _random_chain(N, 2)
    k = jnp.zeros(N)

    def lagrangian(q, qd):
        return full.kinetic_energy(q, qd, J) - model.potential_energy(q, k, phi, PHI_S)

    p_of = jax.grad(lagrangian, 1)

    @jax.jit
    def euler_lagrange(q, qd):
        rhs = jax.grad(lagrangian, 0)(q, qd) - jax.jacfwd(p_of, 0)(q, qd) @ qd
        return jnp.linalg.solve(jax.jacfwd(p_of, 1)(q, qd), rhs)

    acc_el = euler_lagrange(th, om)
    acc = full.acceleration(th, om, jnp.zeros(N, bool), phi, J)
    assert float(jnp.abs(acc - acc_el).max()) <= 1e-12

    def dEdt(a):  # d/dt (T + U) along theta' = om, theta'' = a
        E = lambda q, qd: full.energy(q, qd, k, phi, PHI_S, J)
        return jax.jvp(E, (th, om), (om, a))[1]

    scale = float(full.kinetic_energy(th, om, J))
    assert abs(float(dEdt(acc))) <= 1e-12 * scale
    M = full.inertia(th, J)
    acc_printed = jnp.linalg.solve(M, full.printed_eq5_force(th, om, phi))
    assert abs(float(dEdt(acc_printed))) > 1e-2 * scale


# ------------------------------------------------------------------ (2) no shock: conservative

def test_energy_conserved_without_shocks_fourth_order():
    # phi_s = 80 deg: the chain starts near the top of its bumps and never reaches a neighbour
    p = Params.from_degrees(N=5, phi=0.0, phi_s=80.0, J=0.5)
    sys = make_system(p)
    k1, k2 = jax.random.split(jax.random.PRNGKey(3))
    th = jax.random.uniform(k1, (5,), minval=-0.1, maxval=0.1)
    om = 0.1 * jax.random.normal(k2, (5,))
    st0 = full.init_state(sys, th, om, jnp.zeros(5, bool))
    e0 = float(full.system_energy(sys, st0.theta, st0.omega, st0.k))
    drifts = []
    for dt in (0.02, 0.01):
        st = _go(sys, st0, jnp.asarray(int(round(3.0 / dt))), jnp.asarray(dt), jnp.asarray(jnp.inf))
        assert int(st.n_shocks) == 0 and int(st.n_catches) == 0 and int(st.stalled) == 0
        assert float(jnp.abs(st.theta).max()) < sys.phi_s
        assert float(jnp.abs(st.theta).max()) > 1.0  # it did move: from 0.1 to > 1 rad
        drifts.append(abs(float(full.system_energy(sys, st.theta, st.omega, st.k)) - e0) / full.energy_scale(5))
    assert drifts[1] <= 1e-10, drifts
    assert drifts[0] / drifts[1] >= 10.0, drifts  # 4th order: 16


# ------------------------------------------------------------------ (3) the shock law

def test_one_grain_shock_is_a_restitution():
    J = 0.5
    e = full.restitution(PHI_S, J)
    assert abs(e - (1 - 2 * math.sin(PHI_S) ** 2 / (1 + J))) <= 1e-15
    for w in (-1.3, 0.7):  # forward at -phi_s, backward at +phi_s
        th = jnp.array([-PHI_S if w < 0 else PHI_S])
        thp, omp, dk, loss = full.shock(th, jnp.array([w]), jnp.ones(1), jnp.zeros(1, bool), J)
        assert float(thp[0]) == -float(th[0]) and float(dk[0]) == (1.0 if w < 0 else -1.0)
        assert abs(float(omp[0]) - e * w) <= 1e-15
        assert abs(float(loss) - 0.5 * (1 + J) * (1 - e * e) * w * w) <= 1e-14


@jax.jit
def _shock_checks(th, om, e, J):
    """Pre/post momenta, sub-chain angular momenta, Eq. (6) sides, loss, Cartesian loss."""
    N = th.shape[0]
    thp, omp, dk, loss = full.shock(th, om, e, jnp.zeros(N, bool), J)
    p_pre, p_post = full.cross_inertia(thp, th, J) @ om, full.inertia(thp, J) @ omp
    H = lambda t, w: full.subchain_angular_momenta(thp, full.cartesian_velocities(t, w),
                                                   full.spins(w), J)
    w_l = jnp.sum(e * om)
    rhs6 = 2 * jnp.sin(PHI_S) * (e @ full.depth(N)) * jnp.sin(thp) * jnp.abs(w_l)
    lhs6 = full.inertia(thp, J) @ (omp - om)
    dv = full.cartesian_velocities(th, om) - full.cartesian_velocities(thp, omp)
    dO = full.spins(om) - full.spins(omp)
    loss_cart = 0.5 * jnp.sum(dv * dv) + 0.125 * J * jnp.sum(dO * dO)
    U = lambda t, k: model.potential_energy(t, k, math.radians(24.0), PHI_S)
    dU = U(th, jnp.zeros(N)) - U(thp, dk)
    return thp, p_pre, p_post, H(th, om), H(thp, omp), lhs6, rhs6, loss, loss_cart, dU


@pytest.mark.parametrize("N, l, forward", [(2, 0, True), (2, 1, True), (2, 0, False),
                                           (2, 1, False), (3, 1, True), (3, 2, False)])
def test_shock_conserves_momenta_of_every_subchain(N, l, forward):
    J = 0.5
    th, om = _random_chain(N, 10 + 3 * l + N)
    e = jnp.zeros(N).at[l].set(1.0)
    th = th.at[l].set(-PHI_S if forward else PHI_S)
    om = om.at[l].set(-1.1 if forward else 0.9)
    thp, p_pre, p_post, Hm, Hp, lhs6, rhs6, loss, loss_cart, dU = _shock_checks(th, om, e, J)
    assert float(thp[l]) == (PHI_S if forward else -PHI_S)
    # generalized momenta of the post-shock chain (the equation before Eq. (6))
    assert float(jnp.abs(p_pre - p_post).max()) <= 1e-14 * float(jnp.abs(p_pre).max())
    # the physical statement: angular momentum of every sub-chain {n..N} of the post-shock
    # chain about its contact point I_n, from Cartesian velocities and spins
    assert float(jnp.abs(Hm - Hp).max()) <= 1e-14 * float(jnp.abs(Hm).max()), (Hm, Hp)
    # Eq. (6) with its derived sign: M(theta+) (w+ - w-) = +2 sin(phi_s) alpha_ln sin(theta_n+) |w_l-|
    assert float(jnp.abs(lhs6 - rhs6).max()) <= 1e-13, (lhs6, rhs6)
    # energy: positions unchanged, so U is unchanged and the loss is the kinetic drop, which is
    # the energy of the velocity jump in the mass metric (>= 0: Pythagoras)
    assert float(loss) > 0 and abs(float(loss_cart - loss)) <= 1e-13
    assert abs(float(dU)) <= 1e-12


def test_shock_with_a_held_layer_keeps_it_at_rest_and_loses_energy():
    N, J = 4, 0.5
    th, om = _random_chain(N, 7)
    held = jnp.array([False, True, False, False])
    th, om = th.at[1].set(-PHI_S).at[2].set(-PHI_S), om.at[1].set(0.0).at[2].set(-0.8)
    e = jnp.zeros(N).at[2].set(1.0)
    thp, omp, _, loss = full.shock(th, om, e, held, J)
    assert float(omp[1]) == 0.0 and float(loss) > 0


def test_shock_kicks_a_held_layer_out_when_the_impulse_pulls():
    # layer 1 held, layer 3 shocks forward: the impulse lifts layer 1 out of its trap
    N, J = 4, 0.5
    k1, k2 = jax.random.split(jax.random.PRNGKey(14))
    th = jax.random.uniform(k1, (N,), minval=-0.69, maxval=0.69)
    om = jax.random.normal(k2, (N,))
    held = jnp.zeros(N, bool).at[0].set(True)
    th, om = th.at[0].set(-PHI_S).at[2].set(-PHI_S), om.at[0].set(0.0).at[2].set(-1.0)
    e = jnp.zeros(N).at[2].set(1.0)
    thp, omp, _, loss_welded = full.shock(th, om, e, held, J)
    thr, omr, hr, dk, n = full.release_by_impulse(th, om, thp, omp, held, J, PHI_S)
    assert int(n) == 1 and not bool(hr[0])
    assert float(thr[0]) == PHI_S and float(dk[0]) == 1.0 and float(omr[0]) < 0  # forward
    loss = float(full.kinetic_energy(th, om, J) - full.kinetic_energy(thr, omr, J))
    assert 0 < loss <= float(loss_welded)
    # momenta of the post-shock chain conserved (nothing is held any more)
    p_pre, p_post = full.cross_inertia(thr, th, J) @ om, full.inertia(thr, J) @ omr
    assert float(jnp.abs(p_pre - p_post).max()) <= 1e-14 * float(jnp.abs(p_pre).max())


# ------------------------------------------------------------------ (4) exact one-grain orbit

def test_integrator_matches_exact_one_grain_orbit():
    p = Params.from_degrees(N=1, phi=24.0)
    sys = make_system(p)
    T = full.one_grain_full_period(p.phi, p.phi_s, p.J)
    v = full.one_grain_full_mean_velocity(p.phi, p.phi_s, p.J)
    w0 = full.one_grain_full_entry_speed(p.phi, p.phi_s, p.J)
    st0 = full.init_state(sys, jnp.array([p.phi_s]), jnp.array([-w0]), jnp.zeros(1, bool))
    errs = []
    for dt in (0.04, 0.02, 0.01):
        n = int(round(10 * T / dt))
        st = _go(sys, st0, jnp.asarray(n), jnp.asarray(10 * T / n), jnp.asarray(jnp.inf))
        dx = float(model.displacement(st.theta, st.k, sys.phi_s)[0] - model.displacement(
            st0.theta, st0.k, sys.phi_s)[0])
        errs.append(abs(dx / (10 * T) - v) / v)
        assert int(st.n_shocks) in (9, 10)
    assert errs[-1] <= 1e-9, errs
    assert np.polyfit(np.log([0.04, 0.02, 0.01]), np.log(errs), 1)[0] >= 3.0, errs
    # the default step control (energy error per step <= 1e-12) keeps a coarse grid accurate
    n = int(round(10 * T / 0.04))
    st = _go(sys, st0, jnp.asarray(n), jnp.asarray(10 * T / n), jnp.asarray(full.ENERGY_TOL))
    dx = float(model.displacement(st.theta, st.k, sys.phi_s)[0] - model.displacement(
        st0.theta, st0.k, sys.phi_s)[0])
    err = abs(dx / (10 * T) - v) / v
    assert err <= 3e-9 and err <= errs[0] / 5, (err, errs)
    assert int(st.n_rejected) > 0


# ------------------------------------------------------------------ (5) random runs

@pytest.fixture(scope="module")
def random_sweep():
    p = Params.from_degrees(N=6, phi=24.0)
    run = RunSpec(dt=0.005, t_transient=0.0, t_average=30.0, batches=2, chunk=100)
    return full.sweep_full(p, [8.0, 24.0], run)[0]


def test_every_shock_loses_energy_and_budget_closes(random_sweep):
    res = random_sweep[1]
    j = res.to_json()
    assert j["shocks"] > 50
    assert j["min_shock_loss"] >= -1e-12  # every shock and catch, one by one
    assert j["shock_dissipated"] > 1.0
    assert j["max_energy_drift_between_shocks"] <= 1e-8
    budget = j["energy_start"] - j["energy_end"]
    assert abs(budget - j["shock_dissipated"]) <= 1e-8 * j["shock_dissipated"]
    assert j["max_energy_rise"] <= 1e-9 * j["energy_scale"]
    core_keys = {"v_mean", "v_mean_err", "Q", "E", "H_b", "H_b_err", "Gamma_b", "H_s",
                 "Gamma_s", "hops", "energy_start", "energy_end", "dissipated",
                 "max_energy_rise", "steps", "sub_steps", "crossings", "catches", "slips",
                 "error_source", "wall_s", "compile_s", "N", "phi", "phi_s", "rho", "J", "dt",
                 "t_transient", "t_average", "start", "seed", "replicas", "method", "v_catch",
                 "theta_catch", "omega0", "batches"}
    assert core_keys | {"shocks", "shock_dissipated", "max_energy_drift_between_shocks"} <= set(j)
    assert j["model"] == "full"


def test_slow_pile_comes_to_rest_without_chattering(random_sweep):
    res = random_sweep[0]  # 8 deg: below phi_d
    raw = res.raw
    assert bool(np.all(raw["held"])), raw["held"]
    assert np.all(raw["omega"] == 0.0)
    assert res.to_json()["min_shock_loss"] >= -1e-12
    # events are few: no bouncing across the kinks at one instant
    assert int(raw["n_iter"][0]) <= 1.5 * int(raw["steps"][0])


def test_pile_at_rest_stays_at_rest():
    p = Params.from_degrees(N=5, phi=30.0)
    sys = make_system(p)
    st0 = full.init_state(sys, -sys.phi_s * jnp.ones(5), jnp.zeros(5), jnp.ones(5, bool))
    st = _go(sys, st0, jnp.asarray(2000), jnp.asarray(0.01), jnp.asarray(full.ENERGY_TOL))
    assert np.all(np.asarray(st.held)) and np.all(np.asarray(st.omega) == 0.0)
    assert np.all(np.asarray(st.theta) == -float(sys.phi_s)) and int(st.n_slips) == 0


# ------------------------------------------------------------------ (6) where the models agree

def test_one_layer_between_shocks_is_eq7_without_friction():
    # N = 1: M = 1 + J for every theta; no inertial force
    J, phi = 0.5, math.radians(24.0)
    for t in (-0.6, 0.1, 0.65):
        acc = full.acceleration(jnp.array([t]), jnp.array([-1.7]), jnp.zeros(1, bool), phi, J)
        assert abs(float(acc[0]) - math.sin(t - phi) / (1 + J)) <= 1e-15


def test_small_angles_give_eq7_without_friction():
    # Angles, incline and velocities all of order eps (a motion of amplitude phi_s on a time
    # scale of order 1): M - K ~ eps^2 and the inertial force ~ eps^3 against gravity ~ eps,
    # so the accelerations of the two models agree to O(eps^2). (With velocities of order 1
    # the inertial force is as large as gravity: no agreement.)
    N, J = 8, 0.5
    K = model.chain_matrix(N, J)
    W = model.weights(N)
    diffs = []
    for phi_s_deg in (4.0, 2.0, 1.0):
        ps = math.radians(phi_s_deg)
        phi = 0.3 * ps
        u, om = _random_chain(N, 5)
        th, om = u / 0.69 * ps, om * ps
        acc = full.acceleration(th, om, jnp.zeros(N, bool), phi, J)
        acc7 = jnp.linalg.solve(K, W * jnp.sin(th - phi))
        diffs.append(float(jnp.abs(acc - acc7).max() / jnp.abs(acc7).max()))
    assert diffs[-1] <= 3e-3, diffs
    assert 3.0 <= diffs[0] / diffs[1] <= 5.0 and 3.0 <= diffs[1] / diffs[2] <= 5.0, diffs


def test_one_grain_effective_rho_tends_to_paper_estimate_only_for_weak_shocks():
    # N = 1 exactly in both models (quadratures). The rho that makes Eq. (7) reproduce the
    # full model's mean velocity tends to sin^2(phi_s)/phi_s when the shocks are weak
    # (restitution e = 1 - 2 sin^2(phi_s)/(1 + J) -> 1, J large); for J = 0.5 it is far off.
    from scipy.optimize import brentq
    phi = math.radians(60.0)
    paper = math.sin(PHI_S) ** 2 / PHI_S
    rel = []
    for J in (0.5, 5.0, 50.0, 500.0):
        v_full = full.one_grain_full_mean_velocity(phi, PHI_S, J)
        f = lambda r: float(exact.one_grain_mean_velocity(phi, PHI_S, r, J)) - v_full
        rel.append(brentq(f, 0.05, 5.0, xtol=1e-14) / paper - 1.0)
    assert rel[0] > 0.4 and rel[-1] <= 3e-3, rel
    assert rel[0] > rel[1] > rel[2] > rel[3] > 0, rel


def test_cli_simulate_model_full_json(capsys):
    import json

    from granjax import cli

    # N = 6, dt = 0.005 and a batch of two piles: the compiled program of ``random_sweep``
    # (two angles) is reused when the file runs in order
    rc = cli.main(["simulate", "--model", "full", "--N", "6", "--phi", "24", "--dt", "0.005",
                   "--t-transient", "0", "--t-average", "10", "--replicas", "2", "--json"])
    assert rc == 0
    j = json.loads(capsys.readouterr().out)
    for k in ("v_mean", "H_b", "energy_start", "energy_end", "dissipated", "shocks",
              "shock_dissipated", "max_energy_drift_between_shocks"):
        assert k in j
    assert j["model"] == "full" and j["shocks"] > 0
    assert j["shock_dissipated"] >= 0
    assert j["max_energy_drift_between_shocks"] <= 1e-8
    assert cli.main(["sweep", "--model", "full", "--phi-range", "20", "22", "1"]) == 2


def test_full_model_runs_on_the_shared_driver_and_resumes(tmp_path):
    # the full model is an integrator of the shared driver: granjax.sweep with
    # method=FullModel gives simulate_full's numbers, and a checkpoint resumes to them (N = 6,
    # dt = 0.005, two piles: simulate_full reuses the compiled program of the CLI test above)
    import granjax

    p = Params.from_degrees(N=6, phi=24.0)
    run = RunSpec(dt=0.005, t_transient=0.0, t_average=2.0, replicas=2)
    res = full.simulate_full(p, run, checkpoint=tmp_path)
    assert (tmp_path / "batch.npz").is_file()
    again = full.simulate_full(p, run, checkpoint=tmp_path)  # resumed from the finished file
    shared = granjax.sweep(p, [24.0], full.full_run(run))[0][0]  # the same program
    assert isinstance(full.full_run(run).method, full.FullModel)
    for k, v in res.raw.items():
        assert np.array_equal(v, again.raw[k]), k
        assert np.array_equal(v, shared.raw[k]), k
    assert res.to_json()["shocks"] > 0
