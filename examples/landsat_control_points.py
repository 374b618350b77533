"""Correct a Landsat-5 MSS scene from a handful of ground control points.

The script simulates what an operator has (the measurements are SIMULATED): a WRS-2 scene (San
Francisco Bay, path 44 row 34), unknown spacecraft attitude and position errors drawn from
Levine's Table 2, and N control points on terrain up to 1500 m high, each imaged through the ray /
ellipsoid intersection with those errors and shown in the h = 0 systematically corrected image
with 20 m measurement errors, one of them a blunder. It writes them as a control-point file
(:mod:`gtsam_mig.io.control_points`) with each point's sigmas, so that ``gtsam-mig landsat-filter
DIR/control_points.csv`` with its defaults finds what this script does; reads it back and runs
the MSS control-point filter:
automatic selection of the deviations to estimate, the GTSAM solve with the points' heights,
outlier rejection, the global test, and the predicted 90% errors per pixel and at the worst pixel,
against the residual actually left over the frame.

    python examples/landsat_control_points.py --points 8 [--out DIR]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from gtsam_mig.experiments.levine1981 import random_layout
from gtsam_mig.io.control_points import ControlPointTable, read_control_points, write_control_points, write_residuals
from gtsam_mig.landsat.filter import ControlPointFilter
from gtsam_mig.landsat.mss import DEVIATIONS, TABLE2_DEVIATIONS, UNITS, MSSGeometry
from gtsam_mig.landsat.report import scene_report
from gtsam_mig.landsat.som import SceneFrame


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=8, help="number of control points (default 8)")
    parser.add_argument("--sigma", type=float, default=20.0, help="cross-track measurement sigma, m (along-track: 1.2x)")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--out", type=Path, help="folder for the CP file and residual CSV (default: a temporary one)")
    parser.add_argument("--quick", action="store_true", help="the default run (it takes a second or two)")
    args = parser.parse_args(argv)

    scene = SceneFrame(lsat=5, path=44, row=34)
    geometry = MSSGeometry(scene)
    lon, lat = scene.centre_lonlat
    print(f"Landsat-5 WRS-2 44/34, centre {lat:.3f} N {lon:.3f} E, {geometry.duration:.1f} s of flight (simulated CPs)")

    rng = np.random.default_rng(args.seed)
    truth = rng.normal(0.0, [TABLE2_DEVIATIONS[d] for d in DEVIATIONS])
    sigmas = np.array([args.sigma, 1.2 * args.sigma])
    reference = random_layout(geometry, args.points, rng, 40e3)
    heights = rng.uniform(0.0, 1500.0, args.points)
    t, theta = geometry.time_and_angle(reference, heights, truth)  # where the real spacecraft saw them
    image = geometry.image(t, theta) + rng.normal(0.0, sigmas, size=(args.points, 2))
    image[0] += [120.0, -90.0]  # a blunder
    # each CP's own sigmas go into the file, so `gtsam-mig landsat-filter control_points.csv` with its
    # default sigmas (10/12 m, for CPs without their own) weighs these 20/24 m measurements as they are
    table = ControlPointTable([f"CP{k}" for k in range(args.points)], image, scene.from_local(reference), heights,
                              np.tile(sigmas, (args.points, 1)), {"lsat": 5, "path": 44, "row": 34})

    with tempfile.TemporaryDirectory() as scratch:
        out = args.out or Path(scratch)
        out.mkdir(parents=True, exist_ok=True)
        cp_file = write_control_points(out / "control_points.csv", table, "simulated by examples/landsat_control_points.py")
        points = read_control_points(cp_file).control_points(scene)
        filt = ControlPointFilter(geometry, *sigmas, estimate="auto")  # sec V with exact 90% quantiles
        result = filt.fit_rejecting_outliers(points)
        write_residuals(out / "residuals.csv", result)
        print(f"read {len(points)} control points from {cp_file.name} (heights {heights.min():.0f}-{heights.max():.0f} m)")

    solution = result.solution
    print(f"automatic selection (sec V): estimate {', '.join(solution.names)}")
    for reason in solution.selection.reasons:
        print(f"  {reason}")
    print(f"rejected as outliers (chi-square 99%): {[cp.name for cp in result.rejected] or 'none'}")
    for name, value, sd in zip(solution.names, solution.alpha, solution.standard_deviations):
        print(f"  {name:>3} = {value:9.1f} +/- {sd:6.1f} {UNITS[name]}   (true {truth[DEVIATIONS.index(name)]:8.1f})")
    print("  (P and R are the paper's fictitious deviations: they also absorb the AT and CT offsets, sec II)")
    test = solution.global_test()
    rv = test.reference_variance
    print(f"global test: sigma0^2 = {rv.value:.2f} with {rv.dof} degrees of freedom, p = {rv.p_value:.2f} "
          f"({'passed' if test.passed else 'rejected'})")

    report = scene_report(solution)
    print(f"predicted 90% errors, rates included: {report.scene90['dist']:.1f} m over 90% of pixels, "
          f"{report.worst90['dist']:.1f} m at the worst pixel (CT {report.worst90['ct']:.1f}, AT {report.worst90['at']:.1f})")
    grid = geometry.grid(15)
    actual = geometry.partials(grid) @ truth - solution.correction(grid)  # the rates are zero in this simulation
    distance = np.linalg.norm(actual, axis=1)
    print(f"actual residual over a 15 x 15 grid: 90% of pixels {np.quantile(distance, 0.9):.1f} m, "
          f"worst pixel {distance.max():.1f} m")


if __name__ == "__main__":
    main()
