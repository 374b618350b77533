"""Separability of data snooping on the 1000-image reference testbed: the README's numbers.

Random n-subsets of the testbed (n = 3, 4, 5), a blunder of `--sigmas` (default 8) in a random
direction on one random image, Gaussian measurement errors drawn from each image's W_i^-1
(simulated on the testbed's linearized models, which are linear: one Gauss-Newton step is the
least-squares fit). For each margin kappa on T_best - T_second, among the draws whose worst
image fails its test at alpha = 0.001: the fraction of confident choices (gap >= kappa) that
point at a clean image, and the fraction left unresolved (gap < kappa). kappa = 6.63 is the
package's default (:data:`gtsam_mig.estimation.snooping.SEPARATION_GAP`).

    python benchmarks/separability.py [--subsets 40] [--draws 500] [--sigmas 8]
"""

from __future__ import annotations

import argparse

import numpy as np
from scipy import stats

from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.estimation.snooping import SEPARATION_GAP
from gtsam_mig.geometry.observations import ObservationSet
from gtsam_mig.io import datasets
from gtsam_mig.plumbing.progress import ProgressBar

MARGINS = (0.0, 2.0, 4.0, SEPARATION_GAP, 10.83)
ALPHA = 0.001


def in_fit_statistics(b, image_covariance, errors):
    """T_i of every image for (draws, n, 2) errors: plain least squares of the linear model."""
    weights = np.linalg.inv(image_covariance)
    normal = np.einsum("kji,kjl,klm->im", b, weights, b)
    cx = np.linalg.inv(normal)
    step = np.einsum("ij,kmj,kml,tkl->ti", cx, b, weights, errors)
    residual = errors - np.einsum("kij,tj->tki", b, step)
    q = image_covariance - b @ cx @ np.transpose(b, (0, 2, 1))
    return np.einsum("tki,kij,tkj->tk", residual, np.linalg.inv(q), residual)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subsets", type=int, default=40)
    parser.add_argument("--draws", type=int, default=500)
    parser.add_argument("--sigmas", type=float, default=8.0)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    testbed = datasets.reference_testbed()
    rng = np.random.default_rng(args.seed)
    critical = stats.chi2.isf(ALPHA, 2)
    print(f"blunder {args.sigmas:g} sigma, random direction; {args.subsets} subsets x {args.draws} draws per n; alpha {ALPHA}")
    print(f"{'n':>3} {'kappa':>6} {'wrong among confident':>22} {'unresolved':>11}")
    bar = ProgressBar()
    for n in (3, 4, 5):
        counts = {kappa: [0, 0, 0] for kappa in MARGINS}  # wrong, unresolved, detected
        for s in range(args.subsets):
            observations = ObservationSet(testbed.observations(rng.choice(len(testbed), n, replace=False).tolist()))
            result = geoposition(observations)
            lin = observations.linearize(result.frame, np.zeros(3))
            b, cov = lin.ground_partials, lin.image_covariance
            lower = np.linalg.cholesky(cov)
            errors = np.einsum("kij,tkj->tki", lower, rng.normal(size=(args.draws, n, 2)))
            blundered = rng.integers(n, size=args.draws)
            direction = rng.normal(size=(args.draws, 2))
            direction /= np.linalg.norm(direction, axis=1)[:, None]
            errors[np.arange(args.draws), blundered] += np.einsum("tij,tj->ti", lower[blundered], direction * args.sigmas)
            t = in_fit_statistics(b, cov, errors)
            order = np.argsort(-t, axis=1)
            best = order[:, 0]
            top = t[np.arange(args.draws), best]
            gap = top - t[np.arange(args.draws), order[:, 1]]
            detected = top > critical
            for kappa in MARGINS:
                confident = detected & (gap >= kappa)
                counts[kappa][0] += int(np.sum(confident & (best != blundered)))
                counts[kappa][1] += int(np.sum(detected & (gap < kappa)))
                counts[kappa][2] += int(np.sum(detected))
            bar(s + 1, args.subsets, f"n = {n}")
        for kappa in MARGINS:
            wrong, unresolved, detected = counts[kappa]
            print(f"{n:3d} {kappa:6.2f} {wrong / max(detected - unresolved, 1):22.4f} {unresolved / max(detected, 1):11.3f}")


if __name__ == "__main__":
    main()
