"""Gauss–Newton and Levenberg–Marquardt in the chart, for objectives ½Σ rᵢ².

The model is the Gauss–Newton one: with J the Jacobian of the residuals in the chart
at ω = 0, g = Jᵀr and H ≈ JᵀJ (the second derivatives of the residuals dropped).
"""

from collections.abc import Callable

import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Float, PyTree, Scalar

from ._chart import residual_jacobian_aux
from ._eigh import symmetric_eigh
from ._solver import AbstractChartSolver


def _gauss_newton_model(fn, y, args):
    residual, jacobian, aux = residual_jacobian_aux(fn, y, args)
    return 0.5 * residual @ residual, jacobian.T @ residual, jacobian.T @ jacobian, aux


def pseudo_newton_step(grad: Float[Array, " n"], hessian: Float[Array, "n n"]) -> Float[Array, " n"]:
    """−H⁺g for a positive semidefinite H: the minimum-norm Gauss–Newton step, which
    stays finite when the residuals do not determine every direction."""
    eigenvalues, eigenvectors = symmetric_eigh(hessian)
    cutoff = 10 * grad.shape[0] * jnp.finfo(grad.dtype).eps * jnp.max(jnp.abs(eigenvalues))
    keep = eigenvalues > cutoff
    inverse = jnp.where(keep, 1 / jnp.where(keep, eigenvalues, 1), 0)
    return -eigenvectors @ (inverse * (eigenvectors.T @ grad))


class GaussNewton(AbstractChartSolver, optx.AbstractLeastSquaresSolver):
    """Gauss–Newton in the chart: the step −(JᵀJ)⁺Jᵀr, always taken.

    Quadratic convergence on zero-residual problems, linear otherwise; no safeguard,
    so use `LevenbergMarquardt` from far away. Use with `mj.least_squares`.

    **Arguments:** `rtol`, `atol`, `norm` as for `Newton`.
    """

    rtol: float | None = None
    atol: float | None = None
    norm: Callable[[PyTree], Scalar] = optx.max_norm
    initial_radius: float = 1.0

    @property
    def always_accept(self) -> bool:
        return True

    def model(self, fn, y, args):
        return _gauss_newton_model(fn, y, args)

    def propose(self, grad, hessian, radius):
        return pseudo_newton_step(grad, hessian)

    def next_radius(self, radius, step_norm, ratio):
        return radius


class LevenbergMarquardt(AbstractChartSolver, optx.AbstractLeastSquaresSolver):
    """Levenberg–Marquardt in the chart, as Ceres does it: the step solves
    (JᵀJ + D/Δ) p = −Jᵀr with D the diagonal of JᵀJ clamped to [1e-6, 1e32], and Δ
    grows after good steps and shrinks after rejected ones (a rejected step costs one
    residual evaluation and leaves the point unchanged).

    **Arguments:** `rtol`, `atol`, `norm` as for `Newton`; `initial_radius` is
    Ceres' initial trust region radius, 1e4.
    """

    rtol: float | None = None
    atol: float | None = None
    norm: Callable[[PyTree], Scalar] = optx.max_norm
    initial_radius: float = 1e4
    max_radius: float = 1e16

    @property
    def always_accept(self) -> bool:
        return False

    def model(self, fn, y, args):
        return _gauss_newton_model(fn, y, args)

    def propose(self, grad, hessian, radius):
        damping = jnp.clip(jnp.diag(hessian), 1e-6, 1e32) / radius
        return -jnp.linalg.solve(hessian + jnp.diag(damping), grad)

    def next_radius(self, radius, step_norm, ratio):
        del step_norm
        good = ratio > 1e-4
        grown = radius / jnp.maximum(1 / 3, 1 - (2 * ratio - 1) ** 3)
        return jnp.where(good, jnp.minimum(grown, self.max_radius), radius / 4)
