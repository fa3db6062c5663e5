"""The Hessian-free trust-region step (Steihaug–Toint CG) and the solver's operator path.

Oracles: numpy linear algebra on explicit matrices (−H⁻¹g, eigenvalues, the Cauchy
point), the dense path's exact trust-region step, the dense chart Hessian, the
noise-free truth of a rotation-averaging problem, and finite differences.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.spatial.transform import Rotation
from wahba import angle_between

import manifold_jax as mj
from manifold_jax._solver._newton import OPERATOR_THRESHOLD
from manifold_jax._solver._steihaug import (
    BlockPreconditioner,
    block_diagonal,
    block_index,
    chart_hvp,
    lanczos_extremes,
    random_sign_weights,
    steihaug,
)
from manifold_jax._solver._trust_region import model_spectrum, trust_region_step


def _spd(rng, n, cond=1e3):
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return (q * np.geomspace(1, cond, n)) @ q.T


def _model(h, g, p):
    return g @ p + 0.5 * p @ h @ p


def _cauchy_decrease(h, g, radius):
    """m(0) − m(p_C) of the Cauchy point along −g within |p| ≤ radius (Nocedal & Wright 4.12)."""
    gn = np.linalg.norm(g)
    curvature = g @ h @ g
    tau = 1.0 if curvature <= 0 else min(gn**3 / (radius * curvature), 1.0)
    return -_model(h, g, -tau * radius / gn * g)


@eqx.filter_jit
def _steihaug_jit(h, g, radius, kwargs):
    return steihaug(lambda v: h @ v, g, radius, **kwargs)


def _run(h, g, radius, **kwargs):
    return _steihaug_jit(jnp.asarray(h), jnp.asarray(g), jnp.asarray(radius, jnp.float64), kwargs)


# -- the step against closed forms ------------------------------------------------------


@pytest.mark.parametrize("seed", range(4))
def test_interior_step_is_newton(seed):
    rng = np.random.default_rng(seed)
    n = 12
    h, g = _spd(rng, n), rng.normal(size=n)
    newton = -np.linalg.solve(h, g)
    result = _run(h, g, 10 * np.linalg.norm(newton), forcing=1e-13)
    assert bool(result.interior) and not bool(result.boundary) and not bool(result.negative_curvature)
    np.testing.assert_allclose(result.step, newton, rtol=1e-8, atol=1e-10 * float(np.linalg.norm(newton)))
    np.testing.assert_allclose(result.decrease, -_model(h, g, newton), rtol=1e-10)
    # Preconditioned by the (exact) 3×3 diagonal blocks: the same step.
    index = np.arange(n).reshape(-1, 3)
    blocks = jnp.asarray(np.stack([h[b][:, b] for b in index]))
    precondition = BlockPreconditioner.from_blocks(index, blocks)
    pre = _run(h, g, 10 * np.linalg.norm(newton), forcing=1e-13, precondition=precondition)
    np.testing.assert_allclose(pre.step, newton, rtol=1e-8, atol=1e-10 * float(np.linalg.norm(newton)))
    assert int(pre.num_steps) <= 2 * n


@pytest.mark.parametrize("seed", range(4))
def test_boundary_step_against_the_exact_trust_region_step(seed):
    rng = np.random.default_rng(10 + seed)
    n = 10
    h, g = _spd(rng, n, cond=1e2), rng.normal(size=n)
    radius = 0.3 * np.linalg.norm(np.linalg.solve(h, g))
    result = _run(h, g, radius)
    assert bool(result.boundary) and not bool(result.interior)
    np.testing.assert_allclose(np.linalg.norm(result.step), radius, rtol=1e-12)
    exact, _ = trust_region_step(model_spectrum(jnp.asarray(g), jnp.asarray(h)), jnp.asarray(radius))
    best = -_model(h, g, np.asarray(exact))
    decrease = -_model(h, g, np.asarray(result.step))
    np.testing.assert_allclose(result.decrease, decrease, rtol=1e-10)
    # Never better than the exact minimiser, never worse than half of it (Yuan 2000)
    # or than the Cauchy point.
    assert decrease <= best * (1 + 1e-12)
    assert decrease >= 0.5 * best
    assert decrease >= _cauchy_decrease(h, g, radius) * (1 - 1e-12)


@pytest.mark.parametrize("seed", range(3))
def test_indefinite_goes_to_the_boundary(seed):
    rng = np.random.default_rng(20 + seed)
    n = 9
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    eigenvalues = np.concatenate([-rng.uniform(0.5, 2, 3), rng.uniform(0.5, 3, n - 3)])
    h, g = (q * eigenvalues) @ q.T, rng.normal(size=n)
    radius = float(rng.uniform(0.1, 3))
    result = _run(h, g, radius)
    assert not bool(result.interior)
    np.testing.assert_allclose(np.linalg.norm(result.step), radius, rtol=1e-12)
    decrease = -_model(h, g, np.asarray(result.step))
    assert decrease >= _cauchy_decrease(h, g, radius) * (1 - 1e-12)
    exact, _ = trust_region_step(model_spectrum(jnp.asarray(g), jnp.asarray(h)), jnp.asarray(radius))
    assert decrease <= -_model(h, g, np.asarray(exact)) * (1 + 1e-12)


def test_negative_curvature_exit():
    """g along a negative eigenvector: the first direction has dᵀHd < 0."""
    h = np.diag([-1.0, 2.0, 3.0])
    result = _run(h, np.array([1.0, 0.0, 0.0]), 0.5)
    assert bool(result.negative_curvature) and int(result.num_steps) == 1
    np.testing.assert_allclose(result.step, [-0.5, 0, 0], atol=1e-15)


def test_consistent_singular_system_and_a_slope_along_a_flat_direction():
    h = np.diag([0.0, 1.0, 4.0])
    # g ⊥ the null space: solved inside the region, the null coordinate left at 0.
    solved = _run(h, np.array([0.0, 1.0, 2.0]), 10.0, forcing=1e-12)
    assert bool(solved.interior)
    np.testing.assert_allclose(solved.step, [0.0, -1.0, -0.5], atol=1e-12)
    # A slope along the null space: never "interior" (no Newton step exists).
    sloped = _run(h, np.array([1e-3, 1.0, 2.0]), 10.0, forcing=1e-12)
    assert not bool(sloped.interior)


def test_scale_of_the_objective_changes_no_step():
    rng = np.random.default_rng(3)
    h, g = _spd(rng, 8, 1e2), rng.normal(size=8)
    steps = [np.asarray(_run(c * h, c * g, 0.5).step) for c in (1e-150, 1.0, 1e150)]
    np.testing.assert_allclose(steps[0], steps[1], rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(steps[2], steps[1], rtol=1e-12, atol=1e-15)


# -- rotation averaging -------------------------------------------------------------


def _graph(k, seed, extra=3):
    """A ring (connected) plus `extra`·k random chords, without self-loops."""
    rng = np.random.default_rng(seed)
    i = np.concatenate([np.arange(k), rng.integers(0, k, extra * k)])
    j = np.concatenate([(np.arange(k) + 1) % k, rng.integers(0, k, extra * k)])
    keep = i != j
    return i[keep], j[keep]


def _rotation_averaging(k, seed, noise=0.0):
    rng = np.random.default_rng(seed)
    truth = Rotation.random(k, random_state=seed).as_matrix()  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    i, j = _graph(k, seed)
    relative = np.einsum("eba,ebc->eac", truth[i], truth[j])  # R_i^T R_j
    if noise:
        relative = relative @ Rotation.from_rotvec(noise * rng.normal(size=(len(i), 3))).as_matrix()
    return truth, (jnp.asarray(i), jnp.asarray(j), jnp.asarray(relative))


def chordal_cost(r, data):
    """Σ ‖R_j − R_i R_ij‖_F² over the edges (i, j)."""
    i, j, relative = data
    matrices = r.as_matrix()
    return jnp.sum((matrices[j] - matrices[i] @ relative) ** 2)


def _up_to_gauge(a, b):
    """The largest angle between the rotations a_k and G b_k, G the best global rotation."""
    columns = lambda m: np.swapaxes(m, -1, -2).reshape(-1, 3)
    g = Rotation.align_vectors(columns(a), columns(b))[0]  # a_k ≈ G b_k, every column
    return np.max(angle_between(a, g.as_matrix() @ b))


@jax.jit
def _solve_operator(y0, data):
    return mj.minimise(chordal_cost, y0, data, solver=mj.Newton(hessian="operator"), throw=False, compress=False)


@jax.jit
def _solve_dense(y0, data):
    return mj.minimise(chordal_cost, y0, data, solver=mj.Newton(hessian="dense"), throw=False, compress=False)


@pytest.mark.slow
def test_hvp_and_blocks_against_the_dense_hessian():
    _, data = _rotation_averaging(6, seed=1, noise=0.1)
    y = mj.SO3.exp(jnp.asarray(np.random.default_rng(0).normal(size=(6, 3))))
    v = jnp.asarray(np.random.default_rng(1).normal(size=18))
    index = block_index(y)

    @jax.jit
    def everything(y, data, v):
        _, grad, hessian = mj.value_grad_hessian(chordal_cost, y, data)
        g, hvp = chart_hvp(lambda y_, a: (chordal_cost(y_, a), None), y, data)
        one_hot = block_diagonal(hvp, index, jnp.eye(index.shape[0]), 18, jnp.float64)
        estimate = block_diagonal(hvp, index, random_sign_weights(6, rounds=400), 18, jnp.float64)
        return grad, hessian, g, hvp(v), one_hot, estimate, lanczos_extremes(hvp, 18, jnp.float64)

    grad, hessian, g, hv, one_hot, estimate, (smallest, largest, _, lowest) = everything(y, data, v)
    np.testing.assert_allclose(g, grad, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(hv, hessian @ v, rtol=1e-10, atol=1e-10)
    exact = np.stack([np.asarray(hessian)[b][:, b] for b in index])
    # One-hot weights (every block its own colour): the exact diagonal blocks.
    np.testing.assert_allclose(one_hot, exact, atol=1e-10)
    # Random signs: an estimate, symmetric, equal to the blocks on average.
    np.testing.assert_allclose(estimate, np.swapaxes(estimate, -1, -2))
    assert np.max(np.abs(estimate - exact)) < 0.25 * np.max(np.abs(exact))
    # Lanczos at n ≤ its step count is exact.
    eigenvalues = np.linalg.eigvalsh(hessian)
    np.testing.assert_allclose([smallest, largest], eigenvalues[[0, -1]], atol=1e-9 * eigenvalues[-1])
    np.testing.assert_allclose(lowest @ (hessian @ lowest), eigenvalues[0], atol=1e-9 * eigenvalues[-1])


@pytest.mark.slow
def test_operator_and_dense_reach_the_same_minimum():
    truth, data = _rotation_averaging(20, seed=2, noise=0.05)
    y0 = mj.SO3.from_matrix(jnp.asarray(truth)) @ mj.SO3.exp(
        jnp.asarray(0.3 * np.random.default_rng(5).normal(size=(20, 3)))
    )
    dense, operator = _solve_dense(y0, data), _solve_operator(y0, data)
    assert dense.result == optx.RESULTS.successful and operator.result == optx.RESULTS.successful
    assert "hessian" in dense.stats and "hessian" not in operator.stats
    np.testing.assert_allclose(operator.stats["value"], dense.stats["value"], rtol=1e-10)
    assert _up_to_gauge(np.asarray(operator.value.as_matrix()), np.asarray(dense.value.as_matrix())) < 1e-7
    # The Lanczos estimates bracket the same spectrum: 3 gauge zeros, then positive.
    eigenvalues = np.linalg.eigvalsh(mj.value_grad_hessian(chordal_cost, operator.value, data)[2])
    assert abs(operator.stats["min_eigenvalue"]) < 1e-8 * eigenvalues[-1]
    np.testing.assert_allclose(operator.stats["max_eigenvalue"], eigenvalues[-1], rtol=1e-6)

    # Noise-free data: cost 0 and the truth, up to the gauge.
    _, clean = _rotation_averaging(20, seed=2)
    sol = _solve_operator(y0, clean)
    assert sol.result == optx.RESULTS.successful
    assert sol.stats["value"] < 1e-18
    assert _up_to_gauge(np.asarray(sol.value.as_matrix()), truth) < 1e-8


@pytest.mark.slow
def test_large_problem_never_forms_the_hessian():
    """K = 400 rotations (n = 1200, a dense H of 1.44·10⁶ entries), chosen
    automatically, in memory linear in n: no leaf of the state is larger than 4K."""
    k = 400
    truth, data = _rotation_averaging(k, seed=4, noise=0.02)
    assert 3 * k >= OPERATOR_THRESHOLD
    y0 = mj.SO3.from_matrix(jnp.asarray(truth)) @ mj.SO3.exp(
        jnp.asarray(0.1 * np.random.default_rng(6).normal(size=(k, 3)))
    )
    solver = mj.Newton()  # "auto"
    fn = lambda y, a: (chordal_cost(y, a), None)
    f_struct = jax.ShapeDtypeStruct((), jnp.float64)
    state = jax.eval_shape(lambda: solver.init(fn, y0, data, {}, f_struct, None, frozenset()))
    shapes = [leaf.shape for leaf in jax.tree.leaves(state)]
    assert all(s.count(3 * k) <= 1 for s in shapes), shapes
    assert max(int(np.prod(s)) for s in shapes) <= 4 * k
    sol = jax.jit(lambda y, d: mj.minimise(chordal_cost, y, d, solver=solver, throw=False, compress=False))(y0, data)
    assert sol.result == optx.RESULTS.successful
    assert "hessian" not in sol.stats
    # The minimum is within the noise of the truth, and a stationary point.
    assert _up_to_gauge(np.asarray(sol.value.as_matrix()), truth) < 0.2
    assert sol.stats["grad_norm"] < 1e-6


@pytest.mark.slow
def test_auto_stays_dense_under_vmap_of_small_problems():
    truth, data = _rotation_averaging(3, seed=7, noise=0.05)
    batch = jax.tree.map(lambda x: jnp.stack([x, x]), data)
    y0 = mj.SO3.identity((3,))
    sol = jax.vmap(lambda d: mj.minimise(chordal_cost, y0, d, throw=False, compress=False))(batch)
    assert sol.stats["hessian"].shape == (2, 9, 9)
    assert not mj.Newton().uses_operator(9) and mj.Newton().uses_operator(OPERATOR_THRESHOLD)
    with pytest.raises(ValueError, match="hessian"):
        mj.Newton(hessian="sparse")
    with pytest.raises(ValueError, match="pure"):
        mj.Newton(pure=True, hessian="operator")


# -- the implicit adjoint on the operator path --------------------------------------


@pytest.mark.slow
def test_gradient_through_an_operator_solve():
    """d(solution)/d(data) by lineax CG on v ↦ H v, against the dense SVD and
    central differences; an anchor on R_0 removes the gauge."""
    truth, (i, j, relative) = _rotation_averaging(4, seed=8, noise=0.1)
    anchor = jnp.asarray(truth[0])
    direction = jnp.asarray(np.random.default_rng(9).normal(size=(len(i), 3)))
    weights = jnp.asarray(np.random.default_rng(10).normal(size=(4, 3, 3)))

    def cost(r, args):
        theta, data = args
        measured = data[2] @ mj.SO3.exp(theta * direction).as_matrix()
        return chordal_cost(r, (data[0], data[1], measured)) + jnp.sum((r.as_matrix()[0] - anchor) ** 2)

    def loss(theta, hessian):
        sol = mj.minimise(
            cost, mj.SO3.from_matrix(jnp.asarray(truth)), (theta, (i, j, relative)),
            solver=mj.Newton(hessian=hessian), compress=False,
        )  # fmt: skip
        return jnp.sum(weights * sol.value.as_matrix())

    theta = jnp.asarray(0.05)
    with_operator = jax.jit(jax.value_and_grad(lambda t: loss(t, "operator")))
    _, operator = with_operator(theta)
    _, dense = jax.jit(jax.value_and_grad(lambda t: loss(t, "dense")))(theta)
    h = 1e-5
    difference = (with_operator(theta + h)[0] - with_operator(theta - h)[0]) / (2 * h)
    np.testing.assert_allclose(operator, dense, rtol=1e-6)
    np.testing.assert_allclose(operator, difference, rtol=1e-5)


@pytest.mark.slow
def test_a_saddle_outside_the_gradients_krylov_space_is_left():
    """f = Σ aᵢxᵢ² + xᵢ⁴ + bᵀx with b zero where a < 0: from x = 0, CG on g's Krylov
    space never sees the negative curvature; the Lanczos check does, and the step
    leaves along it to the minimum the dense path finds (brute force: per coordinate,
    the roots of the cubic)."""
    n = OPERATOR_THRESHOLD
    rng = np.random.default_rng(11)
    a = rng.uniform(0.5, 2, n)
    a[::7] *= -1
    b = np.where(a > 0, rng.normal(size=n), 0.0)
    fn = lambda x, args: jnp.sum(args[0] * x**2 + x**4 + args[1] * x)
    args = (jnp.asarray(a), jnp.asarray(b))
    for hessian in ("operator", "dense"):
        solver = mj.Newton(hessian=hessian)
        sol = jax.jit(lambda d: mj.minimise(fn, jnp.zeros(n), d, solver=solver, throw=False, compress=False))(args)
        assert sol.result == optx.RESULTS.successful, hessian
        assert sol.stats["min_eigenvalue"] > 0
        # Each coordinate is at a local minimum of its own quartic: f' = 0, f'' > 0.
        x = np.asarray(sol.value)
        np.testing.assert_allclose(2 * a * x + 4 * x**3 + b, 0, atol=1e-8)
        assert np.all(2 * a + 12 * x**2 > 0)
        assert np.all(np.abs(x[a < 0]) > 0.1)
