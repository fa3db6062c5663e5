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

**Where the data's axes go.** Carried as a polynomial, R(x) vᵢ for n points has
coefficient arrays of mᵏ·n·3 numbers, and the sum of squares is a contraction of two of
them: thousands of operations per point. The interpreter instead keeps such values
*separable* (`_Sep`): a sum of terms Cᵣ ⊙ Dᵣ, a polynomial without the data's axes times a
data array without coefficients (R(x) vᵢ = Σⱼ R(x)[:, j] vᵢⱼ). Products with data and sums
over the points then act on the D's alone, and a sum of squares becomes the C's
contracted with the moments Σᵢ Dᵣ Dₛ (`_reduce_square`): tens of operations per point,
the moments the closed form needs too. What its rules do not cover is expanded
(`_materialise`) and handled as above; the result is the same polynomial.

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

**When it is used, and what it costs to decide.** `decide` runs before anything is
built: a point whose dimension m already makes a quadratic's tensor exceed
`_MAX_TENSOR` (a pose graph) is refused from its shapes; otherwise the interpretation
runs under `jax.eval_shape` (no array is allocated) and counts the work of the
polynomial arithmetic from shapes (`_Counter`), which must stay below `_MAX_WORK` and
below an estimate of a few plain Newton steps (`_worth_it`). The decision is cached
per objective and input shapes, and made automatically only in double precision.
The tensors are then built inside the compiled solve (`mj.minimise` is jitted), and
the solve ends with the user's objective at its solution (`agreement`): that is the
value reported, and a disagreement withdraws `successful`. An exception of the
interpreter other than `NotPolynomial` warns once and solves the objective as written.

**Which primitives.** A rule is listed only where it holds for every parameter of
the primitive: a fill-mode gather is affine (its fill value enters degree 0 only);
rounding (`reduce_precision`) is not linear and is refused; a function with a
custom derivative rule (`custom_jvp`, `custom_vjp`) is refused, since its polynomial
would differentiate the body instead of the user's rule.
"""

import functools as ft
import itertools as it
import math
import warnings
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
# The most polynomial arithmetic (elements, as `_Counter.poly` counts them) a compression
# may cost: the tensors are built inside the compiled solve, and this bounds its memory.
_MAX_WORK = 10**7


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
        self.data = _Data(self)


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
            "slice",
            "reduce_sum",
            "copy",
            "rev",
            "pad",
            "cumsum",
            "stack",
            "split",
            "real",
            "conj",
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
# Calls whose body is interpreted in place: the value is the body's. Functions with a
# custom derivative rule (`custom_jvp_call`, `custom_vjp_call`) are not here: their
# polynomial would replace the user's rule by the derivative of the body, so they
# are "not a polynomial" and solved as written.
_CALLS = {"jit": "jaxpr", "closed_call": "call_jaxpr", "remat2": "jaxpr"}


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


def _bind(eqn, *values, **overrides):
    with eqn.ctx.manager:
        return eqn.primitive.bind(*values, **{**eqn.primitive.get_bind_params(eqn.params), **overrides})


def _linear_parameters(eqn, k: int) -> dict:
    """Parameters of a linear primitive applied to the degree-k coefficients. A gather
    that fills out-of-bounds positions with a constant is affine, not linear: the
    constant belongs to the degree-0 term only, the other degrees get zero there."""
    if k > 0 and eqn.primitive.name == "gather" and eqn.params.get("mode") == jax.lax.GatherScatterMode.FILL_OR_DROP:
        return {"fill_value": 0}
    return {}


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
        overrides = _linear_parameters(eqn, k)
        results = jax.vmap(lambda *ops: _bind(eqn, *ops, **overrides), in_axes=axes, out_axes=0)(*operands)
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
    if isinstance(value, _SepSquare):
        return _sep_multiply(value.a, value.a, value.aval, m, counter.data)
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


# -- separable values: the data's axes kept out of the coefficients ----------------------
#
# A value such as R(x) v for n points v has, as a `_Poly`, coefficient arrays of shape
# (mᵏ, n, 3): the point's monomials times every data entry, mᵏ·n numbers per degree,
# and the sum of squares over the points is a contraction of two such arrays. But
# R(x) vᵢ = Σⱼ R(x)[:, j] vᵢⱼ: three terms, each a polynomial with no data axis times a
# data array with no coefficient axis. `_Sep` holds a value as such a sum,
#
#     value = Σᵣ Cᵣ ⊙ Dᵣ,
#
# each Cᵣ a polynomial ({k: (mᵏ, *Aᵣ)}) and each Dᵣ a data array, both broadcastable to
# the value's shape (every axis of Aᵣ and of Dᵣ either the value's or 1). Operations on
# the data axes then act on the D's alone (a product with data, a sum over the points:
# n numbers each, no factor mᵏ), and those on the small axes on the C's alone (mᵏ
# numbers, no factor n). Wahba's Σᵢ|uᵢ − R vᵢ|² is then the polynomials of R's entries
# times the moments Σᵢ uᵢⱼ vᵢₖ and Σᵢ vᵢⱼ vᵢₖ: the one-off cost is the moments, as for the
# SVD. Terms with the same D (the same array, `_Data` keeps one per derivation) are
# merged, so the number of terms stays that of the distinct data factors. Whatever the
# rules below do not cover is expanded into a `_Poly` (`_materialise`), as before.

# A product of two separable values is formed term by term when every C has at most
# this many entries per coefficient; larger ones are expanded and multiplied as `_Poly`s.
_MAX_SEPARABLE_C = 64
# A sum over an axis on which both C and D vary is unrolled into one term per index
# when the axis is at most this long (a component axis), and contracted otherwise.
_MAX_UNROLL = 8


class _Sep:
    """An x-dependent value as Σᵣ Cᵣ ⊙ Dᵣ (see above): `terms`, a list of (C, D), C a
    dict {k: (mᵏ, *A)}, D a data array or None (ones); `shape`, the value's."""

    __slots__ = ("terms", "shape", "dtype")

    def __init__(self, terms: list, shape: tuple, dtype):
        self.terms = terms
        self.shape = tuple(shape)
        self.dtype = dtype


class _Data:
    """The data factors of one interpretation, each made once per derivation (the same
    operation on the same arrays returns the same array), so that terms with equal D are
    recognised by identity. Holds every array it has seen, so that no id is reused."""

    def __init__(self, counter: "_Counter"):
        self.memo: dict = {}
        self.root: dict = {}  # id(array) → the array it is a reshape of (unit axes only)
        self.keep: list = []
        self.counter = counter

    def op(self, key: tuple, inputs: tuple, make: Callable):
        hit = self.memo.get(key)
        if hit is None:
            hit = make()
            self.memo[key] = hit
            self.keep.append((hit, inputs))
            self.counter.poly += math.prod(jnp.shape(hit))
        return hit

    def reshape(self, d, shape: tuple):
        """`d` with unit axes added or removed (the others in order): one array per
        (root, shape), whatever the path to it."""
        root = self.root.get(id(d), d)
        if jnp.shape(root) == shape:
            return root

        def make():
            new = jnp.reshape(root, shape)
            self.root[id(new)] = root
            return new

        return self.op(("reshape", id(root), shape), (root,), make)

    def mul(self, a, b):
        if a is None:
            return b
        if b is None:
            return a
        key = ("mul", *sorted((id(a), id(b))))
        return self.op(key, (a, b), lambda: a * b)


def _c_shape(c: dict) -> tuple:
    return tuple(next(iter(c.values())).shape[1:])


def _d_shape(d, ndim: int) -> tuple:
    return (1,) * ndim if d is None else tuple(jnp.shape(d))


def _as_sep(value, out_aval) -> _Sep:
    """A `_Poly` as one term with no data factor; data (of the output's shape, or a
    scalar) as one term of degree 0."""
    if isinstance(value, _Sep):
        return value
    if isinstance(value, _Poly):
        return _Sep([(dict(value.terms), None)], value.shape, value.dtype)
    ndim = len(out_aval.shape)
    value = jnp.asarray(value)
    if value.size == 1:
        return _Sep([({0: jnp.reshape(value, (1,) + (1,) * ndim)}, None)], out_aval.shape, out_aval.dtype)
    return _Sep([({0: jnp.ones((1,) + (1,) * ndim, value.dtype)}, value)], out_aval.shape, out_aval.dtype)


def _merge(terms: list, shape: tuple, dtype) -> _Sep:
    """Terms with the same D summed into one."""
    merged: dict = {}
    for c, d in terms:
        key = None if d is None else id(d)
        if key in merged:
            old, _ = merged[key]
            for k, t in c.items():
                old[k] = old[k] + t if k in old else t
        else:
            merged[key] = (dict(c), d)
    return _Sep(list(merged.values()), shape, dtype)


def _materialise(value: _Sep, m: int, counter: "_Counter") -> _Poly:
    terms: dict = {}
    for c, d in value.terms:
        for k, t in c.items():
            full = jnp.broadcast_to(t if d is None else t * d[None], (m**k, *value.shape))
            terms[k] = terms[k] + full if k in terms else full
            counter.poly += full.size
    return _Poly(terms, value.shape, value.dtype)


def _map_axes(array_shape: tuple, old: tuple, new: tuple) -> tuple:
    """The shape of an array broadcastable to `old` after a unit reshape `old` → `new`
    (axes of length 1 added or removed, the others kept in order)."""
    kept = [size for size, full in zip(array_shape, old) if full != 1]
    out, it_kept = [], iter(kept)
    for full in new:
        out.append(next(it_kept) if full != 1 else 1)
    return tuple(out)


def _unit_reshape(value: _Sep, new_shape: tuple, data: _Data) -> _Sep | None:
    old = value.shape
    if [s for s in old if s != 1] != [s for s in new_shape if s != 1]:
        return None
    terms = []
    for c, d in value.terms:
        a = _map_axes(_c_shape(c), old, new_shape)
        c = {k: t.reshape(t.shape[0], *a) for k, t in c.items()}
        d = None if d is None else data.reshape(d, _map_axes(jnp.shape(d), old, new_shape))
        terms.append((c, d))
    return _Sep(terms, new_shape, value.dtype)


def _sep_broadcast(value: _Sep, eqn, data: _Data) -> _Sep:
    shape, dims = tuple(eqn.params["shape"]), tuple(eqn.params["broadcast_dimensions"])

    def place(array_shape):
        out = [1] * len(shape)
        for i, j in enumerate(dims):
            out[j] = array_shape[i]
        return tuple(out)

    terms = []
    for c, d in value.terms:
        a = place(_c_shape(c))
        c = {k: t.reshape(t.shape[0], *a) for k, t in c.items()}
        d = None if d is None else data.reshape(d, place(jnp.shape(d)))
        terms.append((c, d))
    return _Sep(terms, shape, value.dtype)


def _sep_transpose(value: _Sep, eqn, data: _Data) -> _Sep:
    perm = tuple(eqn.params["permutation"])
    shape = tuple(value.shape[p] for p in perm)
    terms = []
    for c, d in value.terms:
        c = {k: jnp.transpose(t, (0, *(p + 1 for p in perm))) for k, t in c.items()}
        if d is not None:
            d_shape = jnp.shape(d)
            moved = [p for p in perm if d_shape[p] != 1]
            if moved == sorted(moved):  # only unit axes move: a reshape
                d = data.reshape(d, tuple(d_shape[p] for p in perm))
            else:
                d = data.op(("transpose", id(d), perm), (d,), lambda d=d: jnp.transpose(d, perm))
        terms.append((c, d))
    return _Sep(terms, shape, value.dtype)


def _sep_slice(value: _Sep, eqn, data: _Data) -> _Sep:
    starts, limits = eqn.params["start_indices"], eqn.params["limit_indices"]
    strides = eqn.params["strides"] or (1,) * len(starts)
    shape = tuple(eqn.outvars[0].aval.shape)

    def spec(array_shape):
        return tuple(
            (0, 1, 1) if size == 1 else (start, limit, stride)
            for size, start, limit, stride in zip(array_shape, starts, limits, strides)
        )

    terms = []
    for c, d in value.terms:
        s = spec(_c_shape(c))
        c = {
            k: jax.lax.slice(t, (0, *(x[0] for x in s)), (t.shape[0], *(x[1] for x in s)), (1, *(x[2] for x in s)))
            for k, t in c.items()
        }
        if d is not None:
            sd = spec(jnp.shape(d))
            if any(x != (0, size, 1) for x, size in zip(sd, jnp.shape(d))):
                d = data.op(
                    ("slice", id(d), sd), (d,),
                    lambda d=d, sd=sd: jax.lax.slice(d, [x[0] for x in sd], [x[1] for x in sd], [x[2] for x in sd]),
                )  # fmt: skip
        terms.append((c, d))
    return _Sep(terms, shape, value.dtype)


def _sep_concatenate(values: list, eqn, data: _Data) -> _Sep:
    axis = eqn.params["dimension"]
    shape = tuple(eqn.outvars[0].aval.shape)
    total = shape[axis]
    terms, offset = [], 0
    for value, var in zip(values, eqn.invars):
        sep = _as_sep(value, var.aval)
        length = var.aval.shape[axis]
        after = total - offset - length
        for c, d in sep.terms:
            d_varies = d is not None and jnp.shape(d)[axis] != 1
            new_c = {}
            for k, t in c.items():
                # Outside its block the term must vanish: by the zeros padded into D
                # where D varies along the axis, else by zeros padded into C.
                if not d_varies:
                    t = jnp.broadcast_to(t, (*t.shape[: axis + 1], length, *t.shape[axis + 2 :]))
                if (t.shape[axis + 1] != 1 or not d_varies) and length != total:
                    widths = [(0, 0)] * t.ndim
                    widths[axis + 1] = (offset, after)
                    t = jnp.pad(t, widths)
                new_c[k] = t
            if d is not None and d_varies:
                widths = [(0, 0)] * jnp.ndim(d)
                widths[axis] = (offset, after)
                d = data.op(("pad", id(d), axis, offset, after), (d,), lambda d=d, w=widths: jnp.pad(d, w))
            terms.append((new_c, d))
        offset += length
    return _merge(terms, shape, eqn.outvars[0].aval.dtype)


def _sep_scale(value: _Sep, factor, shape: tuple, data: _Data, divide: bool = False) -> _Sep:
    """value · factor (or / factor), factor data, of the result's `shape` (either may be
    broadcast along its axes of length 1)."""
    factor = jnp.asarray(factor)
    if factor.size == 1:
        factor = jnp.reshape(factor, ())
        scale = (lambda t: t / factor) if divide else (lambda t: t * factor)
        return _Sep([({k: scale(t) for k, t in c.items()}, d) for c, d in value.terms], shape, value.dtype)
    terms = []
    for c, d in value.terms:
        if divide:
            if d is None:
                d = data.op(("reciprocal", id(factor)), (factor,), lambda: 1 / factor)
            else:
                d = data.op(("div", id(d), id(factor)), (d, factor), lambda d=d: d / factor)
        else:
            d = data.mul(d, factor)
        terms.append((c, d))
    return _merge(terms, shape, value.dtype)


def _sep_add(values: list, signs: tuple, eqn) -> _Sep:
    terms = []
    aval = eqn.outvars[0].aval
    for value, sign in zip(values, signs):
        sep = _as_sep(value, aval)
        for c, d in sep.terms:
            terms.append(({k: -t for k, t in c.items()} if sign < 0 else c, d))
    return _merge(terms, aval.shape, aval.dtype)


def _small(value: _Sep) -> bool:
    return all(math.prod(_c_shape(c)) <= _MAX_SEPARABLE_C for c, _ in value.terms)


def _sep_multiply(a: _Sep, b: _Sep, aval, m: int, data: _Data) -> _Sep:
    """a ⊙ b term by term: the C's multiplied as polynomials (an outer product in the
    coefficient axes), the D's as arrays."""
    counter = data.counter
    pairs = (
        [(i, j) for i in range(len(a.terms)) for j in range(i, len(b.terms))]
        if a is b
        else [(i, j) for i in range(len(a.terms)) for j in range(len(b.terms))]
    )
    terms = []
    for i, j in pairs:
        (ca, da), (cb, db) = a.terms[i], b.terms[j]
        twice = a is b and i != j

        def pair(k, ta, tb):
            shape = jnp.broadcast_shapes(ta.shape[1:], tb.shape[1:])
            left = ta.reshape(ta.shape[0], 1, *ta.shape[1:])
            right = tb.reshape(1, tb.shape[0], *tb.shape[1:])
            product = (left * right).reshape(m**k, *shape)
            counter.poly += product.size
            return 2 * product if twice else product

        c = _product_terms(_Poly(ca, (), None), _Poly(cb, (), None), pair)
        terms.append((c, data.mul(da, db)))
    return _merge(terms, aval.shape, aval.dtype)


def _sep_reduce_sum(value: _Sep, eqn, data: _Data) -> _Sep:
    axes = tuple(sorted(eqn.params["axes"]))
    ndim = len(value.shape)
    kept_axes = [i for i in range(ndim) if i not in axes]
    out_shape = tuple(value.shape[i] for i in kept_axes)
    terms = []
    for c, d in value.terms:
        a_shape, d_shape = _c_shape(c), _d_shape(d, ndim)
        d_only = tuple(i for i in axes if d_shape[i] != 1 and a_shape[i] == 1)
        c_only = tuple(i for i in axes if a_shape[i] != 1 and d_shape[i] == 1)
        neither = [i for i in axes if a_shape[i] == 1 and d_shape[i] == 1]
        shared = [i for i in axes if a_shape[i] != 1 and d_shape[i] != 1]
        if d_only:
            d = data.op(("sum", id(d), d_only), (d,), lambda d=d: jnp.sum(d, axis=d_only, keepdims=True))
        factor = math.prod(value.shape[i] for i in neither)
        # An axis on which neither varies is a broadcast: its sum is the value times its length.
        c = {
            k: (jnp.sum(t, axis=tuple(i + 1 for i in c_only), keepdims=True) if c_only else t) * factor
            for k, t in c.items()
        }
        if not shared:
            terms.append((c, d))
            continue
        d_shape = jnp.shape(d)
        a_shape = _c_shape(c)
        d_kept_varies = any(d_shape[i] != 1 for i in kept_axes)
        length = math.prod(value.shape[i] for i in shared)
        if d_kept_varies and length <= _MAX_UNROLL:
            # One term per index of the shared axes: C and D each taken at that index.
            for index in it.product(*(range(value.shape[i]) for i in shared)):
                at = dict(zip(shared, index))
                take_c = (slice(None),) + tuple(
                    slice(at[i], at[i] + 1) if i in at else slice(None) for i in range(ndim)
                )
                take_d = tuple(slice(at[i], at[i] + 1) if i in at else slice(None) for i in range(ndim))
                terms.append(
                    (
                        {k: t[take_c] for k, t in c.items()},
                        data.op(("take", id(d), tuple(sorted(at.items()))), (d,), lambda d=d, s=take_d: d[s]),
                    )
                )
        else:
            # Contract: the result varies wherever C or D does, and has no data factor.
            letters = "abcdefghijklmnopqrstuvwx"[:ndim]
            c_sub = "".join(letters[i] for i in range(ndim) if a_shape[i] != 1)
            d_sub = "".join(letters[i] for i in range(ndim) if d_shape[i] != 1)
            out_axes = [i for i in range(ndim) if i not in shared and (a_shape[i] != 1 or d_shape[i] != 1)]
            out_sub = "".join(letters[i] for i in out_axes)
            keep = tuple(value.shape[i] if i in out_axes else 1 for i in range(ndim))
            new_c = {}
            squeezed_d = jnp.reshape(d, tuple(s for s in d_shape if s != 1))
            for k, t in c.items():
                squeezed_t = t.reshape(t.shape[0], *(s for s in a_shape if s != 1))
                out = jnp.einsum(f"Z{c_sub},{d_sub}->Z{out_sub}", squeezed_t, squeezed_d)
                new_c[k] = out.reshape(t.shape[0], *keep)
                data.counter.poly += (
                    2
                    * t.shape[0]
                    * math.prod(value.shape[i] for i in range(ndim) if a_shape[i] != 1 or d_shape[i] != 1)
                )
            terms.append((new_c, None))
    reduced = []
    for c, d in terms:
        c = {k: t.reshape(t.shape[0], *(t.shape[1 + i] for i in kept_axes)) for k, t in c.items()}
        if d is not None:
            d = data.reshape(d, tuple(jnp.shape(d)[i] for i in kept_axes))
        reduced.append((c, d))
    return _merge(reduced, out_shape, value.dtype)


class _SepSquare:
    """The square a ⊙ a of a separable value, not yet expanded: its sum over every
    axis (a sum of squares) is then one Gram form, Σᵣₛ Cᵣ ⊗ Cₛ · Σ Dᵣ Dₛ
    (`_reduce_square`), instead of a product per pair of terms."""

    __slots__ = ("a", "aval")

    def __init__(self, a: _Sep, aval):
        self.a, self.aval = a, aval


def _reduce_square(square: _SepSquare, m: int, data: _Data) -> _Poly:
    """Σ over every axis of a ⊙ a: the moments Mᵣₛ = Σ Dᵣ Dₛ over the axes on which no
    C varies (the data's), then, per pair of degrees, one contraction of the stacked
    C's with them over the terms and the remaining (small) axes."""
    a = square.a
    shape = a.shape
    common = jnp.broadcast_shapes(*(_c_shape(c) for c, _ in a.terms))
    width = math.prod(common)
    data_axes = tuple(i for i, size in enumerate(common) if size == 1)
    rank = len(a.terms)

    def moment(d):
        d_shape = _d_shape(d, len(shape))
        summed = tuple(i for i in data_axes if d_shape[i] != 1)
        factor = math.prod(shape[i] for i in data_axes if d_shape[i] == 1)
        if d is None:
            reduced = jnp.ones((1,) * len(shape), a.dtype)
        elif summed:
            reduced = data.op(("sum", id(d), summed), (d,), lambda: jnp.sum(d, axis=summed, keepdims=True))
        else:
            reduced = d
        return jnp.broadcast_to(reduced * factor if factor != 1 else reduced, common).reshape(width)

    rows = []
    for r in range(rank):
        row = []
        for s in range(rank):
            if s < r:
                row.append(rows[s][r])
            else:
                row.append(moment(data.mul(a.terms[r][1], a.terms[s][1])))
        rows.append(row)
    moments = jnp.stack([jnp.stack(row) for row in rows])  # (R, R, |A|)
    degrees = sorted({k for c, _ in a.terms for k in c})
    stacked = {
        k: jnp.stack(
            [
                jnp.broadcast_to(c[k], (m**k, *common)).reshape(m**k, width)
                if k in c
                else jnp.zeros((m**k, width), a.dtype)
                for c, _ in a.terms
            ]
        )
        for k in degrees
    }
    terms: dict = {}
    for ka in degrees:
        for kb in degrees:
            k = ka + kb
            if k > _MAX_DEGREE:
                raise NotPolynomial(f"degree {k} > {_MAX_DEGREE}")
            weighted = jnp.einsum("rsa,sza->rza", moments, stacked[kb])
            product = jnp.einsum("rya,rza->yz", stacked[ka], weighted).reshape(m**k)
            data.counter.poly += 2 * rank * width * m**kb * (rank + m**ka)
            terms[k] = terms[k] + product if k in terms else product
    return _Poly(terms, (), a.dtype)


def _sep_dot_general(eqn, values: list, data: _Data) -> _Sep | None:
    """A product of data with a small polynomial (`v @ R.T`, `R @ v.T`), as one term
    per index of the contracted axes: Σⱼ R[:, j] ⊗ v[:, j]. None when there are batch
    axes, both operands depend on x, or the contraction is longer than `_MAX_UNROLL`."""
    (contracting, batch), aval = eqn.params["dimension_numbers"], eqn.outvars[0].aval
    if (
        any(batch)
        or sum(isinstance(v, _Poly) for v in values) != 1
        or any(_x_dependent(v) and not isinstance(v, _Poly) for v in values)
    ):
        return None
    position = 0 if isinstance(values[0], _Poly) else 1
    poly, other = values[position], jnp.asarray(values[1 - position])
    poly_axes, data_axes = contracting[position], contracting[1 - position]
    sizes = [poly.shape[i] for i in poly_axes]
    if math.prod(sizes) > _MAX_UNROLL:
        return None
    poly_free = [i for i in range(len(poly.shape)) if i not in poly_axes]
    data_free = [i for i in range(other.ndim) if i not in data_axes]
    n_poly, n_data = len(poly_free), len(data_free)
    terms = []
    for index in it.product(*(range(size) for size in sizes)):
        at_poly = dict(zip(poly_axes, index))
        at_data = dict(zip(data_axes, index))
        take = tuple(at_poly.get(i, slice(None)) for i in range(len(poly.shape)))
        c = {}
        for k, t in poly.terms.items():
            taken = t[(slice(None), *take)]
            shape = (*taken.shape[1:], *(1,) * n_data) if position == 0 else ((1,) * n_data + taken.shape[1:])
            c[k] = taken.reshape(taken.shape[0], *shape)
        take_d = tuple(at_data.get(i, slice(None)) for i in range(other.ndim))
        d = data.op(("index", id(other), tuple(sorted(at_data.items()))), (other,), lambda t=take_d: other[t])
        d_shape = ((1,) * n_poly + jnp.shape(d)) if position == 0 else (jnp.shape(d) + (1,) * n_poly)
        terms.append((c, data.reshape(d, d_shape)))
    return _merge(terms, aval.shape, aval.dtype)


def _is_full_self_contraction(eqn, values: list) -> bool:
    """Whether a `dot_general` is Σ e ⊙ e over every axis of one small separable e."""
    contracting, batch = eqn.params["dimension_numbers"]
    a, b = values
    return (
        a is b
        and isinstance(a, _Sep)
        and _small(a)
        and not any(batch)
        and tuple(contracting[0]) == tuple(contracting[1])
        and sorted(contracting[0]) == list(range(len(a.shape)))
    )


def _x_dependent(value) -> bool:
    return isinstance(value, (_Poly, _Sep, _Product, _SepSquare))


def _separable(eqn, values: list, m: int, data: _Data) -> list | None:
    """The equation on separable values, or None where the rules above do not apply
    (the caller then expands them)."""
    name = eqn.primitive.name
    aval = eqn.outvars[0].aval
    x = [_x_dependent(v) for v in values]
    if name == "broadcast_in_dim" and len(values) == 1 and x[0]:
        return [_sep_broadcast(_as_sep(values[0], aval), eqn, data)]
    if name == "dot_general" and _is_full_self_contraction(eqn, values):
        return [_reduce_square(_SepSquare(values[0], aval), m, data)]  # einsum("ni,ni->", e, e)
    if (
        name == "dot_general"
        and any(x)
        and not all(x)
        and eqn.params.get("preferred_element_type") in (None, aval.dtype)
    ):
        data_operand = values[0] if not x[0] else values[1]
        if math.prod(jnp.shape(data_operand)) > _MAX_SEPARABLE_C:  # data-sized: keep its axes out
            out = _sep_dot_general(eqn, values, data)
            return None if out is None else [out]
    if not any(isinstance(v, _Sep) for v in values):
        return None
    first = values[0]
    if (name == "squeeze" or (name == "reshape" and eqn.params.get("dimensions") is None)) and len(values) == 1:
        out = _unit_reshape(first, tuple(aval.shape), data)
        return None if out is None else [out]
    if name == "transpose":
        return [_sep_transpose(first, eqn, data)]
    if name == "slice":
        return [_sep_slice(first, eqn, data)]
    if name == "concatenate":
        return [_sep_concatenate(values, eqn, data)]
    if name in ("add", "add_any"):
        return [_sep_add(values, (1, 1), eqn)]
    if name == "sub":
        return [_sep_add(values, (1, -1), eqn)]
    if name == "neg":
        return [_Sep([({k: -t for k, t in c.items()}, d) for c, d in first.terms], first.shape, first.dtype)]
    if name == "copy":
        return [first]
    if name == "mul":
        if values[0] is values[1] and _small(first):
            return [_SepSquare(first, aval)]  # e * e, as e ** 2
        if all(x):
            a, b = (_as_sep(v, aval) for v in values)
            return [_sep_multiply(a, b, aval, m, data)] if _small(a) and _small(b) else None
        sep, factor = (values[0], values[1]) if x[0] else (values[1], values[0])
        return [_sep_scale(sep, factor, tuple(aval.shape), data)]
    if name == "div" and x[0] and not x[1]:
        return [_sep_scale(first, values[1], tuple(aval.shape), data, divide=True)]
    if name in ("integer_pow", "square"):
        exponent = 2 if name == "square" else eqn.params["y"]
        if exponent not in (2, 3, 4) or not _small(first):
            return None
        if exponent == 2:
            return [_SepSquare(first, aval)]
        out = _sep_multiply(first, first, aval, m, data)
        for _ in range(exponent - 2):
            out = _sep_multiply(out, first, aval, m, data) if _small(out) else None
            if out is None:
                return None
        return [out]
    if name == "reduce_sum":
        return [_sep_reduce_sum(first, eqn, data)]
    return None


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
        if (
            name == "reduce_sum"
            and isinstance(values[0], _SepSquare)
            and len(eqn.params["axes"]) == len(values[0].aval.shape)
        ):
            env[eqn.outvars[0]] = _reduce_square(values[0], m, counter.data)
            continue
        if name == "reduce_sum" and isinstance(values[0], _Product):
            env[eqn.outvars[0]] = _reduce_product(eqn, values[0], m, counter)
            continue
        if (
            name == "mul"
            and sum(isinstance(v, _Product) for v in values) == 1
            and sum(_x_dependent(v) for v in values) == 1
        ):  # a product scaled by data (a product of products is expanded below)
            scaled = _scale_product(eqn, values, m, counter)
            if scaled is not None:
                env[eqn.outvars[0]] = scaled
                continue
        values = [_expand(v, m, counter) for v in values]
        if name not in _CALLS:
            separable = _separable(eqn, values, m, counter.data)
            if separable is not None:
                for var, value in zip(eqn.outvars, separable):
                    env[var] = value
                continue
            values = [_materialise(v, m, counter) if isinstance(v, _Sep) else v for v in values]
        if not any(isinstance(v, _Poly | _Sep) for v in values):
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
            elif name in ("integer_pow", "square") and eqn.params.get("y", 2) >= 0:
                (base,) = values
                assert isinstance(base, _Poly)  # separable values were expanded above
                outs = [_power(eqn, base, eqn.params.get("y", 2), m, counter)]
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
    if isinstance(out, _Sep):
        out = _materialise(out, m, counter)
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


def evaluate(coefficients: dict, x0, x) -> jax.Array:
    """Σₖ Σ_α cₖ,α (x − x₀)^α over the symmetric monomials α of each degree k."""
    delta = x - x0
    monomials = _monomial_values(delta, delta.size, max(coefficients))
    return jnp.asarray(sum(jnp.sum(c * monomials[k]) for k, c in coefficients.items()))


class _Compressed(eqx.Module):
    """The compressed objective fn(y, (coefficients, x0)): the polynomial at y's leaves."""

    def __call__(self, y, data) -> jax.Array:
        coefficients, x0 = data
        leaves, _, _ = _float_leaves(y)
        x = jnp.concatenate([jnp.ravel(leaf).astype(x0.dtype) for leaf in leaves])
        return evaluate(coefficients, x0, x)


def compress(fn: Callable, y0: PyTree, args: Any, tangent_dim: int, force: bool = False):
    """`(compressed_fn, compressed_args)` for `fn` at `y0`, or `None` to use `fn` as it is.

    Called while the solve is traced (`mj.minimise` is jitted), so the tensors are
    operations of the compiled solve, computed once per solve. The decision comes
    first and builds nothing (`decide`).

    **Arguments:**

    - `fn`, `y0`, `args`: as for `mj.minimise` (without `has_aux`).
    - `tangent_dim`: the dimension of the chart (for the cost estimate).
    - `force`: compress whenever it is exact, whatever the cost estimate says.
    """
    if not decide(fn, y0, args, tangent_dim, force):
        return None
    found = polynomial_terms(fn, y0, args)
    if found is None:  # the decision was cached for a closure whose jaxpr has changed since
        return None
    terms, x0, _ = found
    return _Compressed(), (fold_terms(terms, x0.size), x0)


def agreement(fn: Callable, args: Any, y: PyTree, compressed_args, compressed_value):
    """The user's objective at `y` and whether the compressed one agrees with it there.

    The evidence that the compression kept the objective, in the compiled solve: the two
    values must agree to the rounding level of the polynomial's evaluation, a few ulps of
    Σ|cₖ,α|·|δ^α| (the size of the terms whose sum it is) and of the value itself.

    **Returns:**

    `(value, agrees)`: `fn(y, args)` and a boolean scalar.
    """
    coefficients, x0 = compressed_args
    value = fn(y, args)
    leaves, _, _ = _float_leaves(y)
    delta = jnp.concatenate([jnp.ravel(leaf).astype(x0.dtype) for leaf in leaves]) - x0
    magnitude = evaluate({k: jnp.abs(c) for k, c in coefficients.items()}, jnp.zeros_like(x0), jnp.abs(delta))
    tolerance = 64 * jnp.finfo(x0.dtype).eps * (magnitude + jnp.abs(value))
    return value, jnp.abs(value - compressed_value) <= tolerance


# Decisions made, per objective and the shapes and dtypes of its inputs. Bounded; an
# objective that cannot be hashed (an equinox Module holding arrays) is decided anew.
_DECISIONS: dict = {}
_MAX_DECISIONS = 256


def _signature(tree: PyTree):
    leaves, treedef = jax.tree.flatten(tree)
    return treedef, tuple((np.shape(leaf), jnp.result_type(leaf)) for leaf in leaves)


def decide(fn: Callable, y0: PyTree, args: Any, tangent_dim: int, force: bool = False) -> bool:
    """Whether to compress: `fn` is exactly a polynomial of degree ≤ `_MAX_DEGREE`, its
    tensors are within `_MAX_TENSOR`, and (unless `force`) the compressed solve is
    estimated cheaper (`_worth_it`).

    Bounded before it starts: the size cap is applied to the point's dimension first,
    so a pose graph (thousands of leaves) is refused from its shapes alone, and the
    interpretation runs under `jax.eval_shape`, which allocates nothing. Automatically
    (`force=False`) only in double precision. The result is
    cached per objective and input shapes. An exception of the interpreter other than
    "not a polynomial" is a defect of the compression, never of the user's objective:
    it gives one warning and the plain path.
    """
    leaves, _, _ = _float_leaves(y0)
    m = sum(math.prod(np.shape(leaf)) for leaf in leaves)
    if m == 0 or m**2 > _MAX_TENSOR:  # no leaves, or even a quadratic's tensor too large
        return False
    if not force and jnp.result_type(*leaves) != jnp.float64:
        # The expanded polynomial's value near the solution is a difference of its terms:
        # single precision loses it to cancellation, so only `compress=True` asks for it.
        return False
    try:
        key = (fn, _signature(y0), _signature(args), tangent_dim, force)
        hash(key)
    except TypeError:
        key = None
    if key is not None and key in _DECISIONS:
        return _DECISIONS[key]
    outcome = []

    def analyse(y, a):
        found = polynomial_terms(fn, y, a)
        if found is None:
            outcome.append(False)
        else:
            terms, _, counter = found
            tensor = m ** max(terms)
            coefficients = sum(math.comb(m + k - 1, k) for k in terms)
            outcome.append(
                tensor <= _MAX_TENSOR
                and counter.poly <= _MAX_WORK
                and (force or _worth_it(counter, coefficients, tangent_dim))
            )
        return 0

    try:
        jax.eval_shape(analyse, y0, args)
    except Exception as error:  # noqa: BLE001 (any defect of the interpreter: the plain path)
        warnings.warn(
            f"manifold_jax: the compression analysis failed ({type(error).__name__}: {error}); "
            "solving the objective as written (compress=False skips the analysis).",
            RuntimeWarning,
            stacklevel=4,
        )
        outcome = [False]
    if key is not None:
        if len(_DECISIONS) >= _MAX_DECISIONS:
            _DECISIONS.pop(next(iter(_DECISIONS)))
        _DECISIONS[key] = outcome[0]
    return outcome[0]


def _worth_it(counter: _Counter, coefficients: int, tangent_dim: int) -> bool:
    """Compress when a plain solve would cost more than the compressed one.

    A plain step differentiates the objective forward-over-reverse, about
    `_PASSES_PER_DIRECTION` evaluations per tangent direction, over `_STEPS` steps;
    the compressed solve pays the polynomial arithmetic once and then the same passes
    over the polynomial's coefficients, each pass `_WORK_PER_COEFFICIENT` operations per
    coefficient (the monomials and their derivatives). The constants are set so that
    the choice matches `python benchmarks/compress.py` (compressed against plain at
    20 and 2000 points, SO(3) and SE(3)).
    """
    passes = _STEPS * _PASSES_PER_DIRECTION * tangent_dim
    plain = passes * counter.forward
    compressed = counter.poly * _POLY_WEIGHT + passes * coefficients * _WORK_PER_COEFFICIENT
    return compressed < plain
