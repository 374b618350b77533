"""The control-point file in and out, and ``gtsam-mig landsat-filter`` on a simulated scene whose
displacements come from the ray/ellipsoid intersection itself (terrain, a blunder)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from gtsam_mig.cli import main
from gtsam_mig.io.control_points import ControlPointTable, ImageGrid, read_control_points, write_control_points
from gtsam_mig.landsat.filter import ControlPointFilter
from gtsam_mig.landsat.mss import MSSGeometry
from gtsam_mig.landsat.som import SceneFrame
from gtsam_mig.plumbing.errors import FileFormatError

SCENE = {"lsat": 5, "path": 44, "row": 34}


@pytest.fixture(scope="module")
def geometry():
    return MSSGeometry(SceneFrame(**SCENE))


@pytest.fixture(scope="module")
def table(geometry):
    """Eight CPs up to 1500 m high, Table-2-sized deviations, 15/18 m errors, CP03 a blunder."""
    rng = np.random.default_rng(31)
    reference = np.array([[-80e3, -70e3], [75e3, -72e3], [-78e3, 71e3], [79e3, 74e3],
                          [0.0, 0.0], [-30e3, 40e3], [40e3, -20e3], [60e3, 30e3]])
    heights = rng.uniform(0.0, 1500.0, len(reference))
    delta = np.array([-200.0, 150.0, 80.0, 0.0, 0.0, 25.0])
    t, theta = geometry.time_and_angle(reference, heights, delta)
    image = geometry.image(t, theta) + rng.normal(0.0, [15.0, 18.0], size=(len(reference), 2))
    image[3] += [-120.0, 95.0]
    lonlat = geometry.scene.from_local(reference)
    sigmas = np.full((len(reference), 2), np.nan)
    sigmas[0] = [30.0, 30.0]
    return ControlPointTable([f"CP{k:02d}" for k in range(len(reference))], image, lonlat, heights, sigmas, SCENE)


def test_round_trips(table, geometry, tmp_path):
    back = read_control_points(write_control_points(tmp_path / "cp.csv", table))
    assert back.ids == table.ids and back.scene == SCENE and back.image is None
    for a, b in ((back.image_xy, table.image_xy), (back.lonlat, table.lonlat), (back.heights, table.heights), (back.sigmas, table.sigmas)):
        np.testing.assert_array_equal(a, b)
    grid = ImageGrid(57.0, 1491.5, 1623.5)
    pixels = read_control_points(write_control_points(tmp_path / "px.csv", ControlPointTable(
        table.ids, table.image_xy, table.lonlat, table.heights, table.sigmas, SCENE, grid)))
    np.testing.assert_allclose(pixels.image_xy, table.image_xy, atol=1e-6)
    assert pixels.image == grid and "line,sample" in (tmp_path / "px.csv").read_text()
    # the displacement the filter sees is image minus the reference through pyproj's SOM
    points = table.control_points(geometry.scene)
    assert points[0].sigmas.tolist() == [30.0, 30.0] and points[1].sigmas is None
    assert points[2].height == pytest.approx(table.heights[2])
    reference = geometry.scene.to_local(table.lonlat[:, 0], table.lonlat[:, 1])
    np.testing.assert_allclose([cp.displacement for cp in points], table.image_xy - reference)


BAD = [
    ("id,x,y,lat\nA,1,2,3\n", "lacks column", 1),
    ("id,x,y,line,sample,lat,lon\nA,1,2,3,4,5,6\n", "exactly one", 1),
    ("id,line,sample,lat,lon\nA,1,2,3,4\n", "# image:", 1),
    ("id,x,lat,lon\nA,1,3,4\n", "exactly one", 1),
    ("id,x,y,lat,lon,colour\nA,1,2,3,4,red\n", "unknown column", 1),
    ("id,x,y,lat,lon\nA,1,2,3\n", "4 fields", 2),
    ("id,x,y,lat,lon\nA,1,two,3,4\n", "control point 'A': y is not a number", 2),
    ("id,x,y,lat,lon\nA,1,nan,3,4\n", "not finite", 2),
    ("id,x,y,lat,lon\nA,1,2,95,4\n", "control point 'A': lat, lon = 95.0, 4.0 out of range", 2),
    ("id,x,y,lat,lon,sigma\nB7,1,2,3,4,-5\n", "control point 'B7': sigmas must be positive", 2),
    ("id,x,y,lat,lon,sigma_x,sigma_y\nA,1,2,3,4,5,\n", "both or neither", 2),
    ("id,x,y,lat,lon,sigma_x\nA,1,2,3,4,5\n", "sigma_x and sigma_y", 1),
    ("id,x,y,lat,lon\nA,1,2,3,4\n\nA,1,2,3,4\n", "again", 4),
    ("id,x,y,lat,lon\n,1,2,3,4\n", "empty id", 2),
    ("# scene: lsat=5 path=44\nid,x,y,lat,lon\nA,1,2,3,4\n", "lacks row", 1),
    ("# scene: lsat=5 path=x row=3\nid,x,y,lat,lon\nA,1,2,3,4\n", "integers", 1),
    ("# image: pixel_size=-57 centre_line=1 centre_sample=2\nid,line,sample,lat,lon\nA,1,2,3,4\n", "positive", 1),
    ("id,x,y,lat,lon\n", "no control points", None),
    ("# only a comment\n", "no header", None),
]


@pytest.mark.parametrize("text,match,line", BAD)
def test_bad_files_name_file_and_line(tmp_path, text, match, line):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(FileFormatError, match=match) as caught:
        read_control_points(path)
    assert caught.value.path == str(path) and caught.value.line == line
    with pytest.raises(FileFormatError, match="cannot read"):
        read_control_points(tmp_path / "missing.csv")


def test_a_record_the_filter_refuses_names_file_line_and_id(table, geometry, tmp_path):
    far = ControlPointTable(table.ids, table.image_xy + np.where(np.arange(len(table.ids)) == 3, 1e7, 0.0)[:, None],
                            table.lonlat, table.heights, table.sigmas, SCENE)
    path = write_control_points(tmp_path / "far.csv", far)
    record = 1 + next(k for k, line in enumerate(path.read_text().splitlines()) if line.startswith(table.ids[3] + ","))
    with pytest.raises(FileFormatError, match=f"control point '{table.ids[3]}': displacement") as caught:
        read_control_points(path).control_points(geometry.scene)
    assert caught.value.path == str(path) and caught.value.line == record


def test_cli_landsat_filter(table, geometry, tmp_path, capsys):
    path = write_control_points(tmp_path / "scene.csv", table)
    residuals, out = tmp_path / "res.csv", tmp_path / "out.json"
    assert main(["landsat-filter", str(path), "--json", "--sigma", "15", "18", "--residuals", str(residuals), "--out", str(out)]) == 0
    document = json.loads(capsys.readouterr().out)
    assert document == json.loads(out.read_text())
    assert document["outliers"]["rejected_ids"] == ["CP03"]
    solution = document["solution"]
    assert solution["global_test"]["passed"] and solution["selection"]["reasons"]
    # the same through the library: the file's heights enter the geometry
    direct = ControlPointFilter(geometry, 15.0, 18.0, "auto").fit_rejecting_outliers(table.control_points(geometry.scene), alpha=0.01)
    np.testing.assert_allclose(solution["alpha"], direct.solution.alpha, rtol=1e-9)
    assert direct.solution.design.heights.max() > 500.0
    rows = list(csv.DictReader(residuals.open()))
    assert [r["id"] for r in rows] == table.ids and [r["inlier"] for r in rows].count("0") == 1
    assert float(rows[3]["statistic"]) > 9.21
    report = document["scene_report"]
    assert report["worst_pixel"]["dist"] > report["scene"]["dist"]
    assert main(["landsat-filter", str(path), "--sigma", "15", "18"]) == 0
    text = capsys.readouterr().out
    assert "CP03" in text and "worst pixel" in text and "global test" in text


def test_cli_landsat_filter_needs_a_scene(table, tmp_path, capsys):
    bare = ControlPointTable(table.ids, table.image_xy, table.lonlat, table.heights, table.sigmas)
    path = write_control_points(tmp_path / "bare.csv", bare)
    assert main(["landsat-filter", str(path)]) == 2
    assert "--scene" in capsys.readouterr().err
    assert main(["landsat-filter", str(path), "--scene", "5", "44", "34", "--sigma", "15", "18", "--body-frame", "inertial"]) == 0
    assert "inertial body frame" in capsys.readouterr().out
    with pytest.raises(SystemExit) as refused:  # argparse refuses it, naming the flag
        main(["landsat-filter", str(path), "--scene", "5", "44", "34", "--alpha", "nan"])
    assert refused.value.code == 2 and "--alpha" in capsys.readouterr().err


def test_cli_error_map(table, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    path = write_control_points(tmp_path / "scene.csv", table)
    assert main(["landsat-filter", str(path), "--map", str(tmp_path / "map.png"), "--sigma", "15", "18"]) == 0
    assert (tmp_path / "map.png").read_bytes()[:4] == b"\x89PNG"


def _plane(lon, lat):
    """A tilted plane of ellipsoidal heights over the scene (~500-1850 m); bilinear
    interpolation on a lon/lat grid reproduces it exactly. Capped at 8 km where a grid is put far
    from the scene (DEM refuses heights no terrain has)."""
    return np.minimum(200.0 + 400.0 * (np.asarray(lon) + 124.0) + 150.0 * (np.asarray(lat) - 36.0), 8000.0)


def _write_dem(path, west=-124.0, east=-120.5, south=36.0, north=39.0, step=0.01, holes=None):
    """A GeoTIFF (EPSG:4326, float64, NaN nodata) of :func:`_plane` with posts at pixel centres;
    `holes`: (lon, lat) points whose surrounding 3 x 3 posts are NaN."""
    rasterio = pytest.importorskip("rasterio")
    from rasterio.transform import from_origin

    cols, rows = round((east - west) / step), round((north - south) / step)
    lon = west + (np.arange(cols) + 0.5) * step
    lat = north - (np.arange(rows) + 0.5) * step
    heights = _plane(lon[None, :], lat[:, None])
    for hole_lon, hole_lat in holes or ():
        c, r = int((hole_lon - west) / step), int((north - hole_lat) / step)
        heights[r - 1 : r + 2, c - 1 : c + 2] = np.nan
    with rasterio.open(path, "w", driver="GTiff", width=cols, height=rows, count=1, dtype="float64",
                       crs="EPSG:4326", transform=from_origin(west, north, step, step), nodata=np.nan) as out:
        out.write(heights, 1)
    return path


@pytest.fixture(scope="module")
def terrain_table(geometry):
    """Eight CPs on the plane's terrain (heights from the intersection at those heights), CP03 a blunder."""
    rng = np.random.default_rng(32)
    reference = np.array([[-80e3, -70e3], [75e3, -72e3], [-78e3, 71e3], [79e3, 74e3],
                          [0.0, 0.0], [-30e3, 40e3], [40e3, -20e3], [60e3, 30e3]])
    lonlat = geometry.scene.from_local(reference)
    heights = _plane(lonlat[:, 0], lonlat[:, 1])
    t, theta = geometry.time_and_angle(reference, heights, np.array([-200.0, 150.0, 80.0, 0.0, 0.0, 25.0]))
    image = geometry.image(t, theta) + rng.normal(0.0, [15.0, 18.0], size=(len(reference), 2))
    image[3] += [-120.0, 95.0]
    return ControlPointTable([f"CP{k:02d}" for k in range(len(reference))], image, lonlat, heights,
                             np.full((len(reference), 2), np.nan), SCENE)


def test_heights_from_a_dem(terrain_table, geometry, tmp_path, capsys):
    """`landsat-filter --dem` gives the CPs without a height the DEM's and gets the solution of
    the same heights written in the file; a CP's own height wins over the DEM's."""
    from gtsam_mig.geometry.dem import DEM

    table = terrain_table
    dem_path = _write_dem(tmp_path / "dem.tif")
    own = table.heights.copy()
    own[5] = 20.0  # CP05 carries its own height, not the terrain's
    given = write_control_points(tmp_path / "given.csv", ControlPointTable(table.ids, table.image_xy, table.lonlat, own, table.sigmas, SCENE))
    empty = np.full(len(own), np.nan)
    empty[5] = own[5]
    blank = write_control_points(tmp_path / "blank.csv", ControlPointTable(table.ids, table.image_xy, table.lonlat, empty, table.sigmas, SCENE))
    assert main(["landsat-filter", str(given), "--json", "--sigma", "15", "18"]) == 0
    reference = json.loads(capsys.readouterr().out)
    assert main(["landsat-filter", str(blank), "--json", "--sigma", "15", "18", "--dem", str(dem_path)]) == 0
    document = json.loads(capsys.readouterr().out)
    assert document["dem"]["heights_of"] == [i for i in table.ids if i != "CP05"]
    # the filter looks the DEM up at its location's lon/lat: PROJ's lsat inverse round trip moves
    # it a few mm, 1e-5 m of height on this slope
    np.testing.assert_allclose([p["height"] for p in document["solution"]["points"]],
                               [p["height"] for p in reference["solution"]["points"]], rtol=0, atol=1e-4)
    np.testing.assert_allclose(document["solution"]["alpha"], reference["solution"]["alpha"], rtol=1e-6)
    assert document["solution"]["names"] == reference["solution"]["names"]
    # CP05's own 20 m, ~800 m below the terrain, is detected as well as the blunder
    assert document["outliers"]["rejected_ids"] == reference["outliers"]["rejected_ids"] == ["CP03", "CP05"]
    assert np.ptp(own) > 1000.0  # the heights vary: a wrong lookup could not pass for a right one
    # the same through the library, and the h = 0 filter is not the same
    dem = DEM.open(dem_path, sigma=1.0)
    points = read_control_points(blank).control_points(geometry.scene)
    with_dem = ControlPointFilter(geometry, 15.0, 18.0, "auto", height_at=dem.valid_height_at).fit_rejecting_outliers(points)
    np.testing.assert_allclose(with_dem.solution.alpha, document["solution"]["alpha"], rtol=1e-12)
    flat = ControlPointFilter(geometry, 15.0, 18.0, "auto").fit_rejecting_outliers(points)
    assert not np.allclose(flat.design.heights, with_dem.design.heights)
    assert main(["landsat-filter", str(blank), "--sigma", "15", "18", "--dem", str(dem_path)]) == 0
    assert "heights of 7 control points from the DEM" in capsys.readouterr().out


def test_dem_holes_and_no_overlap_are_refused(terrain_table, geometry, tmp_path, capsys):
    from gtsam_mig.geometry.dem import DEM
    from gtsam_mig.plumbing.errors import GeometryError, InputError, OutsideImageError

    table = terrain_table
    blank = write_control_points(tmp_path / "blank.csv", ControlPointTable(
        table.ids, table.image_xy, table.lonlat, np.full(len(table.ids), np.nan), table.sigmas, SCENE))
    points = read_control_points(blank).control_points(geometry.scene)
    holed = _write_dem(tmp_path / "holed.tif", holes=[table.lonlat[2]])
    with pytest.raises(GeometryError, match=f"control point '{table.ids[2]}': .*hole"):  # the DEM's error, with the CP
        ControlPointFilter(geometry, height_at=DEM.open(holed, sigma=1.0).valid_height_at).fit(points)
    assert main(["landsat-filter", str(blank), "--dem", str(holed)]) == 2
    assert f"lon {table.lonlat[2, 0]:.6f}" in capsys.readouterr().err
    west = _write_dem(tmp_path / "west.tif", east=-122.0)  # covers only the western CPs
    with pytest.raises(OutsideImageError, match="off the DEM"):
        ControlPointFilter(geometry, height_at=DEM.open(west, sigma=1.0).valid_height_at).fit(points)
    assert main(["landsat-filter", str(blank), "--dem", str(west)]) == 2
    assert "off the DEM" in capsys.readouterr().err
    elsewhere = _write_dem(tmp_path / "elsewhere.tif", west=10.0, east=12.0, south=45.0, north=46.0)
    with pytest.raises(InputError, match="does not cover"):
        DEM.open(elsewhere, sigma=1.0, bounds=(*table.lonlat.min(axis=0), *table.lonlat.max(axis=0)))
    assert main(["landsat-filter", str(blank), "--dem", str(elsewhere)]) == 2
    assert "does not cover" in capsys.readouterr().err
    with pytest.raises(OutsideImageError, match="off the DEM"):  # no window: the whole grid, elsewhere
        ControlPointFilter(geometry, height_at=DEM.open(elsewhere, sigma=1.0).valid_height_at).fit(points)
