"""The coarse-DEM plausibility test: its variance against sampling, and the blunders along the
epipolar line it finds on the Pleiades crops that no residual shows."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from gtsam_mig.estimation.dem_plausibility import dem_plausibility
from gtsam_mig.geodesy.frames import GEODETIC, LocalFrame
from gtsam_mig.geometry.dem import DEM

TRIPLET = Path(__file__).parent / "data" / "pleiades" / "triplet"


def _plane_dem(frame):
    """A 0.3-slope plane (East) on a 10 m grid, in a projected CRS around the frame's origin."""
    from pyproj import CRS

    lon, lat, _ = frame.to_geodetic(np.zeros(3))
    crs = CRS.from_proj4(f"+proj=tmerc +lon_0={lon} +lat_0={lat} +ellps=WGS84 +units=m")
    x = np.arange(-500.0, 500.0, 10.0)
    heights = np.tile(100.0 + 0.3 * (x + 5.0), (len(x), 1))  # posts at pixel centres
    transform = np.array([-500.0, 10.0, 0.0, 500.0, 0.0, -10.0])
    return DEM(heights, transform, crs, sigma=2.0, horizontal_sigma=3.0, offset_sigma=1.5)


def test_the_combined_variance_is_that_of_sampled_points_and_dem_errors():
    frame = LocalFrame.at([5.4, 43.26, 100.0], GEODETIC)
    dem = _plane_dem(frame)
    covariance = np.array([[4.0, 1.0, 0.5], [1.0, 2.0, -0.3], [0.5, -0.3, 9.0]])
    test = dem_plausibility(dem, frame, np.zeros((1, 3)), covariance[None], alpha=0.01)
    rng = np.random.default_rng(2)
    n = 40000
    x = rng.multivariate_normal(np.zeros(3), covariance, n)
    shift = rng.normal(0.0, 3.0, (n, 2))  # the DEM's registration moves its surface under the point
    lonlat = frame.to_crs(np.column_stack([x[:, :2] - shift, np.zeros(n)]), GEODETIC)[:, :2]
    surface = dem.height_at(lonlat) + rng.normal(0, 2.0, n) + rng.normal(0, 1.5, n)
    height = frame.to_crs(x, GEODETIC)[:, 2]
    sampled = np.std(height - surface)
    assert test.sigma[0] == pytest.approx(sampled, rel=0.02)


def test_a_blunder_along_the_epipolar_line_is_found_by_the_coarse_dem(tmp_path, capsys):
    """Move one view of ten 2-view tie points so that the point slides 150 m up the other view's
    ray: no residual sees it (zero redundancy across it), the s2p DSM as coarse DEM does (the
    triplet's 2-view heights have sigma_u ~25 m, so with a 10 m DEM sigma 150 m is z ~5.5; 80 m,
    z ~3, would pass at alpha 0.001)."""
    pytest.importorskip("rasterio")
    pytest.importorskip("cv2")
    from gtsam_mig.cli import main
    from gtsam_mig.geometry.tiepoints import TiePoints
    from gtsam_mig.imagery.matching import match_images
    from gtsam_mig.io.geotiff import open_geotiff
    from gtsam_mig.io.images import load_images
    from gtsam_mig.io.tiepoints import write_tiepoints

    paths = [TRIPLET / f"img_0{k}.tif" for k in (1, 2, 3)]
    images = {im.image_id: im for im in load_images(paths)}
    ties, _ = match_images([open_geotiff(p) for p in paths], (100.0, 300.0), epipolar_threshold=3.0)
    views = np.bincount(ties.point_index)
    pixels = ties.pixels.copy()
    dsm = DEM.open(TRIPLET / "s2p_dsm.tif", sigma=1.0)
    twice = []
    for j in np.flatnonzero(views == 2):
        a, b = np.flatnonzero(ties.point_index == j)
        ray = images[ties.image_ids[ties.image_index[a]]].rpc
        surface = 200.0
        for _ in range(5):  # where the ray meets the DSM (fixed point of h -> D(ray(h)))
            if np.isfinite(surface):
                surface = dsm.height_at(ray.image_to_ground(pixels[a], surface)[None, :2])[0]
        if not np.isfinite(surface):
            continue
        lifted = ray.image_to_ground(pixels[a], surface + 150.0)
        if not np.isfinite(dsm.height_at(lifted[None, :2])[0]):
            continue  # over a hole of the DSM the test cannot see the point
        pixels[b] = images[ties.image_ids[ties.image_index[b]]].rpc.ground_to_image(lifted)
        twice.append(j)
        if len(twice) == 10:
            break
    moved = TiePoints(ties.point_ids, ties.image_ids, ties.point_index, ties.image_index, pixels, ties.sigmas)
    ties_file = write_tiepoints(tmp_path / "ties.csv", moved)
    argv = ["bundle", *map(str, paths), "--ties", str(ties_file), "--assumed-bias-m", "4", "--assumed-rand-m", "0.3",
            "--json", "--loss", "none"]
    assert main([*argv, "--out", str(tmp_path / "plain")]) == 0
    plain = json.loads(capsys.readouterr().out)
    assert main([*argv, "--out", str(tmp_path / "gated"), "--coarse-dem", str(TRIPLET / "s2p_dsm.tif"),
                 "--coarse-dem-sigma", "10"]) == 0
    gated = json.loads(capsys.readouterr().out)
    ids = {ties.point_ids[j] for j in twice}
    import csv

    def inliers(folder):
        return {r["point_id"] for r in csv.DictReader((tmp_path / folder / "points.csv").open()) if r["inlier"] == "1"}

    assert ids <= inliers("plain")  # no residual test can see them
    assert not ids & inliers("gated")
    assert gated["coarse_dem"]["implausible_tie_points"] >= len(ids)
    # the clean points that agree with the DSM are not flagged: few beyond the ten
    assert gated["coarse_dem"]["implausible_tie_points"] <= len(ids) + 0.01 * gated["coarse_dem"]["tested_tie_points"]
    assert plain["inlier_tie_points"] - gated["inlier_tie_points"] == gated["coarse_dem"]["implausible_tie_points"]


def test_the_dem_narrows_each_keypoints_epipolar_search():
    """dem_search_heights brackets where each ray meets the DSM (against a 0.25 m sweep of the ray),
    and matching with it keeps only tie points whose triangulated height lies in the band."""
    pytest.importorskip("rasterio")
    pytest.importorskip("cv2")
    from gtsam_mig.imagery.matching import dem_search_heights, match_images, triangulate_tracks
    from gtsam_mig.io.geotiff import open_geotiff

    paths = [TRIPLET / f"img_0{k}.tif" for k in (1, 2, 3)]
    images = [open_geotiff(p) for p in paths]
    dsm = DEM.open(TRIPLET / "s2p_dsm.tif", sigma=5.0)
    pixels = np.array([[60.0, 80.0], [150.0, 150.0], [250.0, 100.0], [300.0, 280.0]])
    bounds = dem_search_heights(images[0].rpc, pixels, dsm, (0.0, 700.0), k=3.0)
    checked = 0
    for pixel, (low, high) in zip(pixels, bounds):
        sweep = np.arange(low - 20.0, high + 20.0, 0.25)  # the crossing must lie inside the band: look around it
        above = np.array([h - dsm.height_at(images[0].rpc.image_to_ground(pixel, h)[None, :2])[0] for h in sweep])
        crossing = np.flatnonzero((above[:-1] <= 0) & (above[1:] > 0))
        if not len(crossing):
            continue
        checked += 1
        surface = sweep[crossing[-1]]
        assert high - low == pytest.approx(30.0, abs=1e-6) and low < surface < high
    assert checked >= 2
    ties, _ = match_images(images, (0.0, 700.0), epipolar_threshold=3.0, search_dem=dsm, search_k=3.0)
    heights = triangulate_tracks(ties, [im.rpc for im in images], (0.0, 700.0)).points_lonlath
    off = heights[:, 2] - dsm.height_at(heights[:, :2])
    assert np.all(np.abs(off[np.isfinite(off)]) <= 15.0 + 1e-6)


def test_a_common_offset_of_the_coarse_dem_is_estimated_not_taken_for_blunders():
    """Points on a surface 17 m below the DEM (SRTM over the triplet sits so above the s2p DSM):
    tested as given most fail; with the offset estimated (a median) none does, and a 150 m blunder
    among them still does."""
    frame = LocalFrame.at([5.4, 43.26, 100.0], GEODETIC)
    dem = _plane_dem(frame)
    rng = np.random.default_rng(4)
    enu = np.column_stack([rng.uniform(-300, 300, (200, 2)), np.zeros(200)])
    lonlat = frame.to_crs(enu, GEODETIC)[:, :2]
    surface = np.column_stack([lonlat, dem.height_at(lonlat) - 17.0 + rng.normal(0, 2.0, 200)])
    points = frame.from_crs(surface, GEODETIC)
    points[7, 2] += 150.0
    covariances = np.tile(np.diag([1.0, 1.0, 4.0]), (200, 1, 1))
    as_given = dem_plausibility(dem, frame, points, covariances, alpha=0.01)
    assert as_given.implausible.sum() > 150
    estimated = dem_plausibility(dem, frame, points, covariances, alpha=0.01, estimate_offset=True)
    assert estimated.offset == pytest.approx(-17.0, abs=0.5)
    assert np.flatnonzero(estimated.implausible).tolist() == [7]
