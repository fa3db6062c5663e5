"""Accuracy on ill-conditioned Wahba problems: the solver, a float64 SVD and scipy,
each against a 40-digit SVD of the same float64 data.

    python benchmarks/conditioning.py [--quick]

One pair is weighted `ratio` times the others (ratio 1e4 … 1e12), the other pairs have
weight 1, data as in the tests (noise 0.01). Reports, per ratio, the largest angle to
the 40-digit answer of: `mj.batch_minimise` on the user-written objective Σ w|u − R v|²
(successful solves, and all), the vmapped float64 SVD of B = Σ w u vᵀ, and scipy's
`Rotation.align_vectors`; and the share of solves reported successful. The 40-digit
oracle is `tests/wahba.py: wahba_high_precision` (mpmath). Writes
benchmarks/results/conditioning[_quick].json.
"""

import sys
from pathlib import Path

from _common import jnp, mj, np, optx, parse_args, print_table, setup, write_json
from scipy.spatial.transform import Rotation

# tests/wahba.py as tests.wahba: `wahba` alone is also benchmarks/wahba.py, which a type
# checker (and benchmarks/compile.py) finds first.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.wahba import angle_between, wahba_closed_form, wahba_cost, wahba_high_precision, wahba_problems  # noqa: E402


def main():
    args = parse_args((__doc__ or "").partition("\n")[0])
    num = 20 if args.quick else 100
    info = setup("conditioning", problems=num)
    rows = []
    for n_points in (2, 8):
        for exponent in (4, 6, 8, 10, 11, 12):
            ratio = 10.0**exponent
            u, v, _ = wahba_problems(num, n_points, seed=args.seed + exponent)
            w = np.ones((num, n_points))
            w[:, 0] = ratio
            sol = mj.batch_minimise(
                wahba_cost, mj.SO3.identity((num,)), (jnp.asarray(u), jnp.asarray(v), jnp.asarray(w))
            )
            ok = np.asarray(sol.result == optx.RESULTS.successful)
            oracle = np.stack([wahba_high_precision(*p) for p in zip(u, v, w)])
            scipy = np.stack([Rotation.align_vectors(*p)[0].as_matrix() for p in zip(u, v, w)])
            ours = angle_between(np.asarray(sol.value.as_matrix()), oracle)
            rows.append(
                {
                    "pairs": n_points,
                    "ratio": f"1e{exponent}",
                    "successful": float(np.mean(ok)),
                    "solver_successful_max": float(ours[ok].max()) if ok.any() else float("nan"),
                    "solver_all_max": float(ours.max()),
                    "svd_f64_max": float(angle_between(wahba_closed_form(u, v, w), oracle).max()),
                    "scipy_max": float(angle_between(scipy, oracle).max()),
                }
            )
    print_table(
        rows,
        [
            ("pairs", "pairs", "{:d}"), ("ratio", "weight ratio", "{}"), ("successful", "successful", "{:.3f}"),
            ("solver_successful_max", "solver (successful) rad", "{:.1e}"), ("solver_all_max", "solver (all) rad", "{:.1e}"),
            ("svd_f64_max", "f64 SVD rad", "{:.1e}"), ("scipy_max", "scipy rad", "{:.1e}"),
        ],
    )  # fmt: skip
    write_json("conditioning", args.quick, {"setup": info, "rows": rows})


if __name__ == "__main__":
    main()
