"""Objectives with no closed form: robust rotation fits with 20 % outliers, and the
paper's eq. 5.

    python benchmarks/robust.py [--quick] [--only WORDS]

Problems: n = 20 pairs, unit v, u = R_true v + 0.01·noise, uniform random R_true,
start at the identity, float64.

- Geman–McClure, Σ ρ(|u − R v|²) with ρ(s) = s / (s + σ²), σ = 0.5, and Huber
  (δ = 0.1) on |u − R v|, with 20 % of the u replaced by random unit vectors;
- the paper's eq. 5, maximise Σ (uᵀ R v)², with the sign of each u random (an
  objective blind to the sign of the correspondences; no SVD solves it), also with
  `mj.multistart(..., batched=True)` from `mj.SO3.covering(K)` (the N problems × K
  starts in chunks, each stopping at its own slowest solve), `mj.multistart` vmapped
  over the problems as a user might write it (one loop for all N·K solves), and BFGS
  from the same K starts (the best of the K kept), K in MULTISTART_K;
- a similarity fitted with a raw scale, min Σ|u − s R v − t|² over (SO3, s, t) from
  (identity, 1, 0): 15 points, s = e^U(−1, 1), noise 0.05; a spurious local minimum at
  s < 0 with the rotation turned by π. Success: s within 1e-6 of Umeyama's closed form.

Success: the angle to R_true below 0.05 rad (the noise leaves a few mrad); "best" is
the rate of reaching, within 1e-9 relative, the best value any solver found on that
problem (a proxy for the global optimum). Peers as in wahba.py: optimistix BFGS on the
rotation vector, `mj.Newton(pure=True)`, chart gradient descent. Writes
benchmarks/results/robust[_quick].{json,png}.
"""

import time
from collections.abc import Callable
from typing import NamedTuple

from _common import (
    best_times,
    block,
    figure,
    gradient_descent,
    jax,
    jnp,
    mj,
    np,
    optx,
    parse_args,
    print_table,
    random_rotations,
    rotation_angle,
    rotation_vector_bfgs,
    save_figure,
    setup,
    umeyama,
    write_json,
)
from _robust_losses import loss_rows  # noqa: E402

PAIRS, NOISE, OUTLIERS = 20, 0.01, 0.2
SIGMA, DELTA = 0.5, 0.1
MULTISTART_K = (12, 24)


class Batched(NamedTuple):
    """A method that takes all N problems' data at once (`run_solvers` jits it as it
    is, instead of vmapping it over the problems)."""

    solve: Callable


SIMILARITY_POINTS, SIMILARITY_NOISE = 15, 0.05


def problems(rng, n: int, kind: str) -> dict:
    rotation = random_rotations(rng, n)
    v = rng.standard_normal((n, PAIRS, 3))
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    u = np.einsum("nij,npj->npi", rotation, v) + NOISE * rng.standard_normal((n, PAIRS, 3))
    if kind == "outliers":
        count = int(round(OUTLIERS * PAIRS))
        junk = rng.standard_normal((n, count, 3))
        u[:, :count] = junk / np.linalg.norm(junk, axis=-1, keepdims=True)
    else:  # sign-blind: each u is ±R v
        u *= rng.choice([-1.0, 1.0], size=(n, PAIRS, 1))
    return {"u": u, "v": v, "rotation": rotation}


def geman_mcclure(r, args):
    u, v = args
    s = jnp.sum((u - r.apply(v)) ** 2, axis=-1)
    return jnp.sum(s / (s + SIGMA**2))


def huber(r, args):
    u, v = args
    s = jnp.sum((u - r.apply(v)) ** 2, axis=-1)
    # |e| = √s with a safe square root: the quadratic branch is taken near s = 0.
    small = s <= DELTA**2
    e = jnp.sqrt(jnp.where(small, DELTA**2, s))
    return jnp.sum(jnp.where(small, 0.5 * s, DELTA * (e - 0.5 * DELTA)))


def eq5(r, args):
    """Σ (uᵀ R v)², to be maximised (Taylor & Kriegman, eq. 5)."""
    u, v = args
    return jnp.sum(jnp.sum(u * r.apply(v), axis=-1) ** 2)


OBJECTIVES = {
    # name: (objective, problem kind, maximise?)
    "Geman–McClure σ=0.5, 20 % outliers": (geman_mcclure, "outliers", False),
    "Huber δ=0.1, 20 % outliers": (huber, "outliers", False),
    "eq. 5: max Σ(uᵀRv)², random signs": (eq5, "signs", True),
}


def solvers(cost, maximise: bool, dtype) -> dict:
    identity = mj.SO3.identity(dtype=dtype)
    sign = -1.0 if maximise else 1.0
    minimised = lambda r, a: sign * cost(r, a)  # noqa: E731
    entry = mj.maximise if maximise else mj.minimise

    def newton(solver=None):
        def solve(args):
            sol = entry(cost, identity, args, solver=solver, throw=False)
            return sol.value.as_matrix(), sol.stats["num_steps"]

        return solve

    def bfgs(args):
        r, steps, _ = rotation_vector_bfgs(minimised, jnp.zeros(3, dtype), args, rtol=1e-7, atol=1e-7)
        return r.as_matrix(), steps

    def descent(args):
        r, steps, _ = gradient_descent(minimised, identity, args, tol=1e-10, max_steps=1000)
        return r.as_matrix(), steps

    methods = {
        "mj Newton": newton(),
        "mj Newton(pure=True)": newton(mj.Newton(pure=True)),
        "chart gradient descent": descent,
        "optimistix BFGS, rotvec": bfgs,
    }
    if maximise:  # eq. 5: the objective with several local optima
        for k in MULTISTART_K:
            starts = mj.SO3.covering(k, dtype=dtype)
            methods[f"mj multistart K={k}"] = newton_multistart(cost, starts, maximise, batched=True)
            if k == MULTISTART_K[0]:
                methods[f"mj multistart K={k}, vmapped"] = newton_multistart(cost, starts, maximise)
            methods[f"BFGS, best of K={k}"] = bfgs_multistart(minimised, mj.SO3.covering(k, dtype=dtype).log())
    return methods


def newton_multistart(cost, starts, maximise: bool, batched: bool = False):
    def solve(args):
        sol = mj.multistart(cost, starts, args, maximise=maximise, throw=False, batched=batched)
        return sol.value.as_matrix(), sol.stats["num_steps"]

    return Batched(solve) if batched else solve


def best_index(values, successful):
    """The lowest successful value's index (the lowest finite one if none succeeded)."""
    finite = jnp.isfinite(values)
    score = jnp.where(finite, values, jnp.inf)
    return jnp.where(jnp.any(successful & finite), jnp.argmin(jnp.where(successful, score, jnp.inf)), jnp.argmin(score))


def bfgs_multistart(minimised, starts_omega):
    """BFGS from each of K rotation vectors, vmapped, the best kept: what a user would
    do with the same starts and no manifold solver."""

    def solve(args):
        def one(phi):
            r, steps, result = rotation_vector_bfgs(minimised, phi, args, rtol=1e-7, atol=1e-7)
            return r.wxyz, minimised(r, args), result == optx.RESULTS.successful, steps

        wxyz, values, ok, steps = jax.vmap(one)(starts_omega)
        index = best_index(values, ok)
        return mj.SO3(wxyz[index]).as_matrix(), steps[index]

    return solve


# -- a similarity with a raw scale ------------------------------------------------------


def similarity_problems(rng, n: int) -> dict:
    rotation = random_rotations(rng, n)
    scale = np.exp(rng.uniform(-1, 1, n))
    v = rng.standard_normal((n, SIMILARITY_POINTS, 3))
    u = scale[:, None, None] * np.einsum("nij,npj->npi", rotation, v) + rng.standard_normal((n, 1, 3))
    u += SIMILARITY_NOISE * rng.standard_normal(u.shape)
    _, best_scale, _ = umeyama(v, u, scale=True)  # Umeyama's closed form of u ≈ s R v + t
    return {"u": u, "v": v, "scale": best_scale}


def similarity_cost(y, args):
    rotation, scale, translation = y
    u, v = args
    return jnp.sum((u - scale * rotation.apply(v) - translation) ** 2)


def similarity_solvers(dtype) -> dict:
    def starts(k):
        return (mj.SO3.covering(k, dtype=dtype), jnp.ones(k, dtype), jnp.zeros((k, 3), dtype))

    def newton(k=None):
        def solve(args):
            if k is None:
                sol = mj.minimise(similarity_cost, jax.tree.map(lambda x: x[0], starts(1)), args, throw=False)
            else:
                sol = mj.multistart(similarity_cost, starts(k), args, throw=False, batched=True)
            return sol.value[1], sol.stats["num_steps"]

        return solve if k is None else Batched(solve)

    def flat_cost(x, args):  # (rotation vector, s, t) for BFGS
        return similarity_cost((mj.SO3.exp(x[:3]), x[3], x[4:]), args)

    def bfgs(k=1):
        rotation, scale, translation = starts(k)
        x0 = jnp.concatenate([rotation.log(), scale[:, None], translation], axis=-1)

        def solve(args):
            def one(x):
                sol = optx.minimise(flat_cost, optx.BFGS(rtol=1e-7, atol=1e-7), x, args, max_steps=256, throw=False)
                return (
                    sol.value,
                    flat_cost(sol.value, args),
                    sol.result == optx.RESULTS.successful,
                    sol.stats["num_steps"],
                )

            x, values, ok, steps = jax.vmap(one)(x0)
            index = best_index(values, ok)
            return x[index, 3], steps[index]

        return solve

    methods = {"mj Newton": newton(), "optimistix BFGS, rotvec": bfgs()}
    for k in MULTISTART_K:
        methods[f"mj multistart K={k}"] = newton(k)
        methods[f"BFGS, best of K={k}"] = bfgs(k)
    return methods


def similarity_rows(options, n: int, dtype) -> list[dict]:
    data = similarity_problems(np.random.default_rng(options.seed), n)
    args = (jnp.asarray(data["u"], dtype), jnp.asarray(data["v"], dtype))
    results, times = run_solvers(similarity_solvers(dtype), args, options)
    rows = []
    for name, (scale, steps, first) in results.items():
        rows.append(
            {
                "objective": "similarity (SO3, s, t), raw scale",
                "method": name,
                "N": n,
                "us_per_fit": times[name] / n * 1e6,
                "first_call_s": first,
                "success_pct": 100 * float(np.mean(np.abs(scale - data["scale"]) <= 1e-6)),
                "best_pct": None,
                "steps_mean": float(np.mean(steps)),
                "steps_max": int(np.max(steps)),
                "x_newton": times[name] / times["mj Newton"],
            }
        )
    return rows


def run_solvers(methods: dict, args, options) -> tuple[dict, dict]:
    """Each method jitted and vmapped over the problems (a `Batched` one jitted as it
    is): {name: (answer, steps, first call s)} and {name: best time s}, the timing
    repeats interleaved."""
    calls, results = {}, {}
    for name, solve in methods.items():
        fn = jax.jit(solve.solve) if isinstance(solve, Batched) else jax.jit(jax.vmap(solve))
        start = time.perf_counter()
        answer, steps = block(fn(args))
        first = time.perf_counter() - start
        calls[name], results[name] = (fn, (args,)), (np.asarray(answer), np.asarray(steps), first)
    return results, best_times(calls, repeats=options.repeats or 3)


def objective_values(cost, results: dict, args) -> dict:
    """{name: each problem's objective value at the method's answer}, in float64 JAX,
    for the "best found" comparison."""
    value = jax.jit(jax.vmap(lambda R, a: cost(mj.SO3.from_matrix(R, project=True), a)))
    return {name: np.asarray(value(jnp.asarray(res[0]), args)) for name, res in results.items()}


def objective_rows(objective: str, n: int, dtype, options) -> list[dict]:
    """The rows of one of OBJECTIVES: every solver's time, success against R_true, rate
    of the best value found, steps, and time against mj Newton's."""
    cost, kind, maximise = OBJECTIVES[objective]
    data = problems(np.random.default_rng(options.seed), n, kind)
    args = (jnp.asarray(data["u"], dtype), jnp.asarray(data["v"], dtype))
    results, times = run_solvers(solvers(cost, maximise, dtype), args, options)
    values = objective_values(cost, results, args)
    stacked = np.stack(list(values.values()))
    best = stacked.max(0) if maximise else stacked.min(0)
    rows = []
    for name, (rotations, steps, first) in results.items():
        gap = (best - values[name]) if maximise else (values[name] - best)
        angle = rotation_angle(rotations, data["rotation"])
        rows.append(
            {
                "objective": objective,
                "method": name,
                "N": n,
                "us_per_fit": times[name] / n * 1e6,
                "first_call_s": first,
                "success_pct": 100 * float(np.mean(angle < 0.05)),
                "best_pct": 100 * float(np.mean(gap <= 1e-9 * np.maximum(1, np.abs(best)))),
                "steps_mean": float(np.mean(steps)),
                "steps_max": int(np.max(steps)),
            }
        )
    newton_time = next(r["us_per_fit"] for r in rows if r["method"] == "mj Newton")
    for r in rows:
        r["x_newton"] = r["us_per_fit"] / newton_time
    return rows


COLUMNS = [
    ("objective", "objective", ""),
    ("method", "method", ""),
    ("us_per_fit", "µs/fit", "{:.2f}"),
    ("x_newton", "×mj Newton", "{:.2f}"),
    ("first_call_s", "1st call s", "{:.2f}"),
    ("success_pct", "near truth %", "{:.2f}"),
    ("best_pct", "best value %", "{:.2f}"),
    ("steps_mean", "steps", "{:.2f}"),
    ("steps_max", "max", "{}"),
]


def plot(rows: list[dict], n: int, info: dict, quick: bool, name: str = "robust") -> None:
    plt = figure()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    objectives = list(dict.fromkeys(r["objective"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    width = 0.8 / len(methods)
    for i, method in enumerate(methods):
        # The multistart rows exist for eq. 5 and the similarity only: 0 elsewhere.
        picked = {r["objective"]: r for r in rows if r["method"] == method}
        x = np.arange(len(objectives)) + i * width
        axes[0].bar(x, [picked[o]["us_per_fit"] if o in picked else 0 for o in objectives], width, label=method)
        axes[1].bar(x, [picked[o]["success_pct"] if o in picked else 0 for o in objectives], width, label=method)
    for ax in axes:
        ax.set_xticks(np.arange(len(objectives)) + 0.4 - width / 2)
        ax.set_xticklabels([o.split(",")[0] for o in objectives], fontsize=8)
    axes[0].set_yscale("log")
    axes[0].set_ylabel("µs per fit")
    axes[1].set_ylabel("% within 0.05 rad of R_true")
    axes[1].legend(fontsize=8)
    fig.suptitle(f"robust / eq. 5 fits, N={n}, float64 — {info['machine']}", fontsize=9)
    save_figure(fig, name, quick)


def main():
    options = parse_args(
        (__doc__ or "").partition("\n")[0],
        lambda parser: parser.add_argument(
            "--only",
            default="",
            help="comma-separated substrings of the sections to run ('eq. 5', 'similarity', 'loss')",
        ),
    )
    only = [word.strip().lower() for word in options.only.split(",") if word.strip()]

    def chosen(section: str) -> bool:
        return not only or any(word in section.lower() for word in only)

    # Smaller than wahba.py's 10⁴: the slowest solvers here take milliseconds per fit.
    n = 500 if options.quick else 2000
    dtype = jnp.float64
    info = setup(
        "robust",
        N=n,
        pairs=PAIRS,
        noise=NOISE,
        outliers=OUTLIERS,
        sigma=SIGMA,
        delta=DELTA,
        dtype="float64",
        start="identity",
    )
    info["only"] = options.only
    rows = []
    for objective in filter(chosen, OBJECTIVES):
        rows += objective_rows(objective, n, dtype, options)
        print(f"  done {objective}", flush=True)
    if chosen("similarity"):
        rows += similarity_rows(options, n, dtype)
        print("  done similarity", flush=True)
    if chosen("robust losses"):
        rows += loss_rows(options, n, dtype)  # mj.losses and GNC against BFGS: _robust_losses.py
    print()
    print_table(rows, COLUMNS)
    # A run of some sections only keeps the whole run's results.
    name = "robust_only" if only else "robust"
    write_json(name, options.quick, {"setup": info, "rows": rows})
    plot(rows, n, info, options.quick, name)


if __name__ == "__main__":
    main()
