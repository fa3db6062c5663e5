"""The points and their charts: the quaternion algebra, `SO3`, `SE3`, `S2` and `Line3`
on the common `AbstractManifold` interface (retract, local, step limit), pytrees of
points as product manifolds, starting coverings, and conversions to scipy, jaxlie and
optax. Imports only `_numerics`."""
