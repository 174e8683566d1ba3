"""Sensitivities of the flow measures to the parameters: autodiff, finite differences,
windowed tangents, shadowing."""

from .core import *  # noqa: F401,F403
from .core import __all__ as __all__
