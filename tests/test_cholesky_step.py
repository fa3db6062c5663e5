"""The dense step read off a Cholesky factor (`CholeskyModel`) against numpy's
eigendecomposition and solve, the batch-level choice between it and the spectrum
(`cheap_unless`), and whole solves with and without it.

The factor is trusted only where it can prove what the spectrum would say: H positive
definite with no flat direction. The property tests hunt for a matrix where it claims
that wrongly (numpy's eigenvalues say otherwise), or where its bounds on cond(H) miss
numpy's condition number, or its Newton step is not numpy's solve."""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from hypothesis import given, settings, strategies as st

import manifold_jax as mj
import manifold_jax._solver._dense_step as dense_step
from manifold_jax._solver._batching import cheap_unless
from manifold_jax._solver._cholesky import cholesky, inverse_diagonal
from manifold_jax._solver._trust_region import _FACTOR_MARGIN, FLAT_CURVATURE, model_factor

SETTINGS = settings(max_examples=60, deadline=None, derandomize=True)


def _matrix(seed: int, n: int, log_condition: float, negative: int):
    """A symmetric n×n matrix with eigenvalues spread over 10^log_condition, the
    `negative` smallest of them negated, in a random basis; and a gradient."""
    rng = np.random.default_rng(seed)
    basis, _ = np.linalg.qr(rng.standard_normal((n, n)))
    eigenvalues = np.logspace(0, log_condition, n) * rng.uniform(0.5, 2)
    eigenvalues[:negative] *= -1
    hessian = (basis * eigenvalues) @ basis.T
    return 0.5 * (hessian + hessian.T), rng.standard_normal(n) * 10 ** rng.uniform(-3, 3)


@pytest.mark.slow
@SETTINGS
@given(
    seed=st.integers(0, 2**16),
    n=st.integers(4, 8),
    log_condition=st.floats(0, 17),
    negative=st.sampled_from([0, 0, 0, 1, 2]),
    scale=st.sampled_from([1e-150, 1e-8, 1.0, 1e8, 1e150]),
    single=st.booleans(),
)
def test_factor_claims_only_what_the_spectrum_says(seed, n, log_condition, negative, scale, single):
    hessian, grad = _matrix(seed, n, log_condition, negative)
    hessian, grad = hessian * scale, grad * scale
    dtype = np.float32 if single else np.float64
    if single and not (1e-30 < scale < 1e30):
        return  # not representable in float32
    h, g = hessian.astype(dtype), grad.astype(dtype)
    model = model_factor(jnp.asarray(g), jnp.asarray(h))
    eps = np.finfo(dtype).eps
    eigenvalues = np.linalg.eigvalsh(h.astype(np.float64))
    condition = eigenvalues[-1] / eigenvalues[0] if eigenvalues[0] > 0 else np.inf
    if not model.usable:
        # It may refuse only what is near the flat level: positive definite matrices
        # well inside the margin must be taken (or the fast route would never run).
        assert not (eigenvalues[0] > 0 and condition * n**2 * _FACTOR_MARGIN * n * eps < 0.25)
        return
    # Where it is usable, the spectrum has no flat and no negative eigenvalue ...
    assert eigenvalues[0] > FLAT_CURVATURE * n * eps * eigenvalues[-1]
    # ... its bounds hold numpy's condition number (to the rounding of both) ...
    slack = 1e3 * n * eps * condition
    lowest, highest = float(model.condition_bounds()[0]), float(model.condition_bounds()[1])
    assert lowest <= condition * (1 + slack) and condition <= highest * (1 + slack)
    # ... and the Newton step is numpy's solve, to the forward error cond·eps allows.
    expected = np.linalg.solve(h.astype(np.float64), -g.astype(np.float64))
    error = np.linalg.norm(np.asarray(model.newton_step(), np.float64) - expected) / np.linalg.norm(expected)
    assert error <= 1e3 * n * eps * condition + 1e2 * n * eps


@pytest.mark.parametrize("n", [4, 6, 7, 8])
def test_cholesky_against_numpy(n):
    rng = np.random.default_rng(n)
    a = rng.standard_normal((n, n))
    matrix = a @ a.T + 0.1 * np.eye(n)
    lower, exists = cholesky(jnp.asarray(matrix))
    assert bool(exists)
    np.testing.assert_allclose(np.asarray(lower), np.linalg.cholesky(matrix), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(inverse_diagonal(lower)), np.diag(np.linalg.inv(matrix)), rtol=1e-9)
    indefinite = matrix - (np.linalg.eigvalsh(matrix)[0] + 1) * np.eye(n)  # smallest eigenvalue −1
    lower, exists = cholesky(jnp.asarray(indefinite))
    assert not bool(exists)
    assert np.all(np.isfinite(np.asarray(lower)))  # failed pivots replaced, nothing NaN


def _cheap(operands):
    x, threshold = operands
    return x[0] < threshold, 2 * x


def _fallback(operands):
    x, _ = operands
    return 2 * x + 1000


@pytest.mark.parametrize("batch", [1, 5, 37, 64])
def test_cheap_unless_selects_per_problem(batch):
    rng = np.random.default_rng(batch)
    x = jnp.asarray(rng.standard_normal((batch, 3)))
    threshold = jnp.asarray(0.3)
    expected = np.where(np.asarray(x[:, :1]) < 0.3, 2 * np.asarray(x), 2 * np.asarray(x) + 1000)
    batched = jax.jit(jax.vmap(lambda x: cheap_unless(_cheap, _fallback, (x, threshold))))(x)
    np.testing.assert_array_equal(np.asarray(batched), expected)
    # Nested vmap, and unbatched.
    nested = jax.vmap(jax.vmap(lambda x: cheap_unless(_cheap, _fallback, (x, threshold))))(x[None])
    np.testing.assert_array_equal(np.asarray(nested[0]), expected)
    np.testing.assert_array_equal(np.asarray(cheap_unless(_cheap, _fallback, (x[0], threshold))), expected[0])


def test_cheap_unless_differentiates_and_skips_the_fallback():
    x = jnp.linspace(-1.0, 1.0, 12).reshape(4, 3)
    threshold = jnp.asarray(0.0)

    def total(x):
        return jnp.sum(jax.vmap(lambda x: cheap_unless(_cheap, _fallback, (x, threshold)))(x) ** 2)

    exact = np.asarray(x[:, :1]) < 0
    expected = np.where(exact, 8 * np.asarray(x), 4 * (2 * np.asarray(x) + 1000))  # d/dx of (2x)², (2x + 1000)²
    np.testing.assert_allclose(np.asarray(jax.grad(total)(x)), expected, rtol=1e-6)

    calls = []

    def counted(operands):
        jax.debug.callback(lambda: calls.append(1))
        return _fallback(operands)

    every = jnp.full((8, 3), -1.0)  # every problem exact: the fallback never runs
    jax.block_until_ready(jax.jit(jax.vmap(lambda x: cheap_unless(_cheap, counted, (x, threshold))))(every))
    assert calls == []
    some = every.at[3, 0].set(1.0)
    out = jax.jit(jax.vmap(lambda x: cheap_unless(_cheap, counted, (x, threshold))))(some)
    jax.block_until_ready(out)
    assert calls and float(out[3, 0]) == 1002.0 and float(out[2, 0]) == -2.0


def _pose_problems(n: int, seed: int):
    """Point-to-plane registrations (6-dim tangent) from starts up to 2 rad off, a third
    of them with every normal along z (the in-plane motion is free: H is singular, the
    spectrum's case), and a third 10 off the origin."""
    rng = np.random.default_rng(seed)
    p = rng.standard_normal((n, 25, 3))
    normals = rng.standard_normal((n, 25, 3))
    normals[: n // 3] = [0.0, 0.0, 1.0]
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    p[n // 3 : 2 * n // 3] += 10.0
    truth = mj.SE3(
        mj.SO3.random(jax.random.key(seed), (n,), dtype=jnp.float64), jnp.asarray(rng.standard_normal((n, 3)))
    )
    q = jax.vmap(lambda pose, p: pose.apply(p))(truth, jnp.asarray(p)) + 1e-3 * jnp.asarray(
        rng.standard_normal((n, 25, 3))
    )
    args = (jnp.asarray(p), q, jnp.asarray(normals))
    return args, mj.SE3.identity((n,), dtype=jnp.float64)


def _plane_cost(pose, args):
    p, q, normals = args
    return jnp.sum(jnp.sum(normals * (pose.apply(p) - q), axis=-1) ** 2)


@pytest.mark.slow
@pytest.mark.parametrize("solve", ["batch_minimise", "least_squares"])
def test_solves_are_those_of_the_spectrum(monkeypatch, solve):
    """The same iterates, steps and verdicts with the factor as with the spectrum alone."""
    args, start = _pose_problems(48, 3)

    def run():
        jax.clear_caches()  # the route is chosen at trace time
        if solve == "batch_minimise":
            return mj.batch_minimise(_plane_cost, start, args, compress=False)

        def residual(pose, args):
            p, q, normals = args
            return jnp.sum(normals * (pose.apply(p) - q), axis=-1)

        return jax.vmap(lambda y, a: mj.least_squares(residual, y, a, throw=False))(start, args)

    with_factor = run()
    monkeypatch.setattr(dense_step, "_FACTOR_SIZES", range(0))
    spectrum_only = run()
    successful = [np.asarray(sol.result == optx.RESULTS.successful) for sol in (with_factor, spectrum_only)]
    np.testing.assert_array_equal(successful[0], successful[1])
    np.testing.assert_array_equal(
        np.asarray(with_factor.stats["num_steps"]), np.asarray(spectrum_only.stats["num_steps"])
    )
    for key in ("step_small", "no_slope", "convex"):
        np.testing.assert_array_equal(
            np.asarray(with_factor.stats["checks"][key]), np.asarray(spectrum_only.stats["checks"][key])
        )
    for a, b in zip(jax.tree.leaves(with_factor.value), jax.tree.leaves(spectrum_only.value)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=0, atol=1e-9)
    # The run covered both routes: degenerate problems (the spectrum's) and regular ones.
    assert np.any(np.asarray(with_factor.stats["null_space_dim"]) > 0)
    assert np.any(np.asarray(with_factor.stats["null_space_dim"]) == 0)
