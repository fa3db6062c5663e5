"""The solver loop shared by every method here: a quadratic model in the chart of the
current point, a step, and a retraction that re-centres the chart.

One step of `AbstractChartSolver.step` evaluates the objective's model (f, g, H) once,
at the point proposed by the previous step, then

1. accepts or rejects that point by comparing the actual decrease of f with the
   decrease the previous model predicted (trust-region methods), or always accepts
   it (the paper's pure step);
2. reads the model at the accepted point off its eigendecomposition (`Spectrum`) or,
   where that gives the same answers, a Cholesky factor (`CholeskyModel`), and asks
   whether that point is already a minimum;
3. proposes the next step p from the model, scaled down if it would leave a chart's
   trusted domain (`step_limit`), and the point retract(y, p): q ⊗ q(p) for
   rotations (eqs. 16–17).

Steps 2–3 are one call, to the dense plan (`_dense_step.py`) or, for large tangent
spaces, the operator plan (`_operator_step.py`); what their checks mean is
`_evidence.py`. This module is the loop: the state, acceptance, and the stop.

One objective model per step, whatever happens, because under `vmap` a batched
`while_loop` runs until its slowest problem is done: the batch pays for the most
steps any problem takes, and for every evaluation in each (`docs/design.md`).

**What `successful` means.** A solve ends `optimistix.RESULTS.successful` only with
evidence from the model at the returned point: the Newton step −H⁺g is within
tolerance (the distance to the model's minimum, independent of the scale of f), g
has no component along a direction of zero curvature, and no curvature is negative
beyond rounding (all read off the Jacobi-scaled model, `_dense_step.py`), and the
model's curvature times the tolerance is a normal float. `sol.stats["checks"]` holds each check at the
returned point (`Checks`), and `sol.stats["null_space_dim"]` the number of flat
directions without slope (a gauge freedom). A solve that stops without that
evidence — its trust radius collapsed, or a pure step reached a saddle — ends
`optimistix.RESULTS.nonlinear_divergence`, which `mj.minimise` reports with a
message saying which (`NOT_A_MINIMUM`).
"""

import abc
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from equinox import AbstractVar
from jaxtyping import Array, Bool, Float, Int, PyTree, Scalar

from .._manifolds._manifold import retract, tangent_dim
from .._numerics import safe_divide, safe_norm, scaled_norm, tree_where, usable_scale
from ._dense_step import dense_plan
from ._eigh import symmetric_eigh
from ._evidence import NOT_A_MINIMUM, Checks, Plan, default_tolerance, working_dtype
from ._operator_step import operator_plan
from ._steihaug import chart_hvp, lanczos_extremes
from ._trust_region import CholeskyModel, Spectrum

# The ratio credited to an uncut Newton step that shrank the gradient and lowered f by
# the trapezoid rule (`_decrease_ratio`): above the default `accept_cutoff` (1e-4), and
# neutral to both radius rules (between Newton's `low_cutoff` 0.25 and `high_cutoff`
# 0.75; LM's update divides Δ by max(1/3, 1 − (2·0.5 − 1)³) = 1).
_NEWTON_WORKED_RATIO = 0.5
# A predicted decrease below this many eps times |f| is not registered by the
# difference of f (`_decrease_ratio`).
_RESOLVABLE = 100
# A radius below this many eps times 1 + |y| is at the rounding level of the point:
# nothing is left to try, and the loop stops without evidence of a minimum.
_STALL_RADIUS = 10


class ChartSolverState(eqx.Module):
    """The state between steps: the model at the last accepted point `y`, and the
    proposal `y_eval` = retract(y, `proposed`) to be evaluated next.

    `proposed_is_newton` says whether `proposed` is the model's own minimiser, uncut
    by the radius or a chart's `step_limit` (see the acceptance rule in `step`).

    `radius` is the trust radius Δ of `Newton` (a length in the chart), and the
    inverse damping Δ of `LevenbergMarquardt` (its docstring says why the name).

    `hessian` is the chart Hessian (n, n) on the dense path and an empty array on the
    operator path, which never forms it (its products are recomputed from `fn`,
    `args` and `y` inside `step`).
    """

    first_step: Bool[Array, ""]
    y_eval: PyTree
    f: Scalar
    grad: Float[Array, " n"]
    hessian: Float[Array, "n n"] | Float[Array, " 0"]
    aux: Any
    proposed: Float[Array, " n"]
    proposed_is_newton: Bool[Array, ""]
    newton_norm: Scalar
    predicted_decrease: Scalar
    radius: Scalar
    terminate: Bool[Array, ""]
    result: optx.RESULTS
    num_accepted_steps: Int[Array, ""]
    checks: Checks
    step_length: Scalar


class AbstractChartSolver(optx.AbstractIterativeSolver):
    """Base of `Newton`, `GaussNewton` and `LevenbergMarquardt`: the loop above.

    Subclasses say how to build the model (`model`), how to step from it (`propose`),
    and how the trust radius (or inverse damping) responds to the model's fit
    (`next_radius`). `always_accept` turns off the acceptance test (pure steps).
    `uses_operator` chooses between a dense H and products H·v, which take at most
    `cg_max_steps` CG iterations per step.
    """

    rtol: AbstractVar[float | None]
    atol: AbstractVar[float | None]
    norm: AbstractVar[Callable[[PyTree], Scalar]]
    initial_radius: AbstractVar[float]
    # The least ratio of actual to predicted decrease at which a step is taken
    # (Nocedal & Wright's η in Algorithm 4.1; Ceres' min_relative_decrease).
    accept_cutoff: AbstractVar[float]
    # The most CG iterations per step on the operator path; None: 2n + 10 (`steihaug`).
    cg_max_steps: AbstractVar[int | None]

    @property
    @abc.abstractmethod
    def always_accept(self) -> bool:
        """Whether every step is taken (pure Newton / Gauss–Newton)."""

    @abc.abstractmethod
    def model(self, fn: Callable, y: PyTree, args: Any) -> tuple[Scalar, Array, Array, Any]:
        """(f, g, H, aux) of the objective in the chart at `y`, ω = 0."""

    @abc.abstractmethod
    def propose(
        self, grad: Float[Array, " n"], hessian: Float[Array, "n n"], model: Spectrum | CholeskyModel, radius: Scalar
    ) -> tuple[Float[Array, " n"], Bool[Array, ""]]:
        """The next step from the model, and whether it is the model's own minimiser
        (not shortened by the radius or damping). The model is given in Jacobi-scaled
        coordinates (`_trust_region.jacobi_scaling`; `model` is read off the scaled
        `hessian`, and gives `newton_step()`, `trust_region_step(radius)` and `scale`),
        the step is returned in them, and the radius bounds it there. A step the model
        cannot give exactly is non-finite: then the step is taken from the `Spectrum`."""

    @abc.abstractmethod
    def next_radius(self, radius: Scalar, step_norm: Scalar, ratio: Scalar) -> Scalar:
        """The radius after a step whose actual/predicted decrease was `ratio`."""

    @abc.abstractmethod
    def uses_operator(self, n: int) -> bool:
        """Whether the model's Hessian is used only through products H·v (the
        Steihaug–Toint path) at tangent dimension `n`; False: a dense n×n H."""

    def _tolerance(self, y: PyTree, f_dtype) -> tuple[jnp.dtype, Scalar]:
        """The working dtype at `y` (`working_dtype`) and the tolerance on the Newton
        step there, atol + rtol·norm(y)."""
        dtype = working_dtype(y, f_dtype)
        rtol = default_tolerance(dtype) if self.rtol is None else self.rtol
        atol = default_tolerance(dtype) if self.atol is None else self.atol
        return dtype, atol + rtol * self.norm(y)

    def init(self, fn, y, args, options, f_struct, aux_struct, tags) -> ChartSolverState:
        del fn, args, options, tags
        n = tangent_dim(y)
        # A least-squares solver's f_struct is the residuals' structure: any pytree.
        dtype = jnp.result_type(*(leaf.dtype for leaf in jax.tree.leaves(f_struct)))
        zero = jnp.zeros((), dtype)
        return ChartSolverState(
            first_step=jnp.array(True),
            y_eval=y,
            f=zero,
            grad=jnp.zeros((n,), dtype),
            hessian=jnp.zeros((0,) if self.uses_operator(n) else (n, n), dtype),
            aux=jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), aux_struct),
            proposed=jnp.zeros((n,), dtype),
            proposed_is_newton=jnp.array(False),
            newton_norm=jnp.asarray(jnp.inf, dtype),
            predicted_decrease=zero,
            radius=jnp.asarray(self.initial_radius, dtype),
            terminate=jnp.array(False),
            result=optx.RESULTS.successful,
            num_accepted_steps=jnp.array(0),
            checks=Checks.none(),
            step_length=zero,
        )

    def _decrease_ratio(self, state: ChartSolverState, f_eval, grad_eval, finite) -> Scalar:
        """Actual over predicted decrease of f for the step to `y_eval`.

        Near a minimum both are below the rounding error of f, which is eps times the
        size of the terms summed, not of f, so the ratio turns to noise and good steps
        get rejected. So a Newton step (`proposed_is_newton`: the minimiser of a convex
        model, uncut) also counts as good when it shrank the gradient, which Newton does
        quadratically there, and f fell by the trapezoid rule on the gradients at both
        ends (exact on a quadratic, and free of the cancellation that blurs the
        difference of f). Only uncut steps: along a step shortened by the radius or a
        chart's `step_limit`, f can rise while the gradient shrinks, and robust fits
        (Geman–McClure, Huber) 2-cycled on such steps.
        """
        # One scale for both gradients, so that the comparison survives any magnitude.
        scale = jnp.maximum(jnp.max(jnp.abs(grad_eval), initial=0.0), jnp.max(jnp.abs(state.grad), initial=0.0))
        scale = usable_scale(scale)
        gradient_shrank = safe_norm(grad_eval / scale) < safe_norm(state.grad / scale)
        trapezoid_decrease = -0.5 * ((state.grad + grad_eval) / scale) @ state.proposed * scale
        # Where the predicted decrease is below what f's own rounding can register (a
        # constant offset added to f, or a point-dependent part far smaller than f: u
        # scaled apart from v), the difference of f is noise, while the gradients carry
        # the point-dependent part to full precision: the trapezoid rule measures the
        # decrease instead, for every step.
        eps = jnp.finfo(state.f.dtype).eps
        resolvable = state.predicted_decrease > _RESOLVABLE * eps * (jnp.abs(state.f) + jnp.abs(f_eval))
        actual = jnp.where(resolvable, state.f - f_eval, trapezoid_decrease)
        ratio = safe_divide(actual, state.predicted_decrease)
        ratio = jnp.where(state.predicted_decrease > 0, ratio, -jnp.inf)
        newton_worked = state.proposed_is_newton & gradient_shrank & (trapezoid_decrease >= 0)
        ratio = jnp.where(newton_worked, jnp.maximum(ratio, _NEWTON_WORKED_RATIO), ratio)
        return jnp.where(finite, ratio, -jnp.inf)

    def _accept(self, state: ChartSolverState, f_eval, grad_eval, finite) -> tuple[Bool[Array, ""], Scalar]:
        """Step 1: whether `y_eval` is taken, and the radius after the step to it."""
        ratio = self._decrease_ratio(state, f_eval, grad_eval, finite)
        if self.always_accept:
            accept = jnp.array(True)
        else:
            accept = state.first_step | (finite & (ratio > self.accept_cutoff))
        radius = jnp.where(state.first_step, state.radius, self.next_radius(state.radius, state.step_length, ratio))
        return accept, radius

    def _stop(
        self, y, plan: Plan, proposed, radius, model_finite, dtype, tolerance
    ) -> tuple[Bool[Array, ""], optx.RESULTS]:
        """Step 4: whether to stop, and the verdict on `y`. Stop at a minimum; or,
        without that evidence, when nothing is left to try: the radius has shrunk to
        rounding level, or a pure step is within tolerance at a point that is not a
        minimum (a saddle)."""
        # A pure method's radius is a constant (1), not a measure of progress: at a point
        # of magnitude ≳ 1/(10 eps) it would read as stalled after the first step.
        stalled = (radius <= _STALL_RADIUS * jnp.finfo(dtype).eps * (1 + self.norm(y))) & (not self.always_accept)
        stuck = self.always_accept & (self.norm(proposed) <= tolerance)
        result = optx.RESULTS.where(plan.converged, optx.RESULTS.successful, NOT_A_MINIMUM)
        result = optx.RESULTS.where(model_finite, result, optx.RESULTS.nonfinite)
        return plan.converged | stalled | stuck | ~model_finite, result

    def step(self, fn, y, args, options, state: ChartSolverState, tags):
        del tags
        f_eval, grad_eval, hessian_eval, aux_eval = self.model(fn, state.y_eval, args)
        finite = jnp.isfinite(f_eval) & jnp.all(jnp.isfinite(grad_eval)) & jnp.all(jnp.isfinite(hessian_eval))

        # 1. Accept or reject y_eval.
        accept, radius = self._accept(state, f_eval, grad_eval, finite)
        y, f, grad, hessian, aux = tree_where(
            accept,
            (state.y_eval, f_eval, grad_eval, hessian_eval, aux_eval),
            (y, state.f, state.grad, state.hessian, state.aux),
        )
        model_finite = jnp.where(accept, finite, True)

        # 2. Is y a minimum? Measured by the Newton step, in the coarser of the point's
        # and f's precisions (`working_dtype`). 3. The next step, inside the chart's
        # trusted domain (pure methods take their step as it is: that is what makes
        # them pure). From a dense H, or from products H·v only (`uses_operator`).
        dtype, tolerance = self._tolerance(y, f.dtype)
        if self.uses_operator(grad.shape[0]):
            plan = operator_plan(self, fn, y, args, options, grad, radius, state.newton_norm, dtype, tolerance)
        else:
            plan = dense_plan(self, y, grad, hessian, radius, state.newton_norm, dtype, tolerance)
        model_finite = model_finite & plan.finite
        proposed = jnp.where(model_finite, plan.proposed, 0)

        # 4. Stop, or go on.
        terminate, result = self._stop(y, plan, proposed, radius, model_finite, dtype, tolerance)
        new_state = ChartSolverState(
            first_step=jnp.array(False),
            y_eval=retract(y, proposed),
            f=f,
            grad=grad,
            hessian=hessian,
            aux=aux,
            proposed=proposed,
            proposed_is_newton=plan.is_newton,
            newton_norm=plan.newton_norm,
            predicted_decrease=plan.predicted_decrease,
            radius=radius,
            terminate=terminate,
            result=result,
            num_accepted_steps=state.num_accepted_steps + accept.astype(int),
            checks=plan.checks,
            step_length=jnp.where(model_finite, plan.step_length, 0),
        )
        return y, new_state, aux

    def terminate(self, fn, y, args, options, state: ChartSolverState, tags):
        del fn, y, args, options, tags
        # Until the loop stops, `result` is only a verdict on the current point; the
        # loop's own test (`result == successful`) must not end it early.
        return state.terminate, optx.RESULTS.where(state.terminate, state.result, optx.RESULTS.successful)

    def postprocess(self, fn, y, aux, args, options, state: ChartSolverState, tags, result):
        del options, tags, result
        if self.uses_operator(state.grad.shape[0]):
            # No dense Hessian: the extreme eigenvalues are Lanczos estimates at y.
            _, hvp = chart_hvp(fn, y, args)
            smallest, largest, _, _ = lanczos_extremes(hvp, state.grad.shape[0], state.f.dtype)
            stats = {
                "value": state.f,
                "grad_norm": scaled_norm(state.grad),
                "min_eigenvalue": smallest,
                "max_eigenvalue": largest,
                "num_accepted_steps": state.num_accepted_steps,
                "checks": state.checks.as_dict(),
                "null_space_dim": state.checks.null_space_dim,
            }
            return y, aux, stats
        eigenvalues, _ = symmetric_eigh(state.hessian)
        stats = {
            "value": state.f,
            "grad_norm": scaled_norm(state.grad),
            "hessian": state.hessian,
            "min_eigenvalue": eigenvalues[0] if eigenvalues.size else jnp.zeros((), state.f.dtype),
            "max_eigenvalue": eigenvalues[-1] if eigenvalues.size else jnp.zeros((), state.f.dtype),
            "num_accepted_steps": state.num_accepted_steps,
            "checks": state.checks.as_dict(),
            "null_space_dim": state.checks.null_space_dim,
        }
        return y, aux, stats
