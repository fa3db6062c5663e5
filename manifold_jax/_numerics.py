"""The bottom layer: NaN-safe arithmetic (a "double where" keeps the untaken branch's
derivative finite), normalisation by scale, and the input checks every point
constructor makes. It imports nothing of the package."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, PyTree


def masked_sqrt(s: ArrayLike, positive: ArrayLike) -> Array:
    """√s where `positive`, 1 elsewhere: for the branch of a `jnp.where` that is used
    only where `positive` holds, whose unused part must stay finite under
    differentiation, or its NaN leaks into the gradient."""
    return jnp.sqrt(jnp.where(positive, s, 1))


def safe_sqrt(x: ArrayLike) -> Array:
    """√x where x > 0, else 0, with derivative 0 rather than inf or NaN there (√ has an
    infinite derivative at 0, and a NaN in the untaken branch of a `jnp.where` still
    poisons its derivative: the "double where" of `safe_divide`)."""
    x = jnp.asarray(x)
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1)), 0)


def safe_norm(x: Float[Array, "*batch n"], axis: int = -1) -> Float[Array, "*batch"]:
    """|x|, with derivative 0 rather than NaN at x = 0 (where |x| is not differentiable):
    differentiating through the solver's iterations meets zero steps and gradients.

    For vectors of moderate size (steps, normalised model quantities): the squares
    overflow beyond about 1e154 in float64 and 1e19 in float32. `scaled_norm` takes
    any magnitude, at the price of a maximum and a division (measurable in the solver's
    step, which is why it is not the default)."""
    return safe_sqrt(jnp.sum(x**2, axis=axis))


def scaled_norm(x: Float[Array, "*batch n"], axis: int = -1) -> Float[Array, "*batch"]:
    """`safe_norm` for entries of any finite magnitude: divided by the largest before
    they are squared, so that gradients on the scale of 1e200 (or 1e-200) neither
    overflow nor underflow."""
    largest = usable_scale(jax.lax.stop_gradient(jnp.max(jnp.abs(x), axis=axis, keepdims=True, initial=0.0)))
    # At most 1/tiny, as in `scaled`: a larger divisor's reciprocal is flushed to zero.
    largest = jnp.minimum(largest, 1 / jnp.finfo(largest.dtype).tiny)
    return safe_norm(x / largest, axis) * jnp.squeeze(largest, axis)


def safe_divide(numerator: ArrayLike, denominator: ArrayLike, where: ArrayLike | None = None) -> Array:
    """numerator / denominator where `where` holds (default: where the denominator is
    positive), else 0.

    The "double where": the untaken branch divides by 1, so neither the value nor the
    derivative of the discarded quotient can be inf or NaN (a NaN in the untaken
    branch of a `jnp.where` still poisons its derivative)."""
    denominator = jnp.asarray(denominator)
    divide = denominator > 0 if where is None else where
    return jnp.where(divide, numerator / jnp.where(divide, denominator, 1), 0)


def usable_scale(scale: ArrayLike) -> Array:
    """`scale` where it is positive and finite, else 1: a divisor that normalises a
    quantity by its size and leaves zero, inf and NaN quantities as they are."""
    scale = jnp.asarray(scale)
    return jnp.where((scale > 0) & jnp.isfinite(scale), scale, 1)


def tree_where(pred, on_true: PyTree, on_false: PyTree) -> PyTree:
    """`jnp.where(pred, a, b)` leaf by leaf over two pytrees of one structure."""
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


# -- input checks of the point constructors ------------------------------------------


def floating(x: ArrayLike, dtype=None) -> Array:
    """`x` as a JAX array of a floating dtype (integers become JAX's default float).

    An explicit `dtype` that is not floating is refused with a `ValueError`: every
    `dtype=` parameter of the constructors (`identity`, `random`, `covering`, ...) comes
    here, and points of integers would silently be JAX's default float instead."""
    if dtype is not None and not jnp.issubdtype(dtype, jnp.floating):
        raise ValueError(f"dtype must be a floating dtype (float32 or float64); got {np.dtype(dtype).name}.")
    x = jnp.asarray(x, dtype=dtype)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def check_last_axes(name: str, x: Array, expected: tuple[int, ...]) -> None:
    """Refuse, at trace time, an `x` whose trailing axes are not `expected`."""
    if x.shape[x.ndim - len(expected) :] != expected or x.ndim < len(expected):
        raise ValueError(f"{name} must have shape (..., {', '.join(map(str, expected))}); got {x.shape}.")


def refuse_nonfinite(name: str, what: str, x: Array) -> Array:
    """`x`, refused with an error (raised also under jit) if any entry is NaN or inf:
    the one message every constructor gives for non-finite input."""
    return eqx.error_if(x, ~jnp.all(jnp.isfinite(x)), f"{name}: {what} is not finite (it has NaN or inf entries).")


def scaled(x: Array, axis: int | tuple[int, ...] = -1) -> tuple[Array, Array]:
    """`x` divided by its largest |entry| over `axis` (at most 1/tiny of its dtype),
    and that divisor, the scale (kept dims).

    The quotient has entries in [−4, 4] and one of them of magnitude at least 1, so
    sums of squares of it neither overflow nor underflow: normalising it is exact for
    any finite nonzero magnitude, up to the largest float (a float32 vector of size
    1e38 or 1e-30, a float64 one of 1e308). All-zero rows stay zero (scale 0, divided
    by 1). The scale carries no derivative: everything normalised afterwards is
    invariant to it, so its derivative is exactly that of the unscaled formula.
    """
    scale = jax.lax.stop_gradient(jnp.max(jnp.abs(x), axis=axis, keepdims=True))
    # At most 1/tiny (2¹⁰²² in float64): XLA divides by multiplying with the reciprocal
    # and flushes subnormals to zero, so a larger divisor would turn x into zeros. The
    # quotient then has entries up to 4 in magnitude, whose squares are as safe.
    scale = jnp.minimum(scale, 1 / jnp.finfo(x.dtype).tiny)
    return x / jnp.where(scale > 0, scale, 1), scale
