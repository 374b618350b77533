"""``gtsam-mig bundle --correlation SPEC.json --pairs PAIRS.csv`` on the real Pleiades triplet RPCs."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rasterio")

from gtsam_mig.cli import main
from gtsam_mig.geometry.tiepoints import TiePoints
from gtsam_mig.io.images import load_images
from gtsam_mig.io.tiepoints import write_tiepoints

DATA = Path(__file__).parent / "data" / "pleiades" / "triplet"
PATHS = [DATA / f"img_0{k}.tif" for k in (1, 2, 3)]
pytestmark = [pytest.mark.filterwarnings("ignore::UserWarning")]


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """Tie points on the crops' footprint measured through the real RPCs + biases + noise."""
    folder = tmp_path_factory.mktemp("corr")
    images = load_images(PATHS)
    rng = np.random.default_rng(3)
    centre = images[1].rpc.image_to_ground(np.array([160.0, 160.0]), 200.0)
    truth = np.column_stack([centre[0] + rng.uniform(-6e-4, 6e-4, 40), centre[1] + rng.uniform(-6e-4, 6e-4, 40),
                             rng.uniform(150, 260, 40)])
    biases = [[3.0, -2.0], [2.5, -1.5], [2.0, -2.0]]
    rows = [(f"t{j}", im.image_id, im.rpc.ground_to_image(x) + b + rng.normal(0, 0.2, 2))
            for j, x in enumerate(truth) for im, b in zip(images, biases)]
    ties = write_tiepoints(folder / "ties.csv", TiePoints.from_rows(*zip(*rows)))
    spec = folder / "pass.json"
    spec.write_text(json.dumps({"format": "gtsam-mig-correlation", "version": 1, "model": "same_pass", "rho": 0.9,
                                "images": {f"img_0{k}": {"pass": "p1"} for k in (1, 2, 3)}}))
    pairs = folder / "pairs.csv"
    pairs.write_text("point_id_1,point_id_2\nt0,t1\nt2,t30\n")
    return folder, ties, spec, pairs


def _run(folder, ties, name, *extra) -> dict:
    out = folder / name
    code = main(["bundle", *map(str, PATHS), "--ties", str(ties), "--pixel-sigma", "0.2", "--assumed-bias-m", "4",
                 "--assumed-rand-m", "0.001", "--loss", "none", "--out", str(out), "--json", *map(str, extra)])
    assert code == 0
    return json.loads((out / "summary.json").read_text())


def test_correlation_and_pairs(inputs, capsys):
    folder, ties, spec, pairs = inputs
    plain = _run(folder, ties, "plain", "--pairs", pairs)
    joint = _run(folder, ties, "joint", "--correlation", spec, "--pairs", pairs)
    capsys.readouterr()
    assert plain["parameter_correlation"] is None
    assert joint["parameter_correlation"] == {"model": "same pass, rho = 0.9", "groups": [["img_01", "img_02", "img_03"]]}
    assert any("joint parameter prior" in note for note in joint["notes"])
    # no control: the block's position rests on the priors, whose common error no longer averages over three images
    assert joint["median_ce90_m"] > 1.3 * plain["median_ce90_m"]
    with (folder / "joint" / "pairs.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert [(r["point_id_1"], r["point_id_2"]) for r in rows] == [("t0", "t1"), ("t2", "t30")]
    for r in rows:
        assert r["status"] == "ok"
        sigma, independent = float(r["distance_sigma_m"]), float(r["independent_distance_sigma_m"])
        assert 0 < sigma < 0.3 * independent  # the shared images' errors cancel in the difference
        low, high = float(r["distance_low90_m"]), float(r["distance_high90_m"])
        assert high - low == pytest.approx(2 * 1.6448536 * sigma, rel=1e-6)
        assert float(r["height_difference_sigma_m"]) < float(r["independent_height_difference_sigma_m"])


def test_bad_pairs_and_correlation_are_refused_before_the_work(inputs, tmp_path, capsys):
    _, ties, _, _ = inputs
    unknown = tmp_path / "unknown.csv"
    unknown.write_text("t0,nowhere\n")
    for extra, message in (
        (["--pairs", unknown], "'nowhere' is not a tie point"),
        (["--pairs", tmp_path / "missing.csv"], "cannot read the point pairs"),
        (["--correlation", tmp_path / "missing.json"], "--correlation"),
    ):
        code = main(["bundle", *map(str, PATHS), "--ties", str(ties), "--assumed-bias-m", "4", "--assumed-rand-m", "0.001",
                     "--out", str(tmp_path / "out"), *map(str, extra)])
        assert code != 0
        assert message in capsys.readouterr().err
        assert not (tmp_path / "out" / "summary.json").exists()


def test_adjusted_rpcs_with_their_posterior_reproduce_the_block_accuracy(inputs, capsys):
    """bundle writes posterior_correlation.json; locate-many on the adjusted RPCs with it gives
    every tie point the bundle's own CE90 and LE90, which the RPC files alone (scalar ERR_BIAS,
    independent images) understate."""
    folder, ties, _, _ = inputs
    summary = _run(folder, ties, "posterior")
    out = folder / "posterior"
    assert summary["posterior_correlation"] == {"file": "posterior_correlation.json", "images": ["img_01", "img_02", "img_03"],
                                                "pairs": 3, "pairs_uncorrelated": 0}
    document = json.loads((out / "posterior_correlation.json").read_text())
    assert [c["image"] for c in document["covariances"]] == ["img_01", "img_02", "img_03"]
    adjusted = [str(out / f"img_0{k}.vrt") for k in (1, 2, 3)]
    located = {}
    for name, extra in (("alone", []), ("posterior", ["--correlation", str(out / "posterior_correlation.json")])):
        target = folder / f"located_{name}.csv"
        assert main(["locate-many", str(ties), "--images", *adjusted, "--pixel-sigma", "0.2", "--force",
                     "--out", str(target), *extra]) == 0
        with target.open() as handle:
            located[name] = {r["point_id"]: r for r in csv.DictReader(handle)}
    capsys.readouterr()
    with (out / "points.csv").open() as handle:
        block = {r["point_id"]: r for r in csv.DictReader(handle) if r["kind"] == "tie"}
    assert len(block) == 40
    for key in ("ce90", "le90"):
        posterior = [float(located["posterior"][p][key]) / float(block[p][key]) for p in block]
        alone = [float(located["alone"][p][key]) / float(block[p][key]) for p in block]
        np.testing.assert_allclose(posterior, 1.0, rtol=1e-3)
        assert max(alone) < 0.8  # the images' shared posterior error averaged down as if independent
    # one point with `locate`: an observation document over the adjusted RPC files
    from gtsam_mig.io.tiepoints import read_tiepoints

    read = read_tiepoints(ties)
    table = {(read.point_ids[p], read.image_ids[i]): xy for p, i, xy in zip(read.point_index, read.image_index, read.pixels)}
    document = {"format": "gtsam-mig-observations", "version": 1, "crs": "EPSG:4979", "images": [
        {"id": f"img_0{k}", "measurement": table[("t5", f"img_0{k}")].tolist(),
         "measurement_covariance": [[0.04, 0.0], [0.0, 0.04]],
         "sensor": {"type": "rpc", "path": str(out / f"img_0{k}_rpc.txt")}} for k in (1, 2, 3)]}
    observations = folder / "t5.json"
    observations.write_text(json.dumps(document))
    assert main(["locate", str(observations), "--json", "--correlation", str(out / "posterior_correlation.json")]) == 0
    single = json.loads(capsys.readouterr().out)
    np.testing.assert_allclose(single["ce90"], float(block["t5"]["ce90"]), rtol=1e-3)


def test_posterior_document_is_refused_where_its_covariances_cannot_be_applied(inputs, tmp_path, capsys):
    """A joint read over sensors without the document's own C_p, or over a subset of its images, is an
    error, not an answer with the files' ERR_BIAS in their place."""
    from gtsam_mig.io.correlation_spec import read_image_correlation_spec, replaced_covariances
    from gtsam_mig.plumbing.errors import FileFormatError, InputError

    folder = inputs[0]
    path = folder / "posterior" / "posterior_correlation.json"
    if not path.exists():
        _run(folder, inputs[1], "posterior")
    own = replaced_covariances(path)
    ids = ["img_01", "img_02", "img_03"]
    joint = read_image_correlation_spec(path, ids, [own[i] for i in ids])
    np.testing.assert_array_equal(joint.block(0, 0), own["img_01"])
    with pytest.raises(InputError, match="does not have it"):
        read_image_correlation_spec(path, ids, [4.0 * own[i] for i in ids])
    document = json.loads(path.read_text())
    document["covariances"].append(document["covariances"][0])
    twice = tmp_path / "twice.json"
    twice.write_text(json.dumps(document))
    with pytest.raises(FileFormatError, match="given twice"):
        replaced_covariances(twice)
    code = main(["locate-many", str(inputs[1]), "--images", *map(str, PATHS[:2]), "--assumed-bias", "4",
                 "--assumed-rand", "0.1", "--out", str(tmp_path / "r.csv"), "--correlation", str(path)])
    assert code == 2 and "replaces the C_p of image 'img_03', which is not among the images" in capsys.readouterr().err
