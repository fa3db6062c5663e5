"""`mj.multistart` and the coverings `SO3/S2/Line3.covering`: global optima against
oracles independent of the solver (brute-force scipy from 500 random starts, Umeyama's
closed form, eigenvectors, SVD), derivatives against finite differences of a closed
form, and the coverings' largest gaps against a dense random sample."""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation
from wahba import angle_between, umeyama, wahba_closed_form, wahba_cost, wahba_problems

import manifold_jax as mj

# -- coverings -----------------------------------------------------------------------

# The covering radii tabulated in benchmarks/NOTES.md ("Covering radii"), in radians,
# rounded up: rotation angle on SO(3), angle on S², angle up to sign for lines.
DOCUMENTED_RADIUS = {
    "SO3": {1: 3.1416, 4: 2.114, 12: 1.581, 24: 1.223, 64: 0.845},
    "S2": {1: 3.1416, 4: 1.238, 12: 0.658, 24: 0.536, 64: 0.319},
    "Line3": {1: 1.5708, 4: 0.960, 12: 0.529, 24: 0.333, 64: 0.221},
}


def _nearest_distance(kind, points, starts):
    c = points @ starts.T
    if kind == "SO3":
        return 2 * np.arccos(np.clip(np.abs(c).max(-1), 0, 1))
    if kind == "S2":
        return np.arccos(np.clip(c.max(-1), -1, 1))
    return np.arccos(np.clip(np.abs(c).max(-1), 0, 1))


def _starts(kind, k, dtype=jnp.float64):
    if kind == "SO3":
        return np.asarray(mj.SO3.covering(k, dtype=dtype).wxyz)
    if kind == "S2":
        return np.asarray(mj.S2.covering(k, dtype=dtype).vector)
    return np.asarray(mj.Line3.covering(k, dtype=dtype).direction)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["SO3", "S2", "Line3"])
def test_covering_gap_within_documented_radius(kind):
    """No point of a dense uniform sample is farther from its nearest start than the
    documented radius, and the radius is not loose (the sample comes within 10 %)."""
    rng = np.random.default_rng(3)
    points = rng.normal(size=(200_000, 4 if kind == "SO3" else 3))
    points /= np.linalg.norm(points, axis=-1, keepdims=True)
    for k, radius in DOCUMENTED_RADIUS[kind].items():
        gap = _nearest_distance(kind, points, _starts(kind, k)).max()
        assert gap <= radius, (k, gap)
        assert gap >= 0.9 * radius, (k, gap)


@pytest.mark.parametrize("kind", ["SO3", "S2", "Line3"])
def test_covering_deterministic_and_dtype(kind):
    covering = {"SO3": mj.SO3.covering, "S2": mj.S2.covering, "Line3": mj.Line3.covering}[kind]
    a, b = covering(10, dtype=jnp.float64), covering(10, dtype=jnp.float64)
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))
    assert a.batch_shape == (10,)
    assert {leaf.dtype for leaf in jax.tree.leaves(covering(10, dtype=jnp.float32))} == {jnp.dtype(jnp.float32)}
    assert {leaf.dtype for leaf in jax.tree.leaves(a)} == {jnp.dtype(jnp.float64)}
    # Distinct points, and the first the default start (identity, ẑ).
    starts = _starts(kind, 10)
    c = np.abs(starts @ starts.T) if kind != "S2" else starts @ starts.T
    assert np.all(c[~np.eye(10, dtype=bool)] < 1 - 1e-3)
    first = np.array([1.0, 0, 0, 0]) if kind == "SO3" else np.array([0, 0, 1.0])
    np.testing.assert_allclose(np.abs(starts[0]), first, atol=1e-15)
    with pytest.raises(ValueError, match="positive integer"):
        covering(0)


def test_line_covering_through_centre_on_a_hemisphere():
    centre = np.array([1.0, -2.0, 0.5])
    lines = mj.Line3.covering(16, centre=jnp.asarray(centre))
    np.testing.assert_allclose(np.asarray(lines.distance(jnp.asarray(centre))), 0, atol=1e-12)
    assert np.all(np.asarray(lines.direction)[:, 2] >= 0)


# -- eq. 5 against brute force -------------------------------------------------------


def eq5(r, args):
    """Σ (uᵀ R v)², to be maximised (Taylor & Kriegman, eq. 5), as in benchmarks/robust.py."""
    u, v = args
    return jnp.sum(jnp.sum(u * r.apply(v), axis=-1) ** 2)


def _eq5_problems(n, seed):
    """As benchmarks/robust.py: unit v, u = ±(R v + 0.01 noise) with random signs."""
    rng = np.random.default_rng(seed)
    truth = Rotation.random(n, random_state=seed).as_matrix()  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    v = rng.normal(size=(n, 20, 3))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    u = np.einsum("nij,npj->npi", truth, v) + 0.01 * rng.normal(size=(n, 20, 3))
    return u * rng.choice([-1.0, 1.0], size=(n, 20, 1)), v


def _negative_eq5(phi, m):
    """−Σ (uᵀ R(φ) v)², with R(φ) by Rodrigues' formula written out here (not the
    library's exponential); uᵀRv = m · vec(R)."""
    theta = jnp.sqrt(phi @ phi)  # random starts: φ = 0 is never met
    k = jnp.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]]) / theta
    r = jnp.eye(3) + jnp.sin(theta) * k + (1 - jnp.cos(theta)) * k @ k
    return -jnp.sum((m @ r.ravel()) ** 2)


@jax.jit
def _stacked_negative_eq5(phis, m):
    """The sum over independent rotation vectors (a separable objective), its gradient,
    and each start's value."""
    values, grads = jax.vmap(jax.value_and_grad(_negative_eq5), in_axes=(0, None))(phis.reshape(-1, 3), m)
    return jnp.sum(values), grads.ravel(), values


_single_negative_eq5 = jax.jit(jax.value_and_grad(_negative_eq5))


def _brute_force_eq5(u, v, starts=500, seed=0):
    """max Σ (uᵀ R v)² by scipy on the rotation vector from `starts` uniform random
    rotations: L-BFGS-B on all of them at once (their sum is separable, so each start
    ends at a critical point of its own), then BFGS from the best 5 endpoints."""
    m = jnp.asarray(np.einsum("pi,pj->pij", u, v).reshape(len(u), 9))

    def stacked(phis):
        total, grad, _ = _stacked_negative_eq5(jnp.asarray(phis), m)
        return float(total), np.asarray(grad)

    phis = Rotation.random(starts, random_state=seed).as_rotvec().ravel()  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    res = minimize(stacked, phis, jac=True, method="L-BFGS-B", options={"maxiter": 5000, "gtol": 1e-9, "ftol": 0})
    endpoints = res.x.reshape(-1, 3)
    values = np.asarray(_stacked_negative_eq5(jnp.asarray(res.x), m)[2])
    single = lambda phi: tuple(np.asarray(x) for x in _single_negative_eq5(jnp.asarray(phi), m))  # noqa: E731
    polished = [
        minimize(single, endpoints[i], jac=True, method="BFGS", options={"gtol": 1e-10}).fun
        for i in np.argsort(values)[:5]
    ]
    return -min(min(polished), values.min())


@pytest.mark.slow
def test_eq5_multistart_reaches_the_brute_force_maximum():
    u, v = _eq5_problems(8, seed=5)
    starts = mj.SO3.covering(24, dtype=jnp.float64)
    solve = jax.jit(jax.vmap(lambda a: mj.multistart(eq5, starts, a, maximise=True, throw=False)))
    sol = solve((jnp.asarray(u), jnp.asarray(v)))
    assert np.all(sol.result == optx.RESULTS.successful)
    assert np.all(np.asarray(sol.stats["num_starts"]) == 24)
    assert np.all((sol.stats["starts_at_best"] >= 1) & (sol.stats["starts_at_best"] <= 24))
    assert np.all(sol.stats["max_eigenvalue"] < 0)  # a maximum
    oracle = np.array([_brute_force_eq5(u[i], v[i]) for i in range(len(u))])
    # At least as good as the brute force (the value of the returned rotation itself).
    values = np.asarray(jax.vmap(eq5)(sol.value, (jnp.asarray(u), jnp.asarray(v))))
    np.testing.assert_allclose(values, np.asarray(sol.stats["value"]), rtol=1e-12)
    assert np.all(values >= oracle * (1 - 1e-9)), values - oracle


# -- a similarity with a raw scale against Umeyama ----------------------------------


def similarity_cost(y, data):
    rotation, scale, translation = y
    p, q = data
    return jnp.sum((q - scale * rotation.apply(p) - translation) ** 2)


@pytest.mark.slow
def test_similarity_with_a_raw_scale_is_umeyama():
    """From (identity, 1, 0) alone about 1 fit in 7 ends at s < 0 with the rotation
    off by π (a true local minimum); from a covering of 4 rotations none does."""
    rng = np.random.default_rng(2)
    n = 40
    truth = Rotation.random(n, random_state=2).as_matrix()  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    p = rng.normal(size=(n, 15, 3))
    q = np.exp(rng.uniform(-1, 1, (n, 1, 1))) * np.einsum("nij,nkj->nki", truth, p) + rng.normal(size=(n, 1, 3))
    q += 0.05 * rng.normal(size=q.shape)
    k = 4
    starts = (mj.SO3.covering(k, dtype=jnp.float64), jnp.ones(k), jnp.zeros((k, 3)))
    sol = jax.jit(lambda d: mj.multistart(similarity_cost, starts, d, throw=False, batched=True, chunk_size=64))(
        (jnp.asarray(p), jnp.asarray(q))
    )
    rotation, scale, translation = umeyama(p, q, scale=True)
    fitted_rotation, fitted_scale, fitted_translation = sol.value
    assert np.all(sol.result == optx.RESULTS.successful)
    assert np.all(angle_between(np.asarray(fitted_rotation.as_matrix()), rotation) <= 1e-7)
    np.testing.assert_allclose(np.asarray(fitted_scale), scale, atol=1e-8)
    np.testing.assert_allclose(np.asarray(fitted_translation), translation, atol=1e-7)


# -- other manifolds, maximise -------------------------------------------------------


@pytest.mark.slow
def test_maximise_on_s2_is_the_top_eigenvector():
    """max vᵀAv over S² from S2.covering(6): the top eigenvector (numpy's eigh)."""
    rng = np.random.default_rng(4)
    x = rng.normal(size=(3, 3))
    a = x @ x.T
    sol = mj.multistart(lambda s, a: s.vector @ a @ s.vector, mj.S2.covering(6), jnp.asarray(a), maximise=True)
    eigenvalues, eigenvectors = np.linalg.eigh(a)
    np.testing.assert_allclose(float(sol.stats["value"]), eigenvalues[-1], rtol=1e-12)
    np.testing.assert_allclose(abs(np.asarray(sol.value.vector) @ eigenvectors[:, -1]), 1, atol=1e-12)
    minimised = mj.multistart(lambda s, a: s.vector @ a @ s.vector, mj.S2.covering(6), jnp.asarray(a))
    np.testing.assert_allclose(float(minimised.stats["value"]), eigenvalues[0], rtol=1e-12)


# -- failures, throw -----------------------------------------------------------------


@pytest.fixture(scope="module")
def wahba():
    u, v, w = wahba_problems(1, n_points=6, noise=0.1, seed=11)
    return jnp.asarray(u[0]), jnp.asarray(v[0]), jnp.asarray(w[0])


@pytest.mark.slow
def test_a_nan_start_returns_the_best_of_the_others(wahba):
    solve = jax.jit(lambda starts, d: mj.multistart(wahba_cost, starts, d, throw=False))
    starts = mj.SO3.covering(8, dtype=jnp.float64)
    sol = solve(mj.SO3(starts.wxyz.at[0].set(jnp.nan)), wahba)
    assert sol.result == optx.RESULTS.successful
    expected = wahba_closed_form(*(np.asarray(x) for x in wahba))
    assert angle_between(np.asarray(sol.value.as_matrix()), expected) <= 1e-8
    # Wahba has one minimum: every finite start reaches it, the NaN start does not count.
    assert int(sol.stats["starts_at_best"]) == 7 and int(sol.stats["num_starts"]) == 8
    # No start succeeds: reported, and with throw=True raised like minimise.
    nan_starts = mj.SO3(jnp.full((8, 4), jnp.nan))
    failed = solve(nan_starts, wahba)
    assert failed.result != optx.RESULTS.successful and int(failed.stats["starts_at_best"]) == 0
    with pytest.raises(Exception, match="(?i)nonfinite"):
        mj.multistart(wahba_cost, nan_starts, wahba)
    with pytest.raises(ValueError, match="chunk_size"):
        mj.multistart(wahba_cost, nan_starts, wahba, chunk_size=0)
    with pytest.raises(ValueError, match="leading axis"):
        mj.multistart(wahba_cost, (nan_starts, jnp.zeros(2)), wahba)


# -- derivatives ---------------------------------------------------------------------


@pytest.mark.slow
def test_derivative_through_multistart_matches_the_closed_form(wahba):
    """d(solution)/d(u) through multistart (chunks of 3 of 8 starts, reverse mode) against
    central finite differences of the SVD solution, which is independent of the solver."""
    u, v, w = wahba
    weights = jnp.asarray(np.random.default_rng(1).normal(size=(3, 3)))
    starts = mj.SO3.covering(8, dtype=jnp.float64)

    def through_multistart(u):
        sol = mj.multistart(wahba_cost, starts, (u, v, w), chunk_size=3)
        return jnp.sum(weights * sol.value.as_matrix())

    grad = np.asarray(jax.jit(jax.grad(through_multistart))(u))
    h = 1e-6
    closed = lambda u: float(jnp.sum(weights * wahba_closed_form(u, v, w)))  # noqa: E731
    fd = np.zeros(u.shape)
    for index in np.ndindex(*u.shape):
        step = jnp.zeros(u.shape).at[index].set(h)
        fd[index] = (closed(u + step) - closed(u - step)) / (2 * h)
    np.testing.assert_allclose(grad, fd, atol=1e-7)
