"""The entry points: `minimise`, `maximise` and `least_squares`."""

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import PyTree

from .._manifolds._interop import accepts_jaxlie
from .._manifolds._manifold import tangent_dim
from . import _compress as _compressed
from ._adjoint import ImplicitAdjoint
from ._evidence import NOT_A_MINIMUM
from ._least_squares import LevenbergMarquardt
from ._losses import AbstractLoss
from ._newton import Newton
from ._robust import robust_least_squares


def check_solve_inputs(y0: PyTree, adjoint: optx.AbstractAdjoint, max_steps: int | None = None) -> None:
    """The refusals every entry point makes before tracing: `max_steps`, half-precision
    points, and optimistix's ambient implicit adjoint (wrong on a manifold)."""
    if max_steps is not None and (
        isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)) or max_steps < 1
    ):
        raise ValueError(f"max_steps must be a positive integer or None; got {max_steps!r}.")
    for leaf in jax.tree.leaves(y0):
        dtype = jnp.asarray(leaf).dtype
        if jnp.issubdtype(dtype, jnp.floating) and jnp.finfo(dtype).bits < 32:
            raise ValueError(
                f"manifold_jax solves in float32 or float64; y0 has a {dtype} leaf, whose "
                "precision (about 3 significant digits) cannot resolve a Newton step. "
                "Cast y0 and args to float32."
            )
    if type(adjoint) is optx.ImplicitAdjoint:
        raise ValueError(
            "optimistix.ImplicitAdjoint differentiates the ambient condition grad f(y) = 0, "
            "which is false at an optimum on a manifold, and gives wrong derivatives. "
            "Use manifold_jax.ImplicitAdjoint() (the default), or "
            "optimistix.RecursiveCheckpointAdjoint()."
        )


def _check_scalar_objective(fn: Callable, y0: PyTree, args: PyTree, has_aux: bool) -> None:
    """A batch of costs from a batched point is B problems, not one: say so at trace time."""
    out = jax.eval_shape(fn, y0, args)
    value = out[0] if has_aux else out
    shape = getattr(value, "shape", ())
    if shape != ():
        raise ValueError(
            f"the objective must return a scalar; it returned shape {shape}. For a batch of "
            "independent problems use mj.batch_minimise (or jax.vmap over mj.minimise); "
            "a batched point given to mj.minimise is one point of a product manifold."
        )


_NOT_A_MINIMUM_MESSAGE = (
    "manifold_jax: the solve stopped at a point that is not shown to be a minimum: the "
    "trust radius collapsed before the gradient was small (an objective that is "
    "non-finite or discontinuous near the point, or a tolerance below its rounding "
    "level), or a pure Newton step converged to a saddle or a maximum. With "
    "throw=False, sol.stats['checks'] says which check of a minimum failed, and "
    "grad_norm and min_eigenvalue describe the point."
)


_DISAGREES_MESSAGE = (
    "manifold_jax: the compressed form of the objective disagrees with the objective at "
    "the solution, so the solution is not shown to be a minimum of the objective as "
    "written; pass compress=False (and please report the objective)."
)


def _solve(solve: Callable, *solve_args, throw: bool, **kwargs) -> optx.Solution:
    """Run an optimistix entry point with throw=False and raise afterwards, so that a
    stop without evidence of a minimum gets a message of its own."""
    return _raise(solve(*solve_args, throw=False, **kwargs), throw)


def _raise(sol: optx.Solution, throw: bool) -> optx.Solution:
    if throw:
        sol = eqx.error_if(sol, sol.result == NOT_A_MINIMUM, _NOT_A_MINIMUM_MESSAGE)
        sol = sol.result.error_if(sol, sol.result != optx.RESULTS.successful)
    return sol


@eqx.filter_jit
def _minimise(fn, y0, args, solver, max_steps, throw, adjoint, has_aux, options, compress) -> optx.Solution:
    """`minimise` as one compiled program. The compression is decided and its tensors
    built while this is traced, so an eager call pays for them once per objective and
    input shapes, and a compressed solve ends with the user's objective itself: its
    value is the one reported, and a disagreement with the compressed value (which an
    exact compression never gives) withdraws `successful`; any other outcome is kept."""
    compressed = None
    if compress is not False and not has_aux:
        compressed = _compressed.compress(fn, y0, args, tangent_dim(y0), force=compress is True)
    if compressed is None:
        return _solve(
            optx.minimise, fn, solver, y0, args, options,
            has_aux=has_aux, max_steps=max_steps, adjoint=adjoint, throw=throw,
        )  # fmt: skip
    compressed_fn, compressed_args = compressed
    sol = optx.minimise(
        compressed_fn, solver, y0, compressed_args, options, max_steps=max_steps, adjoint=adjoint, throw=False
    )
    value, agrees = _compressed.agreement(fn, args, sol.value, compressed_args, sol.stats["value"])
    # Only a success needs the evidence: a solve that already failed (a NaN start is
    # `nonfinite`) keeps its own reason.
    disagrees = jnp.logical_not(agrees) & (sol.result == optx.RESULTS.successful)
    if throw:
        sol = eqx.error_if(sol, disagrees, _DISAGREES_MESSAGE)
    result = optx.RESULTS.where(disagrees, NOT_A_MINIMUM, sol.result)
    sol = eqx.tree_at(lambda s: (s.result, s.stats), sol, (result, {**sol.stats, "value": value}))
    return _raise(sol, throw)


@accepts_jaxlie  # jaxlie SO3/SE3 in y0: solved on mj points, returned as jaxlie
def minimise(
    fn: Callable[[PyTree, Any], Any],
    y0: PyTree,
    args: PyTree = None,
    *,
    solver: optx.AbstractMinimiser | None = None,
    max_steps: int | None = 256,
    throw: bool = True,
    adjoint: optx.AbstractAdjoint | None = None,
    has_aux: bool = False,
    options: dict[str, Any] | None = None,
    compress: bool | None = None,
) -> optx.Solution:
    """Minimise `fn(y, args)` over the manifold of `y0`.

    **Arguments:**

    - `fn`: the objective, `fn(y, args) -> scalar` (or `(scalar, aux)` with `has_aux`).
    - `y0`: the starting point: an `SO3`, `SE3`, `S2`, `Line3`, an array, or any
        pytree of them (a product manifold).
    - `args`: data for `fn`; the solution is differentiable with respect to it.
    - `solver`: default `mj.Newton()` (safeguarded Newton).
    - `max_steps`: the most steps; running out is reported as
        `optimistix.RESULTS.nonlinear_max_steps_reached`.
    - `throw`: raise on failure (`True`), or report it in `sol.result` (`False`; use
        this under `vmap` so that one failing problem does not stop the others).
    - `adjoint`: how to differentiate the solution; default `mj.ImplicitAdjoint()`.
    - `has_aux`: `fn` returns `(value, aux)`; `sol.aux` is the aux at the solution.
    - `options`: passed to the solver at every step, as optimistix does; `mj.Newton`
        reads `"block_colouring"` on its Hessian-vector path (its `hessian` argument).
    - `compress`: solve an exact fixed-size form of `fn` when `fn` is a polynomial of
        degree ≤ 4 in the point's leaves (a sum of squared distances of rotated points,
        say), so that each step costs the same for 20 points or 2000. `None`
        (default): in float64, when the static analysis of the traced `fn` finds it
        exact and estimates it cheaper (decided from shapes, once per objective and
        input shapes; a large point such as a pose graph is never analysed); `True`:
        whenever it is exact, float32 included; `False`: never. Same solutions and
        exact derivatives either way, and `stats["value"]` is always `fn`'s own
        (`manifold_jax/_solver/_compress.py`).

    **Returns:**

    An `optimistix.Solution`: `sol.value` has the type of `y0`; `sol.stats` holds
    `num_steps`, `value` (f at the solution), `grad_norm`, `hessian` (the chart Hessian
    at the solution), `min_eigenvalue` and `max_eigenvalue` (a negative
    `min_eigenvalue` means a saddle, not a minimum) and `num_accepted_steps`. For large
    tangent spaces, where `mj.Newton` works with Hessian-vector products (its
    `hessian` argument), there is no `hessian` and the two eigenvalues are Lanczos
    estimates.

    ```python
    import jax, jax.numpy as jnp
    import manifold_jax as mj

    v = jax.random.normal(jax.random.key(0), (20, 3))
    u = mj.SO3.exp(jnp.array([0.1, 0.2, 0.3])).apply(v)

    def cost(r, data):
        u, v = data
        return jnp.sum((u - r.apply(v)) ** 2)

    sol = mj.minimise(cost, mj.SO3.identity(), (u, v))
    sol.value.as_matrix(), sol.stats["num_steps"]
    ```
    """
    solver = Newton() if solver is None else solver
    adjoint = ImplicitAdjoint() if adjoint is None else adjoint
    check_solve_inputs(y0, adjoint, max_steps)
    _check_scalar_objective(fn, y0, args, has_aux)
    return _minimise(fn, y0, args, solver, max_steps, throw, adjoint, has_aux, options, compress)


class _Negated(eqx.Module):
    fn: Callable
    has_aux: bool

    def __call__(self, y, args):
        out = self.fn(y, args)
        if self.has_aux:
            value, aux = out
            return -value, aux
        return -out


def maximise(
    fn: Callable[[PyTree, Any], Any],
    y0: PyTree,
    args: PyTree = None,
    *,
    solver: optx.AbstractMinimiser | None = None,
    max_steps: int | None = 256,
    throw: bool = True,
    adjoint: optx.AbstractAdjoint | None = None,
    has_aux: bool = False,
    options: dict[str, Any] | None = None,
    compress: bool | None = None,
) -> optx.Solution:
    """Maximise `fn(y, args)`: `minimise` on −fn, with the stats of fn itself.

    `sol.stats["value"]` is the maximised value, `hessian` the Hessian of `fn` (negative
    definite at a strict maximum); a positive `max_eigenvalue` means not a maximum.
    Arguments as for `minimise`.
    """
    sol = minimise(
        _Negated(fn, has_aux),
        y0,
        args,
        solver=solver,
        max_steps=max_steps,
        throw=throw,
        adjoint=adjoint,
        has_aux=has_aux,
        options=options,
        compress=compress,
    )
    stats = dict(sol.stats)
    if "value" in stats:
        stats["value"] = -stats["value"]
        if "hessian" in stats:  # absent on the operator path (`mj.Newton`'s **Hessian**)
            stats["hessian"] = -stats["hessian"]
        stats["min_eigenvalue"], stats["max_eigenvalue"] = -stats["max_eigenvalue"], -stats["min_eigenvalue"]
    return eqx.tree_at(lambda s: s.stats, sol, stats)


@accepts_jaxlie  # jaxlie SO3/SE3 in y0: solved on mj points, returned as jaxlie
def least_squares(
    residual_fn: Callable[[PyTree, Any], Any],
    y0: PyTree,
    args: PyTree = None,
    *,
    solver: optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser | None = None,
    max_steps: int | None = 256,
    throw: bool = True,
    adjoint: optx.AbstractAdjoint | None = None,
    has_aux: bool = False,
    options: dict[str, Any] | None = None,
    loss: AbstractLoss | None = None,
    graduated: bool = False,
) -> optx.Solution:
    """Minimise ½Σ r² over the manifold of `y0`, with r = `residual_fn(y, args)` (any
    pytree of arrays).

    `solver` defaults to `mj.LevenbergMarquardt()`; `mj.GaussNewton()` or a minimiser
    such as `mj.Newton()` (on ½Σ r²) work too. Other arguments and the returned
    statistics as for `minimise`, with the Gauss–Newton Hessian JᵀJ in `stats`.

    `loss` (an `mj.losses` loss) makes the cost ½Σᵢ ρ(|rᵢ|²) over residual blocks rᵢ
    (the rows of an (m, k) residual; see `mj.losses`), with Ceres' corrected
    Gauss–Newton model. `graduated=True`, for `GemanMcClure` and `TruncatedQuadratic`,
    minimises it by graduated non-convexity, which needs no good start
    (`manifold_jax/_solver/_robust.py`).
    """
    solver = LevenbergMarquardt() if solver is None else solver
    adjoint = ImplicitAdjoint() if adjoint is None else adjoint
    check_solve_inputs(y0, adjoint, max_steps)
    if loss is not None or graduated:
        return _solve(
            robust_least_squares, residual_fn, y0, args, solver, loss, graduated,
            options=options, max_steps=max_steps, adjoint=adjoint, throw=throw, has_aux=has_aux,
        )  # fmt: skip
    return _solve(
        optx.least_squares,
        residual_fn,
        solver,
        y0,
        args,
        options,
        has_aux=has_aux,
        max_steps=max_steps,
        adjoint=adjoint,
        throw=throw,
    )
