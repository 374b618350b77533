"""MIG wall time through the GTSAM factors against a plain-numpy normal-equation floor.

For n = 10, 100, 1000 images of the shipped WorldView-1 testbed, one run measures:
  numpy      the normal equations (eq 4) iterated with numpy, covariance (eq 6), reference variance
  batched    geoposition(factor="batched"): one factor holding all n rays (form c)
  per_image  geoposition(factor="per_image"): n CustomFactors (form a)
All start at the same point and share the same vectorised sensor evaluation
(ObservationSet.linearize), so the ratios measure the graph machinery. Run:

    python benchmarks/bench_mig.py [--repeats 7]
"""

from __future__ import annotations

import argparse

import numpy as np
from timing import best_time

from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.observations import ObservationSet
from gtsam_mig.geometry.rays import RayBundle
from gtsam_mig.io import datasets


def numpy_mig(bundle: ObservationSet, frame: LocalFrame, tolerance: float = 1e-6, max_iterations: int = 50):
    """The floor: Gauss-Newton on B'WB Delta = B'Wf (eq 4) with numpy, then C = (B'WB)^-1 (eq 6)."""
    x = np.zeros(3)
    for _ in range(max_iterations):
        lin = bundle.linearize(frame, x)
        wb = lin.whitened_partials.reshape(-1, 3)
        normal = wb.T @ wb
        step = np.linalg.solve(normal, -wb.T @ lin.whitened_residual.ravel())
        x = x + step
        if np.linalg.norm(step) < tolerance:
            break
    lin = bundle.linearize(frame, x)
    wb = lin.whitened_partials.reshape(-1, 3)
    covariance = np.linalg.inv(wb.T @ wb)
    refvar = lin.chi_square() / (2 * len(bundle) - 3)
    return frame.to_crs(x, bundle.crs_list[0]), covariance, refvar


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    testbed = datasets.reference_testbed()
    print(f"{'n':>5} {'numpy (ms)':>11} {'batched (ms)':>13} {'ratio':>6} {'per_image (ms)':>15} {'ratio':>7}  max |dX| (m)")
    for n in (10, 100, 1000):
        bundle = ObservationSet(testbed.observations(datasets.balanced_subset(n)))
        start = RayBundle.from_observations(bundle).closest_point()
        frame = LocalFrame.at(start, testbed.crs)
        point, _, _ = numpy_mig(bundle, frame)
        t_numpy, _ = best_time(lambda: numpy_mig(bundle, frame), args.repeats)
        t_batched, _ = best_time(lambda: geoposition(bundle, start, factor="batched"), args.repeats)
        t_single, _ = best_time(lambda: geoposition(bundle, start, factor="per_image"), max(1, args.repeats // 3))
        agree = max(
            np.abs(geoposition(bundle, start, factor=form).point - point).max() for form in ("batched", "per_image")
        )
        print(
            f"{n:>5} {1e3 * t_numpy:11.2f} {1e3 * t_batched:13.2f} {t_batched / t_numpy:6.2f} "
            f"{1e3 * t_single:15.2f} {t_single / t_numpy:7.1f}  {agree:.1e}"
        )


if __name__ == "__main__":
    main()
