"""``gtsam-mig locate --correlation / --same-pass-rho`` and ``gtsam-mig correlation-experiment``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gtsam_mig.cli.main import main
from gtsam_mig.io import datasets
from gtsam_mig.io.correlation_spec import observation_file_acquisitions


def _run(capsys, *argv):
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _pairs_spec(tmp_path, log10, rho=0.5):
    """The ten real images of the 10-image log, taken as five passes of two."""
    images = {im.image_id: {"pass": f"pass {k // 2}"} for k, im in enumerate(log10.observations())}
    path = tmp_path / "spec.json"
    path.write_text(json.dumps({"format": "gtsam-mig-correlation", "version": 1, "model": "same_pass", "rho": rho,
                                "images": images}))
    return path


def test_locate_with_a_correlation_document(tmp_path, capsys, log10):
    log = str(datasets.data_path("hourmig10.txt"))
    code, out, _ = _run(capsys, "locate", log, "--json", "--correlation", str(_pairs_spec(tmp_path, log10)))
    assert code == 0
    result = json.loads(out)
    correlation = result["correlation"]
    assert correlation["n_groups"] == 5
    assert 0 < correlation["floor_ce90"] < result["ce90"]
    # the pairs look from different directions: GLS partly separates their shared error from the
    # point, so here the correlated images are worth a little *more* than independent ones
    _, plain, _ = _run(capsys, "locate", log, "--json")
    ratio = np.trace(json.loads(plain)["covariance_enu"]) / np.trace(result["covariance_enu"])
    assert correlation["effective_images"] == pytest.approx(10 * ratio, rel=1e-3)
    assert correlation["effective_images"] != pytest.approx(10.0, rel=1e-2)
    code, text, _ = _run(capsys, "locate", log, "--correlation", str(_pairs_spec(tmp_path, log10)))
    assert "effective images" in text and "covariance floor" in text


def test_locate_robust_with_a_correlation_document(tmp_path, capsys, log10):
    code, out, _ = _run(capsys, "locate", str(datasets.data_path("hourmig10.txt")), "--robust", "--json",
                        "--correlation", str(_pairs_spec(tmp_path, log10, 0.3)))
    assert code == 0
    assert json.loads(out)["correlation"]["n_groups"] == 5


def test_same_pass_rho_needs_to_know_the_passes(capsys):
    code, _, err = _run(capsys, "locate", str(datasets.data_path("hourmig10.txt")), "--same-pass-rho", "0.5")
    assert code == 2
    assert "has no sensor id" in err and "--correlation" in err


def test_acquisitions_read_from_the_isd_files_of_an_observation_document(tmp_path):
    isd = datasets.data_path(datasets.WORLDVIEW1_FILES[0])
    document = {"format": "gtsam-mig-observations", "version": 1, "crs": "EPSG:4979", "images": [
        {"id": "a", "measurement": [100.0, 100.0], "sensor": {"type": "digitalglobe_isd", "path": str(isd)}},
        {"id": "b", "measurement": [0.0, 0.0], "sensor": {"type": "linearized"}},
    ]}
    path = tmp_path / "obs.json"
    path.write_text(json.dumps(document))
    a, b = observation_file_acquisitions(path)
    assert (a.image_id, a.sensor_id) == ("a", "WV01") and a.time is not None
    assert (b.image_id, b.sensor_id, b.time) == ("b", None, None)


def test_correlation_experiment_command(tmp_path, capsys):
    code, out, _ = _run(capsys, "correlation-experiment", "--quick", "--trials", "300", "--no-figures",
                        "--out", str(tmp_path))
    assert code == 0
    assert "| rho=0.5 | 50 |" in out
    rows = (tmp_path / "correlation.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 3 * 2  # header + (declared, assumed) x 3 models x 2 sizes
    assert (tmp_path / "correlation.md").exists()
    np.testing.assert_equal(len(rows[1].split(",")), 14)
