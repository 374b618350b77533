"""The gtsam-mig command line: locate (projector log and JSON) and the testbed table."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gtsam_mig import datasets
from gtsam_mig.cli import main
from gtsam_mig.errors import FileFormatError
from gtsam_mig.observation_file import observation_document, read_observation_file


def _run(capsys, *argv):
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_locate_projector_log_json(capsys, log10):
    code, out, _ = _run(capsys, "locate", str(datasets.data_path("hourmig10.txt")), "--json")
    assert code == 0
    result = json.loads(out)
    assert {"point", "covariance", "reference_variance", "ce90", "le90", "n_images", "iterations", "converged"} <= set(result)
    np.testing.assert_allclose(result["point"], log10.solution.point, atol=1e-3)
    np.testing.assert_allclose(result["covariance"], log10.solution.covariance, rtol=5e-3)
    assert result["n_images"] == 10 and result["converged"] is True
    assert result["crs"] == "EPSG:32611"


def test_locate_compressed_log_text(capsys):
    code, out, _ = _run(capsys, "locate", str(datasets.data_path("hourmig.txt.xz")))
    assert code == 0
    assert "images                  1000" in out and "CE90" in out


def test_json_document_round_trip(tmp_path, capsys, log10):
    path = tmp_path / "obs.json"
    path.write_text(json.dumps(observation_document(log10.observations(), log10.crs, log10.start_point)))
    document = read_observation_file(path)
    assert len(document.observations) == 10
    code, out, _ = _run(capsys, "locate", str(path), "--json")
    assert code == 0
    np.testing.assert_allclose(json.loads(out)["point"], log10.solution.point, atol=1e-3)


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "not valid JSON"),
        ('{"format": "other"}', "not a gtsam-mig observation document"),
        ('{"format": "gtsam-mig-observations", "version": 9}', "unsupported version"),
        ('{"format": "gtsam-mig-observations", "version": 1, "crs": "EPSG:32611", "images": []}', "non-empty"),
        ('{"format": "gtsam-mig-observations", "version": 1, "images": [{}]}', "missing key 'crs'"),
        (
            '{"format": "gtsam-mig-observations", "version": 1, "crs": "EPSG:32611", '
            '"images": [{"id": "a", "measurement": [1, 2], "sensor": {"type": "warp"}}]}',
            "unknown sensor type 'warp'",
        ),
        (
            '{"format": "gtsam-mig-observations", "version": 1, "crs": "EPSG:32611", '
            '"images": [{"id": "a", "measurement": [1, 2], "sensor": {"type": "linearized", "image_point": [0, 0]}}]}',
            "image a: missing key",
        ),
        (
            '{"format": "gtsam-mig-observations", "version": 1, "crs": "EPSG:32611", '
            '"images": [{"id": "a", "measurement": [1, "x"], "sensor": {"type": "linearized"}}]}',
            "image a",
        ),
    ],
)
def test_malformed_json(tmp_path, content, message):
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(FileFormatError, match=message):
        read_observation_file(path)


def test_errors_exit_with_a_message(tmp_path, capsys):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    code, _, err = _run(capsys, "locate", str(path))
    assert code == 2 and "not valid JSON" in err
    code, _, err = _run(capsys, "locate", str(tmp_path / "absent.txt"))
    assert code == 2 and "no such file" in err


def test_testbed_table(capsys):
    code, out, _ = _run(capsys, "testbed")
    assert code == 0
    rows = [line for line in out.splitlines() if line.strip().startswith(("10 ", "100 ", "1000 "))]
    assert len(rows) == 3
    assert "-0.0049" in rows[-1] and "-0.0330" in rows[-1] and "+0.0378" in rows[-1]


def test_locate_robust_names_the_blundered_image(tmp_path, capsys, log10):
    from gtsam_mig.experiments.blunders import with_blunders

    observations = with_blunders(log10.observations(), [3], np.array([60.0]), np.random.default_rng(0))
    path = tmp_path / "blundered.json"
    path.write_text(json.dumps(observation_document(observations, log10.crs, log10.start_point)))
    code, out, _ = _run(capsys, "locate", "--robust", str(path))
    assert code == 0
    assert "rejected images         1 of 10" in out and observations[3].image_id in out
    assert "reference variance, all" in out and "images                  9" in out
    code, out, _ = _run(capsys, "locate", "--robust", "--loss", "tukey", "--alpha", "0.01", "--json", str(path))
    robust = json.loads(out)["robust"]
    assert [r["image_id"] for r in robust["rejected"]] == [observations[3].image_id]
    assert robust["loss"]["kind"] == "tukey" and robust["alpha"] == 0.01
    rows = {r["image_id"]: r for r in robust["images"]}
    assert not rows[observations[3].image_id]["inlier"] and rows[observations[3].image_id]["p_value"] < 1e-6
    assert sum(r["inlier"] for r in rows.values()) == 9 and robust["global_before"]["p_value"] < 1e-6


@pytest.mark.parametrize("argv, message", [
    (["--robust", "--threshold", "-1"], "threshold"),
    (["--robust", "--alpha", "1.5"], "alpha"),
    (["--alpha", "0.01"], "need --robust"),
])
def test_locate_robust_bad_options(capsys, argv, message):
    code, _, err = _run(capsys, "locate", *argv, str(datasets.data_path("hourmig10.txt")))
    assert code == 2 and message in err
