"""The chart Newton minimiser against closed forms, the paper, and its own promises."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.spatial.transform import Rotation
from wahba import angle_between, wahba_closed_form, wahba_cost, wahba_problems

import manifold_jax as mj


def _solve_batch(data, solver=None, dtype=jnp.float64, **kwargs):
    y0 = mj.SO3.identity(dtype=dtype)
    solve = lambda d: mj.minimise(wahba_cost, y0, d, solver=solver, throw=False, **kwargs)
    return jax.jit(jax.vmap(solve))(jax.tree.map(lambda x: jnp.asarray(x, dtype), data))


def iterates(solver, fn, y0, args, steps):
    """The accepted points and solver states of the first `steps` steps, by hand."""
    fn_aux = lambda y, a: (fn(y, a), None)
    f_struct = jax.ShapeDtypeStruct((), jnp.float64)
    state = solver.init(fn_aux, y0, args, {}, f_struct, None, frozenset())
    step = eqx.filter_jit(lambda y, s: solver.step(fn_aux, y, args, {}, s, frozenset())[:2])
    y, history = y0, []
    for _ in range(steps):
        y, state = step(y, state)
        history.append((y, state))
    return history


@pytest.mark.slow
def test_wahba_reaches_the_closed_form_from_the_identity():
    """≥ 10³ uniform random true rotations plus 50 within 1e-3 of π: 100 % global."""
    data = wahba_problems(1050, near_pi=50, seed=0)
    sol = _solve_batch(data)
    assert np.all(sol.result == optx.RESULTS.successful)
    angles = angle_between(sol.value.as_matrix(), wahba_closed_form(*data))
    assert np.max(angles) < 1e-6
    assert np.all(sol.stats["min_eigenvalue"] > 0)
    # The safeguard costs few steps: under vmap the slowest problem sets the cost.
    assert np.max(sol.stats["num_steps"]) <= 15


@pytest.mark.slow
def test_wahba_float32():
    data = wahba_problems(1000, near_pi=20, seed=1)
    sol = _solve_batch(data, dtype=jnp.float32)
    assert sol.value.wxyz.dtype == jnp.float32
    angles = angle_between(sol.value.as_matrix(), wahba_closed_form(*data))
    assert np.mean(angles < 1e-3) >= 0.999
    assert np.all(sol.result == optx.RESULTS.successful)


@pytest.mark.slow
def test_pure_step_finds_saddles_that_the_safeguard_avoids():
    """docs/design.md fact 1, reproduced: the paper's step is not globally reliable."""
    data = wahba_problems(300, seed=2)
    pure = _solve_batch(data, solver=mj.Newton(pure=True))
    angles = angle_between(pure.value.as_matrix(), wahba_closed_form(*data))
    assert np.mean(angles < 1e-6) < 0.6
    assert np.any(pure.stats["min_eigenvalue"] < 0)  # ends on saddles, and says so


def _paper_objective(rotation, data):
    """Eq. 5: Σ (uᵢᵀ R vᵢ)²."""
    u, v = data
    return jnp.sum(jnp.einsum("ni,ni->n", u, rotation.apply(v)) ** 2)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(5))
def test_paper_example_maximise(seed):
    rng = np.random.default_rng(seed)
    truth = Rotation.random(random_state=seed)  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    v = rng.normal(size=(10, 3))
    u = truth.apply(v)
    axis = rng.normal(size=3)
    start = truth * Rotation.from_rotvec(0.6 * axis / np.linalg.norm(axis))
    y0 = mj.SO3.from_quaternion(np.roll(start.as_quat(), 1))
    sol = mj.maximise(_paper_objective, y0, (jnp.asarray(u), jnp.asarray(v)))
    assert angle_between(sol.value.as_matrix(), truth.as_matrix()) < 1e-8
    assert sol.stats["num_steps"] <= 8
    np.testing.assert_allclose(sol.stats["value"], np.sum(np.sum(v * v, axis=1) ** 2), rtol=1e-12)
    assert sol.stats["max_eigenvalue"] < 0  # a maximum


@pytest.mark.slow
def test_quadratic_convergence():
    data = jax.tree.map(jnp.asarray, wahba_problems(1, noise=0.05, seed=3))
    data = jax.tree.map(lambda x: x[0], data)
    history = iterates(mj.Newton(), wahba_cost, mj.SO3.identity(dtype=jnp.float64), data, 12)
    grad_norms = np.array([float(jnp.linalg.norm(state.grad)) for _, state in history])
    scale = float(jnp.linalg.norm(history[-1][1].hessian, 2))
    # Dimensionless errors e_k = |g_k|/|H| in the regime between 1e-1 and rounding.
    e = grad_norms / scale
    regime = [k for k in range(len(e) - 1) if 1e-12 < e[k + 1] and e[k] < 1e-1]
    assert len(regime) >= 2
    for k in regime:
        assert e[k + 1] <= 10 * e[k] ** 2


@pytest.mark.slow
def test_pure_step_reproduces_the_paper():
    """Same iterates as a hand-written loop ω = −H⁻¹g, R ← R·exp(J(ω)) (eqs. 3, 4)."""
    data = jax.tree.map(lambda x: jnp.asarray(x[0]), wahba_problems(1, seed=4))
    y0 = mj.SO3.exp(jnp.array([0.3, -0.2, 0.1]))
    history = iterates(mj.Newton(pure=True), wahba_cost, y0, data, 6)
    y = y0
    for k in range(6):
        # Step k proposes the point y_eval that step k + 1 evaluates.
        f_omega = lambda w: wahba_cost(y.retract(w), data)
        g = jax.grad(f_omega)(jnp.zeros(3))
        H = jax.hessian(f_omega)(jnp.zeros(3))
        y = y.retract(-jnp.linalg.solve(H, g))
        proposed = history[k][1].y_eval
        np.testing.assert_allclose(proposed.as_matrix(), y.as_matrix(), atol=1e-12)


@pytest.mark.slow
def test_least_squares_agrees_with_newton():
    data = wahba_problems(50, seed=5)
    newton = _solve_batch(data)

    def residual(rotation, data):
        u, v, w = data
        return jnp.sqrt(2 * w)[:, None] * (u - rotation.apply(v))

    for solver in [mj.LevenbergMarquardt(), mj.GaussNewton()]:
        solve = lambda d: mj.least_squares(residual, mj.SO3.identity(dtype=jnp.float64), d, solver=solver, throw=False)
        sol = jax.jit(jax.vmap(solve))(jax.tree.map(jnp.asarray, data))
        ok = np.asarray(sol.result == optx.RESULTS.successful)
        angles = angle_between(sol.value.as_matrix(), newton.value.as_matrix())
        if isinstance(solver, mj.LevenbergMarquardt):
            assert np.all(ok) and np.max(angles) < 1e-6
        else:
            # Unsafeguarded Gauss–Newton from the identity may stop at another critical
            # point, like the pure Newton step; where it reports success at a minimum,
            # it is Newton's.
            at_minimum = ok & (np.asarray(sol.stats["min_eigenvalue"]) > 0)
            assert np.max(angles[at_minimum & (angles < 1.0)], initial=0) < 1e-6


@pytest.mark.slow
def test_optimistix_entry_point_and_stats():
    data = jax.tree.map(lambda x: jnp.asarray(x[0]), wahba_problems(1, seed=6))
    sol = optx.minimise(wahba_cost, mj.Newton(), mj.SO3.identity(dtype=jnp.float64), data, adjoint=mj.ImplicitAdjoint())
    assert isinstance(sol.value, mj.SO3)
    for key in ["num_steps", "value", "grad_norm", "hessian", "min_eigenvalue"]:
        assert key in sol.stats
    np.testing.assert_allclose(sol.stats["value"], wahba_cost(sol.value, data), rtol=1e-12)
    assert sol.stats["grad_norm"] < 1e-8
    assert sol.stats["hessian"].shape == (3, 3)


@pytest.mark.slow
def test_steps_stay_inside_the_chart():
    data = jax.tree.map(lambda x: jnp.asarray(x[0]), wahba_problems(1, seed=7, near_pi=1, noise=0.0))
    history = iterates(mj.Newton(), wahba_cost, mj.SO3.identity(dtype=jnp.float64), data, 10)
    for _, state in history:
        assert float(jnp.linalg.norm(state.proposed)) <= mj.SO3.max_step + 1e-12


@pytest.mark.slow
def test_vmap_failures_are_per_problem_and_throw_raises():
    u, v, w = wahba_problems(8, seed=8)
    u[3, 0, 0] = np.nan
    data = jax.tree.map(jnp.asarray, (u, v, w))
    sol = _solve_batch((u, v, w))
    clean = _solve_batch(tuple(np.delete(x, 3, axis=0) for x in (u, v, w)))
    ok = np.asarray(sol.result == optx.RESULTS.successful)
    keep = np.arange(8) != 3
    assert not ok[3] and np.all(ok[keep])
    # Equal to rounding: XLA may vectorise batches of 7 and 8 differently (the
    # bitwise check, same batch shape, is in test_edge_cases.py).
    np.testing.assert_allclose(sol.value.wxyz[keep], clean.value.wxyz, rtol=0, atol=1e-14)
    with pytest.raises(Exception, match="[Nn]onfinite|non-finite"):
        mj.minimise(wahba_cost, mj.SO3.identity(dtype=jnp.float64), jax.tree.map(lambda x: x[3], data))


def test_optimistix_ambient_adjoint_is_refused():
    data = jax.tree.map(lambda x: jnp.asarray(x[0]), wahba_problems(1, seed=9))
    with pytest.raises(ValueError, match="ambient"):
        mj.minimise(wahba_cost, mj.SO3.identity(dtype=jnp.float64), data, adjoint=optx.ImplicitAdjoint())
