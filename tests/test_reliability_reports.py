"""Reliability in the reports: `locate --json` and `gtsam-mig bundle`'s points.csv and summary.json."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from gtsam_mig.cli import main
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.estimation.reliability import mig_reliability
from gtsam_mig.geometry.observations import ObservationSet
from gtsam_mig.io import datasets
from gtsam_mig.io.observation_file import observation_document

TRIPLET = Path(__file__).parent / "data" / "pleiades" / "triplet"


def test_locate_json_carries_the_reliability_of_the_fit(capsys, log10):
    assert main(["locate", str(datasets.data_path("hourmig10.txt")), "--json"]) == 0
    reported = json.loads(capsys.readouterr().out)["reliability"]
    observations = log10.observations()
    blocks, point = mig_reliability(ObservationSet(observations), geoposition(observations))
    assert reported["untestable"] is False
    assert reported["max_undetectable_shift_m"] == pytest.approx(point.max_shift, rel=1e-6)
    np.testing.assert_allclose([i["mdb_px"] for i in reported["images"]], blocks.mdb, rtol=1e-6)
    np.testing.assert_allclose(sum(i["redundancy"] for i in reported["images"]), 2 * 10 - 3, rtol=1e-9)


def test_locate_says_a_two_image_point_is_not_testable(tmp_path, capsys, log10):
    document = observation_document(log10.observations()[:2], log10.observations()[0].sensor.crs)
    path = tmp_path / "two.json"
    path.write_text(json.dumps(document))
    assert main(["locate", str(path), "--json"]) == 0
    reported = json.loads(capsys.readouterr().out)["reliability"]
    assert reported["untestable"] is True and reported["max_undetectable_shift_m"] is None
    assert [i["testable_directions"] for i in reported["images"]] == [1, 1]
    assert main(["locate", str(path)]) == 0
    assert "not testable by residuals" in capsys.readouterr().out


def test_bundle_reports_which_points_it_can_vouch_for(tmp_path, capsys):
    pytest.importorskip("rasterio")
    pytest.importorskip("cv2")
    from gtsam_mig.imagery.matching import match_images
    from gtsam_mig.io.geotiff import open_geotiff
    from gtsam_mig.io.tiepoints import write_tiepoints

    paths = [TRIPLET / f"img_0{k}.tif" for k in (1, 2, 3)]
    ties, _ = match_images([open_geotiff(p) for p in paths], (100.0, 300.0), epipolar_threshold=3.0)
    ties_file = write_tiepoints(tmp_path / "ties.csv", ties)
    out = tmp_path / "run"
    argv = ["bundle", *map(str, paths), "--ties", str(ties_file), "--assumed-bias-m", "4", "--assumed-rand-m", "0.3"]
    assert main([*argv, "--out", str(out), "--json"]) == 0
    full = json.loads(capsys.readouterr().out)
    summary = full["reliability"]
    rows = [r for r in csv.DictReader((out / "points.csv").open()) if r["inlier"] == "1"]
    two, three = [r for r in rows if r["n_views"] == "2"], [r for r in rows if r["n_views"] == "3"]
    assert two and three
    # a tie point seen twice: its along-epipolar direction is not testable, so no bound is given
    assert all(r["testable"] == "0" and r["max_undetectable_shift_m"] == "" for r in two)
    assert all(r["testable"] == "1" and float(r["max_undetectable_shift_m"]) > 0 for r in three)
    assert summary["untestable_tie_points"] == len(two) and summary["testable_tie_points"] == len(three)
    assert summary["max_undetectable_shift_m"] == pytest.approx(max(float(r["max_undetectable_shift_m"]) for r in three))

    # every image observation has one row of residuals.csv, and the counts agree across the files
    residuals = list(csv.DictReader((out / "residuals.csv").open()))
    assert len(residuals) == full["observations"]
    status = [r["status"] for r in residuals]
    assert status.count("inlier") == full["inlier_observations"] == full["inlier_tie_observations"]
    assert status.count("rejected") == full["rejected_observations"]
    assert status.count("point_dropped") == full["dropped_with_their_point"]
    assert status.count("unresolved") == full["unresolved_observations"] > 0
    assert sum(i["inliers"] for i in full["images"]) == full["inlier_tie_observations"]
    assert sum(int(r["n_views"]) for r in csv.DictReader((out / "points.csv").open())) == full["inlier_tie_observations"]
    rejected = [r for r in residuals if r["status"] == "rejected"]
    assert all(r["rejected_in_pass"] and float(r["p_value"]) < 0.001 and r["mdb_px"] == "" for r in rejected)
    three_view = {r["point_id"] for r in three}
    inliers = [r for r in residuals if r["status"] == "inlier"]
    assert all(r["rejected_in_pass"] == "" and r["redundancy"] != "" for r in inliers)
    assert all((r["mdb_px"] != "") == (r["point_id"] in three_view) for r in inliers)
