"""Newton's method in the chart (Taylor & Kriegman, eq. 4), safeguarded."""

from collections.abc import Callable

import jax.numpy as jnp
import optimistix as optx
from jaxtyping import PyTree, Scalar

from ._chart import value_grad_hessian_aux
from ._solver import AbstractChartSolver
from ._trust_region import trust_region_step, update_radius


class Newton(AbstractChartSolver, optx.AbstractMinimiser):
    """Newton's method on a manifold, by the construction of Taylor & Kriegman (1994).

    At the current point the objective is written in the chart ω ↦ f(R0·exp(J(ω)));
    its gradient g and Hessian H at ω = 0 (eq. 3) come from `jax.grad`/`jax.hessian`;
    a step is taken and the chart re-centred by quaternion multiplication.

    **The step.** By default it is the exact solution of the trust-region subproblem
    min gᵀp + ½pᵀHp over |p| ≤ Δ, from the eigendecomposition of the small H. Near a
    minimum it *is* the paper's Newton step −H⁻¹g, so convergence stays quadratic;
    away from one, negative curvature is followed instead of climbed, so the method
    converges to a local minimum from any start. With `pure=True` the step is the
    paper's ω = −H⁻¹g (eq. 4), always taken: it converges quadratically to the
    *nearest critical point*, which for random Wahba fits from the identity is a
    saddle or maximum in 54–83 % of problems (DESIGN.md, measured fact 1).

    **Termination** when the proposed step (the gradient in the Hessian's metric) has
    `norm(step) ≤ atol + rtol·norm(y)`.

    **Arguments:**

    - `rtol`, `atol`: tolerances on the step; `None` (default) means 1e-10 in float64
        and 1e-5 in float32.
    - `norm`: the norm of tangent vectors and points, default `optimistix.max_norm`.
    - `pure`: take the paper's unsafeguarded step −H⁻¹g.
    - `initial_radius`: the first trust radius (radians for a rotation).
    - `max_radius`: the largest trust radius.

    ```python
    >>> sol = mj.minimise(fn, mj.SO3.identity(), args, solver=mj.Newton())
    >>> optx.minimise(fn, mj.Newton(), y0, args, adjoint=mj.ImplicitAdjoint())
    ```
    """

    rtol: float | None = None
    atol: float | None = None
    norm: Callable[[PyTree], Scalar] = optx.max_norm
    pure: bool = False
    # 1 rad. On 10⁴ Wahba fits from the identity 1.5 saved 0.2 steps on average and
    # one at most, but on the paper's example (starts 0.6 rad out) its long first
    # Newton step overshot and cost four more steps.
    initial_radius: float = 1.0
    max_radius: float = 1e6

    @property
    def always_accept(self) -> bool:
        return self.pure

    def model(self, fn, y, args):
        return value_grad_hessian_aux(fn, y, args)

    def propose(self, grad, hessian, radius):
        if self.pure:
            return -jnp.linalg.solve(hessian, grad)
        step, _ = trust_region_step(grad, hessian, radius)
        return step

    def next_radius(self, radius, step_norm, ratio):
        if self.pure:
            return radius
        return update_radius(radius, step_norm, ratio, self.max_radius)
