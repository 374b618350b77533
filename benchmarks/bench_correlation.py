"""MIG with correlated images: n = 1000 in 10 correlated groups of 100, the full joint route.

On the shipped WorldView-1 testbed (1000 images: 10 real images x 100 perturbations), the
perturbations of each real image declared to share a fraction rho = 0.5 of each parameter's
error (10 groups of 100 images x 18 parameters: ten 1800 x 1800 joint blocks), one run measures:

  independent  geoposition(): today's MIG, images independent (the baseline)
  joint C_p    JointParameterCovariance.same_pass / .temporal: building the joint (with its PSD check
               for the temporal model)
  correlated   geoposition(correlation=...): the folded factor with the full 2n x 2n noise, GTSAM's
               Marginals, residuals, Theorem 1 and the correlation diagnostic (floor, n_eff)
  total        joint C_p + correlated

OpenBLAS threads fight on a shared machine (a 200 x 200 Cholesky is ~15x slower with the default
threads on 2 busy cores); run single-threaded:

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_correlation.py [--repeats 3]
"""

from __future__ import annotations

import argparse

from timing import best_time

from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.geometry.correlation import FourParameterCorrelation, JointParameterCovariance, ParameterGroup
from gtsam_mig.io import datasets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    log = datasets.reference_testbed()
    observations = log.observations()
    covariances = [o.sensor.parameter_covariance for o in observations]
    ids = [o.image_id for o in observations]
    passes = [i // datasets.N_PERTURBATIONS for i in range(len(observations))]
    times = [0.2 * (i % datasets.N_PERTURBATIONS) for i in range(len(observations))]
    model = FourParameterCorrelation(0.9, 0.3, 0.5, 60.0)
    builders = {
        "same pass, rho = 0.5": lambda: JointParameterCovariance.same_pass(covariances, passes, 0.5, ids),
        "CSM temporal (18 groups)": lambda: JointParameterCovariance.temporal(
            covariances, [f"s{p}" for p in passes], times, [ParameterGroup((m,), model) for m in range(18)], ids),
    }
    baseline, _ = best_time(lambda: geoposition(observations, log.start_point, crs=log.crs), args.repeats)
    print(f"n = {len(observations)} images, {len(set(passes))} groups of {datasets.N_PERTURBATIONS}; best of {args.repeats}")
    print(f"{'model':<26} {'stage':<12} {'seconds':>8} {'x independent':>14}")
    print(f"{'(none)':<26} {'independent':<12} {baseline:8.3f} {1.0:14.2f}")
    for name, build in builders.items():
        built, joint = best_time(build, args.repeats)
        solved, result = best_time(
            lambda j=joint: geoposition(observations, log.start_point, crs=log.crs, correlation=j), args.repeats)
        for stage, seconds in (("joint C_p", built), ("correlated", solved), ("total", built + solved)):
            print(f"{name:<26} {stage:<12} {seconds:8.3f} {seconds / baseline:14.2f}")
        c = result.correlation
        print(f"{'':<26} CE90 {result.ce90:.3f} m (independent {c.independent_ce90:.3f} m), floor CE90 "
              f"{c.floor_ce90:.3f} m, n_eff {c.effective_images:.1f}")


if __name__ == "__main__":
    main()
