"""Robust MIG and data snooping on the 1000-image reference testbed: the numbers in the README.

1. False rejections on clean random 20-subsets of the real testbed at alpha = 0.05, 0.01, 0.001,
   next to the fraction of the n = 1000 fit's own images that fail (the population's tail).
2. Detection power for a k-sigma blunder (simulated Gaussian measurements on the testbed's
   linearized models, 10 images) against the noncentral chi-square prediction.
3. 10% of the images of 1000 random 20-subsets given 10-100 px blunders: distances to the clean
   solution, CE90/LE90 coverage, precision and recall of the rejected images (alpha = 0.001,
   and 0.01 for the trade-off).
4. The seed: how far the blunders pull the Hourglass start, and whether the robust solve from
   it lands where it lands from the clean solution (every kernel, 10% and 30% blunders).

    python benchmarks/robust_mig.py [--quick]

Wall times are printed as measured (a shared 2-core machine); nothing here is a timed assertion.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.estimation.robust import fit_diagnostics, robust_solve
from gtsam_mig.estimation.snooping import block_statistics
from gtsam_mig.experiments import blunders
from gtsam_mig.factors.losses import DEFAULT_THRESHOLDS
from gtsam_mig.geometry.observations import ObservationSet
from gtsam_mig.io import datasets
from gtsam_mig.plumbing.progress import ProgressBar


def false_rejections(testbed, subsets: int) -> None:
    full = ObservationSet(testbed.observations())
    d = fit_diagnostics(full, geoposition(full))
    population = block_statistics(d.residuals, d.measurement_covariances, d.explained_covariances).p_value
    print(f"\n1. False rejections, clean random 20-subsets of the real testbed ({subsets} subsets, Cauchy + snooping;"
          " the level of the tests, so without the separability margin)")
    print(f"{'alpha':>7} {'tested':>7} {'rejected':>9} {'rate':>8} {'z (1000)':>9} {'z (pooled)':>11} {'n=1000 fit fails':>17}")
    for alpha in (0.05, 0.01, 0.001):
        study = blunders.false_rejection_study(testbed, 20, subsets, alpha, progress=ProgressBar(), separation=None)
        print(f"{alpha:7.3f} {study.tested:7d} {study.rejected:9d} {study.rate:8.5f} {study.z:+9.2f} {study.pooled_z:+11.2f} "
              f"{np.mean(population < alpha):17.4f}")


def power(testbed, trials: int) -> None:
    print(f"\n2a. Simulated clean data (k = 0, 10 images, {trials} trials): the single test's false-rejection rate")
    print(f"{'alpha':>7} {'rate':>8} {'z':>7}")
    for alpha in (0.05, 0.01):
        row = blunders.power_study(testbed, (0.0,), trials, alpha)[0]
        print(f"{alpha:7.3f} {row.detected:8.4f} {(row.detected - alpha) / row.binomial_sd:+7.2f}")
    print(f"\n2b. Power for a k-sigma blunder on one of 10 images (simulated, {trials} trials per k, alpha = 0.001)")
    print(f"{'k':>4} {'lambda':>8} {'predicted':>10} {'detected':>9} {'diff (pts)':>11} {'binom. sd':>10} {'identified':>11}")
    for row in blunders.power_study(testbed, (3.0, 4.0, 5.0, 6.0, 7.0), trials, 0.001, progress=ProgressBar()):
        print(f"{row.k:4.1f} {row.noncentrality:8.2f} {row.predicted:10.4f} {row.detected:9.4f} "
              f"{100 * (row.detected - row.predicted):+11.2f} {100 * row.binomial_sd:10.2f} {row.identified:11.4f}")


def blunder_table(testbed, subsets: int, alpha: float) -> None:
    study = blunders.blunder_study(testbed, 20, subsets, alpha=alpha, progress=ProgressBar())
    print(f"\n3. {study.blundered} of 20 images blundered by 10-100 px, {subsets} random subsets, Cauchy, alpha = {alpha:g}")
    print("distance to the clean subset's MIG, in its sigmas (Mahalanobis 3-D; worst axis |d_k| / sigma_k)")
    print(f"{'point':>7} {'median':>7} {'90%':>7} {'99%':>7} {'max':>7} {'<=1 (3-D)':>10} {'<=1 (axis)':>11}")
    for name in ("seed", "plain", "robust", "final", "oracle"):
        m, w = study.mahalanobis(name), study.worst_axis(name)
        q = np.percentile(m, [50, 90, 99])
        print(f"{name:>7} {q[0]:7.3f} {q[1]:7.3f} {q[2]:7.3f} {m.max():7.3f} {np.mean(m <= 1):10.3f} {np.mean(w <= 1):11.3f}")
    found = study.all_found
    print(f"subsets with every blunder rejected: {found.mean():.3f}; among them final <= 1 sigma (axis): "
          f"{np.mean(study.worst_axis('final')[found] <= 1):.3f}")
    sd = np.sqrt(0.9 * 0.1 / subsets)
    print(f"coverage of the true error (binomial sd {sd:.3f})")
    print(f"{'fit':>7} {'CE90':>7} {'LE90':>7}")
    for name in ("clean", "plain", "final"):
        print(f"{name:>7} {study.coverage_ce90[name].mean():7.3f} {study.coverage_le90[name].mean():7.3f}")
    missed = study.blunder_sigmas[~study.blunder_rejected]
    print(f"precision {study.precision:.4f}, recall {study.recall:.4f}; false rejections {study.false_rejections.sum()}; "
          f"largest missed blunder {missed.max() if missed.size else 0:.2f} sigma "
          f"({study.blunder_pixels[~study.blunder_rejected].max() if missed.size else 0:.1f} px), "
          f"smallest rejected {study.blunder_sigmas[study.blunder_rejected].min():.2f} sigma")


def seed_table(testbed, subsets: int) -> None:
    observations = testbed.observations()
    print(f"\n4. The seed ({subsets} random 20-subsets per row): Hourglass start of the blundered rays vs clean MIG, "
          "and the robust point from it vs from the clean point (sigmas of the clean MIG)")
    print(f"{'blunders':>8} {'kernel':>14} {'start median':>13} {'start max':>10} {'max |robust diff|':>18}")
    for fraction in (0.1, 0.3):
        for kind in sorted(DEFAULT_THRESHOLDS):
            rng = np.random.default_rng(4)
            start, moved = [], []
            for _ in range(subsets):
                chosen = [observations[i] for i in rng.choice(len(observations), 20, replace=False)]
                bad = rng.choice(20, int(round(20 * fraction)), replace=False)
                blundered = ObservationSet(blunders.with_blunders(chosen, bad, rng.uniform(10, 100, len(bad)), rng))
                clean = geoposition(chosen)
                inverse = np.linalg.inv(clean.covariance_enu)
                seeded, *_, seed_point, _ = robust_solve(blundered, kind)
                from_clean = robust_solve(blundered, kind, clean.point)[0]
                e = clean.frame.from_crs(seed_point, clean.crs)
                d = clean.frame.from_crs(seeded, clean.crs) - clean.frame.from_crs(from_clean, clean.crs)
                start.append(np.sqrt(e @ inverse @ e))
                moved.append(np.sqrt(d @ inverse @ d))
            print(f"{fraction:8.0%} {kind:>14} {np.median(start):13.2f} {np.max(start):10.2f} {np.max(moved):18.2e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a tenth of the subsets and trials")
    args = parser.parse_args()
    scale = 10 if args.quick else 1
    testbed = datasets.reference_testbed()
    started = time.perf_counter()
    false_rejections(testbed, 1000 // scale)
    power(testbed, 4000 // scale)
    for alpha in (0.001, 0.01):
        blunder_table(testbed, 1000 // scale, alpha)
    seed_table(testbed, 100 // scale)
    print(f"\nwall time {time.perf_counter() - started:.0f} s (shared 2-core machine)")


if __name__ == "__main__":
    main()
