"""SE(3), rigid motions x ↦ R x + T, with the paper's product chart (eq. 10)."""

from typing import ClassVar, cast

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from .._numerics import check_last_axes, floating, refuse_nonfinite
from . import _quaternion as quaternion
from ._foreign import import_jaxlie, refuse_unless_jaxlie
from ._manifold import AbstractManifold
from ._so3 import SO3


class SE3(AbstractManifold):
    """A rigid motion x ↦ R x + T: a rotation `rotation` (an `SO3`) and a
    `translation` of shape (..., 3), with equal batch shapes.

    The chart at ⟨R0, T0⟩ is the paper's product chart ⟨R0·exp(J(ω)), T0 + t⟩
    (eq. 10), with tangent ξ = (ω, t) in that order: ω a rotation vector in the body
    frame, as for `SO3`, and t a translation in the *world* frame, added to T0. (This
    is not the exponential map of the group SE(3): rotation and translation move
    independently, which is what the paper's derivatives assume.)

    ```python
    import jax.numpy as jnp
    import manifold_jax as mj

    pose = mj.SE3(mj.SO3.exp(jnp.array([0.0, 0.0, jnp.pi / 2])), jnp.array([1.0, 0.0, 0.0]))
    pose.apply(jnp.array([1.0, 0.0, 0.0]))   # ≈ [1, 1, 0]
    pose.as_matrix()                          # 4×4, last row [0, 0, 0, 1]
    ```
    """

    rotation: SO3
    translation: Float[Array, "*batch 3"] = eqx.field(converter=floating)
    tangent_dim: ClassVar[int] = 6

    def __check_init__(self):
        if hasattr(self.translation, "shape") and hasattr(self.rotation.wxyz, "shape"):
            check_last_axes("SE3.translation", self.translation, (3,))
            if self.translation.shape[:-1] != self.rotation.batch_shape:
                raise ValueError(
                    f"SE3: the rotation has batch shape {self.rotation.batch_shape} and the "
                    f"translation {self.translation.shape[:-1]}; they must be equal "
                    "(broadcast them first)."
                )

    # -- constructors ---------------------------------------------------------------

    @classmethod
    def identity(cls, shape: tuple[int, ...] = (), dtype=None) -> "SE3":
        """The identity motion, with batch `shape`; dtype defaults to JAX's float."""
        rotation = SO3.identity(shape, dtype)
        return cls(rotation, jnp.zeros(tuple(shape) + (3,), rotation.wxyz.dtype))

    @classmethod
    def from_matrix(cls, matrix: Float[ArrayLike, "*batch 4 4"], *, project: bool = False) -> "SE3":
        """The motion of a 4×4 homogeneous matrix [[R, T], [0, 1]].

        A matrix with a NaN or inf anywhere is refused with an error, also under jit.
        The rotation block is checked (or, with `project=True`, projected onto the
        nearest rotation, whatever its scale) as by `SO3.from_matrix`; without
        `project`, a last row other than [0, 0, 0, 1] (beyond √eps) is refused too.
        """
        matrix = floating(matrix)
        check_last_axes("SE3.from_matrix: the matrix", matrix, (4, 4))
        matrix = refuse_nonfinite("SE3.from_matrix", "the matrix", matrix)
        if not project:
            expected = jnp.asarray([0, 0, 0, 1], matrix.dtype)
            tolerance = jnp.sqrt(jnp.finfo(matrix.dtype).eps) * 10
            bad = ~(jnp.abs(matrix[..., 3, :] - expected).max(axis=-1) <= tolerance)
            matrix = eqx.error_if(
                matrix,
                jnp.any(bad),
                "SE3.from_matrix: the last row of a homogeneous matrix must be [0, 0, 0, 1].",
            )
        # An Array (pyright narrows the Any of error_if's result back to the parameter's ArrayLike).
        matrix = cast(Array, matrix)
        rotation = SO3.from_matrix(matrix[..., :3, :3], project=project)
        return cls(rotation, matrix[..., :3, 3])

    @classmethod
    def random(cls, key: PRNGKeyArray, shape: tuple[int, ...] = (), dtype=None) -> "SE3":
        """A uniform rotation and a standard normal translation."""
        rotation_key, translation_key = jax.random.split(key)
        rotation = SO3.random(rotation_key, shape, dtype)
        translation = jax.random.normal(translation_key, tuple(shape) + (3,), rotation.wxyz.dtype)
        return cls(rotation, translation)

    @classmethod
    def from_jaxlie(cls, motion) -> "SE3":
        """The motion of a `jaxlie.SE3` (its `wxyz_xyz`: the rotation's quaternion, then
        the translation T of x ↦ R x + T), the quaternion renormalised. Traceable.
        jaxlie's tangent vectors are not this chart's: see `_interop.py`."""
        refuse_unless_jaxlie("SE3.from_jaxlie", "SE3", motion)
        wxyz_xyz = jnp.asarray(motion.wxyz_xyz)
        return cls(SO3(quaternion.normalise(wxyz_xyz[..., :4])), wxyz_xyz[..., 4:])

    def as_jaxlie(self):
        """This motion as a `jaxlie.SE3` (a batch for a batch); imports jaxlie."""
        wxyz = self.rotation.wxyz
        wxyz_xyz = jnp.concatenate([wxyz, self.translation.astype(wxyz.dtype)], axis=-1)
        return import_jaxlie().SE3(wxyz_xyz=wxyz_xyz)

    # -- the group ------------------------------------------------------------------

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.rotation.batch_shape

    def as_matrix(self) -> Float[Array, "*batch 4 4"]:
        """The homogeneous matrix [[R, T], [0, 1]]."""
        upper = jnp.concatenate([self.rotation.as_matrix(), self.translation[..., :, None]], axis=-1)
        last = jnp.zeros(self.batch_shape + (1, 4), upper.dtype).at[..., 3].set(1)
        return jnp.concatenate([upper, last], axis=-2)

    def apply(self, x: Float[ArrayLike, "*#batch 3"]) -> Float[Array, "*batch 3"]:
        """R x + T; the batch axes of the motion and of x broadcast."""
        return self.rotation.apply(x) + self.translation

    def inverse(self) -> "SE3":
        """⟨Rᵀ, −Rᵀ T⟩."""
        rotation = self.rotation.inverse()
        return SE3(rotation, -rotation.apply(self.translation))

    def log(self) -> Float[Array, "*batch 6"]:
        """The logarithm of the group SE(3), ξ = (ω, ρ) with exp(ξ^) = [[R, T], [0, 1]]:
        ω = Log R (|ω| ≤ π) and ρ = V(ω)⁻¹ T, V⁻¹ = I − ½ W + c(θ) W², W = ω^ (the
        cross-product matrix), θ = |ω|, c(θ) = (1 − (θ/2) cot(θ/2)) / θ² (GTSAM's
        `Pose3::Logmap`, in its (ω, v) order). This is the group's logarithm, the error of
        a pose-graph edge, not this chart's tangent (ω, t).

        NaN-free with finite first and second derivatives everywhere up to θ = π: below
        θ² = 10⁻², c is its Taylor series Σₙ |B₂ₙ| θ²ⁿ⁻² / (2n)! to θ⁸ (B the Bernoulli
        numbers: 1/12 + θ²/720 + θ⁴/30240 + θ⁶/1209600 + θ⁸/47900160), whose first omitted
        term, 5.3e-10 θ¹⁰, is below float64 rounding there together with its first two
        derivatives; above, the closed form, fed a safe θ (the double where of
        `_quaternion.py`). The switch is that far out because the closed form's
        cancellation, 1 − (θ/2)cot(θ/2) ≈ θ²/12, costs eps/θ² relative in c and more in
        its derivatives (measured against finite differences: 6e-6 absolute in a Hessian of
        size 3 at θ = 2e-4). c multiplies W² = O(θ²), so in value its rounding costs only
        about eps |t| in ρ.
        """
        omega, translation = self.rotation.log(), self.translation
        theta_squared = jnp.sum(omega**2, axis=-1, keepdims=True)
        small = theta_squared < 1e-2
        safe = jnp.where(small, jnp.ones_like(theta_squared), theta_squared)
        half = 0.5 * jnp.sqrt(safe)
        closed = (1 - half * jnp.cos(half) / jnp.sin(half)) / safe
        x = theta_squared
        series = 1 / 12 + x * (1 / 720 + x * (1 / 30240 + x * (1 / 1209600 + x / 47900160)))
        c = jnp.where(small, series, closed)
        w_t = jnp.cross(omega, translation)
        rho = translation - 0.5 * w_t + c * jnp.cross(omega, w_t)
        return jnp.concatenate([omega, rho], axis=-1)

    def __matmul__(self, other: "SE3") -> "SE3":
        """Composition: `(a @ b).apply(x) == a.apply(b.apply(x))`."""
        if not isinstance(other, SE3):
            return NotImplemented
        return SE3(self.rotation @ other.rotation, self.apply(other.translation))

    # -- the chart ------------------------------------------------------------------

    def retract(self, tangent: Float[Array, "*batch 6"]) -> "SE3":
        """⟨R0·exp(J(ω)), T0 + t⟩ for ξ = (ω, t) (eq. 10)."""
        tangent = tangent.astype(self.translation.dtype)
        return SE3(self.rotation.retract(tangent[..., :3]), self.translation + tangent[..., 3:])

    def retract_second_order(self, tangent: Float[Array, "*batch 6"]) -> "SE3":
        # Only the rotation has a cheaper second-order form; the translation is linear.
        tangent = tangent.astype(self.translation.dtype)
        return SE3(self.rotation.retract_second_order(tangent[..., :3]), self.translation + tangent[..., 3:])

    def local(self, other: "SE3") -> Float[Array, "*batch 6"]:  # pyright: ignore[reportIncompatibleMethodOverride]  # the base's `other: Self`, which pyright reads as AbstractManifold; a concrete Module is final
        """ξ = (ω, t), |ω| ≤ π, with `self.retract(ξ)` equal to `other`."""
        return jnp.concatenate([self.rotation.local(other.rotation), other.translation - self.translation], axis=-1)

    def step_limit(self, tangent: Float[Array, "*batch 6"]) -> Float[Array, ""]:
        # The translation is a global chart; only the rotation block is limited.
        return self.rotation.step_limit(tangent[..., :3])
