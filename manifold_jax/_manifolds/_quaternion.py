"""Unit-quaternion algebra (Sp(1)), the appendix of Taylor & Kriegman (1994).

Quaternions are stored **wxyz** in the last axis of an array; every function
broadcasts over leading batch axes and keeps the input's dtype.

Every function here has finite values *and* finite first and second derivatives
everywhere, including at θ = 0 and θ = π. Two mechanisms achieve that:

- Taylor branches near θ = 0, selected with `jnp.where`. Because `jnp.where`
  differentiates both branches, the untaken branch is fed a *safe* argument (the
  "double where" trick, jaxlie #9–#11), so that it never produces a NaN that the
  mask would multiply by zero (NaN · 0 = NaN).
- `atan2` rather than `acos`/`asin` in the logarithm, so that the angle stays
  accurate, and differentiable, up to and through θ = π.
"""

import jax.numpy as jnp
from jaxtyping import Array, Float


def _small_angle_threshold(dtype) -> Float[Array, ""]:
    # Below this θ² the fourth-order Taylor series is exact to machine precision
    # (its truncation error is O(θ⁶) ≪ eps), while above it the closed forms lose
    # at most ~eps/θ² ≈ sqrt(eps) relative accuracy in their second derivatives.
    return jnp.sqrt(jnp.finfo(dtype).eps)


def multiply(p: Float[Array, "*#batch 4"], q: Float[Array, "*#batch 4"]) -> Float[Array, "*batch 4"]:
    """Hamilton product p ⊗ q (eq. 16): composes the rotations, q applied first. The
    batch axes of p and q broadcast."""
    pw, px, py, pz = jnp.moveaxis(p, -1, 0)
    qw, qx, qy, qz = jnp.moveaxis(q, -1, 0)
    return jnp.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def conjugate(q: Float[Array, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """q* = (w, −x, −y, −z): the inverse rotation of a unit quaternion."""
    return q * jnp.asarray([1, -1, -1, -1], dtype=q.dtype)


def normalise(q: Float[Array, "*batch 4"]) -> Float[Array, "*batch 4"]:
    """q / |q|. Used after every product so that the norm never drifts."""
    return q / jnp.linalg.norm(q, axis=-1, keepdims=True)


def exp(omega: Float[Array, "*batch 3"]) -> Float[Array, "*batch 4"]:
    """The unit quaternion of the rotation vector ω (eq. 17).

    q(ω) = (cos(θ/2), sin(θ/2) ω/θ) with θ = |ω|: a rotation by θ about ω/θ.
    """
    theta_squared = jnp.sum(omega**2, axis=-1, keepdims=True)
    small = theta_squared < _small_angle_threshold(omega.dtype)
    # Double where: the closed form below never sees θ = 0, even in the untaken branch.
    theta = jnp.sqrt(jnp.where(small, jnp.ones_like(theta_squared), theta_squared))
    half = 0.5 * theta
    real = jnp.where(
        small,
        1.0 - theta_squared / 8.0 + theta_squared**2 / 384.0,
        jnp.cos(half),
    )
    # sin(θ/2)/θ, the factor that maps ω onto the vector part.
    imaginary_factor = jnp.where(
        small,
        0.5 - theta_squared / 48.0 + theta_squared**2 / 3840.0,
        jnp.sin(half) / theta,
    )
    return jnp.concatenate([real, imaginary_factor * omega], axis=-1)


def exp_second_order(omega: Float[Array, "*batch 3"]) -> Float[Array, "*batch 4"]:
    """q(ω) to second order in ω: (1 − θ²/8, ω/2). No trigonometry.

    It agrees with `exp` in value, first and second derivatives at ω = 0, and its norm
    is 1 + O(θ⁴), so a product with it has the same first and second chart derivatives
    as the exact retraction. This is the paper's remark after eq. 9.
    """
    theta_squared = jnp.sum(omega**2, axis=-1, keepdims=True)
    return jnp.concatenate([1.0 - theta_squared / 8.0, 0.5 * omega], axis=-1)


def log(q: Float[Array, "*batch 4"]) -> Float[Array, "*batch 3"]:
    """The rotation vector ω, |ω| ≤ π, of the unit quaternion q (inverse of `exp`).

    q and −q are the same rotation: the one with w ≥ 0 is used, which gives the
    shortest ω. The angle is θ = 2·atan2(|v|, w), accurate for every θ up to π.
    """
    q = jnp.where(q[..., :1] < 0, -q, q)
    w = q[..., :1]
    v = q[..., 1:]
    v_norm_squared = jnp.sum(v**2, axis=-1, keepdims=True)
    small = v_norm_squared < _small_angle_threshold(q.dtype)
    v_norm = jnp.sqrt(jnp.where(small, jnp.ones_like(v_norm_squared), v_norm_squared))
    # Near the identity w ≈ 1 > 0, so 1/w is safe; elsewhere w is replaced by 1.
    w_safe = jnp.where(small, w, jnp.ones_like(w))
    ratio = v_norm_squared / w_safe**2
    # 2·atan2(|v|, w)/|v|, and its Taylor series 2/w·(1 − r/3 + r²/5) with r = |v|²/w².
    factor = jnp.where(
        small,
        2.0 / w_safe * (1.0 - ratio / 3.0 + ratio**2 / 5.0),
        2.0 * jnp.arctan2(v_norm, w) / v_norm,
    )
    return factor * v


def as_matrix(q: Float[Array, "*batch 4"]) -> Float[Array, "*batch 3 3"]:
    """The rotation matrix ρ(q) of a unit quaternion (eq. 19)."""
    w, x, y, z = jnp.moveaxis(q, -1, 0)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = [
        [1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)],
        [2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)],
        [2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)],
    ]
    return jnp.stack([jnp.stack(row, axis=-1) for row in rows], axis=-2)


def from_matrix(matrix: Float[Array, "*batch 3 3"]) -> Float[Array, "*batch 4"]:
    """The unit quaternion (w ≥ 0) of a rotation matrix, Shepperd's method.

    Each of the four candidates below is 4 q_k · q, so it is parallel to q; the one
    with the largest |q_k| (read off the diagonal) is well conditioned, with norm
    ≥ 1. Normalising it gives q without a square root of a possibly negative number,
    so every branch, taken or not, has finite derivatives.
    """
    m = matrix
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    candidates = jnp.stack(
        [
            jnp.stack([1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], axis=-1),
            jnp.stack([m21 - m12, 1 + m00 - m11 - m22, m10 + m01, m02 + m20], axis=-1),
            jnp.stack([m02 - m20, m10 + m01, 1 - m00 + m11 - m22, m21 + m12], axis=-1),
            jnp.stack([m10 - m01, m02 + m20, m21 + m12, 1 - m00 - m11 + m22], axis=-1),
        ],
        axis=-2,
    )
    diagonal = jnp.stack([m00 + m11 + m22, m00 - m11 - m22, -m00 + m11 - m22, -m00 - m11 + m22], axis=-1)
    best = jnp.argmax(diagonal, axis=-1)
    q = jnp.take_along_axis(candidates, best[..., None, None], axis=-2)[..., 0, :]
    q = normalise(q)
    return jnp.where(q[..., :1] < 0, -q, q)


def rotate(q: Float[Array, "*#batch 4"], v: Float[Array, "*#batch 3"]) -> Float[Array, "*batch 3"]:
    """ρ(q) v without forming the matrix (eq. 18): v + 2w(u×v) + 2u×(u×v). The batch
    axes of q and v broadcast."""
    w = q[..., :1]
    u = q[..., 1:]
    u, v = jnp.broadcast_arrays(u, v)
    uv = jnp.cross(u, v)
    return v + 2.0 * (w * uv + jnp.cross(u, uv))
