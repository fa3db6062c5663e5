"""A choice made for the whole batch under `vmap`: the cheap route for every problem,
the expensive one only for the problems the cheap one cannot serve."""

from collections.abc import Callable

import jax
import jax.numpy as jnp
from jaxtyping import Array, PyTree

from .._numerics import tree_where

# Under `vmap`, `cheap_unless` runs the fallback on chunks of this fraction of the
# batch, as many as the problems that need it fill.
_FALLBACK_CHUNKS = 16


def cheap_unless(
    cheap: Callable[[PyTree], tuple[Array, PyTree]], fallback: Callable[[PyTree], PyTree], operands: PyTree
):
    """`out` of `exact, out = cheap(operands)` where `exact`, else `fallback(operands)`:
    for a fast route that knows when its answer is the fallback's.

    Under `vmap` a `lax.cond` on a batched predicate runs both branches for every
    problem, so the fallback would be paid always. Here the cheap route runs for every
    problem, and the fallback only for those whose cheap answer is not exact: they are
    gathered into chunks of 1/`_FALLBACK_CHUNKS` of the batch, one chunk per iteration
    of a loop, so that a step where a few problems need it pays a chunk, and one where
    all do pays about what the whole batch would.

    Differentiated, it is the plain choice `jnp.where(exact, out, fallback(operands))`
    (the batch-level loop has no reverse mode), so both functions must have finite
    derivatives wherever they are evaluated. `operands` must hold every array both
    functions read (a closed-over tracer of an outer `vmap` would not be batched
    here)."""

    def plain(operands):
        exact, out = cheap(operands)
        return tree_where(exact, out, fallback(operands))

    @jax.custom_jvp
    @jax.custom_batching.custom_vmap
    def run(operands):
        exact, out = cheap(operands)
        return jax.lax.cond(exact, lambda: out, lambda: fallback(operands))

    run.defjvp(lambda primals, tangents: jax.jvp(plain, primals, tangents))

    @run.def_vmap
    def run_batched(axis_size, in_batched, operands):
        # `in_batched` mirrors `operands` with lists for tuples: rebuild it on theirs.
        batched = jax.tree.unflatten(jax.tree.structure(operands), jax.tree.leaves(in_batched))
        in_axes = (jax.tree.map(lambda b: 0 if b else None, batched),)
        exact, out = jax.vmap(cheap, in_axes=in_axes)(operands)
        chunk = -(-axis_size // _FALLBACK_CHUNKS)

        def next_chunk(carry):
            pending, out = carry
            # The pending problems' indices; past the last, `axis_size`: an index that
            # gathers a clipped copy and scatters nowhere.
            (index,) = jnp.nonzero(pending, size=chunk, fill_value=axis_size)
            chosen = jax.tree.map(lambda x, b: jnp.take(x, index, axis=0, mode="clip") if b else x, operands, batched)
            answers = jax.vmap(fallback, in_axes=in_axes)(chosen)
            out = jax.tree.map(lambda o, a: o.at[index].set(a, mode="drop"), out, answers)
            return pending.at[index].set(False, mode="drop"), out

        _, out = jax.lax.while_loop(lambda carry: jnp.any(carry[0]), next_chunk, (~exact, out))
        return out, jax.tree.map(lambda _: True, out)

    return run(operands)
