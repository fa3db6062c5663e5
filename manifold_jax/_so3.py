"""SO(3) as unit quaternions, with the chart R(ω) = R0·exp(J(ω)) of eq. 2."""

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from . import _quaternion as quaternion
from ._manifold import AbstractManifold
from ._misc import safe_norm


def _floating(x: ArrayLike, dtype=None) -> Array:
    x = jnp.asarray(x, dtype=dtype)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _check_last_axes(name: str, x: Array, expected: tuple[int, ...]) -> None:
    if x.shape[x.ndim - len(expected) :] != expected or x.ndim < len(expected):
        raise ValueError(
            f"{name} must have shape (..., {', '.join(map(str, expected))}); got {x.shape}."
        )


class SO3(AbstractManifold):
    """A rotation, stored as a unit quaternion `wxyz` (shape (..., 4), Hamilton
    convention, eq. 16). Leading axes are batch axes and broadcast.

    The chart at R0 is the right perturbation R0·exp(J(ω)) (eq. 2): `retract(ω)` is
    q0 ⊗ q(ω) and `local` its inverse, with ω = (ωx, ωy, ωz) in radians in the body
    frame. q and −q are the same rotation.

    ```python
    >>> r = mj.SO3.exp(jnp.array([0.0, 0.0, jnp.pi / 2]))
    >>> r.apply(jnp.array([1.0, 0.0, 0.0]))   # ≈ [0, 1, 0]
    ```
    """

    wxyz: Float[Array, "*batch 4"]
    tangent_dim: ClassVar[int] = 3
    # Steps longer than this are scaled down by the solvers: the exponential is
    # one-to-one only for |ω| < π, and a quadratic model of an objective on SO(3)
    # is rarely trustworthy as far out as that.
    max_step: ClassVar[float] = jnp.pi / 2

    def __check_init__(self):
        if hasattr(self.wxyz, "shape"):
            _check_last_axes("SO3.wxyz", self.wxyz, (4,))

    # -- constructors ---------------------------------------------------------------

    @classmethod
    def identity(cls, shape: tuple[int, ...] = (), dtype=None) -> "SO3":
        """The identity rotation, with batch `shape`; dtype defaults to JAX's float."""
        one = jnp.zeros(tuple(shape) + (4,), dtype=_floating(0.0, dtype).dtype)
        return cls(one.at[..., 0].set(1))

    @classmethod
    def exp(cls, omega: Float[ArrayLike, "*batch 3"]) -> "SO3":
        """The rotation by |ω| about ω/|ω| (the rotation vector ω, eq. 17)."""
        omega = _floating(omega)
        _check_last_axes("SO3.exp: the rotation vector", omega, (3,))
        return cls(quaternion.exp(omega))

    @classmethod
    def from_quaternion(cls, wxyz: Float[ArrayLike, "*batch 4"]) -> "SO3":
        """The rotation of a quaternion `wxyz`, normalised.

        Refuses (raising, also under jit) a quaternion that is zero or not finite,
        and, at trace time, one whose last axis is not 4.
        """
        wxyz = _floating(wxyz)
        _check_last_axes("SO3.from_quaternion: wxyz", wxyz, (4,))
        norm = jnp.linalg.norm(wxyz, axis=-1, keepdims=True)
        wxyz = eqx.error_if(
            wxyz, ~jnp.all(jnp.isfinite(wxyz)), "SO3.from_quaternion: wxyz is not finite (NaN or inf)."
        )
        wxyz = eqx.error_if(
            wxyz, jnp.any(norm == 0), "SO3.from_quaternion: wxyz is zero; a rotation needs |q| > 0."
        )
        return cls(wxyz / norm)

    @classmethod
    def from_matrix(cls, matrix: Float[ArrayLike, "*batch 3 3"], *, project: bool = False) -> "SO3":
        """The rotation of a 3×3 rotation matrix.

        A matrix that is not a rotation (|RᵀR − I| or |det R − 1| above √eps of its
        dtype, or not finite) is refused with an error. With `project=True` it is
        first replaced by the nearest rotation in the Frobenius norm (an SVD), so
        noisy or scaled matrices are accepted.
        """
        matrix = _floating(matrix)
        _check_last_axes("SO3.from_matrix: the matrix", matrix, (3, 3))
        if project:
            u, _, vt = jnp.linalg.svd(matrix)
            det = jnp.linalg.det(u @ vt)
            u = u.at[..., :, 2].multiply(det[..., None])
            matrix = u @ vt
        else:
            tolerance = jnp.sqrt(jnp.finfo(matrix.dtype).eps) * 10
            identity = jnp.eye(3, dtype=matrix.dtype)
            gram_error = jnp.abs(jnp.swapaxes(matrix, -1, -2) @ matrix - identity).max(axis=(-1, -2))
            det_error = jnp.abs(jnp.linalg.det(matrix) - 1)
            bad = ~((gram_error <= tolerance) & (det_error <= tolerance))
            matrix = eqx.error_if(
                matrix,
                jnp.any(bad),
                "SO3.from_matrix: not a rotation matrix (RᵀR ≠ I, det R ≠ 1, or not finite); "
                "pass project=True to use the nearest rotation.",
            )
        return cls(quaternion.from_matrix(matrix))

    @classmethod
    def random(cls, key: PRNGKeyArray, shape: tuple[int, ...] = (), dtype=None) -> "SO3":
        """Rotations uniform on SO(3) (Haar measure): normalised Gaussian quaternions."""
        dtype = _floating(0.0, dtype).dtype
        wxyz = jax.random.normal(key, tuple(shape) + (4,), dtype=dtype)
        return cls(quaternion.normalise(wxyz))

    # -- the group ------------------------------------------------------------------

    @property
    def batch_shape(self) -> tuple[int, ...]:
        return self.wxyz.shape[:-1]

    def as_matrix(self) -> Float[Array, "*batch 3 3"]:
        """The rotation matrix (eq. 19)."""
        return quaternion.as_matrix(self.wxyz)

    def log(self) -> Float[Array, "*batch 3"]:
        """The rotation vector ω with |ω| ≤ π (inverse of `exp`)."""
        return quaternion.log(self.wxyz)

    def inverse(self) -> "SO3":
        return SO3(quaternion.conjugate(self.wxyz))

    def __matmul__(self, other: "SO3") -> "SO3":
        """Composition: `(a @ b).apply(v) == a.apply(b.apply(v))`."""
        if not isinstance(other, SO3):
            return NotImplemented
        return SO3(quaternion.normalise(quaternion.multiply(self.wxyz, other.wxyz)))

    def apply(self, v: Float[ArrayLike, "*batch 3"]) -> Float[Array, "*batch 3"]:
        """R v (eq. 18)."""
        v = jnp.asarray(v)
        _check_last_axes("SO3.apply: v", v, (3,))
        return quaternion.rotate(self.wxyz, v)

    # -- the chart ------------------------------------------------------------------

    def retract(self, tangent: Float[Array, "*batch 3"]) -> "SO3":
        """R0·exp(J(ω)), as q0 ⊗ q(ω) renormalised so the norm never drifts."""
        # The point's dtype wins: in a product with a float64 array, a float32 rotation
        # stays float32.
        tangent = tangent.astype(self.wxyz.dtype)
        return SO3(quaternion.normalise(quaternion.multiply(self.wxyz, quaternion.exp(tangent))))

    def retract_second_order(self, tangent: Float[Array, "*batch 3"]) -> "SO3":
        # q0 ⊗ (1 − θ²/8, ω/2): exact to second order, no trigonometry, no square root.
        tangent = tangent.astype(self.wxyz.dtype)
        return SO3(quaternion.multiply(self.wxyz, quaternion.exp_second_order(tangent)))

    def local(self, other: "SO3") -> Float[Array, "*batch 3"]:
        """The ω, |ω| ≤ π, with `self.retract(ω)` equal to `other` as a rotation."""
        return quaternion.log(quaternion.multiply(quaternion.conjugate(self.wxyz), other.wxyz))

    def step_limit(self, tangent: Float[Array, "*batch 3"]) -> Float[Array, ""]:
        return _rotation_step_limit(tangent, self.max_step)


def _rotation_step_limit(rotation_tangent: Float[Array, "*batch k"], max_step: float) -> Float[Array, ""]:
    """min(1, max_step / max |ω|) over a batch of rotation-like tangent blocks."""
    norm = safe_norm(rotation_tangent)
    largest = jnp.max(norm, initial=0.0)
    return jnp.minimum(1.0, max_step / jnp.maximum(largest, max_step)).astype(rotation_tangent.dtype)
