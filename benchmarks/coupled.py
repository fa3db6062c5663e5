"""Coupled problems against the real tools: pose-graph optimisation of the g2o files of
`benchmarks/datasets.py` and rotation averaging of its `rotations_{K}.npz`, by GTSAM's
Levenberg–Marquardt, scipy's `least_squares` with a sparse Jacobian (pose graphs only)
and `mj.minimise` (its preconditioner's blocks made exact by the graph's
`mj.objectives.block_colouring`, passed in `options`), all from the same documented
initialisation (`mj.objectives.pose_graph_initialisation`, resp. `chordal_initialisation`).

    python benchmarks/datasets.py --out benchmarks/data          # the data, once (seconds)
    python benchmarks/coupled.py --quick                         # a 40-pose sphere and 200 rotations
    python benchmarks/coupled.py --only sphere_1000 grid_1000    # names in --data
    python benchmarks/coupled.py --only rotations_local_10000 --solvers gtsam mj
    python benchmarks/coupled.py --readme                        # the table of all recorded rows
    python benchmarks/coupled.py --gtsam-data --solvers gtsam-own mj-sparse --rounds 2 --repeats 3
                                 # GTSAM's own Data/ files (sphere2500.txt, ...): its InitializePose3 +
                                 # LM against pose_graph_initialisation + sparse_minimise

What is measured, per (dataset, solver), each in a FRESH Python subprocess (so that
one solver's compilation cache or allocations do not reach another's):

- `first`: the first call (for mj: tracing + XLA compilation + the solve; for scipy
  the residual and Jacobian functions are jitted JAX functions, so its first call
  compiles them too; GTSAM has nothing to compile);
- `solve`: the best wall time of the following `--repeats` − 1 calls (the same
  problem, the same start; for mj the compiled solve is reused from the cache);
- `setup`: reading the file and the initialisation (first call, so with its compilation);
- iterations (mj: accepted + rejected Newton steps `num_steps`; GTSAM: LM iterations;
  scipy: function evaluations `nfev`), the final cost ½ Σ eᵀΩe evaluated by the SAME
  function (`mj.objectives.pose_graph_cost` / `rotation_averaging_cost`, geodesic) at
  each solver's answer, and its relative difference to GTSAM's;
- peak memory: `resource.getrusage(RUSAGE_SELF).ru_maxrss` (the process's peak
  resident set, KiB on Linux) at the end (`peak`) and just before the first solve
  (`base`: Python, JAX, the data, the initialisation); `peak − base` is what the solve
  itself added (an upper bound on it: compilation allocates too).

Each row also records the load average (`os.getloadavg()`) at the start and end of its
subprocess: the machine may be shared, and timings under load are inflated.

Results are appended as JSON lines to `--results` (default benchmarks/data/coupled.jsonl,
not tracked); `--readme` prints a markdown table from the latest row per (dataset,
solver), with the growth 10³ → 10⁴ (time ratio) where both sizes are recorded.
GTSAM is optional (`pip install gtsam`, the `bench` extra); without it that column is
skipped.
"""

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DATA = Path(__file__).resolve().parent / "data"
HERE = Path(__file__).resolve().parent


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


# ------------------------------------------------------------------------------------------
# The worker: one solver on one dataset, in its own process.
# ------------------------------------------------------------------------------------------


def _worker(solver: str, path: Path, repeats: int) -> dict:
    load_start = _load()
    t = time.perf_counter()
    import jax

    jax.config.update("jax_enable_x64", True)
    import numpy as np

    import manifold_jax as mj  # noqa: F401

    imports = time.perf_counter() - t

    t = time.perf_counter()
    problem = _problem(path)
    jax.block_until_ready(problem["start"])
    setup = time.perf_counter() - t

    runner = RUNNERS[solver](problem)
    if isinstance(runner, dict):  # skipped
        return {"dataset": path.stem, "solver": solver, **runner, "load_start": load_start, "load_end": _load()}
    base = _rss_mib()
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = runner()
        times.append(time.perf_counter() - t)
        # What is known so far, for a parent that times this process out.
        partial = {"dataset": path.stem, "solver": solver, "times_s": times, "iterations": out.get("iterations")}
        print("PARTIAL " + json.dumps(partial), flush=True)
    if out is None:
        raise ValueError(f"repeats must be at least 1, not {repeats}")
    row = {
        "dataset": path.stem,
        "solver": solver,
        "kind": problem["kind"],
        "poses": problem["num_nodes"],
        "edges": problem["num_edges"],
        "initial_cost": float(problem["cost"](problem["start"])),
        "cost": float(problem["cost"](out["value"])),
        **({"gtsam_cost": _gtsam_graph_error(problem, out["value"])} if problem.get("gtsam_file") else {}),
        **out,
        "imports_s": imports,
        "setup_s": setup,
        "first_s": times[0],
        "solve_s": min(times[1:]) if len(times) > 1 else None,
        "times_s": times,
        "rss_base_mib": base,
        "rss_peak_mib": _rss_mib(),
        "load_start": load_start,
        "load_end": _load(),
        "jax": jax.__version__,
        "devices": str(jax.devices()),
    }
    row.pop("value", None)
    del np
    return row


def _problem(path: Path) -> dict:
    """The data, the initialisation, and the shared cost (a jitted function of the point)."""
    import functools

    import jax

    from manifold_jax import g2o
    from manifold_jax.objectives import (
        chordal_initialisation,
        pose_graph_cost,
        pose_graph_initialisation,
        rotation_averaging_cost,
    )

    if path.suffix == ".npz":
        sys.path.insert(0, str(HERE))
        import datasets

        graph, _ = datasets.load_rotations(path)
        start = chordal_initialisation(graph)
        fn = functools.partial(rotation_averaging_cost, kind="geodesic")
        cost = jax.jit(lambda y: fn(y, graph))
        return {
            "kind": "rotations",
            "path": path,
            "graph": graph,
            "start": start,
            "fn": fn,
            "cost": cost,
            "num_nodes": graph.num_nodes,
            "num_edges": int(graph.i.shape[0]),
        }
    data = g2o.read(path)
    graph = data.graph
    start = pose_graph_initialisation(graph)
    start.rotation.wxyz.block_until_ready()
    cost = jax.jit(lambda y: pose_graph_cost(y, graph))
    return {
        "kind": "poses",
        "path": path,
        "graph": graph,
        "ids": data.ids,
        "start": start,
        "fn": pose_graph_cost,
        "cost": cost,
        "num_nodes": graph.num_nodes,
        "num_edges": int(graph.i.shape[0]),
        "gtsam_file": _is_gtsam_file(path),
    }


# -- manifold_jax -----------------------------------------------------------------------------

# mj.Newton(hessian="auto"), the default, works with Hessian-vector products (truncated
# CG, manifold_jax/_solver/_steihaug.py) above a tangent dimension and forms the dense Hessian
# below it. MJ_SOLVER forces a path (e.g. mj.Newton(hessian="operator")).
MJ_SOLVER = None


def _mj(problem: dict):
    import jax
    import optimistix as optx

    import manifold_jax as mj

    # The graph's colouring makes the preconditioner's diagonal blocks exact
    # (mj.objectives.block_colouring); NumPy work, once per graph, timed on its own.
    t = time.perf_counter()
    colouring = mj.objectives.block_colouring(problem["graph"])
    colouring_s = time.perf_counter() - t
    options = {"block_colouring": colouring}

    def run():
        sol = mj.minimise(
            problem["fn"],
            problem["start"],
            problem["graph"],
            solver=MJ_SOLVER,
            throw=False,
            compress=False,
            options=options,
        )
        jax.block_until_ready(sol.value)
        return {
            "value": sol.value,
            "iterations": int(sol.stats["num_steps"]),
            "accepted": int(sol.stats["num_accepted_steps"]),
            "grad_norm": float(sol.stats["grad_norm"]),
            "min_eigenvalue": float(sol.stats["min_eigenvalue"]),
            "successful": bool(sol.result == optx.RESULTS.successful),
            "tangent_dim": int(mj.tangent_dim(problem["start"])) if hasattr(mj, "tangent_dim") else None,
            "colours": int(colouring.shape[0]),
            "colouring_s": colouring_s,
        }

    return run


def _mj_sparse(problem: dict):
    """The route a user takes with a real file: `pose_graph_initialisation`, then
    `sparse_minimise` (exact Newton steps, sparse direct factorisation). Both timed
    together (`solve_s` is init + solve, as GTSAM's row is InitializePose3 + LM), and
    each on its own."""
    if problem["kind"] != "poses":
        return {"skipped": "mj-sparse is run on the pose graphs only"}
    import jax
    import optimistix as optx

    import manifold_jax as mj

    graph = problem["graph"]
    edges = mj.pose_graph_edges(graph)

    def run():
        t = time.perf_counter()
        start = mj.objectives.pose_graph_initialisation(graph)
        jax.block_until_ready(start)
        init_s = time.perf_counter() - t
        sol = mj.sparse_minimise(edges, start, throw=False)
        jax.block_until_ready(sol.value)
        return {
            "value": sol.value,
            "iterations": int(sol.stats["num_steps"]),
            "accepted": int(sol.stats["num_accepted_steps"]),
            "factorisations": int(sol.stats["num_factorisations"]),
            "grad_norm": float(sol.stats["grad_norm"]),
            "successful": bool(sol.result == optx.RESULTS.successful),
            "init_s": init_s,
            "sparse_solve_s": time.perf_counter() - t - init_s,
        }

    return run


def _gtsam_own(problem: dict):
    """GTSAM as its users run it on a file: `readG2o`, `InitializePose3` (with the
    prior on the first pose its examples add), then `LevenbergMarquardtOptimizer` with
    default parameters; both timed together (init + LM)."""
    if problem["kind"] != "poses" or not problem.get("gtsam_file"):
        return {"skipped": "gtsam-own is run on GTSAM's own Data/ files only"}
    try:
        import gtsam
    except ImportError:
        return {"skipped": "gtsam is not installed (pip install gtsam)"}
    import jax.numpy as jnp
    import numpy as np

    import manifold_jax as mj

    factors, _ = gtsam.readG2o(str(problem["path"]), True)
    keys = problem["ids"].tolist()
    with_prior = factors.clone()
    with_prior.add(gtsam.PriorFactorPose3(keys[0], gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))

    def run():
        t = time.perf_counter()
        initial = gtsam.InitializePose3.initialize(with_prior)
        init_s = time.perf_counter() - t
        optimizer = gtsam.LevenbergMarquardtOptimizer(with_prior, initial, gtsam.LevenbergMarquardtParams())
        result = optimizer.optimize()
        poses = [result.atPose3(k) for k in keys]
        wxyz = np.stack([p.rotation().toQuaternion().coeffs() for p in poses])[:, [3, 0, 1, 2]]
        value = mj.SE3(mj.SO3(jnp.asarray(wxyz)), jnp.asarray(np.stack([p.translation() for p in poses])))
        return {
            "value": value,
            "iterations": int(optimizer.iterations()),
            "init_s": init_s,
            "gtsam_error": float(factors.error(result)),
        }

    return run


def _is_gtsam_file(path: Path) -> bool:
    try:
        import gtsam
    except ImportError:
        return False
    return Path(path).resolve().parent == Path(gtsam.findExampleDataFile("sphere2500.txt")).resolve().parent


def _gtsam_graph_error(problem: dict, poses) -> float:
    """GTSAM's own `graph.error` (its reader's factors, no prior) of the poses `poses`."""
    import gtsam
    import numpy as np

    factors, _ = gtsam.readG2o(str(problem["path"]), True)
    values = gtsam.Values()
    wxyz, translation = np.asarray(poses.rotation.wxyz), np.asarray(poses.translation)
    for k, key in enumerate(problem["ids"].tolist()):
        values.insert(key, gtsam.Pose3(gtsam.Rot3.Quaternion(*wxyz[k]), translation[k]))
    return float(factors.error(values))


def gtsam_data_files() -> list[Path]:
    """GTSAM's shipped 3-D pose graphs that `mj.g2o.read` reads (files it refuses: 2-D
    graphs, landmarks, IMU data, ... are left out, counted on stderr)."""
    import gtsam

    from manifold_jax import g2o

    directory = Path(gtsam.findExampleDataFile("sphere2500.txt")).parent
    paths, refused = [], []
    for path in sorted(directory.iterdir()):
        if path.suffix not in (".txt", ".g2o", ".graph") or "groundtruth" in path.name:
            continue
        try:
            data = g2o.read(path)
        except ValueError:  # not a 3-D pose graph the reader takes (2-D, landmarks, IMU, ...)
            refused.append(path.name)
            continue
        if int(data.graph.i.shape[0]) >= 2:
            paths.append(path)
    print(f"# GTSAM Data/: {len(paths)} 3-D pose graphs read; {len(refused)} other files refused", file=sys.stderr)
    return paths


# -- GTSAM --------------------------------------------------------------------------------------


def _gtsam(problem: dict):
    try:
        import gtsam
    except ImportError:
        return {"skipped": "gtsam is not installed (pip install gtsam)"}

    initial = gtsam.Values()
    build = _gtsam_rotation_graph if problem["kind"] == "rotations" else _gtsam_pose_graph
    factors, prior, to_mj = build(gtsam, problem, initial)
    gtsam_initial_error = float(factors.error(initial))
    factors.add(prior)
    parameters = gtsam.LevenbergMarquardtParams()
    parameters.setRelativeErrorTol(1e-12)
    parameters.setAbsoluteErrorTol(1e-12)
    parameters.setMaxIterations(200)

    def run():
        optimizer = gtsam.LevenbergMarquardtOptimizer(factors, initial, parameters)
        result = optimizer.optimize()
        return {
            "value": to_mj(result),
            "iterations": int(optimizer.iterations()),
            "gtsam_error": float(factors.error(result) - prior.error(result)),
            "gtsam_initial_error": gtsam_initial_error,
        }

    return run


def _gtsam_rotation_graph(gtsam, problem: dict, initial):
    """Rotation averaging as GTSAM factors: a BetweenFactorRot3 per weighted edge, the
    start inserted into `initial`, the gauge prior on rotation 0, and the map from GTSAM's
    values back to an `mj.SO3`."""
    import jax.numpy as jnp
    import numpy as np

    import manifold_jax as mj

    graph = problem["graph"]
    factors = gtsam.NonlinearFactorGraph()
    i, j = np.asarray(graph.i), np.asarray(graph.j)
    wxyz, weights = np.asarray(graph.rotations.wxyz), np.asarray(graph.weights)
    for a, b, q, w in zip(i.tolist(), j.tolist(), wxyz, weights.tolist()):
        if w > 0:  # a zero weight contributes nothing (and is no valid precision)
            noise = gtsam.noiseModel.Isotropic.Precision(3, w)
            factors.add(gtsam.BetweenFactorRot3(a, b, gtsam.Rot3.Quaternion(*q), noise))
    keys = list(range(graph.num_nodes))
    for key, q in zip(keys, np.asarray(problem["start"].wxyz)):
        initial.insert(key, gtsam.Rot3.Quaternion(*q))
    prior = gtsam.PriorFactorRot3(0, initial.atRot3(0), gtsam.noiseModel.Isotropic.Sigma(3, 1e-6))

    def to_mj(values) -> mj.AbstractManifold:
        return mj.SO3(jnp.asarray(np.stack([values.atRot3(k).toQuaternion().coeffs() for k in keys])[:, [3, 0, 1, 2]]))

    return factors, prior, to_mj


def _gtsam_pose_graph(gtsam, problem: dict, initial):
    """The pose graph as GTSAM reads the g2o file, the start inserted into `initial`, the
    gauge prior on the first pose at its initial value, and the map from GTSAM's values
    back to an `mj.SE3`."""
    import jax.numpy as jnp
    import numpy as np

    import manifold_jax as mj

    start = problem["start"]
    factors, _ = gtsam.readG2o(str(problem["path"]), True)
    keys = problem["ids"].tolist()
    for key, q, t in zip(keys, np.asarray(start.rotation.wxyz), np.asarray(start.translation)):
        initial.insert(key, gtsam.Pose3(gtsam.Rot3.Quaternion(*q), t))
    prior = gtsam.PriorFactorPose3(keys[0], initial.atPose3(keys[0]), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6))

    def to_mj(values) -> mj.AbstractManifold:
        poses = [values.atPose3(k) for k in keys]
        wxyz = np.stack([p.rotation().toQuaternion().coeffs() for p in poses])[:, [3, 0, 1, 2]]
        return mj.SE3(mj.SO3(jnp.asarray(wxyz)), jnp.asarray(np.stack([p.translation() for p in poses])))

    return factors, prior, to_mj


# -- scipy least_squares with a sparse Jacobian -------------------------------------------------


def _scipy(problem: dict):
    if problem["kind"] != "poses":
        return {"skipped": "scipy is run on the pose graphs only"}
    import jax
    import jax.numpy as jnp
    import numpy as np
    import scipy.optimize
    import scipy.sparse

    from manifold_jax.objectives import pose_graph_residuals

    start, graph = problem["start"], problem["graph"]
    k, m = graph.num_nodes, graph.i.shape[0]

    # Variables: the product chart at the start, x = (ξ_k), poses = start.retract(x); each
    # edge's 6 residuals depend on its two endpoints' 12 variables only, so the Jacobian
    # is assembled from per-edge 6 × 12 blocks (jax.jacfwd, vmapped).
    @jax.jit
    def residuals(x):
        return pose_graph_residuals(start.retract(x.reshape(k, 6)), graph).ravel()

    blocks = _edge_jacobians(start, graph)
    rows, columns = _block_indices(np.asarray(graph.i), np.asarray(graph.j))

    def jacobian(x):
        d_i, d_j = blocks(jnp.asarray(x))
        values = np.concatenate([np.asarray(d_i), np.asarray(d_j)], axis=2)
        return scipy.sparse.csr_matrix((values.ravel(), (rows.ravel(), columns.ravel())), shape=(6 * m, 6 * k))

    def run():
        result = scipy.optimize.least_squares(
            lambda x: np.asarray(residuals(jnp.asarray(x))),
            np.zeros(6 * k),
            jac=jacobian,  # pyright: ignore[reportArgumentType]  # scipy leaves jac unannotated: pyright infers str from its default; a callable is documented
            method="trf",
            tr_solver="lsmr",
            x_scale="jac",
            ftol=1e-12,
            xtol=1e-12,
            gtol=1e-10,
        )
        return {
            "value": start.retract(jnp.asarray(result.x).reshape(k, 6)),
            "iterations": int(result.nfev),
            "njev": int(result.njev),
            "message": result.message,
        }

    return run


def _edge_jacobians(start, graph):
    """A jitted x ↦ (∂r/∂x_i, ∂r/∂x_j), the (m, 6, 6) blocks of each edge's residuals in
    the chart at `start`, each edge a one-edge PoseGraph (jax.jacfwd, vmapped)."""
    import jax
    import jax.numpy as jnp

    import manifold_jax as mj
    from manifold_jax.objectives import PoseGraph, pose_graph_residuals

    k = graph.num_nodes

    def edge(x_i, x_j, pose_i, pose_j, single):
        poses = mj.SE3(
            mj.SO3(jnp.stack([pose_i.rotation.wxyz, pose_j.rotation.wxyz])),
            jnp.stack([pose_i.translation, pose_j.translation]),
        )
        return pose_graph_residuals(poses.retract(jnp.stack([x_i, x_j])), single)[0]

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

    return blocks


def _block_indices(i, j):
    """The sparse Jacobian's (row, column) per entry of the (m, 6, 12) edge blocks: edge
    e's 6 residual rows against the 6 variables of pose i[e], then of pose j[e]."""
    import numpy as np

    m = len(i)
    rows = np.repeat(np.arange(6 * m).reshape(m, 6, 1), 12, axis=2)
    columns = np.concatenate(
        [np.broadcast_to((6 * i)[:, None, None] + np.arange(6), (m, 6, 6)),
         np.broadcast_to((6 * j)[:, None, None] + np.arange(6), (m, 6, 6))],
        axis=2,
    )  # fmt: skip
    return rows, columns


RUNNERS = {"gtsam": _gtsam, "gtsam-own": _gtsam_own, "scipy": _scipy, "mj": _mj, "mj-sparse": _mj_sparse}


# ------------------------------------------------------------------------------------------
# The driver: one subprocess per (dataset, solver), rows appended to the results file.
# ------------------------------------------------------------------------------------------


def _git_head() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=HERE, capture_output=True, text=True)
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=HERE, capture_output=True, text=True
        )
        return out.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except OSError:
        return "unknown"


def _spawn(solver: str, path: Path, repeats: int, timeout: float) -> dict:
    command = [sys.executable, __file__, "--worker", solver, str(path), "--repeats", str(repeats)]
    load_start = _load()
    t = time.perf_counter()
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired as e:
        stdout = e.stdout.decode() if isinstance(e.stdout, bytes) else (e.stdout or "")
        partial = [json.loads(x[len("PARTIAL ") :]) for x in stdout.splitlines() if x.startswith("PARTIAL ")]
        return {
            "dataset": path.stem,
            "solver": solver,
            "error": f"timed out after {timeout:.0f} s"
            + (f" (calls done: {partial[-1]['times_s']} s)" if partial else " (no call finished)"),
            "load_start": load_start,
            "load_end": _load(),
        }
    wall = time.perf_counter() - t
    for line in done.stdout.splitlines():
        if line.startswith("RESULT "):
            row = json.loads(line[len("RESULT ") :])
            row["process_s"] = wall
            return row
    return {
        "dataset": path.stem,
        "solver": solver,
        "error": done.stderr[-2000:],
        "load_start": load_start,
        "load_end": _load(),
    }


def _agreement(rows: list[dict]) -> None:
    """Relative cost difference to GTSAM's on the same dataset, in place."""
    reference = {r["dataset"]: r["cost"] for r in rows if r.get("solver") == "gtsam-own" and "cost" in r}
    reference.update({r["dataset"]: r["cost"] for r in rows if r.get("solver") == "gtsam" and "cost" in r})
    for r in rows:
        if "cost" in r and r["dataset"] in reference:
            r["relative_to_gtsam"] = (r["cost"] - reference[r["dataset"]]) / reference[r["dataset"]]


def _latest(path: Path) -> list[dict]:
    rows = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                r = json.loads(line)
                rows[(r.get("dataset"), r.get("solver"))] = r
    return list(rows.values())


def _fmt(x, spec=".2f") -> str:
    return "–" if x is None else format(x, spec)


def readme_table(rows: list[dict]) -> str:
    _agreement(rows)
    order = {"gtsam": 0, "gtsam-own": 1, "scipy": 2, "mj": 3, "mj-sparse": 4}
    family = lambda name: name.rsplit("_", 1)[0]
    size = lambda name: int(name.rsplit("_", 1)[1]) if name.rsplit("_", 1)[-1].isdigit() else 0
    by_key = {(r["dataset"], r["solver"]): r for r in rows}
    lines = [
        "| dataset | poses / edges | solver | first call (s) | solve (s) | iterations | final cost "
        "| rel. to GTSAM | peak RSS (MiB) | solve's RSS (MiB) | growth 10³→10⁴ | load (start→end) | commit |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: (family(r["dataset"]), size(r["dataset"]), order.get(r["solver"], 9))):
        if "error" in r or "skipped" in r:
            lines.append(
                f"| {r['dataset']} | | {r['solver']} | {r.get('error', r.get('skipped', ''))[:100]} | | | | | | | | | |"
            )
            continue
        solve = r["solve_s"] if r["solve_s"] is not None else r["first_s"]
        growth = "–"
        if size(r["dataset"]) == 10000:
            small = by_key.get((f"{family(r['dataset'])}_1000", r["solver"]))
            if small and "first_s" in small:
                small_solve = small["solve_s"] if small["solve_s"] is not None else small["first_s"]
                growth = f"{solve / small_solve:.1f}×"
        load = f"{r['load_start'][0]:.1f}→{r['load_end'][0]:.1f}"
        lines.append(
            f"| {r['dataset']} | {r['poses']} / {r['edges']} | {r['solver']} | {_fmt(r['first_s'])} | "
            f"{_fmt(r['solve_s'])} | {r['iterations']} | {r['cost']:.10g} | {_fmt(r.get('relative_to_gtsam'), '.1e')} | "
            f"{r['rss_peak_mib']:.0f} | {r['rss_peak_mib'] - r['rss_base_mib']:.0f} | {growth} | {load} | "
            f"{r.get('commit', '')} |"
        )
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=(__doc__ or "").partition("\n")[0])
    parser.add_argument("--data", type=Path, default=DATA)
    parser.add_argument("--only", nargs="+", default=["sphere_1000", "grid_1000", "rotations_local_10000"])
    parser.add_argument("--solvers", nargs="+", default=["gtsam", "scipy", "mj"], choices=sorted(RUNNERS))
    parser.add_argument(
        "--gtsam-data",
        nargs="*",
        metavar="STEM",
        help="GTSAM's shipped 3-D pose graphs that mj.g2o.read reads, instead of --only "
        "(all of them, or those of the stems named: sphere2500 pose3example)",
    )
    parser.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="interleaved rounds over (dataset, solver); the best of them is summarised",
    )
    parser.add_argument("--repeats", type=int, default=2, help="calls per solver (the first compiles)")
    parser.add_argument("--timeout", type=float, default=1800.0, help="seconds per (dataset, solver) subprocess")
    parser.add_argument("--results", type=Path, default=DATA / "coupled.jsonl")
    parser.add_argument("--quick", action="store_true", help="a 40-pose sphere and 200 rotations, made here")
    parser.add_argument("--readme", action="store_true", help="print the markdown table of the recorded rows")
    parser.add_argument("--worker", nargs=2, metavar=("SOLVER", "PATH"), help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.worker:
        row = _worker(args.worker[0], Path(args.worker[1]), args.repeats)
        print("RESULT " + json.dumps(row, default=str), flush=True)
        return
    if args.readme:
        print(readme_table(_latest(args.results)))
        return

    if args.quick:
        sys.path.insert(0, str(HERE))
        import datasets

        directory = Path(tempfile.mkdtemp())
        paths = [datasets.sphere(directory, 5, 8, seed=0), datasets.rotations(directory, 200, seed=0)]
        results = directory / "coupled.jsonl"
    elif args.gtsam_data is not None:
        paths = [p for p in gtsam_data_files() if not args.gtsam_data or p.stem in args.gtsam_data]
        results = args.results
    else:
        paths = [args.data / (name if "." in name else f"{name}{'.npz' if 'rotations' in name else '.g2o'}")
                 for name in args.only]  # fmt: skip
        missing = [str(p) for p in paths if not p.exists()]
        if missing:
            raise SystemExit(f"missing {missing}: run python benchmarks/datasets.py first")
        results = args.results
    results.parent.mkdir(parents=True, exist_ok=True)
    commit = _git_head()
    print(f"# commit {commit}, load average at start {_load()}, {os.cpu_count()} CPUs", flush=True)
    rows = []
    for round_ in range(args.rounds):
        for path in paths:
            for solver in args.solvers:
                row = _spawn(solver, path, args.repeats, args.timeout)
                row["commit"] = commit
                row["round"] = round_
                rows.append(row)
                with results.open("a") as f:
                    f.write(json.dumps(row, default=str) + "\n")
                _agreement(rows)
                brief = {k: row.get(k) for k in ("dataset", "solver", "first_s", "solve_s", "init_s", "iterations",
                                                 "cost", "gtsam_cost", "relative_to_gtsam", "successful",
                                                 "rss_peak_mib", "load_start", "load_end", "error", "skipped")}  # fmt: skip
                print(json.dumps({k: v for k, v in brief.items() if v is not None}), flush=True)
    print(f"# load average at end {_load()}", flush=True)
    best = {}
    for r in rows:  # the best round per (dataset, solver): the machine may be shared
        key = (r["dataset"], r["solver"])
        if r.get("solve_s") is not None and (key not in best or r["solve_s"] < best[key]["solve_s"]):
            best[key] = r
    print(readme_table(list(best.values()) or rows))


if __name__ == "__main__":
    main()
