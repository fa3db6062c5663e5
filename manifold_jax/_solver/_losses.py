"""The robust losses of `manifold_jax.losses` (whose docstring states them), and how a
solver applies one to a pytree of residual blocks (`robust_cost`)."""

import abc

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.core import Tracer
from jaxtyping import Array, Float, PyTree, Scalar

from .._numerics import masked_sqrt


def check_scale(loss: str, name: str, value) -> None:
    """Refuse a concrete scale parameter that is not a finite positive number whose
    square is a normal float of its dtype (a Python number's is float64).

    The losses compute with the square: a scale whose square underflows to 0 or
    overflows to inf (|a| below about 1e-154 or above 1e154 in float64, 1e-19 and 1e19
    in float32) would make every residual an outlier, or none, and a solve on it would
    still report success. A traced scale (under jit, vmap or grad, as the stages of
    graduated non-convexity make) is not checked: its value is not known.
    """
    if isinstance(value, Tracer):
        return
    x = np.asarray(value)
    if x.dtype == bool or not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)):
        raise ValueError(f"{loss}: {name} must be a positive number; got {value!r}.")
    finfo = np.finfo(x.dtype if np.issubdtype(x.dtype, np.floating) else np.float64)
    # np.float64 bounds for integers and Python floats; √tiny and √max of the dtype.
    low, high = np.sqrt(finfo.tiny), np.sqrt(finfo.max)
    if not np.all((x >= low) & (x <= high)):  # also refuses NaN
        raise ValueError(
            f"{loss}: {name} must be finite and positive, with a square representable in {finfo.dtype} "
            f"(between {low:.1e} and {high:.1e}); got {value!r}."
        )


class AbstractLoss(eqx.Module):
    """A robust loss ρ(s) of a residual block's squared norm s ≥ 0, with its first two
    derivatives in closed form (what the corrected Gauss–Newton model needs; see
    `manifold_jax/_solver/_least_squares.py`). `loss(s)` is `loss.value(s)`."""

    @abc.abstractmethod
    def value(self, s: Float[Array, "*blocks"]) -> Float[Array, "*blocks"]:
        """ρ(s)."""

    @abc.abstractmethod
    def first_derivative(self, s: Float[Array, "*blocks"]) -> Float[Array, "*blocks"]:
        """ρ'(s), ≥ 0."""

    @abc.abstractmethod
    def second_derivative(self, s: Float[Array, "*blocks"]) -> Float[Array, "*blocks"]:
        """ρ''(s)."""

    def __call__(self, s: Float[Array, "*blocks"]) -> Float[Array, "*blocks"]:
        return self.value(s)


class Huber(AbstractLoss):
    """Huber's loss, Ceres' `HuberLoss(a)`: quadratic up to |r| = a, linear in |r|
    beyond, so an outlier's pull is bounded (convex).

    ρ(s) = s for s ≤ a², 2a√s − a² for s > a²; ρ'(s) = min(1, a/√s);
    ρ''(s) = 0 for s ≤ a², −a / (2 s^{3/2}) beyond.
    """

    a: Float[Array, ""] | float

    def __check_init__(self):
        check_scale("Huber", "a", self.a)

    def value(self, s):
        far = s > self.a**2
        return jnp.where(far, 2 * self.a * masked_sqrt(s, far) - self.a**2, s)

    def first_derivative(self, s):
        far = s > self.a**2
        return jnp.where(far, self.a / masked_sqrt(s, far), jnp.ones_like(s))

    def second_derivative(self, s):
        far = s > self.a**2
        root = masked_sqrt(s, far)
        return jnp.where(far, -0.5 * self.a / (s * root), jnp.zeros_like(s))


class Cauchy(AbstractLoss):
    """The Cauchy (Lorentzian) loss, Ceres' `CauchyLoss(a)`: logarithmic growth.

    ρ(s) = a² log(1 + s/a²); ρ'(s) = 1 / (1 + s/a²); ρ''(s) = −(1/a²) / (1 + s/a²)².
    """

    a: Float[Array, ""] | float

    def __check_init__(self):
        check_scale("Cauchy", "a", self.a)

    def value(self, s):
        return self.a**2 * jnp.log1p(s / self.a**2)

    def first_derivative(self, s):
        return 1 / (1 + s / self.a**2)

    def second_derivative(self, s):
        return -1 / (self.a**2 * (1 + s / self.a**2) ** 2)


class GemanMcClure(AbstractLoss):
    """The Geman–McClure loss, bounded by a²: a far outlier costs a constant.

    ρ(s) = a² s / (a² + s); ρ'(s) = a⁴ / (a² + s)²; ρ''(s) = −2a⁴ / (a² + s)³.

    This is Yang et al.'s ρ(r) = c̄² r² / (c̄² + r²) with c̄ = a (GTSAM's `GemanMcClure(c)`
    is half of it). Non-convex for s > a²/3: from a poor start a local solve can end on
    a wrong minimum, which `graduated=True` avoids.
    """

    a: Float[Array, ""] | float

    def __check_init__(self):
        check_scale("GemanMcClure", "a", self.a)

    # Written with ratios of at most 1 (not a²s and a⁴), which stay finite for every
    # accepted scale.
    def value(self, s):
        return self.a**2 * (s / (self.a**2 + s))

    def first_derivative(self, s):
        return (self.a**2 / (self.a**2 + s)) ** 2

    def second_derivative(self, s):
        return -2 * (self.a**2 / (self.a**2 + s)) ** 2 / (self.a**2 + s)


class TruncatedQuadratic(AbstractLoss):
    """The truncated quadratic (truncated least squares, TLS): ordinary least squares
    for |r| ≤ threshold, a constant beyond, so an outlier has no influence at all.

    ρ(s) = min(s, threshold²); ρ'(s) = 1 for s ≤ threshold², 0 beyond; ρ''(s) = 0
    (away from the kink). Use it with `graduated=True`: started far from the inliers,
    a local solve has nothing to go on.
    """

    threshold: Float[Array, ""] | float

    def __check_init__(self):
        check_scale("TruncatedQuadratic", "threshold", self.threshold)

    def value(self, s):
        return jnp.minimum(s, self.threshold**2)

    def first_derivative(self, s):
        return jnp.where(s <= self.threshold**2, jnp.ones_like(s), jnp.zeros_like(s))

    def second_derivative(self, s):
        return jnp.zeros_like(s)


# -- residual blocks ------------------------------------------------------------------


def block_size(shape: tuple[int, ...]) -> int:
    """The size of the residual blocks in a leaf of this shape: its last axis for two or
    more dimensions, else 1 (see the module)."""
    return shape[-1] if len(shape) >= 2 else 1


def squared_norms(residual: PyTree) -> Float[Array, " blocks"]:
    """sᵢ = |rᵢ|² of every residual block, concatenated over `jax.tree.leaves`."""
    leaves = [jnp.asarray(r) for r in jax.tree.leaves(residual)]
    return jnp.concatenate(
        [jnp.sum(r.reshape(-1, block_size(r.shape)) ** 2, axis=-1) for r in leaves if r.size] or [jnp.zeros((0,))]
    )


def robust_cost(loss: AbstractLoss | None, residual: PyTree) -> Scalar:
    """½ Σᵢ ρ(|rᵢ|²) over the residual blocks; ½Σ r² when `loss` is None."""
    if loss is None:
        # An array also for a residual without leaves (a weakly typed 0, not the float 0.0).
        return jnp.asarray(0.5 * sum(jnp.sum(r**2) for r in jax.tree.leaves(residual)))
    return 0.5 * jnp.sum(loss.value(squared_norms(residual)))
