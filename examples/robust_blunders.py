"""A blundered image among real ones: plain MIG, robust MIG with data snooping, and GNC in your own graph.

The ten real WorldView-1 images of the reference testbed (the authors' 10-image log); the
blunder -- 60 px added to one image's measurement -- is simulated. Plain MIG is pulled by it
and only its reference variance says so; ``geoposition_robust`` names the image, reports the
global test before and after, and gives the covariance of the plain fit of the inliers.
Then the same blunder in a graph with your own key: per-image robust factors, and GTSAM's GNC
on ``build_graph``'s 'linearized' form.

    python examples/robust_blunders.py [--quick]
"""

from __future__ import annotations

import argparse

import gtsam
import numpy as np
from scipy import stats

from gtsam_mig.estimation.mig import build_graph, geoposition
from gtsam_mig.estimation.robust import geoposition_robust
from gtsam_mig.experiments.blunders import with_blunders
from gtsam_mig.factors import projection_factor
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.observations import ObservationSet
from gtsam_mig.io import datasets


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="(the example is already fast)")
    parser.parse_args()

    log = datasets.reference_log10()
    clean = log.observations()
    blundered = with_blunders(clean, [3], np.array([60.0]), np.random.default_rng(0))
    reference = geoposition(clean)
    inverse = np.linalg.inv(reference.covariance_enu)

    def sigmas(point: np.ndarray, enu: bool = False) -> float:
        d = point if enu else reference.frame.from_crs(point, reference.crs)
        return float(np.sqrt(d @ inverse @ d))

    plain = geoposition(blundered)
    robust = geoposition_robust(blundered)
    print(f"blunder: 60 px on image {blundered[3].image_id} (simulated)")
    print(f"plain MIG     {sigmas(plain.point):6.2f} sigma from the clean MIG, reference variance "
          f"{plain.reference_variance.value:.2f} (p = {plain.reference_variance.p_value:.1e})")
    print(f"robust MIG    {sigmas(robust.result.point):6.2f} sigma, reference variance "
          f"{robust.result.reference_variance.value:.2f} (p = {robust.result.reference_variance.p_value:.2f}), "
          f"CE90 {robust.result.ce90:.2f} m, LE90 {robust.result.le90:.2f} m")
    print(f"{'image':<24}{'statistic':>10}{'p-value':>10}{'redundancy':>11}{'weight':>8}  inlier")
    for row in robust.images:
        print(f"{row.image_id:<24}{row.statistic:10.2f}{row.p_value:10.1e}{row.redundancy:11.3f}"
              f"{row.robust_weight:8.3f}  {row.inlier}")

    # Your own graph, your own key.
    key = gtsam.symbol("x", 7)
    frame = LocalFrame.at(reference.point, reference.crs)
    start = gtsam.Values()
    start.insertPoint3(key, np.array([5.0, -5.0, 10.0]))
    graph = gtsam.NonlinearFactorGraph()
    for observation in blundered:
        graph.add(projection_factor(observation, frame, key, loss="cauchy"))
    cauchy = gtsam.LevenbergMarquardtOptimizer(graph, start).optimize().atPoint3(key)
    print(f"user graph, Cauchy factors: {sigmas(cauchy, enu=True):.2f} sigma from the clean MIG")
    linearized, _ = build_graph(ObservationSet(blundered), frame, key, "linearized")
    params = gtsam.GncLMParams()
    params.setLossType(gtsam.GncLossType.TLS)
    gnc = gtsam.GncLMOptimizer(linearized, start, params)
    gnc.setInlierCostThresholds(0.5 * stats.chi2.isf(0.001, 2))  # two degrees of freedom per image
    point = gnc.optimize().atPoint3(key)
    weights = np.asarray(gnc.getWeights())
    print(f"GNC (TLS): {sigmas(point, enu=True):.2f} sigma; images with weight 0: "
          f"{[blundered[i].image_id for i in np.flatnonzero(weights < 0.5)]}")


if __name__ == "__main__":
    main()
