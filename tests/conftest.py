"""Test configuration: float64 is the reference precision, switched on explicitly here
(granjax itself never flips JAX's global flags on import)."""

import jax

jax.config.update("jax_enable_x64", True)
