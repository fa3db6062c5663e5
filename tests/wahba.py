"""Wahba problems and their closed-form solution (the SVD oracle), shared by tests: the
nearest rotation to a matrix, Wahba, Kabsch and Umeyama, all one SVD (`nearest_rotation`);
the angle between rotations; and the PCA line, the SVD of centred points."""

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation


def wahba_problems(n_problems: int, n_points: int = 20, noise: float = 0.01, seed: int = 0, near_pi: int = 0):
    """Weighted Wahba data (u, v, w) for uniform random true rotations, the last
    `near_pi` of them within 1e-3 rad of a half turn."""
    rng = np.random.default_rng(seed)
    truth = Rotation.random(n_problems, random_state=seed)  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    if near_pi:
        axes = rng.normal(size=(near_pi, 3))
        axes /= np.linalg.norm(axes, axis=1, keepdims=True)
        angles = np.pi - rng.uniform(0, 1e-3, size=(near_pi, 1))
        truth = Rotation.concatenate([truth[: n_problems - near_pi], Rotation.from_rotvec(axes * angles)])
    v = rng.normal(size=(n_problems, n_points, 3))
    u = np.einsum("nij,nkj->nki", truth.as_matrix(), v)
    u = u + noise * rng.normal(size=u.shape)
    w = rng.uniform(0.5, 2.0, size=(n_problems, n_points))
    return u, v, w


def _namespace(*arrays):
    return jnp if any(isinstance(x, jax.Array) for x in arrays) else np


def _signed_svd(m):
    """M = U S Vᵀ with S's last entry given the sign d = det UVᵀ: (U, S·diag(1, 1, d), Vᵀ)."""
    xp = _namespace(m)
    left, singular, right = xp.linalg.svd(m)
    d = xp.linalg.det(left @ right)
    signs = xp.stack([xp.ones_like(d), xp.ones_like(d), d], axis=-1)
    return left, singular * signs, signs[..., :, None] * right


def nearest_rotation(m) -> Any:  # NumPy or JAX, as the input
    """argmin_R |R − M|_F = argmax_R tr(RᵀM) over SO(3), for stacks of 3×3 matrices:
    R = U diag(1, 1, det UVᵀ) Vᵀ with M = U S Vᵀ (orthogonal Procrustes with the
    determinant fixed). NumPy for NumPy input, JAX (differentiable where the singular
    values are distinct) for a JAX array. The one SVD closed form of the tests: Wahba,
    Kabsch and Umeyama below are this of a cross-covariance."""
    left, _, signed_right = _signed_svd(m)
    return left @ signed_right


def signed_singular_values(m) -> Any:  # NumPy or JAX, as the input
    """The singular values s₁ ≥ s₂ ≥ s₃ of M with s₃'s sign det UVᵀ: tr(RᵀM) at the
    nearest rotation is their sum, and for M = B = Σ w u vᵀ the chart Hessian of
    Σ w|u − R v|² at the minimiser has eigenvalues 2(sᵢ + sⱼ), i < j."""
    return _signed_svd(m)[1]


def cross_covariance(u, v, w) -> Any:  # NumPy or JAX, as the inputs
    """B = Σₖ wₖ uₖ vₖᵀ, for stacks (..., n, 3) and weights (..., n)."""
    return _namespace(u, v, w).einsum("...k,...ki,...kj->...ij", w, u, v)


def wahba_closed_form(u, v, w) -> Any:  # NumPy or JAX, as the inputs
    """argmin_R Σ w|u − R v|²: R = U diag(1, 1, det UVᵀ) Vᵀ with B = Σ w u vᵀ = U S Vᵀ.

    The tests' oracle, written here independently of the library. NumPy for NumPy
    inputs; with a JAX array among them, the same in JAX, differentiable (distinct
    singular values) for the tests of derivatives through a solve."""
    return nearest_rotation(cross_covariance(u, v, w))


def umeyama(p, q, scale: bool = False, closed_form=nearest_rotation):  # NumPy or JAX, as the inputs
    """argmin Σ|q − (s R p + t)|² over rotations R and translations t (and s > 0 if
    `scale`, else s = 1): Umeyama (1991); Kabsch without the scale. For stacks
    (..., n, 3), NumPy for NumPy inputs, JAX (under jit/vmap) with a JAX array among
    them. R is the Wahba closed form of the centred points, s = tr(RᵀB) / Σ|p − p̄|²
    with B their cross-covariance (the signed singular values' sum), t = q̄ − s R p̄.
    `closed_form` maps B to argmax_R tr(RᵀB): `nearest_rotation`, the tests' oracle;
    benchmarks/_common.py passes the library's `wahba_svd` of B, the yardstick it times.
    Returns (R, s, t)."""
    xp = _namespace(p, q)
    p_mean, q_mean = p.mean(axis=-2), q.mean(axis=-2)
    p_centred, q_centred = p - p_mean[..., None, :], q - q_mean[..., None, :]
    b = cross_covariance(q_centred, p_centred, xp.ones(p.shape[:-1], p_centred.dtype))
    rotation = closed_form(b)
    if scale:
        s = xp.sum(rotation * b, axis=(-1, -2)) / xp.sum(p_centred**2, axis=(-1, -2))
    else:
        s = xp.ones(p.shape[:-2], b.dtype)
    translation = q_mean - s[..., None] * xp.einsum("...ij,...j->...i", rotation, p_mean)
    return rotation, s, translation


def pca_line(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """argmin Σ (distance of a point to the line)² over lines, for stacks (..., n, 3) of
    points (NumPy): the line through the centroid along the top right singular vector
    of the centred points (PCA). Returns (centroid, unit direction), the direction's
    sign as the SVD gives it."""
    centroid = points.mean(axis=-2)
    direction = np.linalg.svd(points - centroid[..., None, :], full_matrices=False)[2][..., 0, :]
    return centroid, direction


def wahba_cost(rotation, data):
    """Σ w|u − R v|², the objective in its direct form."""
    u, v, w = data
    return jnp.sum(w * jnp.sum((u - rotation.apply(v)) ** 2, axis=-1))


def angle_between(a: npt.ArrayLike, b: npt.ArrayLike) -> np.ndarray:
    """The angle θ ∈ [0, π] of the rotation C = aᵀb, for stacks of rotation matrices, in
    float64: θ = atan2(|C − Cᵀ|_F / √2, tr C − 1), as C − Cᵀ = 2 sin θ [n]× (|[n]×|_F = √2)
    and tr C = 1 + 2 cos θ. Accurate to rounding at 0 and at π alike (arccos of the trace
    loses half the digits near 0, the chord 2 arcsin(|a − b|_F / 2√2) near π), and NaN
    for a NaN input, where scipy's `Rotation.from_matrix` raises: a benchmark's failed
    fits are NaN. The one angle of the tests and the benchmarks."""
    c = np.swapaxes(np.asarray(a, dtype=np.float64), -1, -2) @ np.asarray(b, dtype=np.float64)
    sine = np.linalg.norm(c - np.swapaxes(c, -1, -2), axis=(-1, -2)) / np.sqrt(2)
    return np.arctan2(sine, np.trace(c, axis1=-2, axis2=-1) - 1)


def wahba_high_precision(u, v, w, digits: int = 40) -> np.ndarray:
    """argmin_R Σ w|u − R v|² by the SVD closed form in `digits`-digit arithmetic
    (mpmath), from the float64 data as given: the oracle for ill-conditioned problems,
    where a float64 SVD of B = Σ w u vᵀ loses ~eps·cond of accuracy itself.

    One problem at a time: u, v of shape (n, 3), w of shape (n,).
    """
    import mpmath

    with mpmath.workdps(digits):
        b = mpmath.matrix(3, 3)
        for uk, vk, wk in zip(np.asarray(u, np.float64), np.asarray(v, np.float64), np.asarray(w, np.float64)):
            for i in range(3):
                for j in range(3):
                    b[i, j] += mpmath.mpf(wk) * mpmath.mpf(uk[i]) * mpmath.mpf(vk[j])
        left, _, right = mpmath.svd_r(b)
        sign = mpmath.sign(mpmath.det(left * right))
        rotation = left * mpmath.diag([1, 1, sign]) * right
        return np.array(rotation.tolist(), dtype=np.float64)
