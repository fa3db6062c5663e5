"""Gauss–Newton and Levenberg–Marquardt in the chart, for objectives ½Σ rᵢ², or
½Σ ρ(|rᵢ|²) over residual blocks rᵢ with a robust loss ρ (`mj.losses`).

The model is the Gauss–Newton one: with J the Jacobian of the residuals in the chart
at ω = 0, g = Jᵀr and H ≈ JᵀJ (the second derivatives of the residuals dropped); with
a loss, corrected as Ceres does (`_gauss_newton_model`).
"""

from collections.abc import Callable
from typing import ClassVar

import jax
import jax.numpy as jnp
import optimistix as optx
from equinox import AbstractVar
from jaxtyping import PyTree, Scalar

from ._chart import residual_jacobian_aux
from ._chart_solver import AbstractChartSolver
from ._cholesky import cholesky, cholesky_solve
from ._eigh import JACOBI_MAX_SIZE
from ._losses import AbstractLoss, block_size

# Ceres' min_lm_diagonal and max_lm_diagonal (Solver::Options): the clamp on LM's
# diagonal D, here relative to the largest entry of JᵀJ.
_MIN_DIAGONAL = 1e-6
_MAX_DIAGONAL = 1e32
# A rejected step divides Δ by this. Ceres divides by 2, 4, 8, … over consecutive
# rejections (its decrease_factor doubles); a fixed factor keeps no count in the state.
_REJECTED_DIVISOR = 4


def _solve_symmetric(matrix, rhs):
    """matrix⁻¹ rhs for LM's damped matrix JᵀJ + D, symmetric positive definite (D > 0).

    Up to `_eigh.JACOBI_MAX_SIZE` by a Cholesky factorisation unrolled over its
    columns (`_cholesky`), larger by `jnp.linalg.solve`. A singular matrix gives a
    non-finite step, as LU does, which the solver rejects."""
    n = matrix.shape[-1]
    if n == 0:
        return rhs
    if n > JACOBI_MAX_SIZE:
        return jnp.linalg.solve(matrix, rhs)
    lower, exists = cholesky(matrix)
    return jnp.where(exists, cholesky_solve(lower, rhs), jnp.nan)


def _gauss_newton_model(fn, y, args, loss: AbstractLoss | None = None):
    """(f, g, H, aux) of ½Σᵢ ρ(sᵢ), sᵢ = |rᵢ|² over the residual blocks (½Σ|r|² when
    `loss` is None), in the chart at `y`.

    With a loss, f is the true robust cost (the trust-region test compares f between
    iterates), g = Σ ρ'ᵢ Jᵢᵀrᵢ its exact chart gradient, and H the Gauss–Newton model
    after Ceres' `Corrector` (internal/ceres/corrector.cc; Triggs, McLauchlan, Hartley
    and Fitzgibbon, *Bundle Adjustment — A Modern Synthesis*, 2000, §4.3). Ceres scales
    each block's residual by √ρ'/(1 − α) and its Jacobian by √ρ'(I − α r̂r̂ᵀ), with α
    the smaller root of ½α² − α − (ρ''/ρ')s = 0, so that J̃ᵀr̃ = ρ'Jᵀr and

        J̃ᵀJ̃ = Jᵀ(ρ' I + 2ρ'' r rᵀ)J,

    the Hessian of ½ρ(|r|²) with the residuals' second derivatives dropped. Ceres
    applies the curvature term only where ρ'' > 0 and uses ρ'JᵀJ elsewhere: where
    ρ'' < 0 (every robust loss in its outlier region) the full term makes the model
    rank-deficient or indefinite, and Ceres measured slower convergence with it. The
    same here, summed directly as ρ'JᵀJ + 2 max(ρ'', 0) (Jᵀr)(Jᵀr)ᵀ per block: equal
    to J̃ᵀJ̃ and free of the divisions by ρ' and s.
    """
    residual, jacobian, aux = residual_jacobian_aux(fn, y, args)
    if loss is None:
        return 0.5 * residual @ residual, jacobian.T @ residual, jacobian.T @ jacobian, aux
    # residual_jacobian_aux ravels the residual's leaves one after the other, so each
    # leaf's blocks are consecutive rows of the flat residual and Jacobian.
    residual_struct, _ = jax.eval_shape(fn, y, args)
    n = jacobian.shape[1]
    f = jnp.zeros((), residual.dtype)
    grad = jnp.zeros((n,), residual.dtype)
    hessian = jnp.zeros((n, n), residual.dtype)
    start = 0
    for leaf in jax.tree.leaves(residual_struct):
        if not leaf.size:
            continue
        size = block_size(leaf.shape)
        rows = slice(start, start + leaf.size)
        start += leaf.size
        r = residual[rows].reshape(-1, size)
        jac = jacobian[rows].reshape(-1, size, n)
        s = jnp.sum(r**2, axis=-1)
        rho1, rho2 = loss.first_derivative(s), loss.second_derivative(s)
        jtr = jnp.einsum("bk,bkn->bn", r, jac)
        f = f + 0.5 * jnp.sum(loss.value(s))
        grad = grad + rho1 @ jtr
        hessian = hessian + jnp.einsum("b,bkn,bkm->nm", rho1, jac, jac)
        hessian = hessian + 2 * jnp.einsum("b,bn,bm->nm", jnp.maximum(rho2, 0), jtr, jtr)
    return f, grad, hessian, aux


class AbstractChartLeastSquaresSolver(AbstractChartSolver, optx.AbstractLeastSquaresSolver):
    """Base of `GaussNewton` and `LevenbergMarquardt`: the chart loop on the
    Gauss–Newton model of ½Σρ(|rᵢ|²), with the robust loss `loss` (None: ½Σ|r|²).

    The entry points and the adjoint read `loss` from here (`mj.least_squares`'s
    `loss=` is put into this field). The model is dense: JᵀJ is formed.
    """

    loss: AbstractVar[AbstractLoss | None]
    # No operator path (`uses_operator` is False), so no CG.
    cg_max_steps: ClassVar[None] = None

    def uses_operator(self, n: int) -> bool:
        del n
        return False

    def model(self, fn, y, args):
        return _gauss_newton_model(fn, y, args, self.loss)


class GaussNewton(AbstractChartLeastSquaresSolver):
    """Gauss–Newton in the chart: the step −(JᵀJ)⁺Jᵀr, always taken.

    Quadratic convergence on zero-residual problems, linear otherwise; no safeguard,
    so use `LevenbergMarquardt` from far away. Use with `mj.least_squares`.

    **Arguments:** `rtol`, `atol`, `norm` as for `Newton`; `loss`: a robust loss
    (`mj.losses`) on each residual block, None for ½Σ|r|².
    """

    rtol: float | None = None
    atol: float | None = None
    norm: Callable[[PyTree], Scalar] = optx.max_norm
    loss: AbstractLoss | None = None
    # Every step is taken (`always_accept`), so there is no acceptance test and no
    # trust radius to choose: these are constants, not arguments. The loop's state
    # still carries the radius, which only its stall test reads.
    initial_radius: ClassVar[float] = 1.0
    accept_cutoff: ClassVar[float] = 1e-4

    @property
    def always_accept(self) -> bool:
        return True

    def propose(self, grad, hessian, model, radius):
        # −(JᵀJ)⁺Jᵀr: the minimum-norm step, finite when the residuals do not
        # determine every direction.
        return model.newton_step(), jnp.array(True)

    def next_radius(self, radius, step_norm, ratio):
        return radius


class LevenbergMarquardt(AbstractChartLeastSquaresSolver):
    """Levenberg–Marquardt in the chart, as Ceres does it: the step solves
    (JᵀJ + D/Δ) p = −Jᵀr with D the diagonal of JᵀJ clamped to [1e-6, 1e32] (relative
    to the largest entry of JᵀJ, so scale-free), and Δ grows after good steps and
    shrinks after rejected ones (a rejected step costs one residual evaluation and
    leaves the point unchanged).

    **The "radius" Δ is an inverse damping**, not a length: the damping is D/Δ, so a
    larger Δ gives a longer, less damped step, and Δ → ∞ the Gauss–Newton step. The
    name is Ceres' (`initial_trust_region_radius`; its LevenbergMarquardtStrategy also
    damps by D/radius), and the loop's (`AbstractChartSolver` keeps one `radius` for
    every method): the `initial_radius` and `max_radius` arguments, and the solver
    state's `radius`, are this Δ. No step is cut to a length |p| ≤ Δ; only a chart's
    `step_limit` cuts it.

    **Arguments:** `rtol`, `atol`, `norm` as for `Newton`; `initial_radius`: the
    first Δ, Ceres' 1e4; `max_radius`: the largest Δ, Ceres' 1e16; `accept_cutoff`:
    the least actual/predicted decrease at which a step is taken; `loss`: a robust
    loss (`mj.losses`) on each residual block, None for ½Σ|r|².
    """

    rtol: float | None = None
    atol: float | None = None
    norm: Callable[[PyTree], Scalar] = optx.max_norm
    initial_radius: float = 1e4
    max_radius: float = 1e16
    accept_cutoff: float = 1e-4
    loss: AbstractLoss | None = None

    @property
    def always_accept(self) -> bool:
        return False

    def propose(self, grad, hessian, model, radius):
        # Ceres clamps the diagonal to [1e-6, 1e32] in absolute terms; here after
        # dividing JᵀJ by its largest entry, so that no step depends on the scale of f.
        diagonal = jnp.diag(hessian) / model.scale
        damping = jnp.clip(diagonal, _MIN_DIAGONAL, _MAX_DIAGONAL) / radius
        step = -_solve_symmetric(hessian / model.scale + jnp.diag(damping), grad / model.scale)
        # Damped, so never quite the model's minimiser; but shorter than it and along a
        # direction of descent, so a step that shrank the gradient and lowered f by the
        # trapezoid rule is as good as a Newton step (see `AbstractChartSolver`).
        return step, jnp.array(True)

    def next_radius(self, radius, step_norm, ratio):
        del step_norm
        good = ratio > self.accept_cutoff
        # Nielsen's update, as Ceres' LevenbergMarquardtStrategy::StepAccepted.
        grown = radius / jnp.maximum(1 / 3, 1 - (2 * ratio - 1) ** 3)
        return jnp.where(good, jnp.minimum(grown, self.max_radius), radius / _REJECTED_DIVISOR)
