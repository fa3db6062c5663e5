"""Every parameter checked where it enters (issue 28): loss scales, constructors up to
the largest float, `scalar_first`, multistart's starts and batched args, jaxlie points
in the optax bridge, `dtype=` of the constructors, and pose-graph information.

Oracles: mpmath closed forms of the losses, NumPy normalisation and SVD projection in
float64 (of the input as XLA sees it: subnormals flushed to zero), scipy's
`Rotation.from_rotvec`, `math.cos`/`math.sin` (exact range reduction) for huge angles,
and the brute-force minimum over the rotations for the optax fit.
"""

import math

import jax
import jax.numpy as jnp
import jaxlie
import mpmath
import numpy as np
import optax
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

import manifold_jax as mj
from manifold_jax.objectives import PoseGraph

L = mj.losses
_LOSSES = {
    "Huber": L.Huber,
    "Cauchy": L.Cauchy,
    "GemanMcClure": L.GemanMcClure,
    "TruncatedQuadratic": L.TruncatedQuadratic,
}
_FIELD = {"Huber": "a", "Cauchy": "a", "GemanMcClure": "a", "TruncatedQuadratic": "threshold"}

# -- loss scales -----------------------------------------------------------------------

# Outside √tiny..√max of float64 (about 1.5e-154..1.3e154) the square is 0 or inf.
_BAD_SCALES = st.one_of(
    st.floats(max_value=0.0),  # negative and zero (and -inf)
    st.just(math.nan),
    st.just(math.inf),
    st.floats(min_value=0.0, max_value=1e-155, exclude_min=True),
    st.floats(min_value=1.4e154, allow_infinity=False),
)


@settings(max_examples=40, deadline=None)
@given(name=st.sampled_from(list(_LOSSES)), scale=_BAD_SCALES)
def test_a_bad_loss_scale_is_refused_with_one_line(name, scale):
    for value in (scale, np.float64(scale), jnp.asarray(scale)):
        with pytest.raises(ValueError, match=rf"^{name}: {_FIELD[name]} must be finite and positive") as error:
            _LOSSES[name](value)
        assert "\n" not in str(error.value)


@pytest.mark.parametrize("name", list(_LOSSES))
def test_loss_scales_of_the_wrong_type_and_float32_range(name):
    for value in (True, "1.0", None):
        with pytest.raises(ValueError, match=rf"^{name}: {_FIELD[name]} must be a positive number"):
            _LOSSES[name](value)
    # 1e-25 is fine in float64, but its float32 square is 0.
    _LOSSES[name](1e-25)
    with pytest.raises(ValueError, match="float32"):
        _LOSSES[name](jnp.asarray(1e-25, jnp.float32))
    _LOSSES[name](2)  # a Python int is a scale


def _rho(name, a, s):
    """ρ, ρ' and ρ'' in mpmath (50 digits), differentiated by mpmath (s away from kinks)."""
    with mpmath.workdps(50):
        a, s = mpmath.mpf(a), mpmath.mpf(s)
        if name == "Huber":
            f = (lambda t: t) if s <= a**2 else (lambda t: 2 * a * mpmath.sqrt(t) - a**2)
        elif name == "Cauchy":
            f = lambda t: a**2 * mpmath.log1p(t / a**2)  # noqa: E731
        elif name == "GemanMcClure":
            f = lambda t: a**2 * t / (a**2 + t)  # noqa: E731
        else:
            f = (lambda t: t) if s <= a**2 else (lambda t: a**2 + 0 * t)
        return [float(mpmath.diff(f, s, n, h=s * mpmath.mpf(10) ** -20)) for n in range(3)]


@settings(max_examples=40, deadline=None)
@given(
    name=st.sampled_from(list(_LOSSES)),
    exponent=st.integers(-150, 150),
    ratio=st.floats(1e-3, 1e3).filter(lambda t: abs(t - 1) > 1e-3),
)
def test_loss_values_at_extreme_accepted_scales(name, exponent, ratio):
    # Every accepted scale gives finite ρ, ρ', ρ'' equal to the closed form, for
    # residuals on the scale's own scale (s = a² · ratio): no a² s or a⁴ overflows.
    a = 10.0**exponent
    s = a**2 * ratio
    loss = _LOSSES[name](a)
    ours = [float(f(jnp.asarray(s))) for f in (loss.value, loss.first_derivative, loss.second_derivative)]
    expected = _rho(name, a, s)
    for got, want in zip(ours, expected):
        assert math.isfinite(got)
        assert got == pytest.approx(want, rel=1e-12, abs=1e-300 * abs(want))


def test_traced_scales_are_not_checked_and_still_differentiate():
    s = jnp.array([0.25, 9.0])
    for name, cls in _LOSSES.items():
        if name == "TruncatedQuadratic":
            continue  # ρ' in the scale is 0 away from the kink
        value = jax.jit(lambda a: jnp.sum(cls(a)(s)))(2.0)
        grad = jax.jit(jax.grad(lambda a: jnp.sum(cls(a)(s))))(2.0)
        h = 1e-6
        fd = (jnp.sum(cls(2.0 + h)(s)) - jnp.sum(cls(2.0 - h)(s))) / (2 * h)
        assert np.isfinite(value) and grad == pytest.approx(float(fd), rel=1e-6)
    # Under vmap over the scale too.
    values = jax.vmap(lambda a: L.GemanMcClure(a)(s))(jnp.array([1.0, 2.0]))
    np.testing.assert_allclose(values[1], [4 * 0.25 / 4.25, 4 * 9 / 13])


# -- constructors up to the largest float ---------------------------------------------

_from_quaternion = jax.jit(lambda q: mj.SO3.from_quaternion(q).wxyz)
_from_xyzw = jax.jit(lambda q: mj.SO3.from_quaternion(q, scalar_first=False).wxyz)
_projected = jax.jit(lambda m: mj.SO3.from_matrix(m, project=True).as_matrix())
_exp = jax.jit(lambda w: mj.SO3.exp(w).wxyz)

# Exponents from the smallest whose products with the entries below stay normal to the
# largest finite; entries 0 or of magnitude [1, 10) (f32) and [1e-3, 10) (f64).
_RANGE = {np.float32: (-37, 37), np.float64: (-300, 307)}
_SMALLEST_ENTRY = {np.float32: 1.0, np.float64: 1e-3}
_EPS = {np.float32: float(np.finfo(np.float32).eps), np.float64: float(np.finfo(np.float64).eps)}


def _exponents(dtype):
    """Powers of ten over the range, the ends (where the defects were) drawn often."""
    low, high = _RANGE[dtype]
    return st.one_of(st.sampled_from([low, high, high - 1]), st.integers(low, high))


def _entries(size, dtype):
    entry = st.one_of(st.just(0.0), st.floats(_SMALLEST_ENTRY[dtype], 9.99), st.floats(-9.99, -_SMALLEST_ENTRY[dtype]))
    return st.lists(entry, min_size=size, max_size=size).filter(lambda x: any(x)).map(np.asarray)


def _times_ten_to(x, exponent, dtype):
    """x·10^k in `dtype` (rounded once, finite), and the same direction in float64."""
    scaled = (x * 10.0**exponent).astype(dtype)
    assert np.all(np.isfinite(scaled))
    return scaled, scaled.astype(np.float64) / 10.0**exponent


def _flushed(x):
    """x as XLA's CPU sees it: subnormal entries are zero."""
    return np.where(np.abs(x) < np.finfo(x.dtype).tiny, 0, x).astype(x.dtype)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_from_quaternion_up_to_the_largest_float(dtype, data):
    q = data.draw(_entries(4, dtype))
    scaled, direction = _times_ten_to(q, data.draw(_exponents(dtype)), dtype)
    expected = direction / np.linalg.norm(direction)
    np.testing.assert_allclose(np.asarray(_from_quaternion(scaled), np.float64), expected, atol=8 * _EPS[dtype])
    xyzw = np.roll(scaled, -1)
    np.testing.assert_allclose(np.asarray(_from_xyzw(xyzw), np.float64), expected, atol=8 * _EPS[dtype])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), data=st.data())
def test_projected_matrix_up_to_the_largest_float(dtype, seed, data):
    rotation = Rotation.random(random_state=seed).as_matrix()  # pyright: ignore[reportCallIssue]
    # Down to where R's largest entry (≥ 1/√3) stays normal, up to where the largest stays finite.
    noisy = rotation + 1e-3 * np.random.default_rng(seed).normal(size=(3, 3))
    # A real exponent, up to where the largest entry (at most about 1) is 1/1.1 of the largest float.
    top = math.log10(float(np.finfo(dtype).max) / 1.1)
    exponent = data.draw(st.one_of(st.sampled_from([_RANGE[dtype][0], top]), st.floats(_RANGE[dtype][0], top)))
    matrix = _flushed((noisy * 10.0**exponent).astype(dtype))
    u, _, vt = np.linalg.svd(matrix.astype(np.float64) / np.abs(matrix).max())
    expected = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
    np.testing.assert_allclose(np.asarray(_projected(matrix), np.float64), expected, atol=64 * _EPS[dtype])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_the_largest_floats_themselves(dtype):
    big = float(np.finfo(dtype).max)
    q = np.array([big, -big, big, big], dtype)
    np.testing.assert_allclose(np.asarray(_from_quaternion(q)), [0.5, -0.5, 0.5, 0.5], atol=4 * _EPS[dtype])
    rotation = Rotation.random(random_state=3).as_matrix()  # pyright: ignore[reportCallIssue]
    matrix = (rotation * (big / 1.01)).astype(dtype)
    np.testing.assert_allclose(np.asarray(_projected(matrix), np.float64), rotation, atol=64 * _EPS[dtype])
    # The reproducers.
    if dtype is np.float64:
        np.testing.assert_allclose(np.asarray(_projected(rotation * 5e307)), rotation, atol=1e-13)
        quaternion = Rotation.from_matrix(rotation).as_quat(scalar_first=True)
        np.testing.assert_allclose(np.abs(np.asarray(_from_quaternion(quaternion * 5e307))), np.abs(quaternion))


def _unit_and_along(wxyz, omega):
    """|q| = 1 and the vector part parallel to ω (the rotation's axis), in float64."""
    wxyz = np.asarray(wxyz, np.float64)
    axis = omega.astype(np.float64) / np.abs(omega).max()
    axis /= np.linalg.norm(axis)
    assert np.all(np.isfinite(wxyz))
    assert abs(np.linalg.norm(wxyz) - 1) < 8 * _EPS[omega.dtype.type]
    np.testing.assert_allclose(np.cross(wxyz[1:], axis), 0, atol=16 * _EPS[omega.dtype.type])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@settings(max_examples=30, deadline=None)
@given(data=st.data())
def test_exp_of_any_finite_rotation_vector(dtype, data):
    omega = data.draw(_entries(3, dtype))
    scaled, _ = _times_ten_to(omega, data.draw(_exponents(dtype)), dtype)
    ours = _exp(scaled)
    _unit_and_along(ours, scaled)
    # Where the angle is known to much better than a radian, scipy's rotation.
    theta = np.linalg.norm(scaled.astype(np.float64))
    if theta < 1e3:
        expected = Rotation.from_rotvec(scaled.astype(np.float64)).as_quat(scalar_first=True)
        sign = 1 if np.dot(expected, np.asarray(ours, np.float64)) >= 0 else -1
        np.testing.assert_allclose(
            np.asarray(ours, np.float64), sign * expected, atol=float(32 * _EPS[dtype] * max(1, theta))
        )


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_exp_of_the_largest_axis_aligned_angles(dtype):
    # One non-zero entry: |ω| is exact, and math.cos and math.sin reduce it exactly.
    for theta in (float(np.finfo(dtype).max), float(np.finfo(dtype).max) / 3):
        theta = float(dtype(theta))
        for axis in range(3):
            omega = np.zeros(3, dtype)
            omega[axis] = theta
            expected = np.zeros(4)
            expected[0], expected[1 + axis] = math.cos(theta / 2), math.sin(theta / 2)
            np.testing.assert_allclose(np.asarray(_exp(omega), np.float64), expected, atol=8 * _EPS[dtype])
    # The reproducer: finite and a unit quaternion about (1, 1, 0).
    omega = np.array([1e308, 1e308, 0.0]) if dtype is np.float64 else np.array([3e38, 3e38, 0], np.float32)
    _unit_and_along(_exp(omega), omega)


@pytest.mark.parametrize("flag", ["no", "yes", 0, 1, None, np.array(True)])
def test_scalar_first_must_be_a_bool(flag):
    with pytest.raises(ValueError, match=r"^SO3.from_quaternion: scalar_first must be True or False"):
        mj.SO3.from_quaternion(np.array([1.0, 0.0, 0.0, 0.0]), scalar_first=flag)
    for ok in (True, False, np.bool_(False)):  # NumPy's bool too, which a type checker refuses
        mj.SO3.from_quaternion(np.array([1.0, 0.0, 0.0, 0.0]), scalar_first=ok)  # pyright: ignore[reportArgumentType]


# -- dtype= of the constructors -------------------------------------------------------

_WITH_DTYPE = {
    "SO3.covering": lambda d: mj.SO3.covering(4, dtype=d),
    "S2.covering": lambda d: mj.S2.covering(4, dtype=d),
    "Line3.covering": lambda d: mj.Line3.covering(4, dtype=d),
    "SO3.identity": lambda d: mj.SO3.identity((2,), dtype=d),
    "SE3.identity": lambda d: mj.SE3.identity((2,), dtype=d),
    "SO3.random": lambda d: mj.SO3.random(jax.random.key(0), (2,), dtype=d),
}


@pytest.mark.parametrize("constructor", list(_WITH_DTYPE))
def test_a_non_floating_dtype_is_refused(constructor):
    for dtype in (jnp.int32, "int64", bool, np.complex64):
        with pytest.raises(ValueError, match=r"^dtype must be a floating dtype"):
            _WITH_DTYPE[constructor](dtype)
    for dtype in (jnp.float32, "float64"):
        leaves = jax.tree.leaves(_WITH_DTYPE[constructor](dtype))
        assert all(leaf.dtype == jnp.dtype(dtype) for leaf in leaves)


# -- multistart -----------------------------------------------------------------------


def _cost(r, data):
    u, w = data
    return jnp.sum(w[:, None] * (u - r.apply(u)) ** 2)


_U = jnp.asarray(np.random.default_rng(0).normal(size=(6, 3)))
_W = jnp.ones(6)


@pytest.mark.parametrize(
    "starts",
    [
        mj.SO3.identity(),
        [mj.SO3.identity(), mj.SO3.exp(jnp.array([1.0, 0.0, 0.0]))],
        (mj.SO3.covering(3), jnp.zeros(())),
    ],
    ids=["one start", "a list of starts", "a scalar array beside a batch"],
)
def test_multistart_refuses_starts_that_are_not_a_batch(starts):
    with pytest.raises(ValueError, match=r"^multistart: (starts must be K starting points|every array in starts)") as e:
        mj.multistart(_cost, starts, (_U, _W))
    assert "\n" not in str(e.value)


@pytest.mark.slow
def test_multistart_batched_refuses_one_problem_and_takes_a_batch():
    with pytest.raises(ValueError, match=r"^multistart: with batched=True every array in args needs a leading axis"):
        mj.multistart(_cost, mj.SO3.covering(4), (_U, _W), batched=True)
    # A batch of two problems is taken (traced only: the solve itself is test_multistart's).
    solve = lambda args: mj.multistart(_cost, mj.SO3.covering(4), args, batched=True, throw=False).value.wxyz  # noqa: E731
    assert jax.eval_shape(solve, (jnp.stack([_U, _U]), jnp.stack([_W, _W]))).shape == (2, 4)


# -- jaxlie points in the optax bridge ------------------------------------------------


def test_jaxlie_points_train_on_their_tangent():
    target = Rotation.from_rotvec([0.3, -0.2, 0.5])
    matrix = jnp.asarray(target.as_matrix())
    params = (jaxlie.SO3.identity(), jnp.zeros(2))
    zero = mj.zero_tangent(params)
    assert [leaf.shape for leaf in zero] == [(3,), (2,)]

    def loss(p):
        assert isinstance(p[0], jaxlie.SO3)
        return jnp.sum((p[0].as_matrix() - matrix) ** 2) + jnp.sum((p[1] - 1) ** 2)

    # The chart gradient against central differences of the jaxlie right perturbation.
    grad = mj.tangent_grad(loss)(params)
    h = 1e-6
    fd = [
        (loss((params[0] @ jaxlie.SO3.exp(h * e), params[1])) - loss((params[0] @ jaxlie.SO3.exp(-h * e), params[1])))
        / (2 * h)
        for e in jnp.eye(3)
    ]
    np.testing.assert_allclose(grad[0], fd, atol=1e-7)

    tx = optax.adam(5e-2)
    state = tx.init(zero)
    step = jax.jit(
        lambda p, s: (lambda u_s: (mj.apply_updates(p, u_s[0]), u_s[1]))(
            tx.update(mj.tangent_grad(loss)(p), s, mj.zero_tangent(p))
        )
    )
    for _ in range(300):
        params, state = step(params, state)
    assert isinstance(params[0], jaxlie.SO3)
    found = Rotation.from_quat(np.asarray(params[0].wxyz), scalar_first=True)
    assert (found.inv() * target).magnitude() < 1e-4
    np.testing.assert_allclose(params[1], [1.0, 1.0], atol=1e-4)


# -- pose-graph information -----------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), negative=st.floats(1e-6, 1e3))
def test_pose_graph_refuses_information_with_a_negative_eigenvalue(seed, negative):
    rng = np.random.default_rng(seed)
    basis, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    eigenvalues = rng.uniform(0.1, 10, 6)
    good = basis @ np.diag(eigenvalues) @ basis.T
    eigenvalues[rng.integers(6)] = -negative
    bad = basis @ np.diag(eigenvalues) @ basis.T
    bad = (bad + bad.T) / 2
    i, j, measured = np.array([0, 1]), np.array([1, 2]), mj.SE3.identity((2,))
    PoseGraph(i, j, measured, np.stack([good, good]))
    PoseGraph(i, j, measured, np.stack([good, np.zeros((6, 6))]))  # a zero (padding) edge counts for nothing
    with pytest.raises(ValueError, match=r"^PoseGraph: `information` matrices must be positive semidefinite; edge 1"):
        PoseGraph(i, j, measured, np.stack([good, bad]))


def test_pose_graph_information_may_be_traced():
    i, j, measured = np.array([0, 1]), np.array([1, 2]), mj.SE3.identity((2,))
    build = jax.vmap(lambda info: PoseGraph(i, j, measured, info, num_nodes=3).information)
    infos = jnp.stack([jnp.broadcast_to(jnp.eye(6) * (k + 1), (2, 6, 6)) for k in range(3)])
    np.testing.assert_array_equal(build(infos), infos)
