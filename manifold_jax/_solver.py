"""The solver loop shared by every method here: a quadratic model in the chart of the
current point, a step, and a retraction that re-centres the chart.

One step of `AbstractChartSolver.step` evaluates the objective's model (f, g, H) once,
at the point proposed by the previous step, then

1. accepts or rejects that point by comparing the actual decrease of f with the
   decrease the previous model predicted (trust-region methods), or always accepts
   it (the paper's pure step);
2. proposes the next step p from the model at the accepted point, scaled down if it
   would leave a chart's trusted domain (`step_limit`);
3. proposes the point retract(y, p): q ⊗ q(p) for rotations (eqs. 16–17).

One objective model per step, whatever happens, because under `vmap` the slowest
problem sets the cost of the whole batch (DESIGN.md, measured fact 3).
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

from ._manifold import retract, step_limit, tangent_dim
from ._eigh import symmetric_eigh
from ._misc import safe_norm
from ._trust_region import model_decrease


def default_tolerance(dtype) -> float:
    """The default rtol and atol: 1e-10 in float64, 1e-5 in float32 (radians for a
    rotation). Both sit a few orders of magnitude above the rounding floor of a
    Newton step, so a well-posed problem always reaches them."""
    return 1e-10 if jnp.finfo(dtype).bits >= 64 else 1e-5


class ChartSolverState(eqx.Module):
    """The state between steps: the model at the last accepted point `y`, and the step
    from `y` to the point `y_eval` proposed for the next evaluation."""

    first_step: Bool[Array, ""]
    y_eval: PyTree
    f: Scalar
    grad: Float[Array, " n"]
    hessian: Float[Array, "n n"]
    aux: Any
    step: Float[Array, " n"]
    predicted_decrease: Scalar
    radius: Scalar
    terminate: Bool[Array, ""]
    result: optx.RESULTS
    num_accepted_steps: Int[Array, ""]


def _tree_where(pred, on_true, on_false):
    return jax.tree.map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)


class AbstractChartSolver(optx.AbstractIterativeSolver):
    """Base of `Newton`, `GaussNewton` and `LevenbergMarquardt`: the loop above.

    Subclasses say how to build the model (`model`), how to step from it (`propose`),
    and how the trust radius (or inverse damping) responds to the model's fit
    (`next_radius`). `always_accept` turns off the acceptance test (pure steps).
    """

    rtol: AbstractVar[float | None]
    atol: AbstractVar[float | None]
    norm: AbstractVar[Callable[[PyTree], Scalar]]
    initial_radius: AbstractVar[float]

    @property
    @abc.abstractmethod
    def always_accept(self) -> bool:
        """Whether every step is taken (pure Newton / Gauss–Newton)."""

    @abc.abstractmethod
    def model(self, fn: Callable, y: PyTree, args: Any) -> tuple[Scalar, Array, Array, Any]:
        """(f, g, H, aux) of the objective in the chart at `y`, ω = 0."""

    @abc.abstractmethod
    def propose(self, grad: Float[Array, " n"], hessian: Float[Array, "n n"], radius: Scalar) -> Float[Array, " n"]:
        """The next step from the model."""

    @abc.abstractmethod
    def next_radius(self, radius: Scalar, step_norm: Scalar, ratio: Scalar) -> Scalar:
        """The radius after a step whose actual/predicted decrease was `ratio`."""

    def _tolerances(self, dtype) -> tuple[float, float]:
        rtol = default_tolerance(dtype) if self.rtol is None else self.rtol
        atol = default_tolerance(dtype) if self.atol is None else self.atol
        return rtol, atol

    def init(self, fn, y, args, options, f_struct, aux_struct, tags) -> ChartSolverState:
        del fn, args, options, tags
        n = tangent_dim(y)
        dtype = f_struct.dtype
        zero = jnp.zeros((), dtype)
        return ChartSolverState(
            first_step=jnp.array(True),
            y_eval=y,
            f=zero,
            grad=jnp.zeros((n,), dtype),
            hessian=jnp.zeros((n, n), dtype),
            aux=jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), aux_struct),
            step=jnp.zeros((n,), dtype),
            predicted_decrease=zero,
            radius=jnp.asarray(self.initial_radius, dtype),
            terminate=jnp.array(False),
            result=optx.RESULTS.successful,
            num_accepted_steps=jnp.array(0),
        )

    def step(self, fn, y, args, options, state: ChartSolverState, tags):
        del options, tags
        f_eval, grad_eval, hessian_eval, aux_eval = self.model(fn, state.y_eval, args)
        finite = jnp.isfinite(f_eval) & jnp.all(jnp.isfinite(grad_eval)) & jnp.all(jnp.isfinite(hessian_eval))

        # 1. Accept or reject y_eval, by the ratio of the actual to the predicted
        # decrease of f. Near a minimum both are below the rounding error of f, which
        # is eps times the size of the terms summed, not of f, so the ratio turns to
        # noise and good steps get rejected. So a step from a convex model that stayed
        # inside the region — a Newton step — is also accepted when it shrank the
        # gradient, which Newton does quadratically there. Measured on 10⁴ Wahba fits
        # from the identity (tests/wahba.py problems, seed 0): 12 rejected steps and
        # at most 9–11 steps per problem before, none and at most 7 after; under vmap
        # the batch pays the maximum.
        actual_decrease = state.f - f_eval
        positive = state.predicted_decrease > 0
        ratio = jnp.where(positive, actual_decrease / jnp.where(positive, state.predicted_decrease, 1), -jnp.inf)
        # Inside the trust region *and* not cut back by step_limit: a cut step is not
        # the Newton step, and f can rise along it while the gradient shrinks. Without
        # this test, on robust (Geman–McClure, Huber) fits such uphill steps were
        # accepted and 3–21 % of problems 2-cycled to max_steps; with it, at most 22
        # steps (benchmarks/variants.py, benchmarks/NOTES.md).
        newton_step = (safe_norm(state.step) < 0.99 * state.radius) & (step_limit(y, 1.01 * state.step) >= 1)
        gradient_shrank = safe_norm(grad_eval) < safe_norm(state.grad)
        # f(y) − f(y_eval) from the gradients at both ends (the trapezoid rule: exact on
        # a quadratic, and free of the cancellation that blurs the difference of f).
        gradient_decrease = -0.5 * (state.grad + grad_eval) @ state.step
        ratio = jnp.where(newton_step & gradient_shrank & (gradient_decrease >= 0), jnp.maximum(ratio, 0.5), ratio)
        ratio = jnp.where(finite, ratio, -jnp.inf)
        if self.always_accept:
            accept = jnp.array(True)
        else:
            accept = state.first_step | (finite & (ratio > 1e-4))
        radius = jnp.where(
            state.first_step,
            state.radius,
            self.next_radius(state.radius, safe_norm(state.step), ratio),
        )
        y, f, grad, hessian, aux = _tree_where(
            accept,
            (state.y_eval, f_eval, grad_eval, hessian_eval, aux_eval),
            (y, state.f, state.grad, state.hessian, state.aux),
        )
        model_finite = jnp.where(accept, finite, True)

        # 2. The next step, inside the chart's trusted domain (pure methods take their
        # step as it is: that is what makes them pure).
        step = self.propose(grad, hessian, radius)
        if not self.always_accept:
            step = step * step_limit(y, step)
        step = jnp.where(model_finite, step, 0)
        predicted = model_decrease(grad, hessian, step)

        # 3. Termination: the step the model asks for is within tolerance, i.e. the
        # gradient is small in the metric of the Hessian. (Not a test on the decrease
        # of f: near the optimum it is below f's rounding while the step still is not.)
        # A step cut short by the trust radius says nothing about convergence, unless
        # the radius itself has shrunk to rounding level (nothing is left to try).
        rtol, atol = self._tolerances(f.dtype)
        cut_short = safe_norm(step) >= 0.99 * radius
        stalled = radius <= 10 * jnp.finfo(f.dtype).eps * (1 + self.norm(y))
        small_step = (self.norm(step) <= atol + rtol * self.norm(y)) & (~cut_short | stalled | self.always_accept)
        result = optx.RESULTS.where(model_finite, optx.RESULTS.successful, optx.RESULTS.nonfinite)
        new_state = ChartSolverState(
            first_step=jnp.array(False),
            y_eval=retract(y, step),
            f=f,
            grad=grad,
            hessian=hessian,
            aux=aux,
            step=step,
            predicted_decrease=predicted,
            radius=radius,
            terminate=small_step | ~model_finite,
            result=result,
            num_accepted_steps=state.num_accepted_steps + accept.astype(int),
        )
        return y, new_state, aux

    def terminate(self, fn, y, args, options, state: ChartSolverState, tags):
        del fn, y, args, options, tags
        return state.terminate, state.result

    def postprocess(self, fn, y, aux, args, options, state: ChartSolverState, tags, result):
        del fn, args, options, tags, result
        eigenvalues, _ = symmetric_eigh(state.hessian)
        stats = {
            "value": state.f,
            "grad_norm": safe_norm(state.grad),
            "hessian": state.hessian,
            "min_eigenvalue": eigenvalues[0] if eigenvalues.size else jnp.zeros((), state.f.dtype),
            "max_eigenvalue": eigenvalues[-1] if eigenvalues.size else jnp.zeros((), state.f.dtype),
            "num_accepted_steps": state.num_accepted_steps,
        }
        return y, aux, stats
