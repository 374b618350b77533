"""Real tie points on the Pleiades-1A triplet over Marseille: matching, bundle adjustment, MIG, the s2p DSM.

Every measurement here is real: keypoints matched between the three images by the package
(RPC-guided SIFT), not projected truth. The script

1. matches the images (GeoTIFFs with their RPCs in the tags) into 2- and 3-view tie points;
2. shows the relative pointing error the RPCs carry: the mean reprojection residual per image
   of the rays intersected with the RPCs as given;
3. bundle-adjusts an image-space bias per image (robustly, rejecting blunders) and shows the
   residuals after;
4. prints a few tie points with their CE90/LE90 from the adjustment's marginals, and compares
   the heights of all of them with the s2p DSM (another program's product, not truth).

The Pleiades DIMAP files give no accuracy (their ERR_BIAS fields are fit residuals), so an
assumed 4 m bias / 0.3 m random per axis (Airbus' 8.5 m CE90 specification) is used and said.

    python examples/pleiades_triplet.py [--images DIR]   # DIR with img_01.tif .. img_03.tif (+ s2p_dsm.tif)

Without --images it runs on the 320 x 320 crops shipped in tests/data/pleiades/triplet.
"""

from __future__ import annotations

import argparse
import importlib.util
import warnings
from pathlib import Path

import numpy as np

from gtsam_mig.geometry.dem import DEM
from gtsam_mig.imagery.matching import match_images
from gtsam_mig.imagery.rpc_bundle import adjust, build_problem
from gtsam_mig.io.geotiff import open_geotiff
from gtsam_mig.io.images import load_images
from gtsam_mig.sensors.rpc_error import AssumedAccuracyWarning

ASSUMED_BIAS_M = 4.0  # 8.5 m CE90 (Pleiades primary geolocation specification) / 2.146
ASSUMED_RAND_M = 0.3
MATCHING_SIGMA_PX = 0.3
HEIGHTS = (0.0, 700.0)  # Marseille's ground, ellipsoidal (m): the epipolar search range
CROPS = Path(__file__).resolve().parent.parent / "tests" / "data" / "pleiades" / "triplet"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--images", type=Path, default=CROPS, help="folder with img_01.tif .. img_03.tif")
    parser.add_argument("--points", type=int, default=5, help="tie points to print (default 5)")
    parser.add_argument("--quick", action="store_true", help="the shipped crops, 800 keypoints per image, 3 points")
    args = parser.parse_args(argv)
    if importlib.util.find_spec("cv2") is None or importlib.util.find_spec("rasterio") is None:
        print("this example reads GeoTIFFs and matches keypoints: pip install gtsam-mig[match]")
        return
    folder = CROPS if args.quick else args.images
    n_points = 3 if args.quick else args.points

    paths = [folder / f"img_0{k}.tif" for k in (1, 2, 3)]
    ties, report = match_images([open_geotiff(p) for p in paths], HEIGHTS, epipolar_threshold=3.0,
                                max_features=800 if args.quick else 5000)
    print(f"matched {folder}:\n{report.summary()}\n")

    images = load_images(paths)
    with warnings.catch_warnings(record=True) as assumed:
        warnings.simplefilter("always", AssumedAccuracyWarning)
        setup = build_problem(images, ties, pixel_sigma=MATCHING_SIGMA_PX, assumed_bias_m=ASSUMED_BIAS_M, assumed_rand_m=ASSUMED_RAND_M)
    print(f"{len(assumed)} accuracy assumptions: {setup.models[0].error_source}")
    dsm_path = folder / "s2p_dsm.tif"
    dsm = DEM.open(dsm_path, sigma=1.0) if dsm_path.exists() else None
    result = adjust(setup, compare_dem=dsm)  # robust: real matches hold blunders
    rejected = int((~result.inlier & ~setup.dem_rows).sum())
    print(f"bundle adjustment ({result.estimator}): {rejected} of {setup.problem.n_observations} observations rejected, "
          f"reference variance {result.reference_variance:.3f}, dof {result.dof}")
    print(f"{'image':<8} {'n':>5}  {'mean before (px)':>17}  {'RMS before':>13}  {'mean after':>15}  {'RMS after':>13}  {'bias (px)':>15}")
    for s in result.images:
        print(f"{s.image_id:<8} {s.inliers:>5}  {s.mean_before[0]:+8.3f} {s.mean_before[1]:+8.3f}  {s.rms_before[0]:6.3f} "
              f"{s.rms_before[1]:6.3f}  {s.mean_after[0]:+7.3f} {s.mean_after[1]:+7.3f}  {s.rms_after[0]:6.3f} "
              f"{s.rms_after[1]:6.3f}  {s.bias[0]:+7.3f} {s.bias[1]:+7.3f}")

    # a few three-view tie points as the adjustment located them (the marginals of the bundle)
    views = np.bincount(setup.problem.point_index, minlength=setup.problem.n_points)
    shown = 0
    for j in np.flatnonzero(views == 3):
        lon, lat, h = result.points_lonlath[j]
        surface = dsm.height_at([[lon, lat]])[0] if dsm is not None else np.nan
        if dsm is not None and not np.isfinite(surface):
            continue
        versus = f", s2p DSM {surface:.2f} m" if dsm is not None else ""
        print(f"tie point {setup.point_ids[j]}: {lat:.7f} N {lon:.7f} E {h:.2f} m, CE90 {result.ce90[j]:.2f} m, "
              f"LE90 {result.le90[j]:.2f} m, residual RMS {result.residual_rms[j]:.2f} px{versus}")
        shown += 1
        if shown == n_points:
            break
    if result.dem_difference is not None:
        d = result.dem_difference[np.isfinite(result.dem_difference)]
        median = np.median(d)
        print(f"adjusted tie-point heights - s2p DSM: median {median:+.3f} m, NMAD {1.4826 * np.median(np.abs(d - median)):.3f} m "
              f"over {len(d)} points")


if __name__ == "__main__":
    main()
