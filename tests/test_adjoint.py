"""Derivatives of solutions (the chart ImplicitAdjoint) against the derivative of the
closed-form SVD solution and against finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from wahba import wahba_closed_form, wahba_cost, wahba_problems

import manifold_jax as mj


def _fitted_matrix(u, v, w, solver=None, adjoint=None):
    sol = mj.minimise(wahba_cost, mj.SO3.identity(dtype=u.dtype), (u, v, w), solver=solver, adjoint=adjoint)
    return sol.value.as_matrix()


@pytest.fixture(scope="module")
def problem():
    u, v, w = wahba_problems(1, n_points=6, noise=0.1, seed=11)
    return jnp.asarray(u[0]), jnp.asarray(v[0]), jnp.asarray(w[0])


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["jacfwd", "jacrev"])
def test_solution_derivative_matches_closed_form(problem, mode):
    u, v, w = problem
    jac = getattr(jax, mode)
    ours = jac(_fitted_matrix, argnums=(0, 1, 2))(u, v, w)
    expected = jax.jacfwd(wahba_closed_form, argnums=(0, 1, 2))(u, v, w)
    for a, b in zip(ours, expected):
        np.testing.assert_allclose(a, b, atol=1e-9)


@pytest.mark.slow
def test_solution_derivative_matches_finite_differences(problem):
    u, v, w = problem
    direction = jax.tree.map(lambda x: jnp.asarray(np.random.default_rng(12).normal(size=x.shape)), (u, v, w))
    h = 1e-6
    plus = _fitted_matrix(*jax.tree.map(lambda x, d: x + h * d, (u, v, w), direction))
    minus = _fitted_matrix(*jax.tree.map(lambda x, d: x - h * d, (u, v, w), direction))
    _, tangent = jax.jvp(_fitted_matrix, (u, v, w), direction)
    np.testing.assert_allclose(tangent, (plus - minus) / (2 * h), atol=1e-7)


@pytest.mark.slow
def test_derivative_through_a_vmapped_solve():
    u, v, w = (jnp.asarray(x) for x in wahba_problems(6, n_points=8, noise=0.05, seed=13))
    loss = lambda u: jnp.sum(jax.vmap(_fitted_matrix)(u, v, w) ** 3)
    oracle = lambda u: jnp.sum(jax.vmap(wahba_closed_form)(u, v, w) ** 3)
    np.testing.assert_allclose(jax.grad(loss)(u), jax.grad(oracle)(u), atol=1e-9)
    np.testing.assert_allclose(jax.jacfwd(loss)(u), jax.grad(oracle)(u), atol=1e-9)


@pytest.mark.slow
def test_least_squares_derivative(problem):
    u, v, w = problem

    def fitted(u):
        residual = lambda r, d: jnp.sqrt(d[2])[:, None] * (d[0] - r.apply(d[1]))
        return mj.least_squares(residual, mj.SO3.identity(dtype=u.dtype), (u, v, w)).value.as_matrix()

    np.testing.assert_allclose(jax.jacrev(fitted)(u), jax.jacfwd(wahba_closed_form)(u, v, w), atol=1e-9)


@pytest.mark.slow
def test_derivative_with_respect_to_closed_over_data(problem):
    u, v, w = problem

    def fitted(scale):
        cost = lambda r, _: wahba_cost(r, (scale * u, v, w))  # u enters by closure, not args
        return mj.minimise(cost, mj.SO3.identity(dtype=u.dtype)).value.as_matrix()

    expected = jax.jacfwd(lambda s: wahba_closed_form(s * u + 0 * u, v, w))(1.0)
    np.testing.assert_allclose(jax.jacfwd(fitted)(1.0), expected, atol=1e-9)


@pytest.mark.slow
def test_differentiating_through_the_iterations_agrees(problem):
    """RecursiveCheckpointAdjoint backpropagates through every solver step; it is slower
    but independent of the implicit function theorem, so it checks it."""
    u, v, w = problem
    unrolled = jax.jacrev(lambda u: _fitted_matrix(u, v, w, adjoint=optx.RecursiveCheckpointAdjoint()))(u)
    np.testing.assert_allclose(unrolled, jax.jacfwd(wahba_closed_form)(u, v, w), atol=1e-8)


@pytest.mark.slow
def test_optimistix_ambient_adjoint_would_be_wrong(problem):
    """Why this adjoint exists (docs/design.md, fact 2): optimistix's differentiates
    grad_q f = 0, which does not hold at the optimum on the sphere of unit quaternions."""
    u, v, w = problem

    def fitted_ambient(u):
        sol = optx.minimise(
            wahba_cost, mj.Newton(), mj.SO3.identity(dtype=u.dtype), (u, v, w), adjoint=optx.ImplicitAdjoint()
        )
        return sol.value.as_matrix()

    ambient = jax.jacfwd(fitted_ambient)(u)
    expected = jax.jacfwd(wahba_closed_form)(u, v, w)
    relative_error = np.linalg.norm(ambient - expected) / np.linalg.norm(expected)
    assert not relative_error < 1e-3  # wrong (or NaN), where ours agrees to 1e-9 above


def _kabsch(p, q):
    """The closed-form registration (Umeyama): argmin over (R, t) of Σ|R p + t − q|²."""
    pc, qc = p.mean(0), q.mean(0)
    left, _, right = jnp.linalg.svd((q - qc).T @ (p - pc))
    rotation = left @ jnp.diag(jnp.array([1.0, 1.0, jnp.linalg.det(left @ right)])) @ right
    return rotation, qc - rotation @ pc


@pytest.mark.slow
@pytest.mark.parametrize("solve", ["minimise", "least_squares"])
def test_differentiating_through_the_iterations_past_rotations(solve):
    """The same for SE(3), against the closed-form registration. Newton's 6×6 model
    is factored or diagonalised by Jacobi sweeps (a `while_loop`, which reverse mode
    cannot pass without the eigendecomposition's own derivative rule); LM's damped
    system is solved through a Cholesky factor."""
    rng = np.random.default_rng(21)
    p = jnp.asarray(rng.normal(size=(12, 3)))
    angle = jnp.asarray(rng.normal(size=3) * 0.3)
    q = mj.SO3.exp(angle).apply(p) + jnp.asarray([0.3, -0.2, 0.1]) + 0.05 * jnp.asarray(rng.normal(size=(12, 3)))
    residuals = lambda pose, a: pose.apply(a[0]) - a[1]

    def fitted(q):
        if solve == "minimise":
            cost = lambda pose, a: 0.5 * jnp.sum(residuals(pose, a) ** 2)
            sol = mj.minimise(cost, mj.SE3.identity(), (p, q), adjoint=optx.RecursiveCheckpointAdjoint())
        else:
            sol = mj.least_squares(residuals, mj.SE3.identity(), (p, q), adjoint=optx.RecursiveCheckpointAdjoint())
        return sol.value.rotation.as_matrix(), sol.value.translation

    ours = jax.jacrev(fitted)(q)
    expected = jax.jacfwd(lambda q: _kabsch(p, q))(q)
    for a, b in zip(ours, expected):
        assert np.all(np.isfinite(a))
        np.testing.assert_allclose(a, b, atol=1e-8)
