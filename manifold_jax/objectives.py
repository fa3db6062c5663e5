"""Ready-made objectives: Wahba's problem, the fit behind `python -m manifold_jax`.

Wahba's problem is argmin over R in SO(3) of Σₖ wₖ |uₖ − R vₖ|², the convention of
scipy's `Rotation.align_vectors(u, v)`: R maps the v's onto the u's.

**Three points are enough.** With A the n×3 matrix of rows √wₖ vₖᵀ, C that of rows
√wₖ uₖᵀ, and A = QT its thin QR factorisation,

    Σ w|u − R v|² = |C − A Rᵀ|²_F = |QᵀC − T Rᵀ|²_F + |C − Q QᵀC|²_F,

because the columns of Q span those of A. The first term is a Wahba problem with the
three points u′ⱼ = (QᵀC)ⱼ, v′ⱼ = Tⱼ (the rows); the second does not depend on R. So
each evaluation of the objective, and of its chart gradient and Hessian, costs the
same for 3 points or 3000.

Why not the shorter expansion Σ w(|u|² + |v|²) − 2 tr(Rᵀ B), B = Σ w u vᵀ? It is as
cheap, but it computes a small cost as the difference of two large numbers, so its
rounding error is eps · Σ w|u|², not eps · cost. The trust-region test compares
decreases of f between iterates; below that rounding level it rejects good steps.
Measured on 2000 random fits (10 points, noise 0.01, from the identity), the largest
angle to the SVD solution (rad) and the most steps:

| form                   | float64        | float32        |
|------------------------|----------------|----------------|
| Σ ‖u − R v‖², n terms | 1.6e-9, 10     | 4.7e-5, 7      |
| const − 2 tr(Rᵀ B)     | 6.2e-8, 17     | 8.8e-4, 10     |
| three points (here)    | 1.6e-9, 9      | 6.1e-5, 7      |
"""

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import ArrayLike, Float, Scalar

from ._so3 import SO3


class WahbaData(eqx.Module):
    """A Wahba problem reduced to three point pairs, from `wahba_data`.

    - `u`, `v`: the three equivalent pairs, as rows: shape (*batch, 3, 3).
    - `offset`: the part of the cost no rotation can remove, shape (*batch,).
    """

    u: Float[ArrayLike, "*batch 3 3"]
    v: Float[ArrayLike, "*batch 3 3"]
    offset: Float[ArrayLike, "*batch"]


def wahba_data(
    u: Float[ArrayLike, "*batch n 3"],
    v: Float[ArrayLike, "*batch n 3"],
    weights: Float[ArrayLike, "*batch n"] | None = None,
) -> WahbaData:
    """The three-point form of the objective Σₖ wₖ |uₖ − R vₖ|² (see the module).

    NumPy inputs are reduced with NumPy, in their own precision (float64 on the host
    before a float32 solve, say) and give NumPy outputs; anything else with JAX. The
    weights must be non-negative. Under JAX the result is differentiable with respect
    to u, v and the weights where the v's span R³ (the derivative of the QR
    factorisation is undefined for rank-deficient A).

    ```python
    >>> data = wahba_data(u, v)              # u, v of shape (n, 3)
    >>> sol = mj.minimise(wahba_cost, mj.SO3.identity(), data)
    ```
    """
    xp = np if all(isinstance(x, np.ndarray) for x in (u, v, weights) if x is not None) else jnp
    u, v = xp.asarray(u), xp.asarray(v)
    if weights is not None:
        root = xp.sqrt(xp.asarray(weights))[..., None]
        u, v = root * u, root * v
    q, t = xp.linalg.qr(v, mode="reduced")
    u_reduced = q.swapaxes(-1, -2) @ u
    # The residual itself, not |C|² − |QᵀC|²: the same number without the cancellation.
    offset = ((u - q @ u_reduced) ** 2).sum((-1, -2))
    # Fewer than three points: QR gives fewer rows; zero rows add nothing to the cost.
    missing = 3 - t.shape[-2]
    if missing > 0:
        pad = [(0, 0)] * (t.ndim - 2) + [(0, missing), (0, 0)]
        u_reduced, t = xp.pad(u_reduced, pad), xp.pad(t, pad)
    return WahbaData(u=u_reduced, v=t, offset=offset)


def wahba_cost(rotation: SO3, data: WahbaData) -> Float[Scalar, "*batch"]:
    """Σ w|u − R v|² from `wahba_data`: the offset plus three squared residuals,
    O(1) in the number of points. Batched rotations and data broadcast to a batch of
    costs."""
    residual = data.u - jnp.swapaxes(rotation.as_matrix() @ jnp.swapaxes(data.v, -1, -2), -1, -2)
    return data.offset + jnp.sum(residual**2, axis=(-1, -2))
