"""Sensor ids and acquisition times from the files that carry them, and none invented where they do not."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from gtsam_mig.io.correlation_spec import file_acquisition

RPC = Path(__file__).parent / "data" / "rpc"


def test_digitalglobe_and_json_rpc_files_give_their_sensor_and_time():
    wv2 = file_acquisition(RPC / "rpc_WV2.xml", "wv2")
    assert wv2.sensor_id == "WV02" and wv2.time == np.datetime64("2015-09-30T10:56:56.973685")
    jax = file_acquisition(RPC / "JAX_068_001_RGB.json", "jax")
    assert jax.time == np.datetime64("2014-10-05T16:01:38")


def test_a_dimap_document_gives_mission_and_imaging_time(tmp_path):
    dim = tmp_path / "DIM_PHR1A.XML"
    dim.write_text("<Dimap_Document><MISSION>PHR</MISSION><MISSION_INDEX>1A</MISSION_INDEX>"
                   "<IMAGING_DATE>2013-08-21</IMAGING_DATE><IMAGING_TIME>10:46:21.5Z</IMAGING_TIME></Dimap_Document>")
    acquisition = file_acquisition(dim, "p")
    assert acquisition.sensor_id == "PHR1A" and acquisition.time == np.datetime64("2013-08-21T10:46:21.5")


def test_a_file_without_a_time_gives_none_and_a_temporal_model_refuses_it():
    from gtsam_mig.geometry.correlation import FourParameterCorrelation, JointParameterCovariance, ParameterGroup
    from gtsam_mig.plumbing.errors import InputError

    pleiades = file_acquisition(RPC / "rpc_PLEIADES.xml", "p")
    assert pleiades.time is None and pleiades.sensor_id is None
    wv2 = file_acquisition(RPC / "rpc_WV2.xml", "wv2")
    groups = [ParameterGroup((0, 1), FourParameterCorrelation(1.0, 0.5, 0.5, 60.0))]
    with pytest.raises(InputError, match="time"):
        JointParameterCovariance.temporal([np.eye(2), np.eye(2)], ["WV02", "WV02"], [wv2.time, pleiades.time], groups)


def test_nitf_metadata_of_a_raster(tmp_path):
    rasterio = pytest.importorskip("rasterio")
    path = tmp_path / "scene.tif"
    with rasterio.open(path, "w", driver="GTiff", width=4, height=4, count=1, dtype="uint8") as out:
        out.write(np.zeros((1, 4, 4), dtype="uint8"))
        out.update_tags(NITF_IDATIM="20150930105657", NITF_ISORCE="WV02")
    acquisition = file_acquisition(path, "s")
    assert acquisition.sensor_id == "WV02" and acquisition.time == np.datetime64("2015-09-30T10:56:57")
