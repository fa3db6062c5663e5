"""The direct Wahba objective Σ|u − R v|², as a user writes it, through
`mj.batch_minimise` with the compressed path (`compress=None`, the default, which
compresses it) and without (`compress=False`), at n = 20 and n = 2000 points, against
the vmapped SVD closed form (B = Σ u vᵀ included) in the same run.

    python benchmarks/compress.py [--quick]

Reports µs per fit (best of interleaved repeats), the ratios the issue sets as
targets (compressed n = 2000 over compressed n = 20; compressed n = 20 over the SVD),
steps and the largest angle to the SVD solution. Then SE(3) point-to-point at 20,
200 and 2000 points, compressed against plain, with the automatic rule's choice
(`se3_rows`). Writes benchmarks/results/compress[_quick].json.
"""

from _common import (
    best_times,
    closed_form_jax,
    jax,
    jnp,
    mj,
    np,
    parse_args,
    print_table,
    random_rotations,
    rotation_angle,
    setup,
    wahba_direct,
    wahba_problems,
    write_json,
)


def main():
    options = parse_args((__doc__ or "").partition("\n")[0])
    num = 256 if options.quick else 2048
    info = setup("compress", N=num)
    rows, times = [], {}
    for n in (20, 2000):
        problems = wahba_problems(np.random.default_rng(options.seed), num, pairs=n)
        u, v = jnp.asarray(problems["u"]), jnp.asarray(problems["v"])
        y0 = mj.SO3.identity((num,), dtype=jnp.float64)
        solves = {
            c: jax.jit(lambda u, v, c=c: mj.batch_minimise(wahba_direct, y0, (u, v), compress=c)) for c in (None, False)
        }
        svd = jax.jit(jax.vmap(lambda u, v: closed_form_jax(u.T @ v)))
        oracle = np.asarray(svd(u, v))
        calls = {"compressed": (solves[None], (u, v)), "plain": (solves[False], (u, v)), "svd": (svd, (u, v))}
        best = best_times(calls, repeats=options.repeats or 5)
        for name, seconds in best.items():
            times[(n, name)] = seconds / num * 1e6
        for name in ("compressed", "plain"):
            sol = calls[name][0](u, v)
            angle = rotation_angle(np.asarray(sol.value.as_matrix()), oracle)
            rows.append({
                "n": n, "path": name, "us_per_fit": times[(n, name)], "svd_us_per_fit": times[(n, "svd")],
                "mean_steps": float(np.mean(sol.stats["num_steps"])), "max_angle_to_svd": float(np.max(angle)),
            })  # fmt: skip
    print_table(
        rows,
        [("n", "n", "{}"), ("path", "path", "{}"), ("us_per_fit", "µs/fit", "{:.1f}"), ("svd_us_per_fit", "SVD µs/fit", "{:.1f}"),
         ("mean_steps", "steps", "{:.2f}"), ("max_angle_to_svd", "max angle to SVD", "{:.1e}")],
    )  # fmt: skip
    ratios = {
        "compressed_2000_over_20": times[(2000, "compressed")] / times[(20, "compressed")],
        "compressed_20_over_svd": times[(20, "compressed")] / times[(20, "svd")],
        "plain_2000_over_compressed_2000": times[(2000, "plain")] / times[(2000, "compressed")],
    }
    for key, value in ratios.items():
        print(f"{key}: {value:.2f}")
    se3 = se3_rows(options)
    write_json("compress", options.quick, {**info, "rows": rows, "ratios": ratios, "se3_point_to_point": se3})


def se3_rows(options) -> list[dict]:
    """SE(3) point-to-point Σ|R p + t − q|² (330 coefficients, against SO(3)'s 70), from
    the identity, `compress=True` against `compress=False` at 20, 200 and 2000 points,
    with the automatic rule's choice: where compression starts paying on SE(3)."""
    from manifold_jax._solver import _compress

    num = 32 if options.quick else 128
    rng = np.random.default_rng(options.seed)

    def cost(pose, args):
        p, q = args
        return jnp.sum((pose.apply(p) - q) ** 2)

    y0 = mj.SE3.identity((num,), dtype=jnp.float64)
    calls, chosen = {}, {}
    for points in (20, 200, 2000):
        rotation = jnp.asarray(random_rotations(rng, num))
        p = jnp.asarray(rng.standard_normal((num, points, 3)))
        q = jnp.einsum("nij,nkj->nki", rotation, p) + 5 * jnp.asarray(rng.standard_normal((num, 1, 3)))
        args = (p, q + 0.05 * jnp.asarray(rng.standard_normal(q.shape)))
        for flag in (True, False):
            solve = jax.jit(lambda y, a, flag=flag: mj.batch_minimise(cost, y, a, compress=flag).stats["num_steps"])
            calls[f"{points} {flag}"] = (solve, (y0, args))
        found = []
        one = (mj.SE3.identity(dtype=jnp.float64), jax.tree.map(lambda x: x[0], args))
        jax.eval_shape(lambda y, a: found.append(_compress.compress(cost, y, a, 6) is not None), *one)
        chosen[points] = found[0]
    best = best_times(calls, repeats=options.repeats or 5)
    rows = [
        {
            "points": points,
            "compressed_us_per_fit": best[f"{points} True"] / num * 1e6,
            "plain_us_per_fit": best[f"{points} False"] / num * 1e6,
            "compressed_over_plain": best[f"{points} True"] / best[f"{points} False"],
            "automatic_rule_compresses": chosen[points],
        }
        for points in chosen
    ]
    print_table(
        rows,
        [("points", "SE(3) points", "{}"), ("compressed_us_per_fit", "compressed µs/fit", "{:.1f}"),
         ("plain_us_per_fit", "plain µs/fit", "{:.1f}"), ("compressed_over_plain", "ratio", "{:.2f}"),
         ("automatic_rule_compresses", "auto compresses", "{}")],
    )  # fmt: skip
    return rows


if __name__ == "__main__":
    main()
