"""Every manifold under the invariant harness (tests/invariants.py), then SE3, S2 and
Line3 against numpy geometry: 4×4 matrices, unit vectors, points and directions."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from invariants import (
    DERIVATIVE_BATCH_SHAPE,
    DERIVATIVE_CASES,
    DERIVATIVE_CHECKS,
    DTYPES,
    POINT_MODES,
    ROUND_TRIP_CHECKS,
    ROUND_TRIP_COMBINATIONS,
    derivatives,
    line_geometry,
    make_point,
    rotation_matrix,
    round_trips,
)
from scipy.spatial.transform import Rotation
from wahba import nearest_rotation

import manifold_jax as mj

# -- the harness, over every manifold ---------------------------------------------------

_dtypes = pytest.mark.parametrize("dtype", DTYPES, ids=lambda d: jnp.dtype(d).name)
_points = given(seed=st.integers(0, 2**32 - 1), mode=st.sampled_from(POINT_MODES))
_examples = settings(max_examples=5, deadline=None)


@pytest.mark.parametrize(
    ("case", "shape", "dtype"),
    ROUND_TRIP_COMBINATIONS,
    ids=[f"{case}-{shape}-{jnp.dtype(dtype).name}" for case, shape, dtype in ROUND_TRIP_COMBINATIONS],
)
@pytest.mark.parametrize("check", list(ROUND_TRIP_CHECKS))
@_examples
@_points
def test_round_trip(check, case, shape, dtype, seed, mode):
    rng = np.random.default_rng(seed)
    y = make_point(case, rng, shape, dtype, mode)
    ROUND_TRIP_CHECKS[check](y, rng, dtype, round_trips(y, rng, dtype))


@_dtypes
@pytest.mark.parametrize("case", DERIVATIVE_CASES)
@pytest.mark.parametrize("check", list(DERIVATIVE_CHECKS))
@_examples
@_points
def test_chart_derivatives(check, case, dtype, seed, mode):
    rng = np.random.default_rng(seed)
    y = make_point(case, rng, DERIVATIVE_BATCH_SHAPE, dtype, mode)
    DERIVATIVE_CHECKS[check](y, rng, dtype, derivatives(y, rng, dtype))


# -- numpy helpers ----------------------------------------------------------------------

N = 64
ATOL = 1e-12


def _wxyz(matrices: np.ndarray) -> np.ndarray:
    return np.roll(Rotation.from_matrix(matrices).as_quat(), 1, axis=-1)  # scipy is xyzw


def _rotations(seed: int, n: int = N) -> np.ndarray:
    return Rotation.random(n, random_state=seed).as_matrix()  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits


def _homogeneous(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    matrix = np.zeros(rotation.shape[:-2] + (4, 4))
    matrix[..., :3, :3] = rotation
    matrix[..., :3, 3] = translation
    matrix[..., 3, 3] = 1
    return matrix


def _about_z(angles: np.ndarray) -> np.ndarray:
    return Rotation.from_rotvec(np.asarray(angles)[..., None] * np.array([0.0, 0.0, 1.0])).as_matrix()


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# -- SE3 ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def poses():
    rng = np.random.default_rng(0)
    matrices = _homogeneous(_rotations(0), rng.normal(size=(N, 3)))
    return matrices, mj.SE3.from_matrix(matrices)


def test_se3_matrix(poses):
    matrices, pose = poses
    np.testing.assert_allclose(pose.as_matrix(), matrices, atol=ATOL)
    built = mj.SE3(mj.SO3.from_quaternion(_wxyz(matrices[:, :3, :3])), matrices[:, :3, 3])
    np.testing.assert_allclose(built.as_matrix(), matrices, atol=ATOL)


def test_se3_apply(poses):
    matrices, pose = poses
    x = np.random.default_rng(1).normal(size=(N, 3))
    expected = np.einsum("nij,nj->ni", matrices, np.concatenate([x, np.ones((N, 1))], axis=1))[:, :3]
    np.testing.assert_allclose(pose.apply(x), expected, atol=ATOL)


def test_se3_inverse_and_compose(poses):
    matrices, pose = poses
    np.testing.assert_allclose(pose.inverse().as_matrix(), np.linalg.inv(matrices), atol=ATOL)
    other = np.roll(matrices, 1, axis=0)
    composed = pose @ mj.SE3.from_matrix(other)
    np.testing.assert_allclose(composed.as_matrix(), matrices @ other, atol=ATOL)
    np.testing.assert_allclose((pose @ pose.inverse()).as_matrix(), np.broadcast_to(np.eye(4), (N, 4, 4)), atol=ATOL)


def test_se3_identity():
    np.testing.assert_array_equal(mj.SE3.identity().as_matrix(), np.eye(4))
    # Shapes and dtypes by tracing only (eval_shape): no compilation needed.
    batch = jax.eval_shape(lambda: mj.SE3.identity((2, 3), jnp.float32).as_matrix())
    assert batch.shape == (2, 3, 4, 4) and batch.dtype == jnp.float32


def test_se3_chart_is_eq_10(poses):
    """retract(ω, t) = ⟨R0·exp(J(ω)), T0 + t⟩, against scipy's exponential."""
    matrices, pose = poses
    tangent = np.random.default_rng(2).normal(size=(N, 6))
    moved = pose.retract(jnp.asarray(tangent)).as_matrix()
    rotation = matrices[:, :3, :3] @ Rotation.from_rotvec(tangent[:, :3]).as_matrix()
    np.testing.assert_allclose(moved, _homogeneous(rotation, matrices[:, :3, 3] + tangent[:, 3:]), atol=ATOL)


def test_se3_from_matrix_refuses_and_projects():
    rotation = _rotations(3, 1)[0]
    matrix = _homogeneous(rotation, np.array([1.0, 2.0, 3.0]))
    bad_row = matrix.copy()
    bad_row[3, 0] = 0.5
    with pytest.raises(Exception, match="last row"):
        mj.SE3.from_matrix(bad_row)
    with pytest.raises(Exception, match="not a rotation matrix"):
        mj.SE3.from_matrix(_homogeneous(1.1 * rotation, np.zeros(3)))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 4, 4\)"):
        mj.SE3.from_matrix(np.eye(3))
    noisy = rotation + 1e-3 * np.random.default_rng(4).normal(size=(3, 3))
    projected = mj.SE3.from_matrix(_homogeneous(noisy, np.ones(3)), project=True)
    np.testing.assert_allclose(projected.as_matrix(), _homogeneous(nearest_rotation(noisy), np.ones(3)), atol=ATOL)


def test_se3_refuses_mismatched_batches():
    with pytest.raises(ValueError, match="batch shape"):
        mj.SE3(mj.SO3.identity((2,)), jnp.zeros((3, 3)))


def _dtypes_of(tree) -> set:
    return {x.dtype for x in jax.tree.leaves(tree)}


def test_se3_dtype_follows_inputs():
    matrix = jax.ShapeDtypeStruct((4, 4), jnp.float32)
    assert _dtypes_of(jax.eval_shape(mj.SE3.from_matrix, matrix)) == {np.dtype(np.float32)}
    moved = jax.eval_shape(lambda m, t: mj.SE3.from_matrix(m).retract(t), matrix, jnp.ones(6, jnp.float64))
    assert _dtypes_of(moved) == {np.dtype(np.float32)}


# -- S2 -------------------------------------------------------------------------------------


def _special_vectors() -> np.ndarray:
    """Random vectors of random lengths, ±ẑ, the axes, and vectors within 1e-9 of −ẑ."""
    rng = np.random.default_rng(5)
    return np.concatenate(
        [
            rng.normal(size=(N, 3)) * rng.uniform(0.1, 10, size=(N, 1)),
            np.eye(3),
            -np.eye(3),
            [[1e-9, 0, -1], [0, -1e-9, -1], [1e-9, 1e-9, 1], [1, 0, -1e-12]],
        ]
    )


def test_s2_from_vector():
    v = _special_vectors()
    point = mj.S2.from_vector(v)
    np.testing.assert_allclose(point.vector, _unit(v), atol=ATOL)
    np.testing.assert_allclose(rotation_matrix(point.rotation.wxyz)[..., :, 2], _unit(v), atol=ATOL)


def test_s2_from_vector_derivative():
    """d(v/|v|)/dv = (I − v̂v̂ᵀ)/|v| through the branch between the hemispheres."""
    v = _special_vectors()
    jacobian = jax.vmap(jax.jacfwd(lambda x: mj.S2.from_vector(x).vector))(jnp.asarray(v))
    unit = _unit(v)
    expected = (np.eye(3) - unit[:, :, None] * unit[:, None, :]) / np.linalg.norm(v, axis=-1)[:, None, None]
    np.testing.assert_allclose(jacobian, expected, atol=1e-9)


def test_s2_refuses():
    with pytest.raises(Exception, match="zero"):
        mj.S2.from_vector(jnp.zeros(3))
    with pytest.raises(Exception, match="not finite"):
        mj.S2.from_vector(jnp.array([0.0, jnp.inf, 1.0]))
    with pytest.raises(Exception, match="zero"):
        jax.jit(mj.S2.from_vector)(jnp.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3\)"):
        mj.S2.from_vector(jnp.ones(2))


def test_s2_chart_is_eq_11():
    """retract(ωx, ωy) = R0·exp(J(ωx, ωy, 0)) ẑ, against scipy's exponential."""
    rotations = _rotations(6)
    point = mj.S2(mj.SO3.from_quaternion(_wxyz(rotations)))
    omega = np.random.default_rng(7).normal(size=(N, 2))
    rotvec = np.concatenate([omega, np.zeros((N, 1))], axis=1)
    expected = (rotations @ Rotation.from_rotvec(rotvec).as_matrix())[:, :, 2]
    np.testing.assert_allclose(point.retract(jnp.asarray(omega)).vector, expected, atol=ATOL)


def _s2(rotations: np.ndarray) -> mj.S2:
    return mj.S2(mj.SO3.from_quaternion(_wxyz(rotations)))


def test_s2_local_is_gauge_free():
    """local(x, y) depends on y's vector only; retract(x, local(x, y)) has y's vector in
    any gauge of x; and |local(x, y)| is the angle between the vectors."""
    rng = np.random.default_rng(8)
    x, y = _rotations(9), _rotations(10)
    twist = _about_z(rng.uniform(-np.pi, np.pi, N))
    local = np.asarray(_s2(x).local(_s2(y)))
    np.testing.assert_allclose(_s2(x).local(_s2(y @ twist)), local, atol=1e-12)
    np.testing.assert_allclose(_s2(x).local(_s2(x @ twist)), 0, atol=1e-12)
    u, v = x[:, :, 2], y[:, :, 2]
    angle = np.arctan2(np.linalg.norm(np.cross(u, v), axis=-1), np.sum(u * v, axis=-1))
    np.testing.assert_allclose(np.linalg.norm(local, axis=-1), angle, atol=1e-12)
    regauged = _s2(x @ twist)
    np.testing.assert_allclose(regauged.retract(regauged.local(_s2(y))).vector, y[:, :, 2], atol=ATOL)
    np.testing.assert_allclose(_s2(x).angle(_s2(y @ twist)), angle, atol=1e-12)


def test_s2_antipodes():
    """The antipode is the chart boundary: |local| = π there, and retract lands on it."""
    x = _rotations(11)
    antipodes = x @ Rotation.from_rotvec(np.tile([np.pi, 0.0, 0.0], (N, 1))).as_matrix()
    local = _s2(x).local(_s2(antipodes))
    np.testing.assert_allclose(np.linalg.norm(local, axis=-1), np.pi, atol=1e-12)
    np.testing.assert_allclose(_s2(x).retract(local).vector, -x[:, :, 2], atol=ATOL)
    np.testing.assert_allclose(_s2(x).angle(_s2(antipodes)), np.pi, atol=1e-12)


# -- Line3 ----------------------------------------------------------------------------------


def _closest_to_origin(point: np.ndarray, direction: np.ndarray) -> np.ndarray:
    unit = _unit(direction)
    return point - np.sum(point * unit, axis=-1, keepdims=True) * unit


def _distance(points: np.ndarray, point: np.ndarray, direction: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.cross(points - point, _unit(direction)), axis=-1)


@pytest.fixture(scope="module")
def lines():
    rng = np.random.default_rng(12)
    point, direction = rng.normal(size=(N, 3)) * 3, _special_vectors()[:N]
    return point, direction, mj.Line3.from_point_direction(point, direction)


def test_line_from_point_direction(lines):
    point, direction, line = lines
    np.testing.assert_allclose(line.direction, _unit(direction), atol=ATOL)
    np.testing.assert_allclose(line.point, _closest_to_origin(point, direction), atol=1e-11)
    stored_direction, stored_point = line_geometry(line.rotation.wxyz, line.a, line.b)
    np.testing.assert_allclose(stored_direction, _unit(direction), atol=ATOL)
    np.testing.assert_allclose(stored_point, _closest_to_origin(point, direction), atol=1e-11)


def test_line_distance_broadcasts(lines):
    point, direction, line = lines
    points = np.random.default_rng(13).normal(size=(N, 3)) * 5
    np.testing.assert_allclose(line.distance(points), _distance(points, point, direction), atol=1e-11)
    # One line against many points, and every line against every point.
    one = mj.Line3.from_point_direction(point[0], direction[0])
    np.testing.assert_allclose(one.distance(points), _distance(points, point[0], direction[0]), atol=1e-11)
    grid = jax.tree.map(lambda x: x[:, None], line).distance(points[None, :8])
    expected = _distance(points[None, :8], point[:, None], direction[:, None])
    assert grid.shape == (N, 8)
    np.testing.assert_allclose(grid, expected, atol=1e-11)
    displacement = np.asarray(line.displacement(points))
    np.testing.assert_allclose(np.sum(displacement * _unit(direction), axis=-1), 0, atol=1e-11)


def test_line_distance_gradient_on_the_line():
    line = mj.Line3.from_point_direction(jnp.array([1.0, 2.0, 3.0]), jnp.array([0.0, 1.0, 1.0]))
    gradient = jax.grad(lambda p: line.distance(p))(jnp.array([1.0, 2.0, 3.0]))
    assert np.all(np.isfinite(gradient))


def test_line_through_origin():
    """a = b = 0: the point is the origin; the chart at it works as anywhere."""
    direction = _special_vectors()[:N]
    line = mj.Line3.from_point_direction(np.zeros(3), direction)
    np.testing.assert_allclose(line.a, 0, atol=ATOL)
    np.testing.assert_allclose(line.b, 0, atol=ATOL)
    np.testing.assert_allclose(line.point, 0, atol=ATOL)
    points = np.random.default_rng(14).normal(size=(N, 3))
    np.testing.assert_allclose(line.distance(points), _distance(points, np.zeros(3), direction), atol=1e-12)
    other = mj.Line3.random(jax.random.key(0), (N,))
    moved = line.retract(line.local(other))
    assert np.all(moved.same_line(other, atol=1e-10))


def test_line_chart_is_eq_12():
    """retract(ωx, ωy, α, β) = ⟨R0·exp(J(ωx, ωy, 0)), a + α, b + β⟩, against scipy."""
    rng = np.random.default_rng(15)
    rotations, a, b = _rotations(16), rng.normal(size=N), rng.normal(size=N)
    line = mj.Line3(mj.SO3.from_quaternion(_wxyz(rotations)), a, b)
    tangent = rng.normal(size=(N, 4))
    moved = line.retract(jnp.asarray(tangent))
    rotvec = np.concatenate([tangent[:, :2], np.zeros((N, 1))], axis=1)
    turned = rotations @ Rotation.from_rotvec(rotvec).as_matrix()
    offsets = np.stack([a + tangent[:, 2], b + tangent[:, 3], np.zeros(N)], axis=-1)
    np.testing.assert_allclose(moved.direction, turned[:, :, 2], atol=ATOL)
    np.testing.assert_allclose(moved.point, np.einsum("nij,nj->ni", turned, offsets), atol=1e-11)


def _matrix_line_geometry(rotations, a, b):
    """(direction, closest point) of ⟨R ẑ, R(a x̂ + b ŷ)⟩ for rotation matrices R."""
    return rotations[:, :, 2], np.einsum("nij,nj->ni", rotations, np.stack([a, b, np.zeros_like(a)], axis=-1))


def _line(rotations, a, b) -> mj.Line3:
    return mj.Line3(mj.SO3.from_quaternion(_wxyz(rotations)), a, b)


def _regauged(rotations, a, b, angles):
    """The same lines in another gauge: R Rz(ψ), with (a, b) turned by −ψ."""
    cos, sin = np.cos(angles), np.sin(angles)
    return rotations @ _about_z(angles), cos * a + sin * b, -sin * a + cos * b


def _flipped(rotations, a, b):
    """The same lines, oriented the other way: R Rx(π), (a, −b)."""
    return rotations @ Rotation.from_rotvec([np.pi, 0.0, 0.0]).as_matrix(), a, -b


# Lines as (rotation matrices, a, b), and the fixture's two such stacks and gauge angles.
_Lines = tuple[np.ndarray, np.ndarray, np.ndarray]
_LinePairs = tuple[_Lines, _Lines, np.ndarray]


@pytest.fixture(scope="module")
def line_pairs() -> _LinePairs:
    rng = np.random.default_rng(17)
    x = (_rotations(18), rng.normal(size=N), rng.normal(size=N))
    y = (_rotations(19), rng.normal(size=N), rng.normal(size=N))
    return x, y, rng.uniform(-np.pi, np.pi, N)


def test_line_representations_are_one_line(line_pairs: _LinePairs):
    """Regauged and flipped representations have one geometry (numpy), compare
    `same_line`, and are 0 apart in the chart (GTSAM's Line3 drops ω_z and fails this)."""
    x, _, angles = line_pairs
    direction, point = _matrix_line_geometry(*x)
    for other in (_regauged(*x, angles), _flipped(*x), _flipped(*_regauged(*x, angles))):
        other_direction, other_point = _matrix_line_geometry(*other)
        np.testing.assert_allclose(np.abs(np.sum(direction * other_direction, axis=-1)), 1, atol=ATOL)
        np.testing.assert_allclose(other_point, point, atol=ATOL)
        assert np.all(_line(*x).same_line(_line(*other)))
        np.testing.assert_allclose(_line(*x).local(_line(*other)), 0, atol=1e-12)


def test_line_local_is_gauge_and_orientation_free(line_pairs: _LinePairs):
    x, y, angles = line_pairs
    local = np.asarray(_line(*x).local(_line(*y)))
    assert np.all(np.linalg.norm(local[:, :2], axis=-1) <= np.pi / 2 + 1e-12)
    for other in (_regauged(*y, angles), _flipped(*y), _flipped(*_regauged(*y, angles))):
        np.testing.assert_allclose(_line(*x).local(_line(*other)), local, atol=1e-11)
    # retract(local) is other's line, from x in any gauge or orientation.
    direction, point = _matrix_line_geometry(*y)
    for start in (x, _regauged(*x, angles), _flipped(*x)):
        moved = _line(*start).retract(_line(*start).local(_line(*y)))
        np.testing.assert_allclose(np.abs(np.sum(moved.direction * direction, axis=-1)), 1, atol=ATOL)
        np.testing.assert_allclose(moved.point, point, atol=1e-11)


def test_line_antipodal_directions():
    """⟨v̂, d⟩ and ⟨−v̂, d⟩ (footnote 4): from_point_direction(p, −d) is the same line."""
    rng = np.random.default_rng(20)
    point, direction = rng.normal(size=(N, 3)), rng.normal(size=(N, 3))
    forward = mj.Line3.from_point_direction(point, direction)
    backward = mj.Line3.from_point_direction(point, -direction)
    np.testing.assert_allclose(backward.direction, -_unit(direction), atol=ATOL)
    np.testing.assert_allclose(backward.point, forward.point, atol=ATOL)
    assert np.all(forward.same_line(backward))
    np.testing.assert_allclose(forward.local(backward), 0, atol=1e-12)


def test_line_same_line_rejects_other_lines(line_pairs: _LinePairs):
    x, _, _ = line_pairs
    line = _line(*x)
    shifted = _line(x[0], x[1] + 1e-4, x[2])
    turned = line.retract(jnp.tile(jnp.array([1e-4, 0.0, 0.0, 0.0]), (N, 1)))
    assert not np.any(line.same_line(shifted)) and not np.any(line.same_line(turned))


def test_line_refuses():
    with pytest.raises(Exception, match="zero"):
        mj.Line3.from_point_direction(jnp.zeros(3), jnp.zeros(3))
    with pytest.raises(Exception, match="not finite"):
        mj.Line3.from_point_direction(jnp.array([jnp.nan, 0.0, 0.0]), jnp.ones(3))
    with pytest.raises(ValueError, match="batch shape"):
        mj.Line3(mj.SO3.identity((2,)), jnp.zeros(3), jnp.zeros(3))


def test_line_and_s2_dtype_follow_inputs():
    """float32 inputs give float32 points, tangents and distances, even when stepped by
    a float64 tangent (shapes and dtypes by tracing only)."""
    vector = jax.ShapeDtypeStruct((3,), jnp.float32)

    def line_outputs(p, d):
        line = mj.Line3.from_point_direction(p, d)
        return line, line.local(line), line.distance(p), line.retract(jnp.ones(4, jnp.float64))

    def sphere_outputs(v):
        sphere = mj.S2.from_vector(v)
        return sphere, sphere.vector, sphere.local(sphere), sphere.retract(jnp.ones(2, jnp.float64))

    assert _dtypes_of(jax.eval_shape(line_outputs, vector, vector)) == {np.dtype(np.float32)}
    assert _dtypes_of(jax.eval_shape(sphere_outputs, vector)) == {np.dtype(np.float32)}


# -- products ---------------------------------------------------------------------------


def test_product_tangent_order():
    """A product's tangent is the concatenation in jax.tree.leaves order (dict keys
    sorted), each leaf moved by its own chart: checked against scipy leaf by leaf."""
    rng = np.random.default_rng(21)
    rotations = _rotations(22, 2)
    y = {
        "poses": [mj.SE3.from_matrix(_homogeneous(rotations[0], np.zeros(3))), mj.SE3.identity()],
        "direction": mj.S2(mj.SO3.from_quaternion(_wxyz(rotations[1]))),
        "points": jnp.zeros((2, 3)),
    }
    assert mj.tangent_dim(y) == 2 + 6 + 6 + 6
    tangent = rng.normal(size=20)
    moved = mj.retract(y, jnp.asarray(tangent))
    # Sorted keys: "direction" (2), "points" (6), "poses" (6 + 6).
    turned = rotations[1] @ Rotation.from_rotvec([*tangent[:2], 0.0]).as_matrix()
    np.testing.assert_allclose(moved["direction"].vector, turned[:, 2], atol=ATOL)
    np.testing.assert_allclose(moved["points"], tangent[2:8].reshape(2, 3), atol=ATOL)
    first = _homogeneous(rotations[0] @ Rotation.from_rotvec(tangent[8:11]).as_matrix(), tangent[11:14])
    second = _homogeneous(Rotation.from_rotvec(tangent[14:17]).as_matrix(), tangent[17:20])
    np.testing.assert_allclose(moved["poses"][0].as_matrix(), first, atol=ATOL)
    np.testing.assert_allclose(moved["poses"][1].as_matrix(), second, atol=ATOL)
    np.testing.assert_allclose(mj.local(y, moved), tangent, atol=1e-12)


def test_the_manifold_namespace_holds_the_flat_functions():
    # mj.manifold collects the pytree functions; the flat names are the same objects.
    for name in ("retract", "local", "tangent_dim"):
        assert getattr(mj.manifold, name) is getattr(mj, name)
    for name in ("zero_tangent", "tangent_grad", "apply_updates", "AbstractManifold"):
        assert getattr(mj.manifold, name) is getattr(mj, name)
    y = (mj.SO3.identity(), jnp.zeros(2))
    tangent = jnp.array([0.1, -0.2, 0.3, 1.0, 2.0])
    np.testing.assert_allclose(mj.manifold.local(y, mj.manifold.retract(y, tangent)), tangent, atol=1e-12)
