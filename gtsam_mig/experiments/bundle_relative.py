"""Monte Carlo of a bundle's relative accuracy: distances and height differences of point pairs
against their reported sigmas, with the images' errors shared within passes (issue 18, items 3, 6).

The block is :func:`~gtsam_mig.experiments.bundle_testbed.rpc_bundle_testbed` without control
(its datum rests on the image priors) with a same-pass joint prior
(:meth:`~gtsam_mig.geometry.correlation.JointParameterCovariance.same_pass`). Every trial redraws
the images' biases jointly from that prior and the measurement noise, and re-solves from the
true points; the reported sigmas are those of the first solve
(:meth:`~gtsam_mig.estimation.bundle.BundleSolution.relative_accuracy`). The errors are
normalised by them: coverage of the 90% interval near 0.90 and RMS near 1 when they are honest.
The independent sigmas (C_jk = 0) beside show what the shared errors save in a difference.

Run: ``python -m gtsam_mig.experiments.bundle_relative [trials]``.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from gtsam_mig.estimation.accuracy import LE90_FACTOR
from gtsam_mig.estimation.bundle import solve_bundle
from gtsam_mig.experiments.bundle_testbed import rpc_bundle_testbed
from gtsam_mig.geodesy.frames import GEODETIC
from gtsam_mig.geometry.correlation import JointParameterCovariance
from gtsam_mig.plumbing.progress import Progress

#: The point pairs measured (indices into the testbed's points).
PAIRS = ((0, 1), (2, 7), (4, 20), (10, 25))


@dataclass(frozen=True)
class RelativeMonteCarlo:
    """Normalised errors (trials, pairs) of distance and height difference, and the reported sigmas."""

    distance_z: NDArray[np.float64]
    height_z: NDArray[np.float64]
    distance_sigma: NDArray[np.float64]
    height_sigma: NDArray[np.float64]
    independent_distance_sigma: NDArray[np.float64]
    independent_height_sigma: NDArray[np.float64]
    point_sigma: float  # median horizontal point sigma sqrt(trace(C_EN)/2), m

    def coverage(self) -> float:
        """Fraction of all errors inside their 90% interval."""
        return float(np.mean(np.abs(np.concatenate([self.distance_z.ravel(), self.height_z.ravel()])) <= LE90_FACTOR))

    def rms(self) -> float:
        return float(np.sqrt(np.mean(np.concatenate([self.distance_z.ravel(), self.height_z.ravel()]) ** 2)))


def relative_monte_carlo(trials: int = 40, rho: float = 0.8, passes=(0, 0, 0, 1, 1, 1), seed: int = 7,
                         progress: Progress | None = None) -> RelativeMonteCarlo:
    """The module docstring's experiment on 6 images and 30 points."""
    problem, truth = rpc_bundle_testbed(n_images=len(passes), n_points=30, seed=1, n_control=0)
    joint = JointParameterCovariance.same_pass([img.parameter_covariance for img in problem.images], list(passes), rho)
    problem = dataclasses.replace(problem, parameter_correlation=joint)
    frame, geodetic = problem.frame, problem.frame.to_crs(truth.points, GEODETIC)
    first = solve_bundle(problem)
    reported = [first.relative_accuracy(j, k) for j, k in PAIRS]
    point_cov = first.point_covariances()
    true_d = [float(np.linalg.norm(np.diff(frame.to_ecef(truth.points[[j, k]]), axis=0))) for j, k in PAIRS]
    true_h = [geodetic[k, 2] - geodetic[j, 2] for j, k in PAIRS]
    dense = joint.dense()
    rng = np.random.default_rng(seed)
    z_d, z_h = np.empty((trials, len(PAIRS))), np.empty((trials, len(PAIRS)))
    for t in range(trials):
        bias = rng.multivariate_normal(np.zeros(len(dense)), dense).reshape(len(problem.images), -1)
        measurements = np.empty_like(problem.measurements)
        for i, img in enumerate(problem.images):
            rows = np.flatnonzero(problem.image_index == i)
            noise = rng.multivariate_normal(np.zeros(2), problem.measurement_covariances[rows[0]], len(rows))
            measurements[rows] = img.rpc.ground_to_image(geodetic[problem.point_index[rows]]) + bias[i] + noise
        trial = solve_bundle(dataclasses.replace(problem, measurements=measurements, initial_points=truth.points))
        for p, (j, k) in enumerate(PAIRS):
            a = trial.relative_accuracy(j, k)
            z_d[t, p] = (a.distance - true_d[p]) / reported[p].distance_sigma
            z_h[t, p] = (a.height_difference - true_h[p]) / reported[p].height_difference_sigma
        if progress is not None:
            progress(t + 1, trials, "trials")
    return RelativeMonteCarlo(
        z_d, z_h, np.array([r.distance_sigma for r in reported]), np.array([r.height_difference_sigma for r in reported]),
        np.array([r.independent_distance_sigma for r in reported]),
        np.array([r.independent_height_difference_sigma for r in reported]),
        float(np.median(np.sqrt(np.trace(point_cov[:, :2, :2], axis1=1, axis2=2) / 2))),
    )


def main(argv: list[str] | None = None) -> None:
    from gtsam_mig.plumbing.progress import ProgressBar

    trials = int((argv if argv is not None else sys.argv[1:] or ["400"])[0])
    result = relative_monte_carlo(trials, progress=ProgressBar())
    n = 2 * result.distance_z.size
    print(f"\n{trials} trials x {len(PAIRS)} pairs, rho 0.8 in two passes of three images, no control; "
          f"median horizontal point sigma {result.point_sigma:.2f} m")
    print(f"coverage of the 90% intervals {result.coverage():.3f} (+- {3 * np.sqrt(0.09 / n):.3f} at 3 sigma, "
          f"{n} errors); RMS normalised error {result.rms():.3f}")
    print("| pair | distance sigma (m) | independent (m) | ratio | dh sigma (m) | independent (m) | ratio |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for p, (j, k) in enumerate(PAIRS):
        print(f"| {j}-{k} | {result.distance_sigma[p]:.3f} | {result.independent_distance_sigma[p]:.3f} | "
              f"{result.independent_distance_sigma[p] / result.distance_sigma[p]:.1f}x | {result.height_sigma[p]:.3f} | "
              f"{result.independent_height_sigma[p]:.3f} | {result.independent_height_sigma[p] / result.height_sigma[p]:.1f}x |")


if __name__ == "__main__":
    main()
