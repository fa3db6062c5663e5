"""`successful` under the scalings the answer does not depend on (issue 28): u, v and
w of Wahba's problem each by its own positive factor, near-infinite weights, data near
the bottom of the float range, and pose graphs with a free gauge.

The promise tested: no case ends `successful` with a wrong answer, nor with a failure
flag on a right one; where the solver cannot certify a point, `sol.stats["checks"]`
says which check failed. Every answer is compared with an independent oracle: the SVD
of Σ w u vᵀ (numpy), scipy's `Rotation.align_vectors`, or GTSAM's Levenberg–Marquardt.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy.linalg
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

import manifold_jax as mj
import manifold_jax._cli._main as cli
from manifold_jax.objectives import PoseGraph, pose_graph_cost, pose_graph_residuals, wahba_cost, wahba_data

SETTINGS = settings(max_examples=12, deadline=None, derandomize=True)


def svd_rotation(u, v, w):
    """argmin_R Σ w|u − R v|² by the SVD of B = Σ w u vᵀ (Markley), in float64."""
    b = np.einsum("k,ki,kj->ij", w, u, v)
    left, _, right = np.linalg.svd(b)
    d = np.sign(np.linalg.det(left) * np.linalg.det(right))
    return left @ np.diag([1, 1, d]) @ right


def svd_margin(u, v, w):
    """(s₂ + d s₃)/s₁ of B: the relative curvature of the weakest direction at the
    minimum, by which rounding of relative size eps moves the minimiser eps/margin rad."""
    b = np.einsum("k,ki,kj->ij", w, u, v)
    left, s, right = np.linalg.svd(b)
    d = np.sign(np.linalg.det(left) * np.linalg.det(right))
    return (s[1] + d * s[2]) / s[0]


def angle_to(wxyz, matrix):
    rotation = Rotation.from_quat(np.asarray(wxyz, np.float64), scalar_first=True)  # pyright: ignore[reportCallIssue]
    return (rotation.inv() * Rotation.from_matrix(matrix)).magnitude()


def wahba_problems(seed, batch, pairs, noise=0.01):
    rng = np.random.default_rng(seed)
    truth = Rotation.random(batch, random_state=seed).as_matrix()  # pyright: ignore[reportCallIssue]
    v = rng.standard_normal((batch, pairs, 3))
    u = np.einsum("bij,bkj->bki", truth, v) + noise * rng.standard_normal((batch, pairs, 3))
    return u, v


def solve_batch(u, v, w, dtype):
    data = wahba_data(jnp.asarray(u, dtype), jnp.asarray(v, dtype), jnp.asarray(w, dtype))
    sol = mj.batch_minimise(wahba_cost, mj.SO3.identity((u.shape[0],), dtype=dtype), data)
    return sol, np.asarray(sol.result == optx.RESULTS.successful)


# -- 1. u, v and w scaled apart --------------------------------------------------------


@pytest.mark.slow
@SETTINGS
@given(
    seed=st.integers(0, 2**16),
    exponents=st.tuples(st.integers(-150, 150), st.integers(-150, 150), st.integers(-150, 150)),
)
def test_u_v_w_scaled_apart_float64(seed, exponents):
    """Any factors 10^±150 on u, v, w: the rotation of the SVD, `successful`, wherever
    the point-dependent part of the cost (w·s_u·s_v) and its constant part (w·s²) are
    normal floats; elsewhere refused by `wahba_data` (too small) or never `successful`
    with a wrong rotation."""
    su, sv, sw = (10.0**e for e in exponents)
    u, v = wahba_problems(seed, 16, 8)
    w = np.ones(u.shape[:2])
    cross = exponents[0] + exponents[1] + exponents[2]
    largest = 2 * max(exponents[0], exponents[1]) + exponents[2]
    representable = -290 <= cross and largest <= 290
    try:
        with np.errstate(all="ignore"):
            sol, ok = solve_batch(u * su, v * sv, w * sw, jnp.float64)
    except ValueError as error:  # refused by wahba_data: only data it cannot resolve
        assert "too small" in str(error) and cross < -290, (exponents, error)
        return
    angles = np.array([angle_to(q, svd_rotation(a, b, c)) for q, a, b, c in zip(sol.value.wxyz, u, v, w)])
    tolerance = 1e-7
    assert not np.any(ok & (angles > tolerance)), (angles[ok].max(), exponents)
    if representable:
        assert ok.all(), (exponents, np.flatnonzero(~ok), angles)


@pytest.mark.slow
@SETTINGS
@given(
    seed=st.integers(0, 2**16),
    exponents=st.tuples(st.integers(-10, 10), st.integers(-10, 10), st.integers(-10, 10)),
)
def test_u_v_w_scaled_apart_float32(seed, exponents):
    """The same in float32, data and solve, with factors to 10^±10 each (so that every
    part of the cost stays a normal float32)."""
    su, sv, sw = (10.0**e for e in exponents)
    u, v = wahba_problems(seed, 16, 8)
    w = np.ones(u.shape[:2])
    sol, ok = solve_batch(u * su, v * sv, w * sw, jnp.float32)
    angles = np.array([angle_to(q, svd_rotation(a, b, c)) for q, a, b, c in zip(sol.value.wxyz, u, v, w)])
    # float32's Newton tolerance is 1e-5 rad; the data's own rounding adds eps/margin.
    tolerance = 1e-4
    assert not np.any(ok & (angles > tolerance)), (angles[ok].max(), exponents)
    assert ok.all(), (exponents, np.flatnonzero(~ok), angles)


# -- 2. weight ratios and near-infinite weights ---------------------------------------------


@pytest.mark.slow
@SETTINGS
@given(seed=st.integers(0, 2**16), ratio=st.sampled_from([1e3, 1e6, 1e9, 1e10, 1e11]), pairs=st.integers(2, 6))
def test_weight_ratios_float64(seed, ratio, pairs):
    """One pair weighted up to 1e11 times the others: solved, `successful`, as close to
    the SVD as the data's conditioning allows (eps/margin)."""
    u, v = wahba_problems(seed, 16, pairs, noise=0.1)
    w = np.ones(u.shape[:2])
    w[:, 0] = ratio
    sol, ok = solve_batch(u, v, w, jnp.float64)
    for k in range(u.shape[0]):
        margin = svd_margin(u[k], v[k], w[k])
        tolerance = 1e-8 + 100 * np.finfo(np.float64).eps / margin
        angle = angle_to(sol.value.wxyz[k], svd_rotation(u[k], v[k], w[k]))
        assert ok[k] and angle <= tolerance, (
            k,
            ok[k],
            angle,
            tolerance,
            dict(jax.tree.map(lambda x: x[k], sol.stats["checks"])),
        )


def _near_inf_problems(pairs):
    """The problems of scipy's test_align_vectors_near_inf (scipy/spatial/transform/
    tests/test_rotation.py), as they are built there."""
    n = 100
    mats = [Rotation.random(n, rng=10 + i).as_matrix() for i in range(6)]  # pyright: ignore[reportArgumentType]
    if pairs == 2:
        a = np.stack([1 * mats[0][:, 0], 2 * mats[1][:, 0]], axis=1)
        b = np.stack([3 * mats[2][:, 0], 4 * mats[3][:, 0]], axis=1)
        return a, b, [1e10, 1]
    a = np.stack([1 * mats[0][:, 0], 2 * mats[1][:, 0], 3 * mats[2][:, 0]], axis=1)
    b = np.stack([4 * mats[3][:, 0], 5 * mats[4][:, 0], 6 * mats[5][:, 0]], axis=1)
    return a, b, [1e10, 2, 1]


@pytest.mark.slow
@pytest.mark.parametrize("pairs", [2, 3])
def test_align_vectors_near_inf(pairs):
    """scipy's test, ported: the weight 1e10 gives the rotation scipy gives for ∞ (to
    scipy's 1e-4 on the matrix), and every one of the 100 solves says `successful`."""
    a, b, weights = _near_inf_problems(pairs)
    w = np.broadcast_to(np.asarray(weights), a.shape[:2])
    sol, ok = solve_batch(a, b, w, jnp.float64)
    infinite = [np.inf] + weights[1:]
    for k in range(a.shape[0]):
        reference = Rotation.align_vectors(a[k], b[k], weights=infinite)[0]
        matrix = Rotation.from_quat(np.asarray(sol.value.wxyz[k]), scalar_first=True).as_matrix()  # pyright: ignore[reportCallIssue]
        np.testing.assert_allclose(matrix, reference.as_matrix(), atol=1e-4)
    assert ok.all(), np.flatnonzero(~ok)


# -- 3. data near the bottom of the float range ------------------------------------------------


@pytest.mark.parametrize("scale", [1e-150, 1e-155, 1e-160])
@pytest.mark.parametrize("namespace", [np, jnp])
def test_data_below_the_normal_range_is_refused(scale, namespace):
    """u and v × 1e-155: the cost (≈ 1e-310) and every derivative are below the smallest
    normal float64, which XLA flushes to zero, and the solve stopped `successful` at the
    identity, 119° off. `wahba_data` refuses such data, saying how to scale it."""
    u, v = wahba_problems(7, 4, 8)
    with pytest.raises(ValueError, match="too small"):
        wahba_data(namespace.asarray(u * scale), namespace.asarray(v * scale))


@pytest.mark.slow
def test_objective_below_the_normal_range_is_not_certified():
    """An objective scaled by 1e-305: its derivatives near the minimum are flushed to
    zero, so no point is certified, and `checks["resolved"]` says why."""
    u, v = wahba_problems(7, 4, 8)
    w = np.ones(u.shape[:2])
    data = wahba_data(jnp.asarray(u), jnp.asarray(v))
    tiny_cost = lambda rotation, d: 1e-305 * wahba_cost(rotation, d)
    sol = mj.batch_minimise(tiny_cost, mj.SO3.identity((u.shape[0],)), data)
    ok = np.asarray(sol.result == optx.RESULTS.successful)
    angles = np.array([angle_to(q, svd_rotation(a, b, c)) for q, a, b, c in zip(sol.value.wxyz, u, v, w)])
    assert not np.any(ok & (angles > 1e-7))
    assert np.all(ok | ~np.asarray(sol.stats["checks"]["resolved"]))


@pytest.mark.slow
def test_a_constant_objective_is_a_minimum_everywhere():
    """The other side of the same check: a model that is exactly zero (all weights zero)
    is that of a constant, and every point is its minimum."""
    u, v = wahba_problems(7, 1, 8)
    data = wahba_data(jnp.asarray(u[0]), jnp.asarray(v[0]), jnp.zeros(8))
    sol = mj.minimise(wahba_cost, mj.SO3.identity(), data, throw=False)
    assert sol.result == optx.RESULTS.successful


@pytest.mark.slow
def test_data_near_the_bottom_still_normal_is_solved():
    """u and v × 1e-145: a cost of 1e-290, whose gradient at the tolerance (1e-300) is
    still a normal float: solved and `successful`."""
    u, v = wahba_problems(8, 16, 8)
    w = np.ones(u.shape[:2])
    sol, ok = solve_batch(u * 1e-145, v * 1e-145, w, jnp.float64)
    angles = np.array([angle_to(q, svd_rotation(a, b, c)) for q, a, b, c in zip(sol.value.wxyz, u, v, w)])
    assert ok.all() and angles.max() <= 1e-7, angles


@pytest.mark.slow
@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.parametrize("scales", [(1e-160, 1e-160), (1e-200, 1.0), (1e150, 1e-150)])
def test_cli_rescales_each_row(tmp_path, dtype, scales):
    """The command line at 1e-160 (and u, v scaled apart): every row `successful`,
    `unique`, and within the precision's tolerance of scipy's align_vectors (before,
    float32 wrote status=successful, unique=True and the identity)."""
    u, v = wahba_problems(9, 12, 6)
    np.savez(tmp_path / "in.npz", u=u * scales[0], v=v * scales[1])
    assert cli.main(["fit-rotations", str(tmp_path / "in.npz"), "-o", str(tmp_path / "out.npz"), "--dtype", dtype]) == 0
    out = np.load(tmp_path / "out.npz")
    tolerance = 1e-7 if dtype == "float64" else 1e-4
    for k in range(u.shape[0]):
        reference = Rotation.align_vectors(u[k], v[k])[0]
        assert angle_to(out["wxyz"][k], reference.as_matrix()) <= tolerance, k
    assert np.all(out["status"] == "successful") and np.all(out["unique"])


# -- 4. pose graphs with a free gauge ------------------------------------------------------------


def _twist(x):
    m = np.zeros((4, 4))
    w = x[:3]
    m[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    m[:3, 3] = x[3:]
    return m


def _pose_graph(seed, k, edges, noise=0.1):
    rng = np.random.default_rng(seed)
    rotations = Rotation.random(k, random_state=seed)  # pyright: ignore[reportCallIssue]
    translations = rng.normal(size=(k, 3)) * 2
    truth = []
    for r, t in zip(rotations, translations):
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = r.as_matrix(), t
        truth.append(m)
    measured, info = [], []
    for a, b in edges:
        measured.append(np.linalg.inv(truth[a]) @ truth[b] @ scipy.linalg.expm(_twist(noise * rng.normal(size=6))))
        root = rng.normal(size=(6, 6)) * 0.3
        info.append(root @ root.T + np.diag(rng.uniform(1, 3, 6)))
    return np.array(truth), np.array(measured), np.array(info)


def _gtsam_optimum(truth, edges, measured, info):
    gtsam = pytest.importorskip("gtsam")
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for (a, b), m, o in zip(edges, measured, info):
        graph.add(gtsam.BetweenFactorPose3(a, b, gtsam.Pose3(m), gtsam.noiseModel.Gaussian.Information(o)))
    for index, m in enumerate(truth):
        values.insert(index, gtsam.Pose3(m))
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-15)
    params.setAbsoluteErrorTol(1e-15)
    params.setMaxIterations(200)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    return graph.error(result), np.array([result.atPose3(i).matrix() for i in range(len(truth))])


def _as_poses(matrices):
    return mj.SE3(mj.SO3.from_matrix(jnp.asarray(matrices[:, :3, :3])), jnp.asarray(matrices[:, :3, 3]))


def _graph_cases():
    cases = [(0, 2, [(0, 1), (0, 1)])]  # two poses, one edge duplicated (with its own noise)
    rng = np.random.default_rng(5)
    for s in range(8):
        k = 3 + s % 2
        extra = [(int(a), int(b)) for a, b in (sorted(rng.choice(k, 2, replace=False)) for _ in range(2))]
        cases.append((s + 1, k, [(a, a + 1) for a in range(k - 1)] + extra))
    return cases


@pytest.mark.slow
@pytest.mark.parametrize(("seed", "k", "edges"), _graph_cases())
@pytest.mark.parametrize("start", ["truth", "optimum"])
def test_pose_graph_gauge_is_no_failure(seed, k, edges, start):
    """Small pose graphs without an anchor (a 6-dimensional gauge): GTSAM's optimum,
    reached and `successful`, from the truth and from GTSAM's optimum itself, with
    the gauge seen in `stats["null_space_dim"]` (before, 2 of these 8 random graphs,
    and the duplicated edge at its exact optimum, ended `diverged`)."""
    truth, measured, info = _pose_graph(seed, k, edges)
    i, j = (np.array([e[n] for e in edges]) for n in (0, 1))
    graph = PoseGraph(i, j, _as_poses(measured), info)
    best, optimum = _gtsam_optimum(truth, edges, measured, info)
    y0 = _as_poses(truth if start == "truth" else optimum)
    for solve in (
        lambda: mj.minimise(pose_graph_cost, y0, graph, throw=False),
        lambda: mj.least_squares(pose_graph_residuals, y0, graph, throw=False),
    ):
        sol = solve()
        cost = float(pose_graph_cost(sol.value, graph))
        assert sol.result == optx.RESULTS.successful, jax.tree.map(np.asarray, sol.stats["checks"])
        assert abs(cost - best) <= 1e-9 * best, (cost, best)
        # The gauge's directions counted as null space: those whose curvature is at the
        # rounding level of the largest; the chart's own curvature along a symmetry can
        # lift some above it, and those are solved for (the gradient there is nil).
        assert 1 <= int(sol.stats["null_space_dim"]) <= 6


# -- 5. SE(3) registration off the origin ------------------------------------------------------------


def _umeyama(p, q):
    pc, qc = p.mean(0), q.mean(0)
    left, _, right = np.linalg.svd((q - qc).T @ (p - pc))
    d = np.sign(np.linalg.det(left @ right))
    rotation = left @ np.diag([1, 1, d]) @ right
    return rotation, qc - rotation @ pc


@pytest.mark.slow
@pytest.mark.parametrize(("dtype", "offset"), [(jnp.float32, 1e3), (jnp.float64, 1e6)])
def test_se3_registration_off_the_origin(dtype, offset):
    """500 points around (offset, offset, offset), noise 0.01: `successful` only at the
    cost of the closed form (Umeyama/Kabsch on centred data), to 1e-4 relative; and
    reached by least squares (and by Newton in float32). In the chart at the world
    origin the rotation is coupled to the translation by the offset and cond(H) is
    beyond 1/eps; before the Jacobi-scaled model, float32 ended `successful` at 10⁴
    times the optimal cost and float64 0.1 % above it. (Newton on ½Σr² in float64 at
    1e6 is slow there, its exact Hessian indefinite far from the optimum: within 256
    steps it only may not claim success.)"""
    rng = np.random.default_rng(0)
    p = offset + rng.uniform(-100, 100, (500, 3))
    rotation = Rotation.from_rotvec(rng.normal(0, 0.05, 3)).as_matrix()
    q = p @ rotation.T + rng.normal(0, 10, 3) + 0.01 * rng.standard_normal((500, 3))
    r_best, t_best = _umeyama(p, q)
    best = 0.5 * np.sum((p @ r_best.T + t_best - q) ** 2)
    points = (jnp.asarray(p, dtype), jnp.asarray(q, dtype))
    residuals = lambda pose, a: pose.apply(a[0]) - a[1]
    cost_fn = lambda pose, a: 0.5 * jnp.sum(residuals(pose, a) ** 2)
    start = mj.SE3.identity(dtype=dtype)
    newton = mj.minimise(cost_fn, start, points, throw=False, compress=False)
    lm = mj.least_squares(residuals, start, points, throw=False)
    for sol, must_solve in ((newton, dtype == jnp.float32), (lm, True)):
        r = np.asarray(sol.value.rotation.as_matrix(), np.float64)
        t = np.asarray(sol.value.translation, np.float64)
        cost = 0.5 * np.sum((p @ r.T + t - q) ** 2)
        ok = bool(sol.result == optx.RESULTS.successful)
        assert not ok or cost <= best * (1 + 1e-4), (cost, best)
        assert ok or not must_solve, jax.tree.map(np.asarray, sol.stats["checks"])
