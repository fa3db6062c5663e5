"""Gradient-based training with manifold parameters, e.g. with optax.

A first-order optimiser such as optax's only ever sees arrays: the tangent vectors of
the parameters. So each manifold leaf of the parameters is represented, for the
optimiser, by an array of its tangent shape, and the update is applied by retracting
that leaf:

```python
import jax, jax.numpy as jnp
import optax
import manifold_jax as mj

v = jax.random.normal(jax.random.key(0), (50, 3))
batch = (mj.SO3.exp(jnp.array([0.3, -0.2, 0.1])).apply(v) + 1.0, v)
loss = lambda params, batch: jnp.mean((batch[0] - params[0].apply(batch[1]) - params[1]) ** 2)

params = (mj.SO3.identity(), jnp.zeros(3))
tx = optax.adam(1e-2)
state = tx.init(mj.zero_tangent(params))          # each point → its tangent array
grads = mj.tangent_grad(loss)(params, batch)      # the chart gradient, same structure
updates, state = tx.update(grads, state, mj.zero_tangent(params))
params = mj.apply_updates(params, updates)        # retract each point
```

The gradient is that of the chart at the current parameters (eq. 3, first order
only): for an `SO3` leaf it is ∂/∂ω L(R·exp(J(ω))) at ω = 0, in the body frame.
Adaptive optimisers (Adam and the like) keep their moment estimates in these tangent
coordinates from step to step without transporting them between the charts of
successive points. That is the usual practice for Lie groups and harmless near
convergence, where successive charts nearly agree, but it makes Adam on a manifold
depend on the chart chosen.
"""

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Array, PyTree

from ._interop import like, to_points
from ._manifold import (
    is_point,
    leaf_tangent_shape,
    retract,
    retract_second_order,
    split_tangent,
    tangent_dim,
    tangent_dtype,
)

_BRIDGE = (
    "Give the optimiser tangents, never points: state = tx.init(mj.zero_tangent(params)); "
    "updates, state = tx.update(mj.tangent_grad(loss)(params, ...), state, mj.zero_tangent(params)); "
    "params = mj.apply_updates(params, updates) (optax.apply_updates adds arrays leafwise and "
    "cannot move a point)."
)


def _leaf_dtype(leaf):
    return tangent_dtype(leaf) if is_point(leaf) else jnp.result_type(leaf)


def _structured(params: PyTree, flat: Array) -> PyTree:
    """A flat tangent vector at `params` as a pytree: each point → an array of shape
    batch_shape + (tangent_dim,) in its own dtype, each array → its own shape."""
    leaves, treedef = jax.tree.flatten(params, is_leaf=is_point)
    pieces = [piece.astype(_leaf_dtype(leaf)) for leaf, piece in zip(leaves, split_tangent(params, flat))]
    return jax.tree.unflatten(treedef, pieces)


def _flat(params: PyTree, tangent: PyTree) -> Array:
    """The inverse of `_structured`, checking that each leaf has its tangent shape."""
    points, treedef = jax.tree.flatten(params, is_leaf=is_point)
    try:
        pieces = treedef.flatten_up_to(tangent)
    except (ValueError, TypeError) as error:
        raise ValueError(
            f"the updates do not have the structure of mj.zero_tangent(params) ({error}); {_BRIDGE}"
        ) from None
    for leaf, piece in zip(points, pieces):
        if is_point(piece):
            # The optimiser was given the points themselves: tx.init(params) makes its
            # state, and then its updates, of quaternions, and a step in R⁴ leaves SO(3).
            raise ValueError(
                f"the updates hold a manifold point ({type(piece).__name__}) where its tangent "
                f"array belongs: the optimiser was given the points themselves. {_BRIDGE}"
            )
        if jnp.shape(piece) != leaf_tangent_shape(leaf):
            raise ValueError(
                f"a tangent of shape {jnp.shape(piece)} for a parameter whose tangent shape is "
                f"{leaf_tangent_shape(leaf)}; use mj.zero_tangent(params) for the structure."
            )
    if not pieces:
        return jnp.zeros((0,), tangent_dtype(params))
    dtype = jnp.result_type(*[jnp.asarray(p).dtype for p in pieces])
    return jnp.concatenate([jnp.ravel(jnp.asarray(p, dtype)) for p in pieces])


def zero_tangent(params: PyTree) -> PyTree:
    """The zero tangent vector at `params`, in the structure of `params`: every point
    (`SO3`, `SE3`, ...) becomes a zero array of shape batch_shape + (tangent_dim,)
    (e.g. (3,) for an `SO3`, (6,) for an `SE3`), every array a zero array of its shape;
    dtypes are the leaves' own.

    This is the structure optax works on: pass it to `tx.init` and as the `params` of
    `tx.update`.

    A jaxlie `SO3` or `SE3` leaf is this library's point of the same rotation or
    motion (`_interop.py`): a tangent of shape (..., 3) or (..., 6) in this library's
    chart, not its stored `wxyz` (whose zero array would let optax step in the
    ambient R⁴, off the rotations). `tangent_grad` and `apply_updates` take jaxlie
    leaves the same way.

    ```python
    import jax.numpy as jnp
    import manifold_jax as mj

    mj.zero_tangent((mj.SO3.identity(), jnp.zeros(2)))   # (Array([0., 0., 0.]), Array([0., 0.]))
    ```
    """
    params = to_points(params)
    return _structured(params, jnp.zeros((tangent_dim(params),), tangent_dtype(params)))


def tangent_grad(fn: Callable[..., Any], has_aux: bool = False) -> Callable[..., PyTree]:
    """The chart gradient of `fn` with respect to its first argument, a pytree of
    points and arrays: `tangent_grad(fn)(params, *args)` is the gradient of
    ω ↦ fn(retract(params, ω), *args) at ω = 0, in the structure of
    `zero_tangent(params)` (eq. 3; for an array leaf, its ordinary gradient).

    **Arguments:**

    - `fn`: `fn(params, *args, **kwargs) -> scalar` (or `(scalar, aux)` with `has_aux`).
    - `has_aux`: as for `jax.grad`: the function returns `(grad, aux)`.

    **Returns:**

    A function of `(params, *args, **kwargs)`, traceable under jit, vmap and grad.
    """

    def grad_fn(params, *args, **kwargs):
        # jaxlie leaves: differentiated on this library's points, handed to fn as jaxlie.
        points = to_points(params)
        # The second-order retraction has the same first derivative at 0, without
        # trigonometry (see `_chart.pullback`).
        pulled = lambda omega: fn(like(retract_second_order(points, omega), params), *args, **kwargs)
        out = jax.grad(pulled, has_aux=has_aux)(jnp.zeros((tangent_dim(points),), tangent_dtype(points)))
        if has_aux:
            grad, aux = out
            return _structured(points, grad), aux
        return _structured(points, out)

    return grad_fn


def apply_updates(params: PyTree, updates: PyTree) -> PyTree:
    """`params` moved by `updates` (a tangent vector in the structure of
    `zero_tangent(params)`, e.g. from optax's `tx.update`): each point is retracted,
    R·exp(J(ω)) for an `SO3`, and each array has its update added. The manifold
    counterpart of `optax.apply_updates`; each leaf keeps its dtype (and a jaxlie leaf
    its class).
    """
    points = to_points(params)
    return like(retract(points, _flat(points, updates)), params)
