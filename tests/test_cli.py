"""The gtsam-mig command line: locate (projector log and JSON) and the testbed table."""

from __future__ import annotations

import json

import numpy as np
import pytest

from gtsam_mig.cli import main
from gtsam_mig.io import datasets
from gtsam_mig.io.observation_file import observation_document, read_observation_file
from gtsam_mig.plumbing.errors import FileFormatError


def _run(capsys, *argv):
    """Exit status, stdout and stderr of one command (argparse's refusals exit 2 as the console script does)."""
    try:
        code = main(list(argv))
    except SystemExit as exc:
        code = exc.code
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


def test_every_command_and_option_is_described():
    import argparse

    from gtsam_mig.cli.main import _parser

    parser = _parser()
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert {"testbed", "locate", "experiment", "synthetic", "landsat", "convert"} <= set(commands.choices)
    for name, sub in commands.choices.items():
        assert sub.description and len(sub.description) > 40, name
        for action in sub._actions:
            assert action.help, f"{name} {action.dest}"


def test_explicit_factor_is_refused_up_front_with_the_folded_form(capsys):
    code, _, err = _run(capsys, "locate", str(datasets.data_path("hourmig10.txt")), "--factor", "explicit")
    assert code == 2
    assert "10 of 10 images" in err and "C_m" in err and "--factor batched" in err
    with pytest.raises(SystemExit):
        main(["locate", "-h"])
    assert "positive definite" in capsys.readouterr().out


@pytest.mark.parametrize(
    "name, content, expected",
    [
        ("image.xml", None, '"type": "digitalglobe_isd"'),                    # the shipped WorldView-1 ISD
        ("rpc.txt", "LINE_OFF: 12\nSAMP_OFF: 8\nLINE_NUM_COEFF_1: 0.1\n", '"type": "rpc"'),
        ("scene.tif", b"II*\x00" + bytes(60), "gdal_translate -of VRT scene.tif scene.vrt"),
        ("crop.json", '{"rpc": {"row_offset": 1}}', '"type": "rpc"'),
    ],
)
def test_sensor_model_files_get_a_hint(tmp_path, capsys, name, content, expected):
    path = datasets.data_path("sensors/wv1_2017_belgium.xml") if content is None else tmp_path / name
    if content is not None:
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
    code, _, err = _run(capsys, "locate", str(path))
    assert code == 2
    assert expected in err and "JSON observation document" in err and "not a projector log" not in err


def test_a_broken_observation_document_keeps_its_own_error(tmp_path, capsys):
    path = tmp_path / "obs.json"
    path.write_text('{"format": "gtsam-mig-observations", "version": 1, "crs": "EPSG:4979", '
                    '"images": [{"measurement": [1, 2], "sensor": {"type": "rpc"}}]}')
    code, _, err = _run(capsys, "locate", str(path))
    assert code == 2 and "missing key 'path'" in err and "not observations" not in err


def test_ecef_points_are_labelled_ecef_and_geodetic_is_lon_lat_h(log10):
    from pyproj import Transformer

    from gtsam_mig.cli.locate import format_result
    from gtsam_mig.estimation.mig import geoposition
    from gtsam_mig.geodesy.frames import ECEF

    result = geoposition(log10.observations(), crs=ECEF)
    text = format_result(result)
    assert "point (ECEF, EPSG:4978)" in text and "point (WGS 84)" not in text
    lon, lat, h = Transformer.from_crs(ECEF, "EPSG:4979", always_xy=True).transform(*result.point_ecef)
    np.testing.assert_allclose(result.point_geodetic, [lon, lat, h], atol=1e-9)
    assert list(result.to_dict()["point_geodetic"]) == ["longitude", "latitude", "height"]
    assert result.to_dict()["point_geodetic"]["longitude"] == pytest.approx(lon)
    assert f"{lon:.9f}  {lat:.9f}" in text


def test_locate_reports_progress(log10):
    from gtsam_mig.cli.locate import locate_file

    calls = []
    locate_file(datasets.data_path("hourmig10.txt"), factor="per_image", progress=lambda *a: calls.append(a))
    assert any("Gauss-Newton" in label for _, _, label in calls)
    assert calls[-1][0] == calls[-1][1] and calls[-1][2] == "marginals"


def test_synthetic_save(tmp_path, capsys, monkeypatch):
    import gtsam_mig.cli.testbeds as cli

    code, _, err = _run(capsys, "synthetic", "--save", str(tmp_path / "no" / "such" / "x.npz"))
    assert code == 2 and "does not exist" in err
    monkeypatch.setattr(cli, "synthetic_table", lambda seed, progress=None: ([], "table"))
    code, out, err = _run(capsys, "synthetic", "--save", str(tmp_path / "bed.npz"))
    assert code == 0 and (tmp_path / "bed.npz").exists()
    assert f"wrote the synthetic testbed (seed 2017) to {tmp_path / 'bed.npz'}" in err


@pytest.mark.parametrize("option", ["--sets", "--samples"])
def test_landsat_counts_must_be_positive(capsys, option):
    with pytest.raises(SystemExit) as exit_info:
        main(["landsat", option, "0"])
    assert exit_info.value.code == 2 and "must be at least 1" in capsys.readouterr().err


def test_landsat_reproduce_refuses_zero_sets():
    from gtsam_mig.experiments.levine1981 import reproduce
    from gtsam_mig.plumbing.errors import InputError

    with pytest.raises(InputError, match="sets=0"):
        reproduce(sets=0)


def test_convert_writes_the_json_document(tmp_path, capsys, log10):
    out = tmp_path / "obs.json"
    code, _, err = _run(capsys, "convert", str(datasets.data_path("hourmig10.txt")), str(out))
    assert code == 0 and f"wrote {out}" in err
    document = read_observation_file(out)
    assert len(document.observations) == 10 and document.crs.to_2d().to_epsg() == 32611
    code, located, _ = _run(capsys, "locate", str(out), "--json")
    assert code == 0
    np.testing.assert_allclose(json.loads(located)["point"], log10.solution.point, atol=1e-3)
    code, _, err = _run(capsys, "convert", str(datasets.data_path("hourmig10.txt")), str(tmp_path / "none" / "x.json"))
    assert code == 2 and "does not exist" in err
    code, _, err = _run(capsys, "convert", str(tmp_path / "bed.npz"), str(out), "--force")
    assert code == 2 and "no JSON form" in err
    code, _, err = _run(capsys, "convert", str(datasets.data_path("hourmig10.txt")), str(out))
    assert code == 2 and "--force" in err  # the previous run's document is replaced only on request
