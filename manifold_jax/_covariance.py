"""The uncertainty of a solution: the inverse chart Hessian at the optimum, scaled."""

from collections.abc import Callable, Sequence
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.core import Tracer
from jaxtyping import Array, ArrayLike, Float, PyTree

from ._chart import value_grad_hessian
from ._manifold import tangent_dim
from ._sparse import EdgeSum, chart_model, factor_positive_definite, vertex_layout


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


# The right-hand sides solved at once by `marginal_covariances`: blocks of unit columns
# whose dense solution holds at most this many entries (128 MB in float64).
_MARGINAL_ENTRIES = 2**24


def marginal_covariances(
    edges: EdgeSum,
    y: PyTree,
    *,
    vertices: ArrayLike | Sequence[int] | None = None,
    anchor: int | None = None,
    scale: ArrayLike = 1.0,
) -> Float[Array, "k d d"]:
    """The marginal covariance of each vertex of a graph objective: the d × d diagonal
    blocks of Σ = c·H⁻¹, H the chart Hessian of `edges` at `y`, without forming Σ or
    any n × n matrix (a graph of thousands of poses, where `mj.covariance` would need
    a dense H).

    H is assembled from the edges' Hessian blocks (`mj.EdgeSum`, as `mj.sparse_minimise`
    does) and factored once by SuperLU with a fill-reducing symmetric ordering; each
    block is then read off the solutions for the unit columns of its vertex, many
    vertices at a time (Σ's columns, never stored beyond one batch). Vertex k's block
    is the covariance of its own chart coordinates δₖ in `mj.retract(y, δ)` (for an
    `SE3`, (ω, t): body-frame rotation, world-frame translation; `SO3`: body-frame ω).

    **The gauge.** A pose graph's or rotation graph's cost does not change when every
    vertex moves together, so H is singular and the absolute covariance infinite; the
    meaningful one is relative to a vertex held fixed: `anchor=k` conditions on vertex
    k (its block is zero, the others are blocks of the free block's inverse; GTSAM
    gives the same with a tight prior on that vertex). With `anchor=None` (default) H
    itself must be positive definite; a singular or indefinite H (a gauge freedom, or a
    point that is not a strict minimum) is a `ValueError` that says so, never a
    variance.

    Runs on the host (NumPy and scipy, in float64), outside `jax.jit`.

    **Arguments:**

    - `edges`: the objective, an `mj.EdgeSum` (`mj.pose_graph_edges(graph)`,
        `mj.rotation_averaging_edges(graph)` or a user's own).
    - `y`: the point, usually `sol.value` of `mj.sparse_minimise` (a minimum: elsewhere
        H is no covariance).
    - `vertices`: the vertices whose blocks are wanted, in that order (default all).
    - `anchor`: the vertex held fixed, or None.
    - `scale`: c, as `mj.covariance`'s numeric `scale` (1: the Laplace approximation of
        an objective that is a negative log-density, such as a pose graph's ½ Σ eᵀΩe
        with Ω the inverse measurement covariance).

    **Returns:** an array (k, d, d) in the dtype of `y`, k the number of vertices asked
    for, d the tangent dimension of one vertex.

    ```python
    import jax
    import manifold_jax as mj

    i, j = jax.numpy.array([0, 1, 2, 3]), jax.numpy.array([1, 2, 3, 0])
    truth = mj.SE3.random(jax.random.PRNGKey(0), (4,))
    noise = 0.01 * jax.random.normal(jax.random.PRNGKey(1), (4, 6))
    graph = mj.objectives.PoseGraph(i, j, (truth[i].inverse() @ truth[j]).retract(noise))
    edges = mj.pose_graph_edges(graph)
    sol = mj.sparse_minimise(edges, mj.objectives.pose_graph_initialisation(graph))
    blocks = mj.marginal_covariances(edges, sol.value, anchor=0)  # (4, 6, 6); block 0 is 0
    ```
    """
    import scipy.sparse

    if not isinstance(edges, EdgeSum):
        raise TypeError(f"marginal_covariances needs an mj.EdgeSum; got {type(edges).__name__}.")
    if any(isinstance(leaf, Tracer) for leaf in jax.tree.leaves(y)):
        raise ValueError("marginal_covariances runs on the host (scipy's SuperLU): call it outside jax.jit.")
    num_nodes = edges.num_nodes
    if anchor is not None and (
        isinstance(anchor, bool) or not isinstance(anchor, (int, np.integer)) or not 0 <= anchor < num_nodes
    ):
        raise ValueError(f"anchor must be a vertex index in 0..{num_nodes - 1} or None; got {anchor!r}.")
    wanted = np.arange(num_nodes) if vertices is None else np.asarray(vertices)
    if wanted.ndim != 1 or not np.issubdtype(wanted.dtype, np.integer) or np.any((wanted < 0) | (wanted >= num_nodes)):
        raise ValueError(f"vertices must be a 1-D array of vertex indices in 0..{num_nodes - 1}; got {vertices!r}.")
    layout = vertex_layout(y, num_nodes)
    n, d = tangent_dim(y), layout.shape[1]
    _, _, (rows, columns, values) = chart_model(edges, y)
    dtype = np.asarray(values).dtype
    hessian = scipy.sparse.coo_matrix(
        (np.asarray(values, np.float64), (rows, columns)), shape=(n, n)
    ).tocsc()  # duplicates summed
    position = np.arange(n)
    if anchor is not None:
        kept = np.ones(n, bool)
        kept[layout[anchor]] = False
        hessian = hessian[kept][:, kept]
        position = np.cumsum(kept) - 1
    lu = factor_positive_definite(hessian.tocsc()) if np.all(np.isfinite(hessian.data)) else None
    if lu is None:
        if anchor is None:
            raise ValueError(
                "marginal_covariances: the chart Hessian at y is not positive definite. Either y is "
                "not a strict minimum, or the objective has a gauge freedom (a pose graph's or "
                "rotation graph's cost is unchanged when every vertex moves together): pass "
                "anchor=k for the covariance relative to vertex k held fixed."
            )
        raise ValueError(
            f"marginal_covariances: the chart Hessian at y with vertex {anchor} held fixed is not "
            "positive definite: y is not a strict minimum (solve first, e.g. mj.sparse_minimise), "
            "or some vertices are not determined by the edges (a disconnected graph)."
        )
    held = np.zeros(wanted.size, bool) if anchor is None else wanted == anchor  # their blocks stay 0
    rows_of = position[layout[wanted[~held]]]  # (k, d): each vertex's rows in the factored matrix
    size = n if anchor is None else n - d  # the factored matrix's
    per_batch = max(1, _MARGINAL_ENTRIES // (size * d))
    solved = np.zeros((rows_of.shape[0], d, d))
    for start in range(0, rows_of.shape[0], per_batch):
        batch = rows_of[start : start + per_batch]
        k = batch.shape[0]
        unit = np.zeros((size, k * d))
        unit[batch.reshape(-1), np.arange(k * d)] = 1
        columns_of_sigma = lu.solve(unit)  # (n, k d): Σ's columns for these vertices
        block = columns_of_sigma[batch.reshape(-1)].reshape(k, d, k, d)[np.arange(k), :, np.arange(k), :]
        solved[start : start + k] = 0.5 * (block + np.swapaxes(block, 1, 2))
    blocks = np.zeros((wanted.size, d, d))
    blocks[~held] = solved
    return jnp.asarray(np.asarray(scale, np.float64) * blocks, dtype)
