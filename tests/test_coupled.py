"""Rotation averaging and pose-graph objectives, and their initialisations
(manifold_jax/_problems/_coupled.py), against NumPy/SciPy oracles: matrix logarithms and
exponentials of the 4×4 homogeneous matrices (scipy.linalg), scipy's Rotation,
finite differences, and noise-free graphs whose answer is known."""

import functools

import equinox as eqx
import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy.linalg
from hypothesis import given, settings
from scipy.spatial.transform import Rotation
from wahba import angle_between

import manifold_jax as mj
from manifold_jax import losses
from manifold_jax._problems._coupled import (
    PoseGraph,
    RotationGraph,
    block_colouring,
    chordal_initialisation,
    pose_graph_cost,
    pose_graph_initialisation,
    pose_graph_residuals,
    rotation_averaging_cost,
    rotation_averaging_residuals,
)

SETTINGS = settings(max_examples=25, deadline=None, derandomize=True)


# -- oracles ------------------------------------------------------------------------------


def hat(omega):
    x, y, z = omega
    return np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])


def twist(xi):
    """The 4×4 matrix of ξ = (ω, ρ)."""
    m = np.zeros((4, 4))
    m[:3, :3] = hat(xi[:3])
    m[:3, 3] = xi[3:]
    return m


def log_oracle(matrix):
    """(ω, ρ) of a homogeneous matrix by scipy's matrix logarithm."""
    m = np.real(scipy.linalg.logm(matrix))
    return np.array([m[2, 1], m[0, 2], m[1, 0], *m[:3, 3]])


def homogeneous(wxyz, t):
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(np.asarray(wxyz), scalar_first=True).as_matrix()
    m[:3, 3] = t
    return m


def random_graph(rng, k, extra):
    """A spanning chain 0-1-…-(k−1) plus `extra` random edges (no self-loops)."""
    i, j = list(range(k - 1)), list(range(1, k))
    while len(i) < k - 1 + extra:
        a, b = rng.integers(0, k, 2)
        if a != b:
            i.append(int(a))
            j.append(int(b))
    return np.array(i), np.array(j)


def rotation_problem(seed, k=12, extra=20, noise=0.0):
    rng = np.random.default_rng(seed)
    truth = Rotation.random(k, random_state=seed)  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    i, j = random_graph(rng, k, extra)
    relative = truth[i].inv() * truth[j]
    if noise:
        relative = relative * Rotation.from_rotvec(noise * rng.normal(size=(len(i), 3)))
    weights = rng.uniform(0.5, 2.0, len(i))
    return truth, RotationGraph(i, j, mj.SO3.from_scipy(relative), weights), weights


def pose_problem(seed, k=10, extra=12, noise=0.0):
    rng = np.random.default_rng(seed)
    rotations = Rotation.random(k, random_state=seed)  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    translations = rng.normal(size=(k, 3)) * 2
    i, j = random_graph(rng, k, extra)
    truth = [homogeneous(r.as_quat(scalar_first=True), t) for r, t in zip(rotations, translations)]
    measured, info = [], []
    for a, b in zip(i, j):
        relative = np.linalg.inv(truth[a]) @ truth[b]
        if noise:
            relative = relative @ scipy.linalg.expm(twist(noise * rng.normal(size=6)))
        measured.append(relative)
        root = rng.normal(size=(6, 6)) * 0.3
        info.append(root @ root.T + np.diag(rng.uniform(1, 3, 6)))
    measured, info = np.array(measured), np.array(info)
    measurements = mj.SE3(mj.SO3.from_matrix(jnp.asarray(measured[:, :3, :3])), jnp.asarray(measured[:, :3, 3]))
    graph = PoseGraph(i, j, measurements, info)
    poses = mj.SE3(mj.SO3.from_scipy(rotations), jnp.asarray(translations))
    return np.array(truth), graph, poses, measured, info


def pose_cost_oracle(truth_matrices, i, j, measured, info):
    total = 0.0
    for a, b, m, o in zip(i, j, measured, info):
        e = log_oracle(np.linalg.inv(m) @ np.linalg.inv(truth_matrices[a]) @ truth_matrices[b])
        total += 0.5 * e @ o @ e
    return total


def matrices_of(poses):
    return np.array([homogeneous(q, t) for q, t in zip(np.asarray(poses.rotation.wxyz), np.asarray(poses.translation))])


# -- the SE(3) logarithm ------------------------------------------------------------------


@jax.jit
def _se3_log(wxyz, t):
    """`SE3.log` of the pose ⟨R(wxyz), t⟩."""
    return mj.SE3(mj.SO3(wxyz), t).log()


@SETTINGS
@given(
    axis=st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 0.1),
    angle=st.sampled_from([0.0, 1e-12, 1e-8, 1e-5, 1e-3, 0.0999, 0.1, 1.0, 2.5, 3.0]),
    rho=st.lists(st.floats(-5, 5), min_size=3, max_size=3),
)
def test_se3_log_inverts_the_matrix_exponential(axis, angle, rho):
    omega = angle * np.asarray(axis) / np.linalg.norm(axis)
    xi = np.concatenate([omega, rho])
    matrix = scipy.linalg.expm(twist(xi))
    wxyz = Rotation.from_matrix(matrix[:3, :3]).as_quat(scalar_first=True)
    got = np.asarray(_se3_log(jnp.asarray(wxyz), jnp.asarray(matrix[:3, 3])))
    np.testing.assert_allclose(got, xi, rtol=0, atol=1e-12 * (1 + np.abs(xi).max()))
    if angle >= 0.1:  # logm is accurate away from the identity's degenerate spectrum
        np.testing.assert_allclose(got, log_oracle(matrix), rtol=0, atol=1e-9)


ANGLES = [0.0, 1e-9, 1e-4, 2e-4, 0.09, 0.11, 0.3, 2.0, np.pi - 1e-3]  # the series ends at θ = 0.1


def moved_log(wxyz, t, tangent):
    """The logarithm of the pose moved by `tangent` in the library's SE3 chart."""
    return mj.SE3(mj.SO3(wxyz), t).retract(tangent).log()


def squared_log(wxyz, t, tangent):
    return jnp.sum(moved_log(wxyz, t, tangent) ** 2)


# One compilation each, vmapped over the points and the finite-difference offsets.
_value = jax.jit(jax.vmap(jax.vmap(moved_log, (None, None, 0)), (0, 0, None)))
_gradient = jax.jit(jax.vmap(jax.vmap(jax.grad(squared_log, 2), (None, None, 0)), (0, 0, None)))
_jacobian = jax.jit(jax.vmap(jax.jacfwd(moved_log, 2), (0, 0, None)))
_hessian = jax.jit(jax.vmap(jax.hessian(squared_log, 2), (0, 0, None)))


@pytest.mark.slow
def test_se3_log_derivatives_match_finite_differences():
    rng = np.random.default_rng(7)
    axes = rng.normal(size=(len(ANGLES), 3))
    omega = np.asarray(ANGLES)[:, None] * axes / np.linalg.norm(axes, axis=-1, keepdims=True)
    wxyz = jnp.asarray(Rotation.from_rotvec(omega).as_quat(scalar_first=True))
    t = jnp.asarray(rng.normal(size=(len(ANGLES), 3)))
    h = 1e-6
    offsets = jnp.concatenate([h * jnp.eye(6), -h * jnp.eye(6)])  # (12, 6)
    zero = jnp.zeros(6)
    values = np.asarray(_value(wxyz, t, offsets))  # (points, 12, 6)
    fd = (values[:, :6] - values[:, 6:]) / (2 * h)  # (points, direction, output)
    jacobian = np.asarray(_jacobian(wxyz, t, zero))  # (points, output, direction)
    np.testing.assert_allclose(jacobian, np.swapaxes(fd, 1, 2), rtol=0, atol=1e-7)
    hessian = np.asarray(_hessian(wxyz, t, zero))
    assert np.all(np.isfinite(hessian))
    gradients = np.asarray(_gradient(wxyz, t, offsets))
    fd2 = (gradients[:, :6] - gradients[:, 6:]) / (2 * h)
    scale = 1 + np.abs(hessian).max(axis=(1, 2), keepdims=True)
    assert np.all(np.abs(hessian - fd2) < 1e-8 * scale)


# -- costs ----------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_pose_graph_cost_matches_the_matrix_logarithm(seed):
    _, graph, _, measured, info = pose_problem(seed)
    rng = np.random.default_rng(seed + 100)
    k = graph.num_nodes
    poses = mj.SE3(mj.SO3.from_scipy(Rotation.random(k, random_state=seed + 3)), jnp.asarray(rng.normal(size=(k, 3))))  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    # Away from θ = π for the oracle: errors of random poses have any angle, logm
    # handles them except within rounding of π.
    expected = pose_cost_oracle(matrices_of(poses), np.asarray(graph.i), np.asarray(graph.j), measured, info)
    np.testing.assert_allclose(float(jax.jit(pose_graph_cost)(poses, graph)), expected, rtol=1e-9)
    residuals = jax.jit(pose_graph_residuals)(poses, graph)
    np.testing.assert_allclose(0.5 * float(jnp.sum(residuals**2)), expected, rtol=1e-9)


def huber(s, a):
    return np.where(s <= a**2, s, 2 * a * np.sqrt(s) - a**2)


@jax.jit
def all_rotation_costs(estimate, graph):
    costs = {
        (kind, robust): rotation_averaging_cost(estimate, graph, kind=kind, loss=losses.Huber(0.5) if robust else None)
        for kind in ("geodesic", "chordal")
        for robust in (False, True)
    }
    residuals = {kind: rotation_averaging_residuals(estimate, graph, kind=kind) for kind in ("geodesic", "chordal")}
    return costs, residuals


def test_rotation_averaging_costs_match_scipy():
    truth, graph, weights = rotation_problem(3, noise=0.3)
    estimate = Rotation.random(graph.num_nodes, random_state=11)  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    i, j = np.asarray(graph.i), np.asarray(graph.j)
    measured = graph.rotations.as_scipy()
    squared = {
        "geodesic": np.sum((measured.inv() * estimate[i].inv() * estimate[j]).as_rotvec() ** 2, axis=-1),
        "chordal": np.sum(
            (estimate[j].as_matrix() - estimate[i].as_matrix() @ measured.as_matrix()) ** 2, axis=(-1, -2)
        ),
    }
    costs, residuals = all_rotation_costs(mj.SO3.from_scipy(estimate), graph)
    for (kind, robust), got in costs.items():
        s = weights * squared[kind]
        expected = 0.5 * np.sum(huber(s, 0.5) if robust else s)
        np.testing.assert_allclose(float(got), expected, rtol=1e-10, err_msg=f"{kind} {robust}")
    for kind, rows in residuals.items():
        assert rows.shape == (len(i), 3 if kind == "geodesic" else 9)
        np.testing.assert_allclose(np.sum(np.asarray(rows) ** 2, axis=-1), weights * squared[kind], rtol=1e-10)
    with pytest.raises(ValueError, match="kind"):
        rotation_averaging_cost(mj.SO3.from_scipy(estimate), graph, kind="frobenius")  # pyright: ignore[reportArgumentType]  # a wrong kind on purpose
    # A batch of points (vmap), against the same oracle.
    batch = mj.SO3(jnp.stack([jnp.asarray(truth.as_quat(scalar_first=True)), mj.SO3.from_scipy(estimate).wxyz]))
    values = jax.jit(jax.vmap(rotation_averaging_cost, in_axes=(0, None)))(batch, graph)
    np.testing.assert_allclose(float(values[1]), 0.5 * np.sum(weights * squared["geodesic"]), rtol=1e-10)


def chart_derivatives(cost, point, graph):
    """Gradient and Hessian of the cost in the product chart at `point`."""
    k, n = point.batch_shape[0], type(point).tangent_dim

    def pulled(x):
        return cost(point.retract(x.reshape(k, n)), graph)

    zero = jnp.zeros(k * n)
    return jax.grad(pulled)(zero), jax.hessian(pulled)(zero)


@jax.jit
def rotation_derivatives(point, graph):
    chart = {
        kind: chart_derivatives(functools.partial(rotation_averaging_cost, kind=kind), point, graph)
        for kind in ("geodesic", "chordal")
    }
    ambient = {  # the raw quaternion leaves, jax.grad (the chart Hessian above covers second order)
        kind: jax.grad(lambda q: rotation_averaging_cost(mj.SO3(q), graph, kind=kind))(point.wxyz)
        for kind in ("geodesic", "chordal")
    }
    return chart, ambient


@pytest.mark.slow
def test_zero_residual_has_finite_derivatives():
    truth, graph, _ = rotation_problem(5, k=8, extra=6)
    chart, ambient = rotation_derivatives(mj.SO3.from_scipy(truth), graph)
    for kind, (g, h) in chart.items():
        assert np.all(np.isfinite(np.asarray(h))), kind
        np.testing.assert_allclose(np.asarray(g), 0, atol=1e-12)
        # Noise-free: the Hessian is PSD with exactly the 3 gauge directions in its kernel.
        eigenvalues = np.linalg.eigvalsh(np.asarray(h))
        assert eigenvalues[:3].max() < 1e-9 and eigenvalues[3] > 1e-3, kind
        assert np.all(np.isfinite(np.asarray(ambient[kind]))), kind


@pytest.mark.slow
def test_pose_graph_zero_residual_has_finite_derivatives():
    _, graph, poses, _, _ = pose_problem(2, k=7, extra=5)
    g, h = jax.jit(functools.partial(chart_derivatives, pose_graph_cost))(poses, graph)
    assert np.all(np.isfinite(np.asarray(h)))
    np.testing.assert_allclose(np.asarray(g), 0, atol=1e-11)
    eigenvalues = np.linalg.eigvalsh(np.asarray(h))
    assert eigenvalues[:6].max() < 1e-8 and eigenvalues[6] > 1e-3


@pytest.mark.slow
def test_noisy_rotation_averaging_solves_to_a_stationary_point():
    truth, graph, _ = rotation_problem(6, k=6, extra=8, noise=0.05)
    start = chordal_initialisation(graph)
    sol = mj.minimise(rotation_averaging_cost, start, graph, compress=False)
    # Independent check of optimality: central differences of the scipy-written cost
    # along each chart direction at the solution.
    i, j = np.asarray(graph.i), np.asarray(graph.j)
    measured, w = graph.rotations.as_scipy(), np.asarray(graph.weights)

    def oracle(estimate):
        return 0.5 * np.sum(w * np.sum(((measured.inv() * estimate[i].inv() * estimate[j]).as_rotvec()) ** 2, -1))

    solution = sol.value.as_scipy()
    h = 1e-6
    gradient = []
    for k in range(graph.num_nodes):
        for a in range(3):
            step = np.zeros((graph.num_nodes, 3))
            step[k, a] = h
            plus = oracle(solution * Rotation.from_rotvec(step))
            minus = oracle(solution * Rotation.from_rotvec(-step))
            gradient.append((plus - minus) / (2 * h))
    assert np.abs(gradient).max() < 1e-6
    assert oracle(solution) <= oracle(start.as_scipy()) + 1e-15


# -- graphs ---------------------------------------------------------------------------------


@pytest.mark.slow
@SETTINGS
@given(k=st.integers(2, 40), extra=st.integers(0, 120), seed=st.integers(0, 2**16))
def test_block_colouring_is_a_proper_colouring(k, extra, seed):
    i, j = random_graph(np.random.default_rng(seed), k, extra)
    graph = RotationGraph(i, j, mj.SO3.identity((len(i),)))
    one_hot = np.asarray(block_colouring(graph))
    assert one_hot.dtype == bool and one_hot.shape[1] == k
    assert np.all(one_hot.sum(0) == 1), "every vertex exactly one colour"
    colour = one_hot.argmax(0)
    assert np.all(colour[i] != colour[j]), "an edge joins two vertices of one colour"
    assert np.all(one_hot.any(1)), "no empty colour"
    degree = np.bincount(np.concatenate([i, j]), minlength=k)
    assert one_hot.shape[0] <= degree.max() + 1  # greedy's bound


@pytest.mark.slow
def test_block_colouring_gives_the_exact_blocks_and_the_same_solve():
    """With the colouring the operator path's diagonal blocks are those of the dense
    chart Hessian; the solve ends at the same minimum, successful."""
    from manifold_jax._solver._steihaug import block_diagonal, block_index, chart_hvp, probe_weights

    truth, graph, poses, _, _ = pose_problem(3, k=12, extra=14, noise=0.05)
    colouring = block_colouring(graph)
    assert colouring.shape[0] < graph.num_nodes
    start = pose_graph_initialisation(graph)
    index = block_index(start)
    n = 6 * graph.num_nodes

    @jax.jit
    def blocks(y, g):
        _, _, hessian = mj.value_grad_hessian(pose_graph_cost, y, g)
        _, hvp = chart_hvp(lambda y_, a: (pose_graph_cost(y_, a), None), y, g)
        weights = probe_weights({"block_colouring": colouring}, index.shape[0], jnp.float64)
        return hessian, block_diagonal(hvp, index, weights, n, jnp.float64)

    hessian, exact = blocks(start, graph)
    dense_blocks = np.stack([np.asarray(hessian)[b][:, b] for b in index])
    np.testing.assert_allclose(exact, dense_blocks, atol=1e-9 * np.abs(dense_blocks).max())

    solve = jax.jit(
        lambda y, g, options: mj.minimise(
            pose_graph_cost, y, g, solver=mj.Newton(hessian="operator"), options=options, throw=False, compress=False
        )
    )
    plain, coloured = solve(start, graph, None), solve(start, graph, {"block_colouring": colouring})
    assert plain.result == optx.RESULTS.successful and coloured.result == optx.RESULTS.successful
    np.testing.assert_allclose(coloured.stats["value"], plain.stats["value"], rtol=1e-12)
    # The same minimum up to the gauge (one rigid motion of all poses): compare relative poses.
    relative = lambda p: np.linalg.inv(matrices_of(p)[0]) @ matrices_of(p)
    np.testing.assert_allclose(relative(coloured.value), relative(plain.value), atol=1e-7)

    with pytest.raises(ValueError, match="block_colouring"):
        solve(start, graph, {"block_colouring": colouring[:, :-1]})
    with pytest.raises(ValueError, match="concrete"):
        jax.jit(block_colouring)(graph)


def test_graph_constructors_refuse_bad_input():
    r = mj.SO3.identity((2,))
    with pytest.raises(ValueError, match="itself"):
        RotationGraph(np.array([0, 1]), np.array([0, 2]), r)
    with pytest.raises(ValueError, match="lie in 0..1"):
        RotationGraph(np.array([0, 1]), np.array([1, 2]), r, num_nodes=2)
    with pytest.raises(ValueError, match="but 2 measurements"):
        RotationGraph(np.array([0, 1, 2]), np.array([1, 2, 0]), r)
    with pytest.raises(ValueError, match="non-negative"):
        RotationGraph(np.array([0, 1]), np.array([1, 2]), r, np.array([1.0, -1.0]))
    with pytest.raises(ValueError, match="integer"):
        RotationGraph(np.array([0.0, 1.0]), np.array([1, 2]), r)
    info = np.broadcast_to(np.eye(6), (2, 6, 6)).copy()
    info[0, 0, 1] = 1.0
    with pytest.raises(ValueError, match="symmetric"):
        PoseGraph(np.array([0, 1]), np.array([1, 2]), mj.SE3.identity((2,)), info)
    with pytest.raises(ValueError, match="shape"):
        PoseGraph(np.array([0, 1]), np.array([1, 2]), mj.SE3.identity((2,)), np.eye(6))
    graph = RotationGraph(np.array([0, 1]), np.array([1, 2]), r)
    assert graph.num_nodes == 3
    with pytest.raises(ValueError, match="batch shape"):
        rotation_averaging_cost(mj.SO3.identity((4,)), graph)


# -- initialisation -------------------------------------------------------------------------


# The initialisation tests share one graph shape (K = 20, 79 edges), so that each
# initialisation compiles once (the anchor is traced).
K, EXTRA = 20, 60


@pytest.mark.parametrize("anchor", [0, 7])
def test_chordal_initialisation_is_exact_without_noise(anchor):
    truth, graph, _ = rotation_problem(8, k=K, extra=EXTRA)
    start = chordal_initialisation(graph, anchor=anchor)
    aligned = truth[anchor].inv() * truth
    np.testing.assert_allclose((start.as_scipy().inv() * aligned).magnitude(), 0, atol=1e-8)


def test_chordal_initialisation_is_close_with_noise():
    # σ = 0.01 rad per edge on a graph of mean degree ~8: the relaxation's error is of
    # the order of the noise averaged over a vertex's edges, well below 5σ.
    sigma = 0.01
    truth, graph, _ = rotation_problem(9, k=K, extra=EXTRA, noise=sigma)
    start = chordal_initialisation(graph)
    error = (start.as_scipy().inv() * (truth[0].inv() * truth)).magnitude()
    assert 0 < error.max() < 5 * sigma


def test_chordal_initialisation_under_jit_and_on_a_chain():
    # A chain (all but the spanning edges weighted 0) is the hardest case for CG.
    truth, graph, weights = rotation_problem(10, k=K, extra=EXTRA)
    chain = eqx.tree_at(lambda g: g.weights, graph, jnp.asarray(np.r_[weights[: K - 1], np.zeros(EXTRA)]))
    for start in (chordal_initialisation(chain), jax.jit(chordal_initialisation)(graph)):
        np.testing.assert_allclose((start.as_scipy().inv() * (truth[0].inv() * truth)).magnitude(), 0, atol=1e-8)


def test_disconnected_graphs_are_refused():
    truth, graph, weights = rotation_problem(11, k=K, extra=EXTRA)
    i, j = np.asarray(graph.i), np.asarray(graph.j)
    # Edges of zero weight do not join: every edge at vertex 13 weighted 0 isolates it.
    cut = np.where((i == 13) | (j == 13), 0.0, weights)
    isolated = eqx.tree_at(lambda g: g.weights, graph, jnp.asarray(cut))
    with pytest.raises(ValueError, match="not connected.*vertex 13, and 0 more"):
        chordal_initialisation(isolated)
    with pytest.raises(Exception, match="not connected"):
        jax.block_until_ready(jax.jit(chordal_initialisation)(isolated))
    # Two components {0..9} and {10..19}: every edge across weighted 0.
    across = (i < 10) != (j < 10)
    halves = eqx.tree_at(lambda g: g.weights, graph, jnp.asarray(np.where(across, 0.0, weights)))
    with pytest.raises(ValueError, match="not connected.*vertex 10, and 9 more"):
        chordal_initialisation(halves)
    with pytest.raises(ValueError, match="anchor"):
        chordal_initialisation(graph, anchor=K)
    _, pose_graph, _, _, _ = pose_problem(12, k=K, extra=EXTRA)
    info = np.asarray(pose_graph.information).copy()
    info[(np.asarray(pose_graph.i) < 10) != (np.asarray(pose_graph.j) < 10)] = 0.0
    with pytest.raises(ValueError, match="not connected"):
        pose_graph_initialisation(eqx.tree_at(lambda g: g.information, pose_graph, jnp.asarray(info)))


@pytest.mark.parametrize("anchor", [0, 4])
def test_pose_graph_initialisation_is_exact_without_noise(anchor):
    truth, graph, _, _, _ = pose_problem(12, k=K, extra=EXTRA)
    start = pose_graph_initialisation(graph, anchor=anchor)
    aligned = np.linalg.inv(truth[anchor]) @ truth
    np.testing.assert_allclose(matrices_of(start), aligned, atol=1e-8)


def test_pose_graph_initialisation_is_close_with_noise():
    sigma = 0.01
    truth, graph, _, measured, info = pose_problem(13, k=K, extra=EXTRA, noise=sigma)
    start = pose_graph_initialisation(graph)
    aligned = np.linalg.inv(truth[0]) @ truth
    got = matrices_of(start)
    angle = angle_between(got[:, :3, :3], aligned[:, :3, :3])
    assert angle.max() < 5 * sigma
    # Translations of size ~2 over paths of a few edges, each with noise σ.
    assert np.abs(got[:, :3, 3] - aligned[:, :3, 3]).max() < 20 * sigma
    i, j = np.asarray(graph.i), np.asarray(graph.j)
    at_start = pose_cost_oracle(got, i, j, measured, info)
    assert at_start < 1e-3 * pose_cost_oracle(np.tile(np.eye(4), (K, 1, 1)), i, j, measured, info)


def test_initialisation_keeps_float32():
    truth, graph, _ = rotation_problem(14, k=K, extra=EXTRA)
    measured = mj.SO3(graph.rotations.wxyz.astype(jnp.float32))
    start = chordal_initialisation(RotationGraph(graph.i, graph.j, measured))
    assert start.wxyz.dtype == jnp.float32
    error = Rotation.from_quat(np.asarray(start.wxyz, np.float64), scalar_first=True).inv() * (truth[0].inv() * truth)
    assert error.magnitude().max() < 1e-4
