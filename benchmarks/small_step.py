"""What the dense step's linear algebra costs under `vmap`, per problem, for the
tangent sizes of the dense path: 3 (SO(3)), 6 (SE(3)), 7 (similarity).

    python benchmarks/small_step.py [batch]

Timed, each vmapped over `batch` random positive definite models (default 256, the
size `benchmarks/compress_crossover.py` solves): the library's eigendecomposition
(`_eigh.symmetric_eigh`: the closed form for 3, cyclic Jacobi for 4–8), the whole
exact trust-region step read off it (`model_spectrum` + `trust_region_step`),
LAPACK's `jnp.linalg.eigh` (not used on this path: its batched kernels hung under
vmap, see NOTES), and a Cholesky solve (`jax.scipy.linalg.cho_factor`/`cho_solve`),
what a Newton step inside the trust region needs. Best of 9; µs per problem.
"""

import sys
import time

from _common import jax, jnp, np

from manifold_jax._solver._eigh import symmetric_eigh
from manifold_jax._solver._trust_region import model_spectrum, trust_region_step


def main():
    batch = int(sys.argv[1]) if len(sys.argv) > 1 else 256
    rng = np.random.default_rng(0)
    for n in (3, 6, 7):
        a = rng.normal(size=(batch, n, n))
        hessian = jnp.asarray(a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(n))
        grad = jnp.asarray(rng.normal(size=(batch, n)))
        methods = {
            "symmetric_eigh": (lambda g, h: symmetric_eigh(h)[0]),
            "spectrum + trust-region step": (lambda g, h: trust_region_step(model_spectrum(g, h), jnp.asarray(1.0))[0]),
            "LAPACK eigh": (lambda g, h: jnp.linalg.eigh(h)[0]),
            "Cholesky solve": (lambda g, h: jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(h), g)),
        }
        for name, method in methods.items():
            call = jax.jit(jax.vmap(method))
            start = time.perf_counter()
            compiled = call.lower(grad, hessian).compile()
            compile_seconds = time.perf_counter() - start
            compiled(grad, hessian).block_until_ready()
            best = float("inf")
            for _ in range(9):
                start = time.perf_counter()
                compiled(grad, hessian).block_until_ready()
                best = min(best, time.perf_counter() - start)
            print(
                f"n = {n}  {name:30s} {best / batch * 1e6:8.3f} µs/problem   compile {compile_seconds:5.2f} s",
                flush=True,
            )


if __name__ == "__main__":
    main()
