"""Cholesky factors of the small symmetric matrices of a dense step, column by column.

For the tangent sizes of the dense path (up to `_eigh.JACOBI_MAX_SIZE`) the factor and
its triangular solves are loops over the n columns (rows), each iteration a few
whole-vector operations: under `vmap` they run as vector arithmetic over the batch,
with no LAPACK call per problem (whose batched LU hung under `vmap`, see
`_eigh.JACOBI_MAX_SIZE`) and no data-dependent trip count. A loop rather than the
entries written out, because the program stays small and compiles faster, which the
first call of every solve pays (`benchmarks/cholesky_step.py` measures both).
"""

import jax.numpy as jnp
from jax import lax
from jaxtyping import Array, Bool, Float


def cholesky(matrix: Float[Array, "n n"]) -> tuple[Float[Array, "n n"], Bool[Array, ""]]:
    """L with L Lᵀ = `matrix`, lower triangular, by outer-product elimination; and
    whether every pivot was positive and finite, i.e. whether the factor exists.

    Where it does not, each failed pivot is replaced by 1, so that the factor and
    everything computed from it stay finite (a NaN in a branch that `jnp.where` leaves
    unused still poisons the gradient through it); the caller must not use it then."""
    rows = jnp.arange(matrix.shape[-1])

    def eliminate(j, carry):
        lower, remaining, exists = carry  # `remaining`: the Schur complement still to factor
        pivot = remaining[j, j]
        usable = jnp.isfinite(pivot) & (pivot > 0)
        column = jnp.where(rows >= j, remaining[:, j], 0) / jnp.sqrt(jnp.where(usable, pivot, 1))
        remaining = remaining - column[:, None] * column[None, :]
        return lower.at[:, j].set(column), remaining, exists & usable

    lower, _, exists = lax.fori_loop(0, rows.size, eliminate, (jnp.zeros_like(matrix), matrix, jnp.array(True)))
    return lower, exists


def solve_lower(lower: Float[Array, "n n"], rhs: Float[Array, "n ..."]) -> Float[Array, "n ..."]:
    """X with L X = `rhs` (forward substitution), for one right-hand side or columns."""

    def substitute(i, x):
        known = jnp.sum(jnp.expand_dims(lower[i], tuple(range(1, rhs.ndim))) * x, axis=0)
        return x.at[i].set((rhs[i] - known) / lower[i, i])

    return lax.fori_loop(0, lower.shape[-1], substitute, jnp.zeros_like(rhs))


def solve_upper(lower: Float[Array, "n n"], rhs: Float[Array, " n"]) -> Float[Array, " n"]:
    """x with Lᵀ x = `rhs` (back substitution)."""
    n = lower.shape[-1]

    def substitute(k, x):
        i = n - 1 - k
        return x.at[i].set((rhs[i] - jnp.sum(lower[:, i] * x)) / lower[i, i])

    return lax.fori_loop(0, n, substitute, jnp.zeros_like(rhs))


def cholesky_solve(lower: Float[Array, "n n"], rhs: Float[Array, " n"]) -> Float[Array, " n"]:
    """x with L Lᵀ x = `rhs`."""
    return solve_upper(lower, solve_lower(lower, rhs))


def inverse_diagonal(lower: Float[Array, "n n"]) -> Float[Array, " n"]:
    """The diagonal of (L Lᵀ)⁻¹ = L⁻ᵀ L⁻¹: the squared norms of the columns of L⁻¹."""
    inverse = solve_lower(lower, jnp.eye(lower.shape[-1], dtype=lower.dtype))
    return jnp.sum(inverse**2, axis=0)
