"""A bundle's posterior document on new points: are CE90/LE90 honest, with it and with the RPC files alone?

The full-size run of what ``tests/test_posterior_coverage.py`` checks on fewer trials
(:mod:`gtsam_mig.experiments.posterior_coverage`): each trial draws the three images' true
biases from their ERR_BIAS prior, adjusts fresh tie points without control (least squares),
writes the adjusted RPCs and ``posterior_correlation.json``, and locates new check points with
the adjusted files, once with the document (``locate-many --correlation``) and once alone.
Printed per route: the fraction of check points whose true horizontal error is inside their CE90
and vertical error inside their LE90 (honest: 0.90), with 95% intervals clustered by trial (the
check points of a trial share its datum error), and the mean e' C^-1 e (honest: 3).

    python benchmarks/posterior_coverage.py [--trials 400] [--ties 30] [--checks 5] [--err-bias 5] [--seed 1]
"""

from __future__ import annotations

import argparse
import time

from gtsam_mig.experiments.posterior_coverage import ROUTES, posterior_coverage_trials
from gtsam_mig.plumbing.progress import ProgressBar


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trials", type=int, default=400)
    parser.add_argument("--ties", type=int, default=30)
    parser.add_argument("--checks", type=int, default=5)
    parser.add_argument("--err-bias", type=float, default=5.0, help="the images' ERR_BIAS, m")
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args()
    start = time.perf_counter()
    coverage = posterior_coverage_trials(
        args.trials, args.ties, args.checks, err_bias=args.err_bias, seed=args.seed, progress=ProgressBar(delay=2.0)
    )
    elapsed = (time.perf_counter() - start) / args.trials
    print(
        f"{args.trials} trials x {args.checks} check points, {args.ties} tie points, ERR_BIAS {args.err_bias} m, "
        f"{elapsed:.3f} s/trial"
    )
    print(
        f"{'route':<12} {'trials':>6} {'CE90 cover':>10} {'95% interval':>14} {'LE90 cover':>10} {'95% interval':>14} "
        f"{'mean d2 (honest 3)':>19}"
    )
    for r, route in enumerate(ROUTES):
        ce_low, ce_high = coverage.interval("ce90", r)
        le_low, le_high = coverage.interval("le90", r)
        print(
            f"{route:<12} {coverage.trials:>6} {coverage.rate('ce90', r):>10.3f} {ce_low:>6.3f}..{ce_high:<6.3f} "
            f"{coverage.rate('le90', r):>10.3f} {le_low:>6.3f}..{le_high:<6.3f} {coverage.mahalanobis[:, :, r].mean():>19.2f}"
        )


if __name__ == "__main__":
    main()
