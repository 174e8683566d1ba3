"""The windowed-tangent gradient estimator (granjax.shadowing) on the one-grain pile, where
the answer is known: N = 1 has a periodic orbit whose mean velocity is a closed form
(granjax.exact), differentiable in phi and rho.

All calls share one compiled window (N = 1, the same tau, n_sub, dt), so the file compiles
the tangent integrator once."""

import math

import jax
import numpy as np
import pytest

from granjax import Params, RunSpec, exact
from granjax.sensitivity import shadowing as sh

P = Params.from_degrees(N=1, phi=24.0)
TAU, NSUB = 10.0, 5
RUN0 = RunSpec(dt=0.01, t_transient=0.0, t_average=TAU, replicas=2, seed=0)


@pytest.fixture(scope="module")
def on_orbit():
    """Two replicas after 2 windows (20 time units; the orbit attracts within a few periods
    of 2.32 time units)."""
    states = None
    for _ in range(2):
        r = sh.windowed_gradient(P, RUN0, "Q", ("phi", "rho"), tau=TAU, n_sub=NSUB, states=states,
                                 return_states=True)
        states = r["diagnostics"]["states"]
    assert min(r["diagnostics"]["per_replica_value"]) > 0.3  # both grains flow (no trap)
    return states


def test_one_window_tangent_equals_finite_differences(on_orbit):
    """One window, one replica, from a fixed state: the estimator is then the exact derivative
    of Q over the window (event times and saltation at the traps included)."""
    run = RunSpec(dt=0.01, t_transient=0.0, t_average=TAU, replicas=1)
    st = [on_orbit[0]]
    r = sh.windowed_gradient(P, run, "v_top", ("phi", "rho"), tau=TAU, n_sub=NSUB, states=st)
    assert r["method"] == "windowed-tangent" and set(r["grad"]) == {"phi", "rho"}
    for name, h in (("phi", 1e-6), ("rho", 1e-6)):
        plus = sh.windowed_gradient(P.replace(**{name: getattr(P, name) + h}), run, "v_top",
                                    ("phi", "rho"), tau=TAU, n_sub=NSUB, states=st)["value"]
        minus = sh.windowed_gradient(P.replace(**{name: getattr(P, name) - h}), run, "v_top",
                                     ("phi", "rho"), tau=TAU, n_sub=NSUB, states=st)["value"]
        fd = (plus - minus) / (2 * h)
        assert r["grad"][name] == pytest.approx(fd, rel=1e-5, abs=1e-8)
    # the window crossed traps (4 periods), so the event terms were exercised
    assert r["value"] > 0.3


def test_windowed_estimate_recovers_the_exact_one_grain_derivative(on_orbit):
    """Many windows: the estimate with a spin-up converges to d v / d p of the exact orbit;
    without the spin-up the relaxation of the tangent onto the orbit biases it (measured:
    about 12 % low), which the test also checks, so that it can tell the two apart."""
    run = RunSpec(dt=0.01, t_transient=0.0, t_average=10 * TAU, replicas=2)
    r = sh.windowed_gradient(P, run, "Q", ("phi", "rho"), tau=TAU, n_sub=NSUB, spinup=6.0,
                             states=on_orbit)
    v = lambda phi, rho: float(exact.one_grain_mean_velocity(phi, P.phi_s, rho, P.J))
    v_exact = v(P.phi, P.rho)
    # the closed form differentiated by central differences (h = 1e-5: error ~1e-10 relative;
    # cheaper to compile here than jax.grad of the quadrature, which tests/test_exact.py checks)
    h = 1e-5
    ex = ((v(P.phi + h, P.rho) - v(P.phi - h, P.rho)) / (2 * h),
          (v(P.phi, P.rho + h) - v(P.phi, P.rho - h)) / (2 * h))
    assert r["value"] == pytest.approx(v_exact, rel=2e-3)
    for name, g in zip(("phi", "rho"), ex):
        assert np.isfinite(r["grad"][name]) and np.isfinite(r["grad_err"][name])
        assert r["grad_err"][name] > 0
        assert r["grad"][name] == pytest.approx(float(g), rel=1e-2)
    # lag tau / n_sub without spin-up: the plain windowed mean is biased low
    by = r["diagnostics"]["by_tau"]
    assert [row["lag"] for row in by] == pytest.approx([2.0, 4.0, 6.0, 8.0, 10.0])
    assert by[-1]["grad"]["phi"] < 0.95 * float(ex[0])
    assert len(r["diagnostics"]["tangent_growth"]["phi"]) == NSUB + 1


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="observable"):
        sh.windowed_gradient(P, RUN0, "H_x", ("phi",))
    with pytest.raises(ValueError, match="wrt"):
        sh.windowed_gradient(P, RUN0, "Q", ("theta",))
    with pytest.raises(ValueError, match="tau"):
        sh.windowed_gradient(P, RUN0, "Q", ("phi",), tau=2 * TAU)  # longer than t_average
    with pytest.raises(ValueError, match="multiple"):
        sh.windowed_gradient(P, RUN0, "Q", ("phi",), tau=1.0, n_sub=3)
    with pytest.raises(ValueError, match="spinup"):
        sh.windowed_gradient(P, RUN0, "Q", ("phi",), tau=TAU, n_sub=NSUB, spinup=TAU)


def test_flow_observable_matches_observables_module():
    from granjax.observables import flow_measures
    v = np.array([0.1, 0.4, 1.3, 2.0])
    ref = flow_measures(v)
    assert float(sh.flow_observable("H_b", v)) == pytest.approx(float(ref["H_b"]), rel=1e-14)
    assert float(sh.flow_observable("Gamma_s", v)) == pytest.approx(float(ref["Gamma_s"]), rel=1e-14)
    assert float(sh.flow_observable("Q", v)) == pytest.approx(float(ref["Q"]), rel=1e-14)
    assert float(sh.flow_observable("H_b", np.zeros(4))) == 0.0
    g = jax.grad(lambda x: sh.flow_observable("H_b", x))(np.zeros(4))
    assert np.all(np.asarray(g) == 0.0)
    assert math.isfinite(float(sh.flow_observable("v_top", v)))


def test_fd_gradient_matches_the_tangent_at_equal_horizon(on_orbit):
    """fd_gradient (central differences of the ensemble mean, the same state for both
    branches) and the windowed tangent estimate the same thing at equal horizon: with a tiny
    step and the linear observable Q they agree to rounding; the FD estimate itself is read
    over the second half [T/2, T] and comes with an error bar."""
    run = RunSpec(dt=0.01, t_transient=0.0, t_average=TAU, replicas=2)
    w = sh.windowed_gradient(P, run, "Q", ("phi", "rho"), tau=TAU, n_sub=NSUB, states=on_orbit)
    f = sh.fd_gradient(P, run, "Q", ("phi", "rho"), h=dict(phi=1e-6, rho=1e-6), states=on_orbit,
                       n_sub=10)
    assert f["method"] == "ensemble-fd" and f["diagnostics"]["window"] == [TAU / 2, TAU]
    for name in ("phi", "rho"):
        fd = f["diagnostics"]["fd"][name]
        for row in w["diagnostics"]["by_tau"]:  # lags 2, 4, ..., 10 against horizons 1, ..., 10
            j = int(round(row["lag"])) - 1
            assert fd["times"][j] == pytest.approx(row["lag"])
            assert fd["fd"][j] == pytest.approx(row["grad"][name], rel=1e-4, abs=1e-6)
        assert np.isfinite(f["grad"][name]) and f["grad_err"][name] > 0
    assert f["value"] == pytest.approx(w["value"], rel=0.05)
    with pytest.raises(ValueError, match="even"):
        sh.fd_gradient(P, run, "Q", ("phi",), states=on_orbit, n_sub=3)
