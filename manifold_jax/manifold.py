"""Functions on points and on pytrees of points and arrays, as one namespace.

A pytree of points (`SO3`, `SE3`, `S2`, `Line3`) and arrays is a product manifold:
its tangent vector is the concatenation of its leaves' tangent vectors in
`jax.tree.leaves` order (arrays are Euclidean, and move by addition). These are the
only functions the solvers use to move on it, so a new manifold needs no solver
changes. `mj.retract`, `mj.local` and `mj.tangent_dim` are the same functions under
their flat names (as `jaxlie.manifold` collects jaxlie's).

```python
import jax.numpy as jnp
import manifold_jax as mj

y = (mj.SO3.identity(), jnp.zeros(2))
assert mj.manifold.tangent_dim(y) == 5
z = mj.manifold.retract(y, jnp.array([0.1, 0.0, 0.0, 1.0, 2.0]))
mj.manifold.local(y, z)          # the same tangent vector back
```
"""

from ._manifolds._manifold import (
    AbstractManifold as AbstractManifold,
    is_point as is_point,
    local as local,
    retract as retract,
    step_limit as step_limit,
    tangent_dim as tangent_dim,
)
from ._manifolds._tangent import (
    apply_updates as apply_updates,
    tangent_grad as tangent_grad,
    zero_tangent as zero_tangent,
)

__all__ = [
    "AbstractManifold",
    "apply_updates",
    "is_point",
    "local",
    "retract",
    "step_limit",
    "tangent_dim",
    "tangent_grad",
    "zero_tangent",
]
