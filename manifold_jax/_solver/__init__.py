"""Solving on a pytree of points: the chart model (f, g, H by `jax` at ω = 0), the
dense and operator trust-region steps and the loop that runs them (`_chart_solver`),
Newton, Gauss–Newton and Levenberg–Marquardt, robust losses and graduated
non-convexity, the exact compression of polynomial objectives, the implicit adjoint,
the entry points (`minimise`, `least_squares`, `batch_minimise`, `multistart`) and the
covariance of a solution. Imports `_manifolds` and `_numerics`."""
