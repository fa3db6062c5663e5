"""The point constructors on hostile input: any finite magnitude, and non-finite input.

Oracles: NumPy normalisation of the unscaled input (float64), scipy's rotations,
and `math.cos`/`math.sin` (exact range reduction) for huge rotation angles.
"""

import math
import os
import re
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

import manifold_jax as mj

# float32 (10^-30..10^30) and float64 (10^-150..10^150): every power of ten whose
# products with O(1) entries stay normal numbers, and whose squares need not.
_EXPONENTS = {np.float32: 30, np.float64: 150}
_EPS = {np.float32: np.finfo(np.float32).eps, np.float64: np.finfo(np.float64).eps}


def _vectors(size):
    # Entries in [-10, 10], the largest at least 0.1 in magnitude, so that the
    # scaled entries that matter stay normal numbers at both ends of the range.
    return (
        st.lists(st.floats(-10, 10), min_size=size, max_size=size)
        .filter(lambda x: max(map(abs, x)) >= 0.1)
        .map(np.asarray)
    )


def _magnitude(dtype):
    return st.integers(-_EXPONENTS[dtype], _EXPONENTS[dtype])


# Jitted once per shape and dtype: eager JAX compiles every operation on first use.
_from_quaternion = jax.jit(lambda q: mj.SO3.from_quaternion(q).wxyz)
_s2_vector = jax.jit(lambda v: mj.S2.from_vector(v).vector)
_line_direction = jax.jit(lambda p, d: mj.Line3.from_point_direction(p, d).direction)
_projected = jax.jit(lambda m: mj.SO3.from_matrix(m, project=True).as_matrix())
_pose_rotation = jax.jit(lambda m: mj.SE3.from_matrix(m, project=True).rotation.as_matrix())
_exp = jax.jit(lambda w: mj.SO3.exp(w).wxyz)


def _scaled(x, exponent, dtype):
    """x·10^k rounded once to `dtype`, and x itself rounded to `dtype` (as float64)."""
    return (x * 10.0**exponent).astype(dtype), x.astype(dtype).astype(np.float64)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@settings(max_examples=20, deadline=None)
@given(data=st.data())
def test_from_quaternion_any_magnitude(dtype, data):
    q = data.draw(_vectors(4))
    scaled, unscaled = _scaled(q, data.draw(_magnitude(dtype)), dtype)
    ours = np.asarray(_from_quaternion(scaled), np.float64)
    np.testing.assert_allclose(ours, unscaled / np.linalg.norm(unscaled), rtol=0, atol=8 * _EPS[dtype])


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@settings(max_examples=20, deadline=None)
@given(data=st.data())
def test_directions_any_magnitude(dtype, data):
    v = data.draw(_vectors(3))
    scaled, unscaled = _scaled(v, data.draw(_magnitude(dtype)), dtype)
    expected = unscaled / np.linalg.norm(unscaled)
    # The vector is R ẑ of a rotation computed in `dtype`: a few eps from the oracle.
    atol = 16 * _EPS[dtype]
    np.testing.assert_allclose(np.asarray(_s2_vector(scaled), np.float64), expected, atol=atol)
    point = np.ones(3, dtype)
    np.testing.assert_allclose(np.asarray(_line_direction(point, scaled), np.float64), expected, atol=atol)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), data=st.data())
def test_projected_matrices_any_magnitude(dtype, seed, data):
    rotation = Rotation.random(random_state=seed).as_matrix()  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    exponent = data.draw(_magnitude(dtype))
    atol = 64 * _EPS[dtype]
    ours = _projected((rotation * 10.0**exponent).astype(dtype))
    np.testing.assert_allclose(np.asarray(ours, np.float64), rotation, atol=atol)
    homogeneous = np.eye(4)
    homogeneous[:3, :3], homogeneous[:3, 3] = rotation, [1.0, -2.0, 3.0]
    pose = _pose_rotation((homogeneous * 10.0**exponent).astype(dtype))
    np.testing.assert_allclose(np.asarray(pose, np.float64), rotation, atol=atol)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_exp_of_huge_angles(dtype):
    # Axis-aligned, so that |ω| is exact; math.cos reduces its argument exactly.
    theta = float(np.finfo(dtype).max) / 4
    for axis in range(3):
        omega = np.zeros(3, dtype)
        omega[axis] = theta
        expected = np.zeros(4)
        expected[0], expected[1 + axis] = math.cos(theta / 2), math.sin(theta / 2)
        ours = np.asarray(_exp(omega), np.float64)
        np.testing.assert_allclose(ours, expected, atol=8 * _EPS[dtype])
    # Below the overflow the usual formula, which scipy confirms.
    omega = np.array([3e10, -4e10, 1e10])
    expected = Rotation.from_rotvec(omega).as_quat(scalar_first=True)
    ours = np.asarray(_exp(omega))
    assert np.allclose(ours, expected, atol=1e-5) or np.allclose(ours, -expected, atol=1e-5)
    # The derivative at ω = 0 is still finite: ½ I in the vector part.
    np.testing.assert_allclose(jax.jit(jax.jacfwd(_exp))(jnp.zeros(3, dtype))[1:], 0.5 * np.eye(3))


_NONFINITE = {
    "SO3.from_quaternion": lambda bad: mj.SO3.from_quaternion(bad(np.array([1.0, 0.0, 0.0, 0.0]))),
    "SO3.from_matrix": lambda bad: mj.SO3.from_matrix(bad(np.eye(3))),
    "SO3.from_matrix, project": lambda bad: mj.SO3.from_matrix(bad(np.eye(3)), project=True),
    "SO3.exp": lambda bad: mj.SO3.exp(bad(np.zeros(3))),
    "SE3.from_matrix": lambda bad: mj.SE3.from_matrix(bad(np.eye(4))),
    "SE3.from_matrix, project": lambda bad: mj.SE3.from_matrix(bad(np.eye(4)), project=True),
    "S2.from_vector": lambda bad: mj.S2.from_vector(bad(np.ones(3))),
    "Line3.from_point_direction, point": lambda bad: mj.Line3.from_point_direction(bad(np.ones(3)), np.ones(3)),
    "Line3.from_point_direction, direction": lambda bad: mj.Line3.from_point_direction(np.ones(3), bad(np.ones(3))),
}
_MESSAGE = re.compile(r"(SO3|SE3|S2|Line3)\.\w+: [\w ]+ is not finite \(it has NaN or inf entries\)\.")


@pytest.mark.parametrize("value", [np.nan, -np.inf])
@pytest.mark.parametrize("jit", [False, True])
@pytest.mark.parametrize("constructor", list(_NONFINITE))
def test_nonfinite_input_is_refused_with_one_message(constructor, jit, value):
    def bad(x):
        x = np.array(x, dtype=np.float64)
        x.flat[1] = value
        return x

    build = _NONFINITE[constructor]
    run = (lambda: jax.jit(lambda: build(bad))()) if jit else (lambda: build(bad))
    with pytest.raises(Exception) as error:
        jax.block_until_ready(run())
    found = _MESSAGE.search(str(error.value))
    assert found is not None, str(error.value)
    assert found.group(0).startswith(constructor.split(",")[0] + ":")


def test_zero_is_refused_and_tiny_is_not():
    zeros = [
        (_from_quaternion, np.zeros(4)),
        (_s2_vector, np.zeros(3)),
        (_projected, np.zeros((3, 3))),
        (lambda d: _line_direction(np.ones(3), d), np.zeros(3)),
    ]
    for build, zero in zeros:
        with pytest.raises(Exception, match="is zero"):
            build(zero)
    # 1e-20: its square underflows in float32, yet it is a perfectly good direction.
    v = np.array([1e-20, 0.0, 0.0], np.float32)
    np.testing.assert_allclose(_s2_vector(v), [1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(_from_quaternion(np.array([0.0, 0.0, 1e-20, 0.0], np.float32)), [0, 0, 1, 0])


@pytest.mark.slow
def test_projecting_a_matrix_with_inf_never_hangs():
    # LAPACK's SVD iterates forever on some matrices with an inf: run it where a
    # hang is a timeout, eagerly, under jit, and in a batch where one matrix is bad.
    script = textwrap.dedent(
        """
        import jax, jax.numpy as jnp, numpy as np
        jax.config.update("jax_enable_x64", True)
        import manifold_jax as mj
        bad = np.eye(3); bad[0, 0] = np.inf
        batch = np.stack([np.eye(3), bad])
        for run in (lambda: mj.SO3.from_matrix(bad, project=True),
                    lambda: jax.jit(lambda m: mj.SO3.from_matrix(m, project=True))(bad),
                    lambda: jax.jit(jax.vmap(lambda m: mj.SO3.from_matrix(m, project=True)))(batch)):
            try:
                jax.block_until_ready(run().wxyz)
            except Exception as error:
                assert "is not finite" in str(error), error
            else:
                raise SystemExit("not refused")
        print("refused")
        """
    )
    result = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        timeout=60,
        env=dict(os.environ, JAX_PLATFORMS="cpu"),
    )
    assert result.returncode == 0 and "refused" in result.stdout, result.stderr[-2000:]
