"""The pull-back of an objective to the chart, and its derivatives at ω = 0 (eq. 3).

Everything the solvers know about an objective comes from this module: its value,
gradient g and Hessian H in the chart centred on the current point.
"""

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PyTree, Scalar

from .._manifolds._manifold import retract_second_order, tangent_dim, tangent_dtype


def chart_origin(y: PyTree) -> Float[Array, " n"]:
    """ω = 0, the centre of the chart at `y`."""
    return jnp.zeros((tangent_dim(y),), dtype=tangent_dtype(y))


def pullback(fn: Callable, y: PyTree, args: Any) -> Callable[[Float[Array, " n"]], Any]:
    """ω ↦ fn(R0·exp(J(ω)), args): the objective in the chart centred on `y`.

    The exponential is taken only to second order (`retract_second_order`): g and H
    at ω = 0 are the same as with the exact retraction (the paper's remark after
    eq. 9), and the trigonometry drops out of the derivative computation: faster to
    compile and to run, with the same steps and solutions to rounding
    (`python benchmarks/chart_order.py`).
    """
    return lambda omega: fn(retract_second_order(y, omega), args)


def value_grad_hessian_aux(
    fn: Callable[[PyTree, Any], tuple[Scalar, Any]], y: PyTree, args: Any = None
) -> tuple[Scalar, Float[Array, " n"], Float[Array, "n n"], Any]:
    """(f, g, H, aux) at ω = 0 for an objective returning `(value, aux)`, in one pass:
    forward-over-reverse, the value and gradient carried along as auxiliary outputs."""
    chart_fn = pullback(fn, y, args)

    def gradient(omega):
        (value, aux), grad = jax.value_and_grad(chart_fn, has_aux=True)(omega)
        return grad, (value, grad, aux)

    hessian, (value, grad, aux) = jax.jacfwd(gradient, has_aux=True)(chart_origin(y))
    # Forward-over-reverse is symmetric only up to rounding; the solvers' eigen-
    # decompositions and the adjoint's solve assume exact symmetry.
    hessian = 0.5 * (hessian + hessian.T)
    return value, grad, hessian, aux


def value_grad_aux(
    fn: Callable[[PyTree, Any], tuple[Scalar, Any]], y: PyTree, args: Any = None
) -> tuple[Scalar, Float[Array, " n"], Float[Array, " 0"], Any]:
    """(f, g, ∅, aux) at ω = 0, by one reverse pass: the model of the operator path,
    which never forms H (an empty array stands in its place; `_steihaug.chart_hvp`
    gives its products)."""
    (value, aux), grad = jax.value_and_grad(pullback(fn, y, args), has_aux=True)(chart_origin(y))
    return value, grad, jnp.zeros((0,), grad.dtype), aux


def value_grad_hessian(
    fn: Callable[[PyTree, Any], Scalar], y: PyTree, args: Any = None
) -> tuple[Scalar, Float[Array, " n"], Float[Array, "n n"]]:
    """The value, gradient and Hessian of ω ↦ fn(retract(y, ω), args) at ω = 0 (eq. 3).

    **Arguments:**

    - `fn`: the objective, `fn(y, args) -> scalar`.
    - `y`: the chart centre: a point (`SO3`, ...) or any pytree of points and arrays.
    - `args`: passed to `fn`.

    **Returns:**

    `(f, g, H)`: a scalar, a vector of shape `(tangent_dim(y),)` and a symmetric matrix
    of shape `(tangent_dim(y), tangent_dim(y))`, in the tangent order of `y`.

    ```python
    import jax.numpy as jnp
    import manifold_jax as mj

    fn = lambda r, v: jnp.sum((r.apply(v) - v[::-1]) ** 2)
    f, g, H = mj.value_grad_hessian(fn, mj.SO3.identity(), jnp.eye(3))   # (), (3,), (3, 3)
    ```
    """
    value, grad, hessian, _ = value_grad_hessian_aux(lambda y_, a: (fn(y_, a), None), y, args)
    return value, grad, hessian


def residual_jacobian_aux(
    fn: Callable[[PyTree, Any], tuple[PyTree, Any]], y: PyTree, args: Any = None
) -> tuple[Float[Array, " m"], Float[Array, "m n"], Any]:
    """(r, J, aux) at ω = 0 for a residual function: the flattened residuals and their
    Jacobian in the chart, by forward mode (tangent spaces here are small)."""
    chart_fn = pullback(fn, y, args)

    def flat_residual(omega):
        residual, aux = chart_fn(omega)
        flat = jnp.concatenate([jnp.ravel(r) for r in jax.tree.leaves(residual)])
        return flat, (flat, aux)

    jacobian, (residual, aux) = jax.jacfwd(flat_residual, has_aux=True)(chart_origin(y))
    return residual, jacobian, aux
