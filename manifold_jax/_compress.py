"""Objectives as users write them: exact compression of polynomial objectives.

A user writes `jnp.sum((u - r.apply(v)) ** 2)`. Every Newton step of that objective
costs O(n) derivative passes over the n points. But many objectives are polynomials
of low degree in the leaves of the point (`SO3.apply` and `as_matrix` are quadratic
in the *unnormalised* quaternion, eqs. 18–19; `SE3.apply` adds the translation):
Wahba's problem and its weighted form, eq. 5, point-to-point and point-to-plane
registration, hand–eye AX = XB, chordal rotation distances. Such an objective is, for
*every* value x of the point's leaves (unit quaternion or not),

    f(x) = Σₖ ⟨Tₖ, (x − x₀)^⊗k⟩,        k = 0 … D,

with tensors Tₖ of shape (m,)·k that depend only on the data. They are computed once,
and every evaluation afterwards costs O(mᴰ), whatever n.

**How the decision is made.** Statically, from the traced objective: the jaxpr of
x ↦ fn(y(x), args) is interpreted with every x-dependent value held as its exact
polynomial, a dict {degree k: coefficient array of shape (*value.shape, mᵏ)}
(`_Poly`); values that do not depend on x are computed as usual, from the data.
The rules are those of polynomial arithmetic (sums, products, contractions,
reshapes, slices, ...; `_LINEAR`, `_BILINEAR`); any other primitive applied to an
x-dependent value (a square root, a division *by* x, a comparison, a loop) means
"not a polynomial", and so does a degree above `_MAX_DEGREE`, and the solve falls
back to the objective as written. The decision depends on shapes and primitives
only, never on data values, so it is the same under `jit` and `vmap`.

**Why this is exact, derivatives included.** The chart derivatives are taken through
`retract_second_order`, q0 ⊗ (1 − θ²/8, ω/2), which is *not* a unit quaternion, and
the trust-region test evaluates f at normalised retractions. Both see the same
function, because the compressed objective equals the original as a polynomial on
all of R^m, not only on the unit sphere. The tensors Tₖ are ordinary JAX functions of
the data (the interpreter runs JAX operations on them), so the implicit adjoint,
which differentiates the compressed objective's chart optimality with respect to its
tensors, gives the exact derivatives of the solution with respect to the data.

**Why the expansion is at x₀ = y0.** The coefficients of a polynomial expanded far
from the solution are large, and its value near the solution is a small difference
of them (the rounding problem of the expanded Wahba cost, see `objectives.py`).
Expanding at the start point makes T₀ = f(y0) exact and keeps the cancellation to
the size of the change of f over the solve.

**When it is used.** Only where it is cheaper (`_worth_it`): the cost of computing
the tensors, counted from the interpreter's operations, must be below an estimate of
a few plain Newton steps (each a forward-over-reverse pass over the objective). Small
objectives (a three-point Wahba) are left alone.
"""

import functools as ft
import itertools as it
import math
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jex_core
from jaxtyping import PyTree

# Degrees above this are not compressed: the tensors grow as mᵏ, and the objectives
# the compression is for (squared distances of points moved by a rotation) are quartic.
_MAX_DEGREE = 4
# The largest tensor, mᴰ entries, that is worth evaluating at every step.
_MAX_TENSOR = 4096
# The cost model of `_worth_it` (in units of one elementwise operation).
_STEPS = 6
_PASSES_PER_DIRECTION = 4
# The work of one pass over the compressed polynomial, per coefficient: its monomials
# (a gather and a product each) and their derivatives. 12.4 is what the earlier
# constant, 70 coefficients + 800, came to for the quaternion's quartic (m = 4); a
# constant per solve underrated the 330-coefficient quartic of SE(3) (m = 7).
_WORK_PER_COEFFICIENT = 12.4
_POLY_WEIGHT = 0.1  # the polynomial arithmetic is mostly wide, fused or matrix-product work


class NotPolynomial(Exception):
    """Raised inside the interpreter when the objective is not a polynomial of degree
    at most `_MAX_DEGREE` in the point's leaves."""


class _Poly:
    """An x-dependent value as its exact polynomial in δ = x − x₀: `terms[k]` has shape
    (mᵏ, *shape), the coefficients of δ^⊗k flattened in the leading axis (leading, as
    vmap's batching rules place it, so that XLA moves no data to put it back)."""

    __slots__ = ("terms", "shape", "dtype")

    def __init__(self, terms: dict, shape: tuple, dtype):
        self.terms = terms
        self.shape = tuple(shape)
        self.dtype = dtype

    @property
    def degree(self) -> int:
        return max(self.terms)


class _Product:
    """The elementwise product a·b of two polynomials, not yet expanded: a sum over
    data axes of it (`reduce_sum`) is then one contraction of the two coefficient
    arrays (a matrix product over the data), instead of an expansion per element."""

    __slots__ = ("a", "b", "aval")

    def __init__(self, a: _Poly, b: _Poly, aval):
        self.a, self.b, self.aval = a, b, aval


class _Counter:
    """Work counted from shapes while interpreting (for `_worth_it`): `forward`, the
    elements the objective's own equations produce (about the flops of one plain
    evaluation), and `poly`, the flops of the polynomial arithmetic."""

    def __init__(self):
        self.forward = 0
        self.poly = 0


# Primitives linear jointly in the operands at the given positions (the others must not
# depend on x and are passed as they are): the polynomial of the result is the
# primitive applied to each degree's coefficients, the coefficient axis vmapped.
_JOINT = "joint"
_LINEAR: dict[str, Callable[[int], tuple[int, ...]]] = {
    **{
        name: (lambda n: tuple(range(n)))
        for name in (
            "add",
            "sub",
            "neg",
            "add_any",
            "concatenate",
            "reshape",
            "broadcast_in_dim",
            "transpose",
            "squeeze",
            "expand_dims",
            "slice",
            "reduce_sum",
            "copy",
            "copy_p",
            "rev",
            "pad",
            "cumsum",
            "stack",
            "split",
            "real",
            "conj",
            "reduce_precision",
        )
    },  # fmt: skip
    "convert_element_type": lambda n: (0,),
    "select_n": lambda n: tuple(range(1, n)),  # the predicate must not depend on x
    "dynamic_slice": lambda n: (0,),
    "dynamic_update_slice": lambda n: (0, 1),
    "gather": lambda n: (0,),
    "div": lambda n: (0,),  # a polynomial divided by data; division *by* x is not polynomial
}
_BILINEAR = ("mul", "dot_general")
_CALLS = {
    "jit": "jaxpr", "pjit": "jaxpr", "closed_call": "call_jaxpr", "core_call": "call_jaxpr",
    "remat": "jaxpr", "checkpoint": "jaxpr", "custom_jvp_call": "call_jaxpr",
    "custom_vjp_call": "call_jaxpr", "custom_vjp_call_jaxpr": "fun_jaxpr",
}  # fmt: skip


@ft.cache
def _monomials(m: int, k: int):
    """The degree-k monomials in m variables as sorted index tuples, and for each the
    flat positions of all its orderings in a dense (m,)·k tensor (padded with -1)."""
    tuples = list(it.combinations_with_replacement(range(m), k))
    orderings = [
        sorted({sum(i * m ** (k - 1 - p) for p, i in enumerate(perm)) for perm in it.permutations(t)}) for t in tuples
    ]
    width = max(len(o) for o in orderings)
    padded = np.array([o + [-1] * (width - len(o)) for o in orderings], dtype=np.int64).reshape(len(tuples), width)
    return tuples, padded


def _fold(term, m: int, k: int):
    """Dense coefficients (…, mᵏ) → coefficients of the symmetric monomials (…, C(m+k−1, k)):
    the sum over each monomial's orderings. δ^⊗k is symmetric, so nothing is lost."""
    if k <= 1:
        return term
    _, padded = _monomials(m, k)
    mask = (padded >= 0).reshape(*padded.shape, *(1,) * (term.ndim - 1))
    gathered = jnp.take(term, np.where(padded < 0, 0, padded), axis=0)
    return jnp.sum(jnp.where(mask, gathered, 0), axis=1)


def _zeros_like_term(k: int, m: int, aval):
    return jnp.zeros((m**k, *aval.shape), aval.dtype)


def _bind(eqn, *values):
    with eqn.ctx.manager:
        return eqn.primitive.bind(*values, **eqn.primitive.get_bind_params(eqn.params))


def _apply_linear(eqn, invals, positions, m: int, counter: _Counter) -> list:
    degrees = sorted({k for i in positions if isinstance(invals[i], _Poly) for k in invals[i].terms})
    outs = [dict() for _ in eqn.outvars]
    for k in degrees:
        operands, axes = [], []
        for i, value in enumerate(invals):
            if i not in positions:
                operands.append(value)
                axes.append(None)
            elif isinstance(value, _Poly):
                operands.append(value.terms[k] if k in value.terms else _zeros_like_term(k, m, eqn.invars[i].aval))
                axes.append(0)
            elif k == 0:  # data enters the constant term
                operands.append(jnp.asarray(value)[None])
                axes.append(0)
            else:  # and contributes nothing to the others
                operands.append(jnp.zeros_like(value))
                axes.append(None)
        results = jax.vmap(lambda *ops: _bind(eqn, *ops), in_axes=axes, out_axes=0)(*operands)
        results = results if eqn.primitive.multiple_results else [results]
        for out, result, var in zip(outs, results, eqn.outvars):
            out[k] = result
            counter.poly += math.prod(var.aval.shape) * m**k
    return [_Poly(out, var.aval.shape, var.aval.dtype) for out, var in zip(outs, eqn.outvars)]


def _product_terms(a: _Poly, b: _Poly, pair: Callable) -> dict:
    """The terms of a product of two polynomials: `pair(k, ta, tb)`, the coefficients of
    degree k = ka + kb from the terms ta of a and tb of b, summed over the pairs of each
    degree. A degree above `_MAX_DEGREE` raises `NotPolynomial`."""
    terms: dict = {}
    for ka, ta in a.terms.items():
        for kb, tb in b.terms.items():
            k = ka + kb
            if k > _MAX_DEGREE:
                raise NotPolynomial(f"degree {k} > {_MAX_DEGREE}")
            product = pair(k, ta, tb)
            terms[k] = terms[k] + product if k in terms else product
    return terms


def _apply_bilinear(eqn, a, b, m: int, counter: _Counter) -> _Poly:
    out_aval = eqn.outvars[0].aval
    if not isinstance(a, _Poly) or not isinstance(b, _Poly):
        position = 0 if isinstance(a, _Poly) else 1
        return _apply_linear(eqn, [a, b], (position,), m, counter)[0]
    contracted = 1
    if eqn.primitive.name == "dot_general":
        (contracting, _), _ = eqn.params["dimension_numbers"]
        contracted = math.prod(a.shape[i] for i in contracting)

    def pair(k: int, ta, tb):
        # The coefficient of δ^⊗ka ⊗ δ^⊗kb is the primitive applied to every pair of
        # coefficients: an outer product in the two coefficient axes.
        inner = jax.vmap(lambda x, y: _bind(eqn, x, y), in_axes=(None, 0), out_axes=0)
        outer = jax.vmap(inner, in_axes=(0, None), out_axes=0)(ta, tb)
        product = outer.reshape(m**k, *out_aval.shape)
        counter.poly += 2 * product.size * contracted
        return product

    return _Poly(_product_terms(a, b, pair), out_aval.shape, out_aval.dtype)


def _power(eqn, a: _Poly, exponent: int, m: int, counter: _Counter):
    if exponent == 0:
        return jnp.ones(a.shape, a.dtype)
    if exponent == 2:
        if 2 * a.degree > _MAX_DEGREE:
            raise NotPolynomial(f"degree {2 * a.degree} > {_MAX_DEGREE}")
        return _Product(a, a, eqn.outvars[0].aval)
    result = a
    for _ in range(exponent - 1):
        result = _multiply(result, a, eqn.outvars[0].aval, m, counter)
    return result


def _multiply(a: _Poly, b: _Poly, aval, m: int, counter: _Counter) -> _Poly:
    """Elementwise a·b of two polynomials of the same shape."""
    ndim = len(aval.shape)

    def pair(k: int, ta, tb):
        left = ta.reshape(ta.shape[0], 1, *(1,) * (ndim - ta.ndim + 1), *ta.shape[1:])
        right = tb.reshape(1, tb.shape[0], *(1,) * (ndim - tb.ndim + 1), *tb.shape[1:])
        product = (left * right).reshape(m**k, *aval.shape)
        counter.poly += product.size
        return product

    return _Poly(_product_terms(a, b, pair), aval.shape, aval.dtype)


def _expand(value, m: int, counter: _Counter):
    if isinstance(value, _Product):
        return _multiply(value.a, value.b, value.aval, m, counter)
    return value


def _reduce_product(eqn, p: _Product, m: int, counter: _Counter) -> _Poly:
    """Σ over `axes` of a·b, degree by degree, as one `einsum` over the summed axes.

    Each factor is first folded to its symmetric monomials (10 rather than 16
    coefficients for a quadratic in a quaternion), which the contraction over the data
    costs per element; the result is put back at one ordering of each product."""
    axes = tuple(eqn.params["axes"])
    out_aval = eqn.outvars[0].aval
    ndim = len(p.aval.shape)
    letters = "abcdefghijklmnopqrstuvw"[:ndim]
    kept = "".join(c for i, c in enumerate(letters) if i not in axes)
    folded_a = {
        k: jnp.broadcast_to(_fold(t, m, k), (math.comb(m + k - 1, k), *p.aval.shape)) for k, t in p.a.terms.items()
    }
    folded_b = (
        folded_a
        if p.b is p.a
        else {
            k: jnp.broadcast_to(_fold(t, m, k), (math.comb(m + k - 1, k), *p.aval.shape)) for k, t in p.b.terms.items()
        }
    )
    terms: dict = {}
    for ka, ta in folded_a.items():
        for kb, tb in folded_b.items():
            k = ka + kb
            if k > _MAX_DEGREE:
                raise NotPolynomial(f"degree {k} > {_MAX_DEGREE}")
            gram = jnp.einsum(f"y{letters},z{letters}->yz{kept}", ta, tb).reshape(-1, *out_aval.shape)
            tuples_a, _ = _monomials(m, ka)
            tuples_b, _ = _monomials(m, kb)
            where = np.array(
                [sum(i * m ** (k - 1 - q) for q, i in enumerate(s + t)) for s in tuples_a for t in tuples_b],
                dtype=np.int64,
            )
            product = jnp.zeros((m**k, *out_aval.shape), gram.dtype).at[where].add(gram)
            terms[k] = terms[k] + product if k in terms else product
            counter.poly += 2 * math.prod(p.aval.shape) * ta.shape[0] * tb.shape[0]
    return _Poly(terms, out_aval.shape, out_aval.dtype)


def _scale_product(eqn, values, m: int, counter: _Counter):
    """data · (a·b) = (data · a) · b: a weighted product stays unexpanded."""
    position = 0 if isinstance(values[0], _Product) else 1
    p, data = values[position], values[1 - position]
    if jnp.shape(data) != p.aval.shape and jnp.shape(data) != ():
        return None
    scaled_a = _Poly({k: t * jnp.asarray(data)[None] for k, t in p.a.terms.items()}, p.aval.shape, p.aval.dtype)
    counter.poly += sum(math.prod(p.aval.shape) * t.shape[0] for t in p.a.terms.values())
    return _Product(scaled_a, p.b, eqn.outvars[0].aval)


def _eval(jaxpr, consts, invals, m: int, counter: _Counter):
    env: dict = {}

    def read(var):
        return var.val if isinstance(var, jex_core.Literal) else env[var]

    for var, value in zip(jaxpr.constvars, consts):
        env[var] = value
    for var, value in zip(jaxpr.invars, invals):
        env[var] = value
    for eqn in jaxpr.eqns:
        values = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        if name not in _CALLS:
            counter.forward += sum(math.prod(v.aval.shape) for v in eqn.outvars)
        if name == "reduce_sum" and isinstance(values[0], _Product):
            env[eqn.outvars[0]] = _reduce_product(eqn, values[0], m, counter)
            continue
        if (
            name == "mul"
            and any(isinstance(v, _Product) for v in values)
            and not any(isinstance(v, _Poly) for v in values)
        ):
            scaled = _scale_product(eqn, values, m, counter)
            if scaled is not None:
                env[eqn.outvars[0]] = scaled
                continue
        values = [_expand(v, m, counter) for v in values]
        if not any(isinstance(v, _Poly) for v in values):
            outs = _bind(eqn, *values)
            outs = outs if eqn.primitive.multiple_results else [outs]
        elif name in _CALLS:
            sub = eqn.params[_CALLS[name]]
            sub_jaxpr, sub_consts = (sub.jaxpr, sub.consts) if hasattr(sub, "consts") else (sub, ())
            outs = _eval(sub_jaxpr, sub_consts, values, m, counter)
        else:
            positions = _LINEAR.get(name)
            if positions is not None:
                fixed = [i for i in range(len(values)) if i not in positions(len(values))]
                if any(isinstance(values[i], _Poly) for i in fixed):
                    raise NotPolynomial(f"{name} with an x-dependent operand in a non-linear position")
                if name == "convert_element_type" and not jnp.issubdtype(eqn.params["new_dtype"], jnp.floating):
                    raise NotPolynomial("conversion of an x-dependent value to a non-float type")
                outs = _apply_linear(eqn, values, positions(len(values)), m, counter)
            elif name in _BILINEAR:
                a, b = values  # mul and dot_general have two operands
                outs = [_apply_bilinear(eqn, a, b, m, counter)]
            elif name == "integer_pow" and eqn.params["y"] >= 0:
                outs = [_power(eqn, values[0], eqn.params["y"], m, counter)]
            elif name == "square":
                outs = [_power(eqn, values[0], 2, m, counter)]
            else:
                raise NotPolynomial(f"primitive {name} applied to an x-dependent value")
        for var, value in zip(eqn.outvars, outs):
            env[var] = value
    return [_expand(read(v), m, counter) for v in jaxpr.outvars]


def _float_leaves(y: PyTree):
    """The point's floating array leaves, the rest of it, and how to put it back."""
    dynamic, static = eqx.partition(y, lambda x: eqx.is_array(x) and jnp.issubdtype(x.dtype, jnp.floating))
    leaves, treedef = jax.tree.flatten(dynamic)
    return leaves, treedef, static


def _unflatten(x, leaves, treedef, static):
    parts, offset = [], 0
    for leaf in leaves:
        parts.append(x[offset : offset + leaf.size].reshape(leaf.shape).astype(leaf.dtype))
        offset += leaf.size
    return eqx.combine(jax.tree.unflatten(treedef, parts), static)


def polynomial_terms(fn: Callable, y0: PyTree, args: Any):
    """The exact Taylor tensors of x ↦ fn(y(x), args) at x₀ = the leaves of `y0`, or
    `None` when it is not a polynomial of degree ≤ `_MAX_DEGREE` in them.

    **Returns:**

    `(terms, x0, counter)`: `terms[k]` of shape (mᵏ,), the flattened Tₖ; `x0` the
    expansion point (the leaves of y0 concatenated); `counter` the operation counts.
    """
    leaves, treedef, static = _float_leaves(y0)
    if not leaves:
        return None
    dtype = jnp.result_type(*leaves)
    x0 = jnp.concatenate([jnp.ravel(leaf).astype(dtype) for leaf in leaves])
    m = x0.size
    closed = jax.make_jaxpr(lambda x, a: fn(_unflatten(x, leaves, treedef, static), a))(x0, args)
    if len(closed.jaxpr.outvars) != 1:
        return None
    # x enters as x₀ + δ: a constant term x₀ and the identity as its linear term.
    x_poly = _Poly({0: x0[None], 1: jnp.eye(m, dtype=dtype)}, (m,), dtype)
    counter = _Counter()
    try:
        (out,) = _eval(closed.jaxpr, closed.consts, [x_poly, *jax.tree.leaves(args)], m, counter)
    except NotPolynomial:
        return None
    if not isinstance(out, _Poly):
        out = _Poly({0: jnp.asarray(out)[None]}, (), jnp.asarray(out).dtype)
    if out.shape != ():
        return None
    return {k: t.astype(dtype) for k, t in out.terms.items()}, x0, counter


def degree(fn: Callable, y: PyTree, args: Any = None) -> float:
    """The degree of `fn(y, args)` as a polynomial in the floating leaves of `y`
    (`math.inf` when it is not a polynomial of degree ≤ `_MAX_DEGREE`). Decided from
    the traced objective only (no data values), so it is free under `jax.eval_shape`."""
    result = []

    def run(y, a):
        out = polynomial_terms(fn, y, a)
        result.append(math.inf if out is None else max(out[0]))
        return 0

    jax.eval_shape(run, y, args)
    return result[0]


def _monomial_values(delta, m: int, degree: int) -> dict:
    """{k: the symmetric degree-k monomials of δ}, each the product of one of degree
    k − 1 and one entry of δ."""
    values = {0: jnp.ones((1,), delta.dtype), 1: delta}
    for k in range(2, degree + 1):
        tuples, _ = _monomials(m, k)
        lower = {t: j for j, t in enumerate(_monomials(m, k - 1)[0])}
        parent = np.array([lower[t[:-1]] for t in tuples], dtype=np.int64)
        last = np.array([t[-1] for t in tuples], dtype=np.int64)
        values[k] = values[k - 1][parent] * delta[last]
    return values


def fold_terms(terms: dict, m: int) -> dict:
    """The dense tensors Tₖ as coefficients of symmetric monomials (see `_fold`)."""
    return {k: _fold(t, m, k) for k, t in terms.items()}


def evaluate(coefficients: dict, x0, x):
    """Σₖ Σ_α cₖ,α (x − x₀)^α over the symmetric monomials α of each degree k."""
    delta = x - x0
    monomials = _monomial_values(delta, delta.size, max(coefficients))
    return sum(jnp.sum(c * monomials[k]) for k, c in coefficients.items())


class _Compressed(eqx.Module):
    """The compressed objective fn(y, (coefficients, x0)): the polynomial at y's leaves."""

    def __call__(self, y, data):
        coefficients, x0 = data
        leaves, _, _ = _float_leaves(y)
        x = jnp.concatenate([jnp.ravel(leaf).astype(x0.dtype) for leaf in leaves])
        return evaluate(coefficients, x0, x)


def _worth_it(counter: _Counter, coefficients: int, tangent_dim: int) -> bool:
    """Compress when a plain solve would cost more than the compressed one.

    A plain step differentiates the objective forward-over-reverse, about
    `_PASSES_PER_DIRECTION` evaluations per tangent direction, over `_STEPS` steps;
    the compressed solve pays the polynomial arithmetic once and then the same passes
    over the polynomial's coefficients, each pass `_WORK_PER_COEFFICIENT` operations per
    coefficient (the monomials and their derivatives). The constants were set from the
    timings in benchmarks/NOTES.md ("Objectives as you write them"): the direct Wahba
    objective on SO(3) is compressed from about 20 points on, where the two paths cost
    about the same, the three-point `objectives.wahba_cost` is not, and on SE(3) (330
    coefficients) a point-to-point objective is compressed from about 60 points on
    (measured: slower compressed at 20 points, faster at 200).
    """
    passes = _STEPS * _PASSES_PER_DIRECTION * tangent_dim
    plain = passes * counter.forward
    compressed = counter.poly * _POLY_WEIGHT + passes * coefficients * _WORK_PER_COEFFICIENT
    return compressed < plain


def compress(fn: Callable, y0: PyTree, args: Any, tangent_dim: int, force: bool = False):
    """`(compressed_fn, compressed_args)` for `fn` at `y0`, or `None` to use `fn` as it is.

    **Arguments:**

    - `fn`, `y0`, `args`: as for `mj.minimise` (without `has_aux`).
    - `tangent_dim`: the dimension of the chart (for the cost estimate).
    - `force`: compress whenever it is exact, whatever the cost estimate says.
    """
    found = polynomial_terms(fn, y0, args)
    if found is None:
        return None
    terms, x0, counter = found
    m = x0.size
    if m ** max(terms) > _MAX_TENSOR:
        return None
    coefficients = fold_terms(terms, m)
    if not force and not _worth_it(counter, sum(c.size for c in coefficients.values()), tangent_dim):
        return None
    return _Compressed(), (coefficients, x0)
