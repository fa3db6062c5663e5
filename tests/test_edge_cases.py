"""Bad input, degenerate problems and precision (issue 8): clear errors, per-problem
status, finite output, nothing lost."""

import subprocess
import sys
import textwrap

import hypothesis.strategies as st
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from hypothesis import given, settings
from scipy.spatial.transform import Rotation
from wahba import angle_between, wahba_closed_form, wahba_cost, wahba_problems

import manifold_jax as mj


def _solve(data, y0=None, **kwargs):
    y0 = mj.SO3.identity(dtype=jnp.float64) if y0 is None else y0
    return mj.minimise(wahba_cost, y0, jax.tree.map(jnp.asarray, data), throw=False, **kwargs)


def _assert_finite_optimum(sol, max_steps=256):
    assert sol.result == optx.RESULTS.successful
    assert int(sol.stats["num_steps"]) < max_steps // 4
    assert np.all(np.isfinite(sol.value.wxyz))
    for key in ["value", "grad_norm", "hessian", "min_eigenvalue"]:
        assert np.all(np.isfinite(sol.stats[key]))


# -- 1. NaN and inf ------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nonfinite_start_is_reported_and_raises(bad):
    data = tuple(x[0] for x in wahba_problems(1, seed=20))
    y0 = mj.SO3(jnp.array([1.0, bad, 0.0, 0.0]))
    sol = _solve(data, y0=y0)
    assert sol.result == optx.RESULTS.nonfinite
    with pytest.raises(Exception, match="Nonfinite"):
        mj.minimise(wahba_cost, y0, jax.tree.map(jnp.asarray, data))


@pytest.mark.slow
def test_nonfinite_problems_do_not_touch_the_rest_of_a_batch():
    u, v, w = wahba_problems(10, seed=21)
    clean = jax.vmap(_solve)((u, v, w))
    u_bad, w_bad = u.copy(), w.copy()
    u_bad[2, 5, 1] = np.nan
    w_bad[7, 0] = np.inf
    starts = mj.SO3(jnp.tile(jnp.array([1.0, 0.0, 0.0, 0.0]), (10, 1)).at[4, 0].set(jnp.nan))
    bad = jax.vmap(_solve)((u_bad, v, w_bad), starts)
    ok = np.asarray(bad.result == optx.RESULTS.successful)
    assert list(np.flatnonzero(~ok)) == [2, 4, 7]
    np.testing.assert_array_equal(np.asarray(bad.value.wxyz)[ok], np.asarray(clean.value.wxyz)[ok])


# -- 2. Degenerate problems ----------------------------------------------------------


def _rotated(v, seed=22):
    return Rotation.random(random_state=seed).apply(np.array(v))  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits


@pytest.mark.slow
def test_collinear_vectors():
    """The rotation about the common axis is undetermined: any point on that circle is
    optimal; the solver must stop there, finite, with the flat direction reported."""
    axis = np.array([0.6, 0.0, 0.8])
    v = np.outer(np.random.default_rng(23).normal(size=12), axis)
    sol = _solve((_rotated(v), v, np.ones(12)))
    _assert_finite_optimum(sol)
    assert float(sol.stats["value"]) < 1e-20
    assert abs(float(sol.stats["min_eigenvalue"])) < 1e-8  # the undetermined direction


@pytest.mark.slow
@pytest.mark.parametrize(
    "name, u, v, w",
    [
        ("zero weights", *[np.random.default_rng(24).normal(size=(5, 3))] * 2, np.zeros(5)),
        ("one pair", _rotated(np.array([[1.0, 2.0, 3.0]])), np.array([[1.0, 2.0, 3.0]]), np.ones(1)),
        ("flat objective", np.zeros((4, 3)), np.zeros((4, 3)), np.ones(4)),
    ],
)
def test_degenerate_problems_stop_finite_at_an_optimum(name, u, v, w):
    sol = _solve((u, v, w))
    _assert_finite_optimum(sol)
    assert float(sol.stats["value"]) < 1e-20
    assert float(sol.stats["min_eigenvalue"]) > -1e-10


@pytest.mark.slow
def test_gradient_of_a_degenerate_solve_is_finite():
    axis = np.array([0.0, 0.0, 1.0])
    v = jnp.asarray(np.outer(np.random.default_rng(25).normal(size=6), axis))
    u = jnp.asarray(_rotated(np.asarray(v)))
    fitted = lambda u: mj.minimise(
        wahba_cost, mj.SO3.identity(dtype=jnp.float64), (u, v, jnp.ones(6))
    ).value.as_matrix()
    assert np.all(np.isfinite(jax.jacrev(fitted)(u)))


# -- 5. No NaN anywhere near θ = 0 and θ = π -------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("angle", [0.0, 1e-9, np.pi - 1e-9, np.pi])
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_solve_and_its_gradient_clean_under_debug_nans(angle, sign):
    """Noise-free data whose optimum is at θ from the start, which is at a
    quaternion of either sign: the solve and its gradient never produce a NaN."""
    rng = np.random.default_rng(26)
    v = jnp.asarray(rng.normal(size=(8, 3)))
    truth = Rotation.from_rotvec(angle * np.array([0.0, 0.6, 0.8]))
    u = jnp.asarray(truth.apply(np.array(v)))
    y0 = mj.SO3(jnp.array([sign, 0.0, 0.0, 0.0]))

    def loss(u):
        sol = mj.minimise(wahba_cost, y0, (u, v, jnp.ones(8)))
        return jnp.sum(sol.value.as_matrix() * jnp.arange(9.0).reshape(3, 3)), sol

    with jax.debug_nans(True):
        (_, sol), grad = jax.value_and_grad(loss, has_aux=True)(u)
    assert angle_between(sol.value.as_matrix(), truth.as_matrix()) < 1e-6
    assert np.all(np.isfinite(grad))


# -- 6. The norm does not drift ----------------------------------------------------------


@pytest.mark.parametrize("dtype, tolerance", [(jnp.float64, 1e-12), (jnp.float32, 1e-6)])
def test_quaternion_norm_after_many_retractions(dtype, tolerance):
    steps = jax.random.normal(jax.random.key(27), (10_000, 3), dtype=dtype)
    final = jax.lax.fori_loop(0, 10_000, lambda i, r: r.retract(steps[i]), mj.SO3.identity(dtype=dtype))
    assert final.wxyz.dtype == dtype
    assert abs(float(jnp.linalg.norm(final.wxyz)) - 1.0) <= tolerance


# -- 7. float32 end to end, and narrower floats ------------------------------------------


@pytest.mark.slow
def test_float32_end_to_end_without_x64():
    """In a fresh process with JAX's default (x64 off): ≥ 99.9 % within 1e-3 rad."""
    script = textwrap.dedent(
        """
        import jax, jax.numpy as jnp, numpy as np
        assert not jax.config.jax_enable_x64
        import manifold_jax as mj
        from wahba import angle_between, wahba_closed_form, wahba_cost, wahba_problems
        data = wahba_problems(2000, near_pi=20, seed=28)
        solve = jax.jit(jax.vmap(lambda d: mj.minimise(wahba_cost, mj.SO3.identity(), d, throw=False)))
        sol = solve(jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), data))
        assert sol.value.wxyz.dtype == jnp.float32, sol.value.wxyz.dtype
        assert sol.stats["value"].dtype == jnp.float32
        angles = angle_between(sol.value.as_matrix(), wahba_closed_form(*data))
        print(np.mean(angles < 1e-3))
        """
    )
    out = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, cwd=__file__.rsplit("/", 1)[0], timeout=300
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert float(out.stdout.strip().splitlines()[-1]) >= 0.999


@pytest.mark.parametrize("dtype", [jnp.bfloat16, jnp.float16])
def test_narrow_floats_are_refused_clearly(dtype):
    with pytest.raises(ValueError, match="float32 or float64"):
        mj.minimise(wahba_cost, mj.SO3.identity(dtype=dtype), (jnp.ones((3, 3)), jnp.ones((3, 3)), jnp.ones(3)))


# -- 4. Wrong shapes surface at trace time, naming the expected shape --------------------


def test_wrong_vector_shape_names_the_expected_shape():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\); got \(5, 4\)"):
        mj.minimise(wahba_cost, mj.SO3.identity(), (jnp.ones((5, 3)), jnp.ones((5, 4)), jnp.ones(5)))


def test_objective_must_be_scalar():
    with pytest.raises(ValueError, match="scalar"):
        mj.minimise(lambda r, _: r.as_matrix(), mj.SO3.identity())


# -- 8. Property-based: the solve against the closed form ---------------------------------


@pytest.mark.slow
@settings(max_examples=30, deadline=None)
@given(
    axis=st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda a: np.linalg.norm(a) > 1e-3),
    angle=st.one_of(st.floats(0, 1e-6), st.floats(0, np.pi), st.floats(np.pi - 1e-6, np.pi)),
    seed=st.integers(0, 2**16),
)
def test_solve_matches_closed_form_property(axis, angle, seed):
    axis = np.asarray(axis) / np.linalg.norm(axis)
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(6, 3))
    u = Rotation.from_rotvec(angle * axis).apply(v) + 0.01 * rng.normal(size=(6, 3))
    w = rng.uniform(0.5, 2, size=6)
    sol = _solve_jit(jnp.asarray(u), jnp.asarray(v), jnp.asarray(w))
    assert sol.result == optx.RESULTS.successful
    assert angle_between(sol.value.as_matrix(), wahba_closed_form(u, v, w)) < 1e-6


@jax.jit
def _solve_jit(u, v, w):
    return mj.minimise(wahba_cost, mj.SO3.identity(dtype=u.dtype), (u, v, w), throw=False)


@pytest.mark.parametrize("solver", ["newton-pure", "gauss-newton"])
def test_pure_methods_far_from_the_origin_in_float32(solver):
    """A method that takes every step keeps its radius at 1, which at |y| = 10⁶ in float32
    is below 10 eps (1 + |y|): that must not stop it as "stalled" after one step. The
    objective, δ² (1 + (δ/100)²) with δ = y − c (or its residuals (δ, δ²/100)), is
    quartic far out and quadratic near c, so about half a dozen steps from δ = 1000,
    then quadratic convergence; the answer c is exactly representable."""
    c = jnp.float32(1_000_008.0)
    y0 = jnp.float32(1_001_008.0)
    if solver == "newton-pure":
        fn = lambda y, _: (y - c) ** 2 * (1 + ((y - c) / 100) ** 2)  # noqa: E731
        sol = mj.minimise(fn, y0, None, solver=mj.Newton(pure=True), throw=False)
    else:
        fn = lambda y, _: jnp.stack([y - c, (y - c) ** 2 / 100])  # noqa: E731
        sol = mj.least_squares(fn, y0, None, solver=mj.GaussNewton(), throw=False)
    assert sol.result == optx.RESULTS.successful
    assert sol.stats["num_steps"] > 3
    assert abs(float(sol.value) - float(c)) <= 1.0  # 16 float32 spacings at 10⁶
