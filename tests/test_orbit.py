"""(c) One grain: the mean velocity against the exact periodic orbit, and the convergence
order of the stick-slip method (4) against the naive fixed-step RK4 (about 1).

Measured (python -m benchmarks orbit): stick-slip 3.0e-11 at dt = 0.01, order 3.98;
naive 4.5e-3 at dt = 0.01, order 0.91."""

import pytest

from benchmarks.accuracy.orbit import one_grain_orbit_errors

DTS = [0.04, 0.02, 0.01, 0.005]


@pytest.mark.parametrize("phi_deg", [24.0, 35.0])
def test_stickslip_matches_exact_orbit_at_fourth_order(phi_deg):
    errs, order, _, _ = one_grain_orbit_errors("stickslip", phi_deg, DTS)
    assert errs[DTS.index(0.01)] <= 1e-8, errs
    assert order >= 3.0, (order, errs)


def test_naive_rk4_is_first_order_at_the_kink():
    errs, order, _, _ = one_grain_orbit_errors("naive", 24.0, DTS)
    # recorded beside the accurate method's order: the kink makes plain RK4 first order
    assert 0.5 < order < 1.5, (order, errs)
    assert errs[DTS.index(0.01)] > 1e-3
