"""Locate a ground point from many WorldView-1 images and report its accuracy.

Start here. The script takes n images of the authors' real 1000-image WorldView-1 testbed
(shipped with gtsam-mig), runs Multi-Image Geopositioning in one call, prints the point with
its covariance, CE90/LE90 and reference variance, and then does the same MIG by hand in a
GTSAM graph of your own -- the way to add these factors to a larger bundle adjustment.

    python examples/locate_reference_point.py --images 100
"""

from __future__ import annotations

import argparse

import gtsam
import numpy as np

from gtsam_mig.cli.locate import format_result
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.factors import batched_projection_factor
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.io import datasets


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=int, default=1000, help="how many images, a multiple of 10 (default 1000)")
    parser.add_argument("--quick", action="store_true", help="10 images only (for the test suite)")
    args = parser.parse_args(argv)
    n = 10 if args.quick else args.images

    testbed = datasets.reference_testbed()
    observations = testbed.observations(datasets.balanced_subset(n))

    # 1. One call: solve, marginal covariance, accuracy figures.
    result = geoposition(observations)
    print(format_result(result, truth=datasets.REFERENCE_TRUTH))

    # 2. The same MIG in your own graph: a ground point in a local ENU frame, one batched factor.
    frame = LocalFrame.at(result.initial_point, testbed.crs)
    key = gtsam.symbol("l", 7)  # any key of yours
    graph = gtsam.NonlinearFactorGraph()
    graph.add(batched_projection_factor(observations, frame, key))
    values = gtsam.Values()
    values.insertPoint3(key, np.zeros(3))
    solution = gtsam.LevenbergMarquardtOptimizer(graph, values, gtsam.LevenbergMarquardtParams()).optimize()
    point = frame.to_crs(solution.atPoint3(key), testbed.crs)
    covariance = gtsam.Marginals(graph, solution).marginalCovariance(key)
    sigmas = np.sqrt(np.diag(covariance))
    print(
        "\nby hand in a user graph: " + " ".join(f"{v:.4f}" for v in point)
        + ", sigma E N U " + " ".join(f"{v:.4f}" for v in sigmas)
        + f" m (differs from the one-call result by {np.linalg.norm(point - result.point):.1e} m)"
    )


if __name__ == "__main__":
    main()
