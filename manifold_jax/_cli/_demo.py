"""`demo`: synthetic fits, solved and checked against the closed-form SVD solution."""

import time

import jax
import jax.numpy as jnp
import numpy as np

from .._manifolds._so3 import SO3
from .._problems._wahba import wahba_data, wahba_svd
from ._solve import solve_wahba, status_summary
from ._status import InputError


def _angle(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # |A − B|_F = 2√2 sin(θ/2) for rotations: accurate for small θ, unlike arccos.
    return 2 * np.arcsin(np.minimum(1.0, np.linalg.norm(a - b, axis=(-1, -2)) / (2 * np.sqrt(2))))


def run_demo(options) -> int:
    if options.n < 1 or options.points < 2:
        raise InputError("demo needs --n ≥ 1 and --points ≥ 2 (one vector pair does not fix a rotation)")
    rng = np.random.default_rng(options.seed)
    # Uniform (Haar) true rotations, keyed from the seed.
    key = jax.random.PRNGKey(int(rng.integers(2**31)))
    rotation = np.asarray(SO3.random(key, (options.n,)).as_matrix(), np.float64)
    v = rng.standard_normal((options.n, options.points, 3))
    u = np.einsum("nij,nkj->nki", rotation, v) + options.noise * rng.standard_normal(v.shape)

    start = time.perf_counter()
    oracle = wahba_svd(u, v)
    svd_seconds = time.perf_counter() - start
    start = time.perf_counter()
    data = wahba_data(u, v)
    reduce_seconds = time.perf_counter() - start

    solved = solve_wahba(
        data, jnp.dtype(options.dtype), max_steps=options.max_steps, chunk_size=options.n, progress=False, repeats=3
    )
    angle = _angle(solved["matrix"].astype(np.float64), np.asarray(oracle))
    # Wahba's other critical points are half-turns away from the minimum; these bounds
    # sit well above each precision's solver accuracy and far below that.
    tolerance = 1e-6 if options.dtype == "float64" else 1e-3
    hits = int(np.sum(angle < tolerance))
    steps = solved["num_steps"]
    per_fit = lambda seconds: f"{1e6 * seconds / options.n:.2f} µs"
    rows = [
        (
            f"global minimum (within {tolerance:g} rad of the SVD solution)",
            f"{hits} / {options.n}  ({100 * hits / options.n:.2f} %)",
        ),
        ("angle to the SVD solution", f"median {np.median(angle):.1e} rad, max {np.max(angle):.1e} rad"),
        ("status", status_summary(solved["status"], rows=False)),
        ("steps", f"mean {steps.mean():.2f}, max {steps.max()}"),
        ("time per fit (solve, after compilation, best of 3)", per_fit(solved["solve_seconds"])),
        ("compile time", f"{solved['compile_seconds']:.2f} s"),
        ("reducing the data to 3 pairs (NumPy, before the solve)", per_fit(reduce_seconds)),
        ("closed form for comparison: SVD (NumPy)", per_fit(svd_seconds)),
    ]
    print(
        f"manifold_jax demo: {options.n} rotation fits (Wahba's problem), {options.points} vector pairs each, "
        f"noise {options.noise:g}, uniform random true rotations (seed {options.seed}); Newton's method from the "
        f"identity, {options.dtype}, {len(jax.devices())} {jax.default_backend()} device(s).\n"
    )
    width = max(len(label) for label, _ in rows)
    for label, value in rows:
        print(f"  {label:<{width}}  {value}")
    return 0
