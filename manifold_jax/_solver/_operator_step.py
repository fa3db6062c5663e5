"""Steps 2–3 of a solve from Hessian-vector products only, for large tangent spaces
(`Newton(hessian="auto")` past its threshold): the Steihaug–Toint step, and the
evidence of a minimum from CG and a Lanczos estimate, with the dense step's meaning."""

import jax
import jax.numpy as jnp

from .._manifolds._manifold import step_limit
from .._numerics import safe_divide, safe_norm
from ._evidence import Checks, Plan, at_rounding_floor, resolved
from ._steihaug import (
    BlockPreconditioner,
    block_diagonal,
    block_index,
    chart_hvp,
    lanczos_extremes,
    probe_weights,
    steihaug,
)
from ._trust_region import FLAT_CURVATURE


def operator_plan(solver, fn, y, args, options, grad, radius, previous_newton_norm, dtype, tolerance) -> Plan:
    """Steps 2–3 of `solver` (an `AbstractChartSolver`) from products H·v only
    (`_steihaug.py`), with the dense path's semantics: the step is the
    Steihaug–Toint CG step; the Newton step is that CG solution when it ends inside
    the region with its residual test met and no negative curvature; and a point is a
    minimum when that Newton step is within tolerance (or at the rounding floor), and
    a Lanczos estimate of H's smallest eigenvalue from a fixed start is not negative
    beyond rounding.

    What this evidence is: CG sees H only on the Krylov space of g, so "no negative
    curvature" is a statement about that space; the Lanczos run from a start
    independent of g covers another Krylov space, and its smallest Ritz value is
    an upper bound on λmin(H) that converges to it, not a certificate. The dense
    path's evidence uses every eigenvalue.

    The block-Jacobi preconditioner's blocks are exact when `options` carries a
    colouring of the blocks (`probe_weights`), else estimated.
    """
    n = grad.shape[0]
    length = 1 + solver.norm(y)
    _, hvp = chart_hvp(fn, y, args)
    index = block_index(y)
    blocks = block_diagonal(hvp, index, probe_weights(options, index.shape[0], grad.dtype), n, grad.dtype)
    curvature_scale = jnp.max(jnp.abs(blocks), initial=0.0)
    result = steihaug(
        hvp,
        grad,
        radius,
        precondition=BlockPreconditioner.from_blocks(index, blocks),
        max_steps=solver.cg_max_steps,
        curvature_scale=curvature_scale,
        length=length,
    )
    newton_norm = jnp.where(result.interior, solver.norm(result.step), jnp.inf)
    cap = jnp.sqrt(tolerance)
    # The residual must be small against g as well, or the Newton step is not
    # known to its own size (a slope along a flat direction leaves a residual
    # that CG cannot remove).
    solved = result.residual_norm <= jnp.maximum(cap * safe_norm(grad), result.rounding)
    candidate = result.interior & solved & (newton_norm <= jnp.maximum(tolerance, cap))

    def evidence():
        smallest, largest, smallest_positive, lowest = lanczos_extremes(hvp, n, grad.dtype)
        convex = smallest >= -FLAT_CURVATURE * n * jnp.finfo(grad.dtype).eps * jnp.abs(largest)
        condition = safe_divide(jnp.abs(largest), smallest_positive)
        condition = jnp.where(jnp.isfinite(smallest_positive), condition, 1)
        at_floor = at_rounding_floor(n, length - 1, condition, newton_norm, previous_newton_norm, dtype, tolerance)
        step_small = (newton_norm <= tolerance) | at_floor
        is_resolved = resolved(largest, tolerance)
        converged = convex & step_small & is_resolved
        floor_only = at_floor & (newton_norm > tolerance)
        checks = Checks(step_small, floor_only, jnp.array(True), convex, is_resolved, jnp.array(-1))
        return converged, ~convex, lowest, smallest, checks

    def no_evidence():
        zero = jnp.zeros((), grad.dtype)
        false = jnp.array(False)
        # CG's solve failed its residual test (a slope CG cannot remove) or left the region.
        checks = Checks(false, false, solved | ~result.interior, false, false, jnp.array(-1))
        return false, false, jnp.zeros_like(grad), zero, checks

    converged, saddle, lowest, lowest_curvature, checks = jax.lax.cond(candidate, evidence, no_evidence)
    # At a saddle that g's Krylov space does not see (CG found the Newton step but
    # Lanczos found negative curvature), step to the boundary along the negative
    # Ritz direction, downhill, as the dense path's hard case does (the Ritz value
    # is the Rayleigh quotient of its unit vector).
    escape = radius * jnp.where(grad @ lowest > 0, -lowest, lowest)
    proposed = jnp.where(saddle, escape, result.step)
    grad_dot_step = jnp.where(saddle, grad @ escape, result.grad_dot_step)
    curvature = jnp.where(saddle, radius**2 * lowest_curvature, result.curvature)
    is_newton = result.interior & ~saddle
    limit = step_limit(y, proposed)
    proposed, is_newton = proposed * limit, is_newton & (limit >= 1)
    decrease = -(limit * grad_dot_step + 0.5 * limit**2 * curvature)
    finite = jnp.all(jnp.isfinite(blocks)) & jnp.all(jnp.isfinite(result.step)) & jnp.isfinite(decrease)
    return Plan(converged, newton_norm, proposed, is_newton, decrease, finite, checks, safe_norm(proposed))
