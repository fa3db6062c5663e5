"""SO(3) as unit quaternions, with the chart R(ω) = R0·exp(J(ω)) of eq. 2."""

import math
from typing import ClassVar, cast

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.core import Tracer
from jaxtyping import Array, ArrayLike, Float, PRNGKeyArray

from .._numerics import check_last_axes, floating, refuse_nonfinite, safe_norm, scaled
from . import _quaternion as quaternion
from ._foreign import import_jaxlie, refuse_unless_jaxlie
from ._manifold import AbstractManifold


class SO3(AbstractManifold):
    """A rotation, stored as a unit quaternion `wxyz` (shape (..., 4), Hamilton
    convention, eq. 16). Leading axes are batch axes and broadcast.

    The chart at R0 is the right perturbation R0·exp(J(ω)) (eq. 2): `retract(ω)` is
    q0 ⊗ q(ω) and `local` its inverse, with ω = (ωx, ωy, ωz) in radians in the body
    frame. q and −q are the same rotation.

    ```python
    import jax.numpy as jnp
    import manifold_jax as mj

    r = mj.SO3.exp(jnp.array([0.0, 0.0, jnp.pi / 2]))
    r.apply(jnp.array([1.0, 0.0, 0.0]))   # ≈ [0, 1, 0]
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
            check_last_axes("SO3.wxyz", self.wxyz, (4,))

    # -- constructors ---------------------------------------------------------------

    @classmethod
    def identity(cls, shape: tuple[int, ...] = (), dtype=None) -> "SO3":
        """The identity rotation, with batch `shape`; dtype defaults to JAX's float."""
        one = jnp.zeros(tuple(shape) + (4,), dtype=floating(0.0, dtype).dtype)
        return cls(one.at[..., 0].set(1))

    @classmethod
    def exp(cls, omega: Float[ArrayLike, "*batch 3"]) -> "SO3":
        """The rotation by |ω| about ω/|ω| (the rotation vector ω, eq. 17).

        Any finite ω is accepted: where |ω|² would overflow (|ω| beyond √(largest
        float)), q(ω) = (cos(θ/2), sin(θ/2) ω/θ) is evaluated with θ = |ω| computed
        from ω scaled by its largest entry (`scaled`). Refuses (raising, also under
        jit) a non-finite ω, and, at trace time, one whose last axis is not 3.
        """
        omega = floating(omega)
        check_last_axes("SO3.exp: the rotation vector", omega, (3,))
        omega = refuse_nonfinite("SO3.exp", "the rotation vector", omega)
        huge = jnp.isinf(jnp.sum(omega**2, axis=-1, keepdims=True))
        # Both branches see safe inputs (jnp.where differentiates both): the usual one
        # zeros where |ω|² overflows, the far one 1s elsewhere, so neither has a NaN
        # in its derivative.
        unit, scale = scaled(jnp.where(huge, omega, 1))
        length = jnp.linalg.norm(unit, axis=-1, keepdims=True)
        half = 0.5 * scale * length
        far = jnp.concatenate([jnp.cos(half), jnp.sin(half) * unit / length], axis=-1)
        return cls(jnp.where(huge, far, quaternion.exp(jnp.where(huge, 0, omega))))

    @classmethod
    def from_quaternion(cls, wxyz: Float[ArrayLike, "*batch 4"], *, scalar_first: bool = True) -> "SO3":
        """The rotation of a quaternion `wxyz`, or `xyzw` (scipy's order) with
        `scalar_first=False`, normalised.

        Any finite nonzero magnitude is accepted (the quaternion is scaled by its
        largest entry before it is normalised, see `scaled`). Refuses (raising, also
        under jit) a quaternion that is zero or not finite, and, at trace time, one
        whose last axis is not 4, or a `scalar_first` that is not a bool (a string such
        as "no" would otherwise read as True).
        """
        if not isinstance(scalar_first, (bool, np.bool_)):
            raise ValueError(f"SO3.from_quaternion: scalar_first must be True or False; got {scalar_first!r}.")
        wxyz = floating(wxyz) if scalar_first else jnp.roll(floating(wxyz), 1, axis=-1)
        check_last_axes("SO3.from_quaternion: wxyz", wxyz, (4,))
        wxyz = refuse_nonfinite("SO3.from_quaternion", "wxyz", wxyz)
        wxyz, scale = scaled(wxyz)
        wxyz = eqx.error_if(wxyz, jnp.any(scale == 0), "SO3.from_quaternion: wxyz is zero; a rotation needs |q| > 0.")
        # An Array: pyright narrows error_if's result (a PyTree, i.e. Any) back to the parameter's ArrayLike.
        return cls(quaternion.normalise(cast(Array, wxyz)))

    @classmethod
    def from_matrix(cls, matrix: Float[ArrayLike, "*batch 3 3"], *, project: bool = False) -> "SO3":
        """The rotation of a 3×3 rotation matrix.

        A matrix that is not finite is refused with an error (raised also under jit),
        and so is one that is not a rotation (|RᵀR − I| or |det R − 1| above √eps of
        its dtype). With `project=True` it is first replaced by the nearest rotation
        in the Frobenius norm (an SVD), so noisy or scaled matrices, of any finite
        magnitude, are accepted; only the zero matrix, equally far from every
        rotation, is refused.
        """
        matrix = floating(matrix)
        check_last_axes("SO3.from_matrix: the matrix", matrix, (3, 3))
        matrix = refuse_nonfinite("SO3.from_matrix", "the matrix", matrix)
        if project:
            # The error above is raised only after the computation, and LAPACK's SVD
            # iteration never ends on some matrices with an inf: the SVD sees the
            # identity in place of a non-finite matrix. Scaling by the largest entry
            # keeps the SVD in range for any finite magnitude.
            finite = jnp.all(jnp.isfinite(matrix), axis=(-1, -2), keepdims=True)
            matrix, scale = scaled(jnp.where(finite, matrix, jnp.eye(3, dtype=matrix.dtype)), (-1, -2))
            matrix = eqx.error_if(
                matrix,
                jnp.any(scale == 0),
                "SO3.from_matrix: the matrix is zero; no rotation is nearest to it.",
            )
            matrix = nearest_rotation(jnp.asarray(matrix))
        else:
            tolerance = jnp.sqrt(jnp.finfo(matrix.dtype).eps) * 10
            identity = jnp.eye(3, dtype=matrix.dtype)
            gram_error = jnp.abs(jnp.swapaxes(matrix, -1, -2) @ matrix - identity).max(axis=(-1, -2))
            det_error = jnp.abs(jnp.linalg.det(matrix) - 1)
            bad = ~((gram_error <= tolerance) & (det_error <= tolerance))
            matrix = eqx.error_if(
                matrix,
                jnp.any(bad),
                "SO3.from_matrix: not a rotation matrix (RᵀR ≠ I or det R ≠ 1); "
                "pass project=True to use the nearest rotation.",
            )
        # An Array (pyright narrows the Any of error_if's result back to the parameter's ArrayLike).
        return cls(quaternion.from_matrix(cast(Array, matrix)))

    @classmethod
    def random(cls, key: PRNGKeyArray, shape: tuple[int, ...] = (), dtype=None) -> "SO3":
        """Rotations uniform on SO(3) (Haar measure): normalised Gaussian quaternions."""
        dtype = floating(0.0, dtype).dtype
        wxyz = jax.random.normal(key, tuple(shape) + (4,), dtype=dtype)
        return cls(quaternion.normalise(wxyz))

    @classmethod
    def covering(cls, k: int, dtype=None) -> "SO3":
        """k deterministic rotations spread near-uniformly over SO(3), batch shape (k,),
        the first the identity: starts for `mj.multistart`. A super-Fibonacci spiral
        (Alexa 2022) refined by repulsion (`_covering.py`). `k` is a static Python
        int; dtype defaults to JAX's float."""
        from ._covering import rotations

        return cls(jnp.asarray(rotations(k), dtype=floating(0.0, dtype).dtype))

    @classmethod
    def from_scipy(cls, rotation, dtype=None) -> "SO3":
        """The rotation of a `scipy.spatial.transform.Rotation`: one, or a stack (the
        batch shape is scipy's). scipy's quaternions are scalar-last (xyzw) and are
        reordered. Runs on the host (not under jit); `dtype` defaults to JAX's float.
        """
        # scipy stores scalar-last quaternions (xyzw); `as_quat()` without
        # `scalar_first` works in every scipy release.
        xyzw = jnp.asarray(np.asarray(rotation.as_quat()), dtype=dtype)
        return cls.from_quaternion(xyzw, scalar_first=False)

    def as_scipy(self):
        """This rotation as a `scipy.spatial.transform.Rotation` (a stack for a batch).
        Runs on the host (not under jit); imports scipy."""
        from scipy.spatial.transform import Rotation

        return Rotation.from_quat(np.roll(np.asarray(self.wxyz), -1, axis=-1))

    @classmethod
    def from_jaxlie(cls, rotation) -> "SO3":
        """The rotation of a `jaxlie.SO3` (its `wxyz`, same convention), renormalised.
        Traceable; the solvers also accept jaxlie objects directly (`_interop.py`)."""
        refuse_unless_jaxlie("SO3.from_jaxlie", "SO3", rotation)
        return cls(quaternion.normalise(jnp.asarray(rotation.wxyz)))

    def as_jaxlie(self):
        """This rotation as a `jaxlie.SO3` (a batch for a batch); imports jaxlie."""
        return import_jaxlie().SO3(wxyz=self.wxyz)

    def mean(self, weights: Float[ArrayLike, "*batch"] | None = None) -> "SO3":
        """The chordal L2 mean of a batch of rotations, as scipy's `Rotation.mean`: the
        rotation R minimising Σᵢ wᵢ |R − Rᵢ|²_F (the projected arithmetic mean).

        It is q, the eigenvector of the largest eigenvalue of Σᵢ wᵢ qᵢqᵢᵀ (Markley,
        Cheng, Crassidis and Oshman, *Averaging Quaternions*, 2007): closed form, and
        blind to the sign of each qᵢ (q and −q are one rotation). The mean is over every
        batch axis; use `jax.vmap` for means along one of several. It is not the
        geodesic (Karcher) mean, which minimises Σ wᵢ θᵢ² (θᵢ the angle from R to Rᵢ):
        that is `mj.geodesic_mean`, a Newton solve started from this mean.

        **Arguments:**

        - `weights`: non-negative, of shape `batch_shape` (default all ones). Concrete
            weights that are negative, not finite or all zero are refused with a
            `ValueError`; traced ones (under jit or vmap) give a NaN mean instead.

        **Returns:** an `SO3` of batch shape (). `SO3.mean(rotations)` and
        `rotations.mean()` are the same call; traceable under jit, vmap and grad
        (the derivative exists where the largest eigenvalue is simple).

        ```python
        import jax.numpy as jnp
        import manifold_jax as mj

        r = mj.SO3.exp(jnp.array([[0.1, 0.0, 0.0], [-0.1, 0.0, 0.0]]))
        r.mean().log()   # ≈ [0, 0, 0]
        ```
        """
        if not self.batch_shape or math.prod(self.batch_shape) == 0:
            raise ValueError(f"SO3.mean needs a non-empty batch of rotations; got batch shape {self.batch_shape}.")
        dtype = self.wxyz.dtype
        if weights is None:
            w = jnp.ones(self.batch_shape, dtype)
        else:
            w = jnp.asarray(weights).astype(dtype)
            if w.shape != self.batch_shape:
                raise ValueError(f"SO3.mean: weights must have shape {self.batch_shape} (the batch); got {w.shape}.")
            if not isinstance(w, Tracer):
                x = np.asarray(w)
                if not (np.all(np.isfinite(x)) and np.all(x >= 0) and x.sum() > 0):
                    raise ValueError("SO3.mean: weights must be finite and non-negative, and not all zero.")
        q = self.wxyz.reshape(-1, 4)
        w = w.reshape(-1)
        # Each qᵢ is a unit vector, so the matrix has entries of at most Σ wᵢ: divided by
        # it (a positive factor changes no eigenvector), nothing overflows.
        total = jnp.sum(w)
        matrix = jnp.einsum("n,ni,nj->ij", w / jnp.where(total > 0, total, 1), q, q)
        top = _top_eigenvector(matrix)
        bad = ~(jnp.all(w >= 0) & (total > 0) & jnp.all(jnp.isfinite(w)))
        top = jnp.where(bad, jnp.nan, jnp.where(top[0] < 0, -top, top))
        return SO3(quaternion.normalise(top))

    def __repr__(self) -> str:
        """As every point's (batch shape and dtype for a batch), and for a single
        concrete rotation its `wxyz` and its angle in radians and degrees."""
        text = super().__repr__()
        if self.batch_shape or isinstance(self.wxyz, Tracer):
            return text
        angle = float(jnp.linalg.norm(quaternion.log(self.wxyz)))
        return f"{text[:-1]}, angle={angle:.6g} rad = {np.degrees(angle):.6g}°)"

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

    def apply(self, v: Float[ArrayLike, "*#batch 3"]) -> Float[Array, "*batch 3"]:
        """R v (eq. 18); the batch axes of the rotation and of v broadcast."""
        v = jnp.asarray(v)
        check_last_axes("SO3.apply: v", v, (3,))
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

    def local(self, other: "SO3") -> Float[Array, "*batch 3"]:  # pyright: ignore[reportIncompatibleMethodOverride]  # the base's `other: Self`, which pyright reads as AbstractManifold; a concrete Module is final
        """The ω, |ω| ≤ π, with `self.retract(ω)` equal to `other` as a rotation."""
        return quaternion.log(quaternion.multiply(quaternion.conjugate(self.wxyz), other.wxyz))

    def step_limit(self, tangent: Float[Array, "*batch 3"]) -> Float[Array, ""]:
        return rotation_step_limit(tangent, self.max_step)


@jax.custom_jvp
def _top_eigenvector(matrix: Float[Array, "n n"]) -> Float[Array, " n"]:
    """The unit eigenvector of a symmetric matrix's largest eigenvalue."""
    return jnp.linalg.eigh(matrix)[1][:, -1]


@_top_eigenvector.defjvp
def _top_eigenvector_jvp(primals, tangents):
    # First-order perturbation theory, with only the gaps to the largest eigenvalue:
    # eigh's own derivative divides by every gap, and the other eigenvalues of
    # Σ w q qᵀ are often equal (rotations about one axis), which gives NaN.
    (matrix,), (dmatrix,) = primals, tangents
    values, vectors = jnp.linalg.eigh(matrix)
    top, others = vectors[:, -1], vectors[:, :-1]
    gaps = values[-1] - values[:-1]
    coefficients = jnp.where(gaps > 0, (others.T @ dmatrix @ top) / jnp.where(gaps > 0, gaps, 1), 0)
    return top, others @ coefficients


def rotation_step_limit(rotation_tangent: Float[Array, "*batch k"], max_step: float) -> Float[Array, ""]:
    """min(1, max_step / max |ω|) over a batch of rotation-like tangent blocks."""
    norm = safe_norm(rotation_tangent)
    largest = jnp.max(norm, initial=0.0)
    return jnp.minimum(1.0, max_step / jnp.maximum(largest, max_step)).astype(rotation_tangent.dtype)


def nearest_rotation(matrices: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch 3 3"]:
    """The rotation matrix nearest to each 3×3 matrix in the Frobenius norm: U Vᵀ of its
    SVD, with the sign of U's last column chosen to make the determinant +1. The one
    projection onto SO(3) (`SO3.from_matrix(project=True)`, the chordal initialisation
    of graphs); the caller keeps the matrices in range (`scaled`)."""
    u, _, vt = jnp.linalg.svd(matrices)
    det = jnp.linalg.det(u @ vt)
    u = u.at[..., :, 2].multiply(det[..., None])
    return u @ vt
