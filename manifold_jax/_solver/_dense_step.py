"""Steps 2–3 of a solve from a dense chart Hessian: the evidence of a minimum and the
next step, read off the Jacobi-scaled model once, from a Cholesky factor where that
gives the spectrum's answers, else from the eigendecomposition."""

import equinox as eqx
import jax.numpy as jnp

from .._manifolds._manifold import step_limit
from .._numerics import safe_norm
from ._batching import cheap_unless
from ._eigh import JACOBI_MAX_SIZE
from ._evidence import Checks, Plan, at_rounding_floor, resolved
from ._trust_region import jacobi_scaling, model_decrease, model_factor, model_spectrum

# The tangent dimensions whose dense model is read off a Cholesky factor where it can
# be (`dense_plan`): those the cyclic-Jacobi eigendecomposition would diagonalise. A
# 3×3 H has a closed form as cheap as the factor.
_FACTOR_SIZES = range(4, JACOBI_MAX_SIZE + 1)


def dense_plan(solver, y, grad, hessian, radius, previous_newton_norm, dtype, tolerance) -> Plan:
    """Steps 2–3 of `solver` (an `AbstractChartSolver`) from the dense model: read the
    Newton step, the evidence of a minimum and the trust-region step off the model
    once, all in Jacobi-scaled coordinates, so that a chart whose coordinates are
    curved on very different scales (a pose's rotation about a far-off origin) is
    judged by the problem's own conditioning.

    The model is read off its eigendecomposition (`Spectrum`), or, past the 3×3
    closed form, off a Cholesky factor (`CholeskyModel`) wherever that gives the
    same answers: H positive definite with no flat direction, the rounding-floor
    test decided by the factor's bounds on cond(H), and the step known. Under `vmap`
    the eigendecomposition is then computed only in a step where some problem of
    the batch needs it (`cheap_unless`)."""
    # In Jacobi-scaled coordinates p = d ⊙ p̃ (`jacobi_scaling`): the model, its
    # evidence and the step; `propose` works in them too, and its step is mapped back.
    d = jacobi_scaling(hessian)
    scaled_grad, scaled_hessian = d * grad, d[:, None] * hessian * d[None, :]
    n = grad.shape[0]
    dynamic, static = eqx.partition(solver, eqx.is_array)

    def read(model, operands):
        dynamic, scaled_grad, scaled_hessian, radius, d, y_norm, previous, tolerance = operands
        solver = eqx.combine(dynamic, static)
        newton_norm = solver.norm(d * model.newton_step())
        floors = [
            at_rounding_floor(n, y_norm, condition, newton_norm, previous, dtype, tolerance)
            for condition in model.condition_bounds()
        ]
        no_slope, convex, null_dim = model.checks()
        proposed, is_newton = solver.propose(scaled_grad, scaled_hessian, model, radius)
        # The floor test matters only for a step beyond the tolerance.
        decided = (newton_norm <= tolerance) | (floors[0] == floors[1])
        exact = decided & jnp.all(jnp.isfinite(proposed))
        return exact, (newton_norm, floors[1], no_slope, convex, null_dim, proposed, is_newton)

    def by_spectrum(operands):
        _, scaled_grad, scaled_hessian, *_, y_norm, _, _ = operands
        return read(model_spectrum(scaled_grad, scaled_hessian, 1 + y_norm), operands)[1]

    def by_factor(operands):
        model = model_factor(operands[1], operands[2])
        exact, out = read(model, operands)
        return model.usable & exact, out

    operands = (dynamic, scaled_grad, scaled_hessian, radius, d, solver.norm(y), previous_newton_norm, tolerance)
    if n in _FACTOR_SIZES:
        out = cheap_unless(by_factor, by_spectrum, operands)
    else:
        out = by_spectrum(operands)
    newton_norm, at_floor, no_slope, convex, null_dim, proposed, is_newton = out
    step_small = (newton_norm <= tolerance) | at_floor
    is_resolved = resolved(hessian, tolerance)
    converged = step_small & no_slope & convex & is_resolved
    checks = Checks(step_small, at_floor & (newton_norm > tolerance), no_slope, convex, is_resolved, null_dim)
    length = safe_norm(proposed)
    proposed = d * proposed
    if not solver.always_accept:
        limit = step_limit(y, proposed)
        proposed, is_newton, length = proposed * limit, is_newton & (limit >= 1), length * limit
    decrease = model_decrease(grad, hessian, proposed)
    return Plan(converged, newton_norm, proposed, is_newton, decrease, jnp.array(True), checks, length)
