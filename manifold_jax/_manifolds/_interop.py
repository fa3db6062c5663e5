"""jaxlie objects as starting points of the solvers.

The conversions of single points are the points' own methods (`SO3.from_jaxlie`,
`SE3.as_jaxlie`, `SO3.from_scipy`, ...; recognising a jaxlie object never imports
jaxlie: `_foreign.py`). This module converts whole pytrees, both ways, around a solve.

**The chart of a jaxlie starting point.** A solve started from a jaxlie `SO3` or `SE3`
runs on this library's point of the same rotation or motion, with this library's
chart, and hands back jaxlie objects: the objective receives them at every
evaluation and `sol.value` is one. The chart is therefore

- `SO3`: R0·exp(J(ω)), the same as jaxlie's right `rplus` (`R0 @ jaxlie.SO3.exp(ω)`);
- `SE3`: ⟨R0·exp(J(ω)), T0 + t⟩ with tangent (ω, t), t in the world frame (eq. 10).
  This is *not* jaxlie's `rplus` (`T0 @ jaxlie.SE3.exp(ξ)`, a group exponential with
  tangent (translation, rotation)), so `sol.stats["hessian"]`, `mj.covariance` and any
  tangent vector read off a solve are in the (ω, t) chart, in that order.

The solutions are the same either way: a minimum does not depend on the chart.
"""

import functools as ft
import inspect
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
from jaxtyping import PyTree

from ._foreign import is_jaxlie, jaxlie_group
from ._se3 import SE3
from ._so3 import SO3


def to_point(x: Any) -> SO3 | SE3:
    """This library's point for a jaxlie `SO3` or `SE3`, the quaternion renormalised (a
    NaN stays a NaN rather than raising, so that a bad problem in a batch only fails its
    own solve)."""
    group = jaxlie_group(x)
    if group == "SO3":
        return SO3.from_jaxlie(x)
    if group == "SE3":
        return SE3.from_jaxlie(x)
    if group is not None:
        raise TypeError(f"manifold_jax has no {group}: only jaxlie SO3 and SE3 convert to points here.")
    raise TypeError(f"expected a jaxlie SO3 or SE3, got {type(x).__name__}.")


def from_point(point: SO3 | SE3, cls: type) -> Any:
    """The jaxlie object of class `cls` (jaxlie's `SO3` or `SE3`, or a subclass) for a
    point. The arrays are passed as they are (no renormalisation), so a round trip
    through `to_point` changes a unit quaternion only by rounding."""
    if isinstance(point, SO3):
        return cls(wxyz=point.wxyz)
    if isinstance(point, SE3):
        return cls(wxyz_xyz=point.as_jaxlie().wxyz_xyz)
    raise TypeError(f"only SO3 and SE3 points convert to jaxlie; got {type(point).__name__}.")


def to_points(tree: PyTree) -> PyTree:
    """`tree` with every jaxlie `SO3`/`SE3` replaced by this library's point."""
    return jax.tree.map(lambda x: to_point(x) if is_jaxlie(x) else x, tree, is_leaf=is_jaxlie)


def _structure(template: PyTree) -> tuple[Any, tuple[type | None, ...]] | None:
    """The treedef of `template` with its jaxlie objects as leaves, and the class of
    each leaf (None for the others); None when it holds no jaxlie object."""
    leaves, treedef = jax.tree.flatten(template, is_leaf=is_jaxlie)
    classes = tuple(type(leaf) if is_jaxlie(leaf) else None for leaf in leaves)
    if all(cls is None for cls in classes):
        return None
    return treedef, classes


def _restore(tree: PyTree, treedef: Any, classes: tuple[type | None, ...]) -> PyTree:
    subtrees = treedef.flatten_up_to(tree)
    return jax.tree.unflatten(
        treedef, [sub if cls is None else from_point(sub, cls) for sub, cls in zip(subtrees, classes)]
    )


def like(tree: PyTree, template: PyTree) -> PyTree:
    """`tree`, a pytree of this library's points, with each point converted back to the
    jaxlie class at the same place in `template` (the inverse of `to_points`)."""
    structure = _structure(template)
    return tree if structure is None else _restore(tree, *structure)


class _WithJaxlie(eqx.Module):
    """The user's objective, handed jaxlie objects where its `y0` had them.

    The structure is static (a treedef and classes, no arrays), so two calls with the
    same `fn` and the same kind of `y0` are equal and share a compilation."""

    fn: Callable
    treedef: Any = eqx.field(static=True)
    classes: tuple = eqx.field(static=True)

    def __call__(self, y, args):
        return self.fn(_restore(y, self.treedef, self.classes), args)


def accepts_jaxlie(solve: Callable) -> Callable:
    """Lets an entry point `solve(fn, y0, ...)` take jaxlie objects in `y0`: it solves
    on this library's points, calls `fn` with jaxlie objects, and returns them in
    `sol.value` (the chart: see this module's docstring)."""
    signature = inspect.signature(solve)
    fn_name, y0_name = list(signature.parameters)[:2]

    @ft.wraps(solve)
    def wrapper(*args, **kwargs):
        bound = signature.bind(*args, **kwargs)
        structure = _structure(bound.arguments[y0_name])
        if structure is None:
            return solve(*args, **kwargs)
        bound.arguments[fn_name] = _WithJaxlie(bound.arguments[fn_name], *structure)
        bound.arguments[y0_name] = to_points(bound.arguments[y0_name])
        sol = solve(*bound.args, **bound.kwargs)
        return eqx.tree_at(lambda s: s.value, sol, _restore(sol.value, *structure))

    return wrapper
