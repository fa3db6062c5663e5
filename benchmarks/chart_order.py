"""The chart derivatives through the second-order exponential (the library's
`_chart.pullback`) against the exact exponential, on the default Wahba solve.

    python benchmarks/chart_order.py [--quick]

Same answers expected (g and H at ω = 0 agree, the paper's remark after eq. 9);
measured: time per fit, compile time (caches cleared), steps, global minima, and the
largest difference between the two solutions. The exact chart is a solver of its own,
`_common.ExactChartNewton` (a subclass of `mj.Newton` with its own `model`). Writes
benchmarks/results/chart_order[_quick].json.
"""

from _common import (
    ExactChartNewton,
    angle_tolerance,
    best_times,
    closed_form_numpy,
    compile_times,
    jax,
    jnp,
    mj,
    np,
    parse_args,
    print_table,
    rotation_angle,
    setup,
    wahba_b_form,
    wahba_problems,
    write_json,
)


def vmapped_solve(solver, dtype):
    """jax.vmap of the solve from the identity: (wxyz, num_steps) per problem."""

    def solve(args):
        sol = mj.minimise(wahba_b_form, mj.SO3.identity(dtype=dtype), args, solver=solver, throw=False)
        return sol.value.wxyz, sol.stats["num_steps"]

    return jax.vmap(solve)


def main():
    options = parse_args((__doc__ or "").partition("\n")[0])
    n = 1000 if options.quick else 10_000
    info = setup("chart_order", N=n)
    problems = wahba_problems(np.random.default_rng(options.seed), n)
    oracle = closed_form_numpy(problems["B"])
    charts = {"second order (library)": mj.Newton(), "exact exponential": ExactChartNewton()}
    rows = []
    for dtype in (jnp.float64, jnp.float32):
        args = (jnp.asarray(problems["B"], dtype), jnp.asarray(problems["c"], dtype))
        calls, results = {}, {}
        for name, solver in charts.items():
            compiled = jax.jit(vmapped_solve(solver, dtype))
            calls[name] = (compiled, (args,))
            rotations, steps = (np.asarray(x) for x in compiled(args))
            results[name] = (rotations, steps, compile_times(lambda solver=solver: vmapped_solve(solver, dtype), args))
        times = best_times(calls, repeats=options.repeats or 7)
        reference = results["second order (library)"][0]
        for name, (rotations, steps, compiled_times) in results.items():
            angle = rotation_angle(rotations, oracle)
            rows.append(
                {
                    "chart": name,
                    "dtype": dtype.__name__,
                    "us_per_fit": times[name] / n * 1e6,
                    "x_second_order": times[name] / times["second order (library)"],
                    **compiled_times,
                    "global_min_pct": 100 * float(np.mean(angle < angle_tolerance(dtype))),
                    "steps_mean": float(steps.mean()),
                    "steps_max": int(steps.max()),
                    "max_angle_to_second_order": float(rotation_angle(rotations, reference).max()),
                }
            )
    print()
    print_table(
        rows,
        [
            ("chart", "chart", ""),
            ("dtype", "dtype", ""),
            ("us_per_fit", "µs/fit", "{:.2f}"),
            ("x_second_order", "×2nd order", "{:.2f}"),
            ("trace_lower_s", "trace+lower s", "{:.2f}"),
            ("compile_s", "compile s", "{:.2f}"),
            ("global_min_pct", "global %", "{:.2f}"),
            ("steps_mean", "steps", "{:.2f}"),
            ("steps_max", "max", "{}"),
            ("max_angle_to_second_order", "Δ angle", "{:.1e}"),
        ],
    )
    write_json("chart_order", options.quick, {"setup": info, "rows": rows})


if __name__ == "__main__":
    main()
