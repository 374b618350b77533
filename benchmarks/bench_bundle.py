"""Bundle adjustment at scale: the vectorised route against one CustomFactor per observation.

For 10, 100 and 1000 RPC images with 1000 tie points (each image sees each point with
probability 0.5: ~5,000 / 50,000 / 500,000 observations) the script times `solve_bundle`
(numpy linearisation, one JacobianFactor per observation, GTSAM elimination, Marginals) and, up
to `--naive-max` images, GTSAM's Levenberg-Marquardt on the naive graph of one explicit
CustomFactor per observation with Marginals, checking both give the same points.

    python benchmarks/bench_bundle.py [--naive-max 100]
"""

from __future__ import annotations

import argparse
import time

import gtsam
import numpy as np

from gtsam_mig.bundle import build_graph, point_key, solve_bundle
from gtsam_mig.experiments.bundle_testbed import rpc_bundle_testbed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--naive-max", type=int, default=100, help="largest image count for the naive graph")
    parser.add_argument("--points", type=int, default=1000)
    args = parser.parse_args()
    print(f"{'images':>6} {'observations':>12} {'vectorised (s)':>15} {'naive (s)':>10} {'ratio':>6} {'max |dX| (m)':>13} {'refvar':>7}")
    for n_images in (10, 100, 1000):
        problem, _ = rpc_bundle_testbed(n_images, args.points, visibility=0.5, n_control=10)
        start = time.perf_counter()
        solution = solve_bundle(problem)
        solution.point_covariance(0)
        fast = time.perf_counter() - start
        naive, agree = float("nan"), float("nan")
        if n_images <= args.naive_max:
            start = time.perf_counter()
            graph, values = build_graph(problem)
            result = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
            gtsam.Marginals(graph, result).marginalCovariance(point_key(0))
            naive = time.perf_counter() - start
            agree = max(np.abs(result.atPoint3(point_key(j)) - solution.points[j]).max() for j in range(problem.n_points))
        print(f"{n_images:>6} {problem.n_observations:>12} {fast:15.2f} {naive:10.2f} {naive / fast:6.1f} {agree:13.1e} {solution.reference_variance:7.3f}")


if __name__ == "__main__":
    main()
