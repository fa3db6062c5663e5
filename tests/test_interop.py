"""Interop with scipy's Rotation and jaxlie's SO3/SE3, and jaxlie objects through the
solvers. Oracles: scipy's own matrices, the SVD (Wahba, Kabsch/Umeyama) closed forms."""

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.spatial.transform import Rotation
from wahba import angle_between, umeyama, wahba_closed_form, wahba_problems

import manifold_jax as mj

jaxlie = pytest.importorskip("jaxlie")


def _hard_quaternions(n_random: int = 1000, seed: int = 0) -> np.ndarray:
    """Unit quaternions wxyz: `n_random` uniform ones, half turns and near-half turns
    (π − 10⁻ᵏ, k = 0 … 15) about random axes, the identity, and every one of them
    with both signs (q and −q are the same rotation)."""
    rng = np.random.default_rng(seed)
    uniform = rng.normal(size=(n_random, 4))
    axes = rng.normal(size=(64, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.pi - np.concatenate([[0.0], 10.0 ** -np.arange(16.0)])
    angles = np.resize(angles, 64)[:, None]
    near_pi = np.concatenate([np.cos(angles / 2), np.sin(angles / 2) * axes], axis=1)
    q = np.concatenate([uniform / np.linalg.norm(uniform, axis=1, keepdims=True), near_pi, [[1.0, 0, 0, 0]]])
    return np.concatenate([q, -q])


def _scipy_matrices(wxyz: np.ndarray) -> np.ndarray:
    return Rotation.from_quat(np.roll(wxyz, -1, axis=-1)).as_matrix()


# -- scipy --------------------------------------------------------------------------


@pytest.mark.slow
def test_from_scipy_matches_scipy_matrices():
    wxyz = _hard_quaternions()
    scipy_rotations = Rotation.from_quat(np.roll(wxyz, -1, axis=-1))
    rotation = mj.SO3.from_scipy(scipy_rotations)
    assert rotation.batch_shape == (len(wxyz),) and rotation.wxyz.dtype == jnp.float64
    np.testing.assert_allclose(np.asarray(rotation.as_matrix()), scipy_rotations.as_matrix(), rtol=0, atol=1e-15 * 8)
    single = mj.SO3.from_scipy(scipy_rotations[3])
    assert single.batch_shape == ()
    assert mj.SO3.from_scipy(scipy_rotations, dtype=jnp.float32).wxyz.dtype == jnp.float32


def test_as_scipy_round_trip():
    wxyz = _hard_quaternions(seed=1)
    rotation = mj.SO3(jnp.asarray(wxyz))
    back = rotation.as_scipy()
    assert len(back) == len(wxyz)
    np.testing.assert_allclose(back.as_matrix(), _scipy_matrices(wxyz), rtol=0, atol=1e-15 * 8)
    # scipy stores the quaternion it is given (normalised), sign included.
    again = mj.SO3.from_scipy(back)
    np.testing.assert_allclose(np.asarray(again.wxyz), wxyz, rtol=0, atol=4e-16)


def test_from_quaternion_scalar_last():
    wxyz = _hard_quaternions(seed=2)
    xyzw = np.roll(wxyz, -1, axis=-1)
    for sign in (1.0, -1.0):
        rotation = mj.SO3.from_quaternion(3.0 * sign * xyzw, scalar_first=False)
        np.testing.assert_allclose(np.asarray(rotation.wxyz), sign * wxyz, rtol=0, atol=4e-16)
        np.testing.assert_allclose(np.asarray(rotation.as_matrix()), _scipy_matrices(wxyz), rtol=0, atol=8e-15)


# -- jaxlie round trips -------------------------------------------------------------


def test_jaxlie_so3_round_trips_and_matrices():
    wxyz = _hard_quaternions(seed=3)
    rotation = mj.SO3(jnp.asarray(wxyz))
    as_jaxlie = rotation.as_jaxlie()
    assert type(as_jaxlie) is jaxlie.SO3
    np.testing.assert_array_equal(np.asarray(as_jaxlie.wxyz), wxyz)
    np.testing.assert_allclose(np.asarray(as_jaxlie.as_matrix()), _scipy_matrices(wxyz), rtol=0, atol=8e-15)
    back = mj.SO3.from_jaxlie(as_jaxlie)
    np.testing.assert_allclose(np.asarray(back.wxyz), wxyz, rtol=0, atol=4e-16)
    # jaxlie → mj → jaxlie, starting from jaxlie's own rotations.
    own = jaxlie.SO3.exp(jnp.asarray(np.random.default_rng(4).normal(size=(1000, 3)) * 2))
    np.testing.assert_allclose(
        np.asarray(mj.SO3.from_jaxlie(own).as_jaxlie().wxyz), np.asarray(own.wxyz), rtol=0, atol=4e-16
    )
    np.testing.assert_allclose(
        np.asarray(mj.SO3.from_jaxlie(own).as_matrix()), np.asarray(own.as_matrix()), rtol=0, atol=8e-15
    )


def test_jaxlie_se3_round_trips_and_action():
    wxyz = _hard_quaternions(seed=5)
    rng = np.random.default_rng(6)
    translation = rng.normal(size=(len(wxyz), 3))
    points = rng.normal(size=(len(wxyz), 3))
    motion = mj.SE3(mj.SO3(jnp.asarray(wxyz)), translation)
    as_jaxlie = motion.as_jaxlie()
    assert type(as_jaxlie) is jaxlie.SE3
    np.testing.assert_array_equal(np.asarray(as_jaxlie.translation()), translation)
    expected = np.einsum("nij,nj->ni", _scipy_matrices(wxyz), points) + translation
    np.testing.assert_allclose(np.asarray(as_jaxlie.apply(points)), expected, rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(motion.apply(points)), expected, rtol=0, atol=1e-13)
    back = mj.SE3.from_jaxlie(as_jaxlie)
    np.testing.assert_allclose(np.asarray(back.rotation.wxyz), wxyz, rtol=0, atol=4e-16)
    np.testing.assert_array_equal(np.asarray(back.translation), translation)


def test_wrong_types_are_refused():
    with pytest.raises(TypeError):
        mj.SO3.from_jaxlie(jaxlie.SE3.identity())
    with pytest.raises(TypeError):
        mj.SE3.from_jaxlie(jaxlie.SO3.identity())
    with pytest.raises(TypeError, match="SO2"):
        mj.minimise(lambda y, a: jnp.sum(y.unit_complex), jaxlie.SO2.identity())


def test_importing_manifold_jax_imports_neither_library():
    code = "import sys, manifold_jax; print(sorted(m for m in ('jaxlie', 'scipy', 'optax') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


# -- jaxlie objects through the solvers ---------------------------------------------


def _jaxlie_wahba(rotation, data):
    """Σ w|u − R v|², written with jaxlie's methods."""
    u, v, w = data
    return jnp.sum(w * jnp.sum((u - v @ rotation.as_matrix().T) ** 2, axis=-1))


@pytest.mark.slow
def test_minimise_takes_and_returns_jaxlie_under_jit_and_jvp():
    """From a jaxlie start (near a half turn from it): the objective sees jaxlie
    objects, the solution is a jaxlie.SO3 at the SVD solution, and its derivative
    with respect to the data, through the implicit adjoint, matches central finite
    differences of the SVD solution. (`mj.maximise` with jaxlie: test_covariance.py.)"""
    u, v, w = wahba_problems(1, seed=11, near_pi=1)
    direction = np.random.default_rng(13).normal(size=u.shape[1:])
    seen = []

    def cost(rotation, data):
        seen.append(type(rotation))
        return _jaxlie_wahba(rotation, data)

    @jax.jit
    def fitted(t):
        data = (jnp.asarray(u[0]) + t * jnp.asarray(direction), jnp.asarray(v[0]), jnp.asarray(w[0]))
        value = mj.minimise(cost, jaxlie.SO3.identity(), data).value
        return value, value.as_matrix()

    (value, matrix), (_, derivative) = jax.jvp(fitted, (0.0,), (1.0,))
    assert type(value) is jaxlie.SO3 and set(seen) == {jaxlie.SO3}
    closed = lambda t: wahba_closed_form(u + t * direction, v, w)[0]
    assert angle_between(np.asarray(matrix), closed(0.0)) < 1e-9
    h = 1e-5
    np.testing.assert_allclose(np.asarray(derivative), (closed(h) - closed(-h)) / (2 * h), rtol=0, atol=1e-8)


@pytest.mark.slow
def test_least_squares_over_a_pytree_with_jaxlie_se3():
    """A similarity fit q ≈ e^σ (R p + t) over {pose: jaxlie.SE3, log_scale}: Umeyama."""
    rng = np.random.default_rng(14)
    source = rng.normal(size=(15, 3))
    truth = Rotation.random(random_state=15).as_matrix()  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    target = 1.7 * source @ truth.T + np.array([0.3, -1.0, 2.0]) + 0.05 * rng.normal(size=(15, 3))

    def residual(y, data):
        assert type(y["pose"]) is jaxlie.SE3
        p, q = data
        return jnp.exp(y["log_scale"]) * jax.vmap(y["pose"].apply)(p) - q

    y0 = {"pose": jaxlie.SE3.identity(), "log_scale": jnp.zeros(())}
    sol = mj.least_squares(residual, y0, (jnp.asarray(source), jnp.asarray(target)))
    assert type(sol.value["pose"]) is jaxlie.SE3
    rotation, scale, translation = umeyama(source, target, scale=True)
    pose = sol.value["pose"]
    fitted_scale = np.exp(np.asarray(sol.value["log_scale"]))
    assert angle_between(np.asarray(pose.rotation().as_matrix()), rotation) < 1e-9
    np.testing.assert_allclose(fitted_scale, scale, rtol=1e-9)
    np.testing.assert_allclose(fitted_scale * np.asarray(pose.translation()), translation, rtol=0, atol=1e-9)


@pytest.mark.slow
def test_batch_minimise_with_jaxlie_compiles_once():
    u, v, w = wahba_problems(8, seed=16, near_pi=2)
    traces = []

    def cost(rotation, data):
        traces.append(type(rotation))
        return _jaxlie_wahba(rotation, data)

    y0 = jaxlie.SO3.identity(batch_axes=(8,))
    first = 0  # the traces of the first call, counted below
    for scale in (1.0, 2.0):
        data = (jnp.asarray(scale * u), jnp.asarray(v), jnp.asarray(w))
        sol = mj.batch_minimise(cost, y0, data)
        if scale == 1.0:
            first = len(traces)
    assert len(traces) == first > 0, "the second call recompiled"
    assert type(sol.value) is jaxlie.SO3 and sol.value.wxyz.shape == (8, 4)
    assert np.all(np.asarray(sol.result == optx.RESULTS.successful))
    assert np.all(angle_between(np.asarray(sol.value.as_matrix()), wahba_closed_form(2 * u, v, w)) < 1e-9)


@pytest.mark.slow
def test_multistart_with_jaxlie_starts():
    if not hasattr(mj, "multistart"):
        pytest.skip("mj.multistart is not in this checkout")
    u, v, w = wahba_problems(1, seed=17, near_pi=1)
    starts = mj.SO3.covering(4).as_jaxlie()
    sol = mj.multistart(_jaxlie_wahba, starts, tuple(jnp.asarray(x[0]) for x in (u, v, w)))
    assert type(sol.value) is jaxlie.SO3 and sol.value.wxyz.shape == (4,)
    assert angle_between(np.asarray(sol.value.as_matrix()), wahba_closed_form(u, v, w)[0]) < 1e-9
