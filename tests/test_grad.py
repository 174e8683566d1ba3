"""Sensitivities (granjax.sensitivity): exact gradients on the periodic one-grain orbit, what the
naive routes give on the same case, the traceable observables and the ``granjax grad`` CLI.

One compiled forward-mode program (N = 1, one replica) serves every stick-slip test and the
CLI test: the run's lengths, dt and the parameters are traced values. Measured (2-core box,
docs/sensitivities.md): the whole-period gradient agrees with the closed-form derivative to
<= 1.3e-7 relative at dt = 0.01; a fixed window's phi derivative is off by 3 to 5 % whatever
its length (T = 100 to 400: the phase term); the naive fixed-step RK4 gradient is off by a
factor ~1e25 after 100 time units (no saltation term: its tangent grows although the orbit
attracts), at dt = 0.01 as at dt = 0.001."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from granjax import cli
from granjax import sensitivity as G
from granjax.observables import flow_measures as np_flow_measures
from granjax.params import Params, RunSpec

P1 = Params.from_degrees(N=1, phi=24.0)  # the reference case, one grain
NAMES = ("phi", "rho", "J", "phi_s")


@pytest.fixture(scope="module")
def exact_grad():
    """v and d v / d p of the closed-form orbit (granjax.exact, through method "closed_form"),
    per radian for the angles."""
    res = G.gradient(P1, _run(100.0), "v_top", NAMES, method="closed_form")
    return res["value"], res["grad"]


def _run(t_average, **kw):
    return RunSpec(**dict(dict(dt=0.01, t_transient=50.0, t_average=t_average, replicas=1), **kw))


def _rel(jac, key, ex):
    return {w: abs(float(jac[key][w]) / ex[w] - 1.0) for w in NAMES}


def test_periodic_gradient_is_exact_on_the_one_grain_orbit(exact_grad):
    v_ex, g_ex = exact_grad
    vals, jac = G.one_grain_jacobian(P1, _run(200.0))
    assert int(vals["catches"]) == 0 and int(vals["stalled"]) == 0
    assert int(vals["periods"]) >= 80
    assert abs(float(vals["v_periodic"]) / v_ex - 1) < 1e-9
    rel = _rel(jac, "v_periodic", g_ex)
    assert max(rel.values()) <= 1e-6, rel
    # the public entry point gives the same numbers, with an error bar of the right size
    res = G.gradient(P1, _run(200.0), "v_top", NAMES)
    assert res["method"] == "periodic" and res["mode"] == "forward"
    for w in NAMES:
        assert res["grad"][w] == pytest.approx(float(jac["v_periodic"][w]), rel=1e-12)
        assert 0 <= res["grad_err"][w] < 1e-6 * abs(g_ex[w]) + 1e-9
    assert res["units"] == {"value": G.UNITS["v_top"], **{w: G.UNITS[w] for w in NAMES}}
    assert res["units"]["phi"] == "per rad"
    # for one grain H_b = 4/3 whatever the parameters: zero gradient, not NaN
    hb = G.gradient(P1, _run(200.0), "H_b", ("phi",))
    assert hb["value"] == pytest.approx(4 / 3, rel=1e-12) and abs(hb["grad"]["phi"]) < 1e-12


def test_fixed_window_keeps_a_phase_term_and_smooth_window_removes_it(exact_grad):
    """The derivative of a fixed-window average does not converge with the window's length
    (d x(t1)/dp grows like t1); whole periods and the smooth window do."""
    _, g_ex = exact_grad
    fixed, smooth, periodic = [], [], []
    for T in (100.0, 150.0, 200.0, 250.0, 300.0, 350.0, 400.0):
        _, jac = G.one_grain_jacobian(P1, _run(T))  # same compiled program
        fixed.append(_rel(jac, "v_fixed", g_ex)["phi"])
        periodic.append(max(_rel(jac, "v_periodic", g_ex).values()))
        if T >= 200.0:
            smooth.append(max(_rel(jac, "v_smooth", g_ex).values()))
    assert max(periodic) <= 1e-6, periodic
    assert max(smooth) <= 1e-6, smooth
    # off by percents at every length, not decaying like 1/T (measured: 0.03 to 0.05)
    assert np.median(fixed) > 1e-2, fixed
    assert np.mean(fixed[-3:]) > 0.2 * np.mean(fixed[:3]), fixed


def test_naive_step_is_the_library_naive_scheme():
    """``sensitivity.naive_step`` (jvp-able) reproduces ``granjax.integrators.naive.advance`` (diffrax)."""
    from granjax.integrators import naive, stickslip
    from granjax.system import make_system

    th0, om0 = jnp.array([0.3]), jnp.array([-2.0])

    @jax.jit
    def both(th0, om0):
        sys = make_system(P1)
        st = stickslip.init_state(sys, th0, om0, jnp.zeros(1, bool))
        ref = naive.advance(sys, st, 300, 0.01)
        ours = jax.lax.fori_loop(0, 300, lambda i, c: G.naive_step(sys, *c, 0.01),
                                 (th0, om0, jnp.zeros(1)))
        return ref, ours

    ref, (th, om, k) = both(th0, om0)
    assert float(k[0]) == float(ref.k[0]) >= 2  # it crossed traps
    np.testing.assert_allclose(np.asarray(th), np.asarray(ref.theta), rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(om), np.asarray(ref.omega), rtol=0, atol=1e-12)


def test_naive_fixed_step_gradient_misses_the_saltation_term(exact_grad):
    v_ex, g_ex = exact_grad
    run = _run(100.0, method="naive")
    vals, jac = G.one_grain_jacobian(P1, run)
    # the value is only first-order wrong (~5e-3 at dt = 0.01) ...
    assert abs(float(vals["v_smooth"]) / v_ex - 1) < 2e-2
    # ... but without the saltation term the tangent grows although the orbit attracts:
    # even through the smooth window the gradient is off by a huge factor (measured ~1e23+),
    # and a smaller step does not help (same growth rate at dt = 0.001)
    for key in ("v_smooth", "v_fixed"):
        ratio = {w: abs(float(jac[key][w]) / g_ex[w]) for w in NAMES}
        assert np.isfinite(list(ratio.values())).all()
        assert min(ratio.values()) > 1e3, (key, ratio)
    _, jac_fine = G.one_grain_jacobian(P1, _run(100.0, method="naive", dt=0.002))
    assert min(abs(float(jac_fine["v_smooth"][w]) / g_ex[w]) for w in NAMES) > 1e3
    with pytest.raises(ValueError, match="stickslip"):
        G.gradient(P1, run, "v_top", ("phi",))
    with pytest.raises(ValueError, match="reverse"):
        G.one_grain_jacobian(P1, run, mode="reverse")


@jax.jit
def _traced_checks(v):
    at_rest = jax.grad(lambda x: G.observable_of("H_b", x))(jnp.zeros(5))
    hb = jax.vmap(lambda x: G.observable_of("H_b", x))(v)
    jac = jax.jacfwd(lambda x: G.observable_of("profile", x))(jnp.ones(4))
    return G.flow_measures(v), at_rest, hb, jac


def test_traceable_flow_measures_match_numpy_and_rest_has_zero_gradient():
    rng = np.random.default_rng(0)
    v = np.cumsum(rng.uniform(0.0, 1.0, (3, 7)), -1)
    ours, at_rest, hb, jac = _traced_checks(jnp.asarray(v))
    ref = np_flow_measures(v)
    for k in ("Q", "E", "H_b", "Gamma_s"):
        np.testing.assert_allclose(np.asarray(ours[k]), ref[k], rtol=1e-13)
    np.testing.assert_allclose(np.asarray(ours["v_top"]), v[:, -1], rtol=0)
    assert np.all(np.asarray(at_rest) == 0.0)  # a pile at rest: H_b = 0, zero gradient
    np.testing.assert_allclose(np.asarray(hb), ref["H_b"], rtol=1e-13)  # vmap
    np.testing.assert_array_equal(np.asarray(jac), np.eye(4))  # jacfwd of the profile


def test_bad_input_is_refused():
    run = _run(100.0)
    with pytest.raises(ValueError, match="observable"):
        G.gradient(P1, run, "H_x")
    with pytest.raises(ValueError, match="wrt"):
        G.gradient(P1, run, "Q", ("phi", "psi"))
    with pytest.raises(ValueError, match="twice"):
        G.gradient(P1, run, "Q", "phi,phi")
    with pytest.raises(ValueError, match="N = 1"):
        G.gradient(Params.from_degrees(N=3), run, "Q", method="periodic")
    with pytest.raises(ValueError, match="mode"):
        G.gradient(P1, run, "Q", mode="sideways")
    # below the one-grain threshold (6.39 deg) the grain stops: a clear error, not NaN
    with pytest.raises(ValueError, match="does not flow"):
        G.gradient(Params.from_degrees(N=1, phi=4.0), run, "v_top", ("phi",))


# ------------------------------------------------------------------------ CLI

def test_cli_grad_json(capsys, exact_grad):
    _, g_ex = exact_grad
    argv = ["grad", "--N", "1", "--phi", "24", "--dt", "0.01", "--t-transient", "50",
            "--t-average", "150", "--seed", "3", "--replicas", "1", "--observable", "Gamma_s",
            "--wrt", "phi,rho,J,phi_s", "--json"]
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    assert rc == 0, err
    j = json.loads(out, parse_constant=lambda s: pytest.fail(f"non-JSON constant {s}"))
    assert set(j) >= {"value", "grad", "grad_err", "units", "method", "observable", "wrt"}
    assert j["method"] == "periodic" and j["observable"] == "Gamma_s"
    assert set(j["grad"]) == set(NAMES) == set(j["grad_err"])
    for w in NAMES:  # Gamma_s = v_1 for one grain
        assert j["grad"][w] == pytest.approx(g_ex[w], rel=1e-6)
        assert isinstance(j["grad_err"][w], float)
    assert j["units"]["phi"] == "per rad" and j["units"]["phi_s"] == "per rad"
    assert "per radian" in j["units"]["angles_in"]
    assert j["phi"] == 24.0 and j["N"] == 1


@pytest.mark.parametrize("extra, needle", [
    (["--wrt", "phi,theta"], "--wrt"),
    (["--N", "3", "--method", "periodic"], "--method"),
    (["--observable", "H_x"], "--observable"),
    (["--phi", "95"], "--phi"),
])
def test_cli_grad_bad_input(capsys, extra, needle):
    rc = cli.main(["grad", "--N", "1", "--t-average", "10", *extra])
    out, err = capsys.readouterr()
    assert rc == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("granjax: error: ") and needle in lines[0]


def test_cli_windowed_without_its_module_exits_2(capsys, monkeypatch):
    from granjax.sensitivity import shadowing

    monkeypatch.delattr(shadowing, "windowed_gradient")  # the estimator is not available
    rc = cli.main(["grad", "--N", "3", "--t-average", "10", "--method", "windowed", "--json"])
    out, err = capsys.readouterr()
    assert rc == 2 and out == ""
    assert ("windowed" in err and "granjax.sensitivity.shadowing" in err
            and len(err.strip().splitlines()) == 1)


def test_cli_grad_of_a_pile_defaults_to_the_ensemble_finite_difference(capsys, monkeypatch):
    """N > 1, --method auto: the stationary estimator (shadowing.fd_gradient), not the
    trajectory or short-horizon tangent; its dict reaches the JSON (the estimator itself is
    tested in tests/test_shadowing.py)."""
    import json

    from granjax.sensitivity import shadowing

    calls = []

    def fake(params, run, observable, wrt, *, key=None):
        calls.append((params.N, observable, tuple(wrt), run.t_average, run.replicas))
        return dict(value=7.5, value_err=0.5, grad={w: 1.0 + i for i, w in enumerate(wrt)},
                    grad_err={w: 0.1 for w in wrt}, method="ensemble-fd",
                    error_source="2 replicas")
    monkeypatch.setattr(shadowing, "fd_gradient", fake)
    rc = cli.main(["grad", "--N", "5", "--t-average", "400", "--replicas", "2",
                   "--wrt", "phi,rho", "--json"])
    out, _ = capsys.readouterr()
    assert rc == 0 and calls == [(5, "H_b", ("phi", "rho"), 400.0, 2)]
    d = json.loads(out)
    assert d["method"] == "fd" and d["value"] == 7.5 and d["grad"] == {"phi": 1.0, "rho": 2.0}
    assert d["grad_err"] == {"phi": 0.1, "rho": 0.1} and "rad" in d["units"]["phi"]


def test_vmap_over_angles_of_the_exact_one_grain_gradient():
    """jax.vmap(jax.jacfwd(...)) over phi through the event-located run: each angle's
    derivative is the closed form's (the design card: gradients vmapped over angles)."""
    from granjax import exact

    run = _run(100.0)
    phis = jnp.radians(jnp.array([22.0, 30.0]))

    def v(phi):
        return G.mean_observable(P1.replace(phi=phi), run, "v_top", method="periodic")

    d = jax.jit(jax.vmap(jax.jacfwd(v)))(phis)
    ex = jax.vmap(jax.grad(lambda f: exact.one_grain_mean_velocity(f, P1.phi_s, P1.rho, P1.J)))(phis)
    np.testing.assert_allclose(np.asarray(d), np.asarray(ex), rtol=1e-6)
