"""Dense or operator Hessian: the time of one Newton step on a rotation-averaging
objective at tangent dimension n, for `mj.Newton(hessian="dense")` and
`mj.Newton(hessian="operator")`, from the same start.

The objective is Σ ‖R_j − R_i R_ij‖_F² over a ring plus 3K random chords (K = n/3
rotations, noise 0.05 rad); the start is the truth perturbed by 0.3 rad. Each path's
step is jitted; the first call (compilation) is excluded, and the median of the next
`--steps` steps is reported (the operator step varies with its CG iterations).

    python benchmarks/hessian_operator.py --sizes 30 150 600 3000
"""

import argparse
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import manifold_jax as mj

jax.config.update("jax_enable_x64", True)


def problem(k: int, seed: int = 0, noise: float = 0.05):
    rng = np.random.default_rng(seed)
    truth = np.asarray(mj.SO3.random(jax.random.key(seed), (k,)).as_matrix())
    i = np.concatenate([np.arange(k), rng.integers(0, k, 3 * k)])
    j = np.concatenate([(np.arange(k) + 1) % k, rng.integers(0, k, 3 * k)])
    keep = i != j
    i, j = i[keep], j[keep]
    relative = np.einsum("eba,ebc->eac", truth[i], truth[j])
    relative = relative @ np.asarray(mj.SO3.exp(jnp.asarray(noise * rng.normal(size=(len(i), 3)))).as_matrix())
    start = mj.SO3.from_matrix(jnp.asarray(truth)) @ mj.SO3.exp(jnp.asarray(0.3 * rng.normal(size=(k, 3))))
    return start, (jnp.asarray(i), jnp.asarray(j), jnp.asarray(relative))


def cost(r, data):
    i, j, relative = data
    matrices = r.as_matrix()
    return jnp.sum((matrices[j] - matrices[i] @ relative) ** 2)


def step_times(hessian: str, y0, data, steps: int) -> list[float]:
    solver = mj.Newton(hessian=hessian)
    fn = lambda y, a: (cost(y, a), None)
    f_struct = jax.ShapeDtypeStruct((), jnp.float64)
    state = solver.init(fn, y0, data, {}, f_struct, None, frozenset())
    step = eqx.filter_jit(lambda y, s: solver.step(fn, y, data, {}, s, frozenset())[:2])
    y = y0
    times = []
    for _ in range(steps + 1):
        start = time.perf_counter()
        y, state = jax.block_until_ready(step(y, state))
        times.append(time.perf_counter() - start)
    return times[1:]


def main():
    parser = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[30, 150, 600, 3000])
    parser.add_argument("--steps", type=int, default=4)
    parser.add_argument("--dense-max", type=int, default=3000, help="largest n timed on the dense path")
    args = parser.parse_args()
    print(f"{'n':>6} {'dense ms/step':>14} {'operator ms/step':>17}")
    for n in args.sizes:
        y0, data = problem(n // 3)
        dense = np.median(step_times("dense", y0, data, args.steps)) if n <= args.dense_max else float("nan")
        operator = np.median(step_times("operator", y0, data, args.steps))
        print(f"{n:>6} {1e3 * dense:>14.2f} {1e3 * operator:>17.2f}", flush=True)


if __name__ == "__main__":
    main()
