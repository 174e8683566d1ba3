"""Input validation: bad values raise ValueError naming the parameter, value and range."""

import math

import pytest

from granjax.params import Params, RunSpec, dt_stability_limit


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
