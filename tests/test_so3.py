"""SO3 and the quaternion algebra against scipy's `Rotation` (an independent oracle)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from wahba import nearest_rotation

import manifold_jax as mj


def _wxyz(rotations: Rotation) -> np.ndarray:
    return np.roll(rotations.as_quat(), 1, axis=-1)  # scipy is xyzw


@pytest.fixture(scope="module")
def rotations() -> Rotation:
    """≥ 1000 uniform rotations, rotations within 1e-6 of π, tiny ones, both signs."""
    uniform = Rotation.random(1000, random_state=0)  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    rng = np.random.default_rng(1)
    axes = rng.normal(size=(100, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    near_pi = Rotation.from_rotvec(axes * (np.pi - rng.uniform(0, 1e-6, size=(100, 1))))
    exactly_pi = Rotation.from_rotvec(axes[:10] * np.pi)
    tiny = Rotation.from_rotvec(axes[:20] * np.logspace(-12, -3, 20)[:, None])
    return Rotation.concatenate([uniform, near_pi, exactly_pi, tiny, Rotation.identity(1)])


@pytest.fixture(params=[1.0, -1.0], ids=["w>=0", "negated"])
def sign(request):
    return request.param


def _so3(rotations: Rotation, sign: float = 1.0) -> mj.SO3:
    return mj.SO3.from_quaternion(sign * _wxyz(rotations))


def test_as_matrix(rotations, sign):
    np.testing.assert_allclose(_so3(rotations, sign).as_matrix(), rotations.as_matrix(), atol=1e-14)


def test_from_matrix(rotations):
    ours = mj.SO3.from_matrix(rotations.as_matrix())
    expected = _wxyz(rotations)
    # q and −q are one rotation: compare up to sign.
    dots = np.abs(np.sum(np.asarray(ours.wxyz) * expected, axis=-1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-13)
    assert np.all(np.asarray(ours.wxyz)[:, 0] >= 0)


def test_compose(rotations, sign):
    other = Rotation.random(len(rotations), random_state=3)  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    composed = _so3(rotations, sign) @ _so3(other)
    np.testing.assert_allclose(composed.as_matrix(), (rotations * other).as_matrix(), atol=1e-13)


def test_apply(rotations, sign):
    v = np.random.default_rng(4).normal(size=(len(rotations), 3))
    np.testing.assert_allclose(_so3(rotations, sign).apply(v), rotations.apply(v), atol=1e-13)


def test_inverse(rotations, sign):
    np.testing.assert_allclose(_so3(rotations, sign).inverse().as_matrix(), rotations.inv().as_matrix(), atol=1e-14)


def test_exp(rotations):
    rotvec = rotations.as_rotvec()
    np.testing.assert_allclose(mj.SO3.exp(rotvec).as_matrix(), rotations.as_matrix(), atol=1e-14)


def test_log(rotations, sign):
    ours = np.array(_so3(rotations, sign).log())
    expected = rotations.as_rotvec()
    # At exactly π, ω and −ω are the same rotation; compare as rotations there.
    np.testing.assert_allclose(Rotation.from_rotvec(ours).as_matrix(), rotations.as_matrix(), atol=1e-13)
    assert np.all(np.linalg.norm(ours, axis=-1) <= np.pi + 1e-12)
    away_from_pi = np.linalg.norm(expected, axis=-1) < np.pi - 1e-3
    np.testing.assert_allclose(ours[away_from_pi], expected[away_from_pi], atol=1e-13)
    # Near π the angle itself is accurate (acos-based logs lose ~8 digits there).
    np.testing.assert_allclose(np.linalg.norm(ours, axis=-1), rotations.magnitude(), atol=1e-13)


def test_random_is_uniform():
    r = mj.SO3.random(jax.random.key(0), (20000,), dtype=jnp.float64)
    np.testing.assert_allclose(np.linalg.norm(r.wxyz, axis=-1), 1.0, atol=1e-14)
    # Under the Haar measure the angle θ has density (1 − cos θ)/π on [0, π], so
    # E[θ] = π/2 + 2/π, and E[tr R] = E[1 + 2 cos θ] = 0.
    angles = np.linalg.norm(np.array(r.log()), axis=-1)
    assert abs(np.mean(angles) - (np.pi / 2 + 2 / np.pi)) < 0.02
    assert abs(np.mean(np.trace(np.asarray(r.as_matrix()), axis1=-2, axis2=-1))) < 0.03


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_dtype_follows_input(dtype):
    q = jnp.asarray([1.0, 2.0, 3.0, 4.0], dtype=dtype)
    r = mj.SO3.from_quaternion(q)
    assert r.wxyz.dtype == dtype
    assert r.as_matrix().dtype == dtype
    assert r.log().dtype == dtype
    assert r.retract(jnp.zeros(3, dtype)).wxyz.dtype == dtype
    assert mj.SO3.identity(dtype=dtype).wxyz.dtype == dtype
    assert mj.SO3.random(jax.random.key(0), dtype=dtype).wxyz.dtype == dtype


def test_batch_shapes_broadcast():
    a = mj.SO3.random(jax.random.key(0), (4, 1))
    b = mj.SO3.random(jax.random.key(1), (1, 5))
    assert (a @ b).batch_shape == (4, 5)
    assert a.apply(jnp.ones((4, 7, 3))).shape == (4, 7, 3)
    assert a.retract(jnp.zeros((4, 1, 3))).batch_shape == (4, 1)


def test_from_quaternion_refuses_bad_input():
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 4\)"):
        mj.SO3.from_quaternion(jnp.ones(3))
    with pytest.raises(Exception, match="zero"):
        mj.SO3.from_quaternion(jnp.zeros(4))
    with pytest.raises(Exception, match="not finite"):
        mj.SO3.from_quaternion(jnp.array([1.0, jnp.nan, 0.0, 0.0]))
    with pytest.raises(Exception, match="zero"):
        jax.jit(mj.SO3.from_quaternion)(jnp.zeros((2, 4)))


def test_from_matrix_refuses_or_projects_non_rotations():
    rotation = Rotation.random(random_state=5).as_matrix()  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    with pytest.raises(Exception, match="not a rotation matrix"):
        mj.SO3.from_matrix(1.1 * rotation)
    with pytest.raises(Exception, match="not a rotation matrix"):
        mj.SO3.from_matrix(-rotation)  # det = −1: a reflection
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3, 3\)"):
        mj.SO3.from_matrix(np.eye(4))
    noisy = rotation + 1e-3 * np.random.default_rng(6).normal(size=(3, 3))
    projected = mj.SO3.from_matrix(noisy, project=True).as_matrix()
    np.testing.assert_allclose(projected, nearest_rotation(noisy), atol=1e-13)  # orthogonal Procrustes
