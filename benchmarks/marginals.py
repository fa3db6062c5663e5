"""Per-vertex marginal covariances of a pose graph: `mj.marginal_covariances` against
GTSAM's `Marginals`, on GTSAM's own sphere2500 (2500 poses, 4949 edges), both at the
same poses (the library's `sparse_minimise` optimum) and both relative to pose 0 held
fixed (GTSAM: a prior of σ = 1e-9 on it, the library: `anchor=0`).

    python benchmarks/marginals.py            # sphere2500
    python benchmarks/marginals.py --quick    # GTSAM's smaller pose3example

Reported: the best of `--repeats` calls of each (the library's first call, which
compiles the edges' derivatives, separately), the process's peak memory, and the
largest difference of the blocks, relative to the largest entry: the library's block
is J Σ Jᵀ of GTSAM's, J = diag(I, R) (GTSAM's Pose3 translation chart is in the body
frame), and GTSAM's H is the Gauss–Newton one, so the two differ by the residuals'
second-order terms at the optimum.
"""

import argparse
import resource
import time

import _common  # noqa: F401  (float64 on, as every benchmark here)
import gtsam
import numpy as np

import manifold_jax as mj


def main():
    parser = argparse.ArgumentParser(description="Per-vertex marginal covariances: mj against GTSAM.")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--repeats", type=int, default=3)
    options = parser.parse_args()
    path = gtsam.findExampleDataFile("pose3example.txt" if options.quick else "sphere2500.txt")
    data = mj.g2o.read(path)
    edges = mj.pose_graph_edges(data.graph)
    solution = mj.sparse_minimise(edges, mj.objectives.pose_graph_initialisation(data.graph))
    poses = solution.value

    def timed(call):
        start = time.perf_counter()
        result = call()
        return result, time.perf_counter() - start

    ours, first = timed(lambda: np.asarray(mj.marginal_covariances(edges, poses, anchor=0)))
    ours_best = min(timed(lambda: mj.marginal_covariances(edges, poses, anchor=0))[1] for _ in range(options.repeats))

    factors, _ = gtsam.readG2o(path, True)
    values = gtsam.Values()
    wxyz, translation = np.asarray(poses.rotation.wxyz), np.asarray(poses.translation)
    for k, key in enumerate(data.ids.tolist()):
        values.insert(key, gtsam.Pose3(gtsam.Rot3.Quaternion(*wxyz[k]), translation[k]))
    first_key = int(data.ids[0])
    factors.add(gtsam.PriorFactorPose3(first_key, values.atPose3(first_key), gtsam.noiseModel.Isotropic.Sigma(6, 1e-9)))

    def gtsam_blocks():
        marginals = gtsam.Marginals(factors, values)
        return [marginals.marginalCovariance(int(key)) for key in data.ids]

    theirs, gtsam_best = timed(gtsam_blocks)
    gtsam_best = min([gtsam_best] + [timed(gtsam_blocks)[1] for _ in range(options.repeats - 1)])
    difference = 0.0
    for k in range(1, len(theirs)):
        jacobian = np.eye(6)
        jacobian[3:, 3:] = values.atPose3(int(data.ids[k])).rotation().matrix()
        expected = jacobian @ theirs[k] @ jacobian.T
        difference = max(difference, np.abs(ours[k] - expected).max() / np.abs(expected).max())
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20
    print(
        f"{path.split('/')[-1]}: {len(theirs)} poses, {int(data.graph.i.shape[0])} edges\n"
        f"  mj.marginal_covariances  {ours_best:.2f} s (first call {first:.2f} s)\n"
        f"  gtsam.Marginals          {gtsam_best:.2f} s   ratio mj ÷ GTSAM {ours_best / gtsam_best:.2f}\n"
        f"  largest block difference {difference:.1e} (relative to the block's largest entry)\n"
        f"  peak memory of the process {peak:.2f} GiB"
    )


if __name__ == "__main__":
    main()
