"""Every text reader takes what spreadsheets and Windows tools write: a UTF-8 byte-order mark
(Excel's "CSV UTF-8") and CRLF line ends, and reads the same content as from the plain file."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from gtsam_mig.cli import main
from gtsam_mig.geometry.control import GroundControlPoint
from gtsam_mig.geometry.tiepoints import TiePoints
from gtsam_mig.io import datasets
from gtsam_mig.io.control_points import ControlPointTable, read_control_points, write_control_points
from gtsam_mig.io.gcp import read_gcp_file, write_gcp_file
from gtsam_mig.io.observation_file import read_observation_file
from gtsam_mig.io.projector_log import read_projector_log
from gtsam_mig.io.tiepoints import read_tiepoints, write_tiepoints
from gtsam_mig.sensors.rpc_readers import read_rpc

RPC_DATA = Path(__file__).parent / "data" / "rpc"


def windows(path: Path, target: Path) -> Path:
    """`path` as Excel or Notepad save it: a UTF-8 BOM, then CRLF line ends."""
    text = path.read_bytes().replace(b"\r\n", b"\n").replace(b"\n", b"\r\n")
    target.write_bytes(b"\xef\xbb\xbf" + text)
    return target


def test_tie_points(tmp_path):
    ties = TiePoints.from_rows(["a", "a", "b", "b"], ["img_01", "img_02", "img_01", "img_02"],
                               [[1.5, 2.5], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0]])
    plain = read_tiepoints(write_tiepoints(tmp_path / "ties.csv", ties, "a comment"))
    bom = read_tiepoints(windows(tmp_path / "ties.csv", tmp_path / "excel.csv"))
    assert bom.point_ids == plain.point_ids and bom.image_ids == plain.image_ids
    np.testing.assert_array_equal(bom.pixels, plain.pixels)


def test_gcp_file(tmp_path):
    gcp = GroundControlPoint("g1", 43.3, 5.4, 120.0, np.array([0.1, 0.2, 0.3]), ("img_01", "img_02"),
                             np.array([[10.0, 20.0], [30.0, 40.0]]), np.full((2, 2), 0.5))
    plain = read_gcp_file(write_gcp_file(tmp_path / "p.gcp", [gcp]))
    bom = read_gcp_file(windows(tmp_path / "p.gcp", tmp_path / "excel.gcp"))
    assert [g.gcp_id for g in bom] == [g.gcp_id for g in plain] == ["g1"]
    np.testing.assert_array_equal(bom[0].pixels, plain[0].pixels)
    np.testing.assert_array_equal(bom[0].sigmas, plain[0].sigmas)


def test_control_points(tmp_path):
    scene = {"lsat": 4, "path": 44, "row": 34}
    table = ControlPointTable(["CP01", "CP02"], np.array([[100.0, 200.0], [300.0, 400.0]]),
                              np.array([[-122.0, 37.0], [-121.5, 37.5]]), np.array([10.0, 20.0]),
                              np.array([[15.0, 18.0], [np.nan, np.nan]]), scene)
    plain = read_control_points(write_control_points(tmp_path / "cp.csv", table))
    bom = read_control_points(windows(tmp_path / "cp.csv", tmp_path / "excel.csv"))
    assert bom.ids == plain.ids and bom.scene == plain.scene == scene
    np.testing.assert_array_equal(bom.image_xy, plain.image_xy)
    np.testing.assert_array_equal(bom.sigmas, plain.sigmas)


@pytest.mark.parametrize("name", ["rpc_IKONOS.txt", "rpc_PLEIADES.xml", "rpc_WV2.xml", "JAX_068_001_RGB.json"])
def test_rpc_files(tmp_path, name):
    plain = read_rpc(RPC_DATA / name).model.coefficients
    bom = read_rpc(windows(RPC_DATA / name, tmp_path / name)).model.coefficients
    np.testing.assert_array_equal(bom.line_num, plain.line_num)
    assert (bom.line_offset, bom.err_bias) == (plain.line_offset, plain.err_bias)


def test_rpc_vrt(tmp_path):
    from gtsam_mig.io.rpc_writer import write_rpc_vrt

    rpc = read_rpc(RPC_DATA / "rpc_PLEIADES.xml").model.coefficients
    vrt = write_rpc_vrt(tmp_path / "img.vrt", rpc, tmp_path / "img.tif", (100, 100), "uint16")
    bom = read_rpc(windows(vrt, tmp_path / "excel.vrt")).model.coefficients
    np.testing.assert_array_equal(bom.samp_num, rpc.samp_num)


def test_projector_log_and_observation_document(tmp_path, capsys):
    log = datasets.data_path("hourmig10.txt")
    plain, bom = read_projector_log(log), read_projector_log(windows(log, tmp_path / "log.txt"))
    assert len(bom.images) == len(plain.images) == 10
    np.testing.assert_array_equal(bom.observations()[3].measurement, plain.observations()[3].measurement)
    document = tmp_path / "obs.json"
    assert main(["convert", str(log), str(document)]) == 0
    windows(document, tmp_path / "excel")  # no suffix: `locate` must still see JSON after the BOM
    assert len(read_observation_file(tmp_path / "excel").observations) == 10
    capsys.readouterr()
    assert main(["locate", str(tmp_path / "excel"), "--json"]) == 0
    assert '"point"' in capsys.readouterr().out


def test_digitalglobe_isd(tmp_path):
    from gtsam_mig.sensors.dg_isd import read_digitalglobe_isd

    isd = datasets.data_path("sensors/wv1_2012_india.xml")
    copy = windows(Path(shutil.copy(isd, tmp_path / "plain.xml")), tmp_path / "isd.xml")
    assert read_rpc(copy).format == "digitalglobe_isd"
    assert read_digitalglobe_isd(copy) is not None
