"""Test configuration: float64 for comparisons against references (the library itself
leaves JAX's global configuration alone), strict rank promotion."""

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")
