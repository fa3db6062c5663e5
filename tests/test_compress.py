"""The compressed path of `mj.minimise` for polynomial objectives (`_compress.py`).

Oracles: the plain path (`compress=False`), the SVD closed form of Wahba's problem,
the objective itself evaluated at arbitrary (non-unit) points, and finite differences.
"""

import math

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from hypothesis import given, settings, strategies as st
from wahba import angle_between, wahba_closed_form, wahba_problems

import manifold_jax as mj
from manifold_jax._solver import _compress


def direct(r, data):
    u, v = data
    return jnp.sum((u - r.apply(v)) ** 2)


def weighted(r, data):
    u, v, w = data
    return jnp.sum(w * jnp.sum((u - r.apply(v)) ** 2, axis=-1))


def eq5(r, data):
    u, v = data
    return jnp.sum(jnp.sum(u * r.apply(v), axis=-1) ** 2)


def geman_mcclure(r, data):
    u, v = data
    squared = jnp.sum((u - r.apply(v)) ** 2, axis=-1)
    return jnp.sum(squared / (1.0 + squared))


def robust_sqrt(r, data):
    u, v = data
    return jnp.sum(jnp.sqrt(1e-6 + jnp.sum((u - r.apply(v)) ** 2, axis=-1)))


def problem(n, seed=0, weights=False) -> tuple[jax.Array, ...]:
    u, v, w = wahba_problems(1, n, seed=seed)
    data = (jnp.asarray(u[0]), jnp.asarray(v[0]))
    return data + ((jnp.asarray(w[0]),) if weights else ())


def solve(fn, data, compress, y0=None, **kwargs):
    y0 = mj.SO3.identity(dtype=jnp.float64) if y0 is None else y0
    return mj.minimise(fn, y0, data, compress=compress, **kwargs)


# -- the degree analysis --------------------------------------------------------------


@pytest.mark.parametrize(
    "fn, expected",
    [
        (lambda y, a: jnp.sum(a * y), 1),
        (lambda y, a: jnp.sum(y**2) + a[0], 2),
        (lambda y, a: y[0] * y[1] * y[2] / a[1], 3),
        (lambda y, a: jnp.dot(y, y) ** 2, 4),
        (lambda y, a: a[0] + 0 * jnp.sum(a), 0),
        (lambda y, a: y[0] ** 5, math.inf),  # above the largest compressed degree
        (lambda y, a: jnp.sum(jnp.sqrt(1 + y**2)), math.inf),
        (lambda y, a: jnp.sum(a / (1 + y**2)), math.inf),  # division by x
        (lambda y, a: jnp.sum(jnp.exp(y)), math.inf),
        (lambda y, a: jnp.sum(jnp.where(y > 0, y, 0)), math.inf),  # a branch on x
        (lambda y, a: jnp.sum(jnp.abs(y)), math.inf),
        (lambda y, a: jnp.sum(jnp.where(a > 0, y, -y)), 1),  # a branch on the data only
        (lambda y, a: jnp.sum(jnp.cumsum(y) * a), 1),
    ],
)
def test_degree_of_small_functions(fn, expected):
    assert _compress.degree(fn, jnp.ones(3), jnp.arange(3.0)) == expected


def test_degree_of_point_objectives():
    data = problem(5)
    r = mj.SO3.identity(dtype=jnp.float64)
    assert _compress.degree(lambda r, a: jnp.sum(r.apply(a[1])), r, data) == 2
    assert _compress.degree(lambda r, a: jnp.sum(r.as_matrix() * a[0][:3]), r, data) == 2
    assert _compress.degree(direct, r, data) == 4
    assert _compress.degree(eq5, r, data) == 4
    assert _compress.degree(geman_mcclure, r, data) == math.inf
    assert _compress.degree(robust_sqrt, r, data) == math.inf
    line = mj.Line3.from_point_direction(jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]))
    assert _compress.degree(lambda line, a: jnp.sum(line.distance(a[0])), line, data) == math.inf


@jax.jit
def _coefficients(y0, data):
    expansion = _compress.polynomial_terms(direct, y0, data)
    assert expansion is not None  # `direct` is a polynomial in the quaternion
    terms, x0, _ = expansion
    return _compress.fold_terms(terms, 4), x0


@pytest.mark.slow
@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 2**16), scale=st.floats(0.2, 3.0))
def test_polynomial_equals_objective_off_the_sphere(seed, scale):
    """The compressed polynomial is the objective on all of R⁴, not only at unit q."""
    data = problem(7, seed=seed)
    y0 = mj.SO3.random(jax.random.key(seed), dtype=jnp.float64)
    coefficients, x0 = _coefficients(y0, data)
    for q in scale * jax.random.normal(jax.random.key(seed + 1), (2, 4), dtype=jnp.float64):
        expected = direct(mj.SO3(q), data)
        assert np.isclose(_compress.evaluate(coefficients, x0, q), expected, rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(
            jax.grad(lambda q: _compress.evaluate(coefficients, x0, q))(q),
            jax.grad(lambda q: direct(mj.SO3(q), data))(q),
            rtol=1e-10, atol=1e-10,
        )  # fmt: skip


# Ways users write the moved points R vᵢ (n × 3) and sums of squares of them: the
# interpreter keeps the data's axis out of the coefficients through each of these
# (broadcasts, cross products, slices, stacks, transposes, matrix products, weights,
# division by data, partial sums, e * e, einsum), and must still give the objective's
# polynomial.
MOVED = {
    "apply": lambda r, v: r.apply(v),
    "matrix": lambda r, v: v @ r.as_matrix().T,
    "matrix, transposed": lambda r, v: (r.as_matrix() @ v.T).T,
    "einsum": lambda r, v: jnp.einsum("ij,nj->ni", r.as_matrix(), v),
    "columns": lambda r, v: jnp.stack([r.apply(v)[:, 2], r.apply(v)[:, 0], -r.apply(v)[:, 1]], axis=-1),
    "pieces": lambda r, v: jnp.concatenate([r.apply(v)[:, :1], 2.0 * r.apply(v)[:, 1:]], axis=-1),
}
REDUCED = {
    "squares": lambda e, u, w: jnp.sum(e**2),
    "square": lambda e, u, w: jnp.sum(jnp.square(e)),
    "product": lambda e, u, w: jnp.sum(e * e),
    "einsum": lambda e, u, w: jnp.einsum("ni,ni->", e, e),
    "weighted rows": lambda e, u, w: jnp.sum(w * jnp.sum(e**2, axis=-1)),
    "divided": lambda e, u, w: jnp.sum(e**2 / (1.0 + w[:, None])),
    "eq. 5": lambda e, u, w: jnp.sum(jnp.sum(u * e, axis=-1) ** 2),
    "column sums": lambda e, u, w: jnp.sum(jnp.sum(e, axis=0) ** 2) + jnp.sum(e[:, 1] * w),
    "product of sums": lambda e, u, w: jnp.sum(e[:, 0] * w) * jnp.sum(e[:, 1]) / 10.0,
}


@pytest.mark.slow
@settings(max_examples=15, deadline=None)
@given(
    moved=st.sampled_from(sorted(MOVED)),
    reduced=st.sampled_from(sorted(REDUCED)),
    n=st.integers(1, 90),
    residual=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_polynomial_of_objectives_as_written(moved, reduced, n, residual, seed):
    """The polynomial equals the objective, value and gradient, at points off the
    sphere, for objectives written in any of the ways above."""
    rng = np.random.default_rng(seed)
    u, v = (jnp.asarray(rng.normal(size=(n, 3))) for _ in range(2))
    w = jnp.asarray(rng.uniform(0.5, 2.0, n))

    def fn(r, data):
        u, v, w = data
        e = MOVED[moved](r, v)
        return REDUCED[reduced](u - e if residual else e, u, w)

    @jax.jit  # one compilation, rather than one per eager einsum of the interpreter
    def compare(y0, data, q):
        expansion = _compress.polynomial_terms(fn, y0, data)
        assert expansion is not None
        terms, x0, _ = expansion
        coefficients = _compress.fold_terms(terms, 4)

        def polynomial(q):
            return _compress.evaluate(coefficients, x0, q)

        def objective(q):
            return fn(mj.SO3(q), data)

        return jax.vmap(jax.value_and_grad(polynomial))(q), jax.vmap(jax.value_and_grad(objective))(q)

    y0 = mj.SO3.random(jax.random.key(seed), dtype=jnp.float64)
    q = 1.5 * jax.random.normal(jax.random.key(seed + 1), (2, 4), dtype=jnp.float64)
    (value, grad), (expected, expected_grad) = compare(y0, (u, v, w), q)
    scale = 1 + np.abs(np.asarray(expected))
    assert np.all(np.abs(np.asarray(value) - np.asarray(expected)) <= 1e-11 * scale)
    np.testing.assert_allclose(grad, expected_grad, rtol=1e-9, atol=1e-10 * float(np.max(scale)))


@pytest.mark.slow
@pytest.mark.parametrize(
    "fn, weights",
    [
        (direct, False),
        (weighted, True),
        (eq5, False),
        (lambda r, d: jnp.sum((d[0] - d[1] @ r.as_matrix().T) ** 2), False),
        (lambda r, d: (lambda e: jnp.einsum("ni,ni->", e, e))(d[0] - r.apply(d[1])), False),
    ],
    ids=["direct", "weighted", "eq. 5", "matrix", "einsum"],
)
def test_one_off_work_grows_like_the_moments(fn, weights):
    """The tensors' one-off work, counted by the interpreter, grows by a few dozen
    operations per point (the products and sums of the data's moments), not by the
    hundreds to thousands of a coefficient array per data entry (mᵏ·n per degree)."""

    def work(n):
        expansion = _compress.polynomial_terms(fn, mj.SO3.identity(dtype=jnp.float64), problem(n, weights=weights))
        assert expansion is not None
        return expansion[2].poly

    per_point = (work(400) - work(200)) / 200
    assert per_point <= 120, per_point


# -- the compressed path against the plain one and the closed form ----------------------


@pytest.mark.slow
@pytest.mark.parametrize("n", [20, 500])
def test_direct_wahba_matches_plain_and_svd(n):
    data = problem(n, seed=n)
    compressed, plain = solve(direct, data, True), solve(direct, data, False)
    assert compressed.result == optx.RESULTS.successful
    svd = wahba_closed_form(np.asarray(data[0]), np.asarray(data[1]), np.ones(n))
    assert angle_between(np.asarray(compressed.value.as_matrix()), svd) < 1e-9
    assert angle_between(np.asarray(compressed.value.as_matrix()), np.asarray(plain.value.as_matrix())) < 1e-9
    np.testing.assert_allclose(compressed.stats["value"], plain.stats["value"], rtol=1e-10)
    np.testing.assert_allclose(compressed.stats["hessian"], plain.stats["hessian"], rtol=1e-8, atol=1e-8)
    assert compressed.stats["num_steps"] == plain.stats["num_steps"]


@pytest.mark.slow
def test_weighted_wahba_matches_svd():
    data = problem(30, seed=3, weights=True)
    sol = solve(weighted, data, True)
    svd = wahba_closed_form(*map(np.asarray, data))
    assert angle_between(np.asarray(sol.value.as_matrix()), svd) < 1e-9


@pytest.mark.slow
def test_eq5_maximised_matches_plain():
    u, v = problem(15, seed=4)
    start = mj.SO3.exp(jnp.array([0.3, -0.2, 0.1]))
    compressed = mj.maximise(eq5, start, (u, v), compress=True)
    plain = mj.maximise(eq5, start, (u, v), compress=False)
    assert compressed.stats["max_eigenvalue"] < 0
    assert angle_between(np.asarray(compressed.value.as_matrix()), np.asarray(plain.value.as_matrix())) < 1e-9
    np.testing.assert_allclose(compressed.stats["value"], plain.stats["value"], rtol=1e-10)


def compressible(fn, y0, args, tangent_dim) -> bool:
    """Whether the automatic choice compresses `fn` (decided at trace time; no solve)."""
    found = []
    jax.eval_shape(lambda y, a: found.append(_compress.compress(fn, y, a, tangent_dim) is not None), y0, args)
    return found[0]


def exact(fn, y0, args) -> bool:
    """Whether `compress=True` compresses `fn`: it is exact."""
    found = []
    jax.eval_shape(lambda y, a: found.append(_compress.compress(fn, y, a, 3, force=True) is not None), y0, args)
    return found[0]


@pytest.mark.slow
@pytest.mark.parametrize("point", ["se3", "product"])
def test_point_to_plane_registration(point):
    """Σ (nᵢ · (R pᵢ + t − qᵢ))² on SE(3), or on (SO3, R³): a quartic in 7 leaves."""
    rng = np.random.default_rng(11)
    truth = mj.SE3(mj.SO3.exp(jnp.array([0.2, -0.1, 0.3])), jnp.array([0.5, -0.2, 0.1]))
    p = jnp.asarray(rng.normal(size=(40, 3)))
    normals = jnp.asarray(rng.normal(size=(40, 3)))
    q = truth.apply(p) + 1e-3 * normals * jnp.asarray(rng.normal(size=(40, 1)))

    def cost(y, data):
        p, q, normals = data
        moved = y.apply(p) if point == "se3" else y[0].apply(p) + y[1]
        return jnp.sum(jnp.sum(normals * (moved - q), axis=-1) ** 2)

    y0 = mj.SE3.identity(dtype=jnp.float64) if point == "se3" else (mj.SO3.identity(dtype=jnp.float64), jnp.zeros(3))
    assert _compress.degree(cost, y0, (p, q, normals)) == 4
    # The automatic rule: the 330 coefficients of a quartic in 7 leaves cost more per
    # step than 20 points do, and less than 200 (benchmarks/NOTES.md, "the compressed path").
    assert not compressible(cost, y0, (p[:20], q[:20], normals[:20]), 6)
    many = jax.tree.map(lambda x: jnp.tile(x, (5, 1)), (p, q, normals))
    assert compressible(cost, y0, many, 6)
    if point == "product":
        return  # the same polynomial in the same 7 leaves; solved once, on SE(3), below
    compressed = mj.minimise(cost, y0, (p, q, normals), compress=True)
    plain = mj.minimise(cost, y0, (p, q, normals), compress=False)
    assert (
        angle_between(np.asarray(compressed.value.rotation.as_matrix()), np.asarray(plain.value.rotation.as_matrix()))
        < 1e-9
    )
    np.testing.assert_allclose(compressed.value.translation, plain.value.translation, atol=1e-9)
    np.testing.assert_allclose(compressed.value.translation, truth.translation, atol=1e-2)


# -- derivatives with respect to the data -----------------------------------------------


@pytest.mark.slow
def test_derivatives_match_plain_and_finite_differences():
    u, v = problem(25, seed=6)

    def fitted(u, compress):
        return solve(direct, (u, v), compress).value.log()

    jac_compressed = jax.jit(jax.jacfwd(lambda u: fitted(u, True)))(u)
    jac_plain = jax.jit(jax.jacfwd(lambda u: fitted(u, False)))(u)
    np.testing.assert_allclose(jac_compressed, jac_plain, rtol=1e-7, atol=1e-9)
    direction = jnp.asarray(np.random.default_rng(7).normal(size=u.shape))
    h = 1e-5
    shifted = jax.jit(jax.vmap(lambda s: fitted(u + s * direction, True)))(jnp.array([h, -h]))
    finite = (shifted[0] - shifted[1]) / (2 * h)
    np.testing.assert_allclose(jnp.tensordot(jac_compressed, direction, axes=2), finite, rtol=1e-6, atol=1e-8)


# -- the fallback -----------------------------------------------------------------------


@pytest.mark.slow
def test_non_polynomial_objectives_fall_back():
    data = problem(20, seed=8)
    assert not exact(geman_mcclure, mj.SO3.identity(dtype=jnp.float64), data)
    forced, plain = solve(geman_mcclure, data, True), solve(geman_mcclure, data, False)
    np.testing.assert_array_equal(forced.value.wxyz, plain.value.wxyz)
    assert forced.stats["num_steps"] == plain.stats["num_steps"]


def test_other_non_polynomial_objectives_are_not_compressed():
    """Not compressed, the solve is the plain one: the same code on the same inputs."""
    points = jnp.asarray(np.random.default_rng(9).normal(size=(30, 3)))
    line = mj.Line3.from_point_direction(jnp.zeros(3), jnp.array([0.0, 1.0, 1.0]))
    assert not exact(lambda line, x: jnp.sum(line.distance(x) ** 2), line, points)
    assert not exact(robust_sqrt, mj.SO3.identity(dtype=jnp.float64), problem(20))
    assert not exact(lambda r, d: jnp.sum((d[0] - r.apply(d[1])) ** 3), mj.SO3.identity(dtype=jnp.float64), problem(20))


@pytest.mark.slow
def test_small_objectives_are_left_alone():
    """The automatic choice keeps a three-point objective as written (it is cheaper)."""
    from manifold_jax.objectives import wahba_cost, wahba_data

    u, v = problem(20)
    data = wahba_data(u, v, jnp.ones(20))
    assert exact(wahba_cost, mj.SO3.identity(dtype=jnp.float64), data)
    assert not compressible(wahba_cost, mj.SO3.identity(dtype=jnp.float64), data, 3)
    assert compressible(direct, mj.SO3.identity(dtype=jnp.float64), (u, v), 3)


@pytest.mark.slow
def test_has_aux_is_not_compressed():
    data = problem(20)
    sol = mj.minimise(lambda r, d: (direct(r, d), r.wxyz), mj.SO3.identity(dtype=jnp.float64), data, has_aux=True)
    np.testing.assert_allclose(sol.aux, sol.value.wxyz)


# -- under jit and vmap -----------------------------------------------------------------


@pytest.mark.slow
def test_batch_under_jit_matches_plain_and_svd():
    u, v, _ = wahba_problems(6, 40, seed=10)
    u, v = jnp.asarray(u), jnp.asarray(v)
    y0 = mj.SO3.identity((6,), dtype=jnp.float64)
    run = jax.jit(lambda u, v, c: mj.batch_minimise(direct, y0, (u, v), compress=c), static_argnums=2)
    compressed, plain = run(u, v, None), run(u, v, False)
    assert bool(jnp.all(compressed.result == optx.RESULTS.successful))
    svd = wahba_closed_form(np.asarray(u), np.asarray(v), np.ones((6, 40)))
    assert np.max(angle_between(np.asarray(compressed.value.as_matrix()), svd)) < 1e-9
    assert np.max(angle_between(np.asarray(compressed.value.as_matrix()), np.asarray(plain.value.as_matrix()))) < 1e-9
