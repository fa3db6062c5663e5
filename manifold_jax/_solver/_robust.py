"""Robust least squares: `mj.least_squares(..., loss=...)`, and graduated non-convexity.

A loss goes to the solver: to `mj.GaussNewton` and `mj.LevenbergMarquardt` as their
`loss` field (their model is then Ceres' corrected Gauss–Newton model, see
`_least_squares.py`), and to a minimiser such as `mj.Newton` as the scalar objective
½Σρ(|rᵢ|²).

**Graduated non-convexity** (GNC; Yang, Antonante, Tzoumas and Carlone, *Graduated
Non-Convexity for Robust Spatial Perception: From Non-Minimal Solvers to Global
Outlier Rejection*, RA-L 2020). Geman–McClure and the truncated quadratic are
non-convex, so a local solve from a poor start can end on a wrong minimum. GNC solves a
sequence of surrogates ρ_μ instead, each warm-started from the last: the first so close
to least squares that any start works, the last the loss itself.

- GNC-GM: ρ_μ(s) = μc̄² s / (μc̄² + s), i.e. `GemanMcClure(√μ·a)`; quadratic as
  μ → ∞, the loss at μ = 1; μ₀ = 2 s_max / c̄², then μ ← μ / `MU_FACTOR` until μ = 1.
- GNC-TLS: the surrogate `TruncatedQuadraticSurrogate` below; convex as μ → 0,
  the truncated quadratic as μ → ∞; μ₀ = c̄² / (2 s_max − c̄²), then μ ← `MU_FACTOR`·μ until
  no residual lies in the transition band (the paper's weights are then all 0 or 1).

s_max is the largest squared block norm at the least-squares solution (the paper's
first step), and μ₀ is the paper's Remark 5, as in GTSAM's `GncOptimizer` (which also
floors the TLS μ₀ at 1e-6 and stops when the least-squares fit has no residual beyond
the threshold's reach: then the loss is least squares near the fit). The paper
alternates a weighted least-squares solve with a closed-form weight update; by the
Black–Rangarajan duality behind it, that is the minimisation of the surrogate itself,
which is what each stage here does, with the same solver as the final solve (to the
loose tolerance `STAGE_TOLERANCE`).

The stages run in a `lax.while_loop` (one trace of the stage solve, whatever the
number of stages; under `vmap` it runs until the last problem is done) on inputs with
their gradients stopped. The derivative of the result is that of the final solve, on
the true loss, started at the stages' result: the implicit adjoint at its solution,
which is exact there because the stages only choose the basin.
"""

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Float, PyTree

from .._numerics import masked_sqrt, safe_divide
from ._least_squares import AbstractChartLeastSquaresSolver
from ._losses import (
    AbstractLoss,
    GemanMcClure,
    TruncatedQuadratic,
    robust_cost,
    squared_norms,
)

# The factor of μ per stage: 2, where the paper and GTSAM's `GncParams` use 1.4. Under
# vmap the stages run until the slowest problem's last one, so their number is the cost;
# on Wahba fits with outliers (GNC-GM and GNC-TLS) 2 recovered the same fits as 1.4 in
# half the stages (log 2 / log 1.4 ≈ 2) and fewer solver steps.
MU_FACTOR = 2.0
# The most stages (the paper's and GTSAM's default).
MAX_STAGES = 100
# GTSAM's floor on the TLS μ₀: a residual far beyond the threshold gives μ₀ → 0, where
# the surrogate is flat.
TLS_MIN_MU = 1e-6
# The solver's rtol and atol in the stages before the final solve, which only choose
# the basin that the final solve (at the solver's own tolerance) converges in. Measured
# on Wahba fits with outliers (GemanMcClure, from the identity): the same fits
# recovered as with the default tolerance, in several times fewer solver steps.
STAGE_TOLERANCE = 1e-3


class TruncatedQuadraticSurrogate(AbstractLoss):
    """Yang et al.'s GNC surrogate of the truncated quadratic (GNC-TLS, with r² = s and
    c̄ = threshold): ρ_μ(s) = s for s ≤ μ/(μ+1) c̄²; 2c̄√(μ(μ+1)) √s − μ(c̄² + s)
    up to (μ+1)/μ c̄²; c̄² beyond. Convex as μ → 0 (linear in √s over the middle band,
    which then covers almost everything), the truncated quadratic as μ → ∞."""

    threshold: Float[Array, ""] | float
    mu: Float[Array, ""] | float

    def _band(self, s):
        c2 = self.threshold**2
        inner = s <= self.mu / (self.mu + 1) * c2
        outer = s >= (self.mu + 1) / self.mu * c2
        return c2, inner, outer, ~inner & ~outer

    def value(self, s):
        c2, inner, outer, middle = self._band(s)
        slope = 2 * self.threshold * jnp.sqrt(self.mu * (self.mu + 1))
        transition = slope * masked_sqrt(s, middle) - self.mu * (c2 + s)
        return jnp.where(inner, s, jnp.where(outer, c2, transition))

    def first_derivative(self, s):
        _, inner, outer, middle = self._band(s)
        slope = self.threshold * jnp.sqrt(self.mu * (self.mu + 1))
        transition = slope / masked_sqrt(s, middle) - self.mu
        return jnp.where(inner, jnp.ones_like(s), jnp.where(outer, jnp.zeros_like(s), transition))

    def second_derivative(self, s):
        _, _, _, middle = self._band(s)
        slope = self.threshold * jnp.sqrt(self.mu * (self.mu + 1))
        root = masked_sqrt(s, middle)
        return jnp.where(middle, -0.5 * slope / (s * root), jnp.zeros_like(s))


class _WithAux(eqx.Module):
    fn: Callable

    def __call__(self, y, args):
        return self.fn(y, args), None


class _RobustObjective(eqx.Module):
    """½Σρ(|rᵢ|²) of a residual function `fn(y, args) -> (residual, aux)`, for a
    minimiser."""

    fn: Callable
    loss: AbstractLoss | None

    def __call__(self, y, args):
        residual, aux = self.fn(y, args)
        return robust_cost(self.loss, residual), aux


def _with_loss(solver, loss: AbstractLoss | None):
    """The least-squares solver with its `loss` field set to `loss`."""
    return eqx.tree_at(lambda s: s.loss, solver, loss, is_leaf=lambda x: x is None)


def _solve(fn, solver, loss, y0, args, *, options, max_steps, adjoint, throw) -> optx.Solution:
    """One solve of ½Σρ(|rᵢ|²) (½Σ|r|² for loss None); `fn` returns (residual, aux)."""
    common: dict[str, Any] = dict(options=options, has_aux=True, max_steps=max_steps, adjoint=adjoint, throw=throw)
    if isinstance(solver, optx.AbstractMinimiser):
        return optx.minimise(_RobustObjective(fn, loss), solver, y0, args, **common)
    return optx.least_squares(fn, _with_loss(solver, loss), y0, args, **common)


def _loosened(solver: optx.AbstractIterativeSolver):
    """`solver` with rtol = atol = `STAGE_TOLERANCE` (every optimistix solver has them:
    `optx.AbstractIterativeSolver` declares both)."""
    return eqx.tree_at(
        lambda s: (s.rtol, s.atol), solver, (STAGE_TOLERANCE, STAGE_TOLERANCE), is_leaf=lambda x: x is None
    )


def _stop_gradient(tree):
    return jax.tree.map(lambda x: jax.lax.stop_gradient(x) if eqx.is_inexact_array(x) else x, tree)


class _StageState(eqx.Module):
    y: PyTree
    mu: jax.Array
    stage: jax.Array
    steps: jax.Array
    done: jax.Array


def _graduated_start(fn, solver, loss, y0, args, *, options, max_steps, adjoint):
    """The GNC stages, from `y0`: returns the point to start the final solve from, the
    number of surrogate stages and the total steps of all stage solves."""
    # Gradients stop here: through closed-over arrays as well, hence the closure
    # conversion (its constants become leaves that `_stop_gradient` reaches).
    fn = eqx.filter_closure_convert(fn, y0, args)
    fn, solver, loss, y0, args = _stop_gradient((fn, solver, loss, y0, args))
    solver = _loosened(solver)
    solve = lambda loss_, y: _solve(  # noqa: E731
        fn, solver, loss_, y, args, options=options, max_steps=max_steps, adjoint=adjoint, throw=False
    )
    first = solve(None, y0)
    s_max = jnp.max(squared_norms(fn(first.value, args)[0]), initial=0)
    steps = first.stats["num_steps"]
    if isinstance(loss, GemanMcClure):
        c2 = jnp.asarray(loss.a, s_max.dtype) ** 2
        mu = 2 * s_max / c2
        surrogate = lambda mu_: GemanMcClure(jnp.sqrt(mu_) * loss.a)  # noqa: E731
        done = mu <= 1
    else:
        c2 = jnp.asarray(loss.threshold, s_max.dtype) ** 2
        excess = 2 * s_max - c2
        mu = jnp.maximum(safe_divide(c2, excess), TLS_MIN_MU)  # (unused when done: no stage runs)
        surrogate = lambda mu_: TruncatedQuadraticSurrogate(loss.threshold, mu_)  # noqa: E731
        done = excess <= 0

    def body(state: _StageState) -> _StageState:
        sol = solve(surrogate(state.mu), state.y)
        if isinstance(loss, GemanMcClure):
            mu = state.mu / MU_FACTOR
            # μ = 1 is the loss itself: the final solve.
            finished = mu <= 1
        else:
            s = squared_norms(fn(sol.value, args)[0])
            band = (s > state.mu / (state.mu + 1) * c2) & (s < (state.mu + 1) / state.mu * c2)
            mu = state.mu * MU_FACTOR
            finished = ~jnp.any(band)
        return _StageState(
            y=sol.value,
            mu=mu,
            stage=state.stage + 1,
            steps=state.steps + sol.stats["num_steps"],
            done=finished | (state.stage + 1 >= MAX_STAGES),
        )

    start = _StageState(y=first.value, mu=mu, stage=jnp.array(0), steps=steps, done=done)
    state = jax.lax.while_loop(lambda s: ~s.done, body, start)
    return state.y, state.stage, state.steps


def robust_least_squares(
    fn: Callable,
    y0: PyTree,
    args: PyTree,
    solver: optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser,
    loss: AbstractLoss | None,
    graduated: bool,
    *,
    options: dict[str, Any] | None,
    max_steps: int | None,
    adjoint: optx.AbstractAdjoint,
    throw: bool,
    has_aux: bool,
) -> optx.Solution:
    """`mj.least_squares` with a robust loss, and with graduated non-convexity (see the
    module). `solver` and `adjoint` are already chosen; `loss=None` takes the solver's
    own. With `graduated`, `sol.stats` also holds `gnc_stages` (surrogate stages before
    the final solve) and `gnc_steps` (solver steps over all stages, the first
    least-squares solve included)."""
    has_loss = isinstance(solver, AbstractChartLeastSquaresSolver)
    if loss is None and has_loss:
        loss = solver.loss
    if not isinstance(solver, optx.AbstractMinimiser) and not has_loss:
        raise TypeError(
            f"a robust loss needs mj.GaussNewton, mj.LevenbergMarquardt or a minimiser (mj.Newton); "
            f"{type(solver).__name__} has no `loss`."
        )
    if loss is not None and not isinstance(loss, AbstractLoss):
        raise TypeError(f"loss must be an mj.losses.AbstractLoss; got {type(loss).__name__}.")
    if graduated and not isinstance(loss, (GemanMcClure, TruncatedQuadratic)):
        raise ValueError(
            "graduated=True is graduated non-convexity for mj.losses.GemanMcClure or "
            f"mj.losses.TruncatedQuadratic; got loss={loss!r}."
        )
    fn = fn if has_aux else _WithAux(fn)
    common = dict(options=options, max_steps=max_steps, adjoint=adjoint)
    if not graduated:
        return _solve(fn, solver, loss, y0, args, throw=throw, **common)
    start, stages, steps = _graduated_start(fn, solver, loss, y0, args, **common)
    sol = _solve(fn, solver, loss, start, args, throw=throw, **common)
    stats = dict(sol.stats, gnc_stages=stages, gnc_steps=steps)
    return eqx.tree_at(lambda s: s.stats, sol, stats)
