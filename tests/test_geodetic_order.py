"""Every result's ``point_geodetic`` is longitude, latitude, height (README, "Command line").

The README promises pyproj's ``always_xy`` order for every geodetic point; this checks the one
result type found to differ, by comparing with the same point located by ``locate_at_height``.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rasterio")

from gtsam_mig.estimation.dem_location import locate_on_dem
from gtsam_mig.estimation.mono import locate_at_height
from gtsam_mig.geometry.dem import DEM
from gtsam_mig.geometry.observations import rpc_observation
from gtsam_mig.io.geotiff import open_geotiff
from gtsam_mig.sensors.rpc_error import BiasedRPCModel

TRIPLET = Path(__file__).parent / "data" / "pleiades" / "triplet"


def test_dem_location_point_geodetic_is_lon_lat_height():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the Pleiades files state no accuracy: assumed below
        model = BiasedRPCModel(open_geotiff(TRIPLET / "img_01.tif").rpc, assumed_bias_m=4.0, assumed_rand_m=0.3)
    observation = rpc_observation(model, [160.0, 160.0], 0.3)
    spot = locate_on_dem(observation, DEM.open(TRIPLET / "s2p_dsm.tif", sigma=1.0))
    mono = locate_at_height(observation, float(spot.point_geodetic[2]))
    np.testing.assert_allclose(spot.point_geodetic, mono.point_geodetic, atol=1e-7)
