"""The Hessian-free trust-region step, for tangent spaces too large for a dense H.

The dense path (`_trust_region.py`) builds the chart Hessian with n derivative passes
and diagonalises it: O(n) passes and O(n³) work per step, unusable past a few hundred
rotations. What a trust-region Newton method needs is only g and the action of H, and
the chart pull-back gives H·v by one forward-over-reverse pass (`chart_hvp`), never
forming H. This module holds the pieces the solver's operator path is made of:

- `steihaug`: Steihaug–Toint truncated conjugate gradients for min gᵀp + ½pᵀHp over
  |p| ≤ Δ (Steihaug 1983; Toint 1981; Nocedal & Wright, Algorithm 7.2), preconditioned,
  with exits at negative curvature, at the boundary and at a relative residual.
- `block_diagonal` and `BlockPreconditioner`: the block-Jacobi preconditioner built
  from the per-variable diagonal blocks (3×3 per rotation, 6×6 per pose).
- `lanczos_extremes`: estimates of the extreme eigenvalues of H from a fixed start,
  the operator path's evidence that a point is not a saddle.

**The trust region is Euclidean** (|p|₂ ≤ Δ, radians for a rotation), as on the dense
path, so that the radius, its updates and the charts' `step_limit` mean the same on
both paths. Steihaug's own analysis uses the preconditioner's norm, in which the CG
iterates grow monotonically; in the Euclidean norm they need not, so the boundary exit
is the first iterate that would leave the region, cut back onto it along its
direction. The model still falls monotonically along the CG path (each step minimises
it along a descent direction), so the step's decrease is at least that of the first,
preconditioned steepest-descent step cut to the region: the Cauchy-type decrease that
the trust-region convergence theory needs (the preconditioner's eigenvalues are
bounded, see `BlockPreconditioner`).

**Why the blocks are estimated.** Exact diagonal blocks of a general H cost b·K
Hessian-vector products for K blocks of size b: a probe that is e_a in every block
returns H_ii e_a + Σ_{j≠i} H_ij e_a, mixed with every block coupled to i, and which
blocks couple is data (the edge lists in `args`), unknown when the solver is traced.
A preconditioner only changes how fast CG converges, never the step it converges to,
the test of convergence (on the true residual) or the acceptance of a step, so an
estimate is enough, provided it is symmetric positive definite. `block_diagonal`
probes with e_a in every block times an independent random sign per block and
averages over `rounds`: each block's own contribution H_ii e_a is exact (the sign
squares to 1), the coupling terms have mean zero and shrink like 1/√rounds, at
b·rounds products per step. When the caller knows a colouring of the blocks (no two
blocks of a colour coupled), the same function with one-hot weights gives the blocks
exactly in b·(number of colours) products: `options={"block_colouring": ...}` passes
one to the solver (`probe_weights`; `mj.objectives.block_colouring` colours a graph).
On the benchmark's pose graphs the exact blocks cut the solve several-fold, with fewer
Newton steps (`python benchmarks/coupled.py`).
"""

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PyTree, Scalar, ScalarLike

from .._manifolds._manifold import is_point, tangent_dim
from .._numerics import safe_divide, safe_norm, usable_scale
from ._chart import chart_origin, pullback
from ._trust_region import FLAT_CURVATURE, FLAT_GRADIENT

# Rounds of random-sign probes for the diagonal blocks (b products each).
_PROBE_ROUNDS = 2
# Lanczos steps for the extreme-eigenvalue estimates (fewer when n is smaller).
_LANCZOS_STEPS = 40
# The largest default forcing term η: Nocedal & Wright's min(0.5, √|g|) (§7.1), which
# keeps the inexact Newton method superlinear.
_FORCING_CAP = 0.5
# Lanczos stops (breaks down) when the next β is below this many eps times the largest
# |α| or β so far: the Krylov space is exhausted to rounding.
_BREAKDOWN = 10


def chart_hvp(fn: Callable, y: PyTree, args) -> tuple[Float[Array, " n"], Callable]:
    """(g, v ↦ H v) of the objective `fn(y, args) -> (value, aux)` in the chart at `y`.

    One linearisation of the chart gradient at ω = 0 (forward-over-reverse): the
    gradient is its primal output, and each product afterwards costs one linear pass,
    about two evaluations of `fn`, without ever forming H.
    """
    chart_fn = pullback(lambda y_, a: fn(y_, a)[0], y, args)
    grad, hvp = jax.linearize(jax.grad(chart_fn), chart_origin(y))
    return grad, hvp


# -- the block-Jacobi preconditioner --------------------------------------------------


def block_index(y: PyTree) -> np.ndarray:
    """The tangent indices of each variable's block, as a static (K, b) integer array,
    padded with -1: a manifold leaf of batch shape (N,) gives N blocks of its
    `tangent_dim` (3 per rotation, 6 per pose), an array leaf one block of size 1 per
    entry (its coupling to other entries is not assumed to be small). b is the largest
    block size."""
    blocks, start = [], 0
    for leaf in jax.tree.leaves(y, is_leaf=is_point):
        size = tangent_dim(leaf)
        width = leaf.tangent_dim if is_point(leaf) else 1
        for first in range(start, start + size, width):
            blocks.append(list(range(first, first + width)))
        start += size
    b = max((len(block) for block in blocks), default=1)
    index = -np.ones((len(blocks), b), dtype=np.int64)
    for i, block in enumerate(blocks):
        index[i, : len(block)] = block
    return index


def random_sign_weights(num_blocks: int, rounds: int = _PROBE_ROUNDS, dtype=jnp.float64) -> Float[Array, "r K"]:
    """`rounds` rows of independent ±1 per block (fixed seed: every step, every run the same)."""
    signs = jax.random.rademacher(jax.random.key(0), (rounds, num_blocks))
    return signs.astype(dtype)


def probe_weights(options: dict | None, num_blocks: int, dtype) -> Float[Array, "r K"]:
    """The probe weights of `block_diagonal` for a solve's `options`: the one-hot rows
    of `options["block_colouring"]` (C, K) when given, exact blocks in b·C products;
    else `random_sign_weights`, an estimate in b·`_PROBE_ROUNDS` products.

    A colouring that couples two blocks of one colour gives wrong blocks, which only
    slows CG down: the preconditioner never changes the step CG converges to, its
    convergence test or the acceptance of a step."""
    colouring = None if options is None else options.get("block_colouring")
    if colouring is None:
        return random_sign_weights(num_blocks, dtype=dtype)
    colouring = jnp.asarray(colouring)
    if colouring.ndim != 2 or colouring.shape[1] != num_blocks:
        raise ValueError(
            f'options["block_colouring"] must have shape (colours, {num_blocks}), one column per '
            f"variable block of the point (`mj.objectives.block_colouring`); got {colouring.shape}."
        )
    return colouring.astype(dtype)


def block_diagonal(
    hvp: Callable, index: np.ndarray, weights: Float[Array, "r K"], n: int, dtype
) -> Float[Array, "K b b"]:
    """Estimates of the diagonal blocks H_ii of H from b·r products H·v.

    **Arguments:**

    - `hvp`: v ↦ H v.
    - `index`: `block_index(y)`, the tangent indices of the K blocks (b per block).
    - `weights`: (r, K). Probe (c, a) is weights[c, i]·e_a in block i, for every i; the
      estimate of block i is Σ_c weights[c, i]·[H v_(c,a)]_i / Σ_c weights[c, i]².
      Exact when, in each row, blocks with nonzero weight are never coupled (one-hot
      rows of a colouring); with random signs (`random_sign_weights`) an estimate whose
      own-block part is exact and whose coupling terms average out (see the module).

    **Returns:** (K, b, b), symmetrised; padding rows and columns (blocks narrower than
    b) are zero.
    """
    num_blocks, b = index.shape
    valid = index >= 0
    safe_index = np.where(valid, index, 0)
    rounds = weights.shape[0]

    # probes[c, a] = Σ_i weights[c, i]·e_a in block i.
    values = jnp.where(valid.T[None], weights[:, None, :], 0).astype(dtype)  # (r, b, K)
    probes = jnp.zeros((rounds, b, n), dtype).at[:, np.arange(b)[:, None], safe_index.T].add(values)
    products = jax.vmap(hvp)(probes.reshape(rounds * b, n)).reshape(rounds, b, n)
    gathered = jnp.where(valid[None, None], products[:, :, safe_index], 0)  # (r, a, K, row)
    weighted = jnp.einsum("ck,cakr->kra", weights.astype(dtype), gathered)
    blocks = weighted / jnp.sum(weights.astype(dtype) ** 2, axis=0)[:, None, None]
    blocks = 0.5 * (blocks + jnp.swapaxes(blocks, -1, -2))
    return jnp.where(valid[:, :, None] & valid[:, None, :], blocks, 0)


class BlockPreconditioner(eqx.Module):
    """M⁻¹ for the block-Jacobi preconditioner M = blockdiag(|H_ii|).

    Each block is replaced by its absolute value V|Λ|Vᵀ (so M is positive definite
    away from a minimum too), with eigenvalues clamped below at √eps times the largest
    of all blocks: a variable without curvature of its own gets the largest
    preconditioner step, bounded, instead of a division by zero.
    """

    index: Int[Array, "K b"]
    eigenvectors: Float[Array, "K b b"]
    inverse_eigenvalues: Float[Array, "K b"]

    @classmethod
    def from_blocks(cls, index: np.ndarray, blocks: Float[Array, "K b b"]) -> "BlockPreconditioner":
        largest = usable_scale(jnp.max(jnp.abs(blocks), initial=0.0))
        # Padding (blocks narrower than b) gets the largest curvature: its entries of r
        # are zero anyway, and the padded blocks keep full rank.
        valid = index >= 0
        padding = (~valid)[:, :, None] & jnp.eye(index.shape[1], dtype=bool)[None]
        blocks = jnp.where(padding, largest, blocks) / largest
        eigenvalues, eigenvectors = jnp.linalg.eigh(blocks)
        floor = jnp.sqrt(jnp.finfo(blocks.dtype).eps)
        return cls(jnp.asarray(index), eigenvectors, 1 / (largest * jnp.maximum(jnp.abs(eigenvalues), floor)))

    def __call__(self, r: Float[Array, " n"]) -> Float[Array, " n"]:
        valid = self.index >= 0
        safe_index = jnp.where(valid, self.index, 0)
        blocks = jnp.where(valid, r[safe_index], 0)
        coefficients = jnp.einsum("kab,ka->kb", self.eigenvectors, blocks) * self.inverse_eigenvalues
        z = jnp.einsum("kab,kb->ka", self.eigenvectors, coefficients)
        return jnp.zeros_like(r).at[safe_index].add(jnp.where(valid, z, 0))


# -- Steihaug–Toint CG ----------------------------------------------------------------


class SteihaugResult(eqx.Module):
    """The outcome of `steihaug`.

    - `step`: p, with |p| ≤ radius.
    - `grad_dot_step`, `curvature`: gᵀp and pᵀHp, so that the model decrease of any
      multiple t·p (a step cut by a chart's `step_limit`) is −(t·gᵀp + ½t²·pᵀHp).
    - `decrease`: m(0) − m(p) = −(gᵀp + ½pᵀHp).
    - `interior`: p is the (inexact) Newton step: the residual test was met inside the
      region, with no negative curvature met (so the Lanczos tridiagonal that CG's
      coefficients define is positive definite).
    - `negative_curvature`: a direction with dᵀHd < 0 beyond rounding was met (then p
      is on the boundary).
    - `flat_slope`: a direction of zero curvature with slope was met (p on the boundary).
    - `boundary`: p was cut onto |p| = radius.
    - `num_steps`: CG iterations (Hessian-vector products).
    - `residual_norm`: |H p + g| (by the recurrence).
    - `rounding`: the rounding level of g, below which a residual counts as solved.
    """

    step: Float[Array, " n"]
    grad_dot_step: Scalar
    curvature: Scalar
    decrease: Scalar
    interior: Bool[Array, ""]
    negative_curvature: Bool[Array, ""]
    flat_slope: Bool[Array, ""]
    boundary: Bool[Array, ""]
    num_steps: Int[Array, ""]
    residual_norm: Scalar
    rounding: Scalar


def _to_boundary(p, d, radius):
    """The τ ≥ 0 with |p + τd| = radius (|p| ≤ radius), from the stable root formula."""
    dd = d @ d
    pd = p @ d
    c = p @ p - radius**2  # ≤ 0
    disc = jnp.sqrt(jnp.maximum(pd**2 - dd * c, 0))
    # τ = (−pd + disc)/dd, written without cancellation when pd > 0.
    return jnp.where(pd > 0, safe_divide(-c, pd + disc), safe_divide(disc - pd, dd))


def steihaug(
    hvp: Callable[[Float[Array, " n"]], Float[Array, " n"]],
    grad: Float[Array, " n"],
    radius: ScalarLike,
    *,
    precondition: Callable[[Float[Array, " n"]], Float[Array, " n"]] | None = None,
    max_steps: int | None = None,
    forcing: ScalarLike | None = None,
    curvature_scale: ScalarLike | None = None,
    length: ScalarLike = 1.0,
) -> SteihaugResult:
    """Steihaug–Toint truncated CG for min gᵀp + ½pᵀHp subject to |p|₂ ≤ `radius`.

    Preconditioned CG from p = 0 on H p = −g, stopped

    - at negative curvature (dᵀHd < 0 beyond rounding): p goes to the boundary along d,
      where the model decreases without bound;
    - at a flat direction (|dᵀHd| at rounding): to the boundary if the model has a slope
      along it beyond g's rounding, else CG stops where it is (the Krylov space holds
      nothing more to solve);
    - at the boundary: the first iterate that would leave it is cut back onto it;
    - when |H p + g| ≤ η|g|, or the residual is at the rounding level of g (interior).
      A consistent singular system (a gauge freedom: g has no component along H's null
      space) is solved like any other, its Krylov space lying in H's range.
      η = `forcing`, by default the scale-free
      Eisenstat–Walker-type choice min(0.5, √|M⁻¹g|) (|M⁻¹g| is a length in tangent
      units, radians for a rotation, whatever the scale of f), floored at √eps, so that
      the inexact Newton method stays superlinear;
    - after `max_steps` iterations (default 2n + 10: in floating point CG can need
      more than the n steps of exact arithmetic), with p where it is (not interior).

    **Arguments:**

    - `hvp`: v ↦ H v (`chart_hvp`).
    - `grad`: g.
    - `radius`: Δ > 0 (may be inf).
    - `precondition`: r ↦ M⁻¹ r, M symmetric positive definite (`BlockPreconditioner`);
      None for M = I.
    - `max_steps`: the most CG iterations.
    - `forcing`: the relative residual η; see above for the default.
    - `curvature_scale`: the size of H's largest entries; curvatures below
      n·eps·`curvature_scale`·|d|² count as zero (as eigenvalues below n·eps of the
      largest do on the dense path). Default: |H g|/|g|, a Rayleigh-type lower bound.
    - `length`: the size of the point in tangent units, for the rounding level of a
      slope along a flat direction (as `model_spectrum`'s `length`).

    **Returns:** a `SteihaugResult`.

    ```python
    import jax.numpy as jnp
    import manifold_jax as mj
    from manifold_jax._solver._steihaug import chart_hvp, steihaug

    fn = lambda r, v: (jnp.sum((r.apply(v) - v[::-1]) ** 2), None)   # (value, aux)
    grad, hvp = chart_hvp(fn, mj.SO3.identity(), jnp.eye(3))
    result = steihaug(hvp, grad, 1.0)
    result.step, result.decrease, result.interior
    ```
    """
    n = grad.shape[0]
    dtype = grad.dtype
    eps = jnp.finfo(dtype).eps
    precondition = (lambda r: r) if precondition is None else precondition
    max_steps = 2 * n + 10 if max_steps is None else max_steps
    radius = jnp.asarray(radius, dtype)

    # Everything below is in units of |g| (the CG quantities are linear in g): the
    # products and the residual test are then free of the scale of f.
    g_norm = safe_norm(grad)
    g_scale = usable_scale(g_norm)
    g = grad / g_scale
    radius = radius / g_scale  # p is found for ĝ = g/|g| and scaled back at the end
    z0 = precondition(g)
    if forcing is None:
        # |M⁻¹g| in tangent units: undo the normalisation of g.
        forcing = jnp.clip(jnp.sqrt(safe_norm(z0) * g_scale), jnp.sqrt(eps), _FORCING_CAP)
    if curvature_scale is None:
        curvature_scale = safe_norm(hvp(g))  # |H ĝ| ≤ λmax, ≥ the Rayleigh quotient
    flat_tolerance = FLAT_CURVATURE * n * eps * curvature_scale
    # The rounding level of g in units of |g| (`model_spectrum`'s noise): a residual
    # below it is solved, and a slope below it along a flat direction is no slope.
    noise = FLAT_GRADIENT * n * eps * (1 + safe_divide(curvature_scale * length, g_scale))
    target = jnp.maximum(forcing, noise)

    class Carry(eqx.Module):
        p: Array
        r: Array
        d: Array
        rz: Array
        gp: Array
        php: Array
        k: Array
        done: Array
        interior: Array
        negative: Array
        flat_slope: Array
        boundary: Array

    zero = jnp.zeros((), dtype)
    false = jnp.array(False)
    init = Carry(
        p=jnp.zeros_like(g),
        r=g,
        d=-z0,
        rz=g @ z0,
        gp=zero,
        php=zero,
        k=jnp.array(0),
        done=(g_norm <= 0) | (target >= 1),
        interior=(g_norm <= 0) | (target >= 1),
        negative=false,
        flat_slope=false,
        boundary=false,
    )

    def body(c: Carry) -> Carry:
        hd = hvp(c.d)
        dd = c.d @ c.d
        kappa = c.d @ hd
        slope = c.r @ c.d  # < 0: d is a descent direction of the model at p
        flat = jnp.abs(kappa) <= flat_tolerance * dd
        negative = ~flat & (kappa < 0)
        sloped = flat & (jnp.abs(slope) > noise * jnp.sqrt(dd))
        alpha = safe_divide(c.rz, kappa)
        p_next = c.p + alpha * c.d
        outside = ~flat & ~negative & (safe_norm(p_next) >= radius)
        # To the boundary along d (negative curvature, a flat slope, or leaving).
        to_edge = negative | sloped | outside
        tau = jnp.where(to_edge, _to_boundary(c.p, c.d, radius), alpha)
        tau = jnp.where(flat & ~sloped, 0, tau)
        # Along −d if the slope is positive (only possible for a flat d, by rounding).
        tau = jnp.where(sloped & (slope > 0), -_to_boundary(c.p, -c.d, radius), tau)
        tau = jnp.where(jnp.isfinite(tau), tau, 0)
        p = c.p + tau * c.d
        gp = c.gp + tau * (g @ c.d)
        php = c.php + 2 * tau * (c.p @ hd) + tau**2 * kappa
        r = c.r + tau * hd
        converged = ~to_edge & (safe_norm(r) <= target)
        z = precondition(r)
        rz = r @ z
        beta = safe_divide(rz, c.rz)
        d = -z + beta * c.d
        k = c.k + 1
        done = to_edge | flat | converged | (k >= max_steps)
        return Carry(
            p=p,
            r=r,
            d=d,
            rz=rz,
            gp=gp,
            php=php,
            k=k,
            done=done,
            interior=converged,
            negative=negative,
            flat_slope=sloped,
            boundary=to_edge,
        )

    out = jax.lax.while_loop(lambda c: ~c.done, body, init)
    gp, php = out.gp * g_scale**2, out.php * g_scale**2
    return SteihaugResult(
        step=out.p * g_scale,
        grad_dot_step=gp,
        curvature=php,
        decrease=-(gp + 0.5 * php),
        interior=out.interior,
        negative_curvature=out.negative,
        flat_slope=out.flat_slope,
        boundary=out.boundary,
        num_steps=out.k,
        residual_norm=safe_norm(out.r) * g_scale,
        rounding=noise * g_scale,
    )


# -- Lanczos ------------------------------------------------------------------------


def lanczos_extremes(
    hvp: Callable[[Float[Array, " n"]], Float[Array, " n"]], n: int, dtype, steps: int | None = None
) -> tuple[Scalar, Scalar, Scalar, Float[Array, " n"]]:
    """Estimates of H's smallest and largest eigenvalues, and of its smallest one
    above the rounding level of the largest (the curvature a condition number uses).

    Lanczos with full reorthogonalisation for `steps` (default min(n, 40)) iterations
    from a fixed pseudo-random start (independent of g, so that a saddle whose
    negative direction is orthogonal to the gradient's Krylov space is seen too).
    The Ritz values lie in [λmin, λmax], so the smallest is an upper bound on λmin
    that converges to it, fast for the extremes of the spectrum; an estimate, not a
    certificate (see `Newton`'s **Hessian**).

    **Returns:** `(smallest, largest, smallest_positive, lowest_vector)`: Ritz values,
    and the unit Ritz vector of the smallest (the direction a step leaves a saddle by).
    """
    m = min(n, _LANCZOS_STEPS) if steps is None else min(n, steps)
    eps = jnp.finfo(dtype).eps
    v0 = jax.random.normal(jax.random.key(1), (n,), dtype)
    v0 = v0 / safe_norm(v0)

    def body(j, carry):
        basis, alphas, betas, done = carry
        v = basis[j]
        w = hvp(v)
        alpha = v @ w
        # Full reorthogonalisation against every vector so far (twice is enough).
        w = w - basis.T @ (basis @ w)
        w = w - basis.T @ (basis @ w)
        beta = safe_norm(w)
        scale = jnp.maximum(jnp.abs(alpha), jnp.max(jnp.abs(betas), initial=0.0))
        breakdown = done | (beta <= _BREAKDOWN * eps * jnp.maximum(scale, jnp.finfo(dtype).tiny))
        alphas = alphas.at[j].set(jnp.where(done, alphas[0], alpha))
        betas = betas.at[j].set(jnp.where(breakdown, 0, beta))
        nxt = jnp.where(breakdown, 0, safe_divide(1, beta)) * w
        basis = jnp.where(j + 1 < m, basis.at[jnp.minimum(j + 1, m - 1)].set(nxt), basis)
        return basis, alphas, betas, breakdown

    basis = jnp.zeros((m, n), dtype).at[0].set(v0)
    init = (basis, jnp.zeros((m,), dtype), jnp.zeros((m,), dtype), jnp.array(False))
    basis, alphas, betas, _ = jax.lax.fori_loop(0, m, body, init)
    tridiagonal = jnp.diag(alphas) + jnp.diag(betas[:-1], 1) + jnp.diag(betas[:-1], -1)
    ritz, vectors = jnp.linalg.eigh(tridiagonal)
    lowest = basis.T @ vectors[:, 0]
    lowest = lowest * safe_divide(1, safe_norm(lowest))
    largest_abs = jnp.max(jnp.abs(ritz))
    flat = jnp.abs(ritz) <= FLAT_CURVATURE * n * eps * largest_abs
    positive = (ritz > 0) & ~flat
    smallest_positive = jnp.min(jnp.where(positive, ritz, jnp.inf))
    return ritz[0], ritz[-1], smallest_positive, lowest
