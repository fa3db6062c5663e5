"""The abstract point type, and pytrees of points as product manifolds.

A manifold here is what Ceres calls a `Manifold`: a point type with `retract`
(Plus) and `local` (Minus), nothing else. Every solver in this library only ever
calls the pytree functions at the bottom of this file, so a new manifold needs no
solver changes.
"""

import abc
import dataclasses
import math
from typing import Self

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.core import Tracer
from jaxtyping import Array, Float, PyTree


class AbstractManifold(eqx.Module):
    """A point on a smooth manifold, with a chart centred on it.

    Points are pytrees batched by leading axes: a point of `batch_shape` (N,) is a
    product of N points, with a tangent vector of shape (N, tangent_dim).

    Subclasses implement `batch_shape`, `retract`, `local`, `retract_second_order`
    (a cheaper map for the chart derivatives at 0; `return self.retract(tangent)` when
    there is none) and `step_limit` (where their chart stops being trustworthy;
    `return jnp.ones((), tangent.dtype)` when it never does). Every method of the
    chart is abstract, and every concrete manifold final (equinox's abstract-or-final
    rule), so that no default is silently inherited where a manifold needed its own.

    What does not depend on the manifold is given here, generic over the point's arrays
    (each with the batch axes first): a batch indexes, slices and iterates as scipy's
    `Rotation` does (`r[i]`, `r[2:5]`, `len(r)`), and prints its batch shape (a
    single concrete point prints its arrays).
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

    # -- a batch as a sequence, as scipy's `Rotation` ---------------------------------
    # Generic over the point's arrays, each of which has the batch axes first (then its
    # own axes: 4 for a quaternion, 3 for a translation, none for a line's offsets).

    def __len__(self) -> int:
        """The size of the first batch axis; a single point (batch shape ()) has none."""
        if not self.batch_shape:
            raise TypeError(f"a single {type(self).__name__} (batch shape ()) has no len().")
        return self.batch_shape[0]

    def __getitem__(self, index) -> Self:
        """The points at `index` of the batch axes, as NumPy indexes an array of shape
        `batch_shape` (an int, a slice, an integer or boolean array, a tuple of them,
        `...`); the points' own axes are never indexed. Traceable (a traced index is a
        gather). A Python int out of range raises `IndexError`, as in scipy."""
        batch = self.batch_shape
        if not batch:
            raise TypeError(f"a single {type(self).__name__} (batch shape ()) cannot be indexed.")
        key = index if isinstance(index, tuple) else (index,)
        if not any(i is None or i is Ellipsis for i in key):  # else positions are not axes
            for k, (i, size) in enumerate(zip(key, batch)):
                if isinstance(i, (int, np.integer)) and not isinstance(i, bool) and not -size <= i < size:
                    raise IndexError(f"index {i} is out of range for batch axis {k} of size {size}.")

        def take(leaf):
            if not eqx.is_array(leaf):
                return leaf
            if leaf.shape[: len(batch)] != batch:
                raise ValueError(
                    f"{type(self).__name__}: an array of shape {leaf.shape} has not the batch axes {batch}."
                )
            own = leaf.shape[len(batch) :]
            # The point's own axes flattened in front, so that `...` and new axes in the
            # index see only the batch axes.
            flat = jnp.moveaxis(leaf.reshape(batch + (math.prod(own),)), -1, 0)[(slice(None), *key)]
            return jnp.moveaxis(flat, 0, -1).reshape(flat.shape[1:] + own)

        return jax.tree.map(take, self)

    def __iter__(self):
        """The points along the first batch axis (JAX clamps an index out of range, so
        iteration cannot end on an `IndexError` as Python's default would need)."""
        return (self[k] for k in range(len(self)))

    def __repr__(self) -> str:
        """`Name(batch_shape=(…), dtype=…)` for a batch or a traced point, and the
        point's fields, printed as arrays, for a single concrete one."""
        leaves = jax.tree.leaves(self)
        dtype = jnp.result_type(*leaves).name if leaves else "none"
        if self.batch_shape or any(isinstance(leaf, Tracer) for leaf in leaves):
            return f"{type(self).__name__}(batch_shape={self.batch_shape}, dtype={dtype})"
        fields = [(f.name, getattr(self, f.name)) for f in dataclasses.fields(self)]
        return f"{type(self).__name__}(" + ", ".join(f"{name}={_short(value)}" for name, value in fields) + ")"


def _short(value) -> str:
    """An array on one line (NumPy's printing, 6 significant digits); other values as repr."""
    if eqx.is_array(value):
        return np.array2string(np.asarray(value), precision=6, separator=", ", max_line_width=10**6)
    return repr(value)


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
    import jax.numpy as jnp
    import manifold_jax as mj

    assert mj.tangent_dim((mj.SO3.identity(), jnp.zeros(2))) == 5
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
    import jax.numpy as jnp
    import manifold_jax as mj

    y = (mj.SO3.identity(), jnp.zeros(2))
    rotation, offset = mj.retract(y, jnp.array([0.1, 0.0, 0.0, 1.0, 2.0]))   # offset = [1, 2]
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
