"""Fits as a grid: every solver of tests/helpers.py against every problem it can
solve there (optimistix's tests/test_minimise.py is built the same way), the
combinations that do not apply skipped with the reason. Each combination compiles
once: a batch of seeded instances in one `jax.jit` of `jax.vmap` (or of
`batch_minimise` itself), then every instance must report success and lie within
`TOLERANCE` of its oracle's answer.

The grid is compilation-bound (each combination is a new solver loop to compile), so
the solvers marked `sampled` meet only the first problem unless
MANIFOLD_JAX_FULL_GRID=1."""

import os

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from helpers import PROBLEMS, SOLVERS, WAHBA, skip_reason

import manifold_jax as mj

# Instances per combination: a handful, so that the grid stays fast (one compilation
# each) while each solver meets a spread of data and starts.
SIZE = 8

# The solvers stop when the step is at most 1e-10 (1 + |y|) in the max-norm (their
# float64 default); 1e-8 leaves a factor 100 for linear convergence (Gauss–Newton on a
# non-zero residual) and the conditioning of these well-posed problems, while a
# saddle, another basin or an unconverged solve is off by more than 1e-4.
TOLERANCE = 1e-8

FULL_GRID = os.environ.get("MANIFOLD_JAX_FULL_GRID") == "1"


def _cases():
    for solver in SOLVERS:
        for problem in PROBLEMS:
            reason = skip_reason(solver, problem)
            if reason is None and solver.sampled and problem is not PROBLEMS[0] and not FULL_GRID:
                reason = f"{solver.sampled}; MANIFOLD_JAX_FULL_GRID=1 runs it here"
            marks = [pytest.mark.skip(reason=reason)] if reason else []
            yield pytest.param(solver, problem, id=f"{solver.name}-{problem.name}", marks=marks)


@pytest.mark.slow
@pytest.mark.parametrize(("solver", "problem"), list(_cases()))
def test_fit(solver, problem):
    instances = problem.make(problem.seed, SIZE)
    solve = lambda y0, args: solver.solve(problem, y0, args)
    start = instances.near if solver.local else instances.start
    sol = jax.jit(solve if solver.batched else jax.vmap(solve))(start, instances.args)
    successful = np.asarray(sol.result == optx.RESULTS.successful)
    assert successful.all(), f"instances {np.flatnonzero(~successful)} did not succeed"
    error = problem.error(sol.value, instances.answer)
    assert error.shape == (SIZE,)
    assert np.all(error <= TOLERANCE), error


@pytest.mark.slow
def test_pytree_residual():
    """`mj.least_squares` takes a residual that is any pytree of arrays (its docstring):
    a Wahba fit with its residual split into a dict matches the closed form."""
    instances, residual = WAHBA.make(WAHBA.seed, 1), WAHBA.residual
    assert residual is not None
    split = lambda y, args: dict(enumerate(residual(y, args)))
    one = jax.tree.map(lambda x: jnp.asarray(x)[0], (instances.start, instances.args))
    sol = mj.least_squares(split, *one)
    assert WAHBA.error(jax.tree.map(lambda x: x[None], sol.value), instances.answer)[0] <= TOLERANCE
