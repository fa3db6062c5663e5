"""The sphere S² as unit vectors v = R ẑ, with the chart of eq. 11.

A point stores a whole rotation R0 although only v = R0 ẑ matters: the rotation about
ẑ that R0 carries (the *gauge*) is an arbitrary choice, and every result here is
independent of it. The chart (ωx, ωy) ↦ R0·exp(J(ωx, ωy, 0)) ẑ only ever turns ẑ
about axes in the xy-plane, so the gauge is never updated, only carried.

The swing–twist split below is shared with `Line3`, whose direction is a point of S².
"""

from typing import ClassVar

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from .._numerics import check_last_axes, floating, refuse_nonfinite, safe_norm, scaled
from . import _quaternion as quaternion
from ._manifold import AbstractManifold
from ._so3 import SO3, rotation_step_limit


def _in_plane(omega: Float[Array, "*batch 2"]) -> Float[Array, "*batch 3"]:
    """(ωx, ωy) ↦ (ωx, ωy, 0): the rotation vectors of the S² chart (eq. 11)."""
    return jnp.concatenate([omega, jnp.zeros_like(omega[..., :1])], axis=-1)


def rotation_towards(name: str, vector: Float[ArrayLike, "*batch 3"], what: str = "the vector") -> SO3:
    """A rotation R with R ẑ = v/|v|: the shortest one from ẑ, or, for v in the lower
    hemisphere, the shortest one from −ẑ after a half turn about x̂.

    Any finite nonzero |v| is accepted: v is scaled by its largest entry before it is
    normalised (`scaled`). Refuses (raising, also under jit) a vector that is zero or
    not finite, and, at trace time, one whose last axis is not 3; `name` and `what`
    say where, in the messages.
    """
    v = floating(vector)
    check_last_axes(f"{name}: {what}", v, (3,))
    v = refuse_nonfinite(name, what, v)
    v, scale = scaled(v)
    v = eqx.error_if(v, jnp.any(scale == 0), f"{name}: {what} is zero; a direction needs |v| > 0.")
    vx, vy, vz = jnp.moveaxis(v / jnp.linalg.norm(v, axis=-1, keepdims=True), -1, 0)
    # (1 + ẑ·v, ẑ×v) is the shortest rotation from ẑ, of norm² 2 + 2vz; the second
    # candidate, the shortest rotation from −ẑ times a half turn about x̂, has norm²
    # 2 − 2vz. The chosen one has norm² ≥ 2, so normalising it is safe, and the other
    # (zero at v = −ẑ, resp. ẑ) is never divided: no NaN in any derivative.
    upper = jnp.stack([1 + vz, -vy, vx, jnp.zeros_like(vz)], axis=-1)
    lower = jnp.stack([-vy, 1 - vz, jnp.zeros_like(vz), vx], axis=-1)
    return SO3(quaternion.normalise(jnp.where((vz >= 0)[..., None], upper, lower)))


def swing_twist(q: Float[Array, "*batch 4"]) -> tuple[Float[Array, "*batch 4"], Float[Array, "*batch 4"]]:
    """Split a unit quaternion as q = swing ⊗ twist: the twist a rotation about ẑ,
    the swing one about an axis in the xy-plane (its z component is exactly 0).

    For q = (w, x, y, z) the twist is (w, 0, 0, z)/n with n = √(w² + z²), and the
    swing (n, x c − y s, x s + y c, 0) with (c, s) = (w, z)/n. Negating q leaves the
    swing unchanged and negates the twist (the same rotation). When n = 0 the swing is
    a half turn and the split is not unique; the twist is then taken to be the
    identity.
    """
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    n_squared = w**2 + z**2
    # Double where: √ and the division never see n = 0, even in the untaken branch.
    split = n_squared > jnp.finfo(q.dtype).tiny
    n_safe = jnp.sqrt(jnp.where(split, n_squared, 1))
    n = jnp.where(split, n_safe, 0)
    c = jnp.where(split, w / n_safe, 1)
    s = jnp.where(split, z / n_safe, 0)
    zero = jnp.zeros_like(w)
    swing = jnp.stack([n, x * c - y * s, x * s + y * c, zero], axis=-1)
    twist = jnp.stack([c, zero, zero, s], axis=-1)
    return swing, twist


def relative(rotation: SO3, other: SO3) -> Float[Array, "*batch 4"]:
    """q0* ⊗ q1, the quaternion of R0ᵀR1: other's rotation in self's frame."""
    return quaternion.multiply(quaternion.conjugate(rotation.wxyz), other.wxyz)


def chart_rotation(relative: Float[Array, "*batch 4"]) -> tuple[Float[Array, "*batch 2"], Float[Array, "*batch 4"]]:
    """For R0ᵀR1 = `relative`: the (ωx, ωy), |ω| ≤ π, with R0·exp(J(ωx, ωy, 0)) ẑ = R1 ẑ
    whatever rotations about ẑ R0 and R1 carry, and the twist τ about ẑ with
    R0·exp(J(ωx, ωy, 0))·τ = R1.

    R0ᵀR1 = swing ⊗ twist, and the swing is the chart's rotation exp(J(ωx, ωy, 0)), so
    (ωx, ωy) is its logarithm; the twist is the difference of the gauges.
    """
    swing, twist = swing_twist(relative)
    return quaternion.log(swing)[..., :2], twist


class S2(AbstractManifold):
    """A unit vector v ∈ S², stored as a rotation R0 with v = R0 ẑ (eq. 11).

    The chart at v is (ωx, ωy) ↦ R0·exp(J(ωx, ωy, 0)) ẑ: `retract` turns the stored
    rotation by quaternion multiplication, q0 ⊗ q(ωx, ωy, 0); `local` is its inverse,
    with |ω| ≤ π (|ω| is the angle from v; the antipode −v is the chart's boundary).
    The rotation about ẑ that R0 carries (the gauge) is arbitrary: it sets the axes of
    the chart at v, but `local(other)` does not depend on the gauge of `other`, and
    `retract(local(other))` has other's vector for any gauge of either point.

    ```python
    import jax.numpy as jnp
    import manifold_jax as mj

    v = mj.S2.from_vector(jnp.array([0.0, 0.0, 2.0]))
    v.retract(jnp.array([jnp.pi / 2, 0.0])).vector   # ≈ [0, -1, 0]
    ```
    """

    rotation: SO3
    tangent_dim: ClassVar[int] = 2

    # -- constructors ---------------------------------------------------------------

    @classmethod
    def from_vector(cls, vector: Float[ArrayLike, "*batch 3"]) -> "S2":
        """The direction of `vector` (normalised; any finite nonzero length). Refuses,
        also under jit, a zero or non-finite vector, and at trace time one whose last
        axis is not 3."""
        return cls(rotation_towards("S2.from_vector", vector))

    @classmethod
    def random(cls, key: PRNGKeyArray, shape: tuple[int, ...] = (), dtype=None) -> "S2":
        """Uniform on S², with a uniform gauge: R0 ẑ for R0 uniform on SO(3)."""
        return cls(SO3.random(key, shape, dtype))

    @classmethod
    def covering(cls, k: int, dtype=None) -> "S2":
        """k deterministic directions spread near-uniformly over S², batch shape (k,),
        the first ẑ: starts for `mj.multistart`. A Fibonacci sphere refined by
        repulsion (`_covering.py`), each built by `from_vector`. `k` is a static
        Python int; dtype defaults to JAX's float."""
        from ._covering import directions

        return cls.from_vector(jnp.asarray(directions(k), dtype=floating(0.0, dtype).dtype))

    # -- the point ------------------------------------------------------------------

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.rotation.batch_shape

    @property
    def vector(self) -> Float[Array, "*batch 3"]:
        """v = R0 ẑ."""
        return self.rotation.apply(jnp.asarray([0, 0, 1], self.rotation.wxyz.dtype))

    def angle(self, other: "S2") -> Float[Array, "*batch"]:
        """The angle between the two vectors, in [0, π]: the geodesic distance, and
        the geometric equality test (zero exactly when the vectors are equal,
        whatever the gauges). atan2 keeps it accurate near 0 and π."""
        u, v = self.vector, other.vector
        return jnp.arctan2(safe_norm(jnp.cross(u, v)), jnp.sum(u * v, axis=-1))

    # -- the chart ------------------------------------------------------------------

    def retract(self, tangent: Float[Array, "*batch 2"]) -> "S2":
        """R0·exp(J(ωx, ωy, 0)) (eq. 11), by quaternion multiplication."""
        return S2(self.rotation.retract(_in_plane(tangent.astype(self.rotation.wxyz.dtype))))

    def retract_second_order(self, tangent: Float[Array, "*batch 2"]) -> "S2":
        return S2(self.rotation.retract_second_order(_in_plane(tangent.astype(self.rotation.wxyz.dtype))))

    def local(self, other: "S2") -> Float[Array, "*batch 2"]:  # pyright: ignore[reportIncompatibleMethodOverride]  # the base's `other: Self`, which pyright reads as AbstractManifold; a concrete Module is final
        """The (ωx, ωy), |ω| ≤ π, with `self.retract(ω).vector == other.vector`."""
        omega, _ = chart_rotation(relative(self.rotation, other.rotation))
        return omega

    def step_limit(self, tangent: Float[Array, "*batch 2"]) -> Float[Array, ""]:
        return rotation_step_limit(tangent, SO3.max_step)
