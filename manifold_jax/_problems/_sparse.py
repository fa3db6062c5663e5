"""Objectives that are sums over edges, and their exact sparse Newton step.

A pose graph's or a rotation graph's cost is Σₑ fₑ(y_iₑ, y_jₑ): each term couples two
vertices. Its chart Hessian is then block-sparse: vertex a's block row has nonzero
blocks only at a itself and at the vertices it shares an edge with. `EdgeSum` declares
such an objective; `edge_model` gets every term's value, chart gradient and chart
Hessian by `jax.vmap` over the edges of the dense derivatives of one term in the chart
of its two vertices (2d × 2d for vertices of tangent dimension d: exact second
derivatives, as the paper's method asks), and assembles the gradient and the sparse H
by scatter-adds, so that memory stays linear in the edges: no n × n matrix and no
per-vertex-pair tensor is formed anywhere on this path.
"""

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.core import Tracer
from jaxtyping import Array, Bool, Float, Int, PyTree, Scalar

from .._manifolds import _quaternion as quaternion
from .._manifolds._manifold import is_point, point_leaves, retract, step_limit, tangent_dim
from .._manifolds._se3 import SE3
from .._manifolds._so3 import SO3
from .._numerics import safe_divide, safe_norm, scaled_norm, tree_where, usable_scale
from .._solver._chart import value_grad_hessian
from .._solver._eigh import symmetric_eigh
from .._solver._evidence import NOT_A_MINIMUM, default_tolerance, working_dtype
from ._coupled import PoseGraph, RotationGraph

# The damping λ of `sparse_minimise`: the first nonzero value, the factor by which a
# failed factorisation raises it, the value below which an accepted step sets it to 0
# (the Newton step), and the value beyond which the solve gives up. λ is relative to
# diag(H), whose entries are floored at `_SCALING_FLOOR` times the largest.
_DAMPING_START = 1e-4
_DAMPING_FACTOR = 10.0
_DAMPING_ZERO = 1e-7
_GOOD_RATIO = 0.75
_DAMPING_MAX = 1e16
_SCALING_FLOOR = 1e-8
# As in the chart solvers (`_chart_solver.py`): the least ratio of actual to predicted
# decrease at which a step is taken, the ratio credited to a Newton step that worked,
# and the shrink below which a Newton step at the rounding floor still converges.
_ACCEPT = 1e-4
_NEWTON_WORKED_RATIO = 0.5
_FLOOR_SHRINK = 0.5
# Multiples of d·eps of the terms that the Schur complement S (and the reduced
# gradient) are differences of, below which an eigenvalue of S is zero (a gauge
# freedom) and a slope along it is rounding.
_SCHUR_NOISE = 100.0
# A predicted decrease below this many eps times |f| is not registered by the
# difference of f (as `_chart_solver._RESOLVABLE`).
_RESOLVABLE = 100

# -- the objective ------------------------------------------------------------------------


def _gather(y: PyTree, index: Array) -> PyTree:
    """The vertices `index` of a batched point: every array leaf indexed on its first axis."""
    return jax.tree.map(lambda x: x[index], y)


class EdgeSum(eqx.Module):
    """An objective that is a sum over the edges of a graph, Σₑ edge_fn(y[iₑ], y[jₑ], dataₑ).

    `y` is a batched point of V vertices: every leaf has leading axis V (an `SE3` or
    `SO3` of batch shape (V,), or a pytree of such points and arrays of shape (V, ...)),
    and `y[k]` is vertex k, the same pytree with that axis indexed away. An `EdgeSum`
    is an ordinary objective `fn(y, args)` (`args` unused, and must be None: the data
    live in the module), so every solver takes it; `edge_model` and
    `sparse_minimise` use its structure: each term depends on two vertices only, so the
    chart Hessian is block-sparse and is assembled from one dense 2d × 2d block per edge.

    **Arguments:**

    - `edge_fn`: `edge_fn(y_i, y_j, data_e) -> scalar`, one edge's term, for single
        (unbatched) vertices and that edge's slice of `data`.
    - `i`, `j`: integer arrays of shape (m,), the edges' vertices, i ≠ j.
    - `data`: a pytree of arrays with leading axis m (the measurements, their
        weights), or None.
    - `num_nodes`: V (a static int); default max(i, j) + 1 (it must be given when
        `i`, `j` are traced).

    A rotation graph's geodesic cost written by hand (the library's own is
    `mj.rotation_averaging_edges`), minimised by exact sparse Newton steps:

    ```python
    import jax
    import jax.numpy as jnp
    import manifold_jax as mj

    # Five rotations, and relative measurements R_ij = R_i⁻¹ R_j on a cycle and a chord.
    i, j = jnp.array([0, 1, 2, 3, 4, 0]), jnp.array([1, 2, 3, 4, 0, 2])
    truth = mj.SO3.random(jax.random.PRNGKey(0), (5,))
    measured = truth[i].inverse() @ truth[j]


    def edge(r_i, r_j, r_ij):  # one edge's term: ½ |Log(R_ij⁻¹ R_i⁻¹ R_j)|²
        return 0.5 * jnp.sum((r_ij.inverse() @ r_i.inverse() @ r_j).log() ** 2)


    cost = mj.EdgeSum(edge, i, j, measured)
    start = truth.retract(0.2 * jax.random.normal(jax.random.PRNGKey(1), (5, 3)))
    sol = mj.sparse_minimise(cost, start)  # mj.minimise(cost, start) takes it too
    print(cost(sol.value))  # 0 up to rounding: the measurements are exact
    ```
    """

    edge_fn: Callable = eqx.field(static=True)
    i: Int[Array, " m"]
    j: Int[Array, " m"]
    data: PyTree
    num_nodes: int = eqx.field(static=True)

    def __init__(self, edge_fn: Callable, i, j, data: PyTree = None, num_nodes: int | None = None):
        if not callable(edge_fn):
            raise TypeError(f"EdgeSum: `edge_fn` must be callable; got {type(edge_fn).__name__}.")
        i, j = jnp.asarray(i), jnp.asarray(j)
        for label, x in (("i", i), ("j", j)):
            if x.ndim != 1 or not jnp.issubdtype(x.dtype, jnp.integer):
                raise ValueError(f"EdgeSum: `{label}` must be a 1-D integer array; got {x.dtype}{x.shape}.")
        if i.shape != j.shape:
            raise ValueError(f"EdgeSum: `i` and `j` must have equal shapes; got {i.shape} and {j.shape}.")
        m = i.shape[0]
        for leaf in jax.tree.leaves(data):
            if jnp.ndim(leaf) < 1 or jnp.shape(leaf)[0] != m:
                raise ValueError(
                    f"EdgeSum: every leaf of `data` must have leading axis m = {m}; got {jnp.shape(leaf)}."
                )
        concrete = not isinstance(i, Tracer) and not isinstance(j, Tracer)
        if num_nodes is None:
            if not concrete:
                raise ValueError("EdgeSum: under a trace `num_nodes` must be given (it is a static size).")
            num_nodes = int(max(np.max(i, initial=-1), np.max(j, initial=-1))) + 1
        if concrete and m:
            ni, nj = np.asarray(i), np.asarray(j)
            if min(ni.min(), nj.min()) < 0 or max(ni.max(), nj.max()) >= num_nodes:
                raise ValueError(f"EdgeSum: vertex indices must lie in 0..{num_nodes - 1} (num_nodes = {num_nodes}).")
            loops = np.flatnonzero(ni == nj)
            if loops.size:
                raise ValueError(f"EdgeSum: edge {int(loops[0])} joins vertex {int(ni[loops[0]])} to itself.")
        self.edge_fn, self.i, self.j, self.data, self.num_nodes = edge_fn, i, j, data, int(num_nodes)

    def edge_values(self, y: PyTree) -> Float[Array, " m"]:
        """Every edge's term, shape (m,)."""
        vertex_layout(y, self.num_nodes)  # refuses a point of the wrong size
        return jax.vmap(self.edge_fn)(_gather(y, self.i), _gather(y, self.j), self.data)

    def __call__(self, y: PyTree, args: Any = None) -> Float[Scalar, ""]:
        if args is not None:
            raise ValueError("EdgeSum: `args` must be None (the edges' data live in the EdgeSum).")
        return jnp.sum(self.edge_values(y))


# -- the tangent layout -------------------------------------------------------------------


def vertex_layout(y: PyTree, num_nodes: int) -> np.ndarray:
    """Where each vertex's coordinates sit in the flat tangent vector of `y`:
    an integer array of shape (V, d), d the tangent dimension of one vertex, with
    entry [k, c] the index in `mj.retract`'s flat tangent (concatenated over
    `jax.tree.leaves`, each leaf vertex-major) of coordinate c of vertex k, that
    coordinate counted in the order of the single vertex's own tangent.
    """
    columns, offset = [], 0
    for leaf in point_leaves(y):
        shape = tuple(leaf.batch_shape) if is_point(leaf) else tuple(jnp.shape(leaf))
        if not shape or shape[0] != num_nodes or (is_point(leaf) and len(shape) != 1):
            raise ValueError(
                f"EdgeSum: every leaf of the point must have leading (batch) axis V = {num_nodes}; got {shape}."
            )
        size = leaf.tangent_dim if is_point(leaf) else int(np.prod(shape[1:], dtype=int))
        columns.append(offset + np.arange(num_nodes)[:, None] * size + np.arange(size)[None, :])
        offset += num_nodes * size
    if not columns:
        raise ValueError("EdgeSum: the point has no leaves.")
    return np.concatenate(columns, axis=1)


def _concrete_edges(edges: EdgeSum) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(edges.i, Tracer) or isinstance(edges.j, Tracer):
        raise ValueError(
            "the sparse Newton step needs concrete edge indices (its sparsity pattern is built once, "
            "with NumPy): build the EdgeSum outside jax.jit."
        )
    return np.asarray(edges.i), np.asarray(edges.j)


def edge_indices(edges: EdgeSum, y: PyTree) -> np.ndarray:
    """Each edge's 2d tangent indices in the flat tangent of `y`, shape (m, 2d): vertex
    i's d coordinates, then vertex j's (the order of `edge_model`'s blocks)."""
    layout = vertex_layout(y, edges.num_nodes)
    i, j = _concrete_edges(edges)
    return np.concatenate([layout[i], layout[j]], axis=1)


# -- per-edge derivatives, and their assembly ---------------------------------------------


def _edge_chart_model(edge_fn: Callable, y_i, y_j, data) -> tuple[Scalar, Array, Array]:
    """One edge's value, gradient (2d,) and Hessian (2d, 2d) in the chart of its two
    vertices (the library's chart: `value_grad_hessian` of the pair (y_i, y_j))."""
    return value_grad_hessian(lambda pair, d: edge_fn(pair[0], pair[1], d), (y_i, y_j), data)


def edge_model(edges: EdgeSum, y: PyTree) -> tuple[Float[Array, " m"], Float[Array, "m k"], Float[Array, "m k k"]]:
    """Every edge's value, chart gradient and chart Hessian, k = 2d: by `jax.vmap` over
    the edges of the dense derivatives of one term in the chart of its two vertices
    (forward-over-reverse, as `value_grad_hessian`). Exact second derivatives; memory
    O(m d²)."""
    vertex_layout(y, edges.num_nodes)
    return jax.vmap(lambda a, b, d: _edge_chart_model(edges.edge_fn, a, b, d))(
        _gather(y, edges.i), _gather(y, edges.j), edges.data
    )


def assemble_gradient(index: Int[Array, "m k"], grads: Float[Array, "m k"], n: int) -> Float[Array, " n"]:
    """g = Σₑ Pₑᵀ gₑ, the chart gradient of the sum (a scatter-add over the edges)."""
    return jnp.zeros((n,), grads.dtype).at[index.reshape(-1)].add(grads.reshape(-1))


def hessian_coo(index: np.ndarray, hessians: Float[Array, "m k k"]) -> tuple[np.ndarray, np.ndarray, Array]:
    """The chart Hessian of the sum as COO triplets (rows, columns, values), duplicates
    to be summed: each edge's 2d × 2d block at its vertices' indices. No n × n matrix."""
    m, k = index.shape
    rows = np.broadcast_to(index[:, :, None], (m, k, k)).reshape(-1)
    columns = np.broadcast_to(index[:, None, :], (m, k, k)).reshape(-1)
    return rows, columns, hessians.reshape(-1)


def chart_model(edges: EdgeSum, y: PyTree) -> tuple[Scalar, Float[Array, " n"], tuple]:
    """(f, g, (rows, columns, values)): the value, the chart gradient and the COO chart
    Hessian of an `EdgeSum` at `y`, each in the flat tangent order of `mj.retract`."""
    index = edge_indices(edges, y)
    values, grads, hessians = edge_model(edges, y)
    n = tangent_dim(y)
    return jnp.sum(values), assemble_gradient(jnp.asarray(index), grads, n), hessian_coo(index, hessians)


# -- the library's graph costs as edge sums -----------------------------------------------


def _pose_edge(pose_i: SE3, pose_j: SE3, data) -> Scalar:
    """½ eᵀΩe, e = Log(T_ij⁻¹ T_i⁻¹ T_j): one edge of `pose_graph_cost`."""
    measured, information = data
    inverse_i, inverse_m = quaternion.conjugate(pose_i.rotation.wxyz), quaternion.conjugate(measured.rotation.wxyz)
    between = quaternion.rotate(inverse_i, pose_j.translation - pose_i.translation)
    error_t = quaternion.rotate(inverse_m, between - measured.translation)
    error_q = quaternion.multiply(inverse_m, quaternion.multiply(inverse_i, pose_j.rotation.wxyz))
    error = SE3(SO3(error_q), error_t).log()
    return 0.5 * error @ (information @ error)


def pose_graph_edges(graph: PoseGraph) -> EdgeSum:
    """`pose_graph_cost(·, graph)` as an `EdgeSum` (the same value at every point)."""
    if not isinstance(graph, PoseGraph):
        raise TypeError(f"pose_graph_edges needs a PoseGraph; got {type(graph).__name__}.")
    return EdgeSum(_pose_edge, graph.i, graph.j, (graph.measurements, graph.information), graph.num_nodes)


def _geodesic_edge(rotation_i: SO3, rotation_j: SO3, data) -> Scalar:
    """½ w |Log(R_ij⁻¹ R_i⁻¹ R_j)|²: one edge of the geodesic `rotation_averaging_cost`."""
    measured, weight = data
    between = quaternion.multiply(quaternion.conjugate(rotation_i.wxyz), rotation_j.wxyz)
    residual = quaternion.log(quaternion.multiply(quaternion.conjugate(measured.wxyz), between))
    return 0.5 * weight * jnp.sum(residual**2)


def _chordal_edge(rotation_i: SO3, rotation_j: SO3, data) -> Scalar:
    """½ w |R_j − R_i R_ij|²_F: one edge of the chordal `rotation_averaging_cost`."""
    measured, weight = data
    residual = rotation_j.as_matrix() - rotation_i.as_matrix() @ measured.as_matrix()
    return 0.5 * weight * jnp.sum(residual**2)


def rotation_averaging_edges(graph: RotationGraph, *, kind: str = "geodesic") -> EdgeSum:
    """`rotation_averaging_cost(·, graph, kind=kind)` (no loss) as an `EdgeSum`."""
    if not isinstance(graph, RotationGraph):
        raise TypeError(f"rotation_averaging_edges needs a RotationGraph; got {type(graph).__name__}.")
    if kind not in ("geodesic", "chordal"):
        raise ValueError(f"rotation_averaging_edges: kind must be 'geodesic' or 'chordal'; got {kind!r}.")
    edge = _geodesic_edge if kind == "geodesic" else _chordal_edge
    return EdgeSum(edge, graph.i, graph.j, (graph.rotations, graph.weights), graph.num_nodes)


# -- the sparsity pattern -----------------------------------------------------------------


class SparsePattern(eqx.Module):
    """The chart Hessian's sparsity pattern for one graph and one tangent layout, built
    once with NumPy (`SparsePattern.build`): the compressed-column (CSC) structure of
    the union of the edges' blocks and the diagonal, where each COO entry of
    `hessian_coo` (then each diagonal entry) lands (`scatter`), and the split of the
    indices into one anchor vertex's d coordinates and the n − d free ones (the Schur
    complement of `sparse_minimise`): C the free block (CSC), B the anchor's rows beside
    it, A the anchor's own block.

    Only index arrays, O(m d²) integers; they are arguments of the compiled solve, not
    constants in it (XLA compiles large constants slowly), so one compilation serves
    every graph of the same sizes.
    """

    scatter: Int[Array, " entries"]
    rows: Int[Array, " nnz"]
    columns: Int[Array, " nnz"]
    diagonal: Int[Array, " n"]
    anchor: Int[Array, " d"]
    free: Int[Array, " free"]
    c_positions: Int[Array, " c"]
    c_rows: Int[Array, " c"]
    c_indptr: Int[Array, " free1"]
    b_positions: Int[Array, " b"]
    b_rows: Int[Array, " b"]
    b_columns: Int[Array, " b"]
    a_positions: Int[Array, " a"]
    a_rows: Int[Array, " a"]
    a_columns: Int[Array, " a"]
    n: int = eqx.field(static=True)
    nnz: int = eqx.field(static=True)

    @classmethod
    def build(cls, index: np.ndarray, n: int, anchor: np.ndarray) -> "SparsePattern":
        """From the edges' tangent indices (m, 2d) (`edge_indices`), the tangent
        dimension n and the anchor vertex's d indices."""
        m, k = index.shape
        rows = np.concatenate([np.broadcast_to(index[:, :, None], (m, k, k)).reshape(-1), np.arange(n)])
        columns = np.concatenate([np.broadcast_to(index[:, None, :], (m, k, k)).reshape(-1), np.arange(n)])
        keys, scatter = np.unique(columns.astype(np.int64) * n + rows, return_inverse=True)
        rows, columns = keys % n, keys // n
        anchor = np.asarray(anchor)
        is_anchor = np.zeros(n, bool)
        is_anchor[anchor] = True
        free = np.flatnonzero(~is_anchor)
        local = np.full(n, -1, np.int64)
        local[free] = np.arange(free.size)
        local[anchor] = np.arange(anchor.size)
        row_anchor, column_anchor = is_anchor[rows], is_anchor[columns]
        c, b, a = ~row_anchor & ~column_anchor, row_anchor & ~column_anchor, row_anchor & column_anchor
        arrays = dict(
            scatter=scatter,
            rows=rows,
            columns=columns,
            diagonal=np.flatnonzero(rows == columns),
            anchor=anchor,
            free=free,
            c_positions=np.flatnonzero(c),
            c_rows=local[rows[c]],
            c_indptr=np.searchsorted(local[columns[c]], np.arange(free.size + 1)),
            b_positions=np.flatnonzero(b),
            b_rows=local[rows[b]],
            b_columns=local[columns[b]],
            a_positions=np.flatnonzero(a),
            a_rows=local[rows[a]],
            a_columns=local[columns[a]],
        )
        pattern = cls.__new__(cls)
        for name, value in arrays.items():
            object.__setattr__(pattern, name, jnp.asarray(np.asarray(value).reshape(-1), jnp.int32))
        object.__setattr__(pattern, "n", int(n))
        object.__setattr__(pattern, "nnz", int(keys.size))
        return pattern

    def values(self, hessians: Float[Array, "m k k"]) -> Float[Array, " nnz"]:
        """The CSC values of the summed H from the edges' blocks (a segment sum)."""
        flat = jnp.concatenate([hessians.reshape(-1), jnp.zeros((self.n,), hessians.dtype)])
        return jax.ops.segment_sum(flat, self.scatter, self.nnz)


# -- the sparse direct solve --------------------------------------------------------------


def factor_positive_definite(matrix):
    """SuperLU's factorisation of a symmetric sparse matrix (scipy CSC, float64), or
    None unless it is positive definite. No pivoting off the diagonal (a threshold of
    0) and a symmetric ordering: the diagonal of U is then the pivots of its LDLᵀ, all
    positive iff the matrix is positive definite."""
    import scipy.sparse.linalg

    try:
        lu = scipy.sparse.linalg.splu(
            matrix, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        )
    except RuntimeError:  # exactly singular
        return None
    pivots = lu.U.diagonal()
    if not (np.array_equal(lu.perm_r, lu.perm_c) and np.all(pivots > 0)):
        return None
    return lu


def _factorise(data, grad, c_positions, c_rows, c_indptr, b_positions, b_rows, b_columns, free, anchor_size):
    """The host side of the step: factor the free block C of M (CSC values `data`) with
    scipy's SuperLU and solve C Y = [Bᵀ | g_c] for the d + 1 right-hand sides (B the
    anchor's rows of M beside C). Called through `jax.pure_callback`, in float64
    whatever the dtype of the model. Returns (ok, Y, the ratio of the largest to the
    smallest pivot)."""
    import scipy.sparse

    dtype = data.dtype
    data, grad = np.asarray(data, np.float64), np.asarray(grad, np.float64)
    d, n_free = int(anchor_size), free.shape[0]
    fail = (np.array(False), np.zeros((n_free, d + 1), dtype), np.ones((), dtype))
    if not np.all(np.isfinite(data)) or n_free == 0:
        return fail
    rhs = np.zeros((n_free, d + 1))
    rhs[b_columns, b_rows] = data[b_positions]
    rhs[:, d] = grad[free]
    lu = factor_positive_definite(
        scipy.sparse.csc_matrix((data[c_positions], c_rows, c_indptr), shape=(n_free, n_free))
    )
    if lu is None:
        return fail
    pivots = lu.U.diagonal()
    solution = lu.solve(rhs)
    if not np.all(np.isfinite(solution)):
        return fail
    return np.array(True), solution.astype(dtype), np.asarray(pivots.max() / pivots.min(), dtype)


class _Step(eqx.Module):
    """One damped Newton step from the factorisation of M = H + λD."""

    ok: Bool[Array, ""]  # C, the free block of M, factored with positive pivots
    step: Float[Array, " n"]
    minimum: Bool[Array, ""]  # the Schur complement is PSD and g has no slope along its null space
    condition: Scalar  # the ratio of C's largest to smallest pivot (a lower bound on cond C)


def _damped_step(pattern: SparsePattern, hessian, grad, damping, scaling, length) -> _Step:
    """p solving (H + λD) p = −g through the anchor's Schur complement.

    With M = [[A, B], [Bᵀ, C]] split into the anchor's d coordinates and the rest: C is
    factored (`_factorise`), S = A − B C⁻¹ Bᵀ (d × d) is diagonalised, and
    p_a = −S⁺ g̃, g̃ = g_a − B C⁻¹ g_c, p_c = −C⁻¹(g_c + Bᵀ p_a). M is PSD exactly when
    C is PD and S PSD, and M's null space is S's, lifted: a gauge freedom of the whole
    graph (a common motion of every pose) is S ≈ 0, which needs no anchor prior.
    Curvature in S counts as zero at the rounding level of the terms it is the
    difference of (|A| + |B||C⁻¹Bᵀ|), and so does a slope of g̃ along it.
    """
    d = pattern.anchor.size
    dtype = grad.dtype
    data = hessian.at[pattern.diagonal].add(damping * scaling)
    shapes = (
        jax.ShapeDtypeStruct((), jnp.bool_),
        jax.ShapeDtypeStruct((pattern.free.size, d + 1), dtype),
        jax.ShapeDtypeStruct((), dtype),
    )
    p = pattern
    host = (p.c_positions, p.c_rows, p.c_indptr, p.b_positions, p.b_rows, p.b_columns, p.free, d)
    ok, solution, condition = jax.pure_callback(_factorise, shapes, data, grad, *host, vmap_method="sequential")
    x, z = solution[:, :d], solution[:, d]
    a = jnp.zeros((d, d), dtype).at[pattern.a_rows, pattern.a_columns].set(data[pattern.a_positions])
    b = jnp.zeros((d, pattern.free.size), dtype).at[pattern.b_rows, pattern.b_columns].set(data[pattern.b_positions])
    g_a = grad[pattern.anchor]
    schur = a - b @ x
    schur = 0.5 * (schur + schur.T)
    reduced = g_a - b @ z
    eps = jnp.finfo(dtype).eps
    # Rounding, and the chart's own curvature along a symmetry of f: along a gauge
    # direction v (unit in the anchor's coordinates, −C⁻¹Bᵀ elsewhere) the chart's
    # straight line leaves the symmetry's orbit at second order (by w, at most
    # (1 + |C⁻¹Bᵀ|)² per coordinate), so vᵀHv = −2gᵀw: zero at the minimum, first order in g.
    lever = 1 + jnp.max(jnp.abs(x), initial=0.0)
    terms = jnp.max(jnp.abs(a) + jnp.abs(b) @ jnp.abs(x), initial=0.0)
    curvature_noise = _SCHUR_NOISE * d * eps * terms + 2 * jnp.sum(jnp.abs(grad)) * lever**2
    # g's own rounding is eps times its terms, about the curvature times the size of
    # the point (`length`), as in `_trust_region.model_spectrum`.
    slope_terms = jnp.max(jnp.abs(g_a) + jnp.abs(b) @ jnp.abs(z), initial=0.0) + length * terms
    slope_noise = _SCHUR_NOISE * d * eps * slope_terms
    eigenvalues, eigenvectors = symmetric_eigh(schur)
    flat = jnp.abs(eigenvalues) <= curvature_noise
    coefficients = eigenvectors.T @ reduced
    slope = flat & (jnp.abs(coefficients) > slope_noise)
    minimum = ok & ~jnp.any(slope) & jnp.all(flat | (eigenvalues > 0))
    inverse = safe_divide(coefficients, eigenvalues, where=~flat & (eigenvalues > 0))
    step_a = -eigenvectors @ inverse
    step_c = -z - x @ step_a
    step = jnp.zeros_like(grad).at[pattern.anchor].set(step_a).at[pattern.free].set(step_c)
    ok = ok & jnp.all(jnp.isfinite(step)) & jnp.all(eigenvalues > -curvature_noise)
    return _Step(ok, jnp.where(ok, step, 0), minimum, condition)


class _State(eqx.Module):
    y: PyTree
    f: Scalar
    grad: Float[Array, " n"]
    hessian: Float[Array, " nnz"]
    damping: Scalar
    growth: Scalar
    zero_below: Scalar  # an accepted step's shrunk λ below this becomes 0 (the Newton step)
    last_damping: Scalar  # the last nonzero λ
    newton_norm: Scalar
    newton_failed: Bool[Array, ""]  # the factorisation of H failed at y
    steps: Int[Array, ""]
    accepted: Int[Array, ""]
    factorisations: Int[Array, ""]
    done: Bool[Array, ""]
    result: optx.RESULTS


def _model(edges: EdgeSum, pattern: SparsePattern, index: Array, y: PyTree):
    values, grads, hessians = edge_model(edges, y)
    return jnp.sum(values), assemble_gradient(index, grads, pattern.n), pattern.values(hessians)


def _hessian_product(pattern: SparsePattern, hessian: Array, vector: Array) -> Array:
    """H v from H's CSC values: O(nnz)."""
    return jax.ops.segment_sum(hessian * vector[pattern.columns], pattern.rows, pattern.n)


def sparse_minimise(
    edges: EdgeSum,
    y0: PyTree,
    *,
    max_steps: int = 256,
    rtol: float | None = None,
    atol: float | None = None,
    anchor: int = 0,
    throw: bool = True,
) -> optx.Solution:
    """Minimise an `EdgeSum` by exact Newton steps solved with a sparse factorisation.

    A Levenberg–Marquardt loop on the exact chart model: at each point the edges'
    2d × 2d chart Hessian blocks (`edge_model`) are summed into the sparse H (no dense
    n × n anywhere), and the step solves (H + λD) p = −g, D = diag(H) (floored at a
    small multiple of its largest entry, so that H + λD is positive definite for a
    large enough λ even where H is indefinite), with the factorisation of the free
    block of H + λD (`_damped_step`, SuperLU with a symmetric minimum-degree ordering
    through `jax.pure_callback`). Each vertex is moved by the manifold's retraction.
    λ starts at 0 (the paper's Newton step); a factorisation that fails (C not
    positive definite: negative curvature, or a singular block) raises λ tenfold, from
    `_DAMPING_START`, and factors again at the same point. A step is taken when the
    actual decrease of f is at least 1e-4 of the model's; λ then falls tenfold where
    the model predicted the decrease well (GTSAM's rule) and by Nielsen's rule
    otherwise, to 0 once negligible. A rejected step raises λ from where it was (×10,
    then faster); a rejected Newton step resumes from the last nonzero λ and makes λ's
    return to 0 wait for a hundredfold smaller λ.

    **Evidence of a minimum** is the factorisation of H itself (λ = 0): its free block
    factors with positive pivots, the anchor's Schur complement is PSD with g having
    no slope along its null space (the gauge of a pose graph, 6 directions, or of a
    rotation graph, 3), and the Newton step is within `atol + rtol·max|y|` (1e-10 in
    float64, 1e-5 in float32), or at its rounding floor eps·cond and no longer
    shrinking. Only then is the result `optimistix.RESULTS.successful`; a solve whose
    λ grows without bound ends `nonlinear_divergence`, running out of steps
    `nonlinear_max_steps_reached`, NaN or inf in the model `nonfinite`.

    **Why a `lax.while_loop` with the factorisation in a `pure_callback`** (rather than
    a Python loop of jitted steps): the whole solve is one compiled program, so it
    runs under the caller's `jax.jit` like `mj.minimise`, with one host round trip per
    factorisation and none for the rest of the step.

    **Why scipy's SuperLU**: it installs with scipy, which JAX already depends on,
    while CHOLMOD (`scikit-sparse`, `cholespy`) and `qdldl` would be new dependencies.
    Factoring with no off-diagonal pivoting (a threshold of 0) and a symmetric ordering
    makes its pivots those of LDLᵀ, which is what the evidence of a minimum needs; of
    its orderings, the minimum degree of Aᵀ + A gave pose graphs' chart Hessians the
    least fill (a third of COLAMD's on a sphere graph of 2500 poses) and the fastest
    factorisation.

    **Arguments:**

    - `edges`: an `EdgeSum` with concrete `i`, `j`.
    - `y0`: the start, a batched point of `edges.num_nodes` vertices.
    - `max_steps`: the most model evaluations (each one or more factorisations).
    - `rtol`, `atol`: the tolerance on the Newton step, as for `mj.Newton`.
    - `anchor`: the vertex whose coordinates are eliminated last (any vertex of a
        connected graph; the answer does not depend on it).
    - `throw`: raise when the result is not `successful`.

    **Returns:** an `optimistix.Solution` with `value` of `y0`'s type and `stats`
    `num_steps`, `num_accepted_steps`, `num_factorisations`, `value`, `grad_norm` and
    `damping` (the final λ: 0 at a proven minimum).

    A pose graph (`mj.pose_graph_edges` turns the library's `PoseGraph` into its
    `EdgeSum`), from the chordal initialisation:

    ```python
    import jax
    import jax.numpy as jnp
    import manifold_jax as mj

    # Six poses on a loop with one chord; noisy relative poses T_ij ≈ T_i⁻¹ T_j.
    i, j = jnp.array([0, 1, 2, 3, 4, 5, 0]), jnp.array([1, 2, 3, 4, 5, 0, 3])
    truth = mj.SE3.random(jax.random.PRNGKey(0), (6,))
    noise = 0.05 * jax.random.normal(jax.random.PRNGKey(1), (7, 6))
    graph = mj.objectives.PoseGraph(i, j, (truth[i].inverse() @ truth[j]).retract(noise))

    start = mj.objectives.pose_graph_initialisation(graph)
    sol = mj.sparse_minimise(mj.pose_graph_edges(graph), start)
    print(sol.stats["num_steps"], mj.objectives.pose_graph_cost(sol.value, graph))
    ```
    """
    if not isinstance(edges, EdgeSum):
        raise TypeError(f"sparse_minimise needs an mj.EdgeSum; got {type(edges).__name__}.")
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive integer; got {max_steps!r}.")
    if isinstance(anchor, bool) or not isinstance(anchor, (int, np.integer)) or not 0 <= anchor < edges.num_nodes:
        raise ValueError(f"anchor must be a vertex index in 0..{edges.num_nodes - 1}; got {anchor!r}.")
    layout = vertex_layout(y0, edges.num_nodes)
    index = edge_indices(edges, y0)
    pattern = SparsePattern.build(index, tangent_dim(y0), layout[anchor])
    sol = _solve(edges, y0, pattern, jnp.asarray(index), max_steps, rtol, atol)
    if throw:
        sol = sol.result.error_if(sol, sol.result != optx.RESULTS.successful)
    return sol


@eqx.filter_jit
def _solve(edges, y0, pattern, index, max_steps, rtol, atol) -> optx.Solution:
    f0, g0, h0 = _model(edges, pattern, index, y0)
    dtype = working_dtype(y0, f0.dtype)
    rtol = default_tolerance(dtype) if rtol is None else rtol
    atol = default_tolerance(dtype) if atol is None else atol
    eps = jnp.finfo(dtype).eps

    def scaling(hessian):
        diagonal = hessian[pattern.diagonal]
        return jnp.maximum(diagonal, _SCALING_FLOOR * jnp.max(jnp.abs(diagonal), initial=0.0)) + (
            jnp.max(jnp.abs(diagonal), initial=0.0) == 0
        )

    def factor(state: _State) -> tuple[_Step, Scalar, Int[Array, ""]]:
        """The step at state.y, λ raised until the factorisation succeeds."""
        scale = scaling(state.hessian)

        def attempt(damping):
            return _damped_step(pattern, state.hessian, state.grad, damping, scale, 1 + optx.max_norm(state.y))

        def unfinished(carry):
            step, damping, count = carry
            return ~step.ok & (damping <= _DAMPING_MAX)

        def raise_damping(carry):
            _, damping, count = carry
            damping = jnp.maximum(_DAMPING_FACTOR * damping, _DAMPING_START).astype(dtype)
            return attempt(damping), damping, count + 1

        return jax.lax.while_loop(unfinished, raise_damping, (attempt(state.damping), state.damping, jnp.array(1)))

    def body(state: _State) -> _State:
        step, damping, count = factor(state)
        tolerance = atol + rtol * optx.max_norm(state.y)
        newton = step.ok & (damping == 0)
        newton_norm = jnp.where(newton, optx.max_norm(step.step), jnp.inf)
        floor = jnp.minimum(eps * step.condition * (1 + optx.max_norm(state.y)), jnp.sqrt(tolerance))
        at_floor = (newton_norm <= floor) & (newton_norm >= _FLOOR_SHRINK * state.newton_norm)
        converged = newton & step.minimum & ((newton_norm <= tolerance) | at_floor)

        limit = step_limit(state.y, step.step)
        proposed = step.step * limit
        y_eval = retract(state.y, proposed)
        f_eval, g_eval, h_eval = _model(edges, pattern, index, y_eval)
        predicted = -(state.grad @ proposed + 0.5 * proposed @ _hessian_product(pattern, state.hessian, proposed))
        finite = jnp.isfinite(f_eval) & jnp.all(jnp.isfinite(g_eval)) & jnp.all(jnp.isfinite(h_eval))
        # Near the minimum both decreases are below f's rounding: an uncut Newton step
        # that shrank the gradient and lowered f by the trapezoid rule counts as good
        # (the chart solvers' rule, `AbstractChartSolver._decrease_ratio`), and a
        # predicted decrease that the difference of f cannot register (in float32 on
        # sphere2500, every step near the end: λ then grew without bound) is measured
        # by the trapezoid rule on the gradients, which carry it to full precision.
        shrank = safe_norm(g_eval / usable_scale(jnp.max(jnp.abs(state.grad)))) < safe_norm(
            state.grad / usable_scale(jnp.max(jnp.abs(state.grad)))
        )
        trapezoid = -0.5 * (state.grad + g_eval) @ proposed
        resolvable = predicted > _RESOLVABLE * eps * (jnp.abs(state.f) + jnp.abs(f_eval))
        actual = jnp.where(resolvable, state.f - f_eval, trapezoid)
        ratio = jnp.where(predicted > 0, safe_divide(actual, predicted), -jnp.inf)
        worked = newton & (limit >= 1) & shrank & (trapezoid >= 0)
        ratio = jnp.where(worked, jnp.maximum(ratio, _NEWTON_WORKED_RATIO), ratio)
        accept = step.ok & finite & (ratio > _ACCEPT) & ~converged

        # A model that predicted the decrease well (ratio > `_GOOD_RATIO`) lets λ fall
        # tenfold (GTSAM's rule), otherwise by Nielsen's; a rejection raises it from
        # where it was, tenfold and then faster (Nielsen's doubling growth): restarting
        # from `_DAMPING_START` would undo the steps that brought λ down.
        shrink = jnp.where(ratio > _GOOD_RATIO, 1 / _DAMPING_FACTOR, jnp.maximum(1 / 3, 1 - (2 * ratio - 1) ** 3))
        # A rejected Newton step (λ = 0) resumes from the last nonzero λ, raised, and
        # lowers the value below which λ snaps to 0 a hundredfold: a Newton step that
        # overshoots at this λ would overshoot again.
        smaller = jnp.where(damping * shrink < state.zero_below, 0, damping * shrink)
        resume = jnp.maximum(state.last_damping, _DAMPING_ZERO) * _DAMPING_FACTOR
        larger = jnp.where(damping > 0, damping * _DAMPING_FACTOR * state.growth / 2, resume)
        zero_below = jnp.where(~accept & (damping == 0), state.zero_below / 100, state.zero_below).astype(dtype)
        last_damping = jnp.where(damping > 0, damping, state.last_damping).astype(dtype)
        # A damped step within tolerance that was rejected (its decrease is rounding):
        # try the Newton step's evidence here, unless it has failed at this point.
        newton_failed = jnp.where(accept, False, state.newton_failed | ((state.damping == 0) & (damping > 0)))
        small = optx.max_norm(proposed) <= tolerance
        retry = ~accept & small & (damping > 0) & ~newton_failed
        new_damping = jnp.where(accept, smaller, jnp.where(retry, 0, larger))
        new_damping = jnp.where(converged, damping, new_damping).astype(dtype)
        growth = jnp.where(accept | retry, 2.0, 2 * state.growth).astype(dtype)
        stalled = ~step.ok | (~accept & (new_damping > _DAMPING_MAX)) | (~accept & small & newton_failed)
        result = optx.RESULTS.where(converged, optx.RESULTS.successful, NOT_A_MINIMUM)
        y, f, grad, hessian = tree_where(
            accept, (y_eval, f_eval, g_eval, h_eval), (state.y, state.f, state.grad, state.hessian)
        )
        return _State(
            y=y,
            f=f,
            grad=grad,
            hessian=hessian,
            damping=new_damping,
            growth=growth,
            zero_below=zero_below,
            last_damping=last_damping,
            newton_norm=jnp.where(newton, newton_norm, state.newton_norm),
            newton_failed=newton_failed,
            steps=state.steps + 1,
            accepted=state.accepted + accept,
            factorisations=state.factorisations + count,
            done=converged | stalled,
            result=result,
        )

    zero = jnp.zeros((), dtype)
    state = _State(
        y=y0,
        f=f0,
        grad=g0,
        hessian=h0,
        damping=zero,
        growth=jnp.asarray(2.0, dtype),
        zero_below=jnp.asarray(_DAMPING_ZERO, dtype),
        last_damping=zero,
        newton_norm=jnp.asarray(jnp.inf, dtype),
        newton_failed=jnp.array(False),
        steps=jnp.array(0),
        accepted=jnp.array(0),
        factorisations=jnp.array(0),
        done=jnp.array(False),
        result=optx.RESULTS.successful,
    )
    model_finite = jnp.isfinite(f0) & jnp.all(jnp.isfinite(g0)) & jnp.all(jnp.isfinite(h0))
    state = eqx.tree_at(lambda s: (s.done, s.result), state, (~model_finite, optx.RESULTS.nonfinite))
    state = jax.lax.while_loop(lambda s: ~s.done & (s.steps < max_steps), body, state)
    result = optx.RESULTS.where(state.done, state.result, optx.RESULTS.nonlinear_max_steps_reached)
    stats = {
        "num_steps": state.steps,
        "num_accepted_steps": state.accepted,
        "num_factorisations": state.factorisations,
        "value": state.f,
        "grad_norm": scaled_norm(state.grad),
        "damping": state.damping,
    }
    return optx.Solution(value=state.y, result=result, aux=None, stats=stats, state=None)
