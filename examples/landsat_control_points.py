"""Correct a Landsat-5 MSS scene from a handful of ground control points.

The script simulates what an operator has: a WRS-2 scene (San Francisco Bay, path 44 row 34),
unknown spacecraft attitude and position errors drawn from Levine's Table 2, and N control points
whose displacements (image minus map, in local SOM metres) carry 20 m measurement errors, one of
them a blunder. It then runs the MSS control-point filter: automatic selection of the deviations
to estimate, the GTSAM solve, outlier rejection, and the residual error left over the frame.

    python examples/landsat_control_points.py --points 8
"""

from __future__ import annotations

import argparse

import numpy as np

from gtsam_mig.landsat.filter import ControlPoint, ControlPointFilter
from gtsam_mig.landsat.maximal import CORNER_DEVIATIONS, DistanceError, corner_partials, error_covariance, maximal_errors
from gtsam_mig.landsat.mss import DEVIATIONS, TABLE2_DEVIATIONS, UNITS, MSSGeometry
from gtsam_mig.landsat.som import SceneFrame
from gtsam_mig.landsat.tables import random_layout


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--points", type=int, default=8, help="number of control points (default 8)")
    parser.add_argument("--sigma", type=float, default=20.0, help="cross-track measurement sigma, m (along-track: 1.2x)")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--quick", action="store_true", help="the default run (it takes a second)")
    args = parser.parse_args(argv)

    geometry = MSSGeometry(SceneFrame(lsat=5, path=44, row=34))
    lon, lat = geometry.scene.centre_lonlat
    print(f"Landsat-5 WRS-2 44/34, centre {lat:.3f} N {lon:.3f} E, {geometry.duration:.1f} s of flight")

    rng = np.random.default_rng(args.seed)
    truth = rng.normal(0.0, [TABLE2_DEVIATIONS[d] for d in DEVIATIONS])
    sigmas = np.array([args.sigma, 1.2 * args.sigma])
    locations = random_layout(geometry, args.points, rng, 40e3)
    displacements = geometry.partials(locations) @ truth + rng.normal(0.0, sigmas, size=(args.points, 2))
    displacements[0] += [120.0, -90.0]  # a blunder
    points = [ControlPoint(p, d, f"CP{k}") for k, (p, d) in enumerate(zip(locations, displacements))]

    truth4 = np.array([TABLE2_DEVIATIONS[d] for d in CORNER_DEVIATIONS])
    corners = corner_partials(geometry)
    filt = ControlPointFilter(geometry, *sigmas, estimate="auto")  # sec V, exact 90% quantiles
    result = filt.fit_rejecting_outliers(points)
    solution = result.solution
    print(f"automatic selection (sec V): estimate {', '.join(solution.names)}")
    for reason in solution.selection.reasons:
        print(f"  {reason}")
    print(f"rejected as outliers (chi-square 99%): {[cp.name for cp in result.rejected] or 'none'}")
    for name, value, sd in zip(solution.names, solution.alpha, solution.standard_deviations):
        print(f"  {name:>3} = {value:9.1f} +/- {sd:6.1f} {UNITS[name]}")
    rv = solution.reference_variance
    print(f"global test: sigma0^2 = {rv.value:.2f} with {rv.dof} degrees of freedom, p = {rv.p_value:.2f}")

    kept = [cp for cp in points if cp not in result.rejected]
    cov = error_covariance(geometry.partials(np.array([cp.location for cp in kept]), CORNER_DEVIATIONS), sigmas,
                           [d in solution.names for d in CORNER_DEVIATIONS], truth4)
    g1, g2 = maximal_errors(cov, corners)
    print(f"predicted 90% maximal errors: cross-track {g1.quantile(0.9):.1f} m, along-track {g2.quantile(0.9):.1f} m, "
          f"distance {DistanceError(g1, g2).quantile(0.9):.1f} m")
    grid = geometry.grid(15)
    actual = geometry.partials(grid) @ truth - solution.correction(grid)
    print(f"actual residual over a 15 x 15 grid: max |CT| {np.abs(actual[:, 0]).max():.1f} m, "
          f"max |AT| {np.abs(actual[:, 1]).max():.1f} m, 90% distance {np.quantile(np.linalg.norm(actual, axis=1), 0.9):.1f} m")


if __name__ == "__main__":
    main()
