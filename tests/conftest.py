"""Test configuration: float64 everywhere, chosen once at the entry point (not on import)."""

import jax

jax.config.update("jax_enable_x64", True)
