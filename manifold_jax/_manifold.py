"""The abstract point type, and pytrees of points as product manifolds.

A manifold here is what Ceres calls a `Manifold`: a point type with `retract`
(Plus) and `local` (Minus), nothing else. Every solver in this library only ever
calls the pytree functions at the bottom of this file, so a new manifold needs no
solver changes.
"""

import abc
import math
from typing import Self

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PyTree


class AbstractManifold(eqx.Module):
    """A point on a smooth manifold, with a chart centred on it.

    Points are pytrees batched by leading axes: a point of `batch_shape` (N,) is a
    product of N points, with a tangent vector of shape (N, tangent_dim).

    Subclasses implement `batch_shape`, `retract`, `local`, `retract_second_order`
    (a cheaper map for the chart derivatives at 0; `return self.retract(tangent)` when
    there is none) and `step_limit` (where their chart stops being trustworthy;
    `return jnp.ones((), tangent.dtype)` when it never does). Every method is abstract,
    and every concrete manifold final (equinox's abstract-or-final rule), so that no
    default is silently inherited where a manifold needed its own.
    """

    tangent_dim: eqx.AbstractClassVar[int]

    @property
    @abc.abstractmethod
    def batch_shape(self) -> tuple[int, ...]:
        """The leading batch axes."""

    @abc.abstractmethod
    def retract(self, tangent: Float[Array, "*batch dim"]) -> Self:
        """The point at chart coordinates `tangent` of the chart centred on `self`."""

    @abc.abstractmethod
    def local(self, other: Self) -> Float[Array, "*batch dim"]:
        """The chart coordinates of `other`: the inverse of `retract`."""

    @abc.abstractmethod
    def retract_second_order(self, tangent: Float[Array, "*batch dim"]) -> Self:
        """A map that agrees with `retract` to second order at `tangent = 0`.

        Only its value, first and second derivatives at 0 are ever used (by
        `value_grad_hessian`), so a manifold may return something cheaper than the
        exact retraction here (or the exact retraction itself).
        """

    @abc.abstractmethod
    def step_limit(self, tangent: Float[Array, "*batch dim"]) -> Float[Array, ""]:
        """The largest t ≤ 1 such that `retract(t · tangent)` stays where the chart is
        one-to-one and the solvers' quadratic models can be trusted (1 everywhere for
        a chart that is one-to-one on the whole tangent space)."""


def is_point(x) -> bool:
    """Whether `x` is a manifold point (a leaf of a product manifold)."""
    return isinstance(x, AbstractManifold)


def point_leaves(y: PyTree) -> list:
    return jax.tree.leaves(y, is_leaf=is_point)


def leaf_size(leaf) -> int:
    if is_point(leaf):
        return math.prod(leaf.batch_shape) * leaf.tangent_dim
    return math.prod(jnp.shape(leaf))


def leaf_tangent_shape(leaf) -> tuple[int, ...]:
    if is_point(leaf):
        return tuple(leaf.batch_shape) + (leaf.tangent_dim,)
    return jnp.shape(leaf)


def tangent_dim(y: PyTree) -> int:
    """The dimension of the tangent space of `y`, a point or any pytree of points and
    arrays (arrays are Euclidean; a batch of N points counts N times).

    ```python
    >>> mj.tangent_dim((mj.SO3.identity(), jnp.zeros(2)))
    5
    ```
    """
    return sum(leaf_size(leaf) for leaf in point_leaves(y))


def tangent_dtype(y: PyTree):
    """The floating dtype of tangent vectors at `y`: that of its leaves."""
    return jnp.result_type(*[jnp.asarray(x).dtype for x in jax.tree.leaves(y)])


def split_tangent(y: PyTree, tangent: Float[Array, " n"]) -> list[Array]:
    leaves = point_leaves(y)
    if tangent.shape != (tangent_dim(y),):
        raise ValueError(
            f"tangent vector of shape {tangent.shape} does not fit this point: expected "
            f"({tangent_dim(y)},), the concatenation over jax.tree.leaves."
        )
    pieces, start = [], 0
    for leaf in leaves:
        size = leaf_size(leaf)
        pieces.append(tangent[start : start + size].reshape(leaf_tangent_shape(leaf)))
        start += size
    return pieces


def _retract_with(method: str, y: PyTree, tangent: Float[Array, " n"]) -> PyTree:
    leaves, treedef = jax.tree.flatten(y, is_leaf=is_point)
    new_leaves = [
        getattr(leaf, method)(piece) if is_point(leaf) else leaf + piece.astype(jnp.result_type(leaf))
        for leaf, piece in zip(leaves, split_tangent(y, tangent))
    ]
    return jax.tree.unflatten(treedef, new_leaves)


def retract(y: PyTree, tangent: Float[Array, " n"]) -> PyTree:
    """The retraction of a product manifold: each leaf moves by its slice of the flat
    `tangent` (in `jax.tree.leaves` order; arrays by addition).

    ```python
    >>> y = (mj.SO3.identity(), jnp.zeros(2))
    >>> rotation, offset = mj.retract(y, jnp.array([0.1, 0.0, 0.0, 1.0, 2.0]))
    ```
    """
    return _retract_with("retract", y, tangent)


def retract_second_order(y: PyTree, tangent: Float[Array, " n"]) -> PyTree:
    """`retract`, exact only to second order at 0: used for chart derivatives."""
    return _retract_with("retract_second_order", y, tangent)


def local(y: PyTree, z: PyTree) -> Float[Array, " n"]:
    """The flat tangent vector at `y` that `retract` maps to `z` (inverse of `retract`)."""
    leaves_y, treedef_y = jax.tree.flatten(y, is_leaf=is_point)
    leaves_z, treedef_z = jax.tree.flatten(z, is_leaf=is_point)
    if treedef_y != treedef_z:
        raise ValueError(f"local(y, z) needs points of one structure; got {treedef_y} and {treedef_z}.")
    pieces = [(a.local(b) if is_point(a) else jnp.asarray(b - a)).reshape(-1) for a, b in zip(leaves_y, leaves_z)]
    if not pieces:
        return jnp.zeros((0,))
    dtype = tangent_dtype(y)
    return jnp.concatenate([p.astype(dtype) for p in pieces])


def step_limit(y: PyTree, tangent: Float[Array, " n"]) -> Float[Array, ""]:
    """The largest t ≤ 1 such that `retract(y, t · tangent)` stays within every leaf's
    trusted chart domain (see `AbstractManifold.step_limit`)."""
    limit = jnp.ones((), dtype=tangent.dtype)
    for leaf, piece in zip(point_leaves(y), split_tangent(y, tangent)):
        if is_point(leaf):
            limit = jnp.minimum(limit, leaf.step_limit(piece))
    return limit
