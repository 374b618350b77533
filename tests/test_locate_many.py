"""``gtsam-mig locate-many``: tie points and RPC files in, one row per ground point out."""

from __future__ import annotations

import csv
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from gtsam_mig.cli import main
from gtsam_mig.estimation.mig import geoposition
from gtsam_mig.geometry.observations import rpc_observation
from gtsam_mig.geometry.tiepoints import TiePoints
from gtsam_mig.io import datasets
from gtsam_mig.io.batch_results import read_batch_npz
from gtsam_mig.io.tiepoints import read_tiepoints, write_tiepoints
from gtsam_mig.sensors.rpc_error import AssumedAccuracyWarning, BiasedRPCModel
from gtsam_mig.sensors.rpc_readers import read_rpc


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """The Pleiades triplet's RPC files (copied: ids are their stems) and a tie-point file."""
    folder = tmp_path_factory.mktemp("locate_many")
    paths = []
    for name in datasets.PLEIADES_TRIPLET:
        paths.append(folder / name.split("/")[-1])
        shutil.copy(datasets.data_path(name), paths[-1])
    rpcs = [read_rpc(p).model for p in paths]
    c = rpcs[0].coefficients
    rng = np.random.default_rng(11)
    ground = np.column_stack([c.lon_offset + 0.2 * c.lon_scale * rng.uniform(-1, 1, 4),
                              c.lat_offset + 0.2 * c.lat_scale * rng.uniform(-1, 1, 4),
                              np.full(4, c.height_offset)])
    views = {"p1": [0, 1, 2], "p2": [0, 2], "lonely": [1], "p3": [2, 1, 0]}
    point_ids, image_ids, pixels = [], [], []
    for k, (name, images) in enumerate(views.items()):
        for j in images:
            point_ids.append(name)
            image_ids.append(paths[j].stem)
            pixels.append(rpcs[j].ground_to_image(ground[k]) + rng.normal(0, 0.3, 2))
    ties = write_tiepoints(folder / "ties.csv", TiePoints.from_rows(point_ids, image_ids, pixels))
    return folder, paths, ties, rpcs


def test_locate_many_writes_csv_and_npz(scene, capsys):
    folder, paths, ties, rpcs = scene
    out = folder / "results.csv"
    argv = ["locate-many", str(ties), "--images", *map(str, paths), "--pixel-sigma", "0.3",
            "--assumed-bias", "4", "--assumed-rand", "0.3", "--out"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumedAccuracyWarning)
        assert main([*argv, str(out)]) == 0
        assert main([*argv, str(folder / "results.npz")]) == 0
    printed = capsys.readouterr()
    assert "4 points from 9 measurements in 3 images" in printed.out and "TooFewImagesError" in printed.out
    assert "geopositioning" in printed.err  # the progress bar
    with out.open() as handle:
        rows = {r["point_id"]: r for r in csv.DictReader(handle)}
    assert rows["lonely"]["status"] == "TooFewImagesError" and "got 1" in rows["lonely"]["message"]
    assert rows["lonely"]["ce90"] == ""
    # point p2 (images 1 and 3) equals the per-point route
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumedAccuracyWarning)
        models = [BiasedRPCModel(r, assumed_bias_m=4.0, assumed_rand_m=0.3) for r in rpcs]
    table = read_tiepoints(ties)
    k = table.point_ids.index("p2")
    obs = [rpc_observation(models[[p.stem for p in paths].index(table.image_ids[j])], table.pixels[r], 0.3)
           for r, j in enumerate(table.image_index) if table.point_index[r] == k]
    single = geoposition(obs)
    row = rows["p2"]
    np.testing.assert_allclose([float(row["x"]), float(row["y"])], single.point[:2], rtol=1e-12)
    # the batch's ECEF to geodetic is PROJ's formula compiled, with other rounding (~1e-9 m)
    np.testing.assert_allclose(float(row["z"]), single.point[2], rtol=0, atol=1e-8)
    np.testing.assert_allclose(float(row["ce90"]), single.ce90, rtol=1e-9)
    np.testing.assert_allclose(float(row["cov_uu"]), single.covariance_enu[2, 2], rtol=1e-9)
    assert row["crs"] == "EPSG:4979" and row["converged"] == "true"
    data = read_batch_npz(folder / "results.npz")
    assert list(data["point_ids"]) == ["p1", "p2", "lonely", "p3"]
    np.testing.assert_allclose(data["points"]["covariance_enu"][1], single.covariance_enu, rtol=0,
                               atol=1e-9 * np.abs(single.covariance_enu).max())
    assert data["observations"].shape == (9,)


def test_locate_many_refuses_unknown_images_and_formats(scene, capsys):
    folder, paths, ties, _ = scene
    code = main(["locate-many", str(ties), "--images", str(paths[0]), "--out", str(folder / "r.csv"),
                 "--error-model", "matching"])
    assert code == 2 and "no sensor model for image(s)" in capsys.readouterr().err
    code = main(["locate-many", str(ties), "--images", *map(str, paths), "--out", str(folder / "r.xlsx"),
                 "--error-model", "matching"])
    assert code == 2 and "unknown result format '.xlsx'" in capsys.readouterr().err
    code = main(["locate-many", str(ties), "--images", *map(str, paths), "--out", str(folder / "r.csv")])
    assert code == 2 and "ERR_BIAS" in capsys.readouterr().err  # unknown accuracy is not taken as zero


def test_parquet_where_pyarrow_is_installed(scene, capsys):
    folder, paths, ties, _ = scene
    out = folder / "r.parquet"
    code = main(["locate-many", str(ties), "--images", *map(str, paths), "--out", str(out), "--error-model", "matching"])
    try:
        import pyarrow.parquet as pq
    except ImportError:
        assert code == 2 and "pip install pyarrow" in capsys.readouterr().err
        return
    assert code == 0
    table = pq.read_table(out).to_pydict()
    assert table["point_id"] == ["p1", "p2", "lonely", "p3"] and table["status"][2] == "TooFewImagesError"


def test_locate_many_reads_the_images_match_and_bundle_read(tmp_path, capsys):
    """One chain: GeoTIFFs with RPC tags, a VRT and an RPC text file, ids as `match` writes them; the
    same rows from each form of the same RPC, and warnings as words, not Python's."""
    pytest.importorskip("rasterio")
    from gtsam_mig.io.geotiff import open_geotiff
    from gtsam_mig.io.rpc_writer import write_rpc_text, write_rpc_vrt

    folder = Path(__file__).parent / "data" / "pleiades" / "triplet"
    tiffs = [open_geotiff(folder / f"img_0{k}.tif") for k in (1, 2, 3)]
    centre = tiffs[1].rpc.image_to_ground(np.array([160.0, 160.0]), 200.0)
    rng = np.random.default_rng(3)
    rows = [(f"t{j}", im.image_id, im.rpc.ground_to_image(centre + [dx, dy, dh]) + rng.normal(0, 0.2, 2))
            for j, (dx, dy, dh) in enumerate(rng.uniform([-4e-4, -4e-4, -40], [4e-4, 4e-4, 40], (5, 3))) for im in tiffs]
    ties = write_tiepoints(tmp_path / "ties.csv", TiePoints.from_rows(*zip(*rows)))
    vrt = write_rpc_vrt(tmp_path / "img_02.vrt", tiffs[1].rpc.coefficients, tiffs[1].path, tiffs[1].size, tiffs[1].dtype)
    text = write_rpc_text(tmp_path / "img_03.rpc.txt", tiffs[2].rpc.coefficients)
    results = []
    for k, images in enumerate([[t.path for t in tiffs], [tiffs[0].path, vrt, text]]):
        out = tmp_path / f"r{k}.csv"
        assert main(["locate-many", str(ties), "--images", *map(str, images), "--out", str(out),
                     "--assumed-bias", "4", "--assumed-rand", "0.3"]) == 0
        err = capsys.readouterr().err
        assert "gtsam-mig: warning: ERR_BIAS of img_01 is unknown; assuming 4 m" in err
        assert "Warning:" not in err and ".py:" not in err  # no "UserWarning: ..." with a file and line
        with out.open() as handle:
            results.append({r["point_id"]: r for r in csv.DictReader(handle)})
    assert set(results[0]) == {f"t{j}" for j in range(5)} and all(r["status"] == "ok" for r in results[0].values())
    for j in results[0]:
        np.testing.assert_allclose([float(results[1][j][c]) for c in ("x", "y", "z", "ce90")],
                                   [float(results[0][j][c]) for c in ("x", "y", "z", "ce90")], rtol=1e-9)


def test_locate_many_with_correlated_images(scene, capsys):
    """--correlation: each point equals correlated MIG on its own images (geoposition(...,
    correlation=) over the same joint C_p), and differs from the independent batch."""
    import json

    from gtsam_mig.geometry.correlation import JointParameterCovariance

    folder, paths, ties, rpcs = scene
    ids = [p.stem for p in paths]
    spec = folder / "pass.json"
    spec.write_text(json.dumps({"format": "gtsam-mig-correlation", "version": 1, "model": "same_pass", "rho": 0.8,
                                "images": {i: {"pass": "p1"} for i in ids}}))
    argv = ["locate-many", str(ties), "--images", *map(str, paths), "--pixel-sigma", "0.3",
            "--assumed-bias", "4", "--assumed-rand", "0.3", "--force", "--out"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumedAccuracyWarning)
        assert main([*argv, str(folder / "plain.npz")]) == 0
        assert main([*argv, str(folder / "joint.npz"), "--correlation", str(spec)]) == 0
        models = [BiasedRPCModel(r, assumed_bias_m=4.0, assumed_rand_m=0.3) for r in rpcs]
    assert "images correlated (1 group(s)): reliability not computed" in capsys.readouterr().out
    plain, joint = read_batch_npz(folder / "plain.npz"), read_batch_npz(folder / "joint.npz")
    assert "max_undetectable_shift" in plain and "max_undetectable_shift" not in joint
    table = read_tiepoints(ties)
    for name in ("p1", "p2", "p3"):
        k = table.point_ids.index(name)
        rows = [r for r in range(len(table.image_index)) if table.point_index[r] == k]
        obs = [rpc_observation(models[ids.index(table.image_ids[table.image_index[r]])], table.pixels[r], 0.3)
               for r in rows]
        shared = JointParameterCovariance.same_pass([o.sensor.parameter_covariance for o in obs], ["p1"] * len(obs),
                                                    0.8, [o.image_id for o in obs])
        single = geoposition(obs, correlation=shared)
        found = joint["points"][k]
        np.testing.assert_allclose(found["covariance_enu"], single.covariance_enu, rtol=0,
                                   atol=1e-9 * np.abs(single.covariance_enu).max())
        np.testing.assert_allclose(found["ce90"], single.ce90, rtol=1e-9)
        np.testing.assert_allclose(found["chi_square"], single.reference_variance.chi_square, rtol=1e-7, atol=1e-9)
        # a shared bias does not average out over the images: the point is less certain than independence says
        assert found["ce90"] > plain["points"][k]["ce90"] * 1.2


def test_locate_many_correlation_refusals(scene, capsys):
    folder, paths, ties, _ = scene
    base = ["locate-many", str(ties), "--images", *map(str, paths), "--out", str(folder / "r.csv"), "--force"]
    assert main([*base, "--error-model", "matching", "--same-pass-rho", "0.5"]) == 2
    assert "need --error-model rpc" in capsys.readouterr().err
    assert main([*base, "--correlation", str(folder / "missing.json"), "--assumed-bias", "4",
                 "--assumed-rand", "0.3"]) == 2
    assert "missing.json: no such file" in capsys.readouterr().err
    assert main([*base, "--correlation", str(folder / "missing.json"), "--same-pass-rho", "0.5"]) == 2
    assert "not both" in capsys.readouterr().err
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AssumedAccuracyWarning)
        code = main([*base, "--same-pass-rho", "0.5", "--assumed-bias", "4", "--assumed-rand", "0.3"])
    # the triplet's RPC files state no sensor or time: the passes cannot be read from them
    assert code == 2 and "--same-pass-rho" in capsys.readouterr().err
