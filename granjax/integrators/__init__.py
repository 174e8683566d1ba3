"""The integrators of Eq. (7), as objects behind one interface (``AbstractIntegrator``).

* ``StickSlip`` (default): RK4 on the smooth pieces, located trap crossings, held traps.
* ``NaiveRK4``: diffrax fixed-step classical RK4, angles wrapped after each step (baseline).
* ``IMEX``: the naive re-indexing with the quadratic friction linearly implicit.

``METHODS`` maps the names of ``RunSpec(method=...)`` / ``--method`` to the classes. The modules
hold the machinery: ``rk4`` (the tableau and the step written out), ``rk4_solvers`` (the diffrax
solver classes: imported on first use, with diffrax), ``naive``, ``stickslip``, ``imex``, ``events``
(event location) and ``heldset`` (catch clusters, settling the held set), both shared with the
full model, ``loops`` (the one seam to ``equinox.internal``), ``stability`` (step limits).
"""

from . import events as events
from . import heldset as heldset
from . import imex as imex
from . import loops as loops
from . import naive as naive
from . import rk4 as rk4
from . import stability as stability
from . import stickslip as stickslip
from .base import IMEX as IMEX
from .base import METHODS as METHODS
from .base import AbstractIntegrator as AbstractIntegrator
from .base import NaiveRK4 as NaiveRK4
from .base import StickSlip as StickSlip
from .base import from_method as from_method

__all__ = ["AbstractIntegrator", "StickSlip", "NaiveRK4", "IMEX", "METHODS", "from_method"]
