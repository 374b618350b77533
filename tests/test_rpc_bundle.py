"""The RPC bundle pipeline: truth recovered on the real Pleiades RPCs, real matches, the CLI, bad input."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

rasterio = pytest.importorskip("rasterio")
pytest.importorskip("cv2")

from gtsam_mig.cli import main  # noqa: E402
from gtsam_mig.geodesy.frames import GEODETIC  # noqa: E402
from gtsam_mig.geometry.control import GroundControlPoint
from gtsam_mig.geometry.dem import DEM  # noqa: E402
from gtsam_mig.geometry.tiepoints import TiePoints
from gtsam_mig.imagery.matching import match_images  # noqa: E402
from gtsam_mig.imagery.rpc_bundle import adjust, build_problem  # noqa: E402
from gtsam_mig.io.gcp import write_gcp_file  # noqa: E402
from gtsam_mig.io.images import load_images
from gtsam_mig.io.reports import ELLIPSE90_SCALE  # noqa: E402
from gtsam_mig.io.tiepoints import write_tiepoints  # noqa: E402
from gtsam_mig.plumbing.errors import FileFormatError, InputError, OutsideImageError, UnknownAccuracyError  # noqa: E402
from gtsam_mig.sensors.rpc_readers import read_rpc  # noqa: E402

DATA = Path(__file__).parent / "data" / "pleiades" / "triplet"
PATHS = [DATA / f"img_0{k}.tif" for k in (1, 2, 3)]
pytestmark = [pytest.mark.filterwarnings("ignore::UserWarning"), pytest.mark.filterwarnings("ignore::PendingDeprecationWarning")]


@pytest.fixture(scope="module")
def images():
    return load_images(PATHS)


@pytest.fixture(scope="module")
def real_ties(tmp_path_factory):
    from gtsam_mig.io.geotiff import open_geotiff

    ties, _ = match_images([open_geotiff(p) for p in PATHS], (100.0, 300.0), epipolar_threshold=3.0)
    return ties, write_tiepoints(tmp_path_factory.mktemp("ties") / "ties.csv", ties)


def synthetic(images, biases, sigma=0.2, n=60, seed=5):
    """Ground truth on the crops' footprint: tie points and 4 GCPs measured through the real RPCs + biases + noise."""
    rng = np.random.default_rng(seed)
    centre = images[1].rpc.image_to_ground(np.array([160.0, 160.0]), 200.0)
    truth = np.column_stack([centre[0] + rng.uniform(-6e-4, 6e-4, n), centre[1] + rng.uniform(-6e-4, 6e-4, n), rng.uniform(150, 260, n)])
    rows = [(f"t{j}", im.image_id, im.rpc.ground_to_image(x) + b + rng.normal(0, sigma, 2))
            for j, x in enumerate(truth[4:]) for im, b in zip(images, biases)]
    ties = TiePoints.from_rows(*zip(*rows))
    gcps = [GroundControlPoint(f"g{j}", x[1], x[0], x[2], np.array([0.05, 0.05, 0.05]), tuple(im.image_id for im in images),
                               np.array([im.rpc.ground_to_image(x) + b + rng.normal(0, sigma, 2) for im, b in zip(images, biases)]),
                               np.full((3, 2), sigma)) for j, x in enumerate(truth[:4])]
    return truth, ties, gcps


def test_pipeline_recovers_known_biases_and_honest_covariances(images):
    biases = np.array([[3.6, -2.2], [2.95, -1.63], [2.42, -2.15]])  # a common offset plus the triplet's relative one
    truth, ties, gcps = synthetic(images, biases)
    setup = build_problem(images, ties, gcps, pixel_sigma=0.2, assumed_bias_m=4.0, assumed_rand_m=1e-3)
    result = adjust(setup, loss=None)
    for stats, b in zip(result.images, biases):
        whitened = (stats.bias - b) @ np.linalg.inv(stats.bias_covariance) @ (stats.bias - b)
        assert whitened < 13.8  # chi-square(2) at 0.999
        assert np.allclose(stats.mean_after, 0, atol=0.05) and np.all(stats.rms_after < 0.3)
    # the point errors against truth, whitened by their own covariances: chi-square(3) on average
    frame = setup.problem.frame
    errors = result.solution.points[:len(truth) - 4] - frame.from_crs(truth[4:], GEODETIC)
    chi = np.einsum("ni,nij,nj->n", errors, np.linalg.inv(result.covariances_enu[:len(truth) - 4]), errors)
    assert 2.0 < chi.mean() < 4.2
    assert 0.6 < result.reference_variance < 1.5
    assert all(abs(g["height_offset_m"]) < 0.2 and g["horizontal_offset_m"] < 0.2 for g in result.gcp_rows)


def test_cli_bundle_with_a_gcp_file_reports_every_gcp(images, tmp_path, capsys):
    biases = np.array([[3.0, -2.0], [2.5, -1.5], [2.0, -2.0]])
    _, ties, gcps = synthetic(images, biases)
    out = tmp_path / "gcp_run"
    code = main(["bundle", *map(str, PATHS), "--ties", str(write_tiepoints(tmp_path / "t.csv", ties)),
                 "--gcp", str(write_gcp_file(tmp_path / "control.gcp", gcps)), "--pixel-sigma", "0.2",
                 "--assumed-bias-m", "4", "--assumed-rand-m", "0.001", "--out", str(out), "--json", "--loss", "none"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert [g["gcp"] for g in summary["gcp_report"]] == ["g0", "g1", "g2", "g3"]
    assert all(g["horizontal_offset_m"] < 0.2 and set(g["image_residuals_px"]) == {"img_01", "img_02", "img_03"}
               for g in summary["gcp_report"])
    assert np.allclose([s["bias_px"] for s in summary["images"]], biases, atol=0.3)  # absolute now: GCPs place the block
    table = (out / "gcp_report.csv").read_text().splitlines()
    assert table[0].startswith("gcp,d_east_m,d_north_m,d_up_m") and len(table) == 5


def test_real_triplet_relative_pointing_error_is_removed(images, real_ties):
    ties, _ = real_ties
    setup = build_problem(images, ties, pixel_sigma=0.3, assumed_bias_m=4.0, assumed_rand_m=0.3)
    result = adjust(setup)  # robust: real matches hold blunders
    summary = result.to_dict()
    assert summary["estimator"].startswith("robust") and 0 < summary["rejected_observations"] < 0.02 * summary["observations"]
    lost = ~result.point_inlier
    assert np.all(np.isnan(result.ce90[lost & (result.views < 2)]))  # points left with one view are not estimated
    assert np.all(np.isfinite(result.points_lonlath))
    before = np.array([s.mean_before for s in result.images])
    after = np.array([s.mean_after for s in result.images])
    assert abs(before[0, 0] - before[2, 0]) > 0.7  # img_01 and img_03 disagree by ~1 px across track
    assert np.abs(after).max() < 0.02
    assert all(np.all(s.rms_after < s.rms_before + 1e-9) for s in result.images)
    assert result.to_dict()["median_ce90_m"] > 5.0  # dominated by the assumed 4 m bias: no GCP here


def test_dem_measures_heights_within_its_registration(images, real_ties):
    all_ties, _ = real_ties
    rows = all_ties.point_index < 300  # a sixth of the tie points: the bilinear DSM's kinks make LM creep
    ties = TiePoints.from_rows([all_ties.point_ids[j] for j in all_ties.point_index[rows]],
                               [all_ties.image_ids[i] for i in all_ties.image_index[rows]], all_ties.pixels[rows])
    exact = DEM.open(DATA / "s2p_dsm.tif", sigma=1.0)
    loose = DEM.open(DATA / "s2p_dsm.tif", sigma=1.0, horizontal_sigma=4.0, offset_sigma=2.0)
    results = []
    for dem in (exact, loose):
        setup = build_problem(images, ties, dem=dem, pixel_sigma=0.3, assumed_bias_m=4.0, assumed_rand_m=0.3)
        results.append(adjust(setup, loss=None))
        summary = results[-1].to_dict()["dem_height_difference"]
        assert summary["n"] > 50 and abs(summary["median_m"]) < 0.5 and summary["nmad_m"] < 1.0
        assert setup.dem_rows.sum() > 50
    with_dem = np.unique(setup.problem.point_index[setup.dem_rows])
    tight, honest = (np.median(r.le90[with_dem]) for r in results)
    # a DEM taken as exactly placed pins the heights to ~its sigma / sqrt(n); with a 2 m common offset they
    # cannot be better placed than the offset itself (LE90 >= 1.645 x 2 m)
    assert tight < 2.0 and honest > 1.6449 * 2.0 * 0.95
    shift, covariance = results[1].dem_shift
    assert np.all(np.sqrt(np.diag(covariance)) <= [4.0, 4.0, 2.0]) and results[0].dem_shift[1].sum() == 0


def test_cli_bundle_writes_rpcs_gdal_reads_and_reports(tmp_path, capsys, real_ties):
    _, ties_file = real_ties
    out = tmp_path / "run"
    code = main(["bundle", *map(str, PATHS), "--ties", str(ties_file), "--assumed-bias-m", "4", "--assumed-rand-m", "0.3",
                 "--out", str(out), "--json", "--loss", "none"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert max(summary["rpc_check_max_px"].values()) < 1e-6
    bias = summary["images"][0]["bias_px"]
    rpc = read_rpc(out / "img_01_rpc.txt").model.coefficients
    with rasterio.open(PATHS[0]) as src, rasterio.open(out / "img_01.vrt") as vrt:
        assert np.isclose(vrt.rpcs.samp_off, src.rpcs.samp_off + bias[0]) and np.isclose(vrt.rpcs.line_off, src.rpcs.line_off + bias[1])
        assert np.isclose(rpc.samp_offset, src.rpcs.samp_off + bias[0])
        # the prior was an assumption: the posterior, valid given it, is written and summary.json says what it rests on
        written = summary["accuracy_written"][0]
        assert written["rests_on_assumption"] and np.isclose(vrt.rpcs.err_bias, written["err_bias_m"])
        assert 0 < vrt.rpcs.err_bias < 4.0 and np.isclose(vrt.rpcs.err_rand, 0.3)
    points = np.genfromtxt(out / "points.csv", delimiter=",", names=True, dtype=None, encoding="utf-8")
    assert len(points) == summary["tie_points"] and np.all(points["ce90"] > 0) and set(points["n_views"]) <= {2, 3}
    geojson = json.loads((out / "points.geojson").read_text())
    ring = np.array(geojson["features"][1]["geometry"]["coordinates"][0])
    assert geojson["features"][1]["properties"]["kind"] == "ellipse90" and np.allclose(ring[0], ring[-1])
    assert (out / "images.csv").read_text().startswith("image,observations,inliers")


def test_err_bias_written_back_is_the_bias_covariance_in_metres(images):
    """The prior C = B_h (ERR_BIAS^2 I) B_h' maps back to ERR_BIAS exactly (what an adjusted RPC file states)."""
    from gtsam_mig.io.bundle_outputs import _bias_metres
    from gtsam_mig.sensors.rpc_error import BiasedRPCModel

    model = BiasedRPCModel(images[0].rpc, assumed_bias_m=3.3, assumed_rand_m=0.3)
    assert np.isclose(_bias_metres(model.rpc, model.parameter_covariance), 3.3, rtol=1e-12)
    assert np.isclose(_bias_metres(model.rpc, model.parameter_covariance / 4), 3.3 / 2, rtol=1e-12)


def test_ellipse90_is_the_90_percent_contour():
    """Every vertex satisfies x' C^-1 x = chi2_2(0.9) = -2 ln 0.1, the ring is closed and counter-clockwise,
    and 90% of normal samples fall inside it."""
    from matplotlib.path import Path as Polygon

    from gtsam_mig.geodesy.frames import LocalFrame
    from gtsam_mig.io.reports import ellipse90

    frame = LocalFrame.at([5.44, 43.26, 200.0], GEODETIC)
    covariance = np.array([[4.0, 1.5], [1.5, 2.0]])
    centre = np.array([3.0, -2.0, 0.0])
    ring = ellipse90(frame, centre, covariance)
    enu = frame.from_crs(np.column_stack([ring, np.full(len(ring), 200.0)]), GEODETIC)[:, :2] - centre[:2]
    radius2 = np.einsum("ni,ij,nj->n", enu, np.linalg.inv(covariance), enu)
    assert np.allclose(radius2, ELLIPSE90_SCALE**2, rtol=1e-6) and np.allclose(ring[0], ring[-1])
    x, y = enu[:, 0], enu[:, 1]
    assert 0.5 * np.sum(x[:-1] * y[1:] - x[1:] * y[:-1]) > 0  # counter-clockwise (RFC 7946)
    samples = np.random.default_rng(2).multivariate_normal(np.zeros(2), covariance, 20000)
    inside = Polygon(enu).contains_points(samples).mean()
    assert abs(inside - 0.9) < 0.01  # the 36-gon is a hair inside the ellipse


def test_bad_input_is_refused_clearly(images, tmp_path, capsys):
    ties = TiePoints.from_rows(["a", "a"], ["img_01", "img_09"], [[10.0, 10.0], [12.0, 11.0]])
    with pytest.raises(InputError, match="img_09"):
        build_problem(images, ties, assumed_bias_m=4.0, assumed_rand_m=0.3)
    truth, good_ties, _ = synthetic(images, np.zeros((3, 2)), n=10)
    with pytest.raises(UnknownAccuracyError):
        build_problem(images, good_ties)
    far = GroundControlPoint("far", 43.5, 5.0, 100.0, np.ones(3), ("img_01",), np.array([[10.0, 10.0]]), np.ones((1, 2)))
    with pytest.raises(OutsideImageError, match="outside every given image"):
        build_problem(images, good_ties, [far], assumed_bias_m=4.0, assumed_rand_m=0.3)
    _, _, gcps = synthetic(images, np.zeros((3, 2)), n=10)
    with pytest.raises(InputError, match="'g1' given twice"):
        build_problem(images, good_ties, [*gcps, gcps[1]], assumed_bias_m=4.0, assumed_rand_m=0.3)
    named_as_tie = replace(gcps[0], gcp_id=good_ties.point_ids[0])
    with pytest.raises(InputError, match=f"'{good_ties.point_ids[0]}' are also tie-point ids"):
        build_problem(images, good_ties, [named_as_tie], assumed_bias_m=4.0, assumed_rand_m=0.3)
    plain = tmp_path / "plain.tif"
    with rasterio.open(plain, "w", driver="GTiff", width=8, height=8, count=1, dtype="uint8") as dst:
        dst.write(np.zeros((8, 8), np.uint8), 1)
    with pytest.raises(FileFormatError, match="no RPC"):
        load_images([plain])
    # the CLI turns each into a message and exit status 2
    ties_file = write_tiepoints(tmp_path / "t.csv", ties)
    assert main(["bundle", *map(str, PATHS), "--ties", str(ties_file), "--assumed-bias-m", "4", "--assumed-rand-m", "0.3",
                 "--out", str(tmp_path / "o")]) == 2
    assert "img_09" in capsys.readouterr().err
    gcp_file = write_gcp_file(tmp_path / "far.gcp", [far])
    assert main(["bundle", *map(str, PATHS), "--ties", str(write_tiepoints(tmp_path / "g.csv", good_ties)), "--gcp", str(gcp_file),
                 "--assumed-bias-m", "4", "--assumed-rand-m", "0.3", "--out", str(tmp_path / "o")]) == 2
    assert "outside every given image" in capsys.readouterr().err
    assert main(["bundle", *map(str, PATHS), "--ties", str(ties_file), "--dem", str(DATA / "s2p_dsm.tif"), "--out", str(tmp_path / "o")]) == 2
    assert "--dem-sigma" in capsys.readouterr().err


def test_cli_match_reports_and_refuses_zero_matches(tmp_path, capsys):
    import shutil

    pair = Path(__file__).parent / "data" / "pleiades" / "pair"
    marseille = shutil.copy(PATHS[0], tmp_path / "marseille.tif")
    out = tmp_path / "ties.csv"
    assert main(["match", str(pair / "img_01.tif"), str(pair / "img_02.tif"), "--height-range", "2000", "2600", "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["tie_points"] > 300 and out.exists()
    assert main(["match", str(pair / "img_01.tif"), str(marseille), "--height-range", "100", "300", "--out", str(out),
                 "--force"]) == 2
    assert "no tie points" in capsys.readouterr().err


def test_cli_bundle_robust_outliers_have_no_residual_and_vrts_point_relatively(tmp_path, capsys, real_ties):
    """Rejected points leave residual_rms_px empty (they have no residual, not a zero one), and each
    VRT refers to its image relative to itself, so the folder holding both can move."""
    import csv
    import shutil
    import xml.etree.ElementTree as ET

    _, ties_file = real_ties
    tree = tmp_path / "project"
    (tree / "images").mkdir(parents=True)
    images = [shutil.copy(p, tree / "images" / p.name) for p in PATHS]
    assert main(["bundle", *map(str, images), "--ties", str(ties_file), "--assumed-bias-m", "4", "--assumed-rand-m", "0.3",
                 "--out", str(tree / "run")]) == 0
    capsys.readouterr()
    with (tree / "run" / "points.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    outliers = [r for r in rows if r["inlier"] == "0"]
    assert outliers and all(r["residual_rms_px"] == "" for r in outliers)
    assert all(float(r["residual_rms_px"]) >= 0 for r in rows if r["inlier"] == "1")
    source = ET.parse(tree / "run" / "img_01.vrt").find(".//SourceFilename")
    assert source.get("relativeToVRT") == "1" and source.text == "../images/img_01.tif"
    moved = Path(shutil.move(tree, tmp_path / "elsewhere"))
    with rasterio.open(moved / "run" / "img_01.vrt") as vrt:
        assert vrt.read(1).shape == (vrt.height, vrt.width) and vrt.rpcs is not None


def test_cli_bundle_reports_every_gcp_outcome_and_the_global_test(images, tmp_path, capsys):
    """A GCP measured 80 px off (in every image) is reported rejected with its statistics and residuals, never as a zero offset;
    the global test (statistic, dof, p) is on stdout and in summary.json, with a warning when it fails."""
    biases = np.array([[3.0, -2.0], [2.5, -1.5], [2.0, -2.0]])
    _, ties, gcps = synthetic(images, biases)
    wrong = gcps[0]
    gcps[0] = GroundControlPoint(wrong.gcp_id, wrong.lat, wrong.lon, wrong.height, wrong.sigmas, wrong.images,
                                 wrong.pixels + [80.0, 0.0], wrong.pixel_sigmas)
    argv = ["bundle", *map(str, PATHS), "--ties", str(write_tiepoints(tmp_path / "t.csv", ties)),
            "--gcp", str(write_gcp_file(tmp_path / "control.gcp", gcps)), "--pixel-sigma", "0.2",
            "--assumed-bias-m", "4", "--assumed-rand-m", "0.001"]
    assert main([*argv, "--out", str(tmp_path / "run")]) == 0
    printed = capsys.readouterr()
    line = next(x for x in printed.out.splitlines() if x.startswith("GCP g0:"))
    assert line.startswith("GCP g0: REJECTED") and "+0.000 +0.000 +0.000" not in line and "(rejected)" in line
    assert all(next(x for x in printed.out.splitlines() if x.startswith(f"GCP g{k}:")).startswith(f"GCP g{k}: used")
               for k in (1, 2, 3))
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    g0 = summary["gcp_report"][0]
    assert g0["status"] == "rejected" and g0["offset_enu_m"] == [None, None, None]
    assert all(not v["used"] and v["statistic"] > 1e3 and abs(v["residual_px"][0]) > 70 for v in g0["images"].values())
    test = summary["global_test"]
    assert test["passed"] and test["dof"] == summary["dof"] and 0.05 <= test["p_value"] <= 1
    assert f"global test: chi-square {test['statistic']:.1f} on {test['dof']} dof" in printed.out
    assert "global test fails" not in printed.err
    # stated sigmas 20 times too small: the test fails, and says so
    assert main([*argv, "--pixel-sigma", "0.01", "--loss", "none", "--out", str(tmp_path / "tight")]) == 0
    printed = capsys.readouterr()
    test = json.loads((tmp_path / "tight" / "summary.json").read_text())["global_test"]
    assert not test["passed"] and test["p_value"] < 1e-10 and "FAILED at 0.05" in printed.out
    assert "gtsam-mig: warning: the global test fails at 0.05" in printed.err


def test_bundle_left_without_redundancy_says_so(images, real_ties, tmp_path, capsys):
    """A grossly wrong RPC (SAMP_NUM_COEFF_12 = 1e6) on one image of a pair: the robust passes reject
    every observation and the reference variance has no dof (it was a ZeroDivisionError traceback)."""
    from gtsam_mig.io.rpc_writer import write_rpc_text

    ties, _ = real_ties
    pair = ties.image_index < 2
    two = TiePoints.from_rows([ties.point_ids[j] for j in ties.point_index[pair]], [ties.image_ids[i] for i in ties.image_index[pair]],
                              ties.pixels[pair])
    c = images[1].rpc.coefficients
    wrong = replace(c, samp_num=np.where(np.arange(20) == 11, 1e6, c.samp_num))
    rpc = write_rpc_text(tmp_path / "img_02.txt", wrong)
    code = main(["bundle", str(PATHS[0]), str(rpc), "--ties", str(write_tiepoints(tmp_path / "two.csv", two)),
                 "--assumed-bias-m", "4", "--assumed-rand-m", "0.3", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "no redundancy (dof 0" in err and "Traceback" not in err
