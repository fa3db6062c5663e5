"""One invariant harness for every manifold: Ceres' manifold contract, applied alike to
`SO3`, `SE3`, `S2`, `Line3`, plain arrays and pytrees (products) of them.

A manifold enters as one `LeafSpec` in `LEAF_SPECS`: how to sample it, an identity-like
base point, its chart's radius, and a numpy *geometry* — an embedding in which equal
points have equal coordinates whatever their representation (±q, the S² gauge, a
line's orientation), computed from the raw fields with scipy, never with the code
under test. A test case is one entry of `CASES`, a pytree built from leaves. Every
check in `ROUND_TRIP_CHECKS` and `DERIVATIVE_CHECKS` then runs on every case
(tests/test_manifolds.py), over batch shapes and dtypes, on points drawn by hypothesis
uniformly, near the base point, or near the base point's chart boundary.

The checks, with y a point, δ a tangent vector at it and z another point:

- `retract(y, 0) == y` and `local(y, y) == 0`;
- `local(y, retract(y, δ)) == δ` for δ generic, of norm 1e-6 per block, and with each
  rotational block at the chart's boundary, |ω| = radius − 1e-6 (π for SO3, SE3, S2;
  π/2 for unoriented lines);
- `retract(y, local(y, z)) == z` as points, for z generic, near y, near the boundary,
  and independent of y;
- `jax.vmap` of each leaf's `local` and `retract` agrees with the batched call;
- d/dδ retract(y, δ) at 0 against central finite differences;
- `retract_second_order` agrees with `retract` to second order at 0 (an O(|δ|³) gap);
- the chart is an immersion: the finite-difference Jacobian of the geometry has full
  rank `tangent_dim` (no dropped direction, GTSAM's Line3 bug);
- d/dδ local(y, retract(y, δ)) = I, at 0 and at a generic δ (NaN-free shims).
"""

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

import manifold_jax as mj
from manifold_jax._manifolds._manifold import is_point, leaf_tangent_shape, point_leaves, retract_second_order

# -- numpy oracles of geometry, from the raw fields only ------------------------------


def rotation_matrix(wxyz) -> np.ndarray:
    """The rotation matrices of quaternions (..., 4) wxyz, by scipy (which is xyzw)."""
    q = np.asarray(wxyz, np.float64)
    flat = np.roll(q.reshape(-1, 4), -1, axis=-1)
    return Rotation.from_quat(flat).as_matrix().reshape(q.shape[:-1] + (3, 3))


def line_geometry(rotation_wxyz, a, b) -> tuple[np.ndarray, np.ndarray]:
    """(direction, closest point) of the lines ⟨R ẑ, R(a x̂ + b ŷ)⟩ (eq. 12)."""
    matrix = rotation_matrix(rotation_wxyz)
    offsets = np.stack([np.asarray(a, np.float64), np.asarray(b, np.float64), np.zeros(np.shape(a))], axis=-1)
    return matrix[..., :, 2], np.einsum("...ij,...j->...i", matrix, offsets)


def _so3_geometry(x: mj.SO3) -> np.ndarray:
    matrix = rotation_matrix(x.wxyz)
    return matrix.reshape(matrix.shape[:-2] + (9,))


def _se3_geometry(x: mj.SE3) -> np.ndarray:
    return np.concatenate([_so3_geometry(x.rotation), np.asarray(x.translation, np.float64)], axis=-1)


def _s2_geometry(x: mj.S2) -> np.ndarray:
    return rotation_matrix(x.rotation.wxyz)[..., :, 2]


def _line_geometry(x: mj.Line3) -> np.ndarray:
    # v vᵀ forgets the orientation (lines are unoriented); the closest point does too.
    direction, point = line_geometry(x.rotation.wxyz, x.a, x.b)
    outer = direction[..., :, None] * direction[..., None, :]
    return np.concatenate([outer.reshape(outer.shape[:-2] + (9,)), point], axis=-1)


# -- the compiled chart maps -------------------------------------------------------------


def _jit(fn):
    # XLA's backend optimisations off: they double the compile time of these small test
    # programs, which run in milliseconds either way.
    return jax.jit(fn, compiler_options={"xla_backend_optimization_level": 0})


# The chart maps on rows of inputs: every check below evaluates retract and local
# through these, so that each compiles once per case, batch shape and dtype (about a
# second each on two cores), and the hypothesis examples after the first run compiled
# code.
_retract_rows = _jit(jax.vmap(mj.retract, in_axes=(None, 0)))
_local_rows = _jit(jax.vmap(mj.local, in_axes=(None, 0)))


# -- samplers -------------------------------------------------------------------------


def _unit_quaternions(rng: np.random.Generator, shape, dtype) -> jnp.ndarray:
    q = rng.normal(size=tuple(shape) + (4,))
    return jnp.asarray(q / np.linalg.norm(q, axis=-1, keepdims=True), dtype)


def _normal(rng, shape, dtype) -> jnp.ndarray:
    return jnp.asarray(rng.normal(size=shape), dtype)


def _identity_quaternions(shape, dtype) -> jax.Array:
    # Built in numpy, not by mj.SO3.identity: an eager JAX op would compile once per
    # shape. jnp.asarray only transfers it (no compilation), and the point's fields are
    # then JAX arrays, as their annotations (Float[Array, ...]) require.
    return jnp.asarray(np.broadcast_to(np.asarray([1, 0, 0, 0], dtype), tuple(shape) + (4,)))


@dataclasses.dataclass(frozen=True)
class LeafSpec:
    """What the harness needs to know about one manifold.

    - `sample(rng, batch_shape, dtype)`: uniform (Haar / normal) points.
    - `base(batch_shape, dtype)`: an identity-like point, the centre of the near-identity
      and near-boundary samples.
    - `geometry(point)`: a numpy embedding, equal exactly for equal points.
    - `rotation_dims`: the length of the tangent's leading rotational block (0: none).
    - `radius`: where the chart stops being one-to-one, in |ω| of that block.
    - `point_cut_locus`: whether the chart's boundary collapses to a point (the S²
      antipode), where `local`'s direction is ill-conditioned, by 1/(radius − |ω|).
    """

    sample: Callable
    base: Callable
    geometry: Callable[..., np.ndarray]
    rotation_dims: int
    radius: float = math.pi
    point_cut_locus: bool = False


LEAF_SPECS: dict[type, LeafSpec] = {
    mj.SO3: LeafSpec(
        sample=lambda rng, shape, dtype: mj.SO3(_unit_quaternions(rng, shape, dtype)),
        base=lambda shape, dtype: mj.SO3(_identity_quaternions(shape, dtype)),
        geometry=_so3_geometry,
        rotation_dims=3,
    ),
    mj.SE3: LeafSpec(
        sample=lambda rng, shape, dtype: mj.SE3(
            mj.SO3(_unit_quaternions(rng, shape, dtype)), _normal(rng, tuple(shape) + (3,), dtype)
        ),
        base=lambda shape, dtype: mj.SE3(
            mj.SO3(_identity_quaternions(shape, dtype)), np.zeros(tuple(shape) + (3,), dtype)
        ),
        geometry=_se3_geometry,
        rotation_dims=3,
    ),
    mj.S2: LeafSpec(
        sample=lambda rng, shape, dtype: mj.S2(mj.SO3(_unit_quaternions(rng, shape, dtype))),
        base=lambda shape, dtype: mj.S2(mj.SO3(_identity_quaternions(shape, dtype))),
        geometry=_s2_geometry,
        rotation_dims=2,
        point_cut_locus=True,
    ),
    mj.Line3: LeafSpec(
        sample=lambda rng, shape, dtype: mj.Line3(
            mj.SO3(_unit_quaternions(rng, shape, dtype)), _normal(rng, shape, dtype), _normal(rng, shape, dtype)
        ),
        base=lambda shape, dtype: mj.Line3(
            mj.SO3(_identity_quaternions(shape, dtype)), np.zeros(shape, dtype), np.zeros(shape, dtype)
        ),
        geometry=_line_geometry,
        rotation_dims=2,
        # Unoriented: the nearer orientation is always within a quarter turn.
        radius=math.pi / 2,
    ),
}

# Plain arrays are Euclidean: geometry is the array, no rotational block.
ARRAY_SPEC = LeafSpec(
    sample=_normal,
    base=lambda shape, dtype: jnp.asarray(np.zeros(shape, dtype)),
    geometry=lambda x: np.asarray(x, np.float64),
    rotation_dims=0,
)


def _spec(leaf) -> LeafSpec:
    return LEAF_SPECS[type(leaf)] if is_point(leaf) else ARRAY_SPEC


# A case is a pytree of leaf kinds; `"array", k` is an array of shape batch + (k,).
CASES: dict[str, Callable] = {
    "SO3": lambda leaf: leaf(mj.SO3),
    "SE3": lambda leaf: leaf(mj.SE3),
    "S2": lambda leaf: leaf(mj.S2),
    "Line3": lambda leaf: leaf(mj.Line3),
    "(SO3, array)": lambda leaf: (leaf(mj.SO3), leaf("array", 2)),
    "[SE3, SE3, array]": lambda leaf: [leaf(mj.SE3), leaf(mj.SE3), leaf("array", 3)],
    "{line, direction, scale}": lambda leaf: {
        "line": leaf(mj.Line3),
        "direction": leaf(mj.S2),
        "scale": leaf("array", 1),
    },
}
BATCH_SHAPES = [(), (5,), (2, 3)]
DTYPES = [jnp.float32, jnp.float64]
LEAF_CASES = ["SO3", "SE3", "S2", "Line3"]
# Each (case, batch shape, dtype) costs a compilation (about a second on two cores), so
# not every combination runs: float64 at every batch shape for the leaf manifolds, and
# at no and two batch axes for products (one batch axis adds nothing to their
# flattening); float32, whose Taylor thresholds and tolerances differ but not its
# shape handling, at two batch axes.
ROUND_TRIP_COMBINATIONS = [
    (case, shape, jnp.float64) for case in CASES for shape in BATCH_SHAPES if case in LEAF_CASES or shape != (5,)
] + [(case, (2, 3), jnp.float32) for case in CASES]
# The derivative checks compile the largest programs: they run at two batch axes, over
# the leaf manifolds and one mixed product (a product's chart derivatives are its
# leaves', assembled by the code the round trips test at every shape), in both dtypes.
DERIVATIVE_CASES = LEAF_CASES + ["{line, direction, scale}"]
DERIVATIVE_BATCH_SHAPE = (2, 3)
POINT_MODES = ["uniform", "near_identity", "near_boundary"]
TANGENT_MODES = ("generic", "small", "boundary")


def boundary_margin(leaf, dtype) -> float:
    """How far inside the chart's boundary the `boundary` tangents lie: 1e-6, or, where
    the boundary is a point and float32 cannot resolve 1e-6 there, 1e-3."""
    if _spec(leaf).point_cut_locus and jnp.finfo(dtype).bits < 64:
        return 1e-3
    return 1e-6


def sample_tangent(y, rng: np.random.Generator, mode: str) -> np.ndarray:
    """A flat tangent vector at `y` (`jax.tree.leaves` order).

    `generic`: rotational blocks uniform in direction, norm uniform in [0, 0.95 radius),
    the rest normal; `small`: every block rescaled to norm 1e-6; `boundary`: rotational
    blocks at norm radius − margin, the rest normal.
    """
    pieces = []
    for leaf in point_leaves(y):
        spec, dtype = _spec(leaf), jnp.result_type(*jax.tree.leaves(leaf))
        shape = leaf_tangent_shape(leaf)
        tangent = rng.normal(size=shape)
        k = spec.rotation_dims
        if k:
            rotational = tangent[..., :k] / np.linalg.norm(tangent[..., :k], axis=-1, keepdims=True)
            norm = {
                "generic": rng.uniform(0, 0.95 * spec.radius, size=shape[:-1] + (1,)),
                "small": 1e-6,
                "boundary": spec.radius - boundary_margin(leaf, dtype),
            }[mode]
            tangent[..., :k] = rotational * norm
        if mode == "small" and shape[-1] > k:
            euclidean = tangent[..., k:]  # a view: arrays in CASES have a trailing axis
            euclidean *= 1e-6 / np.linalg.norm(euclidean, axis=-1, keepdims=True)
        pieces.append(tangent.reshape(-1).astype(dtype))
    return np.concatenate(pieces)


def make_point(case: str, rng: np.random.Generator, shape, dtype, mode: str = "uniform"):
    """A point of `case` with batch `shape`: uniform, or the base point retracted by a
    `small` (near_identity) or `boundary` (near_boundary) tangent."""

    def leaf(kind, k=None):
        spec = ARRAY_SPEC if kind == "array" else LEAF_SPECS[kind]
        leaf_shape = tuple(shape) + ((k,) if k is not None else ())
        return spec.sample(rng, leaf_shape, dtype) if mode == "uniform" else spec.base(leaf_shape, dtype)

    y = CASES[case](leaf)
    if mode == "uniform":
        return y
    row = {"near_identity": 2, "near_boundary": 3}[mode]
    return _row(_retract_rows(y, tangent_rows(y, rng)), row)


def tangent_rows(y, rng: np.random.Generator) -> np.ndarray:
    """The four tangents the round trips use, as rows: 0, generic, small, boundary."""
    return np.stack([_zeros(y)] + [sample_tangent(y, rng, mode) for mode in TANGENT_MODES])


# Rows are picked and stacked in numpy: eager JAX indexing would compile per shape. The
# results go back to JAX arrays by jnp.asarray (a transfer, not a compilation), so that
# points hold the JAX arrays their fields are annotated with.
def _row(points, i):
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)[i]), points)


def _stack(*points):
    return jax.tree.map(lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in xs])), *points)


# -- comparisons ----------------------------------------------------------------------


def geometry(y) -> np.ndarray:
    """The concatenated numpy geometry of every leaf of `y`, flattened."""
    return stacked_geometry(y, 1)[0]


def stacked_geometry(ys, n: int) -> np.ndarray:
    """The geometry of `n` points stacked on a leading axis: shape (n, size)."""
    return np.concatenate([_spec(leaf).geometry(leaf).reshape(n, -1) for leaf in point_leaves(ys)], axis=1)


def rounding(dtype) -> float:
    """The allowance for rounding: 100 ulps of the dtype, as errors compound through a
    quaternion product, a logarithm and the geometry (measured: at most ~12 ulps on
    values, ~40 on the Jacobians of the round trip)."""
    return 100 * float(jnp.finfo(dtype).eps)


def assert_same_point(y, z, dtype, atol: float | None = None) -> None:
    """y and z are the same point of the manifold (up to representation)."""
    atol = rounding(dtype) if atol is None else atol
    np.testing.assert_allclose(geometry(y), geometry(z), atol=atol, rtol=atol)


def _raw(y) -> jnp.ndarray:
    """Every array in the representation of `y`, flattened and concatenated."""
    return jnp.concatenate([jnp.ravel(x) for x in jax.tree.leaves(y)])


def _zeros(y) -> np.ndarray:
    return np.zeros((mj.tangent_dim(y),), jnp.result_type(*jax.tree.leaves(y)))


def _tangent_tolerance(y, tangent: jnp.ndarray, mode: str, dtype) -> np.ndarray:
    """Per-component tolerance on `local(y, retract(y, δ)) == δ`: rounding, times the
    condition number 1/(radius − |ω|) for rotational blocks near a point-like cut locus
    (S²'s antipode). There the twist that separates the gauges of y and retract(y, δ) —
    and with it the direction of ω — is fixed only by the quaternion components w, z of
    R0ᵀR1, of size (radius − |ω|)/2 (measured: errors ≈ 2.5 eps/(radius − |ω|))."""
    pieces = []
    for leaf in point_leaves(y):
        spec = _spec(leaf)
        condition = 1.0
        if mode == "boundary" and spec.point_cut_locus:
            condition = 1.0 / boundary_margin(leaf, dtype)
        size = math.prod(leaf_tangent_shape(leaf))
        pieces.append(np.full(size, rounding(dtype) * condition))
    return np.concatenate(pieces) * (1 + np.abs(np.asarray(tangent)))


# -- the invariants -------------------------------------------------------------------


def _resample(y, rng, dtype):
    """A fresh uniform point with the structure, batch shapes and dtype of `y`."""
    leaves, treedef = jax.tree.flatten(y, is_leaf=is_point)
    fresh = [_spec(leaf).sample(rng, leaf.batch_shape if is_point(leaf) else jnp.shape(leaf), dtype) for leaf in leaves]
    return jax.tree.unflatten(treedef, fresh)


@_jit
def _leaf_vmap(leaf, other, tangent):
    """(vmapped local, batched local, vmapped retract, batched retract) of one leaf."""
    return (
        jax.vmap(lambda a, b: a.local(b))(leaf, other),
        leaf.local(other),
        jax.vmap(lambda a, t: a.retract(t))(leaf, tangent),
        leaf.retract(tangent),
    )


def round_trips(y, rng, dtype) -> dict:
    """retract and local on fresh random inputs: `points` = retract(y, δ) and
    `local_retract` = local(y, retract(y, δ)) for the rows δ of `tangents` (0, generic,
    small, boundary); `local_self` = local(y, y); `retract_local` = retract(y, local(y,
    target)) for the rows of `targets` (the generic, small and boundary points, and an
    independent uniform point); and `vmap`, per batched leaf, `_leaf_vmap`."""
    tangents = tangent_rows(y, rng)
    points = _retract_rows(y, tangents)
    targets = _stack(*[_row(points, i) for i in (1, 2, 3)], _resample(y, rng, dtype))
    local = np.asarray(_local_rows(y, _stack(y, *[_row(points, i) for i in range(4)], _row(targets, 3))))
    batched = [
        (leaf, other)
        for leaf, other in zip(point_leaves(y), point_leaves(_resample(y, rng, dtype)))
        if is_point(leaf) and leaf.batch_shape
    ]
    return {
        "tangents": tangents,
        "points": points,
        "local_self": local[0],
        "local_retract": local[1:5],
        "targets": targets,
        "retract_local": _retract_rows(y, local[2:6]),
        "vmap": [
            _leaf_vmap(leaf, other, (rng.normal(size=leaf_tangent_shape(leaf)) * 0.5).astype(dtype))
            for leaf, other in batched
        ],
    }


def check_retract_zero(y, rng, dtype, out) -> None:
    """retract(y, 0) == y."""
    assert_same_point(_row(out["points"], 0), y, dtype)


def check_local_self(y, rng, dtype, out) -> None:
    """local(y, y) == 0."""
    np.testing.assert_allclose(out["local_self"], 0, atol=rounding(dtype))


def check_local_retract(y, rng, dtype, out) -> None:
    """local(y, retract(y, δ)) == δ for δ = 0, generic, small and at the boundary."""
    for i, mode in enumerate(("zero",) + TANGENT_MODES):
        tangent, recovered = out["tangents"][i], out["local_retract"][i]
        assert recovered.dtype == dtype
        error = np.abs(np.asarray(recovered, np.float64) - np.asarray(tangent, np.float64))
        tolerance = _tangent_tolerance(y, tangent, mode, dtype)
        assert np.all(error <= tolerance), (mode, error.max(), (error / tolerance).max())


def check_retract_local(y, rng, dtype, out) -> None:
    """retract(y, local(y, z)) == z as points: z generic, near y, near y's chart
    boundary, and independent of y."""
    for i in range(4):
        assert_same_point(_row(out["retract_local"], i), _row(out["targets"], i), dtype)


def check_vmap(y, rng, dtype, out) -> None:
    """For batched points, vmap of the per-point local and retract over the first batch
    axis agrees with the batched call."""
    for vmapped_local, local, vmapped_retract, retracted in out["vmap"]:
        np.testing.assert_allclose(vmapped_local, local, atol=rounding(dtype))
        assert_same_point(vmapped_retract, retracted, dtype)


ROUND_TRIP_CHECKS: dict[str, Callable] = {
    "retract_zero": check_retract_zero,
    "local_self": check_local_self,
    "local_retract": check_local_retract,
    "retract_local": check_retract_local,
    "vmap": check_vmap,
}


def _fd_step(dtype) -> float:
    # Central differences: truncation O(h²) and rounding O(eps/h) balance at eps^⅓.
    return float(jnp.finfo(dtype).eps) ** (1 / 3)


def _second_order_step(dtype) -> float:
    # Large enough that a second-order discrepancy (~s²) would dwarf the bound s³ and
    # rounding (~eps), small enough that s³ is a tight bound.
    return 1e-2 if jnp.finfo(dtype).bits >= 64 else 3e-2


@_jit
def _chart_rows(y, tangents):
    """The representation of retract(y, δ) and of retract_second_order(y, δ), rows."""
    exact = jax.vmap(lambda t: _raw(mj.retract(y, t)))(tangents)
    return exact, jax.vmap(lambda t: _raw(retract_second_order(y, t)))(tangents)


@_jit
def _derivatives(y, tangents):
    """The Jacobian of the representation of retract(y, δ) at δ = 0, and that of
    δ ↦ local(y, retract(y, δ)) at the rows of `tangents`."""
    zeros = jnp.zeros_like(tangents[0])
    jacobian = jax.jacfwd(lambda t: _raw(mj.retract(y, t)))(zeros)
    return jacobian, jax.vmap(jax.jacfwd(lambda t: mj.local(y, mj.retract(y, t))))(tangents)


def derivatives(y, rng, dtype) -> dict:
    """Run `_chart_rows` and `_derivatives` on fresh inputs: `fd_rows` = retract at ±h
    times the basis vectors, `second_order_rows` at s times random unit vectors."""
    n = mj.tangent_dim(y)
    basis = np.eye(n) * _fd_step(dtype)
    directions = rng.normal(size=(4, n))
    directions *= _second_order_step(dtype) / np.linalg.norm(directions, axis=-1, keepdims=True)
    exact, cheap = _chart_rows(y, np.concatenate([basis, -basis, directions]).astype(dtype))
    jacobian, roundtrip_jacobians = _derivatives(y, np.stack([_zeros(y), sample_tangent(y, rng, "generic")]))
    exact, cheap = np.asarray(exact, np.float64), np.asarray(cheap, np.float64)
    return {
        "plus": exact[:n],
        "minus": exact[n : 2 * n],
        "exact": exact[2 * n :],
        "cheap": cheap[2 * n :],
        "jacobian": np.asarray(jacobian, np.float64),
        "roundtrip_jacobians": np.asarray(roundtrip_jacobians, np.float64),
    }


def check_retract_jacobian(y, rng, dtype, out) -> None:
    """The autodiff Jacobian of the representation of retract(y, δ) at δ = 0 against
    central finite differences (error O(eps^⅔))."""
    finite_differences = ((out["plus"] - out["minus"]) / (2 * _fd_step(dtype))).T
    np.testing.assert_allclose(out["jacobian"], finite_differences, atol=10 * float(jnp.finfo(dtype).eps) ** (2 / 3))


def check_second_order(y, rng, dtype, out) -> None:
    """retract_second_order agrees with retract to second order at 0: at |δ| = s the
    two representations differ by O(s³) (for a rotation, s³/48 from sin and cos)."""
    s = _second_order_step(dtype)
    np.testing.assert_allclose(out["cheap"], out["exact"], atol=s**3 + rounding(dtype))


def check_immersion(y, rng, dtype, out) -> None:
    """The finite-difference Jacobian of the (numpy) geometry of retract(y, δ) at 0 has
    rank tangent_dim(y): every chart direction moves the point."""
    y64 = jax.tree.map(lambda x: jnp.asarray(np.asarray(x, np.float64)), y)
    n = mj.tangent_dim(y)
    step = _fd_step(jnp.float64)
    basis = np.eye(n) * step
    plus, minus = (stacked_geometry(_retract_rows(y64, sign * basis), n) for sign in (1, -1))
    singular_values = np.linalg.svd((plus - minus) / (2 * step), compute_uv=False)
    assert singular_values[-1] > 1e-3 * singular_values[0], singular_values


def check_local_jacobian(y, rng, dtype, out) -> None:
    """d/dδ local(y, retract(y, δ)) = I at δ = 0 and at a generic δ: the chart's
    inverse is differentiable, NaN-free, through every branch."""
    eye = np.eye(mj.tangent_dim(y))
    np.testing.assert_allclose(out["roundtrip_jacobians"][0], eye, atol=rounding(dtype))
    # Away from 0 the composed maps have condition ~ θ/sin θ: a few times more rounding.
    np.testing.assert_allclose(out["roundtrip_jacobians"][1], eye, atol=4 * rounding(dtype))


DERIVATIVE_CHECKS: dict[str, Callable] = {
    "retract_jacobian": check_retract_jacobian,
    "second_order": check_second_order,
    "immersion": check_immersion,
    "local_jacobian": check_local_jacobian,
}
