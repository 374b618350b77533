"""Without the raster/match extras the package still imports, and the functions that need them say which to install."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from gtsam_mig.io import datasets
from gtsam_mig.plumbing.errors import MigError


def test_missing_extras_name_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rasterio", None)  # import rasterio now raises ImportError
    monkeypatch.setitem(sys.modules, "cv2", None)
    from gtsam_mig.geometry.dem import DEM
    from gtsam_mig.imagery.matching import sift_keypoints
    from gtsam_mig.io.geotiff import open_geotiff

    with pytest.raises(MigError, match=r"gtsam-mig\[raster\]"):
        open_geotiff("image.tif")
    with pytest.raises(MigError, match=r"gtsam-mig\[raster\]"):
        DEM.open("dem.tif", sigma=1.0)
    with pytest.raises(MigError, match=r"gtsam-mig\[match\]"):
        sift_keypoints(np.zeros((8, 8), np.uint8))


def test_rpc_and_isd_files_need_no_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rasterio", None)
    from gtsam_mig.io.images import load_images

    isd, dimap = load_images([datasets.data_path(datasets.WORLDVIEW1_FILES[0]), datasets.data_path(datasets.PLEIADES_TRIPLET[0])])
    assert isd.image_id == "wv1_2017_belgium" and isd.size == (35180, 26828) and not isd.raster
    assert dimap.image_id == "rpc_01" and dimap.rpc.coefficients.line_offset == 18339.5  # DIMAP shifted to 0-based
