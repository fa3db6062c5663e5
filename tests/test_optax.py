"""Training manifold parameters with optax: zero_tangent, tangent_grad, apply_updates.
Oracles: the Kabsch closed form, finite differences along scipy's rotations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation
from wahba import angle_between, umeyama

import manifold_jax as mj

optax = pytest.importorskip("optax")


def _rigid_loss(params, batch):
    """mean |R p + t − q|², for params (SO3, t) or an SE3."""
    p, q = batch
    moved = params.apply(p) if isinstance(params, mj.SE3) else params[0].apply(p) + params[1]
    return jnp.mean(jnp.sum((moved - q) ** 2, axis=-1))


def _train(params, batch, steps=2000):
    """Adam with the learning rate decaying from 0.1 to 1e-6, exactly the loop of the
    README: init on zero_tangent, tangent_grad, update, apply_updates."""
    tx = optax.adam(optax.exponential_decay(0.1, steps, 1e-5))

    @jax.jit
    def run(params):
        def step(carry, _):
            params, state = carry
            grads = mj.tangent_grad(_rigid_loss)(params, batch)
            updates, state = tx.update(grads, state, mj.zero_tangent(params))
            return (mj.apply_updates(params, updates), state), None

        (params, _), _ = jax.lax.scan(step, (params, tx.init(mj.zero_tangent(params))), None, length=steps)
        return params

    return run(params)


@pytest.mark.parametrize("kind", ["product", "se3"])
def test_adam_fits_a_rigid_motion_like_kabsch(kind):
    rng = np.random.default_rng(31)
    p = rng.normal(size=(30, 3))
    truth = Rotation.from_rotvec([1.2, -2.0, 0.7])  # 2.4 rad from the start
    q = truth.apply(p) + np.array([1.0, -2.0, 0.5]) + 0.05 * rng.normal(size=p.shape)
    batch = (jnp.asarray(p), jnp.asarray(q))
    start = (mj.SO3.identity(), jnp.zeros(3)) if kind == "product" else mj.SE3.identity()
    fitted = _train(start, batch)
    rotation, translation = (fitted.rotation, fitted.translation) if kind == "se3" else fitted
    expected_rotation, _, expected_translation = umeyama(p, q)
    # Adam with the decaying rate reaches the optimum to rounding here (~1e-13); the
    # bound leaves room for other platforms' arithmetic, far below the noise (0.05).
    angle = angle_between(np.asarray(rotation.as_matrix()), expected_rotation)
    assert angle < 1e-10
    assert np.abs(np.asarray(translation) - expected_translation).max() < 1e-10


def _perturbed(wxyz, omega):
    """R·exp(J(ω)) by scipy: the right perturbation, independently of the library."""
    rotation = Rotation.from_quat(np.roll(wxyz, -1, axis=-1)) * Rotation.from_rotvec(omega)
    return mj.SO3(jnp.asarray(np.roll(rotation.as_quat(), 1, axis=-1)))


def _mixed_loss(params, a):
    rotations, pose, offset = params
    x = rotations.apply(a[:2]).sum() * jnp.cos(offset[0]) + offset[1] ** 3
    return x + jnp.sum(pose.apply(a) ** 3) + jnp.sum(rotations.as_matrix() @ pose.rotation.as_matrix())


_loss = jax.jit(_mixed_loss)
_grad = jax.jit(mj.tangent_grad(_mixed_loss))


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_tangent_grad_is_the_chart_gradient(seed):
    """For params (SO3 batch of 2, SE3, array): each leaf's gradient against central
    differences of the loss along that leaf's chart, built with scipy."""
    rng = np.random.default_rng(seed)
    rotations = rng.normal(size=(2, 4))
    rotations /= np.linalg.norm(rotations, axis=-1, keepdims=True)
    pose_wxyz = rng.normal(size=4)
    pose_wxyz /= np.linalg.norm(pose_wxyz)
    pose_t, offset, a = rng.normal(size=3), rng.normal(size=2), jnp.asarray(rng.normal(size=(3, 3)))

    def build(rotation_omega, pose_xi, offset_delta):
        return (
            _perturbed(rotations, rotation_omega),
            mj.SE3(_perturbed(pose_wxyz, pose_xi[:3]), jnp.asarray(pose_t + pose_xi[3:])),
            jnp.asarray(offset + offset_delta),
        )

    zeros = (np.zeros((2, 3)), np.zeros(6), np.zeros(2))
    grads = _grad(build(*zeros), a)
    assert [g.shape for g in grads] == [(2, 3), (6,), (2,)]
    h = 1e-6
    for leaf, grad in enumerate(grads):
        expected = np.zeros(grad.shape)
        for index in np.ndindex(grad.shape):
            steps = [z.copy() for z in zeros]
            steps[leaf][index] = h
            plus = float(_loss(build(*steps), a))
            steps[leaf][index] = -h
            minus = float(_loss(build(*steps), a))
            expected[index] = (plus - minus) / (2 * h)
        np.testing.assert_allclose(np.asarray(grad), expected, rtol=1e-6, atol=1e-6)


def test_zero_tangent_and_apply_updates():
    params = {
        "rotations": mj.SO3.identity((5,), dtype=jnp.float32),
        "pose": mj.SE3.identity(),
        "direction": mj.S2(mj.SO3.identity()),
        "line": mj.Line3(mj.SO3.identity(), jnp.zeros(()), jnp.zeros(())),
        "scale": jnp.zeros(()),
    }
    zero = mj.zero_tangent(params)
    assert {k: v.shape for k, v in zero.items()} == {
        "rotations": (5, 3),
        "pose": (6,),
        "direction": (2,),
        "line": (4,),
        "scale": (),
    }
    assert zero["rotations"].dtype == jnp.float32 and zero["pose"].dtype == jnp.float64

    rng = np.random.default_rng(32)
    updates = jax.tree.map(lambda z: jnp.asarray(rng.normal(size=z.shape)), zero)
    moved = jax.jit(mj.apply_updates)(params, updates)
    assert moved["rotations"].wxyz.dtype == jnp.float32
    expected = Rotation.from_rotvec(np.array(updates["rotations"])).as_matrix()
    np.testing.assert_allclose(np.asarray(moved["rotations"].as_matrix()), expected, atol=1e-6)
    xi = np.array(updates["pose"])
    np.testing.assert_allclose(
        np.asarray(moved["pose"].rotation.as_matrix()), Rotation.from_rotvec(xi[:3]).as_matrix(), atol=1e-14
    )
    np.testing.assert_allclose(np.asarray(moved["pose"].translation), xi[3:], atol=0)
    np.testing.assert_allclose(np.asarray(moved["scale"]), np.asarray(updates["scale"]), atol=0)
    with pytest.raises(ValueError, match="tangent shape"):
        mj.apply_updates(params, {**updates, "pose": jnp.zeros(7)})


def test_points_given_to_the_optimiser_are_refused_by_name():
    """tx.init(params) on the points themselves makes optax's state, and so its updates,
    of quaternions: mj.apply_updates refuses them and names the bridge, as it does for
    updates of another structure (a missing leaf)."""
    params = (mj.SO3.identity(), jnp.zeros(3))
    tx = optax.sgd(0.1)
    state = tx.init(params)  # the mistake: points, not mj.zero_tangent(params)
    updates, _ = tx.update(jax.tree.map(jnp.ones_like, params), state, params)
    with pytest.raises(ValueError, match=r"manifold point \(SO3\).*tx.init\(mj.zero_tangent\(params\)\)"):
        mj.apply_updates(params, updates)
    with pytest.raises(ValueError, match=r"structure of mj.zero_tangent\(params\).*mj.apply_updates"):
        mj.apply_updates(params, (jnp.zeros(3),))
    # The bridge as documented moves the point and keeps it a rotation.
    moved = mj.apply_updates(params, (jnp.array([0.1, 0.0, 0.0]), jnp.ones(3)))
    np.testing.assert_allclose(np.asarray(moved[0].log()), [0.1, 0.0, 0.0], atol=1e-12)
