"""Small numerical helpers shared across modules."""

import jax.numpy as jnp
from jaxtyping import Array, Float


def safe_norm(x: Float[Array, "*batch n"], axis: int = -1) -> Float[Array, "*batch"]:
    """|x|, with derivative 0 rather than NaN at x = 0 (where |x| is not differentiable):
    differentiating through the solver's iterations meets zero steps and gradients."""
    squared = jnp.sum(x**2, axis=axis)
    positive = squared > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, squared, 1)), 0)
