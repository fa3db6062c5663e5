"""The compression never changes an objective, and its analysis is never paid for
nothing (`_compress.decide`, `mj.minimise`'s default `compress=None`).

Oracles: the objective as written (its value and its gradient by `jax.grad`, which
honours custom derivative rules) at arbitrary, non-unit points, and the plain solve
(`compress=False`). The hypothesis search composes objectives from the pieces that
broke the compression before: fill-mode gathers, custom derivative rules, products of
squares, size-1 broadcasting, `jnp.kron`, cross products, reshapes.
"""

import subprocess
import sys
import textwrap
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from hypothesis import given, settings, strategies as st
from jax.extend.core import Primitive

import manifold_jax as mj
from manifold_jax._solver import _compress

N = 6  # points in the data of the composed objectives


@jax.custom_jvp
def _square_with_its_own_rule(x):
    return x**2


@_square_with_its_own_rule.defjvp
def _square_rule(primals, tangents):  # a rule that is *not* the body's derivative
    (x,), (t,) = primals, tangents
    return x**2, 3.0 * x * t


# Pieces: x-dependent arrays of the point r (an SO3) and the data (v, w, idx).
_BASES = {
    "quaternion": lambda r, v, w, idx: r.wxyz,
    "matrix": lambda r, v, w, idx: r.as_matrix(),
    "moved": lambda r, v, w, idx: r.apply(v),
    "moved_by_matmul": lambda r, v, w, idx: v @ r.as_matrix().T,
    "weighted_quaternion": lambda r, v, w, idx: r.wxyz * w[:4, None],  # size-1 broadcasting
}
_MAPS = {
    "square": lambda x, v, w, idx: x**2,
    "self_product": lambda x, v, w, idx: x * x,
    "product_of_squares": lambda x, v, w, idx: x.ravel()[0] ** 2 * x.ravel()[-1] ** 2,
    "row_sum": lambda x, v, w, idx: jnp.sum(x, axis=-1),
    "flatten": lambda x, v, w, idx: x.reshape(-1),
    "kron": lambda x, v, w, idx: jnp.kron(x.ravel()[:2], x.ravel()[-3:]),
    "cross": lambda x, v, w, idx: jnp.cross(x.reshape(-1)[:3], x.reshape(-1)[-3:]),
    "gather_fill": lambda x, v, w, idx: x.reshape(-1).at[idx].get(mode="fill", fill_value=0.5),
    "gather_clip": lambda x, v, w, idx: x.reshape(-1).at[idx].get(mode="clip"),
    "custom_jvp": lambda x, v, w, idx: _square_with_its_own_rule(x),
    "checkpoint": lambda x, v, w, idx: jax.checkpoint(lambda y: y * 2.0 + 1.0)(x),
    "shifted": lambda x, v, w, idx: x - 0.25,
    "scaled_by_data": lambda x, v, w, idx: x * w[: x.shape[-1]] if x.ndim else x * w[0],
    "sine": lambda x, v, w, idx: jnp.sin(x),  # not a polynomial
}


def composed(base: str, maps: tuple[str, ...]):
    def fn(r, data):
        v, w, idx = data
        x = _BASES[base](r, v, w, idx)
        for name in maps:
            x = _MAPS[name](x, v, w, idx)
        return jnp.sum(x)

    return fn


def data_of(seed):
    rng = np.random.default_rng(seed)
    v = jnp.asarray(rng.normal(size=(N, 3)))
    w = jnp.asarray(rng.uniform(0.5, 2.0, size=N))
    idx = jnp.asarray([0, 2, 40, -50, 3])  # two out of bounds: filled, or clipped
    return v, w, idx


def leaves_objective(fn, data):
    """x ↦ fn(SO3 with raw (non-unit) quaternion x, data): the polynomial identity holds
    on all of R⁴, not only on unit quaternions."""
    return lambda x: fn(mj.SO3(x), data)


@pytest.mark.slow
@settings(max_examples=60)
@given(
    base=st.sampled_from(sorted(_BASES)),
    maps=st.lists(st.sampled_from(sorted(_MAPS)), min_size=0, max_size=3).map(tuple),
    seed=st.integers(0, 2**16),
)
def test_compression_keeps_the_objective_it_compresses(base, maps, seed):
    fn = composed(base, maps)
    data = data_of(seed)
    y0 = mj.SO3.random(jax.random.key(seed), dtype=jnp.float64)
    try:
        jax.eval_shape(fn, y0, data)
    except (TypeError, ValueError, IndexError):
        return  # a composition that is not a valid JAX program (shapes that do not fit)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # an interpreter defect warns: none may be left
        found = _compress.compress(fn, y0, data, 3, force=True)
    if found is None:
        return  # refused: the objective is solved as written
    compressed_fn, compressed_args = found
    plain = leaves_objective(fn, data)
    compressed = leaves_objective(compressed_fn, compressed_args)
    rng = np.random.default_rng(seed + 1)
    for _ in range(3):
        x = jnp.asarray(rng.normal(size=4)) * rng.uniform(0.3, 2.0)
        value, grad = jax.value_and_grad(plain)(x)
        value_c, grad_c = jax.value_and_grad(compressed)(x)
        scale = 1.0 + abs(float(value)) + float(jnp.max(jnp.abs(grad)))
        np.testing.assert_allclose(float(value_c), float(value), atol=1e-9 * scale)
        np.testing.assert_allclose(np.asarray(grad_c), np.asarray(grad), atol=1e-9 * scale)


@pytest.mark.slow
def test_the_reproducers_of_the_hostile_search_solve_as_written():
    """Each reproducer: the default solve equals the plain one, `successful` or not alike,
    and reports the objective's own value at its solution."""
    v, w, idx = data_of(0)
    u = mj.SO3.exp(jnp.array([0.3, -0.2, 0.5])).apply(v)

    def fill_gather(r, data):  # was: treated as linear, 1.43° off and `successful`
        u, v = data
        e = (u - r.apply(v)).reshape(-1)
        return jnp.sum(e**2) + jnp.sum(e.at[jnp.array([1, 99])].get(mode="fill", fill_value=0.3) ** 2)

    def custom_rule(r, data):  # was: the custom_jvp rule ignored
        u, v = data
        return jnp.sum(_square_with_its_own_rule(u - r.apply(v)))

    def product_of_squares(r, data):  # was: TypeError with an internal type
        u, v = data
        q = r.wxyz
        return jnp.sum((u - r.apply(v)) ** 2) + q[0] ** 2 * q[1] ** 2

    def broadcast_then_reshape(r, data):  # was: a crash in the size-1 broadcasting rule
        u, v = data
        return jnp.sum((u - r.apply(v)) ** 2) + jnp.sum((r.wxyz * v[:4, :1]).reshape(-1) ** 2)

    for fn in (fill_gather, custom_rule, product_of_squares, broadcast_then_reshape):
        y0 = mj.SO3.identity(dtype=jnp.float64)
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            default = mj.minimise(fn, y0, (u, v), throw=False)
        plain = mj.minimise(fn, y0, (u, v), throw=False, compress=False)
        assert default.result == plain.result, fn.__name__
        np.testing.assert_allclose(np.abs(default.value.wxyz @ plain.value.wxyz), 1.0, atol=1e-10)
        np.testing.assert_allclose(float(default.stats["value"]), float(fn(default.value, (u, v))), rtol=1e-12)


def direct_wahba(r, data):
    u, v = data
    return jnp.sum((u - r.apply(v)) ** 2)


def wahba_data(n, seed=0, dtype=jnp.float64):
    rng = np.random.default_rng(seed)
    v = rng.normal(size=(n, 3))
    u = np.asarray(mj.SO3.exp(jnp.asarray(rng.normal(size=3))).apply(jnp.asarray(v))) + 0.01 * rng.normal(size=(n, 3))
    return jnp.asarray(u, dtype), jnp.asarray(v, dtype)


def test_the_decision_is_made_once_per_objective_and_shapes(monkeypatch):
    calls = []
    interpret = _compress.polynomial_terms
    monkeypatch.setattr(_compress, "polynomial_terms", lambda *a: calls.append(1) or interpret(*a))
    monkeypatch.setattr(_compress, "_DECISIONS", {})
    data = wahba_data(500)
    y0 = mj.SO3.identity(dtype=jnp.float64)
    decided = [_compress.decide(direct_wahba, y0, data, 3) for _ in range(3)]
    assert decided == [True] * 3  # compressed at 500 points
    assert len(calls) == 1  # analysed once; the other two from the cache
    _compress.decide(direct_wahba, y0, wahba_data(501), 3)
    assert len(calls) == 2  # new shapes: a new decision


def test_graph_sized_points_are_refused_before_any_analysis(monkeypatch):
    monkeypatch.setattr(_compress, "polynomial_terms", lambda *a: pytest.fail("analysed a graph-sized point"))
    poses = mj.SE3(mj.SO3.identity((20,), dtype=jnp.float64), jnp.zeros((20, 3)))
    assert not _compress.decide(lambda y, a: jnp.sum(y.translation**2), poses, None, 120)


@pytest.mark.slow
def test_float32_is_compressed_only_when_asked():
    u, v = wahba_data(500, dtype=jnp.float32)
    y0 = mj.SO3.identity(dtype=jnp.float32)
    assert not _compress.decide(direct_wahba, y0, (u, v), 3)
    assert _compress.decide(direct_wahba, y0, (u, v), 3, force=True)
    sol = mj.minimise(direct_wahba, y0, (u, v), compress=True, throw=False)
    # Whatever the compressed value, the reported one is the objective's own.
    assert float(sol.stats["value"]) == pytest.approx(float(direct_wahba(sol.value, (u, v))), rel=1e-6)
    assert float(sol.stats["value"]) > 0


@pytest.mark.slow
def test_an_interpreter_defect_warns_once_and_solves_as_written(monkeypatch):
    def broken(*args, **kwargs):
        raise RuntimeError("a defect of a rule")

    monkeypatch.setattr(_compress, "_separable", broken)
    monkeypatch.setattr(_compress, "_DECISIONS", {})
    data = wahba_data(500, seed=3)
    y0 = mj.SO3.identity(dtype=jnp.float64)
    with pytest.warns(RuntimeWarning, match="compression analysis failed") as record:
        sol = mj.minimise(direct_wahba, y0, data)
    assert len(record) == 1
    plain = mj.minimise(direct_wahba, y0, data, compress=False)
    assert sol.result == optx.RESULTS.successful
    np.testing.assert_allclose(np.abs(sol.value.wxyz @ plain.value.wxyz), 1.0, atol=1e-12)


@pytest.mark.slow
def test_a_disagreeing_compression_is_not_successful(monkeypatch):
    """The check at the solution: a compression that changed the objective (simulated by
    perturbing its constant term) withdraws `successful` and says so with throw=True."""
    compress = _compress.compress

    def wrong(*args, **kwargs):
        found = compress(*args, **kwargs)
        if found is None:
            return None
        fn, (coefficients, x0) = found
        return fn, ({**coefficients, 0: coefficients[0] + 0.1}, x0)

    monkeypatch.setattr(_compress, "compress", wrong)
    data = wahba_data(500, seed=4)
    y0 = mj.SO3.identity(dtype=jnp.float64)
    sol = mj.minimise(direct_wahba, y0, data, compress=True, throw=False)
    assert sol.result != optx.RESULTS.successful
    assert float(sol.stats["value"]) == pytest.approx(float(direct_wahba(sol.value, data)), rel=1e-12)
    with pytest.raises(Exception, match="compressed form of the objective disagrees"):
        mj.minimise(direct_wahba, y0, data, compress=True)


def test_every_primitive_the_interpreter_names_exists_in_this_jax():
    """The interpreter reads JAX's primitives by name (an internal of JAX, pinned below its
    next minor version in pyproject.toml): a name JAX renamed would silently leave its
    rule unused. Every name in the tables must be a primitive of the installed JAX."""
    names = set()
    for module in list(sys.modules.values()):
        if getattr(module, "__name__", "").startswith("jax"):
            for value in list(vars(module).values()):
                if isinstance(value, Primitive):
                    names.add(value.name)
    used = set(_compress._LINEAR) | set(_compress._BILINEAR) | set(_compress._CALLS) | {"integer_pow", "square"}
    missing = used - names
    assert not missing, f"JAX {jax.__version__} has no primitive named {sorted(missing)}: update _compress.py"


@pytest.mark.slow
def test_a_200_pose_graph_outside_jit_stays_small():
    """The README's pose-graph route, eagerly, in a process of its own: its peak memory
    is that of the solve, not of an analysis (which a graph-sized point never enters)."""
    script = textwrap.dedent(
        """
        import jax, jax.numpy as jnp, numpy as np
        jax.config.update("jax_enable_x64", True)
        import manifold_jax as mj
        from manifold_jax.objectives import PoseGraph, pose_graph_cost, pose_graph_initialisation
        k = 200
        rng = np.random.default_rng(0)
        i = np.concatenate([np.arange(k - 1), rng.integers(0, k, k)])
        j = np.concatenate([np.arange(1, k), (rng.integers(0, k, k))])
        j[k - 1:] = np.where(j[k - 1:] == i[k - 1:], (j[k - 1:] + 1) % k, j[k - 1:])
        rotations = mj.SO3.random(jax.random.key(0), (k,), dtype=jnp.float64)
        t = jnp.asarray(rng.normal(size=(k, 3)))
        ri, rj = mj.SO3(rotations.wxyz[i]), mj.SO3(rotations.wxyz[j])
        graph = PoseGraph(i, j, mj.SE3(ri.inverse() @ rj, ri.inverse().apply(t[j] - t[i])), None, num_nodes=k)
        sol = mj.minimise(pose_graph_cost, pose_graph_initialisation(graph), graph, max_steps=2, throw=False)
        jax.block_until_ready(sol.value)
        # This process's own peak (VmHWM): getrusage's ru_maxrss keeps the parent's
        # high-water mark across the fork and exec that started it (a large pytest).
        with open("/proc/self/status") as status:
            print(next(line.split()[1] for line in status if line.startswith("VmHWM")))
        """
    )
    from conftest import USER_ENVIRONMENT

    out = subprocess.run(
        [sys.executable, "-c", script], env=USER_ENVIRONMENT, capture_output=True, text=True, timeout=600, check=True
    )
    peak_kib = int(out.stdout.split()[-1])
    assert peak_kib < 1.5 * 2**20, f"peak RSS {peak_kib / 2**20:.2f} GiB"
