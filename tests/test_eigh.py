"""The solvers' eigendecompositions (closed-form 3×3, Jacobi up to 8×8) and the LM
solve built on them, against numpy's LAPACK."""

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings

from manifold_jax._solver._eigh import JACOBI_MAX_SIZE, symmetric_eigh
from manifold_jax._solver._least_squares import _solve_symmetric


def _cases():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(500, 3, 3))
    q = np.linalg.qr(rng.normal(size=(6, 3, 3)))[0]
    special = [
        np.diag([1.0, 1.0, 2.0]),
        np.diag([2.0, 1.0, 1.0]),
        np.eye(3),
        np.zeros((3, 3)),
        np.ones((3, 3)),
        np.diag([1.0, 1 + 1e-9, 3.0]),
        q[0] @ np.diag([-1.0, 5.0, 5.0]) @ q[0].T,
        q[1] @ np.diag([1e-8, 1.0, 1e8]) @ q[1].T,
        q[2] @ np.diag([0.0, 0.0, 1.0]) @ q[2].T,
        q[3] @ np.diag([-3.0, -3.0, -3.0 + 1e-7]) @ q[3].T,
        # A near-multiple of I whose cross products underflow when squared in float32.
        np.array([[2, 9.237e-10, -1.022e-09], [9.237e-10, 2, 9.362e-11], [-1.022e-09, 9.362e-11, 2]]),
    ]
    # Near-multiples of I: c·I plus a symmetric perturbation of relative size 1e-9.
    e = rng.normal(size=(50, 3, 3))
    near_identity = rng.uniform(-3, 3, size=(50, 1, 1)) * np.eye(3) + 1e-9 * (e + np.swapaxes(e, 1, 2))
    return np.concatenate([a + np.swapaxes(a, 1, 2), np.stack(special), near_identity])


@pytest.mark.parametrize("dtype, tolerance", [(jnp.float64, 1e-13), (jnp.float32, 5e-6)])
def test_closed_form_matches_lapack(dtype, tolerance):
    a = _cases()
    values, vectors = jax.jit(jax.vmap(symmetric_eigh))(jnp.asarray(a, dtype))
    values, vectors = np.asarray(values, np.float64), np.asarray(vectors, np.float64)
    scale = np.abs(a).max(axis=(1, 2))[:, None] + 1e-300
    np.testing.assert_allclose(values / scale, np.linalg.eigvalsh(a) / scale, atol=tolerance)
    rebuilt = np.einsum("nij,nj,nkj->nik", vectors, values, vectors)
    np.testing.assert_allclose(rebuilt / scale[:, :, None], a / scale[:, :, None], atol=tolerance)
    np.testing.assert_allclose(
        np.einsum("nji,njk->nik", vectors, vectors), np.broadcast_to(np.eye(3), a.shape), atol=tolerance
    )


# -- Jacobi rotations, 1 ≤ n ≤ JACOBI_MAX_SIZE (no LAPACK call under vmap) ---------------


def _hard_symmetric(rng, n: int, kind: int) -> np.ndarray:
    q = np.linalg.qr(rng.normal(size=(n, n)))[0]
    if kind == 0:  # generic
        a = rng.normal(size=(n, n))
        return a + a.T
    if kind == 1:  # repeated eigenvalues, zeros among them
        return (q * rng.choice([0.0, 1.0, 1.0, -2.0], n)) @ q.T
    if kind == 2:  # 1e12-conditioned, both signs, at an extreme scale
        values = np.geomspace(1e-12, 1, n) * rng.choice([-1.0, 1.0], n)
        return (q * values) @ q.T * 10.0 ** rng.integers(-250, 250)
    if kind == 3:  # a near-multiple of I
        e = rng.normal(size=(n, n))
        return rng.uniform(-3, 3) * np.eye(n) + 1e-9 * (e + e.T)
    return np.diag(rng.normal(size=n)) if kind == 4 else np.zeros((n, n))


@pytest.mark.slow
@settings(max_examples=60, deadline=None, derandomize=True)
@given(n=st.integers(1, JACOBI_MAX_SIZE).filter(lambda n: n != 3), kind=st.integers(0, 5), seed=st.integers(0, 2**16))
def test_jacobi_matches_lapack(n, kind, seed):
    a = np.stack([_hard_symmetric(np.random.default_rng([seed, k]), n, kind) for k in range(8)])
    values, vectors = _batched_eigh(jnp.asarray(a))
    values, vectors = np.asarray(values), np.asarray(vectors)
    scale = np.abs(a).max(axis=(1, 2))[:, None] + 1e-300
    tolerance = 100 * np.finfo(np.float64).eps
    np.testing.assert_allclose(values / scale, np.linalg.eigvalsh(a) / scale, atol=tolerance)
    assert np.all(np.diff(values, axis=-1) >= 0), "ascending"
    residual = np.einsum("nij,njk->nik", a, vectors) - vectors * values[:, None, :]
    np.testing.assert_allclose(residual / scale[:, :, None], 0, atol=tolerance)
    np.testing.assert_allclose(
        np.einsum("nji,njk->nik", vectors, vectors), np.broadcast_to(np.eye(n), a.shape), atol=tolerance
    )


_batched_eigh = jax.jit(jax.vmap(symmetric_eigh))


def test_jacobi_in_float32_and_the_lm_solve():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(64, 6, 6))
    a = a + np.swapaxes(a, 1, 2)
    values, vectors = _batched_eigh(jnp.asarray(a, jnp.float32))
    assert values.dtype == jnp.float32
    scale = np.abs(a).max(axis=(1, 2))[:, None]
    np.testing.assert_allclose(np.asarray(values) / scale, np.linalg.eigvalsh(a) / scale, atol=2e-6)
    # The LM step's solve of a damped SPD system, against numpy's.
    j = rng.normal(size=(64, 20, 6))
    spd = np.einsum("nki,nkj->nij", j, j) + np.eye(6) * 1e-3
    b = rng.normal(size=(64, 6))
    x = jax.jit(jax.vmap(_solve_symmetric))(jnp.asarray(spd), jnp.asarray(b))
    np.testing.assert_allclose(x, np.linalg.solve(spd, b[..., None])[..., 0], rtol=1e-10, atol=1e-12)


@pytest.mark.slow
@settings(max_examples=30, deadline=None, derandomize=True)
@given(n=st.integers(2, JACOBI_MAX_SIZE), seed=st.integers(0, 2**16))
def test_derivatives_match_finite_differences(n, seed):
    """The eigendecomposition's derivative (a rule for Jacobi's sweeps) against central
    differences of LAPACK's, for eigenvalues and for a function of the eigenvectors
    (V diag(exp λ) Vᵀ, the matrix exponential), forward and reverse mode alike."""
    rng = np.random.default_rng(seed)
    q = np.linalg.qr(rng.normal(size=(n, n)))[0]
    values = np.sort(rng.uniform(-2, 2, n)) + np.arange(n) * 0.2  # gaps of at least 0.2
    a = (q * values) @ q.T
    direction = rng.normal(size=(n, n))
    direction = direction + direction.T

    def spectral(m, eigh):
        lam, vec = eigh(m)
        return lam, (vec * np.exp(lam) if eigh is np.linalg.eigh else vec * jnp.exp(lam)) @ vec.T

    h = 1e-6
    plus, minus = (spectral(a + s * h * direction, np.linalg.eigh) for s in (1, -1))
    expected = [(p - m) / (2 * h) for p, m in zip(plus, minus)]
    _, forward = jax.jvp(lambda m: spectral(m, symmetric_eigh), (jnp.asarray(a),), (jnp.asarray(direction),))
    for ours, oracle in zip(forward, expected):
        np.testing.assert_allclose(ours, oracle, atol=1e-7)
    # Reverse mode: ⟨cotangent, J·direction⟩ = ⟨Jᵀ·cotangent, direction⟩.
    weights = rng.normal(size=(n, n))
    scalar = lambda m: jnp.sum(weights * spectral(m, symmetric_eigh)[1])
    reverse = jax.grad(scalar)(jnp.asarray(a))
    np.testing.assert_allclose(np.sum(reverse * direction), np.sum(weights * expected[1]), atol=1e-6)


@pytest.mark.parametrize("n", [2, 3, 4, 6, 8])
def test_derivative_at_repeated_eigenvalues_is_finite(n):
    """Equal eigenvalues (a multiple of I, a diagonal with repeats), where the
    eigenvectors have no derivative: nothing is NaN, and the eigenvalues' derivatives
    still sum to that of the trace."""
    rng = np.random.default_rng(n)
    direction = rng.normal(size=(n, n))
    direction = direction + direction.T
    for a in (2.0 * np.eye(n), np.diag(np.where(np.arange(n) < (n + 1) // 2, 1.0, 3.0))):
        (_, _), (values_dot, vectors_dot) = jax.jvp(symmetric_eigh, (jnp.asarray(a),), (jnp.asarray(direction),))
        assert np.all(np.isfinite(vectors_dot))
        np.testing.assert_allclose(np.sum(values_dot), np.trace(direction), atol=1e-12)
        assert np.all(np.isfinite(jax.grad(lambda m: jnp.sum(symmetric_eigh(m)[1] ** 3))(jnp.asarray(a))))
