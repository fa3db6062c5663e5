"""The dense step read off a Cholesky factor where it can be, against the spectrum
alone: whole solves of the 6–7-dimensional families of `objectives.py`.

    python benchmarks/cholesky_step.py [N]

For each family (SE(3) point-to-point, point-to-plane, PnP, similarity), its README
headline method (`objectives.py`'s `Family.headline`) on N problems (default 1024,
float64) is compiled and timed twice over: with the library as it is, and with
`_solver._FACTOR_SIZES` emptied, so that every step diagonalises H (`Spectrum`), as
before the factor. The two are interleaved, `jax.clear_caches()` between them (the
route is chosen at trace time), each timed best of 3 after a first call that
includes tracing and compilation. Printed: µs per fit, the first call, the success
rate, the most steps, and the largest difference between the two routes' answers.
"""

import sys
import time

import objectives
from _common import jax, np

import manifold_jax._solver._dense_step as dense_step

FAMILIES = (
    objectives.point_to_point_family,
    objectives.point_to_plane_family,
    objectives.pnp_family,
    objectives.similarity_family,
)
ROUTES = {"factor where it can": dense_step._FACTOR_SIZES, "spectrum only": range(0)}


def run(method, sizes) -> tuple[float, float, object]:
    dense_step._FACTOR_SIZES = sizes
    jax.clear_caches()
    start = time.perf_counter()
    out = jax.block_until_ready(method.call(*method.inputs))
    first = time.perf_counter() - start
    best = np.inf
    for _ in range(3):
        start = time.perf_counter()
        out = jax.block_until_ready(method.call(*method.inputs))
        best = min(best, time.perf_counter() - start)
    return best, first, out


def main():
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 1024
    rng = np.random.default_rng(0)
    print(f"N = {n}, float64, jax {jax.__version__}")
    print("| family | method | route | µs/fit | first call | flag % | max steps |")
    print("|---|---|---|---:|---:|---:|---:|")
    for make in FAMILIES:
        family = make(rng, n)
        method = family.methods[family.headline]
        answers = {}
        for _ in range(2):  # interleaved repeats; the best of each is printed
            for route, sizes in ROUTES.items():
                best, first, out = run(method, sizes)
                previous = answers.get(route)
                if previous is None or best < previous[0]:
                    answers[route] = (best, first, out)
        for route, (best, first, (_, steps, flag)) in answers.items():
            rate = 100 * float(np.mean(np.asarray(flag))) if flag is not None else float("nan")
            most = int(np.max(np.asarray(steps))) if steps is not None else -1
            print(
                f"| {family.name} | {family.headline} | {route} | {1e6 * best / n:.1f} | {first:.2f} s | {rate:.1f} | {most} |"
            )
        a, b = (jax.tree.leaves(answers[route][2][0]) for route in ROUTES)
        print(
            f"|  |  | largest difference | {max(float(np.max(np.abs(np.asarray(x) - np.asarray(z)))) for x, z in zip(a, b)):.1e} |  |  |  |"
        )
    dense_step._FACTOR_SIZES = ROUTES["factor where it can"]


if __name__ == "__main__":
    main()
