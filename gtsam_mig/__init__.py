"""gtsam-mig: Multi-Image Geopositioning with honest covariance, as GTSAM factor graphs.

The public face: ``import gtsam_mig as gm``, then ``gm.geoposition(observations)``,
``gm.solve_bundle(problem)``, ``gm.read_rpc(path)``, ... Each name is its defining module's own
object (``gm.geoposition is gtsam_mig.estimation.mig.geoposition``), imported when first used,
so that ``import gtsam_mig`` stays cheap and a deep import loads only what it needs. The
sub-packages are the layers of docs/architecture.md: plumbing, geodesy, sensors, geometry,
factors, estimation, imagery, landsat, io, experiments, cli.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: Every public name and the module that defines it (its real home).
_HOMES: dict[str, str] = {
    # estimation
    "geoposition": "gtsam_mig.estimation.mig",
    "GeopositionResult": "gtsam_mig.estimation.mig",
    "geoposition_robust": "gtsam_mig.estimation.robust",
    "RobustGeopositionResult": "gtsam_mig.estimation.robust",
    "geoposition_many": "gtsam_mig.estimation.batch",
    "BatchObservations": "gtsam_mig.estimation.batch",
    "BatchResult": "gtsam_mig.estimation.batch",
    "hourglass": "gtsam_mig.estimation.hourglass",
    "hourglass_observations": "gtsam_mig.estimation.hourglass",
    "HourglassResult": "gtsam_mig.estimation.hourglass",
    "self_projected_covariance": "gtsam_mig.estimation.self_projected",
    "locate_at_height": "gtsam_mig.estimation.mono",
    "locate_on_dem": "gtsam_mig.estimation.dem_location",
    "BundleProblem": "gtsam_mig.estimation.bundle",
    "BundleSolution": "gtsam_mig.estimation.bundle",
    "solve_bundle": "gtsam_mig.estimation.bundle",
    "adjust_rejecting_outliers": "gtsam_mig.estimation.bundle",
    "snoop_bundle": "gtsam_mig.estimation.bundle",
    "RobustLoss": "gtsam_mig.factors.losses",
    # what the fit can vouch for
    "mig_reliability": "gtsam_mig.estimation.reliability",
    "mig_relative_accuracy": "gtsam_mig.estimation.relative",
    "JointParameterCovariance": "gtsam_mig.geometry.correlation",
    # what the estimators see, and where
    "ImageObservation": "gtsam_mig.geometry.observations",
    "ObservationSet": "gtsam_mig.geometry.observations",
    "rpc_observation": "gtsam_mig.geometry.observations",
    "RayBundle": "gtsam_mig.geometry.rays",
    "TiePoints": "gtsam_mig.geometry.tiepoints",
    "GroundControlPoint": "gtsam_mig.geometry.control",
    "DEM": "gtsam_mig.geometry.dem",
    "LocalFrame": "gtsam_mig.geodesy.frames",
    "iau_body": "gtsam_mig.geodesy.bodies",
    # sensors
    "SensorModel": "gtsam_mig.sensors.base",
    "LinearizedSensorModel": "gtsam_mig.sensors.linearized",
    "PushbroomModel": "gtsam_mig.sensors.pushbroom",
    "RPCModel": "gtsam_mig.sensors.rpc",
    "BiasedRPCModel": "gtsam_mig.sensors.rpc_error",
    "read_rpc": "gtsam_mig.sensors.rpc_readers",
    "read_digitalglobe_isd": "gtsam_mig.sensors.dg_isd",
    "ParameterSubset": "gtsam_mig.sensors.parameter_subset",
    "CsmLinescanModel": "gtsam_mig.sensors.csm_linescan",
    "read_csm_isd": "gtsam_mig.sensors.csm_isd",
    # real images
    "match_images": "gtsam_mig.imagery.matching",
    # files
    "open_geotiff": "gtsam_mig.io.geotiff",
    "load_images": "gtsam_mig.io.images",
    "read_tiepoints": "gtsam_mig.io.tiepoints",
    "write_tiepoints": "gtsam_mig.io.tiepoints",
    "read_gcp_file": "gtsam_mig.io.gcp",
    "read_observation_file": "gtsam_mig.io.observation_file",
    "read_projector_log": "gtsam_mig.io.projector_log",
    "read_control_network": "gtsam_mig.io.isis_controlnet",
    "adjust_network": "gtsam_mig.io.network_bundle",
    # Landsat-D MSS control-point filter
    "ControlPoint": "gtsam_mig.landsat.filter",
    "ControlPointFilter": "gtsam_mig.landsat.filter",
    "MSSGeometry": "gtsam_mig.landsat.mss",
    "SceneFrame": "gtsam_mig.landsat.som",
    # the exception every failure derives from
    "MigError": "gtsam_mig.plumbing.errors",
}
#: Modules on the face: the datasets shipped in the package, the exception hierarchy.
_MODULES: dict[str, str] = {
    "datasets": "gtsam_mig.io.datasets",
    "errors": "gtsam_mig.plumbing.errors",
}

__all__ = [*_HOMES, *_MODULES]


def __getattr__(name: str) -> Any:
    """The public name `name` from its home module, imported on first use (PEP 562)."""
    if name in _MODULES:
        value = importlib.import_module(_MODULES[name])
    elif name in _HOMES:
        value = getattr(importlib.import_module(_HOMES[name]), name)
    else:
        raise AttributeError(f"module 'gtsam_mig' has no attribute {name!r}")
    globals()[name] = value  # later lookups skip this function
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})


if TYPE_CHECKING:  # the same names for type checkers and editors (tests/test_public_face.py holds them equal)
    from gtsam_mig.estimation.batch import BatchObservations, BatchResult, geoposition_many
    from gtsam_mig.estimation.bundle import (
        BundleProblem,
        BundleSolution,
        adjust_rejecting_outliers,
        snoop_bundle,
        solve_bundle,
    )
    from gtsam_mig.estimation.dem_location import locate_on_dem
    from gtsam_mig.estimation.hourglass import HourglassResult, hourglass, hourglass_observations
    from gtsam_mig.estimation.mig import GeopositionResult, geoposition
    from gtsam_mig.estimation.mono import locate_at_height
    from gtsam_mig.estimation.relative import mig_relative_accuracy
    from gtsam_mig.estimation.reliability import mig_reliability
    from gtsam_mig.estimation.robust import RobustGeopositionResult, geoposition_robust
    from gtsam_mig.estimation.self_projected import self_projected_covariance
    from gtsam_mig.factors.losses import RobustLoss
    from gtsam_mig.geodesy.bodies import iau_body
    from gtsam_mig.geodesy.frames import LocalFrame
    from gtsam_mig.geometry.control import GroundControlPoint
    from gtsam_mig.geometry.correlation import JointParameterCovariance
    from gtsam_mig.geometry.dem import DEM
    from gtsam_mig.geometry.observations import ImageObservation, ObservationSet, rpc_observation
    from gtsam_mig.geometry.rays import RayBundle
    from gtsam_mig.geometry.tiepoints import TiePoints
    from gtsam_mig.imagery.matching import match_images
    from gtsam_mig.io import datasets
    from gtsam_mig.io.gcp import read_gcp_file
    from gtsam_mig.io.geotiff import open_geotiff
    from gtsam_mig.io.images import load_images
    from gtsam_mig.io.isis_controlnet import read_control_network
    from gtsam_mig.io.network_bundle import adjust_network
    from gtsam_mig.io.observation_file import read_observation_file
    from gtsam_mig.io.projector_log import read_projector_log
    from gtsam_mig.io.tiepoints import read_tiepoints, write_tiepoints
    from gtsam_mig.landsat.filter import ControlPoint, ControlPointFilter
    from gtsam_mig.landsat.mss import MSSGeometry
    from gtsam_mig.landsat.som import SceneFrame
    from gtsam_mig.plumbing import errors
    from gtsam_mig.plumbing.errors import MigError
    from gtsam_mig.sensors.base import SensorModel
    from gtsam_mig.sensors.csm_isd import read_csm_isd
    from gtsam_mig.sensors.csm_linescan import CsmLinescanModel
    from gtsam_mig.sensors.dg_isd import read_digitalglobe_isd
    from gtsam_mig.sensors.linearized import LinearizedSensorModel
    from gtsam_mig.sensors.parameter_subset import ParameterSubset
    from gtsam_mig.sensors.pushbroom import PushbroomModel
    from gtsam_mig.sensors.rpc import RPCModel
    from gtsam_mig.sensors.rpc_error import BiasedRPCModel
    from gtsam_mig.sensors.rpc_readers import read_rpc
