"""The solvers on SE3, S2, Line3 and a product manifold, against closed forms: the top
eigenvector, PCA, Kabsch/Umeyama (tests/wahba.py, NumPy SVD), and a pose known by
construction."""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.spatial.transform import Rotation
from wahba import angle_between, pca_line, umeyama

import manifold_jax as mj

N_PROBLEMS = 100


def _solver_tolerance(*arrays) -> np.ndarray:
    """How far a solution may be from the closed form, per problem: ten times the
    solvers' default termination test on the last step, atol + rtol·max|y| with
    atol = rtol = 1e-10 in float64 (`max|y|` over the arrays of the solution)."""
    largest = np.max([np.abs(np.asarray(x)).reshape(len(x), -1).max(axis=-1) for x in arrays], axis=0)
    return 10 * 1e-10 * (1 + largest)


def _solve_all(solve, *data):
    """Solve every problem at once: jit over vmap, with throw=False inside `solve`."""
    sol = jax.jit(jax.vmap(solve))(*[jnp.asarray(x) for x in data])
    assert np.all(np.asarray(sol.result == optx.RESULTS.successful))
    return sol


# -- S²: the Rayleigh quotient --------------------------------------------------------


@pytest.mark.slow
def test_rayleigh_quotient_gives_top_eigenvector():
    """max vᵀAv over S² is the top eigenvector. The other critical points, the other
    eigenvectors, are a saddle and a minimum: starts exactly there test the safeguard."""
    rng = np.random.default_rng(0)
    eigenvalues = np.sort(rng.normal(size=(N_PROBLEMS, 3)), axis=-1) + np.array([0.0, 0.5, 1.0])
    basis = Rotation.random(N_PROBLEMS, random_state=1).as_matrix()  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    matrices = np.einsum("nij,nj,nkj->nik", basis, eigenvalues, basis)
    starts = rng.normal(size=(N_PROBLEMS, 3))
    starts[:10] = basis[:10, :, 1]  # the saddle
    starts[10:20] = basis[10:20, :, 0]  # the minimum
    quotient = lambda v, a: v.vector @ a @ v.vector

    def solve(start, a):
        return mj.maximise(quotient, mj.S2.from_vector(start), a, throw=False)

    sol = _solve_all(solve, starts, matrices)
    _, eigenvectors = np.linalg.eigh(matrices)
    # sin of the angle to the top eigenvector (either sign): 1 − |cos| would hide errors.
    angle = np.linalg.norm(np.cross(np.asarray(sol.value.vector), eigenvectors[:, :, 2]), axis=-1)
    assert np.all(angle <= _solver_tolerance(sol.value.rotation.wxyz))
    np.testing.assert_allclose(sol.stats["value"], eigenvalues[:, 2], atol=1e-12)
    assert np.all(np.asarray(sol.stats["max_eigenvalue"]) < 0)  # a strict maximum


# -- Line3: orthogonal regression -----------------------------------------------------


@pytest.mark.slow
def test_line_fit_is_pca():
    """The line minimising Σ (perpendicular distance)² passes through the centroid along
    the top principal direction; from random starting lines, by Levenberg–Marquardt on
    the perpendicular displacements."""
    rng = np.random.default_rng(2)
    n_points = 30
    centre, direction = rng.normal(size=(N_PROBLEMS, 1, 3)) * 3, rng.normal(size=(N_PROBLEMS, 1, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    along = rng.normal(size=(N_PROBLEMS, n_points, 1)) * 3
    points = centre + along * direction + 0.1 * rng.normal(size=(N_PROBLEMS, n_points, 3))
    start_point, start_direction = rng.normal(size=(N_PROBLEMS, 3)), rng.normal(size=(N_PROBLEMS, 3))

    def solve(p, d, data):
        line = mj.Line3.from_point_direction(p, d)
        return mj.least_squares(lambda y, x: y.displacement(x), line, data, throw=False)

    sol = _solve_all(solve, start_point, start_direction, points)
    centroid, principal = pca_line(points)
    # The PCA line: through the centroid, along the principal direction (either sign).
    tolerance = _solver_tolerance(sol.value.a, sol.value.b)
    angle = np.linalg.norm(np.cross(np.asarray(sol.value.direction), principal), axis=-1)
    assert np.all(angle <= tolerance)
    assert np.all(np.asarray(sol.value.distance(centroid)) <= tolerance)


# -- SE(3): registration and camera pose ---------------------------------------------


@pytest.mark.slow
def test_registration_is_kabsch():
    """Point-to-point registration from the identity by safeguarded Newton, uniform
    random true rotations, noisy correspondences: the Kabsch solution. (From the
    identity the pure Newton step would often stop at a saddle: docs/design.md, fact 1.)"""
    rng = np.random.default_rng(3)
    truth = Rotation.random(N_PROBLEMS, random_state=4).as_matrix()  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    source = rng.normal(size=(N_PROBLEMS, 20, 3))
    target = np.einsum("nij,nkj->nki", truth, source) + rng.normal(size=(N_PROBLEMS, 1, 3)) * 5
    target += 0.05 * rng.normal(size=target.shape)

    def cost(pose, data):
        p, q = data
        return jnp.sum((pose.apply(p) - q) ** 2)

    sol = _solve_all(lambda p, q: mj.minimise(cost, mj.SE3.identity(), (p, q), throw=False), source, target)
    rotation, _, translation = umeyama(source, target)
    tolerance = _solver_tolerance(sol.value.translation)
    assert np.all(angle_between(np.asarray(sol.value.rotation.as_matrix()), rotation) <= tolerance)
    assert np.all(np.abs(np.asarray(sol.value.translation) - translation).max(axis=-1) <= tolerance)
    assert np.all(np.asarray(sol.stats["min_eigenvalue"]) > 0)  # a minimum, not a saddle


@pytest.mark.slow
def test_camera_pose_from_exact_projections():
    """The paper's motivating problem: a camera pose from known 3-D points and their
    exact pinhole images, from a start 0.2 rad and 0.3 units off. The true pose is a
    zero-residual solution, so it must be recovered to rounding."""
    rng = np.random.default_rng(5)
    truth = Rotation.random(N_PROBLEMS, random_state=6).as_matrix()  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    truth_translation = rng.normal(size=(N_PROBLEMS, 3))
    in_camera = np.concatenate(
        [rng.uniform(-2, 2, size=(N_PROBLEMS, 12, 2)), rng.uniform(4, 8, size=(N_PROBLEMS, 12, 1))], axis=-1
    )
    world = np.einsum("nji,nkj->nki", truth, in_camera - truth_translation[:, None])  # Rᵀ(X − t)
    images = in_camera[..., :2] / in_camera[..., 2:]
    axes = rng.normal(size=(N_PROBLEMS, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    start_rotation = truth @ Rotation.from_rotvec(0.2 * axes).as_matrix()
    offsets = rng.normal(size=(N_PROBLEMS, 3))
    start_translation = truth_translation + 0.3 * offsets / np.linalg.norm(offsets, axis=-1, keepdims=True)

    def reprojection(pose, data):
        points, observed = data
        camera = pose.apply(points)
        return camera[:, :2] / camera[:, 2:] - observed

    def solve(rotation, translation, points, observed):
        start = mj.SE3(mj.SO3.from_matrix(rotation), translation)
        return mj.least_squares(reprojection, start, (points, observed), throw=False)

    sol = _solve_all(solve, start_rotation, start_translation, world, images)
    tolerance = _solver_tolerance(sol.value.translation)
    assert np.all(angle_between(np.asarray(sol.value.rotation.as_matrix()), truth) <= tolerance)
    assert np.all(np.abs(np.asarray(sol.value.translation) - truth_translation).max(axis=-1) <= tolerance)


# -- a product: similarity transform --------------------------------------------------


@pytest.mark.slow
def test_similarity_fit_over_product_is_umeyama():
    """min Σ|q − (e^σ R p + t)|² over the product (SO3, σ, t) of a rotation, a log-scale
    (a 0-d array) and a translation, from the identity: Umeyama's closed form."""
    rng = np.random.default_rng(7)
    truth = Rotation.random(N_PROBLEMS, random_state=8).as_matrix()  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    scale = np.exp(rng.uniform(-1, 1, size=N_PROBLEMS))
    source = rng.normal(size=(N_PROBLEMS, 15, 3))
    target = scale[:, None, None] * np.einsum("nij,nkj->nki", truth, source) + rng.normal(size=(N_PROBLEMS, 1, 3))
    target += 0.05 * rng.normal(size=target.shape)

    def residual(y, data):
        rotation, log_scale, translation = y
        p, q = data
        return jnp.exp(log_scale) * rotation.apply(p) + translation - q

    def solve(p, q):
        start = (mj.SO3.identity(), jnp.zeros(()), jnp.zeros(3))
        return mj.least_squares(residual, start, (p, q), throw=False)

    sol = _solve_all(solve, source, target)
    rotation, s, translation = umeyama(source, target, scale=True)
    fitted_rotation, fitted_log_scale, fitted_translation = sol.value
    tolerance = _solver_tolerance(fitted_log_scale[:, None], fitted_translation)
    assert np.all(angle_between(np.asarray(fitted_rotation.as_matrix()), rotation) <= tolerance)
    assert np.all(np.abs(np.asarray(fitted_log_scale) - np.log(s)) <= tolerance)
    assert np.all(np.abs(np.asarray(fitted_translation) - translation).max(axis=-1) <= tolerance)
