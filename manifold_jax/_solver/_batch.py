"""Many problems at once: `batch_minimise`, a vmapped `minimise`, sharded over devices
and optionally solved in chunks.

The layout of a batch of B problems on D devices, in chunks of at most C:

    B problems ─pad→ D shards (one per device, by `shard_map`)
                     └→ each shard: K chunks in sequence (`lax.map`)
                                    └→ each chunk: one vmapped solve loop

Why each layer is what it is:

- **vmap of the whole solve.** Under `vmap` a `while_loop` runs until its slowest
  lane is done, the finished lanes frozen by a select (`docs/design.md`, fact 3), so
  every problem gets exactly the iterates of its own solve, and a problem that fails
  (NaN data, say) only reports it in its own `result`.
- **`shard_map` over a 1-D mesh**, not automatic sharding of the vmapped loop: with
  automatic sharding the loop's stopping test is one global reduction, which makes
  every device wait for every other at every step. Under `shard_map` each device runs
  its own loop on its own shard and stops when *its* slowest problem is done.
- **`lax.map` over chunks**, not a Python loop: it is one compiled program (compiled
  once, whatever B), it works under an outer `jit`, `grad` and `vmap`, and it holds
  the solver's working memory of one chunk at a time. A side effect is welcome: each
  chunk's loop stops at *its* slowest problem, not the batch's. (A host loop over
  jitted chunks is what the command line uses instead, to stream files larger than
  the device and to report progress; see `_cli/_solve.py`.)
- **Padding** (to D · K · chunk problems) repeats the *last* problem, never zeros:
  zeros can be an invalid problem (a NaN, a singular Hessian), while a copy of a real
  one is exactly as well posed as the original, and it usually lands in the
  original's own chunk, where it cannot lengthen the loop.
"""

import functools as ft
from collections.abc import Callable, Sequence
from typing import Any, cast

import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jax.sharding import Mesh, PartitionSpec
from jaxtyping import PyTree

from .._manifolds._interop import accepts_jaxlie
from .._numerics import tree_where
from ._adjoint import ImplicitAdjoint
from ._minimise import check_solve_inputs, minimise
from ._newton import Newton

try:  # jax ≥ 0.6 has `jax.shard_map` with `check_vma`; older releases only the experimental one.
    from jax import shard_map as _shard_map

    _NO_REPLICATION_CHECK: dict[str, Any] = {"check_vma": False}
except ImportError:  # pragma: no cover - depends on the installed jax
    from jax.experimental.shard_map import shard_map as _shard_map

    _NO_REPLICATION_CHECK = {"check_rep": False}


_AXIS = "batch"

# The default chunk on CPU devices, for two measured reasons (Wahba fits, float64):
# - speed: chunks of about 10³ are faster than one batch of 10⁴ or more (a chunk's
#   solver state stays in cache, and each chunk stops at its own slowest problem;
#   `python benchmarks/batch_throughput.py` and `scaling.py`);
# - a deadlock: several CPU devices in one process (`--xla_force_host_platform_
#   device_count`, the way to test sharding without accelerators) share one thread
#   pool, and jaxlib 0.10's batched LAPACK kernels (the Hessians' eigendecompositions)
#   split a large batch over that pool and wait inside it, so every pool thread can
#   end up waiting: 4 simulated devices hung at 1500 problems per device, and not in
#   chunks of 1024 (10⁴ and 4·10⁴ problems). (The same wait hung one device too, in
#   LM's batched LU; the small dense models now avoid LAPACK, `_eigh.JACOBI_MAX_SIZE`,
#   but larger ones and users' own batched `jnp.linalg` calls do not.)
# On accelerators a shard is one batch: they want all the parallel work at once.
CPU_CHUNK = 1024


def _fixed_trip_loop(cond_fun, body_fun, init_val, *, max_steps, **kwargs):
    """A drop-in for optimistix's `while_loop` that always runs `max_steps` iterations
    (a `lax.scan`), freezing the carry once `cond_fun` is false: the iterates, and so
    the results, are those of the `while_loop`; only the loop's trip count is fixed."""
    del kwargs
    if max_steps is None:
        raise ValueError("batch_minimise(fixed_steps=True) needs an integer max_steps.")

    def step(carry, _):
        return tree_where(cond_fun(carry), body_fun(carry), carry), None

    final, _ = jax.lax.scan(step, init_val, None, length=max_steps)
    return final


class _FixedSteps(optx.AbstractAdjoint):
    """Wraps an adjoint so that the solve loop it runs has a fixed trip count.

    optimistix's adjoints append the `while_loop` they want to the solve's inputs
    (`inputs + (while_loop,)`, optimistix `_iterate.py`); this swaps it for
    `_fixed_trip_loop`, so the derivatives are still those of the wrapped adjoint.
    """

    adjoint: optx.AbstractAdjoint

    def apply(self, primal_fn, rewrite_fn, inputs, tags):
        def fixed_trip_primal(primal_inputs):
            *rest, _ = primal_inputs
            return primal_fn((*rest, _fixed_trip_loop))

        return self.adjoint.apply(fixed_trip_primal, rewrite_fn, inputs, tags)


def _batch_size(dynamic: PyTree) -> int:
    leaves = jax.tree.leaves(dynamic)
    if not leaves:
        raise ValueError("batch_minimise: y0 and args hold no arrays, so there is no batch axis.")
    sizes = {leaf.shape[0] if leaf.ndim else None for leaf in leaves}
    if None in sizes or len(sizes) != 1:
        shapes = sorted({str(leaf.shape) for leaf in leaves})
        raise ValueError(
            "batch_minimise: every array in y0 and args needs the same leading batch axis; "
            f"got shapes {', '.join(shapes)}."
        )
    (size,) = sizes
    return cast(int, size)  # not None: refused above


def chunk_layout(batch_size: int, num_devices: int, chunk_size: int | None) -> tuple[int, int]:
    """(chunks per device, problems per chunk). Chunks are balanced (their sizes differ
    by at most one before padding), so the padding is at most about one problem per
    chunk, not up to a whole chunk."""
    per_device = -(-batch_size // num_devices)
    num_chunks = 1 if chunk_size is None else -(-per_device // chunk_size)
    return num_chunks, -(-per_device // num_chunks)


def pad_with_last(x, padded_size: int):
    """`x` lengthened along its first axis to `padded_size` by copies of its last entry."""
    extra = padded_size - x.shape[0]
    if extra == 0:
        return x
    return jnp.concatenate([x, jnp.repeat(x[-1:], extra, axis=0)])


def split_solution(sol: optx.Solution) -> tuple[PyTree, eqxi.Static]:
    """The solution's arrays, and the rest as a pytree node without leaves.

    vmap, `lax.map` and `shard_map` carry arrays only; the rest (the solver state's
    static fields, stats["max_steps"]) is the same for every problem, and `eqxi.Static`
    carries it through them unbatched, as `eqx.filter_vmap` does, for `join_solution`
    to put back: nothing leaves a trace except through its outputs."""
    dynamic, static = eqx.partition(sol, eqx.is_array)
    return dynamic, eqxi.Static(static)


def join_solution(parts: tuple[PyTree, eqxi.Static]) -> optx.Solution:
    """The inverse of `split_solution`, batched or not."""
    dynamic, static = parts
    return eqx.combine(dynamic, static.value)


def solve_in_chunks(solve: Callable, problems: PyTree, num_chunks: int, per_chunk: int, groups: int = 1) -> PyTree:
    """`solve` (vmapped over a chunk) over `groups` contiguous blocks (one per device) of
    `num_chunks` chunks of `per_chunk` problems each: the k-th step of a `lax.map`
    solves the k-th chunk of every block at once."""
    if num_chunks == 1:
        return solve(problems)
    per_group = num_chunks * per_chunk

    def to_chunks(x):
        x = x.reshape(groups, num_chunks, per_chunk, *x.shape[1:]).swapaxes(0, 1)
        return x.reshape(num_chunks, groups * per_chunk, *x.shape[3:])

    def from_chunks(x):
        x = x.reshape(num_chunks, groups, per_chunk, *x.shape[2:]).swapaxes(0, 1)
        return x.reshape(groups * per_group, *x.shape[3:])

    return jax.tree.map(from_chunks, jax.lax.map(solve, jax.tree.map(to_chunks, problems)))


@eqx.filter_jit
def _batch_solve(fn, dynamic, static, solver, max_steps, adjoint, has_aux, options, chunk_size, devices, compress=None):
    batch_size = _batch_size(dynamic)
    num_chunks, per_chunk = chunk_layout(batch_size, len(devices), chunk_size)
    per_device = num_chunks * per_chunk
    padded = jax.tree.map(ft.partial(pad_with_last, padded_size=len(devices) * per_device), dynamic)
    # Arrays inside `fn` (an equinox Module's parameters, say) are inputs like the
    # problems, so that the derivative rule below sees them.
    fn_arrays, fn_static = eqx.partition(fn, eqx.is_array)

    def solve_one(fn_arrays, problem):
        y0, args = eqx.combine(problem, static)
        sol = minimise(
            eqx.combine(fn_arrays, fn_static),
            y0,
            args,
            solver=solver,
            max_steps=max_steps,
            throw=False,
            adjoint=adjoint,
            has_aux=has_aux,
            options=options,
            compress=compress,
        )
        return split_solution(sol)

    def solve_all(fn_arrays, problems, groups=1):
        solve = jax.vmap(ft.partial(solve_one, fn_arrays))
        return solve_in_chunks(solve, problems, num_chunks, per_chunk, groups)

    @jax.custom_jvp
    def solve_sharded(fn_arrays, problems):
        spec = PartitionSpec(_AXIS)
        return _shard_map(
            ft.partial(solve_all, fn_arrays),
            mesh=Mesh(np.asarray(devices), (_AXIS,)),
            in_specs=(spec,),
            out_specs=spec,
            **_NO_REPLICATION_CHECK,
        )(problems)

    @solve_sharded.defjvp
    def solve_sharded_jvp(primals, tangents):
        # Differentiating *through* shard_map trips equinox's closure conversion (inside
        # optimistix's implicit_jvp: the argument structs differ in their sharding), so
        # the derivative is taken outside it: the solution's tangent depends only on
        # the solution and the data (the implicit function theorem in the chart), and
        # a solve started *at* the solution has it. That solve takes a step or two, on
        # the same arrays, with XLA's automatic sharding, and only under differentiation.
        fn_arrays, (_, args) = primals
        fn_arrays_dot, (_, args_dot) = tangents
        solved, rest = solve_sharded(fn_arrays, primals[1])
        y_star = jax.lax.stop_gradient(solved.value)
        restart = lambda f, a: solve_all(f, (y_star, a), groups=len(devices))[0]  # noqa: E731
        _, solved_dot = jax.jvp(restart, (fn_arrays, args), (fn_arrays_dot, args_dot))
        return (solved, rest), (solved_dot, rest)

    if len(devices) == 1:
        solved, rest = solve_all(fn_arrays, padded)
    else:
        solved, rest = solve_sharded(fn_arrays, padded)
    if len(devices) * per_device != batch_size:
        # An uneven slice of a sharded array comes back replicated on every device;
        # without padding the answers stay sharded like the problems.
        solved = jax.tree.map(lambda x: x[:batch_size], solved)
    return join_solution((solved, rest))


@accepts_jaxlie  # jaxlie SO3/SE3 in y0: solved on mj points, returned as jaxlie
def batch_minimise(
    fn: Callable[[PyTree, Any], Any],
    y0: PyTree,
    args: PyTree = None,
    *,
    solver: optx.AbstractMinimiser | None = None,
    max_steps: int | None = 256,
    adjoint: optx.AbstractAdjoint | None = None,
    has_aux: bool = False,
    options: dict[str, Any] | None = None,
    chunk_size: int | None = None,
    devices: Sequence[jax.Device] | None = None,  # pyright: ignore[reportInvalidTypeForm]  # a class, which jax exports by assignment
    fixed_steps: bool = False,
    compress: bool | None = None,
) -> optx.Solution:
    """Minimise `fn(y, args)` for a batch of B independent problems at once.

    Every array in `y0` and `args` carries a leading batch axis of length B (other
    leaves, such as Python numbers, are shared by all problems). Problem i is
    `mj.minimise(fn, y0[i], args[i], throw=False)`: one problem's failure is reported in
    its own `sol.result[i]` and never raises or disturbs the others.

    With several devices the batch is split over them (`shard_map` on a 1-D mesh);
    each device runs its own solve loop and stops when its own slowest problem is
    done. The answers are those of the single-device solve: bitwise for batches of
    the same shape, and otherwise up to the last bits that XLA's differently
    vectorised code for another batch size may change (which can move a converged
    answer by up to the solver's tolerance).

    **Arguments:**

    - `fn`, `solver`, `max_steps`, `adjoint`, `has_aux`, `options`, `compress`: as for
        `mj.minimise`. Pass the same `fn` object on every call: it is part of the
        compilation cache key.
    - `y0`: the starting points, batched: e.g. `mj.SO3(wxyz)` with `wxyz` of shape
        (B, 4), or any pytree of batched points and arrays.
    - `args`: the data, batched along the first axis of every array.
    - `chunk_size`: solve at most this many problems at a time on each device (a
        sequential `lax.map` over balanced chunks), which bounds the working memory
        for very large B. Each chunk's loop stops at its own slowest problem, so
        chunks also save time when convergence speeds vary. `None` (default): 1024
        on CPU devices (faster than one batch from about 10⁴ problems on, whose state
        leaves the caches; and it avoids a jaxlib
        deadlock with several CPU devices; see `CPU_CHUNK`), the whole shard on
        accelerators. Same answers, up to the last bits (see below).
    - `devices`: the devices to shard over; default `jax.devices()` (all of them,
        on every host). Pass `[jax.devices()[0]]` for a single-device solve.
    - `fixed_steps`: run exactly `max_steps` iterations of the loop (a `lax.scan`)
        instead of a `while_loop` that stops when every problem of the chunk is done.
        Problems that converge earlier are frozen, so the answers are those of the
        `while_loop`, and a problem that needed more steps reports
        `nonlinear_max_steps_reached`. The cost is always `max_steps` iterations,
        without a stopping test per iteration (on a GPU that test is a device-to-host
        transfer; unmeasured here). On CPU the cost follows the iterations run, so
        fixed steps never won there: at `max_steps` equal to the slowest problem's
        steps they cost what the `while_loop` costs, and more beyond
        (measured by `python benchmarks/batch_throughput.py`: run it on the machine at
        hand).

    **Returns:**

    An `optimistix.Solution` whose `value`, `result`, `aux`, `stats` and `state` carry
    the batch axis: `sol.result[i]`, `sol.stats["num_steps"][i]` and so on are those
    of problem i (`sol.result == optx.RESULTS.successful` is a boolean mask).

    ```python
    import jax, jax.numpy as jnp
    import optimistix as optx
    import manifold_jax as mj

    def cost(r, data):
        u, v = data
        return jnp.sum((u - r.apply(v)) ** 2)

    B, n = 100, 10
    v = jax.random.normal(jax.random.key(0), (B, n, 3))
    u = mj.SO3.random(jax.random.key(1), (B, 1)).apply(v)
    data = (u, v)                          # u, v of shape (B, n, 3)
    y0 = mj.SO3.identity((B,))
    sol = mj.batch_minimise(cost, y0, data)
    ok = sol.result == optx.RESULTS.successful
    ```

    **Several hosts.** After `jax.distributed.initialize()`, `jax.devices()` lists the
    devices of every process, and the default shards over all of them. Then call
    `batch_minimise` on every process with *global* arrays, e.g. made by
    `jax.make_array_from_process_local_data(NamedSharding(Mesh(jax.devices(),
    ("batch",)), PartitionSpec("batch")), local_rows)`; the answers are global
    arrays too (`jax.experimental.multihost_utils.process_allgather` brings them to
    every host). The problems are independent, so the simpler alternative needs no
    communication at all: give each process its own rows and pass
    `devices=jax.local_devices()`.
    """
    solver = Newton() if solver is None else solver
    adjoint = ImplicitAdjoint() if adjoint is None else adjoint
    check_solve_inputs(y0, adjoint, max_steps)
    if fixed_steps:
        if max_steps is None:
            raise ValueError("batch_minimise(fixed_steps=True) needs an integer max_steps.")
        adjoint = _FixedSteps(adjoint)
    if chunk_size is not None:
        if isinstance(chunk_size, bool) or not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1:
            raise ValueError(f"batch_minimise: chunk_size must be a positive integer or None; got {chunk_size!r}.")
        chunk_size = int(chunk_size)
    devices = tuple(jax.devices() if devices is None else devices)
    if not devices:
        raise ValueError("batch_minimise: devices is empty.")
    if chunk_size is None and all(d.platform == "cpu" for d in devices):
        chunk_size = CPU_CHUNK
    dynamic, static = eqx.partition((y0, args), eqx.is_array)
    solve = ft.partial(_batch_solve, fn, static=static, solver=solver, max_steps=max_steps, adjoint=adjoint,
                       has_aux=has_aux, options=options, chunk_size=chunk_size, devices=devices,
                       compress=compress)  # fmt: skip
    if _batch_size(dynamic) == 0:  # (a clear error now for a bad batch, rather than from inside the trace)
        return _empty_solution(solve, dynamic)
    return solve(dynamic)


def _empty_solution(solve: Callable, dynamic: PyTree) -> optx.Solution:
    """The solution of an empty batch: the structure of a one-problem solve, every array
    with a leading axis of length 0."""
    one = jax.tree.map(lambda x: jnp.zeros((1, *x.shape[1:]), x.dtype), dynamic)
    is_struct = lambda x: isinstance(x, jax.ShapeDtypeStruct)
    empty = lambda x: jnp.zeros((0, *x.shape[1:]), x.dtype) if is_struct(x) else x
    return jax.tree.map(empty, eqx.filter_eval_shape(solve, one), is_leaf=is_struct)
