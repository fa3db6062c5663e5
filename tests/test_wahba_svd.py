"""`mj.objectives.wahba_svd`, the library's closed form of Wahba's problem, against
scipy's `Rotation.align_vectors` (an independent implementation: Markley's SVD method
with its own weighting and sign handling), in NumPy and JAX, batched and weighted, and
its derivative against central finite differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation
from wahba import angle_between, wahba_problems

import manifold_jax as mj

wahba_svd = mj.objectives.wahba_svd


def _scipy(u, v, w):
    """align_vectors one problem at a time: R maps the v's onto the u's."""
    return np.stack([Rotation.align_vectors(a, b, weights=c)[0].as_matrix() for a, b, c in zip(u, v, w)])


@settings(max_examples=15, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**16), points=st.integers(2, 12), noise=st.sampled_from([0.0, 0.01, 1.0]))
def test_matches_scipy_align_vectors(seed, points, noise):
    u, v, w = wahba_problems(4, points, noise=noise, seed=seed)
    expected = _scipy(u, v, w)
    assert np.max(angle_between(wahba_svd(u, v, w), expected)) < 1e-9
    in_jax = jax.jit(wahba_svd)(jnp.asarray(u), jnp.asarray(v), jnp.asarray(w))
    assert isinstance(in_jax, jax.Array)
    assert np.max(angle_between(np.asarray(in_jax), expected)) < 1e-9


def test_the_determinant_fix():
    """Data that a reflection fits best (u = −R v): B has det UVᵀ = −1, and the answer
    is still a rotation, scipy's, not the reflection −R."""
    rng = np.random.default_rng(3)
    v = rng.normal(size=(2, 6, 3))
    truth = Rotation.random(2, random_state=3).as_matrix()  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    u = -np.einsum("nij,nkj->nki", truth, v) + 0.01 * rng.normal(size=v.shape)
    fitted = wahba_svd(u, v)
    np.testing.assert_allclose(np.linalg.det(fitted), 1, atol=1e-12)
    assert np.max(angle_between(fitted, _scipy(u, v, np.ones((2, 6))))) < 1e-9


def test_unweighted_batched_broadcast_and_float32():
    u, v, w = wahba_problems(5, 7, seed=1)
    ones = np.ones(w.shape)
    np.testing.assert_allclose(wahba_svd(u, v), wahba_svd(u, v, 1.0), atol=1e-14)
    assert np.max(angle_between(wahba_svd(u, v), _scipy(u, v, ones))) < 1e-9
    single = wahba_svd(u[2], v[2], w[2])
    assert single.shape == (3, 3)
    np.testing.assert_allclose(single, wahba_svd(u, v, w)[2], atol=1e-13)
    vmapped = jax.vmap(wahba_svd)(jnp.asarray(u), jnp.asarray(v), jnp.asarray(w))
    np.testing.assert_allclose(np.asarray(vmapped), wahba_svd(u, v, w), atol=1e-12)
    low = wahba_svd(u.astype(np.float32), v.astype(np.float32), w.astype(np.float32))
    assert low.dtype == np.float32
    assert np.max(angle_between(low, _scipy(u, v, w))) < 1e-4


def test_derivative_matches_finite_differences():
    u, v, w = (jnp.asarray(x[0]) for x in wahba_problems(1, 6, noise=0.1, seed=2))
    direction = jnp.asarray(np.random.default_rng(4).normal(size=u.shape))
    along = lambda t: wahba_svd(u + t * direction, v, w)
    derivative = jax.jacfwd(along)(0.0)
    h = 1e-6
    finite = (along(h) - along(-h)) / (2 * h)
    np.testing.assert_allclose(np.asarray(derivative), np.asarray(finite), atol=1e-7)


def test_bad_input():
    u, v, w = wahba_problems(2, 5, seed=0)
    with pytest.raises(ValueError, match="wahba_svd: weights must be non-negative"):
        wahba_svd(u, v, -w)
    w[1, 3] = np.inf
    with pytest.raises(ValueError, match=r"wahba_svd: weights must be finite.*\(problem \(1,\)\)"):
        wahba_svd(u, v, w)
    with pytest.raises(ValueError, match="shape"):
        wahba_svd(u[..., :2], v[..., :2])
    u[0, 0, 0] = np.nan
    fitted = wahba_svd(u, v)
    assert np.all(np.isnan(fitted[0])) and np.all(np.isfinite(fitted[1]))
