"""The exact trust-region step against a brute-force oracle: a bisection on the
secular equation, and the optimality conditions of Moré & Sorensen (1983)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from manifold_jax._solver._trust_region import model_decrease, model_spectrum, trust_region_step


def _step(g, H, radius):
    return trust_region_step(model_spectrum(g, H), radius)


def _oracle(g, H, radius):
    """min gᵀp + ½pᵀHp over |p| ≤ Δ by numpy: σ by bisection to machine precision."""
    lam, Q = np.linalg.eigh(H)
    a = Q.T @ g
    if lam[0] > 0 and np.linalg.norm(a / lam) <= radius:
        return -Q @ (a / lam)

    def norm(s):
        with np.errstate(divide="ignore"):
            return np.linalg.norm(a / (lam + s))

    lo = max(0.0, -lam[0])
    hi = lo + np.linalg.norm(g) / radius + 1.0
    if norm(lo + 1e-300) < radius:  # the hard case cannot come from random data
        pytest.skip("hard case")
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if norm(mid) > radius else (lo, mid)
    return -Q @ (a / (lam + hi))


@pytest.mark.parametrize("seed", range(40))
def test_step_matches_bisection(seed):
    rng = np.random.default_rng(seed)
    n = [2, 3, 4, 6][seed % 4]
    A = rng.normal(size=(n, n))
    H = A + A.T + (seed % 3 - 1) * 2 * np.eye(n)  # indefinite, definite and in between
    g = rng.normal(size=n) * 10 ** rng.uniform(-3, 1)
    radius = 10 ** rng.uniform(-2, 1)
    step, shift = _step(jnp.asarray(g), jnp.asarray(H), jnp.asarray(radius))
    expected = _oracle(g, H, radius)
    np.testing.assert_allclose(step, expected, rtol=1e-9, atol=1e-12 * radius)
    # Optimality (Moré–Sorensen): (H + σI)p = −g, σ ≥ 0, H + σI ⪰ 0, σ(Δ − |p|) = 0.
    np.testing.assert_allclose((H + float(shift) * np.eye(n)) @ step, -g, atol=1e-8 * (1 + np.abs(g).max()))
    assert np.linalg.eigvalsh(H + float(shift) * np.eye(n))[0] >= -1e-9
    assert float(np.linalg.norm(step)) <= radius * (1 + 1e-12)


def test_hard_case_follows_negative_curvature():
    """g ⟂ the negative-curvature eigenvector: the step must still reach the boundary
    along it (a saddle with zero gradient is left, not stayed at)."""
    H = jnp.diag(jnp.array([-2.0, 1.0, 3.0]))
    for g in [jnp.zeros(3), jnp.array([0.0, 0.1, 0.0])]:
        step, shift = _step(g, H, jnp.asarray(1.0))
        np.testing.assert_allclose(jnp.linalg.norm(step), 1.0, rtol=1e-12)
        np.testing.assert_allclose(shift, 2.0)
        assert float(model_decrease(g, H, step)) > 0.9


def test_degenerate_models_give_zero_steps():
    """A flat model, and a singular one with no gradient along the null space."""
    step, _ = _step(jnp.zeros(3), jnp.zeros((3, 3)), jnp.asarray(1.0))
    np.testing.assert_array_equal(step, 0)
    H = jnp.diag(jnp.array([0.0, 1.0, 2.0]))
    step, _ = _step(jnp.array([0.0, 0.5, 0.0]), H, jnp.asarray(10.0))
    np.testing.assert_allclose(step, [0.0, -0.5, 0.0], atol=1e-15)


@pytest.mark.slow
def test_derivatives_are_finite_in_every_case():
    """Differentiating through the solver (RecursiveCheckpointAdjoint) needs finite
    derivatives of the step in each of its three branches."""
    cases = [
        (jnp.array([0.1, 0.2, 0.3]), jnp.diag(jnp.array([1.0, 2.0, 3.0])), 10.0),  # interior
        (jnp.array([1.0, 2.0, 3.0]), jnp.diag(jnp.array([1.0, 2.0, 3.0])), 0.1),  # boundary
        (jnp.array([0.0, 0.1, 0.0]), jnp.diag(jnp.array([-2.0, 1.0, 3.0])), 1.0),  # hard case
    ]
    for g, H, radius in cases:
        jac = jax.jacfwd(lambda g, H: _step(g, H, jnp.asarray(radius))[0], argnums=(0, 1))(g, H)
        assert all(np.all(np.isfinite(j)) for j in jac)
