"""Ready-made objectives: Wahba's problem, the fit behind `python -m manifold_jax`.

Wahba's problem is argmin over R in SO(3) of Σₖ wₖ |uₖ − R vₖ|², the convention of
scipy's `Rotation.align_vectors(u, v, weights)`: R maps the v's onto the u's, and
the weights mean what they mean there (see `wahba_data`: ≥ 0, at most one infinite).

**Three points are enough.** With A the n×3 matrix of rows √wₖ vₖᵀ, C that of rows
√wₖ uₖᵀ, and A = QT its thin QR factorisation,

    Σ w|u − R v|² = |C − A Rᵀ|²_F = |QᵀC − T Rᵀ|²_F + |C − Q QᵀC|²_F,

because the columns of Q span those of A. The first term is a Wahba problem with the
three points u′ⱼ = (QᵀC)ⱼ, v′ⱼ = Tⱼ (the rows); the second does not depend on R. So
each evaluation of the objective, and of its chart gradient and Hessian, costs the
same for 3 points or 3000.

Why not the shorter expansion Σ w(|u|² + |v|²) − 2 tr(Rᵀ B), B = Σ w u vᵀ? It is as
cheap, but it computes a small cost as the difference of two large numbers, so its
rounding error is eps · Σ w|u|², not eps · cost. The trust-region test compares
decreases of f between iterates; below that rounding level it rejects good steps.
Measured on random fits from the identity, in float64 and float32, the expanded form
ended farther from the SVD solution and took more steps than the n-term sum, which
the three-point form matched.
"""

from ._problems._coupled import (
    PoseGraph as PoseGraph,
    RotationGraph as RotationGraph,
    block_colouring as block_colouring,
    chordal_initialisation as chordal_initialisation,
    pose_graph_cost as pose_graph_cost,
    pose_graph_initialisation as pose_graph_initialisation,
    pose_graph_residuals as pose_graph_residuals,
    rotation_averaging_cost as rotation_averaging_cost,
    rotation_averaging_residuals as rotation_averaging_residuals,
)
from ._problems._wahba import (
    WahbaData as WahbaData,
    wahba_cost as wahba_cost,
    wahba_data as wahba_data,
    wahba_svd as wahba_svd,
    wahba_uniqueness as wahba_uniqueness,
)

__all__ = [
    "block_colouring",
    "chordal_initialisation",
    "pose_graph_cost",
    "pose_graph_initialisation",
    "pose_graph_residuals",
    "PoseGraph",
    "rotation_averaging_cost",
    "rotation_averaging_residuals",
    "RotationGraph",
    "wahba_cost",
    "wahba_data",
    "wahba_svd",
    "wahba_uniqueness",
    "WahbaData",
]
