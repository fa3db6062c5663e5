"""Problems the library ships: Wahba's, the rotation mean, and graphs (rotation
averaging and pose graphs: their containers, costs and initialisations, the sums over
edges solved by the sparse Newton step, and the marginal covariances of their
vertices). Imports `_solver`, `_manifolds` and `_numerics`."""
