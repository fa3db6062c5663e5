"""`successful` is a promise: a solve reports it only where the answer is the minimum.

Each class of defect that once gave `successful` with a wrong answer is hunted here
over its whole range, against oracles that do not share the solver's arithmetic: the
scale of the objective (data × 10^k), the conditioning of the problem (weight ratios to
1e11, against a 40-digit SVD), a trust radius that collapses, a pure Newton step that
converges to a saddle, and a float32 point with float64 data.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation
from wahba import angle_between, wahba_closed_form, wahba_cost, wahba_high_precision, wahba_problems

import manifold_jax as mj
from manifold_jax._solver._trust_region import model_spectrum, trust_region_step


def _solve(data, dtype, y0_dtype=None, solver=None):
    y0 = mj.SO3.identity((data[0].shape[0],), dtype=y0_dtype or dtype)
    data = tuple(jnp.asarray(x, dtype) for x in data)
    return mj.batch_minimise(wahba_cost, y0, data, solver=solver)


def _ok(sol):
    return np.asarray(sol.result == optx.RESULTS.successful)


# -- 1. Scale: the objective times c > 0 has the same minimiser ------------------------


@pytest.mark.slow
@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**16),
    dtype=st.sampled_from([jnp.float32, jnp.float64]),
    exponent=st.floats(-1, 1),
)
def test_trust_region_step_ignores_the_scale_of_the_model(seed, dtype, exponent):
    """step(c·g, c·H, Δ) = step(g, H, Δ) for c = 10^k, k within the dtype's range."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(3, 3))
    hessian = a + a.T + rng.uniform(-2, 2) * np.eye(3)
    grad = rng.normal(size=3)
    radius = 10 ** rng.uniform(-2, 1)
    reach = 30 if dtype == jnp.float32 else 290
    c = 10.0 ** (exponent * reach)
    reference, _ = trust_region_step(
        model_spectrum(jnp.asarray(grad, dtype), jnp.asarray(hessian, dtype)), jnp.asarray(radius, dtype)
    )
    scaled, _ = trust_region_step(
        model_spectrum(jnp.asarray(c * grad, dtype), jnp.asarray(c * hessian, dtype)), jnp.asarray(radius, dtype)
    )
    tolerance = 1e-4 if dtype == jnp.float32 else 1e-10
    np.testing.assert_allclose(scaled, reference, rtol=tolerance, atol=tolerance * radius)


@pytest.mark.slow
@pytest.mark.parametrize(
    "dtype, exponents",
    [(jnp.float64, [-140, -60, -8, 8, 60, 140]), (jnp.float32, [-15, -8, -4, 4, 8, 15])],
)
def test_wahba_solve_ignores_the_scale_of_the_data(dtype, exponents):
    """u, v × 10^k scales the cost by 10^2k: the same rotation, successful, for every k
    whose cost is a normal float (the weights × 10^2k likewise)."""
    u, v, w = wahba_problems(60, 10, seed=11)
    reference = wahba_closed_form(u, v, w)
    tolerance = 1e-3 if dtype == jnp.float32 else 1e-8
    for k in exponents:
        for data in [(u * 10.0**k, v * 10.0**k, w), (u, v, w * 10.0 ** (2 * k))]:
            sol = _solve(data, dtype)
            assert np.all(_ok(sol)), (k, int(np.sum(~_ok(sol))))
            assert np.max(angle_between(sol.value.as_matrix(), reference)) < tolerance, k


@pytest.mark.slow
def test_least_squares_ignores_the_scale_of_the_residuals():
    u, v, w = wahba_problems(40, 10, seed=12)
    residual = lambda r, d: jnp.sqrt(d[2])[:, None] * (d[0] - r.apply(d[1]))
    reference = wahba_closed_form(u, v, w)
    for k in [-100, -5, 5, 100]:
        data = (jnp.asarray(u * 10.0**k), jnp.asarray(v * 10.0**k), jnp.asarray(w))
        for solver in [mj.LevenbergMarquardt(), mj.GaussNewton()]:
            sol = jax.vmap(lambda d: mj.least_squares(residual, mj.SO3.identity(), d, solver=solver, throw=False))(data)
            ok = _ok(sol)
            assert np.all(ok), (k, solver)
            assert np.max(angle_between(sol.value.as_matrix(), reference)) < 1e-8


# -- 2. Conditioning: a weakly determined direction is solved for, not dropped --------


def _conditioned_problems(n_problems, n_points, ratio, seed):
    u, v, _ = wahba_problems(n_problems, n_points, seed=seed)
    w = np.ones((n_problems, n_points))
    w[:, 0] = ratio
    return u, v, w


def _floor(sol, dtype):
    """What `successful` promises on an ill-conditioned problem: the tolerance, or the
    rounding floor eps·cond(H) of the returned chart Hessian (numpy's eigenvalues)."""
    eigenvalues = np.linalg.eigvalsh(np.asarray(sol.stats["hessian"], np.float64).reshape(-1, 3, 3))
    with np.errstate(divide="ignore", invalid="ignore"):
        condition = np.where(eigenvalues[:, 0] > 0, eigenvalues[:, -1] / eigenvalues[:, 0], np.inf)
    # The stopping test is atol + rtol·|q| (|q| = 1) on the max-norm of the Newton step,
    # so the angle (a 2-norm) is within √3 times that.
    tolerance = np.sqrt(3) * (2e-5 if dtype == jnp.float32 else 2e-10)
    return tolerance + 2 * np.finfo(dtype).eps * condition * 2


def _cost(rotation, u, v, w):
    return float(np.sum(w * np.sum((u - v @ np.asarray(rotation, np.float64).T) ** 2, axis=-1)))


@pytest.mark.slow
@pytest.mark.parametrize(
    "dtype, n_points, ratio",
    [
        (jnp.float64, 2, 1e6), (jnp.float64, 2, 1e10), (jnp.float64, 8, 1e8), (jnp.float64, 8, 1e11),
        (jnp.float32, 8, 1e3), (jnp.float32, 8, 1e5), (jnp.float32, 2, 1e4),
    ],
)  # fmt: skip
def test_ill_conditioned_fits_against_a_40_digit_oracle(dtype, n_points, ratio):
    """One pair weighted `ratio` times the others. Every successful answer is within
    the promised floor of the 40-digit SVD; and at least 95 % are successful."""
    u, v, w = _conditioned_problems(24, n_points, ratio, seed=int(np.log10(ratio)) + n_points)
    sol = _solve((u, v, w), dtype)
    oracle = np.stack([wahba_high_precision(*problem) for problem in zip(u, v, w)])
    error = angle_between(sol.value.as_matrix(), oracle)
    ok = _ok(sol)
    assert np.mean(ok) >= 0.95
    assert np.all(error[ok] <= _floor(sol, dtype)[ok]), np.max(error[ok] / _floor(sol, dtype)[ok])


@pytest.mark.slow
@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_nearly_parallel_pairs(dtype):
    """Two pairs 1e-2 rad apart leave the twist about them weakly determined."""
    rng = np.random.default_rng(5)
    a = rng.normal(size=(40, 1, 3))
    v = np.concatenate([a, a + 1e-2 * rng.normal(size=a.shape)], axis=1)
    u = np.einsum("nij,nkj->nki", Rotation.random(40, random_state=5).as_matrix(), v)  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    w = np.ones((40, 2))
    sol = _solve((u, v, w), dtype)
    oracle = np.stack([wahba_high_precision(*problem) for problem in zip(u, v, w)])
    error = angle_between(sol.value.as_matrix(), oracle)
    ok = _ok(sol)
    assert np.mean(ok) >= 0.95
    assert np.all(error[ok] <= _floor(sol, dtype)[ok])


_weights = st.lists(st.floats(-12, 12), min_size=8, max_size=8)


@pytest.mark.slow
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**16), log_weights=_weights, log_scale=st.floats(-50, 50))
def test_no_successful_wrong_answer_is_found(seed, log_weights, log_scale):
    """A search over weight spreads up to 1e24, data scales 1e±50 and random geometry
    (float64): wherever the solve says `successful`, the rotation is the 40-digit
    oracle's, to the promised floor."""
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(8, 3)) * 10.0**log_scale
    u = Rotation.random(random_state=seed).apply(v) + 0.01 * rng.normal(size=(8, 3)) * 10.0**log_scale  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    w = 10.0 ** np.asarray(log_weights)
    sol = mj.minimise(wahba_cost, mj.SO3.identity(), (jnp.asarray(u), jnp.asarray(v), jnp.asarray(w)), throw=False)
    if sol.result != optx.RESULTS.successful:
        return
    oracle = wahba_high_precision(u, v, w)
    # Where the minimiser is not unique (a flat direction), any minimiser is right: the
    # cost must be the optimal one. Elsewhere the rotation must be the oracle's.
    optimal = _cost(oracle, u, v, w)
    assert _cost(sol.value.as_matrix(), u, v, w) <= optimal + 1e-9 * (optimal + np.sum(w * np.sum(u**2, -1)))
    error = angle_between(np.asarray(sol.value.as_matrix()), oracle)
    assert error <= _floor(sol, jnp.float64)[0], error


# -- 3. Success needs evidence: a collapsed radius, a saddle --------------------------


def _nan_outside(rotation, data):
    """Wahba's cost within 0.45 rad of the identity, NaN beyond: the trust radius
    collapses at the edge while the gradient there is large."""
    return jnp.where(rotation.wxyz[0] > 0.975, wahba_cost(rotation, data), jnp.nan)


@pytest.mark.slow
def test_a_collapsed_trust_radius_is_not_success():
    u, v, w = wahba_problems(20, 10, seed=3)
    far = angle_between(wahba_closed_form(u, v, w), np.eye(3)) > 0.6
    data = tuple(jnp.asarray(x[far]) for x in (u, v, w))
    sol = jax.vmap(lambda d: mj.minimise(_nan_outside, mj.SO3.identity(), d, throw=False))(data)
    assert not np.any(_ok(sol))
    assert np.all(sol.result == optx.RESULTS.nonlinear_divergence)
    with pytest.raises(Exception, match="not shown to be a minimum"):
        mj.minimise(_nan_outside, mj.SO3.identity(), jax.tree.map(lambda x: x[0], data))


@pytest.mark.slow
def test_a_pure_step_at_a_saddle_is_not_success():
    """The paper's step converges to saddles; those solves must say so. Wahba's other
    critical points are the optimum turned by π about an axis of the polar factor."""
    data = wahba_problems(300, seed=2)
    pure = _solve(data, jnp.float64, solver=mj.Newton(pure=True))
    angles = angle_between(pure.value.as_matrix(), wahba_closed_form(*data))
    at_minimum = angles < 1e-6
    assert 0 < np.mean(at_minimum) < 0.9
    ok = _ok(pure)
    assert np.all(at_minimum[ok])
    not_a_minimum = np.asarray(pure.result == optx.RESULTS.nonlinear_divergence)
    assert np.all(not_a_minimum[~at_minimum])


@pytest.mark.slow
def test_maximise_demands_negative_curvature():
    """Maximising from near the minimum with the pure step converges to the minimum: a
    critical point, but not a maximum."""
    u, v, w = (jnp.asarray(x[0]) for x in wahba_problems(1, 10, seed=4))
    start = mj.SO3.from_matrix(jnp.asarray(wahba_closed_form(u, v, w))).retract(jnp.array([1e-3, 0.0, 0.0]))
    sol = mj.maximise(wahba_cost, start, (u, v, w), solver=mj.Newton(pure=True), throw=False)
    assert sol.result == optx.RESULTS.nonlinear_divergence
    assert float(sol.stats["max_eigenvalue"]) > 0


# -- 4. Mixed precision ----------------------------------------------------------------


@pytest.mark.slow
def test_float32_point_with_float64_data():
    """The tolerance follows the coarser of the point's and f's precision."""
    data = wahba_problems(200, 10, seed=6)
    sol = _solve(data, jnp.float64, y0_dtype=jnp.float32)
    assert sol.value.wxyz.dtype == jnp.float32
    assert np.all(_ok(sol))
    # float32's tolerance (atol + rtol·|q| = 2e-5 on the step) plus its rounding.
    assert np.max(angle_between(sol.value.as_matrix(), wahba_closed_form(*data))) < 1e-4
    assert np.max(sol.stats["num_steps"]) <= 12


@pytest.mark.slow
def test_float64_literal_in_a_float32_problem():
    u, v, w = (jnp.asarray(x, jnp.float32) for x in wahba_problems(50, 10, seed=7))
    promoted = lambda r, d: wahba_cost(r, d) * jnp.float64(1.0)
    sol = jax.vmap(lambda d: mj.minimise(promoted, mj.SO3.identity(dtype=jnp.float32), d, throw=False))((u, v, w))
    assert np.all(_ok(sol))


# -- 7. Entry points refuse what they cannot do ----------------------------------------


@pytest.mark.parametrize("max_steps", [0, -1, 2.5])
def test_max_steps_must_be_positive(max_steps):
    with pytest.raises(ValueError, match="max_steps"):
        mj.minimise(
            wahba_cost,
            mj.SO3.identity(),
            tuple(jnp.ones((3, 3)) for _ in range(2)) + (jnp.ones(3),),
            max_steps=max_steps,
        )


def test_batched_point_with_a_batch_of_costs_points_to_batch_minimise():
    r = mj.SO3.identity((5,))
    with pytest.raises(ValueError, match="batch_minimise"):
        mj.minimise(lambda y, _: jnp.sum((y.as_matrix() - jnp.eye(3)) ** 2, axis=(-1, -2)), r)


@pytest.mark.slow
def test_batch_minimise_edge_sizes():
    u, v, w = (jnp.asarray(x) for x in wahba_problems(5, 10, seed=8))
    empty = mj.batch_minimise(wahba_cost, mj.SO3.identity((0,)), (u[:0], v[:0], w[:0]))
    assert empty.value.wxyz.shape == (0, 4) and empty.result._value.shape == (0,)
    sol = mj.batch_minimise(wahba_cost, mj.SO3.identity((5,)), (u, v, w), chunk_size=np.int64(2))
    assert np.all(_ok(sol))
    with pytest.raises(ValueError, match="chunk_size"):
        mj.batch_minimise(wahba_cost, mj.SO3.identity((5,)), (u, v, w), chunk_size=np.int64(0))
