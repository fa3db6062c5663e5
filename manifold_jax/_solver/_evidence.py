"""What `successful` means, in one place: the tolerance on the Newton step, the
checks that make the evidence of a minimum (`Checks`), the rounding floor of an
ill-conditioned problem, and what a step's plan decides (`Plan`). Both plans (the
dense one, `_dense_step.py`, and the operator one, `_operator_step.py`) fill the same
checks with the same meaning; the loop (`_chart_solver.py`) only reads them."""

import equinox as eqx
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int, PyTree, Scalar

from .._manifolds._manifold import tangent_dtype
from ._trust_region import FLAT_GRADIENT

# optimistix's results cannot be extended (its loop combines them with its own
# `RESULTS.where`), so a stop without evidence of a minimum reuses this one, and the
# entry points raise it with a message of their own.
NOT_A_MINIMUM = optx.RESULTS.nonlinear_divergence

# A Newton step at the rounding floor that is longer than this fraction of the previous
# one has stopped converging (a converging one shrinks quadratically; `at_rounding_floor`).
_FLOOR_SHRINK = 0.5


def default_tolerance(dtype) -> float:
    """The default rtol and atol: 1e-10 in float64, 1e-5 in float32 (radians for a
    rotation). Both sit a few orders of magnitude above the rounding floor of a
    Newton step, so a well-posed problem always reaches them."""
    return 1e-10 if jnp.finfo(dtype).bits >= 64 else 1e-5


def working_dtype(y: PyTree, f_dtype) -> jnp.dtype:
    """The less precise of the point's dtype and f's: a float32 point moves in float32
    steps however precise f is, so tolerances follow whichever is coarser."""
    point = jnp.dtype(tangent_dtype(y))
    return point if jnp.finfo(point).eps >= jnp.finfo(f_dtype).eps else jnp.dtype(f_dtype)


def resolved(curvatures: Array, tolerance: Scalar) -> Bool[Array, ""]:
    """Whether a gradient the size of the largest curvature times the tolerance is a
    normal float: then a gradient flushed to zero (XLA flushes subnormals on CPU)
    still means a Newton step within tolerance. A model whose curvature is non-zero
    but below that is no evidence of a minimum (an objective scaled by 1e-300: near
    its minimum every derivative is flushed to 0). A model that is exactly zero is
    that of a constant, whose every point is a minimum."""
    finfo = jnp.finfo(curvatures.dtype)
    largest = jnp.max(jnp.abs(curvatures), initial=0.0)
    return (largest == 0) | (largest * tolerance >= finfo.tiny)


class Checks(eqx.Module):
    """The evidence of a minimum at the last accepted point, check by check (in
    `sol.stats["checks"]`; `successful` needs all but `at_rounding_floor`):

    - `step_small`: the Newton step is within tolerance, or at the rounding floor;
    - `at_rounding_floor`: it is, by the rounding-floor rule (`at_rounding_floor`);
    - `no_slope`: g has no component along a direction of zero curvature;
    - `convex`: no curvature is negative beyond rounding;
    - `resolved`: the model's curvature times the tolerance is a normal float, or
      the model is exactly zero (`resolved`);
    - `null_space_dim`: the number of flat directions (curvature at the rounding level
      of the largest) without slope, which are no evidence against a minimum: a gauge
      freedom, up to 6 for a pose graph without an anchor and 3 for rotation
      averaging (the chart's own curvature along a symmetry can lift some of its
      directions above rounding, and those are solved for); −1 on the operator
      path, which does not count them.
    """

    step_small: Bool[Array, ""]
    at_rounding_floor: Bool[Array, ""]
    no_slope: Bool[Array, ""]
    convex: Bool[Array, ""]
    resolved: Bool[Array, ""]
    null_space_dim: Int[Array, ""]

    @classmethod
    def none(cls) -> "Checks":
        false = jnp.array(False)
        return cls(false, false, false, false, false, jnp.array(0))

    def as_dict(self) -> dict:
        return {
            "step_small": self.step_small,
            "at_rounding_floor": self.at_rounding_floor,
            "no_slope": self.no_slope,
            "convex": self.convex,
            "resolved": self.resolved,
        }


class Plan(eqx.Module):
    """What steps 2–3 of `AbstractChartSolver.step` decide at the accepted point: the
    verdict on it and the next step (`dense_plan`, `operator_plan`)."""

    converged: Bool[Array, ""]
    newton_norm: Scalar
    proposed: Float[Array, " n"]
    is_newton: Bool[Array, ""]
    predicted_decrease: Scalar
    finite: Bool[Array, ""]
    checks: Checks
    # |p̃|, the step's length in the coordinates the radius bounds it in.
    step_length: Scalar


def at_rounding_floor(n, y_norm, condition, newton_norm, previous_newton_norm, dtype, tolerance) -> Bool[Array, ""]:
    """Whether the Newton step has stopped shrinking at the rounding level of an
    ill-conditioned problem, below the tolerance's reach.

    The gradient along a weakly curved direction is known only to about eps times
    the largest curvature, so the Newton step there only to about eps·cond(H)
    (radians for a rotation, units of y otherwise). Newton converges quadratically
    down to that floor and then wanders on it, so a step below it that is no shorter
    than half the previous one is as close as the precision allows. The floor is
    capped at √tolerance: coarser than that, the answer is not called converged,
    whatever the reason (in float32, two pairs 1e-2 rad apart would otherwise stop
    with the twist between them 0.03 rad off). Measured against a 40-digit oracle,
    the answers that stop here are closer than a float64 SVD of the same data
    (`python benchmarks/conditioning.py`).
    """
    # The gradient's rounding level is the one `model_spectrum` calls a slope along a
    # flat direction noise: FLAT_GRADIENT·n·eps times the largest curvature. `n` is
    # the tangent dimension, `y_norm` the point's norm.
    floor = FLAT_GRADIENT * n * jnp.finfo(dtype).eps * condition * (1 + y_norm)
    floor = jnp.minimum(floor, jnp.sqrt(tolerance))
    return (newton_norm <= floor) & (newton_norm >= _FLOOR_SHRINK * previous_newton_norm)
