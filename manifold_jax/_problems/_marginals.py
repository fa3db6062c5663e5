"""The marginal covariances of a graph's vertices, from a sparse factor of its chart
Hessian: the per-vertex blocks of the inverse, without forming it."""

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np
from jax.core import Tracer
from jaxtyping import Array, ArrayLike, Float, PyTree

from .._manifolds._manifold import tangent_dim
from ._sparse import EdgeSum, chart_model, factor_positive_definite, vertex_layout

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
