"""Newton's method in the chart (Taylor & Kriegman, eq. 4), safeguarded."""

from collections.abc import Callable

import jax.numpy as jnp
import optimistix as optx
from jaxtyping import PyTree, Scalar

from .._manifolds._manifold import tangent_dim
from ._chart import value_grad_aux, value_grad_hessian_aux
from ._chart_solver import AbstractChartSolver

# The tangent dimension from which `Newton(hessian="auto")` works with Hessian-vector
# products (Steihaug–Toint CG) instead of a dense H: on a rotation-averaging objective
# the two steps cost about the same at n = 30, and the dense one several times more
# from n = 60 on, growing like n³ (`python benchmarks/hessian_operator.py`). Below it
# the dense path's evidence of a minimum (every eigenvalue) is kept.
OPERATOR_THRESHOLD = 60

_HESSIAN_CHOICES = ("auto", "dense", "operator")

# A step counts as at the boundary when |p| ≥ (1 − this)·Δ: the boundary step is scaled
# onto |p| = Δ, which then holds up to rounding.
_BOUNDARY_SLACK = 1e-6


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
    saddle or maximum in most problems (`docs/design.md`); such a stop is reported as
    not a minimum, never as success.

    **Termination** when the Newton step −H⁺g (the gradient in the Hessian's metric)
    has `norm(step) ≤ atol + rtol·norm(y)` and the model is convex there (see
    `AbstractChartSolver` for what `successful` guarantees).

    **Hessian.** A dense H costs n derivative passes and an n×n eigendecomposition per
    step, so for large tangent spaces (thousands of rotations or poses in one
    objective) the solver uses H only through products H·v (forward-over-reverse),
    never forming it: the step is Steihaug–Toint truncated CG in the same Euclidean
    trust region, preconditioned by estimates of the per-variable diagonal blocks
    (`manifold_jax/_solver/_steihaug.py`), with the same acceptance and radius rules. The
    evidence of a minimum is then Krylov-subspace evidence, weaker than the dense
    path's: the CG Newton step is within tolerance with its residual test met, CG met
    no negative curvature along g's Krylov space, and a Lanczos estimate of the
    smallest eigenvalue (from a fixed start, independent of g) is not negative beyond
    rounding. A saddle whose negative curvature neither Krylov space reaches within
    its steps would pass; the dense path sees every eigenvalue. A singular H with
    no slope along its null space (a gauge freedom: rotation averaging's global
    rotation) converges as on the dense path. `sol.stats` then has no `hessian`, and
    `min_eigenvalue`/`max_eigenvalue` are Lanczos estimates. The preconditioner's
    blocks are exact when the solve's `options` carry `"block_colouring"`, a colouring
    of the variables in which no two of one colour are coupled
    (`mj.objectives.block_colouring(graph)` for a graph's costs); only CG's speed
    depends on them.

    **Arguments:**

    - `rtol`, `atol`: tolerances on the step; `None` (default) means 1e-10 in float64
        and 1e-5 in float32.
    - `norm`: the norm of tangent vectors and points, default `optimistix.max_norm`.
    - `pure`: take the paper's unsafeguarded step −H⁻¹g.
    - `hessian`: `"dense"` (H formed and diagonalised), `"operator"` (products H·v
        only, see **Hessian**), or `"auto"` (default): the operator from a tangent
        dimension of `OPERATOR_THRESHOLD` on, decided at trace time, so that under
        `jax.vmap` of many small problems the dense path remains. `pure=True` is dense.
    - `cg_max_steps`: the most CG iterations per step on the operator path (default 2n + 10).
    - `initial_radius`: the first trust radius (radians for a rotation).
    - `max_radius`: the largest trust radius.
    - `accept_cutoff`, `low_cutoff`, `high_cutoff`, `low_constant`, `high_constant`:
        the classical trust-region search (Nocedal & Wright, Algorithm 4.1, with
        optimistix's `ClassicalTrustRegion` names): a step is taken when the ratio of
        actual to predicted decrease exceeds `accept_cutoff`; below `low_cutoff` the
        radius becomes `low_constant` times the step's length, above `high_cutoff`
        (with the step at the boundary) `high_constant` times the radius.

    ```python
    import jax.numpy as jnp
    import optimistix as optx
    import manifold_jax as mj

    # The rotation that takes the axes e_x, e_y, e_z onto e_z, e_x, e_y (a third of a
    # turn about the diagonal).
    fn = lambda r, v: jnp.sum((r.apply(v) - jnp.roll(v, 1, axis=0)) ** 2)
    y0, args = mj.SO3.identity(), jnp.eye(3)
    sol = mj.minimise(fn, y0, args, solver=mj.Newton())
    # The same solver through optimistix's own entry point.
    sol = optx.minimise(fn, mj.Newton(), y0, args, adjoint=mj.ImplicitAdjoint())
    ```
    """

    rtol: float | None = None
    atol: float | None = None
    norm: Callable[[PyTree], Scalar] = optx.max_norm
    pure: bool = False
    hessian: str = "auto"
    cg_max_steps: int | None = None
    # 1 rad. A larger first radius (π/2) saved a fraction of a step on Wahba fits from
    # the identity, but on the paper's example (starts 0.6 rad out) its long first
    # Newton step overshot and cost more steps.
    initial_radius: float = 1.0
    max_radius: float = 1e6
    accept_cutoff: float = 1e-4
    low_cutoff: float = 0.25
    high_cutoff: float = 0.75
    low_constant: float = 0.25
    high_constant: float = 2.0

    def __check_init__(self):
        if self.hessian not in _HESSIAN_CHOICES:
            raise ValueError(f"Newton(hessian=...) must be one of {_HESSIAN_CHOICES}; got {self.hessian!r}.")
        if self.pure and self.hessian == "operator":
            raise ValueError("Newton(pure=True) takes the dense step -H⁻¹g; use hessian='dense' or 'auto'.")
        if self.cg_max_steps is not None and (
            isinstance(self.cg_max_steps, bool) or not isinstance(self.cg_max_steps, int) or self.cg_max_steps < 1
        ):
            raise ValueError(f"cg_max_steps must be a positive integer or None; got {self.cg_max_steps!r}.")

    @property
    def always_accept(self) -> bool:
        return self.pure

    def uses_operator(self, n: int) -> bool:
        if self.pure or self.hessian == "dense":
            return False
        return self.hessian == "operator" or n >= OPERATOR_THRESHOLD

    def model(self, fn, y, args):
        if self.uses_operator(tangent_dim(y)):
            return value_grad_aux(fn, y, args)
        return value_grad_hessian_aux(fn, y, args)

    def propose(self, grad, hessian, model, radius):
        if self.pure:
            return model.newton_step(), jnp.array(True)
        step, shift = model.trust_region_step(radius)
        # σ = 0: the interior solution, i.e. the Newton step of a convex model.
        return step, shift == 0

    def next_radius(self, radius, step_norm, ratio):
        if self.pure:
            return radius
        poor = ~(ratio >= self.low_cutoff)  # also when the ratio is NaN: a non-finite trial point
        good_at_boundary = (ratio > self.high_cutoff) & (step_norm >= (1 - _BOUNDARY_SLACK) * radius)
        grown = jnp.minimum(self.high_constant * radius, self.max_radius)
        return jnp.where(poor, self.low_constant * step_norm, jnp.where(good_at_boundary, grown, radius))
