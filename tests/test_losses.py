"""Robust losses (`mj.losses`), the corrected Gauss–Newton model, robust solves and
graduated non-convexity.

Oracles: finite differences of ρ and of the solves, the exact chart gradient of the
scalar robust cost, Ceres' corrector written out independently (α and the scaled
residual and Jacobian), scipy's `least_squares` with its Huber and Cauchy losses, and
the known true rotations of seeded outlier sets.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
import scipy.optimize
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation
from wahba import angle_between

import manifold_jax as mj
from manifold_jax._solver._chart import residual_jacobian_aux
from manifold_jax._solver._least_squares import _gauss_newton_model
from manifold_jax._solver._robust import TruncatedQuadraticSurrogate

L = mj.losses
ONE_DEGREE = np.pi / 180


def _losses(scale):
    return [
        L.Huber(scale),
        L.Cauchy(scale),
        L.GemanMcClure(scale),
        L.TruncatedQuadratic(scale),
        TruncatedQuadraticSurrogate(scale, 0.3),
        TruncatedQuadraticSurrogate(scale, 5.0),
    ]


def _kinks(loss):
    """Where ρ is not twice differentiable (no finite-difference test there)."""
    if isinstance(loss, TruncatedQuadraticSurrogate):
        c2, mu = loss.threshold**2, loss.mu
        return [mu / (mu + 1) * c2, (mu + 1) / mu * c2]
    if isinstance(loss, (L.Huber, L.TruncatedQuadratic)):
        return [(loss.a if isinstance(loss, L.Huber) else loss.threshold) ** 2]
    return []


@settings(max_examples=30, deadline=None)
@given(s=st.floats(1e-3, 20.0), scale=st.floats(0.1, 3.0))
def test_derivatives_match_finite_differences(s, scale):
    h = 1e-4 * max(s, 1e-2)
    for loss in _losses(scale):
        if any(abs(s - k) < 3 * h for k in _kinks(loss)):
            continue
        points = jnp.array([s - h, s, s + h])
        rho = np.asarray(loss.value(points))
        first = (rho[2] - rho[0]) / (2 * h)
        second = (rho[2] - 2 * rho[1] + rho[0]) / h**2
        name = type(loss).__name__
        np.testing.assert_allclose(loss.first_derivative(jnp.asarray(s)), first, rtol=1e-6, atol=1e-9, err_msg=name)
        np.testing.assert_allclose(loss.second_derivative(jnp.asarray(s)), second, rtol=1e-3, atol=1e-5, err_msg=name)


@pytest.mark.parametrize("loss", _losses(0.7)[:4], ids=lambda x: type(x).__name__)
def test_losses_are_least_squares_near_zero(loss):
    # ρ(0) = 0 and ρ'(0) = 1, Ceres' convention: small residuals are plain least squares.
    assert float(loss(jnp.asarray(0.0))) == 0.0
    assert float(loss.first_derivative(jnp.asarray(0.0))) == 1.0
    # The derivative of ρ through autodiff (the adjoint's path) is finite at s = 0.
    assert np.isfinite(jax.grad(lambda s: loss(s))(jnp.asarray(0.0)))


def test_surrogate_limits():
    # GNC-TLS: ρ_μ → the truncated quadratic as μ → ∞, → 2c̄√(μ s) (convex in r) as μ → 0.
    s = jnp.linspace(0.0, 3.0, 31)
    c = 0.8
    np.testing.assert_allclose(TruncatedQuadraticSurrogate(c, 1e8)(s), L.TruncatedQuadratic(c)(s), atol=1e-3)
    mu = 1e-8
    np.testing.assert_allclose(
        TruncatedQuadraticSurrogate(c, mu)(s[1:]) / np.sqrt(mu), 2 * c * np.sqrt(s[1:]), rtol=1e-3
    )


# -- the corrected Gauss–Newton model ---------------------------------------------------


class _Convex(L.AbstractLoss):
    """ρ(s) = s + s²/4: ρ'' > 0, the one case where Ceres applies the α correction."""

    def value(self, s):
        return s + 0.25 * s**2

    def first_derivative(self, s):
        return 1 + 0.5 * s

    def second_derivative(self, s):
        return jnp.full_like(s, 0.5)


def _pose_residual(pose, data):
    """Blocks of size 3 (point residuals) and of size 1 (a 1-D leaf), in one pytree."""
    x, y, z = data
    return {"points": pose.apply(x) - y, "scalars": pose.apply(x)[:, 2] - z}, None


def _ceres_corrected_model(residual, jacobian, rho, sizes):
    """Ceres' Corrector (internal/ceres/corrector.cc) block by block, in NumPy."""
    r_all, j_all = np.asarray(residual), np.asarray(jacobian)
    grad, hessian, start = 0, 0, 0
    for count, size in sizes:
        for _ in range(count):
            r, jac = r_all[start : start + size], j_all[start : start + size]
            start += size
            sq = r @ r
            rho0, rho1, rho2 = (float(f(jnp.asarray(sq))) for f in rho)
            if sq == 0 or rho2 <= 0:
                r_tilde, j_tilde = np.sqrt(rho1) * r, np.sqrt(rho1) * jac
            else:
                alpha = 1 - np.sqrt(1 + 2 * sq * rho2 / rho1)
                r_tilde = np.sqrt(rho1) / (1 - alpha) * r
                j_tilde = np.sqrt(rho1) * (jac - alpha / sq * np.outer(r, r @ jac))
            grad = grad + j_tilde.T @ r_tilde
            hessian = hessian + j_tilde.T @ j_tilde
    return grad, hessian


@pytest.mark.slow
@pytest.mark.parametrize(
    "loss",
    [L.Huber(0.3), L.Cauchy(0.3), L.GemanMcClure(0.3), L.TruncatedQuadratic(0.6), _Convex()],
    ids=lambda x: type(x).__name__,
)
def test_corrected_model(loss):
    rng = np.random.default_rng(3)
    pose = mj.SE3.random(jax.random.key(4), dtype=jnp.float64)
    x = jnp.asarray(rng.normal(size=(12, 3)))
    y = pose.apply(x) + jnp.asarray(rng.normal(scale=0.4, size=(12, 3)))
    z = pose.apply(x)[:, 2] + jnp.asarray(rng.normal(scale=0.4, size=12))
    start = mj.retract(pose, jnp.asarray(rng.normal(scale=0.1, size=6)))
    data = (x, y, z)
    f, g, H, _ = jax.jit(_gauss_newton_model, static_argnums=0)(_pose_residual, start, data, loss)

    # f and g: the value and the exact chart gradient of ½Σρ(|rᵢ|²).
    cost = lambda p, d: L.robust_cost(loss, _pose_residual(p, d)[0])  # noqa: E731
    f_exact, g_exact, _ = jax.jit(mj.value_grad_hessian, static_argnums=0)(cost, start, data)
    np.testing.assert_allclose(f, f_exact, rtol=1e-12)
    np.testing.assert_allclose(g, g_exact, rtol=1e-10, atol=1e-12)

    # H: Ceres' J̃ᵀJ̃; g once more as J̃ᵀr̃. Leaves in jax.tree.leaves order: "points"
    # (12 blocks of 3), then "scalars" (12 blocks of 1).
    r, J, _ = jax.jit(residual_jacobian_aux, static_argnums=0)(_pose_residual, start, data)
    rho = (loss.value, loss.first_derivative, loss.second_derivative)
    g_ceres, H_ceres = _ceres_corrected_model(r, J, rho, [(12, 3), (12, 1)])
    np.testing.assert_allclose(g, g_ceres, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(H, H_ceres, rtol=1e-10, atol=1e-12)


# -- robust solves ----------------------------------------------------------------------


def _outlier_wahba(n, fraction, seed, pairs=20, noise=0.01):
    """Unit v, u = R v + noise, the first `fraction` of the u replaced by random unit
    vectors (benchmarks/robust.py's problems)."""
    rng = np.random.default_rng(seed)
    truth = Rotation.random(n, random_state=seed).as_matrix()  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    v = rng.normal(size=(n, pairs, 3))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    u = np.einsum("nij,npj->npi", truth, v) + noise * rng.normal(size=(n, pairs, 3))
    count = int(round(fraction * pairs))
    junk = rng.normal(size=(n, count, 3))
    u[:, :count] = junk / np.linalg.norm(junk, axis=-1, keepdims=True)
    return u, v, truth


def _residual(r, data):
    u, v = data
    return u - r.apply(v)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("kind", "solver"), [("huber", None), ("cauchy", mj.Newton())], ids=["LM-huber", "Newton-cauchy"]
)
def test_matches_scipy_robust_least_squares(kind, solver):
    # scipy's loss on residual z with f_scale a is a²ρ(z²/a²): Ceres' Huber(a) and
    # Cauchy(a) on blocks of size 1, here the flattened residual of shape (60,).
    u, v, truth = _outlier_wahba(1, 0.2, seed=5)
    u, v = u[0], v[0]
    a = 0.1
    flat = lambda r, d: _residual(r, d).ravel()  # noqa: E731
    loss = L.Huber(a) if kind == "huber" else L.Cauchy(a)
    start = mj.SO3.from_matrix(jnp.asarray(truth[0]))
    solve = jax.jit(lambda d: mj.least_squares(flat, start, d, loss=loss, solver=solver))
    sol = solve((jnp.asarray(u), jnp.asarray(v)))

    def scipy_residual(phi):
        return (u - Rotation.from_rotvec(phi).apply(v)).ravel()

    reference = scipy.optimize.least_squares(
        scipy_residual,
        Rotation.from_matrix(truth[0]).as_rotvec(),
        loss=kind,
        f_scale=a,
        xtol=1e-15,
        ftol=1e-15,
        gtol=1e-15,
    )
    assert angle_between(sol.value.as_matrix(), Rotation.from_rotvec(reference.x).as_matrix()) < 1e-7
    np.testing.assert_allclose(sol.stats["value"], reference.cost, rtol=1e-9)


@pytest.mark.slow
def test_graduated_recovers_the_truth_under_vmap_and_jit():
    # Seeded outlier sets (20 pairs, noise 0.01), every fit from the identity: 100
    # problems with 20 % outliers and 100 with 50 %. A local Geman–McClure solve from
    # the identity with a = 0.1 (inliers' |r| ≈ 0.02) sees every pair as an outlier.
    u20, v20, t20 = _outlier_wahba(100, 0.2, seed=21)
    u50, v50, t50 = _outlier_wahba(100, 0.5, seed=22)
    data = (jnp.asarray(np.concatenate([u20, u50])), jnp.asarray(np.concatenate([v20, v50])))
    truth = np.concatenate([t20, t50])
    identity = mj.SO3.identity(dtype=jnp.float64)
    rates = {}
    for loss in [L.GemanMcClure(0.1), L.TruncatedQuadratic(0.1)]:
        solve = jax.jit(
            jax.vmap(lambda d: mj.least_squares(_residual, identity, d, loss=loss, graduated=True, throw=False))
        )
        sol = solve(data)
        within = angle_between(sol.value.as_matrix(), truth) < ONE_DEGREE
        rates[type(loss).__name__] = (within[:100].mean(), within[100:].mean())
        assert np.all(np.asarray(sol.result._value) == optx.RESULTS.successful._value)
        assert np.all(np.asarray(sol.stats["gnc_stages"]) >= 1)
    for name, (rate20, rate50) in rates.items():
        assert rate20 >= 0.99, (name, rates)
        assert rate50 >= 0.98, (name, rates)


@pytest.mark.slow
def test_derivative_through_a_robust_solve():
    # d(fitted rotation)/d(u) by the implicit adjoint of the final solve (LM with the
    # loss), against central differences of the whole graduated solve, stages included.
    u, v, truth = _outlier_wahba(1, 0.3, seed=8, pairs=12)
    u, v = jnp.asarray(u[0]), jnp.asarray(v[0])
    loss = L.GemanMcClure(0.2)
    start, graduated = mj.SO3.identity(dtype=jnp.float64), True
    probe = jnp.asarray(np.random.default_rng(9).normal(size=(3, 3)))

    solve = jax.jit(
        lambda u: mj.least_squares(_residual, start, (u, v), loss=loss, graduated=graduated).value.as_matrix()
    )
    fitted = lambda u: jnp.sum(probe * solve(u))  # noqa: E731
    assert angle_between(solve(u), truth[0]) < 0.05
    grad = jax.grad(fitted)(u)
    direction = jnp.asarray(np.random.default_rng(10).normal(size=u.shape))
    h = 1e-5
    numeric = (fitted(u + h * direction) - fitted(u - h * direction)) / (2 * h)
    np.testing.assert_allclose(jnp.sum(grad * direction), numeric, rtol=1e-5, atol=1e-8)


def test_refusals():
    u, v, _ = _outlier_wahba(1, 0.2, seed=1)
    data = (jnp.asarray(u[0]), jnp.asarray(v[0]))
    identity = mj.SO3.identity(dtype=jnp.float64)
    with pytest.raises(ValueError, match="graduated"):
        mj.least_squares(_residual, identity, data, loss=L.Huber(0.1), graduated=True)
    with pytest.raises(TypeError, match="loss"):
        mj.least_squares(_residual, identity, data, loss=L.Huber(0.1), solver=optx.LevenbergMarquardt(1e-8, 1e-8))
