"""Geoposition a point on Mars and report it in Mars coordinates (geodetic, planetocentric, GeoJSON).

A synthetic, CTX-like scene over Syrtis Major (73.9 E, 18.3 N, 2 km below the Mars ellipsoid
3396.19 / 3376.2 km): three pushbroom-like views at ~300 km, two of them 0.4 degrees apart and a
third 19 degrees off (the geometry of the P15 / P17 / G21 CTX images in
../shared/data/planetary/ctx_syrtis). Each image is a linearized sensor model in Mars geodetic
coordinates (longitude east, planetographic latitude, ellipsoidal height) with 0.3 px measurement
noise and a 2 px pointing prior (the measurements are exact, so the reference variance is 0). MIG
runs in a local East-North-Up frame *on Mars*; the same geometry placed on Earth gives the same
ENU covariance, CE90 and LE90, and asking for an Earth CRS is refused.

    python examples/mars_geoposition.py [--out DIR]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from gtsam_mig.cli.locate import format_result
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.geodesy.bodies import WGS84, Body, body_from_radii
from gtsam_mig.geodesy.frames import LocalFrame
from gtsam_mig.geometry.observations import ImageObservation
from gtsam_mig.io.reports import POINT_HEADER, point_rows, write_points_geojson
from gtsam_mig.plumbing.errors import InputError
from gtsam_mig.sensors.linearized import LinearizedSensorModel

FOCAL_PX = 50418.0  # CTX: 352.93 mm focal length / 7 um pixels
SIGMA_PX = 0.3
POINTING_SIGMA_PX = 2.0
#: (name, azimuth, zenith in degrees, range in m) of each view, seen from the ground point.
VIEWS = [("P15-like", 0.0, 1.0, 290e3), ("P17-like", 0.0, 1.4, 290e3), ("G21-like", 100.0, 19.0, 310e3)]


def ground_partials_enu(azimuth: float, zenith: float, distance: float) -> np.ndarray:
    """B (2x3, pixels per metre E, N, U) of a perspective camera looking at the point from there."""
    az, ze = np.radians(azimuth), np.radians(zenith)
    position = distance * np.array([np.sin(ze) * np.sin(az), np.sin(ze) * np.cos(az), np.cos(ze)])
    z = -position / np.linalg.norm(position)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    axes = np.array([x, np.cross(z, x), z])
    u = axes @ -position
    return FOCAL_PX / u[2] * np.array([[1.0, 0.0, -u[0] / u[2]], [0.0, 1.0, -u[1] / u[2]]]) @ axes


def observations_on(body: Body, lonlath: np.ndarray, views=VIEWS) -> list[ImageObservation]:
    """The views as linearized sensors in `body`'s geodetic CRS, measuring the point exactly."""
    frame = LocalFrame.at(lonlath, body.geodetic)
    enu_per_geodetic = np.linalg.inv(frame.jacobian_to_crs(np.zeros(3), body.geodetic))
    out = []
    for name, azimuth, zenith, distance in views:
        b = ground_partials_enu(azimuth, zenith, distance) @ enu_per_geodetic  # pixels per (deg, deg, m)
        sensor = LinearizedSensorModel(
            [2500.0, 26000.0], lonlath, b, np.eye(2), POINTING_SIGMA_PX**2 * np.eye(2), body.geodetic
        )
        out.append(ImageObservation(sensor, np.array([2500.0, 26000.0]), SIGMA_PX**2 * np.eye(2), name))
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, help="folder for point.geojson (default: a temporary folder)")
    parser.add_argument("--quick", action="store_true", help="(the script is quick anyway; for the test suite)")
    args = parser.parse_args(argv)

    mars = body_from_radii(3396190.0, 3376200.0)  # the radii of a CSM ISD: the IAU 2015 Mars
    point = np.array([73.9, 18.3, -2000.0])
    observations = observations_on(mars, point)
    result = geoposition(observations)
    print(f"body                    {result.body!r}")
    print(format_result(result))
    lon, lat, radius = result.point_planetocentric
    print(f"planetocentric (ISIS)   {lon:.9f} E  {lat:.9f} deg  radius {radius:.3f} m")

    stereo = geoposition(observations[:2])
    print(f"\nthe two views 0.4 deg apart alone: CE90 {stereo.ce90:.2f} m, LE90 {stereo.le90:.2f} m (weak height)")
    earth = geoposition(observations_on(WGS84, np.array([-117.4, 35.9, 1700.0])))
    print(
        f"the same geometry on Earth:        CE90 {earth.ce90:.4f} m, LE90 {earth.le90:.4f} m "
        f"(Mars: {result.ce90:.4f}, {result.le90:.4f}; largest ENU covariance difference "
        f"{np.abs(earth.covariance_enu - result.covariance_enu).max():.1e} m^2)"
    )
    try:
        geoposition(observations, crs="EPSG:4979")
    except InputError as error:
        print(f"asking for WGS84 output is refused: {str(error)[:90]}...")

    out = args.out or Path(tempfile.mkdtemp())
    out.mkdir(parents=True, exist_ok=True)
    covariance = result.covariance_enu[None]
    rows = point_rows(
        ["syrtis"],
        ["mig"],
        result.point_geodetic[None],
        covariance,
        [result.ce90],
        [result.le90],
        [result.n_images],
        [float(np.sqrt(np.mean(result.residuals**2)))],
        [1],
    )
    path = write_points_geojson(out / "point.geojson", result.frame, np.zeros((1, 3)), POINT_HEADER, rows, covariance)
    print(f"GeoJSON with the Mars CRS as its 'crs' member and the 90% ellipse: {path}")


if __name__ == "__main__":
    main()
