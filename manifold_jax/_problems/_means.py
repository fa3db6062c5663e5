"""The geodesic (Karcher) L2 mean of rotations, by the library's own Newton method."""

import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float

from .._manifolds._so3 import SO3
from .._solver._minimise import minimise


def _spread(mean: SO3, data) -> Float[Array, ""]:
    """½ Σ wᵢ θᵢ² / Σ wᵢ, θᵢ the angle between `mean` and the i-th rotation."""
    rotations, weights = data
    angles = (rotations.inverse() @ mean).log()
    return 0.5 * jnp.sum(weights * jnp.sum(angles**2, axis=-1)) / jnp.sum(weights)


def geodesic_mean(
    rotations: SO3, weights: Float[ArrayLike, " n"] | None = None, *, throw: bool = True
) -> optx.Solution:
    """The geodesic L2 mean of a batch of rotations: R minimising Σᵢ wᵢ θᵢ², θᵢ the
    angle from R to Rᵢ (the Karcher mean, the rotation analogue of the arithmetic mean).

    Solved by `mj.minimise` from the chordal mean (`SO3.mean`, scipy's
    `Rotation.mean`), which is within a few degrees of it for rotations that are not
    spread over half turns, so that the Newton steps converge quadratically from the
    first. Unlike the chordal mean it is not a closed form, and it is not unique when
    the rotations are spread beyond a ball of radius π/2: `sol.result` then says
    whether the point found is a proven minimum.

    **Arguments:**

    - `rotations`: an `SO3` of batch shape (n,), n ≥ 1.
    - `weights`: non-negative, of shape (n,) (default all ones); refused as in `SO3.mean`.
    - `throw`: raise when the solve is not `successful` (pass False under `vmap`).

    **Returns:** the `optimistix.Solution` of `mj.minimise`: `sol.value` the mean (an
    `SO3` of batch shape ()), `sol.stats["value"]` ½ Σ wᵢ θᵢ² / Σ wᵢ there.

    ```python
    import jax.numpy as jnp
    import manifold_jax as mj

    r = mj.SO3.exp(jnp.array([[0.3, 0.0, 0.0], [-0.1, 0.0, 0.0], [0.1, 0.0, 0.0]]))
    mj.geodesic_mean(r).value.log()  # [0.1, 0, 0]: the mean angle about one axis
    ```
    """
    if not isinstance(rotations, SO3) or len(rotations.batch_shape) != 1:
        raise ValueError("geodesic_mean needs an SO3 of batch shape (n,).")
    start = rotations.mean(weights)  # also checks the weights
    dtype = rotations.wxyz.dtype
    w = jnp.ones(rotations.batch_shape, dtype) if weights is None else jnp.asarray(weights).astype(dtype)
    return minimise(_spread, start, (rotations, w), throw=throw, compress=False)
