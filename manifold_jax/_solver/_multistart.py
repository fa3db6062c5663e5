"""`multistart`: the best of K local solves, run as one batch.

Newton's method, safeguarded or not, converges to the optimum of the basin it starts
in. Objectives on SO(3) with several local optima (the paper's eq. 5 has up to eight
critical points per sign pattern; a similarity fitted with a raw scale has a spurious
branch at negative scale and the rotation turned by π) need starts in every basin:
`mj.SO3.covering(K)` and friends give starts whose largest gap is tabulated, and this
solves from all of them at once and keeps the best.

Why it is built this way:

- **One vmapped batch of K solves**, not a loop: the K solves share one compiled loop,
  and under an outer `vmap` over problems the batch is problems × K.
- **Selection by an integer index** (the best successful start's), then indexing every
  array of the batched solution with it: the index carries no derivative, so the
  derivative of the result is that of the chosen solve (its implicit adjoint; the
  other K − 1 solves receive zero cotangents).
- **Chunks** (`chunk_size`) reuse `batch_minimise`'s layout helpers: a `lax.map` over
  balanced chunks, padded by repeating the last entry, with the solution's static
  parts put back afterwards.
"""

import functools as ft
from collections.abc import Callable
from typing import Any, cast

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import PyTree

from .._manifolds._interop import accepts_jaxlie
from .._manifolds._manifold import is_point, point_leaves
from ._batch import CPU_CHUNK, chunk_layout, join_solution, pad_with_last, solve_in_chunks, split_solution
from ._minimise import maximise as _maximise, minimise as _minimise


def _leading_size(tree: PyTree, name: str) -> int:
    leaves = jax.tree.leaves(tree)
    sizes = {jnp.shape(leaf)[0] if jnp.ndim(leaf) else None for leaf in leaves}
    if not leaves or None in sizes or len(sizes) != 1:
        shapes = sorted({str(jnp.shape(leaf)) for leaf in leaves})
        raise ValueError(f"multistart: every array in {name} needs the same leading axis; got shapes {shapes}.")
    (size,) = sizes
    return cast(int, size)  # not None: refused above


def _num_starts(starts: PyTree) -> int:
    """K of `starts`, refusing (one line) a start that is not a batch: a point of
    batch shape () or a list of unbatched points, which would otherwise be split along
    the quaternion's (or the vector's) own axis."""
    for leaf in point_leaves(starts):
        if is_point(leaf) and not leaf.batch_shape:
            raise ValueError(
                f"multistart: starts must be K starting points stacked along a leading axis (batch shape "
                f"(K,), e.g. mj.SO3.covering(K)); got a point of batch shape () (an mj.{type(leaf).__name__}). "
                "Stack single starts with jax.tree.map(lambda *x: jnp.stack(x), *starts)."
            )
    return _leading_size(starts, "starts")


def _check_one_problem(fn: Callable, start: PyTree, problem_args: PyTree) -> None:
    """With `batched=True`: `fn` traced once on a start and the first problem's args
    (every array of args without its leading axis), so that args which are one problem,
    not a batch of them, are refused with one line instead of an error deep in `fn`."""
    try:
        eqx.filter_eval_shape(fn, start, problem_args)
    except Exception as error:
        shapes = sorted({str(jnp.shape(leaf)) for leaf in jax.tree.leaves(eqx.filter(problem_args, eqx.is_array))})
        raise ValueError(
            "multistart: with batched=True every array in args needs a leading axis of B problems, and fn "
            f"is called with one problem's args (here of shapes {shapes}); fn failed on them with "
            f"{type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}"
        ) from error


def _chunked(solve: Callable, batch: PyTree, chunk_size: int | None) -> PyTree:
    """`jax.vmap(solve)(batch)`, at most `chunk_size` entries at a time (a `lax.map`
    over balanced chunks, padded by repeating the last entry)."""
    dynamic, static = eqx.partition(batch, eqx.is_array)
    size = _leading_size(dynamic, "the batch")
    num_chunks, per_chunk = chunk_layout(size, 1, chunk_size)
    padded = jax.tree.map(ft.partial(pad_with_last, padded_size=num_chunks * per_chunk), dynamic)

    def solve_entry(entry):
        return split_solution(solve(eqx.combine(entry, static)))

    solved, rest = solve_in_chunks(jax.vmap(solve_entry), padded, num_chunks, per_chunk)
    if num_chunks * per_chunk != size:
        solved = jax.tree.map(lambda x: x[:size], solved)
    return join_solution((solved, rest))


# Two starts reach "the same" optimum when their values differ by at most this times the
# objective's scale (the largest |f| at the starts and the solutions): well above the
# rounding of a converged value (eps times the size of the terms summed), well below
# the gap between distinct optima of a well-posed problem.
def _value_tolerance(dtype) -> float:
    return float(np.sqrt(jnp.finfo(dtype).eps))


def _select(sols: optx.Solution, start_values, maximise: bool) -> optx.Solution:
    """The best successful solve of a batch of K, with `num_starts` and
    `starts_at_best` added to its stats."""
    values = sols.stats["value"]
    sign = -1 if maximise else 1
    finite = jnp.isfinite(values)
    ok = (sols.result == optx.RESULTS.successful) & finite
    score = jnp.where(finite, sign * values, jnp.inf)
    # The best successful start; if none succeeded, the best start whatever its result
    # (its non-successful result is then the answer's, and throw=True raises on it).
    index = jnp.where(jnp.any(ok), jnp.argmin(jnp.where(ok, score, jnp.inf)), jnp.argmin(score))
    index = jax.lax.stop_gradient(index)
    best = jax.tree.map(lambda x: x[index] if eqx.is_array(x) else x, sols)
    scale = jnp.maximum(
        jnp.max(jnp.where(finite, jnp.abs(values), 0)),
        jnp.max(jnp.where(jnp.isfinite(start_values), jnp.abs(start_values), 0)),
    )
    close = jnp.abs(values - best.stats["value"]) <= _value_tolerance(values.dtype) * scale
    stats = dict(best.stats)
    stats["num_starts"] = jnp.asarray(values.shape[0])
    stats["starts_at_best"] = jnp.sum(ok & close)
    return eqx.tree_at(lambda s: s.stats, best, stats)


@accepts_jaxlie  # jaxlie SO3/SE3 in starts: solved on mj points, returned as jaxlie
def multistart(
    fn: Callable[[PyTree, Any], Any],
    starts: PyTree,
    args: PyTree = None,
    *,
    maximise: bool = False,
    solver: optx.AbstractMinimiser | None = None,
    max_steps: int | None = 256,
    throw: bool = True,
    adjoint: optx.AbstractAdjoint | None = None,
    has_aux: bool = False,
    options: dict[str, Any] | None = None,
    chunk_size: int | None = None,
    batched: bool = False,
    compress: bool | None = None,
) -> optx.Solution:
    """Minimise (or maximise) `fn(y, args)` from each of K starting points, as one
    batch, and return the best solution.

    Each start is `mj.minimise(fn, start, args, throw=False)` (`mj.maximise` with
    `maximise=True`). The answer is the successful solve with the lowest value (the
    highest when maximising); if none succeeded, the solve of the start with the best
    finite value, with its non-successful `result` (a start with NaN data is never
    chosen while another succeeded). Works under `jit` and `vmap`; the solution is
    differentiable with respect to `args`, with the derivative of the chosen solve
    (the choice itself is piecewise constant).

    **Arguments:**

    - `fn`, `solver`, `max_steps`, `adjoint`, `has_aux`, `options`, `compress`: as for
        `mj.minimise` (the compression is decided once, for one start's shapes).
    - `starts`: K starting points: any point pytree whose arrays all have the leading
        axis K, e.g. `mj.SO3.covering(24)`, or `(mj.SO3.covering(24), jnp.ones(24))`
        for a product. `mj.SO3.covering`, `mj.S2.covering` and `mj.Line3.covering`
        spread K starts near-uniformly: an optimum whose basin contains a ball as
        large as the largest gap between them (the covering radius) is always found.
    - `args`: the data, shared by the K solves (or, with `batched=True`, B problems).
    - `maximise`: maximise `fn` instead.
    - `throw`: raise if the chosen solve failed, i.e. if no start succeeded (`False`:
        report it in `sol.result`; use this under `vmap`).
    - `chunk_size`: solve at most this many starts at a time (a `lax.map` over
        balanced chunks), which bounds the working memory. With `batched=True`, at
        most about this many solves (problems × K) at a time; the default there is
        `batch_minimise`'s (1024 on CPU, one batch on accelerators).
    - `batched`: every array in `args` has a leading axis of B independent problems,
        all solved from the same `starts`; the answer carries the axis B. This is
        `jax.vmap` over problems with `batch_minimise`-style chunks of whole problems
        (each chunk's loop stops at its own slowest solve).

    **Returns:**

    An `optimistix.Solution` of the chosen solve, with its `value`, `result` and
    stats (`num_steps` and the others of `mj.minimise`), plus `stats["num_starts"]`
    (K) and `stats["starts_at_best"]`: how many successful starts reached the best
    value, within √eps times the objective's scale (the largest |f| at the starts and
    solutions). Few starts at the best value mean the best basin is narrow, and more
    starts may find a better one.

    ```python
    import jax, jax.numpy as jnp
    import manifold_jax as mj

    def cost(r, data):                             # the paper's eq. 5: Σ (uᵢᵀ R vᵢ)²
        u, v = data
        return jnp.sum(jnp.sum(u * r.apply(v), axis=-1) ** 2)

    data = tuple(jax.random.normal(jax.random.key(0), (2, 20, 3)))
    sol = mj.multistart(cost, mj.SO3.covering(24), data, maximise=True)
    sol.value, sol.stats["starts_at_best"]
    ```
    """
    size = _num_starts(starts)
    if chunk_size is not None and (not isinstance(chunk_size, int) or chunk_size < 1):
        raise ValueError(f"multistart: chunk_size must be a positive integer or None; got {chunk_size!r}.")
    entry = _maximise if maximise else _minimise
    solve_options: dict[str, Any] = dict(
        solver=solver,
        max_steps=max_steps,
        throw=False,
        adjoint=adjoint,
        has_aux=has_aux,
        options=options,
        compress=compress,
    )

    def one_problem(problem_args, starts_chunk):
        sols = _chunked(lambda y0: entry(fn, y0, problem_args, **solve_options), starts, starts_chunk)
        start_values = eqx.filter_vmap(lambda y0: fn(y0, problem_args))(starts)
        if has_aux:
            start_values = start_values[0]
        sol = _select(sols, start_values, maximise)
        if throw:
            sol = sol.result.error_if(sol, sol.result != optx.RESULTS.successful)
        return sol

    if not batched:
        return one_problem(args, chunk_size)
    _leading_size(args, "args (batched=True)")
    first = lambda tree: jax.tree.map(lambda x: x[0] if eqx.is_array(x) else x, tree)  # noqa: E731
    _check_one_problem(fn, first(starts), first(args))
    if chunk_size is None and jax.default_backend() == "cpu":
        chunk_size = CPU_CHUNK
    problems_per_chunk = None if chunk_size is None else max(1, chunk_size // size)
    return _chunked(lambda a: one_problem(a, None), args, problems_per_chunk)
