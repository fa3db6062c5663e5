"""The uncertainty of a solution: the inverse chart Hessian at the optimum, scaled."""

from collections.abc import Callable
from typing import Any, Literal

import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float

from ._chart import value_grad_hessian


def covariance(
    sol: optx.Solution,
    *,
    scale: Literal["laplace", "residuals"] | ArrayLike = "laplace",
    num_residuals: int | None = None,
    maximised: bool = False,
    rtol: float | None = None,
    fn: Callable[[Any, Any], Any] | None = None,
    args: Any = None,
) -> Float[Array, "*batch n n"]:
    """The covariance of a solution in the chart at it: Σ such that the uncertain
    point is `mj.retract(sol.value, δ)` with δ ~ N(0, Σ), from the chart Hessian H
    at the solution (`sol.stats["hessian"]`, eq. 3).

    The tangent order is that of `sol.value` (the concatenation over
    `jax.tree.leaves`; for an `SO3` the body-frame ω of R·exp(J(ω)), for an `SE3`
    (ω, t) with t in the world frame). A solve started from jaxlie objects uses this
    library's chart, not jaxlie's (see `_interop.py`).

    **Arguments:**

    - `sol`: the solution of `mj.minimise`, `mj.maximise`, `mj.least_squares` or
        `mj.batch_minimise` (batched: the result has the batch axis in front).
    - `scale`: how H⁺ is scaled.
        - `"laplace"` (default): Σ = H⁺. The Laplace approximation when the objective
          is a negative log-density −log p(y | data) up to a constant; for
          `mj.least_squares` of whitened residuals rᵢ/σᵢ it is the Gauss–Newton
          covariance (JᵀJ)⁺ (there H is JᵀJ, the residuals' second derivatives
          dropped; `mj.minimise` uses the full Hessian).
        - `"residuals"`: Σ = σ̂² (JᵀJ)⁺ with the noise variance estimated from the
          residuals, σ̂² = Σ rᵢ² / (m − k), for an objective c·Σ rᵢ² of `m =
          num_residuals` residuals of one unknown variance (any c > 0: the
          least-squares ½, or none). Computed as 2f/(m − k)·H⁺, in which c cancels;
          k is the rank of H.
        - a number or array c: Σ = c·H⁺ (e.g. 2σ² for an objective Σ rᵢ² with known
          noise σ: f/σ² is then the negative log-likelihood times 2).
    - `num_residuals`: m, for `scale="residuals"`: the number of scalar residuals.
    - `maximised`: pass True for a solution of `mj.maximise` of a log-density; its
        `sol.stats["hessian"]` is that of the maximised function (negative definite),
        and the curvature is −H.
    - `rtol`: eigenvalues of H below `rtol` times the largest |eigenvalue| count as
        zero; default 10·n·eps of the dtype.
    - `fn`, `args`: the objective that was solved and its data. Needed only for a
        solution that keeps no dense Hessian: the operator path of `mj.Newton`
        (chosen by `hessian="auto"` for large tangents, e.g. a many-rotation average),
        which works with Hessian-vector products. H is then formed at `sol.value` by
        `mj.value_grad_hessian(fn, sol.value, args)`, one n × n matrix.

    **Returns:**

    Σ, of shape (..., n, n) with n = `mj.tangent_dim(sol.value)`.

    **Singular directions.** When the objective does not determine every direction
    (a rotation fitted to one vector pair, say), H is singular and Σ is its
    *pseudo-inverse*: the undetermined directions get **zero** variance. That zero
    means "not identified by the data", not "certain"; look at the eigenvalues of H
    (`sol.stats["min_eigenvalue"]`) before trusting Σ. Likewise, at a saddle (a
    negative eigenvalue) Σ has negative variances and is no covariance at all.
    """
    stats = sol.stats
    if "value" not in stats:
        raise ValueError(
            "covariance needs a solution of a manifold_jax solver (mj.minimise, mj.maximise, "
            "mj.least_squares, mj.batch_minimise); this one has no sol.stats['value']."
        )
    if "hessian" in stats:
        hessian = jnp.asarray(stats["hessian"])
    elif fn is not None:
        hessian = value_grad_hessian(fn, sol.value, args)[2]
    else:
        raise ValueError(
            "covariance: this solution keeps no dense Hessian (the operator path of mj.Newton, "
            "taken for large tangents, works with Hessian-vector products only): pass the "
            "objective and its data, mj.covariance(sol, fn=fn, args=args), to form H at sol.value."
        )
    value = jnp.asarray(stats["value"])
    if maximised:
        hessian, value = -hessian, -value
    n = hessian.shape[-1]
    eigenvalues, eigenvectors = jnp.linalg.eigh(hessian)
    if rtol is None:
        rtol = 10 * n * float(jnp.finfo(hessian.dtype).eps)
    cutoff = rtol * jnp.max(jnp.abs(eigenvalues), axis=-1, keepdims=True)
    keep = jnp.abs(eigenvalues) > cutoff
    inverse = jnp.where(keep, 1 / jnp.where(keep, eigenvalues, 1), 0)
    pinv = (eigenvectors * inverse[..., None, :]) @ jnp.swapaxes(eigenvectors, -1, -2)

    if isinstance(scale, str) and scale == "laplace":
        factor = jnp.ones_like(value)
    elif isinstance(scale, str) and scale == "residuals":
        if num_residuals is None:
            raise ValueError('covariance(scale="residuals") needs num_residuals, the number of residuals m.')
        if num_residuals <= n:
            raise ValueError(
                f"covariance(scale='residuals'): {num_residuals} residuals leave no degrees of "
                f"freedom for the noise variance of a problem with {n} unknowns."
            )
        rank = jnp.sum(keep, axis=-1)
        factor = 2 * value / (num_residuals - rank).astype(hessian.dtype)
    elif isinstance(scale, str):
        raise ValueError(f'covariance: scale must be "laplace", "residuals" or a number; got {scale!r}.')
    else:
        factor = jnp.broadcast_to(jnp.asarray(scale, hessian.dtype), value.shape)
    return factor[..., None, None] * pinv
