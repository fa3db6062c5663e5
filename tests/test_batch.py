"""`batch_minimise`: per-problem answers, isolation of bad problems, chunks, fixed
steps, and sharding over 4 simulated CPU devices (in a subprocess).

Oracles: the SVD closed form of Wahba's problem (NumPy), the per-problem vmap of
`mj.minimise`, and a direct NumPy evaluation of Σ w|u − R v|².

On "the same numbers": XLA compiles a batch of a different size (a chunk, a device's
shard) to differently vectorised loops, so the roundings of a problem may differ in
the last bit between a batch of 6 and a batch of 3, and a trust-region decision at the
rounding level can then differ too (seen: 1 problem in 1001, 5e-10 apart, both
converged). For equal shapes the answers are bitwise equal, and the tests check
exactly that; across shapes they check agreement within the solver's termination
tolerance.
"""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from scipy.spatial.transform import Rotation
from wahba import angle_between, wahba_closed_form

import manifold_jax as mj
from manifold_jax.objectives import wahba_cost, wahba_data

BATCH = 6
# Both solves stopped within the default float64 tolerance (steps of 1e-10 rad) of the
# same optimum; see the module docstring.
ACROSS_SHAPES = 1e-9


def _problems(batch, seed=0, points=5):
    rng = np.random.default_rng(seed)
    rotation = Rotation.random(batch, random_state=seed).as_matrix()  # pyright: ignore[reportCallIssue]  # scipy takes random_state (RandomState stream) by a decorator its annotation omits
    v = rng.standard_normal((batch, points, 3))
    u = np.einsum("nij,nkj->nki", rotation, v) + 0.01 * rng.standard_normal(v.shape)
    return u, v


def _svd_solution(u, v):
    return wahba_closed_form(u, v, np.ones(u.shape[:-1]))


def _data(u, v):
    return jax.tree.map(jnp.asarray, wahba_data(u, v))


def _solve(data, **kwargs):
    return mj.batch_minimise(wahba_cost, mj.SO3.identity((len(data.offset),)), data, **kwargs)


def _one_device():
    return jax.devices()[:1]


@pytest.fixture(scope="module")
def reference():
    u, v = _problems(BATCH)
    data = _data(u, v)
    return u, v, data, _solve(data, devices=_one_device())


@pytest.mark.slow
def test_wahba_objective_is_the_sum_of_squares():
    u, v = _problems(4, seed=3, points=7)
    weights = np.random.default_rng(4).uniform(0, 2, size=u.shape[:2])
    weights[0, :5] = 0  # row 0: two points left, fewer than three
    rotation = _svd_solution(u, v) @ np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    direct = np.sum(weights * np.sum((u - np.einsum("nij,nkj->nki", rotation, v)) ** 2, -1), -1)
    for xp in (np, jnp):
        data = wahba_data(xp.asarray(u), xp.asarray(v), xp.asarray(weights))
        cost = wahba_cost(mj.SO3.from_matrix(jnp.asarray(rotation)), data)
        np.testing.assert_allclose(cost, direct, rtol=1e-12)
    # Fewer than three points, unweighted.
    data = wahba_data(u[:, :2], v[:, :2])
    direct = np.sum((u[:, :2] - np.einsum("nij,nkj->nki", rotation, v[:, :2])) ** 2, axis=(-1, -2))
    np.testing.assert_allclose(wahba_cost(mj.SO3.from_matrix(jnp.asarray(rotation)), data), direct, rtol=1e-12)


@pytest.mark.slow
def test_equals_vmap_of_minimise_and_the_closed_form(reference):
    u, v, data, sol = reference
    vmapped = jax.jit(jax.vmap(lambda y, d: mj.minimise(wahba_cost, y, d, throw=False)))(
        mj.SO3.identity((BATCH,)), data
    )
    assert isinstance(sol.value, mj.SO3) and sol.value.wxyz.shape == (BATCH, 4)
    np.testing.assert_array_equal(sol.value.wxyz, vmapped.value.wxyz)
    np.testing.assert_array_equal(sol.stats["num_steps"], vmapped.stats["num_steps"])
    assert sol.stats["value"].shape == sol.stats["num_steps"].shape == sol.result._value.shape == (BATCH,)
    assert bool(jnp.all(sol.result == optx.RESULTS.successful))
    assert np.all(angle_between(np.asarray(sol.value.as_matrix()), _svd_solution(u, v)) < 1e-9)


def test_a_nan_problem_changes_nothing_else(reference):
    u, v, data, clean = reference
    u_bad = u.copy()
    u_bad[2, 1, 0] = np.nan
    sol = _solve(_data(u_bad, v), devices=_one_device())
    assert sol.result._value[2] == optx.RESULTS.nonfinite._value
    others = np.arange(BATCH) != 2
    assert bool(jnp.all((sol.result == optx.RESULTS.successful)[others]))
    # Same batch shape, so the same program: the other problems are bitwise unchanged.
    np.testing.assert_array_equal(sol.value.wxyz[others], clean.value.wxyz[others])
    np.testing.assert_array_equal(sol.stats["num_steps"][others], clean.stats["num_steps"][others])


@pytest.mark.slow
def test_chunks_give_the_same_answers(reference):
    _, _, data, whole = reference
    # 6 problems in chunks of at most 4: two balanced chunks of 3.
    chunked = _solve(data, devices=_one_device(), chunk_size=4)
    np.testing.assert_array_equal(chunked.result._value, whole.result._value)
    np.testing.assert_allclose(chunked.value.wxyz, whole.value.wxyz, rtol=0, atol=ACROSS_SHAPES)
    # Each chunk is exactly the solve of its own three problems.
    for rows in (slice(0, 3), slice(3, 6)):
        alone = _solve(jax.tree.map(lambda x: x[rows], data), devices=_one_device())
        np.testing.assert_array_equal(chunked.value.wxyz[rows], alone.value.wxyz)
        np.testing.assert_array_equal(chunked.stats["num_steps"][rows], alone.stats["num_steps"])


@pytest.mark.slow
def test_fixed_steps_are_the_while_loop_iterates(reference):
    _, _, data, early = reference
    steps = np.asarray(early.stats["num_steps"])
    assert steps.min() < steps.max()  # problems converging at different speeds
    # One step fewer than the slowest problem needs: a scan of that many iterations.
    fixed = _solve(data, devices=_one_device(), fixed_steps=True, max_steps=int(steps.max()) - 1)
    done = steps < steps.max()
    # The problems that converged are bitwise those of the while_loop...
    np.testing.assert_array_equal(fixed.value.wxyz[done], early.value.wxyz[done])
    np.testing.assert_array_equal(fixed.stats["num_steps"][done], steps[done])
    # ...and the others say that they ran out of steps.
    np.testing.assert_array_equal(
        fixed.result._value,
        np.where(done, optx.RESULTS.successful._value, optx.RESULTS.nonlinear_max_steps_reached._value),
    )


@pytest.mark.slow
def test_product_manifold_static_args_and_gradients():
    # y = (rotation, offset t), args = (u, v, scale): f = Σ|u − R v − t|² · scale, with
    # scale a Python float shared by every problem.
    u, v = _problems(3, seed=5)
    shift = np.array([[0.5, -1.0, 2.0], [0.0, 0.0, 1.0], [-1.0, 3.0, 0.0]])
    u = u + shift[:, None, :]

    def cost(y, args):
        rotation, t = y
        uu, vv, scale = args
        return scale * jnp.sum((uu - rotation.apply(vv) - t) ** 2)

    y0 = (mj.SO3.identity((3,)), jnp.zeros((3, 3)))
    sol = mj.batch_minimise(cost, y0, (jnp.asarray(u), jnp.asarray(v), 2.0), devices=_one_device())
    # Oracle: Kabsch on the centred points.
    centred = lambda x: x - x.mean(1, keepdims=True)
    rotation = _svd_solution(centred(u), centred(v))
    assert np.all(angle_between(np.asarray(sol.value[0].as_matrix()), rotation) < 1e-9)
    t = u.mean(1) - np.einsum("nij,nj->ni", rotation, v.mean(1))
    np.testing.assert_allclose(sol.value[1], t, atol=1e-9)

    # Derivatives through the batch (the chart ImplicitAdjoint, under vmap), against
    # central finite differences of the solve itself.
    def total(uu):
        s = mj.batch_minimise(cost, y0, (uu, jnp.asarray(v), 2.0), devices=_one_device())
        return jnp.sum(s.value[1]) + jnp.sum(s.value[0].wxyz * jnp.sign(s.value[0].wxyz[:, :1]))

    gradient = jax.grad(total)(jnp.asarray(u))
    step = 1e-6
    direction = np.random.default_rng(6).standard_normal(u.shape)
    plus, minus = (total(jnp.asarray(u + s * direction)) for s in (step, -step))
    np.testing.assert_allclose(np.sum(gradient * direction), (plus - minus) / (2 * step), rtol=1e-6)


def test_inconsistent_batch_axes_are_refused():
    u, v = _problems(3)
    with pytest.raises(ValueError, match="same leading batch axis"):
        mj.batch_minimise(wahba_cost, mj.SO3.identity((4,)), _data(u, v))
    with pytest.raises(ValueError, match="chunk_size"):
        mj.batch_minimise(wahba_cost, mj.SO3.identity((3,)), _data(u, v), chunk_size=0)


_SHARDED_SCRIPT = textwrap.dedent(
    """
    import jax, jax.numpy as jnp, numpy as np, optimistix as optx
    jax.config.update("jax_enable_x64", True)
    import manifold_jax as mj
    from manifold_jax.objectives import WahbaData, wahba_cost, wahba_data
    from test_batch import ACROSS_SHAPES, _problems

    assert len(jax.devices()) == 4, jax.devices()
    one = jax.devices()[:1]
    u, v = _problems(10, seed=7)
    u[4, 0, 2] = np.nan                                   # one bad problem, on device 1
    data = jax.tree.map(jnp.asarray, wahba_data(u, v))
    solve = lambda d, **kw: mj.batch_minimise(wahba_cost, mj.SO3.identity((len(d.offset),)), d, **kw)

    # 10 problems on 4 devices: padded to 12 with copies of the last one, device k
    # solving rows 3k..3k+2. Each device's answers are bitwise the single-device
    # vmapped solve of the same three problems.
    sharded = solve(data)
    assert sharded.value.wxyz.shape == (10, 4) and sharded.result._value.shape == (10,)
    padded = jax.tree.map(lambda x: jnp.concatenate([x, x[-1:], x[-1:]]), data)
    for k in range(4):
        rows = slice(3 * k, 3 * k + 3)
        alone = solve(jax.tree.map(lambda x: x[rows], padded), devices=one)
        keep = slice(0, min(3, 10 - 3 * k))
        np.testing.assert_array_equal(sharded.value.wxyz[rows], alone.value.wxyz[keep])
        np.testing.assert_array_equal(sharded.stats["num_steps"][rows], alone.stats["num_steps"][keep])
        np.testing.assert_array_equal(sharded.result._value[rows], alone.result._value[keep])
    assert sharded.result._value[4] == optx.RESULTS.nonfinite._value
    assert np.sum(sharded.result._value == optx.RESULTS.successful._value) == 9

    # Chunks on every device (3 rows each, chunks of at most 2), and fewer problems
    # than devices (3 on 4): the same answers.
    chunked = solve(data, chunk_size=2)
    np.testing.assert_array_equal(chunked.result._value, sharded.result._value)
    np.testing.assert_allclose(chunked.value.wxyz, sharded.value.wxyz, rtol=0, atol=ACROSS_SHAPES)
    few_data = jax.tree.map(lambda x: x[:3], data)
    few = solve(few_data)
    np.testing.assert_allclose(few.value.wxyz, sharded.value.wxyz[:3], rtol=0, atol=ACROSS_SHAPES)

    # Derivatives through the sharded solve, against central finite differences.
    def total(reduced_u):
        w = solve(WahbaData(reduced_u, few_data.v, few_data.offset)).value.wxyz
        return jnp.sum(w * jnp.sign(w[:, :1]) * jnp.arange(1.0, 5.0))

    gradient = jax.grad(total)(few_data.u)
    direction = np.random.default_rng(8).standard_normal(few_data.u.shape)
    step = 1e-6
    difference = (total(few_data.u + step * direction) - total(few_data.u - step * direction)) / (2 * step)
    np.testing.assert_allclose(np.sum(gradient * direction), difference, rtol=1e-6)
    print("sharded ok")
    """
)


@pytest.mark.slow
def test_sharded_over_four_devices_equals_one_device():
    environment = dict(os.environ)
    environment["XLA_FLAGS"] = (environment.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    environment["JAX_PLATFORMS"] = "cpu"
    environment["PYTHONPATH"] = os.pathsep.join(
        filter(None, [os.path.dirname(__file__), environment.get("PYTHONPATH")])
    )
    result = subprocess.run(
        [sys.executable, "-c", _SHARDED_SCRIPT], capture_output=True, text=True, env=environment, timeout=300
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert "sharded ok" in result.stdout
