"""Every command checks its outputs, ranges and thresholds before any work, and names the flag.

"Before any work" is held by replacing each command's work (matching, solving, generating) with
a function that fails the test if it is called: a refused input must never reach it.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from gtsam_mig.cli import main
from gtsam_mig.cli.common import TEXT, file_kind, output_file, output_folder
from gtsam_mig.io import datasets
from gtsam_mig.plumbing.errors import InputError

PLEIADES = Path(__file__).parent / "data" / "pleiades" / "triplet"
TIFF = PLEIADES / "img_01.tif"


class Reached(Exception):
    """Raised by the stand-in for a command's work: the checks let the run through."""


def _reached(*args, **kwargs):
    raise Reached


def _no_work(*args, **kwargs):
    pytest.fail("the command started its work before refusing the input")


def _run(capsys, *argv: str) -> tuple[int, str]:
    """Exit status and stderr of one command (argparse's refusals exit 2, as the console script does)."""
    try:
        code = main(list(argv))
    except SystemExit as exc:
        code = exc.code
    return code, capsys.readouterr().err


@pytest.fixture
def victim(tmp_path) -> Path:
    """An existing GeoTIFF that no command may overwrite with text."""
    return Path(shutil.copy(TIFF, tmp_path / "victim.tif"))


@pytest.fixture
def ties(tmp_path) -> Path:
    path = tmp_path / "ties.csv"
    path.write_text("point_id,image_id,col,row\np,img_01,10,10\np,img_02,11,11\n", encoding="utf-8")
    return path


def test_file_kinds_and_the_checks_themselves(tmp_path, victim):
    assert file_kind(victim) == "a TIFF image" and file_kind(datasets.data_path("hourmig10.txt")) == TEXT
    zipped = tmp_path / "a.npz"
    zipped.write_bytes(b"PK\x03\x04rest")
    assert file_kind(zipped) == "a zip archive (.npz)"
    with pytest.raises(InputError, match="does not exist"):
        output_file(tmp_path / "missing" / "x.csv", "--out")
    with pytest.raises(InputError, match="is a TIFF image, not a text file"):
        output_file(victim, "--out", force=True)
    assert output_file(tmp_path / "b.npz", "--out") == tmp_path / "b.npz"  # a new file is fine ...
    (tmp_path / "b.npz").write_text("notes")
    with pytest.raises(InputError, match="is a text file, not a zip archive"):
        output_file(tmp_path / "b.npz", "--out", force=True)  # ... a text file where .npz goes is not
    assert output_folder(tmp_path / "new" / "deeper", "--out") == tmp_path / "new" / "deeper"
    with pytest.raises(InputError, match="that is a file"):
        output_folder(victim, "--out")


@pytest.mark.parametrize("option, value, flag", [
    ("--threshold", "-1", "--threshold"), ("--threshold", "nan", "--threshold"), ("--ratio", "1.5", "--ratio"),
    ("--max-features", "0", "--max-features"),
])
def test_match_refuses_thresholds_by_flag(capsys, monkeypatch, tmp_path, option, value, flag):
    monkeypatch.setattr("gtsam_mig.imagery.matching.match_images", _no_work)
    code, err = _run(capsys, "match", str(TIFF), str(TIFF), "--height-range", "0", "500", "--out", str(tmp_path / "t.csv"),
                     option, value)
    assert code == 2 and f"argument {flag}" in err and "epipolar_threshold" not in err


def test_match_checks_range_and_output_before_matching(capsys, monkeypatch, tmp_path, victim):
    pytest.importorskip("rasterio")
    monkeypatch.setattr("gtsam_mig.imagery.matching.match_images", _reached)
    images = [str(PLEIADES / f"img_0{k}.tif") for k in (1, 2)]
    before = victim.read_bytes()
    for out, extra, message in [
        (victim, ["--force"], "is a TIFF image, not a text file: refusing to overwrite it"),
        (tmp_path / "missing" / "ties.csv", [], "the folder"),
        (tmp_path, [], "that is a folder"),
    ]:
        code, err = _run(capsys, "match", *images, "--height-range", "0", "500", "--out", str(out), *extra)
        assert code == 2 and err.startswith("gtsam-mig: error: --out") and message in err
    assert victim.read_bytes() == before
    code, err = _run(capsys, "match", *images, "--height-range", "500", "0", "--out", str(tmp_path / "t.csv"))
    assert code == 2 and "--height-range 500 0: LOW must be below HIGH" in err
    previous = tmp_path / "previous.csv"
    previous.write_text("point_id,image_id,col,row\n")
    code, err = _run(capsys, "match", *images, "--height-range", "0", "500", "--out", str(previous))
    assert code == 2 and "--force" in err
    with pytest.raises(Reached):  # --force replaces a previous run's (text) output: the matching starts
        main(["match", *images, "--height-range", "0", "500", "--out", str(previous), "--force"])


def test_bundle_checks_its_folder_and_numbers_before_solving(capsys, monkeypatch, tmp_path, victim, ties):
    pytest.importorskip("rasterio")
    monkeypatch.setattr("gtsam_mig.imagery.rpc_bundle.build_problem", _reached)
    images = [str(PLEIADES / f"img_0{k}.tif") for k in (1, 2, 3)]
    common = [*images, "--ties", str(ties), "--assumed-bias-m", "4", "--assumed-rand-m", "0.3"]
    for extra, message in [
        (["--pixel-sigma", "0"], "argument --pixel-sigma: must be positive"),
        (["--dem-sigma", "-2"], "argument --dem-sigma: must be positive"),
        (["--loss", "bogus"], "argument --loss: invalid choice"),
        (["--out", str(victim)], "--out " + str(victim) + ": that is a file, not a folder"),
        (["--dem", str(PLEIADES / "s2p_dsm.tif")], "--dem needs --dem-sigma"),
    ]:
        code, err = _run(capsys, "bundle", *common, *extra)
        assert code == 2 and message in err, err
    run = tmp_path / "run"
    run.mkdir()
    (run / "summary.json").write_text("{}")
    code, err = _run(capsys, "bundle", *common, "--out", str(run))
    assert code == 2 and "holds the output of a previous run (summary.json" in err and "--force" in err
    shutil.copy(TIFF, run / "img_01.vrt")  # not a VRT: never overwritten, even with --force
    code, err = _run(capsys, "bundle", *common, "--out", str(run), "--force")
    assert code == 2 and "img_01.vrt" in err and "TIFF image" in err
    (run / "img_01.vrt").unlink()
    with pytest.raises(Reached):
        main(["bundle", *common, "--out", str(run), "--force"])


def test_locate_many_checks_before_reading_the_images(capsys, monkeypatch, tmp_path, victim, ties):
    monkeypatch.setattr("gtsam_mig.io.images.load_images", _no_work)
    rpcs = [str(datasets.data_path(name)) for name in datasets.PLEIADES_TRIPLET]
    for extra, message in [
        (["--out", str(tmp_path / "no" / "r.csv")], "--out " + str(tmp_path / "no" / "r.csv") + ": the folder"),
        (["--out", str(victim)], "unknown result format '.tif'"),
        (["--out", str(tmp_path / "r.csv"), "--pixel-sigma", "-1"], "argument --pixel-sigma"),
        (["--out", str(tmp_path / "r.csv"), "--chunk-size", "0"], "argument --chunk-size"),
        (["--out", str(tmp_path / "r.csv"), "--assumed-bias", "-4"], "argument --assumed-bias"),
        (["--out", str(tmp_path / "r.csv"), "--crs", "EPSG:99999"], "--crs EPSG:99999: unknown coordinate reference system"),
    ]:
        code, err = _run(capsys, "locate-many", str(ties), "--images", *rpcs, *extra)
        assert code == 2 and message in err, err
    disguised = Path(shutil.copy(TIFF, tmp_path / "results.csv"))
    code, err = _run(capsys, "locate-many", str(ties), "--images", *rpcs, "--out", str(disguised), "--force")
    assert code == 2 and "is a TIFF image" in err and disguised.read_bytes() == TIFF.read_bytes()


def test_synthetic_and_experiment_check_outputs_before_generating(capsys, monkeypatch, tmp_path):
    from gtsam_mig.experiments import settergren2017
    from gtsam_mig.experiments.synthetic import SyntheticTestbed

    monkeypatch.setattr(SyntheticTestbed, "generate", _no_work)
    monkeypatch.setattr(settergren2017, "run", _no_work)
    code, err = _run(capsys, "synthetic", "--save", str(tmp_path / "no" / "bed.npz"))
    assert code == 2 and "--save" in err and "does not exist" in err
    (tmp_path / "bed.npz").write_bytes(b"PK\x03\x04")
    code, err = _run(capsys, "synthetic", "--save", str(tmp_path / "bed"))  # numpy would add .npz
    assert code == 2 and "bed.npz: the file exists" in err
    (tmp_path / "exp").mkdir()
    (tmp_path / "exp" / "summary.md").write_text("# a previous run")
    code, err = _run(capsys, "experiment", "--quick", "--out", str(tmp_path / "exp"))
    assert code == 2 and "--out" in err and "--force" in err
    code, err = _run(capsys, "experiment", "--quick", "--workers", "0")
    assert code == 2 and "argument --workers" in err


def test_locate_convert_and_landsat_filter_name_their_flags(capsys, tmp_path, victim):
    log = str(datasets.data_path("hourmig10.txt"))
    for argv, message in [
        (["locate", log, "--robust", "--threshold", "0"], "argument --threshold: must be positive"),
        (["locate", log, "--robust", "--alpha", "1"], "argument --alpha: must be between 0 and 1"),
        (["convert", log, str(victim), "--force"], "OUTPUT " + str(victim) + ": the file exists and is a TIFF image"),
        (["landsat-filter", "cp.csv", "--residuals", str(tmp_path / "no" / "r.csv")], "--residuals"),
        (["landsat-filter", "cp.csv", "--map", str(victim), "--force"], "is a TIFF image, not a PNG image"),
        (["landsat-filter", "cp.csv", "--alpha", "2"], "argument --alpha"),
        (["landsat-filter", "cp.csv", "--sigma", "10", "-1"], "argument --sigma"),
        (["landsat", "--sets", "0"], "argument --sets"),
    ]:
        code, err = _run(capsys, *argv)
        assert code == 2 and message in err, (argv, err)
    assert victim.read_bytes() == TIFF.read_bytes()


def test_the_parser_names_every_robust_loss():
    """The CLI lists the kernels without importing gtsam; they must be the estimator's."""
    from gtsam_mig.cli.common import LOSS_NAMES
    from gtsam_mig.factors.losses import DEFAULT_THRESHOLDS

    assert LOSS_NAMES == tuple(sorted(DEFAULT_THRESHOLDS))


def test_locate_refuses_an_image_listed_twice_as_bundle_does(capsys, tmp_path):
    import json

    document = tmp_path / "obs.json"
    assert main(["convert", str(datasets.data_path("hourmig10.txt")), str(document)]) == 0
    content = json.loads(document.read_text())
    content["images"].append(dict(content["images"][2]))
    twice = tmp_path / "twice.json"
    twice.write_text(json.dumps(content))
    code, err = _run(capsys, "locate", str(twice))
    image_id = content["images"][2]["id"]
    assert code == 2 and f"image id {image_id!r} appears twice (images 2 and 10)" in err
    log = datasets.data_path("hourmig10.txt").read_text()
    doubled = tmp_path / "log.txt"
    doubled.write_text(log.replace("07DEC19182805_ERROR00", "07DEC19182720_ERROR00"))  # image 1 named as image 0
    code, err = _run(capsys, "locate", str(doubled))
    assert code == 2 and "is listed twice (as image 0 and 1)" in err


def test_every_command_words_its_warnings_and_checks_its_outputs():
    """Every command's run function goes through cli.common.command, and every output option is
    replaced only with --force."""
    import argparse

    from gtsam_mig.cli.main import _parser

    commands = next(a for a in _parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name, parser in commands.choices.items():
        run = parser.get_default("run")
        assert hasattr(run, "__wrapped__"), f"{name}: its run function is not decorated with cli.common.command"
        options = {o for a in parser._actions for o in a.option_strings}
        writes = {"--out", "--save", "--residuals", "--map"} & options or ({"OUTPUT"} if name == "convert" else set())
        assert not writes or "--force" in options, f"{name} writes {writes} but has no --force"
