"""MIG and bundle adjustment on Mars with three real MRO CTX images and their ISIS control network.

Real data (tests/data/ctx_syrtis, SOURCE.txt): the usgscsm linescan ISDs of P15_006844_2009,
P17_007846_2007 and G21_026491_2001 over Syrtis Major, and the ISIS control network of 449
points / 930 measures that ties them (from USGS knoten). P15 and P17 look from almost the same
direction (~0.4 deg), so the 285 points only they see have weak heights; G21 adds ~19 deg.

1. MIG of control points from their measures alone, usgscsm's parameter covariance folded in.
2. Bundle adjustment of the three images: all 16 usgscsm parameters with usgscsm's prior, 0.5 px
   measurements, the a-priori points (on a DEM) as a height prior of 75 m (1 km horizontally),
   robust data snooping; residual RMS before and after, CE90/LE90 per view set, the adjusted
   network written back. For comparison the 6-parameter position + attitude bias adjustment, and
   the distance to the 2018 jigsaw points of the network (other cameras: not truth).

    python examples/mars_ctx_bundle.py [--out DIR] [--quick]

``--quick`` (the test suite's) locates 3 points by MIG instead of all 449 and skips the comparison.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.io.control_network_observations import read_network_images
from gtsam_mig.io.network_bundle import (
    PARAMETER_SETS,
    adjust_network,
    format_summary,
    locate_network_points,
    mig_summary,
    write_network_outputs,
)

DATA = Path(__file__).resolve().parent.parent / "tests" / "data" / "ctx_syrtis"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="output folder (default: a temporary folder)")
    parser.add_argument("--quick", action="store_true", help="MIG of 3 points only, no comparison (the test suite)")
    args = parser.parse_args(argv)

    images = read_network_images(DATA / "controlnet.net", sorted(DATA.glob("*.json")))
    labels = images.view_sets()
    print(
        f"{images.n_points} points, {len(images.image_index)} measures on {images.body.name}; images "
        f"{', '.join(images.names)}"
    )

    # 1. MIG of one point of each view set (GTSAM, ImageObservation), then of all (vectorised, the same estimates)
    print("\nMIG from the measures alone (0.5 px, usgscsm's C_p folded in):")
    for label in ("P15+P17+G21", "P15+G21", "P15+P17"):
        j = labels.index(label)
        result = geoposition(images.point_observations(j, 0.5), initial=images.apriori_points()[j])
        lon, lat, height = result.point_geodetic
        print(
            f"  {images.network.points[j].id:<36} {label:<12} {lon:.5f} E {lat:.5f} N {height:8.1f} m  "
            f"CE90 {result.ce90:7.1f} m  LE90 {result.le90:8.1f} m"
        )
    mig = None
    if not args.quick:
        started = time.perf_counter()
        mig = locate_network_points(images)
        print(f"  all {images.n_points} points in {time.perf_counter() - started:.1f} s:")
        for label, row in mig_summary(mig, images).items():
            print(
                f"    {label:<12} {row['located']:>4} located ({row['converged']} converged, the others "
                f"{1000 * row['max_remaining_correction_m']:.2f} mm from it)  median CE90 "
                f"{row['median_ce90_m']:.1f} m  LE90 {row['median_le90_m']:.1f} m"
            )

    # 2. The bundle adjustment
    print("\nBundle adjustment, all 16 usgscsm parameters with usgscsm's prior:")
    adjustment = adjust_network(images)
    out = args.out or Path(tempfile.mkdtemp())
    paths = write_network_outputs(adjustment, out, mig)
    print(format_summary(adjustment.summary()))
    print(f"written: {', '.join(str(p) for p in paths.values())}")
    if args.quick:
        return
    jigsaw = images.network.adjusted_points()
    distance = np.linalg.norm(adjustment.points_ecef() - jigsaw, axis=1)
    print(
        f"distance to the 2018 jigsaw points (other cameras, not truth): median {np.median(distance):.1f} m, "
        f"max {distance.max():.1f} m"
    )
    print("\nFor comparison, position + attitude biases only (6 parameters per image):")
    subset = adjust_network(images, active=PARAMETER_SETS["position-attitude"])
    print(format_summary(subset.summary()))
    worst = sorted(subset.parameter_table(), key=lambda r: -abs(r["prior_sigmas"]))[:3]
    print("  the corrections furthest from their prior (they stand in for the rates and focal length held at zero):")
    for row in worst:
        print(
            f"    {row['image'][:3]} {row['parameter']:<26} {row['value_m']:7.2f} m = {row['prior_sigmas']:5.2f} sigma"
        )


if __name__ == "__main__":
    main()
