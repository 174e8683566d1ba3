"""Reproduction of every figure of the paper."""

from .core import *  # noqa: F401,F403
from .core import __all__ as __all__
