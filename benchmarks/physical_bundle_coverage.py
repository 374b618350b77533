"""Physical pushbroom models in the bundle: do the adjusted parameters recover the truth within their covariance?

The full-size proof of what ``tests/test_physical_bundle.py`` checks on a few draws: the
testbed of :mod:`gtsam_mig.experiments.physical_bundle` (four WorldView-1-like ISD images, two
stereo pairs; prior 1 m per orbital axis and 5 urad per angle; tie points with 0.3 px matching
noise), a fresh draw of the truth from the prior and of the tie points each time, adjusted by
the bundle with the chosen parameter groups. Printed per group set: the fraction of images
whose error lies in the 90% ellipsoid of its posterior (joint, chi^2_k), the fraction of single
parameters within 1.645 sigma (marginal), with their binomial standard errors, the mean of
e' C^-1 e against its expectation k, and the time per draw.

    python benchmarks/physical_bundle_coverage.py [--draws 150] [--points 10] [--groups position+attitude attitude]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from gtsam_mig.experiments.physical_bundle import coverage_draws
from gtsam_mig.plumbing.progress import ProgressBar


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--draws", type=int, default=150)
    parser.add_argument("--points", type=int, default=10)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--groups", nargs="+", default=["position+attitude", "attitude"])
    args = parser.parse_args()
    print(
        f"{'groups':<20} {'draws':>6} {'images':>7} {'joint 90%':>10} {'+-':>6} {'marginal 90%':>13} {'+-':>6} "
        f"{'mean d2':>8} {'k':>3} {'s/draw':>7}"
    )
    for groups in args.groups:
        start = time.perf_counter()
        cov = coverage_draws(args.draws, groups, args.points, seed=args.seed, progress=ProgressBar(delay=2.0))
        elapsed = (time.perf_counter() - start) / args.draws
        k = cov.marginal.shape[2]
        marginal_se = np.sqrt(0.09 / cov.marginal.size)
        print(
            f"{groups:<20} {args.draws:>6} {cov.joint.size:>7} {cov.joint_rate:>10.3f} {cov.binomial_sigma():>6.3f} "
            f"{cov.marginal_rate:>13.3f} {marginal_se:>6.3f} {cov.mahalanobis.mean():>8.2f} {k:>3} {elapsed:>7.2f}"
        )


if __name__ == "__main__":
    main()
