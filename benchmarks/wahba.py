"""Batched Wahba: manifold_jax against the closed form and the iterative alternatives.

    python benchmarks/wahba.py [--quick]

N problems of n = 20 pairs u = R_true v + 0.01·noise, uniform random R_true, every
solver started at the identity. For each N and dtype: time per fit after compilation
(best of several interleaved repeats), first-call time, the rate of global minima
(angle to the SVD solution < 1e-6 in float64, 1e-3 in float32), and steps (mean, max).
Compile time (trace + lower, XLA compile, and a fresh first call, caches cleared) at
one N. Writes benchmarks/results/wahba[_quick].{json,png}.
"""

import subprocess
import sys
import textwrap
import time
import warnings

from _common import (
    angle_tolerance,
    best_times,
    block,
    closed_form_jax,
    closed_form_numpy,
    compile_times,
    figure,
    gradient_descent,
    jax,
    jnp,
    mj,
    np,
    parse_args,
    print_table,
    rotation_angle,
    rotation_vector_bfgs,
    save_figure,
    setup,
    wahba_b_form,
    wahba_direct,
    wahba_problems,
    write_json,
)

PAIRS, NOISE = 20, 0.01


def wahba_no_constant(r, args):
    """−2 tr(Rᵀ B): the B-form without the constant Σ(|u|² + |v|²)."""
    B, _ = args
    return -2 * jnp.sum(r.as_matrix() * B)


def bfgs_tolerance(dtype) -> float:
    # The loosest tolerance that reached 100 % global minima at N = 10⁴ in float64
    # (1e-6 left 2 in 10⁴ above the 1e-6 rad criterion); in float32 tighter ones only
    # add steps, the angle being limited by the rounding of f.
    return 1e-7 if dtype == jnp.float64 else 1e-4


def methods(dtype) -> dict:
    """name → (function of one problem's data returning (R, steps), which data, max N)."""
    identity = mj.SO3.identity(dtype=dtype)
    tol = 1e-10 if dtype == jnp.float64 else 1e-5

    def newton(cost, solver=None, max_steps=256):
        def solve(args):
            sol = mj.minimise(cost, identity, args, solver=solver, throw=False, max_steps=max_steps)
            return sol.value.as_matrix(), sol.stats["num_steps"]

        return solve

    def bfgs(args):
        r, steps, _ = rotation_vector_bfgs(
            wahba_b_form, jnp.zeros(3, dtype), args, rtol=bfgs_tolerance(dtype), atol=bfgs_tolerance(dtype)
        )
        return r.as_matrix(), steps

    def descent(args):
        r, steps, _ = gradient_descent(wahba_b_form, identity, args, tol=tol, max_steps=1000)
        return r.as_matrix(), steps

    def svd(args):
        return closed_form_jax(args[0]), jnp.zeros((), int)

    inf = float("inf")
    return {
        "closed-form SVD (JAX)": (svd, "B", inf),
        "mj Newton, c − 2tr(RᵀB)": (newton(wahba_b_form), "B", inf),
        "mj Newton, −2tr(RᵀB)": (newton(wahba_no_constant), "B", inf),
        "mj Newton, Σ|u − Rv|²": (newton(wahba_direct), "uv", 10_000),
        "mj Newton(pure=True)": (newton(wahba_b_form, mj.Newton(pure=True)), "B", 10_000),
        "chart gradient descent": (descent, "B", 100_000),
        "optimistix BFGS, rotvec": (bfgs, "B", 100_000),
    }


DEFAULT = "mj Newton, c − 2tr(RᵀB)"


def scipy_loop(problems, count: int) -> tuple[float, np.ndarray]:
    """`Rotation.align_vectors` in a Python loop over the first `count` problems."""
    from scipy.spatial.transform import Rotation

    start = time.perf_counter()
    rotations = [Rotation.align_vectors(problems["u"][i], problems["v"][i])[0].as_matrix() for i in range(count)]
    return (time.perf_counter() - start) / count, np.array(rotations)


def pymanopt_loop(problems, count: int) -> tuple[float, np.ndarray, list[int]] | str:
    """pymanopt's TrustRegions on SO(3) (numpy backend, the gradient −2B and the zero
    Euclidean Hessian given), on the first `count` problems, from the identity."""
    try:
        import pymanopt
        from pymanopt.manifolds import SpecialOrthogonalGroup
        from pymanopt.optimizers import TrustRegions
    except Exception as error:  # pragma: no cover - optional dependency
        return f"pymanopt not importable ({error.__class__.__name__}: {error}); install the `bench` extra"
    manifold = SpecialOrthogonalGroup(3)
    optimizer = TrustRegions(verbosity=0)
    rotations, iterations = [], []
    start = time.perf_counter()
    for i in range(count):
        B, c = problems["B"][i], problems["c"][i]

        @pymanopt.function.numpy(manifold)
        def cost(X, B=B, c=c):
            return c - 2 * np.sum(X * B)

        @pymanopt.function.numpy(manifold)
        def gradient(X, B=B):
            return -2 * B

        @pymanopt.function.numpy(manifold)
        def hessian(X, E):
            return np.zeros_like(E)

        problem = pymanopt.Problem(manifold, cost, euclidean_gradient=gradient, euclidean_hessian=hessian)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            result = optimizer.run(problem, initial_point=np.eye(3))
        rotations.append(result.point)
        iterations.append(result.iterations)
    return (time.perf_counter() - start) / count, np.array(rotations), iterations


COLD_SCRIPT = """
import sys, time
sys.path.insert(0, {bench!r})
from _common import jax, jnp, mj, np, wahba_b_form, wahba_problems
problems = wahba_problems(np.random.default_rng(0), {n})
B, c = jnp.asarray(problems["B"]), jnp.asarray(problems["c"])
jnp.zeros(()).block_until_ready()  # backend start-up is not the solver's cost
start = time.perf_counter()
solve = jax.jit(jax.vmap(lambda B, c: mj.minimise(wahba_b_form, mj.SO3.identity(dtype=B.dtype), (B, c), throw=False).value.wxyz))
solve(B, c).block_until_ready()
print(time.perf_counter() - start)
"""


def cold_first_call(n: int) -> float:
    """Trace + compile + run of the default f64 solve in a fresh Python process."""
    from pathlib import Path

    script = COLD_SCRIPT.format(bench=str(Path(__file__).resolve().parent), n=n)
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(script)], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def solver_inputs(problems: dict, dtype) -> dict:
    """The two data forms the methods take, in `dtype`: "B" = (B, c) and "uv" = (u, v)."""
    return {
        "B": (jnp.asarray(problems["B"], dtype), jnp.asarray(problems["c"], dtype)),
        "uv": (jnp.asarray(problems["u"], dtype), jnp.asarray(problems["v"], dtype)),
    }


def run_methods(table: dict, data: dict, n: int, repeats: int) -> tuple[dict, dict]:
    """Each method of `table` that takes N = `n`, jitted and vmapped: {name: (rotations,
    steps, first call s)} and {name: best time s}, the timing repeats interleaved."""
    calls, results = {}, {}
    for name, (solve, which, max_n) in table.items():
        if n > max_n:
            continue
        fn = jax.jit(jax.vmap(solve))
        start = time.perf_counter()
        rotations, steps = block(fn(data[which]))
        first = time.perf_counter() - start
        calls[name] = (fn, (data[which],))
        results[name] = (rotations, steps, first)
    return results, best_times(calls, repeats=repeats)


def method_rows(results: dict, times: dict, oracle: np.ndarray, n: int, dtype) -> list[dict]:
    """One row per method run: time per fit and against the SVD's, global minima, steps."""
    svd_time = times["closed-form SVD (JAX)"]
    rows = []
    for name, (rotations, steps, first) in results.items():
        angle = rotation_angle(rotations, oracle)
        steps = np.asarray(steps)
        iterative = name != "closed-form SVD (JAX)"
        rows.append(
            {
                "method": name,
                "dtype": dtype.__name__,
                "N": n,
                "us_per_fit": times[name] / n * 1e6,
                "x_svd": times[name] / svd_time,
                "first_call_s": first,
                "global_min_pct": 100 * float(np.mean(angle < angle_tolerance(dtype))),
                "max_angle": float(np.max(angle)),
                "steps_mean": float(np.mean(steps)) if iterative else None,
                "steps_max": int(np.max(steps)) if iterative else None,
            }
        )
    return rows


def loop_rows(problems: dict, oracle: np.ndarray, n: int, svd_time: float, quick: bool) -> list[dict]:
    """The Python-loop baselines (scipy, pymanopt) on a subset, in float64 (their own
    precision), their time per fit scaled to N against the vmapped SVD's."""

    def row(method: str, count: int, per_fit: float, rotations: np.ndarray) -> dict:
        angle = rotation_angle(rotations, oracle[:count])
        return {
            "method": f"{method} loop ({count})",
            "dtype": "float64",
            "N": n,
            "us_per_fit": per_fit * 1e6,
            "x_svd": per_fit * n / svd_time,
            "global_min_pct": 100 * float(np.mean(angle < 1e-6)),
            "max_angle": float(np.max(angle)),
        }

    count = min(n, 200 if quick else 1000)
    rows = [row("scipy align_vectors", count, *scipy_loop(problems, count))]
    count = min(n, 10 if quick else 50)
    manopt = pymanopt_loop(problems, count)
    if isinstance(manopt, str):
        print(manopt)
        return rows
    per_fit, rotations, iterations = manopt
    steps = {"steps_mean": float(np.mean(iterations)), "steps_max": int(np.max(iterations))}
    return [*rows, {**row("pymanopt TrustRegions", count, per_fit, rotations), **steps}]


def size_rows(table: dict, n: int, dtype, options) -> list[dict]:
    """The rows of one (dtype, N): the methods of `table`, and in float64 the loops."""
    problems = wahba_problems(np.random.default_rng(options.seed), n, PAIRS, NOISE)
    oracle = closed_form_numpy(problems["B"])
    repeats = options.repeats or (7 if n <= 10_000 else 3)
    results, times = run_methods(table, solver_inputs(problems, dtype), n, repeats)
    rows = method_rows(results, times, oracle, n, dtype)
    if dtype == jnp.float64:
        rows += loop_rows(problems, oracle, n, times["closed-form SVD (JAX)"], options.quick)
    return rows


def compile_rows_for(table: dict, n: int, dtype, options) -> list[dict]:
    """Compile time of every method of `table` at N = `n`, every JAX cache cleared
    before each measurement (the best first call of 1, or 2 at full size)."""
    data = solver_inputs(wahba_problems(np.random.default_rng(options.seed), n, PAIRS, NOISE), dtype)
    rows = []
    for name, (solve, which, _) in table.items():
        best = min(
            (compile_times(lambda solve=solve: jax.vmap(solve), data[which]) for _ in range(1 if options.quick else 2)),
            key=lambda m: m["first_call_s"],
        )
        rows.append({"method": name, "dtype": dtype.__name__, "N": n, **best})
    return rows


COLUMNS = [
    ("method", "method", ""),
    ("dtype", "dtype", ""),
    ("N", "N", "{:,}"),
    ("us_per_fit", "µs/fit", "{:.2f}"),
    ("x_svd", "×SVD", "{:.1f}"),
    ("first_call_s", "1st call s", "{:.2f}"),
    ("global_min_pct", "global %", "{:.2f}"),
    ("max_angle", "max angle", "{:.1e}"),
    ("steps_mean", "steps", "{:.2f}"),
    ("steps_max", "max", "{}"),
]
COMPILE_COLUMNS = [
    ("method", "method", ""),
    ("dtype", "dtype", ""),
    ("N", "N", "{:,}"),
    ("trace_lower_s", "trace+lower s", "{:.2f}"),
    ("compile_s", "XLA compile s", "{:.2f}"),
    ("first_call_s", "fresh 1st call s", "{:.2f}"),
]


def print_tables(rows: list[dict], compile_rows: list[dict], compile_n: int, cold: float) -> None:
    print()
    print_table(rows, COLUMNS)
    print()
    print_table(compile_rows, COMPILE_COLUMNS)
    print(f"\ncold first call of the default f64 solve in a new process (N={compile_n:,}): {cold:.2f} s")


def targets_of(rows: list[dict], compile_rows: list[dict], cold: float, quick: bool) -> dict:
    """The targets of issue 6, at N = 10⁴ (quick: 10³), float64, default solver; printed."""

    def find(method, n, dtype="float64"):
        return next(r for r in rows if r["method"] == method and r["N"] == n and r["dtype"] == dtype)

    target_n = 10_000 if not quick else 1000
    default, bfgs = find(DEFAULT, target_n), find("optimistix BFGS, rotvec", target_n)
    default_compile = next(r for r in compile_rows if r["method"] == DEFAULT and r["dtype"] == "float64")
    targets = {
        "N": target_n,
        "global_min_pct": default["global_min_pct"],
        "x_svd": default["x_svd"],
        "x_svd_target": 5.0,
        "speedup_over_bfgs": bfgs["us_per_fit"] / default["us_per_fit"],
        "speedup_over_bfgs_target": 2.0,
        "fresh_first_call_s": default_compile["first_call_s"],
        "cold_first_call_s": cold,
        "first_call_target_s": 1.5,
    }
    print(
        f"\ntargets (N={target_n:,}, f64, default solver {DEFAULT!r}):\n"
        f"  global minima {targets['global_min_pct']:.2f} % (target 100)\n"
        f"  time {targets['x_svd']:.1f}× the closed-form SVD (target ≤ 5)\n"
        f"  {targets['speedup_over_bfgs']:.2f}× faster than vmapped BFGS (target ≥ 2)\n"
        f"  compile + first run {targets['fresh_first_call_s']:.2f} s fresh, {cold:.2f} s in a new process "
        f"(target ≤ 1.5)"
    )
    return targets


def plot(rows: list[dict], info: dict, quick: bool) -> None:
    plt = figure()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.5), sharey=True)
    for ax, dtype in zip(axes, ("float64", "float32")):
        for method in dict.fromkeys(r["method"] for r in rows if r["dtype"] == dtype):
            points = [(r["N"], r["us_per_fit"]) for r in rows if r["method"] == method and r["dtype"] == dtype]
            ax.loglog(*zip(*points), "o-", label=method)
        ax.set_title(f"Wahba, n = {PAIRS}, {dtype}")
        ax.set_xlabel("N problems")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("µs per fit (best of repeats)")
    axes[1].legend(fontsize=7, loc="upper right")
    fig.suptitle(info["machine"], fontsize=8)
    save_figure(fig, "wahba", quick)


def main():
    options = parse_args((__doc__ or "").partition("\n")[0])
    sizes = [1, 100, 1000] if options.quick else [1, 100, 10_000, 100_000]
    compile_n = 1000 if options.quick else 10_000
    info = setup("wahba", pairs=PAIRS, noise=NOISE, sizes=sizes, start="identity", dtypes=["float64", "float32"])
    rows, compile_rows = [], []
    for dtype in (jnp.float64, jnp.float32):
        table = methods(dtype)
        for n in sizes:
            rows += size_rows(table, n, dtype, options)
            print(f"  done {dtype.__name__} N={n}", flush=True)
        compile_rows += compile_rows_for(table, compile_n, dtype, options)
    cold = min(cold_first_call(compile_n) for _ in range(1 if options.quick else 2))
    print_tables(rows, compile_rows, compile_n, cold)
    targets = targets_of(rows, compile_rows, cold, options.quick)
    write_json("wahba", options.quick, {"setup": info, "rows": rows, "compile": compile_rows, "targets": targets})
    plot(rows, info, options.quick)


if __name__ == "__main__":
    main()
