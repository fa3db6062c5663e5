"""Infinite lines in R³, the 4-dof manifold of eq. 12, built on the S² chart."""

from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float, PRNGKeyArray

from .._numerics import check_last_axes, floating, refuse_nonfinite, scaled_norm
from . import _quaternion as quaternion
from ._manifold import AbstractManifold
from ._so3 import SO3
from ._sphere import S2, chart_rotation, relative, rotation_towards


def _rotate_in_plane(
    twist: Float[Array, "*#batch 4"], a: Float[Array, "*#batch"], b: Float[Array, "*#batch"]
) -> tuple[Float[Array, "*batch"], Float[Array, "*batch"]]:
    """(a, b) turned by the rotation about ẑ `twist` = (cos φ/2, 0, 0, sin φ/2); the batch
    axes broadcast."""
    c, s = twist[..., 0], twist[..., 3]
    cos, sin = c**2 - s**2, 2 * c * s
    return a * cos - b * sin, a * sin + b * cos


# A half turn X about x̂: R·X has direction −R ẑ, and R(a x̂ + b ŷ) = R·X(a x̂ − b ŷ).
_HALF_TURN_X = (0.0, 1.0, 0.0, 0.0)


class Line3(AbstractManifold):
    """An infinite line in R³, ⟨v̂, d⟩ = ⟨R ẑ, R(a x̂ + b ŷ)⟩ (eq. 12): its direction
    v̂ = R ẑ and its point d closest to the origin, stored as a rotation `rotation`
    and the offsets `a`, `b` (shape `batch_shape`) in the plane R x̂, R ŷ.

    **Lines are unoriented.** ⟨v̂, d⟩ and ⟨−v̂, d⟩ are the same line (the paper's
    footnote 4), and everything here treats them so: `local(other)` reads `other` in
    whichever orientation is nearer `self`'s direction, so the rotational part has
    |(ωx, ωy)| ≤ π/2 and the chart is one-to-one for |(ωx, ωy)| < π/2; `same_line`
    compares directions up to sign. `.direction` returns the stored orientation R ẑ.

    The chart at ⟨R0, a0, b0⟩ is (ωx, ωy, α, β) ↦ ⟨R0·exp(J(ωx, ωy, 0)), a0 + α,
    b0 + β⟩ (eq. 12): the direction moves by the S² chart (eq. 11) and the offsets
    ride along in the turned frame. `local` is computed geometrically: the rotation
    about ẑ that either point carries (the gauge) does not change the line it finds,
    and two representations of one line, in any gauge and orientation, are 0 apart.

    ```python
    import jax.numpy as jnp
    import manifold_jax as mj

    line = mj.Line3.from_point_direction(jnp.array([1.0, 2.0, 3.0]), jnp.array([0.0, 0.0, 1.0]))
    line.point                                      # ≈ [1, 2, 0]
    line.distance(jnp.array([[1.0, 2.0, 9.0], [4.0, 6.0, 0.0]]))   # ≈ [0, 5]
    ```
    """

    rotation: SO3
    a: Float[Array, "*batch"] = eqx.field(converter=floating)
    b: Float[Array, "*batch"] = eqx.field(converter=floating)
    tangent_dim: ClassVar[int] = 4

    def __check_init__(self):
        # Any: the fields hold arrays, or other leaves inside jax's and equinox's tree transformations.
        shapes: list[Any] = [getattr(x, "shape", None) for x in (self.rotation.wxyz, self.a, self.b)]
        if None not in shapes and not (shapes[0][:-1] == shapes[1] == shapes[2]):
            raise ValueError(
                f"Line3: the rotation has batch shape {shapes[0][:-1]} and a, b have shapes "
                f"{shapes[1]}, {shapes[2]}; they must be equal (broadcast them first)."
            )

    # -- constructors ---------------------------------------------------------------

    @classmethod
    def from_point_direction(
        cls, point: Float[ArrayLike, "*#batch 3"], direction: Float[ArrayLike, "*#batch 3"]
    ) -> "Line3":
        """The line through `point` along `direction` (any length; the two broadcast).

        `.direction` of the result is `direction` normalised (any finite nonzero
        length). Refuses, also under jit, a zero or non-finite direction or a
        non-finite point, and at trace time arrays whose last axis is not 3.
        """
        point = floating(point)
        check_last_axes("Line3.from_point_direction: the point", point, (3,))
        point = refuse_nonfinite("Line3.from_point_direction", "the point", point)
        rotation = rotation_towards("Line3.from_point_direction", direction, what="the direction")
        batch = jnp.broadcast_shapes(point.shape[:-1], rotation.batch_shape)
        point = jnp.broadcast_to(point, batch + (3,))
        rotation = SO3(jnp.broadcast_to(rotation.wxyz, batch + (4,)))
        # Rᵀp has components (a, b, p·v̂): the closest point is R(a x̂ + b ŷ).
        in_frame = rotation.inverse().apply(point)
        return cls(rotation, in_frame[..., 0], in_frame[..., 1])

    @classmethod
    def random(cls, key: PRNGKeyArray, shape: tuple[int, ...] = (), dtype=None) -> "Line3":
        """A uniform direction, with a uniform gauge, and standard normal offsets a, b."""
        rotation_key, offset_key = jax.random.split(key)
        rotation = SO3.random(rotation_key, shape, dtype)
        a, b = jax.random.normal(offset_key, (2,) + tuple(shape), rotation.wxyz.dtype)
        return cls(rotation, a, b)

    @classmethod
    def covering(cls, k: int, centre: Float[ArrayLike, "3"] | None = None, dtype=None) -> "Line3":
        """k deterministic lines through `centre` (default the origin), batch shape
        (k,), whose directions are spread near-uniformly over the *unoriented*
        directions (a hemisphere; v and −v are one line), the first along ẑ: starts
        for `mj.multistart`. A Fibonacci spiral on the hemisphere refined by repulsion
        (`_covering.py`). `k` is a static Python int; dtype defaults to `centre`'s,
        else JAX's float."""
        from ._covering import axes

        if dtype is None and centre is not None:
            dtype = floating(centre).dtype
        dtype = floating(0.0, dtype).dtype
        centre = jnp.zeros(3, dtype) if centre is None else jnp.asarray(centre, dtype)
        return cls.from_point_direction(centre, jnp.asarray(axes(k), dtype))

    # -- the line -------------------------------------------------------------------

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.rotation.batch_shape

    @property
    def direction(self) -> Float[Array, "*batch 3"]:
        """v̂ = R ẑ, a unit vector (in the stored orientation)."""
        return S2(self.rotation).vector

    @property
    def point(self) -> Float[Array, "*batch 3"]:
        """d = R(a x̂ + b ŷ), the point of the line closest to the origin."""
        return self.rotation.apply(jnp.stack([self.a, self.b, jnp.zeros_like(self.a)], axis=-1))

    def displacement(self, points: Float[ArrayLike, "*#batch 3"]) -> Float[Array, "*batch 3"]:
        """The vector from the line to each point, perpendicular to the line: the
        residual of an orthogonal line fit. `points` broadcasts against the line's
        batch shape, e.g. shape (N, 3) for one line."""
        v = self.direction
        offset = jnp.asarray(points) - self.point
        return offset - jnp.sum(offset * v, axis=-1, keepdims=True) * v

    def distance(self, points: Float[ArrayLike, "*#batch 3"]) -> Float[Array, "*batch"]:
        """The perpendicular distance from the line to each point (broadcasting as
        `displacement`). Its gradient is 0, not NaN, at a point on the line."""
        return scaled_norm(self.displacement(points))

    def same_line(self, other: "Line3", atol: float | None = None) -> Bool[Array, "*batch"]:
        """Whether `other` is the same (unoriented) line: |v̂ × v̂'| ≤ atol and
        |d − d'| ≤ atol. The default `atol` is √eps of the dtype."""
        dtype = self.rotation.wxyz.dtype
        tolerance = jnp.sqrt(jnp.finfo(dtype).eps) if atol is None else atol
        parallel = jnp.linalg.norm(jnp.cross(self.direction, other.direction), axis=-1) <= tolerance
        return parallel & (jnp.linalg.norm(self.point - other.point, axis=-1) <= tolerance)

    # -- the chart ------------------------------------------------------------------

    def retract(self, tangent: Float[Array, "*batch 4"]) -> "Line3":
        """⟨R0·exp(J(ωx, ωy, 0)), a0 + α, b0 + β⟩ (eq. 12)."""
        return self._moved(S2.retract, tangent)

    def retract_second_order(self, tangent: Float[Array, "*batch 4"]) -> "Line3":
        return self._moved(S2.retract_second_order, tangent)

    def _moved(self, direction_chart, tangent: Float[Array, "*batch 4"]) -> "Line3":
        # The direction moves by the S² chart; the offsets are added in its turned frame.
        tangent = tangent.astype(self.a.dtype)
        direction = direction_chart(S2(self.rotation), tangent[..., :2])
        return Line3(direction.rotation, self.a + tangent[..., 2], self.b + tangent[..., 3])

    def local(self, other: "Line3") -> Float[Array, "*batch 4"]:  # pyright: ignore[reportIncompatibleMethodOverride]  # the base's `other: Self`, which pyright reads as AbstractManifold; a concrete Module is final
        """(ωx, ωy, α, β), |(ωx, ωy)| ≤ π/2, with `self.retract(·)` the line `other`.

        `other` is first turned to the orientation nearer self's direction (a half
        turn about x̂, which maps (a, b) to (a, −b)). Then R0ᵀR1 = swing ⊗ twist: the
        swing is exp(J(ωx, ωy, 0)), and the twist τ about ẑ relates the frames,
        R1 = R0·exp(J(ωx, ωy, 0))·τ, so other's offsets in the retracted frame are
        (a1, b1) turned by τ. Re-gauging `other` changes τ and (a1, b1) together and
        leaves the result unchanged.
        """
        q = relative(self.rotation, other.rotation)
        w, x, y, z = jnp.moveaxis(q, -1, 0)
        # v̂0·v̂1 = (R0ᵀR1 ẑ)_z = w² + z² − x² − y².
        flip = w**2 + z**2 < x**2 + y**2
        # After the flip w² + z² ≥ ½, so the swing–twist split is far from degenerate.
        flipped = quaternion.multiply(q, jnp.asarray(_HALF_TURN_X, q.dtype))
        omega, twist = chart_rotation(jnp.where(flip[..., None], flipped, q))
        a, b = _rotate_in_plane(twist, other.a, jnp.where(flip, -other.b, other.b))
        return jnp.concatenate([omega, (a - self.a)[..., None], (b - self.b)[..., None]], axis=-1)

    def step_limit(self, tangent: Float[Array, "*batch 4"]) -> Float[Array, ""]:
        # Only the direction's chart is bounded; the offsets are global coordinates.
        return S2(self.rotation).step_limit(tangent[..., :2])
