"""Compile time of the default solve, and what drives it.

    python benchmarks/compile.py [--quick]

For `jax.jit(jax.vmap(minimise))` on N Wahba problems (N small: the run itself is
negligible next to compilation), every JAX cache cleared before each measurement:
trace + lower, XLA compile, and a fresh first call; best of a few repeats. Variants
change one thing each, as a solver of its own or a field value: the chart
(second-order vs exact exponential, `_common.ExactChartNewton`), the pure step
(`mj.Newton(pure=True)`), the objective's form, the dtype, vmap or a single problem,
and the manifold (tangent dimension 2, 3, 4, 6). Also the cold first call in a new
Python process. Writes benchmarks/results/compile[_quick].{json,png}.

Not measured, because neither is a solver field (saying them would mean editing the
core): LAPACK's `syevd` in place of the closed-form eigendecomposition in the step
(`eigh.py` compares the eigensolvers alone), and fewer Newton iterations on the
secular equation of the trust-region step (a module constant).
"""

import re

from _common import (
    ExactChartNewton,
    compile_times,
    figure,
    jax,
    jnp,
    mj,
    np,
    parse_args,
    print_table,
    save_figure,
    setup,
    wahba_b_form,
    wahba_direct,
    wahba_problems,
    write_json,
)
from wahba import cold_first_call


def default_solve(cost, dtype, solver=None):
    def solve(args):
        sol = mj.minimise(cost, mj.SO3.identity(dtype=dtype), args, solver=solver, throw=False)
        return sol.value.wxyz, sol.stats["num_steps"]

    return solve


def pose_cost(pose, args):
    u, v = args
    return jnp.sum((u - pose.apply(v)) ** 2)


def direction_cost(s, args):
    u, _ = args
    return -jnp.sum((u @ s.vector) ** 2)


def line_cost(line, args):
    u, _ = args
    return jnp.sum(line.distance(u) ** 2)


def manifold_solve(y0_fn, cost):
    def solve(args):
        sol = mj.minimise(cost, y0_fn(args[0].dtype), args, throw=False)
        return jax.tree.leaves(sol.value)[0], sol.stats["num_steps"]

    return solve


def hlo_size(fn, *args) -> dict:
    """Sizes of the module: StableHLO lines after lowering, HLO instructions after
    XLA's optimisation, and the LAPACK eigendecomposition calls left in it."""
    lowered = jax.jit(fn).lower(*args)
    text = lowered.as_text()
    optimised = lowered.compile().as_text() or ""
    return {
        "stablehlo_lines": text.count("\n"),
        "hlo_instructions": len(re.findall(r"^\s+\S+ = ", optimised, flags=re.M)),
        "syevd_calls": text.count("syevd"),
    }


def cases_for(problems: dict, quick: bool) -> list[tuple]:
    """(name, function of one problem, data, vmapped) per variant; quick: the first five."""

    def data(dtype, which="B"):
        if which == "B":
            return (jnp.asarray(problems["B"], dtype), jnp.asarray(problems["c"], dtype))
        return (jnp.asarray(problems["u"], dtype), jnp.asarray(problems["v"], dtype))

    f64, f32 = jnp.float64, jnp.float32
    cases = [
        ("default (f64, B-form, vmap)", default_solve(wahba_b_form, f64), data(f64), True),
        ("float32", default_solve(wahba_b_form, f32), data(f32), True),
        ("no vmap (one problem)", default_solve(wahba_b_form, f64), jax.tree.map(lambda x: x[0], data(f64)), False),
        ("exact-exp chart", default_solve(wahba_b_form, f64, ExactChartNewton()), data(f64), True),
        ("pure Newton step", default_solve(wahba_b_form, f64, mj.Newton(pure=True)), data(f64), True),
        ("direct Σ|u − Rv|² objective", default_solve(wahba_direct, f64), data(f64, "uv"), True),
        (
            "S2 (tangent dim 2)",
            manifold_solve(lambda d: mj.S2.from_vector(jnp.array([0.0, 0.0, 1.0], d)), direction_cost),
            data(f64, "uv"),
            True,
        ),
        (
            "Line3 (tangent dim 4)",
            manifold_solve(
                lambda d: mj.Line3.from_point_direction(jnp.zeros(3, d), jnp.array([0.0, 0.0, 1.0], d)), line_cost
            ),
            data(f64, "uv"),
            True,
        ),
        ("SE3 (tangent dim 6)", manifold_solve(lambda d: mj.SE3.identity(dtype=d), pose_cost), data(f64, "uv"), True),
    ]
    return cases[:5] if quick else cases


def case_rows(cases: list[tuple], repeats: int) -> list[dict]:
    """Per case: the best (by first call) of `repeats` compile measurements, and the
    sizes of its module."""
    # One discarded measurement first: the first trace in a process also pays one-off
    # costs (lazy imports, JAX's own first-use set-up) that clear_caches does not undo.
    compile_times(lambda: jax.vmap(cases[0][1]), cases[0][2])
    rows = []
    for name, solve, args, vmapped in cases:
        make = (lambda solve=solve: jax.vmap(solve)) if vmapped else (lambda solve=solve: solve)
        best = min((compile_times(make, args) for _ in range(repeats)), key=lambda m: m["first_call_s"])
        jax.clear_caches()
        sizes = hlo_size(make(), args)
        rows.append({"case": name, **best, **sizes})
        print(f"  {name}: {best}", flush=True)
    return rows


COLUMNS = [
    ("case", "case", ""),
    ("trace_lower_s", "trace+lower s", "{:.2f}"),
    ("compile_s", "XLA compile s", "{:.2f}"),
    ("first_call_s", "fresh 1st call s", "{:.2f}"),
    ("stablehlo_lines", "StableHLO lines", "{:,}"),
    ("hlo_instructions", "HLO instrs", "{:,}"),
    ("syevd_calls", "syevd", "{}"),
]


def plot(rows: list[dict], n: int, info: dict, quick: bool) -> None:
    plt = figure()
    fig, ax = plt.subplots(figsize=(8, 0.35 * len(rows) + 1.5))
    names = [r["case"] for r in rows][::-1]
    trace = [r["trace_lower_s"] for r in rows][::-1]
    xla = [r["compile_s"] for r in rows][::-1]
    ax.barh(names, trace, label="trace + lower")
    ax.barh(names, xla, left=trace, label="XLA compile")
    ax.axvline(1.5, color="k", ls="--", lw=1, label="target 1.5 s")
    ax.set_xlabel("seconds (caches cleared, best of repeats)")
    ax.set_title(f"compile time of jit(vmap(minimise)), Wahba N={n}\n{info['machine']}", fontsize=9)
    ax.legend(fontsize=8)
    save_figure(fig, "compile", quick)


def main():
    options = parse_args((__doc__ or "").partition("\n")[0])
    n = 100
    repeats = options.repeats or (1 if options.quick else 3)
    info = setup("compile", N=n, repeats=repeats)
    problems = wahba_problems(np.random.default_rng(options.seed), n)
    rows = case_rows(cases_for(problems, options.quick), repeats)
    cold = [cold_first_call(n) for _ in range(1 if options.quick else 2)]
    print()
    print_table(rows, COLUMNS)
    print(f"\ncold first call of the default solve in a new process (N={n}): {min(cold):.2f} s (target ≤ 1.5 s)")
    write_json("compile", options.quick, {"setup": info, "rows": rows, "cold_first_call_s": cold})
    plot(rows, n, info, options.quick)


if __name__ == "__main__":
    main()
