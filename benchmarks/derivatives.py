"""Second derivatives in the chart, four ways: which is fastest per model and per solve.

    python benchmarks/derivatives.py [--quick] [--only WORDS]

Every Newton step needs (f, g, H) of ω ↦ fn(R0·exp(J(ω)), args) at ω = 0, for tangent
dimensions 2–7 here. Four ways to get them, on the objectives of `objectives.py` as
users write them (same data, same starts):

- **forward-over-reverse** (the library's default, `_chart.value_grad_hessian_aux`):
  `jax.jacfwd` of `jax.value_and_grad`, n forward passes over one reverse pass;
- **forward-over-forward**: `jax.jacfwd(jax.jacfwd(...))`, n² forward directions and no
  reverse pass (no stored intermediates);
- **Taylor mode** (`jax.experimental.jet`): second-order jets along eᵢ and eᵢ + eⱼ,
  n(n + 1)/2 of them vmapped, H by polarisation;
- **Gauss–Newton** for the residual objectives: J by forward mode, g = 2Jᵀr, H ≈ 2JᵀJ
  (not the Hessian: a different model, exact only at zero residual).

Two timings per objective and method, each vmapped over the family's N problems and
the best of interleaved repeats: the model alone at the starts (µs per model), and a
whole `mj.minimise` under vmap whose Newton uses that model (µs per fit, steps
mean/max, the share of fits ending `successful`). Writes
benchmarks/results/derivatives[_quick].json and prints the table.
"""

from collections.abc import Callable

import equinox as eqx
import jax.experimental.jet as jet
from _common import best_times, block, jax, jnp, mj, np, optx, parse_args, print_table, setup, write_json
from objectives import FAMILIES

from manifold_jax._solver._chart import chart_origin, pullback, residual_jacobian_aux, value_grad_hessian_aux

SUCCESSFUL = optx.RESULTS.successful


def _symmetrised(hessian):
    return 0.5 * (hessian + hessian.T)


def forward_over_forward(fn, y, args):
    chart_fn = pullback(fn, y, args)
    omega = chart_origin(y)

    def value_aux(w):
        value, aux = chart_fn(w)
        return value, (value, aux)

    def value_and_jac(w):
        grad, (value, aux) = jax.jacfwd(value_aux, has_aux=True)(w)
        return grad, (value, grad, aux)

    hessian, (value, grad, aux) = jax.jacfwd(value_and_jac, has_aux=True)(omega)
    return value, grad, _symmetrised(hessian), aux


def taylor(fn, y, args):
    """H by polarisation of second-order jets: ½ d²f along eᵢ + eⱼ minus those along eᵢ, eⱼ."""
    chart_fn = pullback(fn, y, args)
    omega = chart_origin(y)
    n, dtype = omega.size, omega.dtype
    pairs = [(i, j) for i in range(n) for j in range(i, n)]
    directions = jnp.stack([jnp.zeros(n, dtype).at[i].add(1.0).at[j].add(1.0 if j != i else 0.0) for i, j in pairs])

    def along(direction):
        value, (first, second) = jet.jet(lambda w: chart_fn(w)[0], (omega,), ((direction, jnp.zeros_like(direction)),))
        return value, first, second  # f, dᵀg, dᵀHd (jet's second coefficient is the derivative itself)

    values, firsts, seconds = jax.vmap(along)(directions)
    diagonal = {i: k for k, (i, j) in enumerate(pairs) if i == j}
    grad = jnp.stack([firsts[diagonal[i]] for i in range(n)])
    hessian = jnp.zeros((n, n), dtype)
    for k, (i, j) in enumerate(pairs):
        if i == j:
            hessian = hessian.at[i, i].set(seconds[k])
        else:
            mixed = 0.5 * (seconds[k] - seconds[diagonal[i]] - seconds[diagonal[j]])
            hessian = hessian.at[i, j].set(mixed).at[j, i].set(mixed)
    aux = chart_fn(omega)[1]
    return values[0], grad, hessian, aux


def gauss_newton(residual: Callable):
    def model(fn, y, args):
        del fn
        r, jacobian, _ = residual_jacobian_aux(lambda y_, a: (residual(y_, a), None), y, args)
        return jnp.sum(r**2), 2 * jacobian.T @ r, 2 * jacobian.T @ jacobian, None

    return model


MODES: dict[str, Callable] = {
    "forward-over-reverse (default)": value_grad_hessian_aux,
    "forward-over-forward": forward_over_forward,
    "Taylor mode (jet)": taylor,
}


class _ModelNewton(mj.Newton):
    """The library's Newton with its dense model replaced: the only difference measured."""

    model_fn: Callable = eqx.field(static=True, kw_only=True)

    def model(self, fn, y, args):
        return self.model_fn(fn, y, args)


def _family_parts(family):
    """(cost as minimised, the batched starts, the residual function or None)."""
    name = next(k for k in family.methods if k.startswith("mj batch_minimise") or k.startswith("mj maximise"))
    y0 = family.methods[name].inputs[0]
    cost = (lambda y, a: -family.cost(y, a)) if family.maximise else family.cost
    return cost, y0


def rows_for(family, residual, options) -> list[dict]:
    cost, y0 = _family_parts(family)
    with_aux = lambda y, a: (cost(y, a), None)  # noqa: E731
    modes = dict(MODES)
    if residual is not None:
        modes["Gauss–Newton (JᵀJ)"] = gauss_newton(residual)
    n = len(jax.tree.leaves(y0)[0])
    calls, solves, outputs = {}, {}, {}
    for name, model in modes.items():
        model_call = jax.jit(jax.vmap(lambda y, a, model=model: model(with_aux, y, a)[:3]))
        solver = _ModelNewton(model_fn=model)

        def solve(y, a, solver=solver):
            sol = mj.minimise(cost, y, a, solver=solver, throw=False, compress=False)
            return sol.stats["num_steps"], sol.result == SUCCESSFUL

        solve_call = jax.jit(jax.vmap(solve))
        try:
            outputs[name] = (block(model_call(y0, family.args)), block(solve_call(y0, family.args)))
        except Exception as error:  # a primitive jet has no rule for, say
            print(f"    {family.name}: {name} failed: {type(error).__name__}: {str(error)[:120]}")
            continue
        calls[f"model {name}"] = (model_call, (y0, family.args))
        solves[f"solve {name}"] = (solve_call, (y0, family.args))
    times = best_times({**calls, **solves}, repeats=options.repeats or (2 if options.quick else 3))
    reference = outputs["forward-over-reverse (default)"][0]
    rows = []
    for name, ((_, grad, hessian), (steps, ok)) in outputs.items():
        steps, ok = np.asarray(steps), np.asarray(ok)
        scale = 1 + np.max(np.abs(np.asarray(reference[2])))
        rows.append(
            {
                "objective": family.name,
                "tangent_dim": int(grad.shape[-1]),
                "method": name,
                "N": n,
                "model_us": times[f"model {name}"] / n * 1e6,
                "solve_us_per_fit": times[f"solve {name}"] / n * 1e6,
                "hessian_max_abs_difference": float(np.max(np.abs(np.asarray(hessian) - np.asarray(reference[2])))),
                "hessian_scale": float(scale),
                "successful_pct": 100 * float(np.mean(ok)),
                "steps_mean": float(np.mean(steps)),
                "steps_max": int(np.max(steps)),
            }
        )
    default = next(r for r in rows if r["method"].endswith("(default)"))
    for r in rows:
        r["x_default_model"] = r["model_us"] / default["model_us"]
        r["x_default_solve"] = r["solve_us_per_fit"] / default["solve_us_per_fit"]
    return rows


def main():
    options = parse_args(
        (__doc__ or "").partition("\n")[0],
        lambda p: p.add_argument("--only", default="", help="comma-separated substrings of the families to run"),
    )
    n = 128 if options.quick else 1024
    info = setup("derivatives", N=n, dtype="float64")
    wanted = [w.strip().lower() for w in options.only.split(",") if w.strip()]
    rows = []
    for index, (make, kwargs) in enumerate(FAMILIES):  # objectives.py's data: the same seeds
        family = make(np.random.default_rng(options.seed + index), n, **kwargs)
        if wanted and not any(w in family.name.lower() for w in wanted):
            continue
        if "2000" in family.name and options.quick:
            continue
        rows += rows_for(family, family.residual, options)
        print(f"  done {family.name}", flush=True)
    print_table(
        rows,
        [
            ("objective", "objective", ""),
            ("tangent_dim", "n", "{}"),
            ("method", "method", ""),
            ("model_us", "µs/model", "{:.3f}"),
            ("x_default_model", "×default", "{:.2f}"),
            ("solve_us_per_fit", "µs/fit", "{:.2f}"),
            ("x_default_solve", "×default", "{:.2f}"),
            ("successful_pct", "succ. %", "{:.1f}"),
            ("steps_mean", "steps", "{:.2f}"),
            ("steps_max", "max", "{}"),
            ("hessian_max_abs_difference", "|ΔH|", "{:.1e}"),
        ],
    )
    write_json("derivatives", options.quick, {"setup": info, "rows": rows})


if __name__ == "__main__":
    main()
