"""Wahba problems and their closed-form solution (the SVD oracle), shared by tests."""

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


def wahba_closed_form(u, v, w):
    """argmin_R Σ w|u − R v|²: R = U diag(1, 1, det UVᵀ) Vᵀ with B = Σ w u vᵀ = U S Vᵀ.

    The tests' oracle, written here independently of the library. NumPy for NumPy
    inputs; with a JAX array among them, the same in JAX, differentiable (distinct
    singular values) for the tests of derivatives through a solve."""
    xp = jnp if any(isinstance(x, jax.Array) for x in (u, v, w)) else np
    b = xp.einsum("...k,...ki,...kj->...ij", w, u, v)
    left, _, right = xp.linalg.svd(b)
    d = xp.linalg.det(left @ right)
    signs = xp.stack([xp.ones_like(d), xp.ones_like(d), d], axis=-1)
    return left @ (signs[..., :, None] * right)


def wahba_cost(rotation, data):
    """Σ w|u − R v|², the objective in its direct form."""
    u, v, w = data
    return jnp.sum(w * jnp.sum((u - rotation.apply(v)) ** 2, axis=-1))


def angle_between(a: npt.ArrayLike, b: npt.ArrayLike) -> np.ndarray:
    """The angle of the rotation aᵀb, for stacks of rotation matrices."""
    return Rotation.from_matrix(
        np.swapaxes(np.asarray(a, dtype=np.float64), -1, -2) @ np.asarray(b, dtype=np.float64)
    ).magnitude()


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
