"""Blunders in bundle adjustment: the proofs of robust BA at full size (tests run reduced versions).

1. The issue's opening example (5 images x 50 points, one 100 px blunder) before and after.
2. Clean data: the fraction of observations whose in-fit 2-dof statistic fails at level alpha,
   against alpha with its binomial standard deviation, over several RPC block testbeds; and the
   fraction `adjust_rejecting_outliers` removes from clean data.
3. 100 images x 1000 points with 2% blunders of 5-100 px (random directions): precision and
   recall of the rejected set, and every point's distance, in sigmas of its covariance, from
   (a) the adjustment without the blundered observations (the blunder-free solution of the
   same measurements) and (b) the adjustment in which the blundered measurements were never
   corrupted; per-pass reports.

    python benchmarks/robust_bundle.py [--images 100 --points 1000 --seeds 4]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from gtsam_mig.estimation.bundle import BundleProblem, adjust_rejecting_outliers, snoop_bundle, solve_bundle
from gtsam_mig.experiments.bundle_testbed import rpc_bundle_testbed, with_blunders
from gtsam_mig.plumbing.progress import ProgressBar


def sigma_distance(points, reference, covariances) -> np.ndarray:
    d = points - reference
    return np.sqrt(np.einsum("pi,pij,pj->p", d, np.linalg.inv(covariances), d))


def opening_example() -> None:
    problem, _ = rpc_bundle_testbed(n_images=5, n_points=50, visibility=1.0, seed=3)
    measurements = problem.measurements.copy()
    measurements[17, 0] += 100.0
    bad = BundleProblem(problem.images, problem.frame, problem.image_index, problem.point_index, measurements,
                        problem.measurement_covariances, problem.initial_points, problem.control)
    clean, plain = solve_bundle(problem), solve_bundle(bad)
    j = int(problem.point_index[17])
    _, report = snoop_bundle(bad)
    result = adjust_rejecting_outliers(bad)
    moved = sigma_distance(plain.points, clean.points, clean.point_covariances())
    print("1. Opening example: 5 images x 50 points, observation 17 moved 100 px")
    print(f"   plain solve: converged={plain.converged}, reference variance {plain.reference_variance:.1f}, point {j} moved "
          f"{np.linalg.norm(plain.points[j] - clean.points[j]):.2f} m ({moved[j]:.0f} sigma), others up to "
          f"{np.delete(moved, j).max():.1f} sigma")
    print(f"   snoop_bundle rejects {report.rejected_indices} (statistic {report.rejected[0].statistic:.0f}); reference "
          f"variance {report.global_before.value:.1f} -> {report.global_after.value:.3f}")
    after = sigma_distance(result.solution.points, clean.points, clean.point_covariances())
    print(f"   adjust_rejecting_outliers rejects {result.rejected_indices}; points within {after.max():.2f} sigma of the "
          f"clean adjustment, reference variance {result.solution.reference_variance:.3f}")


def clean_rates(seeds: int) -> None:
    print(f"\n2. Clean data, {seeds} testbeds of 20 images x 300 points (visibility 0.5): false rejections")
    alphas = (0.05, 0.01, 0.001)
    flagged = dict.fromkeys(alphas, 0)
    removed, tests = 0, 0
    for seed in range(seeds):
        problem, _ = rpc_bundle_testbed(20, 300, visibility=0.5, n_control=6, seed=100 + seed)
        statistics = solve_bundle(problem).observation_statistics()
        for alpha in alphas:
            flagged[alpha] += int(statistics.failing(alpha).sum())
        removed += len(adjust_rejecting_outliers(problem, alpha=0.001).rejected)
        tests += problem.n_observations
    print(f"   {'alpha':>6} {'tests':>7} {'flagged':>8} {'rate':>8} {'binomial sd':>11} {'z':>6}")
    for alpha in alphas:
        sd = np.sqrt(alpha * (1 - alpha) / tests)
        rate = flagged[alpha] / tests
        print(f"   {alpha:6.3f} {tests:7d} {flagged[alpha]:8d} {rate:8.5f} {sd:11.5f} {(rate - alpha) / sd:6.2f}")
    print(f"   adjust_rejecting_outliers(alpha=0.001, cauchy, 3 passes) removes {removed} of {tests} "
          f"({removed / tests:.5f})")


def blunders(n_images: int, n_points: int) -> None:
    problem, _ = rpc_bundle_testbed(n_images, n_points, visibility=0.5, n_control=10)
    bad, moved = with_blunders(problem, fraction=0.02, pixels=(5.0, 100.0))
    keep = np.ones(bad.n_observations, dtype=bool)
    keep[moved] = False
    clean, oracle, plain = solve_bundle(problem), solve_bundle(problem, active=keep), solve_bundle(bad)
    print(f"\n3. {n_images} images x {n_points} points, {bad.n_observations} observations, {len(moved)} blunders of 5-100 px")
    print(f"   without outlier removal: points up to {sigma_distance(plain.points, oracle.points, oracle.point_covariances()).max():.1f} "
          f"sigma from the blunder-free solution, reference variance {plain.reference_variance:.1f}")
    print(f"   {'alpha':>7} {'passes':>6} {'rejected':>8} {'precision':>9} {'recall':>6} {'max sigma (a)':>13} "
          f"{'max sigma (b)':>13} {'refvar':>7} {'time s':>7}")
    for alpha in (1e-3, 1e-4, 0.05 / bad.n_observations):  # the last: Bonferroni, 5% family-wise
        start = time.perf_counter()
        result = adjust_rejecting_outliers(bad, alpha=alpha, progress=ProgressBar())
        elapsed = time.perf_counter() - start
        rejected, truth = set(result.rejected_indices), set(moved.tolist())
        hits = len(rejected & truth)
        a = sigma_distance(result.solution.points, oracle.points, oracle.point_covariances()).max()
        b = sigma_distance(result.solution.points, clean.points, clean.point_covariances()).max()
        print(f"   {alpha:7.1e} {len(result.passes):6d} {len(rejected):8d} {hits / len(rejected):9.4f} {hits / len(truth):6.3f} "
              f"{a:13.3f} {b:13.3f} {result.solution.reference_variance:7.3f} {elapsed:7.1f}")
        for p in result.passes:
            rms = p.rms_per_image[np.isfinite(p.rms_per_image)]
            print(f"      pass {p.number}: robust {p.robust_iterations} iterations, {p.suspects} suspects, {p.removed} removed, "
                  f"{p.inliers} inliers, reference variance {p.reference_variance:.3f}, residual RMS per image "
                  f"{rms.min():.3f}-{rms.max():.3f} px")
    print("   (a) grows with the false rejections: a clean observation rejected near the threshold moves its point by")
    print("   ~0.7 sigma (50 views). (b) is bounded below by the information the blundered observations carried: the")
    print(f"   blunder-free solution (a) itself lies up to {sigma_distance(oracle.points, clean.points, clean.point_covariances()).max():.3f} "
          "sigma from (b)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=100)
    parser.add_argument("--points", type=int, default=1000)
    parser.add_argument("--seeds", type=int, default=4)
    args = parser.parse_args()
    opening_example()
    clean_rates(args.seeds)
    blunders(args.images, args.points)


if __name__ == "__main__":
    main()
