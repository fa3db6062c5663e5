"""Batched points as sequences (indexing, slicing, len, iteration), their repr, and
`SO3.mean` (issue 27, items 3 and 5).

Oracles: scipy's `Rotation` (its indexing and `Rotation.mean`, with scipy's own mean
tests ported), NumPy indexing of the stored arrays, and the chordal cost
Σ w |R − Rᵢ|²_F minimised over a dense set of rotations.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

import manifold_jax as mj


def _rotations(n, seed=0):
    return Rotation.random(n, random_state=seed)  # pyright: ignore[reportCallIssue]


def _same_rotation(ours: mj.SO3, theirs: Rotation, atol=1e-12):
    q = np.asarray(ours.wxyz)
    expected = np.asarray(theirs.as_quat(scalar_first=True))
    sign = np.where(np.sum(q * expected, axis=-1, keepdims=True) < 0, -1.0, 1.0)
    np.testing.assert_allclose(q, sign * expected, atol=atol)


# -- indexing ---------------------------------------------------------------------------

_INDICES = [0, -1, 3, slice(2, 5), slice(None, None, -2), slice(7, 7), np.array([4, 0, 4]), np.arange(8) % 3 == 0]


@pytest.mark.parametrize("index", _INDICES, ids=repr)
def test_indexing_as_scipy(index):
    theirs = _rotations(8)
    ours = mj.SO3.from_scipy(theirs)
    assert len(ours) == len(theirs) == 8
    picked = ours[index]
    assert picked.batch_shape == np.empty(8)[index].shape
    if picked.batch_shape != (0,):
        _same_rotation(picked, theirs[index])


def test_indexing_every_point_type_and_several_batch_axes():
    key = jax.random.key(1)
    rotations = mj.SO3.random(key, (3, 4))
    points = {
        "SO3": rotations,
        "SE3": mj.SE3(rotations, jax.random.normal(key, (3, 4, 3))),
        "S2": mj.S2(rotations),
        "Line3": mj.Line3(rotations, jnp.arange(12.0).reshape(3, 4), -jnp.arange(12.0).reshape(3, 4)),
    }
    for index in [1, (2, 3), (slice(None), 1), (..., 0), (None, 1), (np.array([0, 2]), slice(1, 3))]:
        for name, point in points.items():
            picked = point[index]
            assert type(picked) is type(point)
            assert picked.batch_shape == np.empty((3, 4))[index].shape, (name, index)
            # Each array indexed on its batch axes only: NumPy's indexing of the batch
            # positions, whose rows of the stored arrays are then taken.
            rows = np.arange(12).reshape(3, 4)[index]
            for ours, whole in zip(jax.tree.leaves(picked), jax.tree.leaves(point)):
                expected = np.asarray(whole).reshape((12,) + whole.shape[2:])[rows]
                np.testing.assert_array_equal(np.asarray(ours), expected)
    assert len(points["SE3"]) == 3 and [p.batch_shape for p in points["S2"]] == [(4,)] * 3


def test_indexing_refusals_and_tracing():
    r = mj.SO3.random(jax.random.key(0), (5,))
    with pytest.raises(IndexError, match="out of range"):
        r[5]
    with pytest.raises(IndexError, match="out of range"):
        r[-6]
    with pytest.raises(TypeError, match="no len"):
        len(r[0])
    with pytest.raises(TypeError, match="cannot be indexed"):
        r[0][0]
    # A traced index under jit, and vmap over a batch.
    np.testing.assert_array_equal(jax.jit(lambda p, i: p[i].wxyz)(r, 3), r.wxyz[3])
    np.testing.assert_array_equal(jax.vmap(lambda p: p.wxyz)(r), r.wxyz)
    assert [p.batch_shape for p in r] == [()] * 5


# -- repr -------------------------------------------------------------------------------


@pytest.mark.slow
def test_repr_of_points():
    r = mj.SO3.exp(jnp.array([0.0, 0.0, np.pi / 2]))
    text = repr(r)
    assert text.startswith("SO3(wxyz=[0.707107, 0.") and "angle=1.5708 rad = 90°" in text
    assert repr(mj.SO3.identity((5, 2))) == "SO3(batch_shape=(5, 2), dtype=float64)"
    assert repr(mj.SE3.identity((3,), dtype=jnp.float32)) == "SE3(batch_shape=(3,), dtype=float32)"
    assert "translation=[0., 0., 0.]" in repr(mj.SE3.identity())
    assert "\n" not in repr(mj.Line3.covering(1)[0])
    # Traced points print their batch shape, under jit and vmap.
    seen = []
    jax.jit(lambda p: seen.append(repr(p)) or p)(r)
    jax.vmap(lambda p: seen.append(repr(p)) or p)(mj.SO3.identity((2,)))
    assert seen == ["SO3(batch_shape=(), dtype=float64)"] * 2


# -- SO3.mean ---------------------------------------------------------------------------

_mean = jax.jit(lambda r, w: r.mean(w).wxyz)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 11), spread=st.floats(0.01, 3.0))
def test_mean_matches_scipy(seed, n, spread):
    rng = np.random.default_rng(seed)
    centre = Rotation.random(random_state=seed)  # pyright: ignore[reportCallIssue]
    theirs = centre * Rotation.from_rotvec(spread * rng.normal(size=(n, 3)))
    weights = rng.uniform(0, 2, n)
    # Random signs of the stored quaternions: the mean must not see them. One compiled
    # shape: padded to 12 rotations of weight zero, which must not count either.
    padded = np.concatenate([theirs.as_quat(scalar_first=True), _rotations(12 - n, seed).as_quat(scalar_first=True)])
    ours = mj.SO3(jnp.asarray(padded * rng.choice([-1, 1], (12, 1))))
    expected = theirs.mean(weights=weights)
    weights_12 = jnp.asarray(np.concatenate([weights, np.zeros(12 - n)]))
    matrix = sum(w * np.outer(q, q) for w, q in zip(weights, theirs.as_quat(scalar_first=True)))
    gap = np.diff(np.linalg.eigvalsh(matrix)[-2:])[0] / np.sum(weights)
    if gap > 1e-6:  # a unique mean
        _same_rotation(mj.SO3(_mean(ours, weights_12)), expected, atol=1e-9 / gap)
        # It minimises the chordal cost: no rotation nearby does better.
        best = mj.SO3(_mean(ours, weights_12)).as_matrix()
        cost = lambda m: np.sum(weights * np.sum((m - theirs.as_matrix()) ** 2, axis=(1, 2)))  # noqa: E731
        nearby = Rotation.from_matrix(np.asarray(best)) * Rotation.from_rotvec(1e-3 * rng.normal(size=(20, 3)))
        assert all(cost(np.asarray(best)) <= cost(m) + 1e-12 for m in nearby.as_matrix())


def test_scipy_mean():
    # scipy's test_mean: rotations ±θ about each axis average to the identity.
    axes = np.concatenate((-np.eye(3), np.eye(3)))
    for t in np.linspace(0, np.pi / 2, 25):
        mean = mj.SO3(_mean(mj.SO3.exp(jnp.asarray(t * axes)), jnp.ones(6)))
        assert mean.batch_shape == ()
        np.testing.assert_allclose(np.linalg.norm(mean.log()), 0.0, atol=1e-10)


def test_scipy_weighted_mean():
    # scipy's test_weighted_mean: doubling a weight is including the rotation twice.
    axes = np.array([[0.0, 0, 0], [1, 0, 0], [1, 0, 0]])
    for t in np.linspace(0, np.pi / 2, 25):
        weighted = mj.SO3(_mean(mj.SO3.exp(jnp.asarray(t * axes[:2])), jnp.array([1.0, 2.0])))
        repeated = mj.SO3(_mean(mj.SO3.exp(jnp.asarray(t * axes)), jnp.ones(3)))
        np.testing.assert_allclose(np.linalg.norm((weighted.inverse() @ repeated).log()), 0.0, atol=1e-6)


def test_scipy_mean_compare_axis():
    # scipy's test_mean_compare_axis: a mean along one axis (here by vmap) is the mean
    # of each slice.
    q = np.random.default_rng(0).normal(size=(4, 5, 4))
    ours = jax.vmap(lambda w: mj.SO3.from_quaternion(w).mean().wxyz, in_axes=1)(jnp.asarray(q))
    for i in range(5):
        _same_rotation(mj.SO3(ours[i]), Rotation.from_quat(q[:, i], scalar_first=True).mean(), atol=1e-10)
    # Over every batch axis by default, as scipy's mean without `axis`.
    everything = Rotation.from_quat(q.reshape(-1, 4), scalar_first=True).mean()
    _same_rotation(mj.SO3.from_quaternion(jnp.asarray(q)).mean(), everything, atol=1e-10)


@pytest.mark.slow
def test_scipy_mean_input_validation():
    r = mj.SO3.from_quaternion(jnp.eye(4))
    with pytest.raises(ValueError, match="non-negative"):
        r.mean(weights=-jnp.ones(4))
    with pytest.raises(ValueError, match="non-negative"):
        r.mean(weights=jnp.zeros(4))
    with pytest.raises(ValueError, match=r"weights must have shape \(4,\)"):
        r.mean(weights=jnp.ones(3))
    with pytest.raises(ValueError, match="non-empty batch"):
        mj.SO3.identity().mean()
    # Traced weights cannot raise: a negative one gives NaN, as scipy's lazy arrays.
    assert np.all(np.isnan(_mean(r, -jnp.ones(4))))
    # The unbound call of the issue, and the derivative of a weighted mean.
    np.testing.assert_array_equal(mj.SO3.mean(r).wxyz, r.mean().wxyz)
    spread = mj.SO3.exp(jnp.array([[0.2, 0.0, 0.0], [-0.1, 0.0, 0.0]]))
    angle = lambda w: spread.mean(w).log()[0]  # noqa: E731
    w = jnp.array([1.0, 3.0])
    h = 1e-6
    fd = (angle(w + jnp.array([h, 0.0])) - angle(w - jnp.array([h, 0.0]))) / (2 * h)
    np.testing.assert_allclose(jax.grad(angle)(w)[0], fd, rtol=1e-6)


# -- mj.geodesic_mean -------------------------------------------------------------------

_geodesic = jax.jit(lambda r, w: mj.geodesic_mean(r, w, throw=False))


@pytest.mark.slow
@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), spread=st.floats(0.01, 1.0))
def test_geodesic_mean_is_stationary_in_scipy(seed, spread):
    """At the geodesic mean R, Σ wᵢ log(Rᵀ Rᵢ) = 0 (the Karcher condition), checked with
    scipy's rotation vectors; and it is no farther from the rotations than the chordal mean."""
    rng = np.random.default_rng(seed)
    theirs = Rotation.random(random_state=seed) * Rotation.from_rotvec(spread * rng.normal(size=(9, 3)))  # pyright: ignore[reportCallIssue]
    weights = rng.uniform(0.1, 2, 9)
    sol = _geodesic(mj.SO3.from_scipy(theirs), jnp.asarray(weights))
    assert sol.result == optx.RESULTS.successful
    mean = Rotation.from_quat(np.asarray(sol.value.wxyz), scalar_first=True)
    stationarity = np.sum(weights[:, None] * (mean.inv() * theirs).as_rotvec(), axis=0)
    np.testing.assert_allclose(stationarity, 0.0, atol=1e-9)
    spread_of = lambda r: np.sum(weights * (r.inv() * theirs).magnitude() ** 2)  # noqa: E731
    assert spread_of(mean) <= spread_of(theirs.mean(weights=weights)) + 1e-12


@pytest.mark.slow
def test_geodesic_mean_about_one_axis_is_the_mean_angle():
    angles = np.array([0.9, -0.2, 0.4, 1.3])
    weights = np.array([1.0, 2.0, 0.5, 1.0])
    r = mj.SO3.exp(jnp.asarray(angles[:, None] * np.array([[0.0, 1.0, 0.0]])))
    sol = mj.geodesic_mean(r, jnp.asarray(weights))
    np.testing.assert_allclose(np.asarray(sol.value.log()), [0, np.average(angles, weights=weights), 0], atol=1e-12)
    with pytest.raises(ValueError, match="batch shape"):
        mj.geodesic_mean(mj.SO3.identity())
