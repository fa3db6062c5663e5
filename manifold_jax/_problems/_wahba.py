"""Wahba's problem: the data, its cost, the closed form and the uniqueness test of
`manifold_jax.objectives` (whose docstring gives the method)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.core import Tracer
from jaxtyping import Array, ArrayLike, Float, Scalar

from .._manifolds._so3 import SO3
from .._numerics import scaled_norm


class WahbaData(eqx.Module):
    """A Wahba problem reduced to three point pairs, from `wahba_data`.

    - `u`, `v`: the three equivalent pairs, as rows: shape (*batch, 3, 3).
    - `offset`: the part of the cost no rotation can remove, shape (*batch,).
    """

    u: Float[ArrayLike, "*batch 3 3"]
    v: Float[ArrayLike, "*batch 3 3"]
    offset: Float[ArrayLike, "*batch"]


def _namespace(*arrays):
    return np if all(isinstance(x, np.ndarray) for x in arrays if x is not None) else jnp


def _refuse(xp, token, bad, message: str, name: str = "wahba_data"):
    """A `ValueError` naming the first bad problem when `bad` (*batch,) is concrete,
    else (traced) an `eqx.error_if` on `token`. Returns `token`."""
    if xp is np or not isinstance(bad, Tracer):
        bad = np.asarray(bad)
        if bad.any():
            where = np.unravel_index(np.flatnonzero(bad)[0], bad.shape) if bad.ndim else ()
            raise ValueError(f"{name}: {message}" + (f" (problem {tuple(map(int, where))})" if where else ""))
        return token
    return eqx.error_if(token, jnp.any(bad), f"{name}: {message}")


def _weights(xp, u, weights, name: str = "wahba_data"):
    """The weights as an array of u's batch shape (*batch, n), checked as scipy checks
    them: none negative, at most one infinite per problem (`ValueError`, or under a
    trace an `eqx.error_if`). NaN passes through and makes the problem NaN."""
    w = xp.asarray(weights)
    w = xp.broadcast_to(w, u.shape[:-1]).astype(xp.result_type(w.dtype, u.dtype))
    w = _refuse(xp, w, xp.any(w < 0, axis=-1), "weights must be non-negative", name)
    w = _refuse(xp, w, xp.sum(xp.isposinf(w), axis=-1) > 1, "at most one weight per problem may be infinite", name)
    return w


def _norm(xp, x):
    # Under JAX with a zero (not NaN) derivative at 0, for the safe branches below.
    return scaled_norm(x) if xp is jnp else np.linalg.norm(x, axis=-1)


def _primary(xp, u, v, w):
    """scipy's constrained form of a problem with a primary pair (`wahba_data`).

    Returns `has_primary` (*batch), the unit directions `a` = û_p, `b` = v̂_p, the
    other weighted pairs √w·u, √w·v projected onto the planes ⟂ a and ⟂ b (the
    primary one zero), the finite weights (∞ replaced by 0), the along-axis part of
    the cost, Σ w (u·a − v·b)², fixed by R b = a, the scale Σ w|u||v| and the mask
    of the primary row (*batch, n, 1). Rows without a primary pair get
    harmless values (1s), so that no branch has a NaN in its derivative.
    """
    n = u.shape[-2]
    infinite = xp.isposinf(w) if n > 1 else xp.ones(w.shape, bool)
    has_primary = xp.any(infinite, axis=-1)
    finite = xp.where(xp.isposinf(w), 0, w)
    index = xp.argmax(infinite, axis=-1)[..., None, None]
    one = xp.ones(u.shape[:-2] + (3,), u.dtype)
    pick = lambda x: xp.where(has_primary[..., None], xp.take_along_axis(x, index, axis=-2)[..., 0, :], one)
    u_primary, v_primary = pick(u), pick(v)
    zero = (xp.max(xp.abs(u_primary), axis=-1) == 0) | (xp.max(xp.abs(v_primary), axis=-1) == 0)
    u_primary = _refuse(xp, u_primary, zero, "the pair with the infinite weight (or a single pair) has a zero vector")
    # Scaled by the largest entry before normalising: no overflow for any finite size.
    unit = lambda x: (lambda y: y / _norm(xp, y)[..., None])(x / xp.max(xp.abs(x), axis=-1, keepdims=True))
    a, b = unit(u_primary), unit(v_primary)
    root = xp.sqrt(finite)[..., None]
    wu, wv = root * u, root * v
    along_u = xp.sum(wu * a[..., None, :], axis=-1)
    along_v = xp.sum(wv * b[..., None, :], axis=-1)
    extra = xp.sum((along_u - along_v) ** 2, axis=-1)
    # The primary pair itself, projected, is rounding noise: it is left out.
    primary_row = (np.arange(n) == index[..., 0])[..., None]  # (*batch, n, 1)
    u_plane = xp.where(primary_row, 0, wu - along_u[..., None] * a[..., None, :])
    v_plane = xp.where(primary_row, 0, wv - along_v[..., None] * b[..., None, :])
    # A bound on the scale of the secondary information, Σ w|u||v| ≥ σ₁(B⟂).
    scale = xp.sum(_norm(xp, wu) * _norm(xp, wv), axis=-1)
    return has_primary, a, b, u_plane, v_plane, finite, extra, scale, primary_row


def wahba_data(
    u: Float[ArrayLike, "*batch n 3"],
    v: Float[ArrayLike, "*batch n 3"],
    weights: Float[ArrayLike, "*batch n"] | None = None,
) -> WahbaData:
    """The three-point form of the objective Σₖ wₖ |uₖ − R vₖ|² (see the module).

    NumPy inputs are reduced with NumPy, in their own precision (float64 on the host
    before a float32 solve, say) and give NumPy outputs; anything else with JAX. Under
    JAX the result is differentiable with respect to u, v and the weights where the
    v's span R³ (the derivative of the QR factorisation is undefined for rank-deficient A).

    **Weights, as in scipy's `Rotation.align_vectors`.** Negative weights raise a
    `ValueError` (under a trace, an `eqx.error_if`); so do two infinite weights in one
    problem. One infinite weight wₚ = ∞ makes its pair a constraint, R v̂ₚ = ûₚ
    exactly (the directions; their lengths do not matter), and the other pairs are
    fitted by the rotation about ûₚ that minimises their cost: scipy's
    "align-constrain" answer. A problem of a single pair (n = 1) is treated the same
    way, as scipy does. Both are reduced exactly: with a = ûₚ, b = v̂ₚ and the other
    pairs projected onto the planes ⟂ a and ⟂ b (B⟂ = Σ w u⟂ v⟂ᵀ), the three-point
    problem of the pairs (u⟂, v⟂) and (√W a, √W b), W = 2 Σ w|u||v| ≥ 2σ₁(B⟂), has
    the SVD basis (a, b) with the largest singular value, so its minimisers over all
    of SO(3) are exactly the constrained ones, and the offset carries the along-axis
    residuals Σ w (u·a − v·b)². `wahba_cost` is then the finite part of the cost
    (scipy's `rssd`², the infinite pair left out) at every rotation with R b = a, and
    a surrogate that grows away from them elsewhere.

    **When the twist about the primary pair is free** (a single pair, or none of the
    other pairs with a component ⟂ the axis: B⟂ = 0 exactly), the minimiser returned
    is the shortest rotation taking b onto a, as in scipy: B⟂ is replaced by W/2 ·
    P_a P_b (P the projections ⟂ a, ⟂ b), whose constrained maximiser is the rotation
    of largest trace, i.e. of smallest angle; the offset is corrected so that the cost
    at it is the true one. Otherwise, when several finite pairs leave a twist free
    (parallel pairs, all weights zero), the problem has a circle of minimisers and the
    solver returns one of them, depending on its path: `wahba_uniqueness` tells.

    ```python
    import jax
    import jax.numpy as jnp
    import manifold_jax as mj
    from manifold_jax.objectives import wahba_cost, wahba_data

    v = jax.random.normal(jax.random.key(0), (20, 3))                # shape (n, 3)
    u = mj.SO3.exp(jnp.array([0.1, 0.2, 0.3])).apply(v)
    data = wahba_data(u, v)
    sol = mj.minimise(wahba_cost, mj.SO3.identity(), data)
    ```
    """
    xp = _namespace(u, v, weights)
    u, v = xp.asarray(u), xp.asarray(v)
    n = u.shape[-2]
    if weights is None and n != 1:
        return _reduce(xp, u, v, 0)
    w = _weights(xp, u, xp.ones(u.shape[:-1], u.dtype) if weights is None else weights)
    has_primary, a, b, u_plane, v_plane, finite, extra, scale, primary_row = _primary(xp, u, v, w)
    root = xp.sqrt(finite)[..., None]
    if xp is np and not has_primary.any():
        return _reduce(xp, root * u, root * v, 0)
    free = xp.all(xp.swapaxes(u_plane, -1, -2) @ v_plane == 0, axis=(-1, -2)) & has_primary
    weight = xp.where(scale > 0, 2 * scale, 1)
    if xp is jnp:
        weight = jax.lax.stop_gradient(weight)  # the constrained minimisers do not depend on it
    lift = lambda x, axis: xp.where(primary_row, xp.sqrt(weight)[..., None, None] * axis[..., None, :], x)
    u_primary, v_primary = lift(u_plane, a), lift(v_plane, b)
    # The tie-break of a free twist: pairs √c (P_a eᵢ, P_b eᵢ), c = W/2 (zero elsewhere).
    eye = xp.eye(3, dtype=u.dtype)
    c = xp.where(free, weight / 2, 0)
    tie_u = xp.sqrt(c)[..., None, None] * (eye - a[..., :, None] * a[..., None, :])
    tie_v = xp.sqrt(c)[..., None, None] * (eye - b[..., :, None] * b[..., None, :])
    # Their cost at the shortest rotation R: c (tr P_a + tr P_b − 2 tr(R P_b)) = 2c (1 − a·b).
    tie_offset = 2 * c * (1 - xp.sum(a * b, axis=-1))
    primary = has_primary[..., None, None]
    u_all = xp.concatenate([xp.where(primary, u_primary, root * u), tie_u], axis=-2)
    v_all = xp.concatenate([xp.where(primary, v_primary, root * v), tie_v], axis=-2)
    return _reduce(xp, u_all, v_all, xp.where(has_primary, extra - tie_offset, 0))


def _reduce(xp, u, v, offset) -> WahbaData:
    """The three-point form of Σ |u − R v|² over the rows of (already weighted) u, v."""
    q, t = xp.linalg.qr(v, mode="reduced")
    u_reduced = xp.swapaxes(q, -1, -2) @ u
    # The residual itself, not |C|² − |QᵀC|²: the same number without the cancellation.
    offset = offset + ((u - q @ u_reduced) ** 2).sum((-1, -2))
    # Fewer than three points: QR gives fewer rows; zero rows add nothing to the cost.
    missing = 3 - t.shape[-2]
    if missing > 0:
        pad = [(0, 0)] * (t.ndim - 2) + [(0, missing), (0, 0)]
        u_reduced, t = xp.pad(u_reduced, pad), xp.pad(t, pad)
    # Balanced: |c U − R T/c|² = |U − R T|² − (|U| − |T|)² with c² = |T|/|U| (the cross
    # term tr(Rᵀ UᵀT) does not change). With u and v of very different sizes (u × 1e-10,
    # say), U − R T computes the small U as a rounding error of the large T, and the
    # chart gradient, which depends only on U·T, loses its digits; balanced, both sides
    # are √(|U||T|) and it keeps them. The value is the same cost.
    size_u, size_v = _frobenius(xp, u_reduced), _frobenius(xp, t)
    usable = (size_u > 0) & (size_v > 0) & xp.isfinite(size_u) & xp.isfinite(size_v)
    # The part of the cost that depends on R is at most 2|U||T|: below the smallest
    # normal float over eps, its rounding (and under XLA, which flushes subnormals, its
    # every derivative) is lost, and no solve can find or certify the minimiser.
    finfo = np.finfo(np.dtype(u_reduced.dtype))
    floor = finfo.tiny / finfo.eps
    below = usable & (size_u < xp.where(usable, floor / xp.where(usable, size_v, 1), 0))
    message = (
        "the data are too small for the cost to be resolved in this precision (Σ w|u||v| below "
        "the smallest normal float over eps); scale u, v or the weights by a positive factor, "
        "which does not change the rotation"
    )
    size_u = _refuse(xp, size_u, below, message)
    ratio = xp.sqrt(xp.where(usable, size_v, 1)) / xp.sqrt(xp.where(usable, size_u, 1))
    if xp is jnp:
        ratio = jax.lax.stop_gradient(ratio)  # the cost does not depend on it
    offset = offset + xp.where(usable, (size_u - size_v) ** 2, 0)
    return WahbaData(u=u_reduced * ratio[..., None, None], v=t / ratio[..., None, None], offset=offset)


def _frobenius(xp, x):
    """|x|_F over the last two axes, for any finite magnitude (scaled before squaring;
    under JAX with a zero derivative at 0)."""
    flat = x.reshape(*x.shape[:-2], -1)
    if xp is jnp:
        return scaled_norm(flat)
    scale = np.max(np.abs(flat), axis=-1, initial=0.0)
    scale = np.where((scale > 0) & np.isfinite(scale), scale, 1)
    return np.linalg.norm(flat / scale[..., None], axis=-1) * scale


def wahba_uniqueness(
    u: Float[ArrayLike, "*batch n 3"],
    v: Float[ArrayLike, "*batch n 3"],
    weights: Float[ArrayLike, "*batch n"] | None = None,
) -> Float[np.ndarray | Array, "*batch"]:
    """How well the data fix the minimiser of Σ w|u − R v|²: (s₂ + d s₃)/s₁ ∈ [0, 2].

    With B = Σ w u vᵀ = U diag(s₁, s₂, s₃) Vᵀ (s₁ ≥ s₂ ≥ s₃ ≥ 0) and d = det U det V,
    the minimiser is R = U diag(1, 1, d) Vᵀ, and the chart Hessian of the cost there
    has the eigenvalues 2(s₂ + d s₃), 2(s₁ + d s₃), 2(s₁ + s₂): the smallest is the
    first, and the minimiser is unique exactly when it is positive (Markley 1988;
    otherwise a whole circle of rotations attains the minimum). So the ratio is 0
    for all-zero weights, a single pair, parallel pairs, or a reflection-like B with
    s₂ = s₃ and d = −1, and it bounds how far rounding of relative size eps in the
    data can move the minimiser: about eps / ratio rad. 0 where s₁ = 0.

    With an infinite weight (or a single pair) the minimiser is constrained to
    R b = a (`wahba_data`), and the ratio is that of the constrained problem:
    (σ₁ + d σ₂) / Σ w|u||v| over the singular values σ of B⟂, the other pairs
    projected onto the planes ⟂ a, ⟂ b, with their own orientation sign d (0 when
    the twist about a is free, as for a single pair, whatever `wahba_data` returns).
    NumPy in, NumPy out; otherwise JAX. NaN for a problem with NaN.
    """
    xp = _namespace(u, v, weights)
    u, v = xp.asarray(u), xp.asarray(v)
    w = _weights(xp, u, xp.ones(u.shape[:-1], u.dtype) if weights is None else weights)
    has_primary, a, b, u_plane, v_plane, finite, _, scale, _ = _primary(xp, u, v, w)
    root = xp.sqrt(finite)[..., None]
    wu = xp.where(has_primary[..., None, None], u_plane, root * u)
    wv = xp.where(has_primary[..., None, None], v_plane, root * v)
    matrix = xp.swapaxes(wu, -1, -2) @ wv
    # The SVD of a matrix with NaN or inf is not needed, and LAPACK may not finish it.
    finite_matrix = xp.all(xp.isfinite(matrix), axis=(-1, -2))
    left, s, right = xp.linalg.svd(xp.where(finite_matrix[..., None, None], matrix, 0))
    d = xp.sign(xp.linalg.det(left) * xp.linalg.det(right))
    # Constrained: B⟂ maps b onto 0 and a is ⟂ its range, so its in-plane singular
    # pairs (s₁, s₂) belong to rotations with R b = a exactly when the bases
    # (U₁, U₂, a) and (V₁, V₂, b) have the same orientation: that is the sign here.
    # (The third singular vectors of B⟂ are ±a, ±b with an arbitrary sign.)
    with_axis = lambda basis, axis: xp.linalg.det(xp.stack([basis[..., :, 0], basis[..., :, 1], axis], axis=-1))
    d_plane = xp.sign(with_axis(left, a) * with_axis(xp.swapaxes(right, -1, -2), b))
    margin = xp.where(has_primary, s[..., 0] + d_plane * s[..., 1], s[..., 1] + d * s[..., 2])
    reference = xp.where(has_primary, scale, s[..., 0])
    ratio = xp.where(reference > 0, margin / xp.where(reference > 0, reference, 1), 0)
    # (Rounding can leave a free twist's margin a few eps below 0.)
    return xp.where(finite_matrix, xp.maximum(ratio, 0), xp.nan)


def wahba_svd(
    u: Float[ArrayLike, "*batch n 3"],
    v: Float[ArrayLike, "*batch n 3"],
    weights: Float[ArrayLike, "*batch n"] | None = None,
) -> Float[np.ndarray | Array, "*batch 3 3"]:
    """The minimiser of Σₖ wₖ |uₖ − R vₖ|² in closed form, as a rotation matrix:
    R = U diag(1, 1, d) Vᵀ from the SVD B = Σ w u vᵀ = U S Vᵀ, d = det U det V
    (Markley 1988; Kabsch's method with the determinant fixed so that R is a rotation).

    The yardstick of the solver on Wahba's problem, and the answer to use when that is
    the whole problem. NumPy inputs give NumPy outputs in their own precision; anything
    else is computed with JAX, batched over the leading axes, under `jit`/`vmap`, and
    differentiable where the singular values are distinct (where the minimiser is
    unique and depends smoothly on the data: `wahba_uniqueness`).

    **Arguments:**

    - `u`, `v`: the pairs as rows, shape (*batch, n, 3); R maps the v's onto the u's.
    - `weights`: finite and ≥ 0, shape (*batch, n) (broadcast); default 1. An infinite
        weight is a constraint, which this closed form does not have: a `ValueError`
        (under a trace, an `eqx.error_if`); `wahba_data` handles it.

    **Returns:** the rotation matrices, shape (*batch, 3, 3); NaN for a problem with a
    NaN or infinity in it. Where B does not fix a unique minimiser (s₂ + d s₃ = 0), one
    of the minimisers.

    ```python
    import jax
    import manifold_jax as mj

    u, v = jax.random.normal(jax.random.key(0), (2, 20, 3))          # each (n, 3)
    rotation = mj.objectives.wahba_svd(u, v)
    U, V = jax.random.normal(jax.random.key(1), (2, 8, 20, 3))       # (batch, n, 3)
    w = jax.random.uniform(jax.random.key(2), (8, 20))               # (batch, n)
    rotations = mj.objectives.wahba_svd(U, V, w)
    ```
    """
    xp = _namespace(u, v, weights)
    u, v = xp.asarray(u), xp.asarray(v)
    if u.ndim < 2 or u.shape[-1] != 3 or v.shape[-2:] != u.shape[-2:]:
        raise ValueError(f"wahba_svd: u and v must both have shape (*batch, n, 3); got {u.shape} and {v.shape}")
    if weights is not None:
        w = _weights(xp, u, weights, "wahba_svd")
        message = "weights must be finite (an infinite one is a constraint: wahba_data and a solve)"
        w = _refuse(xp, w, xp.any(xp.isinf(w), axis=-1), message, "wahba_svd")
        u = w[..., None] * u
    matrix = xp.swapaxes(u, -1, -2) @ v
    # LAPACK's SVD may not finish on a matrix with NaN or inf: such a problem is NaN.
    finite = xp.all(xp.isfinite(matrix), axis=(-1, -2))[..., None, None]
    left, _, right = xp.linalg.svd(xp.where(finite, matrix, 0))
    d = xp.sign(xp.linalg.det(left) * xp.linalg.det(right))
    signs = xp.stack([xp.ones_like(d), xp.ones_like(d), d], axis=-1)
    return xp.where(finite, (left * signs[..., None, :]) @ right, xp.nan)


def wahba_cost(rotation: SO3, data: WahbaData) -> Float[Scalar, "*batch"]:
    """Σ w|u − R v|² from `wahba_data`: the offset plus three squared residuals,
    O(1) in the number of points. Batched rotations and data broadcast to a batch of
    costs."""
    residual = data.u - jnp.swapaxes(rotation.as_matrix() @ jnp.swapaxes(data.v, -1, -2), -1, -2)
    return jnp.asarray(data.offset) + jnp.sum(residual**2, axis=(-1, -2))
