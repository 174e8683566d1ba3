"""The integrators as objects: every method of ``granjax.integrators.METHODS`` behind the one
interface; a method name and its object give the same numbers; each tolerance has one default."""

import dataclasses

import jax
import numpy as np
import pytest
from helpers import ALL_INTEGRATORS, ALL_METHODS

import granjax
from granjax.integrators import METHODS, AbstractIntegrator, StickSlip, from_method
from granjax.integrators.events import THETA_CATCH, V_CATCH
from granjax.params import Params, RunSpec

SHORT = dict(dt=0.01, t_transient=0.5, t_average=1.0, batches=2, replicas=2)


def test_methods_table_names_each_class_once():
    assert ALL_METHODS == ("stickslip", "naive", "imex")
    for name, cls in METHODS.items():
        assert issubclass(cls, AbstractIntegrator) and cls.name == name
        assert cls.default_layout in ("map", "vmap")
    assert [type(i) for i in ALL_INTEGRATORS] == list(METHODS.values())


def test_tolerance_defaults_are_defined_once():
    run, ss = RunSpec(), StickSlip()
    assert (run.v_catch, run.theta_catch) == (V_CATCH, THETA_CATCH) == (ss.v_catch, ss.theta_catch)
    assert RunSpec(v_catch=2e-3).integrator == StickSlip(v_catch=2e-3)


def test_unknown_or_wrong_method_is_refused():
    with pytest.raises(ValueError, match="method"):
        RunSpec(method="euler")
    with pytest.raises(TypeError, match="method"):
        from_method(3)
    with pytest.raises(ValueError, match="given twice"):
        RunSpec(method=StickSlip(), v_catch=5e-3)
    with pytest.raises(ValueError, match="loop"):
        StickSlip(loop="fast")


@pytest.mark.parametrize("integrator", ALL_INTEGRATORS, ids=ALL_METHODS)
def test_object_and_name_give_the_same_numbers(integrator):
    jax.config.update("jax_enable_x64", True)
    p = Params.from_degrees(N=6, phi=24.0)
    by_name = granjax.simulate(p, RunSpec(method=integrator.name, **SHORT), progress=False)
    by_object = granjax.simulate(p, RunSpec(method=integrator, **SHORT), progress=False)
    for k in ("marks", "k1", "theta", "omega", "energy_end", "dissipated"):
        np.testing.assert_array_equal(by_name.raw[k], by_object.raw[k])
    assert by_object.to_json()["method"] == integrator.name
    assert by_object.run["batching"] == type(integrator).default_layout


def test_loop_kind_is_a_field_not_a_new_method():
    ss = StickSlip(v_catch=2e-3)
    ck = ss.with_loop("checkpointed")
    assert isinstance(ck, StickSlip) and ck.loop == "checkpointed" and ck.v_catch == 2e-3
    assert ss.with_loop("lax") is ss
    assert dataclasses.asdict(ck) | {"loop": "lax"} == dataclasses.asdict(ss)
    assert ss.settings() == {"name": "stickslip", "v_catch": 2e-3, "theta_catch": THETA_CATCH,
                             "loop": "lax"}
