"""mj.covariance against closed forms (the Gauss–Newton matrix of Wahba's problem, the
full Wahba Hessian), a finite-difference Hessian in scipy's rotations, and the spread
of the closed-form estimator over many noise draws."""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.spatial.transform import Rotation
from wahba import wahba_closed_form, wahba_cost, wahba_problems

import manifold_jax as mj


def _skew_gram(v: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Σ wᵢ [vᵢ]ₓᵀ[vᵢ]ₓ = Σ wᵢ (|vᵢ|² I − vᵢvᵢᵀ): JᵀJ of the residuals uᵢ − R exp(J(ω)) vᵢ
    at any R, since ∂/∂ω (uᵢ − R exp(J(ω)) vᵢ) = R [vᵢ]ₓ there."""
    w = np.ones(v.shape[:-1]) if w is None else w
    eye = np.eye(3)
    return np.einsum(
        "...k,...kij->...ij", w, np.sum(v**2, -1)[..., None, None] * eye - v[..., :, None] * v[..., None, :]
    )


def _wahba_hessian(u, v, w, rotation) -> np.ndarray:
    """The full chart Hessian of Σ w|u − R exp(J(ω)) v|² at ω = 0: with a = Rᵀu, the
    second-order term −2Σ w aᵀ(ω × (ω × v)) / 2 gives 2Σ w (a·v) I − Σ w (a vᵀ + v aᵀ)."""
    a = np.einsum("...ji,...kj->...ki", rotation, u)
    dot = np.sum(a * v, axis=-1)
    outer = a[..., :, None] * v[..., None, :]
    return np.einsum("...k,...kij->...ij", w, 2 * dot[..., None, None] * np.eye(3) - outer - np.swapaxes(outer, -1, -2))


N_POINTS = 12


def _residual(rotation, data):
    """(u − R v)/s: whitened for s = σ. One function and one shape for every
    least-squares solve here, so that they share one compilation."""
    u, v, s = data
    return (u - rotation.apply(v)) / s


def _fit(u, v, s=1.0, **kwargs):
    data = (jnp.asarray(u), jnp.asarray(v), jnp.asarray(s, jnp.float64))
    return mj.least_squares(_residual, mj.SO3.identity(), data, **kwargs)


@pytest.mark.slow
def test_gauss_newton_covariance_is_closed_form():
    """least_squares on residuals u − R v: H = JᵀJ = Σ(|v|²I − vvᵀ) exactly, so
    Laplace on whitened residuals is σ²(Σ…)⁻¹, and the residual scale uses the
    SVD solution's residuals, σ̂² = Σ|u − R v|² / (3n − 3)."""
    sigma = 0.05
    u, v, _ = wahba_problems(1, n_points=N_POINTS, noise=sigma, seed=21)
    u, v = u[0], v[0]
    expected = sigma**2 * np.linalg.inv(_skew_gram(v))
    np.testing.assert_allclose(np.asarray(mj.covariance(_fit(u, v, sigma))), expected, rtol=1e-10)

    sol = _fit(u, v)
    np.testing.assert_allclose(np.asarray(mj.covariance(sol, scale=sigma**2)), expected, rtol=1e-10)
    best = wahba_closed_form(u[None], v[None], np.ones((1, len(u))))[0]
    variance = np.sum((u - v @ best.T) ** 2) / (u.size - 3)
    np.testing.assert_allclose(
        np.asarray(mj.covariance(sol, scale="residuals", num_residuals=u.size)),
        variance * np.linalg.inv(_skew_gram(v)),
        rtol=1e-8,
    )


def test_covariance_matches_the_estimators_spread():
    """The covariance says how far the fitted rotation is from the truth, in the body
    frame at the solution: over 4000 noise draws, the closed-form estimates R̂ have
    log(R̂ᵀ R) with the covariance that mj.covariance reports (to sampling error).
    Anisotropic v and a far-from-identity truth make the world-frame alternative
    R Σ Rᵀ differ from it by far more than the tolerance."""
    rng = np.random.default_rng(22)
    v = rng.normal(size=(N_POINTS, 3)) * np.array([3.0, 1.0, 0.3])
    truth = Rotation.from_rotvec([1.0, -1.5, 0.5])
    sigma, draws = 0.02, 4000
    u = truth.apply(v) + sigma * rng.normal(size=(draws, N_POINTS, 3))
    estimates = wahba_closed_form(u, np.broadcast_to(v, u.shape), np.ones(u.shape[:-1]))
    errors = (Rotation.from_matrix(estimates).inv() * truth).as_rotvec()
    sample = np.cov(errors, rowvar=False)

    reported = np.asarray(mj.covariance(_fit(u[0], v, sigma)))
    # Whitened by the reported covariance the sample covariance is ~I, with standard
    # errors ≈ √(2/N) ≈ 0.022 on the diagonal and √(1/N) off it; 5 of them allowed.
    root = np.linalg.cholesky(np.linalg.inv(reported))
    whitened_sample = root.T @ sample @ root
    assert np.abs(whitened_sample - np.eye(3)).max() < 5 * np.sqrt(2 / draws)
    world = truth.as_matrix() @ reported @ truth.as_matrix().T
    root_world = np.linalg.cholesky(np.linalg.inv(world))
    assert np.abs(root_world.T @ sample @ root_world - np.eye(3)).max() > 20 * np.sqrt(2 / draws)


def _finite_difference_hessian(wxyz, translation, p, q, h=1e-4) -> np.ndarray:
    """The Hessian of ξ ↦ f(⟨R·exp(J(ω)), T + t⟩) at 0 by central differences, with the
    chart built from scipy's rotations (right perturbation) and f in numpy."""
    base = Rotation.from_quat(np.roll(wxyz, -1))

    def f(xi):
        rotation = (base * Rotation.from_rotvec(xi[:3])).as_matrix()
        residual = q - (p @ rotation.T + translation + xi[3:])
        return np.sum(np.log1p(np.sum(residual**2, axis=-1)))

    eye = np.eye(6) * h
    hessian = np.empty((6, 6))
    for i in range(6):
        for j in range(6):
            hessian[i, j] = (f(eye[i] + eye[j]) - f(eye[i] - eye[j]) - f(eye[j] - eye[i]) + f(-eye[i] - eye[j])) / (
                4 * h * h
            )
    return hessian


@pytest.mark.slow
def test_laplace_covariance_of_a_jaxlie_maximum_against_finite_differences():
    """A log-likelihood −Σ log(1 + |q − (R p + t)|²) (Cauchy noise), written in jaxlie
    and maximised from a jaxlie.SE3: the covariance with `maximised=True` is the
    inverse of minus its Hessian in this library's chart ⟨R·exp(J(ω)), T + t⟩, by
    finite differences. (Minimisation with the full Hessian: the batch test below.)"""
    jaxlie = pytest.importorskip("jaxlie")
    rng = np.random.default_rng(23)
    p = rng.normal(size=(20, 3))
    truth = Rotation.from_rotvec([0.4, 0.2, -2.0])
    q = truth.apply(p) + np.array([1.0, 2.0, 3.0]) + 0.1 * rng.standard_cauchy(size=(20, 3))

    def log_likelihood(pose, data):
        p, q = data
        return -jnp.sum(jnp.log1p(jnp.sum((q - jax.vmap(pose.apply)(p)) ** 2, axis=-1)))

    sol = mj.maximise(log_likelihood, jaxlie.SE3.identity(), (jnp.asarray(p), jnp.asarray(q)))
    assert type(sol.value) is jaxlie.SE3
    assert sol.stats["max_eigenvalue"] < 0 and sol.stats["grad_norm"] < 1e-9
    wxyz_xyz = np.asarray(sol.value.wxyz_xyz)
    expected = np.linalg.inv(_finite_difference_hessian(wxyz_xyz[:4], wxyz_xyz[4:], p, q))
    np.testing.assert_allclose(
        np.asarray(mj.covariance(sol, maximised=True)), expected, rtol=1e-5, atol=1e-7 * np.abs(expected).max()
    )


@pytest.mark.slow
def test_batch_covariance_is_the_wahba_hessian_inverse():
    """batch_minimise on Σ w|u − R v|² (Newton: the full Hessian), B = 4: Laplace is
    H⁻¹ and the residual scale 2f/(m − 3)·H⁻¹, with H in closed form at the SVD solution."""
    u, v, w = wahba_problems(4, n_points=10, noise=0.05, seed=24, near_pi=1)
    sol = mj.batch_minimise(wahba_cost, mj.SO3.identity((4,)), tuple(jnp.asarray(x) for x in (u, v, w)))
    assert np.all(np.asarray(sol.result == optx.RESULTS.successful))
    best = wahba_closed_form(u, v, w)
    hessian = _wahba_hessian(u, v, w, best)
    laplace = np.asarray(mj.covariance(sol))
    assert laplace.shape == (4, 3, 3)
    np.testing.assert_allclose(laplace, np.linalg.inv(hessian), rtol=1e-8)
    value = np.sum(w * np.sum((u - np.einsum("nij,nkj->nki", best, v)) ** 2, axis=-1), axis=-1)
    m = u.shape[1] * 3
    np.testing.assert_allclose(
        np.asarray(mj.covariance(sol, scale="residuals", num_residuals=m)),
        (2 * value / (m - 3))[:, None, None] * np.linalg.inv(hessian),
        rtol=1e-8,
    )


def test_singular_direction_gets_zero_variance():
    """One vector pair (padded with zero pairs, which add nothing) leaves the rotation
    about v undetermined: H = |v|²I − vvᵀ (Gauss–Newton) is singular along v in the
    body frame, and Σ is its pseudo-inverse. The solve is successful (a flat direction
    without slope is a minimum), to the solver's tolerance: a Newton step ≤ 1e-10, so
    |g| ≤ λ_max · 1e-10 with λ_max = 2.17 here."""
    v = np.zeros((N_POINTS, 3))
    v[0] = [0.3, -1.2, 0.8]
    u = Rotation.from_rotvec([0.5, 0.1, 1.0]).apply(v) * 1.1
    sol = _fit(u, v)
    assert sol.stats["grad_norm"] < 2.17e-10 * 2
    sigma = np.asarray(mj.covariance(sol))
    assert np.all(np.isfinite(sigma))
    np.testing.assert_allclose(sigma, np.linalg.pinv(_skew_gram(v[:1])), rtol=0, atol=1e-10)
    np.testing.assert_allclose(sigma @ v[0], 0, atol=1e-10)


def test_bad_arguments_are_refused():
    u, v, _ = wahba_problems(1, n_points=N_POINTS, seed=25)
    sol = _fit(u[0], v[0])
    with pytest.raises(ValueError, match="num_residuals"):
        mj.covariance(sol, scale="residuals")
    with pytest.raises(ValueError, match="degrees of freedom"):
        mj.covariance(sol, scale="residuals", num_residuals=3)
    with pytest.raises(ValueError, match="scale"):
        mj.covariance(sol, scale="fisher")  # pyright: ignore[reportArgumentType]  # a wrong scale on purpose


def _many_rotations_cost(rotations, data):
    """200 independent Wahba problems summed: one objective of tangent dimension 600,
    which `mj.minimise` solves on the operator path (no dense Hessian kept)."""
    u, v = data
    return jnp.sum((u - rotations[:, None].apply(v)) ** 2)


@pytest.mark.slow
def test_covariance_of_an_operator_path_solution():
    """Above the operator threshold the solution has no sol.stats['hessian']: the error
    says to pass fn and args, and with them Σ is the pseudo-inverse of the closed-form
    Hessian, block-diagonal with each problem's full Wahba Hessian at the SVD optimum."""
    u, v, w = wahba_problems(200, n_points=6, noise=0.05, seed=23)
    data = (jnp.asarray(u), jnp.asarray(v))
    sol = mj.minimise(_many_rotations_cost, mj.SO3.identity((200,)), data)
    assert sol.result == optx.RESULTS.successful and "hessian" not in sol.stats
    with pytest.raises(ValueError, match="fn=fn, args=args"):
        mj.covariance(sol)
    sigma = mj.covariance(sol, fn=_many_rotations_cost, args=data)
    best = wahba_closed_form(u, v, np.ones(u.shape[:2]))
    blocks = _wahba_hessian(u, v, np.ones(u.shape[:2]), best)
    expected = np.zeros((600, 600))
    for k in range(200):
        expected[3 * k : 3 * k + 3, 3 * k : 3 * k + 3] = np.linalg.inv(blocks[k])
    np.testing.assert_allclose(np.asarray(sigma), expected, atol=1e-8 * np.max(np.abs(expected)))
