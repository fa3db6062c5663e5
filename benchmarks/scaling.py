"""Scaling: time per fit and memory from N = 10³ to 10⁶ Wahba problems.

    python benchmarks/scaling.py [--quick]

The default solve (`mj.minimise`, B-form objective c − 2tr(RᵀB), float64, from the
identity) as `jax.jit(jax.vmap(...))` and as `mj.batch_minimise` (its default
chunking), against the vmapped closed-form SVD, for N = 10³ … 10⁶ (quick: … 10⁵).
Flat µs/fit is the goal. Memory: XLA's buffer analysis of each compiled program
(arguments, outputs, temporaries) and the process's peak RSS after each N.
Writes benchmarks/results/scaling[_quick].{json,png}.
"""

from _common import (
    best_times,
    closed_form_jax,
    figure,
    jax,
    jnp,
    mj,
    np,
    parse_args,
    peak_rss_mb,
    print_table,
    save_figure,
    setup,
    wahba_b_form,
    wahba_problems,
    write_json,
)


def memory_mb(compiled) -> dict:
    try:
        analysis = compiled.memory_analysis()
    except Exception:  # not every backend reports it
        return {}
    if analysis is None:
        return {}
    mb = 1 / 2**20
    return {
        "argument_mb": analysis.argument_size_in_bytes * mb,
        "output_mb": analysis.output_size_in_bytes * mb,
        "temp_mb": analysis.temp_size_in_bytes * mb,
    }


def programs_for(dtype) -> dict:
    """name → the program of the N problems' (B, c): the vmapped closed form, the vmapped
    default solve, and `mj.batch_minimise` where it exists."""

    def solve(B, c):
        sol = mj.minimise(wahba_b_form, mj.SO3.identity(dtype=dtype), (B, c), throw=False)
        return sol.value.wxyz, sol.stats["num_steps"]

    def batched(B, c):
        y0 = mj.SO3(jnp.broadcast_to(mj.SO3.identity(dtype=dtype).wxyz, B.shape[:-2] + (4,)))
        sol = mj.batch_minimise(wahba_b_form, y0, (B, c))
        return sol.value.wxyz, sol.stats["num_steps"]

    programs = {
        "closed-form SVD (JAX)": lambda B, c: jax.vmap(closed_form_jax)(B),
        "jit(vmap(minimise))": jax.vmap(solve),
    }
    if hasattr(mj, "batch_minimise"):
        programs["batch_minimise"] = batched
    return programs


def size_rows(programs: dict, n: int, dtype, options) -> list[dict]:
    """The rows of one N: each program compiled, run once for its steps, timed (the
    repeats interleaved), its XLA buffers, and the peak RSS after them all."""
    problems = wahba_problems(np.random.default_rng(options.seed), n)
    args = (jnp.asarray(problems["B"], dtype), jnp.asarray(problems["c"], dtype))
    del problems
    compiled = {name: jax.jit(fn).lower(*args).compile() for name, fn in programs.items()}
    steps = {}
    for name, program in compiled.items():
        out = program(*args)
        if isinstance(out, tuple):
            steps[name] = np.asarray(out[1])
    repeats = options.repeats or (7 if n <= 10_000 else 3)
    times = best_times({name: (program, args) for name, program in compiled.items()}, repeats=repeats)
    rss = peak_rss_mb()
    return [
        {
            "program": name,
            "N": n,
            "us_per_fit": times[name] / n * 1e6,
            "x_svd": times[name] / times["closed-form SVD (JAX)"],
            "steps_max": int(steps[name].max()) if name in steps else None,
            "steps_mean": float(steps[name].mean()) if name in steps else None,
            **memory_mb(compiled[name]),
            "peak_rss_mb": rss,
        }
        for name in programs
    ]


COLUMNS = [
    ("program", "program", ""),
    ("N", "N", "{:,}"),
    ("us_per_fit", "µs/fit", "{:.2f}"),
    ("x_svd", "×SVD", "{:.2f}"),
    ("steps_mean", "steps", "{:.2f}"),
    ("steps_max", "max", "{}"),
    ("argument_mb", "args MB", "{:.1f}"),
    ("temp_mb", "temp MB", "{:.1f}"),
    ("output_mb", "out MB", "{:.1f}"),
    ("peak_rss_mb", "peak RSS MB", "{:.0f}"),
]


def plot(rows: list[dict], names, info: dict, quick: bool) -> None:
    plt = figure()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4))
    for name in names:
        picked = [r for r in rows if r["program"] == name]
        ax.loglog([r["N"] for r in picked], [r["us_per_fit"] for r in picked], "o-", label=name)
        if "temp_mb" in picked[0]:
            bx.loglog(
                [r["N"] for r in picked],
                [r["temp_mb"] + r["argument_mb"] + r["output_mb"] for r in picked],
                "o-",
                label=name,
            )
    ax.set_xlabel("N problems")
    ax.set_ylabel("µs per fit")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    bx.set_xlabel("N problems")
    bx.set_ylabel("XLA buffers: arguments + temporaries + outputs (MB)")
    bx.grid(True, which="both", alpha=0.3)
    fig.suptitle(f"Wahba scaling, float64 — {info['machine']}", fontsize=9)
    save_figure(fig, "scaling", quick)


def main():
    options = parse_args((__doc__ or "").partition("\n")[0])
    sizes = [1000, 10_000, 100_000] if options.quick else [1000, 10_000, 100_000, 1_000_000]
    dtype = jnp.float64
    info = setup("scaling", sizes=sizes, dtype="float64", objective="c - 2 tr(R^T B)", start="identity")
    programs = programs_for(dtype)
    rows = []
    for n in sizes:
        rows += size_rows(programs, n, dtype, options)
        print(f"  done N={n:,}", flush=True)
    print()
    print_table(rows, COLUMNS)
    write_json("scaling", options.quick, {"setup": info, "rows": rows})
    plot(rows, list(programs), info, options.quick)


if __name__ == "__main__":
    main()
