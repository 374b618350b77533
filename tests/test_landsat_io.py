"""The control-point file in and out, and ``gtsam-mig landsat-filter`` on a simulated scene whose
displacements come from the ray/ellipsoid intersection itself (terrain, a blunder)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from gtsam_mig.cli import main
from gtsam_mig.errors import FileFormatError
from gtsam_mig.io.control_points import ControlPointTable, ImageGrid, read_control_points, write_control_points
from gtsam_mig.landsat.filter import ControlPointFilter
from gtsam_mig.landsat.mss import MSSGeometry
from gtsam_mig.landsat.som import SceneFrame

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
    ("id,x,y,lat,lon\nA,1,two,3,4\n", "y is not a number", 2),
    ("id,x,y,lat,lon\nA,1,nan,3,4\n", "not finite", 2),
    ("id,x,y,lat,lon\nA,1,2,95,4\n", "out of range", 2),
    ("id,x,y,lat,lon,sigma\nA,1,2,3,4,-5\n", "positive", 2),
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
    assert main(["landsat-filter", str(path), "--scene", "5", "44", "34", "--alpha", "nan"]) == 2
    assert "alpha" in capsys.readouterr().err


def test_cli_error_map(table, tmp_path, capsys):
    pytest.importorskip("matplotlib")
    path = write_control_points(tmp_path / "scene.csv", table)
    assert main(["landsat-filter", str(path), "--map", str(tmp_path / "map.png"), "--sigma", "15", "18"]) == 0
    assert (tmp_path / "map.png").read_bytes()[:4] == b"\x89PNG"
