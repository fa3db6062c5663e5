"""Steps from a quadratic model m(p) = f + gᵀp + ½pᵀHp of the objective in the chart.

The tangent spaces here are tiny (3 for a rotation, 6 for a pose), so the model is
diagonalised once per solver step (`model_spectrum`), and everything a solver needs
is read off the eigenbasis: the Newton step −H⁺g, the evidence that a point is a
minimum (`convergence_checks`), and the exact solution of the trust-region subproblem
min m(p) s.t. |p| ≤ Δ (Moré & Sorensen 1983; Nocedal & Wright §4.3), indefinite H
and the "hard case" included. The exact step is what keeps the paper's Newton step
from converging to saddles while leaving it untouched near a minimum, where it *is*
the pure Newton step and convergence is quadratic.

**The common case, cheaper.** Near a minimum H is positive definite and the Newton
step fits in the region; there a Cholesky factor (`model_factor`, `CholeskyModel`)
gives the same step and, through its bounds on cond(H), the same evidence, for a
fraction of an eigendecomposition past 3×3. It claims nothing it cannot prove: a
factor that fails, or bounds that leave an eigenvalue possibly flat, or a step that
does not fit, send the caller back to the spectrum (`_dense_step.dense_plan`).

**Scale.** Multiplying the objective by c > 0 multiplies g and H by c and changes no
step. The computation honours that: H is divided by its largest entry before it is
diagonalised, g is carried as Vᵀg/s (a length in the tangent space), and the secular
equation is solved in units of the radius with ratios only, so nothing is squared or
cubed on the scale of the data. (Before, float32 Wahba data scaled by 1e-4 cubed
numbers below the smallest float and the step came out zero.)

**Rounding.** An eigenvalue at the rounding level of the largest one is a zero (a flat
direction: collinear vectors, a twist left free), and so is a gradient component
along a flat direction at the rounding level of g. Nothing else is discarded: a
weakly determined direction (one pair weighted 1e10 times the other) keeps its small
but real curvature and gradient, and is solved for.

Every function here runs a fixed amount of work, with no data-dependent loop, so
that under `vmap` no problem waits for another.
"""

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, Int, Scalar

from .._numerics import safe_divide, safe_norm, safe_sqrt, usable_scale
from ._cholesky import cholesky, cholesky_solve, inverse_diagonal
from ._eigh import symmetric_eigh

# Newton iterations on the secular equation 1 − 1/|p(σ)| = 0 (in units of the radius).
# Started from a lower bound on σ they converge monotonically and quadratically;
# tests/test_trust_region.py checks the result against a bisection.
_SECULAR_ITERATIONS = 8
# Multiples of n·eps (n the tangent dimension): below the first, an eigenvalue relative
# to the largest is rounding (a flat direction, set to 0); below the second, so is a
# gradient component along a flat direction. Any eigenvalue still negative after that
# is negative curvature, to the trust-region step and to the test of convergence alike:
# in float32 a threshold of 100·n·eps let a fit with two nearly parallel pairs stop on
# the weakly curved twist 2 rad from its minimum (benchmarks/success.py). The operator
# path (`_steihaug.py`, `_chart_solver.py`) uses the same two thresholds.
FLAT_CURVATURE = 1.0
FLAT_GRADIENT = 2.0


class Spectrum(eqx.Module):
    """The model's derivatives in the eigenbasis of H, normalised (see the module).

    - `eigenvalues`: those of H / `scale`, ascending; rounding-level ones are 0.
    - `eigenvectors`: orthonormal, as columns.
    - `coefficients`: Vᵀg / `scale`, zero along flat directions where g is rounding.
    - `scale`: the largest |Hᵢⱼ| (1 when H is zero or not finite).
    """

    eigenvalues: Float[Array, " n"]
    eigenvectors: Float[Array, "n n"]
    coefficients: Float[Array, " n"]
    scale: Scalar

    def newton_step(self) -> Float[Array, " n"]:
        return newton_step(self)

    def trust_region_step(self, radius: Scalar) -> tuple[Float[Array, " n"], Scalar]:
        return trust_region_step(self, radius)

    def condition_bounds(self) -> tuple[Scalar, Scalar]:
        """cond(H) from below and from above: here both are the condition number."""
        condition = condition_number(self)
        return condition, condition

    def checks(self) -> tuple[Bool[Array, ""], Bool[Array, ""], Int[Array, ""]]:
        """(no slope along a flat direction, no negative curvature, `null_space_dim`)."""
        return *convergence_checks(self), null_space_dim(self)


def model_spectrum(grad: Float[Array, " n"], hessian: Float[Array, "n n"], length: ArrayLike = 1.0) -> Spectrum:
    """Diagonalise the model (g, H) once; every step below is read off the result.

    `length` is the size of the point in tangent units (1 rad for a rotation): the
    gradient's rounding error is about eps times the largest curvature times it, which
    is what a slope along a flat direction is compared with when |g| itself is at
    rounding level (at an exact optimum)."""
    n = grad.shape[0]
    eps = jnp.finfo(grad.dtype).eps
    largest = jnp.max(jnp.abs(hessian), initial=0.0)
    scale = usable_scale(largest).astype(grad.dtype)
    eigenvalues, eigenvectors = symmetric_eigh(hessian / scale)
    flat = jnp.abs(eigenvalues) <= FLAT_CURVATURE * n * eps * jnp.max(jnp.abs(eigenvalues), initial=0.0)
    eigenvalues = jnp.where(flat, 0, eigenvalues)
    coefficients = eigenvectors.T @ (grad / scale)
    noise = FLAT_GRADIENT * n * eps * (safe_norm(coefficients) + length)
    coefficients = jnp.where(flat & (jnp.abs(coefficients) <= noise), 0, coefficients)
    return Spectrum(eigenvalues, eigenvectors, coefficients, scale)


def jacobi_scaling(hessian: Float[Array, "n n"]) -> Float[Array, " n"]:
    """d with dᵢ = √(h̄/Hᵢᵢ), h̄ = maxᵢ Hᵢᵢ: in the coordinates p = d ⊙ p̃ the model's
    Hessian d Hᵢⱼ d has the constant diagonal h̄ (Jacobi scaling, as Ceres scales its
    trust regions). A chart whose coordinates are curved on very different scales
    (a pose's rotation about a world origin far from the data, which couples it to
    the translation) has cond(H) beyond 1/eps, while the scaled Hessian's is that of
    the problem itself; its eigendecomposition, flat directions and rounding floor
    are then those of the problem, not of where the origin happens to be.
    dᵢ ∈ [1, 1/√eps]; 1 where Hᵢᵢ is not positive and finite."""
    eps = jnp.finfo(hessian.dtype).eps
    diagonal = jnp.diagonal(hessian)
    largest = jnp.max(jnp.where(jnp.isfinite(diagonal), diagonal, 0), initial=0.0)
    usable = jnp.isfinite(diagonal) & (diagonal > eps * largest) & (largest > 0)
    ratio = safe_divide(largest, diagonal, where=usable)
    return jnp.where(usable, jnp.sqrt(jnp.clip(ratio, 1, 1 / eps)), 1).astype(hessian.dtype)


def model_decrease(grad: Float[Array, " n"], hessian: Float[Array, "n n"], step: Float[Array, " n"]) -> Scalar:
    """m(0) − m(p) = −(gᵀp + ½pᵀHp): the decrease the quadratic model predicts."""
    return -(grad @ step + 0.5 * step @ (hessian @ step))


def newton_step(spectrum: Spectrum) -> Float[Array, " n"]:
    """−H⁺g: the Newton step, with flat directions left out (the minimum-norm step)."""
    inverse = safe_divide(spectrum.coefficients, spectrum.eigenvalues, where=spectrum.eigenvalues != 0)
    return -spectrum.eigenvectors @ inverse


def condition_number(spectrum: Spectrum) -> Scalar:
    """The largest |eigenvalue| over the smallest positive one (flat directions left
    out; 1 when there is no positive curvature)."""
    positive = spectrum.eigenvalues > 0
    smallest = jnp.min(jnp.where(positive, spectrum.eigenvalues, jnp.inf), initial=jnp.inf)
    largest = jnp.max(jnp.abs(spectrum.eigenvalues), initial=0.0)
    return jnp.where(jnp.any(positive), safe_divide(largest, smallest), 1)


def convergence_checks(spectrum: Spectrum) -> tuple[Bool[Array, ""], Bool[Array, ""]]:
    """Two of the checks that the model's centre is a minimum, to working precision: g
    has no component along a flat direction (there the model is a slope, not a
    minimum), and no curvature is negative beyond rounding (a saddle or a maximum).
    The third is the step's length: the Newton step within the solver's tolerance (the
    gradient small in the metric of the Hessian, the distance to the model's minimum
    whatever the scale of f), which `_dense_step.dense_plan` checks with them."""
    no_slope = ~jnp.any((spectrum.eigenvalues == 0) & (spectrum.coefficients != 0))
    convex = jnp.all(spectrum.eigenvalues >= 0)
    return no_slope, convex


def null_space_dim(spectrum: Spectrum) -> Int[Array, ""]:
    """The number of flat directions along which g has no component: a null space of
    the model that is no evidence against a minimum (a gauge freedom, such as the
    common motion of a pose graph's poses, is one)."""
    return jnp.sum((spectrum.eigenvalues == 0) & (spectrum.coefficients == 0))


def trust_region_step(spectrum: Spectrum, radius: Scalar) -> tuple[Float[Array, " n"], Scalar]:
    """The exact minimiser of the quadratic model within |p| ≤ `radius`.

    **Returns:** `(step, shift)`: the step, and the σ ≥ 0 of (H + σI)p = −g. σ = 0
    means the step is the (pseudo-)Newton step −H⁺g on a convex model.
    """
    eigenvalues, eigenvectors = spectrum.eigenvalues, spectrum.eigenvectors
    dtype = eigenvalues.dtype
    eps = jnp.finfo(dtype).eps
    # In units of the radius: min aᵀq + ½qᵀΛq over |q| ≤ 1, p = radius·V q.
    a = safe_divide(spectrum.coefficients, radius)
    lowest = eigenvalues[0]
    shift_floor = jnp.maximum(0, -lowest)

    def unit_step(shift):
        return -safe_divide(a, eigenvalues + shift)

    # At the floor, (Λ + σI) is singular along the lowest eigenvectors; the step there
    # is finite only if g has no component along them.
    unbounded_at_floor = jnp.any((eigenvalues + shift_floor <= 0) & (a != 0))
    floor_step = unit_step(shift_floor)
    floor_norm = safe_norm(floor_step)
    fits_at_floor = ~unbounded_at_floor & (floor_norm <= 1)

    # Case 1, interior: convex model and its minimiser lies inside the region.
    interior = fits_at_floor & (lowest >= 0)
    # Case 2, the hard case: negative curvature, and the floor step is short; the
    # boundary is reached along the lowest eigenvector.
    hard = fits_at_floor & (lowest < 0)
    gap = 1 - floor_norm**2
    # √ has an infinite derivative at 0: keep it out of the untaken branch, so that
    # differentiating through the solver (RecursiveCheckpointAdjoint) stays NaN-free.
    along = safe_sqrt(gap)
    hard_step = floor_step.at[0].add(along)

    # Case 3, the boundary: solve |q(σ)| = 1 for σ > floor by Newton's method from a
    # lower bound, where |q(σ)| ≥ 1, so that the iterates increase monotonically. In
    # these units every denominator is at least eps·(1 + |a|), so |qᵢ| ≤ 1/eps and the
    # sums below neither overflow nor matter when they underflow, in float32 too.
    a_norm = safe_norm(a)
    shift = jnp.maximum(shift_floor + eps * (1 + a_norm), a_norm - eigenvalues[-1])
    for _ in range(_SECULAR_ITERATIONS):
        denominators = eigenvalues + shift
        q_squared = safe_divide(a, denominators) ** 2
        q_norm_squared = jnp.sum(q_squared)
        q_norm = safe_sqrt(q_norm_squared)
        update = safe_divide(q_norm_squared, jnp.sum(safe_divide(q_squared, denominators))) * (q_norm - 1)
        shift = shift + jnp.maximum(update, 0)
    boundary_step = unit_step(shift)
    # Land exactly on the boundary (the iterates approach it from outside).
    boundary_step = safe_divide(boundary_step, safe_norm(boundary_step))

    unit = jnp.where(interior, floor_step, jnp.where(hard, hard_step, boundary_step))
    shift = jnp.where(interior | hard, shift_floor, shift)
    return radius * (eigenvectors @ unit), shift * spectrum.scale


# Below 1/(this · n · eps), a Cholesky factor's bounds on cond(H) prove that no
# eigenvalue is flat (`FLAT_CURVATURE`): a margin for the rounding of the bounds.
_FACTOR_MARGIN = 16.0


class CholeskyModel(eqx.Module):
    """The model (g, H) read off a Cholesky factor of H / `scale`, for the common case
    of a positive definite H: the same Newton step, trust-region step and evidence as
    `Spectrum` gives, without an eigendecomposition (`_dense_step.dense_plan` chooses
    between them).

    Everything here holds only where `usable`: H's factor exists and its bounds on
    cond(H) put every eigenvalue a margin above the flat level, so that the spectrum
    has no flat direction and no negative curvature. cond(H) itself is not known, only
    the bounds `condition_bounds`; where the answer depends on where in them it lies,
    the caller asks the spectrum.

    - `newton`: −H⁻¹g.
    - `scale`: the largest |Hᵢⱼ| (1 when H is zero or not finite), as `Spectrum`'s.
    - `lowest_condition`, `highest_condition`: bounds on cond(H), where `usable`.
    """

    newton: Float[Array, " n"]
    scale: Scalar
    lowest_condition: Scalar
    highest_condition: Scalar
    usable: Bool[Array, ""]

    def newton_step(self) -> Float[Array, " n"]:
        return self.newton

    def condition_bounds(self) -> tuple[Scalar, Scalar]:
        return self.lowest_condition, self.highest_condition

    def checks(self) -> tuple[Bool[Array, ""], Bool[Array, ""], Int[Array, ""]]:
        return jnp.array(True), jnp.array(True), jnp.array(0)

    def trust_region_step(self, radius: Scalar) -> tuple[Float[Array, " n"], Scalar]:
        """As `trust_region_step` where the Newton step fits in the region (the interior
        case: the step itself, σ = 0); NaN where it does not, for the caller to ask
        `Spectrum`. (Moré and Sorensen's iteration on the secular equation, a factor of
        H + σI per iteration, would serve the boundary too; it was slower than sending
        the few problems that need it to the spectrum, and made the program larger.)"""
        interior = safe_norm(self.newton) <= radius
        return jnp.where(interior, self.newton, jnp.nan), jnp.zeros((), self.newton.dtype)


def model_factor(grad: Float[Array, " n"], hessian: Float[Array, "n n"]) -> CholeskyModel:
    """The model (g, H) by a Cholesky factor of H (see `CholeskyModel`).

    The bounds on cond(H) of a positive definite H are those of its extreme
    eigenvalues: maxᵢ Hᵢᵢ ≤ λmax ≤ tr H, and 1/tr H⁻¹ ≤ λmin ≤ 1/maxᵢ (H⁻¹)ᵢᵢ, with the
    diagonal of H⁻¹ from the factor's inverse."""
    n = grad.shape[0]
    eps = jnp.finfo(grad.dtype).eps
    largest = jnp.max(jnp.abs(hessian), initial=0.0)
    scale = usable_scale(largest).astype(grad.dtype)
    matrix = hessian / scale
    lower, exists = cholesky(matrix)
    newton = -cholesky_solve(lower, grad / scale)
    inverse = inverse_diagonal(lower)
    diagonal = jnp.diagonal(matrix)
    lowest = jnp.max(diagonal) * jnp.max(inverse)
    highest = jnp.sum(diagonal) * jnp.sum(inverse)
    usable = (
        exists
        & (largest > 0)
        & jnp.isfinite(largest)
        & (highest * _FACTOR_MARGIN * FLAT_CURVATURE * n * eps < 1)
        & jnp.all(jnp.isfinite(newton))
    )
    return CholeskyModel(newton, scale, lowest, highest, usable)
