"""Chart derivatives (eq. 3) against central finite differences of a chart built with
scipy, and finite, accurate derivatives of the quaternion maps at θ = 0 and θ = π."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import manifold_jax as mj
from manifold_jax._manifolds import _quaternion as quaternion


def _objective_jax(rotation: mj.SO3, data):
    u, v, a = data
    matrix = rotation.as_matrix()
    return jnp.sum(jnp.einsum("ni,ij,nj->n", u, matrix, v) ** 2) + jnp.sum(a * matrix) + jnp.sin(matrix[0, 1])


def _objective_numpy(matrix: np.ndarray, data) -> float:
    u, v, a = data
    return np.sum(np.einsum("ni,ij,nj->n", u, matrix, v) ** 2) + np.sum(a * matrix) + np.sin(matrix[0, 1])


def _chart_numpy(r0: Rotation, data):
    """ω ↦ f(R0·exp(J(ω))), built with scipy only."""
    return lambda omega: _objective_numpy((r0 * Rotation.from_rotvec(omega)).as_matrix(), data)


def _finite_difference_grad_hessian(f, n: int, h: float = 1e-4):
    eye = np.eye(n)
    grad = np.array([(f(h * e) - f(-h * e)) / (2 * h) for e in eye])
    hess = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            hess[i, j] = (
                f(h * (eye[i] + eye[j]))
                - f(h * (eye[i] - eye[j]))
                - f(h * (eye[j] - eye[i]))
                + f(-h * (eye[i] + eye[j]))
            ) / (4 * h * h)
    return grad, hess


def _data(seed):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(6, 3)), rng.normal(size=(6, 3)), rng.normal(size=(3, 3))


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(4))
def test_value_grad_hessian_against_scipy_finite_differences(seed):
    data = _data(seed)
    r0 = Rotation.random(random_state=seed)  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    y = mj.SO3.from_quaternion(np.roll(r0.as_quat(), 1))
    f, g, H = mj.value_grad_hessian(_objective_jax, y, jax.tree.map(jnp.asarray, data))
    chart = _chart_numpy(r0, data)
    g_fd, H_fd = _finite_difference_grad_hessian(chart, 3)
    np.testing.assert_allclose(f, chart(np.zeros(3)), rtol=1e-13)
    np.testing.assert_allclose(g, g_fd, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(H, H_fd, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(H, H.T)


@pytest.mark.slow
def test_value_grad_hessian_at_half_turns_and_identity():
    data = jax.tree.map(jnp.asarray, _data(7))
    for r0 in [Rotation.identity(), Rotation.from_rotvec([np.pi, 0, 0]), Rotation.from_rotvec([0, 0, np.pi - 1e-9])]:
        y = mj.SO3.from_quaternion(np.roll(r0.as_quat(), 1))
        f, g, H = mj.value_grad_hessian(_objective_jax, y, data)
        g_fd, H_fd = _finite_difference_grad_hessian(_chart_numpy(r0, jax.tree.map(np.asarray, data)), 3)
        assert np.all(np.isfinite(g)) and np.all(np.isfinite(H))
        np.testing.assert_allclose(g, g_fd, rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(H, H_fd, rtol=1e-5, atol=1e-5)


@pytest.mark.slow
def test_second_order_chart_matches_exact_retraction():
    """The paper's remark after eq. 9: exp to second order gives the same g and H."""
    data = jax.tree.map(jnp.asarray, _data(8))
    y = mj.SO3.random(jax.random.key(3), dtype=jnp.float64)
    exact = lambda omega: _objective_jax(y.retract(omega), data)
    g_exact = jax.grad(exact)(jnp.zeros(3))
    H_exact = jax.hessian(exact)(jnp.zeros(3))
    _, g, H = mj.value_grad_hessian(_objective_jax, y, data)
    np.testing.assert_allclose(g, g_exact, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(H, H_exact, rtol=1e-11, atol=1e-11)


def test_value_grad_hessian_on_products_under_jit_and_vmap():
    rng = np.random.default_rng(9)
    data = jax.tree.map(jnp.asarray, _data(9))

    def fn(y, data):
        rotation, offset = y
        return _objective_jax(rotation, data) + jnp.sum((offset - 1.0) ** 3) + offset[0] * rotation.as_matrix()[2, 2]

    rotations = mj.SO3.random(jax.random.key(4), (5,), dtype=jnp.float64)
    offsets = jnp.asarray(rng.normal(size=(5, 2)))
    batched = jax.jit(jax.vmap(lambda r, o: mj.value_grad_hessian(fn, (r, o), data)))
    f, g, H = batched(rotations, offsets)
    assert g.shape == (5, 5) and H.shape == (5, 5, 5)
    for k in range(5):
        r0 = Rotation.from_quat(np.roll(np.asarray(rotations.wxyz[k]), -1))
        o0 = np.asarray(offsets[k])
        np_data = jax.tree.map(np.asarray, data)

        def chart(xi):
            matrix = (r0 * Rotation.from_rotvec(xi[:3])).as_matrix()
            o = o0 + xi[3:]
            return _objective_numpy(matrix, np_data) + np.sum((o - 1.0) ** 3) + o[0] * matrix[2, 2]

        g_fd, H_fd = _finite_difference_grad_hessian(chart, 5)
        np.testing.assert_allclose(g[k], g_fd, rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(H[k], H_fd, rtol=1e-5, atol=1e-5)


# The quaternion maps at θ ∈ {0, 1e-9, π − 1e-9, π}: values and derivatives finite and
# equal to central differences of scipy's maps.
_ANGLES = [0.0, 1e-9, 1e-4, 0.5, np.pi - 1e-9, np.pi]
_AXIS = np.array([0.48, -0.6, 0.64])


@pytest.mark.slow
@pytest.mark.parametrize("angle", _ANGLES)
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_exp_derivatives_finite_and_accurate(angle, dtype):
    omega = jnp.asarray(angle * _AXIS, dtype=dtype)
    jacobian = jax.jacfwd(lambda w: quaternion.as_matrix(quaternion.exp(w)))(omega)
    hessian = jax.hessian(lambda w: quaternion.exp(w))(omega)
    assert np.all(np.isfinite(jacobian)) and np.all(np.isfinite(hessian))
    h = 1e-6
    omega64 = np.asarray(angle * _AXIS, dtype=np.float64)
    fd = np.stack(
        [
            (Rotation.from_rotvec(omega64 + h * e).as_matrix() - Rotation.from_rotvec(omega64 - h * e).as_matrix())
            / (2 * h)
            for e in np.eye(3)
        ],
        axis=-1,
    )
    tolerance = 1e-7 if dtype == jnp.float64 else 2e-3
    np.testing.assert_allclose(jacobian, fd, atol=tolerance)


@pytest.mark.slow
@pytest.mark.parametrize("angle", _ANGLES)
@pytest.mark.parametrize("sign", [1.0, -1.0])
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_log_derivatives_finite(angle, sign, dtype):
    q = jnp.asarray(sign * np.roll(Rotation.from_rotvec(angle * _AXIS).as_quat(), 1), dtype=dtype)
    value = quaternion.log(q)
    jacobian = jax.jacfwd(quaternion.log)(q)
    hessian = jax.hessian(lambda x: jnp.sum(quaternion.log(x) ** 2))(q)
    assert np.all(np.isfinite(value)) and np.all(np.isfinite(jacobian)) and np.all(np.isfinite(hessian))
    np.testing.assert_allclose(np.linalg.norm(value), angle, atol=1e-12 if dtype == jnp.float64 else 1e-6)


@pytest.mark.parametrize("angle", _ANGLES)
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_from_matrix_derivatives_finite(angle, dtype):
    matrix = jnp.asarray(Rotation.from_rotvec(angle * _AXIS).as_matrix(), dtype=dtype)
    jacobian = jax.jacfwd(quaternion.from_matrix)(matrix)
    assert np.all(np.isfinite(jacobian))


def test_local_retract_derivative_at_chart_centre_is_identity():
    """d local(y, retract(y, ω))/dω = I at ω = 0, also at a half turn."""
    for y in [mj.SO3.identity(dtype=jnp.float64), mj.SO3.exp(jnp.array([np.pi, 0.0, 0.0]))]:
        jacobian = jax.jacfwd(lambda w: y.local(y.retract(w)))(jnp.zeros(3))
        np.testing.assert_allclose(jacobian, np.eye(3), atol=1e-14)
