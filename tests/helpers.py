"""Shared test fixtures: the integrators that integrator-generic tests run on (like diffrax's
``test/helpers.py`` ``all_ode_solvers``).

A new integrator registered in ``granjax.integrators.METHODS`` is picked up here, so every test
that parametrizes over these runs on it too::

    from helpers import ALL_INTEGRATORS, ALL_METHODS

    @pytest.mark.parametrize("method", ALL_METHODS)
    def test_something(method): ...

    @pytest.mark.parametrize("integrator", ALL_INTEGRATORS, ids=ALL_METHODS)
    def test_other(integrator): ...
"""

from granjax.integrators import METHODS

ALL_METHODS = tuple(METHODS)
"""The names of ``RunSpec(method=...)``: ``("stickslip", "naive", "imex")``."""

ALL_INTEGRATORS = tuple(cls() for cls in METHODS.values())
"""One integrator object of each class, default settings, in the order of ``ALL_METHODS``."""

__all__ = ["ALL_METHODS", "ALL_INTEGRATORS"]
