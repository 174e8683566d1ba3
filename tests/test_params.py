"""Input validation: bad values raise ValueError naming the parameter, value and range; values
that are not numbers at all (a string angle) raise TypeError naming the parameter."""

import math

import jax.numpy as jnp
import numpy as np
import pytest

from granjax.params import Params, RunSpec, check_type, dt_stability_limit


def test_from_degrees_stores_radians():
    p = Params.from_degrees(N=5, phi=24.0, phi_s=40.0, rho=1.0, J=0.5)
    assert p.phi == pytest.approx(math.radians(24.0))
    assert p.phi_s == pytest.approx(math.radians(40.0))
    assert p.phi_deg == pytest.approx(24.0)


@pytest.mark.parametrize("kw, name", [
    (dict(N=0), "N"), (dict(N=2.5), "N"), (dict(N=True), "N"),
    (dict(phi=90.0), "phi"), (dict(phi=-90.0), "phi"), (dict(phi=float("nan")), "phi"),
    (dict(phi_s=0.0), "phi_s"), (dict(phi_s=90.0), "phi_s"), (dict(phi_s=float("inf")), "phi_s"),
    (dict(rho=-0.1), "rho"), (dict(rho=float("nan")), "rho"),
    (dict(J=-1e-3), "J"), (dict(J=float("inf")), "J"),
])
def test_bad_params_raise_naming_the_parameter(kw, name):
    with pytest.raises(ValueError) as e:
        Params.from_degrees(**kw)
    msg = str(e.value)
    assert msg.startswith(name + " ")
    assert "allowed range" in msg or "integer" in msg


@pytest.mark.parametrize("kw, name", [
    (dict(dt=0.0), "dt"), (dict(dt=-0.01), "dt"), (dict(dt=float("nan")), "dt"),
    (dict(t_transient=-1.0), "t_transient"), (dict(t_average=float("inf")), "t_average"),
    (dict(replicas=0), "replicas"), (dict(start="bogus"), "start"),
    (dict(method="euler"), "method"), (dict(v_catch=-1.0), "v_catch"),
])
def test_bad_run_raises_naming_the_parameter(kw, name):
    with pytest.raises(ValueError) as e:
        RunSpec(**kw)
    assert str(e.value).startswith(name + " ")


def test_unstable_dt_is_rejected_with_the_limit():
    p = Params.from_degrees(N=50)
    lim = dt_stability_limit(p, RunSpec().omega0)
    assert 0.005 < lim < 0.1
    RunSpec(dt=0.9 * lim).check_stable(p)
    with pytest.raises(ValueError, match=r"^dt = .*stability limit"):
        RunSpec(dt=1.5 * lim).check_stable(p)


def test_params_are_immutable():
    p = Params.from_degrees()
    with pytest.raises(Exception):
        p.phi = 0.3
    q = p.replace(phi=0.3)
    assert q.phi == 0.3 and p.phi != 0.3


def test_averaging_window_shorter_than_half_a_step_is_refused():
    # it would hold no step and report the statistics of a pile at rest (H = Gamma = 0)
    with pytest.raises(ValueError, match=r"^t_average = 0.004 is shorter than half a step"):
        RunSpec(dt=0.01, t_average=0.004)
    assert RunSpec(dt=0.01, t_average=0.0).n_steps(0.0) == 0  # an empty window, asked for
    assert RunSpec(dt=0.01, t_average=0.006).n_steps(0.006) == 1


@pytest.mark.parametrize("build, name", [
    (lambda: Params.from_degrees(phi="24"), "phi"),
    (lambda: Params.from_degrees(phi_s="40"), "phi_s"),
    (lambda: Params.from_degrees(rho="1"), "rho"),
    (lambda: Params.from_degrees(J=None), "J"),
    (lambda: Params.from_degrees(phi=[20.0, "x"]), "phi"),
    (lambda: Params.from_degrees(phi=1j), "phi"),
    (lambda: Params.from_degrees(N="5"), "N"),
    (lambda: Params(N=3, phi="0.4", phi_s=0.7, rho=1.0, J=0.5), "phi"),
    (lambda: Params(N=3, phi=0.4, phi_s=True, rho=1.0, J=0.5), "phi_s"),
    (lambda: Params.from_degrees().replace(phi="0.4"), "phi"),
])
def test_values_that_are_not_numbers_are_type_errors(build, name):
    # "24" used to be accepted (converted) and fail later, far from the cause
    with pytest.raises(TypeError) as e:
        build()
    msg = str(e.value)
    assert msg.startswith(name + " = ") and "must be" in msg and "\n" not in msg


def test_the_angle_type_error_says_the_unit():
    with pytest.raises(TypeError, match=r"^phi = '24' is a str: it must be a real number in degrees$"):
        Params.from_degrees(phi="24")
    with pytest.raises(TypeError, match=r"^phi = '0.4' is a str: it must be a real number in radians$"):
        Params(N=3, phi="0.4", phi_s=0.7, rho=1.0, J=0.5)


@pytest.mark.parametrize("kw, name", [
    (dict(dt="0.01"), "dt"), (dict(t_average="100"), "t_average"),
    (dict(t_transient=None), "t_transient"), (dict(omega0="1"), "omega0"),
    (dict(replicas="2"), "replicas"), (dict(batches="10"), "batches"), (dict(seed="0"), "seed"),
])
def test_run_settings_that_are_not_numbers_are_type_errors(kw, name):
    with pytest.raises(TypeError, match="^" + name + " = "):
        RunSpec(**kw)


def test_numbers_of_any_numeric_type_are_accepted():
    assert Params.from_degrees(N=np.int64(3), phi=np.float32(24.0)).N == 3
    assert Params.from_degrees(phi=24).phi == pytest.approx(math.radians(24.0))  # an int angle
    assert Params.from_degrees(phi=jnp.asarray(24.0)).phi == pytest.approx(math.radians(24.0))
    assert Params.from_degrees(phi=np.array([20.0, 24.0])).phi.shape == (2,)
    assert Params.from_degrees(phi=[20.0, 24.0]).phi.shape == (2,)
    assert RunSpec(dt=np.float64(0.01), replicas=np.int32(2)).replicas == 2


def test_check_type_names_the_argument():
    check_type("run", RunSpec(), RunSpec, "a granjax.RunSpec")
    with pytest.raises(TypeError, match=r"^run must be a granjax\.RunSpec, not dict; a dict of "
                                        r"settings gives one as granjax\.RunSpec\(\*\*settings\)$"):
        check_type("run", {"dt": 0.01}, RunSpec, "a granjax.RunSpec")
