"""Derivatives of a solution with respect to the problem's data, on a manifold.

At a solution y* the *chart* gradient vanishes: g(ω = 0; y*, θ) = 0, with θ the
differentiable inputs (`args`, and arrays the objective closes over). The implicit
function theorem in the chart gives the tangent δω = −H⁻¹ ∂g/∂θ · θ̇, and the
solution moves as retract(y*, δω).

optimistix's own `ImplicitAdjoint` uses the *ambient* condition ∇_q f(q*) = 0, which
does not hold at a constrained optimum (∇_q f is normal to the manifold there, not
zero): its derivatives of the solution are wrong far beyond rounding, or its solve is
singular (`docs/design.md`, fact 2; `pytest tests/test_adjoint.py -k ambient`).

**The linear solve.** For small tangent spaces H is formed (n forward-over-reverse
passes) and solved by an SVD, which gives the minimum-norm answer when H is singular.
For large ones — where the solver itself works with products H·v
(`Newton.uses_operator`, the same threshold) — the solve is conjugate gradients on
the operator v ↦ H v, never forming H (`NormalisedCG`). At a minimum H is positive
semidefinite; a gauge freedom (rotation averaging's global rotation) makes it
singular, but the right-hand side −∂g/∂θ·θ̇ then has no component along the null
space (g vanishes along it for every θ), so the system is consistent and CG from 0,
whose Krylov space lies in H's range, converges to the same minimum-norm answer as
the SVD.

The implementation reuses optimistix's `implicit_jvp` with the root expressed in the
chart: the solve returns δ = 0 (a tangent vector at y*) with y* held as a constant,
the condition is the gradient of δ ↦ f(retract(y*, δ)) — whose Jacobian at 0 is the
chart Hessian H — and the output is retract(y*, δ), whose derivative pushes δ̇
through the retraction.
"""

import functools as ft
from typing import Any

import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from optimistix.internal import implicit_jvp

from .._manifolds._manifold import local, retract, tangent_dim, tangent_dtype
from .._numerics import usable_scale
from ._chart import pullback
from ._least_squares import AbstractChartLeastSquaresSolver
from ._losses import robust_cost
from ._newton import OPERATOR_THRESHOLD, Newton


class NormalisedCG(lx.AbstractLinearSolver):
    """`lineax.CG` on the right-hand side divided by its largest entry, so that its
    tolerances are relative to b as a whole: lineax's elementwise scale atol + rtol·|bᵢ|
    would demand an exact zero residual wherever bᵢ = 0 with atol = 0, and an atol in
    the objective's units would not be scale-free.

    **Arguments:** `rtol`: the residual tolerance, relative to max|b| (also an absolute
    one on the normalised problem); `max_steps`: lineax's default (10n) when None.
    """

    rtol: float
    max_steps: int | None = None

    def _cg(self) -> lx.CG:
        return lx.CG(rtol=self.rtol, atol=self.rtol, max_steps=self.max_steps)

    def init(self, operator, options):
        return self._cg().init(operator, options)

    def compute(self, state, vector, options):
        leaves = jax.tree.leaves(vector)
        scale = jnp.max(jnp.stack([jnp.max(jnp.abs(x), initial=0.0) for x in leaves])) if leaves else 1.0
        scale = jax.lax.stop_gradient(usable_scale(scale))
        solution, result, stats = self._cg().compute(state, jax.tree.map(lambda x: x / scale, vector), options)
        return jax.tree.map(lambda x: x * scale, solution), result, stats

    def transpose(self, state, options):
        return self._cg().transpose(state, options)

    def conj(self, state, options):
        return self._cg().conj(state, options)

    def assume_full_rank(self):
        return True


def _operator_solve(solver: Any, y0: Any) -> bool:
    """Whether the adjoint solves with products H·v: when the solver itself does
    (`mj.Newton`, whose `hessian` chooses), or, for a solver without that choice (the
    least-squares solvers form JᵀJ, but the adjoint's H is the full Hessian; any
    optimistix solver), from the same tangent dimension."""
    n = tangent_dim(y0)
    if isinstance(solver, Newton):
        return solver.uses_operator(n)
    return n >= OPERATOR_THRESHOLD


def _scalar_objective(fn, solver):
    """The scalar objective whose chart gradient vanishes at the solution, with aux:
    for a least-squares solver ½Σ|r|², or ½Σρ(|rᵢ|²) when it has a robust `loss`."""
    if isinstance(solver, optx.AbstractLeastSquaresSolver):
        loss = solver.loss if isinstance(solver, AbstractChartLeastSquaresSolver) else None

        def objective(y, args):
            residual, aux = fn(y, args)
            return robust_cost(loss, residual), aux

        return objective
    return fn


def _solve_in_chart(inputs):
    iterate, iterate_inputs = inputs
    y_star, residual = iterate(iterate_inputs)
    # δ = local(y*, y*) = 0, not a constant zero: under vmap a constant primal would be
    # unbatched while its tangent is batched, which JAX's custom_jvp cannot reconcile.
    return local(y_star, y_star), (y_star, residual)


def _chart_optimality(delta, residual, inputs):
    y_star, _ = residual
    _, (fn, solver, _, args, *_) = inputs
    objective = _scalar_objective(fn, solver)
    value_only = lambda y, a: objective(y, a)[0]
    return jax.grad(pullback(value_only, y_star, args))(delta)


class ImplicitAdjoint(optx.AbstractAdjoint):
    """Differentiate a solve by the implicit function theorem *in the chart*.

    The default adjoint of `mj.minimise`, `mj.maximise`, `mj.least_squares` and
    `mj.batch_minimise`; pass it to `optimistix.minimise` as well when the solver
    works on a manifold. Forward (`jax.jvp`, `jax.jacfwd`) and reverse mode, under
    `jax.vmap`.

    **Arguments:**

    - `linear_solver`: the `lineax` solver for H δω = −∂g/∂θ θ̇. The default (None)
        is an SVD of the formed H for small tangent spaces, which gives the
        minimum-norm answer when H is singular (a degenerate problem whose solution is
        not unique) rather than NaN, and for large ones (where `mj.Newton` uses
        Hessian-vector products) conjugate gradients on v ↦ H v (`NormalisedCG`, to
        √eps relative to the right-hand side), which never forms H. A `lineax.CG`
        given here is told that H is positive semidefinite.
    """

    linear_solver: lx.AbstractLinearSolver | None = None

    def apply(self, primal_fn, rewrite_fn, inputs, tags):
        del rewrite_fn, tags  # optimistix's rewrite is the ambient condition; see above.
        _, solver, y0, *_ = inputs
        linear_solver = self.linear_solver
        if linear_solver is None:
            if _operator_solve(solver, y0):
                eps = jnp.finfo(tangent_dtype(y0)).eps
                linear_solver = NormalisedCG(rtol=float(eps) ** 0.5)
            else:
                linear_solver = lx.AutoLinearSolver(well_posed=False)
        operator_tags = {lx.symmetric_tag}
        if isinstance(linear_solver, (lx.CG, NormalisedCG)):
            operator_tags.add(lx.positive_semidefinite_tag)
        inputs = inputs + (ft.partial(eqxi.while_loop, kind="lax"),)
        delta, (y_star, residual) = implicit_jvp(
            _solve_in_chart,
            _chart_optimality,
            (primal_fn, inputs),
            frozenset(operator_tags),
            linear_solver,
        )
        y_star = jax.tree.map(jax.lax.stop_gradient, y_star)
        return retract(y_star, delta), residual
