"""The exact sparse Newton step for sums over edges (manifold_jax/_problems/_sparse.py): its
gradient and block-sparse Hessian against the dense chart Hessian of
`mj.value_grad_hessian` on small random graphs, and its solve against `mj.minimise`
(dense and operator paths) and GTSAM's Levenberg–Marquardt."""

import equinox as eqx
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy.sparse
from hypothesis import given, settings

import manifold_jax as mj
from manifold_jax._problems._coupled import PoseGraph, RotationGraph, pose_graph_cost, rotation_averaging_cost
from manifold_jax._problems._sparse import (
    EdgeSum,
    chart_model,
    pose_graph_edges,
    rotation_averaging_edges,
    sparse_minimise,
    vertex_layout,
)

SETTINGS = settings(max_examples=10, deadline=None, derandomize=True)
MAX_VERTICES = 6


def random_graph(seed: int, num_nodes: int, extra: int):
    """A connected graph: a random spanning tree, then `extra` random edges."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(num_nodes)
    i = [order[rng.integers(0, k)] for k in range(1, num_nodes)]
    j = list(order[1:])
    for _ in range(extra):
        a, b = rng.choice(num_nodes, 2, replace=False)
        i.append(a)
        j.append(b)
    flip = rng.random(len(i)) < 0.5
    i, j = np.array(i), np.array(j)
    return np.where(flip, j, i), np.where(flip, i, j), rng


def random_pose_graph(seed: int, num_nodes: int, extra: int, noise: float = 0.1):
    """Noisy relative poses of random true poses, random SPD information, and a start
    perturbed from the truth."""
    i, j, rng = random_graph(seed, num_nodes, extra)
    key = jax.random.PRNGKey(seed)
    k1, k2, k3, k4 = jax.random.split(key, 4)
    truth = mj.SE3(mj.SO3.random(k1, (num_nodes,)), jax.random.normal(k2, (num_nodes, 3)))
    relative = truth[i].inverse() @ truth[j] if hasattr(truth, "__getitem__") else None
    rel = _relative(truth, i, j)
    measured = rel.retract(noise * jax.random.normal(k3, (len(i), 6)))
    a = rng.standard_normal((len(i), 6, 6))
    information = jnp.asarray(a @ np.swapaxes(a, -1, -2) + 6 * np.eye(6))
    start = truth.retract(0.2 * jax.random.normal(k4, (num_nodes, 6)))
    del relative
    return PoseGraph(i, j, measured, information, num_nodes=num_nodes), start


def _relative(poses: mj.SE3, i, j) -> mj.SE3:
    take = lambda k: mj.SE3(mj.SO3(poses.rotation.wxyz[k]), poses.translation[k])
    return take(i).inverse() @ take(j)


def random_rotation_graph(seed: int, num_nodes: int, extra: int, noise: float = 0.1):
    i, j, rng = random_graph(seed, num_nodes, extra)
    k1, k2, k3 = jax.random.split(jax.random.PRNGKey(seed), 3)
    truth = mj.SO3.random(k1, (num_nodes,))
    take = lambda k: mj.SO3(truth.wxyz[k])
    measured = (take(i).inverse() @ take(j)).retract(noise * jax.random.normal(k2, (len(i), 3)))
    weights = jnp.asarray(rng.uniform(0.5, 2.0, len(i)))
    start = truth.retract(0.2 * jax.random.normal(k3, (num_nodes, 3)))
    return RotationGraph(i, j, measured, weights, num_nodes=num_nodes), start


def dense(rows, columns, values, n):
    """The oracle's side: the COO triplets summed into a dense matrix by scipy."""
    return scipy.sparse.coo_matrix((np.asarray(values), (rows, columns)), shape=(n, n)).toarray()


# -- the sparse model against the dense chart Hessian -------------------------------------


@pytest.mark.slow
@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), num_nodes=st.integers(3, MAX_VERTICES), extra=st.integers(0, 4))
def test_pose_graph_sparse_hessian_is_the_dense_chart_hessian(seed, num_nodes, extra):
    graph, start = random_pose_graph(seed, num_nodes, extra)
    f, g, (rows, columns, values) = chart_model(pose_graph_edges(graph), start)
    f_dense, g_dense, h_dense = mj.value_grad_hessian(pose_graph_cost, start, graph)
    np.testing.assert_allclose(f, f_dense, rtol=1e-12)
    np.testing.assert_allclose(g, g_dense, rtol=1e-10, atol=1e-10 * np.abs(g_dense).max())
    np.testing.assert_allclose(
        dense(rows, columns, values, g.shape[0]), h_dense, rtol=1e-10, atol=1e-10 * np.abs(h_dense).max()
    )


@pytest.mark.slow
@SETTINGS
@given(
    seed=st.integers(0, 2**31 - 1),
    num_nodes=st.integers(3, MAX_VERTICES),
    extra=st.integers(0, 4),
    kind=st.sampled_from(["geodesic", "chordal"]),
)
def test_rotation_graph_sparse_hessian_is_the_dense_chart_hessian(seed, num_nodes, extra, kind):
    graph, start = random_rotation_graph(seed, num_nodes, extra)
    f, g, (rows, columns, values) = chart_model(rotation_averaging_edges(graph, kind=kind), start)
    f_dense, g_dense, h_dense = mj.value_grad_hessian(
        lambda y, a: rotation_averaging_cost(y, a, kind=kind), start, graph
    )
    np.testing.assert_allclose(f, f_dense, rtol=1e-12)
    np.testing.assert_allclose(g, g_dense, rtol=1e-10, atol=1e-10 * np.abs(g_dense).max())
    np.testing.assert_allclose(
        dense(rows, columns, values, g.shape[0]), h_dense, rtol=1e-10, atol=1e-10 * np.abs(h_dense).max()
    )


def _mixed_edge(vertex_i, vertex_j, data):
    """A term of a pytree vertex (a rotation and a 2-vector): nonlinear in both."""
    (r_i, x_i), (r_j, x_j) = vertex_i, vertex_j
    u = r_i.apply(jnp.array([x_i[0], x_i[1], 1.0])) - r_j.apply(data)
    return jnp.sum(u**2) + jnp.sum(jnp.sin(x_i * x_j)) + (x_i @ x_j) ** 2


@pytest.mark.slow
@SETTINGS
@given(seed=st.integers(0, 2**31 - 1), num_nodes=st.integers(3, MAX_VERTICES), extra=st.integers(0, 4))
def test_pytree_vertices_follow_the_flat_tangent_layout(seed, num_nodes, extra):
    """Vertices of several leaves (SO3 and an array): the layout maps each vertex's
    coordinates into the leaf-major flat tangent of mj.retract, as the oracle sees it."""
    i, j, rng = random_graph(seed, num_nodes, extra)
    y = (mj.SO3.random(jax.random.PRNGKey(seed), (num_nodes,)), jnp.asarray(rng.standard_normal((num_nodes, 2))))
    edges = EdgeSum(_mixed_edge, i, j, jnp.asarray(rng.standard_normal((len(i), 3))))
    f, g, (rows, columns, values) = chart_model(edges, y)
    f_dense, g_dense, h_dense = mj.value_grad_hessian(edges, y)
    np.testing.assert_allclose(f, f_dense, rtol=1e-12)
    np.testing.assert_allclose(g, g_dense, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(dense(rows, columns, values, g.shape[0]), h_dense, rtol=1e-10, atol=1e-10)


def _layout_by_retraction(y, num_nodes):
    """The oracle: which vertex each flat tangent coordinate moves, found by retracting
    along each unit vector with mj.retract and seeing which vertex changed."""
    n = mj.tangent_dim(y)
    owner = []
    for t in range(n):
        moved = mj.retract(y, jnp.zeros(n).at[t].set(0.1))
        changed = np.zeros(num_nodes, bool)
        for a, b in zip(jax.tree.leaves(y), jax.tree.leaves(moved)):
            diff = np.abs(np.asarray(a) - np.asarray(b)).reshape(num_nodes, -1).max(axis=1)
            changed |= diff > 0
        (vertex,) = np.flatnonzero(changed)
        owner.append(vertex)
    return np.asarray(owner)


def test_layout_and_refusals():
    y = (mj.SO3.identity((4,)), jnp.zeros((4, 2)))
    layout = vertex_layout(y, 4)
    owner = _layout_by_retraction(y, 4)
    for vertex in range(4):
        # The vertex's coordinates are exactly those that move it, in increasing order
        # (each leaf's own coordinates in the leaf's order: SO3's 3, then the array's 2).
        np.testing.assert_array_equal(layout[vertex], np.flatnonzero(owner == vertex))
    with pytest.raises(ValueError, match="leading"):
        vertex_layout(y, 5)
    with pytest.raises(ValueError, match="itself"):
        EdgeSum(_mixed_edge, [0, 1], [1, 1])
    with pytest.raises(ValueError, match="leading axis m"):
        EdgeSum(_mixed_edge, [0, 1], [1, 2], jnp.zeros((3, 3)))
    with pytest.raises(ValueError, match="args"):
        EdgeSum(_mixed_edge, [0], [1], jnp.zeros((1, 3)))(y, 1.0)
    with pytest.raises(ValueError, match="concrete"):
        jax.jit(lambda i: sparse_minimise(EdgeSum(_mixed_edge, i, i + 1, jnp.zeros((1, 3)), num_nodes=4), y))(
            jnp.array([0])
        )


# -- the solve against independent oracles ------------------------------------------------

# One size for every solve test, so that one compilation of each edge function serves
# every seed (the pattern's index arrays are arguments of the compiled solve).
SOLVE_VERTICES, SOLVE_EXTRA = 8, 6


def _gtsam_pose_factors(gtsam, graph: PoseGraph):
    factors = gtsam.NonlinearFactorGraph()
    wxyz = np.asarray(graph.measurements.rotation.wxyz)
    translation = np.asarray(graph.measurements.translation)
    for e, (a, b) in enumerate(zip(np.asarray(graph.i).tolist(), np.asarray(graph.j).tolist())):
        measured = gtsam.Pose3(gtsam.Rot3.Quaternion(*wxyz[e]), translation[e])
        noise = gtsam.noiseModel.Gaussian.Information(np.asarray(graph.information[e]))
        factors.add(gtsam.BetweenFactorPose3(a, b, measured, noise))
    return factors


def _gtsam_pose_values(gtsam, poses: mj.SE3):
    values = gtsam.Values()
    wxyz, translation = np.asarray(poses.rotation.wxyz), np.asarray(poses.translation)
    for k in range(wxyz.shape[0]):
        values.insert(k, gtsam.Pose3(gtsam.Rot3.Quaternion(*wxyz[k]), translation[k]))
    return values


def _gtsam_lm(gtsam, factors, initial, prior):
    factors = factors.clone()
    factors.add(prior)
    parameters = gtsam.LevenbergMarquardtParams()
    parameters.setRelativeErrorTol(1e-14)
    parameters.setAbsoluteErrorTol(1e-14)
    parameters.setMaxIterations(500)
    return gtsam.LevenbergMarquardtOptimizer(factors, initial, parameters).optimize()


def _relative_poses(poses: mj.SE3) -> np.ndarray:
    """T_0⁻¹ T_k as 4 × 4 matrices: the poses with the gauge removed."""
    matrices = np.asarray(poses.as_matrix())
    return np.linalg.inv(matrices[0]) @ matrices


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pose_graph_solve_is_gtsams_minimum(seed):
    gtsam = pytest.importorskip("gtsam")
    graph, start = random_pose_graph(seed, SOLVE_VERTICES, SOLVE_EXTRA)
    factors = _gtsam_pose_factors(gtsam, graph)
    initial = _gtsam_pose_values(gtsam, start)
    # The two conventions agree (the cost's definition), so the minima can be compared.
    np.testing.assert_allclose(factors.error(initial), pose_graph_cost(start, graph), rtol=1e-12)
    prior = gtsam.PriorFactorPose3(0, initial.atPose3(0), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6))
    result = _gtsam_lm(gtsam, factors, initial, prior)
    sol = sparse_minimise(pose_graph_edges(graph), start)
    assert sol.result == optx.RESULTS.successful
    ours = factors.error(_gtsam_pose_values(gtsam, sol.value))
    theirs = factors.error(result)
    np.testing.assert_allclose(ours, theirs, rtol=1e-9)
    gtsam_poses = np.stack([result.atPose3(k).matrix() for k in range(SOLVE_VERTICES)])
    gtsam_relative = np.linalg.inv(gtsam_poses[0]) @ gtsam_poses
    np.testing.assert_allclose(_relative_poses(sol.value), gtsam_relative, atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [3, 4])
def test_pose_graph_solve_is_the_dense_solves_minimum(seed):
    graph, start = random_pose_graph(seed, SOLVE_VERTICES, SOLVE_EXTRA)
    sol = sparse_minimise(pose_graph_edges(graph), start)
    dense_sol = mj.minimise(pose_graph_cost, start, graph, compress=False)
    np.testing.assert_allclose(pose_graph_cost(sol.value, graph), pose_graph_cost(dense_sol.value, graph), rtol=1e-9)
    np.testing.assert_allclose(_relative_poses(sol.value), _relative_poses(dense_sol.value), atol=1e-6)
    assert int(sol.stats["damping"]) == 0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_rotation_averaging_solve_is_gtsams_minimum(seed):
    gtsam = pytest.importorskip("gtsam")
    graph, start = random_rotation_graph(seed, SOLVE_VERTICES, SOLVE_EXTRA)
    factors = gtsam.NonlinearFactorGraph()
    wxyz = np.asarray(graph.rotations.wxyz)
    for e, (a, b) in enumerate(zip(np.asarray(graph.i).tolist(), np.asarray(graph.j).tolist())):
        noise = gtsam.noiseModel.Isotropic.Precision(3, float(graph.weights[e]))
        factors.add(gtsam.BetweenFactorRot3(a, b, gtsam.Rot3.Quaternion(*wxyz[e]), noise))

    def values(rotations):
        out = gtsam.Values()
        for k, q in enumerate(np.asarray(rotations.wxyz)):
            out.insert(k, gtsam.Rot3.Quaternion(*q))
        return out

    initial = values(start)
    np.testing.assert_allclose(factors.error(initial), rotation_averaging_cost(start, graph), rtol=1e-12)
    prior = gtsam.PriorFactorRot3(0, initial.atRot3(0), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6))
    result = _gtsam_lm(gtsam, factors, initial, prior)
    sol = sparse_minimise(rotation_averaging_edges(graph), start)
    assert sol.result == optx.RESULTS.successful
    np.testing.assert_allclose(factors.error(values(sol.value)), factors.error(result), rtol=1e-9)


@pytest.mark.slow
def test_chordal_rotation_averaging_is_the_dense_solves_minimum():
    graph, start = random_rotation_graph(5, SOLVE_VERTICES, SOLVE_EXTRA)
    cost = lambda y, g: rotation_averaging_cost(y, g, kind="chordal")
    sol = sparse_minimise(rotation_averaging_edges(graph, kind="chordal"), start)
    dense_sol = mj.minimise(cost, start, graph, compress=False)
    np.testing.assert_allclose(cost(sol.value, graph), cost(dense_sol.value, graph), rtol=1e-9)


@pytest.mark.slow
def test_no_evidence_no_success():
    """`successful` needs the factorisation at λ = 0: a graph of two components has a
    gauge freedom per component, which the anchor's Schur complement cannot see, so H's
    free block is singular there; and a cost unbounded below has no minimum at all."""
    graph, start = random_rotation_graph(6, SOLVE_VERTICES, SOLVE_EXTRA)
    i, j = np.asarray(graph.i), np.asarray(graph.j)
    # The same number of edges, all within vertices 0..3 or 4..7: two components.
    rng = np.random.default_rng(0)
    half = SOLVE_VERTICES // 2
    pairs = [rng.choice(half, 2, replace=False) + half * (e % 2) for e in range(len(i))]
    i, j = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    split = RotationGraph(i, j, graph.rotations, graph.weights, num_nodes=SOLVE_VERTICES)
    sol = sparse_minimise(rotation_averaging_edges(split), start, throw=False)
    assert sol.result != optx.RESULTS.successful

    unbounded = EdgeSum(lambda a, b, _: -jnp.sum((a - b) ** 2) + 0.1 * jnp.sum(a**2), [0, 1], [1, 2], None)
    sol = sparse_minimise(unbounded, jnp.asarray(np.random.default_rng(1).standard_normal((3, 2))), throw=False)
    assert sol.result != optx.RESULTS.successful
    with pytest.raises(eqx.EquinoxRuntimeError, match="maximum number of steps"):
        sparse_minimise(unbounded, jnp.ones((3, 2)))


@pytest.mark.slow
def test_consistent_graph_is_a_proven_minimum_at_zero_cost():
    """Exact measurements: the minimum is the truth up to the gauge, at cost 0, and the
    six gauge directions are S's null space (no prior needed)."""
    i, j, _ = random_graph(7, SOLVE_VERTICES, SOLVE_EXTRA)
    truth = mj.SE3(
        mj.SO3.random(jax.random.PRNGKey(7), (SOLVE_VERTICES,)),
        jax.random.normal(jax.random.PRNGKey(8), (SOLVE_VERTICES, 3)),
    )
    measured = _relative(truth, i, j)
    graph = PoseGraph(i, j, measured, None, num_nodes=SOLVE_VERTICES)
    start = truth.retract(0.3 * jax.random.normal(jax.random.PRNGKey(9), (SOLVE_VERTICES, 6)))
    sol = sparse_minimise(pose_graph_edges(graph), start)
    assert float(pose_graph_cost(sol.value, graph)) < 1e-18
    np.testing.assert_allclose(_relative_poses(sol.value), _relative_poses(truth), atol=1e-8)


@pytest.mark.slow
def test_under_jit_and_in_float32():
    graph, start = random_pose_graph(10, SOLVE_VERTICES, SOLVE_EXTRA)
    edges = pose_graph_edges(graph)
    eager = sparse_minimise(edges, start)
    jitted = jax.jit(lambda y: sparse_minimise(edges, y, throw=False))(start)
    assert jitted.result == optx.RESULTS.successful
    np.testing.assert_allclose(_relative_poses(jitted.value), _relative_poses(eager.value), atol=1e-9)

    to32 = lambda x: x.astype(jnp.float32) if eqx_is_float(x) else x
    graph32, start32 = jax.tree.map(to32, graph), jax.tree.map(to32, start)
    sol32 = sparse_minimise(pose_graph_edges(graph32), start32, throw=False)
    assert sol32.value.translation.dtype == jnp.float32
    value32 = jax.tree.map(lambda x: x.astype(jnp.float64) if eqx_is_float(x) else x, sol32.value)
    cost64 = float(pose_graph_cost(eager.value, graph))
    np.testing.assert_allclose(float(pose_graph_cost(value32, graph)), cost64, rtol=1e-4)


def eqx_is_float(x) -> bool:
    return hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating)


_MEMORY_SCRIPT = """
import sys
import jax
jax.config.update("jax_enable_x64", True)
import jax.numpy as jnp
import numpy as np
import manifold_jax as mj
from manifold_jax._problems._coupled import PoseGraph
from manifold_jax._problems._sparse import pose_graph_edges, sparse_minimise

def peak_rss_mib():
    # This process's own peak (VmHWM): getrusage's ru_maxrss keeps the parent's
    # high-water mark across the fork and exec that started it (a large pytest).
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) for line in status if line.startswith("VmHWM")) / 1024

n = int(sys.argv[1])
rng = np.random.default_rng(0)
# A chain of n poses with a loop closure every 10: about 1.1 n edges, like a trajectory.
i = np.concatenate([np.arange(n - 1), np.arange(0, n - 10, 10)])
j = np.concatenate([np.arange(1, n), np.arange(9, n - 1, 10)])
k = jax.random.split(jax.random.PRNGKey(0), 3)
truth = mj.SE3(mj.SO3.random(k[0], (n,)), 3 * jax.random.normal(k[1], (n, 3)))
take = lambda x: mj.SE3(mj.SO3(truth.rotation.wxyz[x]), truth.translation[x])
measured = (take(i).inverse() @ take(j)).retract(0.01 * jax.random.normal(k[2], (len(i), 6)))
graph = PoseGraph(i, j, measured, None, num_nodes=n)
start = truth.retract(0.01 * jax.random.normal(jax.random.PRNGKey(1), (n, 6)))
jax.block_until_ready(start)
base = peak_rss_mib()
sol = sparse_minimise(pose_graph_edges(graph), start, max_steps=8, throw=False)
jax.block_until_ready(sol.value)
print("RSS", base, peak_rss_mib())
"""


@pytest.mark.slow
def test_memory_is_linear_in_the_edges(tmp_path):
    """What the solve adds to a process's peak RSS (compilation included), in a fresh
    subprocess per size: at 4000 poses (n = 24000 tangent coordinates) one dense n × n
    float64 matrix alone would be 4.6 GB, and from 1000 to 4000 poses a quadratic part
    grows 16-fold: the growth must stay below 3 times the small graph's whole addition,
    which any linear c + a·n does (3an < 3(c + an)), and below 1200 MiB in all."""
    import subprocess
    import sys

    from conftest import USER_ENVIRONMENT

    script = tmp_path / "memory.py"
    script.write_text(_MEMORY_SCRIPT)
    added = {}
    for n in (1000, 4000):
        out = subprocess.run(
            [sys.executable, str(script), str(n)], env=USER_ENVIRONMENT, capture_output=True, text=True, timeout=900
        )
        assert out.returncode == 0, out.stderr[-3000:]
        (line,) = [x for x in out.stdout.splitlines() if x.startswith("RSS")]
        base, peak = map(float, line.split()[1:])
        added[n] = peak - base
    assert added[4000] < 1200, added
    assert added[4000] - added[1000] < 3 * added[1000], added


@pytest.mark.slow
def test_a_failed_factorisation_is_damped_and_the_minimum_still_proven():
    """Distance terms ((xᵢ − xⱼ)² − 1)² along a chain of points on a line, started
    within 0.05 of each other: there every edge's curvature 12d² − 4 is negative, so H
    is indefinite (numpy's eigenvalues of the dense Hessian, below) and its
    factorisation at λ = 0 fails. The solve must damp (more factorisations than
    steps) rather than stop, and end where the minimum is known in closed form, every
    edge at length 1 (cost 0), proven there by H's own factorisation: successful."""
    edges = EdgeSum(lambda a, b, _: (jnp.sum((a - b) ** 2) - 1.0) ** 2, [0, 1, 2, 3], [1, 2, 3, 4], None)
    start = jnp.asarray(0.05 * np.random.default_rng(3).uniform(-1, 1, (5, 1)))
    hessian = jax.hessian(lambda x: edges(x.reshape(5, 1)))(start.ravel())
    assert np.linalg.eigvalsh(np.asarray(hessian))[0] < 0

    sol = sparse_minimise(edges, start)
    assert sol.result == optx.RESULTS.successful
    np.testing.assert_allclose(np.abs(np.diff(np.asarray(sol.value)[:, 0])), 1.0, atol=1e-8)
    assert float(sol.stats["value"]) < 1e-16
    assert int(sol.stats["num_factorisations"]) > int(sol.stats["num_steps"])
