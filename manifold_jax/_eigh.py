"""Eigendecomposition of the small symmetric Hessians the solvers see.

For a rotation the chart Hessian is 3×3, and under `vmap` LAPACK's `syevd` is called
once per problem: measured on this project's 2-core CPU for 10⁴ matrices
(`python benchmarks/eigh.py`), 1.18 µs per matrix against 0.33 µs for the closed form
below, whose reconstruction error |VΛVᵀ − A|/|A| was 2e-15 (LAPACK's 3e-15) on random
and on degenerate matrices (repeated, triple, zero and 1e-8-conditioned spectra).
The trust-region step needs one per solver step, so this is most of a step's cost.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float


def _safe_sqrt(x):
    positive = x > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, x, 1)), 0)


def _normalised(x):
    norm = _safe_sqrt(jnp.sum(x**2))
    return x / jnp.where(norm > 0, norm, 1), norm


def _eigh_3x3(a: Float[Array, "3 3"]) -> tuple[Float[Array, " 3"], Float[Array, "3 3"]]:
    """Closed form: eigenvalues by Smith's trigonometric formula (1961), the
    eigenvector of the most isolated one by a cross product, the other two by one
    Jacobi rotation in its orthogonal complement (robust when they are close)."""
    dtype = a.dtype
    eye = jnp.eye(3, dtype=dtype)
    mean = jnp.trace(a) / 3
    spread = _safe_sqrt(jnp.sum((a - mean * eye) ** 2) / 6)
    half_det = jnp.clip(jnp.linalg.det((a - mean * eye) / jnp.where(spread > 0, spread, 1)) / 2, -1, 1)
    phi = jnp.arctan2(_safe_sqrt(1 - half_det**2), half_det) / 3
    largest = mean + 2 * spread * jnp.cos(phi)
    smallest = mean + 2 * spread * jnp.cos(phi + 2 * jnp.pi / 3)
    middle = 3 * mean - largest - smallest

    # The eigenvalue farthest from the other two has a well-determined eigenvector:
    # the longest cross product of two rows of A − λI.
    isolated_is_smallest = (middle - smallest) >= (largest - middle)
    isolated = jnp.where(isolated_is_smallest, smallest, largest)
    shifted = a - isolated * eye
    crosses = jnp.stack(
        [jnp.cross(shifted[0], shifted[1]), jnp.cross(shifted[0], shifted[2]), jnp.cross(shifted[1], shifted[2])]
    )
    v, norm = _normalised(crosses[jnp.argmax(jnp.sum(crosses**2, axis=-1))])
    v = jnp.where(norm > 0, v, eye[0])  # A = λI: any vector is an eigenvector

    # The other two: diagonalise A restricted to v⊥ by one rotation.
    helper = jnp.where(jnp.abs(v[0]) < 0.9, eye[0], eye[1])
    e1, _ = _normalised(jnp.cross(v, helper))
    e2 = jnp.cross(v, e1)
    theta = 0.5 * jnp.arctan2(2 * (e1 @ a @ e2), e1 @ a @ e1 - e2 @ a @ e2)
    f1 = jnp.cos(theta) * e1 + jnp.sin(theta) * e2
    f2 = -jnp.sin(theta) * e1 + jnp.cos(theta) * e2
    # Rayleigh quotients: eigenvalues accurate to rounding, whatever φ's accuracy.
    lam_v, lam_1, lam_2 = v @ a @ v, f1 @ a @ f1, f2 @ a @ f2
    first_lower = lam_1 <= lam_2
    low, high = jnp.where(first_lower, lam_1, lam_2), jnp.where(first_lower, lam_2, lam_1)
    v_low, v_high = jnp.where(first_lower, f1, f2), jnp.where(first_lower, f2, f1)
    values = jnp.where(isolated_is_smallest, jnp.stack([lam_v, low, high]), jnp.stack([low, high, lam_v]))
    vectors = jnp.where(
        isolated_is_smallest, jnp.stack([v, v_low, v_high], axis=1), jnp.stack([v_low, v_high, v], axis=1)
    )
    return values, vectors


def symmetric_eigh(a: Float[Array, "n n"]) -> tuple[Float[Array, " n"], Float[Array, "n n"]]:
    """Eigenvalues (ascending) and orthonormal eigenvectors (columns) of a symmetric
    matrix: in closed form for 3×3, by `jnp.linalg.eigh` otherwise."""
    if a.shape == (3, 3):
        return _eigh_3x3(a)
    return jnp.linalg.eigh(a)
