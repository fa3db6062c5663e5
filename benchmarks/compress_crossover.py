"""Where the automatic compression starts paying: `compress=True` against
`compress=False` under `jax.jit` (`mj.batch_minimise`, 256 fits from the identity),
for the direct Wahba objective Σ|u − R v|² on SO(3) and point-to-point registration
Σ|R p + t − q|² on SE(3), at several numbers of points, with the choice of the
automatic rule (`compress=None`, `_compress.decide`) beside each row.

    python benchmarks/compress_crossover.py [n ...]

The rule must never choose the compressed path where it measured slower (issue 24).
Prints one line per family and n (µs per fit, best of interleaved repeats).
"""

import sys

from _common import best_times, jax, jnp, mj, np, random_rotations, wahba_direct, wahba_problems

from manifold_jax._solver import _compress

NUM = 256


def se3_cost(pose, args):
    p, q = args
    return jnp.sum((pose.apply(p) - q) ** 2)


def main():
    sizes = [int(x) for x in sys.argv[1:]] or [10, 20, 40, 80, 200, 2000]
    rng = np.random.default_rng(0)
    calls, chosen = {}, {}
    for n in sizes:
        problems = wahba_problems(rng, NUM, pairs=n)
        u, v = jnp.asarray(problems["u"]), jnp.asarray(problems["v"])
        r0 = mj.SO3.identity((NUM,), dtype=jnp.float64)
        rotation = jnp.asarray(random_rotations(rng, NUM))
        p = jnp.asarray(rng.standard_normal((NUM, n, 3)))
        q = jnp.einsum("nij,nkj->nki", rotation, p) + 5 * jnp.asarray(rng.standard_normal((NUM, 1, 3)))
        pairs = (p, q + 0.05 * jnp.asarray(rng.standard_normal(q.shape)))
        t0 = mj.SE3.identity((NUM,), dtype=jnp.float64)
        for family, fn, y0, args, dim in (
            ("SO(3) Wahba", wahba_direct, r0, (u, v), 3),
            ("SE(3) p2p", se3_cost, t0, pairs, 6),
        ):
            for flag in (True, False):
                solve = jax.jit(
                    lambda y, a, fn=fn, flag=flag: mj.batch_minimise(fn, y, a, compress=flag).stats["num_steps"]
                )
                calls[(family, n, flag)] = (solve, (y0, args))
            one = (y0[0], jax.tree.map(lambda x: x[0], args))
            chosen[(family, n)] = _compress.decide(fn, *one, dim)
    best = best_times(calls, repeats=7)  # pyright: ignore[reportArgumentType]
    for family, n in chosen:
        compressed, plain = best[(family, n, True)], best[(family, n, False)]  # pyright: ignore[reportArgumentType]
        print(
            f"{family:12s} n = {n:5d}  compressed {compressed / NUM * 1e6:8.1f} µs/fit  plain {plain / NUM * 1e6:8.1f}"
            f"  ratio {compressed / plain:5.2f}  automatic: {'compress' if chosen[(family, n)] else 'plain'}"
        )


if __name__ == "__main__":
    main()
