"""Deterministic synthetic datasets for the coupled-problem benchmarks (issue: rotation
averaging and pose graphs at 10³–10⁴ variables).

    python benchmarks/datasets.py [--out DIR] [--sizes 1000 10000] [--seed 0]

writes into DIR (default benchmarks/data, git-ignored):

- `sphere_{K}.g2o`: poses on rings of a sphere, as g2o's `create_sphere` and GTSAM's
    sphere2500: K = rings × poses per ring, odometry between consecutive poses
    (ring to ring at the seam) and a loop closure from each pose to the one above it
    on the next ring. Each pose looks along its ring (its x axis tangent to the ring,
    z outwards).
- `grid_{K}.g2o`: poses on a 3-D grid of unit spacing visited by a boustrophedon path
    (odometry between consecutive poses), each with a uniformly random orientation,
    and loop closures between grid neighbours not consecutive on the path, each kept
    with probability ½.
- `rotations_{K}.npz`: rotation averaging, K rotations (uniform) and 10 K relative
    measurements: a random spanning chain plus distinct random pairs; keys `i`, `j`,
    `wxyz` (the measurements R_ij ≈ R_i⁻¹ R_j, scalar first), `weights`, `truth_wxyz`,
    `sigma`. `load_rotations(path)` returns (graph, truth).
- `rotations_local_{K}.npz`: the same with a local view graph, as in structure from
    motion: camera centres uniform in the unit square, the 10 K closest pairs. A random
    graph is an expander, whose sparse elimination fills in to a dense 3K × 3K factor
    (GTSAM's LM did not finish one at K = 10⁴); a local one has small separators, and a
    smaller spectral gap, which makes it the harder of the two for conjugate gradients.
- `{name}_truth.npz` for each g2o file: the true poses (`wxyz`, `translation`).

Every measurement is the true relative motion composed with Exp(ξ), ξ ~ N(0, Σ) in
the tangent order (ω, ρ) of `mj.objectives.pose_graph_cost` (σ_ω = 0.02 rad and
σ_t = 0.05 for the pose graphs, 0.05 rad for the rotations), and carries the exact
information Σ⁻¹, so the cost is the negative log-likelihood. The vertices of a g2o
file are the odometry chained from the true first pose (dead reckoning), the usual
poor initial estimate. Generation is vectorised NumPy and a few seconds at 10⁴.
"""

import argparse
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # an application: the files hold float64 exactly

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

import manifold_jax as mj  # noqa: E402
from manifold_jax import g2o  # noqa: E402
from manifold_jax.objectives import PoseGraph, RotationGraph  # noqa: E402

DATA = Path(__file__).resolve().parent / "data"
SIGMA_ROTATION = 0.02
SIGMA_TRANSLATION = 0.05
SIGMA_AVERAGING = 0.05


# -- SE(3) in NumPy -----------------------------------------------------------------------


def _hat(omega):
    z = np.zeros(omega.shape[:-1])
    x, y, w = omega[..., 0], omega[..., 1], omega[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)


def se3_exp(xi):
    """4×4 matrices exp(ξ^) of ξ = (ω, ρ), shape (n, 6) → (n, 4, 4)."""
    omega, rho = xi[:, :3], xi[:, 3:]
    theta2 = np.sum(omega**2, axis=-1)
    theta = np.sqrt(theta2)
    small = theta2 < 1e-8
    safe = np.where(small, 1.0, theta)
    b = np.where(small, 0.5 - theta2 / 24, (1 - np.cos(safe)) / safe**2)
    c = np.where(small, 1 / 6 - theta2 / 120, (safe - np.sin(safe)) / safe**3)
    w = _hat(omega)
    v = np.eye(3) + b[:, None, None] * w + c[:, None, None] * (w @ w)
    out = np.tile(np.eye(4), (len(xi), 1, 1))
    out[:, :3, :3] = Rotation.from_rotvec(omega).as_matrix()
    out[:, :3, 3] = np.einsum("nab,nb->na", v, rho)
    return out


def inverse(t):
    out = np.tile(np.eye(4), (len(t), 1, 1))
    rt = np.swapaxes(t[:, :3, :3], -1, -2)
    out[:, :3, :3] = rt
    out[:, :3, 3] = -np.einsum("nab,nb->na", rt, t[:, :3, 3])
    return out


def _se3(matrices) -> mj.SE3:
    # Quaternions by scipy: no JAX computation (and compilation) in the generator.
    wxyz = Rotation.from_matrix(matrices[:, :3, :3]).as_quat(scalar_first=True)
    return mj.SE3(mj.SO3(jnp.asarray(wxyz)), jnp.asarray(matrices[:, :3, 3]))


# -- pose graphs ----------------------------------------------------------------------------


def _measure(rng, truth, i, j):
    """Noisy relative poses T_i⁻¹ T_j Exp(ξ) and their information (ω, ρ order)."""
    sigma = np.array([SIGMA_ROTATION] * 3 + [SIGMA_TRANSLATION] * 3)
    relative = inverse(truth[i]) @ truth[j]
    noisy = relative @ se3_exp(sigma * rng.normal(size=(len(i), 6)))
    information = np.broadcast_to(np.diag(1 / sigma**2), (len(i), 6, 6)).copy()
    return noisy, information


def _dead_reckoning(first, odometry):
    poses = [first]
    for step in odometry:
        poses.append(poses[-1] @ step)
    return np.array(poses)


def _write_pose_graph(out: Path, name: str, truth, i, j, rng) -> Path:
    measured, information = _measure(rng, truth, i, j)
    odometry = measured[: len(truth) - 1]  # the first K − 1 edges are k → k + 1
    assert np.all(i[: len(truth) - 1] == np.arange(len(truth) - 1))
    initial = _dead_reckoning(truth[0], odometry)
    graph = PoseGraph(i, j, _se3(measured), information, num_nodes=len(truth))
    path = out / f"{name}.g2o"
    g2o.write(path, _se3(initial), graph)
    wxyz = Rotation.from_matrix(truth[:, :3, :3]).as_quat(scalar_first=True)
    np.savez(out / f"{name}_truth.npz", wxyz=wxyz, translation=truth[:, :3, 3])
    return path


def sphere(out: Path, rings: int, per_ring: int, seed: int, radius: float = 10.0) -> Path:
    rng = np.random.default_rng(seed)
    k = rings * per_ring
    ring, index = np.divmod(np.arange(k), per_ring)
    azimuth = 2 * np.pi * index / per_ring
    elevation = -np.pi / 2 + np.pi * (ring + 0.5) / rings
    # x along the ring (east), z outwards (up), y = z × x (north).
    outward = np.stack(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], -1
    )
    east = np.stack([-np.sin(azimuth), np.cos(azimuth), np.zeros(k)], -1)
    north = np.cross(outward, east)
    truth = np.tile(np.eye(4), (k, 1, 1))
    truth[:, :3, :3] = np.stack([east, north, outward], -1)
    truth[:, :3, 3] = radius * outward
    i = np.r_[np.arange(k - 1), np.arange(k - per_ring)]
    j = np.r_[np.arange(1, k), np.arange(per_ring, k)]
    return _write_pose_graph(out, f"sphere_{k}", truth, i, j, rng)


def grid(out: Path, shape: tuple[int, int, int], seed: int) -> Path:
    rng = np.random.default_rng(seed)
    nx, ny, nz = shape
    # A boustrophedon path: x sweeps back and forth within a row, rows back and forth
    # within a layer, so consecutive cells are neighbours.
    cells = []
    for z in range(nz):
        rows = range(ny) if z % 2 == 0 else reversed(range(ny))
        for r, y in enumerate(rows):
            xs = range(nx) if (r + z * ny) % 2 == 0 else reversed(range(nx))
            cells.extend((x, y, z) for x in xs)
    cells = np.array(cells)
    k = len(cells)
    order = np.empty((nx, ny, nz), dtype=np.int64)
    order[cells[:, 0], cells[:, 1], cells[:, 2]] = np.arange(k)
    truth = np.tile(np.eye(4), (k, 1, 1))
    truth[:, :3, :3] = Rotation.random(k, rng=rng).as_matrix()
    truth[:, :3, 3] = cells
    pairs = []
    for axis in range(3):
        a = np.moveaxis(order, axis, 0)
        pairs.append(np.stack([a[:-1].ravel(), a[1:].ravel()], -1))
    pairs = np.concatenate(pairs)
    pairs = np.sort(pairs, axis=-1)
    closures = pairs[(pairs[:, 1] - pairs[:, 0] != 1) & (rng.random(len(pairs)) < 0.5)]
    i = np.r_[np.arange(k - 1), closures[:, 0]]
    j = np.r_[np.arange(1, k), closures[:, 1]]
    return _write_pose_graph(out, f"grid_{k}", truth, i, j, rng)


# -- rotation averaging ----------------------------------------------------------------------


def rotations(out: Path, k: int, seed: int, edges_per_vertex: int = 10, local: bool = False) -> Path:
    rng = np.random.default_rng(seed)
    m = edges_per_vertex * k
    truth = Rotation.random(k, rng=rng)
    if local:
        i, j = _local_pairs(rng, k, m)
        return _write_rotations(out / f"rotations_local_{k}.npz", rng, truth, i, j)
    chain = rng.permutation(k)
    i, j = [chain[:-1]], [chain[1:]]
    have = set(zip(np.minimum(chain[:-1], chain[1:]).tolist(), np.maximum(chain[:-1], chain[1:]).tolist()))
    needed = m - (k - 1)
    while needed > 0:
        a, b = rng.integers(0, k, (2, 2 * needed))
        keep = []
        for x, y in zip(a.tolist(), b.tolist()):
            key = (min(x, y), max(x, y))
            if x != y and key not in have:
                have.add(key)
                keep.append((x, y))
                if len(keep) == needed:
                    break
        keep = np.array(keep).reshape(-1, 2)
        i.append(keep[:, 0])
        j.append(keep[:, 1])
        needed -= len(keep)
    return _write_rotations(out / f"rotations_{k}.npz", rng, truth, np.concatenate(i), np.concatenate(j))


def _local_pairs(rng, k: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """The m closest pairs of k camera centres uniform in the unit square: a view graph
    whose edges join nearby views, as in structure from motion, where a random graph
    joins any two. Raises if the graph is not connected (it is, for the seeds used)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import KDTree

    centres = rng.uniform(size=(k, 2))
    found = KDTree(centres).query(centres, k=2 * m // k + 2)
    distance, neighbour = np.asarray(found[0]), np.asarray(found[1])  # (k, neighbours), self first
    a = np.repeat(np.arange(k), neighbour.shape[1] - 1)
    b, d = neighbour[:, 1:].ravel(), distance[:, 1:].ravel()
    pairs, first = np.unique(np.stack([np.minimum(a, b), np.maximum(a, b)], -1), axis=0, return_index=True)
    pairs = pairs[np.argsort(d[first], kind="stable")[:m]]
    if len(pairs) < m:
        raise ValueError(f"only {len(pairs)} neighbour pairs for {m} edges")
    graph = coo_matrix((np.ones(m), (pairs[:, 0], pairs[:, 1])), shape=(k, k))
    if connected_components(graph, directed=False)[0] != 1:
        raise ValueError("the local view graph is not connected; choose another seed")
    return pairs[:, 0], pairs[:, 1]


def _write_rotations(path: Path, rng, truth, i: np.ndarray, j: np.ndarray) -> Path:
    m = len(i)
    noise = Rotation.from_rotvec(SIGMA_AVERAGING * rng.normal(size=(m, 3)))
    measured = truth[i].inv() * truth[j] * noise  # pyright: ignore[reportArgumentType]  # scipy's Rotation.__getitem__ is annotated int | slice but takes index arrays, as documented
    np.savez(
        path,
        i=i,
        j=j,
        wxyz=measured.as_quat(scalar_first=True),
        weights=np.full(m, 1 / SIGMA_AVERAGING**2),
        truth_wxyz=truth.as_quat(scalar_first=True),
        sigma=SIGMA_AVERAGING,
    )
    return path


def load_rotations(path) -> tuple[RotationGraph, mj.SO3]:
    """The rotation-averaging graph of a `rotations_{K}.npz` file and the true rotations."""
    data = np.load(path)
    truth = mj.SO3(jnp.asarray(data["truth_wxyz"]))
    graph = RotationGraph(
        data["i"], data["j"], mj.SO3(jnp.asarray(data["wxyz"])), data["weights"], num_nodes=len(data["truth_wxyz"])
    )
    return graph, truth


# -- command line ----------------------------------------------------------------------------

SPHERES = {1000: (25, 40), 10000: (100, 100)}
GRIDS = {1000: (10, 10, 10), 10000: (25, 20, 20)}


def main():
    parser = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    parser.add_argument("--out", type=Path, default=DATA, help="output directory (default benchmarks/data)")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000], choices=sorted(SPHERES))
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    for size in args.sizes:
        for make in (
            lambda: sphere(args.out, *SPHERES[size], seed=args.seed),
            lambda: grid(args.out, GRIDS[size], seed=args.seed + 1),
        ):
            start = time.perf_counter()
            path = make()
            print(f"{path}  ({time.perf_counter() - start:.1f} s)")
    if 10000 in args.sizes:
        start = time.perf_counter()
        path = rotations(args.out, 10000, seed=args.seed + 2)
        print(f"{path}  ({time.perf_counter() - start:.1f} s)")
        start = time.perf_counter()
        path = rotations(args.out, 10000, seed=args.seed + 3, local=True)
        print(f"{path}  ({time.perf_counter() - start:.1f} s)")


if __name__ == "__main__":
    main()
