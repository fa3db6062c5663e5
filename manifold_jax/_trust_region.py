"""Steps from a quadratic model m(p) = f + gᵀp + ½pᵀHp of the objective in the chart.

The tangent spaces here are tiny (3 for a rotation, 6 for a pose), so the trust-region
subproblem  min m(p) s.t. |p| ≤ Δ  is solved *exactly* from the eigendecomposition of
H (Moré & Sorensen 1983; Nocedal & Wright §4.3), indefinite H and the "hard case"
included. This is what keeps the paper's Newton step from converging to saddles
(DESIGN.md, measured fact 1) while leaving it untouched near a minimum, where the
step is the pure Newton step −H⁻¹g and convergence is quadratic.

Every function here runs a fixed amount of work, with no data-dependent loop, so
that under `vmap` no problem waits for another.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float, Scalar

from ._eigh import symmetric_eigh
from ._misc import safe_norm


# Newton iterations on the secular equation 1/Δ − 1/|p(σ)| = 0. Started from a lower
# bound on σ they converge monotonically and quadratically; tests/test_trust_region.py
# checks the result against a bisection on random indefinite models.
_SECULAR_ITERATIONS = 8


def model_decrease(grad: Float[Array, " n"], hessian: Float[Array, "n n"], step: Float[Array, " n"]) -> Scalar:
    """m(0) − m(p) = −(gᵀp + ½pᵀHp): the decrease the quadratic model predicts."""
    return -(grad @ step + 0.5 * step @ (hessian @ step))


def _safe_divide(numerator, denominator):
    positive = denominator > 0
    return jnp.where(positive, numerator / jnp.where(positive, denominator, 1), 0)


def trust_region_step(
    grad: Float[Array, " n"], hessian: Float[Array, "n n"], radius: Scalar
) -> tuple[Float[Array, " n"], Scalar]:
    """The exact minimiser of the quadratic model within |p| ≤ `radius`.

    **Returns:** `(step, shift)`: the step, and the σ ≥ 0 of (H + σI)p = −g. σ = 0
    means the step is the (pseudo-)Newton step −H⁺g on a convex model.
    """
    dtype = grad.dtype
    eps = jnp.finfo(dtype).eps
    n = grad.shape[0]
    eigenvalues, eigenvectors = symmetric_eigh(hessian)
    scale = jnp.maximum(jnp.max(jnp.abs(eigenvalues)), jnp.max(jnp.abs(grad)))
    # Curvatures and gradient components at rounding level are exact zeros in a
    # degenerate problem (collinear vectors, a flat objective): treating them as zeros
    # stops the step from chasing noise.
    eigenvalues = jnp.where(jnp.abs(eigenvalues) <= 10 * n * eps * scale, 0, eigenvalues)
    coefficients = eigenvectors.T @ grad
    coefficients = jnp.where(jnp.abs(coefficients) <= 10 * n * eps * scale, 0, coefficients)
    lowest = eigenvalues[0]
    shift_floor = jnp.maximum(0, -lowest)

    def step_at(shift):
        return -eigenvectors @ _safe_divide(coefficients, eigenvalues + shift)

    # At the floor, (H + σI) is singular along the lowest eigenvectors; the step there
    # is finite only if g has no component along them.
    unbounded_at_floor = jnp.any((eigenvalues + shift_floor <= 0) & (coefficients != 0))
    floor_step = step_at(shift_floor)
    floor_norm = safe_norm(floor_step)
    fits_at_floor = ~unbounded_at_floor & (floor_norm <= radius)

    # Case 1, interior: convex model and its minimiser lies inside the region.
    interior = fits_at_floor & (lowest >= 0)
    # Case 2, the hard case: negative curvature, and the floor step is short; the
    # boundary is reached along the lowest eigenvector.
    hard = fits_at_floor & (lowest < 0)
    gap = radius**2 - floor_norm**2
    # √ has an infinite derivative at 0: keep it out of the untaken branch, so that
    # differentiating through the solver (RecursiveCheckpointAdjoint) stays NaN-free.
    along = jnp.where(gap > 0, jnp.sqrt(jnp.where(gap > 0, gap, 1)), 0)
    hard_step = floor_step + along * eigenvectors[:, 0]

    # Case 3, the boundary: solve |p(σ)| = Δ for σ > floor by Newton's method from a
    # lower bound, where |p(σ)| ≥ Δ, so that the iterates increase monotonically.
    grad_norm = safe_norm(grad)
    tiny = eps * (scale + grad_norm / radius) + jnp.finfo(dtype).tiny
    shift = jnp.maximum(shift_floor + tiny, grad_norm / radius - eigenvalues[-1])
    for _ in range(_SECULAR_ITERATIONS):
        denominators = eigenvalues + shift
        p_norm_sq = jnp.sum(_safe_divide(coefficients**2, denominators**2))
        q_norm_sq = jnp.sum(_safe_divide(coefficients**2, denominators**3))
        p_norm = jnp.sqrt(jnp.where(p_norm_sq > 0, p_norm_sq, 1)) * (p_norm_sq > 0)
        update = _safe_divide(p_norm_sq, q_norm_sq) * (p_norm - radius) / radius
        shift = shift + jnp.maximum(update, 0)
    boundary_step = step_at(shift)
    # Land exactly on the boundary (the iterates approach it from outside).
    boundary_step = boundary_step * _safe_divide(radius, safe_norm(boundary_step))

    step = jnp.where(interior, floor_step, jnp.where(hard, hard_step, boundary_step))
    shift = jnp.where(interior | hard, shift_floor, shift)
    return step, shift


def update_radius(radius: Scalar, step_norm: Scalar, ratio: Scalar, max_radius: float) -> Scalar:
    """The classical radius update (Nocedal & Wright, Algorithm 4.1): shrink to a
    quarter of the step on a poor model fit, double on a good fit at the boundary."""
    shrunk = 0.25 * step_norm
    grown = jnp.minimum(2 * radius, max_radius)
    poor = ~(ratio >= 0.25)  # also when the ratio is NaN: a non-finite trial point
    good_at_boundary = (ratio > 0.75) & (step_norm >= 0.99 * radius)
    return jnp.where(poor, shrunk, jnp.where(good_at_boundary, grown, radius))
