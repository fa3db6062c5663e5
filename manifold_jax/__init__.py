"""manifold_jax: Newton's method on SO(3) and the manifolds built on it, in JAX.

Taylor & Kriegman, *Minimization on the Lie Group SO(3) and Related Manifolds*
(Yale TR 9405, 1994): the objective is written in a local chart R0·exp(J(ω)) at the
current point, its gradient and Hessian at ω = 0 give a Newton step, and a
quaternion multiplication re-centres the chart.
"""

from . import g2o as g2o, losses as losses, manifold as manifold, objectives as objectives
from ._manifolds._line import Line3 as Line3
from ._manifolds._manifold import (
    AbstractManifold as AbstractManifold,
    local as local,
    retract as retract,
    tangent_dim as tangent_dim,
)
from ._manifolds._se3 import SE3 as SE3
from ._manifolds._so3 import SO3 as SO3
from ._manifolds._sphere import S2 as S2
from ._manifolds._tangent import (
    apply_updates as apply_updates,
    tangent_grad as tangent_grad,
    zero_tangent as zero_tangent,
)
from ._problems._marginals import marginal_covariances as marginal_covariances
from ._problems._means import geodesic_mean as geodesic_mean
from ._problems._sparse import (
    EdgeSum as EdgeSum,
    pose_graph_edges as pose_graph_edges,
    rotation_averaging_edges as rotation_averaging_edges,
    sparse_minimise as sparse_minimise,
)
from ._solver._adjoint import ImplicitAdjoint as ImplicitAdjoint
from ._solver._batch import batch_minimise as batch_minimise
from ._solver._chart import value_grad_hessian as value_grad_hessian
from ._solver._chart_solver import AbstractChartSolver as AbstractChartSolver
from ._solver._covariance import covariance as covariance
from ._solver._least_squares import GaussNewton as GaussNewton, LevenbergMarquardt as LevenbergMarquardt
from ._solver._minimise import least_squares as least_squares, maximise as maximise, minimise as minimise
from ._solver._multistart import multistart as multistart
from ._solver._newton import Newton as Newton
from ._version import __version__ as __version__
