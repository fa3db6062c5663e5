"""Robust losses on residual blocks, as Ceres' `LossFunction`.

A loss ρ acts on the squared norm s = |rᵢ|² of each residual block rᵢ, and the cost is
½ Σᵢ ρ(sᵢ) (Ceres' convention: ρ(s) = s is plain least squares ½Σ|rᵢ|²). Every loss
here has ρ(0) = 0 and ρ'(0) = 1, so that it is ordinary least squares for small
residuals, and the scale parameter is a residual *norm*: blocks with |r| well below it
count as inliers.

Residual blocks: `fn` of `mj.least_squares` returns a pytree of arrays; in a leaf of
two or more dimensions each vector along the last axis is a block (an (m, k) array is
m blocks of size k); a leaf of shape (m,) is m blocks of size 1, a scalar one block.

| loss | ρ(s) |
|---|---|
| `Huber(a)` | s for s ≤ a², 2a√s − a² beyond |
| `Cauchy(a)` | a² log(1 + s/a²) |
| `GemanMcClure(a)` | a² s / (a² + s) |
| `TruncatedQuadratic(threshold)` | min(s, threshold²) |

Every scale must be a finite positive number whose square is a normal float (as scipy
refuses `f_scale ≤ 0`): a concrete one is checked when the loss is built, with a
one-line `ValueError`; a traced one is taken as it is.

Huber and Cauchy are Ceres' `HuberLoss(a)` and `CauchyLoss(a)`. Geman–McClure and the
truncated quadratic (truncated least squares) are as in Yang, Antonante, Tzoumas and
Carlone, *Graduated Non-Convexity for Robust Spatial Perception: From Non-Minimal
Solvers to Global Outlier Rejection* (RA-L 2020), with c̄ = a (resp. threshold):
both are non-convex, and `mj.least_squares(..., graduated=True)` minimises them by
graduated non-convexity (`manifold_jax/_solver/_robust.py`).
"""

from ._solver._losses import (
    AbstractLoss as AbstractLoss,
    Cauchy as Cauchy,
    GemanMcClure as GemanMcClure,
    Huber as Huber,
    TruncatedQuadratic as TruncatedQuadratic,
    robust_cost as robust_cost,
    squared_norms as squared_norms,
)

__all__ = ["AbstractLoss", "Cauchy", "GemanMcClure", "Huber", "TruncatedQuadratic", "robust_cost", "squared_norms"]
