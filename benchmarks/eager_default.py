"""Eager `mj.minimise` (no `jit`) on a 20-pair problem: the default path against
`compress=False`, the ratio issue 24 asks to be ≤ 1.1 (the compression decision must not
tax a call it does not help). Float64; best of 7 interleaved calls after a first one.

    python benchmarks/eager_default.py
"""

import time

import jax
import jax.numpy as jnp

import manifold_jax as mj


def wahba(r, a):
    u, v = a
    return jnp.sum((u - r.apply(v)) ** 2)


def geman_mcclure(r, a):
    u, v = a
    e = jnp.sum((u - r.apply(v)) ** 2, -1)
    return jnp.sum(e / (e + 0.25))


def main() -> None:
    jax.config.update("jax_enable_x64", True)  # an application may; the library never does
    v = jax.random.normal(jax.random.key(0), (20, 3))
    u = mj.SO3.exp(jnp.array([0.1, 0.2, 0.3])).apply(v) + 0.01 * jax.random.normal(jax.random.key(1), (20, 3))
    y0 = mj.SO3.identity(dtype=jnp.float64)
    for name, fn in (("Wahba", wahba), ("Geman-McClure", geman_mcclure)):
        best: dict = {}
        for compress in (None, False):
            jax.block_until_ready(mj.minimise(fn, y0, (u, v), compress=compress).value)
        for _ in range(7):
            for compress in (None, False):
                start = time.perf_counter()
                jax.block_until_ready(mj.minimise(fn, y0, (u, v), compress=compress).value)
                best[compress] = min(best.get(compress, float("inf")), time.perf_counter() - start)
        print(
            f"{name}: default {1e3 * best[None]:.2f} ms, compress=False {1e3 * best[False]:.2f} ms, "
            f"ratio {best[None] / best[False]:.2f}"
        )


if __name__ == "__main__":
    main()
