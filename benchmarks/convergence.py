"""Convergence order: the chart gradient norm per step, on the same Wahba problems.

    python benchmarks/convergence.py [--quick]

f(R) = ½ Σ|u − R v|² (n = 20 pairs, noise 0.01, uniform random true rotations, start
at the identity), float64. Solvers: `mj.Newton()` (safeguarded), `mj.Newton(pure=True)`
(the paper's step), `mj.GaussNewton()` and `mj.LevenbergMarquardt()` (on the residuals
u − R v) and first-order chart gradient descent (Armijo). The per-step record comes
from running each solver's `init`/`step` in a fixed-length loop: after step k the
state holds the gradient at the k-th accepted point. The order is estimated from
consecutive gradient norms above the rounding floor:
p ≈ log(e₊/e)/log(e/e₋). Writes benchmarks/results/convergence[_quick].{json,png}.
"""

import jax.numpy as jnp
from _common import (
    closed_form_numpy,
    figure,
    gradient_descent,
    jax,
    mj,
    np,
    parse_args,
    print_table,
    rotation_angle,
    save_figure,
    setup,
    wahba_problems,
    wahba_residuals,
    write_json,
)

STEPS = 40
FLOOR = 1e-9  # gradient norms below this are within ~10⁴ ulps of the rounding floor


def half_sum_squares(r, args):
    u, v = args
    return 0.5 * jnp.sum((u - r.apply(v)) ** 2)


def chart_solver_history(solver, fn, y0, args, steps: int):
    """‖g‖ at the accepted point after each of `steps` steps of a chart solver, and
    the final point."""

    def wrapped(y, a):
        return fn(y, a), None

    # The structure of fn's output: residuals for the least-squares solvers, a scalar.
    f_struct = jax.eval_shape(fn, y0, args)
    state = solver.init(wrapped, y0, args, {}, f_struct, None, frozenset())

    def body(carry, _):
        y, state = carry
        y, state, _ = solver.step(wrapped, y, args, {}, state, frozenset())
        return (y, state), jnp.linalg.norm(state.grad)

    (y, _), norms = jax.lax.scan(body, (y0, state), None, length=steps)
    return y, norms


def estimate_order(norms: np.ndarray) -> float:
    """The last estimate of the order from three consecutive decreasing gradient norms
    above the floor (NaN when there is none)."""
    e = norms[np.isfinite(norms)]
    # Drop repeats (rejected steps leave the gradient unchanged).
    e = e[np.concatenate([[True], np.diff(e) != 0])]
    best = np.nan
    for k in range(1, len(e) - 1):
        if e[k + 1] > FLOOR and e[k + 1] < e[k] < e[k - 1] and e[k] < 1:
            best = np.log(e[k + 1] / e[k]) / np.log(e[k] / e[k - 1])
    return float(best)


SOLVERS = {
    "Newton (trust region)": (mj.Newton(), half_sum_squares),
    "Newton(pure=True)": (mj.Newton(pure=True), half_sum_squares),
    # The least-squares solvers take the residuals u − R v of the same objective.
    "GaussNewton": (mj.GaussNewton(), wahba_residuals),
    "LevenbergMarquardt": (mj.LevenbergMarquardt(), wahba_residuals),
}


def run_histories(args, y0) -> tuple[dict, dict]:
    """{name: ‖g‖ per step (N, steps)} and {name: final rotation matrices (N, 3, 3)}:
    the chart solvers for STEPS steps, chart gradient descent for 2·STEPS."""
    histories, finals = {}, {}
    for name, (solver, fn) in SOLVERS.items():
        run = jax.jit(jax.vmap(lambda a, solver=solver, fn=fn: chart_solver_history(solver, fn, y0, a, STEPS)))
        y, norms = run(args)
        histories[name], finals[name] = np.asarray(norms), np.asarray(y.as_matrix())

    def descent(a):
        y, _, norms = gradient_descent(half_sum_squares, y0, a, tol=0.0, max_steps=2 * STEPS, record=True)
        return y, norms

    y, norms = jax.jit(jax.vmap(descent))(args)
    histories["chart gradient descent"], finals["chart gradient descent"] = np.asarray(norms), np.asarray(y.as_matrix())
    return histories, finals


def order_rows(histories: dict, finals: dict, oracle: np.ndarray) -> list[dict]:
    """Per solver: the estimated order (median, 10 and 90 %), the steps to ‖g‖ < 1e-8,
    and the rate of global minima against the closed form."""
    rows = []
    for name, norms in histories.items():
        orders = np.array([estimate_order(h) for h in norms])
        below = np.array([np.argmax(h < 1e-8) if np.any(h < 1e-8) else -1 for h in norms])
        reached = below >= 0
        angle = rotation_angle(finals[name], oracle)
        rows.append(
            {
                "solver": name,
                "order_median": float(np.nanmedian(orders)) if np.any(np.isfinite(orders)) else None,
                "order_p10": float(np.nanpercentile(orders, 10)) if np.any(np.isfinite(orders)) else None,
                "order_p90": float(np.nanpercentile(orders, 90)) if np.any(np.isfinite(orders)) else None,
                "reached_1e-8_pct": 100 * float(np.mean(reached)),
                "steps_to_1e-8_mean": float(np.mean(below[reached])) + 1 if np.any(reached) else None,
                "steps_to_1e-8_max": int(np.max(below[reached])) + 1 if np.any(reached) else None,
                "global_min_pct": 100 * float(np.mean(angle < 1e-6)),
            }
        )
    return rows


COLUMNS = [
    ("solver", "solver", ""),
    ("order_median", "order (median)", "{:.2f}"),
    ("order_p10", "p10", "{:.2f}"),
    ("order_p90", "p90", "{:.2f}"),
    ("reached_1e-8_pct", "|g|<1e-8 %", "{:.1f}"),
    ("steps_to_1e-8_mean", "steps to 1e-8", "{:.2f}"),
    ("steps_to_1e-8_max", "max", "{}"),
    ("global_min_pct", "global min %", "{:.1f}"),
]


def plot(histories: dict, n: int, quick: bool) -> None:
    plt = figure()
    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    for name, h in histories.items():
        h = np.where(h > 0, h, np.nan)
        steps = np.arange(1, h.shape[1] + 1)
        (line,) = ax.semilogy(steps, np.nanmedian(h, axis=0), label=name)
        ax.fill_between(
            steps, np.nanpercentile(h, 10, axis=0), np.nanpercentile(h, 90, axis=0), color=line.get_color(), alpha=0.15
        )
    ax.set_xlim(1, 2 * STEPS)
    ax.set_ylim(1e-16, 1e2)
    ax.set_xlabel("step")
    ax.set_ylabel("‖chart gradient‖ at the accepted point (median, 10–90 %)")
    ax.set_title(f"Wahba ½Σ|u − Rv|², N={n}, float64, from the identity", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    save_figure(fig, "convergence", quick)


def main():
    options = parse_args((__doc__ or "").partition("\n")[0])
    n = 20 if options.quick else 200
    dtype = jnp.float64
    info = setup("convergence", N=n, pairs=20, noise=0.01, steps=STEPS, dtype="float64", floor=FLOOR)
    problems = wahba_problems(np.random.default_rng(options.seed), n)
    args = (jnp.asarray(problems["u"], dtype), jnp.asarray(problems["v"], dtype))
    histories, finals = run_histories(args, mj.SO3.identity(dtype=dtype))
    rows = order_rows(histories, finals, closed_form_numpy(problems["B"]))
    print()
    print_table(rows, COLUMNS)
    medians = {name: np.nanmedian(np.where(h > 0, h, np.nan), axis=0) for name, h in histories.items()}
    write_json(
        "convergence",
        options.quick,
        {"setup": info, "rows": rows, "median_grad_norm": {k: v.tolist() for k, v in medians.items()}},
    )
    plot(histories, n, options.quick)


if __name__ == "__main__":
    main()
