"""The covering radii of `mj.SO3.covering(k)`, `mj.S2.covering(k)` and the directions
of `mj.Line3.covering(k)`, k = 1..64: the largest distance from any point of the
manifold to its nearest start.

    python benchmarks/covering.py [--quick]

Distances: the rotation angle of R₁ᵀR₂ on SO(3), the angle between vectors on S², and
for unoriented directions the angle up to sign (at most π/2). Each radius is the
largest nearest-start distance over a uniform random sample (10⁶ points; 10⁵ with
--quick), then raised by a local search (Nelder–Mead on the nearest-start distance,
in a chart at each of the 32 worst samples): a lower bound on the true radius, tight
to the search's tolerance. Writes benchmarks/results/covering[_quick].json.
"""

import numpy as np
from _common import jnp, mj, parse_args, setup, write_json
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation


def nearest_distance(kind: str, points: np.ndarray, starts: np.ndarray) -> np.ndarray:
    c = points @ starts.T
    if kind == "SO3":  # quaternions: θ = 2 arccos |q₁·q₂|
        return 2 * np.arccos(np.clip(np.abs(c).max(-1), 0, 1))
    if kind == "S2":
        return np.arccos(np.clip(c.max(-1), -1, 1))
    return np.arccos(np.clip(np.abs(c).max(-1), 0, 1))  # unoriented directions


def sample(kind: str, rng, m: int) -> np.ndarray:
    x = rng.standard_normal((m, 4 if kind == "SO3" else 3))
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def moved(kind: str, point: np.ndarray, tangent: np.ndarray) -> np.ndarray:
    if kind == "SO3":
        xyzw = (Rotation.from_quat(np.roll(point, -1)) * Rotation.from_rotvec(tangent)).as_quat()
        return np.roll(xyzw, 1)
    basis = np.linalg.qr(np.c_[point, np.eye(3)])[0][:, 1:3]  # two unit vectors ⊥ point
    x = point + basis @ tangent
    return x / np.linalg.norm(x)


def covering_radius(kind: str, starts: np.ndarray, rng, m: int) -> float:
    points = sample(kind, rng, m)
    distance = nearest_distance(kind, points, starts)
    best = float(distance.max())
    dim = 3 if kind == "SO3" else 2
    for point in points[np.argsort(distance)[-32:]]:
        worst = lambda t, p=point: -nearest_distance(kind, moved(kind, p, t)[None], starts)[0]  # noqa: E731
        res = minimize(
            worst,
            np.zeros(dim),
            method="Nelder-Mead",
            options={"xatol": 1e-7, "fatol": 1e-10, "initial_simplex": 0.05 * np.vstack([np.zeros(dim), np.eye(dim)])},
        )
        best = max(best, -float(res.fun))
    return best


def main():
    options = parse_args((__doc__ or "").partition("\n")[0])
    m = 10**5 if options.quick else 10**6
    ks = list(range(1, 65)) if not options.quick else [1, 2, 4, 8, 24, 64]
    info = setup("covering", samples=m, refine_from=32, k=f"{ks[0]}..{ks[-1]}")
    rng = np.random.default_rng(options.seed)
    rows = []
    for k in ks:
        starts = {
            "SO3": np.asarray(mj.SO3.covering(k, dtype=jnp.float64).wxyz),
            "S2": np.asarray(mj.S2.covering(k, dtype=jnp.float64).vector),
            "Line3": np.asarray(mj.Line3.covering(k, dtype=jnp.float64).direction),
        }
        row = {"k": k, **{kind: covering_radius(kind, s, rng, m) for kind, s in starts.items()}}
        rows.append(row)
        print(f"k={k:3d}  SO3 {row['SO3']:.4f}  S2 {row['S2']:.4f}  Line3 {row['Line3']:.4f}", flush=True)
    write_json("covering", options.quick, {"setup": info, "rows": rows})


if __name__ == "__main__":
    main()
