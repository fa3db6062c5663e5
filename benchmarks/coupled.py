"""Coupled problems against the real tools: pose-graph optimisation of the g2o files of
`benchmarks/datasets.py` by GTSAM's Levenberg–Marquardt, scipy's `least_squares` with a
sparse Jacobian, and manifold_jax, all from the same documented initialisation
(`mj.objectives.pose_graph_initialisation`), reporting each solver's final cost
(½ Σ eᵀΩe, GTSAM's `graph.error`) and iterations.

    python benchmarks/datasets.py --sizes 1000          # the data, once
    python benchmarks/coupled.py [--data DIR] [--only sphere_1000 grid_1000]
    python benchmarks/coupled.py --quick                 # a 40-pose sphere, made here

NOT YET a timing benchmark: it checks that the solvers reach the same optimum (final
costs agree to 1e-8 relative where they do). Timings, peak memory and the 10³ → 10⁴
growth are to be added (see `MJ_SOLVER` below for the solver used).
GTSAM is optional (`pip install gtsam`, the `bench` extra); without it that column
is skipped.
"""

import argparse
import tempfile
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import optimistix as optx  # noqa: E402
import scipy.optimize  # noqa: E402
import scipy.sparse  # noqa: E402

import manifold_jax as mj  # noqa: E402
from manifold_jax import g2o  # noqa: E402
from manifold_jax.objectives import (  # noqa: E402
    PoseGraph,
    pose_graph_cost,
    pose_graph_initialisation,
    pose_graph_residuals,
)

DATA = Path(__file__).resolve().parent / "data"

# -- the hook for the large-scale solver --------------------------------------------------
# mj.Newton(hessian="auto"), the default, works with Hessian-vector products (truncated
# CG) above a tangent dimension and forms the dense 6K × 6K Hessian below it. Set
# MJ_SOLVER to force a path (mj.Newton(hessian="operator") or "dense") and MJ_MAX_POSES
# to bound the sizes mj is run on.
MJ_SOLVER = None  # None: mj.minimise's default, mj.Newton(hessian="auto")
MJ_MAX_POSES = 10000


def solve_mj(start: mj.SE3, graph: PoseGraph) -> dict:
    if graph.num_nodes > MJ_MAX_POSES:
        return {"skipped": f"K = {graph.num_nodes} > MJ_MAX_POSES = {MJ_MAX_POSES}"}
    sol = mj.minimise(pose_graph_cost, start, graph, solver=MJ_SOLVER, throw=False, compress=False)
    return {
        "cost": float(pose_graph_cost(sol.value, graph)),
        "iterations": int(sol.stats["num_steps"]),
        "successful": bool(sol.result == optx.RESULTS.successful),
    }


# -- GTSAM ----------------------------------------------------------------------------------


def solve_gtsam(path: Path, start: mj.SE3, ids: np.ndarray) -> dict:
    try:
        import gtsam
    except ImportError:
        return {"skipped": "gtsam is not installed (pip install gtsam)"}
    factors, _ = gtsam.readG2o(str(path), True)
    initial = gtsam.Values()
    wxyz, translation = np.asarray(start.rotation.wxyz), np.asarray(start.translation)
    for key, q, t in zip(ids.tolist(), wxyz, translation):
        initial.insert(key, gtsam.Pose3(gtsam.Rot3.Quaternion(*q), t))
    # The gauge: a prior on the first pose at its initial value (zero error at any
    # optimum aligned to it, so the final cost is the graph's own).
    first = int(ids[0])
    factors.add(gtsam.PriorFactorPose3(first, initial.atPose3(first), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
    parameters = gtsam.LevenbergMarquardtParams()
    parameters.setRelativeErrorTol(1e-12)
    parameters.setAbsoluteErrorTol(1e-12)
    parameters.setMaxIterations(200)
    optimizer = gtsam.LevenbergMarquardtOptimizer(factors, initial, parameters)
    result = optimizer.optimize()
    return {"cost": float(factors.error(result)), "iterations": int(optimizer.iterations())}


# -- scipy least_squares with a sparse Jacobian ---------------------------------------------


def solve_scipy(start: mj.SE3, graph: PoseGraph) -> dict:
    """Variables: the product chart at the start, x = (ξ_k), poses = start.retract(x);
    each edge's 6 residuals depend on its two endpoints' 12 variables only, so the
    Jacobian is assembled from per-edge 6 × 12 blocks (jax.jacfwd, vmapped)."""
    k, m = graph.num_nodes, graph.i.shape[0]
    i, j = np.asarray(graph.i), np.asarray(graph.j)

    @jax.jit
    def residuals(x):
        return pose_graph_residuals(start.retract(x.reshape(k, 6)), graph).ravel()

    def edge(x_i, x_j, pose_i, pose_j, single):
        poses = mj.SE3(
            mj.SO3(jnp.stack([pose_i.rotation.wxyz, pose_j.rotation.wxyz])),
            jnp.stack([pose_i.translation, pose_j.translation]),
        )
        moved = poses.retract(jnp.stack([x_i, x_j]))
        return pose_graph_residuals(moved, single)[0]

    @jax.jit
    def blocks(x):
        x = x.reshape(k, 6)
        pose = lambda idx: mj.SE3(mj.SO3(start.rotation.wxyz[idx]), start.translation[idx])

        def one(a, b, rotation, translation, information):
            single = PoseGraph(
                jnp.zeros(1, jnp.int32),
                jnp.ones(1, jnp.int32),
                mj.SE3(mj.SO3(rotation[None]), translation[None]),
                information[None],
                num_nodes=2,
            )
            return jax.jacfwd(edge, argnums=(0, 1))(x[a], x[b], pose(a), pose(b), single)

        measured = graph.measurements
        return jax.vmap(one)(graph.i, graph.j, measured.rotation.wxyz, measured.translation, graph.information)

    rows = np.repeat(np.arange(6 * m).reshape(m, 6, 1), 12, axis=2)
    columns = np.concatenate(
        [np.broadcast_to((6 * i)[:, None, None] + np.arange(6), (m, 6, 6)),
         np.broadcast_to((6 * j)[:, None, None] + np.arange(6), (m, 6, 6))],
        axis=2,
    )  # fmt: skip

    def jacobian(x):
        d_i, d_j = blocks(jnp.asarray(x))
        values = np.concatenate([np.asarray(d_i), np.asarray(d_j)], axis=2)
        return scipy.sparse.csr_matrix((values.ravel(), (rows.ravel(), columns.ravel())), shape=(6 * m, 6 * k))

    result = scipy.optimize.least_squares(
        lambda x: np.asarray(residuals(jnp.asarray(x))),
        np.zeros(6 * k),
        jac=jacobian,
        method="trf",
        tr_solver="lsmr",
        x_scale="jac",
        ftol=1e-12,
        xtol=1e-12,
        gtol=1e-10,
    )
    return {"cost": float(result.cost), "iterations": int(result.nfev), "result": result.message}


# -- driver -----------------------------------------------------------------------------------


def run(path: Path, solvers: list[str]) -> dict:
    data = g2o.read(path)
    start = pose_graph_initialisation(data.graph)
    row = {"dataset": path.stem, "poses": data.graph.num_nodes, "edges": int(data.graph.i.shape[0])}
    row["initial_cost"] = float(pose_graph_cost(start, data.graph))
    if "gtsam" in solvers:
        row["gtsam"] = solve_gtsam(path, start, data.ids)
    if "scipy" in solvers:
        row["scipy"] = solve_scipy(start, data.graph)
    if "mj" in solvers:
        row["mj"] = solve_mj(start, data.graph)
    costs = {name: row[name]["cost"] for name in solvers if "cost" in row.get(name, {})}
    if costs:
        best = min(costs.values())
        row["relative_to_best"] = {name: (cost - best) / best for name, cost in costs.items()}
    return row


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--only", nargs="+", default=["sphere_1000", "grid_1000"])
    parser.add_argument("--solvers", nargs="+", default=["gtsam", "scipy", "mj"], choices=["gtsam", "scipy", "mj"])
    parser.add_argument("--quick", action="store_true", help="a 40-pose sphere written to a temporary directory")
    args = parser.parse_args()
    if args.quick:
        import datasets

        directory = Path(tempfile.mkdtemp())
        paths = [datasets.sphere(directory, 5, 8, seed=0)]
    else:
        paths = [args.data / f"{name}.g2o" for name in args.only]
        missing = [str(p) for p in paths if not p.exists()]
        if missing:
            raise SystemExit(f"missing {missing}: run python benchmarks/datasets.py first")
    for path in paths:
        row = run(path, args.solvers)
        print(row)


if __name__ == "__main__":
    main()
