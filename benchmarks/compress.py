"""The direct Wahba objective Σ|u − R v|², as a user writes it, through
`mj.batch_minimise` with the compressed path (`compress=None`, the default, which
compresses it) and without (`compress=False`), at n = 20 and n = 2000 points, against
the vmapped SVD closed form (B = Σ u vᵀ included) in the same run.

    python benchmarks/compress.py [--quick]

Reports µs per fit (best of interleaved repeats), the ratios the issue sets as
targets (compressed n = 2000 over compressed n = 20; compressed n = 20 over the SVD),
steps and the largest angle to the SVD solution. Writes
benchmarks/results/compress[_quick].json.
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
    write_json("compress", options.quick, {**info, "rows": rows, "ratios": ratios})


if __name__ == "__main__":
    main()
