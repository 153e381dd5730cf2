"""The one global switch of jaxplan: float64 everywhere (IPOPT works in float64)."""

import jax

jax.config.update("jax_enable_x64", True)
