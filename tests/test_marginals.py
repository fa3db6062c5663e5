"""mj.marginal_covariances against the dense inverse of the chart Hessian (formed by
`mj.value_grad_hessian` of the whole objective and inverted by NumPy) and against
GTSAM's `Marginals`."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import manifold_jax as mj
import manifold_jax._problems._marginals as covariance_module
from manifold_jax.objectives import PoseGraph, RotationGraph, pose_graph_cost, rotation_averaging_cost


def _loop_with_chords(num_nodes, seed):
    rng = np.random.default_rng(seed)
    i = np.arange(num_nodes)
    extra = np.array([sorted(rng.choice(num_nodes, 2, replace=False)) for _ in range(num_nodes // 2)])
    return np.concatenate([i, extra[:, 0]]), np.concatenate([(i + 1) % num_nodes, extra[:, 1]])


def _pose_problem(num_nodes, seed, noise=0.05, solve=True):
    i, j = _loop_with_chords(num_nodes, seed)
    keys = jax.random.split(jax.random.PRNGKey(seed), 3)
    truth = mj.SE3.random(keys[0], (num_nodes,))
    measured = (truth[i].inverse() @ truth[j]).retract(noise * jax.random.normal(keys[1], (i.size, 6)))
    root = jax.random.normal(keys[2], (i.size, 6, 6)) * 0.3
    information = root @ jnp.swapaxes(root, 1, 2) + jnp.eye(6)
    graph = PoseGraph(jnp.asarray(i), jnp.asarray(j), measured, information)
    edges = mj.pose_graph_edges(graph)
    if not solve:  # the truth: near the minimum for small noise, H positive definite but for the gauge
        return graph, edges, truth, truth
    sol = mj.sparse_minimise(edges, mj.objectives.pose_graph_initialisation(graph))
    return graph, edges, sol.value, truth


def _dense_blocks(cost, y, args, d, anchor):
    """The oracle: the d × d diagonal blocks of the inverse of the dense chart Hessian,
    the anchor's coordinates removed (zero block for the anchor)."""
    hessian = np.asarray(mj.value_grad_hessian(cost, y, args)[2], np.float64)
    n = hessian.shape[0]
    kept = np.ones(n, bool)
    if anchor is not None:
        kept[anchor * d : (anchor + 1) * d] = False
    inverse = np.zeros((n, n))
    inverse[np.ix_(kept, kept)] = np.linalg.inv(hessian[np.ix_(kept, kept)])
    return np.stack([inverse[k * d : (k + 1) * d, k * d : (k + 1) * d] for k in range(n // d)])


@pytest.mark.slow
@settings(max_examples=8, deadline=None, derandomize=True)
@given(
    num_nodes=st.sampled_from([3, 6]),
    seed=st.integers(0, 2**16),
    anchor=st.integers(0, 6),
    batch=st.sampled_from([1, 2, 10**6]),
    data=st.data(),
)
def test_pose_graph_blocks_are_those_of_the_dense_inverse(num_nodes, seed, anchor, batch, data):
    """Any graph, anchor, subset and order of vertices, and number of vertices solved
    at once (one at a time up to all), at the true poses of a graph with small noise."""
    anchor = anchor % num_nodes
    graph, edges, y, _ = _pose_problem(num_nodes, seed, solve=False)
    wanted = np.asarray(data.draw(st.lists(st.integers(0, num_nodes - 1), min_size=1, max_size=2 * num_nodes)))
    expected = _dense_blocks(pose_graph_cost, y, graph, 6, anchor)[wanted]
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(covariance_module, "_MARGINAL_ENTRIES", batch * 6 * 6 * num_nodes)
        blocks = np.asarray(mj.marginal_covariances(edges, y, vertices=wanted, anchor=anchor, scale=2.0))
    np.testing.assert_allclose(blocks, 2.0 * expected, rtol=1e-9, atol=1e-12 * np.abs(expected).max())
    assert np.all(blocks[wanted == anchor] == 0)


@pytest.mark.slow
def test_rotation_graph_blocks_and_the_full_inverse_without_a_gauge():
    """Rotations (d = 3) of a rotation-averaging graph relative to an anchor; and an
    objective with no gauge (every vertex also pulled towards a rotation of its own,
    inside each edge's term), whose H is inverted as it is (`anchor=None`)."""
    i, j = _loop_with_chords(6, 3)
    truth = mj.SO3.random(jax.random.PRNGKey(3), (6,))
    measured = (truth[i].inverse() @ truth[j]).retract(0.05 * jax.random.normal(jax.random.PRNGKey(4), (i.size, 3)))
    graph = RotationGraph(jnp.asarray(i), jnp.asarray(j), measured)
    edges = mj.rotation_averaging_edges(graph)
    y = mj.sparse_minimise(edges, mj.objectives.chordal_initialisation(graph)).value
    blocks = np.asarray(mj.marginal_covariances(edges, y, anchor=2))
    np.testing.assert_allclose(blocks, _dense_blocks(rotation_averaging_cost, y, graph, 3, 2), rtol=1e-9, atol=1e-14)

    def edge(r_i, r_j, data):
        r_ij, prior_i = data
        return 0.5 * jnp.sum((r_ij.inverse() @ r_i.inverse() @ r_j).log() ** 2) + jnp.sum(
            (prior_i.inverse() @ r_i).log() ** 2
        )

    priors = truth[i]
    anchored = mj.EdgeSum(edge, jnp.asarray(i), jnp.asarray(j), (measured, priors), num_nodes=6)
    y = mj.sparse_minimise(anchored, y, throw=False).value
    expected = _dense_blocks(lambda r, _: anchored(r, None), y, None, 3, None)
    np.testing.assert_allclose(np.asarray(mj.marginal_covariances(anchored, y)), expected, rtol=1e-9, atol=1e-14)


@pytest.mark.slow
def test_pose_graph_blocks_match_gtsam():
    """GTSAM's marginals with a tight prior on the anchor, at GTSAM's own optimum; its
    Pose3 chart is (ω, v) with v in the body frame, t = R v to first order, so the
    library's block is J Σ Jᵀ with J = diag(I, R). GTSAM's H is the Gauss–Newton one;
    with small noise the residuals' second-order terms are small."""
    gtsam = pytest.importorskip("gtsam")
    graph, edges, y, _ = _pose_problem(6, 7, noise=1e-3)
    matrices = np.asarray(y.as_matrix())
    factors, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    measured = np.asarray(graph.measurements.as_matrix())
    for a, b, m, o in zip(np.asarray(graph.i), np.asarray(graph.j), measured, np.asarray(graph.information)):
        factors.add(gtsam.BetweenFactorPose3(int(a), int(b), gtsam.Pose3(m), gtsam.noiseModel.Gaussian.Information(o)))
    for k, m in enumerate(matrices):
        values.insert(k, gtsam.Pose3(m))
    factors.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(matrices[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))
    optimum = gtsam.LevenbergMarquardtOptimizer(factors, values).optimize()
    marginals = gtsam.Marginals(factors, optimum)
    ours = np.asarray(mj.marginal_covariances(edges, y, anchor=0))
    for k in range(1, 6):
        jacobian = np.eye(6)
        jacobian[3:, 3:] = optimum.atPose3(k).rotation().matrix()
        expected = jacobian @ marginals.marginalCovariance(k) @ jacobian.T
        np.testing.assert_allclose(ours[k], expected, rtol=0, atol=2e-3 * np.abs(expected).max())
    assert np.abs(ours[0]).max() == 0 and np.abs(marginals.marginalCovariance(0)).max() < 1e-15


@pytest.mark.slow
def test_refusals():
    graph, edges, y, truth = _pose_problem(4, 1)
    with pytest.raises(ValueError, match="gauge freedom"):
        mj.marginal_covariances(edges, y)  # a pose graph's H is singular without an anchor
    with pytest.raises(ValueError, match="anchor must be"):
        mj.marginal_covariances(edges, y, anchor=4)
    with pytest.raises(ValueError, match="vertices must be"):
        mj.marginal_covariances(edges, y, vertices=[0, 4])
    with pytest.raises(ValueError, match="outside jax.jit"):
        jax.jit(lambda y: mj.marginal_covariances(edges, y, anchor=0))(y)
    with pytest.raises(TypeError, match="EdgeSum"):
        mj.marginal_covariances(pose_graph_cost, y, anchor=0)  # pyright: ignore[reportArgumentType]
    far = y.retract(jnp.tile(jnp.array([2.5, 0, 0, 0, 0, 0]), (4, 1)))  # far from a minimum: H indefinite
    with pytest.raises(ValueError, match="not a strict minimum"):
        mj.marginal_covariances(edges, far, anchor=0)
