"""Test configuration: float64 on, as the library itself never does (STYLE.md)."""

import jax

jax.config.update("jax_enable_x64", True)
