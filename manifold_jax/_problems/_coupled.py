"""Coupled problems: rotation averaging and pose-graph optimisation, one objective over
many rotations or poses joined by relative measurements (the edges of a graph).

The unknowns are one batched point: an `SO3` of batch shape (K,) (rotation averaging)
or an `SE3` of batch shape (K,) (a pose graph), which the solvers treat as a product
manifold of K factors. Every cost here gathers its edges' endpoints (`wxyz[i]`,
`wxyz[j]`) and sums over the edges, so an evaluation costs O(m) for m edges and its
JAX derivatives touch only the endpoints of each edge (scatter-adds).

**Measurement convention** (GTSAM's `BetweenFactor`): an edge (i, j) measures the
motion of vertex j in the frame of vertex i, R_ij ≈ R_i⁻¹ R_j and T_ij ≈ T_i⁻¹ T_j,
so that x_j = T_i T_ij x_i in world coordinates. The gauge is free: left-multiplying
every R_k (or T_k) by one rotation (motion) leaves every cost unchanged.

**Cost convention** (GTSAM's `graph.error(values)` and Ceres'): ½ Σ_e ρ(|r_e|²) over
whitened residual blocks r_e, ρ the identity unless a loss from `mj.losses` is given.

The initialisations solve their linear least-squares problems matrix-free: the
normal equations are applied edge by edge with `jax.ops.segment_sum` and solved by
preconditioned conjugate gradients (`_solve_spd`), so they need O(m) memory and run at
K = 10⁴, m = 10⁵ on a CPU.
"""

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.core import Tracer
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Scalar

from .._manifolds import _quaternion as quaternion
from .._manifolds._se3 import SE3
from .._manifolds._so3 import SO3, nearest_rotation
from .._solver._losses import AbstractLoss, robust_cost
from .._solver._steihaug import steihaug

# -- the graphs ---------------------------------------------------------------------------


def _concrete(x) -> bool:
    """Whether the values of `x` can be read here to be checked: not under a trace, and
    not a global array that spans several processes (`jax.distributed`: each process
    holds only its own edges; as under a trace, `num_nodes` must then be given)."""
    if isinstance(x, Tracer):
        return False
    return not (isinstance(x, jax.Array) and not x.is_fully_addressable)


def _edge_indices(name: str, i, j, m_expected: int | None, num_nodes: int | None) -> tuple:
    i, j = jnp.asarray(i), jnp.asarray(j)
    for label, x in (("i", i), ("j", j)):
        if x.ndim != 1 or not jnp.issubdtype(x.dtype, jnp.integer):
            raise ValueError(
                f"{name}: `{label}` must be a 1-D integer array of vertex indices; got {x.dtype}{x.shape}."
            )
    if i.shape != j.shape:
        raise ValueError(f"{name}: `i` and `j` must have equal shapes; got {i.shape} and {j.shape}.")
    if m_expected is not None and i.shape[0] != m_expected:
        raise ValueError(f"{name}: {i.shape[0]} edges in `i`, `j` but {m_expected} measurements.")
    if _concrete(i) and _concrete(j):
        ni, nj = np.asarray(i), np.asarray(j)
        if num_nodes is None:
            num_nodes = int(max(ni.max(initial=-1), nj.max(initial=-1))) + 1
        if ni.size and (min(ni.min(), nj.min()) < 0 or max(ni.max(), nj.max()) >= num_nodes):
            raise ValueError(f"{name}: vertex indices must lie in 0..{num_nodes - 1} (num_nodes = {num_nodes}).")
        loops = np.flatnonzero(ni == nj)
        if loops.size:
            raise ValueError(f"{name}: edge {int(loops[0])} joins vertex {int(ni[loops[0]])} to itself.")
    elif num_nodes is None:
        raise ValueError(f"{name}: under a trace `num_nodes` must be given (it is a static size).")
    return i, j, int(num_nodes)


def _edges(name: str, label: str, measured, kind: type, i, j, num_nodes: int | None) -> tuple:
    """(m, i, j, num_nodes) of a graph whose edges measure `measured`, a `kind` (SO3 or
    SE3) of batch shape (m,): its type and batch shape checked, then the indices."""
    if not isinstance(measured, kind):
        raise TypeError(f"{name}: `{label}` must be an mj.{kind.__name__}; got {type(measured).__name__}.")
    if len(measured.batch_shape) != 1:
        raise ValueError(f"{name}: `{label}` must have batch shape (m,); got {measured.batch_shape}.")
    m = measured.batch_shape[0]
    return (m, *_edge_indices(name, i, j, m, num_nodes))


def _per_edge(name: str, label: str, value, default: Array) -> Array:
    """`value` (per-edge weights or information matrices) in the shape and dtype of
    `default`, which `None` stands for."""
    if value is None:
        return default
    x = jnp.asarray(value).astype(default.dtype)
    if x.shape != default.shape:
        raise ValueError(f"{name}: `{label}` must have shape {default.shape}; got {x.shape}.")
    return x


class RotationGraph(eqx.Module):
    """Relative rotation measurements: edge e joins vertices `i[e]` → `j[e]` and measures
    `rotations[e]` ≈ R_i⁻¹ R_j (GTSAM's `BetweenFactor<Rot3>(i, j, R_ij)`), with weight
    `weights[e]` ≥ 0 (a precision: 1/σ² for an isotropic noise of σ rad).

    **Arguments:**

    - `i`, `j`: integer arrays of shape (m,), vertex indices in 0..num_nodes − 1, i ≠ j.
    - `rotations`: an `SO3` of batch shape (m,).
    - `weights`: shape (m,); default all ones.
    - `num_nodes`: K, the number of vertices (a static int); default max(i, j) + 1
        (it must be given when `i`, `j` are traced).

    Concrete inputs are checked (shapes, indices in range, no self-loops) with a
    `ValueError`. A batch of graphs of one size vmaps (K is static).
    """

    i: Int[Array, " m"]
    j: Int[Array, " m"]
    rotations: SO3
    weights: Float[Array, " m"]
    num_nodes: int = eqx.field(static=True)

    def __init__(self, i, j, rotations: SO3, weights: ArrayLike | None = None, num_nodes: int | None = None):
        m, self.i, self.j, self.num_nodes = _edges("RotationGraph", "rotations", rotations, SO3, i, j, num_nodes)
        self.rotations = rotations
        w = _per_edge("RotationGraph", "weights", weights, jnp.ones((m,), rotations.wxyz.dtype))
        if _concrete(w) and not bool(jnp.all(w >= 0) & jnp.all(jnp.isfinite(w))):
            raise ValueError("RotationGraph: `weights` must be finite and non-negative.")
        self.weights = w


class PoseGraph(eqx.Module):
    """Relative pose measurements: edge e joins vertices `i[e]` → `j[e]` and measures
    `measurements[e]` ≈ T_i⁻¹ T_j, with information matrix `information[e]`
    (GTSAM's `BetweenFactor<Pose3>(i, j, T_ij, noiseModel::Gaussian::Information(Ω))`).

    **Arguments:**

    - `i`, `j`: integer arrays of shape (m,), vertex indices in 0..num_nodes − 1, i ≠ j.
    - `measurements`: an `SE3` of batch shape (m,).
    - `information`: shape (m, 6, 6), symmetric positive semidefinite (a zero matrix
        is an edge that counts for nothing, e.g. padding for sharding), in the order of the
        error's tangent (ω, ρ): rotation first, then translation, as GTSAM's Pose3
        (g2o files store (translation, rotation): `mj.g2o.read` permutes). Default
        the identity.
    - `num_nodes`: K (a static int); default max(i, j) + 1.

    Concrete inputs are checked (shapes, indices, self-loops, symmetry and no negative
    eigenvalue of the information matrices) with a `ValueError`; traced ones (under
    jit or vmap) are not.
    """

    i: Int[Array, " m"]
    j: Int[Array, " m"]
    measurements: SE3
    information: Float[Array, "m 6 6"]
    num_nodes: int = eqx.field(static=True)

    def __init__(self, i, j, measurements: SE3, information: ArrayLike | None = None, num_nodes: int | None = None):
        m, self.i, self.j, self.num_nodes = _edges("PoseGraph", "measurements", measurements, SE3, i, j, num_nodes)
        self.measurements = measurements
        dtype = measurements.translation.dtype
        identities = jnp.broadcast_to(jnp.eye(6, dtype=dtype), (m, 6, 6))
        info = _per_edge("PoseGraph", "information", information, identities)
        if _concrete(info):
            x = np.asarray(info)
            if not np.all(np.isfinite(x)):
                raise ValueError("PoseGraph: `information` must be finite.")
            asym = np.abs(x - np.swapaxes(x, -1, -2)).max(initial=0.0)
            if asym > 1e3 * np.finfo(x.dtype).eps * max(np.abs(x).max(initial=0.0), 1.0):
                raise ValueError("PoseGraph: `information` matrices must be symmetric.")
            # Each matrix against its own size: rounding of a semidefinite one stays above this.
            lowest = np.linalg.eigvalsh(x).min(axis=-1, initial=np.inf) if x.size else np.zeros(0)
            size = np.abs(x).max(axis=(-1, -2), initial=0.0)
            bad = np.flatnonzero(lowest < -1e3 * np.finfo(x.dtype).eps * size)
            if bad.size:
                raise ValueError(
                    f"PoseGraph: `information` matrices must be positive semidefinite; edge {int(bad[0])} "
                    f"has the eigenvalue {lowest[bad[0]]:.3g} (a negative one makes the cost unbounded below)."
                )
        self.information = info


def block_colouring(graph: RotationGraph | PoseGraph) -> Bool[Array, "C K"]:
    """A colouring of the graph's vertices in which no edge joins two of one colour,
    as the one-hot rows the solver's preconditioner takes:

        mj.minimise(cost, start, graph, options={"block_colouring": block_colouring(graph)})

    The Hessian of a cost summed over edges couples vertex i to vertex j only through
    edges (i, j), so probing it with e_a in every vertex of one colour returns each of
    those vertices' own diagonal block exactly: the operator path's block-Jacobi
    preconditioner is then exact in b·C Hessian-vector products (b = 3 or 6) instead
    of estimated (`manifold_jax/_solver/_steihaug.py`). The answer, `successful` and the
    derivatives do not depend on it; only the CG iterations do.

    Greedy, vertices taken by decreasing degree (Welsh–Powell), so C ≤ the largest
    degree + 1; the graph's edges must be concrete (NumPy work, once per graph).

    **Returns:** a boolean array of shape (C, K), one True per column.
    """
    if not (_concrete(graph.i) and _concrete(graph.j)):
        raise ValueError("block_colouring: the graph's edges must be concrete (call it outside jax.jit).")
    k = graph.num_nodes
    i, j = np.asarray(graph.i), np.asarray(graph.j)
    ends, others = np.concatenate([i, j]), np.concatenate([j, i])
    order = np.argsort(ends, kind="stable")
    starts = np.searchsorted(ends[order], np.arange(k + 1))
    neighbours = others[order]
    colour = np.full(k, -1)
    for vertex in np.argsort(-np.diff(starts), kind="stable"):
        taken = colour[neighbours[starts[vertex] : starts[vertex + 1]]]
        free = np.ones(len(taken) + 2, dtype=bool)
        free[taken[(taken >= 0) & (taken < len(free))]] = False
        colour[vertex] = int(np.argmax(free))
    return jnp.asarray(colour[None, :] == np.arange(colour.max(initial=0) + 1)[:, None])


# -- residuals and costs ------------------------------------------------------------------


def _relative_wxyz(wxyz: Array, i: Array, j: Array, measured: Array) -> Array:
    """q_ij⁻¹ ⊗ q_i⁻¹ ⊗ q_j for every edge: the rotation error R_ij⁻¹ R_i⁻¹ R_j."""
    between = quaternion.multiply(quaternion.conjugate(wxyz[i]), wxyz[j])
    return quaternion.multiply(quaternion.conjugate(measured), between)


def _rotation_residuals(rotations: SO3, graph: RotationGraph, kind: str) -> Array:
    if not isinstance(rotations, SO3):
        raise TypeError(f"rotation averaging: the point must be an mj.SO3; got {type(rotations).__name__}.")
    if rotations.batch_shape != (graph.num_nodes,):
        raise ValueError(
            f"rotation averaging: the point has batch shape {rotations.batch_shape}; the graph has "
            f"{graph.num_nodes} vertices, so it must be ({graph.num_nodes},)."
        )
    root = jnp.sqrt(graph.weights)[:, None]
    if kind == "geodesic":
        error = _relative_wxyz(rotations.wxyz, graph.i, graph.j, graph.rotations.wxyz)
        return root * quaternion.log(error)
    if kind == "chordal":
        matrices = rotations.as_matrix()
        difference = matrices[graph.j] - matrices[graph.i] @ graph.rotations.as_matrix()
        return root * difference.reshape(difference.shape[0], 9)
    raise ValueError(f"rotation averaging: kind must be 'geodesic' or 'chordal'; got {kind!r}.")


def rotation_averaging_residuals(
    rotations: SO3, graph: RotationGraph, *, kind: Literal["geodesic", "chordal"] = "geodesic"
) -> Float[Array, "m k"]:
    """The whitened residual blocks of rotation averaging, one row per edge.

    - `kind="geodesic"`: √w_e · Log(R_ij⁻¹ R_i⁻¹ R_j), shape (m, 3) (the rotation vector
        of the error, GTSAM's `BetweenFactor<Rot3>` error, whitened).
    - `kind="chordal"`: √w_e · vec(R_j − R_i R_ij), shape (m, 9) (GTSAM's
        `FrobeniusBetweenFactor<Rot3>`).

    `rotation_averaging_cost` is ½ Σ_e ρ(|row_e|²) of these; `mj.least_squares` takes
    them directly (its `loss` acts on the rows, as here).
    """
    return _rotation_residuals(rotations, graph, kind)


def rotation_averaging_cost(
    rotations: SO3,
    graph: RotationGraph,
    *,
    kind: Literal["geodesic", "chordal"] = "geodesic",
    loss: AbstractLoss | None = None,
) -> Float[Scalar, ""]:
    """The rotation-averaging objective over K rotations, for `mj.minimise`.

    ½ Σ_e ρ(w_e |r_e|²) with r_e the error of edge e (see `RotationGraph` for the
    measurement convention):

    - geodesic (default): r_e = Log(R_ij⁻¹ R_i⁻¹ R_j), the angle of the error rotation;
    - chordal: r_e = R_j − R_i R_ij, in the Frobenius norm.

    ρ is the identity (plain least squares ½ Σ w |r|²) unless `loss`, an `mj.losses`
    loss, is given; it is applied to the whitened squared residual w|r|², as Ceres'
    `LossFunction` and GTSAM's robust noise models are, so that with unit weights the
    loss's scale is a residual norm in radians (geodesic) or Frobenius units (chordal).
    With ρ the identity this equals GTSAM's `graph.error(values)` for the same
    factors (`BetweenFactor<Rot3>` with `noiseModel::Isotropic::Precision(3, w)`,
    resp. `FrobeniusBetweenFactor<Rot3>` with precision w on all 9 entries).

    **Arguments:**

    - `rotations`: an `SO3` of batch shape (K,), K = `graph.num_nodes`.
    - `graph`: a `RotationGraph`.
    - `kind`, `loss`: as above (keywords; bind them with `functools.partial`).

    **Returns:** a scalar.

    Its value and derivatives are finite at zero residual (noise-free data), where
    the logarithm has no square root: `quaternion.log` switches to its Taylor series.

    ```python
    import jax, jax.numpy as jnp
    import manifold_jax as mj

    K = 10                                          # a ring of K rotations and its chords
    truth = mj.SO3.random(jax.random.key(0), (K,))
    i = jnp.concatenate([jnp.arange(K), jnp.arange(K)])
    j = jnp.concatenate([(jnp.arange(K) + 1) % K, (jnp.arange(K) + 3) % K])
    wxyz_ij = (jax.tree.map(lambda x: x[i], truth).inverse() @ jax.tree.map(lambda x: x[j], truth)).wxyz
    weights = jnp.ones(len(i))
    graph = mj.objectives.RotationGraph(i, j, mj.SO3(wxyz_ij), weights)
    start = mj.objectives.chordal_initialisation(graph)
    sol = mj.minimise(mj.objectives.rotation_averaging_cost, start, graph)
    ```

    **Several devices.** The cost sums over edges, so a graph too large for one device
    shards by its edges: place the graph's arrays with
    `jax.device_put(graph, NamedSharding(Mesh(jax.devices(), ("edges",)),
    PartitionSpec("edges")))`, keep the start replicated, and solve under
    `jax.jit(lambda g: mj.minimise(cost, start, g, throw=False))`. XLA's SPMD
    partitioner then has each device evaluate its own edges and sum their
    contributions to the vertices with one all-reduce per evaluation (the value and
    gradient, each Hessian-vector product); the vertex-sized work (CG, the step) is
    replicated. The answer equals the single-device one to rounding
    (tests/test_sharded_edges.py). The number of edges must divide by the number of
    devices (`jax.device_put` refuses an uneven split): pad with edges of weight zero
    (any i ≠ j), which change neither the cost nor its derivatives. On several hosts,
    after `jax.distributed.initialize()`, build the same global arrays from each
    process's edges with `jax.make_array_from_process_local_data(sharding, local_edges)`,
    give the graph its `num_nodes` (no process sees every index), and call the jitted
    solve on every process; the answer is replicated on every device
    (tests/test_distributed.py: two processes equal one).
    """
    return robust_cost(loss, _rotation_residuals(rotations, graph, kind))


def _pose_errors(poses: SE3, graph: PoseGraph) -> Array:
    """e = Log(T_ij⁻¹ T_i⁻¹ T_j), (m, 6), in (ω, ρ) order."""
    if not isinstance(poses, SE3):
        raise TypeError(f"pose_graph_cost: the point must be an mj.SE3; got {type(poses).__name__}.")
    if poses.batch_shape != (graph.num_nodes,):
        raise ValueError(
            f"pose_graph_cost: the point has batch shape {poses.batch_shape}; the graph has "
            f"{graph.num_nodes} vertices, so it must be ({graph.num_nodes},)."
        )
    q, t = poses.rotation.wxyz, poses.translation
    q_i, q_j, t_i, t_j = q[graph.i], q[graph.j], t[graph.i], t[graph.j]
    q_m = graph.measurements.rotation.wxyz
    inverse_i, inverse_m = quaternion.conjugate(q_i), quaternion.conjugate(q_m)
    # T_i⁻¹ T_j = ⟨R_iᵀ R_j, R_iᵀ (t_j − t_i)⟩; then T_ij⁻¹ · that.
    between = quaternion.rotate(inverse_i, t_j - t_i)
    error_t = quaternion.rotate(inverse_m, between - graph.measurements.translation)
    error_q = quaternion.multiply(inverse_m, quaternion.multiply(inverse_i, q_j))
    return SE3(SO3(error_q), error_t).log()


def pose_graph_residuals(poses: SE3, graph: PoseGraph) -> Float[Array, "m 6"]:
    """The whitened pose-graph residuals Lᵀ e, one row per edge, with Ω = L Lᵀ the
    Cholesky factorisation of the edge's information and e = Log(T_ij⁻¹ T_i⁻¹ T_j)
    (see `pose_graph_cost`): ½ Σ |row|² is the cost. For `mj.least_squares` and for
    solvers that want residuals (scipy's `least_squares`)."""
    error = _pose_errors(poses, graph)
    chol = jnp.linalg.cholesky(graph.information)
    return jnp.einsum("mab,ma->mb", chol, error)


def pose_graph_cost(poses: SE3, graph: PoseGraph) -> Float[Scalar, ""]:
    """The pose-graph objective over K poses, for `mj.minimise`:

    ½ Σ_e e_eᵀ Ω_e e_e,  e_e = Log(T_ij⁻¹ · T_i⁻¹ · T_j) ∈ R⁶ in (ω, ρ) order,

    with Log the full logarithm of SE(3) (ρ = V(ω)⁻¹ t, not the translation itself).
    This is GTSAM's `BetweenFactor<Pose3>` error with its default (exponential-map)
    Pose3 chart, and ½ Σ as in GTSAM's `graph.error(values)`: on the same factors the
    two costs agree to rounding, and so do their minima. The gauge (a common motion of
    all poses) is free; the solvers cope (the chart Hessian is singular along it and
    the gradient has no component there), or anchor a pose with a prior term of your own.

    **Arguments:**

    - `poses`: an `SE3` of batch shape (K,), K = `graph.num_nodes`.
    - `graph`: a `PoseGraph`.

    **Returns:** a scalar.

    Finite, with finite derivatives, at zero residual (the logarithm's Taylor branches).

    ```python
    import jax, jax.numpy as jnp
    import manifold_jax as mj

    K = 8                                           # a chain of K poses and loop closures
    truth = mj.SE3.random(jax.random.key(0), (K,))
    i = jnp.concatenate([jnp.arange(K - 1), jnp.arange(K - 3)])
    j = jnp.concatenate([jnp.arange(1, K), jnp.arange(3, K)])
    relative = jax.tree.map(lambda x: x[i], truth).inverse() @ jax.tree.map(lambda x: x[j], truth)
    mj.g2o.write("sphere.g2o", truth, mj.objectives.PoseGraph(i, j, relative, num_nodes=K))

    data = mj.g2o.read("sphere.g2o")
    start = mj.objectives.pose_graph_initialisation(data.graph)
    sol = mj.minimise(mj.objectives.pose_graph_cost, start, data.graph)
    ```

    **Several devices.** As for `rotation_averaging_cost`: shard the graph's arrays
    (`i`, `j`, `measurements`, `information`) over a `("edges",)` mesh and solve under
    `jax.jit`; each device evaluates its edges and one all-reduce per evaluation
    combines them (tests/test_sharded_edges.py checks the cost, its gradient and a
    Hessian-vector product sharded; the whole sharded solve is tested on rotations). Pad to a multiple of the device count with edges of zero
    information (any i ≠ j). Several hosts: `jax.distributed.initialize()`, then global
    arrays from `jax.make_array_from_process_local_data`, as there.
    """
    error = _pose_errors(poses, graph)
    return 0.5 * jnp.sum(error * jnp.einsum("mab,mb->ma", graph.information, error))


# -- initialisation -----------------------------------------------------------------------


def _solve_spd(operator, rhs: Array, x0: Array, inverse_diagonal: Array, rtol, max_steps: int) -> Array:
    """x with `operator(x) = rhs` for a symmetric positive (semi)definite operator on
    arrays of `rhs`'s shape, from x0, by the library's one preconditioned conjugate
    gradient loop (`steihaug`, with no trust region), on the correction δ = x − x0 of
    the model ½δᵀAδ + (A x0 − b)ᵀδ: stopped when |A x − b| ≤ rtol·|A x0 − b| or at the
    rounding level of that residual, or after `max_steps` iterations. A consistent
    singular system (a vertex no edge reaches, whose row is zero) is solved in the
    operator's range."""
    shape = rhs.shape

    def flat(f):
        return lambda v: f(v.reshape(shape)).reshape(-1)

    residual = (operator(x0) - rhs).reshape(-1)
    result = steihaug(
        flat(operator),
        residual,
        jnp.inf,
        precondition=flat(lambda r: inverse_diagonal * r),
        max_steps=max_steps,
        forcing=rtol,
    )
    return x0 + result.step.reshape(shape)


def _default_rtol(dtype) -> float:
    # Far below the noise of any measured graph, and within reach of the dtype's rounding.
    return float(jnp.finfo(dtype).eps) ** 0.6


def _degree(graph_i, graph_j, weights, num_nodes):
    return jax.ops.segment_sum(weights, graph_i, num_nodes) + jax.ops.segment_sum(weights, graph_j, num_nodes)


def _initialisation_options(name: str, graph, kind: type, anchor: int, rtol, max_steps) -> tuple:
    """(rtol, max_steps), their defaults filled in, for the initialisation `name`, once
    `graph` is checked to be a `kind` and `anchor` one of its vertices."""
    if not isinstance(graph, kind):
        raise TypeError(f"{name} needs a {kind.__name__}; got {type(graph).__name__}.")
    num_nodes = graph.num_nodes
    if isinstance(anchor, bool) or not isinstance(anchor, (int, np.integer)) or not 0 <= anchor < num_nodes:
        raise ValueError(f"{name}: `anchor` must be a vertex index in 0..{num_nodes - 1}; got {anchor!r}.")
    dtype = graph.rotations.wxyz.dtype if isinstance(graph, RotationGraph) else graph.measurements.translation.dtype
    rtol = _default_rtol(dtype) if rtol is None else rtol
    max_steps = 2 * num_nodes + 100 if max_steps is None else max_steps
    return rtol, max_steps


def _refuse_unreachable(name: str, value, unreachable: Array):
    """A `ValueError` naming an unreachable vertex when concrete, else `eqx.error_if`."""
    message = (
        f"{name}: the graph is not connected: some vertices are not joined to the anchor by "
        "edges of positive weight, so nothing fixes their rotations relative to it. "
        "Solve each connected component on its own (with its own anchor)."
    )
    if _concrete(unreachable):
        where = np.flatnonzero(np.asarray(unreachable))
        if where.size:
            raise ValueError(f"{message} (vertex {int(where[0])}, and {where.size - 1} more)")
        return value
    return eqx.error_if(value, jnp.any(unreachable), message)


@eqx.filter_jit
def _chordal_matrices(i, j, measured: Array, weights: Array, num_nodes: int, anchor: Array, rtol, max_steps):
    """The least-squares matrices X_k minimising Σ w |X_j − X_i R_ij|²_F with X_anchor = I,
    and the mask of vertices the anchor does not reach."""
    dtype = measured.dtype
    keep = jnp.ones((num_nodes, 1, 1), dtype).at[anchor].set(0)  # the free vertices

    def normal(x):  # AᵀA x, with A x = (X_j − X_i R_ij)_e
        residual = weights[:, None, None] * (x[j] - x[i] @ measured)
        into_j = jax.ops.segment_sum(residual, j, num_nodes)
        out_of_i = jax.ops.segment_sum(residual @ jnp.swapaxes(measured, -1, -2), i, num_nodes)
        return into_j - out_of_i

    def operator(x):  # on the free vertices; the identity on the anchor's block
        return keep * normal(keep * x) + (1 - keep) * x

    eye = jnp.eye(3, dtype=dtype)
    pinned = jnp.zeros((num_nodes, 3, 3), dtype).at[anchor].set(eye)
    rhs = -keep * normal(pinned)
    # The Jacobi blocks are (Σ w) I: R_ij R_ijᵀ = I.
    degree = _degree(i, j, weights, num_nodes)[:, None, None]
    inverse_diagonal = jnp.where((degree > 0) & (keep > 0), 1 / jnp.where(degree > 0, degree, 1), 1)
    # From the identity everywhere: the initial residual is on the scale of the data.
    x0 = jnp.broadcast_to(eye, (num_nodes, 3, 3)) * keep
    x = _solve_spd(operator, rhs, x0, inverse_diagonal, rtol, max_steps)
    x = x * keep + pinned
    return x, _unreachable(i, j, weights, num_nodes, anchor)


@eqx.filter_jit
def _unreachable(i, j, weights, num_nodes: int, anchor: Array) -> Array:
    """The vertices not joined to the anchor by edges of positive weight: label
    propagation (each step a segment_max over the edges), in as many steps as the
    graph's diameter, with a `while_loop` that stops when nothing changes."""
    live = weights > 0
    start = jnp.zeros((num_nodes,), bool).at[anchor].set(True)

    def step(state):
        reached, _ = state
        spread = (reached[i] | reached[j]) & live
        new = reached | jax.ops.segment_max(spread, i, num_nodes) | jax.ops.segment_max(spread, j, num_nodes)
        return new, jnp.any(new != reached)

    reached, _ = jax.lax.while_loop(lambda s: s[1], step, (start, jnp.asarray(True)))
    return ~reached


@jax.jit
def _project(matrices: Array) -> SO3:
    """The nearest rotation to each 3×3 block."""
    return SO3(quaternion.from_matrix(nearest_rotation(matrices)))


def _chordal_rotations(name: str, graph, measured: SO3, weights: Array, anchor: int, rtol, max_steps) -> SO3:
    """The chordal relaxation's rotations (`chordal_initialisation`) of `graph`'s edges
    measuring `measured` with `weights`, refused where the anchor does not reach."""
    x, unreachable = _chordal_matrices(
        graph.i,
        graph.j,
        measured.as_matrix(),
        weights,
        graph.num_nodes,
        jnp.asarray(anchor),  # traced: one compilation for every anchor
        rtol,
        max_steps,
    )
    return _project(_refuse_unreachable(name, x, unreachable))


def chordal_initialisation(
    graph: RotationGraph, *, anchor: int = 0, rtol: float | None = None, max_steps: int | None = None
) -> SO3:
    """Rotations from the chordal relaxation (Martinec & Pajdla, *Robust rotation and
    translation estimation in multiview reconstruction*, CVPR 2007): the 3×3 matrices
    X_k minimising Σ_e w_e |X_j − X_i R_ij|²_F with X_anchor = I, a linear least-squares
    problem, each then projected onto SO(3) (SVD, with the determinant fixed).

    The normal equations are applied edge by edge (gathers and `segment_sum`, O(m)) and
    solved by conjugate gradients preconditioned by the weighted degrees (the exact
    Jacobi blocks, since R_ij R_ijᵀ = I), started from the identity. On noise-free data
    the result is the truth in the gauge R_anchor = I; the three rows of X are three
    independent problems with one operator, solved together.

    **Arguments:**

    - `graph`: a `RotationGraph`.
    - `anchor`: the vertex fixed to the identity (a Python int).
    - `rtol`: stop when the residual of the normal equations has shrunk by this factor;
        default eps^0.6 of the dtype (4e-10 in float64, 7e-5 in float32).
    - `max_steps`: the most CG steps; default 2K + 100 (a chain, the worst case for
        CG, needs about K). If it runs out the projection of the last iterate is
        returned: still a start, not the relaxation's optimum.

    **Returns:** an `SO3` of batch shape (K,).

    A graph whose vertices are not all joined to the anchor (edges of zero weight do
    not join) raises a `ValueError` naming one such vertex (under `jit`, an
    `eqx.error_if`): their rotations are not determined.

    ```python
    import jax, jax.numpy as jnp
    import manifold_jax as mj

    K = 10                                          # a ring of K rotations and its chords
    truth = mj.SO3.random(jax.random.key(0), (K,))
    i = jnp.concatenate([jnp.arange(K), jnp.arange(K)])
    j = jnp.concatenate([(jnp.arange(K) + 1) % K, (jnp.arange(K) + 3) % K])
    relative = jax.tree.map(lambda x: x[i], truth).inverse() @ jax.tree.map(lambda x: x[j], truth)
    graph = mj.objectives.RotationGraph(i, j, relative)

    start = mj.objectives.chordal_initialisation(graph)
    sol = mj.minimise(mj.objectives.rotation_averaging_cost, start, graph)
    ```
    """
    name = "chordal_initialisation"
    rtol, max_steps = _initialisation_options(name, graph, RotationGraph, anchor, rtol, max_steps)
    return _chordal_rotations(name, graph, graph.rotations, graph.weights, anchor, rtol, max_steps)


@eqx.filter_jit
def _translations(graph: PoseGraph, rotations: SO3, weights: Array, anchor: Array, rtol, max_steps) -> Array:
    """t minimising Σ w |t_j − t_i − R_i t_ij|² with t_anchor = 0 (a weighted graph
    Laplacian, by the same CG)."""
    i, j, num_nodes = graph.i, graph.j, graph.num_nodes
    dtype = weights.dtype
    keep = jnp.ones((num_nodes, 1), dtype).at[anchor].set(0)
    d = quaternion.rotate(rotations.wxyz[i], graph.measurements.translation)

    def laplacian(t):
        difference = weights[:, None] * (t[j] - t[i])
        return jax.ops.segment_sum(difference, j, num_nodes) - jax.ops.segment_sum(difference, i, num_nodes)

    def operator(t):
        return keep * laplacian(keep * t) + (1 - keep) * t

    wd = weights[:, None] * d
    rhs = keep * (jax.ops.segment_sum(wd, j, num_nodes) - jax.ops.segment_sum(wd, i, num_nodes))
    degree = _degree(i, j, weights, num_nodes)[:, None]
    inverse_diagonal = jnp.where((degree > 0) & (keep > 0), 1 / jnp.where(degree > 0, degree, 1), 1)
    t = _solve_spd(operator, rhs, jnp.zeros((num_nodes, 3), dtype), inverse_diagonal, rtol, max_steps)
    return t * keep


def pose_graph_initialisation(
    graph: PoseGraph, *, anchor: int = 0, rtol: float | None = None, max_steps: int | None = None
) -> SE3:
    """Poses from rotations first, then translations (Carlone, Tron, Daniilidis and
    Dellaert, *Initialization techniques for 3D SLAM*, ICRA 2015, "chordal"):

    1. the rotations by `chordal_initialisation` on the rotation parts R_ij of the
        measurements, each edge weighted by the mean of the diagonal of its information's
        rotation block, tr(Ω_ωω)/3;
    2. given them, the translations minimising Σ_e w_e |t_j − t_i − R_i t_ij|², each
        edge weighted by tr(Ω_ρρ)/3, with t_anchor = 0: a weighted graph Laplacian,
        solved by the same preconditioned conjugate gradients.

    (Isotropic weights: an initialisation needs the right scale per edge, not the
    full covariance.) The anchor is the identity pose, so on noise-free data the result
    is the truth in the gauge T_anchor = I, i.e. T_anchor⁻¹ T_k.

    **Arguments:** as for `chordal_initialisation`, with a `PoseGraph`.

    **Returns:** an `SE3` of batch shape (K,).

    A graph not connected to the anchor raises a `ValueError` (under `jit`, an
    `eqx.error_if`), as in `chordal_initialisation`.

    ```python
    import jax, jax.numpy as jnp
    import manifold_jax as mj

    K = 8                                           # a chain of K poses and loop closures
    truth = mj.SE3.random(jax.random.key(0), (K,))
    i = jnp.concatenate([jnp.arange(K - 1), jnp.arange(K - 3)])
    j = jnp.concatenate([jnp.arange(1, K), jnp.arange(3, K)])
    relative = jax.tree.map(lambda x: x[i], truth).inverse() @ jax.tree.map(lambda x: x[j], truth)
    graph = mj.objectives.PoseGraph(i, j, relative, num_nodes=K)

    start = mj.objectives.pose_graph_initialisation(graph)
    sol = mj.minimise(mj.objectives.pose_graph_cost, start, graph)
    ```
    """
    name = "pose_graph_initialisation"
    rtol, max_steps = _initialisation_options(name, graph, PoseGraph, anchor, rtol, max_steps)
    diagonal = jnp.diagonal(graph.information, axis1=-2, axis2=-1)
    rotation_weights = jnp.mean(diagonal[:, :3], axis=-1)
    translation_weights = jnp.mean(diagonal[:, 3:], axis=-1)
    rotations = _chordal_rotations(name, graph, graph.measurements.rotation, rotation_weights, anchor, rtol, max_steps)
    translations = _translations(graph, rotations, translation_weights, jnp.asarray(anchor), rtol, max_steps)
    unreachable = _unreachable(graph.i, graph.j, translation_weights, graph.num_nodes, jnp.asarray(anchor))
    translations = _refuse_unreachable(f"{name} (translations)", translations, unreachable)
    return SE3(rotations, translations)
