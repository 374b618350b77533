"""Bundle-adjust many RPC images with shared bias parameters, and report ground-point accuracy.

A block of RPC images (fitted to WorldView-1-like physical models; ERR_BIAS 2 m, ERR_RAND 0.2 m)
sees a few hundred tie points and a handful of surveyed control points. The script adjusts it
three ways -- the fast vectorised solver, GTSAM's own Levenberg-Marquardt on the factor graph,
and ISAM2 adding the images one by one -- and prints the points' CE90/LE90. Whether those
covariances are honest is shown by a small Monte Carlo over 30 blocks (the squared Mahalanobis
errors of the biases and points: their mean and their 90% coverage), not by one draw. Then 2% of the (simulated) measurements are made blunders of 5-100 px and
`adjust_rejecting_outliers` finds them.

    python examples/bundle_adjustment.py [--images 20 --points 200 --seeds 30]
"""

from __future__ import annotations

import argparse
import time

import gtsam
import numpy as np
from scipy.stats import chi2

from gtsam_mig.estimation.bundle import adjust_rejecting_outliers, build_graph, solve_bundle, solve_incremental
from gtsam_mig.experiments.bundle_testbed import rpc_bundle_testbed, with_blunders
from gtsam_mig.factors.keys import ground_key
from gtsam_mig.plumbing.progress import ProgressBar


def honesty(n_images: int, n_points: int, seeds: int) -> None:
    """Whether the covariances are honest, by Monte Carlo: one draw's error beside its sigma says
    nothing (it is a single sample); over `seeds` blocks (new biases, points and noise on the same
    images) the squared Mahalanobis errors d^2 = e' C^-1 e must average their dimension (chi-square
    mean) and fall inside the 90% ellipse (d^2 <= chi-square quantile) 90% of the time."""
    bias_d2, point_d2 = [], []  # one array per block
    for seed in range(seeds):
        problem, truth = rpc_bundle_testbed(n_images, n_points, n_control=4, seed=100 + seed, image_seed=0)
        solution = solve_bundle(problem)
        bias = np.array(solution.parameters) - truth.biases
        bias_d2.append(np.array([e @ np.linalg.solve(c, e) for e, c in zip(bias, solution.parameter_covariances())]))
        error = solution.points - truth.points
        point_d2.append(np.einsum("pi,pij,pj->p", error, np.linalg.inv(solution.point_covariances()), error))
    print(f"honesty over {seeds} simulated blocks (Monte Carlo; one draw proves nothing; +- one standard error "
          "between blocks, whose estimates share one adjustment):")
    def spread(per_block):
        return per_block.std(ddof=1) / np.sqrt(len(per_block))

    for name, blocks, dof in (("image biases", np.array(bias_d2), 2), ("ground points", np.array(point_d2), 3)):
        mean = blocks.mean(axis=1) / dof
        inside = np.mean(blocks <= chi2.ppf(0.9, dof), axis=1)
        print(f"  {name:<13} mean d^2/{dof} = {mean.mean():.3f} +- {spread(mean):.3f} (honest: 1), inside the 90% "
              f"ellipse {inside.mean():.3f} +- {spread(inside):.3f} (honest: 0.900), {blocks.size} estimates")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=20)
    parser.add_argument("--points", type=int, default=200)
    parser.add_argument("--seeds", type=int, default=30, help="Monte Carlo blocks for the honesty check (default 30)")
    parser.add_argument("--quick", action="store_true", help="8 images, 60 points, 10 Monte Carlo blocks")
    args = parser.parse_args(argv)
    n_images, n_points = (8, 60) if args.quick else (args.images, args.points)

    problem, truth = rpc_bundle_testbed(n_images, n_points, n_control=4)
    print(f"{n_images} images, {n_points} points ({len(problem.control)} control), {problem.n_observations} observations")

    start = time.perf_counter()
    solution = solve_bundle(problem)
    print(f"Schur-complement LM (vectorised, GTSAM on the reduced camera system): {time.perf_counter() - start:.2f} s, {solution.iterations} iterations, "
          f"reference variance {solution.reference_variance:.3f} ({solution.reason})")
    for r in solution.report([0, n_points // 2, n_points - 1]):
        error = r.enu - truth.points[r.index]
        print(f"  point {r.index:>4}: CE90 {r.ce90:.3f} m, LE90 {r.le90:.3f} m, true error "
              f"({error[0]:+.3f}, {error[1]:+.3f}, {error[2]:+.3f}) m")
    honesty(n_images, n_points, args.seeds if not args.quick else 10)

    print("GTSAM LM on the factor graph (one Python factor per observation) ...", flush=True)
    start = time.perf_counter()
    graph, values = build_graph(problem)
    result = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    points = np.array([result.atPoint3(ground_key(j)) for j in range(n_points)])
    print(f"GTSAM LM on {graph.size()} factors: {time.perf_counter() - start:.2f} s, "
          f"max difference {np.abs(points - solution.points).max():.1e} m")

    # the longest part (a minute or more at the default size)
    start = time.perf_counter()
    incremental, _ = solve_incremental(problem, progress=ProgressBar())
    print(f"ISAM2, one image at a time: {time.perf_counter() - start:.2f} s, "
          f"max difference {np.abs(incremental - solution.points).max():.1e} m")


    bad, moved = with_blunders(problem, fraction=0.02)
    start = time.perf_counter()
    robust = adjust_rejecting_outliers(bad)
    found = len(set(robust.rejected_indices) & set(moved.tolist()))
    print(f"{len(moved)} simulated blunders of 5-100 px: {len(robust.rejected)} observations rejected in "
          f"{len(robust.passes)} passes ({found} of them blunders), {time.perf_counter() - start:.2f} s, "
          f"reference variance {robust.solution.reference_variance:.3f}")


if __name__ == "__main__":
    main()
