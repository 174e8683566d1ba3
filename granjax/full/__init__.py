"""The full model of Eqs. (5)-(6): configuration-dependent inertia, no friction between shocks,
a plastic shock at every re-indexing."""

from .core import *  # noqa: F401,F403
from .core import __all__ as __all__
