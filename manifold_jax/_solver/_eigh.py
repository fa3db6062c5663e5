"""Eigendecomposition of the small symmetric Hessians the solvers see.

For a rotation the chart Hessian is 3×3, and under `vmap` LAPACK's `syevd` is called
once per problem; this closed form was several times faster, and as accurate on a set
of hard matrices (repeated, triple, zero, near-multiples of I, 1e-8-conditioned
spectra), in float64 and float32 (`python benchmarks/eigh.py`). A 3×3 model is
diagonalised at every step: with LAPACK that was the largest single cost of a step.
Larger models are diagonalised only where a Cholesky
factor cannot stand in for the spectrum (`_dense_step.dense_plan`).
"""

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float


def _cross(a, b):
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _eigh_3x3(matrix: Float[Array, "3 3"]) -> tuple[Float[Array, " 3"], Float[Array, "3 3"]]:
    """The eigendecomposition of a symmetric 3×3 matrix in closed form, eigenvalues
    ascending: Eberly's robust method (*A Robust Eigensolver for 3×3 Symmetric
    Matrices*, 2014), with its last step done by one exact 2×2 Jacobi rotation.

    1. The eigenvalues by the trigonometric (Cardano) formula, after scaling by the
       largest entry. The extreme one that is farther from the middle one is
       accurate; the other two may not be when they nearly coincide (the arccos is
       ill-conditioned there), so they are not used.
    2. That extreme eigenvalue's eigenvector, as the longest cross product of two
       rows of A − λI (which has rank 2 there unless A is a multiple of I).
    3. A basis U, V of its orthogonal complement; the 2×2 matrix of A in it is
       diagonalised exactly by one Jacobi rotation, giving the other two pairs.

    Every step is a fixed sequence of elementwise operations (no loop, no sort), and
    the three vectors are orthonormal by construction whatever the input.
    """
    dtype = matrix.dtype
    scale = jnp.max(jnp.abs(matrix))
    safe_scale = jnp.where(scale > 0, scale, 1)
    a = matrix / safe_scale
    a00, a01, a02, a11, a12, a22 = a[0, 0], a[0, 1], a[0, 2], a[1, 1], a[1, 2], a[2, 2]
    mean = (a00 + a11 + a22) / 3
    b00, b11, b22 = a00 - mean, a11 - mean, a22 - mean
    p = jnp.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6)
    safe_p = jnp.where(p > 0, p, 1)
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    half_det = jnp.clip(det / (2 * safe_p**3), -1, 1)
    angle = jnp.arccos(half_det) / 3
    # half_det ≥ 0: the largest eigenvalue is the isolated one; else the smallest.
    largest_isolated = half_det >= 0
    beta = jnp.where(largest_isolated, 2 * jnp.cos(angle), 2 * jnp.cos(angle + 2 * jnp.pi / 3))
    isolated = mean + p * beta

    rows = [[a00 - isolated, a01, a02], [a01, a11 - isolated, a12], [a02, a12, a22 - isolated]]
    crosses = [_cross(rows[0], rows[1]), _cross(rows[0], rows[2]), _cross(rows[1], rows[2])]
    norms = [_dot(c, c) for c in crosses]
    pick_0 = (norms[0] >= norms[1]) & (norms[0] >= norms[2])
    pick_1 = ~pick_0 & (norms[1] >= norms[2])
    w = [jnp.where(pick_0, x, jnp.where(pick_1, y, z)) for x, y, z in zip(*crosses)]
    # Near a multiple of I the cross products are tiny, their squares subnormal (in
    # float32): divide by the largest component before normalising.
    largest = jnp.maximum(jnp.maximum(jnp.abs(w[0]), jnp.abs(w[1])), jnp.abs(w[2]))
    # A multiple of I (p = 0), or rounding to a rank-1 A − λI: any unit vector will do.
    degenerate = ~(largest > 0) | (p == 0)
    one, zero = jnp.ones_like(a00), jnp.zeros_like(a00)
    w = [x / jnp.where(degenerate, 1, largest) for x in w]
    inv = jax.lax.rsqrt(jnp.where(degenerate, 1, _dot(w, w)))
    w = [jnp.where(degenerate, e, x * inv) for x, e in zip(w, [one, zero, zero])]

    # An orthonormal basis (U, V) of w⊥, from w's two largest components.
    use_02 = jnp.abs(w[0]) > jnp.abs(w[1])
    u_a = [-w[2], zero, w[0]]
    u_b = [zero, w[2], -w[1]]
    u = [jnp.where(use_02, x, y) for x, y in zip(u_a, u_b)]
    u_inv = jax.lax.rsqrt(_dot(u, u))
    u = [x * u_inv for x in u]
    v = _cross(w, u)

    def apply(x):
        return [
            a00 * x[0] + a01 * x[1] + a02 * x[2],
            a01 * x[0] + a11 * x[1] + a12 * x[2],
            a02 * x[0] + a12 * x[1] + a22 * x[2],
        ]

    au, av = apply(u), apply(v)
    m00, m01, m11 = _dot(u, au), _dot(u, av), _dot(v, av)
    nonzero = m01 != 0
    theta = (m11 - m00) / (2 * jnp.where(nonzero, m01, 1))
    t = jnp.where(nonzero, jnp.where(theta >= 0, 1.0, -1.0) / (jnp.abs(theta) + jnp.sqrt(theta * theta + 1)), 0)
    t = t.astype(dtype)
    c = jax.lax.rsqrt(t * t + 1)
    s = t * c
    mu_p, mu_q = m00 - t * m01, m11 + t * m01
    x_p = [c * x - s * y for x, y in zip(u, v)]
    x_q = [s * x + c * y for x, y in zip(u, v)]
    swap = mu_p > mu_q
    mu_lo, mu_hi = jnp.where(swap, mu_q, mu_p), jnp.where(swap, mu_p, mu_q)
    x_lo = [jnp.where(swap, y, x) for x, y in zip(x_p, x_q)]
    x_hi = [jnp.where(swap, x, y) for x, y in zip(x_p, x_q)]
    lam = _dot(w, apply(w))

    values_low = [mu_lo, mu_hi, lam]  # the isolated eigenvalue is the largest
    values_high = [lam, mu_lo, mu_hi]  # ... or the smallest
    vectors_low = [x_lo, x_hi, w]
    vectors_high = [w, x_lo, x_hi]
    values = [jnp.where(largest_isolated, x, y) for x, y in zip(values_low, values_high)]
    vectors = [
        [jnp.where(largest_isolated, x, y) for x, y in zip(col_l, col_h)]
        for col_l, col_h in zip(vectors_low, vectors_high)
    ]
    eigenvalues = jnp.stack(values) * safe_scale
    eigenvectors = jnp.stack([jnp.stack(col) for col in vectors], axis=-1)
    return eigenvalues, eigenvectors


# Up to this size the solvers' matrices are diagonalised by `_jacobi_eigh`, in plain
# JAX: under `vmap` jaxlib 0.10's LAPACK kernels split a large batch over XLA's
# intra-op thread pool and wait inside it (`jax::ParallelBatchMap`), and a vmapped
# solve of 1024 SE(3) fits hung there for good (every thread parked; reproduced with
# `mj.least_squares` after `mj.batch_minimise` in one process).
# Larger matrices (dense paths up to `_newton.OPERATOR_THRESHOLD`) keep LAPACK.
JACOBI_MAX_SIZE = 8
# The most cyclic sweeps. Jacobi converges quadratically once the off-diagonal is
# small; sweeps stop when it is below eps times the matrix (tests/test_eigh.py checks
# residuals, orthogonality and eigenvalues against NumPy within 100 eps).
_JACOBI_MAX_SWEEPS = 30


def _jacobi_eigh(matrix: Float[Array, "n n"]) -> tuple[Float[Array, " n"], Float[Array, "n n"]]:
    """The eigendecomposition of a small symmetric matrix by cyclic Jacobi rotations
    (Golub & Van Loan, *Matrix Computations*, Algorithm 8.5.3), eigenvalues
    ascending, after scaling by the largest entry (no overflow or underflow)."""
    n = matrix.shape[-1]
    scale = jnp.max(jnp.abs(matrix), initial=0.0)
    safe_scale = jnp.where(scale > 0, scale, 1)
    a = 0.5 * (matrix + matrix.T) / safe_scale
    pairs = [(p, q) for p in range(n - 1) for q in range(p + 1, n)]
    first = jnp.array([p for p, _ in pairs])
    second = jnp.array([q for _, q in pairs])

    def rotate(k, carry):
        a, v = carry
        p, q = first[k], second[k]
        apq, app, aqq = a[p, q], a[p, p], a[q, q]
        off = apq != 0
        tau = (aqq - app) / jnp.where(off, 2 * apq, 1)
        t = jnp.where(tau >= 0, 1, -1) / (jnp.abs(tau) + jnp.sqrt(1 + tau**2))
        t = jnp.where(off & jnp.isfinite(t), t, 0)
        c = 1 / jnp.sqrt(1 + t**2)
        s = t * c
        # A ← Jᵀ A J, V ← V J with J the rotation in the (p, q) plane.
        column_p, column_q = a[:, p], a[:, q]
        a = a.at[:, p].set(c * column_p - s * column_q).at[:, q].set(s * column_p + c * column_q)
        row_p, row_q = a[p, :], a[q, :]
        a = a.at[p, :].set(c * row_p - s * row_q).at[q, :].set(s * row_p + c * row_q)
        vector_p, vector_q = v[:, p], v[:, q]
        v = v.at[:, p].set(c * vector_p - s * vector_q).at[:, q].set(s * vector_p + c * vector_q)
        return a, v

    eps = jnp.finfo(a.dtype).eps
    diagonal = jnp.eye(n, dtype=bool)

    def unconverged(carry):
        a, _, sweeps = carry
        off = jnp.sum(jnp.where(diagonal, 0, a**2))
        return (off > eps**2 * jnp.sum(a**2)) & (sweeps < _JACOBI_MAX_SWEEPS)

    def sweep(carry):
        a, v, sweeps = carry
        # A loop over the pairs, not an unrolled sweep: unrolled, the solver's program
        # compiled in twice the time for about 10 % less run time (SE(3), n = 6).
        a, v = jax.lax.fori_loop(0, len(pairs), rotate, (a, v))
        return a, v, sweeps + 1

    a, v, _ = jax.lax.while_loop(unconverged, sweep, (a, jnp.eye(n, dtype=a.dtype), jnp.array(0)))
    eigenvalues = jnp.diagonal(a)
    order = jnp.argsort(eigenvalues)
    return eigenvalues[order] * safe_scale, v[:, order]


def _perturbation_rule(eigh):
    """`eigh` with its derivative given by first-order perturbation theory, as in
    `jnp.linalg.eigh`'s own rule: with Ȧ' = Vᵀ Ȧ V, λ̇ = diag(Ȧ') and
    V̇ = V (F ∘ Ȧ'), Fᵢⱼ = 1/(λⱼ − λᵢ) off the diagonal. Where two eigenvalues are
    exactly equal their eigenvectors have no derivative; F is 0 there (JAX's rule
    gives infinity), so a function of V loses the terms that mix those two vectors,
    and nothing turns into NaN.

    A rule rather than the derivative of the computation: reverse mode cannot pass
    through Jacobi's `while_loop` at all, and through the closed form's square roots
    and divisions it is NaN at a repeated eigenvalue; differentiating through the
    solver's iterations (`optimistix.RecursiveCheckpointAdjoint`) needs both."""
    decomposition = jax.custom_jvp(eigh)

    @decomposition.defjvp
    def rule(primals, tangents):
        (matrix,), (tangent,) = primals, tangents
        eigenvalues, vectors = decomposition(matrix)
        gaps = eigenvalues[None, :] - eigenvalues[:, None]
        reciprocal = jnp.where(gaps != 0, 1 / jnp.where(gaps != 0, gaps, 1), 0)
        rotated = vectors.T @ (0.5 * (tangent + tangent.T)) @ vectors
        return (eigenvalues, vectors), (jnp.diagonal(rotated), vectors @ (reciprocal * rotated))

    return decomposition


_EIGH_3X3 = _perturbation_rule(_eigh_3x3)
_JACOBI_EIGH = _perturbation_rule(_jacobi_eigh)


def symmetric_eigh(a: Float[Array, "n n"]) -> tuple[Float[Array, " n"], Float[Array, "n n"]]:
    """Eigenvalues (ascending) and orthonormal eigenvectors (columns) of a symmetric
    matrix: directly for 1×1, in closed form for 3×3, by Jacobi rotations up to
    `JACOBI_MAX_SIZE`, by `jnp.linalg.eigh` otherwise."""
    if a.shape == (3, 3):
        return _EIGH_3X3(a)
    if a.shape == (1, 1):
        return a[0], jnp.ones_like(a)
    if 1 < a.shape[-1] <= JACOBI_MAX_SIZE:
        return _JACOBI_EIGH(a)
    return jnp.linalg.eigh(a)
